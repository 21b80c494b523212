"""Which blobs are the wand: the observations of a wand session.

This module owns the first stage of a wand calibration: the time steps the
cameras' frames belong to (:func:`frame_steps`), the wand's image in a frame
without knowing which blob is which (:func:`wand_candidates`: collinear blobs
whose spacing is the wand's, seen in perspective), the unambiguous ones in every
frame of every camera (:func:`find_wand`, rows of :class:`WandSightings`), and
the wand's markers a camera model predicts where the wand has been placed
(:func:`predict_wand`).

The wand's image
----------------
The images of the wand's markers lie on a line (up to the lens's bending, a
fraction of a pixel over a wand's length), and perspective maps the markers'
positions along the wand to the image by a one-dimensional homography: a
marker at a fraction ``s`` of the wand's length from its first end appears at
``s / (s + (1 - s) rho)`` of its image, ``rho`` being the ratio of its ends'
depths. A set of blobs is the wand when its inner blobs lie within a tolerance
of the line through its outer two and one ``rho`` in a range (the wand not
pointing nearly at the camera) explains every inner blob's place; the same
``rho`` tells which end is the first. A frame whose blobs hold more than one
such set, or none, says nothing about the wand.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit

from ..calibration.correspondences import FrameBlobs
from ..rig import RigCamera

__all__ = ["MAX_DEPTH_RATIO", "MIN_IMAGE_LENGTH_PX", "frame_steps", "wand_candidates", "WandSightings",
           "find_wand", "predict_wand"]

MAX_DEPTH_RATIO = 1.6            # the depth of one end of the wand over the other's, at most
MIN_IMAGE_LENGTH_PX = 12.0       # a shorter image of the wand (pointing at the camera, or far) is not used
_LINE_TOLERANCE_PX = 0.35        # how far an inner blob may be off the line through the outer two
_LINE_TOLERANCE_FRACTION = 0.003  # plus this fraction of the image's length (the lens bends lines)
_PLACE_TOLERANCE = 0.02          # how far an inner blob may be from where the fitted rho puts it (of the length)
MAX_BLOBS = 24                   # frames with more blobs are not searched
_MOTION_TOLERANCE_PX = 1.5       # how far a marker may be from midway between its places in the frames either side


def frame_steps(frames: dict[str, FrameBlobs]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The time step of every camera's every frame: frames stamped within half a frame period share one.

    Parameters
    ----------
    frames : dict of str to FrameBlobs
        By camera; each with its stamps.

    Returns
    -------
    step_ns : ndarray of int64, shape (n_steps,)
        Each step's stamp (its earliest frame's).
    step_of : dict of str to ndarray of int, shape (n_frames,)
        By camera, the step of each of its frames.
    """
    cams = list(frames)
    stamps = np.concatenate([frames[c].stamps_ns for c in cams]).astype(np.int64)
    owner = np.concatenate([np.full(len(frames[c]), k) for k, c in enumerate(cams)])
    index = np.concatenate([np.arange(len(frames[c])) for c in cams])
    if not len(stamps):
        return np.zeros(0, np.int64), {c: np.zeros(0, int) for c in cams}
    order = np.argsort(stamps, kind="stable")
    periods = [np.diff(np.sort(frames[c].stamps_ns)) for c in cams if len(frames[c]) > 1]
    period = float(np.median(np.concatenate(periods))) if periods else 1e9
    sorted_stamps = stamps[order]
    new = np.concatenate([[True], np.diff(sorted_stamps) > 0.5 * period])
    step_sorted = np.cumsum(new) - 1
    step_ns = sorted_stamps[new]
    step_of = {c: np.zeros(len(frames[c]), int) for c in cams}
    for k, c in enumerate(cams):
        mine = owner[order] == k
        step_of[c][index[order][mine]] = step_sorted[mine]
    return step_ns, step_of


@functools.lru_cache(maxsize=64)
def _subsets(k: int, n: int) -> np.ndarray:
    """Every n-subset of range(k), shape (C(k, n), n)."""
    return np.array(list(itertools.combinations(range(k), n)), dtype=int).reshape(-1, n)


