"""Bright blobs in a mono8 frame -> sub-pixel marker centroids.

The pipeline, per frame:

1. Background level and noise from a subsample of the frame: the median and the
   interquartile range of its histogram (values spread uniformly over each DN
   bin, so the 8-bit rounding does not quantise the estimate).
2. Regions: pixels above ``background + 5.5 noise`` (or ``threshold_dn``),
   8-connected, found by a flood fill from each such pixel that gathers the
   region's pixel count and background-subtracted intensity moments as it goes
   (rows without a pixel above the threshold are skipped by a vectorised
   maximum). The labels stay in a per-thread scratch image for the fits and
   are cleared pixel by pixel afterwards.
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
   a marker. Each window is fitted by a few Levenberg-Marquardt iterations
   with analytic derivatives. Saturated pixels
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

The hot loops (steps 1-4, and the splitting of touching pairs) are compiled
with numba (``cache=True``: the first run after an install compiles them once,
in about ten seconds; later processes load them), which makes a 512 x 528
frame with ~18 blobs cost about 0.25 ms.

Pixel convention as OpenCV: ``(0, 0)`` is the centre of the top-left pixel,
``u`` the column and ``v`` the row.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit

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
_INV_SQRT2 = 1.0 / _SQRT2
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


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


@njit(cache=True, nogil=True)
def _histogram_quantiles(counts: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Quantiles of integer data from its histogram, each value spread over [k - 1/2, k + 1/2]."""
    cdf = np.zeros(len(counts) + 1)
    cdf[1:] = np.cumsum(counts.astype(np.float64))                  # at the edges k - 1/2
    edges = np.arange(len(counts) + 1) - 0.5
    # np.interp needs increasing x; empty bins give flat cdf stretches, which interp skips over
    keep = np.ones(len(cdf), dtype=np.bool_)
    keep[1:] = (cdf[1:] - cdf[:-1]) > 0
    return np.interp(q * cdf[-1], cdf[keep], edges[keep])


_QUARTILES = np.array([0.25, 0.5, 0.75])


