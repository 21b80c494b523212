"""Static reflections: bright spots fixed in the room, which are not markers.

Real studios have lamps on the walls and shiny fittings. They shine in the
cameras like markers and stay where they are in the world (so they move in the
image as the stages turn); reconstruction would make a "marker" of each of them
in every time step. Two rules leave them out.

Known reflections, found in a calibration session
-------------------------------------------------
:func:`find_static_reflections`. While the stages sweep their poses, nothing but
the control points is meant to shine, so the blobs matched to no control point
are what is left to explain.

1. Blobs fixed in the *image* (hot pixels, dirt on a lens) stay at one pixel
   while the stage turns: a pixel holding blobs at poses of several pan and
   several tilt angles is left out.
2. At every instant (the frames of all cameras whose stamps lie within 0.4
   frame periods), the blobs left are matched across cameras and triangulated
   (:func:`mocaptools.triangulation.match_and_triangulate`, two views suffice).
3. The points of the whole session are grouped in the world (within
   ``cluster_m``): a reflection gives the same point at every instant two
   cameras see it.
4. Each group, the largest first, is checked against every frame: its point,
   projected at each frame's angles into every camera that has it in view, must
   have an unexplained blob within ``verify_px`` in at least half of those
   frames, in at least two cameras, at three or more (camera, pose) pairs and in
   five frames or more. Its position is the least-squares point of those blobs'
   rays (each weighted as a pixel error; refined and checked again three times),
   its radius the larger of 3 cm and five times the RMS distance of the rays
   from it. Chance pairs and one-off blobs are seen at one instant or from one
   pose and fail; each blob explains one reflection only, so the rays of two
   reflections crossing make no third.

The reflections are kept in the rig file (:func:`with_reflections`,
:func:`rig_reflections`), under the top-level key ``static_reflections``: a list
of ``{"position": [x, y, z], "radius_m": r, "observations": n, "cameras": [...]}``
(metres, world frame; ``observations`` the blobs that support it; ``cameras``
those that saw it). Readers that do not know the key ignore it.

At reconstruction
-----------------
:class:`StaticFilter` takes the tracked rows (:func:`mocaptools.tracking.link_chunks`),
spools them to an anonymous temporary file and decides, once the whole session
has been seen, which rows are static:

- (a) a row within ``radius_m`` of a known reflection, and every row of a track
  at least half of whose measured rows are such;
- (b) every row of a track that stays put: the RMS distance of its measured
  positions from their mean at most ``STILL_RMS_M`` (2 mm) and their bounding box
  at most ``STILL_EXTENT_M`` (2 cm) across, whose place (the still tracks whose
  means lie within ``SITE_M``, 2 cm, of each other: a reflection's track breaks
  whenever it leaves the view of enough cameras) is seen over at least
  ``STATIC_SPAN_S`` (20 s) or ``STATIC_SPAN_FRACTION`` (80 %) of the session,
  whichever is shorter, in at least ``MIN_SITE_ROWS`` rows.

A subject standing still is not static: it walked in and will walk out, so the
tracks of its markers hold that motion (a track is judged as a whole, never in
parts); a track that starts and ends within the stand (a marker hidden for a
moment) spans less than the stand, so its place is not held for 20 s or most of
the session. Only a subject that stands still for (nearly) the whole capture, or a
marker lying on the floor throughout, is static, as a reflection would be.

The rows then come back in order with a ``static`` column: static rows left out
(and tracks renumbered 0, 1, ... without gaps), or kept and flagged. Memory: a
few numbers per track, nothing per row (the rows wait on disk).
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Iterator, Mapping, Optional, Sequence

import numpy as np

from .errors import MocapError, RigError
from .rig import Rig, RigCamera
from .triangulation.rays import depth_weighted_ray_point

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

__all__ = [
    "StaticReflection", "StaticFilter", "find_static_reflections", "blobs_off_control_points",
    "rig_reflections", "reflections_to_json", "with_reflections", "REFLECTIONS_KEY",
]

#: The rig file's top-level key holding the known reflections.
REFLECTIONS_KEY = "static_reflections"
#: The radius of a reflection whose entry gives none, and the smallest one calibration writes, metres.
DEFAULT_RADIUS_M = 0.03
#: Angles closer than this are one pose (for counting poses), radians.
POSE_RAD = 0.01

# the rule for points that stay put (see the module docstring)
STILL_RMS_M = 0.002
STILL_EXTENT_M = 0.02
SITE_M = 0.02
STATIC_SPAN_S = 20.0
STATIC_SPAN_FRACTION = 0.8
MIN_SITE_ROWS = 10
#: A track is a known reflection's when at least this fraction of its measured rows lie near one.
NEAR_TRACK_FRACTION = 0.5


# -- the rig file's key ---------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class StaticReflection:
    """A bright spot fixed in the world.

    Attributes
    ----------
    position_world : ndarray, shape (3,)
        Metres, world frame.
    radius_m : float
        Points reconstructed within this distance of it are the reflection.
    n_observations : int
        The blobs of the calibration session that support it.
    cameras : tuple of str
        The cameras that saw it.
    """

    position_world: np.ndarray
    radius_m: float = DEFAULT_RADIUS_M
    n_observations: int = 0
    cameras: tuple[str, ...] = ()

    def __post_init__(self):
        position = np.array(self.position_world, dtype=float).reshape(3)
        position.setflags(write=False)
        object.__setattr__(self, "position_world", position)
        object.__setattr__(self, "cameras", tuple(self.cameras))

    def to_dict(self) -> dict:
        """The entry of the rig file's ``static_reflections`` list."""
        return {"position": [round(float(v), 6) for v in self.position_world],
                "radius_m": round(float(self.radius_m), 6),
                "observations": int(self.n_observations), "cameras": list(self.cameras)}


