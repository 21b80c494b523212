"""Sub-pixel centres of single blobs: a Gaussian fit, or a windowed centroid.

Owns step 4 of `mocaptools.detection` for one region (`refine_centre` chooses):

- a least-squares fit of a pixel-integrated 2D Gaussian (`fit_region`, by
  `mocaptools.detection.gaussfit.fit_window`) for round blobs: Gaussian blobs, the
  blurred disks of markers (a symmetric model for a symmetric image: its
  centre is the disk's) and saturated disks, fitted on their unsaturated
  wings. Saturated pixels (255), pixels outside the image and pixels of other
  regions or defects carry no weight, so blobs cut by the border are fitted
  on their visible part; the map's slope is taken out of the window first. A
  saturated blob starts from the sigma and amplitude that put the threshold
  and the clip at its region's and its core's radii (`saturated_start`) and
  iterates until sigma settles too (with the core masked, flux and sigma
  trade against each other). After the fit, pixels standing far above it
  (`mocaptools.detection.defects.drop_outliers`) are dropped and the window fitted
  again. A fit that diverges, or moves more than a pixel (a saturated blob's:
  a quarter pixel) from the centroid, is not trusted;
- a windowed centroid for streaks, slightly elongated saturated blobs and
  large saturated ones (`windowed_centre`): the background-subtracted
  intensity centroid within a smooth elliptical window that is moved until
  it stops, which is the centre of any image symmetric about its centre (a
  still disk, a uniformly moving one) whatever its profile; saturated
  intensity enters through a transform that is smooth where the clip starts,
  so the clipped edge aliases less.

The kernels are compiled with numba (``cache=True``); a region is a row of
`mocaptools.detection.table`'s ``REGION_*`` fields, a blob a row of ``BLOB_*``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .background import BackgroundMap, background_at, background_slope
from .defects import OUTLIER_FRACTION, OUTLIER_FRACTION_SATURATED, drop_outliers
from .gaussfit import FIT_ITERATIONS, FitWorkspace, fit_window
from .table import (BLOB_FLUX_DN, BLOB_PEAK_DN, BLOB_SIZE_PX, BLOB_U_PX, BLOB_V_PX, FIT_ALWAYS, FIT_NEVER,
                    REGION_AREA_PX, REGION_BACKGROUND_DN, REGION_FLUX_DN, REGION_MUU_PX2, REGION_MUV_PX2,
                    REGION_MVV_PX2, REGION_N_BORDER, REGION_N_SATURATED, REGION_U_MAX, REGION_U_MIN, REGION_U_PX,
                    REGION_V_MAX, REGION_V_MIN, REGION_V_PX, SATURATED_DN, THRESHOLD_SIGMAS)

MAX_HALF_WINDOW_PX = 20         # windows are at most 41 x 41 pixels
WINDOW_SIGMAS = 3.0             # window half-size: this many (moment) sigmas plus a pixel
MIN_FIT_AREA_PX = 3             # "auto": smaller regions keep the centroid
MIN_FIT_PIXELS = 8              # unsaturated pixels a fit needs (5 parameters)
WIN_SIGMAS = 4.0                # the window of a windowed centroid reaches this many (moment) sigmas
WIN_ITERATIONS = 12
WIN_TOLERANCE_PX = 1e-3
SATURATED_FIT_ITERATIONS = 12
SATURATED_MARGIN_PX = 2.0       # a saturated blob's window: its region plus this on every side
ROUND_SATURATED = 1.03          # saturated blobs rounder than this are fitted, the others get a windowed centroid
LARGE_SATURATED_PX = 30         # blobs with this many saturated pixels get a windowed centroid (a fit costs more)
SATURATED_FIT_AGREEMENT_PX = 0.25   # a saturated blob's fit this far from its centroid is not trusted
ROUND_UNSATURATED = 1.6         # unsaturated blobs rounder than this are fitted


@njit(cache=True, nogil=True, inline="always")
def refine_centre(image, labels, label: int, region, size_px: float, elongation: float, streak: bool,
                  fit_mode: int, background: BackgroundMap, out, work: FitWorkspace) -> bool:
    """A region's centre beyond its centroid, where its shape allows one (compiled).

    A streak, a saturated region more elongated than ROUND_SATURATED, an
    unsaturated one more than ROUND_UNSATURATED and one of LARGE_SATURATED_PX
    saturated pixels get `windowed_centre`, unless cut by the border; the others
    (with ``fit_mode`` FIT_AUTO: those of at least MIN_FIT_AREA_PX pixels or cut
    by the border) `fit_region`, and a saturated one whose fit fails the
    windowed centroid.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
    labels : ndarray, shape (h, w), int32
        The frame's region labels (`mocaptools.detection.table.DEFECT_LABEL` for defects).
    label : int
        The region's label.
    region : ndarray, shape (N_REGION_FIELDS,), float64
        The region's row.
    size_px, elongation : float
        Its sigma from its second moments and its elongation.
    streak : bool
        Whether it is one marker's motion blur.
    fit_mode : int
        One of `mocaptools.detection.table`'s FIT_* codes.
    background : BackgroundMap
    out : ndarray, shape (N_BLOB_FIELDS,), float64
        The blob's row: its centre (and, fitted, sigma, peak and flux) are
        overwritten when refined.
    work : FitWorkspace
        Scratch for windows of 2 MAX_HALF_WINDOW_PX + 1 pixels.

    Returns
    -------
    bool
        Whether a fit or a windowed centroid gave the centre.
    """
    if fit_mode == FIT_NEVER:
        return False
    n_saturated = region[REGION_N_SATURATED]
    saturated = n_saturated > 0
    touching = region[REGION_N_BORDER] > 0
    windowed = (streak or elongation > (ROUND_SATURATED if saturated else ROUND_UNSATURATED)
                or n_saturated >= LARGE_SATURATED_PX)
    if windowed and not touching:
        return windowed_centre(image, labels, label, region, background, out)
    if fit_mode == FIT_ALWAYS or region[REGION_AREA_PX] >= MIN_FIT_AREA_PX or touching:
        if fit_region(image, labels, label, region, size_px, background, out, work):
            return True
        if saturated and not touching:          # a fit caught at one end of an elongated plateau
            return windowed_centre(image, labels, label, region, background, out)
    return False


@njit(cache=True, nogil=True)
def windowed_centre(image, labels, label: int, region, background: BackgroundMap, out) -> bool:
    """The centre of a streak or a large blob: the intensity centroid within a smooth elliptical window (compiled).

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
    aliases less. Pixels of other regions and defects carry no weight.

    Parameters
    ----------
    image, labels, label, region, background
        As for `refine_centre`.
    out : ndarray, shape (N_BLOB_FIELDS,), float64
        The blob's row: its centre is overwritten when found.

    Returns
    -------
    bool
        False when the window leaves the image, holds no light, or ends more
        than 2 px from the centroid.
    """
    h, w = image.shape
    cu, cv = region[REGION_U_PX], region[REGION_V_PX]
    muu, mvv, muv = region[REGION_MUU_PX2], region[REGION_MVV_PX2], region[REGION_MUV_PX2]
    saturated = region[REGION_N_SATURATED] > 0
    det = muu * mvv - muv * muv
    if not det > 0:
        return False
    k2 = WIN_SIGMAS * WIN_SIGMAS
    iuu, ivv, iuv = mvv / det / k2, muu / det / k2, -muv / det / k2
    hu, hv = WIN_SIGMAS * math.sqrt(muu), WIN_SIGMAS * math.sqrt(mvv)
    b0 = background_at(background, cu, cv)
    gu, gv = background_slope(background, cu, cv)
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
            base = b0 + gv * (i - cv) - gu * cu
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
    out[BLOB_U_PX], out[BLOB_V_PX] = u, v
    return True


@njit(cache=True, nogil=True, inline="always")
def saturated_start(area_px: float, n_saturated_px: float, clip_dn: float, noise_dn: float, sigma_max_px: float,
                    sigma_px: float, flux_dn: float):
    """The start of a Gaussian fit to a saturated blob (compiled).

    A Gaussian of amplitude ``a`` and sigma ``s`` crosses the threshold ``t``
    at radius ``r_t`` and the clip at ``r_s``, ``r_t**2 - r_s**2 = 2 s**2
    ln((255 - b) / (t - b))``: with the region's and its saturated core's
    areas as disks, that gives ``s`` (in [0.4, ``sigma_max_px``]) and the
    flux.

    Parameters
    ----------
    area_px, n_saturated_px : float
        The blob's pixels above the threshold, and those saturated.
    clip_dn : float
        The clip above the background (255 - b).
    noise_dn : float
        The frame's noise sigma (the threshold is THRESHOLD_SIGMAS of it above b).
    sigma_max_px : float
        The largest sigma to start from.
    sigma_px, flux_dn : float
        The start to keep when the clip is not above the threshold.

    Returns
    -------
    sigma_px, flux_dn : float
    """
    ratio = clip_dn / max(THRESHOLD_SIGMAS * noise_dn, 1.0)
    if not ratio > 1.0:
        return sigma_px, flux_dn
    r_t2, r_s2 = area_px / math.pi, n_saturated_px / math.pi
    s0 = min(max(math.sqrt(max(r_t2 - r_s2, 0.25) / (2.0 * math.log(ratio))), 0.4), sigma_max_px)
    return s0, 2.0 * math.pi * s0 * s0 * clip_dn * math.exp(min(r_s2 / (2.0 * s0 * s0), 20.0))


@njit(cache=True, nogil=True, inline="always")
def _fill_window(image, labels, label: int, u0: int, v0: int, n: int, cu: float, cv: float, gu: float, gv: float,
                 y, wt) -> int:
    """The (n, n) window from ``(u0, v0)`` into ``y`` (less the background's slope
    ``gu, gv`` about ``(cu, cv)``) and its weights into ``wt`` (inside the image,
    unsaturated, and of no other region or defect). Returns how many pixels count."""
    h, w = image.shape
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
    return n_used


@njit(cache=True, nogil=True)
def fit_region(image, labels, label: int, region, size_px: float, background: BackgroundMap, out,
               work: FitWorkspace) -> bool:
    """Fit the Gaussian to a window around a region and judge it (compiled).

    The window is ``2 half + 1`` pixels square, ``half = ceil(3 size_px + 1)``
    (a saturated region: half its extent plus SATURATED_MARGIN_PX) clipped to
    [3, MAX_HALF_WINDOW_PX]; see `_fill_window` for its pixels. Trusted: the fit
    ended well (see `mocaptools.detection.gaussfit.fit_gaussians`), had at least
    MIN_FIT_PIXELS pixels, and its centre lies within a pixel of the region's
    centroid (a saturated one's: within SATURATED_FIT_AGREEMENT_PX, as its
    centroid is good to a few hundredths of a pixel) - or, for a window cut by
    the image border (where the centroid is pulled inwards), within a pixel
    plus two sigmas.

    Parameters
    ----------
    image, labels, label, region, size_px, background, out, work
        As for `refine_centre`.

    Returns
    -------
    bool
        Whether the fit is trusted; then its centre, sigma, peak and flux are in ``out``.
    """
    h, w = image.shape
    cu, cv = region[REGION_U_PX], region[REGION_V_PX]
    background_dn = region[REGION_BACKGROUND_DN]
    saturated = region[REGION_N_SATURATED] > 0
    if saturated:
        half = int(math.ceil(0.5 * max(region[REGION_U_MAX] - region[REGION_U_MIN],
                                       region[REGION_V_MAX] - region[REGION_V_MIN]) + SATURATED_MARGIN_PX))
    else:
        half = int(math.ceil(WINDOW_SIGMAS * size_px + 1.0))
    half = min(max(half, 3), MAX_HALF_WINDOW_PX)
    n = 2 * half + 1
    u0, v0 = int(np.rint(cu)) - half, int(np.rint(cv)) - half
    cut = u0 < 0 or v0 < 0 or u0 + n > w or v0 + n > h
    gu, gv = background_slope(background, cu, cv)
    y = work.values[:n * n].reshape((n, n))
    wt = work.weights[:n * n].reshape((n, n))
    n_used = _fill_window(image, labels, label, u0, v0, n, cu, cv, gu, gv, y, wt)
    p = work.small[8]
    s0, f0 = min(max(size_px, 0.4), half / 2.0), region[REGION_FLUX_DN]
    if saturated:
        s0, f0 = saturated_start(region[REGION_AREA_PX], region[REGION_N_SATURATED], SATURATED_DN - background_dn,
                                 background.noise_dn, half / 2.0, s0, f0)
    p[0], p[1], p[2], p[3], p[4] = cu - u0, cv - v0, s0, f0, background_dn
    iterations = SATURATED_FIT_ITERATIONS if saturated else FIT_ITERATIONS
    if not fit_window(y, wt, p, iterations, work) or n_used < MIN_FIT_PIXELS:
        return False
    fraction = OUTLIER_FRACTION_SATURATED if saturated else OUTLIER_FRACTION
    if drop_outliers(y, wt, p, work.vectors[0, :n], work.vectors[3, :n], labels, label, u0, v0,
                     int(region[REGION_U_MIN]), int(region[REGION_U_MAX]), int(region[REGION_V_MIN]),
                     int(region[REGION_V_MAX]), background.noise_dn, fraction) > 0:
        # a defect the neighbours did not give away stands out of the fit: fit again without it
        p[0], p[1], p[2], p[3], p[4] = cu - u0, cv - v0, s0, f0, background_dn
        if not fit_window(y, wt, p, iterations, work):
            return False
    u, v, s = p[0] + u0, p[1] + v0, p[2]
    if cut:
        limit = 1.0 + 2.0 * s
    else:
        limit = SATURATED_FIT_AGREEMENT_PX if saturated else 1.0
    if not math.hypot(u - cu, v - cv) < limit:
        return False
    out[BLOB_U_PX], out[BLOB_V_PX], out[BLOB_SIZE_PX], out[BLOB_FLUX_DN] = u, v, s, p[3]
    out[BLOB_PEAK_DN] = p[3] / (2.0 * math.pi * s * s)
    return True
