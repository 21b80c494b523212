"""Bright blobs in a mono8 frame -> sub-pixel marker centroids.

The pipeline, per frame:

1. Background map and noise from a subsample of the frame (every 4th row and
   column): the median of each 64 x 64 tile (from its histogram, values
   spread uniformly over each DN bin, so the 8-bit rounding does not quantise
   the estimate), interpolated bilinearly between the tiles' centres, and the
   noise as the median over the tiles of their interquartile range. The same
   pass over the frame takes the maximum of each row's 64-pixel segments.
   A local map, not one level: a background that varies over the frame
   (vignetting, a lamp's glow, 5-40 DN) would flood a global threshold.
2. Regions: pixels above ``background + 5.5 noise`` (the map's value at the
   centre of their 8 x 8 block; or ``threshold_dn``), 8-connected, found by a
   flood fill from each such pixel that gathers the region's pixel count and
   background-subtracted intensity moments (segments whose maximum is not
   above their lowest threshold are skipped, the others searched eight pixels
   at a time). Sensor defects are taken out as the fill meets them: a pixel
   brighter than light through the optics allows (more than 3.2 times its
   two neighbours' excess along its row or its column, plus a margin; see
   `_is_spike`), and two adjacent pixels far brighter than the ring around
   them, are hot or stuck pixels, whether alone or beside a blob. The labels
   stay in a per-thread scratch image for the estimates and are cleared pixel
   by pixel afterwards.
3. Rejection by area (``[min_area_px, max_area_px]``) and shape. A region
   whose intensity second moments have an elongation ``sqrt(l1 / l2)`` above
   ``max_elongation`` is one marker's motion blur or two markers' touching
   blobs: along its major axis a streak's projected intensity is flat in its
   middle and symmetric, two blobs dip between their centres (or are skewed,
   when unequal). A streak is one blob, centred at its middle (the
   mid-exposure position); two blobs are split (below); other elongated
   shapes are rejected.
4. Estimation: a square window around each blob and either

   - a least-squares fit of a pixel-integrated 2D Gaussian

         I(i, j) = b + f * Ex(j) * Ey(i),
         Ex(j) = Phi((j + 1/2 - u) / s) - Phi((j - 1/2 - u) / s)

     (centre ``u, v``, sigma ``s``, flux ``f``, background ``b``; amplitude
     ``f / (2 pi s**2)``) for round blobs: Gaussian blobs, the blurred disks
     of markers (a symmetric model for a symmetric image: its centre is the
     disk's) and saturated disks, fitted on their unsaturated wings. Each
     window is fitted by a few Levenberg-Marquardt iterations with analytic
     derivatives; the model being separable, the normal equations come from
     per-axis sums and three projections of the window (less the terms of
     the pixels without weight), not from a sum over pixels of the Jacobian's
     outer products. Saturated pixels (255), pixels outside the image and
     pixels of other regions or defects carry no weight, so blobs cut by the
     border are fitted on their visible part; the map's slope is taken out
     of the window first. A saturated blob starts from the sigma and
     amplitude that put the threshold and the clip at its region's and its
     core's radii and iterates until sigma settles too (with the core masked,
     flux and sigma trade against each other). After the fit, pixels standing
     far above it (hot pixels whose neighbours a blob lights, which the
     defect test cannot tell) are dropped and the window fitted again. A fit
     that fails (diverges, or moves more than a pixel - a saturated blob's:
     a quarter pixel - from the centroid) falls back to the centroid, except
     for a region touching the border, which is dropped;
   - a windowed centroid for streaks, slightly elongated saturated blobs and
     large saturated ones (see `_windowed_centre`): the background-subtracted
     intensity centroid within a smooth elliptical window that is moved
     until it stops, which is the centre of any image symmetric about its
     centre (a still disk, a uniformly moving one) whatever its profile;
     saturated intensity enters through a transform that is smooth where
     the clip starts, so the clipped edge aliases less.

   Touching pairs are fitted as two Gaussians of one sigma (saturated pixels
   without weight); a split that does not fit keeps the region as one blob
   when it is no more elongated than 2 (two blobs closer than about 3.5
   sigmas), else drops it.

On isolated simulated Gaussian blobs (sigma 0.6-3 px, read noise 1-4 DN) the
fitted centres reach the Cramer-Rao bound of the pixel-integrated Gaussian,
about ``sqrt(2 / pi) * noise / amplitude`` px per axis; the plain centroid of
the thresholded region is 3-20 times worse. On disks drawn by
`mocaptools.imaging` (radius 0.5-8 px, unsaturated to 15 times saturated,
streaks up to 8 px) the mean error over sub-pixel phases and orientations is
below 0.01 px and the systematic error at any phase mostly below 0.05 px
(``benchmarks/detection.py``).

The hot loops (steps 1-4, and the splitting of touching pairs) are compiled
with numba (``cache=True``: the first run after an install compiles them once,
in about a minute; later processes load them) and run as one call per frame.
`detect_centres`, for callers that need only the centres, gives the same
centres without building `Blobs`.

Pixel convention as OpenCV: ``(0, 0)`` is the centre of the top-left pixel,
``u`` the column and ``v`` the row.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import ShapeError

log = logging.getLogger(__name__)

__all__ = ["Blobs", "detect", "detect_centres", "estimate_background", "fit_gaussians"]

SATURATED_DN = 255
THRESHOLD_SIGMAS = 5.5          # threshold = background + THRESHOLD_SIGMAS * noise
MIN_NOISE_DN = 0.5              # floor on the noise estimate (noise-free images)
MAX_HALF_WINDOW_PX = 20         # windows are at most 41 x 41 pixels
WINDOW_SIGMAS = 3.0             # window half-size: this many (moment) sigmas plus a pixel
MIN_FIT_AREA_PX = 3             # "auto": smaller regions keep the centroid
MIN_FIT_PIXELS = 8              # unsaturated pixels a fit needs (5 parameters)
FIT_ITERATIONS = 10
STEP_TOLERANCE_PX = 5e-3        # a fit stops after a centre step below this (what is left is ~ its square)
SIGMA_STEP_TOLERANCE = 1e-2     # ... and, with pixels left out, a sigma step below this fraction of sigma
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
        region otherwise.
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
        Whether a Gaussian fit or, for streaks and large or elongated
        saturated blobs, the windowed centroid gave the centre (else the
        region's centroid did).
    saturated : ndarray, shape (n,), bool
        Whether the region holds a saturated (255) pixel.
    streak : ndarray, shape (n,), bool
        Whether the region is one marker's motion blur (elongated beyond
        ``max_elongation`` but not two blobs); its centre is the mid-exposure
        position.
    """

    uv_px: np.ndarray
    size_px: np.ndarray
    peak_dn: np.ndarray
    flux_dn: np.ndarray
    area_px: np.ndarray
    elongation: np.ndarray
    fitted: np.ndarray
    saturated: np.ndarray
    streak: np.ndarray

    def __len__(self) -> int:
        return len(self.uv_px)

    @classmethod
    def empty(cls) -> "Blobs":
        """No blobs: every array of length 0 with the right trailing shape."""
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z.copy(), z.copy(), np.zeros(0, dtype=np.int64), z.copy(),
                   np.zeros(0, dtype=bool), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool))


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
    """Quantiles of integer data from its histogram, each value spread over [k - 1/2, k + 1/2].

    The cumulative count is interpolated linearly between the upper edges of
    the occupied bins (and -1/2, where it is 0), as ``np.interp`` does on the
    strictly increasing part of the cdf; ``q`` must be increasing.
    """
    out = np.empty(len(q))
    total = 0.0
    for k in range(len(counts)):
        total += counts[k]
    _partial_quantiles(counts, total, q, out)
    return out


_QUARTILES = np.array([0.25, 0.5, 0.75])
BACKGROUND_STEP = 4             # `detect` estimates the background from every 4th row and column


@njit(cache=True, nogil=True)
def _background(image: np.ndarray, step: int, row_max: np.ndarray) -> tuple[float, float]:
    """`estimate_background`; with ``row_max`` of length h, also each row's
    maximum into it, in the same pass over the frame (``row_max`` of length 0:
    only the sampled rows are read)."""
    h, w = image.shape
    counts = np.zeros(256, dtype=np.int64)
    scan = len(row_max) == h
    first = step // 2
    n = 0
    for v in range(h):
        row = image[v]
        if scan:
            top = np.uint8(0)
            for u in range(w):                  # a loop the compiler vectorises
                top = max(top, row[u])
            row_max[v] = top
        if v >= first and (v - first) % step == 0:
            for u in range(first, w, step):
                counts[row[u]] += 1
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
    background, noise = _background(_check_image(image), int(step), np.empty(0, dtype=np.uint8))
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


