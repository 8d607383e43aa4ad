"""The benchmark suite's logic (never its timings): parsers, the peers' closed loop, the runner."""

from __future__ import annotations

import math
import sys
import types
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import signal

import bench.__main__ as runner
from bench.bench_loop import Percentiles, parse_cyclictest
from bench.bench_sim import LINEAR_STEP_MM, closed_loop, linear_config, linear_gains, rigd_run
from bench.common import BenchUnavailable, percentile, table
from rigd.config.load import Config

CYCLICTEST_OUT = """\
# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000001 000002
000002 000005
000003 000090
000004 000002
# Total: 000000099
# Min Latencies: 00001
# Avg Latencies: 00003
# Max Latencies: 12345
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00042
"""


def test_parse_cyclictest_percentiles_from_histogram() -> None:
    p = parse_cyclictest(CYCLICTEST_OUT)
    # 100 samples: 2 at 1 µs, 5 at 2, 90 at 3, 2 at 4, 1 overflow (beyond the histogram).
    assert p.count == 100
    assert p.p50_us == 3.0
    assert p.p99_us == 4.0  # rank 99: 2 + 5 + 90 + 2 = 99
    assert p.max_us == 12345.0


def test_parse_cyclictest_percentile_among_overflows_is_inf() -> None:
    text = "000000 000001\n# Max Latencies: 00500\n# Histogram Overflows: 00009\n"
    p = parse_cyclictest(text)
    assert p.count == 10
    assert p.p50_us == math.inf
    assert p.max_us == 500.0


def test_parse_cyclictest_without_histogram_is_an_error() -> None:
    with pytest.raises(ValueError, match="no histogram"):
        parse_cyclictest("# Max Latencies: 00010\n")


def test_percentile_nearest_rank_and_from_seconds() -> None:
    values = sorted(float(v) for v in range(1, 101))
    assert percentile(values, 50) == 50.0
    assert percentile(values, 99) == 99.0
    assert percentile(values, 100) == 100.0
    p = Percentiles.of_seconds([3e-6, 1e-6, 2e-6])
    assert (p.count, p.p50_us, p.max_us) == (3, pytest.approx(2.0), pytest.approx(3.0))


def test_table_aligns_columns() -> None:
    text = table("T", ("name", "x"), [("a", 1.5), ("longer", 1234.0)])
    lines = text.splitlines()
    assert lines[0] == "T"
    assert lines[3].startswith("a ") and lines[3].endswith("1.50")
    assert lines[4].endswith("1,234")
    assert len({len(line) for line in lines[1:]}) == 1


def test_peers_closed_loop_is_rigds_pid_on_the_identified_plant(cfg: Config) -> None:
    """The discrete closed loop given to dlsim reproduces rigd's runner tick for tick."""
    lin, gains = linear_config(cfg), linear_gains(cfg)
    a, b, c, d, dt = closed_loop(lin, gains)
    duration_s = 2.0
    trace = rigd_run(lin, "pid", LINEAR_STEP_MM, duration_s, "identified", gains)
    n = len(trace)
    mm_per_v = lin.rig.position.mm_per_v
    r_v = np.full(n, LINEAR_STEP_MM / mm_per_v)
    _, y, _ = signal.dlsim((a, b, c, d, dt), r_v, np.arange(n) * dt, [0, 0, 0, 0, r_v[0]])
    assert np.max(np.abs(mm_per_v * y[:, 0] - trace["position_mm"])) < 1e-9
    assert np.max(np.abs(y[:, 1] - trace["u_v"])) < 1e-9
    # It is a real closed loop: the piston moved towards the target.
    assert trace["position_mm"][-1] > 0.5 * LINEAR_STEP_MM


