"""The rig lock's directory: made and checked by the one function every path uses, whoever
takes the lock (the daemon, a verb that opens the card)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rigd.platform.lock import RigLock, RigLockRefused, lock_path
from rigd.protocol import DEFAULT_SOCKET, SOCKET_ENV, socket_path


def test_the_lock_makes_the_runtime_directory_private_whatever_the_umask(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    rt = tmp_path / "rt"
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(rt))
    old = os.umask(0o022)
    try:
        with RigLock(rt / "rigd.sock.lock") as lock:
            assert lock.held
    finally:
        os.umask(old)
    assert rt.stat().st_mode & 0o777 == 0o700


def test_the_lock_refuses_a_planted_runtime_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # Another user's directory behind a link at the runtime directory's name (/tmp/rigd-UID):
    # the lock file must not be made in it.
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    rt = tmp_path / "rt"
    rt.symlink_to(theirs)
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(rt))
    with pytest.raises(RigLockRefused, match="not a directory"):
        RigLock(rt / "rigd.sock.lock").acquire()
    assert not any(theirs.iterdir())


def test_a_directory_the_administrator_names_is_made_as_before(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "rt"))
    named = tmp_path / "elsewhere" / "deeper"
    with RigLock(named / "rigd.sock.lock"):
        assert named.is_dir()


def test_the_socket_is_resolved_in_one_order(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "rt"))
    monkeypatch.delenv(SOCKET_ENV, raising=False)
    assert socket_path() == tmp_path / "rt" / DEFAULT_SOCKET.name
    assert socket_path(configured=Path("/etc/x/my.sock")) == tmp_path / "rt" / "my.sock"
    monkeypatch.setenv(SOCKET_ENV, str(tmp_path / "env.sock"))
    assert socket_path() == tmp_path / "env.sock"
    assert socket_path(tmp_path / "given.sock") == tmp_path / "given.sock"
    assert lock_path(socket_path()) == tmp_path / "env.sock.lock"
