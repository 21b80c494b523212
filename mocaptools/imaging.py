"""Image formation of an optical motion-capture camera: marker disks, noise, defects, background.

A retroreflective sphere seen by a camera with a ring light images as a
uniformly bright disk (a flat top) whose radius follows its distance. The
optics blur it with a Gaussian point spread function (PSF) of sigma
``blur_sigma_px``, each pixel integrates the light over its area, and a small
part of the light is scattered into a broad faint halo around the blob. A
marker that moves during the exposure leaves the mean of its images over the
exposure's path.

`render_disks` draws this exactly up to a quadrature: the disk is cut into
horizontal strips at the nodes of a midpoint rule in ``theta`` (``y = R sin
theta``, so the strips are dense where the disk's edge is steep); each strip
``[x_c - R cos theta, x_c + R cos theta]`` blurred by the Gaussian is integrated
over each pixel along the row as differences of the primitive of the normal
distribution function at the pixels' edges, and along the column as
differences of the normal distribution function (both from tables in steps
of sigma / 32, linearly interpolated: errors ~3e-5 of a pixel's value). The
rule holds the disk's area exactly for any number of strips, and the
differences telescope, so the flux of a disk inside the image is conserved to
rounding; the image of a still disk is symmetric about its centre to
rounding; the strips lie at most
1.2 PSF sigmas apart, where the rule's error is below ~3e-5 of the peak.

`expose` turns the signal into a mono8 frame (shot noise, read noise,
background, rounding, saturation at 255), `PixelDefects` holds a camera's hot
and stuck pixels, and `background_field` a slowly varying background level
(vignetting and the glow of a lamp, drifting in time).

Pixel convention as OpenCV: ``(0, 0)`` is the centre of the top-left pixel,
``u`` the column and ``v`` the row; pixel ``(u, v)`` covers
``[u - 1/2, u + 1/2] x [v - 1/2, v + 1/2]``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
from numba import njit

from .errors import ShapeError

__all__ = ["render_disks", "expose", "PixelDefects", "BackgroundParams", "background_field"]

SATURATED_DN = 255
PSF_CUT_SIGMAS = 4.5            # the PSF and the halo are truncated this many sigmas out
STRIP_SPACING_SIGMAS = 1.2      # the strips of a disk are at most this many PSF sigmas apart
MIN_STRIPS = 4
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


# -- disks ----------------------------------------------------------------------

TABLE_STEPS_PER_SIGMA = 32      # the PSF's tables: linear interpolation on steps of sigma / 32


@njit(cache=True, nogil=True)
def _tables(s: float):
    """Tables of ``Phi(t / s)`` and of ``integral_{-inf}^{t} Phi(x / s) dx = t Phi(t / s) + s phi(t / s)``
    on ``t = -PSF_CUT_SIGMAS s .. PSF_CUT_SIGMAS s`` in steps of ``s / TABLE_STEPS_PER_SIGMA``
    (a grid symmetric about 0, so that interpolated values keep ``ramp(-t) = ramp(t) - t``)."""
    half = int(PSF_CUT_SIGMAS * TABLE_STEPS_PER_SIGMA)
    cdf = np.empty(2 * half + 1)
    ramp = np.empty(2 * half + 1)
    for i in range(2 * half + 1):
        a = (i - half) / TABLE_STEPS_PER_SIGMA
        c = 0.5 * (1.0 + math.erf(a * _INV_SQRT2))
        cdf[i] = c
        ramp[i] = s * (a * c + _INV_SQRT_2PI * math.exp(-0.5 * a * a))
    return cdf, ramp


@njit(cache=True, nogil=True, inline="always")
def _interpolate_table(table, t: float, reach: float, inv_step: float, far_right: float) -> float:
    """A `_tables` table (on ``-reach .. reach`` in steps of ``1 / inv_step``, pixels) linearly
    interpolated at the offset ``t`` pixels: 0 left of ``-reach``, ``far_right`` right of ``reach``."""
    if t <= -reach:
        return 0.0
    if t >= reach:
        return far_right
    x = (t + reach) * inv_step
    i = min(int(x), len(table) - 2)
    f = x - i
    return table[i] + f * (table[i + 1] - table[i])


@njit(cache=True, nogil=True, inline="always")
def _pixel_span(lo: float, hi: float, reach: float, n: int) -> tuple[int, int]:
    """The first and last pixel (of ``n``) within ``reach`` of ``[lo, hi]``; first > last when none."""
    return max(int(math.floor(lo - reach + 0.5)), 0), min(int(math.floor(hi + reach + 0.5)), n - 1)


@njit(cache=True, nogil=True, inline="always")
def _pixel_integrals(out, first: int, last: int, centre: float, weight: float, cdf, reach: float,
                     inv_step: float) -> None:
    """``out[first..last]``: ``weight`` times each pixel's integral of a Gaussian at ``centre``
    (``cdf`` its `_tables` cumulative), as differences at the pixels' edges."""
    c_lo = _interpolate_table(cdf, first - 0.5 - centre, reach, inv_step, 1.0)
    for i in range(first, last + 1):
        c_hi = _interpolate_table(cdf, i + 0.5 - centre, reach, inv_step, 1.0)
        out[i] = weight * (c_hi - c_lo)
        c_lo = c_hi


