"""Prometheus metrics: the status verb's raw bins, the text parsed back with prometheus_client's
own parser, `rigd exporter` over HTTP and `rigd status --format prometheus`."""

from __future__ import annotations

import signal
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from rigd.cli import app
from rigd.cli.metrics import fetch_status, serve
from rigd.client.connection import Client
from rigd.config.load import Config
from rigd.daemon.metrics import histogram_buckets, render
from rigd.daemon.params import DaemonConfig
from tests.daemon.socket.test_requests import Running

pytest.importorskip("prometheus_client")
from prometheus_client.openmetrics import parser as om_parser
from prometheus_client.parser import text_string_to_metric_families


def families(text: str) -> dict[str, Any]:
    """Parsed with prometheus_client's parser for the format the text is in."""
    if text.endswith("# EOF\n"):
        return {f.name: f for f in om_parser.text_string_to_metric_families(text)}
    return {f.name: f for f in text_string_to_metric_families(text)}


def value(fams: dict[str, Any], name: str, sample: str | None = None, **labels: str) -> float:
    for s in fams[name].samples:
        if (sample is None or s.name == sample) and all(
            s.labels.get(k) == v for k, v in labels.items()
        ):
            return float(s.value)
    raise KeyError((name, sample, labels))


@pytest.fixture
def stopped(cfg: Config, tmp_path: Path) -> Iterator[Running]:
    """A loop that ran ~100 ticks and stopped, its server still answering: the bins hold still."""
    sock = tmp_path / "rigd.sock"
    with Running(cfg, sock, DaemonConfig(reply_timeout_s=1.0)) as r:
        with Client(sock) as c:
            deadline = time.monotonic() + 10.0
            while c.request("status")["status"]["tick"] < 100 and time.monotonic() < deadline:
                time.sleep(0.02)
        r.loop.request_stop()
        r.thread.join(5.0)
        yield r


def test_status_bins_are_the_nonzero_bins_of_each_histogram(stopped: Running) -> None:
    with Client(stopped.server.path) as c:
        s = c.request("status", bins=True)["status"]
        plain = c.request("status")["status"]
        bad = c.request("status", bins=1)
    assert "timing_bins" not in plain
    assert not bad["ok"] and "'bins' must be true or false" in bad["error"]
    raw = s["timing_bins"]
    assert raw["bin_s"] == 1e-6 and raw["nbins"] == 20_000
    for key in ("period_s", "lateness_s", "compute_s"):
        index, count = raw[key]["index"], raw[key]["count"]
        assert len(index) == len(count) and all(n > 0 for n in count)
        assert index == sorted(index) and all(0 <= k <= 20_000 for k in index)
        assert sum(count) == s["timing"][key]["count"] > 0
        # The p99 the status reports is the upper edge of a bin that holds ticks.
        p99 = s["timing"][key]["p99"]
        assert (
            any(abs((k + 1) * 1e-6 - p99) < 1e-12 for k in index) or p99 == s["timing"][key]["max"]
        )


def test_histogram_buckets_are_exact_at_whole_microseconds() -> None:
    bins = {"index": [3, 999, 1000, 20_000], "count": [1, 2, 4, 8]}
    buckets, total = histogram_buckets(bins, 1e-6, 20_000, edges_us=(10, 1000, 1001, 20_000))
    assert buckets == [("1e-05", 1.0), ("0.001", 3.0), ("0.001001", 7.0), ("0.02", 7.0),
                       ("+Inf", 15.0)]  # fmt: skip
    assert total == pytest.approx(1 * 3.5e-6 + 2 * 999.5e-6 + 4 * 1000.5e-6 + 8 * 0.02)


def test_rendered_status_parses_with_prometheus_client(stopped: Running) -> None:
    s = fetch_status(stopped.server.path)
    assert s is not None
    s["recording"] = {"enabled": True, "recording": True, "rows_written": 12,
                      "rows_dropped_total": 1, "rows_lost_total": 0, "rows_pending": 3,
                      "total_mb": 1.5, "max_total_mb": 4.0, "pruned_runs": 3,
                      "pruned_mb": 2.25, "disk_full": True}  # fmt: skip
    s["faults_by_kind"] = {"limit": 2, "stall": 1}
    assert s["position_mm"] is not None  # the loop ran: real readings
    s["pressure_a_kpa"], s["pressure_b_kpa"] = 310.5, None  # one chamber unread: no sample
    for text in (render(s), render(s, openmetrics=True)):
        f = families(text)
        assert value(f, "rigd_up") == 1.0
        assert value(f, "rigd_state", rigd_state="idle") == 1.0
        assert value(f, "rigd_state", rigd_state="fault") == 0.0
        assert value(f, "rigd_controller", controller="pid") == 1.0
        assert value(f, "rigd_ticks", "rigd_ticks_total") == s["tick"]
        for name, key in (("rigd_tick_lateness_seconds", "lateness_s"),
                          ("rigd_tick_compute_seconds", "compute_s"),
                          ("rigd_tick_period_seconds", "period_s")):  # fmt: skip
            assert f[name].type == "histogram"
            n = s["timing"][key]["count"]
            assert value(f, name, name + "_bucket", le="+Inf") == n
            assert value(f, name, name + "_count") == n
            buckets = [x.value for x in f[name].samples if x.name == name + "_bucket"]
            assert buckets == sorted(buckets)
        assert value(f, "rigd_overruns", "rigd_overruns_total") == s["timing"]["overruns"]
        assert value(f, "rigd_faults_by_kind", kind="limit") == 2.0
        assert value(f, "rigd_pressure_kpa", chamber="a") == 310.5
        assert [x.labels for x in f["rigd_pressure_kpa"].samples] == [{"chamber": "a"}]
        assert value(f, "rigd_position_mm") == pytest.approx(s["position_mm"])
        assert value(f, "rigd_valve_volts") == pytest.approx(s["valve_v"])
        assert value(f, "rigd_recorder_run_rows_written") == 12.0
        assert value(f, "rigd_recorder_rows_dropped", "rigd_recorder_rows_dropped_total") == 1.0
        assert value(f, "rigd_recorder_held_bytes") == 1.5e6
        assert value(f, "rigd_recorder_max_held_bytes") == 4e6
        assert value(f, "rigd_recorder_pruned_runs", "rigd_recorder_pruned_runs_total") == 3.0
        assert value(f, "rigd_recorder_pruned_bytes", "rigd_recorder_pruned_bytes_total") == 2.25e6
        assert value(f, "rigd_recorder_disk_full") == 1.0
        assert value(f, "rigd_api_requests", "rigd_api_requests_total") >= 1.0
        assert "rigd_setpoint_mm" not in f  # idle: no setpoint, no sample (not NaN)