@njit(cache=True, nogil=True, inline="always")
def _solve(m, x) -> bool:
    """``m x = b`` for a small symmetric positive definite ``m`` by an LDL^T
    factorisation, in place: ``x`` holds ``b`` on entry and the solution on
    return, ``m`` (both triangles filled) is overwritten. False when a pivot
    is not positive."""
    size = len(x)
    for j in range(size):
        d = m[j, j]
        for k in range(j):
            d -= m[j, k] * m[j, k] * m[k, k]
        if not d > 1e-300:
            return False
        m[j, j] = d
        for i in range(j + 1, size):
            t = m[i, j]
            for k in range(j):
                t -= m[i, k] * m[j, k] * m[k, k]
            m[i, j] = t / d
    for i in range(size):
        for k in range(i):
            x[i] -= m[i, k] * x[k]
    for i in range(size - 1, -1, -1):
        t = x[i] / m[i, i]
        for k in range(i + 1, size):
            t -= m[k, i] * x[k]
        x[i] = t
    return True


@njit(cache=True, nogil=True, inline="always")
def _accumulate(jtj, jtr, jac, r, sign: float) -> None:
    """Add (``sign`` 1) or take away (-1) one residual's terms to the upper
    triangle of ``J^T J`` and to ``J^T r``."""
    n = len(jac)
    for a in range(n):
        jtr[a] += sign * jac[a] * r
        for b in range(a, n):
            jtj[a, b] += sign * jac[a] * jac[b]


@njit(cache=True, nogil=True, inline="always")
def _damped_step(jtj, jtr, lam: float) -> bool:
    """The Levenberg-Marquardt step from the upper triangle of ``J^T J`` (filled in
    here) with the diagonal raised by ``lam`` times itself, in place: ``jtr``
    becomes the step, ``jtj`` is overwritten; see `_solve`."""
    n = len(jtr)
    for a in range(n):
        for b in range(a):
            jtj[a, b] = jtj[b, a]
        jtj[a, a] += lam * jtj[a, a] + 1e-9
    return _solve(jtj, jtr)


@njit(cache=True, nogil=True)
def _workspace(n: int):
    """Buffers for fits of windows up to (n, n): pixel values and weights (flat),
    the per-axis vectors, the 5-parameter arrays, the ignored pixels' indices."""
    return (np.empty(n * n), np.empty(n * n, dtype=np.bool_), np.empty((16, n)), np.empty((9, 5)),
            np.empty(n * n, dtype=np.int64))


@njit(cache=True, nogil=True, inline="always")
def _window_cost(y, ignored, n_ignored: int, f: float, b: float, ex, ey, yex, sum_y: float, sum_yy: float) -> float:
    """Sum of squared residuals of ``b + f * ey[i] * ex[j]`` over the window's
    fitted pixels, from separable sums over the whole window (``Y ex`` is left
    in ``yex``) less the ignored pixels' terms."""
    n = len(ex)
    sx = sxx = 0.0
    for j in range(n):
        sx += ex[j]
        sxx += ex[j] * ex[j]
    sy = syy = eyp = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += y[i, j] * ex[j]
        yex[i] = acc
        sy += ey[i]
        syy += ey[i] * ey[i]
        eyp += ey[i] * acc
    total = sum_yy - 2.0 * b * sum_y - 2.0 * f * eyp + n * n * b * b + 2.0 * b * f * sy * sx + f * f * syy * sxx
    for k in range(n_ignored):
        i, j = ignored[k] // n, ignored[k] % n
        r = y[i, j] - (b + f * ey[i] * ex[j])
        total -= r * r
    return total


@njit(cache=True, nogil=True, inline="always")
def _axis_sums(e, de, se):
    """One axis's sums of the products of its edge terms ``e`` and their
    derivatives in the centre (``de``) and sigma (``se``), and of each alone."""
    ee = ed = es = dd = ds = ss = e1 = d1 = s1 = 0.0
    for j in range(len(e)):
        ee += e[j] * e[j]
        ed += e[j] * de[j]
        es += e[j] * se[j]
        dd += de[j] * de[j]
        ds += de[j] * se[j]
        ss += se[j] * se[j]
        e1 += e[j]
        d1 += de[j]
        s1 += se[j]
    return ee, ed, es, dd, ds, ss, e1, d1, s1


@njit(cache=True, nogil=True, inline="always")
def _normal_equations(y, ignored, n_ignored: int, p, ex, dex, sex, ey, dey, sey, yex, ydex, ysex,
                      sum_y: float, jtj, jtr, jac) -> None:
    """``J^T J`` (upper triangle) and ``J^T r`` of the window's fitted pixels at ``p``.

    The model is separable, so the sums over the whole window factor into
    per-axis sums and the projections ``Y ex`` (given in ``yex``), ``Y dex``,
    ``Y sex``; the ignored pixels' terms are then taken away one by one.
    """
    n = len(ex)
    f, b = p[3], p[4]
    xx, xd, xs, dd, ds, ss, x1, d1, s1 = _axis_sums(ex, dex, sex)
    yy, yd, ys, ydd, yds, yss, y1, yd1, ys1 = _axis_sums(ey, dey, sey)
    ty0 = ty1 = ty2 = ty3 = 0.0
    for i in range(n):
        q = r = 0.0
        for j in range(n):
            q += y[i, j] * dex[j]
            r += y[i, j] * sex[j]
        ydex[i], ysex[i] = q, r
        ty0 += ey[i] * q
        ty1 += dey[i] * yex[i]
        ty2 += sey[i] * yex[i] + ey[i] * r
        ty3 += ey[i] * yex[i]
    ff = f * f
    jtj[0, 0] = ff * yy * dd
    jtj[0, 1] = ff * yd * xd
    jtj[0, 2] = ff * (ys * xd + yy * ds)
    jtj[0, 3] = f * yy * xd
    jtj[0, 4] = f * y1 * d1
    jtj[1, 1] = ff * ydd * xx
    jtj[1, 2] = ff * (yds * xx + yd * xs)
    jtj[1, 3] = f * yd * xx
    jtj[1, 4] = f * yd1 * x1
    jtj[2, 2] = ff * (yss * xx + 2.0 * ys * xs + yy * ss)
    jtj[2, 3] = f * (ys * xx + yy * xs)
    jtj[2, 4] = f * (ys1 * x1 + y1 * s1)
    jtj[3, 3] = yy * xx
    jtj[3, 4] = y1 * x1
    jtj[4, 4] = n * n
    # J^T r = J^T y - b J^T 1 - f J^T g, with J^T 1 and J^T g the last two columns
    jtr[0] = f * ty0 - b * jtj[0, 4] - f * jtj[0, 3]
    jtr[1] = f * ty1 - b * jtj[1, 4] - f * jtj[1, 3]
    jtr[2] = f * ty2 - b * jtj[2, 4] - f * jtj[2, 3]
    jtr[3] = ty3 - b * jtj[3, 4] - f * jtj[3, 3]
    jtr[4] = sum_y - b * jtj[4, 4] - f * jtj[3, 4]
    for k in range(n_ignored):
        i, j = ignored[k] // n, ignored[k] % n
        g = ey[i] * ex[j]
        jac[0] = f * ey[i] * dex[j]
        jac[1] = f * dey[i] * ex[j]
        jac[2] = f * (sey[i] * ex[j] + ey[i] * sex[j])
        jac[3] = g
        jac[4] = 1.0
        _accumulate(jtj, jtr, jac, y[i, j] - (b + f * g), -1.0)