@njit(cache=True, nogil=True, inline="always")
def _add_outer(image, i0: int, i1: int, j0: int, j1: int, row, col) -> None:
    """``image[i, j] += row[i] * col[j]`` over the window (rows of zero weight skipped)."""
    for i in range(i0, i1 + 1):
        a = row[i]
        if a == 0.0:
            continue
        line = image[i]
        for j in range(j0, j1 + 1):
            line[j] += a * col[j]


@njit(cache=True, nogil=True)
def _add_strip(image, x_lo: float, x_hi: float, y0: float, s: float, weight: float, col, row, cdf, ramp) -> None:
    """Add ``weight`` times the pixel integrals of a line source of unit density
    on ``[x_lo, x_hi] x {y0}`` blurred by a Gaussian of sigma ``s`` (``cdf`` and
    ``ramp`` its `_tables`); ``col`` and ``row`` are scratch vectors of at least
    the image's width and height."""
    h, w = image.shape
    reach = PSF_CUT_SIGMAS * s
    inv_step = TABLE_STEPS_PER_SIGMA / s
    j0, j1 = _pixel_span(x_lo, x_hi, reach, w)
    i0, i1 = _pixel_span(y0, y0, reach, h)
    if j0 > j1 or i0 > i1:
        return
    # along the row: the integral over each pixel of Phi((x - x_lo) / s) - Phi((x - x_hi) / s),
    # as differences of its primitive at the pixels' edges (they telescope: the flux is exact)
    edge = j0 - 0.5
    r_lo = (_interpolate_table(ramp, edge - x_lo, reach, inv_step, edge - x_lo)
            - _interpolate_table(ramp, edge - x_hi, reach, inv_step, edge - x_hi))
    for j in range(j0, j1 + 1):
        edge = j + 0.5
        r_hi = (_interpolate_table(ramp, edge - x_lo, reach, inv_step, edge - x_lo)
                - _interpolate_table(ramp, edge - x_hi, reach, inv_step, edge - x_hi))
        col[j] = r_hi - r_lo
        r_lo = r_hi
    _pixel_integrals(row, i0, i1, y0, weight, cdf, reach, inv_step)
    _add_outer(image, i0, i1, j0, j1, row, col)


@njit(cache=True, nogil=True)
def _add_gaussian(image, u: float, v: float, s: float, flux: float, col, row, cdf) -> None:
    """Add a pixel-integrated 2D Gaussian of sigma ``s`` (``cdf`` from its `_tables`) holding ``flux``."""
    h, w = image.shape
    reach = PSF_CUT_SIGMAS * s
    inv_step = TABLE_STEPS_PER_SIGMA / s
    j0, j1 = _pixel_span(u, u, reach, w)
    i0, i1 = _pixel_span(v, v, reach, h)
    if j0 > j1 or i0 > i1:
        return
    _pixel_integrals(col, j0, j1, u, 1.0, cdf, reach, inv_step)
    _pixel_integrals(row, i0, i1, v, flux, cdf, reach, inv_step)
    _add_outer(image, i0, i1, j0, j1, row, col)