def test_exporter_serves_metrics_over_http(stopped: Running, tmp_path: Path) -> None:
    stop = threading.Event()
    bound: list[int] = []
    for sock, up in ((stopped.server.path, 1.0), (tmp_path / "absent.sock", 0.0)):
        got = threading.Event()
        t = threading.Thread(
            target=serve,
            args=("127.0.0.1", 0, sock, stop, lambda p, got=got: (bound.append(p), got.set())),
        )
        t.start()
        try:
            assert got.wait(5.0)
            with urllib.request.urlopen(f"http://127.0.0.1:{bound[-1]}/metrics", timeout=5) as r:
                f = families(r.read().decode())
            assert value(f, "rigd_up") == up
            assert ("rigd_ticks" in f) == bool(up)
        finally:
            stop.set()
            t.join(5.0)
            stop.clear()


def test_status_format_prometheus(stopped: Running, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["status", "--format", "prometheus", "-s", str(stopped.server.path)]
    )
    assert res.exit_code == 0, res.output
    assert value(families(res.output), "rigd_up") == 1.0
    absent = CliRunner().invoke(
        app, ["status", "--format", "prometheus", "-s", str(tmp_path / "x")]
    )
    assert absent.exit_code == 0 and value(families(absent.output), "rigd_up") == 0.0
    bad = CliRunner().invoke(app, ["status", "--format", "xml", "-s", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "unknown --format 'xml'" in bad.output


def test_exporter_needs_a_port(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["exporter", "-s", str(tmp_path / "x")])
    assert res.exit_code == 2 and "daemon.metrics_port" in res.output


def test_grafana_dashboard_uses_only_metrics_the_exporter_serves(stopped: Running) -> None:
    import json
    import re

    dash = json.loads(
        (Path(__file__).resolve().parents[2] / "docs" / "grafana-rigd.json").read_text()
    )
    s = fetch_status(stopped.server.path)
    assert s is not None
    s["recording"] = {"enabled": True, "rows_written": 0, "rows_dropped_total": 0,
                      "rows_lost_total": 0, "rows_pending": 0, "total_mb": 0.0,
                      "max_total_mb": 4.0, "pruned_runs": 0, "pruned_mb": 0.0,
                      "disk_full": False}  # fmt: skip
    s["faults_by_kind"] = {"limit": 1}
    s["setpoint_mm"] = s["target_mm"] = s["pressure_a_kpa"] = 100.0
    # What the two-process daemon adds (the in-process loop here has no core process).
    s["core"] = {"alive": True, "ticking": True, "last_tick_s_ago": 0.0}
    names = {x.name for f in text_string_to_metric_families(render(s)) for x in f.samples}
    used = {
        m
        for p in dash["panels"]
        for t in p["targets"]
        for m in re.findall(r"\brigd_[a-z_]+", t["expr"])
    }
    assert used and used <= names, used - names


def test_a_tripped_watchdog_is_a_gauge(stopped: Running) -> None:
    s = fetch_status(stopped.server.path)
    assert s is not None
    for tripped, value in ((False, 0.0), (True, 1.0)):
        s["core"] = {"alive": not tripped, "ticking": False, "watchdog": {"tripped": tripped}}
        samples = {
            x.name: x.value for f in text_string_to_metric_families(render(s)) for x in f.samples
        }
        assert samples["rigd_core_watchdog_tripped"] == value


def test_exporter_finds_the_socket_where_the_daemon_binds_it(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import rigd.cli.metrics as metrics_cli

    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "rt"))
    monkeypatch.delenv("RIGD_SOCKET", raising=False)
    asked: list[Path] = []
    monkeypatch.setattr(
        metrics_cli, "serve", lambda addr, port, sock, stop, ready: asked.append(sock)
    )
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    res = CliRunner().invoke(app, ["exporter", "--port", "0"])
    assert res.exit_code == 0, res.output
    assert asked == [tmp_path / "rt" / "rigd.sock"]  # the runtime directory, as rigd run's
    # Its signal handlers go with it (a later test in this process expects the defaults).
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
