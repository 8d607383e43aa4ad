"""The ctypes path to DAQmxWaitForNextSampleClock and the real-time setters, against stand-ins
with the real C signatures: ctypes callbacks, and a small C library built with gcc."""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path
from typing import Any, NoReturn

import pytest
from nidaqmx.errors import DaqNotFoundError

from hal.base import BackendError
from hal.nidaq.realtime import RealTimeFunctions, SampleClockPacer
from tests._nidaq_fake import DRIVER_INSTALLED, FakeRealTime

PERIOD_S = 0.001


class FakeClock:
    """The monotonic clock the pacer uses only to size a late wait; tests set it by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def raise_backend_error(status: int, what: str) -> NoReturn:
    raise BackendError(f"{what}: status {status}")


def bound_pacer(rt_library: Any, handle: Any, clock: FakeClock) -> SampleClockPacer:
    funcs = RealTimeFunctions(rt_library)
    pacer = SampleClockPacer(PERIOD_S, timeout_s=0.25, clock=clock)
    pacer.bind(funcs.wait_for_next_sample_clock, handle, raise_backend_error)
    pacer.start()
    return pacer


def test_on_time_and_late_waits_through_a_ctypes_callback() -> None:
    rt = FakeRealTime()
    clock = FakeClock()
    pacer = bound_pacer(rt, ctypes.c_void_p(0xBEEF), clock)
    clock.t += PERIOD_S
    assert pacer.wait() == 0.0
    assert rt.calls[-1] == ("wait", 0xBEEF, 0.25)  # the handle and timeout arrive as C values
    assert (pacer.tick, pacer.missed, pacer.now()) == (1, 0, PERIOD_S)
    # Late: isLate set; the loop came back 3.5 periods after the last wake.
    rt.late.append(True)
    clock.t += 3.5 * PERIOD_S
    lateness = pacer.wait()
    assert lateness == pytest.approx(2.5 * PERIOD_S)
    assert (pacer.missed, pacer.tick, pacer.late_count) == (2, 4, 1)
    # Late by the status alone (ConvLateErrorsToWarnings: warning 209802), isLate clear.
    rt.statuses.append(209802)
    clock.t += 1.2 * PERIOD_S
    assert pacer.wait() == pytest.approx(0.2 * PERIOD_S)
    assert (pacer.missed, pacer.late_count) == (1, 2)  # at least one whenever DAQmx says late
    # Another warning is counted but is not lateness.
    rt.statuses.append(200000)
    clock.t += PERIOD_S
    assert pacer.wait() == 0.0
    assert (pacer.missed, pacer.warning_count) == (0, 1)


def test_a_late_read_or_write_makes_the_next_wait_late_once() -> None:
    rt = FakeRealTime()
    clock = FakeClock()
    pacer = bound_pacer(rt, 0x10, clock)
    clock.t += PERIOD_S
    pacer.wait()
    pacer.io_was_late()  # +209800/+209801 this tick, the wait itself was on time
    pacer.io_was_late()  # the write of the same tick too: still one overrun
    clock.t += PERIOD_S
    pacer.wait()
    assert (pacer.missed, pacer.late_count) == (1, 1)
    clock.t += PERIOD_S
    assert pacer.wait() == 0.0 and pacer.missed == 0
    # A tick whose wait was already late is not counted twice for its late read.
    rt.late.append(True)
    clock.t += 2.0 * PERIOD_S
    pacer.wait()
    pacer.io_was_late()
    clock.t += PERIOD_S
    pacer.wait()
    assert (pacer.missed, pacer.late_count) == (0, 2)


def test_a_negative_status_raises_through_on_error() -> None:
    rt = FakeRealTime()
    pacer = bound_pacer(rt, 0x10, FakeClock())
    rt.statuses.append(-209802)  # late, with late errors not converted to warnings
    with pytest.raises(BackendError, match="DAQmxWaitForNextSampleClock: status -209802"):
        pacer.wait()
    assert pacer.late_count == 1


def test_wait_before_bind_is_an_error() -> None:
    with pytest.raises(RuntimeError):
        SampleClockPacer(PERIOD_S).wait()


def test_a_library_without_the_function_fails_to_bind() -> None:
    class NoWait:
        DAQmxSetRealTimeReportMissedSamp = FakeRealTime().DAQmxSetRealTimeReportMissedSamp

    with pytest.raises(AttributeError):
        RealTimeFunctions(NoWait())


FAKE_C = r"""
/* Stand-ins with the exact NIDAQmx.h signatures of the three real-time functions. */
#include <stdint.h>
typedef void *TaskHandle;
typedef int32_t int32;
typedef uint32_t uInt32;
typedef uInt32 bool32;
typedef double float64;