HALO_SAMPLE_SIGMAS = 0.5        # a streak's halo is drawn at instants at most this many halo sigmas apart


@njit(cache=True, nogil=True)
def _render_disks(image, centres_px, radius_px, peak_dn, sigma_px, halo_fraction: float,
                  halo_sigma_px: float) -> None:
    """`render_disks` on validated arrays: ``centres_px`` (n, k, 2), ``radius_px``, ``peak_dn`` and
    ``sigma_px`` (n,)."""
    h, w = image.shape
    col = np.empty(w)
    row = np.empty(h)
    n, k = centres_px.shape[0], centres_px.shape[1]
    tables_sigma_px = -1.0
    cdf, ramp = _tables(1.0)
    halo_cdf, _ = _tables(halo_sigma_px)
    for m in range(n):
        r, s = radius_px[m], sigma_px[m]
        if s != tables_sigma_px:
            cdf, ramp = _tables(s)
            tables_sigma_px = s
        flux = peak_dn[m] * math.pi * r * r
        n_strips = max(MIN_STRIPS, int(math.ceil(math.pi * r / (STRIP_SPACING_SIGMAS * s))))
        d_theta = math.pi / n_strips
        # strip weights: surface brightness * dy / k, the disk keeping 1 - halo_fraction of the flux
        scale = peak_dn[m] * (1.0 - halo_fraction) / k * r * d_theta
        margin = r + 10.0 * s
        for q in range(k):
            u, v = centres_px[m, q, 0], centres_px[m, q, 1]
            if not (-margin < u < w + margin and -margin < v < h + margin):
                continue
            for a in range(n_strips):
                theta = -0.5 * math.pi + (a + 0.5) * d_theta
                half = r * math.cos(theta)
                _add_strip(image, u - half, u + half, v + r * math.sin(theta), s, scale * math.cos(theta),
                           col, row, cdf, ramp)
        if halo_fraction <= 0.0:
            continue
        # the halo at instants along the path (interpolated between the k), dense enough for its width
        length = 0.0
        for q in range(1, k):
            length += math.hypot(centres_px[m, q, 0] - centres_px[m, q - 1, 0],
                                 centres_px[m, q, 1] - centres_px[m, q - 1, 1])
        n_halo = min(k, int(math.ceil(length / (HALO_SAMPLE_SIGMAS * halo_sigma_px))) + 1)
        for q in range(n_halo):
            x = q * (k - 1) / (n_halo - 1) if n_halo > 1 else 0.5 * (k - 1)
            i = min(int(x), k - 1)
            f = x - i
            j = min(i + 1, k - 1)
            u = (1.0 - f) * centres_px[m, i, 0] + f * centres_px[m, j, 0]
            v = (1.0 - f) * centres_px[m, i, 1] + f * centres_px[m, j, 1]
            _add_gaussian(image, u, v, halo_sigma_px, flux * halo_fraction / n_halo, col, row, halo_cdf)


def _as_per_disk(name: str, value, n: int) -> np.ndarray:
    out = np.asarray(value, dtype=np.float64)
    if out.ndim > 1 or (out.ndim == 1 and len(out) != n):
        raise ShapeError(f"Expected `{name}` to be a number or an array of shape ({n},), got shape {out.shape}.")
    return np.ascontiguousarray(np.broadcast_to(out, (n,)))


