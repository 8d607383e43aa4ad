"""The panel's command token: a random secret in a file only the daemon's group can read.

Viewing needs no token; every command does (docs/panel.md). The file is ``panel.token`` beside the
control socket (the runtime directory rigd owns), mode 0640, its group the socket's group, so the
operators who may use the socket may read it and nobody else.
"""

from __future__ import annotations

import contextlib
import hmac
import os
import secrets
from pathlib import Path

TOKEN_NAME = "panel.token"
TOKEN_MODE = 0o640


class TokenError(Exception):
    """The token file cannot be read or made (its path and why)."""


def token_path(socket_path: Path) -> Path:
    return socket_path.parent / TOKEN_NAME


def load_or_create(path: Path, group_of: Path | None = None) -> str:
    """The token in ``path``, made (0640, the group of ``group_of`` when given) if missing or
    empty. A file others may read is refused: the token would be everyone's."""
    try:
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        text = ""
    except (OSError, UnicodeDecodeError) as exc:
        raise TokenError(f"cannot read {path}: {exc}") from None
    if text:
        mode = path.stat().st_mode & 0o777
        if mode & 0o007:
            raise TokenError(
                f"{path} is readable by others (mode {mode:04o}); chmod 0640 it or delete it "
                "for a new token"
            )
        return text
    token = secrets.token_urlsafe(24)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, TOKEN_MODE)
        try:
            os.fchmod(fd, TOKEN_MODE)  # whatever the umask
            if group_of is not None:
                with contextlib.suppress(OSError):
                    os.fchown(fd, -1, group_of.stat().st_gid)
            os.write(fd, token.encode("ascii") + b"\n")
        finally:
            os.close(fd)
    except OSError as exc:
        raise TokenError(f"cannot write {path}: {exc.strerror or exc}") from None
    return token


def matches(given: str | None, token: str) -> bool:
    """Whether ``given`` is the token (constant time)."""
    return given is not None and hmac.compare_digest(given.encode(), token.encode())
