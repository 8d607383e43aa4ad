"""``rigd exporter``: the daemon's status as Prometheus metrics over HTTP (docs/metrics.md)."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Annotated, Any

import typer

from rigd.cli.app import EXIT_USAGE, app, fail, load_or_exit
from rigd.cli.options import ConfigOption, SocketOption
from rigd.client.connection import Client, DaemonUnreachableError
from rigd.protocol import socket_path


def fetch_status(path: Path, timeout_s: float = 2.0) -> dict[str, Any] | None:
    """The daemon's status with the raw timing bins; None when it does not answer."""
    try:
        with Client(path, timeout_s=timeout_s) as client:
            reply = client.request("status", bins=True)
    except (DaemonUnreachableError, OSError, ValueError):
        return None
    if not reply.get("ok"):
        return None
    status: dict[str, Any] = reply["status"]
    return status


def serve(address: str, port: int, sock: Path, stop: threading.Event, ready: Any = None) -> None:
    """Serve ``/metrics`` on ``address:port`` until ``stop`` is set; each scrape asks the daemon
    once. ``ready(port)`` is called with the bound port (0 picks a free one)."""
    from rigd.daemon.metrics import MetricsUnavailableError, StatusCollector, _client

    try:
        pc = _client()
    except MetricsUnavailableError as exc:
        fail(str(exc), EXIT_USAGE)
    registry = pc.CollectorRegistry(auto_describe=False)
    registry.register(StatusCollector(lambda: fetch_status(sock)))
    server, thread = pc.start_http_server(port, addr=address, registry=registry)
    try:
        if ready is not None:
            ready(server.server_address[1])
        stop.wait()
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5.0)


@app.command()
def exporter(
    port: Annotated[
        int | None,
        typer.Option("--port", help="TCP port (default: daemon.metrics_port).", show_default=False),
    ] = None,
    address: Annotated[
        str | None,
        typer.Option(
            "--address",
            help="Address to listen on (default: daemon.metrics_address, 127.0.0.1).",
            show_default=False,
        ),
    ] = None,
    socket: SocketOption = None,
    config: ConfigOption = None,
) -> None:
    """Serve the daemon's status as Prometheus metrics on http://ADDRESS:PORT/metrics.

    A client of the control socket like ``rigd status``: each scrape is one status request,
    nothing runs in the daemon. Needs the extra ``metrics`` (prometheus_client).
    """
    dcfg = load_or_exit(config).daemon
    port = port if port is not None else dcfg.metrics_port
    if port is None:
        fail("no port: give --port or set daemon.metrics_port in daemon.yaml", EXIT_USAGE)
    if not 0 <= port <= 65535:
        fail(f"--port must be 0..65535, got {port}", EXIT_USAGE)
    addr = address or dcfg.metrics_address
    sock = socket_path(socket, dcfg.socket_path)
    stop = threading.Event()
    # Restored at the end: the command can run inside another program (a test, a notebook).
    previous = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)
    }

    def ready(bound: int) -> None:
        typer.echo(f"rigd exporter: http://{addr}:{bound}/metrics (daemon socket {sock})", err=True)

    try:
        serve(addr, port, sock, stop, ready)
    except OSError as exc:
        fail(f"cannot listen on {addr}:{port}: {exc.strerror or exc}", 1)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
