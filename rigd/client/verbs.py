"""The client verbs in the standard library only: their bodies, and a dispatcher that serves them
before typer is imported.

``rigd status`` is run all day; importing typer, click and rich to parse ``--socket`` costs several
times what the request does. :func:`run` recognises a client verb whose arguments it fully
understands and runs the body here; anything else (``--help``, an unknown or repeated option, a
value out of range, a missing argument, shell completion, ``--format prometheus``) returns
``None`` and the typer app (``rigd.cli.daemon`` and ``rigd.cli.experiment``, whose verbs call the
same bodies) handles it, with its own help and errors. So both routes print the same and exit
with the same codes: this module never words a usage error of its own that typer words too.

Imports: the standard library, :mod:`rigd.client.connection` and :mod:`rigd.protocol` (tests hold it
so).
"""

from __future__ import annotations

import errno
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from rigd.client.connection import Client, DaemonUnreachableError
from rigd.protocol import MOVE_PROFILES, SIM_FAULTS, SOCKET_ENV, timer_slack_text
from rigd.protocol import socket_path as resolve_socket

# Exit codes, the same for every verb (rigd.cli.app re-exports them).
EXIT_OK = 0
EXIT_REFUSED = 1  # the daemon (or a check) said no
EXIT_USAGE = 2  # bad arguments or a bad config
EXIT_UNREACHABLE = 3  # the daemon is not there

# rigd.controllers.CONTROLLER_NAMES, spelt here because importing it takes the controllers'
# dataclasses; a test holds the two equal.
CONTROLLER_NAMES: tuple[str, ...] = ("pid", "pid+fss", "tnpid", "tnpid+fss")

STATUS_FORMATS = ("text", "json", "prometheus")
RELOAD_TIMEOUT_S = 60.0  # YAML and the stability checks, on a loaded rig PC
WATCH_RECONNECT_S = 1.0  # rigd watch --interval from which each line uses a new connection


# -- output, as typer.echo writes it ------------------------------------------------------------


def echo(text: str = "", err: bool = False) -> None:
    """``text`` and a newline, flushed (what ``typer.echo`` does with a str)."""
    stream = sys.stderr if err else sys.stdout
    stream.write(text + "\n")
    stream.flush()


def fail(message: str, code: int) -> NoReturn:
    echo(f"rigd: {message}", err=True)
    raise SystemExit(code)


def refuse(message: str) -> NoReturn:
    fail(" ".join(message.split()), EXIT_REFUSED)


def socket_path(path: Path | None) -> Path:
    """The control socket (:func:`rigd.protocol.socket_path`: --socket, $RIGD_SOCKET, the
    runtime directory)."""
    return resolve_socket(path)


def ask(
    path: Path | None, verb: str, refused_note: str = "", timeout_s: float = 5.0, **args: Any
) -> dict[str, Any]:
    """One request; exits 3 if the daemon is not reachable, 1 if it refuses (its message, then
    ``refused_note``)."""
    try:
        with Client(socket_path(path), timeout_s=timeout_s) as client:
            reply = client.request(verb, **args)
    except DaemonUnreachableError as exc:
        fail(str(exc), EXIT_UNREACHABLE)
    if not reply.get("ok"):
        refuse(str(reply.get("error", "refused")) + refused_note)
    return reply


def finite_or_exit(x: float, name: str) -> None:
    if not math.isfinite(x):
        fail(f"{name} must be a finite number, got {x:g}", EXIT_USAGE)


# -- what status and watch print ------------------------------------------------------------


def _num(x: Any, fmt: str = ".3f") -> str:
    """``x`` formatted, "-" for None; a value that rounds to zero prints without a sign."""
    if x is None:
        return "-"
    text = format(x, fmt)
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def _ms(x: Any) -> str:
    return "-" if x is None else f"{x * 1e3:.3f}"


