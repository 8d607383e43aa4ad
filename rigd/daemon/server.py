"""The control socket's server: a Unix stream socket speaking newline-delimited JSON.

One thread runs a selector over the listening socket and every connection. A request line is
parsed here (:func:`parse_request`: bounded nesting, finite numbers, UTF-8 only), checked for the
protocol version, and handed to its verb (:mod:`rigd.daemon.verbs`), which reaches the loop through
a :class:`~rigd.daemon.port.CorePort`. Whatever a request does, it gets one reply line and the
thread goes on: nothing raised while handling one request or one connection ends the server.

Who may connect and for how long (docs/protocol.md): peers by credentials (:func:`peer_allowed`);
at most ``daemon.max_clients`` connections, one more kept for root and the daemon's own uid; at
most ``daemon.max_clients_per_uid`` from one uid (root excepted); a connection that has not
completed a request line within ``daemon.request_timeout_s`` of its last one (or its accept) is
closed. Every refusal is one error line, then the connection closes.

No client waits behind another's commands: a command (a verb that waits for the loop) runs on
the server's one command thread, which takes the connections' commands in turn, one at a time;
the server's thread never waits for the loop, so ``status`` (read from the loop's shared status
block) answers at once. Each connection keeps its own queue in order: its lines after a command
are answered after that command's reply, and a command beyond ``daemon.max_commands_in_flight``
waiting on that connection is answered with an error and not executed.

Extending: add a handler to :attr:`ApiServer.verbs` (verb -> ``handler(server, request) ->
reply``) and a provider to :attr:`ApiServer.status_extras` (key -> callable returning JSON-able
data, shown in ``status``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import grp
import json
import math
import os
import queue
import re
import selectors
import socket
import stat
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from rigd.daemon.params import DaemonConfig
from rigd.daemon.port import CorePort
from rigd.daemon.verbs import DEFAULT_VERBS, Deferred, Handler, Handover, RequestError
from rigd.protocol import PROTOCOL_VERSION

Reply = dict[str, Any]

# Requests are flat objects (``meta`` of ``record`` may nest a little): deeper is refused before
# the JSON parser, which recurses, ever sees it.
MAX_DEPTH = 32

_FLOAT_MAX = int(sys.float_info.max)
_FLOAT_MAX_DIGITS = len(str(_FLOAT_MAX))
_BOMS = (
    (b"\x00\x00\xfe\xff", "UTF-32"),
    (b"\xff\xfe\x00\x00", "UTF-32"),
    (b"\xfe\xff", "UTF-16"),
    (b"\xff\xfe", "UTF-16"),
    (b"\xef\xbb\xbf", "UTF-8"),
)
# Verbs answered on the server's thread at once, never counted as commands in flight.
IMMEDIATE_VERBS = frozenset({"status"})
# Bytes of requests one connection, and all connections together, may have waiting behind their
# commands (their replies are kept in order), counted by _cost; beyond either the client does not
# read its replies or floods without end: that connection gets an error line and closes, the rest
# are served on. With the default max_clients (16) the total bounds the server's memory first.
MAX_WAITING_BYTES = 1 << 20
MAX_WAITING_BYTES_TOTAL = 1 << 24
# What a waiting reply (an over-bound command's error) is counted for.
READY_REPLY_COST = 512
# Lines of one connection taken in one turn of the server's loop: a flood's lines are taken a few
# at a time, every other connection's between them (status waits for a few lines' work at most).
LINES_PER_TURN = 4
# Bytes of unread lines one connection may hold here; beyond, its data waits in the kernel.
MAX_INBUF = 1 << 18
# A JSON string (perhaps unterminated) or a bracket: what the nesting scan steps through.
_STRING_OR_BRACKET = re.compile(r'"(?:[^"\\]|\\.)*"?|[\[\]{}]', re.S)


class SocketInUseError(Exception):
    """Another daemon answers on the socket path, or the path is not a socket."""


# -- parsing a request line --------------------------------------------------------------------


def _depth(text: str) -> int:
    """The deepest nesting of arrays and objects in ``text``, brackets inside strings not
    counted; stops counting once past :data:`MAX_DEPTH`."""
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return 0  # cannot be deeper: no need to look closer
    depth = deepest = 0
    for m in _STRING_OR_BRACKET.finditer(text):
        c = m.group()
        if c in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_DEPTH:
                    break
        elif c in "]}":
            depth -= 1
    return deepest


def _no_constant(name: str) -> Any:
    raise RequestError(f"{name} is not a JSON number; numbers must be finite")


def _finite_float(text: str) -> float:
    x = float(text)
    if math.isinf(x):
        raise RequestError(f"number {text[:40]} is outside the float range (about ±1.8e308)")
    return x


def _bounded_int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > _FLOAT_MAX_DIGITS or abs(int(text)) > _FLOAT_MAX:
        raise RequestError(
            f"integer of {digits} digits is outside the float range (about ±1.8e308)"
        )
    return int(text)


def parse_request(line: bytes) -> Any:
    """The JSON value of one request line; :class:`RequestError` naming what is wrong with it
    (not UTF-8, UTF-16/32 text, nesting too deep, a number out of range, bad JSON)."""
    for bom, name in _BOMS:
        if line.startswith(bom):
            raise RequestError(
                f"request starts with a {name} byte-order mark; send UTF-8 JSON without one"
            )
    if b"\x00" in line:
        raise RequestError("request holds NUL bytes (UTF-16 or UTF-32 text?); send UTF-8 JSON")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError(
            f"request is not valid UTF-8 ({exc.reason} at byte {exc.start})"
        ) from None
    if _depth(text) > MAX_DEPTH:
        raise RequestError(f"request nested deeper than {MAX_DEPTH} levels of [ and {{")
    try:
        return json.loads(
            text, parse_constant=_no_constant, parse_float=_finite_float, parse_int=_bounded_int
        )
    except RecursionError:  # the scan above should make this unreachable
        raise RequestError(f"request nested deeper than {MAX_DEPTH} levels of [ and {{") from None
    except ValueError as exc:  # JSONDecodeError is one
        raise RequestError(f"bad JSON: {exc}") from None


# A request line parsed: its value, or why it is not one.
Parsed = tuple[Any, RequestError | None]


def parse_line(line: bytes) -> Parsed:
    """:func:`parse_request` that returns its refusal instead of raising it."""
    try:
        return parse_request(line), None
    except RequestError as exc:
        return None, exc


def _cost(line: bytes) -> int:
    """An upper estimate of the memory a waiting request takes: the line's parsed value holds up
    to about 24 times the line's bytes (1,300 empty objects in a 4 KiB line take 92 KB), about
    one Python object (at most 96 bytes, with its slot) per value, and a value per separator or
    opening bracket."""
    values = line.count(b",") + line.count(b"[") + line.count(b"{") + 1
    return 2 * len(line) + 96 * values


def _speaks_version(v: Any) -> bool:
    """The request's ``v`` is this protocol's version: the JSON integer itself, not ``1.0`` or
    ``true`` (which compare equal to it in Python)."""
    return type(v) is int and v == PROTOCOL_VERSION


def _plain(x: Any) -> Any:
    """JSON-able data for a reply: non-finite floats None, dataclasses mappings, tuples lists."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _plain(dataclasses.asdict(x))
    return x


