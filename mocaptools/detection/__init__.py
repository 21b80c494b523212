"""Bright blobs in a mono8 frame -> sub-pixel marker centroids: `detect` and `detect_centres`.

This module owns the detector's interface (`Blobs`, `detect`,
`detect_centres`) and the one compiled call per frame that runs the
pipeline; each step lives in its own module:

1. Background map and noise (`mocaptools.detection.background`): from a subsample of
   the frame (every 4th row and column), the median of each 64 x 64 tile,
   interpolated bilinearly between the tiles' centres, and the noise as the
   median over the tiles of their interquartile range. A local map, not one
   level: a background that varies over the frame (vignetting, a lamp's glow,
   5-40 DN) would flood a global threshold.
2. Regions (`mocaptools.detection.regions`): pixels above ``background + 5.5
   noise`` (the map's value at the centre of their 8 x 8 block; or
   ``threshold_dn``), 8-connected, found by a flood fill that gathers each
   region's pixel count and background-subtracted intensity moments. Sensor
   defects are taken out as the fill meets them (`mocaptools.detection.defects`): a
   pixel brighter than light through the optics allows, and two adjacent
   pixels far brighter than the ring around them, are hot or stuck pixels,
   whether alone or beside a blob.
3. Rejection by area (``[min_area_px, max_area_px]``) and shape
   (`mocaptools.detection.pairs`). A region more elongated than ``max_elongation``
   is one marker's motion blur or two markers' touching blobs: a streak is one
   blob, centred at its middle (the mid-exposure position); two blobs are
   split; other elongated shapes are rejected.
4. Estimation (`mocaptools.detection.centres`): a least-squares fit of a
   pixel-integrated 2D Gaussian (`mocaptools.detection.gaussfit`) to a square window
   around round blobs (Gaussian blobs, blurred disks, saturated disks fitted
   on their unsaturated wings), or a windowed centroid for streaks, slightly
   elongated saturated blobs and large saturated ones. A fit that fails
   falls back to the centroid, except for a region touching the border,
   which is dropped. Touching pairs are fitted as two Gaussians of one sigma
   (`mocaptools.detection.pairs.split_pairs`); a split that does not fit keeps the
   region as one blob when it is no more elongated than 2, else drops it.

The kernels pass rows whose fields `mocaptools.detection.table` names.

On isolated simulated Gaussian blobs (sigma 0.6-3 px, read noise 1-4 DN) the
fitted centres reach the Cramer-Rao bound of the pixel-integrated Gaussian,
about ``sqrt(2 / pi) * noise / amplitude`` px per axis; the plain centroid of
the thresholded region is 3-20 times worse. On disks drawn by
`mocaptools.imaging` (radius 0.5-8 px, unsaturated to 15 times saturated,
streaks up to 8 px) the mean error over sub-pixel phases and orientations is
below 0.01 px and the systematic error at any phase mostly below 0.05 px
(``benchmarks/detection.py``).

The hot loops are compiled with numba (``cache=True``: the first run after
an install compiles them once, in about a minute; later processes load them)
and run as one call per frame. numba's cache of a kernel holds the kernels it
calls from other modules as they were when it was compiled: after editing a
kernel, delete ``mocaptools/__pycache__``. `detect_centres`, for callers that
need only the centres, gives the same centres without building `Blobs`.

Pixel convention as OpenCV: ``(0, 0)`` is the centre of the top-left pixel,
``u`` the column and ``v`` the row.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from .background import BACKGROUND_STEP, BLOCK_PX, TILE_PX, background_map, block_levels, estimate_background
from .gaussfit import fit_gaussians
from .pairs import split_pairs
from .regions import clear_labels, find_blobs
from .table import (BLOB_AREA_PX, BLOB_ELONGATION, BLOB_FITTED, BLOB_FLUX_DN, BLOB_PEAK_DN, BLOB_SATURATED,
                    BLOB_SIZE_PX, BLOB_STREAK, BLOB_U_PX, BLOB_V_PX, CANDIDATE_FALLBACK, FIT_CODES, N_BLOB_FIELDS,
                    SATURATED_DN, THRESHOLD_SIGMAS, check_image)

log = logging.getLogger(__name__)

__all__ = ["Blobs", "detect", "detect_centres", "estimate_background", "fit_gaussians", "SATURATED_DN",
           "THRESHOLD_SIGMAS"]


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
        """No blobs.

        Returns
        -------
        Blobs
            Every array of length 0 with the right trailing shape and dtype.
        """
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z.copy(), z.copy(), np.zeros(0, dtype=np.int64), z.copy(),
                   np.zeros(0, dtype=bool), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool))


class _Scratch(NamedTuple):
    """A thread's scratch for `_frame_table`, kept between calls on frames of one shape."""

    labels: np.ndarray          # (h, w) int32, all zero between calls
    stack: np.ndarray           # (h * w,) int64
    hist: np.ndarray            # (n_tiles, 256) uint16 tile histograms, all zero between calls


