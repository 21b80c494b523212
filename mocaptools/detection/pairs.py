"""Elongated regions: one marker's motion blur (a streak), or two markers' touching blobs.

Owns the shape test of step 3 of `mocaptools.detection` and the splitting of
touching pairs. A region whose intensity second moments have an elongation
``sqrt(l1 / l2)`` above ``max_elongation`` is one of the two: along its major
axis a streak's projected intensity is flat in its middle and symmetric, two
blobs dip between their centres (or are skewed, when unequal; `axis_profile`,
`is_touching_pair`). `region_kind` sorts a region so: a streak is one blob,
centred at its middle (the mid-exposure position, `mocaptools.detection.centres`);
two blobs are split (`split_pairs`); other elongated shapes are rejected.

Touching pairs are fitted as two Gaussians of one sigma
(`mocaptools.detection.gaussfit.fit_two`, saturated pixels without weight); a split
that does not fit keeps the region as one blob when it is no more elongated
than PAIR_FALLBACK_ELONGATION (two blobs closer than about 3.5 sigmas), else
drops it.

The kernels are compiled with numba (``cache=True``); a region is a row of
`mocaptools.detection.table`'s ``REGION_*`` fields, a candidate of ``CANDIDATE_*``,
a blob of ``BLOB_*``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .centres import saturated_start
from .gaussfit import fit_two
from .table import (BLOB_AREA_PX, BLOB_ELONGATION, BLOB_FITTED, BLOB_FLUX_DN, BLOB_PEAK_DN, BLOB_SATURATED,
                    BLOB_SIZE_PX, BLOB_STREAK, BLOB_U_PX, BLOB_V_PX, CANDIDATE_BACKGROUND_DN, CANDIDATE_FLUX_DN,
                    CANDIDATE_LABEL, CANDIDATE_MUU_PX2, CANDIDATE_MUV_PX2, CANDIDATE_MVV_PX2, CANDIDATE_U_PX,
                    CANDIDATE_V_PX, FIT_NEVER, N_BLOB_FIELDS, REGION_BACKGROUND_DN, REGION_N_BORDER,
                    REGION_U_PX, REGION_V_PX, SATURATED_DN)

DIP_KERNEL_PX = 1.25            # half-width of the triangular bins of the profile along a region's axis
PAIR_SKEWNESS = 0.5             # an elongated region more skewed than this along its axis is two blobs
PAIR_DIP = 0.93                 # ... and one whose profile dips below this at its centre
MAX_STREAK_ELONGATION = 12.0    # streaks longer than this many blob widths are rejected
PAIR_FALLBACK_ELONGATION = 2.0  # a pair that cannot be split but is no more elongated than this is one blob
MAX_PAIR_ELONGATION = 6.0
PAIR_ITERATIONS = 60
SATURATED_PAIR_ITERATIONS = 150
PAIR_MISFIT = 0.25              # a split's residual may reach this fraction of the peak (plus twice the noise)

# what `region_kind` makes of a region
ROUND, STREAK, PAIR, PAIR_OR_BLOB, REJECTED = range(5)


class AxisProfile(NamedTuple):
    """A region's intensity along its major axis (`axis_profile`).

    Attributes
    ----------
    skewness : float
        The skewness of the background-subtracted intensity along the axis.
    dip : float
        The projection of the intensity onto the axis at the centre over its
        mean at half the excess spread to each side (about 1 for a streak).
    """

    skewness: float
    dip: float


class SplitPairs(NamedTuple):
    """The blobs split from touching pairs (`split_pairs`).

    Attributes
    ----------
    blobs : ndarray, shape (k, N_BLOB_FIELDS), float64
        The blob rows of the pairs split, two a pair (less those whose centre
        lies outside the image).
    ok : ndarray, shape (c,), bool
        Per candidate, whether it was split.
    """

    blobs: np.ndarray
    ok: np.ndarray


class PairWindow(NamedTuple):
    """The window of a touching pair, as `fit_two` fits it.

    Attributes
    ----------
    values_dn : ndarray, shape (nv, nu), float64
        The pixel values.
    use : ndarray, shape (nv, nu), bool
        The pixels fitted: unsaturated, of the region or of none.
    u0, v0 : int
        The window's top-left pixel in the frame.
    area_px, n_saturated : int
        The region's pixels in the window, and those saturated.
    peak_dn : float
        The region's brightest pixel above the background.
    """

    values_dn: np.ndarray
    use: np.ndarray
    u0: int
    v0: int
    area_px: int
    n_saturated: int
    peak_dn: float


@njit(cache=True, nogil=True, inline="always")
def moment_eigenvalues(muu: float, mvv: float, muv: float):
    """The eigenvalues of second moments (compiled).

    Parameters
    ----------
    muu, mvv, muv : float
        The moments, px**2.

    Returns
    -------
    l_big, l_small : float
        The larger and the smaller eigenvalue, px**2.
    """
    half_tr = 0.5 * (muu + mvv)
    disc = math.sqrt(max(0.25 * (muu - mvv) ** 2 + muv * muv, 0.0))
    return half_tr + disc, half_tr - disc


@njit(cache=True, nogil=True, inline="always")
def major_axis(muu: float, mvv: float, muv: float, l_big: float):
    """The unit direction of the major axis of second moments (compiled).

    Parameters
    ----------
    muu, mvv, muv : float
        The moments, px**2.
    l_big : float
        Their larger eigenvalue.

    Returns
    -------
    eu, ev : float
        The direction's components along ``u`` and ``v``.
    """
    if abs(muv) > 1e-12:
        ex, ey = l_big - mvv, muv
    elif muu >= mvv:
        ex, ey = 1.0, 0.0
    else:
        ex, ey = 0.0, 1.0
    norm = math.hypot(ex, ey)
    return ex / norm, ey / norm


@njit(cache=True, nogil=True)
def axis_profile(image, labels, label: int, stack, start: int, stop: int, cu: float, cv: float, ex: float, ey: float,
                 offset_px: float, background_dn: float) -> AxisProfile:
    """A region's intensity profile along a direction through its centroid (compiled).

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
    labels : ndarray, shape (h, w), int32
    label : int
        The region's label; its pixels of other labels (defects) are left out.
    stack : ndarray, shape (n,), int64
        Pixels as ``v << 32 | u``: the region's are ``stack[start:stop]``.
    start, stop : int
    cu, cv : float
        Its centroid.
    ex, ey : float
        The direction (unit).
    offset_px : float
        Where the dip's sides are: ``+-offset_px`` along the axis (triangular
        bins DIP_KERNEL_PX wide on each side, which sum pixel centres at any
        orientation evenly).
    background_dn : float

    Returns
    -------
    AxisProfile
        ``(0, 1)`` when the region holds no light.
    """
    m2 = m3 = sw = 0.0
    p_mid = p_side = 0.0
    for k in range(start, stop):
        q = stack[k]
        pv, pu = q >> 32, q & 0xFFFFFFFF
        if labels[pv, pu] != label:
            continue
        wt = max(float(image[pv, pu]) - background_dn, 0.0)
        t = (pu - cu) * ex + (pv - cv) * ey
        t2 = t * t
        sw += wt
        m2 += wt * t2
        m3 += wt * t2 * t
        p_mid += wt * max(1.0 - abs(t) / DIP_KERNEL_PX, 0.0)
        p_side += wt * (max(1.0 - abs(t - offset_px) / DIP_KERNEL_PX, 0.0)
                        + max(1.0 - abs(t + offset_px) / DIP_KERNEL_PX, 0.0))
    if sw <= 0 or m2 <= 0 or p_side <= 0:
        return AxisProfile(0.0, 1.0)
    m2, m3 = m2 / sw, m3 / sw
    return AxisProfile(m3 / m2 ** 1.5, p_mid / (0.5 * p_side))


@njit(cache=True, nogil=True, inline="always")
def is_touching_pair(profile: AxisProfile, elongation: float) -> bool:
    """Whether an elongated region is two touching blobs rather than one marker's motion blur (compiled).

    Along the major axis a streak's projected intensity is flat in its middle
    (``dip`` ~1 at the centre against half the excess spread out,
    ``sqrt(l1 - l2)``) and symmetric; two blobs dip between their centres
    (equal Gaussians ``x`` excess variances apart: ``2 exp(-x / 2) / (1 +
    exp(-2 x))``, 0.27 at 4 sigmas; saturated disks, which merge sooner, ~0.6-0.85)
    or are skewed when unequal. Beyond ``x = 4`` a pair would be split by the
    threshold, so the cut falls with ``x`` there, for faint streaks broken
    by noise.

    Parameters
    ----------
    profile : AxisProfile
        The region's profile along its major axis.
    elongation : float
        ``sqrt(l1 / l2)``.

    Returns
    -------
    bool
    """
    x = elongation * elongation - 1.0
    cut = PAIR_DIP if x <= 4.0 else max(PAIR_DIP - 0.15 * (x - 4.0), 0.35)
    return profile.dip < cut or abs(profile.skewness) > PAIR_SKEWNESS


@njit(cache=True, nogil=True, inline="always")
def region_kind(image, labels, label: int, stack, start: int, stop: int, region, muu: float, mvv: float, muv: float, l_big: float,
                l_small: float, elongation: float, max_elongation: float, fit_mode: int) -> int:
    """What a region is by its shape (compiled).

    Parameters
    ----------
    image, labels, label, stack, start, stop
        As for `axis_profile`.
    region : ndarray, shape (N_REGION_FIELDS,), float64
        The region's row.
    muu, mvv, muv : float
        Its second moments, px**2.
    l_big, l_small : float
        Their eigenvalues (``l_small`` at least 1e-12).
    elongation : float
        ``sqrt(l_big / l_small)``.
    max_elongation : float
        Regions up to this elongation are round.
    fit_mode : int
        One of `mocaptools.detection.table`'s FIT_* codes: with FIT_NEVER no region is
        a streak or a pair.

    Returns
    -------
    int
        ROUND (up to ``max_elongation``, or a region cut by the border up to
        PAIR_FALLBACK_ELONGATION, which the cut elongates); STREAK; PAIR (to
        split, and rejected if that fails); PAIR_OR_BLOB (to split, and one
        blob if that fails: up to PAIR_FALLBACK_ELONGATION); REJECTED (more
        elongated than MAX_STREAK_ELONGATION, or a pair than MAX_PAIR_ELONGATION).
    """
    touching = region[REGION_N_BORDER] > 0
    if not (elongation > max_elongation and not (touching and elongation <= PAIR_FALLBACK_ELONGATION)):
        return ROUND
    if fit_mode == FIT_NEVER or elongation > MAX_STREAK_ELONGATION:
        return REJECTED
    ex, ey = major_axis(muu, mvv, muv, l_big)
    profile = axis_profile(image, labels, label, stack, start, stop, region[REGION_U_PX], region[REGION_V_PX], ex, ey,
                           math.sqrt(max(l_big - l_small, 0.0)), region[REGION_BACKGROUND_DN])
    if not is_touching_pair(profile, elongation):
        return STREAK
    if elongation > MAX_PAIR_ELONGATION:
        return REJECTED
    return PAIR if elongation > PAIR_FALLBACK_ELONGATION else PAIR_OR_BLOB


@njit(cache=True, nogil=True)
def _pair_window(image, labels, candidate, noise_dn: float, p) -> PairWindow:
    """The window around a candidate and the start of its fit into ``p``
    (``u1, v1, u2, v2, sigma, f1, f2``, window coordinates): the two centres
    half the excess spread apart along the major axis, each blob half the flux
    (a saturated pair: see `mocaptools.detection.centres.saturated_start`)."""
    h, w = image.shape
    label = int(candidate[CANDIDATE_LABEL])
    background = candidate[CANDIDATE_BACKGROUND_DN]
    cu, cv = candidate[CANDIDATE_U_PX], candidate[CANDIDATE_V_PX]
    a, b, c = candidate[CANDIDATE_MUU_PX2], candidate[CANDIDATE_MVV_PX2], candidate[CANDIDATE_MUV_PX2]
    l_big, l_small = moment_eigenvalues(a, b, c)
    s0 = math.sqrt(max(l_small - 1.0 / 12.0, 0.09))
    half = math.sqrt(max(l_big - l_small, 0.25))
    ex, ey = major_axis(a, b, c, l_big)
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
    f0 = candidate[CANDIDATE_FLUX_DN] / 2
    if n_sat > 0:
        # each blob a Gaussian crossing the threshold and the clip at its half's radii
        s0, f0 = saturated_start(0.5 * area, 0.5 * n_sat, SATURATED_DN - background, noise_dn, 8.0, s0, f0)
    p[0], p[1], p[2], p[3] = cu - ua + half * ex, cv - va + half * ey, cu - ua - half * ex, cv - va - half * ey
    p[4], p[5], p[6] = s0, f0, f0
    return PairWindow(patch, use, ua, va, area, n_sat, peak)


@njit(cache=True, nogil=True, inline="always")
def _add_blob(rows, k: int, u: float, v: float, sigma: float, flux: float, window: PairWindow, h: int,
              w: int) -> int:
    """One blob of a split pair into ``rows[k]`` if its centre lies in the image; the new count."""
    if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
        return k
    out = rows[k]
    out[BLOB_U_PX], out[BLOB_V_PX], out[BLOB_SIZE_PX] = u, v, sigma
    out[BLOB_PEAK_DN], out[BLOB_FLUX_DN] = flux / (2 * math.pi * sigma * sigma), flux
    out[BLOB_AREA_PX] = window.area_px // 2
    out[BLOB_ELONGATION], out[BLOB_FITTED] = 1.0, 1.0
    out[BLOB_SATURATED] = 1.0 if window.n_saturated > 0 else 0.0
    out[BLOB_STREAK] = 0.0
    return k + 1


@njit(cache=True, nogil=True)
def split_pairs(image, labels, candidates, noise_dn: float) -> SplitPairs:
    """Fit two pixel-integrated Gaussians (one width) to each candidate (compiled).

    A region elongated because two markers' blobs touch is split into two
    fitted blobs; one that does not fit two blobs well (a reflection, more
    than two markers) gives nothing. Judged split: both fluxes positive, sigma
    in (0.3, 10), the centres more than 1.5 sigmas apart, a mean squared
    residual below 4 noise variances plus (PAIR_MISFIT times the peak)
    squared (two Gaussians describe two disks only roughly).

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
    labels : ndarray, shape (h, w), int32
        The frame's region labels.
    candidates : ndarray, shape (c, N_CANDIDATE_FIELDS), float64
        The candidate rows.
    noise_dn : float
        The frame's noise sigma.

    Returns
    -------
    SplitPairs
        Each blob of a split pair has half the region's area, elongation 1 and
        is fitted.
    """
    h, w = image.shape
    rows = np.empty((2 * len(candidates), N_BLOB_FIELDS))
    ok = np.zeros(len(candidates), dtype=np.bool_)
    k = 0
    p = np.empty(7)
    for n in range(len(candidates)):
        window = _pair_window(image, labels, candidates[n], noise_dn, p)
        converged, mean_sq = fit_two(window.values_dn, window.use, p, candidates[n, CANDIDATE_BACKGROUND_DN],
                                     SATURATED_PAIR_ITERATIONS if window.n_saturated > 0 else PAIR_ITERATIONS)
        u1, v1, u2, v2, s, f1, f2 = p
        allowed = 4.0 * max(noise_dn, 0.5) ** 2 + (PAIR_MISFIT * window.peak_dn) ** 2
        if not (converged and f1 > 0 and f2 > 0 and 0.3 < s < 10 and math.hypot(u1 - u2, v1 - v2) > 1.5 * s
                and mean_sq < allowed):
            continue
        ok[n] = True
        k = _add_blob(rows, k, u1 + window.u0, v1 + window.v0, s, f1, window, h, w)
        k = _add_blob(rows, k, u2 + window.u0, v2 + window.v0, s, f2, window, h, w)
    return SplitPairs(rows[:k], ok)
