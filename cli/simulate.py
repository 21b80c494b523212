"""``mocap simulate``: studio sessions with ground truth."""

from __future__ import annotations

import click

from .progress import progress_bar

_DEPARTURES = ("blobs", "blur", "lens", "encoders", "background")


@click.command()
@click.argument("kind", type=click.Choice(["calibration", "capture", "wand"]))
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--seed", type=int, default=0, show_default=True, help="Studio and session seed.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True, max=262.0), default=None,
              help="Frame rate [default: 20 for calibration, 262 for capture, 100 for wand].")
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Session length [default: 22.5 for calibration, 1 for capture, 60 for wand].")
@click.option("--fixed", is_flag=True, help="Capture with every stage held at home.")
@click.option("--sweep", is_flag=True,
              help="Calibration with the stages sweeping continuously (0.2-0.5 rad/s) instead of holding poses.")
@click.option("--marker-mm", type=click.FloatRange(min=0, min_open=True, max=200.0), default=None,
              help="Capture, wand: the markers' diameter in mm [default: 14].")
@click.option("--cameras", type=click.IntRange(1, 12), default=6, show_default=True,
              help="Stages in the studio: six on the ceiling, cameras 7 to 12 lower on the walls.")
@click.option("--subjects", type=click.IntRange(1, 3), default=1, show_default=True,
              help="Capture: subjects of 33 markers walking together (S1_..., S2_..., S3_...).")
@click.option("--no-blobs", is_flag=True, help="Gaussian blobs instead of blurred flat-top disks with shot noise.")
@click.option("--no-blur", is_flag=True, help="No motion blur: frames as if exposed in an instant.")
@click.option("--no-lens", is_flag=True, help="A 5-term lens instead of the 12-term one.")
@click.option("--no-encoders", is_flag=True,
              help="Ideal encoders: no time offset, gain error, eccentricity or backlash.")
@click.option("--no-background", is_flag=True, help="No glints, hot or stuck pixels; a flat background.")
@click.option("--ideal", is_flag=True, help="All of the five --no-... switches: the ideal studio.")
def simulate(kind, out_dir, seed, fps, seconds, fixed, sweep, marker_mm, cameras, subjects, no_blobs, no_blur, no_lens,
             no_encoders, no_background, ideal):
    """Simulate a calibration, capture or wand session into OUT_DIR, with ground truth.

    A wand session: a person waves a three-marker wand (0, 0.12, 0.50 m) all
    over the volume in every direction while the stages track it, each aiming
    off it by up to 20 deg in pan and tilt so that the wand crosses the whole
    image; an L-shaped ground frame lies on the floor for the first 3 s, while
    the stages aim at the wand itself (wand.json, attached and beside the
    recording).

    The studio has the departures of real hardware, each of which a switch
    turns off (--ideal: all of them):

    \b
      --no-blobs       markers imaged as blurred flat-top disks whose size and
                       brightness follow their distance (near ones saturate),
                       with shot noise and a faint halo; off: Gaussian blobs
      --no-blur        motion blur over each camera's 1-2 ms exposure
      --no-lens        a 12-term lens, 0.1-0.3 px from the best 5-term fit at
                       the corners; off: 5 terms
      --no-encoders    joint states 0.5-3 ms late, 0.1-0.3 % gain errors,
                       eccentricity and backlash of thousandths of a degree
      --no-background  glints fixed in the room, hot and stuck pixels, a
                       slowly varying background level

    Beside the recording: true_rig.json (every true value a rig file holds),
    nominal_rig.json, truth.json (the rest: switches, exposures, backlash,
    glints, pixel defects, marker sizes), truth_angles.csv (the true stage
    angles at every frame) and truth_markers.csv (captures, wand sessions) or
    control_points.csv (calibrations).
    """
    from mocaptools import simulation

    if kind != "capture" and fixed:
        raise click.UsageError("--fixed applies to capture sessions only")
    if kind == "calibration" and marker_mm is not None:
        raise click.UsageError("--marker-mm applies to capture and wand sessions only")
    if kind != "calibration" and sweep:
        raise click.UsageError("--sweep applies to calibration sessions only")
    if kind != "capture" and subjects != 1:
        raise click.UsageError("--subjects applies to capture sessions only")
    off = dict(zip(_DEPARTURES, (no_blobs, no_blur, no_lens, no_encoders, no_background)))
    realism = simulation.Realism(**{name: not (ideal or off[name]) for name in _DEPARTURES})
    with progress_bar(f"simulating {kind}") as progress:
        if kind == "calibration":
            files = simulation.simulate_calibration(out_dir, seed=seed, fps=fps or 20.0, seconds=seconds or 22.5,
                                                    n_cameras=cameras, progress=progress, realism=realism,
                                                    sweep=sweep)
        elif kind == "wand":
            files = simulation.simulate_wand(out_dir, seed=seed, fps=fps or 100.0, seconds=seconds or 60.0,
                                             n_cameras=cameras, progress=progress, realism=realism,
                                             marker_diameter_m=None if marker_mm is None else marker_mm / 1000)
        else:
            files = simulation.simulate_capture(out_dir, seed=seed, fps=fps or 262.0, seconds=seconds or 1.0,
                                                fixed=fixed, n_cameras=cameras, progress=progress, realism=realism,
                                                marker_diameter_m=None if marker_mm is None else marker_mm / 1000,
                                                n_subjects=subjects)
    departures = [name for name in _DEPARTURES if getattr(realism, name)]
    click.echo(f"{kind}: {files.recording} ({files.n_frames} frames, {files.n_steps} time steps, "
               f"{files.seconds:g} s; real hardware: {', '.join(departures) or 'none (ideal)'}); "
               f"truth: {files.true_rig}, {files.truth_json}, {files.truth}")