def _fatal(exc: BaseException) -> bool:
    """The exceptions a server thread lets through: the process is being asked to end."""
    return isinstance(exc, KeyboardInterrupt | SystemExit)


# -- peer credentials --------------------------------------------------------------------------

_UCRED = struct.Struct("3i")


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end, from SO_PEERCRED."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size)
    pid, uid, gid = _UCRED.unpack(raw)
    return pid, uid, gid


def supplementary_groups(pid: int) -> set[int]:
    """The peer's supplementary groups from /proc (empty if it cannot be read)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Groups:"):
                    return {int(g) for g in line.split()[1:]}
    except (OSError, ValueError):
        pass
    return set()


def privileged(uid: int) -> bool:
    """Root and the daemon's own uid: always allowed, and a connection slot kept for them."""
    return uid == 0 or uid == os.getuid()


def peer_allowed(
    cfg: DaemonConfig, pid: int, uid: int, gid: int, socket_gid: int | None = None
) -> bool:
    """Root and the daemon's own uid always; else a listed uid, or a primary or supplementary
    group that is listed or is the socket's group (those the socket file lets in)."""
    if privileged(uid) or uid in cfg.allowed_uids:
        return True
    allowed = set(cfg.allowed_gids)
    if socket_gid is not None:
        allowed.add(socket_gid)
    if not allowed:
        return False
    return gid in allowed or bool(supplementary_groups(pid) & allowed)


