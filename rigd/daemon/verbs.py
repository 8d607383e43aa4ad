"""The control socket's verbs: each request validated in one place, then answered.

A handler takes the server and the parsed request (a dict with ``v`` and ``verb`` checked) and
returns the reply fields; a :class:`RequestError` is answered as ``{"ok": false, "error": ...}``.
Handlers reach the loop only through the server's :class:`~rigd.daemon.port.CorePort`, so they are
the same whether the loop runs in this process or in another. The fields of every verb are listed in
docs/protocol.md.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from rigd.controllers import CONTROLLER_NAMES
from rigd.daemon.port import CoreUnavailableError
from rigd.loop.messages import check_setpoint, expired
from rigd.protocol import MOVE_PROFILES, SIM_FAULTS

if TYPE_CHECKING:
    from rigd.daemon.recorder import Recorder
    from rigd.daemon.server import ApiServer

Reply = dict[str, Any]
Handler = Callable[["ApiServer", dict[str, Any]], Reply]

# An integer above this is not exactly a float: refused where a number (a float) is expected.
MAX_EXACT_INT = 2**53


class Deferred:
    """What a verb returns when its answer takes long: ``work`` runs off the server's thread, so
    the server goes on serving every other client (``status`` among them); the connection that
    asked gets its reply when ``work`` returns, and its next lines' replies after that.

    ``core``: the work waits for the loop (a command): it runs on the server's one command
    thread, which takes the connections' commands in turn; otherwise (a reload: YAML and
    stability checks; a record: the run folder's files) in a thread of its own."""

    __slots__ = ("core", "rid", "work")

    def __init__(self, work: Callable[[], Reply], core: bool = False) -> None:
        self.work = work
        self.core = core
        self.rid: Any = None


class Handover:
    """What a verb returns when its connection becomes a one-way stream (``stream``): the server
    sends ``reply`` (its ``v`` and ``id`` added), stops serving the connection and calls
    ``take(sock, pending)`` with the socket and the reply's bytes not yet sent."""

    __slots__ = ("reply", "rid", "take")

    def __init__(self, reply: Reply, take: Callable[[Any, bytes], None]) -> None:
        self.reply = reply
        self.take = take
        self.rid: Any = None


class RequestError(Exception):
    """A request the server answers with an error (bad type, bad value, refused)."""


# -- field validation --------------------------------------------------------------------------


def _only(req: Mapping[str, Any], *keys: str) -> None:
    extra = sorted(set(req) - {"v", "verb", "id", *keys})
    if extra:
        allowed = ", ".join(keys) if keys else "none"
        raise RequestError(
            f"unknown field(s) {', '.join(extra)} for {req['verb']!r} (allowed: {allowed})"
        )


def _number(req: Mapping[str, Any], key: str, required: bool = True) -> float | None:
    if key not in req or req[key] is None:
        if required:
            raise RequestError(f"{req['verb']!r} needs {key!r} (a number)")
        return None
    x = req[key]
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise RequestError(f"{key!r} must be a number, got {type(x).__name__}")
    if isinstance(x, int) and abs(x) > MAX_EXACT_INT:
        raise RequestError(
            f"{key!r} is an integer beyond 2**53, which a float cannot hold exactly; got "
            f"{len(str(abs(x)))} digits"
        )
    x = float(x)
    if not math.isfinite(x):
        raise RequestError(f"{key!r} must be finite, got {x!r}")
    return x


def _string(
    req: Mapping[str, Any], key: str, choices: tuple[str, ...], required: bool = True
) -> str | None:
    if key not in req or req[key] is None:
        if required:
            raise RequestError(f"{req['verb']!r} needs {key!r} (one of {', '.join(choices)})")
        return None
    x = req[key]
    if not isinstance(x, str):
        raise RequestError(f"{key!r} must be a string, got {type(x).__name__}")
    if x not in choices:
        raise RequestError(f"unknown {key} {x!r:.80}; choose one of {', '.join(choices)}")
    return x


def _bool(req: Mapping[str, Any], key: str) -> bool:
    x = req.get(key, False)
    if not isinstance(x, bool):
        raise RequestError(f"{key!r} must be true or false, got {type(x).__name__}")
    return x


