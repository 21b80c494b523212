"""What the detection kernels share: the frame check, the saturation level and
default threshold, the fit modes, and the layouts of the rows they pass.

The compiled kernels (numba) pass float64 rows, not objects; the constants
here name their fields:

- a blob row (``BLOB_*``, N_BLOB_FIELDS fields): one accepted blob, the fields
  of `mocaptools.detection.Blobs` (a frame's table of blobs holds them as
  columns, one row per field);
- a region row (``REGION_*``, N_REGION_FIELDS): the statistics of one
  8-connected region of pixels above the threshold, gathered by the flood fill
  (`mocaptools.detection.regions`) and judged afterwards;
- a candidate row (``CANDIDATE_*``, N_CANDIDATE_FIELDS): an elongated region
  that may be two touching blobs, to be split (`mocaptools.detection.pairs`), and
  the blob row that stands for it if the split fails.

Pixel convention as OpenCV: ``(0, 0)`` is the centre of the top-left pixel,
``u`` the column and ``v`` the row; second moments are in px**2.
"""

from __future__ import annotations

import numpy as np

from ..errors import ShapeError

SATURATED_DN = 255
THRESHOLD_SIGMAS = 5.5          # threshold = background + THRESHOLD_SIGMAS * noise
DEFECT_LABEL = -1               # the label of pixels judged sensor defects

# where to estimate the centre beyond the region's centroid (`mocaptools.detection.detect`'s `fit`)
FIT_AUTO, FIT_ALWAYS, FIT_NEVER = 0, 1, 2
FIT_CODES = {"auto": FIT_AUTO, "always": FIT_ALWAYS, "never": FIT_NEVER}

# a blob row: centre (px), Gaussian sigma (px), amplitude and flux above the background (DN),
# pixels above the threshold, elongation, and three flags (1.0 or 0.0)
(BLOB_U_PX, BLOB_V_PX, BLOB_SIZE_PX, BLOB_PEAK_DN, BLOB_FLUX_DN, BLOB_AREA_PX, BLOB_ELONGATION, BLOB_FITTED,
 BLOB_SATURATED, BLOB_STREAK) = range(10)
N_BLOB_FIELDS = 10

# a region row: its pixels (defects taken out), their background-subtracted intensity summed,
# its intensity centroid and second moments (each pixel a unit square), its brightest pixel's
# value, its pixels on the image border, its bounding box (inclusive), its saturated pixels,
# and the background map at its seed pixel
(REGION_AREA_PX, REGION_FLUX_DN, REGION_U_PX, REGION_V_PX, REGION_MUU_PX2, REGION_MVV_PX2, REGION_MUV_PX2,
 REGION_MAX_DN, REGION_N_BORDER, REGION_U_MIN, REGION_U_MAX, REGION_V_MIN, REGION_V_MAX, REGION_N_SATURATED,
 REGION_BACKGROUND_DN) = range(15)
N_REGION_FIELDS = 15

# a candidate row: the region's label, centroid, second moments, flux and background (as in its
# region row), and the index of the blob row kept if the split fails (-1: none)
(CANDIDATE_LABEL, CANDIDATE_U_PX, CANDIDATE_V_PX, CANDIDATE_MUU_PX2, CANDIDATE_MVV_PX2, CANDIDATE_MUV_PX2,
 CANDIDATE_FLUX_DN, CANDIDATE_BACKGROUND_DN, CANDIDATE_FALLBACK) = range(9)
N_CANDIDATE_FIELDS = 9


def check_image(image) -> np.ndarray:
    """The frame as a C-contiguous mono8 array, or the error that says what is wrong with it.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
        A frame, any strides.

    Returns
    -------
    ndarray, shape (h, w), uint8
        ``image`` itself when C-contiguous, else a contiguous copy.

    Raises
    ------
    ShapeError
        If ``image`` is not a numpy array, not 2D, not uint8 or has no pixel.
    """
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
