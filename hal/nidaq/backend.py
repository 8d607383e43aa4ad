"""The NI-DAQmx backend: the PCI-6221 rig behind :class:`hal.base.Backend`, through ``nidaqmx``.

Tasks: one AI task (position voltage and the two pressures), an optional CI task (a linear
encoder for position instead), one AO task (the valve), one DI task (the limit switches), and
an optional DO task (the valve enable line). Two pacing modes:

- ``software``: every task on demand; the loop is paced by the wall clock (``WallPacer``).
- ``hardware``: hardware-timed single point (HWTSP). The AI task runs a sample clock at the
  loop rate; AO (and CI) are clocked by ``/DevN/ai/SampleClock``; the loop waits on that clock
  with ``DAQmxWaitForNextSampleClock`` (:class:`~hal.nidaq.realtime.SampleClockPacer`). DI and
  DO stay on demand. Every task is committed at ``open()``, so route, resource and timing
  errors come out there, not at the first tick.

Safety. A clocked AO write reaches the pin only on the next sample clock edge, so the null
cannot depend on that clock: when the clock may have stopped (a failed wait, read or write) or
the clocked write fails, :meth:`NidaqBackend.null_on_demand` stops and clears the clocked AO
task and writes the null through a fresh on-demand task (M Series AO holds its value across a
clear); ``start()`` clocks the AO task again. :func:`write_null_on_demand` does the same from a
process that has none of these tasks. rigd never resets the device: a reset (like power-up)
puts 0 V on the AO, which drives the valve fully open one way (the null is 5 V); the wiring
that covers this is in docs/real-rig.md. The optional valve enable line is low at open, raised
by :meth:`NidaqBackend.armed` and dropped on every ``safe()``, ``null_on_demand()`` and
``close()``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import warnings
from collections.abc import Callable, Iterator
from typing import Any, NoReturn

import nidaqmx
import numpy as np
from nidaqmx import constants as c
from nidaqmx import stream_readers as sr
from nidaqmx import stream_writers as sw
from nidaqmx.errors import (
    DaqError,
    DaqFunctionNotSupportedError,
    DaqNotFoundError,
    DaqNotSupportedError,
    DaqWarning,
)

from hal.base import Backend, BackendError, DriverNotFoundError, Pacer, Sample, WallPacer
from hal.nidaq.params import DaqParams
from hal.nidaq.realtime import (
    LATE_ERRORS,
    LATE_IO_ERRORS,
    LATE_IO_WARNINGS,
    WAIT_MODES,
    RealTimeFunctions,
    SampleClockPacer,
    handle_value,
)
from hal.rig import RigParams

log = logging.getLogger("hal.nidaq")

# The --sim hint is for the verbs that have a simulated rig (run, identify); `rigd hal` has none.
SIM_HINT = ", or use --sim to run on the simulated rig"
DRIVER_MISSING = (
    "NI-DAQmx driver not found: install NI-DAQmx (ni.com/downloads) on this machine" + SIM_HINT
)


ENCODER_TYPES = {"X1": c.EncoderType.X_1, "X2": c.EncoderType.X_2, "X4": c.EncoderType.X_4}

DRIVER_MISSING_ERRORS: tuple[type[Exception], ...] = (DaqNotFoundError, DaqNotSupportedError)
"""The ``nidaqmx`` exceptions meaning "no usable driver" (they are not ``DaqError``s)."""

# What the driver says when an HWTSP task must use programmed I/O (POLLED) data transfer:
# -200769 (AO), -200842 (counter), -200996 (any). rigd then switches the channel and commits again.
POLLED_REQUIRED = frozenset({-200769, -200842, -200996})
INVALID_TASK = -200088  # the task handle is invalid (cleared, or made before the device left)

_LATE = (
    "the loop is not keeping up with rig.loop_rate_hz (an overrun): lower the rate, give rigd "
    "an isolated CPU, or set daq.late_errors_to_warnings: true to count overruns instead"
)
_RESERVED = (
    "the card is reserved by another task (another rigd, an NI MAX test panel or another "
    "program): stop it (systemctl stop rigd, close the panel) and try again"
)
_GONE_REMEDY = "check that NI MAX or `rigd hal check` lists it, then restart rigd"
_GONE = "the card cannot be reached (removed, powered off, or its driver stopped): " + _GONE_REMEDY
OPERATOR_HINTS: dict[int, str] = {
    -50103: _RESERVED,
    -201105: _RESERVED,
    -201003: _GONE,
    -50405: _GONE,
    INVALID_TASK: "an NI-DAQmx task is no longer valid (the card went away and came back?): "
    + _GONE_REMEDY,
    -209800: "a read finished after the next sample clock: " + _LATE,
    -209801: "a write finished after the next sample clock: " + _LATE,
    -209802: "the loop missed a sample clock: " + _LATE,
    -209803: "the loop missed 3 or more sample clocks in a row: " + _LATE,
}
"""One-line causes and remedies for the NI-DAQmx codes an operator can act on."""


def describe(exc: BaseException) -> str:
    """One line for a person: the cause and what to do for the codes in :data:`OPERATOR_HINTS`
    (with the code), otherwise the driver's own message on one line."""
    code = getattr(exc, "error_code", None)
    hint = OPERATOR_HINTS.get(code) if isinstance(code, int) else None
    if hint is not None:
        return f"{hint} (NI-DAQmx {code})"
    return one_line(exc)


