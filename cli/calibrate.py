"""``mocap calibrate``: intrinsics, home pose and both axes of every camera."""

from __future__ import annotations

import click

from .progress import progress_bar


@click.command()
@click.argument("recording", type=click.Path())
@click.option("--rig", "rig_path", type=click.Path(), help="Nominal rig [default: the recording's rig.json].")
@click.option("--points", "points_path", type=click.Path(),
              help="Control points CSV: calibrate from surveyed points [default: the recording's "
                   "control_points.csv].")
@click.option("--wand", "wand_path", type=click.Path(),
              help="Wand file (wand.json): calibrate from a wand session [default: from the wand when the "
                   "recording is a wand session, with its wand.json].")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="The calibrated rig file.")
@click.option("--method", type=click.Choice(["ours", "paper"]), default="ours", show_default=True,
              help="Maximum-likelihood fit, or the paper's algebraic method (a baseline; control points only).")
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
def calibrate(recording, rig_path, points_path, wand_path, output, method, report_path, joint_scale, lens,
              harmonics, no_reflections, no_k3, workers):
    """Fit every camera of a calibration or wand session RECORDING and write the rig to -o.

    A calibration session is fitted to its surveyed control points. A wand
    session (its session kind is wand, or it has a wand.json attachment and no
    control_points.csv), or any RECORDING given --wand, is calibrated from the
    wand waved through the volume and the ground frame on the floor, in one
    bundle adjustment; the table adds the wand's length measured over the
    session and the stages' times. A camera that saw the wand too rarely is
    left as in the nominal rig, marked "calibrated": false in the rig written,
    with a warning.
    """
    from mocaptools.workflows import calibrate_outputs

    if points_path is not None and wand_path is not None:
        raise click.UsageError("give --points (control points) or --wand (a wand session), not both")
    with progress_bar("detecting") as progress:
        result = calibrate_outputs(recording, output, rig_path=rig_path, points_path=points_path, wand_path=wand_path,
                                   report=report_path or None, method=method, fit_k3=not no_k3,
                                   fit_scale=joint_scale, lens_terms=None if lens == "auto" else int(lens),
                                   harmonics={"auto": None, "on": True, "off": False}[harmonics],
                                   static_reflections=not no_reflections, workers=workers, progress=progress)
    click.echo(result.table())
    if result.stage_s:
        click.echo(result.stages_line())
    click.echo(f"wrote {output}")
    if result.uncalibrated:
        left = sorted(result.uncalibrated)
        click.echo(f"warning: {len(left)} of {len(result.rig)} cameras NOT calibrated, left as in the nominal rig "
                   f"(\"calibrated\": false in {output}): {', '.join(left)}", err=True)
