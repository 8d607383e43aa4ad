"""Reload: what a running daemon takes from a changed config, and what waits for a restart."""

from __future__ import annotations

import dataclasses
from typing import Any

from rigd.analysis.stability import analyse, summary, verdicts
from rigd.config.load import Config, ConfigError, load_config
from rigd.controllers import build_controllers
from rigd.daemon.startup import DaemonParts
from rigd.daemon.supervisor import install_blob
from rigd.loop.messages import refused

# The sections a reload installs in the running loop; a change anywhere else needs a restart.
RELOADED_SECTIONS = ("controllers", "friction", "compensator")


def changed_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two configs (or sections of them)."""
    if dataclasses.is_dataclass(old) and type(old) is type(new):
        out: list[str] = []
        for f in dataclasses.fields(old):
            if f.compare:
                name = f"{prefix}.{f.name}" if prefix else f.name
                out += changed_keys(getattr(old, f.name), getattr(new, f.name), name)
        return out
    return [] if old == new else [prefix]


def restart_keys(running: Config, on_disk: Config) -> list[str]:
    """The keys of ``on_disk`` that differ from the running config outside the sections a
    reload installs: they take effect at the next start only."""
    return [k for k in changed_keys(running, on_disk) if k.split(".")[0] not in RELOADED_SECTIONS]


class Reloading(DaemonParts):
    """Reload (the socket's thread or the main thread; never the core): the gains re-read and
    handed to the core at a tick boundary; an invalid config changes nothing."""

    def reload(self, via: str = "socket") -> dict[str, Any]:
        """Re-read gains from the config; an invalid config changes nothing. Logged once,
        whichever way it came (``via``: the socket's ``reload`` verb or SIGHUP)."""
        reply = self._reload()
        if reply.get("ok"):
            self.log.info(
                "reloaded", via=via, digest=reply["digest"], restart_needed=reply["restart_needed"]
            )
        else:
            detail = {k: reply[k] for k in ("issues", "checks") if k in reply}
            self.log.warning("reload_refused", via=via, error=reply.get("error"), **detail)
        return reply

    def _reload(self) -> dict[str, Any]:
        with self._reload_lock:
            try:
                new = load_config(self.opts.config_path)
            except ConfigError as exc:
                issues = [str(i) for i in exc.issues]
                n = len(issues)
                return {
                    **refused(
                        f"config has {n} error{'s' if n != 1 else ''}, nothing changed: "
                        + "; ".join(issues)
                    ),
                    "issues": issues,
                }
            vs = verdicts(analyse(new, gains_for=self.plant_kind))
            checks = {"summary": summary(vs), "verdicts": [v.as_dict() for v in vs]}
            problems = [v.text() for v in vs if v.status == "fail"]
            if problems and not self.opts.force:
                return {
                    **refused(
                        f"stability checks failed, nothing changed (rigd check stability): "
                        f"{checks['summary']}: " + "; ".join(problems)
                    ),
                    "checks": problems,
                    "verdicts": checks["verdicts"],
                }
            gains = new.controllers_for(self.plant_kind)
            try:
                comp = new.compensator_friction(self.plant_kind)
                controllers = build_controllers(gains, comp, self.cfg.rig.position.mm_per_v)
            except (ValueError, TypeError) as exc:
                return refused(f"cannot build the controllers, nothing changed: {exc}")
            assert self.port is not None
            reply = self.port.ask(
                "install",
                {"blob": install_blob(gains, comp)},
                self.cfg.daemon.reply_timeout_s,
            )
            if reply is None:
                return refused("the loop did not take the new gains in time; nothing changed")
            if not reply.get("ok"):
                return reply
            self._controllers = controllers  # the gains status shows: the ones now running
            restart = restart_keys(self.cfg, new)
            # The digest names the files the whole running config was read from: with keys
            # left for a restart that stays the running one, and status shows the on-disk one.
            self._config_pending = (
                {"digest": new.digest, "restart_needed": restart} if restart else None
            )
            self.cfg = dataclasses.replace(
                self.cfg,
                controllers=new.controllers,
                friction=new.friction,
                compensator=new.compensator,
                digest=self.cfg.digest if restart else new.digest,
            )
            return {
                "ok": True,
                "digest": self.cfg.digest,
                "on_disk_digest": new.digest,
                "restart_needed": restart,
                "checks": checks["summary"],
                "verdicts": checks["verdicts"],
            }
