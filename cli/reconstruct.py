"""``mocap reconstruct``: 3D markers and trajectories from a capture session."""

from __future__ import annotations

import click

from .options import matching_options
from .progress import progress_bar


@click.command()
@click.argument("recording", type=click.Path())
@click.option("--rig", "rig_path", required=True, type=click.Path(), help="The calibrated rig file.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Markers file: .csv, .c3d, .trc or .parquet (needs pyarrow).")
@matching_options
@click.option("--fill-gaps", type=click.IntRange(0), default=0, show_default=True,
              help="Fill track gaps of up to N frames (rows marked filled).")
@click.option("--keep-static", is_flag=True,
              help="Keep the fixed reflections of the room (the rig's static_reflections and points that stay "
                   "put all session), flagged in the static column, instead of leaving them out.")
@click.option("--up", type=click.Choice(["z", "y"]), default="z", show_default=True,
              help="Up axis of a .c3d or .trc output: z is the world frame; y writes world (x, y, z) as "
                   "(x, z, -y), Y up as OpenSim and Pose2Sim expect. CSV and Parquet stay in the world frame.")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True, help="Processes to use.")
def reconstruct(recording, rig_path, output, min_views, gate_px, fill_gaps, keep_static, up, workers):
    """Reconstruct the 3D markers of a capture session RECORDING into -o."""
    from mocaptools.files import check_output
    from mocaptools.reconstruction import reconstruct as run
    from mocaptools.rig import load_rig

    check_output(output)
    rig = load_rig(rig_path)
    with progress_bar("reconstructing") as progress:
        summary = run(recording, rig, output, min_views=min_views, gate_px=gate_px, fill_gaps=fill_gaps,
                      keep_static=keep_static, up=up, workers=workers, progress=progress)
    click.echo(str(summary))
