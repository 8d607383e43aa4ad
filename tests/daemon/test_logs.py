"""The daemon's log for journald: priorities as <N> prefixes or native journal fields, levels."""

from __future__ import annotations

import json
import os
import socket
import struct
import sys
from pathlib import Path

import pytest
import structlog
from typer.testing import CliRunner

from rigd.cli import app
from rigd.daemon.logs import setup_logging


@pytest.fixture(autouse=True)
def _reset_structlog() -> object:
    yield
    structlog.reset_defaults()  # the next test's logging is its own


def journal_env(stream: object) -> dict[str, str]:
    st = os.fstat(stream.fileno())  # type: ignore[attr-defined]
    return {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}


def parse_datagram(data: bytes) -> dict[str, str]:
    """systemd's native journal protocol, both field forms."""
    out: dict[str, str] = {}
    while data:
        nl = data.index(b"\n")
        head = data[:nl]
        if b"=" in head:
            k, _, v = head.partition(b"=")
            out[k.decode()] = v.decode()
            data = data[nl + 1 :]
        else:
            (n,) = struct.unpack("<Q", data[nl + 1 : nl + 9])
            out[head.decode()] = data[nl + 9 : nl + 9 + n].decode()
            assert data[nl + 9 + n : nl + 10 + n] == b"\n"
            data = data[nl + 10 + n :]
    return out


def test_journal_stream_lines_carry_their_syslog_priority(tmp_path: Path) -> None:
    with open(tmp_path / "log", "w+") as f:
        log = setup_logging(f, env=journal_env(f))
        log.info("state", state="active")
        log.warning("overrun", missed=3)
        log.error("fault", reason="limit switch tripped")
        f.seek(0)
        lines = f.read().splitlines()
    assert [line[:3] for line in lines] == ["<6>", "<4>", "<3>"]
    assert json.loads(lines[2][3:])["reason"] == "limit switch tripped"


def test_plain_file_gets_plain_json_lines_and_the_level_filters(tmp_path: Path) -> None:
    with open(tmp_path / "log", "w+") as f:
        log = setup_logging(f, level="warning", env={})
        log.info("state", state="active")
        log.debug("noise")
        log.warning("overrun", missed=3)
        f.seek(0)
        lines = f.read().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["event"] == "overrun"
    with pytest.raises(ValueError, match="unknown log level 'loud'"):
        setup_logging(f, level="loud")


def test_native_journal_fields_so_journalctl_event_fault_works(tmp_path: Path) -> None:
    path = tmp_path / "journal.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(path))
    srv.settimeout(2.0)
    try:
        with open(tmp_path / "log", "w+") as f:
            log = setup_logging(f, journal_socket=path, env=journal_env(f))
            log.error("fault", reason="limit switch tripped", tick=42)
            try:
                raise RuntimeError("boom")
            except RuntimeError:
                log.exception("internal_error")
            got = [parse_datagram(srv.recv(65536)) for _ in range(2)]
            f.seek(0)
            assert f.read() == ""  # the journal took both; nothing doubled on stderr
        fault, exc = got
        assert fault["PRIORITY"] == "3" and fault["EVENT"] == "fault"
        assert fault["SYSLOG_IDENTIFIER"] == "rigd" and fault["RIGD_TICK"] == "42"
        assert fault["RIGD_REASON"] == "limit switch tripped"
        assert json.loads(fault["MESSAGE"])["reason"] == "limit switch tripped"
        # A traceback holds newlines: sent in the length-prefixed form, whole.
        assert exc["PRIORITY"] == "3" and "RuntimeError: boom" in exc["RIGD_EXCEPTION"]
        assert "Traceback" in exc["RIGD_EXCEPTION"].splitlines()[0]
    finally:
        srv.close()
    # The journal gone: the line goes to the stream, with its prefix.
    with open(tmp_path / "log2", "w+") as f:
        log = setup_logging(f, journal_socket=tmp_path / "absent.sock", env=journal_env(f))
        log.warning("overrun", missed=1)
        f.seek(0)
        assert f.read().startswith("<4>{")


def test_run_refuses_an_unknown_log_level() -> None:
    res = CliRunner().invoke(app, ["run", "--sim", "--log-level", "loud"])
    assert res.exit_code == 2 and "unknown --log-level 'loud'" in res.output


def test_priority_lines_prefix_each_line_only_on_the_journal_stream(tmp_path: Path) -> None:
    from rigd.platform.journal import priority_lines

    with (tmp_path / "err").open("w") as stream:
        st = os.fstat(stream.fileno())
        journal = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        text = "Traceback (most recent call last):\n  File x\nValueError: boom"
        assert priority_lines(text, "error", stream, journal) == (
            "<3>Traceback (most recent call last):\n<3>  File x\n<3>ValueError: boom\n"
        )
        assert priority_lines(text, "warning", stream, journal).startswith("<4>Traceback")
        assert priority_lines(text, "error", stream, {}) == text + "\n"  # a file, a terminal
        assert priority_lines(text, "error", stream, {"JOURNAL_STREAM": "1:2"}) == text + "\n"


def test_the_cores_traceback_reaches_the_journal_as_errors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # What the core writes to stderr when the loop raises past the tick's guard.
    from rigd.loop import core

    with (tmp_path / "err").open("w+") as stream:
        st = os.fstat(stream.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        monkeypatch.setattr(sys, "stderr", stream)
        try:
            raise RuntimeError("the tick raised")
        except RuntimeError:
            import traceback

            core._say(traceback.format_exc())
        stream.seek(0)
        lines = stream.read().splitlines()
    assert lines[0] == "<3>Traceback (most recent call last):"
    assert lines[-1] == "<3>RuntimeError: the tick raised"
    assert all(line.startswith("<3>") for line in lines)
