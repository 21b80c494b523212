"""``mocap motors``: target versus measured stage angles (the paper's Fig. 4)."""

from __future__ import annotations

import click


@click.command()
@click.argument("recording", type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="The figure (png, pdf or svg); the statistics go beside it as .json and .csv.")
def motors(recording, output):
    """Plot every joint's target and measured angle of RECORDING and print the tracking statistics."""
    from mocaptools.workflows import motors_outputs

    result = motors_outputs(recording, output)
    click.echo(result.table())
    click.echo(f"wrote {', '.join(result.files)}")
