"""``mocap motors``: target versus measured stage angles (the paper's Fig. 4)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("recording", type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="The figure (png, pdf or svg); the statistics go beside it as .json and .csv.")
def motors(recording, output):
    """Plot every joint's target and measured angle of RECORDING and print the tracking statistics."""
    from mocaptools.errors import MocapError
    from mocaptools.files import check_output
    from mocaptools.motors import format_table, joint_tracking, write_tracking
    from mocaptools.plots import check_figure_path, motors_figure
    from mocaptools.recording import Recording

    stem = Path(output).with_suffix("")
    check_figure_path(output)          # a .json or .csv figure (which its statistics would overwrite) too
    for path in (f"{stem}.json", f"{stem}.csv"):
        check_output(path)
    rec = Recording(recording)
    states, commands = rec.joint_states(), rec.joint_commands()
    try:
        rows = joint_tracking(states, commands)
    except MocapError as exc:
        raise MocapError(f"{rec.path}: {exc}") from None
    motors_figure(states, commands, output)
    write_tracking(rows, stem)
    click.echo(format_table(rows))
    click.echo(f"wrote {output}, {stem}.json, {stem}.csv")
