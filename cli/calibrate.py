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
@click.option("--joint-scale", is_flag=True, help="Also fit the two joint gains of every stage.")
@click.option("--no-k3", is_flag=True, help="Hold the k3 distortion coefficient at its nominal value.")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Processes to use.")
def calibrate(recording, rig_path, points_path, output, method, report_path, joint_scale, no_k3, workers):
    """Fit every camera of a calibration session RECORDING and write the rig to -o."""
    from mocaptools.calibration import calibrate_recording
    from mocaptools.files import check_output

    check_output(output)
    if report_path:
        from mocaptools.plots import check_figure_path

        check_figure_path(report_path)
    with progress_bar("detecting") as progress:
        result = calibrate_recording(recording, rig_path, points_path, method=method, fit_k3=not no_k3,
                                     fit_scale=joint_scale, workers=workers, progress=progress)
    if report_path:
        from mocaptools.plots import calibration_report

        calibration_report(result.fits, report_path)
    result.rig.save(output)
    click.echo(result.table())
    click.echo(f"wrote {output}")
