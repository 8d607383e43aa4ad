"""Prometheus metrics from the daemon's status (``rigd exporter``, ``rigd status --format
prometheus``).

Everything here works on the status document the control socket returns (``status`` with
``bins: true``), so the metrics cost the real-time core nothing: the exporter is a client like
``rigd status``. The metric names, types and units are listed in docs/metrics.md.

``prometheus_client`` is the optional extra ``metrics``; it is imported when metrics are made,
not when this module is.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from prometheus_client.metrics_core import Metric

PREFIX = "rigd"

# Bucket upper edges of the timing histograms, µs. Whole µs, so each bucket's count is exact:
# the loop's bin k holds durations in [k, k+1) µs. Dense around the 1 ms period of a 1 kHz loop.
BUCKETS_US: tuple[int, ...] = (
    10, 20, 50, 100, 200, 300, 500, 700, 800, 900, 950, 1000, 1050, 1100, 1200, 1500,
    2000, 3000, 5000, 10000, 20000,
)  # fmt: skip

STATES = ("idle", "active", "fault")
CHAMBERS = (("a", "pressure_a_kpa"), ("b", "pressure_b_kpa"))

MISSING_EXTRA = (
    "metrics need the optional extra 'metrics' (prometheus_client): pip install 'rigd[metrics]'"
)


class MetricsUnavailableError(RuntimeError):
    """prometheus_client is not installed (the message says how to install it)."""


def _client() -> Any:
    try:
        import prometheus_client
    except ImportError:
        raise MetricsUnavailableError(MISSING_EXTRA) from None
    return prometheus_client


def histogram_buckets(
    bins: Mapping[str, Any], bin_s: float, nbins: int, edges_us: Sequence[int] = BUCKETS_US
) -> tuple[list[tuple[str, float]], float]:
    """Cumulative Prometheus buckets and the sum of observations, from the non-zero bins of
    one of the loop's histograms (``{"index": [...], "count": [...]}``, as ``status`` with
    ``bins: true`` returns them).

    A bucket ``le=E`` counts the bins below E µs: exact, since a bin holds [k, k+1) µs. The
    sum is estimated from the bins' centres (within 0.5 µs per tick); the overflow bin (20 ms
    and more) counts at its lower edge, so the sum is then a lower bound."""
    pairs = sorted(zip(bins.get("index", ()), bins.get("count", ()), strict=True))
    out: list[tuple[str, float]] = []
    total = 0
    acc = 0.0
    j = 0
    for edge in edges_us:
        while j < len(pairs) and pairs[j][0] < edge:
            k, n = pairs[j]
            total += n
            acc += n * (min(k, nbins) + (0.5 if k < nbins else 0.0)) * bin_s
            j += 1
        out.append((_float(edge * 1e-6), float(total)))
    for k, n in pairs[j:]:
        total += n
        acc += n * (min(k, nbins) + (0.5 if k < nbins else 0.0)) * bin_s
    out.append(("+Inf", float(total)))
    return out, acc


def _float(x: float) -> str:
    return repr(float(f"{x:.9g}"))


def families(status: Mapping[str, Any] | None) -> list[Metric]:
    """The metric families of one status document (None: the daemon did not answer, and only
    ``rigd_up 0`` is reported)."""
    _client()
    import prometheus_client.core as core

    out: list[Metric] = []

    def gauge(name: str, doc: str, value: Any, unit: str = "") -> None:
        if value is None:
            return
        g = core.GaugeMetricFamily(f"{PREFIX}_{name}", doc, unit=unit)
        g.add_metric([], float(value))
        out.append(g)

    def counter(name: str, doc: str, value: Any) -> None:
        if value is None:
            return
        c = core.CounterMetricFamily(f"{PREFIX}_{name}", doc)
        c.add_metric([], float(value))
        out.append(c)

    gauge("up", "1 when the daemon answered the status request, else 0", status is not None)
    if status is None:
        return out

    st = status.get("state")
    s = core.StateSetMetricFamily(f"{PREFIX}_state", "the loop's state")
    s.add_metric([], {name: st == name for name in STATES})
    out.append(s)
    info = core.InfoMetricFamily(f"{PREFIX}_build", "the daemon's backend and config digest")
    info.add_metric(
        [],
        {
            "backend": str(status.get("backend") or ""),
            "config_digest": str(status.get("config_digest") or ""),
            "protocol": str(status.get("protocol") or ""),
        },
    )
    out.append(info)
    ctl = core.GaugeMetricFamily(
        f"{PREFIX}_controller", "1 for the active controller", labels=["controller"]
    )
    ctl.add_metric([str(status.get("controller"))], 1.0)
    out.append(ctl)

    counter("ticks", "ticks run by the loop", status.get("tick"))
    gauge("loop_time_seconds", "the loop's clock", status.get("t_s"))
    gauge("uptime_seconds", "time since the daemon started", status.get("uptime_s"))

    timing = status.get("timing") or {}
    raw = status.get("timing_bins") or {}
    for key, name, doc in (
        ("period_s", "tick_period_seconds", "time between successive tick starts"),
        ("lateness_s", "tick_lateness_seconds", "how late each tick started"),
        ("compute_s", "tick_compute_seconds", "compute time of each tick"),
    ):
        if key not in raw:
            continue
        buckets, total = histogram_buckets(raw[key], raw["bin_s"], raw["nbins"])
        h = core.HistogramMetricFamily(f"{PREFIX}_{name}", doc + " (since reset --stats)")
        h.add_metric([], buckets, sum_value=total)
        out.append(h)
        summary = timing.get(key) or {}
        gauge(f"{name.removesuffix('_seconds')}_max_seconds", f"largest {doc}", summary.get("max"))
    counter("overruns", "ticks that missed their deadline", timing.get("overruns"))
    counter("missed_periods", "whole periods skipped by overruns", timing.get("missed_periods"))
    counter("late_ticks", "ticks that started late", timing.get("late_ticks"))
    counter(
        "daq_warnings",
        "positive NI-DAQmx statuses (warnings) of the card's calls, the reads of the limit "
        "switches and the clock waits included",
        timing.get("daq_warnings"),
    )
    gauge(
        "consecutive_overruns",
        "overrunning ticks in a row, now",
        timing.get("consecutive_overruns"),
    )
    gauge("nominal_period_seconds", "the loop's period", timing.get("nominal_period_s"))

    counter("faults", "faults since the daemon started", status.get("faults_total"))
    kinds = status.get("faults_by_kind")
    if isinstance(kinds, Mapping):
        fk = core.CounterMetricFamily(
            f"{PREFIX}_faults_by_kind", "faults since the daemon started, by kind", labels=["kind"]
        )
        for kind, n in sorted(kinds.items()):
            fk.add_metric([str(kind)], float(n))
        out.append(fk)
    gauge("fault_active", "1 while the loop is in fault", st == "fault")
    gauge(
        "valve_unsure",
        "1 while the valve may not be at null (the backend could not write it)",
        bool(status.get("critical")),
    )
    gauge("limit_tripped", "1 while a limit switch is tripped", status.get("limit_tripped"))

    for name, key, doc in (
        ("position_mm", "position_mm", "measured position, mm"),
        ("velocity_mm_per_second", "velocity_mm_s", "estimated velocity, mm/s"),
        ("setpoint_mm", "setpoint_mm", "setpoint, mm (absent while idle)"),
        ("target_mm", "target_mm", "where the current move ends, mm"),
        ("valve_volts", "valve_v", "valve command written, V"),
        ("valve_null_volts", "null_v", "the valve's null, V"),
        ("control_volts", "u_v", "the controller's output, V"),
    ):
        gauge(name, doc, status.get(key))
    p = core.GaugeMetricFamily(
        f"{PREFIX}_pressure_kpa", "chamber pressure, kPa", labels=["chamber"]
    )
    for chamber, key in CHAMBERS:
        if status.get(key) is not None:
            p.add_metric([chamber], float(status[key]))
    out.append(p)

    rec = status.get("recording") or {}
    if rec.get("enabled", False):
        gauge("recorder_recording", "1 while a run is being recorded", rec.get("recording"))
        gauge("recorder_run_rows_written", "rows written to the current (or last) run",
              rec.get("rows_written"))  # fmt: skip
        counter("recorder_rows_dropped", "rows the core could not queue (ring full)",
                rec.get("rows_dropped_total"))  # fmt: skip
        counter("recorder_rows_lost", "rows queued but never written", rec.get("rows_lost_total"))
        gauge("recorder_rows_pending", "rows queued, not yet written", rec.get("rows_pending"))
        gauge("recorder_error", "1 while the recorder reports an error", bool(rec.get("error")))
        mb = {k: rec.get(k) for k in ("total_mb", "max_total_mb", "pruned_mb")}
        b = {k: None if v is None else float(v) * 1e6 for k, v in mb.items()}
        gauge("recorder_held_bytes", "bytes the run folders hold on disk", b["total_mb"])
        gauge("recorder_max_held_bytes", "recorder.max_total_mb, in bytes", b["max_total_mb"])
        counter("recorder_pruned_runs", "complete runs deleted to stay under max_total_mb",
                rec.get("pruned_runs"))  # fmt: skip
        counter("recorder_pruned_bytes", "bytes of the runs deleted", b["pruned_mb"])
        gauge("recorder_disk_full", "1 from a write the full disk refused until it has room",
              rec.get("disk_full"))  # fmt: skip

    health = status.get("core")
    if isinstance(health, Mapping):
        gauge("core_alive", "1 while the core process is alive", health.get("alive"))
        gauge("core_ticking", "1 while the core's tick counter advances", health.get("ticking"))
        gauge("core_last_tick_age_seconds", "time since the tick counter last moved",
              health.get("last_tick_s_ago"))  # fmt: skip
        counter("core_events_lost", "core events the supervisor missed", health.get("events_lost"))
        counter("core_torn_reads", "status reads retried", health.get("torn_reads"))
        watchdog = health.get("watchdog")
        if isinstance(watchdog, Mapping):
            gauge(
                "core_watchdog_tripped",
                "1 once the supervisor's watchdog killed a stalled core (core stalled)",
                watchdog.get("tripped"),
            )

    api = status.get("api") or {}
    gauge("api_clients", "control socket connections open", api.get("clients"))
    counter("api_requests", "control socket requests", api.get("requests"))
    counter("api_errors", "replies with ok: false", api.get("errors"))
    counter("api_refused", "connections refused or closed with a reason", api.get("refused"))
    counter("api_internal_errors", "exceptions while handling requests", api.get("internal_errors"))
    return out


class StatusCollector:
    """A prometheus_client collector that asks the daemon for its status at each scrape."""

    def __init__(self, fetch: Callable[[], Mapping[str, Any] | None]) -> None:
        self.fetch = fetch

    def collect(self) -> Iterator[Metric]:
        yield from families(self.fetch())


def render(status: Mapping[str, Any] | None, openmetrics: bool = False) -> str:
    """The status as Prometheus text (``openmetrics``: OpenMetrics text, ending ``# EOF``)."""
    pc = _client()
    registry = pc.CollectorRegistry(auto_describe=False)
    registry.register(StatusCollector(lambda: status))
    if openmetrics:
        from prometheus_client.openmetrics.exposition import generate_latest as om

        return str(om(registry).decode())
    return str(pc.generate_latest(registry).decode())
