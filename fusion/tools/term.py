"""Terminal output that also reads well piped or in CI: a wide console, and a plain progress line.

On a terminal: rich's console at the terminal's width and its transient progress bars. Piped (``fusion
info | cat``, a CI log): the console is 200 columns wide (or ``$COLUMNS``) so no table cell is cut to
"46408…", and progress is printed as plain lines (``isam2: 40 %``) on stderr, one every 20 % at most.
"""

from __future__ import annotations

import os
import sys
import time

PIPED_WIDTH = 200  # columns of a console that is not a terminal (unless $COLUMNS says otherwise)


def _is_tty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def console(stderr: bool = False, **kw):
    """A rich ``Console``: the terminal's width on a terminal, ``$COLUMNS`` or 200 columns otherwise."""
    from rich.console import Console

    if not _is_tty(sys.stderr if stderr else sys.stdout) and "width" not in kw:
        try:
            kw["width"] = int(os.environ.get("COLUMNS", PIPED_WIDTH))
        except ValueError:
            kw["width"] = PIPED_WIDTH
    return Console(stderr=stderr, **kw)


class PlainProgress:
    """rich ``Progress``'s ``add_task`` / ``update`` as plain lines on stderr (``name: 40 % (3.1 s)``), one
    each time a task passes another ``step`` of its total, and when it completes."""

    def __init__(self, step: float = 0.2, stream=None) -> None:
        self.step, self.stream = step, stream or sys.stderr
        self.tasks: list[dict] = []

    def __enter__(self) -> "PlainProgress":
        return self

    def __exit__(self, *exc) -> None:
        return None

    def add_task(self, description: str, total: float = 1.0, visible: bool = True, **_) -> int:
        self.tasks.append({"name": description, "total": total or 1.0, "next": self.step, "visible": visible,
                           "t0": time.perf_counter(), "done": False})
        return len(self.tasks) - 1

    def update(self, task: int, completed: float | None = None, visible: bool | None = None, **_) -> None:
        t = self.tasks[task]
        if visible is not None:
            t["visible"] = visible
        if completed is None or not t["visible"] or t["done"]:
            return
        f = completed / t["total"]
        if f + 1e-9 >= t["next"] or f >= 1.0 - 1e-9:
            while t["next"] <= f + 1e-9:
                t["next"] += self.step
            t["done"] = f >= 1.0 - 1e-9
            print(f"{t['name']}: {min(f, 1.0) * 100:.0f} % ({time.perf_counter() - t['t0']:.1f} s)", file=self.stream,
                  flush=True)


def progress():
    """A progress display: rich's transient bars on a terminal (stderr), plain lines otherwise."""
    if _is_tty(sys.stderr):
        from rich.progress import Progress

        return Progress(transient=True, console=console(stderr=True))
    return PlainProgress()
