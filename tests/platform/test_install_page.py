"""docs/install.md and the script its commands were run with (docs/install-check.sh) agree."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PAGE = REPO / "docs" / "install.md"
SCRIPT = REPO / "docs" / "install-check.sh"


def _page_commands() -> list[str]:
    """The page's command lines: its indented blocks, comments and `#` notes cut off."""
    commands = []
    for line in PAGE.read_text().splitlines():
        if line.startswith("    ") and line.strip() and not line.strip().startswith("#"):
            commands.append(re.sub(r"\s+#.*$", "", line.strip()))
    return commands


def test_every_command_run_here_is_on_the_page_as_run() -> None:
    page = _page_commands()
    ran = [
        re.sub(r"; echo .*$", "", line)
        for line in SCRIPT.read_text().splitlines()
        if line and not line.startswith(("#", "set ", "export ", "getent ", "sed ", "useradd "))
    ]
    # The script's Debian stand-ins for the page's lines (its header says why).
    stand_in = {
        "apt-get install -s git python3-venv dkms linux-headers-amd64 mokutil": (
            "apt install -y git python3-venv dkms linux-headers-$(uname -r) mokutil"
        ),
        "usermod -aG rigd op": "usermod -aG rigd OPERATOR",
    }
    for line in ran:
        cmd = line.split(" | ")[0].split(" </dev/null")[0].removesuffix(" || exit 1")
        cmd = stand_in.get(cmd, cmd)
        if cmd.startswith(("su - op", "/opt/rigd/bin/python -c", "grep -h")):
            continue  # the checks of steps 5, 6 and 9, spelled for a script
        assert cmd in page, f"install-check.sh runs {cmd!r}, which docs/install.md does not show"


def test_the_page_marks_what_was_run_and_what_was_not() -> None:
    text = PAGE.read_text()
    steps = re.split(r"^## \d+\. ", text, flags=re.M)[1:]
    assert len(steps) == 10
    for step in steps:
        title = step.splitlines()[0]
        assert "*Run here:*" in step or "*Not run here*" in step, title
    assert "rigd hal check --config /etc/rigd --clocked" in steps[-1]