_buffers = threading.local()


def _scratch(shape: tuple[int, int]) -> _Scratch:
    """This thread's scratch for frames of ``shape``."""
    scratch = getattr(_buffers, "scratch", None)
    if scratch is None or scratch.labels.shape != shape:
        n_tiles = ((shape[0] + TILE_PX - 1) // TILE_PX) * ((shape[1] + TILE_PX - 1) // TILE_PX)
        scratch = _buffers.scratch = _Scratch(np.zeros(shape, dtype=np.int32),
                                              np.empty(shape[0] * shape[1], dtype=np.int64),
                                              np.zeros((n_tiles, 256), dtype=np.uint16))   # <= 256 samples a tile
    return scratch


@njit(cache=True, nogil=True)
def _merge_split(blobs, candidates, split):
    """The frame's table of blobs (N_BLOB_FIELDS, k): the regions' blob rows, less
    those standing for pairs that were split, then the blobs split from them."""
    keep = np.ones(len(blobs), dtype=np.bool_)
    for k in range(len(candidates)):
        if split.ok[k] and candidates[k, CANDIDATE_FALLBACK] >= 0:
            keep[int(candidates[k, CANDIDATE_FALLBACK])] = False      # split: not one blob after all
    n = 0
    for k in range(len(blobs)):
        n += keep[k]
    table = np.empty((N_BLOB_FIELDS, n + len(split.blobs)))
    m = 0
    for k in range(len(blobs)):
        if keep[k]:
            table[:, m] = blobs[k]
            m += 1
    for k in range(len(split.blobs)):
        table[:, n + k] = split.blobs[k]
    return table


@njit(cache=True, nogil=True)
def _frame_table(image, threshold_dn: float, min_area_px: int, max_area_px: int, max_elongation: float,
                 fit_mode: int, labels, stack, hist):
    """Steps 1-4 and the splitting of touching pairs for one frame, in one call.

    ``threshold_dn`` NaN: the default threshold. Returns the blobs as a table
    (N_BLOB_FIELDS, k), one column per blob and one row per field
    (``BLOB_U_PX .. BLOB_STREAK``): the regions' blobs, then those split from
    touching pairs. ``labels`` and ``hist`` are zero on entry and on return.
    """
    h, w = image.shape
    segment_max = np.empty(((h + BLOCK_PX - 1) // BLOCK_PX, (w + TILE_PX - 1) // TILE_PX), dtype=np.uint8)
    background = background_map(image, BACKGROUND_STEP, segment_max, hist)
    thresholds = block_levels(background, h, w, THRESHOLD_SIGMAS * background.noise_dn, threshold_dn, segment_max)
    found = find_blobs(image, thresholds, background, min_area_px, max_area_px, max_elongation, fit_mode,
                       labels, stack)
    if len(found.candidates) == 0:
        clear_labels(labels, stack, found.n_visited)
        return np.ascontiguousarray(found.blobs.T)
    # two markers whose blobs touch: split them into two fitted blobs where that fits
    split = split_pairs(image, labels, found.candidates, background.noise_dn)
    clear_labels(labels, stack, found.n_visited)
    return _merge_split(found.blobs, found.candidates, split)


def _detect_table(image, threshold_dn, min_area_px, max_area_px, max_elongation, fit) -> np.ndarray:
    """`detect` up to its table of blobs (N_BLOB_FIELDS, k); see `_frame_table`."""
    if fit not in FIT_CODES:
        raise ValueError(f"Expected `fit` to be one of {tuple(FIT_CODES)}, got {fit!r}.")
    image = check_image(image)
    if threshold_dn is None:
        threshold_dn = math.nan
    elif not np.isfinite(threshold_dn):
        raise ValueError(f"Expected `threshold_dn` to be a finite number of DN, got {threshold_dn!r}.")
    scratch = _scratch(image.shape)
    try:
        return _frame_table(image, float(threshold_dn), int(min_area_px), int(max_area_px), float(max_elongation),
                            FIT_CODES[fit], scratch.labels, scratch.stack, scratch.hist)
    except BaseException:
        scratch.labels[:] = 0
        scratch.hist[:] = 0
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
    return Blobs(table[BLOB_U_PX:BLOB_V_PX + 1].T.copy(), table[BLOB_SIZE_PX], table[BLOB_PEAK_DN],
                 table[BLOB_FLUX_DN], table[BLOB_AREA_PX].astype(np.int64), table[BLOB_ELONGATION],
                 table[BLOB_FITTED] > 0, table[BLOB_SATURATED] > 0, table[BLOB_STREAK] > 0)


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
    table = _detect_table(image, threshold_dn, min_area_px, max_area_px, max_elongation, fit)
    return table[BLOB_U_PX:BLOB_V_PX + 1].T.copy()
