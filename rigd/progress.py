"""Progress bars for the long verbs: drawn by rich on stderr when stderr is a terminal, else silent.

Usage, in a verb (``rigd simulate``, a sweep, a tuning)::

    with progress_bar(len(points), "sweep") as bar:
        for p in points:
            ...
            bar()                      # one step done (bar(n) for n)
            bar.update(description=f"sweep: {p}")

or hand ``bar.report`` to code that reports ``(done, total)`` itself.

Silent means nothing at all is written when stderr is not a terminal (a pipe, a file, the
journal, a test): the bar is a no-op. While a bar is drawn, lines the verb prints go above it;
stdout stays stdout when it is not a terminal (``--json | jq`` in a terminal sees the document,
the terminal sees the bar).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO, TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.progress import Progress, TaskID

# The bar being drawn (at most one: a terminal has one live display); nested bars join it.
_live: list[Progress] = []


class Bar:
    """One bar. Calling it advances it; every method does nothing when the bar is not drawn."""

    def __init__(
        self, progress: Progress | None = None, task: TaskID | None = None, title: str = ""
    ) -> None:
        self._progress = progress
        self._task = task
        self.title = title

    @property
    def enabled(self) -> bool:
        """True when the bar is drawn (stderr is a terminal)."""
        return self._progress is not None

    def __call__(self, n: float = 1.0) -> None:
        """``n`` more steps done."""
        if self._progress is not None and self._task is not None:
            self._progress.advance(self._task, n)

    def update(
        self,
        completed: float | None = None,
        *,
        total: float | None = None,
        description: str | None = None,
    ) -> None:
        """Set how much is done, the total (known late, or changed) or the text beside the bar."""
        if self._progress is None or self._task is None:
            return
        kw: dict[str, Any] = {}
        if completed is not None:
            kw["completed"] = completed
        if total is not None:
            kw["total"] = total
        if description is not None:
            kw["description"] = description
        self._progress.update(self._task, **kw)

    def report(self, done: float, total: float) -> None:
        """The ``(done, total)`` callback shape, for code that counts its own steps."""
        self.update(done, total=total)

    def stage(self, k: int, n: int, text: str) -> None:
        """Step ``k`` of ``n`` is under way (``k - 1`` done), described by ``text`` after the
        bar's title."""
        self.update(k - 1, total=n, description=f"{self.title}: {text}" if self.title else text)


def stderr_is_terminal(stream: IO[str] | None = None) -> bool:
    s = sys.stderr if stream is None else stream
    try:
        return s.isatty()
    except (AttributeError, ValueError):  # a closed or replaced stream
        return False


@contextmanager
def progress_bar(
    total: float | None, description: str, *, enabled: bool | None = None
) -> Iterator[Bar]:
    """A bar of ``total`` steps (``None``: unknown, a pulsing bar) labelled ``description``,
    removed when the block ends. ``enabled`` overrides the terminal test (``False``: silent).
    Inside another bar's block it is one more line under that bar (a sweep's point, say)."""
    if _live:  # one display at a time on a terminal: nested bars share it
        outer = _live[-1]
        task = outer.add_task(description, total=total)
        outer.refresh()  # drawn now, however short it lives
        try:
            yield Bar(outer, task, description)
        finally:
            outer.refresh()  # its last state, before it goes
            outer.remove_task(task)
        return
    if not (stderr_is_terminal() if enabled is None else enabled):
        yield Bar(title=description)
        return
    from rich.console import Console
    from rich.file_proxy import FileProxy
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    class Proxy(FileProxy):
        """Lines printed while the bar is drawn go above it. rich's own proxy names no encoding,
        so click (typer.echo) bypassed it and wrote into the bar's line."""

        @property
        def encoding(self) -> str:  # type: ignore[override]
            return str(getattr(self.rich_proxied_file, "encoding", None) or "utf-8")

        @property
        def errors(self) -> str | None:  # type: ignore[override]
            errors: str | None = getattr(self.rich_proxied_file, "errors", None)
            return errors

    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(file=sys.stderr, force_terminal=True),
        transient=True,
        redirect_stdout=False,
        redirect_stderr=False,
        refresh_per_second=4,
    )
    saved = sys.stdout, sys.stderr
    with progress:
        # stdout passes through the bar's console only when it is that terminal too: a
        # redirected stdout keeps its output (JSON, tables) rather than see it moved to stderr.
        if stderr_is_terminal(sys.stdout):
            sys.stdout = Proxy(progress.console, sys.stdout)
        sys.stderr = Proxy(progress.console, sys.stderr)
        _live.append(progress)
        try:
            yield Bar(progress, progress.add_task(description, total=total), description)
        finally:
            _live.remove(progress)
            for proxy in (sys.stdout, sys.stderr):
                if isinstance(proxy, Proxy):
                    proxy.flush()
            sys.stdout, sys.stderr = saved
