"""The core's shared memory file: private to its uid and of a fixed size once laid out."""

from __future__ import annotations

import errno
import os
import stat
import subprocess
import sys

from rigd.loop.shm import Channels, Layout

RESIZE = """
import os, sys
fd = os.open(sys.argv[1], os.O_RDWR)
for size in (0, int(sys.argv[2]) * 2):
    try:
        os.ftruncate(fd, size)
    except OSError as exc:
        print(exc.errno)
    else:
        print("resized")
"""


def test_the_memfd_is_0600_and_another_process_cannot_resize_it() -> None:
    layout = Layout(64, 8)
    ch, fd = Channels.create(layout)
    try:
        assert stat.S_IMODE(os.fstat(fd).st_mode) == 0o600
        # Another process of the same uid reaches the file the way an attacker would.
        proc = subprocess.run(
            [sys.executable, "-c", RESIZE, f"/proc/{os.getpid()}/fd/{fd}", str(layout.size)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.split() == [str(errno.EPERM), str(errno.EPERM)]
        assert os.fstat(fd).st_size == layout.size
        ch.status[0] = 1.0  # the mapping still works
    finally:
        ch.close()
        os.close(fd)