def admission_refusal(cfg: DaemonConfig, uid: int, open_total: int, open_by_uid: int) -> str | None:
    """Why a new connection from ``uid`` is refused given the connections already open, or
    None. Root is not limited per uid; root and the daemon's uid may take one connection beyond
    ``max_clients``, so an administrator can always get in."""
    if uid != 0 and open_by_uid >= cfg.max_clients_per_uid:
        return (
            f"too many connections from uid {uid} ({open_by_uid} open, "
            f"daemon.max_clients_per_uid is {cfg.max_clients_per_uid}); close one and try again"
        )
    limit = cfg.max_clients + (1 if privileged(uid) else 0)
    if open_total >= limit:
        return (
            f"too many clients ({open_total} connected, daemon.max_clients is "
            f"{cfg.max_clients}); try again later"
        )
    return None


# -- the server --------------------------------------------------------------------------------


class _Conn:
    __slots__ = ("closing", "commands", "handed", "inbuf", "last_s", "outbuf", "peer", "pending",
                 "pending_counted", "sock", "waiting", "waiting_bytes")  # fmt: skip

    def __init__(self, sock: socket.socket, peer: tuple[int, int, int]) -> None:
        self.sock = sock
        self.peer = peer
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.last_s = time.monotonic()  # the accept, then the end of each request
        self.closing = False  # refused or timed out: only the reply still goes out
        self.handed = False  # handed over (a stream): the socket is no longer the server's
        self.pending = False  # a deferred request is being worked on
        self.pending_counted = False  # ... and it is one of the commands counted below
        # The requests after the deferred one, in order: (parsed, counted, received, cost) or
        # (None, reply ready, received, cost); received: time.monotonic() when the line was taken
        # from the socket; cost: what it counts for against the bounds (_cost).
        self.waiting: deque[tuple[Parsed | None, Any, float, int]] = deque()
        self.waiting_bytes = 0
        self.commands = 0  # commands accepted on this connection and not yet answered

    @property
    def uid(self) -> int:
        return self.peer[1]


def bind_socket(path: Path, group: str | None) -> tuple[socket.socket, list[str]]:
    """Bind and listen on ``path`` with mode 0660 (group ``group``); returns the socket and the
    warnings (e.g. the group could not be set). A stale socket file is replaced; a live one
    (another daemon answers) is an error."""
    warnings: list[str] = []
    if path.exists() or path.is_symlink():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            raise SocketInUseError(f"{path} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(str(path))
        except OSError:
            path.unlink()  # stale: nobody listens
        else:
            raise SocketInUseError(f"another daemon is listening on {path}")
        finally:
            probe.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o117)  # the socket is born 0660: no window where others may connect
    try:
        sock.bind(str(path))
    finally:
        os.umask(old)
    os.chmod(path, 0o660)
    if group:
        keeps = "the socket keeps the daemon's group"
        try:
            gid = int(group) if group.isdigit() else grp.getgrnam(group).gr_gid
            os.chown(path, -1, gid)
        except KeyError:
            warnings.append(f"socket group '{group}' does not exist; {keeps}")
        except OSError as exc:
            why = exc.strerror or str(exc)
            warnings.append(f"cannot give the socket to group '{group}' ({why.lower()}); {keeps}")
    sock.listen(64)
    sock.setblocking(False)
    return sock, warnings