def test_runner_lists_and_rejects_unknown_names(capsys: pytest.CaptureFixture[str]) -> None:
    assert runner.main(["--list"]) == 0
    listed = capsys.readouterr().out.split()
    assert {"controllers", "sim", "loop", "memory"} <= set(listed)
    assert runner.main(["no-such-bench"]) == 2
    assert "unknown benchmark no-such-bench" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("body", "why"),
    [
        ("raise BenchUnavailable('cyclictest not found')", "cyclictest not found"),
        ("return 3", "main() returned 3"),
        ("raise RuntimeError('boom')", "RuntimeError: boom"),
    ],
)
def test_runner_reports_a_benchmark_that_could_not_run(
    monkeypatch: pytest.MonkeyPatch, body: str, why: str
) -> None:
    mod = types.ModuleType("bench.bench_fake")
    exec(
        f"def main(argv=None):\n    {body}\n", {"BenchUnavailable": BenchUnavailable}, mod.__dict__
    )
    monkeypatch.setitem(sys.modules, "bench.bench_fake", mod)
    assert runner.run_one("fake", quick=True) == why


def test_runner_passes_quick_to_main_with_argv_and_calls_bare_main(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    seen: list[object] = []
    with_argv = types.ModuleType("bench.bench_a")
    with_argv.main = lambda argv=None: seen.append(argv)  # type: ignore[attr-defined]
    bare = types.ModuleType("bench.bench_b")
    bare.main = lambda: seen.append("bare")  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "bench.bench_a", with_argv)
    monkeypatch.setitem(sys.modules, "bench.bench_b", bare)
    assert runner.run_one("a", quick=True) is None
    assert runner.run_one("b", quick=True) is None
    assert seen == [["--quick"], "bare"]


def test_memory_growth_is_the_least_squares_slope_per_hour() -> None:
    from bench.bench_memory import slope_per_hour

    ts = [0.0, 10.0, 20.0, 30.0]
    assert slope_per_hour(ts, [100.0, 101.0, 102.0, 103.0]) == pytest.approx(360.0)
    assert slope_per_hour(ts, [5.0] * 4) == 0.0
    assert math.isnan(slope_per_hour([1.0], [1.0]))