def status_line(s: dict[str, Any]) -> str:
    """The one line ``watch`` prints."""
    t = s["timing"]
    state = s["state"]
    if state == "fault" and s.get("fault"):
        state = f"fault ({s['fault']['reason']})"
    return (
        f"{state} | {s['controller']} | setpoint {_num(s['setpoint_mm'])} mm"
        f" | position {_num(s['position_mm'])} mm | valve {_num(s['valve_v'])} V"
        f" | lateness p99 {_ms(t['lateness_s']['p99'])} ms | overruns {t['overruns']}"
        f" | tick {s['tick']}"
    )


def status_text(s: dict[str, Any]) -> str:
    t = s["timing"]
    lines = [
        f"state       {s['state']}" + (f" ({s['fault']['reason']})" if s.get("fault") else ""),
        f"controller  {s['controller']}",
        f"setpoint    {_num(s['setpoint_mm'])} mm"
        + (f" (moving to {_num(s['target_mm'])} mm)" if s.get("moving") else ""),
        f"position    {_num(s['position_mm'])} mm, velocity {_num(s['velocity_mm_s'], '.2f')} mm/s",
        f"valve       {_num(s['valve_v'])} V (null {_num(s['null_v'])} V), u {_num(s['u_v'])} V",
        f"backend     {s.get('backend')}, time scale {s.get('time_scale')}, pid {s.get('pid')}",
        f"ticks       {s['tick']}, overruns {t['overruns']} (missed {t['missed_periods']} periods)"
        + (f", late ticks {t['late_ticks']}" if t.get("late_ticks") else ""),
    ]
    if t.get("daq_warnings") is not None:
        lines[-1] += f", DAQmx warnings {t['daq_warnings']:g}"
    if s.get("critical"):
        lines.insert(1, f"CRITICAL    {s['critical']}")
    for w in s.get("warnings") or ():
        lines.insert(1, f"warning     {w}")
    fe = s.get("following_error")
    if fe and fe.get("limit_mm") is not None:
        lines.insert(
            4, f"following   error {_num(fe['error_mm'])} mm, limit {_num(fe['limit_mm'])} mm"
        )
    core = s.get("core")
    if core:
        health = "ticking" if core.get("ticking") else core.get("message", "not ticking")
        lines.append(f"core        pid {core.get('pid')}, {health}")
    for key in ("period_s", "lateness_s", "compute_s"):
        h = t[key]
        lines.append(
            f"{key[:-2]:<11} last {_ms(h['last'])} p50 {_ms(h['p50'])} p99 {_ms(h['p99'])}"
            f" max {_ms(h['max'])} ms"
        )
    rt = s.get("realtime")
    if rt:
        head = f"{rt['policy']} {rt['priority']}" if rt.get("priority") else rt["policy"]
        locked = "memory locked" if rt.get("memory_locked") else "memory not locked"
        locked += timer_slack_text(rt["policy"], rt.get("timer_slack_ns"))
        degraded = f"; degraded: {'; '.join(rt['degraded'])}" if rt.get("degraded") else ""
        lines.append(f"realtime    {head}, {locked}{degraded}")
    rec = s.get("recording")
    if rec:
        lines.append(f"recording   {recording_text(rec)}")
    if s.get("last_switch"):
        lines.append(f"last switch {switch_text(s['last_switch'])}")
    if s.get("last_fault"):
        lines.append(f"last fault  {s['last_fault']['reason']} (tick {s['last_fault']['tick']})")
    return "\n".join(lines)


def switch_text(sw: dict[str, Any]) -> str:
    """The last switch in words: the laws, the bump meter's verdict, the transfer's state."""
    head = f"{sw['from']} -> {sw['to']} at tick {sw['tick']}"
    if sw.get("complete"):
        head += ", bumpless" if sw.get("bumpless") else ", not bumpless"
    tr = sw.get("transfer")
    if not tr:
        return head
    return (
        f"{head}; transfer {tr['state']} (offset {_num(tr['offset_v'])} V, "
        f"{_num(tr['offset_left_v'])} V left), integral {_num(tr['integral_v'])} V "
        f"(from {_num(tr['integral_start_v'])} V)"
    )