def _target(server: ApiServer, req: Mapping[str, Any]) -> float:
    """The request's ``mm``, inside the soft limits."""
    mm = _number(req, "mm")
    assert mm is not None
    why = check_setpoint(server.port.rig, mm)
    if why:
        raise RequestError(why)
    return mm


# -- verb handlers (socket thread) -------------------------------------------------------------


def _ask(server: ApiServer, verb: str, args: Mapping[str, Any] | None = None) -> Reply:
    """The command for the loop, validated: run on the server's command thread (a reply
    that waits for the loop never holds up the server's other clients). Its deadline runs from
    when the server received the line, so the time it waits for its turn counts."""
    received = server.line_received_s
    deadline = (time.monotonic() if received is None else received) + server.cfg.reply_timeout_s
    return Deferred(lambda: _ask_now(server, verb, args, deadline), core=True)  # type: ignore[return-value]


def _ask_now(
    server: ApiServer, verb: str, args: Mapping[str, Any] | None, deadline: float
) -> Reply:
    timeout = server.cfg.reply_timeout_s
    left = deadline - time.monotonic()
    if left <= 0.0:  # it waited its turn past its deadline: the loop never sees it
        return expired(verb, timeout, "it waited behind other commands")
    reply = server.port.ask(verb, args or {}, left)
    if reply is None:  # an in-process loop refuses it when it gets to it: it never runs
        return expired(verb, timeout)
    return reply


def timing_bins(port: Any) -> dict[str, Any]:
    """The loop's timing histograms, only their non-zero bins: ``index[i]`` is a bin (``k``
    holds durations in [k, k+1) µs; ``nbins`` is the overflow bin, 20 ms and more) and
    ``count[i]`` its count since the last ``reset --stats``. Read while the loop adds to them,
    so the three may differ by the ticks that ran during the read."""
    import numpy as np

    from rigd.loop.timing import BIN_S, NBINS

    out: dict[str, Any] = {"bin_s": BIN_S, "nbins": NBINS}
    for key, buf in zip(("period_s", "lateness_s", "compute_s"), port.bins(), strict=True):
        counts = np.frombuffer(buf, dtype=np.int64)
        index = np.flatnonzero(counts)
        out[key] = {"index": index.tolist(), "count": counts[index].tolist()}
    return out


def verb_status(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req, "bins")
    want_bins = _bool(req, "bins")
    try:
        status = dict(server.port.status())
        if want_bins:
            status["timing_bins"] = timing_bins(server.port)
    except CoreUnavailableError as exc:
        raise RequestError(str(exc)) from None
    status.update(server.info)
    status["uptime_s"] = time.monotonic() - server.started_monotonic
    status["api"] = server.counters()
    for key, provider in list(server.status_extras.items()):
        try:
            status[key] = provider()
        except Exception as exc:  # one broken provider must not break status
            status[key] = {"error": repr(exc)}
    return {"ok": True, "status": status}


def verb_switch(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req, "controller")
    name = _string(req, "controller", CONTROLLER_NAMES)
    if name == server.port.controller_name:
        # Answered without touching the loop.
        return {"ok": True, "controller": name, "changed": False, "message": "already running"}
    return _ask(server, "switch", {"controller": name})


def verb_setpoint(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req, "mm")
    return _ask(server, "setpoint", {"mm": _target(server, req)})


def verb_move(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req, "mm", "profile", "max_velocity_mm_s")
    mm = _target(server, req)
    profile = _string(req, "profile", MOVE_PROFILES, required=False)
    vmax = _number(req, "max_velocity_mm_s", required=False)
    if vmax is not None and vmax <= 0.0:
        raise RequestError(f"'max_velocity_mm_s' must be > 0, got {vmax:g}")
    return _ask(server, "move", {"mm": mm, "profile": profile, "max_velocity_mm_s": vmax})


