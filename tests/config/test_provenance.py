"""meta.json's provenance: versions, the NI driver, the git commit, host and config digest."""

from __future__ import annotations

import importlib.metadata
import json
import platform
import shutil
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
import scipy
from typer.testing import CliRunner

from rigd import __version__
from rigd.cli import app
from rigd.config.load import Config
from rigd.config.provenance import git_commit, ni_driver_version, package_version, source_root
from rigd.daemon.recorder import read_recording
from tests._nidaq_fake import DRIVER_INSTALLED, fake_driver
from tests.analysis.test_export import record_idle_then_active
from tests.cli.test_nidaq_cli import _system

REPO = Path(__file__).resolve().parents[2]
FIELDS = {
    "rigd", "python", "numpy", "scipy", "nidaqmx", "ni_driver", "git_commit", "git_dirty", "host",
    "config_digest",
}  # fmt: skip


def _expected_commit() -> str | None:
    if not (REPO / ".git").exists() or shutil.which("git") is None:
        return None
    done = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    return done.stdout.strip() if done.returncode == 0 else None


def _check(prov: dict[str, object], digest: str) -> None:
    assert set(prov) == FIELDS
    assert prov["rigd"] == __version__ and prov["python"] == platform.python_version()
    assert prov["numpy"] == np.__version__ and prov["scipy"] == scipy.__version__
    assert prov["nidaqmx"] == importlib.metadata.version("nidaqmx")
    assert prov["host"] == socket.gethostname() and prov["config_digest"] == digest
    if not DRIVER_INSTALLED:
        assert prov["ni_driver"] == "absent"
    commit = _expected_commit()
    assert prov["git_commit"] == commit
    assert (prov["git_dirty"] is None) == (commit is None)


def test_a_recording_says_where_it_came_from(cfg: Config, tmp_path: Path) -> None:
    meta, _ = read_recording(record_idle_then_active(cfg, tmp_path))
    _check(meta["provenance"], cfg.digest)
    assert source_root() == REPO  # the tests run on the checkout's rigd


def test_simulate_out_sidecars_say_so_too(cfg: Config, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["simulate", "--controller", "pid", "--duration", "0.1", "--out", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    _check(json.loads((tmp_path / "pid.json").read_text())["provenance"], cfg.digest)


def test_no_checkout_no_commit(tmp_path: Path) -> None:
    # An installed wheel: rigd's folder is in site-packages, which is no git checkout.
    assert git_commit(tmp_path) == (None, None)
    (tmp_path / ".git").write_text("gitdir: /nowhere\n")  # a broken worktree link
    assert git_commit(tmp_path) == (None, None)


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_a_checkout_gives_its_commit_and_whether_it_is_dirty(tmp_path: Path) -> None:
    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(tmp_path), *args], capture_output=True, text=True, check=True
        ).stdout.strip()

    git("init", "-q")
    (tmp_path / "f.txt").write_text("one\n")
    git("add", "f.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    assert git_commit(tmp_path) == (git("rev-parse", "HEAD"), False)
    (tmp_path / "f.txt").write_text("two\n")
    assert git_commit(tmp_path) == (git("rev-parse", "HEAD"), True)


def test_the_driver_version_when_it_answers() -> None:
    with fake_driver() as d:
        _system(d)
        assert ni_driver_version(ask=True) == "2025.1.0"


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
def test_no_driver_is_absent() -> None:
    assert ni_driver_version() == "absent"  # the library lookup: nidaqmx is not even asked
    assert ni_driver_version(ask=True) == "absent"  # asked: it says it is not installed


def test_a_package_that_is_not_installed_is_absent() -> None:
    assert package_version("no-such-distribution-rigd") == "absent"