@njit(cache=True, nogil=True)
def _fit_window(y, wt, p, iterations: int, vectors, small, ignored) -> bool:
    """Levenberg-Marquardt fit of one pixel-integrated Gaussian to an (n, n)
    window, in place on ``p = [u, v, sigma, flux, background]``; see `fit_gaussians`.
    ``vectors`` (16, >= n), ``small`` (>= 8, 5) and ``ignored`` (>= n * n) are
    scratch (`_workspace`)."""
    n = y.shape[0]
    s_lo, s_hi = 0.25, n / 2.0
    ex, dex, sex = vectors[0, :n], vectors[1, :n], vectors[2, :n]          # at p
    ey, dey, sey = vectors[3, :n], vectors[4, :n], vectors[5, :n]
    tx, tdx, tsx = vectors[6, :n], vectors[7, :n], vectors[8, :n]          # at the trial step
    ty, tdy, tsy = vectors[9, :n], vectors[10, :n], vectors[11, :n]
    yex, t_yex, ydex, ysex = vectors[12, :n], vectors[13, :n], vectors[14, :n], vectors[15, :n]
    jtj, jtr, trial, jac = small[:5], small[5], small[6], small[7]
    sum_y = sum_yy = 0.0
    n_ignored = 0
    for i in range(n):
        for j in range(n):
            sum_y += y[i, j]
            sum_yy += y[i, j] * y[i, j]
            if not wt[i, j]:
                ignored[n_ignored] = i * n + j
                n_ignored += 1
    lam = 1e-3
    moved = False
    strict = n_ignored > 0              # (saturated cores: sigma and flux converge slowly, wait for sigma)
    _edge_terms(p[0], p[2], n, ex, dex, sex)
    _edge_terms(p[1], p[2], n, ey, dey, sey)
    cost = _window_cost(y, ignored, n_ignored, p[3], p[4], ex, ey, yex, sum_y, sum_yy)
    for _ in range(iterations):
        _normal_equations(y, ignored, n_ignored, p, ex, dex, sex, ey, dey, sey, yex, ydex, ysex, sum_y,
                          jtj, jtr, jac)
        step = jtr
        better = small_step = False
        if _damped_step(jtj, jtr, lam):
            for k in range(5):
                trial[k] = p[k] + step[k]
            trial[2] = min(max(trial[2], s_lo), s_hi)
            trial[0] = min(max(trial[0], -0.5), n - 0.5)
            trial[1] = min(max(trial[1], -0.5), n - 0.5)
            small_step = (max(abs(step[0]), abs(step[1])) < STEP_TOLERANCE_PX
                          and (not strict or abs(step[2]) < SIGMA_STEP_TOLERANCE * p[2]))
            if moved and small_step:
                p[:] = trial            # converged: a last Gauss-Newton step needs no trial of its cost
                break
            _edge_terms(trial[0], trial[2], n, tx, tdx, tsx)
            _edge_terms(trial[1], trial[2], n, ty, tdy, tsy)
            t_cost = _window_cost(y, ignored, n_ignored, trial[3], trial[4], tx, ty, t_yex, sum_y, sum_yy)
            better = t_cost <= cost and math.isfinite(t_cost)
        if better:
            p[:] = trial
            moved = True
            cost = t_cost
            ex, tx, dex, tdx, sex, tsx = tx, ex, tdx, dex, tsx, sex
            ey, ty, dey, tdy, sey, tsy = ty, ey, tdy, dey, tsy, sey
            yex, t_yex = t_yex, yex
            lam *= 0.3
            if small_step:
                break
        else:
            lam *= 10.0
            if lam >= 1e8:
                break
    for j in range(n):              # the edge terms at (about) the result, for the caller
        vectors[0, j], vectors[3, j] = ex[j], ey[j]
    for k in range(5):
        if not math.isfinite(p[k]):
            return False
    return p[3] > 0 and s_lo < p[2] < s_hi


@njit(cache=True, nogil=True)
def _fit_all(y, wt, p, iterations):
    _, _, vectors, small, ignored = _workspace(y.shape[1])
    ok = np.zeros(len(p), dtype=np.bool_)
    for k in range(len(p)):
        ok[k] = _fit_window(y[k], wt[k], p[k], iterations, vectors, small, ignored)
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
        At most this many iterations; a fit stops after a step that moves its
        centre by less than 5e-3 px (Gauss-Newton converges quadratically: what
        is left is of the order of the step squared). Once a step has lowered
        the cost, such a last step is taken without computing its cost.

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


# the rows of the kernel's table of blobs (one column per blob)
_U, _V, _SIZE, _PEAK, _FLUX, _AREA, _ELONGATION, _FITTED, _SATURATED, _STREAK = range(10)
_N_ROWS = 10
# the columns of the regions' statistics (`_grow`)
(_S_AREA, _S_SW, _S_CU, _S_CV, _S_MUU, _S_MVV, _S_MUV, _S_VMAX, _S_BORDER, _S_UMIN, _S_UMAX, _S_VMIN, _S_VMAXROW,
 _S_NSAT, _S_BG) = range(15)
_N_STATS = 15
# the columns of its statistics of regions to deblend
_LABEL, _CU, _CV, _MUU, _MVV, _MUV, _SW, _BG, _FALLBACK = range(9)
_DEFECT = -1                    # the label of pixels judged sensor defects


# -- the background map --------------------------------------------------------------

TILE_PX = 64                    # the background is the median of 64 x 64 tiles, interpolated
BLOCK_PX = 8                    # thresholds are constant over 8 x 8 blocks (one 8-pixel word of a row)
MIN_TILE_SAMPLES = 16           # tiles with fewer samples take the frame's median


@njit(cache=True, nogil=True)
def _partial_quantiles(counts, total: float, q, out) -> None:
    """:func:`_histogram_quantiles` of ``counts`` holding ``total`` values, into
    ``out``: the scan stops at the last quantile."""
    lo_edge, lo_cdf = -0.5, 0.0
    m = 0
    for k in range(len(counts)):
        if counts[k] == 0:
            continue
        hi_edge, hi_cdf = k + 0.5, lo_cdf + counts[k]
        while m < len(q) and q[m] * total < hi_cdf:
            out[m] = lo_edge + (q[m] * total - lo_cdf) * (hi_edge - lo_edge) / (hi_cdf - lo_cdf)
            m += 1
        if m == len(q):
            return
        lo_edge, lo_cdf = hi_edge, hi_cdf
    for k in range(m, len(q)):
        out[k] = lo_edge


@njit(cache=True, nogil=True)
def _tile_centres(n: int, size: int) -> np.ndarray:
    """Centres of the tiles of ``size`` pixels along an axis of ``n`` pixels (the last one cut)."""
    k = (n + TILE_PX - 1) // TILE_PX
    out = np.empty(k)
    for t in range(k):
        out[t] = 0.5 * (t * TILE_PX + min((t + 1) * TILE_PX, n) - 1)
    return out


@njit(cache=True, nogil=True, inline="always")
def _interp_index(centres, x: float):
    """The tile ``t`` and weight ``f`` such that ``x`` lies between the centres
    ``t`` and ``t + 1`` (clamped at the ends): value = (1 - f) a[t] + f a[t + 1]."""
    k = len(centres)
    if k == 1 or x <= centres[0]:
        return 0, 0.0
    if x >= centres[k - 1]:
        return k - 2, 1.0
    t = min(int((x - centres[0]) / TILE_PX), k - 2)
    while t < k - 2 and x > centres[t + 1]:
        t += 1
    return t, (x - centres[t]) / (centres[t + 1] - centres[t])


@njit(cache=True, nogil=True)
def _background_at(tiles, cx, cy, u: float, v: float) -> float:
    """The background map (bilinear between the tiles' medians) at ``(u, v)``."""
    if tiles.shape[1] == 1:
        tu, fu = 0, 0.0
    else:
        tu, fu = _interp_index(cx, u)
    if tiles.shape[0] == 1:
        tv, fv = 0, 0.0
    else:
        tv, fv = _interp_index(cy, v)
    u1 = min(tu + 1, tiles.shape[1] - 1)
    v1 = min(tv + 1, tiles.shape[0] - 1)
    top = (1.0 - fu) * tiles[tv, tu] + fu * tiles[tv, u1]
    bottom = (1.0 - fu) * tiles[v1, tu] + fu * tiles[v1, u1]
    return (1.0 - fv) * top + fv * bottom


@njit(cache=True, nogil=True, inline="always")
def _samples(start: int, stop: int, first: int, step: int) -> int:
    """How many of ``first, first + step, ...`` lie in ``[start, stop)``."""
    if stop <= first:
        return 0
    lo = max(start, first)
    return (stop - 1 - first) // step - (lo - 1 - first) // step if lo > first else (stop - 1 - first) // step + 1