def verb_sine(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req, "centre_mm", "amplitude_mm", "freq_hz", "cycles")
    args = {k: _number(req, k) for k in ("centre_mm", "amplitude_mm", "freq_hz", "cycles")}
    cycles = args["cycles"]
    if cycles is None or cycles != int(cycles) or cycles < 1:
        raise RequestError(f"'cycles' must be a whole number >= 1, got {cycles!r}")
    for key in ("amplitude_mm", "freq_hz"):
        if not (args[key] or 0.0) > 0.0:
            raise RequestError(f"{key!r} must be > 0, got {args[key]!r}")
    return _ask(server, "sine", {**args, "cycles": int(cycles)})


MULTISINE_WHOLE = ("k_first", "k_last", "lines", "periods")


def verb_multisine(server: ApiServer, req: dict[str, Any]) -> Reply:
    """A periodic multisine on the setpoint (rigd.profiles.MultiSine; docs/protocol.md): the
    loop checks its bounds against the soft limits and rig.motion."""
    _only(req, "centre_mm", "amplitude_mm", "base_hz", "rolloff", *MULTISINE_WHOLE)
    args: dict[str, Any] = {k: _number(req, k) for k in ("centre_mm", "amplitude_mm", "base_hz")}
    for key in ("amplitude_mm", "base_hz"):
        if not (args[key] or 0.0) > 0.0:
            raise RequestError(f"{key!r} must be > 0, got {args[key]!r}")
    for key in MULTISINE_WHOLE:
        x = _number(req, key)
        if x is None or x != int(x) or x < 1:
            raise RequestError(f"{key!r} must be a whole number >= 1, got {x!r}")
        args[key] = int(x)
    rolloff = _number(req, "rolloff", required=False)
    if rolloff is not None and not 0.0 <= rolloff <= 2.0:
        raise RequestError(f"'rolloff' must be from 0 to 2, got {rolloff:g}")
    args["rolloff"] = rolloff
    return _ask(server, "multisine", args)


def verb_relay(server: ApiServer, req: dict[str, Any]) -> Reply:
    """Relay autotuning's relay (rigd.loop.relay; docs/protocol.md): bounded by the loop's
    daemon.relay limits."""
    keys = ("centre_mm", "amplitude_v", "hysteresis_mm", "window_mm", "cycles")
    _only(req, *keys)
    args: dict[str, Any] = {k: _number(req, k) for k in keys}
    cycles = args["cycles"]
    if cycles is None or cycles != int(cycles) or cycles < 1:
        raise RequestError(f"'cycles' must be a whole number >= 1, got {cycles!r}")
    args["cycles"] = int(cycles)
    for key in ("amplitude_v", "window_mm"):
        if not (args[key] or 0.0) > 0.0:
            raise RequestError(f"{key!r} must be > 0, got {args[key]!r}")
    if not (args["hysteresis_mm"] or 0.0) >= 0.0:
        raise RequestError(f"'hysteresis_mm' must be >= 0, got {args['hysteresis_mm']!r}")
    return _ask(server, "relay", args)


def verb_stop(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req)
    return _ask(server, "stop")


def verb_reset(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req, "stats", "off_limit")
    args = {"stats": _bool(req, "stats"), "off_limit": _bool(req, "off_limit")}
    return _ask(server, "reset", args)


def verb_reload(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req)
    if server.reload is None:
        raise RequestError("reload is not available in this daemon")
    # YAML and the stability checks take seconds: in a thread, while the server serves others.
    return Deferred(server.reload)  # type: ignore[return-value]


def verb_shutdown(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req)
    return _ask(server, "shutdown")


def verb_sim(server: ApiServer, req: dict[str, Any]) -> Reply:
    _only(req, "fault", "kpa")
    fault = _string(req, "fault", SIM_FAULTS)
    kpa = _number(req, "kpa", required=fault == "pressure")
    return _ask(server, "sim", {"fault": fault, "kpa": kpa})


