"""NI-DAQmx real-time calls the ``nidaqmx`` package does not expose, through ctypes, and the
hardware-clock pacer built on ``DAQmxWaitForNextSampleClock``.

The C signatures (NIDAQmx.h)::

    int32 DAQmxWaitForNextSampleClock(TaskHandle taskHandle, float64 timeout, bool32 *isLate);
    int32 DAQmxSetRealTimeReportMissedSamp(TaskHandle taskHandle, bool32 data);
    int32 DAQmxSetRealTimeConvLateErrorsToWarnings(TaskHandle taskHandle, bool32 data);
    int32 DAQmxSetRealTimeWaitForNextSampClkWaitMode(TaskHandle taskHandle, int32 data);

``TaskHandle`` is ``void*``, ``bool32`` is ``uInt32``. Each function is re-typed from its address
with exactly these prototypes, so the arguments are converted the same way whether the symbol
comes from the NI library or from a stand-in in a test.
"""

from __future__ import annotations

import ctypes
import sys
import time
from collections.abc import Callable
from typing import Any, NoReturn

from hal.base import Pacer

# Late statuses (nidaqmx.error_codes). With ConvLateErrorsToWarnings set, DAQmx returns the
# positive warnings: 209802 from the wait (a clock missed), 209800 / 209801 from a read / write
# that did not complete before the next sample clock; otherwise the negative errors, and
# -209803 from the wait for 3 or more clocks missed. (+209803 is an unrelated warning.)
LATE_WARNINGS = frozenset({209802})
LATE_IO_WARNINGS = frozenset({209800, 209801})
LATE_ERRORS = frozenset({-209802, -209803})
LATE_IO_ERRORS = frozenset({-209800, -209801})

# DAQmx_RealTime_WaitForNextSampClkWaitMode values (nidaqmx.constants.WaitMode).
WAIT_MODES = {"interrupt": 12523, "poll": 12524}

# On Windows the NI library uses __stdcall (nidaqmx loads it with windll); elsewhere cdecl.
_FUNCTYPE: Any = (
    getattr(ctypes, "WINFUNCTYPE", ctypes.CFUNCTYPE)
    if sys.platform.startswith("win")
    else ctypes.CFUNCTYPE
)
WAIT_PROTO = _FUNCTYPE(
    ctypes.c_int32, ctypes.c_void_p, ctypes.c_double, ctypes.POINTER(ctypes.c_uint32)
)
SET_BOOL32_PROTO = _FUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_uint32)
SET_INT32_PROTO = _FUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_int32)

WAIT_NAME = "DAQmxWaitForNextSampleClock"
REPORT_MISSED_NAME = "DAQmxSetRealTimeReportMissedSamp"
CONV_LATE_NAME = "DAQmxSetRealTimeConvLateErrorsToWarnings"
WAIT_MODE_NAME = "DAQmxSetRealTimeWaitForNextSampClkWaitMode"


def _typed(library: Any, name: str, proto: Any) -> Any:
    """``name`` from ``library`` (a ctypes library or any object holding ctypes function
    pointers), re-typed with ``proto``. AttributeError if the library has no such function."""
    fn = getattr(library, name)
    address = ctypes.cast(fn, ctypes.c_void_p).value
    if not address:
        raise AttributeError(f"{name} has a null address")
    return proto(address)


class RealTimeFunctions:
    """The four real-time entry points, typed, from one library.

    ``library`` defaults to the NI-DAQmx library ``nidaqmx`` itself loaded (which raises
    ``DaqNotFoundError`` if the driver is missing); tests pass a stand-in.
    """

    def __init__(self, library: Any | None = None) -> None:
        if library is None:
            from nidaqmx._lib import lib_importer  # the same DLL the nidaqmx package calls

            library = lib_importer.windll
        self._library = library  # keeps a ctypes callback stand-in alive
        self.wait_for_next_sample_clock = _typed(library, WAIT_NAME, WAIT_PROTO)
        self.set_report_missed_samp = _typed(library, REPORT_MISSED_NAME, SET_BOOL32_PROTO)
        self.set_conv_late_errors_to_warnings = _typed(library, CONV_LATE_NAME, SET_BOOL32_PROTO)
        self.set_wait_mode = _typed(library, WAIT_MODE_NAME, SET_INT32_PROTO)