def recording_text(rec: dict[str, Any]) -> str:
    """The recorder's part of ``status``: on or off, the run folder, rows, drops, any error."""
    if not rec.get("enabled", True):
        return f"disabled ({rec.get('reason') or 'recorder.enabled: false'})"
    if rec.get("recording"):
        head = f"on, {rec.get('path') or 'opening a run in ' + str(rec.get('state_dir'))}"
    else:
        head = f"off, last run {rec['path']}" if rec.get("path") else "off"
    counts = (
        f"{rec.get('rows_written', 0)} rows, {rec.get('rows_dropped', 0)} dropped, "
        f"{rec.get('rows_lost', 0)} lost"
    )
    if rec.get("rows_lost_total"):
        counts += f" ({rec['rows_lost_total']} since start)"
    held = ""
    if rec.get("max_total_mb") is not None:
        held = f"; runs hold {rec.get('total_mb', 0):g} of {rec['max_total_mb']:g} MB"
        if rec.get("pruned_runs"):
            held += f", {rec['pruned_runs']} pruned ({rec.get('pruned_mb', 0):g} MB)"
    full = f"; DISK FULL since {rec.get('disk_full_since')}" if rec.get("disk_full") else ""
    error = f"; ERROR: {rec['error']}" if rec.get("error") else ""
    return f"{head} ({counts}){held}{full}{error}"


# -- the verbs' bodies (the typer verbs of rigd.cli.daemon and rigd.cli.experiment call these) --


def status(as_json: bool, fmt: str, socket: Path | None) -> None:
    """``fmt`` "prometheus" is not served here (it needs rigd.daemon.metrics): the typer verb
    does."""
    if fmt not in STATUS_FORMATS:
        fail(f"unknown --format {fmt!r}; choose one of {', '.join(STATUS_FORMATS)}", EXIT_USAGE)
    s = ask(socket, "status")["status"]
    echo(json.dumps(s, indent=2) if as_json or fmt == "json" else status_text(s))


def switch(name: str, socket: Path | None) -> None:
    if name not in CONTROLLER_NAMES:
        fail(
            f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}",
            EXIT_USAGE,
        )
    r = ask(socket, "switch", controller=name)
    if r.get("changed"):
        echo(f"switched {r.get('previous')} -> {r['controller']}")
    else:
        echo(f"already running {r['controller']}")


def move(mm: float, profile: str | None, max_velocity: float | None, socket: Path | None) -> None:
    # Checked here with the option names (exit 2); the daemon checks again for other clients.
    finite_or_exit(mm, "MM")
    args: dict[str, Any] = {"mm": mm}
    if profile is not None:
        if profile not in MOVE_PROFILES:
            fail(
                f"unknown --profile {profile!r}; choose one of {', '.join(MOVE_PROFILES)}",
                EXIT_USAGE,
            )
        args["profile"] = profile
    if max_velocity is not None:
        if not (math.isfinite(max_velocity) and max_velocity > 0.0):
            fail(f"--max-velocity must be > 0 mm/s, got {max_velocity:g}", EXIT_USAGE)
        args["max_velocity_mm_s"] = max_velocity
    r = ask(socket, "move", **args)
    echo(
        f"moving {r['from_mm']:.3f} -> {r['to_mm']:.3f} mm ({r['profile']}, "
        f"{r['duration_s']:.2f} s)"
    )


def setpoint(mm: float, socket: Path | None) -> None:
    finite_or_exit(mm, "MM")
    r = ask(socket, "setpoint", mm=mm)
    echo(f"setpoint {r['setpoint_mm']:.3f} mm ({r['state']})")


def acknowledge(verb: str, done: str, socket: Path | None) -> None:
    """Ask ``verb`` (``stop``, ``shutdown``) and print the daemon's message, else ``done`` and
    the state."""
    r = ask(socket, verb)
    echo(r.get("message") or f"{done}" + (f" ({r['state']})" if "state" in r else ""))


