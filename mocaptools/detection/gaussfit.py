"""Least-squares fits of pixel-integrated 2D Gaussians: one blob per window, or two of one width.

The model of pixel ``(i, j)`` (row, column) of a window is

    I(i, j) = b + f * Ex(j) * Ey(i),
    Ex(j) = Phi((j + 1/2 - u) / s) - Phi((j - 1/2 - u) / s)

(centre ``u, v``, sigma ``s``, flux ``f``, background ``b``; amplitude
``f / (2 pi s**2)``). `fit_window` fits it by a few Levenberg-Marquardt
iterations with analytic derivatives; the model being separable, the normal
equations come from per-axis sums and three projections of the window (less
the terms of the pixels without weight), not from a sum over pixels of the
Jacobian's outer products. `fit_two` fits two such blobs of one sigma on a
known background (touching pairs, `mocaptools.detection.pairs`). `fit_gaussians` is
the first for stacked windows, from Python.

The kernels are compiled with numba (``cache=True``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..errors import ShapeError

FIT_ITERATIONS = 10
STEP_TOLERANCE_PX = 5e-3        # a fit stops after a centre step below this (what is left is ~ its square)
SIGMA_STEP_TOLERANCE = 1e-2     # ... and, with pixels left out, a sigma step below this fraction of sigma
_SQRT2 = math.sqrt(2.0)
_INV_SQRT2 = 1.0 / _SQRT2
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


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


class FitWorkspace(NamedTuple):
    """Scratch for fits of windows up to (n, n) pixels (`fit_workspace`).

    Attributes
    ----------
    values : ndarray, shape (n * n,), float64
        A window's pixel values (flat).
    weights : ndarray, shape (n * n,), bool
        Whether each pixel is fitted (flat).
    vectors : ndarray, shape (16, n), float64
        The per-axis edge terms, their derivatives and the window's projections.
    small : ndarray, shape (9, 5), float64
        ``J^T J`` (rows 0-4), ``J^T r``, the trial parameters, one Jacobian row,
        and a parameter vector for the caller (row 8).
    ignored : ndarray, shape (n * n,), int64
        The flat indices of the pixels without weight.
    """

    values: np.ndarray
    weights: np.ndarray
    vectors: np.ndarray
    small: np.ndarray
    ignored: np.ndarray


@njit(cache=True, nogil=True)
def fit_workspace(n: int) -> FitWorkspace:
    """Scratch for `fit_window` on windows up to (n, n) pixels (compiled).

    Parameters
    ----------
    n : int
        The largest window's side, pixels.

    Returns
    -------
    FitWorkspace
    """
    return FitWorkspace(np.empty(n * n), np.empty(n * n, dtype=np.bool_), np.empty((16, n)), np.empty((9, 5)),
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


@njit(cache=True, nogil=True, inline="always")
def _window_sums(y, wt, ignored):
    """The sums of an (n, n) window's values and of their squares, and how many
    of its pixels have no weight (their flat indices go into ``ignored``)."""
    n = y.shape[0]
    sum_y = sum_yy = 0.0
    n_ignored = 0
    for i in range(n):
        for j in range(n):
            sum_y += y[i, j]
            sum_yy += y[i, j] * y[i, j]
            if not wt[i, j]:
                ignored[n_ignored] = i * n + j
                n_ignored += 1
    return sum_y, sum_yy, n_ignored


@njit(cache=True, nogil=True)
def fit_window(y, wt, p, iterations: int, work: FitWorkspace) -> bool:
    """Levenberg-Marquardt fit of one pixel-integrated Gaussian to a window, in place (compiled).

    Parameters
    ----------
    y : ndarray, shape (n, n), float64
        Pixel values, rows ``v``, columns ``u``.
    wt : ndarray, shape (n, n), bool
        The pixels to fit.
    p : ndarray, shape (5,), float64
        ``u, v, sigma, flux, background`` (window coordinates, pixel centres
        at 0 .. n - 1): the start on entry, the fit on return.
    iterations : int
        At most this many iterations; see `fit_gaussians`.
    work : FitWorkspace
        Scratch for windows of at least (n, n); on return ``work.vectors[0, :n]``
        and ``work.vectors[3, :n]`` hold ``Ex`` and ``Ey`` at (about) the result.

    Returns
    -------
    bool
        The fit ended at finite values, flux positive and sigma in (0.25, n / 2).
    """
    vectors, small, ignored = work.vectors, work.small, work.ignored
    n = y.shape[0]
    s_lo, s_hi = 0.25, n / 2.0
    ex, dex, sex = vectors[0, :n], vectors[1, :n], vectors[2, :n]          # at p
    ey, dey, sey = vectors[3, :n], vectors[4, :n], vectors[5, :n]
    tx, tdx, tsx = vectors[6, :n], vectors[7, :n], vectors[8, :n]          # at the trial step
    ty, tdy, tsy = vectors[9, :n], vectors[10, :n], vectors[11, :n]
    yex, t_yex, ydex, ysex = vectors[12, :n], vectors[13, :n], vectors[14, :n], vectors[15, :n]
    jtj, jtr, trial, jac = small[:5], small[5], small[6], small[7]
    sum_y, sum_yy, n_ignored = _window_sums(y, wt, ignored)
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
    """`fit_window` on each of the stacked windows."""
    work = fit_workspace(y.shape[1])
    ok = np.zeros(len(p), dtype=np.bool_)
    for k in range(len(p)):
        ok[k] = fit_window(y[k], wt[k], p[k], iterations, work)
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




@njit(cache=True, nogil=True)
def fit_two(y, use, p, background_dn: float, iterations: int):
    """Levenberg-Marquardt fit of two pixel-integrated Gaussians of one sigma on a known background (compiled).

    Parameters
    ----------
    y : ndarray, shape (nv, nu), float64
        Pixel values, rows ``v``, columns ``u``.
    use : ndarray, shape (nv, nu), bool
        The pixels to fit (at least 8, else no fit).
    p : ndarray, shape (7,), float64
        ``u1, v1, u2, v2, sigma, f1, f2`` (window coordinates): the start on
        entry, the fit on return.
    background_dn : float
        The background, held fixed.
    iterations : int
        At most this many iterations.

    Returns
    -------
    converged : bool
        Whether the fit stopped at a minimum (a step too small to matter, or
        none lowering the cost).
    mean_sq_dn2 : float
        The mean squared residual over the pixels fitted (inf without a fit).
    """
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
    cost = _two_cost(y, use, p, background_dn, e, de, se)
    converged = False
    jtj = np.empty((7, 7))
    jtr = np.empty(7)
    for _ in range(iterations):
        _two_normal_equations(y, use, p, background_dn, e, de, se, jtj, jtr, jac)
        step = jtr
        better = False
        if _damped_step(jtj, jtr, lam):
            for a in range(7):
                trial[a] = p[a] + step[a]
            trial[4] = min(max(trial[4], 0.2), 10.0)
            t_cost = _two_cost(y, use, trial, background_dn, e, de, se)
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


@njit(cache=True, nogil=True, inline="always")
def _two_normal_equations(y, use, p, background, e, de, se, jtj, jtr, jac) -> None:
    """``J^T J`` (upper triangle) and ``J^T r`` of the two blobs ``p`` over the pixels fitted,
    a sum over the pixels (``e, de, se``: scratch for `_two_terms`, ``jac``: for one row)."""
    nv, nu = y.shape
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


@njit(cache=True, nogil=True)
def _two_terms(p, nu, nv, e, de, se):
    """Rows of ``e, de, se``: Ex and Ey of the first blob, then of the second."""
    _edge_terms(p[0], p[4], nu, e[0], de[0], se[0])
    _edge_terms(p[1], p[4], nv, e[1], de[1], se[1])
    _edge_terms(p[2], p[4], nu, e[2], de[2], se[2])
    _edge_terms(p[3], p[4], nv, e[3], de[3], se[3])


@njit(cache=True, nogil=True)
def _two_cost(y, use, p, background, e, de, se) -> float:
    """Sum of squared residuals of the two blobs ``p`` over the pixels fitted."""
    nv, nu = y.shape
    _two_terms(p, nu, nv, e, de, se)
    total = 0.0
    for i in range(nv):
        for j in range(nu):
            if use[i, j]:
                r = y[i, j] - (background + p[5] * e[1, i] * e[0, j] + p[6] * e[3, i] * e[2, j])
                total += r * r
    return total
