"""Supervision: the main thread's loop over the core (sd_notify, events, reload on SIGHUP), and
what the supervisor does when the core dies or stalls."""

from __future__ import annotations

import time
from queue import Empty
from typing import Any

from rigd.daemon.startup import DaemonParts, null_from_outside
from rigd.daemon.supervisor import CoreLink
from rigd.loop import codes, messages
from rigd.loop.codes import E_FAULT
from rigd.loop.messages import Event
from rigd.loop.rows import end_segment, null_row, open_segment
from rigd.loop.shm import END_CORE_DIED, END_CORE_STALLED, H_HEARTBEAT_NS, T_FAULT

# How often the STATUS= line is refreshed besides on every state change.
STATUS_EVERY_S = 5.0


_FAULT_KINDS = {
    v: k[2:].lower() for k, v in vars(codes).items() if k.startswith("F_") and type(v) is int
}


def fault_kind(code: int) -> str:
    """A fault code's stable name for metrics and logs (``limit``, ``stall``, ...)."""
    return _FAULT_KINDS.get(code, f"code{code}")


# Loop events logged as warnings (the rest are info, faults are errors).
_WARNINGS = frozenset(
    {"overrun", "degraded", "sink_error", "watchdog_error", "recording_error", "recording_degraded"}
    # The recorder deleted a run to stay under its cap, or the disk is full: never silent.
    | {"run_pruned", "prune_failed", "recording_disk_full"}
)


