"""Progress bars for long commands, shown on a terminal only."""

from __future__ import annotations

import contextlib
import sys

import click


@contextlib.contextmanager
def progress_bar(label: str):
    """Yield a ``progress(done, total)`` callback drawing a bar on stderr when it is a terminal.

    A total of 0 means unknown: a counter is shown instead of a bar.
    """
    if not sys.stderr.isatty():
        yield None
        return
    state = {"bar": None, "done": 0, "counter": False}

    def update(done: int, total: int) -> None:
        if not total:
            click.echo(f"\r{label}: {done}", nl=False, err=True)
            state["counter"] = True
            return
        if state["bar"] is None or state["bar"].length != total:
            if state["bar"] is not None:
                state["bar"].__exit__(None, None, None)
            state["bar"] = click.progressbar(length=total, label=label, file=sys.stderr)
            state["bar"].__enter__()
            state["done"] = 0
        state["bar"].update(max(0, min(done, total) - state["done"]))
        state["done"] = min(done, total)

    try:
        yield update
    finally:
        if state["bar"] is not None:
            state["bar"].__exit__(None, None, None)
        elif state["counter"]:
            click.echo("", err=True)
