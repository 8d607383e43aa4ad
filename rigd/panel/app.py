"""The panel's web application (starlette): the page, a websocket for the scope and the state,
and the command endpoints, each one request on the control socket.

Threads: one reads the daemon's ``stream`` (a connection of its own) and one polls ``status``
every :data:`STATUS_S`; both hand what they read to the event loop, which fans it out to every
websocket through a bounded queue per browser (full: the message is dropped and counted, the
reader never waits). Commands run in worker threads, one request each, after the token check:
without the token nothing is sent to the daemon and the answer is 403.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from rigd.client import stream as client_stream
from rigd.client.connection import Client, DaemonUnreachableError
from rigd.panel.token import matches

STATIC = Path(__file__).parent / "static"
STATUS_S = 0.25  # the state line's refresh (the scope comes from the stream, not from this)
RECONNECT_S = 1.0
WS_QUEUE = 64  # messages a browser may have waiting; beyond, its messages are dropped
TOKEN_HEADER = "x-rigd-token"
# The verbs the panel sends, with the fields each may carry (the daemon checks their values).
COMMANDS: dict[str, tuple[str, ...]] = {
    "switch": ("controller",),
    "move": ("mm", "profile", "max_velocity_mm_s"),
    "setpoint": ("mm",),
    "stop": (),
    "reset": ("stats", "off_limit"),
    "record": ("on", "label"),
    "reload": (),
}
COMMAND_TIMEOUT_S = 60.0  # reload runs the stability checks
EXPERIMENT_KINDS = ("step", "sine")


@dataclass
class Experiment:
    """The one experiment the panel may run at a time (a ``rigd experiment`` subprocess)."""

    kind: str = ""
    args: list[str] = field(default_factory=list)
    running: bool = False
    exit_code: int | None = None
    output: str = ""
    figure: Path | None = None
    error: str | None = None
    started_s: float = 0.0

    def doc(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "args": self.args,
            "running": self.running,
            "exit_code": self.exit_code,
            "output": self.output[-4000:],
            "figure": "/api/experiment/figure.png" if self.figure is not None else None,
            "error": self.error,
        }


class Panel:
    """What the app shares: the daemon's socket, the token, the browsers' queues."""

    def __init__(self, socket_path: Path, token: str, every: int | None = None) -> None:
        self.socket_path = socket_path
        self.token = token
        self.every = every
        self.queues: set[asyncio.Queue[str]] = set()
        self.dropped = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stream_info: dict[str, Any] = {}
        self.link: dict[str, Any] = {"stream": False, "status": False, "error": None}
        self.last_status = "null"
        self.experiment = Experiment()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.workdir = Path(tempfile.mkdtemp(prefix="rigd-panel-"))

    # -- the readers (threads) ----------------------------------------------------------------
    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        for target, name in ((self._read_stream, "stream"), (self._poll_status, "status")):
            t = threading.Thread(target=target, name=f"rigd-panel-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()

    def _publish(self, text: str) -> None:
        loop = self.loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._fan_out, text)

    def _fan_out(self, text: str) -> None:
        for q in list(self.queues):
            try:
                q.put_nowait(text)
            except asyncio.QueueFull:
                self.dropped += 1

    def _read_stream(self) -> None:
        while not self._stop.is_set():
            try:
                for msg in client_stream.rows(self.socket_path, self.every, timeout_s=5.0):
                    if self._stop.is_set():
                        return
                    if "columns" in msg:
                        self.stream_info = {k: v for k, v in msg.items() if k not in ("v", "ok")}
                        self.link.update(stream=True, error=None)
                        self._publish(json.dumps({"type": "stream", **self.stream_info}))
                        continue
                    self._publish(
                        json.dumps(
                            {
                                "type": "rows",
                                "rows": msg.get("rows", []),
                                "source": msg.get("source"),
                                "dropped": msg.get("dropped", 0),
                            },
                            separators=(",", ":"),
                        )
                    )
            except (DaemonUnreachableError, client_stream.StreamRefusedError, OSError) as exc:
                self.link.update(stream=False, error=str(exc))
                self._publish(json.dumps({"type": "link", **self.link}))
            self._stop.wait(RECONNECT_S)

    def _poll_status(self) -> None:
        client = Client(self.socket_path, timeout_s=5.0)
        while not self._stop.is_set():
            try:
                reply = client.request("status")
                status = reply.get("status") if reply.get("ok") else None
                self.link["status"] = status is not None
                doc = {"type": "status", "status": status, "error": reply.get("error")}
            except DaemonUnreachableError as exc:
                client.close()
                self.link["status"] = False
                doc = {"type": "status", "status": None, "error": str(exc)}
            doc["link"] = self.link
            doc["panel"] = {"dropped": self.dropped, "browsers": len(self.queues)}
            doc["experiment"] = self.experiment.doc()
            self.last_status = json.dumps(doc, default=str)
            self._publish(self.last_status)
            self._stop.wait(STATUS_S)
        client.close()

    # -- commands (worker threads) ------------------------------------------------------------
    def command(self, verb: str, args: dict[str, Any]) -> dict[str, Any]:
        with Client(self.socket_path, timeout_s=COMMAND_TIMEOUT_S) as client:
            return client.request(verb, **args)

    def run_experiment(self, kind: str, args: list[str]) -> None:
        exp = self.experiment
        out_json = self.workdir / f"{kind}.json"
        cmd = [sys.executable, "-m", "rigd", "experiment", kind, *args, "--json"]
        cmd += ["--socket", str(self.socket_path)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            exp.exit_code = proc.returncode
            exp.output = proc.stderr[-4000:]
            if proc.returncode != 0:
                exp.error = (proc.stderr.strip().splitlines() or ["failed"])[-1]
                return
            out_json.write_text(proc.stdout)
            doc = json.loads(proc.stdout)
            # The laws of one experiment share its one folder: report it once.
            paths = list(dict.fromkeys(r["path"] for r in doc.get("recordings", [])))
            fig_dir = self.workdir / f"{kind}-figures"
            rep = subprocess.run(
                [sys.executable, "-m", "rigd", "report", *paths, "--plot", str(fig_dir)],
                capture_output=True,
                text=True,
                check=False,
            )
            exp.output += rep.stdout[-3000:]
            figure = fig_dir / "responses.png"
            if rep.returncode != 0 or not figure.exists():
                exp.error = (rep.stderr.strip().splitlines() or ["no figure"])[-1]
                return
            exp.figure = figure
        except (OSError, ValueError) as exc:
            exp.error = str(exc)
        finally:
            exp.running = False


def _refused() -> JSONResponse:
    return JSONResponse(
        {"ok": False, "error": "a command needs the panel's token (rigd panel --print-url)"},
        status_code=403,
    )


async def _body(request: Request) -> dict[str, Any] | JSONResponse:
    try:
        body = await request.json()
    except (ValueError, UnicodeDecodeError):
        return JSONResponse({"ok": False, "error": "the body is not JSON"}, status_code=400)
    if not isinstance(body, dict):
        return JSONResponse({"ok": False, "error": "the body is a JSON object"}, status_code=400)
    return body


def build_app(panel: Panel) -> Starlette:
    """The application over ``panel`` (its readers start with the app)."""

    def authorised(request: Request) -> bool:
        return matches(request.headers.get(TOKEN_HEADER), panel.token)

    async def no_icon(request: Request) -> Response:
        return Response(status_code=204)

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"cache-control": "no-store"})

    async def state(request: Request) -> Response:
        return Response(panel.last_status, media_type="application/json")

    async def command(request: Request) -> Response:
        if not authorised(request):
            return _refused()
        body = await _body(request)
        if isinstance(body, JSONResponse):
            return body
        verb = body.get("verb")
        if not isinstance(verb, str) or verb not in COMMANDS:
            return JSONResponse(
                {"ok": False, "error": f"verb must be one of {', '.join(COMMANDS)}"},
                status_code=400,
            )
        args = body.get("args") or {}
        if not isinstance(args, dict):
            return JSONResponse({"ok": False, "error": "args is an object"}, status_code=400)
        extra = sorted(set(args) - set(COMMANDS[verb]))
        if extra:
            return JSONResponse(
                {"ok": False, "error": f"unknown field(s) for {verb}: {', '.join(extra)}"},
                status_code=400,
            )
        try:
            reply = await asyncio.to_thread(panel.command, verb, args)
        except DaemonUnreachableError as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, status_code=502)
        return JSONResponse(reply)

    async def experiment(request: Request) -> Response:
        if request.method == "GET":
            return JSONResponse(panel.experiment.doc())
        if not authorised(request):
            return _refused()
        body = await _body(request)
        if isinstance(body, JSONResponse):
            return body
        kind = body.get("kind")
        if kind not in EXPERIMENT_KINDS:
            return JSONResponse({"ok": False, "error": "kind is step or sine"}, status_code=400)
        try:
            args = _experiment_args(kind, body)
        except ValueError as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, status_code=400)
        if panel.experiment.running:
            return JSONResponse(
                {"ok": False, "error": "an experiment is running already"}, status_code=409
            )
        panel.experiment = Experiment(kind=kind, args=args, running=True, started_s=time.time())
        threading.Thread(
            target=panel.run_experiment, args=(kind, args), name="rigd-panel-exp", daemon=True
        ).start()
        return JSONResponse({"ok": True, "experiment": panel.experiment.doc()})

    async def figure(request: Request) -> Response:
        fig = panel.experiment.figure
        if fig is None or not fig.exists():
            return JSONResponse({"ok": False, "error": "no figure yet"}, status_code=404)
        return FileResponse(fig, headers={"cache-control": "no-store"})

    async def check_token(request: Request) -> Response:
        ok = authorised(request)
        return JSONResponse({"ok": ok}, status_code=200 if ok else 403)

    async def ws(socket: WebSocket) -> None:
        await socket.accept()
        q: asyncio.Queue[str] = asyncio.Queue(WS_QUEUE)
        if panel.stream_info:
            await socket.send_text(json.dumps({"type": "stream", **panel.stream_info}))
        await socket.send_text(panel.last_status)
        panel.queues.add(q)
        try:
            while True:
                await socket.send_text(await q.get())
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        finally:
            panel.queues.discard(q)

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> Any:
        panel.start(asyncio.get_running_loop())
        try:
            yield
        finally:
            panel.stop()

    return Starlette(
        routes=[
            Route("/", index),
            Route("/favicon.ico", no_icon),
            Route("/api/state", state),
            Route("/api/token", check_token),
            Route("/api/command", command, methods=["POST"]),
            Route("/api/experiment", experiment, methods=["GET", "POST"]),
            Route("/api/experiment/figure.png", figure),
            WebSocketRoute("/ws", ws),
            Mount("/static", StaticFiles(directory=STATIC), name="static"),
        ],
        lifespan=lifespan,
    )


def _experiment_args(kind: str, body: dict[str, Any]) -> list[str]:
    """The ``rigd experiment`` arguments from the form (its numbers checked to be numbers; the
    CLI and the daemon check the rest)."""

    def num(key: str, required: bool = False) -> str | None:
        x = body.get(key)
        if x is None or x == "":
            if required:
                raise ValueError(f"{kind} needs {key}")
            return None
        if isinstance(x, bool) or not isinstance(x, int | float | str):
            raise ValueError(f"{key} must be a number")
        try:
            return repr(float(x))
        except ValueError:
            raise ValueError(f"{key} must be a number, got {x!r:.40}") from None

    controller = body.get("controller") or "all"
    if not isinstance(controller, str) or not re.fullmatch(r"[a-z+]+(,[a-z+]+)*", controller):
        raise ValueError("controller is a name, a comma-separated list or all")
    args: list[str] = []
    if kind == "step":
        mm = num("mm", required=True)
        assert mm is not None
        args.append(mm)
        for key, opt in (("from_mm", "--from"), ("hold_s", "--hold")):
            v = num(key)
            if v is not None:
                args += [opt, v]
    else:
        amp, freq = num("amplitude_mm", required=True), num("freq_hz", required=True)
        assert amp is not None and freq is not None
        args += [amp, freq]
        centre = num("centre_mm")
        if centre is not None:
            args += ["--centre", centre]
        cycles = body.get("cycles")
        if cycles is not None:
            if isinstance(cycles, bool) or not isinstance(cycles, int) or cycles < 1:
                raise ValueError("cycles must be a whole number >= 1")
            args += ["--cycles", str(cycles)]
    args += ["--controller", controller]
    return args


def serve(panel: Panel, host: str = "127.0.0.1", port: int = 8765, uds: str | None = None) -> None:
    """Serve until interrupted (uvicorn; ``uds``: a unix socket for a reverse proxy)."""
    import uvicorn

    if uds:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(uds)
    uvicorn.run(
        build_app(panel),
        host=host,
        port=port,
        uds=uds,
        log_level="warning",
        ws="auto",
        lifespan="on",
    )
