"""``mocap export``: a session as an MCAP for Foxglove and ROS 2 tools."""

from __future__ import annotations

import click

from .progress import progress_bar


@click.command()
@click.argument("recording", type=click.Path())
@click.option("--rig", "rig_path", required=True, type=click.Path(), help="The (calibrated) rig file.")
@click.option("--markers", "markers_path", type=click.Path(),
              help="Markers CSV of RECORDING, as mocap reconstruct writes [default: reconstruct here].")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="The .mcap to write.")
@click.option("--with-images", is_flag=True, help="Copy the frames too (a file as large as the recording).")
@click.option("--trail-s", type=click.FloatRange(min=0), default=0.5, show_default=True,
              help="Length of the marker trails, seconds (0: none).")
@click.option("--min-views", type=click.IntRange(2), default=3, show_default=True,
              help="Without --markers: the fewest cameras a reconstructed marker must be seen by.")
def export(recording, rig_path, markers_path, output, with_images, trail_s, min_views):
    """Export RECORDING with camera poses (/tf), camera infos, 3D markers and 2D detections into -o.

    The output opens in Foxglove (3D panel, fixed frame `world`; image panel with
    the /<cam>/detections annotations) and in ROS 2 tools; all on the recording's clock.
    """
    from mocaptools.export import export_view

    with progress_bar("exporting") as progress:
        summary = export_view(recording, rig_path, output, markers_path=markers_path, with_images=with_images,
                              trail_s=trail_s, min_views=min_views, progress=progress)
    click.echo(str(summary))