def reset(stats: bool, socket: Path | None, off_limit: bool = False) -> None:
    # The daemon resets the statistics before it looks at the fault, so also when it says no.
    done = "; timing statistics reset" if stats else ""
    args = {"stats": stats, **({"off_limit": True} if off_limit else {})}
    r = ask(socket, "reset", refused_note=done, **args)
    head = f"fault cleared ({r['cleared']})" if r.get("cleared") else r.get("message", "ok")
    jog = r.get("off_limit")
    if jog:
        head += (
            f"; jogging off the limit switch from {jog['from_mm']:.2f} to {jog['to_mm']:.2f} mm "
            f"at {jog['velocity_mm_s']:g} mm/s"
        )
    echo(f"{head}{done}; state {r['state']}")


def reload(socket: Path | None) -> None:
    r = ask(socket, "reload", timeout_s=RELOAD_TIMEOUT_S)
    extra = (
        f"; restart needed for {', '.join(r['restart_needed'])}: the config on disk "
        f"({str(r.get('on_disk_digest'))[:12]}) takes effect whole at the next start"
        if r.get("restart_needed")
        else ""
    )
    checks = f"; stability checks {r['checks']}" if r.get("checks") else ""
    echo(f"reloaded (config {str(r.get('digest'))[:12]} running){extra}{checks}")


def sim_fault(fault: str, kpa: float | None, socket: Path | None) -> None:
    if fault not in SIM_FAULTS:
        fail(f"unknown fault {fault!r}; choose one of {', '.join(SIM_FAULTS)}", EXIT_USAGE)
    args: dict[str, Any] = {"fault": fault}
    if fault == "pressure":
        if kpa is None:
            fail("sim-fault pressure needs --kpa (the forced reading, kPa gauge)", EXIT_USAGE)
        finite_or_exit(kpa, "--kpa")
        args["kpa"] = kpa
    elif kpa is not None:
        fail(f"--kpa is for 'sim-fault pressure' only, not {fault!r}", EXIT_USAGE)
    r = ask(socket, "sim", **args)
    echo(f"sim fault {r['fault']}")


def watch(interval: float, count: int, as_json: bool, socket: Path | None) -> NoReturn:
    tty = sys.stdout.isatty() and not as_json
    n = 0
    try:
        with Client(socket_path(socket)) as client:
            while True:
                r = client.request("status")
                if not r.get("ok"):
                    refuse(str(r.get("error")))
                line = (
                    json.dumps(r["status"], separators=(",", ":"))
                    if as_json
                    else status_line(r["status"])
                )
                if tty:
                    sys.stdout.write("\r\x1b[2K" + line)
                    sys.stdout.flush()
                else:
                    echo(line)
                n += 1
                if count and n >= count:
                    break
                if interval >= WATCH_RECONNECT_S:
                    # The daemon closes a connection silent for daemon.request_timeout_s (10 s
                    # by default): a slow watch asks on a fresh one each time.
                    client.close()
                time.sleep(interval)
    except DaemonUnreachableError as exc:
        if tty:
            echo("")
        fail(str(exc), EXIT_UNREACHABLE)
    except KeyboardInterrupt:
        pass
    if tty:
        echo("")
    raise SystemExit(EXIT_OK)


def record(what: str, label: str | None, as_json: bool, socket: Path | None) -> None:
    if what not in ("on", "off"):
        fail(f"rigd record takes on or off, got {what!r}", EXIT_USAGE)
    args: dict[str, Any] = {"on": what == "on"}
    if label is not None:
        args["label"] = label
    r = ask(socket, "record", **args)
    if as_json:
        rec = ask(socket, "status").get("status", {}).get("recording") or {}
        doc = {k: r.get(k) for k in ("recording", "segment", "path", "closed")}
        echo(json.dumps({**doc, "recorder": rec}, indent=2))
        return
    closed = r.get("closed")
    if closed and closed.get("path"):
        echo(
            f"closed {closed['path']}: {closed['rows_written']} rows, "
            f"{closed['rows_dropped']} dropped, {closed.get('rows_lost', 0)} lost "
            f"({closed.get('end_reason')})"
        )
        if closed.get("error"):
            echo(f"ERROR: {closed['error']}")
    if r.get("path"):
        echo(f"recording into {r['path']}")
    elif not closed:
        echo("not recording")
    # The recorder as it stands now: a failing disk shows here at once, not after the run.
    rec = ask(socket, "status").get("status", {}).get("recording") or {}
    if rec.get("error") or rec.get("disk_full"):
        echo(
            f"recorder: {rec.get('rows_written', 0)} rows written, {rec.get('rows_lost', 0)} "
            f"lost ({rec.get('rows_lost_total', 0)} since start)"
            + (f"; DISK FULL since {rec.get('disk_full_since')}" if rec.get("disk_full") else "")
            + f"; ERROR: {rec.get('error')}"
        )