def _fail(source: str, key: str, expected: str, got: Any) -> RigError:
    text = repr(got)
    return RigError(f"{source}: key {key!r}: expected {expected}, got {text if len(text) <= 60 else text[:57] + '...'}")


def _finite_number(value: Any) -> Optional[float]:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def rig_reflections(rig: Rig) -> list[StaticReflection]:
    """The known reflections of a rig file (its ``static_reflections`` key; none without it).

    Raises
    ------
    RigError
        If the key is not a list of objects with a ``position`` of three finite
        numbers, an optional positive ``radius_m``, a count ``observations`` and a
        list of camera ids ``cameras``.
    """
    entries = rig.extra.get(REFLECTIONS_KEY)
    if entries is None:
        return []
    source = f"rig {rig.source}" if rig.source else "rig"
    if not isinstance(entries, list):
        raise _fail(source, REFLECTIONS_KEY, "a list of objects with 'position'", entries)
    out = []
    for i, entry in enumerate(entries):
        key = f"{REFLECTIONS_KEY}[{i}]"
        if not isinstance(entry, dict):
            raise _fail(source, key, "an object with 'position'", entry)
        position = entry.get("position")
        numbers = [_finite_number(v) for v in position] if isinstance(position, list) else []
        if len(numbers) != 3 or any(v is None for v in numbers):
            raise _fail(source, f"{key}.position", "a list of 3 finite numbers (metres)", position)
        radius = entry.get("radius_m", DEFAULT_RADIUS_M)
        if _finite_number(radius) is None or not 0 < float(radius) < 1e3:
            raise _fail(source, f"{key}.radius_m", "a positive number of metres", radius)
        count = entry.get("observations", 0)
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise _fail(source, f"{key}.observations", "a count (an integer >= 0)", count)
        cameras = entry.get("cameras", [])
        if not isinstance(cameras, list) or not all(isinstance(c, str) for c in cameras):
            raise _fail(source, f"{key}.cameras", "a list of camera ids", cameras)
        out.append(StaticReflection(np.array(numbers), float(radius), count, tuple(cameras)))
    return out


def reflections_to_json(reflections: Sequence[StaticReflection]) -> list[dict]:
    """The value of the rig file's ``static_reflections`` key."""
    return [r.to_dict() for r in reflections]


def with_reflections(rig: Rig, reflections: Sequence[StaticReflection]) -> Rig:
    """``rig`` with its ``static_reflections`` key set to ``reflections`` (an empty list says none were seen).

    Parameters
    ----------
    rig : Rig
        The rig; left unchanged.
    reflections : sequence of StaticReflection
        The reflections (world frame, metres), replacing any the rig held.

    Returns
    -------
    Rig
        A new rig with the same cameras and ``source``, its extra keys those of ``rig`` with
        ``static_reflections`` set (:func:`reflections_to_json`).
    """
    extra = dict(rig.extra)
    extra[REFLECTIONS_KEY] = reflections_to_json(reflections)
    return Rig(rig.cameras, extra, rig.source)


# -- finding them in a calibration session ----------------------------------------------

def _joint_angles(cam: RigCamera, frames: Any) -> tuple[np.ndarray, np.ndarray]:
    """A camera's joint angles at its frames: the readings at the stamps plus the rig's
    ``joint_time_offset_ns`` (:meth:`FrameBlobs.readings_at`) through the rig's encoder model."""
    pan, tilt = cam.joint_angles(*frames.readings_at(int(cam.joint_time_offset_ns)))
    return np.asarray(pan, dtype=float), np.asarray(tilt, dtype=float)


def _uv_list(frames_uv: Sequence, n_frames: int, what: str) -> list[np.ndarray]:
    if len(frames_uv) != n_frames:
        raise MocapError(f"{what}: expected the blobs of {n_frames} frames, got {len(frames_uv)}.")
    out = []
    for uv in frames_uv:
        uv = np.asarray(uv, dtype=float)
        if uv.size == 0:
            uv = uv.reshape(0, 2)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise MocapError(f"{what}: expected each frame's blobs of shape (k, 2), got {uv.shape}.")
        out.append(uv)
    return out


