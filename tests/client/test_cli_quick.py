"""The client verbs' quick route (rigd.client.verbs, before typer is imported) against the typer
app.

Both routes run the same bodies; what must agree is how they read the arguments, and which
arguments the quick route leaves to typer (help, every usage error typer words). So: for each
command line, the verb and keyword arguments the quick parser produces equal what the typer verb
passes to the body, or the quick route declines it. Then whole commands, output and exit code,
through ``rigd.cli.main`` in a fresh interpreter and through typer's test runner, with and
without a daemon.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from rigd.cli import app
from rigd.client import verbs as client_verbs
from rigd.config.load import Config
from rigd.daemon.params import DaemonConfig
from tests.daemon.socket.test_requests import Running

SOCK = "/tmp/rigd-quick-test/none.sock"
REPO = Path(__file__).resolve().parents[2]

# Command lines the quick route serves (each must parse, and typer must call the same body with
# the same arguments).
SERVED = [
    ["status"],
    ["status", "--json"],
    ["status", "--format", "json"],
    ["status", "--format=text", "--socket", SOCK],
    ["status", "--format", "xml"],  # the body refuses it, as the typer verb's body does
    ["status", "-s", SOCK, "--json"],
    ["status", "--socket=" + SOCK],
    ["status", "--socket", ""],
    ["switch", "tnpid+fss"],
    ["switch", "--socket", SOCK, "pid"],
    ["switch", "bogus"],
    ["move", "60"],
    ["move", "60.5", "--profile", "ramp", "--max-velocity", "12.5"],
    ["move", "--max-velocity=1e400", "3"],
    ["move", "nan"],
    ["move", "1_000"],
    ["move", " 7 "],
    ["move", "inf", "--profile", "bogus"],
    ["setpoint", "12"],
    ["setpoint", "-"],  # not a number: typer's error, so not served (see DECLINED)
    ["stop"],
    ["stop", "-s", SOCK],
    ["reset"],
    ["reset", "--stats"],
    ["reset", "--off-limit", "--stats"],
    ["reload"],
    ["shutdown", "--socket", SOCK],
    ["sim-fault", "limit"],
    ["sim-fault", "pressure", "--kpa", "250"],
    ["sim-fault", "pressure"],
    ["sim-fault", "limit", "--kpa", "nan"],
    ["watch"],
    ["watch", "--interval", "0.01", "--count", "3"],
    ["watch", "--json", "--count=0", "--interval=2"],
    ["record", "on"],
    ["record", "off", "--label", "run 7", "--json"],
    ["record", "maybe"],
    ["record", "on", "--label", ""],
]
SERVED.remove(["setpoint", "-"])

# Command lines the quick route leaves to typer: help, usage errors, completion, the unusual.
DECLINED = [
    [],
    ["--help"],
    ["status", "--help"],
    ["status", "--json", "--help"],
    ["status", "--format", "prometheus"],
    ["status", "extra"],
    ["status", "--jsn"],
    ["status", "--json", "--json"],
    ["status", "--json=1"],
    ["status", "--socket"],
    ["status", "--socket", "--json"],
    ["status", "-sX"],
    ["status", "--"],
    ["switch"],
    ["switch", "pid", "tnpid"],
    ["move"],
    ["move", "-5"],
    ["move", "--", "-5"],
    ["move", "five"],
    ["move", "5", "--max-velocity", "fast"],
    ["setpoint", "-"],
    ["watch", "--interval", "0.001"],
    ["watch", "--count", "-1"],
    ["watch", "--count", "1.5"],
    ["watch", "--interval", "-1"],
    ["watch", "--interval", "nan"],
    ["sim-fault", "limit", "--kpa"],
    ["run", "--sim"],
    ["simulate"],
    ["check", "config"],
    ["--version", "status"],
    ["statu"],
]


def _typer_call(argv: list[str]) -> tuple[int, Any]:
    """Run ``argv`` through the typer app with the quick bodies replaced by a recorder: the exit
    code and ``(verb, arguments)`` the verb passed on (None if it called none)."""
    calls: list[tuple[str, dict[str, Any]]] = []
    patch = pytest.MonkeyPatch()

    def recorder(verb: str, fn: Any) -> Any:
        def record(*args: Any, **kwargs: Any) -> None:
            bound = inspect.signature(fn).bind(*args, **kwargs)
            got = dict(bound.arguments)
            if verb == "acknowledge":
                calls.append((got.pop("verb"), {"socket": got["socket"]}))
            else:
                calls.append((verb, got))

        return record

    for verb, name in (
        ("status", "status"),
        ("switch", "switch"),
        ("move", "move"),
        ("setpoint", "setpoint"),
        ("reset", "reset"),
        ("reload", "reload"),
        ("sim-fault", "sim_fault"),
        ("watch", "watch"),
        ("record", "record"),
        ("acknowledge", "acknowledge"),
    ):
        patch.setattr(client_verbs, name, recorder(verb, getattr(client_verbs, name)))
    try:
        res = CliRunner().invoke(app, argv)
    finally:
        patch.undo()
    return res.exit_code, (calls[0] if calls else None)


def _comparable(call: Any) -> Any:
    """``(verb, arguments)`` with every value as its repr (NaN equals NaN)."""
    verb, kwargs = call
    return verb, {k: repr(v) for k, v in kwargs.items()}


@pytest.mark.parametrize("argv", SERVED, ids=" ".join)
def test_what_the_quick_route_serves_typer_reads_the_same(argv: list[str]) -> None:
    parsed = client_verbs.parse(argv)
    assert parsed is not None, argv
    code, call = _typer_call(argv)
    assert code == 0 and _comparable(call) == _comparable(parsed)


@pytest.mark.parametrize("argv", DECLINED, ids=lambda a: " ".join(a) or "(none)")
def test_what_the_quick_route_declines_goes_to_typer(argv: list[str]) -> None:
    assert client_verbs.parse(argv) is None or argv == ["status", "--format", "prometheus"]
    assert client_verbs.run(argv) is None


def test_the_socket_comes_from_rigd_socket_unless_given(monkeypatch: pytest.MonkeyPatch) -> None:
    for env, argv in (
        ("/tmp/env.sock", ["status"]),
        ("/tmp/env.sock", ["stop", "--socket", SOCK]),
        ("", ["status"]),  # empty: not set, as click reads it
    ):
        monkeypatch.setenv("RIGD_SOCKET", env)
        parsed = client_verbs.parse(argv)
        assert parsed is not None
        code, call = _typer_call(argv)
        assert code == 0 and _comparable(call) == _comparable(parsed)


def test_shell_completion_goes_to_typer(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("_RIGD_COMPLETE", "bash_complete")
    assert client_verbs.parse(["status"]) is None


def test_the_spelt_constants_are_the_packages() -> None:
    from rigd.cli import app as app_module
    from rigd.cli.app import EXIT_OK, EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_USAGE
    from rigd.controllers import CONTROLLER_NAMES

    assert isinstance(app_module, type(app))  # the package's app is the typer app
    assert client_verbs.CONTROLLER_NAMES == CONTROLLER_NAMES
    assert (
        client_verbs.EXIT_OK,
        client_verbs.EXIT_REFUSED,
        client_verbs.EXIT_USAGE,
        client_verbs.EXIT_UNREACHABLE,
    ) == (
        EXIT_OK,
        EXIT_REFUSED,
        EXIT_USAGE,
        EXIT_UNREACHABLE,
    )


# -- whole commands: rigd.cli.main in a fresh interpreter against typer's runner -------------

MAIN = (
    "import json, sys\n"
    "from rigd.cli import main\n"
    "sys.argv = ['rigd'] + json.loads(sys.argv[1])\n"
    "try:\n"
    "    main()\n"
    "finally:\n"
    "    heavy = [m for m in ('typer', 'numpy', 'yaml', 'rigd.config.load') if m in sys.modules]\n"
    "    print(json.dumps(heavy), file=sys.stderr)\n"
)


def _main(argv: list[str], **env: str) -> tuple[int, str, str, list[str]]:
    """``rigd.cli.main`` with ``argv`` in a fresh interpreter: exit code, stdout, stderr, and which
    heavy modules it had imported."""
    proc = subprocess.run(
        [sys.executable, "-c", MAIN, json.dumps(argv)],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "COLUMNS": "80", **env},
    )
    *err, heavy = proc.stderr.splitlines()
    return proc.returncode, proc.stdout, "".join(f"{line}\n" for line in err), json.loads(heavy)


def _typer(argv: list[str]) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, argv, env={"RIGD_SOCKET": ""})
    return res.exit_code, res.stdout, res.stderr


def _same(argv: list[str]) -> list[str]:
    """Run ``argv`` both ways; assert the same exit code and output; what main imported."""
    code, out, err, heavy = _main(argv)
    assert (code, out, err) == _typer(argv), argv
    return heavy


def test_without_a_daemon_both_routes_say_the_same(tmp_path: Path) -> None:
    sock = str(tmp_path / "none.sock")
    for argv in (
        ["status"],
        ["status", "--json"],
        ["switch", "pid"],
        ["switch", "nope"],
        ["move", "60", "--profile", "ramp"],
        ["move", "nan"],
        ["setpoint", "inf"],
        ["stop"],
        ["reset", "--stats"],
        ["reload"],
        ["shutdown"],
        ["sim-fault", "pressure"],
        ["sim-fault", "limit", "--kpa", "3"],
        ["watch", "--count", "1"],
        ["record", "on"],
        ["record", "sideways"],
    ):
        assert _same([*argv, "--socket", sock]) == [], argv
    # Declined ones go to typer and say what it says (its usage errors, its help).
    for argv in (["watch", "--interval", "0"], ["move", "five"], ["status", "--bogus"]):
        code, out, err, heavy = _main([*argv, "--socket", sock])
        assert code == 2 and "typer" in heavy and out == ""
        assert "Invalid value" in err or "No such option" in err


@pytest.mark.slow
def test_against_a_daemon_both_routes_say_the_same(cfg: Config, tmp_path: Path) -> None:
    sock = str(tmp_path / "rigd.sock")
    with Running(cfg, tmp_path / "rigd.sock", DaemonConfig()):
        for argv in (
            ["switch", "pid"],  # already running pid: the same answer twice
            ["stop"],
            ["reset"],
            ["reset", "--stats"],
            ["sim-fault", "clear"],
            ["sim-fault", "pressure", "--kpa", "1e9"],
            ["sim-fault", "clear"],
            ["move", "nan"],
            ["status", "--format", "yaml"],
            ["record", "on", "--label", "x"],  # no recorder here: refused, exit 1
            ["record", "maybe"],
        ):
            assert _same([*argv, "--socket", sock]) == [], argv
        # status and watch change with every tick: the same shape, and nothing heavy imported.
        code, out, _, heavy = _main(["status", "--socket", sock])
        assert code == 0 and heavy == []
        assert [line[:12] for line in out.splitlines()] == [
            line[:12] for line in _typer(["status", "--socket", sock])[1].splitlines()
        ]
        code, out, _, heavy = _main(["watch", "--count", "2", "--json", "--socket", sock])
        assert code == 0 and heavy == []
        assert [set(json.loads(line)) for line in out.splitlines()] == [
            set(json.loads(line))
            for line in _typer(["watch", "--count", "2", "--json", "--socket", sock])[
                1
            ].splitlines()
        ]


# -- help pages, rendered by typer once and then kept ------------------------------------------


@pytest.mark.parametrize(
    "argv", [["--help"], [], ["move", "--help"], ["check", "config", "--help"], ["bogus", "--help"]]
)
def test_a_help_page_is_typers_and_is_kept(tmp_path: Path, argv: list[str]) -> None:
    first = _main(argv, XDG_CACHE_HOME=str(tmp_path))
    assert "typer" in first[3]  # rendered by typer
    assert first[1] or first[2]
    again = _main(argv, XDG_CACHE_HOME=str(tmp_path))
    assert again[:3] == first[:3] and again[3] == []  # the same page, without typer
    assert len(list((tmp_path / "rigd").glob("help-*.json"))) == 1
    # Another terminal width is another page, rendered by typer again.
    wide = _main(argv, XDG_CACHE_HOME=str(tmp_path), COLUMNS="132")
    assert "typer" in wide[3] and wide[0] == first[0]
    if argv == ["--help"]:
        assert first[0] == 0 and "Usage: rigd [OPTIONS] COMMAND" in first[1]
        assert max(map(len, wide[1].splitlines())) > 80 >= max(map(len, first[1].splitlines()))


def test_without_a_cache_folder_help_is_still_typers(tmp_path: Path) -> None:
    code, out, _, heavy = _main(["--help"])  # neither HOME nor XDG_CACHE_HOME
    assert code == 0 and "Usage: rigd [OPTIONS] COMMAND" in out and "typer" in heavy
    assert not list(tmp_path.iterdir())
    assert not client_verbs.is_help(["move", "5"]) and not client_verbs.is_help(
        ["move", "--profile", "--help"]
    )


def test_the_help_key_follows_the_code_and_the_terminal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    stamped = {os.path.relpath(path, REPO) for path, _, _ in client_verbs._code_stamp()}
    assert {"rigd/cli/app.py", "rigd/cli/daemon.py", "hal/rig.py"} <= stamped
    assert any(path.endswith(os.path.join("typer", "__init__.py")) for path in stamped)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("COLUMNS", "80")
    narrow = client_verbs.help_cache_path(["--help"])
    assert narrow is not None and narrow.startswith(str(tmp_path / "rigd"))
    monkeypatch.setenv("COLUMNS", "100")
    assert client_verbs.help_cache_path(["--help"]) != narrow
    assert client_verbs.help_cache_path(["move", "--help"]) != client_verbs.help_cache_path(
        ["--help"]
    )
    here = client_verbs.help_cache_path(["--help"])
    monkeypatch.setenv("PWD", "/elsewhere")  # changes between shell commands: not a key
    assert client_verbs.help_cache_path(["--help"]) == here
