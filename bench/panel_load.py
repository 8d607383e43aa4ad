"""The panel's loads for ``bench panel``, in a process of their own until stdin closes.

``streams N``: N clients of the ``stream`` verb at full rate (every tick), each reading as fast as
it can. ``browsers N``: a ``rigd panel`` process and N headless Chromium pages on it (Playwright
driving /usr/bin/chromium), each drawing its scope. Prints ``ready`` once every client has
data, then on stdin's end one JSON line: what the clients received.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from rigd.client import stream as client_stream

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def streams(sock: Path, n: int) -> dict[str, Any]:
    got = [0] * n
    dropped = [0] * n
    stop = threading.Event()
    started = threading.Barrier(n + 1)

    def reader(k: int) -> None:
        first = True
        for msg in client_stream.rows(sock, every=1):
            if first:
                first = False
                started.wait()
                continue
            got[k] += len(msg.get("rows", []))
            dropped[k] = int(msg.get("dropped", 0))
            if stop.is_set():
                return

    threads = [threading.Thread(target=reader, args=(k,), daemon=True) for k in range(n)]
    for t in threads:
        t.start()
    started.wait()
    t0 = time.monotonic()
    print("ready", flush=True)
    sys.stdin.read()
    stop.set()
    seconds = time.monotonic() - t0
    return {"kind": "streams", "clients": n, "seconds": seconds, "rows": got, "dropped": dropped}


def browsers(sock: Path, n: int) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    panel = subprocess.Popen(
        [sys.executable, "-m", "rigd", "panel", "--socket", str(sock), "--port", str(port),
         "--token-file", str(sock.parent / "panel.token")],
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60.0
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), 1.0).close()
                break
            except OSError:
                if time.monotonic() > deadline or panel.poll() is not None:
                    raise SystemExit("the panel did not start") from None
                time.sleep(0.1)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            pages = [browser.new_page() for _ in range(n)]
            for page in pages:
                page.goto(f"http://127.0.0.1:{port}/")
            for page in pages:
                page.wait_for_function("panelStats.samples > 100 && panelStats.frames > 5")
            before = [page.evaluate("panelStats") for page in pages]
            t0 = time.monotonic()
            print("ready", flush=True)
            sys.stdin.read()
            after = [page.evaluate("panelStats") for page in pages]
            seconds = time.monotonic() - t0
            browser.close()
    finally:
        panel.terminate()
        panel.wait(30)
    return {
        "kind": "browsers",
        "clients": n,
        "seconds": seconds,
        "samples": [a["samples"] - b["samples"] for a, b in zip(after, before, strict=True)],
        "frames": [a["frames"] - b["frames"] for a, b in zip(after, before, strict=True)],
    }


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.panel_load")
    ap.add_argument("kind", choices=("streams", "browsers"))
    ap.add_argument("--socket", type=Path, required=True)
    ap.add_argument("--clients", type=int, default=3)
    a = ap.parse_args()
    doc = (streams if a.kind == "streams" else browsers)(a.socket, a.clients)
    print(json.dumps(doc), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
