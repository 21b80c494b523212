"""``mocap calibrate``: intrinsics, home pose and both axes of every camera."""

from __future__ import annotations

import click

from .progress import progress_bar


@click.command()
@click.argument("recording", type=click.Path())
@click.option("--rig", "rig_path", type=click.Path(), help="Nominal rig [default: the recording's rig.json].")
@click.option("--points", "points_path", type=click.Path(),
              help="Control points CSV [default: the recording's control_points.csv].")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="The calibrated rig file.")
@click.option("--method", type=click.Choice(["ours", "paper"]), default="ours", show_default=True,
              help="Maximum-likelihood fit, or the paper's algebraic method (a baseline).")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), help="Plot the residuals to this image.")
@click.option("--joint-scale/--no-joint-scale", default=True, show_default=True,
              help="Fit the two joint gains of every stage.")
@click.option("--lens", type=click.Choice(["auto", "5", "8", "12", "14"]), default="auto", show_default=True,
              help="The lens model (OpenCV's 5, 8, 12 or 14 terms); auto: the richest the session determines (BIC).")
@click.option("--harmonics", type=click.Choice(["auto", "on", "off"]), default="auto", show_default=True,
              help="Fit the encoders' once-a-revolution errors; auto: where the session determines them (BIC).")
@click.option("--no-reflections", is_flag=True, help="Do not locate static reflections of the room.")
@click.option("--no-k3", is_flag=True, help="Hold the k3 distortion coefficient at its nominal value.")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Processes to use.")
def calibrate(recording, rig_path, points_path, output, method, report_path, joint_scale, lens, harmonics,
              no_reflections, no_k3, workers):
    """Fit every camera of a calibration session RECORDING and write the rig to -o."""
    from mocaptools.workflows import calibrate_outputs

    with progress_bar("detecting") as progress:
        result = calibrate_outputs(recording, output, rig_path=rig_path, points_path=points_path,
                                   report=report_path or None, method=method, fit_k3=not no_k3,
                                   fit_scale=joint_scale, lens_terms=None if lens == "auto" else int(lens),
                                   harmonics={"auto": None, "on": True, "off": False}[harmonics],
                                   static_reflections=not no_reflections, workers=workers, progress=progress)
    click.echo(result.table())
    click.echo(f"wrote {output}")
