"""A frame's background and noise, as the detector estimates them, and its thresholds.

Owns step 1 of `mocaptools.detection` and the threshold of step 2:

- `estimate_background`: one level and one noise for a whole frame (the
  median and interquartile range of every 4th row and column);
- `background_map`: the local map the detector uses. Every 4th pixel of
  every 4th row goes into the histogram of its 64 x 64 tile; the map is the
  tiles' medians (values spread uniformly over each DN bin, so the 8-bit
  rounding does not quantise the estimate) interpolated bilinearly between
  the tiles' centres, and the noise the median over the tiles of their
  interquartile range. The same pass takes the maximum of each row's
  64-pixel segments. A local map, not one level: a background that varies
  over the frame (vignetting, a lamp's glow, 5-40 DN) would flood a global
  threshold;
- `block_levels`: the threshold of each 8 x 8 block (the map at its centre
  plus 5.5 noise sigmas, or a given level), and each band's lowest, which
  lets the region search skip segments that hold no blob.

The kernels are compiled with numba (``cache=True``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .table import SATURATED_DN, check_image

MIN_NOISE_DN = 0.5              # floor on the noise estimate (noise-free images)
BACKGROUND_STEP = 4             # `detect` estimates the background from every 4th row and column
TILE_PX = 64                    # the background is the median of 64 x 64 tiles, interpolated
BLOCK_PX = 8                    # thresholds are constant over 8 x 8 blocks (one 8-pixel word of a row)
MIN_TILE_SAMPLES = 16           # tiles with fewer samples take the frame's median
_QUARTILES = np.array([0.25, 0.5, 0.75])


class BackgroundMap(NamedTuple):
    """A frame's background map and noise (`background_map`).

    Attributes
    ----------
    tiles_dn : ndarray, shape (ty, tx), float64
        The median of each TILE_PX x TILE_PX tile (the last row and column of
        tiles cut by the frame's edge).
    u_centres_px, v_centres_px : ndarray, shape (tx,) and (ty,), float64
        The tiles' centres along ``u`` and ``v``; the map is bilinear between them
        and constant beyond the outer ones.
    noise_dn : float
        The noise's sigma: the median over the tiles of their interquartile
        range / 1.349, at least MIN_NOISE_DN.
    """

    tiles_dn: np.ndarray
    u_centres_px: np.ndarray
    v_centres_px: np.ndarray
    noise_dn: float


class Thresholds(NamedTuple):
    """A frame's threshold levels (`block_levels`): a pixel above its block's level counts.

    Attributes
    ----------
    level_dn : ndarray, shape (by, bx), int32
        The level of each BLOCK_PX x BLOCK_PX block.
    band_min_dn : ndarray, shape (by, n_segments), int32
        The lowest level over each segment of TILE_PX columns of each band of
        BLOCK_PX rows.
    segment_max_dn : ndarray, shape (by, n_segments), uint8
        The brightest pixel of each segment of TILE_PX columns of each band of
        BLOCK_PX rows (a segment not above its lowest level holds no region's
        pixel).
    """

    level_dn: np.ndarray
    band_min_dn: np.ndarray
    segment_max_dn: np.ndarray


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


@njit(cache=True, nogil=True)
def _background(image: np.ndarray, step: int) -> tuple[float, float]:
    """`estimate_background`, compiled."""
    h, w = image.shape
    counts = np.zeros(256, dtype=np.int64)
    first = step // 2
    n = 0
    for v in range(h):
        row = image[v]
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

    Raises
    ------
    ShapeError
        If ``image`` is not a 2D uint8 array.
    """
    background, noise = _background(check_image(image), int(step))
    return float(background), float(noise)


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
def background_at(background: BackgroundMap, u_px: float, v_px: float) -> float:
    """The background map at a point (compiled).

    Parameters
    ----------
    background : BackgroundMap
    u_px, v_px : float
        The point.

    Returns
    -------
    float
        The map there, DN: bilinear between the tiles' medians.
    """
    tiles = background.tiles_dn
    if tiles.shape[1] == 1:
        tu, fu = 0, 0.0
    else:
        tu, fu = _interp_index(background.u_centres_px, u_px)
    if tiles.shape[0] == 1:
        tv, fv = 0, 0.0
    else:
        tv, fv = _interp_index(background.v_centres_px, v_px)
    u1 = min(tu + 1, tiles.shape[1] - 1)
    v1 = min(tv + 1, tiles.shape[0] - 1)
    top = (1.0 - fu) * tiles[tv, tu] + fu * tiles[tv, u1]
    bottom = (1.0 - fu) * tiles[v1, tu] + fu * tiles[v1, u1]
    return (1.0 - fv) * top + fv * bottom


@njit(cache=True, nogil=True, inline="always")
def background_slope(background: BackgroundMap, u_px: float, v_px: float):
    """The background map's slope at a point (compiled): central differences one pixel to each side.

    Parameters
    ----------
    background : BackgroundMap
    u_px, v_px : float
        The point.

    Returns
    -------
    du_dn, dv_dn : float
        The map's change per pixel along ``u`` and along ``v``, DN.
    """
    gu = 0.5 * (background_at(background, u_px + 1.0, v_px) - background_at(background, u_px - 1.0, v_px))
    gv = 0.5 * (background_at(background, u_px, v_px + 1.0) - background_at(background, u_px, v_px - 1.0))
    return gu, gv


@njit(cache=True, nogil=True, inline="always")
def _samples(start: int, stop: int, first: int, step: int) -> int:
    """How many of ``first, first + step, ...`` lie in ``[start, stop)``."""
    if stop <= first:
        return 0
    lo = max(start, first)
    return (stop - 1 - first) // step - (lo - 1 - first) // step if lo > first else (stop - 1 - first) // step + 1


@njit(cache=True, nogil=True)
def _scan_bands(image, step: int, segment_max, hist) -> None:
    """The one pass over the frame, band after band of BLOCK_PX rows: the
    maxima of the bands' segments of TILE_PX columns into ``segment_max``
    (n_bands, n_segments), and every ``step``-th pixel of every ``step``-th row
    into the histogram of its tile (``hist`` (n_tiles, 256))."""
    h, w = image.shape
    tx = (w + TILE_PX - 1) // TILE_PX
    first = step // 2
    top = np.empty(w, dtype=np.uint8)           # the band's column maxima
    for b in range((h + BLOCK_PX - 1) // BLOCK_PX):
        v0 = b * BLOCK_PX
        if v0 + BLOCK_PX <= h and BLOCK_PX == 8:     # whole rows at a time: loops the compiler vectorises
            r0, r1, r2, r3 = image[v0], image[v0 + 1], image[v0 + 2], image[v0 + 3]
            r4, r5, r6, r7 = image[v0 + 4], image[v0 + 5], image[v0 + 6], image[v0 + 7]
            for u in range(w):
                top[u] = max(max(max(r0[u], r1[u]), max(r2[u], r3[u])), max(max(r4[u], r5[u]), max(r6[u], r7[u])))
        else:
            top[:] = image[v0]
            for v in range(v0 + 1, min(v0 + BLOCK_PX, h)):
                row = image[v]
                for u in range(w):
                    top[u] = max(top[u], row[u])
        for t in range(tx):
            most = np.uint8(0)
            for u in range(t * TILE_PX, min((t + 1) * TILE_PX, w)):
                most = max(most, top[u])
            segment_max[b, t] = most
        for v in range(v0, min(v0 + BLOCK_PX, h)):
            if v >= first and (v - first) % step == 0:
                row = image[v]
                tile_row = hist[(v // TILE_PX) * tx:]
                for u in range(first, w, step):
                    tile_row[u // TILE_PX, row[u]] += 1


@njit(cache=True, nogil=True)
def background_map(image, step: int, segment_max, hist) -> BackgroundMap:
    """The frame's background map and noise, and the maxima of its bands' segments, in one pass (compiled).

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8, C-contiguous
    step : int
        Every ``step``-th pixel of every ``step``-th row is sampled.
    segment_max : ndarray, shape (n_bands, n_segments), uint8
        Filled with the maximum of each segment of TILE_PX columns of each band
        of BLOCK_PX rows (the last ones cut by the frame's edges).
    hist : ndarray, shape (>= n_tiles, 256), uint16
        Scratch for the tiles' histograms: zero on entry and on return.

    Returns
    -------
    BackgroundMap
        Tiles with fewer than MIN_TILE_SAMPLES samples take the median of the
        others' medians (all of them, if none has enough: the frame's pixels,
        every one).
    """
    h, w = image.shape
    ty, tx = (h + TILE_PX - 1) // TILE_PX, (w + TILE_PX - 1) // TILE_PX
    first = step // 2
    _scan_bands(image, step, segment_max, hist)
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
    cx, cy = _tile_centres(w, TILE_PX), _tile_centres(h, TILE_PX)
    if n_good == 0:                         # a tiny frame: all of its pixels
        counts = np.zeros(256, dtype=np.int64)
        for v in range(h):
            for u in range(w):
                counts[image[v, u]] += 1
        q = _histogram_quantiles(counts, _QUARTILES)
        tiles[:] = q[1]
        return BackgroundMap(tiles, cx, cy, max((q[2] - q[0]) / 1.349, MIN_NOISE_DN))
    if n_good < ty * tx:
        fill = np.median(medians[:n_good])
        for t in range(ty * tx):
            if sparse[t]:
                tiles[t // tx, t % tx] = fill
    return BackgroundMap(tiles, cx, cy, max(np.median(spreads[:n_good]) / 1.349, MIN_NOISE_DN))


@njit(cache=True, nogil=True)
def block_levels(background: BackgroundMap, h: int, w: int, offset_dn: float, fixed_dn: float,
                 segment_max) -> Thresholds:
    """The threshold level of each 8 x 8 block of the frame (compiled).

    Parameters
    ----------
    background : BackgroundMap
    h, w : int
        The frame's shape.
    offset_dn : float
        The level is ``floor(background + offset_dn)``, the map taken at the
        block's centre (clamped to the frame), ...
    fixed_dn : float
        ... or ``floor(fixed_dn)`` everywhere when this is not NaN. Levels are
        at least -1 and at most SATURATED_DN.
    segment_max : ndarray, shape (n_bands, n_segments), uint8
        From `background_map`; carried along.

    Returns
    -------
    Thresholds
    """
    cx, cy = background.u_centres_px, background.v_centres_px
    tiles = background.tiles_dn
    by, bx = (h + BLOCK_PX - 1) // BLOCK_PX, (w + BLOCK_PX - 1) // BLOCK_PX
    per_segment = TILE_PX // BLOCK_PX
    levels = np.empty((by, bx), dtype=np.int32)
    band_min = np.full((by, (bx + per_segment - 1) // per_segment), 1 << 30, dtype=np.int32)
    if not math.isnan(fixed_dn):
        level = min(int(math.floor(max(fixed_dn, -1.0))), SATURATED_DN)
        levels[:] = level
        band_min[:] = level
        return Thresholds(levels, band_min, segment_max)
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
            line[t] = (1.0 - fv) * tiles[t0, t] + fv * tiles[t1, t] + offset_dn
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
    return Thresholds(levels, band_min, segment_max)
