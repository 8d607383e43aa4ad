"""rigd.progress: a bar on a terminal's stderr, nothing at all otherwise; stdout left alone."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from rigd.progress import Bar, progress_bar

# Strings rich draws: the bar's glyph and the "M/N" column.
BAR_GLYPH = "━"


def run_with_pty_stderr(
    args: list[str], *, stdout_tty: bool = False, timeout_s: float = 120.0
) -> tuple[str, str, int]:
    """Run ``args`` with stderr (and ``stdout_tty``: stdout too) on a pseudo-terminal.

    Returns what the terminal received, what stdout's pipe received, and the exit code.
    """
    master, slave = pty.openpty()
    env = {**os.environ, "TERM": "xterm", "COLUMNS": "100"}
    env.pop("FORCE_COLOR", None)
    env.pop("NO_COLOR", None)
    proc = subprocess.Popen(
        args,
        stdin=subprocess.DEVNULL,
        stdout=slave if stdout_tty else subprocess.PIPE,
        stderr=slave,
        env=env,
    )
    os.close(slave)
    seen = b""
    while True:
        ready, _, _ = select.select([master], [], [], timeout_s)
        if not ready:
            proc.kill()
            break
        try:
            chunk = os.read(master, 65536)
        except OSError:  # EIO: every writer closed the terminal
            break
        if not chunk:
            break
        seen += chunk
    out = proc.stdout.read() if proc.stdout is not None else b""
    code = proc.wait(timeout=timeout_s)
    os.close(master)
    return seen.decode("utf-8", "replace"), out.decode(), code


SNIPPET = textwrap.dedent(
    """
    import typer
    from rigd.progress import progress_bar
    with progress_bar(3, "work") as bar:
        for i in range(3):
            typer.echo(f"line {i}")
            typer.echo(f"note {i}", err=True)
            bar()
    typer.echo("end")
    """
)


NESTED = textwrap.dedent(
    """
    from rigd.progress import progress_bar
    with progress_bar(2, "sweep") as outer:
        for p in range(2):
            with progress_bar(3, f"point {p}") as inner:
                assert inner.enabled
                for _ in range(3):
                    inner()
            outer()
    print("done")
    """
)


def test_a_bar_inside_a_bar_is_a_second_line_of_the_same_display() -> None:
    seen, out, code = run_with_pty_stderr([sys.executable, "-c", NESTED])
    assert code == 0, seen  # no rich LiveError: one display for both
    assert "sweep" in seen and "point 0" in seen and "point 1" in seen and "3/3" in seen
    assert out == "done\n"


def test_silent_when_stderr_is_not_a_terminal(capfd: pytest.CaptureFixture[str]) -> None:
    with progress_bar(10, "work") as bar:
        assert not bar.enabled
        bar()
        bar(3)
        bar.update(5, total=20, description="other")
        bar.report(7, 20)
    out, err = capfd.readouterr()
    assert (out, err) == ("", "")


def test_disabled_explicitly_is_a_no_op() -> None:
    bar = Bar()
    assert not bar.enabled
    bar(2)
    bar.update(1, total=2)


def test_subprocess_with_piped_stderr_prints_only_its_lines() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", SNIPPET], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0
    assert proc.stdout == "line 0\nline 1\nline 2\nend\n"
    assert proc.stderr == "note 0\nnote 1\nnote 2\n"


def test_bar_drawn_on_a_terminal_and_stdout_untouched() -> None:
    seen, out, code = run_with_pty_stderr([sys.executable, "-c", SNIPPET])
    assert code == 0
    assert BAR_GLYPH in seen
    assert "work" in seen and "3/3" in seen
    # stdout is a pipe: the lines stay on stdout, clean, nothing of the bar in them.
    assert out == "line 0\nline 1\nline 2\nend\n"
    # stderr lines printed while the bar is drawn come out on their own line above it.
    for i in range(3):
        assert f"\r\x1b[2Knote {i}\r\n" in seen


def test_stdout_on_the_same_terminal_goes_above_the_bar() -> None:
    seen, _, code = run_with_pty_stderr([sys.executable, "-c", SNIPPET], stdout_tty=True)
    assert code == 0
    assert BAR_GLYPH in seen
    for i in range(3):
        assert f"\r\x1b[2Kline {i}\r\n" in seen
    assert seen.rstrip().endswith("end")


def test_simulate_draws_a_bar_on_a_terminal_and_keeps_stdout_clean(tmp_path: Path) -> None:
    # The bar on the terminal (stderr), the JSON report alone on stdout's pipe.
    args = [sys.executable, "-m", "rigd", "simulate", "--controller", "pid,tnpid"]
    seen, out, code = run_with_pty_stderr([*args, "--duration", "0.5", "--json"])
    assert code == 0, seen
    assert BAR_GLYPH in seen and "simulate tnpid (0.5 s)" in seen and "2/2" in seen
    doc = json.loads(out)
    assert [r["controller"] for r in doc["runs"]] == ["pid", "tnpid"]
    # Not a terminal: not a byte on stderr.
    proc = subprocess.run(
        [*args, "--duration", "0.5", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and proc.stderr == ""
    assert "wall time: pid" in proc.stdout and (tmp_path / "tnpid.csv").exists()


def test_compare_study_counts_its_runs_on_the_bar() -> None:
    args = [sys.executable, "-m", "rigd", "simulate", "--compare-study", "--duration", "0.2"]
    seen, out, code = run_with_pty_stderr(args)
    assert code == 0, seen
    assert BAR_GLYPH in seen and "compare-study" in seen and "12/12" in seen
    assert out.startswith("Generated by `rigd simulate --compare-study` (0.2 s runs")


def test_report_shows_its_steps_on_the_bar(tmp_path: Path) -> None:
    sim = tmp_path / "sim"
    made = subprocess.run(
        [sys.executable, "-m", "rigd", "simulate", "--controller", "pid", "--duration", "0.5",
         "--out", str(sim)],
        capture_output=True, timeout=120,
    )  # fmt: skip
    assert made.returncode == 0
    seen, out, code = run_with_pty_stderr([sys.executable, "-m", "rigd", "report", str(sim)])
    assert code == 0, seen
    assert BAR_GLYPH in seen and "report: reading the runs" in seen and "1/1" in seen
    assert "Steady state" in out and "\x1b" not in out


def test_sweep_counts_its_trials_on_the_bar(tmp_path: Path) -> None:
    args = [sys.executable, "-m", "rigd", "sweep", "--controller", "pid", "--workers", "1"]
    args += ["--grid", "controllers.pid.kp=40,60", "--ref", "step:0:20:0.3", "--plant"]
    args += ["identified", "--out", str(tmp_path / "t.csv")]
    seen, out, code = run_with_pty_stderr(args)
    assert code == 0, seen
    assert BAR_GLYPH in seen and "sweep" in seen and "2/2" in seen
    assert "2 trial(s) on serial" in out


def test_tune_counts_its_trials_on_the_bar(tmp_path: Path) -> None:
    args = [sys.executable, "-m", "rigd", "tune", "--controller", "pid", "--plant", "pneumatic"]
    args += ["--trials", "4", "--batch", "2", "--workers", "1", "--holdout", "none"]
    args += ["--param", "controllers.pid.kp=log:20:80", "--reference", "step:0:30:1", "--json"]
    seen, out, code = run_with_pty_stderr(args)
    assert code == 0, seen
    assert BAR_GLYPH in seen and "tune pid on pneumatic" in seen and "4/4" in seen
    assert json.loads(out)["ran"] == 4
