"""The panel's command token: made 0640 beside the socket, refused when others may read it, and
the experiment form's arguments checked before any ``rigd experiment`` runs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rigd.panel.token import TOKEN_MODE, TokenError, load_or_create, matches, token_path


def test_the_token_is_made_once_readable_by_owner_and_group_only(tmp_path: Path) -> None:
    path = token_path(tmp_path / "rigd.sock")
    assert path == tmp_path / "panel.token"
    old = os.umask(0)  # the file's mode does not depend on the caller's umask
    try:
        token = load_or_create(path)
    finally:
        os.umask(old)
    assert len(token) >= 32 and path.stat().st_mode & 0o777 == TOKEN_MODE
    assert load_or_create(path) == token  # kept, not made anew
    assert matches(token, token) and not matches(token[:-1], token) and not matches(None, token)


def test_a_token_others_may_read_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "panel.token"
    path.write_text("secret\n")
    path.chmod(0o644)
    with pytest.raises(TokenError, match="readable by others"):
        load_or_create(path)


def test_experiment_arguments_are_checked() -> None:
    pytest.importorskip("starlette")
    from rigd.panel.app import _experiment_args

    assert _experiment_args("step", {"mm": 100, "from_mm": "50", "controller": "pid,tnpid"}) == [
        "100.0", "--from", "50.0", "--controller", "pid,tnpid",
    ]  # fmt: skip
    assert _experiment_args("sine", {"amplitude_mm": 5, "freq_hz": 0.5, "cycles": 2}) == [
        "5.0", "0.5", "--cycles", "2", "--controller", "all",
    ]  # fmt: skip
    for bad in ({}, {"mm": "ten"}, {"mm": 1, "controller": "pid; rm -rf /"}, {"mm": True}):
        with pytest.raises(ValueError):
            _experiment_args("step", bad)
