"""Shutdown: how a run of the daemon ends, and its exit code."""

from __future__ import annotations

import signal
from typing import Any

from rigd.daemon.startup import DaemonParts, null_from_outside
from rigd.loop.shm import S


class Shutdown(DaemonParts):
    """The clean stop: the recorder told why, the core stopped and waited for, the socket closed,
    the run closed with every row on disk, the exit code."""

    def _close_reason(self) -> str:
        link = self.link
        if self._loop_error is not None:
            if link is not None and link.stall is not None:
                return "core stalled"
            return "core died" if link is not None and link.died.is_set() else "loop error"
        return (self._stop_signal or "shutdown").lower()

    def _shutdown(self, log: Any) -> None:
        link = self.link
        rec = self.recorder
        if rec is not None:  # the core's last run ends as it stops: say why before it does
            rec.closing(self._close_reason())
        if link is not None:
            self._stopping_core = True
            stopped_here = not link.died.is_set()
            if stopped_here:
                # A core already finishing (a shutdown request, its own SIGTERM) is waited for,
                # not signalled again.
                link.stop(signal_it=link.word("running") != 0.0)
            link.died.wait(5.0)
            if stopped_here and link.exit_code != 0:
                # It did not finish its own stop (killed after the timeout, or a signal it did
                # not handle): its last valve command may still be on the card.
                done = null_from_outside(self.cfg, self.opts, link)
                log.error("core_not_stopped_cleanly", exit_code=link.exit_code, valve=done)
            self._log_core_events()
        if self.api is not None:
            self.api.stop()
        if self.stream is not None:
            self.stream.close()
        # The core has stopped writing rows: close the run with why, every row on disk.
        if rec is not None and not rec.close(self._close_reason()):
            log.error("recorder", error="the recorder did not finish writing in time")
        self._log_pending()  # the last run closed
        if link is not None:
            link.close()

    def _exit(self, log: Any) -> int:
        link = self.link
        words = link.read_status()[0] if link is not None else None
        valve_v = words[S["valve_v"]] if words else None
        ticks = int(words[S["tick"]]) if words and words[S["tick"]] == words[S["tick"]] else 0
        core_code = link.exit_code if link is not None else None
        clean = (0, None, -signal.SIGTERM) if self._stopping_core else (0, None)
        if self._loop_error is None and core_code not in clean:
            self._loop_error = f"the core process exited with {core_code}"
        if self._loop_error is not None:
            log.error("stopped", reason="loop error", error=self._loop_error, valve_v=valve_v)
            return 1
        log.info(
            "stopped",
            reason=self._stop_signal or "shutdown request",
            valve_v=valve_v,
            null_v=self.cfg.rig.valve.null_v,
            ticks=ticks,
            overruns=int(words[S["overruns"]]) if words else 0,
        )
        return 0