def filter_daq_warnings() -> None:
    """Make every NI-DAQmx warning (a positive status) an exception the backend catches and
    counts, instead of a ``DaqWarning`` nidaqmx would print from inside the tick (it installs an
    "always" filter). The data were read or written before the warning is raised. Calls outside
    the tick run under :func:`counted_warnings`."""
    warnings.filterwarnings("error", category=DaqWarning)


@contextlib.contextmanager
def counted_warnings(on_warning: Callable[[DaqWarning], None] | None = None) -> Iterator[None]:
    """NI-DAQmx warnings of the calls inside recorded, logged and handed to ``on_warning``, not
    raised: for the set-up, fallback and close paths, where a warning must not abort a call
    that succeeded."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", DaqWarning)
        try:
            yield
        finally:
            for w in seen:
                if isinstance(w.message, DaqWarning):
                    log.warning("NI-DAQmx warning: %s", one_line(w.message))
                    if on_warning is not None:
                        on_warning(w.message)


def _new_ao_task(daq: DaqParams) -> tuple[Any, Any, Any]:
    """A task with the valve's AO channel: (task, channel, writer with auto-start)."""
    task = nidaqmx.Task()
    try:
        chan = task.ao_channels.add_ao_voltage_chan(
            daq.valve.channel, min_val=daq.valve.min_v, max_val=daq.valve.max_v
        )
        writer = sw.AnalogMultiChannelWriter(task.out_stream, auto_start=True)
        writer.verify_array_shape = False  # one channel, the shape is ours
    except BaseException:
        task.close()
        raise
    return task, chan, writer


def _new_enable_task(daq: DaqParams) -> tuple[Any, Any]:
    """A task with the valve enable line as a digital output: (task, writer with auto-start)."""
    task = nidaqmx.Task()
    try:
        task.do_channels.add_do_chan(
            daq.valve_enable_line, line_grouping=c.LineGrouping.CHAN_PER_LINE
        )
        writer = sw.DigitalSingleChannelWriter(task.out_stream, auto_start=True)
    except BaseException:
        task.close()
        raise
    return task, writer


def write_null_on_demand(daq: DaqParams, rig: RigParams) -> None:
    """Drop the valve enable line (if ``daq.valve_enable_line`` is set) and write the valve null
    through a fresh on-demand AO task, then let both tasks go (M Series outputs hold their value
    after a clear). Needs none of a backend's tasks: for a process other than the one that ran
    the loop (the supervisor after the core died, ``rigd hal safe``).

    Raises :class:`DriverNotFoundError` without the driver and :class:`BackendError` naming
    every part that failed; the other part is still attempted. The AO channel must be free: a
    core process that still runs holds it (the "reserved" message); kill it first.
    """
    failures: list[str] = []
    timeout = daq.io_timeout_s
    try:
        _null_tasks(daq, rig, failures, timeout)
    except DRIVER_MISSING_ERRORS as exc:
        raise DriverNotFoundError(DRIVER_MISSING) from exc
    if failures:
        raise BackendError("; ".join(failures))


def _null_tasks(daq: DaqParams, rig: RigParams, failures: list[str], timeout: float) -> None:
    with counted_warnings():
        if daq.valve_enable_line is not None:
            try:
                task, writer = _new_enable_task(daq)
                with task:
                    writer.write_one_sample_one_line(False, timeout)
            except DaqError as exc:
                failures.append(
                    f"dropping the valve enable line {daq.valve_enable_line} failed: "
                    f"{describe(exc)}"
                )
        try:
            task, _, writer = _new_ao_task(daq)
            with task:
                writer.write_one_sample(np.full(1, rig.valve.null_v), timeout)
        except DaqError as exc:
            failures.append(
                f"writing the null to {daq.valve.channel} on demand failed: {describe(exc)}"
            )


READBACK_SAMPLES = 10
PHYSICAL_CHAN_DOES_NOT_EXIST = -200170


