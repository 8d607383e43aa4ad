"""The lock and the socket against another user: a planted symlink or file is refused, a fake
socket served by someone else is not believed, and the default place is a directory of rigd's
own."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from rigd.client.connection import Client, DaemonUnreachableError
from rigd.daemon.startup import InstanceLock, StartError, own_runtime_dir
from rigd.protocol import default_socket_path, runtime_dir

NOBODY = 65534
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root to act as another user")


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A directory like /tmp: anyone may write in it (sticky)."""
    d = Path(tempfile.mkdtemp(prefix="rigd-shared-"))
    d.chmod(0o1777)
    try:
        yield d
    finally:
        for p in d.iterdir():
            p.unlink()
        d.rmdir()


def test_a_symlink_at_the_lock_is_refused_and_its_target_untouched(shared_dir: Path) -> None:
    victim = shared_dir / "victim"
    victim.write_text("precious\n")
    (shared_dir / "rigd.sock.lock").symlink_to(victim)
    with pytest.raises(StartError, match="symbolic link"):
        InstanceLock(shared_dir / "rigd.sock.lock").acquire()
    assert victim.read_text() == "precious\n"


@as_root
def test_a_lock_file_another_user_planted_is_refused(shared_dir: Path) -> None:
    lock = shared_dir / "rigd.sock.lock"
    lock.write_text("1\n")
    os.chown(lock, NOBODY, NOBODY)
    with pytest.raises(StartError, match=f"belongs to uid {NOBODY}"):
        InstanceLock(lock).acquire()
    assert lock.read_text() == "1\n"


def test_a_hard_link_at_the_lock_is_refused_and_its_target_untouched(shared_dir: Path) -> None:
    # Where fs.protected_hardlinks is off, a link to one of the daemon's own files passes the
    # uid check: the link count gives it away.
    victim = shared_dir / "victim"
    victim.write_text("precious\n")
    os.link(victim, shared_dir / "rigd.sock.lock")
    with pytest.raises(StartError, match="hard link"):
        InstanceLock(shared_dir / "rigd.sock.lock").acquire()
    assert victim.read_text() == "precious\n"


def test_a_lock_that_is_not_a_regular_file_is_refused(shared_dir: Path) -> None:
    os.mkfifo(shared_dir / "rigd.sock.lock")
    with pytest.raises(StartError, match="not a regular file"):
        InstanceLock(shared_dir / "rigd.sock.lock").acquire()


def test_the_own_lock_is_taken_and_released(tmp_path: Path) -> None:
    lock = InstanceLock(tmp_path / "rigd.sock.lock")
    lock.acquire()
    assert (tmp_path / "rigd.sock.lock").read_text() == f"{os.getpid()}\n"
    assert oct((tmp_path / "rigd.sock.lock").stat().st_mode & 0o777) == "0o600"
    lock.release()


FAKE_SERVER = """
import os, socket, sys
os.setgid(65534); os.setuid(65534)
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.bind(sys.argv[1]); s.listen(1)
print("ready", flush=True)
c, _ = s.accept()
c.recv(4096)
c.sendall(b'{"ok": true, "status": {"state": "idle"}}\\n')
c.close()
"""


@as_root
def test_root_does_not_believe_a_fake_socket_another_user_serves(shared_dir: Path) -> None:
    path = shared_dir / "rigd.sock"
    proc = subprocess.Popen(
        [sys.executable, "-c", FAKE_SERVER, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        with pytest.raises(DaemonUnreachableError, match=f"runs as uid {NOBODY}"):
            Client(path, timeout_s=5.0).request("status")
    finally:
        proc.kill()
        proc.wait()


def test_the_default_place_follows_the_runtime_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    configured = Path("/run/rigd/rigd.sock")
    monkeypatch.setenv("RUNTIME_DIRECTORY", "/run/rigd")
    assert default_socket_path(configured) == configured  # the shipped unit's place
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "rt"))
    assert default_socket_path(configured) == tmp_path / "rt" / "rigd.sock"
    monkeypatch.delenv("RUNTIME_DIRECTORY")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert default_socket_path(configured) == tmp_path / "rigd" / "rigd.sock"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert runtime_dir() == Path("/tmp/rigd-1000")
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    assert default_socket_path(configured) == configured


def test_the_runtime_directory_is_made_private_and_a_shared_one_refused(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, shared_dir: Path
) -> None:
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "rt"))
    own_runtime_dir(tmp_path / "rt")
    assert (tmp_path / "rt").stat().st_mode & 0o777 == 0o700
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(shared_dir))
    with pytest.raises(StartError, match="others may write in it"):
        own_runtime_dir(shared_dir)
