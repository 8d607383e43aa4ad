"""Shell completion (typer's, bash protocol): controller names, plants and profiles."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rigd.cli.app import complete_from

RIGD = Path(sys.executable).parent / "rigd"


def test_complete_from_handles_comma_lists() -> None:
    c = complete_from("pid", "pid+fss", "tnpid", lists=True)
    assert c("") == ["pid", "pid+fss", "tnpid", "all"]
    assert c("pid,t") == ["pid,tnpid"]
    assert complete_from("step", "ramp")("r") == ["ramp"]


@pytest.mark.parametrize(
    ("line", "want"),
    [
        ("rigd switch tn", ["tnpid", "tnpid+fss"]),
        ("rigd move 10 --profile ", ["step", "ramp", "min_jerk"]),
        ("rigd simulate --plant ", ["identified", "pneumatic"]),
        ("rigd check stability --controller pid,tn", ["pid,tnpid", "pid,tnpid+fss"]),
        ("rigd run --controller pid", ["pid", "pid+fss"]),
    ],
)
def test_bash_completion_offers_the_names(line: str, want: list[str]) -> None:
    words = line.split()
    cword = len(words) if line.endswith(" ") else len(words) - 1
    env = {**os.environ, "_RIGD_COMPLETE": "complete_bash", "COMP_WORDS": line,
           "COMP_CWORD": str(cword)}  # fmt: skip
    out = subprocess.run([str(RIGD)], env=env, capture_output=True, text=True, timeout=60)
    assert sorted(out.stdout.split()) == sorted(want), out.stderr
