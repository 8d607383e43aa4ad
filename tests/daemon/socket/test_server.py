"""The control socket's server under bad input and greedy clients: every line answered, the
server alive, the loop ticking; connection limits per uid, the reserved slot, request timeouts."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, get_args

import pytest
from typer.testing import CliRunner

import rigd.daemon.server
from rigd.cli import app
from rigd.client.connection import Client, DaemonUnreachableError
from rigd.config.load import Config
from rigd.daemon.params import DaemonConfig
from rigd.daemon.port import LoopPort
from rigd.daemon.server import MAX_DEPTH, ApiServer, admission_refusal, parse_request
from rigd.daemon.verbs import RequestError
from rigd.loop.codes import MOVE_PROFILES as LOOP_MOVE_PROFILES
from rigd.loop.params import MoveProfileName
from rigd.protocol import MOVE_PROFILES
from tests.daemon.socket.test_requests import Running, tick
from tests.loop.test_loop import make_loop

TickAfter = Callable[[Client, int], int]

OTHER = 5001  # uids of ordinary operators, let in by allowed_uids
ANOTHER = 5002
THIRD = 5003


def status_line(**extra: Any) -> bytes:
    return json.dumps({"v": 1, "verb": "status", **extra}).encode()


# -- lines that do not parse ---------------------------------------------------------------

PARSE_FAILURES: list[tuple[str, bytes, str]] = [
    ("deep arrays", b"[" * 2000, f"nested deeper than {MAX_DEPTH} levels"),
    ("deep objects", b'{"a":' * 40 + b"1" + b"}" * 40, f"nested deeper than {MAX_DEPTH} levels"),
    (
        "deep inside a request",
        b'{"v": 1, "verb": "record", "on": true, "meta": ' + b"[" * 100 + b"]" * 100 + b"}",
        "nested deeper than",
    ),
    (
        "400-digit integer",
        b'{"v": 1, "verb": "setpoint", "mm": 1' + b"0" * 399 + b"}",
        "integer of 400 digits is outside the float range",
    ),
    ("4000-digit integer", b"9" * 1000, "integer of 1000 digits is outside the float range"),
    ("float overflow", b'{"v": 1, "verb": "setpoint", "mm": -1e400}', "outside the float range"),
    ("NaN", b'{"v": 1, "verb": "setpoint", "mm": NaN}', "NaN is not a JSON number"),
    ("Infinity", b'{"v": 1, "verb": "move", "mm": Infinity}', "Infinity is not a JSON number"),
    ("-Infinity", b'{"v": 1, "verb": "move", "mm": -Infinity}', "-Infinity is not a JSON number"),
    ("invalid UTF-8", b'{"v": 1, "verb": "st\xffatus"}', "not valid UTF-8 (invalid start byte"),
    ("truncated UTF-8", b'{"v": 1, "verb": "\xc3"}', "not valid UTF-8"),
    ("UTF-16 with BOM", '{"v": 1, "verb": "status"}'.encode("utf-16"), "UTF-16 byte-order mark"),
    ("UTF-16 without BOM", '{"v": 1}'.encode("utf-16-be"), "NUL bytes (UTF-16 or UTF-32"),
    ("UTF-32 with BOM", '{"v": 1}'.encode("utf-32"), "UTF-32 byte-order mark"),
    ("UTF-32 without BOM", '{"v": 1}'.encode("utf-32-le"), "NUL bytes (UTF-16 or UTF-32"),
    ("UTF-8 BOM", b"\xef\xbb\xbf" + status_line(), "UTF-8 byte-order mark"),
    ("bad JSON", b'{"v": 1,, "verb": "status"}', "bad JSON: Expecting property name"),
]


@pytest.mark.parametrize(("line", "message"), [c[1:] for c in PARSE_FAILURES],
                         ids=[c[0] for c in PARSE_FAILURES])  # fmt: skip
def test_each_parse_failure_names_its_problem(line: bytes, message: str) -> None:
    with pytest.raises(RequestError) as info:
        parse_request(line)
    assert message in str(info.value)


def test_numbers_that_fit_and_brackets_in_strings_parse() -> None:
    big = 2**53
    assert parse_request(b'{"mm": 1.7e308, "n": %d}' % big) == {"mm": 1.7e308, "n": big}
    text = "[{" * 200
    assert parse_request(json.dumps({"id": text}).encode()) == {"id": text}
    escaped = json.dumps({"id": '"[' * 50}).encode()  # escaped quotes do not end the string
    assert parse_request(escaped) == {"id": '"[' * 50}
    nested = b"[" * MAX_DEPTH + b"]" * MAX_DEPTH
    assert parse_request(nested) is not None


def offline_server(cfg: Config, tmp_path: Path) -> ApiServer:
    """A server not serving, on a loop not ticking: for handle_line alone."""
    return ApiServer(LoopPort(make_loop(cfg), 0.05), DaemonConfig(), tmp_path / "s.sock")


def test_a_recursion_error_from_the_parser_is_answered(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # With the nesting scan out of the way, the JSON parser itself overflows the stack.
    monkeypatch.setattr(rigd.daemon.server, "MAX_DEPTH", 1_000_000)
    reply = offline_server(cfg, tmp_path).handle_line(b"[" * 100_000)
    assert reply["ok"] is False and "nested deeper than" in reply["error"]


def test_an_integer_beyond_2_53_is_refused_where_a_float_is_expected(
    cfg: Config, tmp_path: Path
) -> None:
    server = offline_server(cfg, tmp_path)
    line = b'{"v": 1, "verb": "move", "mm": 50, "max_velocity_mm_s": %d}' % (2**53 + 1)
    reply = server.handle_line(line)
    assert "'max_velocity_mm_s' is an integer beyond 2**53" in reply["error"]
    # An id may be any integer JSON carries; it is echoed.
    reply = server.handle_line(b'{"v": 1, "verb": "nope", "id": %d}' % (2**60))
    assert reply["id"] == 2**60 and "unknown verb" in reply["error"]


def test_handler_bugs_and_unencodable_replies_are_answered(cfg: Config, tmp_path: Path) -> None:
    server = offline_server(cfg, tmp_path)

    class Odd(BaseException):
        pass

    def raises_base(s: ApiServer, req: dict[str, Any]) -> dict[str, Any]:
        raise Odd("not an Exception")

    circular: dict[str, Any] = {"ok": True}
    circular["self"] = circular
    server.verbs["odd"] = raises_base
    server.verbs["circular"] = lambda s, req: circular
    server.verbs["inf"] = lambda s, req: {"ok": True, "x": float("inf"), "t": (1, 2)}
    server.verbs["list"] = lambda s, req: ["not", "a", "dict"]  # type: ignore[arg-type,return-value]
    r = server.handle_line(b'{"v": 1, "verb": "odd", "id": "a"}')
    assert r["id"] == "a" and "internal error: Odd('not an Exception')" in r["error"]
    r = server.handle_line(b'{"v": 1, "verb": "list"}')
    assert "internal error: TypeError" in r["error"]
    encoded = server.encode(server.handle_line(b'{"v": 1, "verb": "circular", "id": 7}'))
    r = json.loads(encoded)
    assert r["id"] == 7 and "the reply could not be encoded" in r["error"]
    r = json.loads(server.encode(server.handle_line(b'{"v": 1, "verb": "inf"}')))
    assert r == {"v": 1, "ok": True, "x": None, "t": [1, 2]}
    assert server.internal_errors == 3 and "RecursionError" in str(server.last_internal_error)
    with pytest.raises(KeyboardInterrupt):  # ^C still ends the process
        server.verbs["ki"] = lambda s, req: (_ for _ in ()).throw(KeyboardInterrupt())
        server.handle_line(b'{"v": 1, "verb": "ki"}')


def test_every_parse_failure_is_answered_over_the_socket_and_the_server_goes_on(
    cfg: Config, tmp_path: Path, tick_after: TickAfter
) -> None:
    path = tmp_path / "s.sock"
    with Running(cfg, path, DaemonConfig()) as r, Client(path) as c, Client(path) as watcher:
        last = tick(watcher)
        for name, line, message in PARSE_FAILURES:
            reply = c.send_raw(line.replace(b"\n", b" "))
            assert reply["ok"] is False and message in reply["error"], name
        assert r.server.serving and r.server.internal_errors == 0
        assert c.request("status")["ok"]
        tick_after(watcher, last)


def test_a_broken_connection_ends_alone(cfg: Config, tmp_path: Path, tick_after: TickAfter) -> None:
    path = tmp_path / "s.sock"
    with Running(cfg, path, DaemonConfig()) as r:
        handle = r.server.handle_request
        calls = []

        def broken_once(parsed: Any, defer: bool = False) -> Any:
            calls.append(parsed)
            if len(calls) == 1:
                raise MemoryError("in the middle of a connection")
            return handle(parsed, defer)

        r.server.handle_request = broken_once  # type: ignore[method-assign]
        with Client(path) as c, pytest.raises(DaemonUnreachableError, match="closed"):
            c.request("status")
        with Client(path) as c:
            tick_after(c, tick(c))
        assert r.server.serving and r.server.internal_errors == 1
        assert "MemoryError" in str(r.server.counters()["last_internal_error"])


def test_the_move_profiles_are_one_list() -> None:
    assert MOVE_PROFILES == get_args(MoveProfileName) == LOOP_MOVE_PROFILES


# -- fair clients ----------------------------------------------------------------------------


class FakeCredentials:
    """Hands the next accepted connections these uids (then the test process's own)."""

    def __init__(self) -> None:
        self.uids: list[int] = []

    def __call__(self, sock: socket.socket) -> tuple[int, int, int]:
        uid = self.uids.pop(0) if self.uids else os.getuid()
        return (os.getpid(), uid, 99999)


@pytest.fixture
def creds(monkeypatch: pytest.MonkeyPatch) -> FakeCredentials:
    fake = FakeCredentials()
    monkeypatch.setattr(rigd.daemon.server, "peer_credentials", fake)
    return fake


FAIR = DaemonConfig(
    allowed_uids=(OTHER, ANOTHER, THIRD), max_clients=4, max_clients_per_uid=2, reply_timeout_s=1.0
)


@pytest.fixture
def fair(cfg: Config, tmp_path: Path) -> Iterator[Running]:
    with Running(cfg, tmp_path / "s.sock", FAIR) as r:
        yield r


def connect(path: Path, creds: FakeCredentials, uid: int) -> Client:
    """A connection as ``uid``, admitted or not (its first request tells)."""
    creds.uids.append(uid)
    c = Client(path)
    c.connect()
    return c


def test_admission_rules() -> None:
    me = os.getuid()
    assert admission_refusal(FAIR, OTHER, 0, 0) is None
    assert "uid 5001 (2 open" in str(admission_refusal(FAIR, OTHER, 2, 2))
    assert admission_refusal(FAIR, 0, 3, 3) is None  # root: no per-uid limit
    assert "too many clients (4 connected" in str(admission_refusal(FAIR, OTHER, 4, 0))
    assert admission_refusal(FAIR, 0, 4, 0) is None  # the kept slot
    if me != 0:
        assert admission_refusal(FAIR, me, 4, 0) is None
        assert "too many connections from uid" in str(admission_refusal(FAIR, me, 2, 2))
    assert "too many clients (5 connected" in str(admission_refusal(FAIR, 0, 5, 0))


def test_connections_per_uid_are_limited(fair: Running, creds: FakeCredentials) -> None:
    path = fair.server.path
    a1, a2 = connect(path, creds, OTHER), connect(path, creds, OTHER)
    assert a1.request("status")["ok"] and a2.request("status")["ok"]
    a3 = connect(path, creds, OTHER)
    r = a3.request("status")
    assert r["ok"] is False
    assert r["error"] == (
        "too many connections from uid 5001 (2 open, daemon.max_clients_per_uid is 2); "
        "close one and try again"
    )
    b = connect(path, creds, ANOTHER)  # another uid is not held up
    assert b.request("status")["ok"]
    a1.close()
    deadline = time.monotonic() + 30.0
    while True:  # the server sees a1 go, then lets uid 5001 in again
        a4 = connect(path, creds, OTHER)
        if a4.request("status")["ok"]:
            break
        assert time.monotonic() < deadline
        a4.close()
    for c in (a2, a3, a4, b):
        c.close()
    assert fair.server.refused >= 1


def test_root_is_not_limited_per_uid(fair: Running, creds: FakeCredentials) -> None:
    clients = [connect(fair.server.path, creds, 0) for _ in range(3)]
    assert all(c.request("status")["ok"] for c in clients)
    for c in clients:
        c.close()


@pytest.mark.parametrize("admin", [0, None], ids=["root", "daemon uid"])
def test_a_slot_is_kept_for_root_and_the_daemon_uid(
    fair: Running, creds: FakeCredentials, admin: int | None
) -> None:
    path = fair.server.path
    admin_uid = os.getuid() if admin is None else admin
    full = [connect(path, creds, uid) for uid in (OTHER, OTHER, ANOTHER, ANOTHER)]
    assert all(c.request("status")["ok"] for c in full)
    r = connect(path, creds, THIRD).request("status")
    assert r["error"] == "too many clients (4 connected, daemon.max_clients is 4); try again later"
    kept = connect(path, creds, admin_uid)
    s = kept.request("status")
    assert s["ok"] and s["status"]["api"]["clients"] == 5
    r = connect(path, creds, admin_uid).request("status")  # one slot, not more
    assert "too many clients (5 connected" in r["error"]
    for c in [*full, kept]:
        c.close()


def test_the_cli_prints_a_refusal_as_one_line(
    fair: Running, creds: FakeCredentials, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = fair.server.path
    held = [connect(path, creds, OTHER) for _ in range(2)]
    assert all(c.request("status")["ok"] for c in held)
    creds.uids.append(OTHER)
    result = CliRunner().invoke(app, ["status", "--socket", str(path)])
    assert result.exit_code == 1
    assert result.output == (
        "rigd: too many connections from uid 5001 (2 open, daemon.max_clients_per_uid is 2); "
        "close one and try again\n"
    )
    for c in held:
        c.close()


TIMEOUT = DaemonConfig(request_timeout_s=0.3)


def read_reason(sock: socket.socket) -> str:
    """The one line a closed connection gets, then the end of the stream."""
    f = sock.makefile("rb")
    reply = json.loads(f.readline())
    assert f.read() == b""  # closed after the reason
    return str(reply["error"])


def raw(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(30.0)  # generous: "eventually closed", not how fast
    s.connect(str(path))
    return s


def test_a_connection_silent_after_its_request_is_closed(cfg: Config, tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    with Running(cfg, path, TIMEOUT) as r:
        s = raw(path)
        s.sendall(status_line(id=1) + b"\n")
        f = s.makefile("rb")
        assert json.loads(f.readline())["id"] == 1
        assert json.loads(f.readline())["error"] == (
            "no complete request within 0.3 s (daemon.request_timeout_s); closing"
        )
        assert f.read() == b""
        s.close()
        assert r.server.serving and r.server.conns == {}


def closed_while_sending(sock: socket.socket, chunk: bytes) -> str:
    """Send ``chunk`` every 50 ms until the server closes the connection; its reason. Fails if
    the server has not closed it after a generous 10 s of those bytes flowing."""
    sock.setblocking(False)
    got = bytearray()
    end = time.monotonic() + 10.0
    while not got.endswith(b"\n"):
        assert time.monotonic() < end, f"{chunk!r} every 50 ms kept the connection open"
        try:
            sock.sendall(chunk)
        except BlockingIOError:
            pass
        except OSError:
            sock.settimeout(30.0)
            got += sock.makefile("rb").read()  # closed: the reason is waiting
            break
        with contextlib.suppress(BlockingIOError):
            got += sock.recv(4096)
        time.sleep(0.05)
    return str(json.loads(got.splitlines()[0])["error"])


def test_blank_lines_and_a_slow_partial_line_are_not_activity(cfg: Config, tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    with Running(cfg, path, TIMEOUT):
        for chunk in (b"\n", b" \t\r\n", b"{"):
            s = raw(path)
            assert "no complete request within 0.3 s" in closed_while_sending(s, chunk), chunk
            s.close()


def test_a_connection_that_keeps_asking_stays_open(cfg: Config, tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    with Running(cfg, path, dataclasses.replace(TIMEOUT, request_timeout_s=1.0)), Client(path) as c:
        end = time.monotonic() + 1.5  # longer than the timeout, a request every 0.1 s
        while time.monotonic() < end:
            assert c.request("status")["ok"]
            time.sleep(0.1)