def blobs_off_control_points(rig: Rig, blobs: Mapping[str, Any], points_world: np.ndarray,
                             exclude_px: float = 3.0) -> dict[str, list[np.ndarray]]:
    """Every frame's blobs farther than ``exclude_px`` from every control point's projection.

    Parameters
    ----------
    rig : Rig
        The fitted rig.
    blobs : mapping of camera id to :class:`mocaptools.calibration.FrameBlobs`
    points_world : ndarray, shape (m, 3)
        The control points.

    Returns
    -------
    dict of camera id to list of ndarray, shape (k', 2)
    """
    points_world = np.asarray(points_world, dtype=float).reshape(-1, 3)
    out = {}
    for cam_id, frames in blobs.items():
        cam = rig[cam_id]
        pan, tilt = _joint_angles(cam, frames)
        uvs = _uv_list(frames.uv_px, len(pan), f"camera {cam_id}")
        if len(points_world) and len(pan):
            predicted, seen = cam.sees(points_world, pan, tilt, margin_px=-2 * exclude_px)
        else:
            predicted, seen = np.zeros((len(pan), 0, 2)), np.zeros((len(pan), 0), bool)
        kept = []
        for f, uv in enumerate(uvs):
            p = predicted[f][seen[f]]
            if len(uv) and len(p):
                near = (np.linalg.norm(uv[:, None, :] - p[None, :, :], axis=2) < exclude_px).any(axis=1)
                uv = uv[~near]
            kept.append(uv)
        out[cam_id] = kept
    return out