@njit(cache=True, nogil=True)
def _background_map(image, step: int, row_max, hist):
    """The frame's background map and noise, and the maxima of its rows' segments of
    TILE_PX pixels (``row_max`` (h, n_segments)), in one pass over the frame.

    Every ``step``-th pixel of every ``step``-th row goes into the histogram of
    its tile (``hist`` (n_tiles, 256), zero on entry and on return). Returns
    the tiles' medians (ty, tx) and the noise: the median over the tiles of
    their interquartile range / 1.349, at least MIN_NOISE_DN. Tiles with fewer
    than MIN_TILE_SAMPLES samples take the median of the others' medians (all
    of them, if none has enough: the frame's pixels, every one).
    """
    h, w = image.shape
    ty, tx = (h + TILE_PX - 1) // TILE_PX, (w + TILE_PX - 1) // TILE_PX
    first = step // 2
    for v in range(h):
        row = image[v]
        for t in range(tx):
            top = np.uint8(0)
            for u in range(t * TILE_PX, min((t + 1) * TILE_PX, w)):     # a loop the compiler vectorises
                top = max(top, row[u])
            row_max[v, t] = top
        if v >= first and (v - first) % step == 0:
            tile_row = hist[(v // TILE_PX) * tx:]
            for u in range(first, w, step):
                tile_row[u // TILE_PX, row[u]] += 1
    tiles = np.empty((ty, tx))
    spreads = np.empty(ty * tx)
    medians = np.empty(ty * tx)
    sparse = np.zeros(ty * tx, dtype=np.bool_)
    n_good = 0
    tq = np.empty(3)
    for t in range(ty * tx):
        i, j = t // tx, t % tx
        total = (_samples(i * TILE_PX, min((i + 1) * TILE_PX, h), first, step)
                 * _samples(j * TILE_PX, min((j + 1) * TILE_PX, w), first, step))
        if total < MIN_TILE_SAMPLES:
            sparse[t] = True
            continue
        _partial_quantiles(hist[t], float(total), _QUARTILES, tq)
        tiles[i, j] = tq[1]
        medians[n_good] = tq[1]
        spreads[n_good] = tq[2] - tq[0]
        n_good += 1
    hist[:ty * tx] = 0
    if n_good == 0:                         # a tiny frame: all of its pixels
        counts = np.zeros(256, dtype=np.int64)
        for v in range(h):
            for u in range(w):
                counts[image[v, u]] += 1
        q = _histogram_quantiles(counts, _QUARTILES)
        tiles[:] = q[1]
        return tiles, max((q[2] - q[0]) / 1.349, MIN_NOISE_DN)
    if n_good < ty * tx:
        fill = np.median(medians[:n_good])
        for t in range(ty * tx):
            if sparse[t]:
                tiles[t // tx, t % tx] = fill
    return tiles, max(np.median(spreads[:n_good]) / 1.349, MIN_NOISE_DN)


@njit(cache=True, nogil=True)
def _block_levels(tiles, h: int, w: int, offset: float, fixed: float):
    """Per 8 x 8 block the threshold level (pixels above it count):
    ``floor(background + offset)``, the background map at the block's centre,
    or ``floor(fixed)`` when ``fixed`` is not NaN; the lowest level of each
    band of 8 rows over each segment of TILE_PX columns (by, n_segments); the
    tiles' centres along u and v."""
    cx, cy = _tile_centres(w, TILE_PX), _tile_centres(h, TILE_PX)
    by, bx = (h + BLOCK_PX - 1) // BLOCK_PX, (w + BLOCK_PX - 1) // BLOCK_PX
    per_segment = TILE_PX // BLOCK_PX
    levels = np.empty((by, bx), dtype=np.int32)
    band_min = np.full((by, (bx + per_segment - 1) // per_segment), 1 << 30, dtype=np.int32)
    if not math.isnan(fixed):
        level = min(int(math.floor(max(fixed, -1.0))), SATURATED_DN)
        levels[:] = level
        band_min[:] = level
        return levels, band_min, cx, cy
    nx, ny = tiles.shape[1], tiles.shape[0]
    line = np.empty(nx)
    for i in range(by):
        v = min(i * BLOCK_PX + 0.5 * (BLOCK_PX - 1), h - 1.0)
        if ny == 1:
            t0, fv = 0, 0.0
        else:
            t0, fv = _interp_index(cy, v)
        t1 = min(t0 + 1, ny - 1)
        for t in range(nx):                 # the map along this band: linear between the tiles' centres
            line[t] = (1.0 - fv) * tiles[t0, t] + fv * tiles[t1, t] + offset
        t = 0
        for j in range(bx):
            u = min(j * BLOCK_PX + 0.5 * (BLOCK_PX - 1), w - 1.0)
            if nx == 1 or u <= cx[0]:
                value = line[0]
            elif u >= cx[nx - 1]:
                value = line[nx - 1]
            else:
                while u > cx[t + 1]:
                    t += 1
                value = line[t] + (u - cx[t]) * (line[t + 1] - line[t]) / (cx[t + 1] - cx[t])
            level = int(math.floor(value)) if value > -1.0 else -1
            level = min(level, SATURATED_DN)
            levels[i, j] = level
            band_min[i, j // per_segment] = min(band_min[i, j // per_segment], level)
    return levels, band_min, cx, cy


# -- regions ----------------------------------------------------------------------------

_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_HIGH1 = np.uint64(0x8080808080808080)
_BYTES = np.uint64(0x0101010101010101)


@njit(cache=True, nogil=True, inline="always")
def _next_seed(image, labels, words, levels, v: int, u: int, stop: int) -> int:
    """The first column in ``[u, stop)`` of a pixel of row ``v`` above its
    block's level not yet in a region (``stop`` if none).

    ``words`` is the image as 8-pixel words (``w // 8`` a row, or none), each
    one block wide, which are skipped eight pixels at a time while no byte is
    above the block's level (for 0 <= level < 128: a byte ``b`` is above it iff
    ``b`` has its high bit or ``(b & 0x7f) + (0x7f - level)`` has).
    """
    n_words = words.shape[1]
    band = levels[v >> 3]
    while u < stop:
        k = u >> 3
        level = band[k]
        if u & 7 == 0 and k < n_words and 0 <= level < 128:
            x = words[v, k]
            add = np.uint64(0x7F - level) * _BYTES
            if (((x & _LOW7) + add) | x) & _HIGH1 == 0:
                u += 8
                continue
        if image[v, u] > level and labels[v, u] == 0:
            return u
        u += 1
    return stop


SPIKE_RATIO = 3.2               # a pixel brighter than this times its 2 neighbours' excess along a row or column ...
SPIKE_SIGMAS = 6.0              # ... plus this many noise sigmas is a defect, not light through the optics
DEFECT_PAIR_RATIO = 3.5         # two pixels brighter than this times their ring's excess: defects


@njit(cache=True, nogil=True, inline="always")
def _excess(image, v: int, u: int, background: float) -> float:
    h, w = image.shape
    if v < 0 or v >= h or u < 0 or u >= w:
        return 0.0
    return max(float(image[v, u]) - background, 0.0)


@njit(cache=True, nogil=True, inline="always")
def _is_spike(image, v: int, u: int, background: float, noise: float) -> bool:
    """Whether pixel ``(v, u)`` is brighter than any image through the optics allows.

    Through a Gaussian PSF the pixels of a point source factor into a row and
    a column profile, and along either a pixel holds at most 2.76 times the
    light of its two neighbours for a PSF sigma of 0.45 px (2.0 for 0.5 px,
    1.5 for 0.6 px; the worst case is a source at the pixel's centre, and a
    disk, a streak or any other light through the optics is a sum of such
    sources, so no worse). A pixel above SPIKE_RATIO times the excess of its
    two neighbours along its row or along its column (plus a margin for the
    noise) is a hot or stuck pixel, even when it sits beside a blob that
    lights its other neighbours.
    """
    e = float(image[v, u]) - background
    if e <= SPIKE_SIGMAS * noise:
        return False
    along_column = _excess(image, v - 1, u, background) + _excess(image, v + 1, u, background)
    along_row = _excess(image, v, u - 1, background) + _excess(image, v, u + 1, background)
    return e > SPIKE_RATIO * min(along_column, along_row) + SPIKE_SIGMAS * noise


@njit(cache=True, nogil=True)
def _is_defect_pair(image, pixels, background: float, noise: float) -> bool:
    """Whether a 2-pixel region ``pixels`` (two stack entries) holds two adjacent
    defects: their excess above DEFECT_PAIR_RATIO times that of the pixels
    around them (a source through the optics lights its surroundings)."""
    v1, u1 = pixels[0] >> 32, pixels[0] & 0xFFFFFFFF
    v2, u2 = pixels[1] >> 32, pixels[1] & 0xFFFFFFFF
    inner = _excess(image, v1, u1, background) + _excess(image, v2, u2, background)
    ring = 0.0
    n_ring = 0
    for v in range(min(v1, v2) - 1, max(v1, v2) + 2):
        for u in range(min(u1, u2) - 1, max(u1, u2) + 2):
            if (v == v1 and u == u1) or (v == v2 and u == u2):
                continue
            ring += _excess(image, v, u, background)
            n_ring += 1
    return inner > DEFECT_PAIR_RATIO * ring + SPIKE_SIGMAS * noise * math.sqrt(2.0 + n_ring)


@njit(cache=True, nogil=True, inline="always")
def _grow(image, levels, background: float, noise: float, labels, stack, top: int, v0: int, u0: int, label: int,
          row) -> int:
    """Flood-fill the region of pixels above their blocks' levels from its seed
    ``(v0, u0)``: label it, push its pixels onto ``stack`` from ``top``, take
    away its sensor defects (labelled _DEFECT, see `_is_spike`), and put its
    statistics into ``row`` (the _S_* columns: the centroid and second moments
    background-subtracted and intensity-weighted, the bounding box, the count
    of saturated pixels). The stack holds pixels as ``v << 32 | u``. Returns
    the new top of the stack."""
    h, w = image.shape
    labels[v0, u0] = label
    start = head = top
    stack[top] = (v0 << 32) | u0
    top += 1
    while head < top:
        q = stack[head]
        head += 1
        pv, pu = q >> 32, q & 0xFFFFFFFF
        for nv in range(max(pv - 1, 0), min(pv + 2, h)):
            for nu in range(max(pu - 1, 0), min(pu + 2, w)):
                if image[nv, nu] > levels[nv >> 3, nu >> 3] and labels[nv, nu] == 0:
                    labels[nv, nu] = label
                    stack[top] = (nv << 32) | nu
                    top += 1
    area = 0
    sw = swu = swv = swuu = swvv = swuv = vmax = 0.0
    n_border = n_sat = 0
    umin, umax, vmin, vmax_row = w, -1, h, -1
    for k in range(start, top):
        q = stack[k]
        pv, pu = q >> 32, q & 0xFFFFFFFF
        val = float(image[pv, pu])
        if _is_spike(image, pv, pu, background, noise):
            labels[pv, pu] = _DEFECT
            continue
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
        n_sat += val >= SATURATED_DN
        umin, umax = min(umin, pu), max(umax, pu)
        vmin, vmax_row = min(vmin, pv), max(vmax_row, pv)
        if pu == 0 or pu == w - 1 or pv == 0 or pv == h - 1:
            n_border += 1
    if area == 2 and top - start == 2 and _is_defect_pair(image, stack[start:top], background, noise):
        area = 0
    row[_S_AREA], row[_S_SW], row[_S_VMAX], row[_S_BORDER] = area, sw, vmax, n_border
    row[_S_UMIN], row[_S_UMAX], row[_S_VMIN], row[_S_VMAXROW] = umin, umax, vmin, vmax_row
    row[_S_NSAT], row[_S_BG] = n_sat, background
    if sw > 0:
        cu, cv = swu / sw, swv / sw
        row[_S_CU], row[_S_CV] = u0 + cu, v0 + cv
        row[_S_MUU] = swuu / sw - cu * cu + 1.0 / 12.0
        row[_S_MVV] = swvv / sw - cv * cv + 1.0 / 12.0
        row[_S_MUV] = swuv / sw - cu * cv
    return top


DIP_KERNEL_PX = 1.25            # half-width of the triangular bins of the profile along a region's axis


@njit(cache=True, nogil=True, inline="always")
def _major_axis(muu: float, mvv: float, muv: float, l_big: float) -> tuple[float, float]:
    """The unit direction of the major axis of second moments ``muu, mvv, muv`` whose
    larger eigenvalue is ``l_big``."""
    if abs(muv) > 1e-12:
        ex, ey = l_big - mvv, muv
    elif muu >= mvv:
        ex, ey = 1.0, 0.0
    else:
        ex, ey = 0.0, 1.0
    norm = math.hypot(ex, ey)
    return ex / norm, ey / norm


@njit(cache=True, nogil=True)
def _axis_shape(image, labels, label: int, stack, start: int, stop: int, cu: float, cv: float, ex: float, ey: float,
                offset: float, background: float):
    """Skewness of the region's background-subtracted intensity along the
    direction ``(ex, ey)`` (unit) through ``(cu, cv)``, and its dip: the
    projection of the intensity onto that axis at the centre over its mean at
    ``+-offset`` (triangular bins DIP_KERNEL_PX wide on each side, which sum
    pixel centres at any orientation evenly)."""
    m2 = m3 = sw = 0.0
    p_mid = p_side = 0.0
    for k in range(start, stop):
        q = stack[k]
        pv, pu = q >> 32, q & 0xFFFFFFFF
        if labels[pv, pu] != label:
            continue
        wt = max(float(image[pv, pu]) - background, 0.0)
        t = (pu - cu) * ex + (pv - cv) * ey
        t2 = t * t
        sw += wt
        m2 += wt * t2
        m3 += wt * t2 * t
        p_mid += wt * max(1.0 - abs(t) / DIP_KERNEL_PX, 0.0)
        p_side += wt * (max(1.0 - abs(t - offset) / DIP_KERNEL_PX, 0.0)
                        + max(1.0 - abs(t + offset) / DIP_KERNEL_PX, 0.0))
    if sw <= 0 or m2 <= 0 or p_side <= 0:
        return 0.0, 1.0
    m2, m3 = m2 / sw, m3 / sw
    return m3 / m2 ** 1.5, p_mid / (0.5 * p_side)


PAIR_SKEWNESS = 0.5             # an elongated region more skewed than this along its axis is two blobs
PAIR_DIP = 0.93                 # ... and one whose profile dips below this at its centre


@njit(cache=True, nogil=True, inline="always")
def _looks_like_pair(skewness: float, dip: float, elongation: float) -> bool:
    """Whether an elongated region is two blobs rather than one marker's motion blur.

    Along the major axis a streak's projected intensity is flat in its middle
    (``dip`` ~1 at the centre against half the excess spread out,
    ``sqrt(l1 - l2)``) and symmetric; two blobs dip between their centres
    (equal Gaussians ``x`` excess variances apart: ``2 exp(-x / 2) / (1 +
    exp(-2 x))``, 0.27 at 4 sigmas; saturated disks, which merge sooner, ~0.6-0.85)
    or are skewed when unequal. Beyond ``x = 4`` a pair would be split by the
    threshold, so the cut falls with ``x`` there, for faint streaks broken
    by noise.
    """
    x = elongation * elongation - 1.0
    cut = PAIR_DIP if x <= 4.0 else max(PAIR_DIP - 0.15 * (x - 4.0), 0.35)
    return dip < cut or abs(skewness) > PAIR_SKEWNESS


MAX_STREAK_ELONGATION = 12.0    # streaks longer than this many blob widths are rejected
PAIR_FALLBACK_ELONGATION = 2.0  # a pair that cannot be split but is no more elongated than this is one blob
WIN_SIGMAS = 4.0                # the window of a windowed centroid reaches this many (moment) sigmas
WIN_ITERATIONS = 12
WIN_TOLERANCE_PX = 1e-3
SATURATED_FIT_ITERATIONS = 12
SATURATED_MARGIN_PX = 2.0       # a saturated blob's window: its region plus this on every side
ROUND_SATURATED = 1.03          # saturated blobs rounder than this are fitted, the others get a windowed centroid
LARGE_SATURATED_PX = 30         # blobs with this many saturated pixels get a windowed centroid (a fit costs more)
SATURATED_FIT_AGREEMENT_PX = 0.25   # a saturated blob's fit this far from its centroid is not trusted
ROUND_UNSATURATED = 1.6         # unsaturated blobs rounder than this are fitted


@njit(cache=True, nogil=True)
def _windowed_centre(image, labels, label: int, cu: float, cv: float, muu: float, mvv: float, muv: float,
                     tiles, cx, cy, saturated: bool, out) -> bool:
    """The centre of a streak or a large blob: the intensity centroid within a
    smooth elliptical window that follows it.

    The window ``(1 - q / K**2)**2`` for ``q < K**2``, ``q`` the squared
    Mahalanobis distance from the current centre under the region's second
    moments, ``K`` = WIN_SIGMAS, is moved to the centroid of the
    background-subtracted intensity it weights until it stops. For an image
    symmetric about its centre (a still or a uniformly moving marker) that
    centre is the fixed point whatever the profile, and the smooth window
    keeps the pixel sampling's share small. The background is the map's plane
    at the start. Saturated pixels clip the profile; their intensity ``g``
    enters as ``S (1 - (1 - g / S)**2)`` (``S`` the clip level above the
    background), which is smooth where the clip starts, so the clipped edge
    aliases less. Pixels of other regions and defects carry no weight. False
    when the window leaves the image or holds no light.
    """
    h, w = image.shape
    det = muu * mvv - muv * muv
    if not det > 0:
        return False
    k2 = WIN_SIGMAS * WIN_SIGMAS
    iuu, ivv, iuv = mvv / det / k2, muu / det / k2, -muv / det / k2
    hu, hv = WIN_SIGMAS * math.sqrt(muu), WIN_SIGMAS * math.sqrt(mvv)
    b0 = _background_at(tiles, cx, cy, cu, cv)
    gu = 0.5 * (_background_at(tiles, cx, cy, cu + 1.0, cv) - _background_at(tiles, cx, cy, cu - 1.0, cv))
    gv = 0.5 * (_background_at(tiles, cx, cy, cu, cv + 1.0) - _background_at(tiles, cx, cy, cu, cv - 1.0))
    bu, bv = cu, cv
    clip = SATURATED_DN - b0
    u, v = cu, cv
    for _ in range(WIN_ITERATIONS):
        j0, j1 = int(math.floor(u - hu)), int(math.ceil(u + hu))
        i0, i1 = int(math.floor(v - hv)), int(math.ceil(v + hv))
        if j0 < 0 or i0 < 0 or j1 >= w or i1 >= h:
            return False
        s = su = sv = 0.0
        for i in range(i0, i1 + 1):
            dv = i - v
            row = image[i]
            lab_row = labels[i]
            base = b0 + gv * (i - bv) - gu * bu
            for j in range(j0, j1 + 1):
                du = j - u
                q = iuu * du * du + 2.0 * iuv * du * dv + ivv * dv * dv
                if q >= 1.0:
                    continue
                lab = lab_row[j]
                if lab != 0 and lab != label:
                    continue
                wq = 1.0 - q
                wq *= wq
                g = float(row[j]) - (base + gu * j)
                if saturated:
                    t = 1.0 - min(g / clip, 1.0)
                    g = clip * (1.0 - t * t)
                s += wq * g
                su += wq * g * du
                sv += wq * g * dv
        if not s > 0:
            return False
        step_u, step_v = su / s, sv / s
        u += step_u
        v += step_v
        if max(abs(step_u), abs(step_v)) < WIN_TOLERANCE_PX:
            break
    if not (math.isfinite(u) and math.isfinite(v) and math.hypot(u - cu, v - cv) < 2.0):
        return False
    out[_U], out[_V] = u, v
    return True


@njit(cache=True, nogil=True)
def _regions(image, row_max, levels, band_min, tiles, cx, cy, noise: float, min_area: int, max_area: int,
             max_elongation: float, fit_mode: int, labels, stack):
    """Steps 2-4 of the module docstring for one frame.

    Labels the 8-connected regions of pixels above their blocks' ``levels``
    into ``labels`` (zero on entry; the caller clears the pixels listed in
    ``stack[:n_visited]`` afterwards) by flood fill, visiting only the
    segments of rows whose maximum (``row_max``, (h, n_segments)) is above
    their lowest level (``band_min``).
    Returns the accepted blobs (k, _N_ROWS), the elongated regions to try to
    split (c, 8) and ``n_visited``.
    """
    h, w = image.shape
    # the rows as 8-pixel words, to skip dark stretches quickly (none: pixel by pixel)
    words = image.view(np.uint64) if w % 8 == 0 else np.zeros((h, 0), dtype=np.uint64)
    cap = 64
    stats = np.empty((cap, _N_STATS))
    starts = np.empty(cap + 1, dtype=np.int64)
    n_regions = 0
    top = 0
    n_segments = row_max.shape[1]
    for v0 in range(h):
        for segment in range(n_segments):
            if row_max[v0, segment] <= band_min[v0 >> 3, segment]:      # most segments hold no blob
                continue
            stop = min((segment + 1) * TILE_PX, w)
            u0 = _next_seed(image, labels, words, levels, v0, segment * TILE_PX, stop)
            while u0 < stop:
                if n_regions == cap:
                    grown = np.empty((2 * cap, _N_STATS))
                    grown[:cap] = stats
                    grown_starts = np.empty(2 * cap + 1, dtype=np.int64)
                    grown_starts[:cap + 1] = starts[:cap + 1]
                    stats, starts, cap = grown, grown_starts, 2 * cap
                n_regions += 1
                starts[n_regions - 1] = top
                background = _background_at(tiles, cx, cy, float(u0), float(v0))
                top = _grow(image, levels, background, noise, labels, stack, top, v0, u0, n_regions,
                            stats[n_regions - 1])
                u0 = _next_seed(image, labels, words, levels, v0, u0 + 1, stop)
    starts[n_regions] = top

    blobs = np.empty((n_regions, _N_ROWS))
    pairs = np.empty((n_regions, 9))
    n_blobs = n_pairs = 0
    work = _workspace(2 * MAX_HALF_WINDOW_PX + 1)
    for k in range(n_regions):
        area, sw, vmax, n_border = stats[k, _S_AREA], stats[k, _S_SW], stats[k, _S_VMAX], stats[k, _S_BORDER]
        if not (min_area <= area <= max_area and sw > 0):
            continue
        cu, cv, muu, mvv, muv = stats[k, _S_CU], stats[k, _S_CV], stats[k, _S_MUU], stats[k, _S_MVV], stats[k, _S_MUV]
        background = stats[k, _S_BG]
        saturated = stats[k, _S_NSAT] > 0
        half_tr = 0.5 * (muu + mvv)
        disc = math.sqrt(max(0.25 * (muu - mvv) ** 2 + muv * muv, 0.0))
        l1, l2 = half_tr + disc, max(half_tr - disc, 1e-12)
        elongation = math.sqrt(l1 / l2)
        touching = n_border > 0
        streak = False
        # (a region cut by the border looks elongated: up to PAIR_FALLBACK_ELONGATION it is one blob)
        if elongation > max_elongation and not (touching and elongation <= PAIR_FALLBACK_ELONGATION):
            if fit_mode == _NEVER or elongation > MAX_STREAK_ELONGATION:
                continue
            ex, ey = _major_axis(muu, mvv, muv, l1)
            skewness, dip = _axis_shape(image, labels, k + 1, stack, starts[k], starts[k + 1], cu, cv,
                                        ex, ey, math.sqrt(max(l1 - l2, 0.0)), background)
            if _looks_like_pair(skewness, dip, elongation):
                if elongation <= MAX_PAIR_ELONGATION:
                    out = pairs[n_pairs]
                    out[_LABEL], out[_CU], out[_CV], out[_MUU], out[_MVV], out[_MUV], out[_SW] = (
                        k + 1, cu, cv, muu, mvv, muv, sw)
                    out[_BG], out[_FALLBACK] = background, -1.0
                    n_pairs += 1
                    if elongation > PAIR_FALLBACK_ELONGATION:
                        continue
                    out[_FALLBACK] = n_blobs                # one blob if the split fails
                else:
                    continue
            else:
                streak = True
        size0 = math.sqrt(max(0.5 * (l1 + l2) - 1.0 / 12.0, 0.01))
        out = blobs[n_blobs]
        out[_U], out[_V], out[_SIZE], out[_PEAK], out[_FLUX] = cu, cv, size0, vmax - background, sw
        out[_AREA], out[_ELONGATION], out[_FITTED] = area, elongation, 0.0
        out[_SATURATED] = 1.0 if saturated else 0.0
        out[_STREAK] = 1.0 if streak else 0.0
        if fit_mode != _NEVER:
            windowed = (streak or elongation > (ROUND_SATURATED if saturated else ROUND_UNSATURATED)
                        or stats[k, _S_NSAT] >= LARGE_SATURATED_PX)
            if windowed and not touching:
                if _windowed_centre(image, labels, k + 1, cu, cv, muu, mvv, muv, tiles, cx, cy, saturated, out):
                    out[_FITTED] = 1.0
            elif fit_mode == _ALWAYS or area >= MIN_FIT_AREA_PX or touching:
                box = stats[k, _S_UMIN:_S_VMAXROW + 1]
                if _fit_region(image, labels, k + 1, cu, cv, size0, sw, background, noise, saturated, stats[k, _S_NSAT],
                               area, box, tiles, cx, cy, out, work):
                    out[_FITTED] = 1.0
                elif saturated and not touching:        # a fit caught at one end of an elongated plateau
                    if _windowed_centre(image, labels, k + 1, cu, cv, muu, mvv, muv, tiles, cx, cy, True, out):
                        out[_FITTED] = 1.0
        if fit_mode != _NEVER and touching and out[_FITTED] == 0.0:
            if n_pairs > 0 and pairs[n_pairs - 1, _FALLBACK] == n_blobs:
                pairs[n_pairs - 1, _FALLBACK] = -1.0
            continue            # a cut region's centroid is pulled inwards: no centre without a fit
        if -0.5 <= out[_U] <= w - 0.5 and -0.5 <= out[_V] <= h - 0.5:
            n_blobs += 1
        elif n_pairs > 0 and pairs[n_pairs - 1, _FALLBACK] == n_blobs:
            pairs[n_pairs - 1, _FALLBACK] = -1.0
    return blobs[:n_blobs], pairs[:n_pairs], top


@njit(cache=True, nogil=True)
def _fit_region(image, labels, label, cu, cv, size0, flux0, background, noise, saturated, n_sat, area, box,
                tiles, cx, cy, out, work) -> bool:
    """Fit the Gaussian to a window around the region and judge it; the fit
    goes into ``out`` if it is to be trusted.

    The window is ``2 half + 1`` pixels square, ``half = ceil(3 size0 + 1)``
    (a saturated region: half its extent plus SATURATED_MARGIN_PX) clipped to
    [3, MAX_HALF_WINDOW_PX]; its pixels count when inside the image,
    unsaturated and not of another region or a defect, and the background
    map's slope at the centre is taken away from them. A saturated region
    starts from the sigma and amplitude that put the threshold and the clip
    at its region's and its saturated core's radii. Trusted: the fit ended
    well (see `fit_gaussians`), had at least MIN_FIT_PIXELS pixels, and its
    centre lies within a pixel of the region's centroid (a saturated one's:
    within SATURATED_FIT_AGREEMENT_PX, as its centroid is good to a few
    hundredths of a pixel) - or, for a window cut by the image border (where
    the centroid is pulled inwards), within a pixel plus two sigmas. After
    the fit, `_outliers` drops the pixels standing far above it and the
    window is fitted again. ``box`` is the region's (umin, umax, vmin, vmax);
    ``work`` is scratch (`_workspace` for windows of up to 2
    MAX_HALF_WINDOW_PX + 1 pixels).
    """
    values, weights, vectors, small, ignored = work
    h, w = image.shape
    if saturated:
        half = int(math.ceil(0.5 * max(box[1] - box[0], box[3] - box[2]) + SATURATED_MARGIN_PX))
    else:
        half = int(math.ceil(WINDOW_SIGMAS * size0 + 1.0))
    half = min(max(half, 3), MAX_HALF_WINDOW_PX)
    n = 2 * half + 1
    u0, v0 = int(np.rint(cu)) - half, int(np.rint(cv)) - half
    cut = u0 < 0 or v0 < 0 or u0 + n > w or v0 + n > h
    gu = 0.5 * (_background_at(tiles, cx, cy, cu + 1.0, cv) - _background_at(tiles, cx, cy, cu - 1.0, cv))
    gv = 0.5 * (_background_at(tiles, cx, cy, cu, cv + 1.0) - _background_at(tiles, cx, cy, cu, cv - 1.0))
    y = values[:n * n].reshape((n, n))
    wt = weights[:n * n].reshape((n, n))
    n_used = 0
    for i in range(n):
        r = v0 + i
        for j in range(n):
            c = u0 + j
            if r < 0 or r >= h or c < 0 or c >= w:
                y[i, j], wt[i, j] = 0.0, False
                continue
            value = image[r, c]
            lab = labels[r, c]
            y[i, j] = value - (gu * (c - cu) + gv * (r - cv))
            wt[i, j] = value < SATURATED_DN and (lab == 0 or lab == label)
            n_used += wt[i, j]
    p = small[8]
    s0, f0 = min(max(size0, 0.4), half / 2.0), flux0
    if saturated:
        # a Gaussian of amplitude a and sigma s crosses the threshold at r_t and the clip at r_s:
        # r_t**2 - r_s**2 = 2 s**2 ln((255 - b) / (t - b))
        clip = SATURATED_DN - background
        r_t2, r_s2 = area / math.pi, n_sat / math.pi
        ratio = clip / max(THRESHOLD_SIGMAS * noise, 1.0)
        if ratio > 1.0:
            s0 = min(max(math.sqrt(max(r_t2 - r_s2, 0.25) / (2.0 * math.log(ratio))), 0.4), half / 2.0)
            f0 = 2.0 * math.pi * s0 * s0 * clip * math.exp(min(r_s2 / (2.0 * s0 * s0), 20.0))
    p[0], p[1], p[2], p[3], p[4] = cu - u0, cv - v0, s0, f0, background
    iterations = SATURATED_FIT_ITERATIONS if saturated else FIT_ITERATIONS
    if not _fit_window(y, wt, p, iterations, vectors, small, ignored) or n_used < MIN_FIT_PIXELS:
        return False
    fraction = OUTLIER_FRACTION_SATURATED if saturated else OUTLIER_FRACTION
    if _outliers(y, wt, p, vectors[0, :n], vectors[3, :n], labels, label, u0, v0, box, noise, fraction) > 0:
        # a defect the neighbours did not give away stands out of the fit: fit again without it
        p[0], p[1], p[2], p[3], p[4] = cu - u0, cv - v0, s0, f0, background
        if not _fit_window(y, wt, p, iterations, vectors, small, ignored):
            return False
    u, v, s = p[0] + u0, p[1] + v0, p[2]
    if cut:
        limit = 1.0 + 2.0 * s
    else:
        limit = SATURATED_FIT_AGREEMENT_PX if saturated else 1.0
    if not math.hypot(u - cu, v - cv) < limit:
        return False
    out[_U], out[_V], out[_SIZE], out[_FLUX] = u, v, s, p[3]
    out[_PEAK] = p[3] / (2.0 * math.pi * s * s)
    return True


OUTLIER_SIGMAS = 6.0            # a pixel this many noise sigmas ...
OUTLIER_FRACTION = 0.5          # ... plus this fraction of the model above the fitted Gaussian is a defect
OUTLIER_FRACTION_SATURATED = 1.0    # (a saturated blob's Gaussian fits its wings only roughly)


@njit(cache=True, nogil=True)
def _outliers(y, wt, p, ex, ey, labels, label: int, u0: int, v0: int, box, noise: float, fraction: float) -> int:
    """Take away (weight 0) the region's pixels that stand above the fitted
    Gaussian ``p`` (edge terms ``ex``, ``ey``) by more than OUTLIER_SIGMAS noise
    sigmas plus ``fraction`` of the model's light there: hot pixels beside a
    blob, whose neighbours the blob lights so that `_is_spike` cannot tell;
    ``box`` is the region's (umin, umax, vmin, vmax). Returns how many."""
    n = y.shape[0]
    f, b = p[3], p[4]
    margin = OUTLIER_SIGMAS * noise
    count = 0
    for i in range(max(int(box[2]) - v0, 0), min(int(box[3]) - v0 + 1, n)):
        r = v0 + i
        for j in range(max(int(box[0]) - u0, 0), min(int(box[1]) - u0 + 1, n)):
            c = u0 + j
            if not wt[i, j] or labels[r, c] != label:
                continue
            model = f * ey[i] * ex[j]
            if y[i, j] - b - model > margin + fraction * max(model, 0.0):
                wt[i, j] = False
                count += 1
    return count


@njit(cache=True, nogil=True)
def _clear(labels, stack, n: int) -> None:
    for k in range(n):
        q = stack[k]
        labels[q >> 32, q & 0xFFFFFFFF] = 0


_AUTO, _ALWAYS, _NEVER = 0, 1, 2
_FIT_CODES = {"auto": _AUTO, "always": _ALWAYS, "never": _NEVER}
_buffers = threading.local()


def _scratch(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """This thread's label image (all zero between calls), pixel stack and tile
    histograms (all zero between calls)."""
    labels = getattr(_buffers, "labels", None)
    if labels is None or labels.shape != shape:
        labels = _buffers.labels = np.zeros(shape, dtype=np.int32)
        _buffers.stack = np.empty(shape[0] * shape[1], dtype=np.int64)
        n_tiles = ((shape[0] + TILE_PX - 1) // TILE_PX) * ((shape[1] + TILE_PX - 1) // TILE_PX)
        _buffers.hist = np.zeros((n_tiles, 256), dtype=np.uint16)     # at most 256 samples a tile
    return labels, _buffers.stack, _buffers.hist


@njit(cache=True, nogil=True)
def _frame_table(image, threshold_dn: float, min_area: int, max_area: int, max_elongation: float,
                 fit_mode: int, labels, stack, hist):
    """Steps 1-4 and the splitting of touching pairs for one frame, in one call.

    ``threshold_dn`` NaN: the default threshold. Returns the blobs as a table
    (_N_ROWS, k), one column per blob and one row per quantity (``_U ..
    _STREAK``): the regions' blobs, then those split from touching pairs.
    ``labels`` and ``hist`` are zero on entry and on return.
    """
    h, w = image.shape
    row_max = np.empty((h, (w + TILE_PX - 1) // TILE_PX), dtype=np.uint8)
    tiles, noise = _background_map(image, BACKGROUND_STEP, row_max, hist)
    levels, band_min, cx, cy = _block_levels(tiles, h, w, THRESHOLD_SIGMAS * noise, threshold_dn)
    rows, pairs, n_visited = _regions(image, row_max, levels, band_min, tiles, cx, cy, noise, min_area, max_area,
                                      max_elongation, fit_mode, labels, stack)
    if len(pairs) == 0:
        _clear(labels, stack, n_visited)
        return np.ascontiguousarray(rows.T)
    # two markers whose blobs touch: split them into two fitted blobs where that fits
    split, ok = _split_pairs(image, labels, pairs, noise)
    _clear(labels, stack, n_visited)
    keep = np.ones(len(rows), dtype=np.bool_)
    for k in range(len(pairs)):
        if ok[k] and pairs[k, _FALLBACK] >= 0:
            keep[int(pairs[k, _FALLBACK])] = False      # split: not one blob after all
    n = 0
    for k in range(len(rows)):
        n += keep[k]
    table = np.empty((_N_ROWS, n + len(split)))
    m = 0
    for k in range(len(rows)):
        if keep[k]:
            table[:, m] = rows[k]
            m += 1
    for k in range(len(split)):
        table[_U, n + k], table[_V, n + k], table[_SIZE, n + k] = split[k, 0], split[k, 1], split[k, 2]
        table[_PEAK, n + k], table[_FLUX, n + k], table[_AREA, n + k] = split[k, 3], split[k, 4], split[k, 5]
        table[_ELONGATION, n + k], table[_FITTED, n + k], table[_SATURATED, n + k] = 1.0, 1.0, split[k, 6]
        table[_STREAK, n + k] = 0.0
    return table


def _detect_table(image, threshold_dn, min_area_px, max_area_px, max_elongation, fit) -> np.ndarray:
    """`detect` up to its table of blobs (_N_ROWS, k); see `_frame_table`."""
    if fit not in _FIT_CODES:
        raise ValueError(f"Expected `fit` to be one of {tuple(_FIT_CODES)}, got {fit!r}.")
    image = _check_image(image)
    if threshold_dn is None:
        threshold_dn = math.nan
    elif not np.isfinite(threshold_dn):
        raise ValueError(f"Expected `threshold_dn` to be a finite number of DN, got {threshold_dn!r}.")
    labels, stack, hist = _scratch(image.shape)
    try:
        return _frame_table(image, float(threshold_dn), int(min_area_px), int(max_area_px), float(max_elongation),
                            _FIT_CODES[fit], labels, stack, hist)
    except BaseException:
        labels[:] = 0
        hist[:] = 0
        raise


def detect(image: np.ndarray, *, threshold_dn: float | None = None, min_area_px: int = 2,
           max_area_px: int = 1500, max_elongation: float = 1.5, fit: str = "auto") -> Blobs:
    """Sub-pixel centres of the bright blobs in a mono8 frame.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
        The frame; any strides (a non-contiguous view is copied).
    threshold_dn : float, optional
        Pixels brighter than this (absolute DN) form regions. Default: the
        estimated background plus 5.5 times the estimated noise.
    min_area_px, max_area_px : int
        Regions with fewer or more pixels above the threshold (defects taken
        out) are rejected (single noise pixels; large reflections).
    max_elongation : float
        Regions whose intensity second moments have ``sqrt(l1 / l2)`` above
        this are examined: a streak (one marker's motion blur) is one blob at
        its middle, two touching blobs are split into two, other shapes are
        rejected; with ``fit="never"`` they are all rejected. A round blob is
        1; a large value keeps merged blobs as one.
    fit : {"auto", "always", "never"}
        Where to estimate the centre beyond the region's centroid (a
        pixel-integrated Gaussian fit, or the windowed centroid of a streak or a
        large saturated blob; see the module docstring). ``"auto"``: regions of
        at least 3 pixels and regions touching the image border (2-pixel
        regions keep the centroid). ``"always"``: every region. ``"never"``:
        every blob keeps the background-subtracted centroid of its region
        (biased inwards for blobs cut by the border, and biased for saturated
        ones).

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

    See Also
    --------
    detect_centres : the centres alone, for less per call.
    """
    table = _detect_table(image, threshold_dn, min_area_px, max_area_px, max_elongation, fit)
    # the float fields are rows of the table (each contiguous, none overlapping another)
    return Blobs(table[_U:_V + 1].T.copy(), table[_SIZE], table[_PEAK], table[_FLUX], table[_AREA].astype(np.int64),
                 table[_ELONGATION], table[_FITTED] > 0, table[_SATURATED] > 0, table[_STREAK] > 0)


def detect_centres(image: np.ndarray, *, threshold_dn: float | None = None, min_area_px: int = 2,
                   max_area_px: int = 1500, max_elongation: float = 1.5, fit: str = "auto") -> np.ndarray:
    """The blob centres of a mono8 frame: ``detect(image, ...).uv_px``, for less per call.

    Parameters
    ----------
    image, threshold_dn, min_area_px, max_area_px, max_elongation, fit
        As for `detect`.

    Returns
    -------
    uv_px : ndarray, shape (n, 2), float64
        The centres, in the order of `detect` and equal to its ``uv_px``.

    Raises
    ------
    ShapeError
        If ``image`` is not a 2D uint8 array.
    """
    return _detect_table(image, threshold_dn, min_area_px, max_area_px, max_elongation, fit)[_U:_V + 1].T.copy()


MAX_PAIR_ELONGATION = 6.0
PAIR_ITERATIONS = 60
SATURATED_PAIR_ITERATIONS = 150
PAIR_MISFIT = 0.25              # a split's residual may reach this fraction of the peak (plus twice the noise)


@njit(cache=True, nogil=True)
def _split_pairs(image, labels, pairs, noise):
    """Fit two pixel-integrated Gaussians (one width) to each elongated region.

    A region elongated because two markers' blobs touch is split into two
    fitted blobs; one that does not fit two blobs well (a reflection, more
    than two markers) gives nothing. ``pairs`` (c, 8) are the regions'
    statistics, columns ``_LABEL .. _BG``. Per region: the start from its second moments
    (the two centres half the excess spread apart along the major axis), the
    fit, and its judgement (both fluxes positive, sigma in (0.3, 10), the
    centres more than 1.5 sigmas apart, a mean squared residual below 4 noise
    variances plus (PAIR_MISFIT times the peak) squared: two Gaussians
    describe two disks only roughly). Returns rows ``u, v, sigma, peak, flux, area, saturated``
    (half the region's area each).
    """
    h, w = image.shape
    out = np.empty((2 * len(pairs), 7))
    ok = np.zeros(len(pairs), dtype=np.bool_)
    k = 0
    for n in range(len(pairs)):
        label = int(pairs[n, _LABEL])
        background = pairs[n, _BG]
        cu, cv, flux0 = pairs[n, _CU], pairs[n, _CV], pairs[n, _SW]
        a, b, c = pairs[n, _MUU], pairs[n, _MVV], pairs[n, _MUV]
        half_tr = 0.5 * (a + b)
        disc = math.sqrt(max(0.25 * (a - b) ** 2 + c * c, 0.0))
        l_small, l_big = half_tr - disc, half_tr + disc
        s0 = math.sqrt(max(l_small - 1.0 / 12.0, 0.09))
        half = math.sqrt(max(l_big - l_small, 0.25))
        ex, ey = _major_axis(a, b, c, l_big)
        r = int(math.ceil(half + 3 * s0)) + 1
        ua, ub = max(int(np.rint(cu)) - r, 0), min(int(np.rint(cu)) + r + 1, w)
        va, vb = max(int(np.rint(cv)) - r, 0), min(int(np.rint(cv)) + r + 1, h)
        patch = np.empty((vb - va, ub - ua))
        use = np.zeros((vb - va, ub - ua), dtype=np.bool_)
        area = n_sat = 0
        peak = 0.0
        for i in range(vb - va):
            for j in range(ub - ua):
                value = image[va + i, ua + j]
                lab = labels[va + i, ua + j]
                patch[i, j] = value
                use[i, j] = (lab == label or lab == 0) and value < SATURATED_DN
                area += lab == label
                n_sat += lab == label and value >= SATURATED_DN
                if lab == label:
                    peak = max(peak, float(value) - background)
        f0 = flux0 / 2
        clip = SATURATED_DN - background
        ratio = clip / max(THRESHOLD_SIGMAS * noise, 1.0)
        if n_sat > 0 and ratio > 1.0:
            # each blob a Gaussian crossing the threshold and the clip at its half's radii (see `_fit_region`)
            r_t2, r_s2 = 0.5 * area / math.pi, 0.5 * n_sat / math.pi
            s0 = min(max(math.sqrt(max(r_t2 - r_s2, 0.25) / (2.0 * math.log(ratio))), 0.4), 8.0)
            f0 = 2.0 * math.pi * s0 * s0 * clip * math.exp(min(r_s2 / (2.0 * s0 * s0), 20.0))
        p = np.array([cu - ua + half * ex, cv - va + half * ey, cu - ua - half * ex,
                      cv - va - half * ey, s0, f0, f0])
        converged, mean_sq = _fit_two(patch, use, p, background,
                                      SATURATED_PAIR_ITERATIONS if n_sat > 0 else PAIR_ITERATIONS)
        u1, v1, u2, v2, s, f1, f2 = p
        # two Gaussians fit two disks only roughly: the residual may be a tenth of the peak
        allowed = 4.0 * max(noise, 0.5) ** 2 + (PAIR_MISFIT * peak) ** 2
        if not (converged and f1 > 0 and f2 > 0 and 0.3 < s < 10 and math.hypot(u1 - u2, v1 - v2) > 1.5 * s
                and mean_sq < allowed):
            continue
        ok[n] = True
        for uc, vc, fc in ((u1 + ua, v1 + va, f1), (u2 + ua, v2 + va, f2)):
            if -0.5 <= uc <= w - 0.5 and -0.5 <= vc <= h - 0.5:
                out[k, 0], out[k, 1], out[k, 2] = uc, vc, s
                out[k, 3], out[k, 4], out[k, 5] = fc / (2 * math.pi * s * s), fc, area // 2
                out[k, 6] = 1.0 if n_sat > 0 else 0.0
                k += 1
    return out[:k], ok


@njit(cache=True, nogil=True)
def _fit_two(y, use, p, background, iterations):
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
    jtj = np.empty((7, 7))
    jtr = np.empty(7)
    for _ in range(iterations):
        jtj[:] = 0.0
        jtr[:] = 0.0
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
                _accumulate(jtj, jtr, jac, r, 1.0)
        step = jtr
        better = False
        if _damped_step(jtj, jtr, lam):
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