class Supervision(DaemonParts):
    """The supervisor's main loop and the core's death or stall: notify, the core's events
    logged, the valve nulled from outside and the run's record ended when the core is gone."""

    def _on_core_death(self) -> None:
        link = self.link
        assert link is not None
        code = link.exit_code
        if self._stopping_core:
            return  # we stopped it
        if link.stall is not None:
            self._on_stall(link)
            return
        if code == 0:
            # It stopped on a request of its own (a SIGTERM sent to the whole unit, a shutdown)
            # and nulled the valve itself: a clean stop for us too.
            self.log.info("core_stopped", exit_code=code, pid=link.pid)
            self._stop_requested = True
        else:
            done = null_from_outside(self.cfg, self.opts, link)
            self._loop_error = f"the core process died (exit {code})"
            self.log.error("core_died", exit_code=code, pid=link.pid, valve=done, by="supervisor")
            self._end_record(link, END_CORE_DIED, time.monotonic_ns())

    def _on_stall(self, link: CoreLink) -> None:
        """The watchdog killed the core: the valve to null by the supervisor's own path, the
        fault latched in the status block, the run's record ended with the null."""
        stall = link.stall
        assert stall is not None
        done = null_from_outside(self.cfg, self.opts, link)
        null_ns = time.monotonic_ns()
        after_ms = (null_ns - stall.last_tick_ns) / 1e6
        if link.enable is not None:
            # The simulated monostable had cut the valve's power once the pump's last pulse
            # was hold_ms old, if that came before the supervisor's null.
            pumped = link.ch.header[link.enable.pump]
            after_ms = min(after_ms, (pumped + link.enable.hold_ns - stall.last_tick_ns) / 1e6)
        link.latch_stall(self.cfg.rig.valve.null_v, max(0.0, after_ms))
        self._loop_error = f"core stalled: {stall.why}"
        self.log.error(
            "core_stalled",
            pid=link.pid,
            why=stall.why,
            last_tick_utc=stall.last_tick_utc,
            no_tick_ms=round(stall.no_tick_ms, 3),
            watchdog_ms=link.watchdog_s * 1e3,
            valve_null_after_ms=round(max(0.0, after_ms), 3),
            valve=done,
            by="supervisor",
        )
        self._end_record(link, END_CORE_STALLED, null_ns)

    def _end_record(self, link: CoreLink, reason: int, null_ns: int) -> None:
        """The core is gone in the middle of a run: the supervisor, the ring's producer now,
        ends it with the row of the null (at the time the null came, in the rig's time) and
        why."""
        if self.recorder is None:
            return
        ring = link.rows
        seg = open_segment(ring)
        if not seg:
            return
        beat = link.ch.header[H_HEARTBEAT_NS]
        scale = self.opts.time_scale if self.opts.sim else 1.0
        period = self.cfg.rig.period_s
        after_s = max(period, (null_ns - beat) / 1e9 * scale) if beat > 0 else period
        null_row(ring, seg, after_s, self.cfg.rig.valve.null_v)
        dropped = link.word("rec_dropped") if link.word("rec_segment") == seg else 0.0
        end_segment(ring, seg, reason, int(dropped) if dropped == dropped else 0)

    _stopping_core = False

    def _supervise(self) -> None:
        link = self.link
        port = self.port
        assert link is not None and port is not None
        stopping_sent = False
        next_status_s = time.monotonic() + STATUS_EVERY_S
        while True:
            self._log_core_events()
            self._log_pending()
            now = time.monotonic()
            health = port.core_health()
            if not self._ready_sent and link.word("ready") == 1.0:
                self._ready_sent = True
                self.notifier.ready(self.status_line())
            self._feed_watchdog(now, health)
            if now >= next_status_s:
                next_status_s = now + STATUS_EVERY_S
                self.notifier.status(self.status_line())
            if self._reload_pending:
                self._reload_pending = False
                self.reload(via="SIGHUP")  # logs what it did
            if self.api is not None and not self.api.serving and self._loop_error is None:
                # No socket: nobody could stop or see the rig; stop safely, exit 1 (restart).
                self._loop_error = "the control socket's thread stopped"
                self.log.error("api_stopped", message=self._loop_error)
                self._stop_requested = True
            if link.word("running") == 0.0 and not link.died.is_set():
                self._stop_requested = True  # a shutdown request: the core is finishing
            if self._stop_requested and not stopping_sent:
                stopping_sent = True
                self.notifier.stopping()
                self.log.info("stopping", reason=self._stop_signal or "shutdown request")
            # After a stall the supervisor stays: status and the log say what happened.
            if self._stop_requested or (link.died.is_set() and link.stall is None):
                break
            time.sleep(0.02)

    def _feed_watchdog(self, now: float, health: dict[str, Any]) -> None:
        """WATCHDOG=1 only while the core's tick counter advances: a stuck core starves it."""
        interval = self.notifier.watchdog_interval_s
        if not interval or now < self._next_feed_s:
            return
        tick = self.link.word("tick") if self.link else -1.0
        if tick != self._last_fed_tick and health["ticking"]:
            self._last_fed_tick = tick
            self._next_feed_s = now + interval
            if not self.notifier.watchdog():
                self.log.warning("watchdog_error", error=self.notifier.last_error)

    def _log_core_events(self) -> None:
        link = self.link
        if link is None:
            return
        evs = link.events()
        if not evs:
            return
        fault_text = None
        if any(code == E_FAULT for code, _, _ in evs):
            fault_text = link.read_status()[1][T_FAULT]
        for code, tick, values in evs:
            if code == E_FAULT:
                kind = fault_kind(int(values[0]))
                self.faults_by_kind[kind] = self.faults_by_kind.get(kind, 0) + 1
            fault = (
                messages.fault_text(
                    self.cfg.rig, int(values[0]), values[1], values[2], values[3], fault_text
                )
                if code == E_FAULT
                else None
            )
            self._on_event(messages.event(code, tick, values, self.cfg.rig, fault))

    def _log_pending(self) -> None:
        while True:
            try:
                self._on_event(self.events.get_nowait())
            except Empty:
                break

    def _on_event(self, event: Event) -> None:
        name, fields = event
        fields = fields or {}
        if name == "ready":
            self.log.info("ready", **fields)
        elif name == "fault":
            self.notifier.status(f"fault: {fields.get('reason')}")
            self.log.error("fault", **fields)
        elif name == "state":
            controller = self.port.controller_name if self.port else ""
            self.notifier.status(f"{fields.get('state')}, controller {controller}")
            self.log.info("state", **fields)
        elif name in _WARNINGS or (name == "switch_bump" and not fields.get("bumpless", True)):
            self.log.warning(name, **fields)
        else:
            self.log.info(name, **fields)

    def status_line(self) -> str:
        """For ``systemctl status``: read from the core's status words, no request needed."""
        if self.port is None:
            return "starting"
        st = self.port.status()
        if st["state"] == "fault":
            return f"fault: {st['fault']['reason'] if st['fault'] else ''}"
        pos = st["position_mm"]
        where = f"position {pos:.2f} mm" if pos is not None else "position unknown"
        if st["state"] == "active" and st["setpoint_mm"] is not None:
            where = f"setpoint {st['setpoint_mm']:.2f} mm, " + where
        return (
            f"{st['state']}, controller {st['controller']}, {where}, "
            f"overruns {st['timing']['overruns']}, ticks {st['tick']}"
        )