@njit(cache=True, nogil=True)
def _background(image: np.ndarray, step: int) -> tuple[float, float]:
    h, w = image.shape
    counts = np.zeros(256, dtype=np.int64)
    n = 0
    for v in range(step // 2, h, step):
        for u in range(step // 2, w, step):
            counts[image[v, u]] += 1
            n += 1
    if n == 0:
        for v in range(h):
            for u in range(w):
                counts[image[v, u]] += 1
    q = _histogram_quantiles(counts, _QUARTILES)
    return q[1], max((q[2] - q[0]) / 1.349, MIN_NOISE_DN)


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
    background, noise = _background(_check_image(image), int(step))
    return float(background), float(noise)


@njit(cache=True, nogil=True, inline="always")
def _edge_terms(x0: float, s: float, n: int, e, de_dx0, de_ds) -> None:
    """Pixel integrals of a 1D unit Gaussian centred at ``x0`` (window coordinates,
    pixel ``j`` spans ``[j - 1/2, j + 1/2]``) and their derivatives, into ``e,
    de_dx0, de_ds`` (n,)."""
    inv_s = 1.0 / s
    a_lo = (-0.5 - x0) * inv_s
    c_lo = math.erf(a_lo * _INV_SQRT2)
    p_lo = math.exp(-0.5 * a_lo * a_lo) * _INV_SQRT_2PI * inv_s
    for j in range(n):
        a_hi = (j + 0.5 - x0) * inv_s
        c_hi = math.erf(a_hi * _INV_SQRT2)
        p_hi = math.exp(-0.5 * a_hi * a_hi) * _INV_SQRT_2PI * inv_s
        e[j] = 0.5 * (c_hi - c_lo)
        de_dx0[j] = p_lo - p_hi
        de_ds[j] = p_lo * a_lo - p_hi * a_hi
        a_lo, c_lo, p_lo = a_hi, c_hi, p_hi


@njit(cache=True, nogil=True)
def _cost(y, wt, p, ex, ey) -> float:
    n = y.shape[0]
    total = 0.0
    for i in range(n):
        for j in range(n):
            if wt[i, j]:
                r = y[i, j] - (p[4] + p[3] * ey[i] * ex[j])
                total += r * r
    return total


@njit(cache=True, nogil=True)
def _solve(a, b):
    """``a x = b`` for a small square system by Gaussian elimination with partial
    pivoting; ``ok`` False when a pivot vanishes."""
    size = len(b)
    m = a.copy()
    x = b.copy()
    for k in range(size):
        piv = k
        for i in range(k + 1, size):
            if abs(m[i, k]) > abs(m[piv, k]):
                piv = i
        if not abs(m[piv, k]) > 1e-300:
            return x, False
        if piv != k:
            for j in range(size):
                m[k, j], m[piv, j] = m[piv, j], m[k, j]
            x[k], x[piv] = x[piv], x[k]
        for i in range(k + 1, size):
            f = m[i, k] / m[k, k]
            for j in range(k, size):
                m[i, j] -= f * m[k, j]
            x[i] -= f * x[k]
    for k in range(size - 1, -1, -1):
        t = x[k]
        for j in range(k + 1, size):
            t -= m[k, j] * x[j]
        x[k] = t / m[k, k]
    return x, True


@njit(cache=True, nogil=True, inline="always")
def _accumulate(jtj, jtr, jac, r) -> None:
    """Add one residual's terms to the upper triangle of ``J^T J`` and to ``J^T r``."""
    n = len(jac)
    for a in range(n):
        jtr[a] += jac[a] * r
        for b in range(a, n):
            jtj[a, b] += jac[a] * jac[b]


@njit(cache=True, nogil=True)
def _damped_step(jtj, jtr, lam: float):
    """The Levenberg-Marquardt step from the upper triangle of ``J^T J`` (filled in
    here) with the diagonal raised by ``lam`` times itself; see `_solve`."""
    n = len(jtr)
    for a in range(n):
        for b in range(a):
            jtj[a, b] = jtj[b, a]
        jtj[a, a] += lam * jtj[a, a] + 1e-9
    return _solve(jtj, jtr)


@njit(cache=True, nogil=True)
def _fit_window(y, wt, p, iterations: int) -> bool:
    """Levenberg-Marquardt fit of one pixel-integrated Gaussian to an (n, n)
    window, in place on ``p = [u, v, sigma, flux, background]``; see `fit_gaussians`."""
    n = y.shape[0]
    s_lo, s_hi = 0.25, n / 2.0
    ex, dex, sex = np.empty(n), np.empty(n), np.empty(n)
    ey, dey, sey = np.empty(n), np.empty(n), np.empty(n)
    tx, ty = np.empty(n), np.empty(n)
    scratch = np.empty(n)
    jtj = np.empty((5, 5))
    jtr = np.empty(5)
    jac = np.empty(5)
    trial = np.empty(5)
    lam = 1e-3
    _edge_terms(p[0], p[2], n, ex, dex, sex)
    _edge_terms(p[1], p[2], n, ey, dey, sey)
    cost = _cost(y, wt, p, ex, ey)
    for _ in range(iterations):
        jtj[:] = 0.0
        jtr[:] = 0.0
        f, b = p[3], p[4]
        for i in range(n):
            for j in range(n):
                if not wt[i, j]:
                    continue
                g = ey[i] * ex[j]
                r = y[i, j] - (b + f * g)
                jac[0] = f * ey[i] * dex[j]
                jac[1] = f * dey[i] * ex[j]
                jac[2] = f * (sey[i] * ex[j] + ey[i] * sex[j])
                jac[3] = g
                jac[4] = 1.0
                _accumulate(jtj, jtr, jac, r)
        step, solved = _damped_step(jtj, jtr, lam)
        better = False
        if solved:
            for k in range(5):
                trial[k] = p[k] + step[k]
            trial[2] = min(max(trial[2], s_lo), s_hi)
            trial[0] = min(max(trial[0], -0.5), n - 0.5)
            trial[1] = min(max(trial[1], -0.5), n - 0.5)
            _edge_terms(trial[0], trial[2], n, tx, scratch, scratch)
            _edge_terms(trial[1], trial[2], n, ty, scratch, scratch)
            t_cost = _cost(y, wt, trial, tx, ty)
            better = t_cost <= cost and math.isfinite(t_cost)
        if better:
            p[:] = trial
            cost = t_cost
            _edge_terms(p[0], p[2], n, ex, dex, sex)
            _edge_terms(p[1], p[2], n, ey, dey, sey)
            lam *= 0.3
            if max(abs(step[0]), abs(step[1])) < STEP_TOLERANCE_PX:
                break
        else:
            lam *= 10.0
            if lam >= 1e8:
                break
    for k in range(5):
        if not math.isfinite(p[k]):
            return False
    return p[3] > 0 and s_lo < p[2] < s_hi


@njit(cache=True, nogil=True)
def _fit_all(y, wt, p, iterations):
    ok = np.zeros(len(p), dtype=np.bool_)
    for k in range(len(p)):
        ok[k] = _fit_window(y[k], wt[k], p[k], iterations)
    return ok


def fit_gaussians(data: np.ndarray, weight: np.ndarray, p0: np.ndarray,
                  iterations: int = FIT_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares fits of pixel-integrated 2D Gaussians to stacked windows.

    Levenberg-Marquardt with analytic derivatives, compiled. The model of pixel
    ``(i, j)`` (row, column) of a window is ``b + f * Ey(i) * Ex(j)`` with
    ``Ex(j) = Phi((j + 1/2 - u) / s) - Phi((j - 1/2 - u) / s)``.

    Parameters
    ----------
    data : ndarray, shape (m, n, n)
        Pixel values, rows ``v``, columns ``u``.
    weight : ndarray, shape (m, n, n)
        Nonzero for pixels to fit, 0 to ignore (saturated, outside the image, other blobs).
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
    m = data.shape[0]
    if np.shape(weight) != data.shape or np.shape(p0) != (m, 5):
        raise ShapeError(f"Expected `weight` of shape {data.shape} and `p0` of shape ({m}, 5), "
                         f"got {np.shape(weight)} and {np.shape(p0)}.")
    p = np.array(p0, dtype=np.float64)
    ok = _fit_all(np.ascontiguousarray(data, dtype=np.float64), np.asarray(weight) != 0, p, int(iterations))
    return p, ok


# the columns of the kernel's per-region rows
_U, _V, _SIZE, _PEAK, _FLUX, _AREA, _ELONGATION, _FITTED, _SATURATED = range(9)
# the columns of its statistics of regions to deblend
_LABEL, _CU, _CV, _MUU, _MVV, _MUV, _SW = range(7)


@njit(cache=True, nogil=True)
def _regions(image, level: int, background: float, min_area: int, max_area: int, max_elongation: float,
             fit_mode: int, labels, stack):
    """Steps 2-4 of the module docstring for one frame.

    Labels the 8-connected regions of pixels above ``level`` into ``labels``
    (zero on entry; the caller clears the pixels listed in ``stack[:n_visited]``
    afterwards) by flood fill. Returns the accepted blobs (k, 9), the elongated
    regions to try to split (c, 7) and ``n_visited``.
    """
    h, w = image.shape
    cap = 64
    stats = np.empty((cap, 9))          # area, sw, swu, swv, swuu, swvv, swuv, vmax, n_border
    n_regions = 0
    top = 0
    for v0 in range(h):
        row = image[v0]
        row_max = row[0]
        for u0 in range(1, w):              # a loop the compiler vectorises: most rows hold no blob
            if row[u0] > row_max:
                row_max = row[u0]
        if row_max <= level:
            continue
        for u0 in range(w):
            if image[v0, u0] <= level or labels[v0, u0] != 0:
                continue
            if n_regions == cap:
                grown = np.empty((2 * cap, 9))
                grown[:cap] = stats
                stats, cap = grown, 2 * cap
            n_regions += 1
            label = n_regions
            labels[v0, u0] = label
            start = top
            stack[top] = v0 * w + u0
            top += 1
            head = start
            area = 0
            sw = swu = swv = swuu = swvv = swuv = vmax = 0.0
            n_border = 0
            while head < top:
                q = stack[head]
                head += 1
                pv, pu = q // w, q % w
                val = float(image[pv, pu])
                wt = max(val - background, 0.0)
                # moments about the seed pixel, for conditioning
                du, dv = float(pu - u0), float(pv - v0)
                area += 1
                sw += wt
                swu += wt * du
                swv += wt * dv
                swuu += wt * du * du
                swvv += wt * dv * dv
                swuv += wt * du * dv
                vmax = max(vmax, val)
                if pu == 0 or pu == w - 1 or pv == 0 or pv == h - 1:
                    n_border += 1
                for nv in range(max(pv - 1, 0), min(pv + 2, h)):
                    for nu in range(max(pu - 1, 0), min(pu + 2, w)):
                        if image[nv, nu] > level and labels[nv, nu] == 0:
                            labels[nv, nu] = label
                            stack[top] = nv * w + nu
                            top += 1
            row = stats[label - 1]
            row[0], row[1], row[7], row[8] = area, sw, vmax, n_border
            if sw > 0:
                cu, cv = swu / sw, swv / sw
                row[2], row[3] = u0 + cu, v0 + cv
                row[4] = swuu / sw - cu * cu + 1.0 / 12.0
                row[5] = swvv / sw - cv * cv + 1.0 / 12.0
                row[6] = swuv / sw - cu * cv

    blobs = np.empty((n_regions, 9))
    pairs = np.empty((n_regions, 7))
    n_blobs = n_pairs = 0
    for k in range(n_regions):
        area, sw, vmax, n_border = stats[k, 0], stats[k, 1], stats[k, 7], stats[k, 8]
        if not (min_area <= area <= max_area and sw > 0):
            continue
        cu, cv, muu, mvv, muv = stats[k, 2], stats[k, 3], stats[k, 4], stats[k, 5], stats[k, 6]
        half_tr = 0.5 * (muu + mvv)
        disc = math.sqrt(max(0.25 * (muu - mvv) ** 2 + muv * muv, 0.0))
        l1, l2 = half_tr + disc, max(half_tr - disc, 1e-12)
        elongation = math.sqrt(l1 / l2)
        if elongation > max_elongation:
            if fit_mode != _NEVER and elongation <= MAX_PAIR_ELONGATION:
                out = pairs[n_pairs]
                out[_LABEL], out[_CU], out[_CV], out[_MUU], out[_MVV], out[_MUV], out[_SW] = (
                    k + 1, cu, cv, muu, mvv, muv, sw)
                n_pairs += 1
            continue
        size0 = math.sqrt(max(0.5 * (l1 + l2) - 1.0 / 12.0, 0.01))
        touching = n_border > 0
        out = blobs[n_blobs]
        out[_U], out[_V], out[_SIZE], out[_PEAK], out[_FLUX] = cu, cv, size0, vmax - background, sw
        out[_AREA], out[_ELONGATION], out[_FITTED] = area, elongation, 0.0
        out[_SATURATED] = 1.0 if vmax >= SATURATED_DN else 0.0
        if fit_mode == _ALWAYS or (fit_mode == _AUTO and (area >= MIN_FIT_AREA_PX or touching)):
            if _fit_region(image, labels, k + 1, cu, cv, size0, sw, background, out):
                out[_FITTED] = 1.0
        if fit_mode != _NEVER and touching and out[_FITTED] == 0.0:
            continue            # a cut region's centroid is pulled inwards: no centre without a fit
        if -0.5 <= out[_U] <= w - 0.5 and -0.5 <= out[_V] <= h - 0.5:
            n_blobs += 1
    return blobs[:n_blobs], pairs[:n_pairs], top


@njit(cache=True, nogil=True)
def _fit_region(image, labels, label, cu, cv, size0, flux0, background, out) -> bool:
    """Fit the Gaussian to a window around the region and judge it; the fit
    goes into ``out`` if it is to be trusted.

    The window is ``2 half + 1`` pixels square, ``half = ceil(3 size0 + 1)``
    clipped to [3, MAX_HALF_WINDOW_PX]; its pixels count when inside the
    image, unsaturated and not of another region. Trusted: the fit ended well
    (see `fit_gaussians`), had at least MIN_FIT_PIXELS pixels, and its centre
    lies within a pixel of the region's centroid - or, for a window cut by the
    image border (where the centroid is pulled inwards), within a pixel plus
    two sigmas.
    """
    h, w = image.shape
    half = min(max(int(math.ceil(WINDOW_SIGMAS * size0 + 1.0)), 3), MAX_HALF_WINDOW_PX)
    n = 2 * half + 1
    u0, v0 = int(np.rint(cu)) - half, int(np.rint(cv)) - half
    cut = u0 < 0 or v0 < 0 or u0 + n > w or v0 + n > h
    y = np.zeros((n, n))
    wt = np.zeros((n, n), dtype=np.bool_)
    n_used = 0
    for i in range(n):
        r = v0 + i
        if r < 0 or r >= h:
            continue
        for j in range(n):
            c = u0 + j
            if c < 0 or c >= w:
                continue
            value = image[r, c]
            y[i, j] = value
            lab = labels[r, c]
            if value < SATURATED_DN and (lab == 0 or lab == label):
                wt[i, j] = True
                n_used += 1
    p = np.array([cu - u0, cv - v0, min(max(size0, 0.4), half / 2.0), flux0, background])
    if not _fit_window(y, wt, p, FIT_ITERATIONS) or n_used < MIN_FIT_PIXELS:
        return False
    u, v, s = p[0] + u0, p[1] + v0, p[2]
    if not math.hypot(u - cu, v - cv) < 1.0 + (2.0 * s if cut else 0.0):
        return False
    out[_U], out[_V], out[_SIZE], out[_FLUX] = u, v, s, p[3]
    out[_PEAK] = p[3] / (2.0 * math.pi * s * s)
    return True


@njit(cache=True, nogil=True)
def _clear(labels, stack, n: int) -> None:
    w = labels.shape[1]
    for k in range(n):
        q = stack[k]
        labels[q // w, q % w] = 0


_AUTO, _ALWAYS, _NEVER = 0, 1, 2
_FIT_CODES = {"auto": _AUTO, "always": _ALWAYS, "never": _NEVER}
_buffers = threading.local()


def _scratch(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """This thread's label image (all zero between calls) and pixel stack."""
    labels = getattr(_buffers, "labels", None)
    if labels is None or labels.shape != shape:
        labels = _buffers.labels = np.zeros(shape, dtype=np.int32)
        _buffers.stack = np.empty(shape[0] * shape[1], dtype=np.int64)
    return labels, _buffers.stack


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
    if fit not in _FIT_CODES:
        raise ValueError(f"Expected `fit` to be one of {tuple(_FIT_CODES)}, got {fit!r}.")
    image = _check_image(image)
    background, noise = estimate_background(image)
    if threshold_dn is None:
        threshold_dn = background + THRESHOLD_SIGMAS * noise
    elif not np.isfinite(threshold_dn):
        raise ValueError(f"Expected `threshold_dn` to be a finite number of DN, got {threshold_dn!r}.")
    level = int(math.floor(threshold_dn))
    if level >= SATURATED_DN:
        return Blobs.empty()
    labels, stack = _scratch(image.shape)
    try:
        rows, pairs, n_visited = _regions(image, max(level, -1), background, int(min_area_px), int(max_area_px),
                                          float(max_elongation), _FIT_CODES[fit], labels, stack)
    except BaseException:
        labels[:] = 0
        raise
    try:
        # two markers whose blobs touch: split them into two fitted blobs where that fits
        split = (_deblend_pairs(image, labels, pairs[:, _LABEL].astype(np.int32), *pairs[:, _CU:].T,
                                background, noise) if len(pairs) else None)
    finally:
        _clear(labels, stack, n_visited)
    blobs = Blobs(rows[:, _U:_V + 1].copy(), rows[:, _SIZE].copy(), rows[:, _PEAK].copy(), rows[:, _FLUX].copy(),
                  rows[:, _AREA].astype(np.int64), rows[:, _ELONGATION].copy(), rows[:, _FITTED] > 0,
                  rows[:, _SATURATED] > 0)
    if split is not None and len(split):
        blobs = Blobs(*(np.concatenate([getattr(blobs, f.name), getattr(split, f.name)])
                        for f in dataclasses.fields(Blobs)))
    return blobs


MAX_PAIR_ELONGATION = 6.0


def _deblend_pairs(image, labels, label_ids, cu, cv, muu, mvv, muv, flux0, background, noise) -> "Blobs":
    """Fit two pixel-integrated Gaussians (one width) to each elongated region.

    A region elongated because two markers' blobs touch is split into two
    fitted blobs; one that does not fit two blobs well (a streak, a
    reflection) gives nothing.
    """
    out = _split_pairs(image, labels, np.asarray(label_ids, dtype=np.int64), np.asarray(cu, float),
                       np.asarray(cv, float), np.asarray(muu, float), np.asarray(mvv, float),
                       np.asarray(muv, float), np.asarray(flux0, float), float(background), float(noise))
    n = len(out)
    return Blobs(out[:, :2].copy(), out[:, 2].copy(), out[:, 3].copy(), out[:, 4].copy(),
                 out[:, 5].astype(np.int64), np.ones(n), np.ones(n, dtype=bool), np.zeros(n, dtype=bool))


@njit(cache=True, nogil=True)
def _split_pairs(image, labels, label_ids, cu, cv, muu, mvv, muv, flux0, background, noise):
    """`_deblend_pairs`: per region, the start from its second moments (the two
    centres half the excess spread apart along the major axis), the fit, and
    its judgement (both fluxes positive, sigma in (0.3, 6), the centres more
    than 1.5 sigmas apart, a mean squared residual below 4 noise variances).
    Returns rows ``u, v, sigma, peak, flux, area`` (half the region's each)."""
    h, w = image.shape
    out = np.empty((2 * len(label_ids), 6))
    k = 0
    for n in range(len(label_ids)):
        a, b, c = muu[n], mvv[n], muv[n]
        half_tr = 0.5 * (a + b)
        disc = math.sqrt(max(0.25 * (a - b) ** 2 + c * c, 0.0))
        l_small, l_big = half_tr - disc, half_tr + disc
        s0 = math.sqrt(max(l_small - 1.0 / 12.0, 0.09))
        half = math.sqrt(max(l_big - l_small, 0.25))
        if abs(c) > 1e-12:                              # the major axis
            ex, ey = l_big - b, c
        elif a >= b:
            ex, ey = 1.0, 0.0
        else:
            ex, ey = 0.0, 1.0
        norm = math.hypot(ex, ey)
        ex, ey = ex / norm, ey / norm
        r = int(math.ceil(half + 4 * s0)) + 1
        ua, ub = max(int(np.rint(cu[n])) - r, 0), min(int(np.rint(cu[n])) + r + 1, w)
        va, vb = max(int(np.rint(cv[n])) - r, 0), min(int(np.rint(cv[n])) + r + 1, h)
        patch = np.empty((vb - va, ub - ua))
        use = np.zeros((vb - va, ub - ua), dtype=np.bool_)
        area = 0
        for i in range(vb - va):
            for j in range(ub - ua):
                value = image[va + i, ua + j]
                lab = labels[va + i, ua + j]
                patch[i, j] = value
                use[i, j] = (lab == label_ids[n] or lab == 0) and value < SATURATED_DN
                area += lab == label_ids[n]
        p = np.array([cu[n] - ua + half * ex, cv[n] - va + half * ey, cu[n] - ua - half * ex,
                      cv[n] - va - half * ey, s0, flux0[n] / 2, flux0[n] / 2])
        converged, mean_sq = _fit_two(patch, use, p, background)
        u1, v1, u2, v2, s, f1, f2 = p
        chi2 = mean_sq / max(noise, 0.5) ** 2
        if not (converged and f1 > 0 and f2 > 0 and 0.3 < s < 6 and math.hypot(u1 - u2, v1 - v2) > 1.5 * s
                and chi2 < 4.0):
            continue
        for uc, vc, fc in ((u1 + ua, v1 + va, f1), (u2 + ua, v2 + va, f2)):
            if -0.5 <= uc <= w - 0.5 and -0.5 <= vc <= h - 0.5:
                out[k, 0], out[k, 1], out[k, 2] = uc, vc, s
                out[k, 3], out[k, 4], out[k, 5] = fc / (2 * math.pi * s * s), fc, area // 2
                k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def _fit_two(y, use, p, background):
    """Levenberg-Marquardt fit of two pixel-integrated Gaussians of one sigma on a
    known background, in place on ``p = [u1, v1, u2, v2, sigma, f1, f2]`` (window
    coordinates). Returns whether it converged and the mean squared residual."""
    nv, nu = y.shape
    e = np.empty((4, max(nu, nv)))
    de = np.empty((4, max(nu, nv)))
    se = np.empty((4, max(nu, nv)))
    jac = np.empty(7)
    trial = np.empty(7)
    lam = 1e-3
    n_used = 0
    for i in range(nv):
        for j in range(nu):
            n_used += use[i, j]
    if n_used < 8:
        return False, np.inf
    cost = _two_cost(y, use, p, background, e, de, se)
    converged = False
    for _ in range(60):
        jtj = np.zeros((7, 7))
        jtr = np.zeros(7)
        _two_terms(p, nu, nv, e, de, se)
        f1, f2 = p[5], p[6]
        for i in range(nv):
            for j in range(nu):
                if not use[i, j]:
                    continue
                g1, g2 = e[1, i] * e[0, j], e[3, i] * e[2, j]
                r = y[i, j] - (background + f1 * g1 + f2 * g2)
                jac[0] = f1 * e[1, i] * de[0, j]
                jac[1] = f1 * de[1, i] * e[0, j]
                jac[2] = f2 * e[3, i] * de[2, j]
                jac[3] = f2 * de[3, i] * e[2, j]
                jac[4] = (f1 * (se[1, i] * e[0, j] + e[1, i] * se[0, j])
                          + f2 * (se[3, i] * e[2, j] + e[3, i] * se[2, j]))
                jac[5] = g1
                jac[6] = g2
                _accumulate(jtj, jtr, jac, r)
        step, solved = _damped_step(jtj, jtr, lam)
        better = False
        if solved:
            for a in range(7):
                trial[a] = p[a] + step[a]
            trial[4] = min(max(trial[4], 0.2), 10.0)
            t_cost = _two_cost(y, use, trial, background, e, de, se)
            better = t_cost <= cost and math.isfinite(t_cost)
        if better:
            p[:] = trial
            small = cost - t_cost <= 1e-10 * cost
            cost = t_cost
            lam *= 0.3
            if small or max(abs(step[0]), abs(step[1]), abs(step[2]), abs(step[3])) < 1e-4:
                converged = True
                break
        else:
            lam *= 10.0
            if lam >= 1e8:
                converged = True            # no step lowers the cost: at the minimum
                break
    return converged, cost / n_used


@njit(cache=True, nogil=True)
def _two_terms(p, nu, nv, e, de, se):
    """Rows of ``e, de, se``: Ex and Ey of the first blob, then of the second."""
    _edge_terms(p[0], p[4], nu, e[0], de[0], se[0])
    _edge_terms(p[1], p[4], nv, e[1], de[1], se[1])
    _edge_terms(p[2], p[4], nu, e[2], de[2], se[2])
    _edge_terms(p[3], p[4], nv, e[3], de[3], se[3])


@njit(cache=True, nogil=True)
def _two_cost(y, use, p, background, e, de, se) -> float:
    nv, nu = y.shape
    _two_terms(p, nu, nv, e, de, se)
    total = 0.0
    for i in range(nv):
        for j in range(nu):
            if use[i, j]:
                r = y[i, j] - (background + p[5] * e[1, i] * e[0, j] + p[6] * e[3, i] * e[2, j])
                total += r * r
    return total