def render_disks(image: np.ndarray, centres_px: np.ndarray, radius_px, peak_dn, blur_sigma_px, *,
                 halo_fraction: float = 0.0, halo_sigma_px: float = 4.0) -> None:
    """Add blurred, pixel-integrated flat-top disks (marker images) to a float image, in place.

    Parameters
    ----------
    image : ndarray, shape (h, w), float32 or float64
        The signal, in DN; modified in place.
    centres_px : ndarray, shape (n, 2) or (n, k, 2)
        Disk centres, OpenCV pixel convention. ``(n, k, 2)``: each disk's centre
        at ``k`` equally spaced instants over the exposure (motion blur: the
        image is the mean of the ``k`` images; the middle of the path is the
        mid-exposure position).
    radius_px : float or ndarray, shape (n,)
        Disk radii in pixels, positive.
    peak_dn : float or ndarray, shape (n,)
        Surface brightness of each disk (the flat top's level before the blur,
        the halo and saturation), DN. A disk's flux is
        ``peak_dn * pi * radius_px**2`` DN (summed over all pixels when the disk
        lies inside the image).
    blur_sigma_px : float or ndarray, shape (n,)
        Sigma of the Gaussian PSF, pixels, positive.
    halo_fraction : float
        Fraction of the flux scattered into the halo, in [0, 1): the disk keeps
        ``1 - halo_fraction`` of it.
    halo_sigma_px : float
        Sigma of the halo (a Gaussian about the disk's centre), pixels.

    Raises
    ------
    ShapeError
        If ``image`` is not a 2D float array or the other arrays' shapes disagree.
    ValueError
        If a radius, sigma or the halo's parameters are out of range, or a value is not finite.

    Notes
    -----
    Parts of disks outside the image are clipped. The cost is about
    ``k * (2 + radius_px / blur_sigma_px)`` strips of ``(2 radius_px + 9
    blur_sigma_px) x 9 blur_sigma_px`` pixels per disk (plus a halo of
    ``(9 halo_sigma_px)**2`` pixels per instant when ``halo_fraction > 0``).
    """
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype not in (np.float32, np.float64):
        raise ShapeError(f"Expected `image` to be a float32 or float64 array of shape (h, w), got "
                         f"{getattr(image, 'dtype', type(image).__name__)} of shape {getattr(image, 'shape', None)}.")
    centres = np.asarray(centres_px, dtype=np.float64)
    if centres.ndim == 2 and centres.shape[1] == 2:
        centres = centres[:, None, :]
    if centres.ndim != 3 or centres.shape[2] != 2 or centres.shape[1] < 1:
        raise ShapeError(f"Expected `centres_px` to have shape (n, 2) or (n, k, 2) with k >= 1, got {centres.shape}.")
    n = centres.shape[0]
    radius = _as_per_disk("radius_px", radius_px, n)
    peak = _as_per_disk("peak_dn", peak_dn, n)
    sigma = _as_per_disk("blur_sigma_px", blur_sigma_px, n)
    if not (np.all(np.isfinite(centres)) and np.all(np.isfinite(peak))):
        raise ValueError("Expected `centres_px` and `peak_dn` to be finite.")
    if not np.all(radius > 0) or not np.all(np.isfinite(radius)):
        raise ValueError(f"Expected `radius_px` to be positive and finite, got {radius[~(radius > 0)][:3]} "
                         f"among others.")
    if not np.all(sigma > 0) or not np.all(np.isfinite(sigma)):
        raise ValueError("Expected `blur_sigma_px` to be positive and finite.")
    if not 0.0 <= halo_fraction < 1.0:
        raise ValueError(f"Expected `halo_fraction` in [0, 1), got {halo_fraction!r}.")
    if halo_fraction > 0 and not (halo_sigma_px > 0 and math.isfinite(halo_sigma_px)):
        raise ValueError(f"Expected `halo_sigma_px` to be positive, got {halo_sigma_px!r}.")
    if n == 0:
        return
    _render_disks(image, np.ascontiguousarray(centres), radius, peak, sigma, float(halo_fraction),
                  float(halo_sigma_px))


# -- exposure -------------------------------------------------------------------

POISSON_NORMAL_E = 12.0         # above this many electrons, shot noise by its normal approximation


@njit(cache=True, nogil=True)
def _lit_pixels(signal) -> np.ndarray:
    """Flat indices of the pixels with a positive signal."""
    n = 0
    for p in range(signal.size):
        n += signal[p] > 0
    out = np.empty(n, dtype=np.int64)
    n = 0
    for p in range(signal.size):
        if signal[p] > 0:
            out[n] = p
            n += 1
    return out


@njit(cache=True, nogil=True, inline="always")
def _to_dn(x: float) -> np.uint8:
    return np.uint8(min(max(np.rint(x), 0.0), 255.0))


