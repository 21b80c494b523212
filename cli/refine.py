"""``mocap refine``: each stage's joint time offset and gains from a capture session."""

from __future__ import annotations

import click

from .options import matching_options
from .progress import progress_bar


@click.command()
@click.argument("capture", type=click.Path())
@click.option("--rig", "rig_path", required=True, type=click.Path(), help="The calibrated rig file to refine.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="The refined rig file.")
@matching_options
@click.option("--max-steps", type=click.IntRange(2), default=3000, show_default=True,
              help="Use at most this many time steps, spread over the session.")
@click.option("--axes", "fit_axes", is_flag=True,
              help="Also correct the stage axes' directions where the capture determines them.")
def refine(capture, rig_path, output, min_views, gate_px, max_steps, fit_axes):
    """Refine every camera's joint time offset and gains from a capture session CAPTURE.

    From an ordinary capture (the subject moving, the stages tracking it),
    re-estimates each camera's joint_time_offset_ns and joint_scale by making the
    reconstructed markers consistent over time, and writes the rig to -o with
    everything else copied unchanged. A value the capture does not determine (a
    stage that barely turns sees no time offset) is kept and the report says so;
    each camera's report is stored in the output under calibration.refine.
    """
    from mocaptools.workflows import refine_outputs

    with progress_bar("reading") as progress:
        result = refine_outputs(capture, rig_path, output, min_views=min_views, gate_px=gate_px,
                                max_steps=max_steps, fit_axes=fit_axes, progress=progress)
    click.echo(result.table())
    click.echo(f"wrote {output}")
