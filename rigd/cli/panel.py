"""``rigd panel`` (the web front panel, docs/panel.md) and ``rigd demo`` (the sim daemon, the
four laws' step experiment and the panel, in one command)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket as socketlib
import subprocess
import sys
import tempfile
import time
import webbrowser
from pathlib import Path
from typing import Annotated

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_USAGE, app, fail
from rigd.cli.options import SocketOption
from rigd.client import verbs as client_verbs
from rigd.client.connection import Client, DaemonUnreachableError

DEFAULT_PORT = 8765


def panel_url(host: str, port: int, token: str | None) -> str:
    shown = "127.0.0.1" if host in ("", "0.0.0.0", "::") else host
    if ":" in shown:
        shown = f"[{shown}]"
    return f"http://{shown}:{port}/" + (f"#token={token}" if token else "")


def _token(sock: Path, token_file: Path | None) -> tuple[Path, str]:
    from rigd.panel.token import TokenError, load_or_create, token_path

    path = token_file or token_path(sock)
    try:
        return path, load_or_create(path, group_of=sock if sock.exists() else None)
    except TokenError as exc:
        fail(f"{exc} (--token-file names another place)", EXIT_REFUSED)


HostOption = Annotated[
    str, typer.Option("--host", help="Address to bind (127.0.0.1: this machine only).")
]
PortOption = Annotated[int, typer.Option("--port", help="TCP port.", min=1, max=65535)]


@app.command()
def panel(
    socket: SocketOption = None,
    host: HostOption = "127.0.0.1",
    port: PortOption = DEFAULT_PORT,
    uds: Annotated[
        Path | None,
        typer.Option("--uds", help="Serve on this unix socket instead (behind a reverse proxy)."),
    ] = None,
    every: Annotated[
        int | None,
        typer.Option("--every", help="Stream every Nth tick (default: the daemon's, 5).", min=1),
    ] = None,
    token_file: Annotated[
        Path | None,
        typer.Option(
            "--token-file",
            help="The command token's file (default: panel.token beside the control socket).",
        ),
    ] = None,
    print_url: Annotated[
        bool,
        typer.Option("--print-url", help="Print the URL with the command token, and exit."),
    ] = False,
) -> None:
    """A live front panel in the browser: the scope, the state, the controls (docs/panel.md).

    Its own process, a client of the control socket: viewing needs no token, every command
    does (the URL --print-url prints carries it).
    """
    sock = client_verbs.socket_path(socket)
    token_at, token = _token(sock, token_file)
    if print_url:
        typer.echo(panel_url(host, port, token) if uds is None else f"unix:{uds} #token={token}")
        return
    try:
        from rigd.panel.app import Panel, serve
    except ImportError as exc:
        fail(f"the panel needs the panel extra (pip install 'rigd[panel]'): {exc}", EXIT_USAGE)
    where = f"unix:{uds}" if uds else panel_url(host, port, None)
    typer.echo(f"rigd panel on {where} for {sock}; the command token is in {token_at}", err=True)
    serve(Panel(sock, token, every), host=host, port=port, uds=str(uds) if uds else None)


def _free_port(host: str, port: int) -> int:
    with socketlib.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            s.bind((host, 0))
        return int(s.getsockname()[1])


def _wait_for_daemon(sock: Path, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            fail(f"the sim daemon ended at start-up (exit {proc.returncode})", EXIT_UNREACHABLE)
        with contextlib.suppress(DaemonUnreachableError), Client(sock, timeout_s=2.0) as c:
            if c.request("status").get("ok"):
                return
        time.sleep(0.2)
    fail(f"the sim daemon did not answer on {sock} within {timeout_s:g} s", EXIT_UNREACHABLE)


def _wait_for_panel(host: str, port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        with contextlib.suppress(OSError), socketlib.create_connection((host, port), 0.5):
            return True
        time.sleep(0.1)
    return False


@app.command()
def demo(
    port: Annotated[
        int,
        typer.Option("--port", help="The panel's TCP port (taken: any free one; 0: any).", min=0),
    ] = DEFAULT_PORT,
    to_mm: Annotated[float, typer.Option("--to", help="The step's target in mm.")] = 100.0,
    from_mm: Annotated[float, typer.Option("--from", help="The step's start in mm.")] = 50.0,
    hold: Annotated[float, typer.Option("--hold", help="Seconds recorded after each step.")] = 5.0,
    time_scale: Annotated[
        float, typer.Option("--time-scale", help="Run the simulated rig X times faster.")
    ] = 1.0,
    leave: Annotated[
        bool,
        typer.Option("--exit", help="Shut down after the experiment instead of waiting for ^C."),
    ] = False,
) -> None:
    """The sim daemon, the four controllers' step experiment and the live panel in one go.

    Starts ``rigd run --sim`` on a socket and a recording folder of its own (a temporary
    directory), the panel beside it (opened in the browser where there is a display, else its
    URL printed), then ``rigd experiment step`` with every controller. ^C ends all three.
    """
    if hold <= 0 or time_scale <= 0:
        fail("--hold and --time-scale must be > 0", EXIT_USAGE)
    work = Path(tempfile.mkdtemp(prefix="rigd-demo-"))
    sock = work / "rigd.sock"
    rigd = [sys.executable, "-m", "rigd"]
    procs: list[subprocess.Popen[bytes]] = []
    code = 0
    try:
        daemon = subprocess.Popen(
            [*rigd, "run", "--sim", "--socket", str(sock), "--state-dir", str(work / "runs"),
             "--time-scale", repr(time_scale), "--log-level", "error"],
        )  # fmt: skip
        procs.append(daemon)
        _wait_for_daemon(sock, daemon, 60.0)
        host = "127.0.0.1"
        port = _free_port(host, port)
        panel_proc = subprocess.Popen(
            [*rigd, "panel", "--socket", str(sock), "--host", host, "--port", str(port)]
        )
        procs.append(panel_proc)
        _token_at, token = _token(sock, None)
        url = panel_url(host, port, token)
        if _wait_for_panel(host, port, panel_proc, 30.0):
            shown = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
            if not (shown and webbrowser.open(url)):
                typer.echo(f"panel: {url}")
            else:
                typer.echo(f"panel opened in the browser: {url}")
        else:
            typer.echo("panel: did not start (the panel extra installed?); the experiment runs")
        step = subprocess.run(
            [*rigd, "experiment", "step", repr(to_mm), "--from", repr(from_mm), "--hold",
             repr(hold), "--controller", "all", "--socket", str(sock)],
            check=False,
        )  # fmt: skip
        code = step.returncode
        if not leave:
            typer.echo(f"\nthe daemon and the panel go on ({url}); ^C ends them")
            with contextlib.suppress(KeyboardInterrupt):
                while all(p.poll() is None for p in procs):
                    time.sleep(0.5)
    except KeyboardInterrupt:
        code = 130
    finally:
        with contextlib.suppress(DaemonUnreachableError), Client(sock, timeout_s=10.0) as c:
            c.request("shutdown")
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(15.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        shutil.rmtree(work, ignore_errors=True)
    raise typer.Exit(code)