static TaskHandle last_handle;
static float64 last_timeout;
static int32 calls;
static bool32 next_late;
static int32 next_status;
static bool32 report_missed = 99;
static bool32 conv_late = 99;
static int32 wait_mode = 99;

int32 DAQmxWaitForNextSampleClock(TaskHandle taskHandle, float64 timeout, bool32 *isLate) {
    last_handle = taskHandle; last_timeout = timeout; calls++;
    *isLate = next_late;
    return next_status;
}
int32 DAQmxSetRealTimeReportMissedSamp(TaskHandle taskHandle, bool32 data) {
    last_handle = taskHandle; report_missed = data; return 0;
}
int32 DAQmxSetRealTimeConvLateErrorsToWarnings(TaskHandle taskHandle, bool32 data) {
    last_handle = taskHandle; conv_late = data; return 0;
}
int32 DAQmxSetRealTimeWaitForNextSampClkWaitMode(TaskHandle taskHandle, int32 data) {
    last_handle = taskHandle; wait_mode = data; return 0;
}
void fake_next(bool32 late, int32 status) { next_late = late; next_status = status; }
TaskHandle fake_last_handle(void) { return last_handle; }
float64 fake_last_timeout(void) { return last_timeout; }
int32 fake_calls(void) { return calls; }
bool32 fake_report_missed(void) { return report_missed; }
bool32 fake_conv_late(void) { return conv_late; }
int32 fake_wait_mode(void) { return wait_mode; }
"""


@pytest.fixture(scope="module")
def c_library(tmp_path_factory: pytest.TempPathFactory) -> ctypes.CDLL:
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc is not installed: the compiled stand-in library cannot be built")
    d: Path = tmp_path_factory.mktemp("fake_nidaqmx")
    src, lib = d / "fake_nidaqmx.c", d / "libfake_nidaqmx.so"
    src.write_text(FAKE_C)
    subprocess.run([gcc, "-shared", "-fPIC", "-O1", "-o", str(lib), str(src)], check=True)
    cdll = ctypes.CDLL(str(lib))
    cdll.fake_next.argtypes = [ctypes.c_uint32, ctypes.c_int32]
    cdll.fake_last_handle.restype = ctypes.c_void_p
    cdll.fake_last_timeout.restype = ctypes.c_double
    cdll.fake_report_missed.restype = ctypes.c_uint32
    cdll.fake_conv_late.restype = ctypes.c_uint32
    cdll.fake_wait_mode.restype = ctypes.c_int32
    return cdll


def test_the_wait_through_a_compiled_c_library(c_library: ctypes.CDLL) -> None:
    clock = FakeClock()
    handle = ctypes.c_void_p(0x7F00DEAD0000)  # a 64-bit pointer survives the call intact
    pacer = bound_pacer(c_library, handle, clock)
    c_library.fake_next(0, 0)
    clock.t += PERIOD_S
    assert pacer.wait() == 0.0
    assert c_library.fake_last_handle() == 0x7F00DEAD0000
    assert c_library.fake_last_timeout() == 0.25
    assert c_library.fake_calls() == 1
    c_library.fake_next(1, 0)
    clock.t += 2.0 * PERIOD_S
    assert pacer.wait() == pytest.approx(PERIOD_S)
    assert (pacer.missed, pacer.late_count) == (1, 1)
    c_library.fake_next(0, -200474)
    with pytest.raises(BackendError, match="-200474"):
        pacer.wait()


def test_the_real_time_setters_through_a_compiled_c_library(c_library: ctypes.CDLL) -> None:
    funcs = RealTimeFunctions(c_library)
    assert funcs.set_report_missed_samp(0x1234, 1) == 0
    assert c_library.fake_report_missed() == 1
    assert c_library.fake_last_handle() == 0x1234
    assert funcs.set_conv_late_errors_to_warnings(0x5678, 0) == 0
    assert c_library.fake_conv_late() == 0
    assert c_library.fake_last_handle() == 0x5678
    assert funcs.set_wait_mode(0x9ABC, 12524) == 0  # DAQmx_Val_Poll, a signed int32
    assert c_library.fake_wait_mode() == 12524
    assert c_library.fake_last_handle() == 0x9ABC


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
def test_by_default_the_functions_come_from_the_library_nidaqmx_loads() -> None:
    # nidaqmx's own library importer is asked (and, without the driver, says so).
    with pytest.raises(DaqNotFoundError):
        RealTimeFunctions()