def handle_value(task_handle: Any) -> int | None:
    """A task handle as the integer ``void*`` (nidaqmx keeps it as ``ctypes.c_void_p``)."""
    if isinstance(task_handle, ctypes.c_void_p):
        return task_handle.value
    return int(task_handle)


class SampleClockPacer(Pacer):
    """Paces the loop on the AI sample clock: ``wait()`` is ``DAQmxWaitForNextSampleClock``.

    The clock is the card's, so deadlines never drift against the samples. What ``wait()``
    reports:

    - on time (``isLate`` false, status 0): lateness 0.0 and ``missed`` 0. The driver returns on
      the clock edge; its own wake-up latency is not observable through this call.
    - late (``isLate`` true, or status 209802 when late errors are converted to
      warnings): DAQmx returns at once. ``lateness`` is the time past the edge the loop was due
      to service (monotonic time since the previous wake minus one period, >= 0), ``missed`` the
      clocks not serviced (at least 1), and ``late_count`` counts late waits.
    - status < 0: ``on_error(status, what)`` is called and must raise (the backend raises
      :class:`~hal.base.BackendError` carrying the driver's message).
    - a read or write of the tick that came back late (+209800/+209801, see
      :meth:`io_was_late`) while the wait itself was on time: the next wait is late, as if
      ``isLate`` had said so. One late tick is one overrun, however many calls said it.

    ``bind()`` gives it the function and the task handle once the AI task exists. ``now()`` is
    the sample clock's time of the edge last serviced (``tick * period_s``).
    """

    def __init__(
        self,
        period_s: float,
        timeout_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(period_s)
        self.timeout_s = timeout_s
        self._clock = clock  # only to estimate how late a late wait was
        self.late_count = 0
        self.warning_count = 0  # positive statuses other than lateness
        self.positive_count = 0  # every positive status (lateness included)
        self.last_status = 0
        self._wait: Callable[..., int] | None = None
        self._handle: int | None = None
        self._on_error: Callable[[int, str], NoReturn] | None = None
        # Preallocated out-parameter: no per-tick allocation in wait().
        self._is_late = ctypes.c_uint32(0)
        self._is_late_ref = ctypes.byref(self._is_late)
        self._t_prev = 0.0
        self._io_late = False  # a read/write of the last tick was late: the next wait is late
        self._wait_late = False  # the driver said the last wait was late

    def io_was_late(self) -> None:
        """A read or write of this tick finished after the next sample clock."""
        if not self._wait_late:  # the driver said this tick's wait was late: counted already
            self._io_late = True

    def bind(
        self,
        wait_fn: Callable[..., int],
        task_handle: Any,
        on_error: Callable[[int, str], NoReturn],
    ) -> None:
        self._wait = wait_fn
        self._handle = handle_value(task_handle)
        self._on_error = on_error

    def start(self) -> None:
        self.tick = 0
        self.missed = 0
        self._io_late = self._wait_late = False
        self._t_prev = self._clock()

    def now(self) -> float:
        return self.tick * self.period_s

    def wait(self) -> float:
        wait, on_error = self._wait, self._on_error
        if wait is None or on_error is None:
            raise RuntimeError("SampleClockPacer.wait() before bind()")
        self._is_late.value = 0
        status = wait(self._handle, self.timeout_s, self._is_late_ref)
        t = self._clock()
        self.last_status = status
        late = bool(self._is_late.value)
        if status < 0:
            if status in LATE_ERRORS:
                self.late_count += 1
            on_error(status, WAIT_NAME)
        elif status > 0:
            self.positive_count += 1
            if status in LATE_WARNINGS:
                late = True
            else:
                self.warning_count += 1
        self._wait_late = late
        late = late or self._io_late
        self._io_late = False
        period = self.period_s
        elapsed = t - self._t_prev
        self._t_prev = t
        if not late:
            self.missed = 0
            self.tick += 1
            return 0.0
        self.late_count += 1
        # Edges that passed since the previous wake, by the monotonic clock; DAQmx said late, so
        # at least one clock went by unserviced whatever the estimate says.
        missed = max(1, int(elapsed / period) - 1)
        self.missed = missed
        self.tick += missed + 1
        lateness = elapsed - period
        return lateness if lateness > 0.0 else 0.0
