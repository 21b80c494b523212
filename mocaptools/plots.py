"""Figures (matplotlib only). Every figure is written whole or not at all.

The figures of the paper (:func:`coverage_figure`, its Fig. 3; :func:`motors_figure`,
its Fig. 4) and of a calibration's residuals (:func:`calibration_report`; a wand
calibration's also says what the wand measured), each drawn to one file whose
suffix picks the format (:func:`check_figure_path`). One figure is drawn at a
time in a process (pyplot is not thread-safe, and a Dask worker runs sessions
in threads).
"""

from __future__ import annotations

import functools
import os
import threading
from pathlib import Path
from typing import Sequence

import numpy as np

from .coverage import PAPER_RATIO
from .errors import MocapError, OutputError
from .files import Paths, atomic_path, check_output, path_list

__all__ = ["calibration_report", "check_figure_path", "coverage_figure", "motors_figure"]

# colour-blind-safe (Okabe-Ito)
_BLUE, _VERMILLION, _GREY = "#0072B2", "#D55E00", "#555555"

_LOCK = threading.RLock()       # one figure at a time: pyplot is not thread-safe


def _one_at_a_time(draw):
    """``draw`` holding the figures' lock."""
    @functools.wraps(draw)
    def locked(*args, **kwargs):
        with _LOCK:
            return draw(*args, **kwargs)
    return locked


def _figure(n_rows: int, n_cols: int, size):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt, *plt.subplots(n_rows, n_cols, figsize=size, squeeze=False)


def check_figure_path(path: str | os.PathLike) -> str:
    """The image format of a figure's path.

    Parameters
    ----------
    path : str or Path
        Where a figure is to be drawn.

    Returns
    -------
    str
        Its suffix without the dot, lower case (``"png"`` without one).

    Raises
    ------
    OutputError
        If it cannot be written (:func:`mocaptools.files.check_output`) or matplotlib
        cannot draw that format.
    """
    from matplotlib.backend_bases import FigureCanvasBase

    path = Path(path)
    check_output(path)
    kind = path.suffix.lstrip(".").lower() or "png"
    formats = FigureCanvasBase.get_supported_filetypes()
    if kind not in formats:
        raise OutputError(f"{path}: cannot draw a figure as {kind!r}; expected one of {', '.join(sorted(formats))}")
    return kind


def _save(plt, fig, paths) -> None:
    """Write ``fig`` to each of ``paths`` (one path, or a sequence; each checked before any is
    written), then close it."""
    try:
        paths = [Path(p) for p in path_list(paths)]
        kinds = [check_figure_path(path) for path in paths]
        for path, kind in zip(paths, kinds):
            with atomic_path(path) as tmp:
                fig.savefig(tmp, format=kind, dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)


@_one_at_a_time
def calibration_report(fits: dict, path: Paths, *, wand=None, uncalibrated: Sequence[str] = ()) -> None:
    """Residuals per camera: the 2-D scatter, and their size against pan and tilt.

    A wand calibration's figure says above the cameras what the wand measured
    (its length over the session, mean and spread, against the wand file's) and
    the ground frame's residual; without ``wand`` and ``uncalibrated`` the figure
    is a control-point calibration's, the cameras alone.

    Parameters
    ----------
    fits : dict of str to CameraFit
        A calibration's fits by camera id (:attr:`CalibrationResult.fits`).
    path : str or Path, or a sequence of them
        The image, drawn once and written to each path; its suffix picks the format (png, pdf, svg).
    wand : WandReport, optional
        A wand calibration's report (:attr:`CalibrationResult.wand`).
    uncalibrated : sequence of str
        The cameras left as in the nominal rig (:attr:`CalibrationResult.uncalibrated`), named in the title.
    """
    plt, fig, axes = _figure(len(fits), 3, (12, 3.0 * len(fits)))
    for row, (cam_id, fit) in zip(axes, fits.items()):
        r = fit.residuals_px
        norm = np.linalg.norm(r, axis=1)
        lim = max(float(np.percentile(norm, 99.5)) * 1.2, 1e-3) if len(norm) else 1.0
        row[0].scatter(r[:, 0], r[:, 1], s=2, alpha=0.4, color=_BLUE, linewidths=0, rasterized=True)
        row[0].set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xlabel="du (px)", ylabel="dv (px)",
                   title=f"{cam_id} ({fit.method}): rms {fit.rms_px:.3f} px, {fit.n_observations} obs")
        for ax, angle, label in ((row[1], fit.pan_rad, "pan (deg)"), (row[2], fit.tilt_rad, "tilt (deg)")):
            ax.scatter(np.degrees(angle), norm, s=2, alpha=0.4, color=_VERMILLION, linewidths=0, rasterized=True)
            ax.set(xlabel=label, ylabel="|residual| (px)", ylim=(0, lim))
            ax.grid(True, linewidth=0.3, alpha=0.5)
    fig.tight_layout()
    title = _calibration_title(wand, uncalibrated)
    if title:                    # above the cameras' axes, in the margin the saved figure's tight box adds
        fig.suptitle(title, fontsize=10, y=1.0, va="bottom")
    _save(plt, fig, path)


