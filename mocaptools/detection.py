"""Bright blobs in a mono8 frame -> sub-pixel marker centroids.

The pipeline, per frame:

1. Background level and noise from a subsample of the frame (every 4th row and
   column): the median and the interquartile range of its histogram (values
   spread uniformly over each DN bin, so the 8-bit rounding does not quantise
   the estimate). The same pass over the frame takes each row's maximum.
2. Regions: pixels above ``background + 5.5 noise`` (or ``threshold_dn``),
   8-connected, found by a flood fill from each such pixel that gathers the
   region's pixel count and background-subtracted intensity moments as it goes
   (rows whose maximum is not above the threshold are skipped, the others
   searched eight pixels at a time). The labels stay in a per-thread scratch
   image for the fits and are cleared pixel by pixel afterwards.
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
   with analytic derivatives; the model being separable, the normal equations
   come from per-axis sums and three projections of the window (less the terms
   of the pixels without weight), not from a sum over pixels of the Jacobian's
   outer products. Saturated pixels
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
in about twenty seconds; later processes load them) and run as one call per
frame, which makes a 512 x 528 frame with ~18 blobs cost about 0.11 ms with
`detect`. `detect_centres`, for callers that need only the centres, gives the
same centres without building `Blobs` (a few microseconds less).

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
    """Quantiles of integer data from its histogram, each value spread over [k - 1/2, k + 1/2].

    The cumulative count is interpolated linearly between the upper edges of
    the occupied bins (and -1/2, where it is 0), as ``np.interp`` does on the
    strictly increasing part of the cdf; ``q`` must be increasing.
    """
    out = np.empty(len(q))
    total = 0.0
    for k in range(len(counts)):
        total += counts[k]
    lo_edge, lo_cdf = -0.5, 0.0
    m = 0
    for k in range(len(counts)):
        if counts[k] == 0:
            continue
        hi_edge, hi_cdf = k + 0.5, lo_cdf + counts[k]
        while m < len(q) and q[m] * total < hi_cdf:
            out[m] = lo_edge + (q[m] * total - lo_cdf) * (hi_edge - lo_edge) / (hi_cdf - lo_cdf)
            m += 1
        lo_edge, lo_cdf = hi_edge, hi_cdf
    for k in range(m, len(q)):
        out[k] = lo_edge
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
    _edge_terms(p[0], p[2], n, ex, dex, sex)
    _edge_terms(p[1], p[2], n, ey, dey, sey)
    cost = _window_cost(y, ignored, n_ignored, p[3], p[4], ex, ey, yex, sum_y, sum_yy)
    for _ in range(iterations):
        _normal_equations(y, ignored, n_ignored, p, ex, dex, sex, ey, dey, sey, yex, ydex, ysex, sum_y,
                          jtj, jtr, jac)
        step = jtr
        better = False
        if _damped_step(jtj, jtr, lam):
            for k in range(5):
                trial[k] = p[k] + step[k]
            trial[2] = min(max(trial[2], s_lo), s_hi)
            trial[0] = min(max(trial[0], -0.5), n - 0.5)
            trial[1] = min(max(trial[1], -0.5), n - 0.5)
            if moved and max(abs(step[0]), abs(step[1])) < STEP_TOLERANCE_PX:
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


# the columns of the kernel's per-region rows (the rows of `_frame_table`)
_U, _V, _SIZE, _PEAK, _FLUX, _AREA, _ELONGATION, _FITTED, _SATURATED = range(9)
# the columns of its statistics of regions to deblend
_LABEL, _CU, _CV, _MUU, _MVV, _MUV, _SW = range(7)


_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_HIGH1 = np.uint64(0x8080808080808080)
_BYTES = np.uint64(0x0101010101010101)


@njit(cache=True, nogil=True, inline="always")
def _next_seed(image, labels, words, v: int, level: int, u: int) -> int:
    """The first column from ``u`` on of a pixel of row ``v`` above ``level``
    not yet in a region (the width if none).

    ``words`` is the image as 8-pixel words (``w // 8`` a row, or none), which
    are skipped eight pixels at a time while no byte is above ``level`` (for
    0 <= level < 128: a byte ``b`` is above it iff ``b`` has its high bit or
    ``(b & 0x7f) + (0x7f - level)`` has).
    """
    w = image.shape[1]
    add = np.uint64(0x7F - level) * _BYTES
    n_words = words.shape[1] if 0 <= level < 128 else 0
    while u < w:
        k = u >> 3
        if u & 7 == 0 and k < n_words:
            x = words[v, k]
            if (((x & _LOW7) + add) | x) & _HIGH1 == 0:
                u += 8
                continue
        if image[v, u] > level and labels[v, u] == 0:
            return u
        u += 1
    return w


@njit(cache=True, nogil=True, inline="always")
def _grow(image, level: int, background: float, labels, stack, top: int, v0: int, u0: int, label: int, row) -> int:
    """Flood-fill the region of pixels above ``level`` from its seed ``(v0, u0)``:
    label it, push its pixels onto ``stack`` from ``top``, and put its
    statistics into ``row`` (area, sw, cu, cv, muu, mvv, muv, vmax, n_border:
    the centroid and second moments background-subtracted and
    intensity-weighted). The stack holds pixels as ``v << 32 | u``. Returns
    the new top of the stack."""
    h, w = image.shape
    labels[v0, u0] = label
    head = top
    stack[top] = (v0 << 32) | u0
    top += 1
    area = 0
    sw = swu = swv = swuu = swvv = swuv = vmax = 0.0
    n_border = 0
    while head < top:
        q = stack[head]
        head += 1
        pv, pu = q >> 32, q & 0xFFFFFFFF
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
                    stack[top] = (nv << 32) | nu
                    top += 1
    row[0], row[1], row[7], row[8] = area, sw, vmax, n_border
    if sw > 0:
        cu, cv = swu / sw, swv / sw
        row[2], row[3] = u0 + cu, v0 + cv
        row[4] = swuu / sw - cu * cu + 1.0 / 12.0
        row[5] = swvv / sw - cv * cv + 1.0 / 12.0
        row[6] = swuv / sw - cu * cv
    return top


@njit(cache=True, nogil=True)
def _regions(image, row_max, level: int, background: float, min_area: int, max_area: int, max_elongation: float,
             fit_mode: int, labels, stack):
    """Steps 2-4 of the module docstring for one frame.

    Labels the 8-connected regions of pixels above ``level`` into ``labels``
    (zero on entry; the caller clears the pixels listed in ``stack[:n_visited]``
    afterwards) by flood fill, visiting only the rows whose maximum
    (``row_max``, (h,)) is above ``level``. Returns the accepted blobs (k, 9),
    the elongated regions to try to split (c, 7) and ``n_visited``.
    """
    h, w = image.shape
    # the rows as 8-pixel words, to skip dark stretches quickly (none: pixel by pixel)
    words = image.view(np.uint64) if w % 8 == 0 else np.zeros((h, 0), dtype=np.uint64)
    cap = 64
    stats = np.empty((cap, 9))          # area, sw, swu, swv, swuu, swvv, swuv, vmax, n_border
    n_regions = 0
    top = 0
    for v0 in range(h):
        if row_max[v0] <= level:            # most rows hold no blob
            continue
        u0 = _next_seed(image, labels, words, v0, level, 0)
        while u0 < w:
            if n_regions == cap:
                grown = np.empty((2 * cap, 9))
                grown[:cap] = stats
                stats, cap = grown, 2 * cap
            n_regions += 1
            top = _grow(image, level, background, labels, stack, top, v0, u0, n_regions, stats[n_regions - 1])
            u0 = _next_seed(image, labels, words, v0, level, u0 + 1)

    blobs = np.empty((n_regions, 9))
    pairs = np.empty((n_regions, 7))
    n_blobs = n_pairs = 0
    work = _workspace(2 * MAX_HALF_WINDOW_PX + 1)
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
            if _fit_region(image, labels, k + 1, cu, cv, size0, sw, background, out, work):
                out[_FITTED] = 1.0
        if fit_mode != _NEVER and touching and out[_FITTED] == 0.0:
            continue            # a cut region's centroid is pulled inwards: no centre without a fit
        if -0.5 <= out[_U] <= w - 0.5 and -0.5 <= out[_V] <= h - 0.5:
            n_blobs += 1
    return blobs[:n_blobs], pairs[:n_pairs], top


@njit(cache=True, nogil=True)
def _fit_region(image, labels, label, cu, cv, size0, flux0, background, out, work) -> bool:
    """Fit the Gaussian to a window around the region and judge it; the fit
    goes into ``out`` if it is to be trusted.

    The window is ``2 half + 1`` pixels square, ``half = ceil(3 size0 + 1)``
    clipped to [3, MAX_HALF_WINDOW_PX]; its pixels count when inside the
    image, unsaturated and not of another region. Trusted: the fit ended well
    (see `fit_gaussians`), had at least MIN_FIT_PIXELS pixels, and its centre
    lies within a pixel of the region's centroid - or, for a window cut by the
    image border (where the centroid is pulled inwards), within a pixel plus
    two sigmas. ``work`` is scratch (`_workspace` for windows of up to 2
    MAX_HALF_WINDOW_PX + 1 pixels).
    """
    values, weights, vectors, small, ignored = work
    h, w = image.shape
    half = min(max(int(math.ceil(WINDOW_SIGMAS * size0 + 1.0)), 3), MAX_HALF_WINDOW_PX)
    n = 2 * half + 1
    u0, v0 = int(np.rint(cu)) - half, int(np.rint(cv)) - half
    cut = u0 < 0 or v0 < 0 or u0 + n > w or v0 + n > h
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
            y[i, j] = value
            wt[i, j] = value < SATURATED_DN and (lab == 0 or lab == label)
            n_used += wt[i, j]
    p = small[8]
    p[0], p[1], p[2], p[3], p[4] = cu - u0, cv - v0, min(max(size0, 0.4), half / 2.0), flux0, background
    if not _fit_window(y, wt, p, FIT_ITERATIONS, vectors, small, ignored) or n_used < MIN_FIT_PIXELS:
        return False
    u, v, s = p[0] + u0, p[1] + v0, p[2]
    if not math.hypot(u - cu, v - cv) < 1.0 + (2.0 * s if cut else 0.0):
        return False
    out[_U], out[_V], out[_SIZE], out[_FLUX] = u, v, s, p[3]
    out[_PEAK] = p[3] / (2.0 * math.pi * s * s)
    return True


@njit(cache=True, nogil=True)
def _clear(labels, stack, n: int) -> None:
    for k in range(n):
        q = stack[k]
        labels[q >> 32, q & 0xFFFFFFFF] = 0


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


@njit(cache=True, nogil=True)
def _frame_table(image, threshold_dn: float, min_area: int, max_area: int, max_elongation: float,
                 fit_mode: int, labels, stack):
    """Steps 1-4 and the splitting of touching pairs for one frame, in one call.

    ``threshold_dn`` NaN: the default threshold. Returns the blobs as a table
    (9, k), one column per blob and one row per quantity (``_U .. _SATURATED``):
    the regions' blobs, then those split from touching pairs. ``labels`` is
    zero on entry and on return.
    """
    row_max = np.empty(image.shape[0], dtype=np.uint8)
    background, noise = _background(image, BACKGROUND_STEP, row_max)
    if math.isnan(threshold_dn):
        threshold_dn = background + THRESHOLD_SIGMAS * noise
    if threshold_dn >= SATURATED_DN:                    # nothing is brighter than the threshold
        return np.empty((9, 0))
    level = int(math.floor(max(threshold_dn, -1.0)))
    rows, pairs, n_visited = _regions(image, row_max, level, background, min_area, max_area, max_elongation,
                                      fit_mode, labels, stack)
    if len(pairs) == 0:
        _clear(labels, stack, n_visited)
        return np.ascontiguousarray(rows.T)
    # two markers whose blobs touch: split them into two fitted blobs where that fits
    split = _split_pairs(image, labels, pairs, background, noise)
    _clear(labels, stack, n_visited)
    n = len(rows)
    table = np.empty((9, n + len(split)))
    table[:, :n] = rows.T
    for k in range(len(split)):
        table[_U, n + k], table[_V, n + k], table[_SIZE, n + k] = split[k, 0], split[k, 1], split[k, 2]
        table[_PEAK, n + k], table[_FLUX, n + k], table[_AREA, n + k] = split[k, 3], split[k, 4], split[k, 5]
        table[_ELONGATION, n + k], table[_FITTED, n + k], table[_SATURATED, n + k] = 1.0, 1.0, 0.0
    return table


def _detect_table(image, threshold_dn, min_area_px, max_area_px, max_elongation, fit) -> np.ndarray:
    """`detect` up to its table of blobs (9, k); see `_frame_table`."""
    if fit not in _FIT_CODES:
        raise ValueError(f"Expected `fit` to be one of {tuple(_FIT_CODES)}, got {fit!r}.")
    image = _check_image(image)
    if threshold_dn is None:
        threshold_dn = math.nan
    elif not np.isfinite(threshold_dn):
        raise ValueError(f"Expected `threshold_dn` to be a finite number of DN, got {threshold_dn!r}.")
    labels, stack = _scratch(image.shape)
    try:
        return _frame_table(image, float(threshold_dn), int(min_area_px), int(max_area_px), float(max_elongation),
                            _FIT_CODES[fit], labels, stack)
    except BaseException:
        labels[:] = 0
        raise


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

    See Also
    --------
    detect_centres : the centres alone, for less per call.
    """
    table = _detect_table(image, threshold_dn, min_area_px, max_area_px, max_elongation, fit)
    # the float fields are rows of the table (each contiguous, none overlapping another)
    return Blobs(table[_U:_V + 1].T.copy(), table[_SIZE], table[_PEAK], table[_FLUX], table[_AREA].astype(np.int64),
                 table[_ELONGATION], table[_FITTED] > 0, table[_SATURATED] > 0)


def detect_centres(image: np.ndarray, *, threshold_dn: float | None = None, min_area_px: int = 2,
                   max_area_px: int = 400, max_elongation: float = 2.0, fit: str = "auto") -> np.ndarray:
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


@njit(cache=True, nogil=True)
def _split_pairs(image, labels, pairs, background, noise):
    """Fit two pixel-integrated Gaussians (one width) to each elongated region.

    A region elongated because two markers' blobs touch is split into two
    fitted blobs; one that does not fit two blobs well (a streak, a
    reflection) gives nothing. ``pairs`` (c, 7) are the regions' statistics,
    columns ``_LABEL .. _SW``. Per region: the start from its second moments
    (the two centres half the excess spread apart along the major axis), the
    fit, and its judgement (both fluxes positive, sigma in (0.3, 6), the
    centres more than 1.5 sigmas apart, a mean squared residual below 4 noise
    variances). Returns rows ``u, v, sigma, peak, flux, area`` (half the
    region's each).
    """
    h, w = image.shape
    out = np.empty((2 * len(pairs), 6))
    k = 0
    for n in range(len(pairs)):
        label = int(pairs[n, _LABEL])
        cu, cv, flux0 = pairs[n, _CU], pairs[n, _CV], pairs[n, _SW]
        a, b, c = pairs[n, _MUU], pairs[n, _MVV], pairs[n, _MUV]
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
        ua, ub = max(int(np.rint(cu)) - r, 0), min(int(np.rint(cu)) + r + 1, w)
        va, vb = max(int(np.rint(cv)) - r, 0), min(int(np.rint(cv)) + r + 1, h)
        patch = np.empty((vb - va, ub - ua))
        use = np.zeros((vb - va, ub - ua), dtype=np.bool_)
        area = 0
        for i in range(vb - va):
            for j in range(ub - ua):
                value = image[va + i, ua + j]
                lab = labels[va + i, ua + j]
                patch[i, j] = value
                use[i, j] = (lab == label or lab == 0) and value < SATURATED_DN
                area += lab == label
        p = np.array([cu - ua + half * ex, cv - va + half * ey, cu - ua - half * ex,
                      cv - va - half * ey, s0, flux0 / 2, flux0 / 2])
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
    jtj = np.empty((7, 7))
    jtr = np.empty(7)
    for _ in range(60):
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
