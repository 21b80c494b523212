"""Telling sensor defects (hot and stuck pixels) from light through the optics.

Used in two places of `mocaptools.detection`:

- during the flood fill (`mocaptools.detection.regions`): a pixel brighter than a
  point source through the optics allows (more than SPIKE_RATIO times its two
  neighbours' excess along its row or its column, plus a margin;
  `is_spike`), and a 2-pixel region far brighter than the ring around it
  (`is_defect_pair`), are defects, whether alone or beside a blob;
- after a Gaussian fit (`mocaptools.detection.centres`): the region's pixels that
  stand far above the fitted model (`drop_outliers`) are hot pixels whose
  neighbours a blob lights, which the first test cannot tell; the window is
  fitted again without them.

(`mocaptools.imaging.PixelDefects` draws such defects into simulated frames.)
The kernels are compiled with numba (``cache=True``).
"""

from __future__ import annotations

import math

from numba import njit

SPIKE_RATIO = 3.2               # a pixel brighter than this times its 2 neighbours' excess along a row or column ...
SPIKE_SIGMAS = 6.0              # ... plus this many noise sigmas is a defect, not light through the optics
DEFECT_PAIR_RATIO = 3.5         # two pixels brighter than this times their ring's excess: defects
OUTLIER_SIGMAS = 6.0            # a pixel this many noise sigmas ...
OUTLIER_FRACTION = 0.5          # ... plus this fraction of the model above the fitted Gaussian is a defect
OUTLIER_FRACTION_SATURATED = 1.0    # (a saturated blob's Gaussian fits its wings only roughly)


@njit(cache=True, nogil=True, inline="always")
def _excess(image, v: int, u: int, background: float) -> float:
    """Pixel ``(v, u)``'s value above ``background`` (0 outside the image or below it)."""
    h, w = image.shape
    if v < 0 or v >= h or u < 0 or u >= w:
        return 0.0
    return max(float(image[v, u]) - background, 0.0)


@njit(cache=True, nogil=True, inline="always")
def is_spike(image, v: int, u: int, background_dn: float, noise_dn: float) -> bool:
    """Whether a pixel is brighter than any image through the optics allows (compiled).

    Through a Gaussian PSF the pixels of a point source factor into a row and
    a column profile, and along either a pixel holds at most 2.76 times the
    light of its two neighbours for a PSF sigma of 0.45 px (2.0 for 0.5 px,
    1.5 for 0.6 px; the worst case is a source at the pixel's centre, and a
    disk, a streak or any other light through the optics is a sum of such
    sources, so no worse). A pixel above SPIKE_RATIO times the excess of its
    two neighbours along its row or along its column (plus a margin for the
    noise) is a hot or stuck pixel, even when it sits beside a blob that
    lights its other neighbours.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
    v, u : int
        The pixel (row, column).
    background_dn, noise_dn : float
        The background there and the frame's noise sigma.

    Returns
    -------
    bool
    """
    e = float(image[v, u]) - background_dn
    if e <= SPIKE_SIGMAS * noise_dn:
        return False
    along_column = _excess(image, v - 1, u, background_dn) + _excess(image, v + 1, u, background_dn)
    along_row = _excess(image, v, u - 1, background_dn) + _excess(image, v, u + 1, background_dn)
    return e > SPIKE_RATIO * min(along_column, along_row) + SPIKE_SIGMAS * noise_dn


@njit(cache=True, nogil=True)
def is_defect_pair(image, pixels, background_dn: float, noise_dn: float) -> bool:
    """Whether a 2-pixel region is two adjacent defects (compiled).

    Their excess is above DEFECT_PAIR_RATIO times that of the pixels around
    them (plus a margin for the noise): a source through the optics lights its
    surroundings.

    Parameters
    ----------
    image : ndarray, shape (h, w), uint8
    pixels : ndarray, shape (2,), int64
        The two pixels as ``v << 32 | u``.
    background_dn, noise_dn : float
        The background there and the frame's noise sigma.

    Returns
    -------
    bool
    """
    v1, u1 = pixels[0] >> 32, pixels[0] & 0xFFFFFFFF
    v2, u2 = pixels[1] >> 32, pixels[1] & 0xFFFFFFFF
    inner = _excess(image, v1, u1, background_dn) + _excess(image, v2, u2, background_dn)
    ring = 0.0
    n_ring = 0
    for v in range(min(v1, v2) - 1, max(v1, v2) + 2):
        for u in range(min(u1, u2) - 1, max(u1, u2) + 2):
            if (v == v1 and u == u1) or (v == v2 and u == u2):
                continue
            ring += _excess(image, v, u, background_dn)
            n_ring += 1
    return inner > DEFECT_PAIR_RATIO * ring + SPIKE_SIGMAS * noise_dn * math.sqrt(2.0 + n_ring)


@njit(cache=True, nogil=True)
def drop_outliers(y, wt, p, ex, ey, labels, label: int, u0: int, v0: int, u_min: int, u_max: int, v_min: int,
                  v_max: int, noise_dn: float, fraction: float) -> int:
    """Take the pixels standing far above a fitted Gaussian out of its window (compiled).

    A pixel of the region stands out when it is above the model by more than
    OUTLIER_SIGMAS noise sigmas plus ``fraction`` of the model's light there:
    a hot pixel beside a blob, whose neighbours the blob lights so that
    `is_spike` cannot tell.

    Parameters
    ----------
    y : ndarray, shape (n, n), float64
        The window's pixel values.
    wt : ndarray, shape (n, n), bool
        The pixels fitted; those standing out are set False.
    p : ndarray, shape (5,)
        The fit: ``u, v, sigma, flux, background`` (window coordinates).
    ex, ey : ndarray, shape (n,)
        The model's edge terms along ``u`` and ``v`` at ``p``.
    labels : ndarray, shape (h, w), int32
        The frame's region labels; only pixels labelled ``label`` are judged.
    u0, v0 : int
        The window's top-left pixel in the frame.
    u_min, u_max, v_min, v_max : int
        The region's bounding box in the frame (inclusive).
    noise_dn, fraction : float
        The frame's noise sigma; the share of the model allowed above it.

    Returns
    -------
    int
        How many pixels were taken out.
    """
    n = y.shape[0]
    f, b = p[3], p[4]
    margin = OUTLIER_SIGMAS * noise_dn
    count = 0
    for i in range(max(v_min - v0, 0), min(v_max - v0 + 1, n)):
        r = v0 + i
        for j in range(max(u_min - u0, 0), min(u_max - u0 + 1, n)):
            c = u0 + j
            if not wt[i, j] or labels[r, c] != label:
                continue
            model = f * ey[i] * ex[j]
            if y[i, j] - b - model > margin + fraction * max(model, 0.0):
                wt[i, j] = False
                count += 1
    return count
