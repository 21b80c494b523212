"""``mocap coverage``: tracked versus fixed-camera floor coverage."""

from __future__ import annotations

import click


@click.command()
@click.argument("recording", type=click.Path())
@click.option("--rig", "rig_path", required=True, type=click.Path(), help="The calibrated rig file.")
@click.option("--markers", "markers_path", type=click.Path(), help="Markers of RECORDING [default: reconstruct].")
@click.option("--fixed", "fixed_path", type=click.Path(), help="A fixed-camera recording to compare with.")
@click.option("--fixed-markers", "fixed_markers_path", type=click.Path(), help="Markers of the --fixed recording.")
@click.option("--min-views", type=click.IntRange(2), default=3, show_default=True)
@click.option("--trim", type=click.FloatRange(0, 1, max_open=True), default=0.0, show_default=True,
              help="Drop this fraction of the farthest points first.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="COVERAGE.json.")
@click.option("--figure", "figure_path", type=click.Path(dir_okay=False),
              help="Draw the floor projections and circles (the paper's Fig. 3) to this image.")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True)
def coverage(recording, rig_path, markers_path, fixed_path, fixed_markers_path, min_views, trim, output, figure_path,
             workers):
    """Compare the floor area measured with tracking against fixed cameras (the paper's ratio)."""
    from mocaptools.coverage import PAPER_RATIO
    from mocaptools.workflows import coverage_outputs

    report = coverage_outputs(recording, rig_path, output, figure=figure_path or None, markers_path=markers_path,
                              fixed_path=fixed_path, fixed_markers_path=fixed_markers_path, min_views=min_views,
                              trim=trim, workers=workers).report
    t, f = report["tracked"], report["fixed"]
    click.echo(f"tracked {t['area_m2']:.2f} m2 ({t['n_points']} points), fixed {f['area_m2']:.2f} m2 "
               f"({f['n_points']} points): ratio {report['ratio']:.3f} (the paper: {PAPER_RATIO}); wrote {output}")