@dataclass
class _CameraBlobs:
    """One camera's unexplained blobs of the whole session, flattened."""

    cam: RigCamera
    pan_rad: np.ndarray          # (n_frames,) angles (encoder model applied)
    tilt_rad: np.ndarray
    pose: np.ndarray             # (n_frames,) pose id (angles to POSE_RAD)
    uv_px: np.ndarray            # (b, 2)
    frame: np.ndarray            # (b,) frame of each blob
    claimed: np.ndarray = field(default=None)   # (b,) explained by a reflection already

    def __post_init__(self):
        if self.claimed is None:
            self.claimed = np.zeros(len(self.frame), bool)
        # every frame's pose, once (the positions checked against them are many)
        R_world_cam, self.centre_world = self.cam.world_from_cam(self.pan_rad, self.tilt_rad)
        self.R_world_cam = np.asarray(R_world_cam).reshape(-1, 3, 3)
        self.centre_world = np.asarray(self.centre_world).reshape(-1, 3)
        self.field_radius = self.cam.field_radius()

    def sees(self, position_world: np.ndarray, margin_px: float) -> tuple[np.ndarray, np.ndarray]:
        """``position_world`` projected into every frame: uv (n_frames, 2) and whether the frame sees it
        (as :meth:`RigCamera.sees`)."""
        from . import camera as _camera

        p_cam = np.einsum("nji,nj->ni", self.R_world_cam, position_world - self.centre_world)
        uv = _camera.project(p_cam, self.cam.intrinsics)
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            radius = np.hypot(p_cam[:, 0], p_cam[:, 1]) / z
        return uv, (z > 0) & (radius < self.field_radius) & self.cam.in_image(uv, margin_px)

    def rays(self, blobs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The camera centres (b, 3) and unit world rays (b, 3) of some of the blobs."""
        from . import camera as _camera

        f = self.frame[blobs]
        rays_cam = _camera.unproject(self.uv_px[blobs], self.cam.intrinsics)
        rays = np.einsum("nij,nj->ni", self.R_world_cam[f], rays_cam)
        return self.centre_world[f], rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _pose_ids(pan_rad: np.ndarray, tilt_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quantised pan, tilt and a pose id per frame."""
    qp = np.round(pan_rad / POSE_RAD).astype(np.int64)
    qt = np.round(tilt_rad / POSE_RAD).astype(np.int64)
    _, pose = np.unique(np.stack([qp, qt], axis=1), axis=0, return_inverse=True)
    return qp, qt, pose.reshape(-1)


def _fixed_in_image(uv_px: np.ndarray, frame: np.ndarray, qpan: np.ndarray, qtilt: np.ndarray) -> np.ndarray:
    """Blobs at a pixel that holds blobs at several pan and several tilt angles (hot pixels, dirt)."""
    if len(uv_px) == 0:
        return np.zeros(0, bool)
    cells, cell_of = np.unique(np.round(uv_px).astype(np.int64), axis=0, return_inverse=True)
    cell_of = cell_of.reshape(-1)

    def distinct(*angles) -> np.ndarray:
        """How many distinct values of ``angles`` each pixel's blobs have, shape (n_cells,)."""
        pairs = np.unique(np.stack([cell_of, *(a[frame] for a in angles)], axis=1), axis=0)
        return np.bincount(pairs[:, 0], minlength=len(cells))

    fixed = (distinct(qpan) >= 2) & (distinct(qtilt) >= 2) & (distinct(qpan, qtilt) >= 3)
    return fixed[cell_of]


def _instants(stamps_ns: Sequence[np.ndarray]) -> list[list[tuple[int, int]]]:
    """The frames of all cameras grouped by instant: lists of ``(camera index, frame index)``.

    A frame joins the group opened by the earliest frame within 0.4 of the
    shortest median frame period that has no frame of its camera yet.
    """
    periods = [float(np.median(np.diff(np.sort(s)))) for s in stamps_ns if len(s) > 1]
    periods = [p for p in periods if p > 0]
    tolerance = 0.4 * min(periods) if periods else math.inf
    t = np.concatenate([np.asarray(s, dtype=np.int64) for s in stamps_ns]) if stamps_ns else np.zeros(0, np.int64)
    c = np.concatenate([np.full(len(s), i) for i, s in enumerate(stamps_ns)]) if stamps_ns else np.zeros(0, int)
    f = np.concatenate([np.arange(len(s)) for s in stamps_ns]) if stamps_ns else np.zeros(0, int)
    order = np.lexsort((c, t))
    groups: list[list[tuple[int, int]]] = []
    start = None
    members: set[int] = set()
    for i in order.tolist():
        if start is None or t[i] - start > tolerance or int(c[i]) in members:
            groups.append([])
            start, members = t[i], set()
        groups[-1].append((int(c[i]), int(f[i])))
        members.add(int(c[i]))
    return groups


def _candidates(cameras: list[_CameraBlobs], per_frame: list[list[np.ndarray]], instants, gate_px: float,
                batch: int = 64) -> np.ndarray:
    """The points that the blobs of two or more cameras at one instant agree on, shape (n, 3)."""
    from .triangulation import CameraDetections, match_and_triangulate, views_of_steps

    entries = []
    for instant in instants:
        entry = [CameraDetections(cameras[c].cam, cameras[c].pan_rad[f], cameras[c].tilt_rad[f], per_frame[c][f])
                 for c, f in instant if len(per_frame[c][f])]
        if len(entry) >= 2:
            entries.append(entry)
    points_world = [np.zeros((0, 3))]
    for i in range(0, len(entries), batch):
        for views in views_of_steps(entries[i:i + batch]):
            points_world.append(match_and_triangulate(views, min_views=2, gate_px=gate_px).markers_world)
    return np.concatenate(points_world)


#: The largest number of cells along the three axes together (as a product) that `_close_pairs`
#: packs into one int64 key.
_MAX_KEYS = 1 << 62


def _close_pairs(points: np.ndarray, radius_m: float) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Edges that link ``points`` (n, 3) as their distances of at most ``radius_m`` do, as two
    index arrays (in no particular order): every pair of points of different grid cells at
    most ``radius_m`` apart, and each point to the first point of its cell. The cells are
    ``radius_m / sqrt(3)`` (a shade less) on a side, so any two points of one cell lie within
    ``radius_m`` of each other.

    A pair of different cells is checked when they are at most two apart along each axis
    (the farthest a pair within ``radius_m`` can be), its squared distance against
    ``radius_m ** 2``. Returns None where the cells would not fit one int64 key (points
    spread over more than about 10^6 cells along an axis, or not finite)."""
    side = radius_m / math.sqrt(3.0) * (1.0 - 1e-9)
    cells = np.floor(points / side)
    low = cells.min(axis=0)
    span = cells.max(axis=0) - low + 5.0                # room for the neighbours two cells beyond
    if not np.all(np.isfinite(span)) or float(np.prod(span)) >= _MAX_KEYS:
        return None
    ix = (cells - low + 2.0).astype(np.int64)
    ny, nz = int(span[1]), int(span[2])
    keys = (ix[:, 0] * ny + ix[:, 1]) * nz + ix[:, 2]
    order = np.argsort(keys, kind="stable")
    cell_keys, starts, counts = np.unique(keys[order], return_index=True, return_counts=True)
    sorted_points = points[order]
    firsts, seconds = [], []
    r2 = radius_m * radius_m
    for du in range(0, 3):
        for dv in range(-2, 3):
            for dw in range(-2, 3):
                if (du, dv, dw) <= (0, 0, 0):           # each pair of cells once, a cell with itself never
                    continue
                step = (du * ny + dv) * nz + dw
                at = np.searchsorted(cell_keys, cell_keys + step)
                found = at < len(cell_keys)
                found[found] = cell_keys[at[found]] == cell_keys[found] + step
                a, b = np.flatnonzero(found), at[found]
                per = counts[a] * counts[b]
                if not per.sum():
                    continue
                which = np.repeat(np.arange(len(a)), per)
                within = np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
                i = starts[a][which] + within // counts[b][which]
                j = starts[b][which] + within % counts[b][which]
                d = sorted_points[i] - sorted_points[j]
                close = (d * d).sum(axis=1) <= r2
                firsts.append(order[i[close]])
                seconds.append(order[j[close]])
    same = np.repeat(order[starts], counts)             # each point with its cell's first point
    firsts.append(same)
    seconds.append(order)
    return np.concatenate(firsts), np.concatenate(seconds)


def _components(n: int, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The connected components of ``n`` nodes linked by the edges ``first[k] -- second[k]``:
    each node's label, 0, 1, ... in the order of the components' lowest nodes.

    Each node points to a lower one of its component (at the end, to the lowest): in every
    round, each edge hooks its ends and their parents to the lower grandparent of the other
    end, then every node jumps to its grandparent, until no grandparent changes (FastSV,
    Zhang, Azad and Hu 2020: a few rounds even for long chains)."""
    parent = np.arange(n)
    grand = parent.copy()
    while True:
        np.minimum.at(parent, parent[first], grand[second])
        np.minimum.at(parent, parent[second], grand[first])
        np.minimum.at(parent, first, grand[second])
        np.minimum.at(parent, second, grand[first])
        np.minimum(parent, parent[parent], out=parent)
        new = parent[parent]
        if np.array_equal(new, grand):
            break
        grand = new
    while not np.array_equal(parent[parent], parent):       # every node to its root
        parent = parent[parent]
    return np.unique(parent, return_inverse=True)[1].reshape(-1)


def _clusters(points: np.ndarray, radius_m: float, min_size: int) -> list[np.ndarray]:
    """Groups of points linked by distances of at most ``radius_m``, largest first, then by their
    lowest index (indices, increasing)."""
    if len(points) == 0:
        return []
    points = np.asarray(points, dtype=float)
    pairs = _close_pairs(points, radius_m)
    if pairs is None:                                   # points too far apart for one key: scipy's tree
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        found = cKDTree(points).query_pairs(radius_m, output_type="ndarray")
        graph = coo_matrix((np.ones(len(found)), (found[:, 0], found[:, 1])), shape=(len(points), len(points)))
        label = connected_components(graph, directed=False)[1]
    else:
        label = _components(len(points), *pairs)
    sizes = np.bincount(label)
    big = np.flatnonzero(sizes >= min_size)
    big = big[np.lexsort((big, -sizes[big]))]
    return [np.flatnonzero(label == k) for k in big]


@dataclass
class _Support:
    """The blobs that a candidate position explains, per camera."""

    blobs: list            # per camera: indices of the hit blobs (one per frame, nearest)
    n_seen: int            # frames (all cameras) that have the position in view
    n_hits: int
    n_poses: int
    cameras: list


def _support(position: np.ndarray, cameras: list[_CameraBlobs], verify_px: float) -> _Support:
    hits, n_seen, n_poses, seen_by = [], 0, 0, []
    for data in cameras:
        if len(data.pan_rad) == 0:
            hits.append(np.zeros(0, int))
            continue
        uv, seen = data.sees(position, margin_px=1.0)
        n_seen += int(seen.sum())
        d = np.linalg.norm(data.uv_px - uv[data.frame], axis=1) if len(data.frame) else np.zeros(0)
        ok = np.flatnonzero((d < verify_px) & seen[data.frame] & ~data.claimed)
        if len(ok):
            order = np.lexsort((d[ok], data.frame[ok]))
            ok = ok[order]
            first = np.r_[True, data.frame[ok][1:] != data.frame[ok][:-1]]
            ok = ok[first]
        hits.append(ok)
        if len(ok):
            seen_by.append(data.cam.id)
            n_poses += len(np.unique(data.pose[data.frame[ok]]))
    return _Support(hits, n_seen, sum(len(h) for h in hits), n_poses, seen_by)


def _refine(position: np.ndarray, cameras: list[_CameraBlobs], support: _Support) -> tuple[np.ndarray, float]:
    """The least-squares point of the hit blobs' rays (each weighted as a pixel error), and
    the RMS distance of the rays from it, metres."""
    origins, directions = zip(*(data.rays(hit) for data, hit in zip(cameras, support.blobs) if len(hit)))
    o, d = np.concatenate(origins), np.concatenate(directions)
    position = depth_weighted_ray_point(o, d, position, passes=2, min_depth_m=0.1)
    across = np.einsum("nij,nj->ni", np.eye(3)[None] - d[:, :, None] * d[:, None, :], position - o)
    return position, float(np.sqrt(np.mean(np.einsum("ni,ni->n", across, across))))


def _unexplained_blobs(rig: Rig, blobs: Mapping[str, Any], unmatched: Mapping[str, Sequence[np.ndarray]]
                       ) -> tuple[list[_CameraBlobs], list[list[np.ndarray]], list[np.ndarray]]:
    """Per camera of ``rig`` in ``blobs``: its unexplained blobs but those fixed in the image,
    flattened (`_CameraBlobs`) and frame by frame, and its frames' stamps."""
    cameras: list[_CameraBlobs] = []
    per_frame: list[list[np.ndarray]] = []
    stamps = []
    for cam_id in [c.id for c in rig if c.id in blobs]:
        cam, frames = rig[cam_id], blobs[cam_id]
        pan, tilt = _joint_angles(cam, frames)
        stamp = np.asarray(frames.stamps_ns, dtype=np.int64)
        if not len(stamp) == len(pan) == len(tilt):
            raise MocapError(f"camera {cam_id}: expected stamps_ns, pan_rad and tilt_rad of one length, got "
                             f"{len(stamp)}, {len(pan)}, {len(tilt)}.")
        uvs = _uv_list(unmatched.get(cam_id, [np.zeros((0, 2))] * len(pan)), len(pan), f"camera {cam_id}")
        qp, qt, pose = _pose_ids(pan, tilt) if len(pan) else (np.zeros(0, int),) * 3
        frame = np.repeat(np.arange(len(uvs)), [len(uv) for uv in uvs])
        uv_all = np.concatenate(uvs) if uvs else np.zeros((0, 2))
        fixed = _fixed_in_image(uv_all, frame, qp, qt)
        if fixed.any():
            log.debug("%s: %d blobs fixed in the image left out", cam_id, int(fixed.sum()))
        uv_all, frame = uv_all[~fixed], frame[~fixed]
        cameras.append(_CameraBlobs(cam, pan, tilt, pose, uv_all, frame))
        bounds = np.searchsorted(frame, np.arange(len(uvs) + 1))
        per_frame.append([uv_all[bounds[f]:bounds[f + 1]] for f in range(len(uvs))])
        stamps.append(stamp)
    return cameras, per_frame, stamps


def find_static_reflections(rig: Rig, blobs: Mapping[str, Any], unmatched: Mapping[str, Sequence[np.ndarray]], *,
                            gate_px: float = 1.5, verify_px: float = 2.0, cluster_m: float = 0.02,
                            min_cameras: int = 2, min_poses: int = 3, min_frames: int = 5,
                            min_hit_rate: float = 0.5, control_points_world: Optional[np.ndarray] = None,
                            ) -> list[StaticReflection]:
    """Bright spots fixed in the world that a calibration session shows (see the module docstring).

    Parameters
    ----------
    rig : Rig
        The calibrated rig.
    blobs : mapping of camera id to :class:`mocaptools.calibration.FrameBlobs`
        Per camera, its frames' stamps, raw joint readings (read again at each
        stamp plus the rig's ``joint_time_offset_ns`` where the joint series are
        given; the rig's encoder model is applied here) and blobs.
    unmatched : mapping of camera id to list of ndarray, shape (k, 2)
        Per camera and frame, the blobs no control point explains
        (:func:`blobs_off_control_points` makes them).
    gate_px : float
        The matching gate of the blobs of one instant.
    verify_px : float
        How close to a reflection's projection a blob must be to count for it.
    cluster_m : float
        Points of different instants closer than this are one candidate.
    control_points_world : ndarray, shape (m, 3), optional
        The control points: a candidate within ``DEFAULT_RADIUS_M`` of one is no
        reflection (its blobs are a control point's left unmatched).
    min_cameras, min_poses, min_frames : int
        A reflection needs blobs in this many cameras, at this many distinct
        (camera, pose) pairs, in this many frames.
    min_hit_rate : float
        The fraction of the frames having it in view that must show it.

    Returns
    -------
    list of StaticReflection
        Best supported first.
    """
    cameras, per_frame, stamps = _unexplained_blobs(rig, blobs, unmatched)
    if len(cameras) < 2:
        return []
    points = _candidates(cameras, per_frame, _instants(stamps), gate_px)
    found: list[StaticReflection] = []
    controls = None if control_points_world is None else np.asarray(control_points_world, float).reshape(-1, 3)
    for members in _clusters(points, cluster_m, min_size=1):
        position = np.median(points[members], axis=0)
        if any(np.linalg.norm(position - r.position_world) < r.radius_m for r in found):
            continue
        support = _support(position, cameras, verify_px)
        rms_m = math.inf
        for _ in range(3):
            if len(support.cameras) < 2:
                break
            position, rms_m = _refine(position, cameras, support)
            support = _support(position, cameras, verify_px)
        if not (len(support.cameras) >= min_cameras and support.n_poses >= min_poses
                and support.n_hits >= min_frames and support.n_hits >= min_hit_rate * max(support.n_seen, 1)
                and np.isfinite(rms_m)):
            continue
        if controls is not None and len(controls) and \
                np.min(np.linalg.norm(controls - position, axis=1)) < DEFAULT_RADIUS_M:
            continue
        for data, hit in zip(cameras, support.blobs):
            data.claimed[hit] = True
        radius = max(DEFAULT_RADIUS_M, 5.0 * rms_m)
        found.append(StaticReflection(position, radius, support.n_hits, tuple(support.cameras)))
        log.debug("static reflection at %s: %d blobs of %d frames in view, %s, rms %.2f mm",
                  np.round(position, 4), support.n_hits, support.n_seen, ",".join(support.cameras), 1e3 * rms_m)
    found.sort(key=lambda r: (-r.n_observations, *r.position_world.tolist()))
    log.info("%d static reflections found", len(found))
    return found


# -- leaving them out at reconstruction ---------------------------------------------------

#: One spooled tracked row.
_ROW = np.dtype([("time_ns", "<i8"), ("frame", "<i8"), ("track", "<i8"), ("position_world", "<f8", (3,)),
                 ("n_views", "<i8"), ("residual_px", "<f8"), ("residual_mm", "<f8"), ("cameras", "<i8"),
                 ("filled", "?"), ("near", "?")])
_READ_ROWS = 1 << 16


class _TrackStats:
    """Running sums of every track's measured positions: enough to tell whether it stayed put."""

    def __init__(self):
        self.size = 0
        self.n = np.zeros(0, np.int64)
        self.n_near = np.zeros(0, np.int64)
        self.first_ns = np.zeros(0, np.int64)
        self.last_ns = np.zeros(0, np.int64)
        self.first_world = np.zeros((0, 3))     # the first measured position
        self.sum_d = np.zeros((0, 3))           # sums of (position - first position)
        self.sum_d2 = np.zeros((0, 3))          # sums of its squares
        self.low_world = np.zeros((0, 3))
        self.high_world = np.zeros((0, 3))

    def grow(self, n_tracks: int) -> None:
        if n_tracks <= len(self.n):
            self.size = max(self.size, n_tracks)
            return
        capacity = max(n_tracks, 2 * len(self.n), 64)
        extra = capacity - len(self.n)
        for name in ("n", "n_near", "first_ns", "last_ns"):
            setattr(self, name, np.concatenate([getattr(self, name), np.zeros(extra, np.int64)]))
        for name in ("first_world", "sum_d", "sum_d2"):
            setattr(self, name, np.concatenate([getattr(self, name), np.zeros((extra, 3))]))
        self.low_world = np.concatenate([self.low_world, np.full((extra, 3), np.inf)])
        self.high_world = np.concatenate([self.high_world, np.full((extra, 3), -np.inf)])
        self.size = n_tracks

    def add(self, track: np.ndarray, time_ns: np.ndarray, markers_world: np.ndarray, near: np.ndarray) -> None:
        """Measured rows (in frame order): their tracks, stamps, positions (world frame, metres)
        and whether each lies near a known reflection."""
        if not len(track):
            return
        self.grow(int(track.max()) + 1)
        order = np.argsort(track, kind="stable")
        track, time_ns, markers_world, near = track[order], time_ns[order], markers_world[order], near[order]
        starts = np.flatnonzero(np.r_[True, track[1:] != track[:-1]])
        ids = track[starts]                                  # each once: fancy-index updates are safe
        new = self.n[ids] == 0
        self.first_world[ids[new]] = markers_world[starts[new]]
        self.first_ns[ids[new]] = time_ns[starts[new]]
        d = markers_world - self.first_world[track]
        self.sum_d[ids] += np.add.reduceat(d, starts, axis=0)
        self.sum_d2[ids] += np.add.reduceat(d * d, starts, axis=0)
        self.n[ids] += np.diff(np.r_[starts, len(track)])
        self.n_near[ids] += np.add.reduceat(near.astype(np.int64), starts)
        self.low_world[ids] = np.minimum(self.low_world[ids], np.minimum.reduceat(markers_world, starts, axis=0))
        self.high_world[ids] = np.maximum(self.high_world[ids], np.maximum.reduceat(markers_world, starts, axis=0))
        self.last_ns[ids] = np.maximum(self.last_ns[ids], np.maximum.reduceat(time_ns, starts))

    def static(self, span_ns: int) -> np.ndarray:
        """Which tracks are static (module docstring), shape (size,) bool."""
        size = self.size
        n = self.n[:size]
        seen = n > 0
        count = np.maximum(n, 1)[:, None]
        mean_d = self.sum_d[:size] / count
        var = np.maximum(self.sum_d2[:size] / count - mean_d ** 2, 0.0).sum(axis=1)
        extent = np.linalg.norm(self.high_world[:size] - self.low_world[:size], axis=1)
        near = seen & (self.n_near[:size] >= NEAR_TRACK_FRACTION * n)
        still = np.flatnonzero(seen & (np.sqrt(var) <= STILL_RMS_M) & (extent <= STILL_EXTENT_M))
        static = near.copy()
        if len(still):
            mean = self.first_world[still] + mean_d[still]
            needed_ns = min(STATIC_SPAN_S * 1e9, STATIC_SPAN_FRACTION * span_ns)
            for members in _clusters(mean, SITE_M, min_size=1):
                tracks = still[members]
                rows = int(n[tracks].sum())
                span = int(self.last_ns[tracks].max() - self.first_ns[tracks].min())
                if rows >= MIN_SITE_ROWS and span > 0 and span >= needed_ns:
                    static[tracks] = True
        return static


class StaticFilter:
    """Leaves the static reflections out of tracked rows, or flags them (module docstring).

    Parameters
    ----------
    reflections : sequence of StaticReflection
        The known reflections (:func:`rig_reflections`).
    keep_static : bool
        Keep the static rows (flagged) instead of leaving them out.
    spool_dir : str or PathLike, optional
        Where the rows wait (an anonymous temporary file; default the system's).

    Notes
    -----
    :meth:`add` the tracked rows in frame order, then iterate :meth:`rows` once;
    use it as a context manager (or :meth:`close` it) so that the spool goes.
    """

    def __init__(self, reflections: Sequence[StaticReflection] = (), *, keep_static: bool = False,
                 spool_dir: Optional[os.PathLike] = None):
        self.keep_static = bool(keep_static)
        self._centres = np.array([r.position_world for r in reflections], dtype=float).reshape(-1, 3)
        self._radii = np.array([r.radius_m for r in reflections], dtype=float)
        self._stats = _TrackStats()
        self._spool = tempfile.TemporaryFile(dir=spool_dir, prefix=".mocap-static-rows.")
        self._n_rows = 0
        self._with_rays = False     # whether the rows carry residual_mm and cameras
        #: Rows found static (left out, or flagged), and tracks all of whose rows are static.
        self.n_static_rows = 0
        self.n_static_tracks = 0
        #: Tracks and measured (not filled) rows of the output.
        self.n_tracks = 0
        self.n_points = 0

    def near(self, markers_world: np.ndarray) -> np.ndarray:
        """Whether points lie within the radius of the known reflection nearest them.

        Parameters
        ----------
        markers_world : ndarray, shape (n, 3)
            World frame, metres.

        Returns
        -------
        ndarray of bool, shape (n,)
        """
        markers_world = np.asarray(markers_world, dtype=float).reshape(-1, 3)
        if not len(self._radii):
            return np.zeros(len(markers_world), bool)
        best = np.full(len(markers_world), np.inf)          # squared distance to the nearest reflection
        nearest = np.zeros(len(markers_world), dtype=np.int64)
        for k, centre in enumerate(self._centres):          # a rig knows a few reflections
            d = markers_world - centre
            d2 = (d * d).sum(axis=1)
            closer = d2 < best
            best[closer] = d2[closer]
            nearest[closer] = k
        return np.sqrt(best) <= self._radii[nearest]

    def add(self, rows: pd.DataFrame) -> None:
        """Tracked rows (``time_ns``, ``frame``, ``track``, ``x``, ``y``, ``z``, optional
        ``n_views``, ``residual_px``, ``residual_mm``, ``cameras``, ``filled``), in frame order."""
        n = len(rows)
        if n == 0:
            return
        table = np.empty(n, _ROW)
        table["time_ns"] = rows["time_ns"].to_numpy(np.int64)
        table["frame"] = rows["frame"].to_numpy(np.int64)
        table["track"] = rows["track"].to_numpy(np.int64)
        for k, axis in enumerate("xyz"):
            table["position_world"][:, k] = rows[axis].to_numpy(float)
        markers_world = table["position_world"]
        table["n_views"] = rows["n_views"].to_numpy(np.int64) if "n_views" in rows else 0
        table["residual_px"] = rows["residual_px"].to_numpy(float) if "residual_px" in rows else np.nan
        table["residual_mm"] = rows["residual_mm"].to_numpy(float) if "residual_mm" in rows else np.nan
        table["cameras"] = rows["cameras"].fillna(0).to_numpy(np.int64) if "cameras" in rows else 0
        self._with_rays |= "residual_mm" in rows or "cameras" in rows
        filled = rows["filled"].to_numpy(bool) if "filled" in rows else np.zeros(n, bool)
        table["filled"] = filled
        near = self.near(markers_world)
        table["near"] = near
        measured = ~filled
        self._stats.grow(int(table["track"].max()) + 1)
        self._stats.add(table["track"][measured], table["time_ns"][measured], markers_world[measured],
                        near[measured])
        self._spool.write(memoryview(table).cast("B"))
        self._n_rows += n

    def rows(self, span_ns: int) -> Iterator[pd.DataFrame]:
        """The rows added, in their order, with a ``static`` column: static rows left out
        (tracks renumbered without gaps) or, with ``keep_static``, flagged.

        ``span_ns`` is the session's length (from its first time step to its last).
        """
        import pandas as pd

        static_track = self._stats.static(int(span_ns))
        self.n_static_tracks = int(static_track.sum())
        renumber = np.arange(len(static_track)) - np.cumsum(static_track) + static_track
        self.n_tracks = len(static_track) if self.keep_static else len(static_track) - self.n_static_tracks
        self._spool.flush()
        self._spool.seek(0)
        while True:
            data = self._spool.read(_READ_ROWS * _ROW.itemsize)
            if not data:
                break
            table = np.frombuffer(data, _ROW)
            track = table["track"]
            static = table["near"] | static_track[track]
            self.n_static_rows += int(static.sum())
            if not self.keep_static:
                table, static = table[~static], static[~static]
                track = renumber[table["track"]]
            self.n_points += int(np.count_nonzero(~table["filled"]))
            markers_world = table["position_world"]
            columns = {
                "time_ns": table["time_ns"], "frame": table["frame"], "track": track,
                "x": markers_world[:, 0], "y": markers_world[:, 1], "z": markers_world[:, 2],
                "n_views": table["n_views"],
                "residual_px": table["residual_px"], "filled": table["filled"], "static": static}
            if self._with_rays:
                columns |= {"residual_mm": table["residual_mm"], "cameras": table["cameras"]}
            yield pd.DataFrame(columns)
        if self.n_static_rows:
            log.info("%d rows of %d static tracks %s", self.n_static_rows, self.n_static_tracks,
                     "flagged" if self.keep_static else "left out")

    def close(self) -> None:
        """Remove the spool."""
        self._spool.close()

    def __enter__(self) -> "StaticFilter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
