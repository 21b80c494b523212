"""``mocap demo``: every stage of the pipeline on a simulated studio."""

from __future__ import annotations

import click

from .progress import progress_bar


@click.command()
@click.argument("out_dir", type=click.Path(file_okay=False), default="mocap-demo")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--calibration-seconds", type=click.FloatRange(min=2.0), default=22.5, show_default=True)
@click.option("--capture-seconds", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True)
def demo(out_dir, seed, calibration_seconds, capture_seconds):
    """Simulate a studio session and run every stage on it, writing into OUT_DIR."""
    from mocaptools import demo as run

    with progress_bar("demo") as progress:
        report = run.run_demo(out_dir, seed=seed, calibration_seconds=calibration_seconds,
                              capture_seconds=capture_seconds, progress=progress)
    click.echo(report)
