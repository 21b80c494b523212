"""Which blob is which control point: the observations of a calibration session.

This module owns the first stage of a calibration: every camera's blobs in every
frame of the session (:class:`FrameBlobs`, :func:`collect_blobs`), the control
points a camera model predicts in those frames (:func:`predict_control_points`),
the image offset the nominal rig is off by (:func:`vote_offset`), and the gated,
unambiguous pairing of blobs with predictions (:func:`match_blobs`, whose rows
are :class:`Matches`). Nobody labels which blob is which control point.

Voting
------
With the nominal rig every control point is projected into every frame (at that
frame's stage angles). The nominal home orientation is off by up to 3 deg, which
moves all predictions by nearly the same image offset in every frame (the error
is fixed to the camera). Every (blob, prediction) pair closer than ``search_px``
votes for its offset in a 2-D histogram over all frames; the peak is the offset.

Gated matching
--------------
In each frame a blob and a predicted point are matched when each is the other's
nearest, they are closer than the gate, and the second nearest prediction is
clearly farther (no ambiguous pairs). Spurious blobs, reflections of the room and
points out of view simply stay unmatched. The fit (:mod:`mocaptools.calibration.camerafit`)
improves the predictions and tightens the gate until the matches settle.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np

from ..pantilt import PanTilt, gear_sides, rotation_matrix
from ..progress import ProgressFn
from ..recording import JointSeries, Recording, joint_mapping
from ..rig import Rig, RigCamera

__all__ = ["StageAngles", "StageSeries", "FrameBlobs", "collect_blobs", "Matches", "VotedOffset",
           "predict_control_points", "vote_offset", "turned_by_offset", "match_blobs"]


class StageAngles(NamedTuple):
    """Both joints' angles (or raw readings) at a series of instants.

    Attributes
    ----------
    pan_rad, tilt_rad : ndarray, shape (n,)
        Pan and tilt, radians.
    """

    pan_rad: np.ndarray
    tilt_rad: np.ndarray


class StageSeries(NamedTuple):
    """The recorded series of a stage's two joints (raw readings).

    Attributes
    ----------
    pan, tilt : JointSeries
        The pan joint's and the tilt joint's states, sorted by time.
    """

    pan: JointSeries
    tilt: JointSeries


@dataclass
class FrameBlobs:
    """One camera's blobs in every frame of the session.

    Attributes
    ----------
    camera : str
        The camera's id.
    pan_rad, tilt_rad : ndarray, shape (n_frames,)
        The raw joint readings (no gains or harmonics) interpolated at each
        frame's stamp plus ``offset_ns``.
    uv_px : list of ndarray, shape (k, 2)
        Each frame's blob centroids, pixels.
    stamps_ns : ndarray of int64, shape (n_frames,), optional
        The frames' header stamps.
    joints : StageSeries, optional
        The whole series of both joints' raw readings, when known, so that the
        fit can read them at another time offset.
    offset_ns : int
        The encoders' time offset ``pan_rad`` and ``tilt_rad`` were read at (the
        reference rig's ``joint_time_offset_ns``).
    """

    camera: str
    pan_rad: np.ndarray
    tilt_rad: np.ndarray
    uv_px: list = field(default_factory=list)
    stamps_ns: Optional[np.ndarray] = None
    joints: Optional[StageSeries] = None
    offset_ns: int = 0

    def __len__(self) -> int:
        return len(self.pan_rad)

    def speeds_rad_s(self, offset_ns: Optional[int] = None) -> np.ndarray:
        """How fast the stage turned at each frame (both joints).

        Parameters
        ----------
        offset_ns : int, optional
            Read the joints at ``stamp + offset_ns``; by default at the frames' own offset.

        Returns
        -------
        ndarray, shape (n_frames,)
            Radians per second; zeros without joint series.
        """
        if self.joints is None or self.stamps_ns is None:
            return np.zeros(len(self))
        t_ns = (self.stamps_ns + (self.offset_ns if offset_ns is None else offset_ns)).astype(float)
        rates = []
        for series in self.joints:
            series_t_ns = series.t_ns.astype(float)
            if len(series_t_ns) < 2:
                return np.zeros(len(self))
            rates.append(np.interp(t_ns, 0.5 * (series_t_ns[1:] + series_t_ns[:-1]),
                                   np.diff(series.position) / (np.diff(series_t_ns) * 1e-9)))
        return np.hypot(*rates)

    @functools.cached_property
    def joint_sides(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """The side of each joint's gears' play at every state of its series.

        Returns
        -------
        tuple of two ndarray, shape (n_states,), or None
            Pan's and tilt's sides (:func:`mocaptools.pantilt.gear_sides`); None
            without joint series.
        """
        if self.joints is None:
            return None
        return tuple(gear_sides(s.t_ns, s.position) for s in self.joints)

    def sides_at(self, offset_ns: int) -> np.ndarray:
        """The side of each joint's play at each frame's ``stamp + offset_ns``.

        Parameters
        ----------
        offset_ns : int
            The encoders' time offset, nanoseconds.

        Returns
        -------
        ndarray, shape (2, n_frames)
            Pan's and tilt's side, that of the nearest state; zeros without joint series.
        """
        sides = self.joint_sides
        if sides is None or self.stamps_ns is None:
            return np.zeros((2, len(self)))
        t_ns = self.stamps_ns + offset_ns
        out = np.zeros((2, len(self)))
        for j, (series, side) in enumerate(zip(self.joints, sides)):
            if not len(series.t_ns):
                continue
            after = np.clip(np.searchsorted(series.t_ns, t_ns), 1, max(len(series.t_ns) - 1, 1))
            before = np.maximum(after - 1, 0)
            last = np.minimum(after, len(series.t_ns) - 1)
            nearest = np.where(np.abs(series.t_ns[last] - t_ns) < np.abs(t_ns - series.t_ns[before]), last, before)
            out[j] = side[nearest]
        return out

    def readings_at(self, offset_ns: int) -> StageAngles:
        """The frames' raw readings interpolated at ``stamp + offset_ns``.

        Parameters
        ----------
        offset_ns : int
            The encoders' time offset, nanoseconds.

        Returns
        -------
        StageAngles
            Shape (n_frames,) each; the readings as read at ``offset_ns`` equal
            to the frames' own, or without joint series.
        """
        if offset_ns == self.offset_ns or self.joints is None or self.stamps_ns is None \
                or not all(len(s.t_ns) for s in self.joints):
            return StageAngles(self.pan_rad, self.tilt_rad)
        t_ns = (self.stamps_ns + offset_ns).astype(float)
        return StageAngles(*(np.interp(t_ns, s.t_ns.astype(float), s.position) for s in self.joints))


def collect_blobs(recording: Recording, rig: Rig, progress: ProgressFn = None,
                  workers: int = 2) -> dict[str, FrameBlobs]:
    """Detect the blobs of every frame of every camera of ``rig`` in ``recording``.

    Worker processes read the file's spans and detect the blobs of their frames
    (:func:`mocaptools.scanning.detected_steps`). Each camera's joint series are
    read too, for the fit of the encoders' time offset: kept on the way by a
    recording opened with ``keep_joints=True``, else read after.

    Parameters
    ----------
    recording : Recording
        The calibration session.
    rig : Rig
        Its cameras, joint names and encoders' time offsets (the readings are
        raw: gains 1, no harmonics).
    progress : ProgressFn
        Called as frames are detected.
    workers : int
        Processes that read and detect.

    Returns
    -------
    dict of str to FrameBlobs
        By camera id.
    """
    from ..scanning import detected_steps

    cams = joint_mapping(rig, raw=True)     # the raw readings: gains 1, no harmonics, the same time offsets
    pan_rad: dict = {c.id: [] for c in cams}
    tilt_rad: dict = {c.id: [] for c in cams}
    stamps_ns: dict = {c.id: [] for c in cams}
    uv_px: dict = {c.id: [] for c in cams}
    done = 0
    for step in detected_steps(recording, cams, workers=workers):
        for cam_id, frame in step.frames.items():
            pan_rad[cam_id].append(frame.pan_rad)
            tilt_rad[cam_id].append(frame.tilt_rad)
            stamps_ns[cam_id].append(frame.stamp_ns)
            uv_px[cam_id].append(frame.data)
            done += 1
            if progress is not None and done % 50 == 0:
                progress(done, done)
    series = recording.joint_states()      # kept on the way by a recording that keeps its joints
    out = {}
    for c in cams:
        joints = None
        if c.pan_joint in series and c.tilt_joint in series:
            joints = StageSeries(series[c.pan_joint], series[c.tilt_joint])
        out[c.id] = FrameBlobs(c.id, np.array(pan_rad[c.id], float), np.array(tilt_rad[c.id], float), uv_px[c.id],
                               np.array(stamps_ns[c.id], dtype=np.int64), joints, int(c.joint_time_offset_ns))
    return out


@dataclass(frozen=True)
class Matches:
    """Which blob is which control point: one row per observation.

    Attributes
    ----------
    frame : ndarray of int, shape (m,)
        The frame of each observation (an index into its :class:`FrameBlobs`).
    point : ndarray of int, shape (m,)
        The control point seen (an index into the control points).
    uv_px : ndarray, shape (m, 2)
        Where it was seen, pixels.
    pan_rad, tilt_rad : ndarray, shape (m,)
        The frame's raw joint readings.
    blob : ndarray of int, shape (m,), optional
        The index of the blob in its frame.
    """

    frame: np.ndarray
    point: np.ndarray
    uv_px: np.ndarray
    pan_rad: np.ndarray
    tilt_rad: np.ndarray
    blob: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self, keep: np.ndarray) -> "Matches":
        """The rows selected by ``keep`` (a boolean mask or indices), in order."""
        return Matches(self.frame[keep], self.point[keep], self.uv_px[keep], self.pan_rad[keep],
                       self.tilt_rad[keep], None if self.blob is None else self.blob[keep])


@dataclass(frozen=True)
class VotedOffset:
    """The image offset most (blob - prediction) pairs agree on.

    Attributes
    ----------
    offset_px : ndarray, shape (2,)
        Blob minus prediction, pixels.
    votes : int
        The support of the histogram's (smoothed) peak; 0 when no pair voted.
    """

    offset_px: np.ndarray
    votes: int


def predict_control_points(cam: RigCamera, frames: FrameBlobs, points_world: np.ndarray) -> np.ndarray:
    """Where ``cam`` sees every control point in every frame.

    Parameters
    ----------
    cam : RigCamera
        The camera model (its encoder model and time offset apply to the raw readings).
    frames : FrameBlobs
        The frames, with their raw readings.
    points_world : ndarray, shape (n_points, 3)
        The control points, world frame, metres.

    Returns
    -------
    ndarray, shape (n_frames, n_points, 2)
        Pixels; NaN where a point is not in view (4 px inside the image at least).
    """
    pan_rad, tilt_rad = cam.joint_angles(*frames.readings_at(int(cam.joint_time_offset_ns)))
    uv_px, seen = cam.sees(points_world, pan_rad, tilt_rad, margin_px=-4.0)
    uv_px[~seen] = np.nan
    return uv_px


def vote_offset(predicted_px: np.ndarray, frames: FrameBlobs, search_px: float, bin_px: float = 2.0) -> VotedOffset:
    """The image offset most (blob - prediction) pairs within ``search_px`` agree on.

    Parameters
    ----------
    predicted_px : ndarray, shape (n_frames, n_points, 2)
        :func:`predict_control_points`.
    frames : FrameBlobs
        The blobs.
    search_px : float
        Pairs farther apart (in u or v) do not vote.
    bin_px : float
        The histogram's bin; the peak is smoothed over 5 x 5 bins.

    Returns
    -------
    VotedOffset
    """
    offsets_px = []
    for uv_pred, uv_obs in zip(predicted_px, frames.uv_px):
        ok = np.isfinite(uv_pred[:, 0])
        if not ok.any() or len(uv_obs) == 0:
            continue
        d = uv_obs[:, None, :] - uv_pred[None, ok, :]
        d = d.reshape(-1, 2)
        offsets_px.append(d[np.all(np.abs(d) < search_px, axis=1)])
    if not offsets_px:
        return VotedOffset(np.zeros(2), 0)
    d = np.concatenate(offsets_px)
    n_bins = int(2 * search_px / bin_px)
    hist, u_edges, v_edges = np.histogram2d(d[:, 0], d[:, 1], bins=n_bins, range=[[-search_px, search_px]] * 2)
    # smooth by a 5 x 5 box so that a slightly spread peak still wins
    k = 2
    padded = np.pad(hist, k)
    smooth = sum(padded[i:i + n_bins, j:j + n_bins] for i in range(2 * k + 1) for j in range(2 * k + 1))
    i, j = np.unravel_index(np.argmax(smooth), smooth.shape)
    centre = np.array([(u_edges[i] + u_edges[i + 1]) / 2, (v_edges[j] + v_edges[j + 1]) / 2])
    near = np.all(np.abs(d - centre) < 3 * bin_px * (k + 0.5), axis=1)
    return VotedOffset(d[near].mean(axis=0) if near.any() else centre, int(smooth[i, j]))


def turned_by_offset(cam: RigCamera, offset_px: np.ndarray) -> RigCamera:
    """``cam`` with its home pose turned so that its predictions move by the image offset ``offset_px``
    (blob minus prediction, :func:`vote_offset`'s): a home orientation's error moves every prediction by
    nearly the same offset, so the offset is a rotation of the home pose (fixed to the camera).

    Parameters
    ----------
    cam : RigCamera
    offset_px : ndarray, shape (2,)

    Returns
    -------
    RigCamera
    """
    f = cam.intrinsics.fx
    target = np.array([offset_px[0] / f, offset_px[1] / f, 1.0])
    axis = np.cross([0.0, 0.0, 1.0], target)
    if np.linalg.norm(axis) <= 1e-12:
        return cam
    # a point predicted on the optical axis is seen along `target`: the camera turned the other way
    turn = rotation_matrix(axis, -math.atan(np.linalg.norm(target[:2])))
    stage = cam.stage
    return cam.replace(stage=PanTilt(stage.pan_axis, stage.tilt_axis, stage.R_world_cam_home @ turn,
                                     stage.t_world_cam_home))


def match_blobs(predicted_px: np.ndarray, frames: FrameBlobs, gate_px: float, ratio: float = 2.0) -> Matches:
    """Mutual-nearest, gated, unambiguous blob-to-prediction pairs in every frame.

    Parameters
    ----------
    predicted_px : ndarray, shape (n_frames, n_points, 2)
        :func:`predict_control_points` (NaN: not in view).
    frames : FrameBlobs
        The blobs.
    gate_px : float
        A pair must be closer than this.
    ratio : float
        The second-nearest prediction of the blob, and the second-nearest blob of
        the prediction, must be this many times farther.

    Returns
    -------
    Matches
        In frame order, and by blob within a frame.
    """
    rows_frame, rows_point, rows_blob = [], [], []
    for f, (uv_pred, uv_obs) in enumerate(zip(predicted_px, frames.uv_px)):
        ok = np.flatnonzero(np.isfinite(uv_pred[:, 0]))
        if len(ok) == 0 or len(uv_obs) == 0:
            continue
        dist = np.linalg.norm(uv_obs[:, None, :] - uv_pred[None, ok, :], axis=2)   # (k, n_ok)
        best_p = np.argmin(dist, axis=1)
        d1 = dist[np.arange(len(uv_obs)), best_p]
        best_b = np.argmin(dist, axis=0)
        if dist.shape[1] > 1:
            d2 = np.partition(dist, 1, axis=1)[:, 1]
        else:
            d2 = np.full(len(uv_obs), np.inf)
        # the second-nearest blob of the chosen point must be far too (no two blobs for one point)
        if dist.shape[0] > 1:
            d2b = np.partition(dist, 1, axis=0)[1, best_p]
        else:
            d2b = np.full(len(uv_obs), np.inf)
        keep = (d1 < gate_px) & (best_b[best_p] == np.arange(len(uv_obs))) & (d2 > ratio * d1) \
            & (d2b > ratio * d1)
        for b in np.flatnonzero(keep):
            rows_frame.append(f)
            rows_point.append(ok[best_p[b]])
            rows_blob.append(b)
    frame = np.array(rows_frame, dtype=int)
    blob = np.array(rows_blob, dtype=int)
    uv_px = np.array([frames.uv_px[f][b] for f, b in zip(frame, blob)], float).reshape(-1, 2)
    return Matches(frame, np.array(rows_point, dtype=int), uv_px, frames.pan_rad[frame], frames.tilt_rad[frame],
                   blob)
