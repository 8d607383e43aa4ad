"""The panel in a real browser: Debian's Chromium, headless, driven by Playwright, against a
``rigd run --sim`` daemon and a ``rigd panel`` process. The scope receives samples; a command
without the token is refused (403) and the loop is untouched; ``stop`` with it idles the loop.

Needs the panel extra, playwright and /usr/bin/chromium (.ci/run installs all three)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest

from bench.panel_load import CHROMIUM_ARGS
from rigd.client.connection import Client
from tests.daemon.test_daemon import DEADLINE_S, DaemonProcess

CHROMIUM = "/usr/bin/chromium"

pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[DaemonProcess, str, str]]:
    pytest.importorskip("starlette")
    pytest.importorskip("playwright")
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    tmp = tmp_path_factory.mktemp("panel")
    daemon = DaemonProcess(tmp)
    port = free_port()
    token_file = tmp / "panel.token"
    base = [sys.executable, "-m", "rigd", "panel", "--socket", str(daemon.socket)]
    base += ["--port", str(port), "--token-file", str(token_file)]
    url = subprocess.run(
        [*base, "--print-url"], capture_output=True, text=True, check=True
    ).stdout.strip()
    log = (tmp / "panel.log").open("w")
    panel = subprocess.Popen(base, stdout=log, stderr=log)
    try:
        deadline = time.monotonic() + DEADLINE_S
        while True:
            assert panel.poll() is None, (tmp / "panel.log").read_text()
            try:
                socket.create_connection(("127.0.0.1", port), 1.0).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the panel never listened"
                time.sleep(0.1)
        token = token_file.read_text().strip()
        assert url == f"http://127.0.0.1:{port}/#token={token}"
        yield daemon, url, token
    finally:
        panel.terminate()
        panel.wait(DEADLINE_S)
        log.close()
        daemon.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def wait_page(page: Any, expr: str, what: str) -> Any:
    deadline = time.monotonic() + DEADLINE_S
    while True:
        value = page.evaluate(expr)
        if value:
            return value
        assert time.monotonic() < deadline, f"the page never got to: {what}"
        page.wait_for_timeout(100)


def test_the_scope_streams_and_commands_need_the_token(
    rig: tuple[DaemonProcess, str, str],
) -> None:
    from playwright.sync_api import sync_playwright

    daemon, url, _token = rig
    with Client(daemon.socket) as c:
        assert c.request("move", mm=80.0)["ok"]
    daemon.wait_for("active", lambda s: s["state"] == "active")
    viewer_url = url.split("#", 1)[0]
    with sync_playwright() as p:
        # launch() starts Chromium on a new empty profile of its own (the --user-data-dir the
        # flags above want); it refuses one given as a flag.
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.goto(viewer_url)  # no token: a viewer
            first = wait_page(page, "panelStats.samples > 50 && panelStats", "samples arriving")
            later = wait_page(
                page,
                f"panelStats.samples > {first['samples']} && panelStats.lastT > {first['lastT']}"
                " && panelStats.frames > 1 && panelStats",
                "more samples, later in time, drawn",
            )
            assert later["source"] == "rows"  # the active loop's recorded tick rows
            wait_page(page, "document.getElementById('state').textContent === 'active'", "active")
            assert page.text_content("#access") == "read-only"
            refused = page.evaluate("panelCommand('stop')")
            assert refused["status"] == 403 and not refused["doc"]["ok"]
            # Nothing reached the daemon: the loop is still active (it would idle at once).
            assert daemon.status()["state"] == "active"

            page.goto(url)  # with the token: a controller
            wait_page(page, "document.getElementById('access').textContent === 'control'", "ok")
            done = page.evaluate("panelCommand('stop')")
            assert done["status"] == 200 and done["doc"]["ok"], done
            daemon.wait_for("idle after the panel's stop", lambda s: s["state"] == "idle")
            wait_page(page, "document.getElementById('state').textContent === 'idle'", "idle")
            # The scope goes on while idle, from the status block.
            n = page.evaluate("panelStats.samples")
            source = wait_page(
                page, f"panelStats.samples > {n} && panelStats.source", "idle samples"
            )
            assert source in ("rows", "status")

            # A fault shows as a banner with the daemon's own text.
            with Client(daemon.socket) as c:
                assert c.request("sim", fault="position_nan")["ok"]
            faulted = daemon.wait_for("a fault", lambda s: s["state"] == "fault")
            banner = wait_page(
                page,
                "!document.getElementById('fault').hidden && "
                "document.getElementById('fault').textContent",
                "the fault banner",
            )
            assert banner == "FAULT: " + faulted["fault"]["reason"]
            with Client(daemon.socket) as c:
                assert c.request("sim", fault="clear")["ok"]
            cleared = page.evaluate("panelCommand('reset')")
            assert cleared["status"] == 200 and cleared["doc"]["ok"], cleared
            wait_page(page, "document.getElementById('fault').hidden", "the banner gone")
        finally:
            browser.close()