# -- the dispatcher ---------------------------------------------------------------------------

# Option kinds, as typer declares them: a flag, or a value converted as click converts it.
_FLAG, _STR, _FLOAT, _INT, _PATH = "flag", "str", "float", "int", "path"
_SOCKET = {"--socket": ("socket", _PATH), "-s": ("socket", _PATH)}

# verb -> (positional arguments (name, kind), options {spelling: (name, kind)}, the lower bounds
# typer checks, the defaults).
_VerbSpec = tuple[
    tuple[tuple[str, str], ...], dict[str, tuple[str, str]], dict[str, float], dict[str, Any]
]
_VERBS: dict[str, _VerbSpec] = {
    "status": (
        (),
        {"--json": ("as_json", _FLAG), "--format": ("fmt", _STR), **_SOCKET},
        {},
        {"as_json": False, "fmt": "text"},
    ),
    "switch": ((("name", _STR),), dict(_SOCKET), {}, {}),
    "move": (
        (("mm", _FLOAT),),
        {"--profile": ("profile", _STR), "--max-velocity": ("max_velocity", _FLOAT), **_SOCKET},
        {},
        {"profile": None, "max_velocity": None},
    ),
    "setpoint": ((("mm", _FLOAT),), dict(_SOCKET), {}, {}),
    "stop": ((), dict(_SOCKET), {}, {}),
    "reset": (
        (),
        {"--stats": ("stats", _FLAG), "--off-limit": ("off_limit", _FLAG), **_SOCKET},
        {},
        {"stats": False, "off_limit": False},
    ),
    "reload": ((), dict(_SOCKET), {}, {}),
    "shutdown": ((), dict(_SOCKET), {}, {}),
    "sim-fault": ((("fault", _STR),), {"--kpa": ("kpa", _FLOAT), **_SOCKET}, {}, {"kpa": None}),
    "watch": (
        (),
        {
            "--interval": ("interval", _FLOAT),
            "--count": ("count", _INT),
            "--json": ("as_json", _FLAG),
            **_SOCKET,
        },
        {"interval": 0.01, "count": 0},
        {"interval": 0.5, "count": 0, "as_json": False},
    ),
    "record": (
        (("what", _STR),),
        {"--label": ("label", _STR), "--json": ("as_json", _FLAG), **_SOCKET},
        {},
        {"label": None, "as_json": False},
    ),
}


class _ForTyper(Exception):
    """The arguments are for typer to handle (help, an error it words, anything unusual)."""


def _convert(kind: str, text: str) -> Any:
    # click's FLOAT and INT are float() and int(); a failure is typer's error to word.
    try:
        if kind == _FLOAT:
            return float(text)
        if kind == _INT:
            return int(text)
    except ValueError:
        raise _ForTyper from None
    return Path(text) if kind == _PATH else text


