"""Options that several commands share, so that they agree."""

from __future__ import annotations

import click


def matching_options(command):
    """``--min-views`` and ``--gate-px``: how markers are matched across cameras."""
    command = click.option("--gate-px", type=click.FloatRange(min=0, min_open=True), default=1.0,
                           show_default=True, help="The largest reprojection distance of a view, px.")(command)
    return click.option("--min-views", type=click.IntRange(2), default=3, show_default=True,
                        help="The fewest cameras a marker must be seen by.")(command)
