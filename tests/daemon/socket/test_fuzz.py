"""Fuzzing the control socket: random bytes, random JSON trees, random verbs and arguments over
a real Unix socket, against a server with a real loop ticking on the simulated rig. Every
request line gets exactly one reply line, the server stays up and the loop keeps ticking."""

from __future__ import annotations

import json
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rigd.client.connection import Client
from rigd.config.load import Config
from rigd.daemon.params import DaemonConfig
from rigd.daemon.verbs import install_record
from tests.daemon.socket.test_requests import Running

TickAfter = Callable[[Client, int], int]

# The watcher connection stays idle while the examples run, which on a loaded machine takes
# longer than the default request timeout (10 s): the idle timeout is not under test here.
DCFG = DaemonConfig(max_request_bytes=4096, reply_timeout_s=1.0, request_timeout_s=600.0)
# Every verb but shutdown (which would end the loop: asserted elsewhere), and some that are not.
VERBS = ["status", "switch", "setpoint", "move", "sine", "stop", "reset", "reload", "sim", "record"]
FIELDS = [
    "mm", "profile", "max_velocity_mm_s", "controller", "centre_mm", "amplitude_mm", "freq_hz",
    "cycles", "stats", "fault", "kpa", "on", "label", "meta", "id", "v", "verb",
]  # fmt: skip

scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
)
trees = st.recursive(
    scalars,
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4)
    ),
    max_leaves=20,
)
plausible = st.sampled_from(
    [
        0,
        1,
        50.0,
        100,
        150.5,
        -1,
        1e9,
        "pid",
        "tnpid+fss",
        "ramp",
        "min_jerk",
        "limit",
        "clear",
        "pressure",
        True,
        False,
        None,
        "",
        [],
        {},
    ]
)


@st.composite
def requests(draw: st.DrawFn) -> dict[str, Any]:
    req: dict[str, Any] = {"v": draw(st.sampled_from([1, 1, 1, 2, "1", None])), "verb": None}
    req["verb"] = draw(st.sampled_from([*VERBS, "launch", "", "STATUS"]) | st.text(max_size=8))
    for key in draw(st.lists(st.sampled_from(FIELDS), max_size=5, unique=True)):
        if key not in ("v", "verb"):
            req[key] = draw(plausible | trees)
    return req


def encode(doc: Any) -> bytes:
    """As JSON, NaN and huge numbers included, on one line."""
    return json.dumps(doc, allow_nan=True).encode()


lines = st.one_of(
    st.binary(max_size=300),
    trees.map(encode),
    requests().map(encode),
    st.sampled_from([b"[" * 3000, b"{" * 3000, b'{"a":' * 500, b"9" * 600, b"\xff\xfe\x00"]),
).map(lambda b: b.replace(b"\n", b" ")[: DCFG.max_request_bytes])


def test_fuzzed_lines_each_get_one_reply_and_the_loop_keeps_ticking(
    cfg: Config, tmp_path: Path, tick_after: TickAfter
) -> None:
    path = tmp_path / "s.sock"
    with Running(cfg, path, DCFG) as r, Client(path) as watcher:
        install_record(r.server, None, "fuzz test")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(30.0)
        sock.connect(str(path))
        reader = sock.makefile("rb")
        last = watcher.request("status")["status"]["tick"]
        marker = 0

        @settings(
            max_examples=300,
            deadline=None,
            database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
        )
        @given(batch=st.lists(lines, min_size=1, max_size=4))
        def one_batch(batch: list[bytes]) -> None:
            nonlocal marker
            marker += 1
            sock.sendall(b"".join(line + b"\n" for line in batch))
            # Then a marked status: every reply before it belongs to one line of the batch.
            sock.sendall(
                json.dumps({"v": 1, "verb": "status", "id": f"m{marker}"}).encode() + b"\n"
            )
            for line in batch:
                if not line.strip():
                    continue  # a blank line is no request and gets no reply
                reply = json.loads(reader.readline(), parse_constant=_no_constants)
                assert isinstance(reply, dict) and reply["v"] == 1, line
                assert reply.get("id") != f"m{marker}", ("a line got no reply", line)
                assert isinstance(reply["ok"], bool) and (reply["ok"] or reply["error"]), reply
            mark = json.loads(reader.readline())
            assert mark["id"] == f"m{marker}" and mark["ok"], mark

        one_batch()
        assert r.server.serving and r.thread.is_alive()
        tick_after(watcher, last)
        reader.close()
        sock.close()


def _no_constants(name: str) -> Any:
    raise AssertionError(f"a reply held the non-standard JSON constant {name}")
