"""Regions of a frame: the pixels above the threshold, 8-connected, and the blobs made of them.

Owns steps 2 and 3 of `mocaptools.detection`:

- `label_regions`: pixels above their block's level (`mocaptools.detection.background`)
  form regions, found by a flood fill from each such pixel that gathers the
  region's pixel count and background-subtracted intensity moments (segments
  of bands whose maximum is not above their lowest level are skipped, the
  others' rows searched eight pixels at a time). Sensor defects are taken out as
  the fill meets them (`mocaptools.detection.defects`). The labels stay in a
  per-thread scratch image for the estimates and are cleared pixel by pixel
  afterwards (`clear_labels`);
- `find_blobs`: rejection by area (``[min_area_px, max_area_px]``) and shape
  (`mocaptools.detection.pairs.region_kind`), then each kept region's blob row:
  its centroid, refined where its shape allows (`mocaptools.detection.centres`),
  and the elongated regions that may be touching pairs, to split.

The kernels are compiled with numba (``cache=True``); regions, candidates and
blobs are rows of `mocaptools.detection.table`'s ``REGION_*``, ``CANDIDATE_*`` and
``BLOB_*`` fields. The pixel stack holds pixels as ``v << 32 | u``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .background import TILE_PX, BackgroundMap, Thresholds, background_at
from .centres import MAX_HALF_WINDOW_PX, refine_centre
from .defects import is_defect_pair, is_spike
from .gaussfit import FitWorkspace, fit_workspace
from .pairs import PAIR, PAIR_OR_BLOB, REJECTED, STREAK, moment_eigenvalues, region_kind
from .table import (BLOB_AREA_PX, BLOB_ELONGATION, BLOB_FITTED, BLOB_FLUX_DN, BLOB_PEAK_DN, BLOB_SATURATED,
                    BLOB_SIZE_PX, BLOB_STREAK, BLOB_U_PX, BLOB_V_PX, CANDIDATE_BACKGROUND_DN, CANDIDATE_FALLBACK,
                    CANDIDATE_FLUX_DN, CANDIDATE_LABEL, CANDIDATE_MUU_PX2, CANDIDATE_MUV_PX2, CANDIDATE_MVV_PX2,
                    CANDIDATE_U_PX, CANDIDATE_V_PX, DEFECT_LABEL, FIT_NEVER, N_BLOB_FIELDS, N_CANDIDATE_FIELDS,
                    N_REGION_FIELDS, REGION_AREA_PX, REGION_BACKGROUND_DN, REGION_FLUX_DN, REGION_MAX_DN,
                    REGION_MUU_PX2, REGION_MUV_PX2, REGION_MVV_PX2, REGION_N_BORDER, REGION_N_SATURATED,
                    REGION_U_MAX, REGION_U_MIN, REGION_U_PX, REGION_V_MAX, REGION_V_MIN, REGION_V_PX, SATURATED_DN)

_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_HIGH1 = np.uint64(0x8080808080808080)
_BYTES = np.uint64(0x0101010101010101)


class LabelledRegions(NamedTuple):
    """A frame's regions, labelled (`label_regions`).

    Attributes
    ----------
    stats : ndarray, shape (>= n_regions, N_REGION_FIELDS), float64
        The region rows; region ``k`` has label ``k + 1``.
    starts : ndarray, shape (>= n_regions + 1,), int64
        Region ``k``'s pixels are ``stack[starts[k]:starts[k + 1]]``.
    n_regions : int
    n_visited : int
        The pixels labelled (defects among them): ``stack[:n_visited]``.
    """

    stats: np.ndarray
    starts: np.ndarray
    n_regions: int
    n_visited: int


class Regions(NamedTuple):
    """A frame's blobs before touching pairs are split (`find_blobs`).

    Attributes
    ----------
    blobs : ndarray, shape (k, N_BLOB_FIELDS), float64
        The blob rows accepted.
    candidates : ndarray, shape (c, N_CANDIDATE_FIELDS), float64
        The elongated regions to try to split; a candidate's fallback blob is
        among ``blobs`` (or -1).
    n_visited : int
        The pixels labelled: the caller clears ``stack[:n_visited]``'s labels.
    """

    blobs: np.ndarray
    candidates: np.ndarray
    n_visited: int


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


@njit(cache=True, nogil=True, inline="always")
def _flood(image, levels, labels, stack, top: int, v0: int, u0: int, label: int) -> int:
    """Flood-fill the region of pixels above their blocks' levels from its seed
    ``(v0, u0)``: label it and push its pixels onto ``stack`` from ``top``.
    Returns the new top of the stack."""
    h, w = image.shape
    labels[v0, u0] = label
    head = top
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
    return top


@njit(cache=True, nogil=True, inline="always")
def _measure(image, background: float, noise: float, labels, stack, start: int, stop: int, v0: int, u0: int,
             row) -> None:
    """The statistics of the region of pixels ``stack[start:stop]`` grown from ``(v0, u0)`` into
    its ``row`` (REGION_* fields: the centroid and second moments
    background-subtracted and intensity-weighted, the bounding box, the count
    of saturated pixels), its sensor defects taken away (labelled DEFECT_LABEL,
    see `mocaptools.detection.defects.is_spike`; a pair of defects leaves area 0)."""
    h, w = image.shape
    area = 0
    sw = swu = swv = swuu = swvv = swuv = vmax = 0.0
    n_border = n_sat = 0
    umin, umax, vmin, vmax_row = w, -1, h, -1
    for k in range(start, stop):
        q = stack[k]
        pv, pu = q >> 32, q & 0xFFFFFFFF
        val = float(image[pv, pu])
        if is_spike(image, pv, pu, background, noise):
            labels[pv, pu] = DEFECT_LABEL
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
    if area == 2 and stop - start == 2 and is_defect_pair(image, stack[start:stop], background, noise):
        area = 0
    row[REGION_AREA_PX], row[REGION_FLUX_DN], row[REGION_MAX_DN], row[REGION_N_BORDER] = area, sw, vmax, n_border
    row[REGION_U_MIN], row[REGION_U_MAX], row[REGION_V_MIN], row[REGION_V_MAX] = umin, umax, vmin, vmax_row
    row[REGION_N_SATURATED], row[REGION_BACKGROUND_DN] = n_sat, background
    if sw > 0:
        cu, cv = swu / sw, swv / sw
        row[REGION_U_PX], row[REGION_V_PX] = u0 + cu, v0 + cv
        row[REGION_MUU_PX2] = swuu / sw - cu * cu + 1.0 / 12.0
        row[REGION_MVV_PX2] = swvv / sw - cv * cv + 1.0 / 12.0
        row[REGION_MUV_PX2] = swuv / sw - cu * cv


@njit(cache=True, nogil=True)
def label_regions(image, thresholds: Thresholds, background: BackgroundMap, labels, stack) -> LabelledRegions:
    """Label the frame's 8-connected regions of pixels above their blocks' levels (compiled).

    Only the rows of the segments of bands whose maximum is above their lowest
    level are searched; each region is flood-filled from the first of its pixels met
    (row by row), and measured with the background map at that seed.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8, C-contiguous
    thresholds : Thresholds
    background : BackgroundMap
    labels : ndarray, shape (h, w), int32
        Zero on entry; region ``k`` is labelled ``k + 1``, defects DEFECT_LABEL.
    stack : ndarray, shape (h * w,), int64
        Scratch: the regions' pixels, one region after the other.

    Returns
    -------
    LabelledRegions
    """
    h, w = image.shape
    levels, band_min, segment_max = thresholds.level_dn, thresholds.band_min_dn, thresholds.segment_max_dn
    # the rows as 8-pixel words, to skip dark stretches quickly (none: pixel by pixel)
    words = image.view(np.uint64) if w % 8 == 0 else np.zeros((h, 0), dtype=np.uint64)
    cap = 64
    stats = np.empty((cap, N_REGION_FIELDS))
    starts = np.empty(cap + 1, dtype=np.int64)
    n_regions = 0
    top = 0
    n_segments = segment_max.shape[1]
    for v0 in range(h):
        for segment in range(n_segments):
            if segment_max[v0 >> 3, segment] <= band_min[v0 >> 3, segment]:     # most hold no blob
                continue
            stop = min((segment + 1) * TILE_PX, w)
            u0 = _next_seed(image, labels, words, levels, v0, segment * TILE_PX, stop)
            while u0 < stop:
                if n_regions == cap:
                    grown = np.empty((2 * cap, N_REGION_FIELDS))
                    grown[:cap] = stats
                    grown_starts = np.empty(2 * cap + 1, dtype=np.int64)
                    grown_starts[:cap + 1] = starts[:cap + 1]
                    stats, starts, cap = grown, grown_starts, 2 * cap
                n_regions += 1
                start = top
                starts[n_regions - 1] = top
                top = _flood(image, levels, labels, stack, top, v0, u0, n_regions)
                _measure(image, background_at(background, float(u0), float(v0)), background.noise_dn, labels,
                         stack, start, top, v0, u0, stats[n_regions - 1])
                u0 = _next_seed(image, labels, words, levels, v0, u0 + 1, stop)
    starts[n_regions] = top
    return LabelledRegions(stats, starts, n_regions, top)


@njit(cache=True, nogil=True, inline="always")
def _add_candidate(out, label: int, region, fallback: float) -> None:
    """A region that may be a touching pair into its candidate row ``out``."""
    out[CANDIDATE_LABEL], out[CANDIDATE_U_PX], out[CANDIDATE_V_PX] = label, region[REGION_U_PX], region[REGION_V_PX]
    out[CANDIDATE_MUU_PX2], out[CANDIDATE_MVV_PX2] = region[REGION_MUU_PX2], region[REGION_MVV_PX2]
    out[CANDIDATE_MUV_PX2], out[CANDIDATE_FLUX_DN] = region[REGION_MUV_PX2], region[REGION_FLUX_DN]
    out[CANDIDATE_BACKGROUND_DN], out[CANDIDATE_FALLBACK] = region[REGION_BACKGROUND_DN], fallback


@njit(cache=True, nogil=True, inline="always")
def _blob_row(image, labels, label: int, region, l_big: float, l_small: float, elongation: float, streak: bool,
              fit_mode: int, background: BackgroundMap, out, work: FitWorkspace) -> bool:
    """A region's blob into its row ``out``: the centroid, refined where its
    shape allows (`mocaptools.detection.centres.refine_centre`). Returns whether the
    blob is kept: a region cut by the border needs a refined centre (its
    centroid is pulled inwards), and the centre must lie in the image."""
    h, w = image.shape
    size0 = math.sqrt(max(0.5 * (l_big + l_small) - 1.0 / 12.0, 0.01))
    background_dn = region[REGION_BACKGROUND_DN]
    out[BLOB_U_PX], out[BLOB_V_PX], out[BLOB_SIZE_PX] = region[REGION_U_PX], region[REGION_V_PX], size0
    out[BLOB_PEAK_DN], out[BLOB_FLUX_DN] = region[REGION_MAX_DN] - background_dn, region[REGION_FLUX_DN]
    out[BLOB_AREA_PX], out[BLOB_ELONGATION], out[BLOB_FITTED] = region[REGION_AREA_PX], elongation, 0.0
    out[BLOB_SATURATED] = 1.0 if region[REGION_N_SATURATED] > 0 else 0.0
    out[BLOB_STREAK] = 1.0 if streak else 0.0
    if refine_centre(image, labels, label, region, size0, elongation, streak, fit_mode, background, out, work):
        out[BLOB_FITTED] = 1.0
    if fit_mode != FIT_NEVER and region[REGION_N_BORDER] > 0 and out[BLOB_FITTED] == 0.0:
        return False
    return -0.5 <= out[BLOB_U_PX] <= w - 0.5 and -0.5 <= out[BLOB_V_PX] <= h - 0.5


@njit(cache=True, nogil=True)
def find_blobs(image, thresholds: Thresholds, background: BackgroundMap, min_area_px: int, max_area_px: int,
               max_elongation: float, fit_mode: int, labels, stack) -> Regions:
    """Steps 2-3 of `mocaptools.detection` for one frame: its regions, judged, as blob rows (compiled).

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8, C-contiguous
    thresholds : Thresholds
    background : BackgroundMap
    min_area_px, max_area_px : int
        Regions with fewer or more pixels (defects taken out) are rejected.
    max_elongation : float
        See `mocaptools.detection.pairs.region_kind`.
    fit_mode : int
        One of `mocaptools.detection.table`'s FIT_* codes.
    labels, stack
        As for `label_regions`; the caller clears the labels of
        ``stack[:n_visited]`` afterwards (`clear_labels`).

    Returns
    -------
    Regions
    """
    found = label_regions(image, thresholds, background, labels, stack)
    blobs = np.empty((found.n_regions, N_BLOB_FIELDS))
    candidates = np.empty((found.n_regions, N_CANDIDATE_FIELDS))
    n_blobs = n_candidates = 0
    work = fit_workspace(2 * MAX_HALF_WINDOW_PX + 1)
    for k in range(found.n_regions):
        region = found.stats[k]
        area = region[REGION_AREA_PX]
        if not (min_area_px <= area <= max_area_px and region[REGION_FLUX_DN] > 0):
            continue
        muu, mvv, muv = region[REGION_MUU_PX2], region[REGION_MVV_PX2], region[REGION_MUV_PX2]
        l_big, l_small = moment_eigenvalues(muu, mvv, muv)
        l_small = max(l_small, 1e-12)
        elongation = math.sqrt(l_big / l_small)
        kind = region_kind(image, labels, k + 1, stack, found.starts[k], found.starts[k + 1], region, muu, mvv, muv,
                           l_big, l_small, elongation, max_elongation, fit_mode)
        if kind == REJECTED:
            continue
        if kind == PAIR or kind == PAIR_OR_BLOB:
            _add_candidate(candidates[n_candidates], k + 1, region, -1.0 if kind == PAIR else float(n_blobs))
            n_candidates += 1
            if kind == PAIR:
                continue
        if _blob_row(image, labels, k + 1, region, l_big, l_small, elongation, kind == STREAK, fit_mode, background,
                     blobs[n_blobs], work):
            n_blobs += 1
        elif kind == PAIR_OR_BLOB:
            candidates[n_candidates - 1, CANDIDATE_FALLBACK] = -1.0       # neither two blobs nor one
    return Regions(blobs[:n_blobs], candidates[:n_candidates], found.n_visited)


@njit(cache=True, nogil=True)
def clear_labels(labels, stack, n_visited: int) -> None:
    """Set the labels of the pixels ``stack[:n_visited]`` back to zero (compiled).

    Parameters
    ----------
    labels : ndarray, shape (h, w), int32
    stack : ndarray, shape (>= n_visited,), int64
        Pixels as ``v << 32 | u``.
    n_visited : int
    """
    for k in range(n_visited):
        q = stack[k]
        labels[q >> 32, q & 0xFFFFFFFF] = 0
