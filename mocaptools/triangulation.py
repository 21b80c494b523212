"""Multi-view matching of unlabeled markers and their triangulation.

The cameras move every frame, so the epipolar geometry does too: everything
here works from one time step's camera poses and rays.

Matching
--------
1. *Pair candidates.* For every pair of cameras, every pair of rays is
   intersected (the closest points of two lines). A pair whose gap would show
   as less than ``gate_px`` in both images, in front of both cameras, gives a
   candidate point.
2. *Support.* Every candidate collects, in every camera, the nearest ray within
   ``gate_px`` of it (the reprojection distance). Its score is the number of
   cameras that agree, then the mean distance. Where the markers of the
   previous frames are predicted to be now (constant velocity), those
   predictions are the first candidates; only the rays they leave over are
   intersected pair by pair, which keeps matching fast and ghosts rare.
3. *Greedy selection.* The best candidate takes its rays; candidates that
   relied on a taken ray lose that view and are re-ranked. A candidate is
   accepted while it keeps at least ``min_views`` views. Because real markers
   are seen by more cameras than chance intersections, and every ray is used
   once, ghosts (points from wrongly matched rays) need three chance agreements
   and stay rare. Two markers in line with one camera make one blob there: in a
   last pass, pairs of the rays still free may borrow a taken ray, so the
   marker behind keeps that view.

Triangulation
-------------
The linear (DLT) solution of each accepted point's views starts Gauss-Newton
iterations on the reprojection error in the ideal (undistorted) image, each view
weighted by its focal length, vectorised over all points of the step. Residuals
are then measured through the full lens model; the step's own residuals set the
scale of the noise, and a view beyond six robust standard deviations is dropped
(while enough views remain) and a point whose RMS residual is beyond it is
rejected: a ray of a neighbouring marker that slipped into a point shows there.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from . import camera as _camera
from .rig import RigCamera

__all__ = ["StepViews", "Points", "make_views", "match_and_triangulate", "triangulate"]


@dataclass(frozen=True)
class StepViews:
    """The rays of one time step.

    Attributes
    ----------
    cameras : list of RigCamera, length c
    R_cam_world : ndarray, shape (c, 3, 3)
    t_cam_world : ndarray, shape (c, 3)
    centres_world : ndarray, shape (c, 3)
    ray_camera : ndarray, shape (r,) int
        Which camera each ray belongs to (rays sorted by camera).
    rays_world : ndarray, shape (r, 3)
        Unit directions.
    xy_ideal : ndarray, shape (r, 2)
        Undistorted normalised image coordinates of each ray's blob.
    uv_px : ndarray, shape (r, 2)
        The blob centres.
    """

    cameras: list
    R_cam_world: np.ndarray
    t_cam_world: np.ndarray
    centres_world: np.ndarray
    ray_camera: np.ndarray
    rays_world: np.ndarray
    xy_ideal: np.ndarray
    uv_px: np.ndarray

    @property
    def focal_px(self) -> np.ndarray:
        return np.array([0.5 * (c.intrinsics.fx + c.intrinsics.fy) for c in self.cameras])


def make_views(cameras: Sequence[RigCamera], pan_rad: Sequence[float], tilt_rad: Sequence[float],
               uv_px: Sequence[np.ndarray]) -> StepViews:
    """Camera poses and world rays of one time step.

    Parameters
    ----------
    cameras : sequence of RigCamera
    pan_rad, tilt_rad : sequence of float
        Each camera's stage angles at its frame's stamp (joint gains applied).
    uv_px : sequence of ndarray, shape (k_i, 2)
        Each camera's blob centres.
    """
    Rs, ts, centres, cams, rays, xys, uvs = [], [], [], [], [], [], []
    for i, (cam, pan, tilt, uv) in enumerate(zip(cameras, pan_rad, tilt_rad, uv_px)):
        R_wc, t_wc = cam.world_from_cam(pan, tilt)
        R_cw = R_wc.T
        Rs.append(R_cw)
        ts.append(-R_cw @ t_wc)
        centres.append(t_wc)
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        rays_cam = _camera.unproject(uv, cam.intrinsics)
        rays.append(rays_cam @ R_wc.T)
        xys.append(rays_cam[:, :2] / rays_cam[:, 2:3])
        uvs.append(uv)
        cams.append(np.full(len(uv), i))
    return StepViews(list(cameras), np.array(Rs).reshape(-1, 3, 3), np.array(ts).reshape(-1, 3),
                     np.array(centres).reshape(-1, 3), np.concatenate(cams).astype(int) if cams else np.zeros(0, int),
                     np.concatenate(rays) if rays else np.zeros((0, 3)),
                     np.concatenate(xys) if xys else np.zeros((0, 2)),
                     np.concatenate(uvs) if uvs else np.zeros((0, 2)))


@dataclass(frozen=True)
class Points:
    """Triangulated points of one time step."""

    xyz: np.ndarray            # (p, 3) world, metres
    n_views: np.ndarray        # (p,)
    residual_px: np.ndarray    # (p,) RMS reprojection distance over the views
    rays: list                 # p arrays of the ray indices used

    def __len__(self) -> int:
        return len(self.xyz)

    @classmethod
    def empty(cls) -> "Points":
        return cls(np.zeros((0, 3)), np.zeros(0, int), np.zeros(0), [])


# -- triangulation -------------------------------------------------------------------

def _normal_equations(views: StepViews, point_of: np.ndarray, ray_of: np.ndarray, n_points: int, X: np.ndarray):
    """Gauss-Newton terms of the ideal-image reprojection error, summed per point."""
    cam = views.ray_camera[ray_of]
    R = views.R_cam_world[cam]
    Xc = np.einsum("nij,nj->ni", R, X[point_of]) + views.t_cam_world[cam]
    z = Xc[:, 2]
    x = Xc[:, :2] / z[:, None]
    f = views.focal_px[cam]
    r = (x - views.xy_ideal[ray_of]) * f[:, None]                   # (n, 2) in px
    # d x / d Xc = (1/z) [[1, 0, -x], [0, 1, -y]]
    dx = np.zeros((len(z), 2, 3))
    dx[:, 0, 0] = dx[:, 1, 1] = 1.0 / z
    dx[:, 0, 2] = -x[:, 0] / z
    dx[:, 1, 2] = -x[:, 1] / z
    J = (dx @ R) * f[:, None, None]                                  # (n, 2, 3)
    A = np.zeros((n_points, 3, 3))
    g = np.zeros((n_points, 3))
    np.add.at(A, point_of, np.einsum("nki,nkj->nij", J, J))
    np.add.at(g, point_of, np.einsum("nki,nk->ni", J, r))
    return A, g, r, z


def triangulate(views: StepViews, point_of: np.ndarray, ray_of: np.ndarray, n_points: int,
                iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate points from their views: DLT, then Gauss-Newton on the reprojection error.

    Parameters
    ----------
    views : StepViews
    point_of : ndarray, shape (n,)
        For each (point, view) pair, the point's index in ``range(n_points)``.
    ray_of : ndarray, shape (n,)
        The ray of each pair.
    n_points : int

    Returns
    -------
    xyz : ndarray, shape (n_points, 3)
    residual_px : ndarray, shape (n,)
        Each pair's distance in the ideal image, px (NaN behind a camera).
    """
    cam = views.ray_camera[ray_of]
    P = np.concatenate([views.R_cam_world[cam], views.t_cam_world[cam][:, :, None]], axis=2)   # (n, 3, 4)
    xy = views.xy_ideal[ray_of]
    rows = np.stack([xy[:, 0:1] * P[:, 2] - P[:, 0], xy[:, 1:2] * P[:, 2] - P[:, 1]], axis=1)  # (n, 2, 4)
    M = np.zeros((n_points, 4, 4))
    np.add.at(M, point_of, np.einsum("nki,nkj->nij", rows, rows))
    _, vecs = np.linalg.eigh(M)
    h = vecs[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = h[:, :3] / h[:, 3:4]
    X[~np.isfinite(X)] = 0.0
    for _ in range(iterations):
        A, g, _, _ = _normal_equations(views, point_of, ray_of, n_points, X)
        A += np.eye(3) * 1e-9
        X = X - np.linalg.solve(A, g[:, :, None])[:, :, 0]
    _, _, r, z = _normal_equations(views, point_of, ray_of, n_points, X)
    residual = np.linalg.norm(r, axis=1)
    residual[z <= 0] = np.nan
    return X, residual


def _pixel_residuals(views: StepViews, X: np.ndarray, point_of: np.ndarray, ray_of: np.ndarray) -> np.ndarray:
    """Distances between each view's blob and the point projected through the full lens model."""
    out = np.empty(len(ray_of))
    cam_of = views.ray_camera[ray_of]
    for c in np.unique(cam_of):
        sel = cam_of == c
        pts = X[point_of[sel]] @ views.R_cam_world[c].T + views.t_cam_world[c]
        uv = _camera.project(pts, views.cameras[c].intrinsics)
        out[sel] = np.linalg.norm(uv - views.uv_px[ray_of[sel]], axis=1)
    return out


# -- matching ------------------------------------------------------------------------

def _pair_candidates(views: StepViews, gate_px: float, free: np.ndarray, min_depth_m: float = 0.3) -> np.ndarray:
    """Midpoints of pairs of free rays from different cameras that nearly meet, (m, 3)."""
    out = []
    focal = views.focal_px
    n_cams = len(views.cameras)
    segments = [np.flatnonzero((views.ray_camera == c) & free) for c in range(n_cams)]
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            ia, ib = segments[a], segments[b]
            if len(ia) == 0 or len(ib) == 0:
                continue
            Da, Db = views.rays_world[ia], views.rays_world[ib]
            w0 = views.centres_world[a] - views.centres_world[b]
            bb = Da @ Db.T                                           # (ka, kb)
            d = Da @ w0                                              # (ka,)
            e = Db @ w0                                              # (kb,)
            denom = 1.0 - bb * bb
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (bb * e[None, :] - d[:, None]) / denom
                t = (e[None, :] - bb * d[:, None]) / denom
            Pa = views.centres_world[a] + s[..., None] * Da[:, None, :]
            Pb = views.centres_world[b] + t[..., None] * Db[None, :, :]
            gap = np.linalg.norm(Pa - Pb, axis=2)
            with np.errstate(divide="ignore", invalid="ignore"):
                err = 0.5 * gap * np.maximum(focal[a] / s, focal[b] / t)
            ok = (denom > 1e-9) & (s > min_depth_m) & (t > min_depth_m) & (err < gate_px)
            if ok.any():
                out.append(0.5 * (Pa[ok] + Pb[ok]))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _support(views: StepViews, X: np.ndarray, gate_px: float, free: np.ndarray):
    """For every candidate and camera, the nearest free ray and its reprojection distance.

    Returns
    -------
    ray : ndarray, shape (m, c) int, -1 where no ray is within the gate
    dist : ndarray, shape (m, c)
    """
    m, n_cams = len(X), len(views.cameras)
    ray = np.full((m, n_cams), -1)
    dist = np.full((m, n_cams), np.inf)
    focal = views.focal_px
    for c in range(n_cams):
        idx = np.flatnonzero((views.ray_camera == c) & free)
        if len(idx) == 0:
            continue
        v = X - views.centres_world[c]                               # (m, 3)
        D = views.rays_world[idx]                                    # (k, 3)
        along = v @ D.T                                              # (m, k)
        vv = np.einsum("mi,mi->m", v, v)
        perp2 = np.maximum(vv[:, None] - along ** 2, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.sqrt(perp2) / along * focal[c]
        err[along <= 0] = np.inf
        best = np.argmin(err, axis=1)
        best_err = err[np.arange(m), best]
        ok = best_err < gate_px
        ray[ok, c] = idx[best[ok]]
        dist[ok, c] = best_err[ok]
    return ray, dist


def _greedy(ray: np.ndarray, dist: np.ndarray, used: np.ndarray, min_views: int,
            shared: Optional[np.ndarray] = None) -> list[np.ndarray]:
    """Take candidates best first (most views, then smallest mean distance), each ray once.

    ``used`` is updated in place. A candidate that lost views to a better one is
    re-ranked with what it has left. Rays marked in ``shared`` (taken by points
    already accepted) may be used again, by candidates that also claim at least
    two rays of their own: two markers that overlap in one camera share its blob.
    """
    if shared is None:
        shared = np.zeros_like(used)
    own_needed = 2 if shared.any() else 0
    n_views = (ray >= 0).sum(axis=1)
    mean = np.where(ray >= 0, dist, 0).sum(axis=1) / np.maximum(n_views, 1)
    heap = [(-int(n_views[i]), float(mean[i]), int(i)) for i in np.flatnonzero(n_views >= min_views)]
    heapq.heapify(heap)
    chosen = []
    while heap:
        _, _, i = heapq.heappop(heap)
        rays_i = ray[i][ray[i] >= 0]
        free = rays_i[~used[rays_i] | shared[rays_i]]
        if np.count_nonzero(~shared[free]) < own_needed:
            continue
        if len(free) < len(rays_i):
            if len(free) >= min_views:
                keep = np.isin(ray[i], free)
                ray[i][~keep] = -1
                dist[i][~keep] = np.inf
                heapq.heappush(heap, (-len(free), float(dist[i][keep].mean()), int(i)))
            continue
        used[free] = True
        chosen.append(free)
    return chosen


def match_and_triangulate(views: StepViews, *, min_views: int = 3, gate_px: float = 1.0,
                          predicted_world: Optional[np.ndarray] = None,
                          max_residual_px: Optional[float] = None) -> Points:
    """Match the unlabeled rays of one time step across cameras and triangulate.

    Parameters
    ----------
    views : StepViews
    min_views : int
        The fewest cameras a point must be seen by.
    gate_px : float
        The largest reprojection distance for a ray to count as a view of a point.
    predicted_world : ndarray, shape (q, 3), optional
        Where markers of the previous frames are expected now; their views are
        gathered first, before the rest are matched pair by pair.
    max_residual_px : float, optional
        The largest residual accepted (default ``gate_px``). Within it, a view
        farther from its point than six robust standard deviations of the
        step's residuals is dropped (while ``min_views`` remain), and a point
        whose RMS residual exceeds that is rejected.

    Returns
    -------
    Points
    """
    if len(views.rays_world) == 0 or len(views.cameras) < min_views:
        return Points.empty()
    used = np.zeros(len(views.rays_world), bool)
    chosen: list[np.ndarray] = []
    if predicted_world is not None and len(predicted_world):
        # first the markers expected from the previous frames, then what is left
        pred = np.asarray(predicted_world, float).reshape(-1, 3)
        chosen += _greedy(*_support(views, pred, gate_px, ~used), used, min_views)
    X = _pair_candidates(views, gate_px, ~used)
    if len(X):
        chosen += _greedy(*_support(views, X, gate_px, ~used), used, min_views)
        # a marker hidden behind another in one camera shares that camera's blob
        X = _pair_candidates(views, gate_px, ~used)
        if len(X) and used.any():
            shared = used.copy()
            everything = np.ones_like(used)
            chosen += _greedy(*_support(views, X, gate_px, everything), used, min_views, shared=shared)
    if not chosen:
        return Points.empty()

    # triangulate all chosen points at once; drop views that stand out; keep the good points
    for _ in range(3):
        point_of = np.concatenate([np.full(len(r), k) for k, r in enumerate(chosen)])
        ray_of = np.concatenate(chosen)
        xyz, _ = triangulate(views, point_of, ray_of, len(chosen))
        pix = _pixel_residuals(views, xyz, point_of, ray_of)
        limit = _residual_limit(pix, gate_px if max_residual_px is None else max_residual_px)
        changed = False
        for k, r in enumerate(chosen):
            res = pix[point_of == k]
            worst = int(np.argmax(np.nan_to_num(res, nan=np.inf)))
            if len(r) > min_views and not res[worst] <= limit:
                chosen[k] = np.delete(r, worst)
                changed = True
        if not changed:
            break
    counts = np.array([len(r) for r in chosen])
    rms = np.sqrt(np.bincount(point_of, np.nan_to_num(pix, nan=np.inf) ** 2, minlength=len(chosen)) / counts)
    ok = np.isfinite(rms) & (rms <= limit) & (counts >= min_views)
    return Points(xyz[ok], counts[ok], rms[ok], [r for r, k in zip(chosen, ok) if k])


def _residual_limit(residual_px: np.ndarray, ceiling_px: float, floor_px: float = 0.05) -> float:
    """How far a view may lie from its point: six robust standard deviations of this step's
    residuals (the noise of detection and calibration), within ``[floor_px, ceiling_px]``."""
    finite = residual_px[np.isfinite(residual_px)]
    if len(finite) < 8:
        return ceiling_px
    sigma = 1.4826 * float(np.median(finite))
    return float(min(ceiling_px, max(6.0 * sigma, floor_px)))


def predict_positions(previous: np.ndarray, before: np.ndarray, max_step_m: float = 0.03) -> np.ndarray:
    """Where the points of the previous time step are expected now (constant velocity).

    Each previous point is paired with the nearest point of the step before it,
    within ``max_step_m``; unpaired points are predicted to stay where they were.

    Parameters
    ----------
    previous : ndarray, shape (p, 3)
    before : ndarray, shape (q, 3)

    Returns
    -------
    ndarray, shape (p, 3)
    """
    previous = np.asarray(previous, float).reshape(-1, 3)
    before = np.asarray(before, float).reshape(-1, 3)
    if len(previous) == 0 or len(before) == 0:
        return previous.copy()
    D = np.linalg.norm(previous[:, None, :] - before[None, :, :], axis=2)
    j = np.argmin(D, axis=1)
    paired = D[np.arange(len(previous)), j] < max_step_m
    out = previous.copy()
    out[paired] += previous[paired] - before[j[paired]]
    return out