def wand_candidates(uv_px: np.ndarray, ratios: np.ndarray) -> np.ndarray:
    """The sets of blobs in one frame that can be the wand's image, each in the wand's order.

    Parameters
    ----------
    uv_px : ndarray, shape (k, 2)
        The frame's blobs, pixels.
    ratios : ndarray, shape (n - 2,)
        The wand's inner markers' places along it, as fractions of its length
        from the first end (:attr:`WandSpec.middle_ratios`).

    Returns
    -------
    ndarray of int, shape (c, n)
        Blob indices, first end first; ``c`` may be 0.
    """
    ratios = np.ascontiguousarray(ratios, dtype=float)
    n = len(ratios) + 2
    k = len(uv_px)
    if k < n or k > MAX_BLOBS:
        return np.zeros((0, n), int)
    sets = _subsets(k, n)
    out = np.empty((2 * len(sets), n), np.int64)
    count = _candidates_kernel(np.ascontiguousarray(uv_px, dtype=float), sets, ratios, _LINE_TOLERANCE_PX,
                               _LINE_TOLERANCE_FRACTION, MIN_IMAGE_LENGTH_PX, MAX_DEPTH_RATIO, _PLACE_TOLERANCE, out)
    return out[:count].astype(int)


@njit(cache=True, nogil=True)
def _candidates_kernel(uv, sets, ratios, line_px, line_fraction, min_length_px, max_rho, place_tolerance, out):
    """:func:`wand_candidates` of the subsets ``sets`` of blobs ``uv``: each set's outer two blobs (the
    farthest apart) are its ends, its inner ones must lie near the line through them and where one
    depth ratio ``rho`` of the ends puts the wand's inner markers, either way round; the sets found go
    to ``out`` in the wand's order, and their number is returned."""
    n = sets.shape[1]
    t = np.empty(n)
    order = np.empty(n, np.int64)
    count = 0
    for c in range(sets.shape[0]):
        best, a, b = -1.0, 0, 0
        for i in range(n):
            for j in range(i + 1, n):
                du = uv[sets[c, i], 0] - uv[sets[c, j], 0]
                dv = uv[sets[c, i], 1] - uv[sets[c, j], 1]
                if du * du + dv * dv > best:
                    best, a, b = du * du + dv * dv, i, j
        length = math.sqrt(best)
        if length < min_length_px:
            continue
        ux = (uv[sets[c, b], 0] - uv[sets[c, a], 0]) / length
        uy = (uv[sets[c, b], 1] - uv[sets[c, a], 1]) / length
        straight = True
        for i in range(n):
            rx = uv[sets[c, i], 0] - uv[sets[c, a], 0]
            ry = uv[sets[c, i], 1] - uv[sets[c, a], 1]
            t[i] = (rx * ux + ry * uy) / length
            if i != a and i != b and abs(rx * uy - ry * ux) > line_px + line_fraction * length:
                straight = False
        if not straight:
            continue
        for i in range(n):                      # the blobs by their place along the line, end a first
            order[i] = i
        for i in range(1, n):
            j = i
            while j > 0 and t[order[j - 1]] > t[order[j]]:
                order[j - 1], order[j] = order[j], order[j - 1]
                j -= 1
        for forward in (True, False):
            first = t[order[1]] if forward else 1.0 - t[order[n - 2]]
            rho = ratios[0] * (1.0 - first) / max(first * (1.0 - ratios[0]), 1e-12)
            if rho > max_rho or rho < 1.0 / max_rho:
                continue
            fits = True
            for k in range(1, n - 1):
                inner = t[order[k]] if forward else 1.0 - t[order[n - 1 - k]]
                s = ratios[k - 1]
                if abs(s / (s + (1.0 - s) * rho) - inner) > place_tolerance:
                    fits = False
            if fits:
                for k in range(n):
                    out[count, k] = sets[c, order[k]] if forward else sets[c, order[n - 1 - k]]
                count += 1
    return count


@dataclass(frozen=True)
class WandSightings:
    """The frames of one camera in which the wand was seen unambiguously.

    Attributes
    ----------
    frame : ndarray of int, shape (m,)
        The frame (an index into its :class:`FrameBlobs`).
    blobs : ndarray of int, shape (m, n)
        The blob of each wand marker, in the wand's order.
    uv_px : ndarray, shape (m, n, 2)
        Where each marker was seen, pixels.
    ambiguous : int
        Frames with more than one candidate set.
    """

    frame: np.ndarray
    blobs: np.ndarray
    uv_px: np.ndarray
    ambiguous: int

    def __len__(self) -> int:
        return len(self.frame)


