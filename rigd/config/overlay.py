"""Config overlays written by rigd's own commands (``rigd tune``, ``rigd experiment relay``,
``rigd calibrate null``, ``rigd identify physics``): a header of comment lines saying what made
the file, then the YAML of only the keys it sets, laid over a config with ``--config FILE``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import yaml


def overlay_text(header: Sequence[str], tree: Mapping[str, Any]) -> str:
    """The overlay file's text: each header line as a ``# `` comment (the config loader skips
    them), then ``tree`` as block-style YAML in its own key order."""
    comments = "".join(f"# {line}\n" for line in header)
    return comments + yaml.safe_dump(dict(tree), sort_keys=False, default_flow_style=False)