def read_back_ao(daq: DaqParams) -> tuple[str, float | None]:
    """The valve AO as the card measures it at the pin, through the M Series internal channel
    ``DevN/_aoK_vs_aognd``: (channel, the mean of a few on-demand samples in V), or (channel,
    None) where the device has no such channel (-200170). The AI converter must be free: no
    other AI task may be committed or running."""
    k = daq.valve.channel.rsplit("/ao", 1)[1]
    channel = f"{daq.device}/_ao{k}_vs_aognd"
    buf = np.zeros(1)
    total = 0.0
    try:
        with counted_warnings(), nidaqmx.Task() as task:
            task.ai_channels.add_ai_voltage_chan(channel, min_val=-10.0, max_val=10.0)
            reader = sr.AnalogMultiChannelReader(task.in_stream)
            reader.verify_array_shape = False  # one channel, the shape is ours
            for _ in range(READBACK_SAMPLES):
                reader.read_one_sample(buf, daq.io_timeout_s)
                total += float(buf[0])
    except DRIVER_MISSING_ERRORS as exc:
        raise DriverNotFoundError(DRIVER_MISSING) from exc
    except DaqError as exc:
        if exc.error_code == PHYSICAL_CHAN_DOES_NOT_EXIST:
            return channel, None
        raise BackendError(f"reading {channel} failed: {describe(exc)}") from exc
    return channel, total / READBACK_SAMPLES