def find_wand(frames: FrameBlobs, ratios: np.ndarray, exclude: Optional[dict] = None) -> WandSightings:
    """The wand's markers in every frame where exactly one set of blobs is the wand, confirmed by the
    frames either side.

    A set of blobs is confirmed when the frames just before and just after it
    (one frame period apart) each hold a candidate set whose markers it lies
    midway between, within ``_MOTION_TOLERANCE_PX``: the wand and the stage move
    smoothly, while a set that is collinear by chance (blobs of the room mixed
    with the wand's) falls apart from one frame to the next.

    Parameters
    ----------
    frames : FrameBlobs
        One camera's blobs.
    ratios : ndarray, shape (n - 2,)
        :attr:`WandSpec.middle_ratios`.
    exclude : dict of int to set of int, optional
        By frame, blobs known to be something else (the ground frame's).

    Returns
    -------
    WandSightings
    """
    n = len(ratios) + 2
    candidates = []
    for f, uv in enumerate(frames.uv_px):
        keep = np.arange(len(uv))
        if exclude and f in exclude:
            keep = np.array([b for b in keep if b not in exclude[f]], dtype=int)
        found = wand_candidates(uv[keep], ratios) if len(keep) >= n else np.zeros((0, n), int)
        candidates.append(keep[found])
    stamps = frames.stamps_ns.astype(float) if frames.stamps_ns is not None else np.arange(len(frames), dtype=float)
    period = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1.0
    rows_frame, rows_blobs, ambiguous = [], [], 0
    for f in range(1, len(frames) - 1):
        if not len(candidates[f]):
            continue
        if abs(stamps[f + 1] - stamps[f] - period) > 0.25 * period or abs(stamps[f] - stamps[f - 1] - period) \
                > 0.25 * period or not len(candidates[f - 1]) or not len(candidates[f + 1]):
            continue
        here = frames.uv_px[f][candidates[f]]                                   # (c, n, 2)
        before = frames.uv_px[f - 1][candidates[f - 1]]
        after = frames.uv_px[f + 1][candidates[f + 1]]
        mid = 0.5 * (before[:, None] + after[None, :])                           # (b, a, n, 2)
        miss = np.linalg.norm(here[:, None, None] - mid[None], axis=4).max(axis=3)   # (c, b, a)
        confirmed = np.flatnonzero((miss <= _MOTION_TOLERANCE_PX).any(axis=(1, 2)))
        if len(confirmed) == 1:
            rows_frame.append(f)
            rows_blobs.append(candidates[f][confirmed[0]])
        elif len(confirmed) > 1:
            ambiguous += 1
    frame = np.array(rows_frame, dtype=int)
    blobs = np.array(rows_blobs, dtype=int).reshape(-1, n)
    uv_px = np.array([frames.uv_px[f][b] for f, b in zip(frame, blobs)], float).reshape(-1, n, 2)
    return WandSightings(frame, blobs, uv_px, ambiguous)


def predict_wand(cam: RigCamera, frames: FrameBlobs, markers_world: np.ndarray) -> np.ndarray:
    """Where ``cam`` sees the wand's markers in each of its frames.

    Parameters
    ----------
    cam : RigCamera
        The camera model (its encoder model and time offset apply to the raw readings).
    frames : FrameBlobs
        Its frames.
    markers_world : ndarray, shape (n_frames, n, 3)
        The wand's markers at each frame's step, world frame, metres (NaN: not placed).

    Returns
    -------
    ndarray, shape (n_frames, n, 2)
        Pixels; NaN where a marker is not placed or not in view.
    """
    pan_rad, tilt_rad = cam.joint_angles(*frames.readings_at(int(cam.joint_time_offset_ns)))
    placed = np.isfinite(markers_world[..., 0])
    out = np.full(markers_world.shape[:2] + (2,), np.nan)
    for j in range(markers_world.shape[1]):
        rows = np.flatnonzero(placed[:, j])
        if not len(rows):
            continue
        uv_px, seen = cam.sees(markers_world[rows, j][:, None, :], pan_rad[rows], tilt_rad[rows], margin_px=-4.0)
        good = seen[:, 0]
        out[rows[good], j] = uv_px[good, 0]
    return out
