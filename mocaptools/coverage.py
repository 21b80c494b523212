"""Fixed-camera versus tracked coverage: the paper's circle-area ratio (FORMAT.md section 4).

Each set of measured points is projected on the floor (x, y) and its area is that
of the smallest circle enclosing it (Welzl's algorithm, exact, float64). Tracked
points are the markers reconstructed from the tracking session. Fixed points are
either the markers of a second, fixed-camera recording, or, counterfactually,
those tracked points that at least ``min_views`` cameras would have seen (in
front of the camera, inside the image) had every camera been held at the median
of its measured angles over the session.

The markers of a session are those of its markers file
(:class:`mocaptools.points.MarkersFile`), or reconstructed on the fly
(:func:`mocaptools.reconstruction.reconstruct_points`, the rows ``mocap
reconstruct`` writes); either way the measured rows seen by at least
``min_views`` cameras, to the micrometre (:class:`MarkerCollector`), so that
both give the same report.

Beyond the paper: the convex-hull area, the floor area of the 10 cm cells that
hold a measured point, and ``trim``, which drops the farthest fraction of points
from the centroid first (one stray marker decides a circle).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .errors import MocapError
from .points import PointTable
from .rig import Rig

__all__ = ["PAPER_RATIO", "Circle", "AreaStats", "CoverageMarkers", "CoveragePoints", "MarkerCollector", "smallest_enclosing_circle",
           "area_stats", "counterfactual_fixed", "coverage", "coverage_of", "coverage_points", "median_angles"]

#: The paper's tracked / fixed circle-area ratio.
PAPER_RATIO = 2.364


@dataclass(frozen=True)
class Circle:
    """A circle on the floor.

    Attributes
    ----------
    center : tuple of float, shape (2,)
        Its centre ``(x, y)`` in the world frame, metres.
    radius_m : float
        Its radius, metres.
    """

    center: tuple[float, float]
    radius_m: float

    @property
    def area_m2(self) -> float:
        """Its area, square metres."""
        return math.pi * self.radius_m ** 2


def _circle_two(a, b) -> tuple[float, float, float]:
    cx, cy = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
    return cx, cy, math.hypot(a[0] - cx, a[1] - cy)


def _circle_three(a, b, c) -> tuple[float, float, float] | None:
    bx, by = b[0] - a[0], b[1] - a[1]
    cx, cy = c[0] - a[0], c[1] - a[1]
    d = 2 * (bx * cy - by * cx)
    if d == 0:
        return None
    b2, c2 = bx * bx + by * by, cx * cx + cy * cy
    ux = (cy * b2 - by * c2) / d
    uy = (bx * c2 - cx * b2) / d
    return ux + a[0], uy + a[1], math.hypot(ux, uy)


def _inside(circle, p, eps: float = 1e-12) -> bool:
    return math.hypot(p[0] - circle[0], p[1] - circle[1]) <= circle[2] * (1 + eps) + eps


def smallest_enclosing_circle(points_xy: np.ndarray, seed: int = 0) -> Circle:
    """The smallest circle enclosing the points (Welzl's algorithm, expected linear time).

    Parameters
    ----------
    points_xy : ndarray, shape (n, 2)

    Returns
    -------
    Circle
        Radius 0 for a single point; raises MocapError for none.
    """
    pts = np.unique(np.asarray(points_xy, dtype=float).reshape(-1, 2), axis=0)
    if len(pts) == 0:
        raise MocapError("no points to enclose")
    # only the convex hull's vertices can lie on the circle
    if len(pts) > 3:
        try:
            pts = pts[ConvexHull(pts).vertices]
        except QhullError:       # all on a line
            pass
    order = [tuple(p) for p in pts]
    random.Random(seed).shuffle(order)
    circle = None
    for i, p in enumerate(order):
        if circle is not None and _inside(circle, p):
            continue
        circle = (p[0], p[1], 0.0)
        for j in range(i):
            q = order[j]
            if _inside(circle, q):
                continue
            circle = _circle_two(p, q)
            for k in range(j):
                r = order[k]
                if _inside(circle, r):
                    continue
                three = _circle_three(p, q, r)
                if three is not None:
                    circle = three
    return Circle((float(circle[0]), float(circle[1])), float(circle[2]))


@dataclass(frozen=True)
class AreaStats:
    """How much floor a set of points covers.

    Attributes
    ----------
    circle : Circle
        The smallest circle enclosing the points.
    n_points : int
        Points counted (after any trim).
    hull_area_m2 : float
        Area of their convex hull, square metres (0 for fewer than three).
    cell_area_m2 : float
        Floor area of the square cells holding a point, square metres.
    cell_m : float
        The cells' side, metres.
    """

    circle: Circle
    n_points: int
    hull_area_m2: float
    cell_area_m2: float
    cell_m: float

    def to_dict(self) -> dict:
        """The figures as ``COVERAGE.json`` holds them for one set of points."""
        return {"area_m2": self.circle.area_m2, "center": list(self.circle.center), "radius_m": self.circle.radius_m,
                "n_points": self.n_points, "hull_area_m2": self.hull_area_m2,
                "cell_area_m2": self.cell_area_m2, "cell_m": self.cell_m}


def _trimmed(points_xy: np.ndarray, trim: float) -> np.ndarray:
    if trim <= 0 or len(points_xy) < 3:
        return points_xy
    d = np.linalg.norm(points_xy - np.median(points_xy, axis=0), axis=1)
    keep = d <= np.quantile(d, 1.0 - trim)
    return points_xy[keep]


def area_stats(points_xy: np.ndarray, *, trim: float = 0.0, cell_m: float = 0.1) -> AreaStats:
    """Circle, convex-hull and occupied-cell areas of floor points.

    Parameters
    ----------
    points_xy : ndarray, shape (n, 2)
    trim : float
        Drop this fraction of the points farthest from their median first.
    cell_m : float
        Size of the square cells counted as covered when they hold a point.
    """
    if not 0 <= trim < 1:
        raise MocapError(f"trim must be in [0, 1), got {trim}")
    pts = _trimmed(np.asarray(points_xy, dtype=float).reshape(-1, 2), trim)
    if len(pts) == 0:
        raise MocapError("no measured points: nothing covers the floor")
    try:
        hull = float(ConvexHull(pts).volume) if len(np.unique(pts, axis=0)) >= 3 else 0.0
    except QhullError:
        hull = 0.0
    cells = np.unique(np.floor(pts / cell_m).astype(np.int64), axis=0)
    return AreaStats(smallest_enclosing_circle(pts), len(pts), hull, len(cells) * cell_m ** 2, cell_m)


def median_angles(joint_states: dict, rig: Rig, source: str = "") -> dict[str, tuple[float, float]]:
    """Each camera's median pan and tilt over the session, through its joint model.

    ``source`` (the recording) is named first in the error for a joint without
    measured angles.

    The median reading of each joint goes through the camera's encoder model
    (:meth:`mocaptools.rig.RigCamera.joint_angles`: gain and harmonics). That map
    is monotone (its slope, the gain plus the harmonics' slopes, keeps the gain's
    sign for any real encoder), so the angle of the median reading is the median of
    the angles. (For an even number of readings the median is the mean of the
    middle two; mapping it differs from averaging their angles only by the map's
    curvature over the gap between two neighbouring readings: negligible.)

    Parameters
    ----------
    joint_states : dict of str to JointSeries
        The session's joint series by joint name (:meth:`Recording.joint_states`); raw
        encoder readings, radians.
    rig : Rig
        The cameras, their joints (``pan_joint``, ``tilt_joint``) and joint models.
    source : str
        The recording, for the error message; ``""`` names nothing.

    Returns
    -------
    dict of str to (float, float)
        ``(pan_rad, tilt_rad)`` by camera id: each camera's median joint angles, radians.

    Raises
    ------
    MocapError
        If a camera's pan or tilt joint has no measured readings in ``joint_states``.
    """
    out = {}
    for cam in rig:
        readings = []
        for joint in (cam.pan_joint, cam.tilt_joint):
            series = joint_states.get(joint)
            if series is None or len(series.position) == 0:
                where = f"{source}: " if source else ""
                raise MocapError(f"{where}camera {cam.id!r}: no measured angles of joint {joint!r} in the recording")
            readings.append(float(np.median(series.position)))
        pan, tilt = cam.joint_angles(readings[0], readings[1])
        out[cam.id] = (float(pan), float(tilt))
    return out


def counterfactual_fixed(markers_world: np.ndarray, rig: Rig, angles: dict[str, tuple[float, float]],
                         min_views: int) -> np.ndarray:
    """Which points ``min_views`` cameras held at ``angles`` would have seen.

    Parameters
    ----------
    markers_world : ndarray, shape (n, 3)

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    views = np.zeros(len(markers_world), dtype=int)
    for cam in rig:
        pan, tilt = angles[cam.id]
        _, seen = cam.sees(markers_world, pan, tilt)
        views += seen
    return views >= min_views


@dataclass(frozen=True, eq=False)
class CoverageMarkers:
    """The markers a coverage counts: the measured rows (neither gap fills nor static
    reflections of the room) that at least ``min_views`` cameras saw.

    Attributes
    ----------
    markers_world : ndarray, shape (n, 3)
        Positions in the world frame, metres, to the micrometre (as a markers CSV
        holds them: the same coverage from a reconstruction as from its markers file).
    n_views : ndarray of int64, shape (n,), or None
        The cameras that saw each, None when the source does not say (then no
        marker is left out for its views).
    """

    markers_world: np.ndarray
    n_views: Optional[np.ndarray] = None

    @property
    def floor_xy(self) -> np.ndarray:
        """The positions projected on the floor, shape (n, 2), metres."""
        return np.ascontiguousarray(self.markers_world[:, :2])


class MarkerCollector:
    """Gathers the :class:`CoverageMarkers` of point tables given one at a time.

    For example as :func:`mocaptools.reconstruction.reconstruct` writes them (its
    ``on_points``), so that coverage shares the reconstruction's reading of the
    recording; or the tables of a markers file (:class:`mocaptools.points.MarkersFile`).

    Parameters
    ----------
    min_views : int
    """

    def __init__(self, min_views: int = 3):
        self.min_views = int(min_views)
        self._markers_world: list = []
        self._n_views: list = []
        self._views_known = True

    def add(self, table: PointTable) -> None:
        """Keep the rows of ``table`` that count."""
        keep = table.measured()
        if table.n_views is None:
            self._views_known = False
        else:
            keep &= table.n_views >= self.min_views
            self._n_views.append(table.n_views[keep])
        self._markers_world.append(table.to_micrometres().markers_world[keep])

    def markers(self) -> CoverageMarkers:
        """The markers kept so far."""
        markers_world = np.concatenate(self._markers_world) if self._markers_world else np.zeros((0, 3))
        n_views = None
        if self._views_known:
            n_views = np.concatenate(self._n_views) if self._n_views else np.zeros(0, np.int64)
        return CoverageMarkers(markers_world, n_views)


def coverage_report(tracked: CoverageMarkers, fixed_xy: np.ndarray, *, min_views: int, trim: float = 0.0,
                    mode: str) -> dict:
    """The COVERAGE.json content for tracked markers and fixed floor points.

    Parameters
    ----------
    tracked : CoverageMarkers
        The markers the tracked cameras measured (world frame, metres); the histogram of
        their ``n_views`` goes into ``views_per_marker`` (empty where None).
    fixed_xy : ndarray, shape (m, 2)
        The floor positions (world x, y, metres) the fixed cameras would have measured.
    min_views : int
        The fewest cameras a counted marker was seen by; recorded in the report only.
    trim : float
        The fraction of each set's points farthest from its median dropped first, in [0, 1).
    mode : str
        How the fixed points were had (``"recording"`` or the counterfactual's description).

    Returns
    -------
    dict
        ``ratio`` (tracked over fixed enclosing-circle area; ``inf`` where the fixed area is 0),
        ``hull_ratio``, ``cell_ratio`` (likewise), ``min_views``, ``trim``, ``fixed_mode``,
        ``tracked`` and ``fixed`` (:meth:`AreaStats.to_dict`) and ``views_per_marker`` (how
        many markers each number of cameras saw, keyed by that number as a string).

    Raises
    ------
    MocapError
        If ``fixed_xy`` or ``tracked`` holds no points, or ``trim`` is outside [0, 1).
    """
    t = area_stats(tracked.floor_xy, trim=trim)
    if len(fixed_xy) == 0:
        raise MocapError("no fixed-camera points: the fixed cameras would have measured nothing")
    f = area_stats(fixed_xy, trim=trim)
    views = tracked.n_views if tracked.n_views is not None else np.zeros(0)
    return {
        "ratio": t.circle.area_m2 / f.circle.area_m2 if f.circle.area_m2 > 0 else math.inf,
        "min_views": min_views,
        "tracked": t.to_dict(),
        "fixed": f.to_dict(),
        "fixed_mode": mode,
        "trim": trim,
        "hull_ratio": t.hull_area_m2 / f.hull_area_m2 if f.hull_area_m2 > 0 else math.inf,
        "cell_ratio": t.cell_area_m2 / f.cell_area_m2 if f.cell_area_m2 > 0 else math.inf,
        "views_per_marker": {str(int(k)): int(v) for k, v in zip(*np.unique(views, return_counts=True))},
    }


def _markers(recording, rig: Rig, markers_path, min_views: int, workers: int) -> CoverageMarkers:
    """The markers that count, of a markers file, or else reconstructed from ``recording``
    (a path, or a Recording already open)."""
    from .points import MarkersFile
    from .reconstruction import reconstruct_points

    collector = MarkerCollector(min_views)
    if markers_path is not None:
        with MarkersFile(markers_path) as markers:
            for table in markers:
                collector.add(table)
    elif recording is None:
        raise MocapError("the markers need a recording to reconstruct them from, or a markers file")
    else:
        with reconstruct_points(recording, rig, min_views=min_views, workers=workers) as points:
            for table in points:
                collector.add(table)
    return collector.markers()


@dataclass
class CoveragePoints:
    """A coverage report and the floor points behind it (what Fig. 3 draws)."""

    report: dict
    fixed_xy: np.ndarray
    tracked_xy: np.ndarray
    cameras_xy: np.ndarray

    def draw(self, path) -> None:
        """The paper's Fig. 3 to ``path`` (one path, or several: drawn once, written to each)."""
        from .plots import coverage_figure

        trim = self.report["trim"]
        coverage_figure(_trimmed(self.fixed_xy, trim), _trimmed(self.tracked_xy, trim), self.report,
                        self.cameras_xy, path)


def coverage_of(tracked: CoverageMarkers, rig: Rig, *, fixed: Optional[CoverageMarkers] = None,
                angles: Optional[dict] = None, min_views: int = 3, trim: float = 0.0,
                source: str = "") -> CoveragePoints:
    """The coverage of markers already gathered (:class:`MarkerCollector`).

    Parameters
    ----------
    tracked : CoverageMarkers
        The markers of the tracking session.
    rig : Rig
    fixed : CoverageMarkers, optional
        The markers of a fixed-camera session; without them, the counterfactual
        fixed points of ``tracked`` (:func:`counterfactual_fixed`) at ``angles``.
    angles : dict, optional
        Each camera's pan and tilt, radians, held for the counterfactual
        (:func:`median_angles` of the session's joint states).
    min_views : int
    trim : float
    source : str
        What the markers came from, to name in an error.

    Returns
    -------
    CoveragePoints
    """
    if fixed is not None:
        fixed_xy = fixed.floor_xy
        mode = "recording"
    else:
        if angles is None:
            raise MocapError("the counterfactual fixed points need the recording's joint states")
        seen = counterfactual_fixed(tracked.markers_world, rig, angles, min_views)
        fixed_xy = tracked.floor_xy[seen]
        mode = "counterfactual (cameras held at their median angles)"
    try:
        report = coverage_report(tracked, fixed_xy, min_views=min_views, trim=trim, mode=mode)
    except MocapError as exc:       # too few points: say whose
        raise exc.within(source) from None
    cameras_xy = np.array([cam.stage.t_world_cam_home[:2] for cam in rig])
    return CoveragePoints(report, fixed_xy, tracked.floor_xy, cameras_xy)


def coverage_points(recording_path, rig: Rig, *, markers_path=None, fixed_path=None, fixed_markers_path=None,
                    min_views: int = 3, trim: float = 0.0, workers: int = 2) -> CoveragePoints:
    """:func:`coverage` without the figure: the report and the points to draw it from.

    The recording is opened once: its markers, unless ``markers_path`` gives them,
    are reconstructed (:func:`mocaptools.reconstruction.reconstruct_points`, as
    ``mocap reconstruct`` with ``min_views`` makes them) from the same opening
    and the same reading that give its joint states (kept by the step assembly:
    ``Recording(..., keep_joints=True)``).

    Parameters
    ----------
    recording_path : str or Path, or Recording, or None
        The tracking session, or one already open; None with ``markers_path``
        and a fixed session (nothing then needs the recording).
    rig : Rig
    markers_path : str or Path, optional
        The session's markers file, instead of reconstructing them.
    fixed_path, fixed_markers_path : str or Path, optional
        A fixed-camera session, or its markers file; without either, the
        counterfactual fixed points.
    min_views, trim, workers
        As :func:`coverage` takes them.

    Returns
    -------
    CoveragePoints
    """
    from .recording import Recording

    if recording_path is None or isinstance(recording_path, Recording):
        recording = recording_path
    else:
        recording = Recording(recording_path, keep_joints=markers_path is None)
    if recording is not None and markers_path is not None:
        rig.check_recorded(recording.cameras, str(recording.path))
    tracked = _markers(recording, rig, markers_path, min_views, workers)
    fixed = angles = None
    if fixed_path is not None or fixed_markers_path is not None:
        fixed = _markers(fixed_path, rig, fixed_markers_path, min_views, workers)
    elif recording is None:
        raise MocapError("the counterfactual fixed points need the recording's joint states")
    else:
        angles = median_angles(recording.joint_states(), rig, source=str(recording.path))
    source = markers_path if markers_path is not None else recording_path
    if isinstance(source, Recording):
        source = str(source.path)
    return coverage_of(tracked, rig, fixed=fixed, angles=angles, min_views=min_views, trim=trim, source=source)


def coverage(recording_path, rig: Rig, *, markers_path=None, fixed_path=None, fixed_markers_path=None,
             min_views: int = 3, trim: float = 0.0, workers: int = 2) -> dict:
    """Compare the floor area measured with tracking against fixed cameras (FORMAT.md section 4).

    Returns the COVERAGE.json content: ``ratio`` (tracked over fixed circle area),
    ``min_views``, ``tracked`` and ``fixed`` (``area_m2``, ``center``,
    ``radius_m``, ``n_points`` and the hull and cell areas), and the ratios of
    those other areas. :func:`mocaptools.workflows.coverage_outputs` also writes
    it and draws the paper's Fig. 3.
    """
    return coverage_points(recording_path, rig, markers_path=markers_path, fixed_path=fixed_path,
                           fixed_markers_path=fixed_markers_path, min_views=min_views, trim=trim,
                           workers=workers).report
