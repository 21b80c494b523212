"""``mocap simulate``: studio sessions with ground truth."""

from __future__ import annotations

import click

from .progress import progress_bar


@click.command()
@click.argument("kind", type=click.Choice(["calibration", "capture"]))
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--seed", type=int, default=0, show_default=True, help="Studio and session seed.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True, max=262.0), default=None,
              help="Frame rate [default: 20 for calibration, 262 for capture].")
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Session length [default: 22.5 for calibration, 1 for capture].")
@click.option("--fixed", is_flag=True, help="Capture with every stage held at home.")
@click.option("--cameras", type=click.IntRange(1, 6), default=6, show_default=True, help="Stages in the studio.")
def simulate(kind, out_dir, seed, fps, seconds, fixed, cameras):
    """Simulate a calibration or capture session into OUT_DIR, with ground truth."""
    from mocaptools import simulation

    with progress_bar(f"simulating {kind}") as progress:
        if kind == "calibration":
            if fixed:
                raise click.UsageError("--fixed applies to capture sessions only")
            files = simulation.simulate_calibration(out_dir, seed=seed, fps=fps or 20.0, seconds=seconds or 22.5,
                                                    n_cameras=cameras, progress=progress)
        else:
            files = simulation.simulate_capture(out_dir, seed=seed, fps=fps or 262.0, seconds=seconds or 1.0,
                                                fixed=fixed, n_cameras=cameras, progress=progress)
    click.echo(f"{kind}: {files.recording} ({files.n_frames} frames, {files.n_steps} time steps, "
               f"{files.seconds:g} s); truth: {files.true_rig}, {files.truth}")