class NidaqBackend(Backend):
    """The real rig. ``open()`` makes, configures and (hardware pacing) commits the tasks and
    writes the null at once; ``start()`` starts them (the AI clock master last); ``close()``
    writes the null clocked, waits for the clock edge, then once more on demand, and clears.

    Counters for status: ``late_warnings`` (late reads/writes, +209800/+209801, each also an
    overrun through the pacer), ``driver_warnings`` (every other NI warning: of a read, a write,
    the set-up, the fallback), ``daq_warnings`` (every positive status, the waits' included).
    ``valve_unsure`` is why the valve may not be at null (a null that could not be written), or
    None: set by a failed fallback, cleared by the first null that gets through.
    ``rt_library`` is where the real-time C functions come from (default: the NI library
    ``nidaqmx`` loaded); tests pass a stand-in with the same C signatures.
    """

    def __init__(
        self,
        daq: DaqParams,
        rig: RigParams,
        rt_library: Any | None = None,
        readback_channel: str | None = None,
    ) -> None:
        self.daq = daq
        # An extra AI channel reading the valve AO back, in the AI task itself (for
        # `rigd hal check --clocked`: a second AI task cannot run beside a committed one).
        self.readback_channel = readback_channel
        self.readback_v = float("nan")
        self.rig = rig
        self.dt_s = rig.period_s
        self.null_v = rig.valve.null_v
        self.valve_min_v = rig.valve.min_v
        self.valve_max_v = rig.valve.max_v
        self.has_pressure = daq.pressure_a is not None and daq.pressure_b is not None
        self.hardware = daq.pacing == "hardware"
        self.pacer: Pacer = (
            SampleClockPacer(rig.period_s, daq.io_timeout_s)
            if self.hardware
            else WallPacer(rig.period_s)
        )
        self._rt_library = rt_library
        self.valve_v = self.null_v
        self.late_warnings = 0
        self.driver_warnings = 0
        self.last_warning_code = 0
        self.sample_rate_hz = float("nan")  # the AI sample clock the card runs (hardware)
        self.ai_convert_rate_hz = float("nan")  # the AI convert clock the card runs (hardware)
        self.polled: list[str] = []  # tasks the driver wanted on programmed I/O (POLLED)
        self.enabled = False  # the valve enable line is high
        # A charge pump on the enable line: every write toggles it while enabled.
        self._pump = daq.valve_enable_pump and daq.valve_enable_line is not None
        self._pump_level = False
        self._pump_levels = (np.zeros(1, dtype=bool), np.ones(1, dtype=bool))
        self._pump_writer: Any = None
        self.valve_unsure: str | None = None
        self._uncleared: list[tuple[Any, Any]] = []  # (interpreter, handle) whose clear failed
        # Preallocated buffers the stream readers/writers fill in place.
        roles = [role for role, _ in daq.ai_channels()]
        self._readback_idx = len(roles) if readback_channel is not None else -1
        self._ai_buf = np.zeros(len(roles) + (readback_channel is not None), dtype=np.float64)
        self._ao_buf = np.full(1, self.null_v, dtype=np.float64)
        self._ci_buf = np.zeros(1, dtype=np.float64)
        self._di_buf = np.zeros(len(daq.limit_switches), dtype=bool)
        self._di_active = np.array([s.active == "high" for s in daq.limit_switches], dtype=bool)
        self._di_cmp = np.zeros(len(daq.limit_switches), dtype=bool)
        self._pos_idx = roles.index("position") if "position" in roles else -1
        self._pa_idx = roles.index("pressure_a") if "pressure_a" in roles else -1
        self._pb_idx = roles.index("pressure_b") if "pressure_b" in roles else -1
        enc = daq.position.encoder if daq.position.kind == "encoder" else None
        self._encoder = enc
        if enc is not None:
            unit_mm = 1000.0 if enc.units == "meters" else enc.mm_per_count
            self._enc_mm_per_unit = enc.direction * unit_mm
        else:
            self._enc_mm_per_unit = 0.0
        self.position_raw = float("nan")  # last raw position reading (V, m or ticks)
        self._tasks: list[Any] = []
        self._ai_task: Any = None
        self._ao_task: Any = None
        self._ci_task: Any = None
        self._di_task: Any = None
        self._do_task: Any = None
        self._ao_chan: Any = None
        self._ci_chan: Any = None
        self._ai_reader: Any = None
        self._ao_writer: Any = None
        self._ci_reader: Any = None
        self._di_reader: Any = None
        self._do_writer: Any = None
        self._rt: RealTimeFunctions | None = None
        self._ao_clocked = False  # the AO task follows the AI sample clock
        self._clock_ok = False  # started, and no wait, read or write has failed since
        self._running = False

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:
        filter_daq_warnings()
        try:
            with counted_warnings(self._count_warning):
                self._open_tasks()
        except DRIVER_MISSING_ERRORS as exc:
            self._clear_tasks()
            raise DriverNotFoundError(DRIVER_MISSING) from exc
        except DaqError as exc:
            self.close()
            raise BackendError(f"configuring the NI DAQ failed: {describe(exc)}") from exc
        except BaseException:
            self.close()
            raise

    def _new_task(self) -> Any:
        task = nidaqmx.Task()
        self._tasks.append(task)
        return task

    def _open_tasks(self) -> None:
        daq = self.daq
        rate = self.rig.loop_rate_hz

        if daq.valve_enable_line is not None:
            # Low first: whatever a dead process left on the line is taken back.
            self._new_enable()
        # Then the valve, nulled at once on demand: whatever the AO held before is replaced.
        self._make_ao_task()
        self._expect_channels(self._ao_task, 1, "AO")
        self._write_ao(self.null_v)

        ai_chans = daq.ai_channels()
        if ai_chans:
            ai = self._ai_task = self._new_task()
            for _, ch in ai_chans:
                ai.ai_channels.add_ai_voltage_chan(
                    ch.channel,
                    terminal_config=getattr(c.TerminalConfiguration, ch.terminal),
                    min_val=ch.min_v,
                    max_val=ch.max_v,
                    units=c.VoltageUnits.VOLTS,
                )
            if self.readback_channel is not None:
                ai.ai_channels.add_ai_voltage_chan(
                    self.readback_channel, min_val=-10.0, max_val=10.0, units=c.VoltageUnits.VOLTS
                )
            self._expect_channels(ai, len(self._ai_buf), "AI")
            self._ai_reader = sr.AnalogMultiChannelReader(ai.in_stream)
            self._ai_reader.verify_array_shape = False

        enc = self._encoder
        if enc is not None:
            ci = self._ci_task = self._new_task()
            meters = enc.units == "meters"
            self._ci_chan = ci.ci_channels.add_ci_lin_encoder_chan(
                enc.counter,
                decoding_type=ENCODER_TYPES[enc.decoding],
                zidx_enable=False,
                units=c.LengthUnits.METERS if meters else c.LengthUnits.TICKS,
                dist_per_pulse=enc.mm_per_pulse / 1000.0,
                initial_pos=enc.direction
                * enc.initial_position_mm
                / (1000.0 if meters else enc.mm_per_count),
            )
            self._expect_channels(ci, 1, "CI")
            self._ci_reader = sr.CounterReader(ci.in_stream)
            self._ci_reader.verify_array_shape = False

        if daq.limit_switches:
            di = self._di_task = self._new_task()
            for switch in daq.limit_switches:
                di.di_channels.add_di_chan(switch.line, line_grouping=c.LineGrouping.CHAN_PER_LINE)
            self._expect_channels(di, len(daq.limit_switches), "DI")
            self._di_reader = sr.DigitalMultiChannelReader(di.in_stream)
            self._di_reader.verify_array_shape = False

        # A read of a task that does not run is an error, not a start and stop around each read
        # (a millisecond a tick, and a silent one) as Read.AutoStart's default would have it.
        for task in (self._ai_task, self._ci_task, self._di_task):
            if task is not None:
                task.in_stream.auto_start = False

        if self.hardware:
            self._open_clocked(rate)

    def _open_clocked(self, rate: float) -> None:
        daq = self.daq
        ai = self._ai_task
        ai.timing.cfg_samp_clk_timing(
            rate,
            source="",  # the AI task's own clock: the master every other task follows
            active_edge=c.Edge.RISING,
            sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT,
            samps_per_chan=1,
        )
        actual = ai.timing.samp_clk_rate
        if abs(actual - rate) > 1e-6 * rate:
            raise BackendError(
                f"the card cannot clock {rate:g} Hz exactly (it would run at {actual:g} Hz); "
                "choose a loop rate that divides its 20 MHz timebase"
            )
        self.sample_rate_hz = actual
        # By default HWTSP spreads a sample's conversions over the period; converting them
        # right after the edge leaves the rest of the period to the loop.
        ai.timing.ai_conv_rate = daq.ai_convert_rate_hz
        self.ai_convert_rate_hz = ai.timing.ai_conv_rate
        try:
            rt = self._rt = RealTimeFunctions(self._rt_library)
        except (AttributeError, DaqFunctionNotSupportedError) as exc:
            raise BackendError(
                f"this NI-DAQmx lacks the real-time calls hardware pacing needs "
                f"({one_line(exc)}); set daq.pacing: software"
            ) from exc
        self._rt_set(rt.set_report_missed_samp, ai, daq.report_missed_samples, "ReportMissedSamp")
        self._rt_set(rt.set_wait_mode, ai, WAIT_MODES[daq.wait_mode], "WaitForNextSampClkWaitMode")
        self._rt_conv_late(ai)
        if self._ci_task is not None:
            self._clock_follower(self._ci_task)
            self._rt_conv_late(self._ci_task)
        self._clock_ao()
        for task, chan in ((ai, None), (self._ci_task, self._ci_chan), (self._di_task, None)):
            if task is not None:
                self._commit(task, chan)
        assert isinstance(self.pacer, SampleClockPacer)
        self.pacer.bind(rt.wait_for_next_sample_clock, ai._handle, self._raise_status)

    def _make_ao_task(self) -> None:
        """A fresh on-demand AO task for the valve (the last task to let go at close)."""
        task, self._ao_chan, self._ao_writer = _new_ao_task(self.daq)
        self._tasks.append(task)
        self._ao_task = task
        self._ao_clocked = False

    def _clock_follower(self, task: Any) -> None:
        """Clock ``task`` by the AI sample clock, hardware-timed single point."""
        task.timing.cfg_samp_clk_timing(
            self.rig.loop_rate_hz,
            source=f"/{self.daq.device}/ai/SampleClock",
            active_edge=c.Edge.RISING,
            sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT,
            samps_per_chan=1,
        )

    def _clock_ao(self) -> None:
        """Put the (stopped, on-demand) AO task on the AI sample clock and commit it."""
        ao = self._ao_task
        self._clock_follower(ao)
        self._rt_conv_late(ao)
        self._commit(ao, self._ao_chan)
        self._ao_clocked = True

    def _commit(self, task: Any, chan: Any) -> None:
        """Commit ``task`` (reserve and program it now, so start is quick and errors show at
        open); when the driver asks for programmed I/O on ``chan``, switch it and commit again."""
        try:
            task.control(c.TaskMode.TASK_COMMIT)
        except DaqError as exc:
            if exc.error_code not in POLLED_REQUIRED or chan is None:
                raise
            polled = c.DataTransferActiveTransferMode.POLLED
            if chan is self._ao_chan:
                chan.ao_data_xfer_mech = polled
            else:
                chan.ci_data_xfer_mech = polled
            self.polled.append("AO" if chan is self._ao_chan else "CI")
            task.control(c.TaskMode.TASK_COMMIT)

    def _expect_channels(self, task: Any, n: int, what: str) -> None:
        found = task.number_of_channels
        if found != n:
            raise BackendError(f"the {what} task has {found} channels, expected {n}")

    def _rt_conv_late(self, task: Any) -> None:
        assert self._rt is not None
        self._rt_set(
            self._rt.set_conv_late_errors_to_warnings,
            task,
            self.daq.late_errors_to_warnings,
            "ConvLateErrorsToWarnings",
        )

    def _rt_set(self, fn: Any, task: Any, value: bool | int, what: str) -> None:
        status = fn(handle_value(task._handle), int(value))
        if status < 0:
            self._raise_status(status, f"DAQmxSetRealTime{what}")

    def _raise_status(self, status: int, what: str) -> NoReturn:
        """Raise :class:`BackendError` for a negative DAQmx status, with the driver's message."""
        task = self._ai_task
        try:
            if task is not None:
                task._interpreter.check_for_error(status)  # raises DaqError with the NI message
        except DaqError as exc:
            raise BackendError(f"{what}: {describe(exc)}") from exc
        raise BackendError(f"{what} failed with NI-DAQmx status {status}")

    def start(self) -> None:
        if not self._tasks:
            raise BackendError("start() on a closed or unopened NI DAQ backend")
        try:
            with counted_warnings(self._count_warning):
                self._start_tasks()
        except Exception as exc:  # whatever failed (a half-made fallback task too): null, say so
            self.safe()
            raise BackendError(f"starting the NI DAQ tasks failed: {describe(exc)}") from exc
        self._running = True
        self._clock_ok = self.hardware
        self.pacer.start()

    def _start_tasks(self) -> None:
        if self._running:
            self._stop_tasks()  # a second run on the open backend: stop, then start again
        if self.valve_unsure is not None or self._ao_task is None:
            self.null_on_demand()  # a run starts from a null that got through
        if self.hardware and not self._ao_clocked:
            self._clock_ao()  # the on-demand fallback replaced the clocked AO task
        # Followers before the clock master, so none misses the first AI sample clock.
        self._ao_task.start()
        self._ao_writer.auto_start = False  # from here on the tasks run, started explicitly
        self._write_ao(self.null_v)
        for task in (self._ci_task, self._di_task, self._ai_task):
            if task is not None:
                task.start()
        if self._pump and self._do_task is not None:
            # Running, the line's task writes without an implicit start and stop each time:
            # the pump's write per tick is then one on-demand DO update.
            self._do_task.start()

    def _stop_tasks(self) -> None:
        self._running = False
        for task in (self._ai_task, self._ci_task, self._di_task, self._ao_task):
            if task is not None:
                task.stop()
        if self._pump and self._do_task is not None:
            self._do_task.stop()

    def close(self) -> None:
        """Drop the enable line; the null clocked, then (after its clock edge) on demand; clear."""
        try:
            with counted_warnings(self._count_warning):
                self._close()
        finally:
            with counted_warnings(self._count_warning):
                self._clear_tasks()

    def _close(self) -> None:
        self._drop_enable()
        if self._ao_clocked and self._clock_ok:
            # The clocked null goes out on the next sample clock edge: wait for that edge.
            try:
                self._write_ao(self.null_v)
                self.pacer.wait()
            except Exception as exc:
                log.warning("the clocked null at close: %s", describe(exc))
        if self._tasks:
            try:
                self.null_on_demand()
            except BackendError as exc:
                log.error("at close: %s", exc)

    def _clear_tasks(self) -> None:
        # The clock master first, the valve last: the AO task is the last to let go.
        order = [self._ai_task, self._ci_task, self._di_task, self._do_task, self._ao_task]
        for task in [t for t in order if t is not None] + [
            t for t in self._tasks if all(t is not o for o in order)
        ]:
            self._clear_one(task)
        self._retry_uncleared()
        self._tasks.clear()
        self._ai_task = self._ao_task = self._ci_task = self._di_task = self._do_task = None
        self._ai_reader = self._ao_writer = self._ci_reader = self._di_reader = None
        self._do_writer = self._ao_chan = self._ci_chan = None
        self._ao_clocked = self._clock_ok = self._running = False
        self.enabled = False

    def _discard(self, task: Any) -> None:
        """Stop and clear one task, logging (not raising) what fails."""
        try:
            task.stop()
        except Exception as exc:
            log.error("stopping an NI-DAQmx task failed: %s", describe(exc))
        self._clear_one(task)
        self._tasks[:] = [t for t in self._tasks if t is not task]

    def _clear_one(self, task: Any) -> None:
        """Clear ``task``; if the clear fails, keep its handle to clear again (nidaqmx forgets
        the handle of a task whose clear failed, and the driver may still hold what it had)."""
        handle, interpreter = getattr(task, "_handle", None), getattr(task, "_interpreter", None)
        try:
            task.close()
        except Exception as exc:
            log.error("clearing an NI-DAQmx task failed: %s", describe(exc))
            if handle is not None and interpreter is not None:
                self._uncleared.append((interpreter, handle))

    def _retry_uncleared(self) -> None:
        """Clear again the tasks whose clear failed; those that fail again stay listed."""
        left = []
        for interpreter, handle in self._uncleared:
            try:
                interpreter.clear_task(handle)
            except DaqError as exc:
                if exc.error_code == INVALID_TASK:
                    continue  # the driver has let it go already
                left.append((interpreter, handle))
            except Exception:
                left.append((interpreter, handle))
        self._uncleared = left

    # -- the tick ----------------------------------------------------------------------------
    def read(self, sample: Sample) -> None:
        try:
            self._read_tasks()
        except DaqError as exc:
            if exc.error_code not in LATE_IO_ERRORS:
                self._clock_ok = False  # a failed HWTSP task stops the clock the AO follows
            raise BackendError(f"NI-DAQmx read failed: {describe(exc)}") from exc
        except AttributeError as exc:
            raise BackendError("read() on a closed or unopened NI DAQ backend") from exc
        sample.t_s = self.pacer.now()
        buf = self._ai_buf
        if self._readback_idx >= 0:
            self.readback_v = float(buf[self._readback_idx])
        pos = self.rig.position
        if self._pos_idx >= 0:
            self.position_raw = float(buf[self._pos_idx])
            sample.position_mm = pos.offset_mm + pos.mm_per_v * self.position_raw
        else:
            self.position_raw = float(self._ci_buf[0])
            sample.position_mm = self._enc_mm_per_unit * self.position_raw
        pr = self.rig.pressure
        sample.pressure_a_kpa = (
            pr.offset_kpa + pr.kpa_per_v * float(buf[self._pa_idx])
            if self._pa_idx >= 0
            else float("nan")
        )
        sample.pressure_b_kpa = (
            pr.offset_kpa + pr.kpa_per_v * float(buf[self._pb_idx])
            if self._pb_idx >= 0
            else float("nan")
        )
        if self._di_reader is not None:
            np.equal(self._di_buf, self._di_active, out=self._di_cmp)
            sample.limit_tripped = bool(self._di_cmp.any())
        else:
            sample.limit_tripped = False

    def _read_tasks(self) -> None:
        # A warning comes after the data are in the buffer: count it, read on.
        timeout = self.daq.io_timeout_s
        if self._ai_reader is not None:
            try:
                self._ai_reader.read_one_sample(self._ai_buf, timeout)
            except DaqWarning as w:
                self._io_warning(w)
        if self._ci_reader is not None:
            try:
                self._ci_reader.read_many_sample_double(self._ci_buf, 1, timeout)
            except DaqWarning as w:
                self._io_warning(w)
        if self._di_reader is not None:
            try:
                self._di_reader.read_one_sample_one_line(self._di_buf, timeout)
            except DaqWarning as w:
                self._io_warning(w)

    def _io_warning(self, w: DaqWarning) -> None:
        code = w.error_code
        if code in LATE_IO_WARNINGS:
            self.late_warnings += 1
            if isinstance(self.pacer, SampleClockPacer):
                self.pacer.io_was_late()
        else:
            self._count_warning(w)

    def _count_warning(self, w: DaqWarning) -> None:
        self.driver_warnings += 1
        self.last_warning_code = w.error_code

    @property
    def daq_warnings(self) -> int:
        """Every positive DAQmx status seen: late reads/writes, the clock waits' warnings (late
        or not), and every other warning."""
        pacer = self.pacer
        waits = pacer.positive_count if isinstance(pacer, SampleClockPacer) else 0
        return self.late_warnings + self.driver_warnings + waits

    def wait_next_tick(self) -> float:
        try:
            return self.pacer.wait()
        except BackendError:
            late = getattr(self.pacer, "last_status", 0) in LATE_ERRORS  # the clock runs
            if not late:
                self._clock_ok = False
                if self._ao_clocked:
                    # The sample clock did not come and the AO follows it: a clocked null might
                    # never reach the valve. Put it out on demand (start() clocks it again).
                    try:
                        self.null_on_demand()
                    except BackendError as exc:
                        log.error("%s", exc)
            raise

    def write(self, valve_v: float) -> None:
        v = self.clamp_valve(valve_v)
        if self.valve_unsure is not None:
            self.null_on_demand()  # the null first, on fresh tasks; raises until it gets through
        try:
            self._write_ao(v)
            if self._pump and self.enabled:
                level = not self._pump_level
                self._pump_writer.write_one_sample_one_line(
                    self._pump_levels[level], self.daq.io_timeout_s
                )
                self._pump_level = level
        except DaqWarning as w:
            self.valve_v = v  # written, late
            self._io_warning(w)
        except DaqError as exc:
            if exc.error_code not in LATE_IO_ERRORS:
                self._clock_ok = False
            raise BackendError(f"NI-DAQmx write failed: {describe(exc)}") from exc
        except AttributeError as exc:
            raise BackendError("write() on a closed or unopened NI DAQ backend") from exc

    def _write_ao(self, valve_v: float) -> None:
        self._ao_buf[0] = valve_v
        self._ao_writer.write_one_sample(self._ao_buf, self.daq.io_timeout_s)
        self.valve_v = valve_v

    # -- safety ------------------------------------------------------------------------------
    def safe(self) -> None:
        """Drop the enable line and drive the valve to its null; never raises.

        While the sample clock is known to run, the clocked null (out on the next edge, within
        one period); otherwise, or if that write fails, :meth:`null_on_demand`.
        """
        self._drop_enable()
        if not self._tasks:
            self.valve_v = self.null_v
            return
        if self._ao_clocked and self._clock_ok and self.valve_unsure is None:
            try:
                self._write_ao(self.null_v)
                return
            except DaqWarning:
                self.valve_v = self.null_v  # written, late: it still goes out on the next edge
                return
            except Exception as exc:
                log.error(
                    "writing the clocked valve null failed: %s; nulling on demand", describe(exc)
                )
        try:
            self.null_on_demand()
        except BackendError as exc:
            log.error("%s", exc)

    def null_on_demand(self) -> None:
        """The fallback that does not depend on the sample clock: drop the enable line, stop
        and clear the clocked AO task, then write the null at once through a fresh on-demand AO
        task (kept for later writes; ``start()`` clocks it again). An on-demand AO task is
        reused, and replaced if its write fails.

        If the null cannot be written (the clear failed and the channel is still reserved, the
        device is gone, a fresh task cannot be made), :attr:`valve_unsure` says why and every
        later ``safe()``, ``write()`` and ``start()`` tries again through fresh tasks (one
        attempt a period in a faulted loop) until one gets through. Raises only
        :class:`BackendError`."""
        self._drop_enable()
        try:
            with counted_warnings(self._count_warning):
                self._null_on_demand()
        except Exception as exc:
            why = describe(exc)
            if self.valve_unsure is None:
                log.critical("THE VALVE MAY NOT BE AT NULL: %s; retrying each period", why)
            self.valve_unsure = why
            raise BackendError(
                f"writing the valve null on demand failed: {why}; THE VALVE MAY NOT BE AT NULL"
            ) from exc
        if self.valve_unsure is not None:
            log.warning("the valve null got through on a fresh task after: %s", self.valve_unsure)
            self.valve_unsure = None

    def _null_on_demand(self) -> None:
        ao = self._ao_task
        if ao is not None and self._ao_clocked:
            self._forget_ao()
            self._discard(ao)
        elif ao is not None and self.valve_unsure is None:
            try:
                self._ao_writer.auto_start = True
                self._write_ao(self.null_v)
                return
            except DaqError as exc:
                log.error("the on-demand null failed: %s; on a fresh task", describe(exc))
                self._forget_ao()
                self._discard(ao)
        elif ao is not None:  # the last null failed on it: a fresh task
            self._forget_ao()
            self._discard(ao)
        self._retry_uncleared()  # a clocked task whose clear failed may still hold the channel
        self._make_ao_task()
        self._write_ao(self.null_v)

    def _forget_ao(self) -> None:
        self._ao_task = self._ao_writer = self._ao_chan = None
        self._ao_clocked = False

    def armed(self, ok: bool) -> None:
        """Raise the valve enable line (``ok``: the loop had a good tick) or drop it."""
        if self.daq.valve_enable_line is None or ok == self.enabled:
            return
        if not ok:
            self._drop_enable()
            return
        if self.valve_unsure is not None:
            raise BackendError("the valve enable line stays low: the last null did not get through")
        if self._do_writer is None:
            raise BackendError("the valve enable line stays low: its task could not be made again")
        try:
            self._set_enable(True)
        except DaqError as exc:
            raise BackendError(f"raising the valve enable line failed: {describe(exc)}") from exc

    def _set_enable(self, on: bool) -> None:
        if not on:
            self.enabled = False  # whether the write succeeds or not: armed(True) tries again
        self._do_writer.write_one_sample_one_line(on, self.daq.io_timeout_s)
        self.enabled = on
        self._pump_level = on

    def _drop_enable(self) -> None:
        """Drop the enable line; if its task fails (or a failure lost it), through a fresh
        one. Never raises."""
        if self.daq.valve_enable_line is None or not self._tasks:
            return
        self.enabled = False
        if self._do_writer is not None:
            try:
                self._set_enable(False)
                return
            except Exception as exc:
                log.error("dropping the enable line failed: %s; on a fresh task", describe(exc))
            old, self._do_task, self._do_writer = self._do_task, None, None
            if old is not None:
                self._discard(old)
        try:
            self._new_enable()
            if self._pump and self._running:
                self._do_task.start()
        except Exception as exc:
            log.error("dropping the valve enable line failed again: %s", describe(exc))

    def _new_enable(self) -> None:
        """The enable line's task (and the charge pump's writer on it), the line low."""
        self._do_task, self._do_writer = _new_enable_task(self.daq)
        self._tasks.append(self._do_task)
        self._set_enable(False)
        if self._pump:
            # The pulses from preallocated levels, unchecked (one line, the shape is ours): no
            # array is made per tick.
            self._pump_writer = sw.DigitalMultiChannelWriter(
                self._do_task.out_stream, auto_start=True
            )
            self._pump_writer.verify_array_shape = False

    # -- commissioning -----------------------------------------------------------------------
    def raw_values(self) -> dict[str, float]:
        """The raw readings behind the last :meth:`read` (V, m or ticks; DI levels as 0/1)."""
        out: dict[str, float] = {}
        for i, (role, _) in enumerate(self.daq.ai_channels()):
            out[f"{role}_v"] = float(self._ai_buf[i])
        if self._encoder is not None:
            out["position_" + ("m" if self._encoder.units == "meters" else "ticks")] = (
                self.position_raw
            )
        for i, switch in enumerate(self.daq.limit_switches):
            out[switch.line] = float(self._di_buf[i])
        return out


def software_paced(daq: DaqParams) -> DaqParams:
    """The same map with on-demand pacing (what ``rigd hal check`` uses)."""
    return dataclasses.replace(daq, pacing="software")


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
