"""Scoring reconstructed markers against ground truth (the simulator's, or any other)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

__all__ = ["MarkerScore", "score_markers"]


@dataclass(frozen=True)
class MarkerScore:
    """How reconstructed markers compare with the true ones.

    Attributes
    ----------
    rmse_mm : float
        RMS distance of the reconstructed rows matched to a true marker, millimetres.
    recall : float
        Fraction of the true positions seen by at least ``min_views`` cameras that
        were reconstructed.
    ghost_fraction : float
        Fraction of the reconstructed rows with no true marker within the radius.
    n_rows : int
        Reconstructed rows scored.
    n_truth_visible : int
        True positions seen by at least ``min_views`` cameras.
    """

    rmse_mm: float
    recall: float
    ghost_fraction: float
    n_rows: int
    n_truth_visible: int

    def __str__(self) -> str:
        return (f"RMSE {self.rmse_mm:.3f} mm, recall {100 * self.recall:.2f} % of the true positions seen by "
                f"enough cameras, ghosts {100 * self.ghost_fraction:.3f} % of {self.n_rows} rows")


def score_markers(markers: pd.DataFrame, truth: pd.DataFrame, *, min_views: int = 3,
                  radius_m: float = 0.01) -> MarkerScore:
    """Match reconstructed rows to true markers per time step and score them.

    Parameters
    ----------
    markers : DataFrame
        Columns ``time_ns, x, y, z`` (filled and static rows, if marked, are left out).
    truth : DataFrame
        Columns ``time_ns, x, y, z, n_views`` (``truth_markers.csv``).
    min_views : int
        A true position counts for the recall when this many cameras see it.
    radius_m : float
        A reconstructed point farther than this from every true marker is a ghost.

    Time steps are paired by nearest stamp (frames of one instant carry stamps
    microseconds apart); within a step, points and true markers are paired by an
    optimal assignment of distances.
    """
    for column in ("filled", "static"):
        if column in markers:
            markers = markers[~markers[column].astype(bool)]
    truth_times = np.sort(truth["time_ns"].unique())
    idx = np.clip(np.searchsorted(truth_times, markers["time_ns"].to_numpy()), 1, len(truth_times) - 1)
    left, right = truth_times[idx - 1], truth_times[idx]
    stamps = markers["time_ns"].to_numpy()
    nearest = np.where(np.abs(stamps - left) <= np.abs(right - stamps), left, right)
    groups = dict(tuple(markers.assign(_t=nearest).groupby("_t")))
    errors, ghosts, found = [], 0, 0
    visible_total = int((truth["n_views"] >= min_views).sum())
    for t, true in truth.groupby("time_ns"):
        rec = groups.get(t)
        if rec is None:
            continue
        R = rec[["x", "y", "z"]].to_numpy()
        T = true[["x", "y", "z"]].to_numpy()
        D = np.linalg.norm(R[:, None, :] - T[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(D)
        good = D[rows, cols] <= radius_m
        errors.extend(D[rows[good], cols[good]])
        ghosts += len(R) - int(good.sum())
        found += int((true["n_views"].to_numpy()[cols[good]] >= min_views).sum())
    errors = np.asarray(errors)
    n_rows = len(markers)
    return MarkerScore(
        rmse_mm=float(1000 * np.sqrt(np.mean(errors ** 2))) if len(errors) else float("nan"),
        recall=found / visible_total if visible_total else float("nan"),
        ghost_fraction=ghosts / n_rows if n_rows else 0.0,
        n_rows=n_rows,
        n_truth_visible=visible_total,
    )