def test_daemon_config_copy_merges_overrides(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bench.daemon import write_config

    src = tmp_path / "src"
    src.mkdir()
    (src / "rig.yaml").write_text("rig:\n  loop_rate_hz: 1000.0\n  stroke_mm: 304.8\n")
    (src / "sim.yaml").write_text("sim:\n  plant: identified\n  sensors:\n    seed: 3\n")
    monkeypatch.setenv("RIGD_CONFIG", str(src))
    dest = write_config(
        tmp_path / "dest",
        {"sim": {"sensors": {"adc_bits": 0}}, "extra": {"k": None}},
    )
    sim = yaml.safe_load((dest / "sim.yaml").read_text())["sim"]
    assert sim == {"plant": "identified", "sensors": {"seed": 3, "adc_bits": 0}}
    assert yaml.safe_load((dest / "rig.yaml").read_text()) == yaml.safe_load(
        (src / "rig.yaml").read_text()
    )
    assert yaml.safe_load((dest / "bench.yaml").read_text()) == {"extra": {"k": None}}


# -- the load scenarios of `bench loop` (bench/loop_load.py, bench/load.py) ---------------------


def _status_doc(
    missed: int = 3,
    late_p99_s: float | None = 2.5e-5,
    comp_p99_s: float | None = 8e-5,
    state: str = "active",
    ticking: bool = True,
) -> dict[str, object]:
    """A status document shaped as the daemon's (only what the load scenarios read)."""
    return {
        "state": state,
        "fault": {"reason": "more than 100 overruns within 10 s"} if state == "fault" else None,
        "timing": {
            "lateness_s": {"p50": 1e-6, "p99": late_p99_s, "max": 4e-3, "count": 10000},
            "compute_s": {"p50": 4e-5, "p99": comp_p99_s, "max": 6e-4, "count": 10000},
            "missed_periods": missed,
        },
        "core": {"ticking": ticking, "message": None if ticking else "no tick for 1.0 s"},
    }


def test_round_figures_from_the_cores_status() -> None:
    from bench.loop_load import RoundFigures

    r = RoundFigures.from_status(_status_doc())
    assert (r.ticks, r.missed) == (10000, 3)
    assert r.late_p99_us == pytest.approx(25.0)
    assert r.comp_p99_us == pytest.approx(80.0)
    assert (r.late_max_us, r.comp_max_us) == (pytest.approx(4000.0), pytest.approx(600.0))
    assert r.values() == (3.0, pytest.approx(25.0), pytest.approx(80.0))
    assert r.note == ""
    empty = RoundFigures.from_status(_status_doc(late_p99_s=None))
    assert math.isnan(empty.late_p99_us)
    bad = RoundFigures.from_status(_status_doc(state="fault", ticking=False))
    assert "state fault" in bad.note
    assert "fault: more than 100 overruns" in bad.note
    assert "core not ticking: no tick for 1.0 s" in bad.note


def test_ratio_loaded_over_quiet() -> None:
    from bench.loop_load import ratio

    assert ratio(30.0, 20.0) == pytest.approx(1.5)
    assert ratio(0.0, 0.0) == 1.0  # none missed either way: no change
    assert ratio(2.0, 0.0) == math.inf
    assert ratio(0.0, 4.0) == 0.0
    assert math.isnan(ratio(math.nan, 1.0))


def test_comparison_takes_the_ratio_of_the_medians_over_rounds() -> None:
    from bench.loop_load import Comparison, RoundFigures

    def rf(missed: int, late: float, comp: float) -> RoundFigures:
        return RoundFigures(10000, missed, late, 0.0, comp, 0.0)

    c = Comparison(
        "x",
        quiet=[rf(0, 10.0, 50.0), rf(4, 30.0, 70.0), rf(2, 20.0, 60.0)],
        loaded=[rf(2, 24.0, 200.0), rf(0, 23.0, 66.0), rf(9, 25.0, 59.0)],
    )
    assert c.medians(False) == (2.0, 20.0, 60.0)
    assert c.medians(True) == (2.0, 24.0, 66.0)
    # Not the median of the per-round ratios (those would be 1.2, 0.77, 0.94 for lateness).
    assert c.ratios() == (1.0, pytest.approx(1.2), pytest.approx(1.1))
    assert c.meets(1.2) == (True, True, True)
    assert c.meets(1.15) == (True, False, True)
    even = Comparison("y", quiet=[rf(1, 10.0, 1.0), rf(3, 20.0, 1.0)], loaded=[rf(0, 9.0, 1.0)])
    assert even.medians(False) == (2.0, 15.0, 1.0)
    nothing = Comparison("z")
    assert all(math.isnan(v) for v in nothing.ratios())
    assert nothing.meets() == (False, False, False)


def test_load_tables_interleave_rounds_and_judge_each_ratio() -> None:
    from bench.loop_load import Comparison, RoundFigures, rounds_table, summary_table

    def rf(late: float) -> RoundFigures:
        return RoundFigures(1000, 0, late, 0.0, 50.0, 0.0)

    c = Comparison("(a) poll", quiet=[rf(10.0), rf(11.0)], loaded=[rf(20.0), rf(21.0)])
    body = rounds_table([c], 10.0).splitlines()[3:]
    kinds = [line.split()[3] for line in body]
    assert kinds == ["quiet", "loaded", "quiet", "loaded"]
    assert [line.split()[2] for line in body] == ["1", "1", "2", "2"]
    summary = summary_table([c], 1.2).splitlines()
    assert "<= 1.2?" in summary[1]
    row = summary[3]
    assert row.startswith("(a) poll")
    assert "1.95" in row  # median 20.5 / median 10.5
    assert row.endswith("yes / NO / yes")


def test_bad_input_corpus_is_refused_by_the_request_parser() -> None:
    from bench.load import bad_input_corpus
    from rigd.daemon.server import RequestError, parse_request

    corpus = bad_input_corpus()
    kinds = {kind for kind, _ in corpus}
    assert kinds == {
        "2000 [",
        "400-digit integer",
        "invalid UTF-8",
        "UTF-16 text",
        "NaN literal",
        "random bytes",
    }
    assert corpus == bad_input_corpus()  # seeded: the same corpus every run
    expected = {
        "2000 [": "nested deeper",
        "400-digit integer": "400 digits is outside the float range",
        "invalid UTF-8": "not valid UTF-8",
        "NaN literal": "not a JSON number",
    }
    for kind, line in corpus:
        assert b"\n" not in line and line.strip(), kind  # exactly one request line each
        assert len(line) <= 4096, kind  # within daemon.max_request_bytes: parsed, not cut off
        try:
            value = parse_request(line)
        except RequestError as exc:
            if kind in expected:
                assert expected[kind] in str(exc), (kind, str(exc))
            elif kind == "UTF-16 text":
                assert "byte-order mark" in str(exc) or "NUL" in str(exc)
        else:
            assert kind == "random bytes" and not isinstance(value, dict)


def test_load_summary_counts_merge_and_round_trip() -> None:
    from bench.load import LoadSummary
    from bench.loop_load import describe

    a = LoadSummary("bad-input", seconds=2.0, requests=3)
    a.add_reply({"ok": False, "error": "bad JSON: Expecting value"}, 0.001)
    a.add_reply({"ok": False, "error": "internal error: OverflowError()"}, 0.004)
    a.add_reply({"ok": True}, 0.002)
    b = LoadSummary("bad-input", requests=1, failures=1, reconnects=1)
    a.merge(b)
    assert (a.requests, a.replies, a.ok, a.errors, a.internal_errors) == (4, 3, 1, 2, 1)
    assert (a.failures, a.reconnects) == (1, 1)
    assert a.reply_s_max == pytest.approx(0.004)
    assert a.first_errors == ["bad JSON: Expecting value", "internal error: OverflowError()"]
    assert LoadSummary.from_json(a.to_json()) == a
    assert a.rate() == pytest.approx(2.0)
    text = describe(a)
    assert "4 bad-input requests in 2.0 s (2.0/s): 1 ok, 2 error replies, 1 unanswered" in text
    assert "1 internal errors" in text
    with pytest.raises(ValueError, match="not a load summary"):
        LoadSummary.from_json('{"kind": "nonsense"}')


@pytest.mark.slow
def test_load_scenarios_drive_a_real_daemon() -> None:
    """Every load scenario's rounds on one ``rigd run --sim``; the bad-input load gets an error
    reply for every line and the core goes on ticking (its figures are not judged here)."""
    from bench.bench_loop import CLIENT_LIMITS
    from bench.daemon import Daemon
    from bench.loop_load import LoadProcess, load_scenarios, run_rounds

    with Daemon(overrides={"daemon": dict(CLIENT_LIMITS)}) as d:
        for s in load_scenarios():
            c = run_rounds(s, d, 100.0, window_s=0.3, rounds=1, settle_s=0.2)
            assert len(c.quiet) == len(c.loaded) == len(c.load_notes) == 1
            for r in (*c.quiet, *c.loaded):
                assert r.ticks > 0 and r.note == "", (s.name, r)
            note = c.load_notes[0]
            if "bad-input" in note:
                assert ": 0 ok, " in note and " 0 unanswered" in note, note
            elif "record" not in s.name:
                assert " 0 error replies, 0 unanswered" in note, note
            else:
                assert note.startswith("recorded ") and " 0 lost" in note, note
        bad = LoadProcess(d, "bad-input")
        bad.stop()
        summary = bad.summary
        assert summary is not None and summary.requests > 0
        assert summary.replies == summary.errors == summary.requests
        assert summary.internal_errors == summary.failures == summary.ok == 0
        st = d.status()
        assert st["core"]["ticking"] and st["state"] == "active"


# -- bench/pacer.py --------------------------------------------------------------------------------
def test_cyclictest_floor_counts_whole_periods_lost_per_wake_up() -> None:
    from bench.pacer import cyclictest_lost

    # 200 µs interval: 90 wake-ups on time, 7 late by 250 µs (1 period lost each), 2 by 450 µs
    # (2 each), one beyond the 1000 µs histogram (at least 5).
    text = "\n".join(
        [
            "# /dev/cpu_dma_latency set to 0us",
            "000020 000090",
            "000250 000007",
            "000450 000002",
            "# Total: 000000099",
            "# Histogram Overflows: 00001",
        ]
    )
    pct, late = cyclictest_lost(text, period_us=200, hist_max_us=1000)
    lost = 7 * 1 + 2 * 2 + 1 * 5
    assert pct == pytest.approx(100.0 * lost / (100 + lost))
    assert late == 10


def test_missed_periods_are_split_by_the_wake_up_before_them() -> None:
    from bench.pacer import missed_by_wake

    period = 200e-6
    late = [0.0, 300e-6, 0.0, 5e-3, 0.0, 50e-6, 0.0]
    missed = [0, 0, 1, 0, 24, 0, 1]  # after a 1.5-period, a 25-period and a 0.25-period wake
    assert missed_by_wake(late, missed, period) == [1, 1, 24]
    assert missed_by_wake(late, [0] * 7, period) == [0, 0, 0]


def test_pacer_rows_pair_old_with_new_and_alternate_the_pair_order() -> None:
    from bench.pacer import OLD_SPIN_US, ablations, extras, pacings, round_order
    from rigd.platform.rt import RealtimeParams

    rows = pacings()
    assert len(rows) == 8
    for old, new in zip(rows[::2], rows[1::2], strict=True):
        assert (old.hz, old.policy) == (new.hz, new.policy)
        assert (old.spin_us, old.slack_ns, old.late_run) == (OLD_SPIN_US, None, 0.0)
        assert (new.spin_us, new.slack_ns) == (None, 1)
        assert "old" in old.label and "new" in new.label
    assert round_order(0) == rows + extras()
    odd = round_order(1)[: len(rows)]
    assert odd[::2] == rows[1::2] and odd[1::2] == rows[::2]
    assert [p.cpu_latency_us for p in extras()] == [0] * 4 and "cpu_dma_latency" in extras()[
        0
    ].label
    # Every row's realtime section is one the config accepts, and new is what ships.
    for p in rows + extras() + ablations():
        RealtimeParams(**p.realtime())
    shipped = RealtimeParams()
    new = rows[1].realtime()
    assert (shipped.timer_slack_ns, shipped.pacer_spin_us, shipped.pacer_late_run) == (
        new["timer_slack_ns"],
        new["pacer_spin_us"],
        new["pacer_late_run"],
    )


def test_the_loop_bench_runs_without_cyclictest_and_leaves_its_columns_empty(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from bench import bench_loop

    real_which = shutil.which
    monkeypatch.setattr(
        bench_loop.shutil, "which", lambda name: None if name == "cyclictest" else real_which(name)
    )
    figs = bench_loop.LoopFigures(
        Percentiles(10, 1.0, 2.0, 3.0), Percentiles(10, 4.0, 5.0, 6.0), 0, 12.5
    )
    scenario = bench_loop.Scenario("fake", lambda duration_s: figs)
    why = bench_loop.cyclictest_missing()
    assert why is not None and "rt-tests" in why
    # With cyclictest asked for, every scenario is refused: it is not there.
    rows: list[Sequence[object]] = []
    failed = bench_loop._measure_all([scenario], 0.01, rows, [])
    assert rows == [] and "cyclictest not found" in failed[0]
    # Without it, the scenario's own figures, the cyclictest columns empty.
    failed = bench_loop._measure_all([scenario], 0.01, rows, [], cyclictest=False)
    assert failed == [] and rows == [("fake", 10, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0, 12.5, *[""] * 4)]
    bench_loop._print_table(True, 10.0, "pneumatic", rows, [why], cyclictest=False)
    out = capsys.readouterr().out
    assert "cyclictest is not installed: its columns (ct) are empty" in out and why in out
