"""A fake NI-DAQmx driver for tests: nidaqmx-python's own unit-test technique, with state.

``nidaqmx.utils._select_interpreter`` is patched to return an autospec of the real
``LibraryInterpreter``, so the real ``nidaqmx`` Task, channel, timing and stream code runs and
every driver call it makes lands on the fake; a call that the interpreter does not have, or with
the wrong arguments, fails.

The side effects keep the card's state and raise what NI-DAQmx raises for the mistakes that
matter here (the codes are nidaqmx.error_codes; what triggers each is NI's documented task state
model, see the module constants):

- task states: verified -> committed (``TASK_COMMIT``) -> running (start); stop returns to
  committed if the task was committed explicitly, else to verified; clear releases everything.
  Starting a running task: -200479.
- resources: a committed or running task holds its physical channels, the single AI converter
  of the device (any AI task), the AO timing engine (a clocked AO task) and its counter or
  lines; another task that needs one of them: -50103. ``foreign`` holds resources for "another
  process" (a test panel, a second rigd).
- hardware-timed single point (HWTSP): a write before start with auto-start off: -200803; the
  sample timing type switched to on demand while the sample mode stays HWTSP: -200997; reading
  a task before it runs: -200833; a clocked write reaches the pin only on the next sample clock
  edge (each ``DAQmxWaitForNextSampleClock`` on the running AI task is one edge, unless
  ``clock_stopped``: then the wait times out, -200474, and nothing reaches the pin).
- names: a physical channel the card does not have: -200170; a sample clock source terminal it
  does not have: -89120 (at commit/start). ``needs_polled``: an HWTSP AO/CI task whose channel is
  not on programmed I/O: -200769 / -200842.
- ``drop_clocked``: a clocked AO path that is broken (a wrong route, a card that ignores the
  clock): every clocked value is lost at its edge, only on-demand writes reach the pin.
- ``gone``: every call fails with -201003 (the device cannot be accessed). ``disappear()``
  models a device pulled mid-run: calls on the tasks it had fail with ``gone_code`` (-50405, the
  transfer aborted) and new tasks with -201003; ``come_back()`` returns it powered up (AO pins at
  0 V, DO lines low), and the old tasks stay invalid (-200088) until they are cleared.
- a task handle that was cleared or never made: -200088 (the task is invalid), as the real
  writers get when they outlive their task.
- ``clear_failures``: the next so many clears fail with -50405 and the task keeps what it holds
  (its reservations, its pending value); a later clear of the same handle may succeed.
- Read.AutoStart (``in_stream.auto_start``, default true): reading an on-demand task that does
  not run starts and stops it around the read; with auto-start off: -200832.
- AO pins hold their value across stop and clear (M Series); ``reset_device`` puts 0 V on them
  (and is recorded: rigd must never call it).
- ``read_statuses`` / ``write_statuses`` / ``di_statuses``: a status per AI or CI read / AO write /
  DI read call (then 0), raised or warned through the real ``check_for_error`` (positive: a
  ``DaqWarning``).

The real-time functions the package does not expose are stood in for by ctypes callbacks with the
C signatures of NIDAQmx.h (declared here independently of ``hal.nidaq.realtime``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any
from unittest import mock

import numpy as np
from nidaqmx._library_interpreter import LibraryInterpreter
from nidaqmx.error_codes import DAQmxErrors

# int32 DAQmxWaitForNextSampleClock(TaskHandle taskHandle, float64 timeout, bool32 *isLate);
C_WAIT = ctypes.CFUNCTYPE(
    ctypes.c_int32, ctypes.c_void_p, ctypes.c_double, ctypes.POINTER(ctypes.c_uint32)
)
# int32 DAQmxSetRealTimeReportMissedSamp(TaskHandle taskHandle, bool32 data); (and ConvLate...)
C_SET_BOOL32 = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_uint32)
# int32 DAQmxSetRealTimeWaitForNextSampClkWaitMode(TaskHandle taskHandle, int32 data);
C_SET_INT32 = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_int32)

TASK_NUM_CHANS = 0x2181  # DAQmx_Task_NumChans
SAMP_CLK_RATE = 0x1344  # DAQmx_SampClk_Rate
SAMP_TIMING_TYPE = 0x1347  # DAQmx_SampTimingType
AI_CONV_RATE = 0x1848  # DAQmx_AI_Conv_Rate
AI_CONV_MAX_RATE = 0x22C9  # DAQmx_AI_Conv_MaxRate
AO_DATA_XFER_MECH = 0x134  # DAQmx_AO_DataXferMech
CI_DATA_XFER_MECH = 0x200  # DAQmx_CI_DataXferMech
ON_DEMAND = 10390  # DAQmx_Val_OnDemand
HWTSP = 12522  # DAQmx_Val_HWTimedSinglePoint
POLLED = 10264  # DAQmx_Val_Polled (programmed I/O)
TASK_VERIFY, TASK_COMMIT = 2, 3

TIMEBASE_HZ = 20e6  # the M Series sample and convert clocks divide it
MAX_CONVERT_HZ = 250e3

# Where NI-DAQmx is installed the "no driver" tests do not apply (nidaqmx looks it up this way).
DRIVER_INSTALLED = sys.platform.startswith("win") or ctypes.util.find_library("nidaqmx") is not None

# The digital lines of each PCI-6221 connector variant (port: lines).
PORT_LINES = {"PCI-6221": {0: 8, 1: 8, 2: 8}, "PCI-6221 (37-pin)": {0: 2, 1: 8}}
INTERNAL_AI = ("_aignd_vs_aignd", "_ao0_vs_aognd", "_ao1_vs_aognd", "_calref_vs_aignd")
READ_AUTO_START = 0x1826  # DAQmx_Read_AutoStart
INVALID_TASK = DAQmxErrors.INVALID_TASK.value  # -200088
TRANSFER_ABORTED = DAQmxErrors.PAL_TRANSFER_ABORTED.value  # -50405


@dataclass
class FakeTask:
    handle: int
    kind: str = ""  # ai | ao | ci | di | do
    chans: list[str] = field(default_factory=list)
    hwtsp: bool = False
    rate: float = 0.0
    source: str = ""
    on_demand_timing: bool = False  # SampTimingType set to on demand after the clock
    conv_rate: float | None = None
    xfer: dict[str, int] = field(default_factory=dict)
    state: str = "verified"  # verified | committed | running | cleared
    committed: bool = False  # explicitly (stop returns to committed)
    pending: float | None = None  # a clocked AO value waiting for the next edge
    read_auto_start: bool = True  # Read.AutoStart
    stale: bool = False  # made before the device went away: invalid once it is back


@functools.cache
def _autospec() -> Any:
    # Autospeccing the ~400 interpreter methods takes ~0.5 s; resetting one takes ~10 ms.
    return mock.create_autospec(LibraryInterpreter, instance=True)


class FakeDriver:
    """The autospecced interpreter plus the card's state."""

    def __init__(self, device: str = "Dev1", product: str = "PCI-6221") -> None:
        self.interp: Any = _autospec()
        self.interp.reset_mock(return_value=True, side_effect=True)
        self.device = device
        self.product = product
        self.tasks: dict[int, FakeTask] = {}
        self.ai_volts = np.zeros(0)
        self.counter_value = 0.0
        self.di_levels = np.ones(1, dtype=bool)  # the shipped map: one NC switch at rest (high)
        self.writes: list[tuple[int, float, bool]] = []  # AO: (task, value, auto_start)
        self.do_writes: list[tuple[int, bool]] = []  # DO: (task, level)
        self.pins: dict[str, float] = {f"{device}/ao0": 0.0, f"{device}/ao1": 0.0}
        self.do_pins: dict[str, bool] = {}
        self.held: dict[str, int] = {}  # resource -> task handle
        self.foreign: set[str] = set()  # resources another process holds
        self.resets: list[str] = []
        self.read_statuses: list[int] = []
        self.write_statuses: list[int] = []
        self.di_statuses: list[int] = []
        self.clock_stopped = False
        self.needs_polled = False
        self.drop_clocked = False  # a broken clocked path: clocked AO values never reach the pin
        self.gone = False
        self.gone_code = TRANSFER_ABORTED  # what calls on a pulled device's tasks fail with
        self.clear_failures = 0
        self.rt: FakeRealTime | None = None  # set by fake_driver()
        self._next = 0x1000
        self._error_text = ""
        self._last_chan = ""
        i = self.interp
        wrap = self._device_call
        on_task = self._task_call
        i.create_task.side_effect = wrap(self._create_task)
        i.get_task_attribute_string.return_value = "rigd"
        for name, kind in (
            ("create_ai_voltage_chan", "ai"),
            ("create_ao_voltage_chan", "ao"),
            ("create_ci_lin_encoder_chan", "ci"),
            ("create_di_chan", "di"),
            ("create_do_chan", "do"),
        ):
            getattr(i, name).side_effect = on_task(functools.partial(self._add_chan, kind))
        i.internal_get_last_created_chan.side_effect = lambda: self._last_chan
        i.get_task_attribute_uint32.side_effect = self._task_uint32
        task_calls: dict[str, Callable[..., Any]] = {
            "cfg_samp_clk_timing": self._cfg_clock,
            "set_timing_attribute_int32": self._set_timing_int32,
            "get_timing_attribute_double": self._timing_double,
            "set_timing_attribute_double": self._set_timing_double,
            "set_chan_attribute_int32": self._set_chan_int32,
            "task_control": self._task_control,
            "start_task": self._start,
            "stop_task": self._stop,
            "set_read_attribute_bool": self._set_read_bool,
            "get_read_attribute_bool": self._get_read_bool,
            "read_analog_f64": self._read_ai,
            "read_counter_f64_ex": self._read_ci,
            "read_digital_lines": self._read_di,
            "write_analog_f64": self._write_ao,
            "write_digital_lines": self._write_do,
        }
        for name, fn in task_calls.items():
            getattr(i, name).side_effect = on_task(fn)
        i.clear_task.side_effect = self._clear
        i.reset_device.side_effect = self._reset_device
        i.get_extended_error_info.side_effect = self._extended_error_info
        i.get_error_string.side_effect = lambda code: f"fake NI-DAQmx warning {code}"
        # The real error check (it raises DaqError with the extended error info).
        i.check_for_error.side_effect = functools.partial(LibraryInterpreter.check_for_error, i)

    # -- plumbing ----------------------------------------------------------------------------
    @staticmethod
    def key(handle: Any) -> int:
        return handle.value if isinstance(handle, ctypes.c_void_p) else int(handle)

    def task(self, handle: Any) -> FakeTask:
        return self.tasks[self.key(handle)]

    def task_of(self, physical: str) -> int:
        """The handle of the last (live, if any) task holding ``physical``."""
        found = [t for t in self.tasks.values() if physical in t.chans]
        live = [t for t in found if t.state != "cleared"]
        return (live or found)[-1].handle

    def calls(self, name: str) -> list[Any]:
        return [c for c in self.interp.mock_calls if c[0] == name]

    def fail(self, code: int, **kw: Any) -> None:
        """Raise what the real interpreter raises for a negative status ``code``."""
        self._error_text = f"fake NI-DAQmx: {DAQmxErrors(code).name}"
        LibraryInterpreter.check_for_error(self.interp, code, **kw)

    def _extended_error_info(self) -> str:
        text, self._error_text = self._error_text or "fake extended error info", ""
        return text

    def _device_call(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            if self.gone:
                self.fail(DAQmxErrors.DEV_CANNOT_BE_ACCESSED.value)
            return fn(*args)

        return call

    def _task_call(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """A call on a task: an invalid handle fails -200088 first; a pulled device's task fails
        with ``gone_code``, a new one's with -201003."""

        def call(task: Any, *args: Any) -> Any:
            t = self.tasks.get(self.key(task)) if task is not None else None
            if t is None or t.state == "cleared" or (t.stale and not self.gone):
                self.fail(INVALID_TASK)
            if self.gone:
                self.fail(self.gone_code if t.stale else DAQmxErrors.DEV_CANNOT_BE_ACCESSED.value)
            return fn(task, *args)

        return call

    def disappear(self) -> None:
        """The device is pulled (or its driver lost it) mid-run."""
        self.gone = True
        for t in self.tasks.values():
            if t.state != "cleared":
                t.stale = True

    def come_back(self) -> None:
        """The device is back, powered up afresh: AO at 0 V, DO low, nothing reserved."""
        self.gone = False
        self.held = {}
        for pin in self.pins:
            self.pins[pin] = 0.0
        for line in self.do_pins:
            self.do_pins[line] = False

    # -- names -------------------------------------------------------------------------------
    def _exists(self, kind: str, physical: str) -> bool:
        dev, _, rest = physical.partition("/")
        if dev != self.device:
            return False
        if kind == "ai":
            m = re.fullmatch(r"ai(\d+)", rest)
            return (m is not None and int(m.group(1)) < 16) or rest in INTERNAL_AI
        if kind == "ao":
            return rest in ("ao0", "ao1")
        if kind == "ci":
            return rest in ("ctr0", "ctr1")
        m = re.fullmatch(r"port(\d+)/line(\d+)", rest)
        lines = PORT_LINES[self.product]
        return m is not None and int(m.group(2)) < lines.get(int(m.group(1)), 0)

    def _terminal_exists(self, source: str) -> bool:
        if source in ("", "OnboardClock"):
            return True
        m = re.fullmatch(r"/([^/]+)/(.+)", source)
        if m is None or m.group(1) != self.device:
            return False
        npfi = 16 if self.product == "PCI-6221" else 8
        return m.group(2) in ("ai/SampleClock", "ao/SampleClock", "20MHzTimebase") or any(
            m.group(2) == f"PFI{k}" for k in range(npfi)
        )

    # -- configuration -----------------------------------------------------------------------
    def _create_task(self, name: str) -> tuple[ctypes.c_void_p, bool]:
        self._next += 0x10
        self.tasks[self._next] = FakeTask(self._next)
        return ctypes.c_void_p(self._next), True

    def _add_chan(self, kind: str, task: Any, physical: str, *args: Any) -> None:
        if not self._exists(kind, physical):
            self.fail(DAQmxErrors.PHYSICAL_CHAN_DOES_NOT_EXIST.value)
        t = self.task(task)
        t.kind = kind
        t.chans.append(physical)
        self._last_chan = physical

    def _task_uint32(self, task: Any, attribute: int) -> int:
        assert attribute == TASK_NUM_CHANS, hex(attribute)
        return len(self.task(task).chans)

    def _cfg_clock(self, task: Any, rate: float, source: str, edge: int, mode: int, n: int) -> None:
        t = self.task(task)
        t.rate, t.source, t.hwtsp, t.on_demand_timing = rate, source, mode == HWTSP, False

    def _set_timing_int32(self, task: Any, attribute: int, value: int) -> None:
        assert attribute == SAMP_TIMING_TYPE, hex(attribute)
        self.task(task).on_demand_timing = value == ON_DEMAND

    @staticmethod
    def _coerced(rate: float) -> float:
        return TIMEBASE_HZ / round(TIMEBASE_HZ / rate)

    def _timing_double(self, task: Any, attribute: int) -> float:
        t = self.task(task)
        if attribute == SAMP_CLK_RATE:
            return self._coerced(t.rate)
        if attribute == AI_CONV_RATE:
            return self._coerced(t.conv_rate or MAX_CONVERT_HZ)
        assert attribute == AI_CONV_MAX_RATE, hex(attribute)
        return MAX_CONVERT_HZ

    def _set_timing_double(self, task: Any, attribute: int, value: float) -> None:
        assert attribute == AI_CONV_RATE, hex(attribute)
        self.task(task).conv_rate = value

    def _set_chan_int32(self, task: Any, chan: str, attribute: int, value: int) -> None:
        assert attribute in (AO_DATA_XFER_MECH, CI_DATA_XFER_MECH), hex(attribute)
        self.task(task).xfer[chan] = value

    # -- the task state model ----------------------------------------------------------------
    def _verify(self, t: FakeTask) -> None:
        if t.hwtsp and t.on_demand_timing:
            self.fail(DAQmxErrors.ON_DEMAND_NOT_SUPPORTED_WITH_HW_TIMED_SINGLE_POINT.value)
        if t.hwtsp and not self._terminal_exists(t.source):
            self.fail(DAQmxErrors.INVALID_ROUTING_SOURCE_TERMINAL_NAME_ROUTING.value)
        wants_polled = self.needs_polled and t.hwtsp and t.kind in ("ao", "ci")
        if wants_polled and any(t.xfer.get(ch) != POLLED for ch in t.chans):
            code = (
                DAQmxErrors.HW_TIMED_SINGLE_POINT_AO_AND_DATA_XFER_NOT_PROG_IO
                if t.kind == "ao"
                else DAQmxErrors.CTR_HW_TIMED_SINGLE_POINT_AND_DATA_XFER_NOT_PROG_IO
            )
            self.fail(code.value)

    def _resources(self, t: FakeTask) -> set[str]:
        out = set(t.chans)
        if t.kind == "ai":
            out.add(f"{self.device}/ai converter")
        if t.kind == "ao" and t.hwtsp:
            out.add(f"{self.device}/ao timing engine")
        return out

    def _check_free(self, t: FakeTask) -> set[str]:
        need = self._resources(t)
        taken = {r for r in need if self.held.get(r, t.handle) != t.handle} | (need & self.foreign)
        if taken:
            self.fail(DAQmxErrors.PAL_RESOURCE_RESERVED.value)
        return need

    def _reserve(self, t: FakeTask) -> None:
        for r in self._check_free(t):
            self.held[r] = t.handle

    def _release(self, t: FakeTask) -> None:
        self.held = {r: h for r, h in self.held.items() if h != t.handle}

    def _task_control(self, task: Any, action: int) -> None:
        t = self.task(task)
        if action in (TASK_VERIFY, TASK_COMMIT):
            self._verify(t)
        if action == TASK_COMMIT:
            self._reserve(t)
            t.committed = True
            if t.state == "verified":
                t.state = "committed"

    def _start(self, task: Any) -> None:
        t = self.task(task)
        if t.state == "running":
            self.fail(DAQmxErrors.CAN_NOT_PERFORM_OP_WHILE_TASK_RUNNING.value)
        self._verify(t)
        self._reserve(t)
        t.state = "running"

    def _stop(self, task: Any) -> None:
        t = self.task(task)
        if t.state != "running":
            return
        t.pending = None  # a value that never saw its clock edge never reaches the pin
        t.state = "committed" if t.committed else "verified"
        if not t.committed:
            self._release(t)

    def _clear(self, task: Any) -> None:
        t = self.tasks.get(self.key(task)) if task is not None else None
        if t is None or t.state == "cleared":
            self.fail(INVALID_TASK)
        if self.clear_failures and not t.stale:
            self.clear_failures -= 1
            self.fail(TRANSFER_ABORTED)
        if not t.stale:
            self._release(t)
        t.state = "cleared"

    def _reset_device(self, name: str) -> None:
        self.resets.append(name)
        for pin in self.pins:
            self.pins[pin] = 0.0

    def edge(self) -> int:
        """One AI sample clock edge: clocked AO values reach their pins. The wait's status."""
        if self.gone:
            self._error_text = "fake NI-DAQmx: PAL_TRANSFER_ABORTED (the device is gone)"
            return self.gone_code
        ai_running = any(
            t.kind == "ai" and t.hwtsp and t.state == "running" and not t.stale
            for t in self.tasks.values()
        )
        if self.clock_stopped or not ai_running:
            self._error_text = "fake NI-DAQmx: OPERATION_TIMED_OUT (no sample clock)"
            return DAQmxErrors.OPERATION_TIMED_OUT.value
        for t in self.tasks.values():
            if t.kind == "ao" and t.state == "running" and t.pending is not None:
                if not self.drop_clocked:
                    self.pins[t.chans[0]] = t.pending
                t.pending = None
        return 0

    # -- I/O ---------------------------------------------------------------------------------
    def _auto(self, t: FakeTask, written: bool) -> None:
        """An on-demand read or write of a task that does not run: start, do it, stop."""
        kw = {"samps_per_chan_written" if written else "samps_per_chan_read": 0}
        if t.hwtsp:
            self.fail(
                DAQmxErrors.CANNOT_READ_WHEN_AUTO_START_FALSE_HW_TIMED_SINGLE_PT_AND_TASK_NOT_RUNNING.value,
                **kw,
            )
        self._verify(t)
        self._check_free(t)

    def _status(self, statuses: list[int], written: bool) -> None:
        status = statuses.pop(0) if statuses else 0
        kw = {"samps_per_chan_written" if written else "samps_per_chan_read": 1}
        if status:
            if status < 0:
                self.fail(status, **kw)
            self.interp.check_for_error(status, **kw)  # a positive status: a DaqWarning

    def _read(self, task: Any) -> FakeTask:
        t = self.task(task)
        if t.state != "running":
            if not t.read_auto_start and not t.hwtsp:
                self.fail(
                    DAQmxErrors.CANNOT_READ_WHEN_AUTO_START_FALSE_ON_DEMAND_AND_TASK_NOT_RUNNING.value,
                    samps_per_chan_read=0,
                )
            self._auto(t, written=False)
        return t

    def _set_read_bool(self, task: Any, attribute: int, value: bool) -> None:
        assert attribute == READ_AUTO_START, hex(attribute)
        self.task(task).read_auto_start = bool(value)

    def _get_read_bool(self, task: Any, attribute: int) -> bool:
        assert attribute == READ_AUTO_START, hex(attribute)
        return self.task(task).read_auto_start

    def _read_ai(
        self, task: Any, n: int, timeout: float, fill_mode: int, data: np.ndarray
    ) -> tuple[np.ndarray, int]:
        t = self._read(task)
        # The internal _aoK_vs_aognd channels read the AO pins; the others ai_volts, in order.
        external = iter(self.ai_volts)
        data[:] = [
            self.pins[ch.replace("_", "", 1).split("_vs_")[0]]
            if ch.split("/", 1)[1].startswith("_ao")
            else next(external)
            for ch in t.chans
        ]
        self._status(self.read_statuses, written=False)
        return data, 1

    def _read_ci(
        self, task: Any, n: int, timeout: float, fill_mode: int, data: np.ndarray
    ) -> tuple[np.ndarray, int]:
        self._read(task)
        data[:] = self.counter_value
        self._status(self.read_statuses, written=False)
        return data, 1

    def _read_di(
        self, task: Any, n: int, timeout: float, fill_mode: int, data: np.ndarray
    ) -> tuple[np.ndarray, int, int]:
        self._read(task)
        data[:] = self.di_levels
        self._status(self.di_statuses, written=False)
        return data, 1, 1

    def _write_ao(
        self, task: Any, n: int, auto_start: bool, timeout: float, layout: int, data: np.ndarray
    ) -> int:
        t = self.task(task)
        value = float(data[0])
        if t.state != "running":
            if t.hwtsp and not auto_start:
                self.fail(
                    DAQmxErrors.CANNOT_WRITE_NOT_STARTED_AUTO_START_FALSE_NOT_ON_DEMAND_HW_TIMED_SGL_PT.value,
                    samps_per_chan_written=0,
                )
            if t.hwtsp:
                self._start(task)
            elif not auto_start and t.state != "committed":
                self.fail(
                    DAQmxErrors.CANNOT_WRITE_WHEN_AUTO_START_FALSE_AND_TASK_NOT_RUNNING_OR_COMMITTED.value,
                    samps_per_chan_written=0,
                )
            else:
                self._verify(t)
                self._check_free(t)
        if t.hwtsp:
            t.pending = value
        else:
            self.pins[t.chans[0]] = value
        self.writes.append((t.handle, value, bool(auto_start)))
        self._status(self.write_statuses, written=True)
        return 1

    def _write_do(
        self, task: Any, n: int, auto_start: bool, timeout: float, layout: int, data: np.ndarray
    ) -> int:
        t = self.task(task)
        if t.state != "running":
            self._verify(t)
            self._check_free(t)
        self.do_pins[t.chans[0]] = bool(data[0])
        self.do_writes.append((t.handle, bool(data[0])))
        return 1


class FakeRealTime:
    """Stand-ins for the four real-time C functions, as ctypes callbacks with their C types.

    With a ``driver``, each wait is one sample clock edge of that fake card (its status when the
    clock has stopped); ``late`` and ``statuses`` script what the waits return after that.
    """

    def __init__(self, driver: FakeDriver | None = None) -> None:
        self.driver = driver
        self.calls: list[tuple[Any, ...]] = []
        self.late: list[bool] = []  # isLate per wait, in order (then False)
        self.statuses: list[int] = []  # status per wait, in order (then 0)
        self.DAQmxWaitForNextSampleClock = C_WAIT(self._wait)
        self.DAQmxSetRealTimeReportMissedSamp = C_SET_BOOL32(self._report)
        self.DAQmxSetRealTimeConvLateErrorsToWarnings = C_SET_BOOL32(self._conv)
        self.DAQmxSetRealTimeWaitForNextSampClkWaitMode = C_SET_INT32(self._wait_mode)

    def _wait(self, handle: int | None, timeout: float, is_late: Any) -> int:
        self.calls.append(("wait", handle, timeout))
        is_late[0] = 1 if (self.late.pop(0) if self.late else False) else 0
        edge = self.driver.edge() if self.driver is not None else 0
        scripted = self.statuses.pop(0) if self.statuses else 0
        return edge or scripted

    def _report(self, handle: int | None, value: int) -> int:
        self.calls.append(("report_missed", handle, value))
        return 0

    def _conv(self, handle: int | None, value: int) -> int:
        self.calls.append(("conv_late", handle, value))
        return 0

    def _wait_mode(self, handle: int | None, value: int) -> int:
        self.calls.append(("wait_mode", handle, value))
        return 0


@contextmanager
def fake_driver(product: str = "PCI-6221") -> Iterator[FakeDriver]:
    """The fake card behind nidaqmx; ``driver.rt`` stands in for the NI library itself (what
    ``nidaqmx._lib.lib_importer.windll`` returns), for the real-time calls."""
    from nidaqmx._lib import lib_importer

    driver = FakeDriver(product=product)
    driver.rt = FakeRealTime(driver)
    with (
        mock.patch("nidaqmx.utils._select_interpreter", autospec=True, return_value=driver.interp),
        mock.patch.object(lib_importer, "_windll", driver.rt),
    ):
        yield driver
