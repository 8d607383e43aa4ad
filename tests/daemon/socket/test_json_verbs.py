"""--json on the verbs that report something: one documented shape each (docs/json.md)."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from rigd.cli import app
from rigd.config.load import Config
from rigd.daemon.params import DaemonConfig
from tests.conftest import CONFIG_DIR
from tests.daemon.socket.test_requests import Running


def test_check_config_json_ok_and_every_issue(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["check", "config", str(CONFIG_DIR), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    assert doc["ok"] is True and doc["issues"] == [] and doc["for"] == "sim"
    assert "rig" in doc["sections"] and len(doc["digest"]) == 64

    bad = tmp_path / "cfg"
    bad.mkdir()
    for f in CONFIG_DIR.glob("*.yaml"):
        (bad / f.name).write_text(f.read_text())
    text = (bad / "daemon.yaml").read_text()
    (bad / "daemon.yaml").write_text(
        text.replace("max_clients: 16", "max_clients: 0").replace(
            "metrics_port: null", "metrics_port: 70000"
        )
    )
    res = CliRunner().invoke(app, ["check", "config", str(bad), "--json"])
    assert res.exit_code == 2
    doc = json.loads(res.stdout)
    assert doc["ok"] is False
    keys = {i["key"] for i in doc["issues"]}
    assert {"daemon.max_clients", "daemon.metrics_port"} <= keys, doc["issues"]
    for issue in doc["issues"]:
        assert set(issue) == {"file", "key", "expected", "found"}
        assert issue["file"].endswith("daemon.yaml")


def test_watch_json_lines_are_whole_statuses(cfg: Config, tmp_path: Path) -> None:
    sock = tmp_path / "rigd.sock"
    with Running(cfg, sock, DaemonConfig(reply_timeout_s=1.0)):
        res = CliRunner().invoke(
            app, ["watch", "--json", "--count", "3", "--interval", "0.05", "-s", str(sock)]
        )
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert len(lines) == 3
    docs = [json.loads(line) for line in lines]
    assert all(d["state"] == "idle" and "timing" in d for d in docs)
    assert docs[0]["tick"] <= docs[1]["tick"] <= docs[2]["tick"]