def _calibration_title(wand, uncalibrated: Sequence[str]) -> str:
    """What a calibration's figure says above its cameras: the wand's measured length and the
    ground frame's residual, the cameras left uncalibrated; empty for a control-point calibration."""
    lines = []
    if wand is not None:
        lines.append(f"wand {wand.length_m * 1e3:.2f} mm; measured over {wand.measured_steps} steps: "
                     f"mean {wand.measured_mean_m * 1e3:.3f} mm, std {wand.measured_std_m * 1e3:.3f} mm")
        lines.append(f"ground frame: rms {wand.ground_rms_px:.4f} px over {wand.ground_observations} observations "
                     f"until {wand.ground_until_s:.2f} s; {wand.steps} wand steps used")
    if uncalibrated:
        lines.append(f"left as in the nominal rig, not calibrated: {', '.join(uncalibrated)}")
    return "\n".join(lines)


@_one_at_a_time
def coverage_figure(fixed_xy: np.ndarray, tracked_xy: np.ndarray, report: dict, cameras_xy: np.ndarray,
                    path: Paths) -> None:
    """The paper's Fig. 3: floor projections of the fixed (left) and tracked (right)
    markers with their smallest enclosing circles, the cameras and the studio outline.

    Parameters
    ----------
    fixed_xy, tracked_xy : ndarray, shape (n, 2)
        Floor projections, metres.
    report : dict
        The COVERAGE.json content (circles and ratio).
    cameras_xy : ndarray, shape (c, 2)
        Camera positions on the floor plan; their convex hull is drawn as the outline.
    path : str or Path, or a sequence of them
        The image, drawn once and written to each path; its suffix picks the format.
    """
    from matplotlib.patches import Circle as CirclePatch
    from scipy.spatial import ConvexHull

    plt, fig, axes = _figure(1, 2, (9.0, 4.2))
    everything = np.vstack([fixed_xy, tracked_xy, cameras_xy])
    lo, hi = everything.min(axis=0) - 0.5, everything.max(axis=0) + 0.5
    outline = cameras_xy[ConvexHull(cameras_xy).vertices] if len(cameras_xy) >= 3 else cameras_xy
    for ax, key, points, colour, label in ((axes[0][0], "fixed", fixed_xy, _BLUE, "fixed cameras"),
                                            (axes[0][1], "tracked", tracked_xy, _VERMILLION, "pan-tilt tracking")):
        circle = report[key]
        ax.fill(outline[:, 0], outline[:, 1], facecolor="none", edgecolor=_GREY, linestyle="--", linewidth=0.8)
        ax.scatter(points[:, 0], points[:, 1], s=1.5, color=colour, alpha=0.35, linewidths=0, rasterized=True)
        ax.add_patch(CirclePatch(circle["center"], circle["radius_m"], fill=False, color="black", linewidth=1.2))
        ax.scatter(cameras_xy[:, 0], cameras_xy[:, 1], marker="^", s=36, color="black", zorder=3)
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel="x (m)", ylabel="y (m)",
               title=f"{label}: {circle['area_m2']:.2f} m$^2$, {circle['n_points']} points")
        ax.grid(True, linewidth=0.3, alpha=0.5)
    fig.suptitle(f"Measured area, tracked / fixed = {report['ratio']:.3f} (the paper: {PAPER_RATIO})")
    fig.tight_layout()
    _save(plt, fig, path)


@_one_at_a_time
def motors_figure(states: dict, commands: dict, path: Paths) -> None:
    """The paper's Fig. 4: per camera, pan (left) and tilt (right) over time, the
    target as a thin dotted line and the measured angle solid.

    Parameters
    ----------
    states, commands : dict of str to JointSeries
        Measured and commanded joints by name (:meth:`Recording.joint_states`,
        :meth:`Recording.joint_commands`); a camera's are ``<cam>_pan`` and ``<cam>_tilt``.
    path : str or Path, or a sequence of them
        The image, drawn once and written to each path; its suffix picks the format.

    Raises
    ------
    MocapError
        If no joint is both commanded and measured.
    """
    from .recording import natural_key

    joints = sorted((j for j in set(states) & set(commands) if len(states[j].t_ns) and len(commands[j].t_ns)),
                    key=natural_key)
    if not joints:
        raise MocapError("no joint is both commanded and measured: nothing to plot")
    cameras = sorted({j.rsplit("_", 1)[0] for j in joints}, key=natural_key)
    plt, fig, axes = _figure(max(len(cameras), 1), 2, (9.0, 1.9 * max(len(cameras), 1) + 0.6))
    t0 = min(int(states[j].t_ns[0]) for j in joints)
    for row, cam in zip(axes, cameras):
        for ax, kind in zip(row, ("pan", "tilt")):
            name = f"{cam}_{kind}"
            if name not in joints:
                ax.set_visible(False)
                continue
            s, c = states[name], commands[name]
            ax.plot((c.t_ns - t0) / 1e9, np.degrees(c.position), ":", color=_BLUE, linewidth=0.9,
                    drawstyle="steps-post", label="target")
            ax.plot((s.t_ns - t0) / 1e9, np.degrees(s.position), "-", color=_VERMILLION, linewidth=1.1,
                    label="measured")
            ax.set_ylabel(f"{name} (deg)")
            ax.grid(True, linewidth=0.3, alpha=0.5)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0][0].legend(loc="best", fontsize=8, frameon=False)
    axes[0][0].set_title("pan")
    axes[0][1].set_title("tilt")
    fig.tight_layout()
    _save(plt, fig, path)
