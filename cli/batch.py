"""``mocap batch``: every session of an archive, locally or on a Dask cluster."""

from __future__ import annotations

import sys

import click

from .options import matching_options
from .progress import progress_bar


@click.command()
@click.argument("archive", type=click.Path(file_okay=False))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder: one folder per session, mirroring the archive, and summary.csv.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="Reconstruct every capture with this rig instead of its folder's latest earlier calibration "
                   "or wand session.")
@click.option("--nominal-rig", "nominal_rig_path", type=click.Path(dir_okay=False),
              help="Nominal rig for calibration and wand sessions without a rig.json attachment (rosbag2 folders).")
@click.option("--points", "points_path", type=click.Path(dir_okay=False),
              help="Control points for calibration sessions without a control_points.csv attachment.")
@click.option("--wand", "wand_path", type=click.Path(dir_okay=False),
              help="Wand file (wand.json) for wand sessions without a wand.json attachment.")
@click.option("-j", "--jobs", type=click.IntRange(1), default=None,
              help="Sessions processed at once, each in one process [default: all cores].")
@click.option("--scheduler", metavar="ADDRESS",
              help="Run the sessions on the Dask cluster of this scheduler (e.g. tcp://host:8786); its workers "
                   "must see ARCHIVE and the output folder at the same paths. Needs mocaptools[dask].")
@matching_options
@click.option("--fill-gaps", type=click.IntRange(0), default=0, show_default=True,
              help="Fill track gaps of up to N frames.")
@click.option("--c3d", is_flag=True, help="Each capture also writes markers.c3d (C3D tools, Vicon, Mokka).")
@click.option("--trc", is_flag=True, help="Each capture also writes markers.trc (OpenSim, Pose2Sim).")
@click.option("--up", type=click.Choice(["z", "y"]), default="z", show_default=True,
              help="Up axis of markers.c3d and markers.trc: z is the world frame; y writes world (x, y, z) as "
                   "(x, z, -y), Y up as OpenSim and Pose2Sim expect. markers.csv stays in the world frame.")
@click.option("--method", type=click.Choice(["ours", "paper"]), default="ours", show_default=True,
              help="Calibration method.")
@click.option("--joint-scale/--no-joint-scale", default=True, show_default=True,
              help="Calibration: fit the two joint gains of every stage.")
@click.option("--no-k3", is_flag=True, help="Hold the k3 distortion coefficient at its nominal value.")
@click.option("--force", is_flag=True, help="Process every session again, even those whose outputs are complete.")
def batch(archive, out_dir, rig_path, nominal_rig_path, points_path, wand_path, jobs, scheduler, min_views, gate_px,
          fill_gaps, c3d, trc, up, method, joint_scale, no_k3, force):
    """Calibrate, reconstruct and analyse every session under ARCHIVE into -o.

    Calibration sessions (control points) and wand sessions are calibrated; each
    capture is reconstructed with the rig of the latest of them in its folder
    that started before it. Reruns skip the sessions whose outputs are complete
    and up to date. Exits with status 1 when any session failed (its error is in
    the summary).
    """
    from mocaptools.batch import BatchOptions, run_batch

    from . import INPUT_FLAGS

    if jobs is not None and scheduler is not None:
        raise click.UsageError("--jobs applies to local runs; with --scheduler the cluster's workers decide")
    options = BatchOptions(min_views=min_views, gate_px=gate_px, fill_gaps=fill_gaps, method=method,
                           fit_k3=not no_k3, joint_scale=joint_scale, c3d=c3d, trc=trc, up=up)
    with progress_bar("sessions") as progress:
        report = run_batch(archive, out_dir, rig=rig_path, nominal_rig=nominal_rig_path, points=points_path,
                           wand=wand_path, options=options, jobs=jobs, scheduler=scheduler, force=force,
                           progress=progress, input_names=INPUT_FLAGS)
    click.echo(report.table())
    if report.failed:
        click.echo(f"error: {len(report.failed)} of {len(report.sessions)} sessions failed", err=True)
        sys.exit(1)
