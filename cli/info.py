"""``mocap info``: what a recording holds."""

from __future__ import annotations

import click


@click.command()
@click.argument("recording", type=click.Path())
def info(recording):
    """Describe RECORDING (an .mcap file or a rosbag2 folder): cameras, joints, attachments."""
    from mocaptools.info import summarize

    click.echo(str(summarize(recording)))