def verb_record(recorder: Recorder, server: ApiServer, req: dict[str, Any]) -> Reply:
    """``{"verb": "record", "on": true, "label": "...", "meta": {...}}``: start a new run folder
    now (also while idle; ``meta`` goes into its sidecar); ``"on": false`` ends it (an active
    loop goes on recording into a new run). The reply names the folder started (``path``) and,
    for ``off``, the run just closed (``closed``)."""
    _only(req, "on", "label", "meta")
    if "on" not in req:
        raise RequestError("'record' needs 'on' (true or false)")
    on = _bool(req, "on")
    label = req.get("label")
    if label is not None and not isinstance(label, str):
        raise RequestError(f"'label' must be a string, got {type(label).__name__}")
    meta = req.get("meta")
    if meta is not None and not isinstance(meta, dict):
        raise RequestError(f"'meta' must be an object, got {type(meta).__name__}")
    previous = recorder.status()
    before = recorder.current_segment
    timeout = server.cfg.reply_timeout_s
    segment = recorder.request(on, label, meta, timeout_s=timeout)
    if segment is None:
        raise RequestError(f"the loop did not take the request within {timeout:g} s")
    reply: Reply = {"ok": True, "recording": segment > 0, "segment": segment, "path": None}
    if before and previous["recording"]:
        reply["closed"] = recorder.wait_run(before, closed=True, timeout_s=timeout)
    if segment:
        run = recorder.wait_run(segment, timeout_s=timeout)
        reply["path"] = run.get("path")
        if run.get("path") is None:
            return {"ok": False, "error": run.get("error") or "the run folder was not opened"}
    return reply


def verb_record_mark(recorder: Recorder, req: dict[str, Any]) -> Reply:
    """``{"verb": "record", "mark": "label", "meta": {...}}``: the requested run's rows from the
    tick the loop takes the mark at are the stretch ``label`` (its ``meta.json``'s
    ``stretches``), so one run folder holds an experiment's laws and the approaches between
    them. Refused unless a ``record on`` run is open."""
    _only(req, "mark", "meta")
    label = req["mark"]
    if not isinstance(label, str) or not label:
        raise RequestError(f"'mark' must be a non-empty string, got {label!r}")
    meta = req.get("meta")
    if meta is not None and not isinstance(meta, dict):
        raise RequestError(f"'meta' must be an object, got {type(meta).__name__}")
    stretch = recorder.mark(label, meta)
    if stretch is None:
        raise RequestError("'mark' needs a recording started by record on; none is open")
    run = recorder.wait_run(int(stretch["segment"]), timeout_s=0.0)
    return {"ok": True, "stretch": stretch, "path": run.get("path")}


def install_record(
    server: ApiServer, recorder: Recorder | None, off_reason: str | None = None
) -> None:
    """Add the ``record`` verb and ``status["recording"]`` to a server (None: disabled, for
    ``off_reason``), and ``status["soft_limits_mm"]``."""
    why = off_reason or "recorder.enabled: false"
    # Record requests take turns among themselves (the recorder takes one at a time).
    one_at_a_time = threading.Lock()

    def record(s: ApiServer, req: dict[str, Any]) -> Reply:
        with one_at_a_time:
            assert recorder is not None
            return verb_record(recorder, s, req)

    def handler(s: ApiServer, req: dict[str, Any]) -> Reply:
        if recorder is None:
            raise RequestError(f"recording is disabled in this daemon ({why})")
        if "mark" in req:  # asks the loop for its tick, in order with the commands: a command
            return Deferred(lambda: verb_record_mark(recorder, req), core=True)  # type: ignore[return-value]
        # It waits for the loop and for the run folder's files: in a thread of its own, so
        # neither the server's thread nor the command thread (other clients' commands) waits.
        return Deferred(lambda: record(s, req))  # type: ignore[return-value]

    server.verbs["record"] = handler
    server.status_extras["recording"] = (
        recorder.status
        if recorder is not None
        else lambda: {"enabled": False, "recording": False, "reason": why}
    )
    rig = server.port.rig
    # Where an experiment may start and go without being refused.
    server.status_extras["soft_limits_mm"] = lambda: [rig.soft_min_mm, rig.soft_max_mm]


DEFAULT_VERBS: dict[str, Handler] = {
    "status": verb_status,
    "switch": verb_switch,
    "setpoint": verb_setpoint,
    "move": verb_move,
    "sine": verb_sine,
    "multisine": verb_multisine,
    "relay": verb_relay,
    "stop": verb_stop,
    "reset": verb_reset,
    "reload": verb_reload,
    "shutdown": verb_shutdown,
    "sim": verb_sim,
}
