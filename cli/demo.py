"""``mocap demo``: every stage of the pipeline on a simulated studio."""

from __future__ import annotations

import click

from .progress import progress_bar


@click.command()
@click.argument("out_dir", type=click.Path(file_okay=False), default="mocap-demo")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--calibration-seconds", type=click.FloatRange(min=2.0), default=22.5, show_default=True)
@click.option("--capture-seconds", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True)
@click.option("--walk-seconds", type=click.FloatRange(min=1.0), default=26.0, show_default=True,
              help="Length of the tracked and fixed walks used for coverage and motors.")
def demo(out_dir, seed, calibration_seconds, capture_seconds, walk_seconds):
    """Simulate the default studio and run every stage on it (calibrate, reconstruct, coverage,
    motors, figures), writing into OUT_DIR and printing a summary."""
    from mocaptools import demo as run

    with progress_bar("demo") as progress:
        report = run.run_demo(out_dir, seed=seed, calibration_seconds=calibration_seconds,
                              capture_seconds=capture_seconds, walk_seconds=walk_seconds, progress=progress)
    click.echo(report)