class ApiServer:
    """Serves the control socket in one thread, talking to the loop through ``port``.
    ``verbs`` and ``status_extras`` are open for other parts to extend before :meth:`start`."""

    def __init__(
        self,
        port: CorePort,
        cfg: DaemonConfig,
        path: Path,
        reload: Callable[[], Reply] | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        self.port = port
        self.cfg = cfg
        self.path = path
        self.reload = reload
        self.info: dict[str, Any] = dict(info or {})
        self.info["protocol"] = PROTOCOL_VERSION
        self.verbs: dict[str, Handler] = dict(DEFAULT_VERBS)
        self.status_extras: dict[str, Callable[[], Any]] = {}
        self.conns: dict[int, _Conn] = {}
        self.started_monotonic = time.monotonic()
        self.warnings: list[str] = []
        self.socket_gid: int | None = None
        self.requests = 0
        self.errors = 0
        self.refused = 0  # connections refused or closed by the server with a reason
        self.internal_errors = 0  # exceptions caught around a request or a connection
        self.last_internal_error: str | None = None
        self._sel = selectors.DefaultSelector()
        self._sock: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._done: queue.SimpleQueue[tuple[_Conn, Reply]] = queue.SimpleQueue()
        self._jobs: queue.SimpleQueue[tuple[_Conn, Deferred] | None] = queue.SimpleQueue()
        self._commander: threading.Thread | None = None
        self.over_bound = 0  # commands answered with an error: too many in flight
        self.waiting_bytes = 0  # what every connection's waiting requests count for (_cost)
        self._more: dict[int, _Conn] = {}  # connections with complete lines left for next turn
        self._batch = False  # in a connection's turn (server thread): replies sent at its end
        self._wake_r.setblocking(False)
        # When the line being answered was received (time.monotonic(), server thread; None out
        # of a connection's turn, i.e. now): a command's deadline starts there.
        self.line_received_s: float | None = None
        self._stop = False
        self._thread: threading.Thread | None = None

    def counters(self) -> dict[str, Any]:
        """The server's part of ``status`` (``api``)."""
        return {
            "clients": len(self.conns),
            "requests": self.requests,
            "errors": self.errors,
            "refused": self.refused,
            "internal_errors": self.internal_errors,
            "last_internal_error": self.last_internal_error,
            "over_bound": self.over_bound,
        }

    def bind(self) -> None:
        """Create the socket (errors here mean the daemon cannot start)."""
        if self._sock is not None:
            return
        self._sock, self.warnings = bind_socket(self.path, self.cfg.socket_group)
        # Members of the configured socket group are the operators (README: usermod -aG rigd).
        if self.cfg.socket_group and not self.warnings:
            self.socket_gid = self.path.stat().st_gid
        self._sel.register(self._sock, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)

    def start(self) -> None:
        """Bind (unless done) and serve in a new thread."""
        self.bind()
        self._commander = threading.Thread(
            target=self._command_thread, name="rigd-api-commands", daemon=True
        )
        self._commander.start()
        self._thread = threading.Thread(target=self._serve, name="rigd-api", daemon=True)
        self._thread.start()

    @property
    def serving(self) -> bool:
        """Whether the server thread is alive (it dies only on a bug outside any request)."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        self._stop = True
        self._jobs.put(None)
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for conn in list(self.conns.values()):
            self._close(conn)
        if self._sock is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(self._sock)
            self._sock.close()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()

    # -- the thread -----------------------------------------------------------------------
    def _serve(self) -> None:
        # Sweep often enough that a short request timeout (tests) is kept roughly.
        wait_s = min(1.0, max(0.01, self.cfg.request_timeout_s / 4.0))
        while not self._stop:
            for key, events in self._sel.select(timeout=0.0 if self._more else wait_s):
                obj = key.fileobj
                if obj is self._sock:
                    self._accept()
                elif obj is self._wake_r:
                    with contextlib.suppress(OSError):
                        self._wake_r.recv(64)
                    self._deliver()
                else:
                    self._service(key.data, events)
            self._next_turn()
            self._sweep_idle()

    def _next_turn(self) -> None:
        """The connections whose lines were left for this turn: a few lines more of each."""
        more, self._more = self._more, {}
        for conn in more.values():
            if conn.sock.fileno() < 0:
                continue
            try:
                self._process(conn)
            except BaseException as exc:
                self._abandon(conn.sock, exc)

    def _internal_error(self, exc: BaseException) -> None:
        self.internal_errors += 1
        self.last_internal_error = repr(exc)[:200]

    def _abandon(self, sock: socket.socket, exc: BaseException) -> None:
        """After ``exc`` while serving one connection: count it and close that connection only
        (the process ending, ^C or SystemExit, goes on up)."""
        if _fatal(exc):
            raise exc
        self._internal_error(exc)
        with contextlib.suppress(Exception):
            self._close_socket(sock)

    def _service(self, conn: _Conn, events: int) -> None:
        """One connection's events; whatever goes wrong ends that connection only."""
        try:
            if events & selectors.EVENT_READ:
                self._read(conn)
            if events & selectors.EVENT_WRITE and conn.sock.fileno() >= 0:
                self._flush(conn)
        except BaseException as exc:
            self._abandon(conn.sock, exc)

    def _accept(self) -> None:
        assert self._sock is not None
        while True:
            try:
                sock, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:
                self._admit(sock)
            except BaseException as exc:
                self._abandon(sock, exc)

    def _admit(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        try:
            peer = peer_credentials(sock)
        except OSError:
            sock.close()
            return
        uid = peer[1]
        open_conns = [c for c in self.conns.values() if not c.closing]
        conn = _Conn(sock, peer)
        self.conns[sock.fileno()] = conn
        self._sel.register(sock, selectors.EVENT_READ, conn)
        if not peer_allowed(self.cfg, *peer, socket_gid=self.socket_gid):
            self._refuse(conn, f"permission denied for uid {uid}")
            return
        why = admission_refusal(
            self.cfg, uid, len(open_conns), sum(1 for c in open_conns if c.uid == uid)
        )
        if why:
            self._refuse(conn, why)

    def _refuse(self, conn: _Conn, message: str) -> None:
        """One line saying why, then the connection closes."""
        self.refused += 1
        self._send(conn, self._error(message), close=True)

    def _read(self, conn: _Conn) -> None:
        if len(conn.inbuf) >= MAX_INBUF:
            return  # its lines are taken a few a turn; the rest waits in the kernel
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(conn)
            return
        if not data:
            self._close(conn)
            return
        if conn.closing:
            return  # after a fatal error only the reply is still going out
        conn.inbuf += data
        self._process(conn)

    def _process(self, conn: _Conn) -> None:
        """This connection's turn: a few of its lines, their replies sent together."""
        self._batch = True
        try:
            self._take(conn)
        finally:
            self._batch = False
            if conn.sock.fileno() >= 0:
                self._flush(conn)

    def _take(self, conn: _Conn) -> None:
        """Up to ``LINES_PER_TURN`` lines, in order: first those that waited behind a deferred
        one, then the complete lines in the buffer, each answered at once while nothing of this
        connection is being worked on, else queued behind it (a command beyond the connection's
        bound is answered with an error there and then, in its turn)."""
        limit = self.cfg.max_request_bytes
        budget = LINES_PER_TURN
        while conn.waiting and not conn.pending and not conn.closing:
            if budget == 0:
                self._more[id(conn)] = conn
                return
            budget -= 1
            parsed, x, received, cost = conn.waiting.popleft()
            conn.waiting_bytes -= cost
            self.waiting_bytes -= cost
            if parsed is None:
                self._send(conn, x)
            else:
                self._answer(conn, parsed, x, received)
        while not conn.closing:
            if budget == 0:
                if b"\n" in conn.inbuf:
                    self._more[id(conn)] = conn
                return
            budget -= 1
            nl = conn.inbuf.find(b"\n")
            if nl < 0:
                if len(conn.inbuf) > limit:
                    self._refuse(conn, f"request larger than {limit} bytes")
                return
            line = bytes(conn.inbuf[:nl])
            del conn.inbuf[: nl + 1]
            received = time.monotonic()
            if len(line) > limit:
                self._refuse(conn, f"request larger than {limit} bytes")
                return
            if not line.strip():  # a blank line is no request: no reply, and no activity
                continue
            counted = False
            parsed = parse_line(line)  # once: the answer uses it too
            verb, rid = self._command_of(parsed)
            if verb is not None:
                if conn.commands >= self.cfg.max_commands_in_flight:
                    reply = self._over_bound(conn, verb, rid)
                    self._queue_or_send(conn, None, reply, received, READY_REPLY_COST)
                    continue
                conn.commands += 1
                counted = True
            if conn.pending or conn.waiting:
                self._queue_or_send(conn, parsed, counted, received, _cost(line))
            else:
                self._answer(conn, parsed, counted, received)

    def _command_of(self, parsed: Parsed) -> tuple[str | None, Any]:
        """``(verb, id)`` when the request is a command (a known verb that may wait for the
        loop), else ``(None, None)``: its error or its answer comes in its turn."""
        req, error = parsed
        if error is not None:
            return None, None
        if not isinstance(req, dict) or not _speaks_version(req.get("v")):
            return None, None
        verb = req.get("verb")
        if not isinstance(verb, str) or verb in IMMEDIATE_VERBS or verb not in self.verbs:
            return None, None
        rid = req.get("id")
        ok_id = isinstance(rid, str | int) and not isinstance(rid, bool)
        return verb, rid if ok_id else None

    def _over_bound(self, conn: _Conn, verb: str, rid: Any) -> Reply:
        self.requests += 1
        self.over_bound += 1
        bound = self.cfg.max_commands_in_flight
        return self._finish(
            self._error(
                f"{verb} not executed: this connection has {conn.commands} commands waiting for "
                f"the loop (daemon.max_commands_in_flight is {bound}); wait for their replies"
            ),
            rid,
        )

    def _queue_or_send(
        self, conn: _Conn, parsed: Parsed | None, x: Any, received: float, cost: int
    ) -> None:
        """Keep a request (or a reply ready, ``parsed`` None) in the connection's turn, within
        the bounds on what waits (else an error line, and this connection closes)."""
        if not (conn.pending or conn.waiting):
            self._send(conn, x)  # a reply ready, nothing ahead of it
            return
        if conn.waiting_bytes + cost > MAX_WAITING_BYTES:
            self._refuse(
                conn,
                f"more than {MAX_WAITING_BYTES} bytes of requests waiting on this connection "
                f"({len(conn.waiting)} requests; it does not read its replies); closing",
            )
            return
        if self.waiting_bytes + cost > MAX_WAITING_BYTES_TOTAL:
            self._refuse(
                conn,
                f"the server holds {self.waiting_bytes} bytes of requests waiting on all "
                f"connections (at most {MAX_WAITING_BYTES_TOTAL}); closing this one",
            )
            return
        conn.waiting.append((parsed, x, received, cost))
        conn.waiting_bytes += cost
        self.waiting_bytes += cost

    def _answer(self, conn: _Conn, parsed: Parsed, counted: bool, received: float) -> None:
        self.line_received_s = received
        try:
            reply = self.handle_request(parsed, defer=True)
        finally:
            self.line_received_s = None
        if isinstance(reply, Handover):
            self._hand_over(conn, reply, counted)
            return
        if isinstance(reply, Deferred):
            conn.pending_counted = counted
            self._defer(conn, reply)
            return
        if counted:
            conn.commands -= 1
        self._send(conn, reply)
        conn.last_s = time.monotonic()

    def _hand_over(self, conn: _Conn, job: Handover, counted: bool) -> None:
        """The connection leaves the server (a ``stream``): its reply is the last line the
        server writes; the rest of its bytes and all its future go to ``job.take``."""
        if counted:
            conn.commands -= 1
        pending = bytes(conn.outbuf) + self.encode(self._finish(job.reply, job.rid))
        conn.outbuf.clear()
        sock = conn.sock
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(sock)
        self.conns.pop(sock.fileno(), None)
        self._more.pop(id(conn), None)
        # Lines sent behind the stream request are not the server's to answer any more; what
        # they counted for against the bounds on waiting requests is let go with them.
        self.waiting_bytes -= conn.waiting_bytes
        conn.waiting_bytes = 0
        conn.waiting.clear()
        conn.closing = True  # a turn still holding it reads no more lines of it
        conn.handed = True  # ... and neither writes to it nor closes it
        try:
            job.take(sock, pending)
        except BaseException as exc:
            self._abandon(sock, exc)

    def _defer(self, conn: _Conn, job: Deferred) -> None:
        conn.pending = True
        if job.core:
            self._jobs.put((conn, job))
        else:
            threading.Thread(
                target=self._run_job, args=(conn, job), name="rigd-api-deferred", daemon=True
            ).start()

    def _command_thread(self) -> None:
        """The commands, one at a time: each connection has at most one here at a time (the
        next waits in its own queue), so the connections take turns."""
        while True:
            item = self._jobs.get()
            if item is None:
                return
            self._run_job(*item)

    def _run_job(self, conn: _Conn, job: Deferred) -> None:
        try:
            reply = job.work()
        except RequestError as exc:
            reply = self._error(str(exc))
        except BaseException as exc:
            if _fatal(exc):
                raise
            self._internal_error(exc)
            reply = self._error(f"internal error: {exc!r:.300}")
        self._done.put((conn, self._finish(reply, job.rid)))
        with contextlib.suppress(OSError):
            self._wake_w.send(b"d")

    def _deliver(self) -> None:
        """Send the replies of finished deferred requests (server thread)."""
        while True:
            try:
                conn, reply = self._done.get_nowait()
            except queue.Empty:
                return
            conn.pending = False
            if conn.pending_counted:
                conn.pending_counted = False
                conn.commands -= 1
            if conn.sock.fileno() < 0:
                continue  # the client went away meanwhile
            try:
                self._send(conn, reply)
                conn.last_s = time.monotonic()
                self._process(conn)  # the lines that waited behind it
            except BaseException as exc:
                self._abandon(conn.sock, exc)

    def handle_line(self, line: bytes, defer: bool = False) -> Any:
        """Parse, validate and answer one request line (never raises but to end the process).
        With ``defer``, a verb whose answer takes long returns its :class:`Deferred` (the
        server thread's way); otherwise its work is done here."""
        return self.handle_request(parse_line(line), defer)

    def handle_request(self, parsed: Parsed, defer: bool = False) -> Any:
        """:meth:`handle_line` for a line already parsed (:func:`parse_line`)."""
        self.requests += 1
        rid = None
        try:
            req, error = parsed
            if error is not None:
                raise error
            rid = req.get("id") if isinstance(req, dict) else None
            if not isinstance(req, dict):
                raise RequestError(f"a request is a JSON object, got {type(req).__name__}")
            v = req.get("v")
            if not _speaks_version(v):
                raise RequestError(
                    f"protocol version {v!r:.40} not supported; this daemon speaks "
                    f"{{'v': {PROTOCOL_VERSION}}}"
                )
            if rid is not None and (isinstance(rid, bool) or not isinstance(rid, str | int)):
                rid = None
                raise RequestError("'id' must be a string or an integer")
            verb = req.get("verb")
            if not isinstance(verb, str):
                raise RequestError("a request needs 'verb' (a string)")
            handler = self.verbs.get(verb)
            if handler is None:
                raise RequestError(
                    f"unknown verb {verb!r:.80}; verbs: {', '.join(sorted(self.verbs))}"
                )
            reply = handler(self, req)
            if isinstance(reply, Handover):
                if not defer:
                    raise RequestError(f"{verb!r} needs a connection of its own to stream on")
                reply.rid = rid
                return reply
            if isinstance(reply, Deferred):
                if defer:
                    reply.rid = rid
                    return reply
                reply = reply.work()
            if not isinstance(reply, dict):
                raise TypeError(f"the {verb!r} handler returned {type(reply).__name__}")
        except RequestError as exc:
            reply = self._error(str(exc))
        except BaseException as exc:  # a handler bug answers, it does not kill the server
            if _fatal(exc):
                raise
            self._internal_error(exc)
            reply = self._error(f"internal error: {exc!r:.300}")
        return self._finish(reply, rid)

    def _finish(self, reply: Reply, rid: Any) -> Reply:
        out = {"v": PROTOCOL_VERSION, **reply}
        if not out.get("ok"):
            self.errors += 1
        if rid is not None:
            out["id"] = rid
        return out

    def _error(self, message: str) -> Reply:
        return {"v": PROTOCOL_VERSION, "ok": False, "error": message}

    def encode(self, reply: Reply) -> bytes:
        """One reply line; a reply that cannot be made JSON becomes an error saying so."""
        try:
            return json.dumps(_plain(reply), allow_nan=False, default=str).encode() + b"\n"
        except BaseException as exc:
            if _fatal(exc):
                raise
            self._internal_error(exc)
            fallback = self._error(f"internal error: the reply could not be encoded ({exc!r:.200})")
            if "id" in reply and isinstance(reply["id"], str | int):
                fallback["id"] = reply["id"]
            return json.dumps(fallback, default=str).encode() + b"\n"

    def _send(self, conn: _Conn, reply: Reply, close: bool = False) -> None:
        conn.outbuf += self.encode(reply)
        if close:
            conn.closing = True
            conn.last_s = time.monotonic()  # from now, the reason has this long to go out
        if not self._batch:  # in a connection's turn its replies go out together at its end
            self._flush(conn)

    def _flush(self, conn: _Conn) -> None:
        if conn.handed:
            return
        try:
            while conn.outbuf:
                n = conn.sock.send(conn.outbuf)
                del conn.outbuf[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._close(conn)
            return
        if conn.outbuf:
            if len(conn.outbuf) > 1 << 20:  # a peer that never reads
                self._close(conn)
                return
            self._sel.modify(conn.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, conn)
        elif conn.closing:
            self._close(conn)
        else:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.modify(conn.sock, selectors.EVENT_READ, conn)

    def _close_socket(self, sock: socket.socket) -> None:
        fd = sock.fileno()
        if fd < 0:
            return
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(sock)
        conn = self.conns.pop(fd, None)
        if conn is not None:  # what waited on it is let go with it
            self.waiting_bytes -= conn.waiting_bytes
            conn.waiting_bytes = 0
            conn.waiting.clear()
        sock.close()

    def _close(self, conn: _Conn) -> None:
        self._close_socket(conn.sock)

    def _sweep_idle(self) -> None:
        """Close the connections that have not completed a request line in time (a refused
        one whose reason cannot go out is dropped the same way)."""
        now = time.monotonic()
        limit = self.cfg.request_timeout_s
        for conn in list(self.conns.values()):
            if now - conn.last_s <= limit or conn.pending or conn.waiting:
                continue
            try:
                if not conn.closing:
                    self.refused += 1
                    self._send(
                        conn,
                        self._error(
                            f"no complete request within {limit:g} s "
                            "(daemon.request_timeout_s); closing"
                        ),
                        close=True,
                    )
                if conn.sock.fileno() >= 0:
                    self._close(conn)
            except BaseException as exc:
                self._abandon(conn.sock, exc)