def parse(argv: list[str]) -> tuple[str, dict[str, Any]] | None:
    """``(verb, keyword arguments)`` for a client verb whose arguments are all plainly good;
    ``None`` for anything typer should see."""
    if not argv or argv[0] not in _VERBS:
        return None
    if any(k.startswith("_") and k.endswith("_COMPLETE") for k in os.environ):
        return None  # shell completion
    verb, rest = argv[0], argv[1:]
    positional, options, minimum, defaults = _VERBS[verb]
    given: dict[str, Any] = {}
    values: list[str] = []
    try:
        i = 0
        while i < len(rest):
            arg = rest[i]
            i += 1
            if arg.startswith("-") and len(arg) > 1:
                spelling, eq, attached = (
                    arg.partition("=") if arg.startswith("--") else (arg, "", "")
                )
                if spelling not in options:
                    raise _ForTyper  # --help, --, -5, -sPATH, a typo: typer's to answer
                name, kind = options[spelling]
                if name in given:
                    raise _ForTyper  # repeated
                if kind == _FLAG:
                    if eq:
                        raise _ForTyper
                    given[name] = True
                    continue
                if eq:
                    text = attached
                elif i < len(rest) and not rest[i].startswith("-"):
                    text = rest[i]
                    i += 1
                else:
                    raise _ForTyper  # no value, or one that looks like an option
                given[name] = _convert(kind, text)
            else:
                values.append(arg)
        if len(values) != len(positional):
            raise _ForTyper
        for (name, kind), text in zip(positional, values, strict=True):
            given[name] = _convert(kind, text)
        for name, low in minimum.items():
            if name in given and not given[name] >= low:
                raise _ForTyper  # typer refuses NaN there too
    except _ForTyper:
        return None
    if "socket" not in given:  # as typer's envvar gives it
        env = os.environ.get(SOCKET_ENV)
        given["socket"] = Path(env) if env else None
    return verb, {**defaults, **given}


def run(argv: list[str]) -> int | None:
    """Serve ``argv`` if it is a client verb this module handles: its exit code. ``None``: hand
    it to the typer app."""
    if argv == ["--version"]:
        from rigd import __version__

        echo(f"rigd {__version__} (python {sys.version.split()[0]})")
        return EXIT_OK
    parsed = parse(argv)
    if parsed is None:
        return None
    verb, kw = parsed
    if verb == "status" and kw["fmt"] == "prometheus":
        return None
    bodies: dict[str, Callable[..., None]] = {
        "status": status,
        "switch": switch,
        "move": move,
        "setpoint": setpoint,
        "stop": lambda socket: acknowledge("stop", "stopped", socket),
        "reset": reset,
        "reload": reload,
        "shutdown": lambda socket: acknowledge("shutdown", "shutting down", socket),
        "sim-fault": sim_fault,
        "watch": watch,
        "record": record,
    }
    try:
        bodies[verb](**kw)  # its own exit (fail, watch's end) raises SystemExit through here
    except KeyboardInterrupt:
        return 130  # as typer's main
    except BrokenPipeError:
        # As click: the reader went away; say nothing more (not even at exit's flush).
        sys.stdout = _QuietOnBrokenPipe(sys.stdout)
        sys.stderr = _QuietOnBrokenPipe(sys.stderr)
        return EXIT_REFUSED
    return EXIT_OK


# -- help, remembered -------------------------------------------------------------------------

# What typer's help is rendered from besides the code: everything in the environment except what
# changes from one shell command to the next.
_VOLATILE_ENV = ("_", "OLDPWD", "PWD", "SHLVL")
HELP_CACHE_ENTRIES = 64


def is_help(argv: list[str]) -> bool:
    """``rigd``, ``rigd --help`` or ``rigd WORD... --help``: a request for a help page."""
    if not argv:
        return True
    *words, last = argv
    return last == "--help" and len(words) <= 2 and not any(w.startswith("-") for w in words)


def _code_stamp() -> list[tuple[str, int, int]]:
    """(file, mtime, size) of the code the help comes from: rigd's and hal's modules, and the
    typer and rich that render it. A changed or upgraded file gives a new stamp."""
    import rigd

    root = os.path.dirname(os.path.dirname(os.path.abspath(rigd.__file__)))
    stamp: list[tuple[str, int, int]] = []
    dirs = [os.path.join(root, "rigd"), os.path.join(root, "hal")]
    while dirs:
        with os.scandir(dirs.pop()) as it:
            for entry in it:
                if entry.is_dir() and entry.name != "__pycache__":
                    dirs.append(entry.path)
                elif entry.name.endswith(".py"):
                    st = entry.stat()
                    stamp.append((entry.path, st.st_mtime_ns, st.st_size))
    for package in ("typer", "rich", "click"):
        for place in sys.path:
            init = os.path.join(place or ".", package, "__init__.py")
            if os.path.isfile(init):
                st = os.stat(init)
                stamp.append((init, st.st_mtime_ns, st.st_size))
                break
    return sorted(stamp)


