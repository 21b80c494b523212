"""Figures (matplotlib only). Every figure is written whole or not at all."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .files import atomic_path

__all__ = ["calibration_report"]


def _figure(n_rows: int, n_cols: int, size):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt, *plt.subplots(n_rows, n_cols, figsize=size, squeeze=False)


def _save(plt, fig, path: str | os.PathLike) -> None:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def calibration_report(fits: dict, path: str | os.PathLike) -> None:
    """Residuals per camera: the 2-D scatter, and their size against pan and tilt.

    Parameters
    ----------
    fits : dict of str to CameraFit
    path : path of the image (its suffix picks the format: png, pdf, svg)
    """
    plt, fig, axes = _figure(len(fits), 3, (12, 3.0 * len(fits)))
    for row, (cam_id, fit) in zip(axes, fits.items()):
        r = fit.residuals_px
        norm = np.linalg.norm(r, axis=1)
        lim = max(float(np.percentile(norm, 99.5)) * 1.2, 1e-3) if len(norm) else 1.0
        row[0].scatter(r[:, 0], r[:, 1], s=2, alpha=0.4)
        row[0].set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xlabel="du (px)", ylabel="dv (px)",
                   title=f"{cam_id} ({fit.method}): rms {fit.rms_px:.3f} px, {fit.n_observations} obs")
        for ax, angle, label in ((row[1], fit.pan_rad, "pan (deg)"), (row[2], fit.tilt_rad, "tilt (deg)")):
            ax.scatter(np.degrees(angle), norm, s=2, alpha=0.4)
            ax.set(xlabel=label, ylabel="|residual| (px)", ylim=(0, lim))
    fig.tight_layout()
    _save(plt, fig, path)
