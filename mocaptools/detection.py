"""Bright blobs in a mono8 frame -> sub-pixel marker centroids.

The pipeline, per frame:

1. Background level and noise from a subsample of the frame: the median and the
   interquartile range of its histogram (values spread uniformly over each DN
   bin, so the 8-bit rounding does not quantise the estimate).
2. Regions: pixels above ``background + 5.5 noise`` (or ``threshold_dn``),
   8-connected components (``cv2.connectedComponents``, labels only, 0.15 ms a
   frame on one thread; the statistics come from the few foreground pixels
   through ``np.bincount``, where ``connectedComponentsWithStats`` takes
   1.1 ms). ``cv2.findContours`` with moments is as fast but gives neither
   pixel counts nor the labels that keep a neighbour's pixels out of a fit.
3. Rejection by area (``[min_area_px, max_area_px]``) and by shape: the
   elongation ``sqrt(l1 / l2)`` of the background-subtracted intensity second
   moments of the region (each pixel counted as a unit square) flags merged or
   smeared blobs.
4. Refinement: a square window around each blob; the background-subtracted
   intensity-weighted centroid of the region, then a least-squares fit of a
   pixel-integrated 2D Gaussian

       I(i, j) = b + f * Ex(j) * Ey(i),
       Ex(j) = Phi((j + 1/2 - u) / s) - Phi((j - 1/2 - u) / s)

   (centre ``u, v``, sigma ``s``, flux ``f``, background ``b``; amplitude
   ``f / (2 pi s**2)``), which is exactly how ``simulation.render_blobs`` draws
   a marker. All windows of a frame are stacked and fitted together by a few
   Levenberg-Marquardt iterations with analytic derivatives. Saturated pixels
   (255), pixels outside the image and pixels of other regions carry no weight,
   so saturated blobs are fitted on their unsaturated wings (2-5 times more
   accurate than their centroid) and blobs cut by the image border on their
   visible part. A fit that fails (diverges, or moves more than a pixel from
   the centroid) falls back to the centroid, except for a region touching the
   border, which is dropped.

On isolated simulated blobs (sigma 0.6-3 px, read noise 1-4 DN) the fitted
centres reach the Cramer-Rao bound of the pixel-integrated Gaussian, about
``sqrt(2 / pi) * noise / amplitude`` px per axis; the plain centroid of the
thresholded region is 3-20 times worse (``benchmarks/detection.py``). Two blobs
merged into one region pass the elongation test when closer than about 3.5
sigmas (elongation 2); ``Blobs.elongation`` allows a stricter cut.

Pixel convention as OpenCV: ``(0, 0)`` is the centre of the top-left pixel,
``u`` the column and ``v`` the row.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import erf

from .errors import ShapeError

log = logging.getLogger(__name__)

__all__ = ["Blobs", "detect", "estimate_background", "fit_gaussians"]

SATURATED_DN = 255
THRESHOLD_SIGMAS = 5.5          # threshold = background + THRESHOLD_SIGMAS * noise
MIN_NOISE_DN = 0.5              # floor on the noise estimate (noise-free images)
MAX_HALF_WINDOW_PX = 12         # windows are at most 25 x 25 pixels
WINDOW_SIGMAS = 3.0             # window half-size: this many (moment) sigmas plus a pixel
MIN_FIT_AREA_PX = 3             # "auto": smaller regions keep the centroid
MIN_FIT_PIXELS = 8              # unsaturated pixels a fit needs (5 parameters)
FIT_ITERATIONS = 10
STEP_TOLERANCE_PX = 5e-3        # a fit stops after a centre step below this (what is left is ~ its square)
_SQRT2 = math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_FIT_MODES = ("auto", "always", "never")
_DIAG = np.arange(5)
_EYE5 = np.eye(5)


@dataclass(frozen=True, eq=False)
class Blobs:
    """The blobs of one frame, one row per blob (compared by identity: the fields are arrays).

    Attributes
    ----------
    uv_px : ndarray, shape (n, 2), float64
        Centres, OpenCV pixel convention (``(0, 0)`` the centre of the top-left
        pixel; ``u`` column, ``v`` row).
    size_px : ndarray, shape (n,), float64
        Gaussian sigma in pixels: fitted, or from the second moments of the
        region when the centroid was kept.
    peak_dn : ndarray, shape (n,), float64
        Amplitude above the background (the Gaussian's value at its centre
        before pixel integration when fitted; the brightest pixel above the
        background otherwise). Saturated blobs fitted on their unsaturated
        pixels may report more than 255.
    flux_dn : ndarray, shape (n,), float64
        Intensity above the background summed over the blob (fitted, or summed
        over the region's pixels).
    area_px : ndarray, shape (n,), int64
        Pixels above the threshold in the blob's region.
    elongation : ndarray, shape (n,), float64
        ``sqrt(l1 / l2)`` of the eigenvalues of the region's background-subtracted
        intensity second moments, each pixel a unit square: 1 for a round blob;
        two equal blobs ``d`` apart give about ``sqrt(1 + d**2 / (4 sigma**2))``.
    fitted : ndarray, shape (n,), bool
        Whether the Gaussian fit gave the centre (else the centroid did).
    saturated : ndarray, shape (n,), bool
        Whether the region holds a saturated (255) pixel.
    """

    uv_px: np.ndarray
    size_px: np.ndarray
    peak_dn: np.ndarray
    flux_dn: np.ndarray
    area_px: np.ndarray
    elongation: np.ndarray
    fitted: np.ndarray
    saturated: np.ndarray

    def __len__(self) -> int:
        return len(self.uv_px)

    @classmethod
    def empty(cls) -> "Blobs":
        """No blobs: every array of length 0 with the right trailing shape."""
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z.copy(), z.copy(), np.zeros(0, dtype=np.int64), z.copy(),
                   np.zeros(0, dtype=bool), np.zeros(0, dtype=bool))


def _check_image(image) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ShapeError(f"Expected `image` to be a numpy array of shape (h, w) and dtype uint8, "
                         f"got {type(image).__name__}.")
    if image.ndim != 2:
        raise ShapeError(f"Expected `image` to have shape (h, w) (a mono8 frame), got {image.shape}.")
    if image.dtype != np.uint8:
        raise ShapeError(f"Expected `image` to have dtype uint8 (mono8), got {image.dtype}.")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ShapeError(f"Expected `image` to have at least one pixel, got shape {image.shape}.")
    return np.ascontiguousarray(image)


def _histogram_quantiles(counts: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Quantiles of integer data from its histogram, each value spread over [k - 1/2, k + 1/2]."""
    cdf = np.concatenate([[0.0], np.cumsum(counts, dtype=float)])    # at the edges k - 1/2
    edges = np.arange(len(counts) + 1) - 0.5
    target = q * cdf[-1]
    # np.interp needs increasing x; empty bins give flat cdf stretches, which interp skips over
    keep = np.concatenate([[True], np.diff(cdf) > 0])
    return np.interp(target, cdf[keep], edges[keep])


def estimate_background(image: np.ndarray, step: int = 4) -> tuple[float, float]:
    """Background level and noise of a frame with sparse bright blobs.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
    step : int
        Every ``step``-th row and column is used.

    Returns
    -------
    background_dn : float
        Median of the subsample.
    noise_dn : float
        Its interquartile range / 1.349 (a Gaussian's sigma; includes the 8-bit
        rounding, and reads up to ~10 % high near 1 DN where the rounding
        coarsens the histogram), at least 0.5 DN.
    """
    image = _check_image(image)
    sub = image[step // 2::step, step // 2::step]
    if sub.size == 0:
        sub = image
    counts = np.bincount(sub.ravel(), minlength=256)
    q25, q50, q75 = _histogram_quantiles(counts, np.array([0.25, 0.5, 0.75]))
    return float(q50), max(float(q75 - q25) / 1.349, MIN_NOISE_DN)


def _edge_terms(x0: np.ndarray, s: np.ndarray, n: int):
    """Pixel integrals of a 1D unit Gaussian and their derivatives, per window.

    ``x0`` (k,) centres and ``s`` (k,) sigmas in window coordinates (pixel
    ``j`` spans ``[j - 1/2, j + 1/2]``). Returns ``e, de_dx0, de_ds``, each
    (k, n).
    """
    inv_s = 1.0 / s[:, None]
    a = (np.arange(n + 1) - 0.5 - x0[:, None]) * inv_s                 # (k, n + 1) at the edges
    cdf = erf(a * (1.0 / _SQRT2))
    pdf = np.exp(-0.5 * a * a)
    e = 0.5 * (cdf[:, 1:] - cdf[:, :-1])
    pdf *= _INV_SQRT_2PI * inv_s
    de_dx0 = pdf[:, :-1] - pdf[:, 1:]
    pdf *= a
    de_ds = pdf[:, :-1] - pdf[:, 1:]
    return e, de_dx0, de_ds


# The model is separable, so every column of its Jacobian is a sum of outer
# products (row vector over v) x (column vector over u); the normal equations come
# from small matrix products with the weight windows instead of an (m, n*n, 5)
# Jacobian. The six rank-one terms, as (row, column) factors:
#   0: f Ey  x dEx/du     (d/du)
#   1: f dEy/dv x Ex      (d/dv)
#   2: f Ey  x dEx/ds     (d/ds, first half)
#   3: f dEy/ds x Ex      (d/ds, second half)
#   4: Ey x Ex            (d/df)
#   5: 1 x 1              (d/db)
_TERMS_TO_PARAMS = np.array([
    [1, 0, 0, 0, 0, 0],
    [0, 1, 0, 0, 0, 0],
    [0, 0, 1, 1, 0, 0],
    [0, 0, 0, 0, 1, 0],
    [0, 0, 0, 0, 0, 1],
], dtype=float)
_PAIR_A, _PAIR_B = np.triu_indices(6)                                   # the 21 distinct term pairs


def _pairs_to_normal_matrix() -> np.ndarray:
    """(21, 25): J^T J (flattened 5 x 5) from the 21 weighted inner products of term pairs."""
    out = np.zeros((len(_PAIR_A), 25))
    for k, (a, b) in enumerate(zip(_PAIR_A, _PAIR_B)):
        g = np.zeros((6, 6))
        g[a, b] = g[b, a] = 1.0
        out[k] = (_TERMS_TO_PARAMS @ g @ _TERMS_TO_PARAMS.T).ravel()
    return out


_PAIRS_TO_JTJ = _pairs_to_normal_matrix()


def _factors(p: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column factors of the six Jacobian terms, each (m, 6, n)."""
    m = len(p)
    e, de_dx0, de_ds = _edge_terms(np.concatenate([p[:, 0], p[:, 1]]), np.concatenate([p[:, 2], p[:, 2]]), n)
    ex, ey = e[:m], e[m:]
    f = p[:, 3][:, None]
    rows = np.empty((m, 6, n))
    cols = np.empty((m, 6, n))
    rows[:, 4] = ey
    rows[:, 5] = 1.0
    np.multiply(f, ey, out=rows[:, 0])
    np.multiply(f, de_dx0[m:], out=rows[:, 1])
    rows[:, 2] = rows[:, 0]
    np.multiply(f, de_ds[m:], out=rows[:, 3])
    cols[:, 0] = de_dx0[:m]
    cols[:, 1] = ex
    cols[:, 2] = de_ds[:m]
    cols[:, 3] = ex
    cols[:, 4] = ex
    cols[:, 5] = 1.0
    return rows, cols


def _residual(p: np.ndarray, rows: np.ndarray, cols: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted residual ``w * (data - model)``, (m, n, n); the model is ``rows[0] x cols[4] + b``."""
    model = rows[:, 0, :, None] * cols[:, 4, None, :]
    model += p[:, 4][:, None, None]
    np.subtract(y, model, out=model)
    model *= w
    return model


def fit_gaussians(data: np.ndarray, weight: np.ndarray, p0: np.ndarray,
                  iterations: int = FIT_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares fits of pixel-integrated 2D Gaussians to stacked windows.

    Levenberg-Marquardt, vectorised over the windows, with analytic derivatives.
    The model of pixel ``(i, j)`` (row, column) of a window is
    ``b + f * Ey(i) * Ex(j)`` with ``Ex(j) = Phi((j + 1/2 - u) / s) - Phi((j - 1/2 - u) / s)``.

    Parameters
    ----------
    data : ndarray, shape (m, n, n)
        Pixel values, rows ``v``, columns ``u``.
    weight : ndarray, shape (m, n, n)
        1 for pixels to fit, 0 to ignore (saturated, outside the image, other blobs).
    p0 : ndarray, shape (m, 5)
        Start: ``u, v`` (window coordinates, pixel centres at 0 .. n - 1), sigma,
        flux, background.
    iterations : int
        At most this many iterations; a fit stops after an accepted step that moves
        its centre by less than 5e-3 px (Gauss-Newton converges
        quadratically: what is left is of the order of the step squared).

    Returns
    -------
    params : ndarray, shape (m, 5)
        The fitted ``u, v, sigma, flux, background``.
    ok : ndarray, shape (m,), bool
        The fit ended at finite values with a positive flux and a sigma inside
        (0.25, n / 2).
    """
    data = np.asarray(data)
    if data.ndim != 3 or data.shape[1] != data.shape[2]:
        raise ShapeError(f"Expected `data` to have shape (m, n, n), got {data.shape}.")
    m, n, _ = data.shape
    if np.shape(weight) != data.shape or np.shape(p0) != (m, 5):
        raise ShapeError(f"Expected `weight` of shape {data.shape} and `p0` of shape ({m}, 5), "
                         f"got {np.shape(weight)} and {np.shape(p0)}.")
    p = np.array(p0, dtype=float)
    if m == 0:
        return p, np.zeros(0, dtype=bool)
    w = np.asarray(weight, dtype=float)
    y = data.astype(float)
    s_lo, s_hi = 0.25, n / 2.0
    lam = np.full(m, 1e-3)
    rows, cols = _factors(p, n)
    r = _residual(p, rows, cols, y, w)
    cost = (r * r).sum(axis=(1, 2))
    active = np.ones(m, dtype=bool)
    for _ in range(iterations):
        # inner products of the six rank-one terms under the weights -> J^T J, J^T r
        row_pairs = rows[:, _PAIR_A] * rows[:, _PAIR_B]                 # (m, 21, n)
        col_pairs = cols[:, _PAIR_A] * cols[:, _PAIR_B]
        pair_dots = np.einsum("mkj,mkj->mk", row_pairs @ w, col_pairs)
        jtj = (pair_dots @ _PAIRS_TO_JTJ).reshape(m, 5, 5)
        jtr = np.einsum("mkj,mkj->mk", rows @ r, cols) @ _TERMS_TO_PARAMS.T
        diag = jtj[:, _DIAG, _DIAG]
        a = jtj + (lam[:, None] * diag + 1e-9)[:, :, None] * _EYE5
        try:
            step = np.linalg.solve(a, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = (np.linalg.pinv(a) @ jtr[..., None])[..., 0]
        step[~active] = 0.0
        trial = p + step
        trial[:, 2] = np.clip(trial[:, 2], s_lo, s_hi)
        trial[:, :2] = np.clip(trial[:, :2], -0.5, n - 0.5)
        t_rows, t_cols = _factors(trial, n)
        t_r = _residual(trial, t_rows, t_cols, y, w)
        t_cost = (t_r * t_r).sum(axis=(1, 2))
        better = (t_cost <= cost) & np.isfinite(t_cost) & active
        p[better] = trial[better]
        cost[better] = t_cost[better]
        r[better] = t_r[better]
        rows[better] = t_rows[better]
        cols[better] = t_cols[better]
        lam = np.where(better, lam * 0.3, lam * 10.0)
        converged = better & (np.abs(step[:, :2]).max(axis=1) < STEP_TOLERANCE_PX)
        active &= ~converged & (lam < 1e8)
        if not active.any():
            break
    ok = np.isfinite(p).all(axis=1) & (p[:, 3] > 0) & (p[:, 2] > s_lo) & (p[:, 2] < s_hi)
    return p, ok


def detect(image: np.ndarray, *, threshold_dn: float | None = None, min_area_px: int = 2,
           max_area_px: int = 400, max_elongation: float = 2.0, fit: str = "auto") -> Blobs:
    """Sub-pixel centres of the bright blobs in a mono8 frame.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
        The frame; any strides (a non-contiguous view is copied).
    threshold_dn : float, optional
        Pixels brighter than this (absolute DN) form regions. Default: the
        estimated background plus 5.5 times the estimated noise.
    min_area_px, max_area_px : int
        Regions with fewer or more pixels above the threshold are rejected
        (single hot pixels; large reflections).
    max_elongation : float
        Regions whose intensity second moments have ``sqrt(l1 / l2)`` above this
        are rejected (merged or smeared blobs). A round blob is 1.
    fit : {"auto", "always", "never"}
        Where to fit a pixel-integrated Gaussian. ``"auto"``: regions of at
        least 3 pixels and regions touching the image border (saturated ones on
        their unsaturated pixels; 2-pixel regions keep the centroid).
        ``"always"``: every region. ``"never"``: every blob keeps the
        background-subtracted centroid of its region (biased inwards for blobs
        cut by the border).

    Returns
    -------
    Blobs
        One row per accepted blob, in no particular order; arrays of length 0
        when there are none. A fit that fails falls back to the centroid,
        except for a region touching the image border, which is dropped (its
        centroid is pulled inwards, its centre may lie outside). Blobs cut by
        the border are kept when their fitted centre lies inside the image
        (``-0.5 <= u <= w - 0.5``, likewise ``v``).

    Raises
    ------
    ShapeError
        If ``image`` is not a 2D uint8 array.
    """
    if fit not in _FIT_MODES:
        raise ValueError(f"Expected `fit` to be one of {_FIT_MODES}, got {fit!r}.")
    image = _check_image(image)
    h, w = image.shape
    background, noise = estimate_background(image)
    if threshold_dn is None:
        threshold_dn = background + THRESHOLD_SIGMAS * noise
    elif not np.isfinite(threshold_dn):
        raise ValueError(f"Expected `threshold_dn` to be a finite number of DN, got {threshold_dn!r}.")
    level = int(math.floor(threshold_dn))
    if level >= SATURATED_DN:
        return Blobs.empty()
    _, binary = cv2.threshold(image, max(level, 0), 255, cv2.THRESH_BINARY)
    if level < 0:
        binary[:] = 255
    n_labels, labels = cv2.connectedComponents(binary, connectivity=8, ltype=cv2.CV_32S)
    if n_labels <= 1:
        return Blobs.empty()

    # region statistics from the foreground pixels
    points = cv2.findNonZero(binary).reshape(-1, 2)                     # (k, 2) as (u, v)
    pu, pv = points[:, 0].astype(float), points[:, 1].astype(float)
    lab = labels[points[:, 1], points[:, 0]]
    val = image[points[:, 1], points[:, 0]].astype(float)
    wt = np.maximum(val - background, 0.0)
    area = np.bincount(lab, minlength=n_labels)
    sw = np.bincount(lab, wt, n_labels)
    swu = np.bincount(lab, wt * pu, n_labels)
    swv = np.bincount(lab, wt * pv, n_labels)
    swuu = np.bincount(lab, wt * pu * pu, n_labels)
    swvv = np.bincount(lab, wt * pv * pv, n_labels)
    swuv = np.bincount(lab, wt * pu * pv, n_labels)
    vmax = np.zeros(n_labels)
    np.maximum.at(vmax, lab, val)
    on_border = (points[:, 0] == 0) | (points[:, 0] == w - 1) | (points[:, 1] == 0) | (points[:, 1] == h - 1)
    n_border = np.bincount(lab, on_border, n_labels)

    idx = np.arange(1, n_labels)
    idx = idx[(area[idx] >= min_area_px) & (area[idx] <= max_area_px) & (sw[idx] > 0)]
    if len(idx) == 0:
        return Blobs.empty()
    sw_i = sw[idx]
    cu, cv = swu[idx] / sw_i, swv[idx] / sw_i
    muu = swuu[idx] / sw_i - cu * cu + 1.0 / 12.0
    mvv = swvv[idx] / sw_i - cv * cv + 1.0 / 12.0
    muv = swuv[idx] / sw_i - cu * cv
    half_tr = 0.5 * (muu + mvv)
    disc = np.sqrt(np.maximum(0.25 * (muu - mvv) ** 2 + muv * muv, 0.0))
    l1, l2 = half_tr + disc, np.maximum(half_tr - disc, 1e-12)
    elongation = np.sqrt(l1 / l2)
    round_ = elongation <= max_elongation
    pairs = None
    if not round_.all():
        log.debug("rejected %d elongated regions", int((~round_).sum()))
        if fit != "never":
            # two markers whose blobs touch: split them into two fitted blobs where that fits
            cand = np.flatnonzero(~round_ & (elongation <= MAX_PAIR_ELONGATION))
            pairs = _deblend_pairs(image, labels, idx[cand], cu[cand], cv[cand], muu[cand], mvv[cand], muv[cand],
                                   sw[idx[cand]], background, noise)
    idx, cu, cv, l1, l2, elongation = (x[round_] for x in (idx, cu, cv, l1, l2, elongation))
    m = len(idx)
    if m == 0:
        return Blobs.empty() if pairs is None or len(pairs) == 0 else pairs
    area_i = area[idx]
    touching = n_border[idx] > 0
    saturated = vmax[idx] >= SATURATED_DN
    size_moments = np.sqrt(np.maximum(0.5 * (l1 + l2) - 1.0 / 12.0, 0.01))
    uv = np.column_stack([cu, cv])
    size = size_moments.copy()
    peak = vmax[idx] - background
    flux = sw[idx].copy()
    fitted = np.zeros(m, dtype=bool)

    if fit == "never":
        do_fit = np.zeros(m, dtype=bool)
    elif fit == "always":
        do_fit = np.ones(m, dtype=bool)
    else:
        do_fit = (area_i >= MIN_FIT_AREA_PX) | touching
    if do_fit.any():
        sel = np.flatnonzero(do_fit)
        p, ok = _fit_regions(image, labels, idx[sel], cu[sel], cv[sel], size_moments[sel], flux[sel],
                             background)
        good = sel[ok]
        uv[good] = p[ok, :2]
        size[good] = p[ok, 2]
        flux[good] = p[ok, 3]
        peak[good] = p[ok, 3] / (2.0 * math.pi * p[ok, 2] ** 2)
        fitted[good] = True
        if (~ok).any():
            log.debug("%d of %d fits failed", int((~ok).sum()), len(sel))
    keep = (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    if fit != "never":
        keep &= fitted | ~touching      # a cut region's centroid is pulled inwards: no centre without a fit
    blobs = Blobs(uv[keep], size[keep], peak[keep], flux[keep], area_i[keep].astype(np.int64),
                  elongation[keep], fitted[keep], saturated[keep])
    if pairs is not None and len(pairs):
        blobs = Blobs(*(np.concatenate([getattr(blobs, f.name), getattr(pairs, f.name)])
                        for f in dataclasses.fields(Blobs)))
    return blobs


MAX_PAIR_ELONGATION = 6.0


def _deblend_pairs(image, labels, label_ids, cu, cv, muu, mvv, muv, flux0, background, noise) -> "Blobs":
    """Fit two pixel-integrated Gaussians (one width) to each elongated region.

    A region elongated because two markers' blobs touch is split into two
    fitted blobs; one that does not fit two blobs well (a streak, a
    reflection) gives nothing. Such regions are rare, so each is fitted on its
    own with scipy.
    """
    from scipy.optimize import least_squares

    h, w = image.shape
    out = []
    for lab, u0, v0, a, b, c, f0 in zip(label_ids, cu, cv, muu, mvv, muv, flux0):
        evals, evecs = np.linalg.eigh(np.array([[a, c], [c, b]]))
        s0 = math.sqrt(max(evals[0] - 1.0 / 12.0, 0.09))
        half = math.sqrt(max(evals[1] - evals[0], 0.25))
        e1 = evecs[:, 1]
        r = int(math.ceil(half + 4 * s0)) + 1
        ua, ub = max(int(round(u0)) - r, 0), min(int(round(u0)) + r + 1, w)
        va, vb = max(int(round(v0)) - r, 0), min(int(round(v0)) + r + 1, h)
        patch = image[va:vb, ua:ub].astype(float)
        mine = labels[va:vb, ua:ub]
        use = ((mine == lab) | (mine == 0)) & (patch < SATURATED_DN)
        uu = np.arange(ua, ub, dtype=float)
        vv = np.arange(va, vb, dtype=float)

        c = 2.0 / math.sqrt(math.pi)

        def parts(centre, grid, s):
            k = 1.0 / (math.sqrt(2.0) * s)
            hi, lo = (grid + 0.5 - centre) * k, (grid - 0.5 - centre) * k
            e_hi, e_lo = np.exp(-hi * hi), np.exp(-lo * lo)
            value = erf(hi) - erf(lo)
            d_centre = -c * k * (e_hi - e_lo)
            d_s = -c * (hi * e_hi - lo * e_lo) / s
            return value, d_centre, d_s

        def residual_and_jacobian(p):
            u1, v1, u2, v2, s, f1, f2 = p
            s = abs(s) + 1e-9
            au1, du1, su1 = parts(u1, uu, s)
            bv1, dv1, sv1 = parts(v1, vv, s)
            au2, du2, su2 = parts(u2, uu, s)
            bv2, dv2, sv2 = parts(v2, vv, s)
            g1, g2 = 0.25 * np.outer(bv1, au1), 0.25 * np.outer(bv2, au2)
            r = (background + f1 * g1 + f2 * g2 - patch)[use]
            J = np.stack([
                0.25 * f1 * np.outer(bv1, du1), 0.25 * f1 * np.outer(dv1, au1),
                0.25 * f2 * np.outer(bv2, du2), 0.25 * f2 * np.outer(dv2, au2),
                0.25 * (f1 * (np.outer(sv1, au1) + np.outer(bv1, su1)) + f2 * (np.outer(sv2, au2) + np.outer(bv2, su2))),
                g1, g2], axis=-1)[use]
            return r, J

        p0 = np.array([u0 + half * e1[0], v0 + half * e1[1], u0 - half * e1[0], v0 - half * e1[1], s0,
                       f0 / 2, f0 / 2])
        cache = {}

        def fun(p):
            cache["rj"] = residual_and_jacobian(p)
            cache["p"] = p.copy()
            return cache["rj"][0]

        def jac(p):
            if "p" not in cache or not np.array_equal(cache["p"], p):
                fun(p)
            return cache["rj"][1]

        try:
            fit = least_squares(fun, p0, jac=jac, method="lm", max_nfev=60)
        except ValueError:
            continue
        u1, v1, u2, v2, s, f1, f2 = fit.x
        s = abs(s)
        chi2 = float(np.mean(fit.fun ** 2)) / max(noise, 0.5) ** 2
        apart = math.hypot(u1 - u2, v1 - v2)
        if not (fit.success and f1 > 0 and f2 > 0 and 0.3 < s < 6 and apart > 1.5 * s and chi2 < 4.0):
            continue
        for uc, vc, fc in ((u1, v1, f1), (u2, v2, f2)):
            if -0.5 <= uc <= w - 0.5 and -0.5 <= vc <= h - 0.5:
                out.append((uc, vc, s, fc / (2 * math.pi * s * s), fc, int(np.count_nonzero(mine == lab)) // 2))
    if not out:
        return Blobs.empty()
    arr = np.array(out)
    n = len(arr)
    return Blobs(arr[:, :2], arr[:, 2], arr[:, 3], arr[:, 4], arr[:, 5].astype(np.int64), np.ones(n),
                 np.ones(n, dtype=bool), np.zeros(n, dtype=bool))


def _fit_regions(image, labels, label_ids, cu, cv, size0, flux0, background):
    """Stack a window per region, fit them all, and judge the fits.

    Returns the parameters ``u, v, sigma, flux, background`` (m, 5) in image
    coordinates and whether each fit is to be trusted (m,): it ended well
    (see `fit_gaussians`), had at least MIN_FIT_PIXELS pixels to fit, and its
    centre lies within a pixel of the region's centroid - or, for a window cut
    by the image border (where the centroid is pulled inwards), within a pixel
    plus two sigmas.
    """
    h, w = image.shape
    m = len(label_ids)
    half_own = np.clip(np.ceil(WINDOW_SIGMAS * size0 + 1.0), 3, MAX_HALF_WINDOW_PX).astype(int)
    half = int(half_own.max())
    n = 2 * half + 1
    iu, iv = np.rint(cu).astype(int), np.rint(cv).astype(int)
    u0, v0 = iu - half, iv - half
    off = np.arange(n)
    own_box = np.abs(off - half)[None, :] <= half_own[:, None]         # (m, n)
    cols, rows = u0[:, None] + off, v0[:, None] + off                 # (m, n)
    col_in, row_in = (cols >= 0) & (cols < w), (rows >= 0) & (rows < h)
    cut = ~((col_in | ~own_box).all(axis=1) & (row_in | ~own_box).all(axis=1))
    cols_c, rows_c = np.clip(cols, 0, w - 1), np.clip(rows, 0, h - 1)
    data = image[rows_c[:, :, None], cols_c[:, None, :]]
    lab = labels[rows_c[:, :, None], cols_c[:, None, :]]
    weight = ((row_in & own_box)[:, :, None] & (col_in & own_box)[:, None, :]
              & (data < SATURATED_DN) & ((lab == 0) | (lab == label_ids[:, None, None])))
    p0 = np.column_stack([cu - u0, cv - v0, np.clip(size0, 0.4, half / 2.0), flux0, np.full(m, background)])
    p, ok = fit_gaussians(data, weight, p0)
    p[:, 0] += u0
    p[:, 1] += v0
    ok &= weight.reshape(m, -1).sum(axis=1) >= MIN_FIT_PIXELS
    ok &= np.hypot(p[:, 0] - cu, p[:, 1] - cv) < 1.0 + np.where(cut, 2.0 * p[:, 2], 0.0)
    return p, ok
