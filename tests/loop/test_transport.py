"""The loop's transport: the status writer generated from the layout covers every word."""

from __future__ import annotations

import re
from types import SimpleNamespace

import pytest

from rigd.config.load import Config
from rigd.loop import codes
from rigd.loop.shm import NSTATUS, STATUS_FIELDS, S
from rigd.loop.transport import (
    STATUS_GUARDS,
    STATUS_WRITES,
    Transport,
    status_source,
    status_writer,
)
from tests.loop.test_loop import make_loop, ticks

SENTINEL = -123456.5


def test_the_source_writes_each_word_once_at_its_index() -> None:
    src = status_source()
    written = [int(k) for k in re.findall(r"^\s*st\[(\d+)\] =", src, re.MULTILINE)]
    assert sorted(written) == list(range(NSTATUS))


def test_a_word_without_an_expression_fails_generation() -> None:
    writes = dict(STATUS_WRITES)
    del writes["ferr_mm"]
    with pytest.raises(ValueError, match="ferr_mm"):
        status_source(writes=writes)
    with pytest.raises(ValueError, match="new_word"):
        status_source(fields=(*STATUS_FIELDS, "new_word"))
    with pytest.raises(ValueError, match="gone_word"):
        status_source(writes={**STATUS_WRITES, "gone_word": "0.0"})


def test_publish_writes_every_word_when_every_guard_is_set(cfg: Config) -> None:
    loop = make_loop(cfg)
    ticks(loop, 5)
    loop.last_fault = (codes.F_FOLLOWING, (1.5, 2.5, 3.5), 42)
    loop.rows = SimpleNamespace(open=True, segment=3, manual=False, seg_dropped=7)
    loop.following = SimpleNamespace(error_mm=0.25, limit_mm=9.0)  # type: ignore[assignment]
    for k in range(NSTATUS):
        loop.status[k] = SENTINEL
    loop._publish()
    left = [STATUS_FIELDS[k] for k in range(NSTATUS) if loop.status[k] == SENTINEL]
    assert left == []
    st = loop.status
    assert st[S["tick"]] == loop.tick == 5
    assert st[S["position_mm"]] == loop.sample.position_mm
    assert (st[S["last_fault_code"]], st[S["last_fault_b"]]) == (codes.F_FOLLOWING, 2.5)
    assert st[S["last_fault_tick"]] == 42
    assert (st[S["rec_open"]], st[S["rec_segment"]], st[S["rec_dropped"]]) == (1.0, 3, 7)
    assert (st[S["ferr_mm"]], st[S["ferr_limit_mm"]]) == (0.25, 9.0)


def test_guarded_words_keep_their_value_while_the_guard_is_unset(cfg: Config) -> None:
    loop = make_loop(cfg)
    ticks(loop, 3)
    for k in range(NSTATUS):
        loop.status[k] = SENTINEL
    loop.last_fault = None
    loop.rows = None
    loop.following = None
    loop._publish()
    guarded = {name for names in STATUS_GUARDS.values() for name in names}
    for k, name in enumerate(STATUS_FIELDS):
        assert (loop.status[k] == SENTINEL) == (name in guarded), name
    assert loop.status[S["last_fault_code"]] == 0


def test_the_sequence_lock_ends_even_and_moves_by_two(cfg: Config) -> None:
    header = [0] * 32
    loop = make_loop(cfg)
    loop._seq = header
    loop._publish()
    loop._publish()
    assert header[2] == 4


def test_offline_transport_publishes_nothing_per_tick(cfg: Config) -> None:
    from rigd.controllers import build_controllers
    from rigd.loop.tick import ControlLoop
    from rigd.offline.backends import make_sim_backend

    backend = make_sim_backend(cfg, plant="identified")
    controllers = build_controllers(
        cfg.controllers_for("identified"), cfg.friction, cfg.rig.position.mm_per_v
    )
    loop = ControlLoop(backend, cfg.rig, controllers, "pid", transport=Transport.offline())
    loop.start()
    ticks(loop, 10)
    assert loop.tick == 10
    assert loop.status[S["tick"]] == 0  # the words of construction, not rewritten per tick
    assert loop.period.count == 0


def test_a_traceback_through_the_writer_shows_its_line() -> None:
    import traceback

    fn = status_writer("def _publish(self):\n    st = self.status\n    st[0] = 1 / 0\n")
    with pytest.raises(ZeroDivisionError) as excinfo:
        fn(SimpleNamespace(status=[0.0]))  # type: ignore[arg-type]
    assert "st[0] = 1 / 0" in "".join(traceback.format_exception(excinfo.value))


def test_a_guarded_word_may_read_any_local() -> None:
    src = status_source(
        fields=("a", "b"),
        writes={"a": "x.v + y.w", "b": "y.w"},
        guards={"x": ("a",)},
        local_names={"x": "self.x", "y": "self.y"},
    )
    fn = status_writer(src)
    obj = SimpleNamespace(_seq=None, status=[0.0, 0.0], x=SimpleNamespace(v=1.0), y=None)
    obj.y = SimpleNamespace(w=2.0)
    fn(obj)  # type: ignore[arg-type]
    assert obj.status == [3.0, 2.0]
    obj.x = None
    obj.y.w = 5.0
    fn(obj)  # type: ignore[arg-type]
    assert obj.status == [3.0, 5.0]