@njit(cache=True, nogil=True)
def _compose(out, noise, read_noise: float, background, signal, lit, uniform, normal, gain: float) -> None:
    """``out = clip(rint(background + read_noise * noise + shot-noisy signal), 0, 255)``, all flat;
    ``background`` of length 1 (a level) or of the image's size; the shot noise of
    the ``lit`` pixels from ``uniform`` (Poisson by inversion up to
    POISSON_NORMAL_E electrons) or ``normal`` (its normal approximation above)."""
    if len(background) == 1:
        level = background[0]
        for p in range(noise.size):
            out[p] = _to_dn(level + read_noise * noise[p])
    else:
        for p in range(noise.size):
            out[p] = _to_dn(background[p] + read_noise * noise[p])
    one = len(background) == 1
    for q in range(len(lit)):
        p = lit[q]
        s = signal[p]
        if gain > 0.0:
            lam = s / gain
            if lam > POISSON_NORMAL_E:
                s = gain * (lam + math.sqrt(lam) * normal[q])
            else:
                term = math.exp(-lam)
                cum = term
                k = 0
                while uniform[q] > cum and k < 100:
                    k += 1
                    term *= lam / k
                    cum += term
                s = gain * k
        out[p] = _to_dn((background[0] if one else background[p]) + read_noise * noise[p] + s)


def expose(signal_dn: np.ndarray, rng: np.random.Generator, *, read_noise_dn: float, gain_dn_per_e: float,
           background_dn) -> np.ndarray:
    """A mono8 frame from the signal: shot noise, read noise, background, rounding, saturation.

    Parameters
    ----------
    signal_dn : ndarray, shape (h, w), float
        The light of the markers (as `render_disks` draws it), DN, >= 0.
    rng : numpy.random.Generator
        The source of every random number (the frame is a function of its state).
    read_noise_dn : float
        Sigma of the Gaussian read noise, DN.
    gain_dn_per_e : float
        DN per photo-electron: a pixel holding ``s`` DN of signal reads
        ``gain * Poisson(s / gain)`` (its variance ``gain * s``; by the normal
        approximation above 12 electrons). 0: no shot noise.
    background_dn : float or ndarray, shape (h, w)
        The background level (dark offset and ambient light), DN; added
        without shot noise (its fluctuation is part of the read noise).

    Returns
    -------
    ndarray, shape (h, w), uint8
        ``clip(rint(background + shot-noisy signal + read noise), 0, 255)``:
        pixels brighter than 255 DN saturate.

    Raises
    ------
    ShapeError
        If ``signal_dn`` is not 2D or ``background_dn`` is an array of another shape.
    ValueError
        If a noise parameter is negative.
    """
    signal = np.asarray(signal_dn)
    if signal.ndim != 2:
        raise ShapeError(f"Expected `signal_dn` to have shape (h, w), got {signal.shape}.")
    if not (read_noise_dn >= 0 and gain_dn_per_e >= 0):
        raise ValueError(f"Expected `read_noise_dn` and `gain_dn_per_e` to be >= 0, got {read_noise_dn!r} "
                         f"and {gain_dn_per_e!r}.")
    background = np.asarray(background_dn, dtype=np.float32)
    if background.ndim != 0 and background.shape != signal.shape:
        raise ShapeError(f"Expected `background_dn` to be a number or an array of shape {signal.shape}, got "
                         f"{background.shape}.")
    h, w = signal.shape
    flat_signal = np.ascontiguousarray(signal, dtype=np.float32).reshape(-1)
    if read_noise_dn > 0:
        noise = rng.standard_normal(h * w, dtype=np.float32)
    else:
        noise = np.zeros(h * w, dtype=np.float32)
    lit = _lit_pixels(flat_signal)
    uniform = rng.random(len(lit))
    normal = rng.standard_normal(len(lit))
    out = np.empty((h, w), dtype=np.uint8)
    _compose(out.reshape(-1), noise, np.float32(read_noise_dn), np.ascontiguousarray(background).reshape(-1),
             flat_signal, lit, uniform, normal, float(gain_dn_per_e))
    return out


