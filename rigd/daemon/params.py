"""The ``daemon`` config section: the control socket, access, and the loop's policies
(:mod:`rigd.loop.params`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from hal.params import num
from rigd.loop.params import MoveDefaults, OverrunPolicy, RelayLimits, SwitchPolicy
from rigd.protocol import DEFAULT_SOCKET


@dataclass(frozen=True)
class DaemonConfig:
    """The ``daemon`` section of the config."""

    socket_path: Path = field(
        default=DEFAULT_SOCKET, metadata={"doc": "control socket (--socket overrides)"}
    )
    socket_group: str | None = field(
        default=None, metadata={"doc": "group owning the socket (mode 0660); null: the daemon's"}
    )
    allowed_uids: tuple[int, ...] = field(
        default=(), metadata={"doc": "peers allowed besides root and the daemon's own uid"}
    )
    allowed_gids: tuple[int, ...] = field(
        default=(), metadata={"doc": "peers whose primary or supplementary group is listed"}
    )
    max_request_bytes: int = num(4096, unit="bytes", ge=64, le=1 << 20)
    max_clients: int = num(
        16,
        ge=1,
        le=1024,
        doc="connections at once; root and the daemon's own uid may open one more",
    )
    max_clients_per_uid: int = num(
        8, ge=1, le=1024, doc="connections at once from one uid (root is not limited)"
    )
    request_timeout_s: float = num(
        10.0,
        unit="s",
        gt=0.0,
        doc="a connection that has not completed a request line this long after its last one "
        "(or its accept) is closed; blank lines do not count",
    )
    reply_timeout_s: float = num(
        2.0, unit="s", gt=0.0, doc="how long the socket side waits for the loop's answer"
    )
    watchdog_ms: float = num(
        20.0,
        unit="ms",
        gt=0.0,
        doc="the supervisor kills a core that has not completed a tick this long, writes the "
        "valve null itself and latches 'core stalled'",
    )
    max_commands_in_flight: int = num(
        4,
        ge=1,
        le=64,
        doc="commands one connection may have waiting for the loop; one more is answered with "
        "an error, not executed",
    )
    state_dir: Path = field(
        default=Path("/var/lib/rigd"), metadata={"doc": "where rigd keeps runs and state"}
    )
    metrics_port: int | None = num(
        None,
        ge=1,
        le=65535,
        doc="TCP port of `rigd exporter` (Prometheus metrics; --port overrides); null: off",
    )
    metrics_address: str = field(
        default="127.0.0.1",
        metadata={"doc": "address `rigd exporter` listens on (localhost only by default)"},
    )
    overrun: OverrunPolicy = field(default_factory=OverrunPolicy)
    move: MoveDefaults = field(default_factory=MoveDefaults)
    switch: SwitchPolicy = field(default_factory=SwitchPolicy)
    relay: RelayLimits = field(default_factory=RelayLimits)

    def validate(self) -> Iterator[tuple[str, str, str]]:
        for key, ids in (("allowed_uids", self.allowed_uids), ("allowed_gids", self.allowed_gids)):
            bad = [i for i in ids if i < 0]
            if bad:
                yield key, "a list of ids >= 0", repr(list(ids))
