"""The ``rigd`` command line: one typer app, with each area's verbs in its own module.

:func:`main` first offers the arguments to :mod:`rigd.client.verbs`, which serves the client verbs
(``status``, ``watch``, ``switch``, ...) with the standard library; everything else, and anything
about those verbs it does not plainly understand, goes to the typer app, built on first use
(``rigd.cli.app`` is the built app, also as ``from rigd.cli import app``).
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import typer

    from rigd.cli.app import app as app

__all__ = ["app", "build_app", "main"]


_built: list[typer.Typer] = []


def build_app() -> typer.Typer:
    """The typer app with every verb registered (imports typer and each area's module), once."""
    if not _built:
        from rigd.cli import (  # noqa: F401 - registers the verbs
            calibrate,
            check,
            daemon,
            experiment,
            export,
            freq,
            hal,
            identify,
            metrics,
            panel,
            relay,
            report,
            simulate,
            stability,
            sweep,
            tune,
        )
        from rigd.cli.app import app as typer_app
        from rigd.cli.app import reflow_help

        reflow_help(typer_app)
        _built.append(typer_app)
    return _built[0]


class _Package(types.ModuleType):
    """This package, whose ``app`` attribute is :func:`build_app`'s app, built when first read.

    The name is also the submodule ``rigd.cli.app`` (where the app is declared), which the import
    system binds here when it loads it: that binding is ignored, so ``from rigd.cli import app``
    gives the typer app whichever of the two was imported first.
    """

    @property
    def app(self) -> typer.Typer:
        return build_app()

    @app.setter
    def app(self, _submodule: types.ModuleType) -> None:
        pass


sys.modules[__name__].__class__ = _Package


def main() -> None:
    from rigd.client import verbs as client_verbs

    argv = sys.argv[1:]
    code = client_verbs.run(argv)
    if code is not None:
        raise SystemExit(code)
    page = client_verbs.help_cache_path(argv) if client_verbs.is_help(argv) else None
    if page is None:
        build_app()()
        return
    code = client_verbs.cached_help(page)
    if code is not None:
        raise SystemExit(code)
    # Render it with typer, into the real streams and a copy kept for next time.
    out, err = client_verbs.Tee(sys.stdout), client_verbs.Tee(sys.stderr)
    sys.stdout, sys.stderr = out, err
    try:
        build_app()()
    except SystemExit as exc:
        # 0: the page; 2: rigd alone, or no such command. Not 1: a reader that went away (EPIPE)
        # may have cut the page short.
        if exc.code in (None, 0, 2):
            client_verbs.keep_help(page, exc.code or 0, "".join(out.parts), "".join(err.parts))
        raise
    finally:
        sys.stdout, sys.stderr = out.wrapped, err.wrapped