# -- pixel defects ----------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PixelDefects:
    """A camera's defective pixels: hot ones (an excess charge) and stuck ones (a fixed value).

    Attributes
    ----------
    rows, cols : ndarray, shape (m,), int64
        Pixel positions (``v`` and ``u``).
    values : ndarray, shape (m,), int64
        DN a hot pixel adds (saturating at 255), or the value of a stuck pixel.
    stuck : ndarray, shape (m,), bool
        Whether each pixel is stuck (else hot).
    """

    rows: np.ndarray
    cols: np.ndarray
    values: np.ndarray
    stuck: np.ndarray

    def __post_init__(self):
        arrays = {}
        for f, dtype in (("rows", np.int64), ("cols", np.int64), ("values", np.int64), ("stuck", bool)):
            a = np.asarray(getattr(self, f))
            if a.ndim != 1:
                raise ShapeError(f"Expected `{f}` to have shape (m,), got {a.shape}.")
            arrays[f] = a.astype(dtype)
            object.__setattr__(self, f, arrays[f])
        m = len(arrays["rows"])
        if any(len(a) != m for a in arrays.values()):
            raise ShapeError(f"Expected `rows`, `cols`, `values` and `stuck` of one length, got "
                             f"{[len(a) for a in arrays.values()]}.")
        if np.any(arrays["rows"] < 0) or np.any(arrays["cols"] < 0):
            raise ValueError("Expected pixel positions `rows` and `cols` >= 0.")
        if np.any(arrays["values"] < 0) or np.any(arrays["values"] > SATURATED_DN):
            raise ValueError("Expected `values` in 0..255.")

    def __len__(self) -> int:
        return len(self.rows)

    @classmethod
    def random(cls, rng: np.random.Generator, shape: tuple[int, int], n_hot: int, n_stuck: int,
               hot_dn: tuple[int, int] = (40, 255), stuck_dn: int = SATURATED_DN) -> "PixelDefects":
        """Defects at distinct random pixels.

        Parameters
        ----------
        rng : numpy.random.Generator
        shape : (h, w)
            The image's shape.
        n_hot, n_stuck : int
            How many hot and stuck pixels.
        hot_dn : (int, int)
            A hot pixel adds a value drawn uniformly from this inclusive range.
        stuck_dn : int
            The value of the stuck pixels.
        """
        h, w = int(shape[0]), int(shape[1])
        m = int(n_hot) + int(n_stuck)
        if n_hot < 0 or n_stuck < 0 or m > h * w:
            raise ValueError(f"Expected 0 <= n_hot + n_stuck <= {h * w}, got n_hot={n_hot}, n_stuck={n_stuck}.")
        flat = rng.choice(h * w, size=m, replace=False)
        values = np.concatenate([rng.integers(hot_dn[0], hot_dn[1] + 1, int(n_hot)),
                                 np.full(int(n_stuck), stuck_dn)])
        stuck = np.arange(m) >= n_hot
        return cls(flat // w, flat % w, values, stuck)

    def to_dict(self) -> dict:
        """Plain lists (for a JSON file): ``{"rows", "cols", "values", "stuck"}``."""
        return {f.name: getattr(self, f.name).tolist() for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping) -> "PixelDefects":
        """The inverse of `to_dict`."""
        return cls(data["rows"], data["cols"], data["values"], data["stuck"])

    def apply(self, image_uint8: np.ndarray) -> None:
        """Apply the defects to a mono8 frame in place (pixels outside it are ignored).

        Parameters
        ----------
        image_uint8 : ndarray, shape (h, w), uint8
        """
        if not isinstance(image_uint8, np.ndarray) or image_uint8.ndim != 2 or image_uint8.dtype != np.uint8:
            raise ShapeError(f"Expected `image_uint8` to be a uint8 array of shape (h, w), got "
                             f"{getattr(image_uint8, 'dtype', type(image_uint8).__name__)} of shape "
                             f"{getattr(image_uint8, 'shape', None)}.")
        h, w = image_uint8.shape
        inside = (self.rows < h) & (self.cols < w)
        hot = inside & ~self.stuck
        r, c = self.rows[hot], self.cols[hot]
        image_uint8[r, c] = np.minimum(image_uint8[r, c].astype(np.int64) + self.values[hot], SATURATED_DN)
        stuck = inside & self.stuck
        image_uint8[self.rows[stuck], self.cols[stuck]] = self.values[stuck]


# -- background -------------------------------------------------------------------

@dataclass(frozen=True)
class BackgroundParams:
    """A slowly varying background: a vignetted level plus a lamp's glow, drifting in time.

    ``B(u, v, t) = level_dn * (1 - vignetting * rho**2)
    + glow_dn * (1 + drift * sin(2 pi t / drift_period_s + drift_phase_rad))
    * exp(-d**2 / (2 (glow_sigma * D)**2))``, where ``rho`` is the distance from
    the image's centre over half its diagonal ``D / 2`` (1 at the corners) and
    ``d`` the distance from the glow's centre ``(glow_u * w, glow_v * h)``.

    Attributes
    ----------
    level_dn : float
        Level at the image's centre without the glow, DN.
    vignetting : float
        Relative fall of the level at the corners, in [0, 1].
    glow_dn : float
        Peak of the glow, DN.
    glow_u, glow_v : float
        The glow's centre as fractions of the width and height (may lie outside [0, 1]).
    glow_sigma : float
        The glow's sigma as a fraction of the image's diagonal ``D``.
    drift : float
        Relative amplitude of the glow's slow variation.
    drift_period_s : float
    drift_phase_rad : float
    """

    level_dn: float = 10.0
    vignetting: float = 0.35
    glow_dn: float = 15.0
    glow_u: float = 0.7
    glow_v: float = 0.3
    glow_sigma: float = 0.3
    drift: float = 0.1
    drift_period_s: float = 30.0
    drift_phase_rad: float = 0.0

    @classmethod
    def random(cls, rng: np.random.Generator) -> "BackgroundParams":
        """A plausible background: level 8-14 DN, vignetting 0.2-0.5, a glow of
        8-25 DN centred within or near the image, ranging from ~5 to ~40 DN."""
        return cls(level_dn=float(rng.uniform(8.0, 14.0)), vignetting=float(rng.uniform(0.2, 0.5)),
                   glow_dn=float(rng.uniform(8.0, 25.0)), glow_u=float(rng.uniform(-0.2, 1.2)),
                   glow_v=float(rng.uniform(-0.2, 1.2)), glow_sigma=float(rng.uniform(0.15, 0.45)),
                   drift=float(rng.uniform(0.0, 0.2)), drift_period_s=float(rng.uniform(20.0, 120.0)),
                   drift_phase_rad=float(rng.uniform(0.0, 2.0 * math.pi)))

    def to_dict(self) -> dict:
        """The fields as a plain dict (for a JSON file)."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


def background_field(shape: tuple[int, int], t_s: float, params: BackgroundParams | Mapping) -> np.ndarray:
    """The background level over the image at time ``t_s``.

    Parameters
    ----------
    shape : (h, w)
    t_s : float
        Time, seconds (any origin).
    params : BackgroundParams or mapping
        The pattern; a mapping holds some of `BackgroundParams`' fields (the
        others keep their defaults).

    Returns
    -------
    ndarray, shape (h, w), float32
        DN; smooth (it changes by well under 1 DN from a pixel to the next).

    Raises
    ------
    ValueError
        If ``params`` names an unknown field.
    """
    if isinstance(params, Mapping):
        known = {f.name for f in fields(BackgroundParams)}
        unknown = set(params) - known
        if unknown:
            raise ValueError(f"Expected background parameters among {sorted(known)}, got {sorted(unknown)}.")
        params = BackgroundParams(**{k: float(v) for k, v in params.items()})
    h, w = int(shape[0]), int(shape[1])
    half_diag = 0.5 * math.hypot(w, h)
    x = (np.arange(w) - 0.5 * (w - 1)) / half_diag
    y = (np.arange(h) - 0.5 * (h - 1)) / half_diag
    sigma = params.glow_sigma * 2.0 * half_diag
    gx = np.exp(-0.5 * ((np.arange(w) - params.glow_u * w) / sigma) ** 2)
    gy = np.exp(-0.5 * ((np.arange(h) - params.glow_v * h) / sigma) ** 2)
    glow = params.glow_dn * (1.0 + params.drift * math.sin(2.0 * math.pi * t_s / params.drift_period_s
                                                           + params.drift_phase_rad))
    out = np.multiply.outer(glow * gy, gx)
    out += params.level_dn * (1.0 - params.vignetting * (y[:, None] ** 2 + x[None, :] ** 2))
    return out.astype(np.float32)
