"""``mocap figures``: the paper's figures from one's own sessions."""

from __future__ import annotations

import click


@click.command()
@click.option("--calibration", type=click.Path(),
              help="A calibration session or a wand session (calibrated first; its residuals drawn).")
@click.option("--capture", type=click.Path(), help="A tracked capture session.")
@click.option("--fixed", type=click.Path(), help="A fixed-camera capture to compare coverage with.")
@click.option("--rig", "rig_path", type=click.Path(), help="The rig, when no calibration session is given.")
@click.option("--nominal-rig", "nominal_rig", type=click.Path(dir_okay=False),
              help="The calibration's nominal rig [default: the calibration session's rig.json].")
@click.option("--points", "points_path", type=click.Path(dir_okay=False),
              help="The calibration's control points CSV [default: its control_points.csv].")
@click.option("--wand", "wand_path", type=click.Path(dir_okay=False),
              help="The wand file (wand.json): calibrate --calibration from its wand [default: a wand session's "
                   "wand.json].")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False))
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True)
def figures(calibration, capture, fixed, rig_path, nominal_rig, points_path, wand_path, out_dir, workers):
    """The paper's figures: coverage (its Fig 3), motors (Fig 4) and calibration residuals, as PNG and PDF."""
    from mocaptools.coverage import PAPER_RATIO
    from mocaptools.figures import paper_figures

    if calibration is None and capture is None:
        raise click.UsageError("give --calibration, --capture or both")
    if calibration is None and (nominal_rig or points_path or wand_path):
        raise click.UsageError("--nominal-rig, --points and --wand are for --calibration")
    if points_path is not None and wand_path is not None:
        raise click.UsageError("give --points (control points) or --wand (a wand session), not both")
    result = paper_figures(out_dir, calibration=calibration, capture=capture, fixed=fixed, rig_path=rig_path,
                           nominal_rig=nominal_rig, points_path=points_path, wand_path=wand_path, workers=workers)
    if result.coverage:
        click.echo(f"coverage ratio {result.coverage['ratio']:.3f} (the paper: {PAPER_RATIO})")
    for path in result.files:
        click.echo(f"wrote {path}")