def help_cache_path(argv: list[str]) -> str | None:
    """Where the help page for ``argv`` in this environment, terminal and code is kept (under
    $XDG_CACHE_HOME/rigd, else ~/.cache/rigd); None where there is no such folder to use."""
    import hashlib

    base = os.environ.get("XDG_CACHE_HOME") or (
        os.path.join(os.environ["HOME"], ".cache") if os.environ.get("HOME") else ""
    )
    if not base:
        return None
    ttys = [s.isatty() for s in (sys.stdin, sys.stdout, sys.stderr) if s is not None]
    try:
        size = tuple(os.get_terminal_size(sys.stdout.fileno())) if sys.stdout.isatty() else ()
    except (OSError, ValueError):
        size = ()
    env = sorted((k, v) for k, v in os.environ.items() if k not in _VOLATILE_ENV)
    try:
        stamp = _code_stamp()
    except OSError:  # the code is not in plain folders (a zip): nothing to key a page on
        return None
    key = repr((argv, sys.argv[0], sys.executable, sys.version, ttys, size, env, stamp)).encode(
        "utf-8", "surrogateescape"
    )
    return os.path.join(base, "rigd", f"help-{hashlib.sha256(key).hexdigest()[:32]}.json")


def cached_help(path: str) -> int | None:
    """Print the help page kept at ``path``: its exit code; None if there is none."""
    try:
        with open(path, encoding="utf-8") as f:
            page = json.load(f)
        code, out, err = int(page["code"]), str(page["stdout"]), str(page["stderr"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    sys.stdout.write(out)
    sys.stdout.flush()
    if err:
        sys.stderr.write(err)
        sys.stderr.flush()
    return code


def keep_help(path: str, code: int, out: str, err: str) -> None:
    """Keep a help page typer printed (best effort: a cache that cannot be written is skipped),
    and no more than HELP_CACHE_ENTRIES of them."""
    import tempfile

    folder = os.path.dirname(path)
    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".help-")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump({"code": code, "stdout": out, "stderr": err}, f)
        os.replace(tmp, path)
        pages = sorted(
            (e.stat().st_mtime_ns, e.path) for e in os.scandir(folder) if e.name.startswith("help-")
        )
        for _, old in pages[:-HELP_CACHE_ENTRIES]:
            os.unlink(old)
    except OSError:
        pass


class Tee:
    """A text stream that passes everything to ``wrapped`` and keeps a copy (isatty, fileno and
    the rest are the wrapped stream's, so typer renders as it would for the real one)."""

    def __init__(self, wrapped: Any) -> None:
        self.wrapped = wrapped
        self.parts: list[str] = []

    def write(self, text: str) -> int:
        n = int(self.wrapped.write(text))  # first: click probes with bytes, which raise here
        self.parts.append(text)
        return n

    @property
    def buffer(self) -> Any:
        """The binary layer (click writes bytes there): also copied."""
        return _TeeBuffer(self)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.wrapped, name)


class _TeeBuffer:
    def __init__(self, tee: Tee) -> None:
        self._tee = tee
        self._wrapped = tee.wrapped.buffer

    def write(self, data: bytes) -> int:
        encoding = getattr(self._tee.wrapped, "encoding", None) or "utf-8"
        n = int(self._wrapped.write(data))
        self._tee.parts.append(bytes(data).decode(encoding, "surrogateescape"))
        return n

    def __getattr__(self, name: str) -> Any:
        return getattr(self._wrapped, name)


class _QuietOnBrokenPipe:
    """A stream whose flush ignores a broken pipe (click's PacifyFlushWrapper)."""

    def __init__(self, wrapped: Any) -> None:
        self._wrapped = wrapped

    def flush(self) -> None:
        try:
            self._wrapped.flush()
        except OSError as exc:
            if exc.errno != errno.EPIPE:
                raise

    def __getattr__(self, name: str) -> Any:
        return getattr(self._wrapped, name)
