"""The ``mocap`` command line: thin click commands over the mocaptools library."""

from __future__ import annotations

import logging
import sys

import click

from mocaptools import __version__
from mocaptools.errors import MocapError


#: The flag of each library parameter a library message may name (`MocapError.naming`).
INPUT_FLAGS = {"rig": "--rig", "rig_path": "--rig", "points": "--points", "points_path": "--points",
               "nominal_rig": "--nominal-rig", "scheduler": "--scheduler", "markers_path": "--markers",
               "min_views": "--min-views", "output": "-o", "wand": "--wand", "wand_path": "--wand"}


def _one_line(text: str) -> str:
    """``text`` on one line: line breaks (say, in a name read from a hostile file) escaped."""
    return text.replace("\r", "\\r").replace("\n", "\\n")


class _Group(click.Group):
    """A group whose commands turn a MocapError (or OSError) into one line ``error: ...`` and exit 1.

    Any other exception is a bug and surfaces with its traceback.
    """

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except MocapError as exc:
            click.echo(_one_line(f"error: {exc.naming(INPUT_FLAGS)}"), err=True)
            sys.exit(1)
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            click.echo(_one_line(f"error: {where}{exc.strerror or exc}"), err=True)
            sys.exit(1)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="mocap")
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug).")
def main(verbose: int) -> None:
    """Offline toolkit for tracking motion capture with pan-tilt cameras.

    Reads sessions recorded to MCAP (see FORMAT.md): simulate studio sessions,
    calibrate the pan-tilt cameras, reconstruct 3D markers, compare coverage.
    """
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s: %(message)s")


from . import batch, calibrate, coverage, demo, export, figures, info, motors, reconstruct, refine, simulate  # noqa: E402  (commands register on import)

main.add_command(calibrate.calibrate)
main.add_command(refine.refine)
main.add_command(figures.figures)
main.add_command(motors.motors)
main.add_command(coverage.coverage)
main.add_command(reconstruct.reconstruct)
main.add_command(info.info)
main.add_command(simulate.simulate)
main.add_command(demo.demo)
main.add_command(export.export)
main.add_command(batch.batch)
