"""Time steps: the frames of several cameras grouped by stamp, with stage angles.

This module owns the synchronisation of a session's streams (FORMAT.md sections 1
and 2), apart from how they are read:

- :class:`CameraJoints` is the rig's joint mapping of one camera as plain data (its
  image topic, its pan and tilt joints, their gains, harmonics and time offset);
  :func:`joint_mapping` makes it from rig cameras, with ``raw=True`` for the raw
  readings (gains 1, no harmonics);
- :class:`StepAssembler` takes the decoded messages of a recording in file order
  (frames and joint states, as :meth:`~mocaptools.recording.Recording.step_events`
  gives them) and yields :class:`TimeStep` objects: frames grouped by nearest stamp,
  each given its camera's joints interpolated linearly at ``stamp +
  joint_time_offset_ns`` and mapped through the encoder model. It holds frames only
  until the joint samples on both sides of them have arrived, and joint samples only
  as long as waiting frames may need them, so memory does not grow with the length
  of the recording;
- the rules stamps follow within a topic (:func:`frame_is_new`,
  :func:`check_joint_sample`, :func:`warn_repeated`), shared with the recording's
  plain streams of frames and joint states.

A frame may lie up to 5 ms outside the span of its joint states and still get the
nearest angle; messages may arrive in the file up to 0.25 s of stream time (the
newest stamp read so far) after others with the same stamp.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .errors import RecordingError

__all__ = [
    "MAX_FRAMES_HELD",
    "CameraJoints",
    "Frame",
    "StepAssembler",
    "TimeStep",
    "cameras_by_topic",
    "check_joint_sample",
    "frame_is_new",
    "joint_mapping",
    "warn_repeated",
]

logger = logging.getLogger(__name__)

# Margin by which a frame may lie outside the span of its joint states and still be
# given the nearest angle.
_MARGIN_NS = 5_000_000
# How far behind the newest stamp seen so far a message may still arrive in file order.
_LAG_NS = 250_000_000
# How often (in stream time) joint samples no frame can need any more are dropped.
_TRIM_NS = 10_000_000
# How long frames wait for a joint that has never been seen before that is an error.
_MISSING_JOINT_NS = 2_000_000_000

#: The most frames a :class:`StepAssembler` holds at once waiting for joint states, by default.
MAX_FRAMES_HELD = 100_000


@dataclass
class Frame:
    """One camera frame.

    Attributes
    ----------
    camera : str
        Camera id.
    topic : str
        Image topic.
    stamp_ns : int
        Header stamp (mid-exposure time).
    image : ndarray of uint8, shape (height, width), or None
        Read-only view of the pixels (rows cropped from ``step`` to ``width``);
        None for frames of time steps made from events with a hook
        (:meth:`~mocaptools.recording.Recording.step_events`).
    pan_rad, tilt_rad : float
        Stage angles at the stamp, filled in time steps; NaN otherwise.
    data : any
        What the hook of :meth:`~mocaptools.recording.Recording.step_events` made of
        the image, if any.
    """

    camera: str
    topic: str
    stamp_ns: int
    image: np.ndarray = field(repr=False)
    pan_rad: float = math.nan
    tilt_rad: float = math.nan
    data: Any = field(default=None, repr=False)


@dataclass
class TimeStep:
    """The frames of several cameras that belong to one instant.

    Attributes
    ----------
    stamp_ns : int
        Median of the frames' stamps.
    frames : dict of str to Frame
        Camera id to frame; cameras without a frame at this instant are absent.
    index : int
        0, 1, 2, ... in order of the time steps.
    """

    stamp_ns: int
    frames: dict[str, Frame]
    index: int


# ----------------------------------------------------------------------------- joint mapping


@dataclass(frozen=True)
class CameraJoints:
    """Where one camera's frames and stage readings are, and how a reading becomes an angle.

    The rig's joint mapping of one camera (FORMAT.md section 2) as plain data, under
    the names of :class:`~mocaptools.rig.RigCamera`'s fields. The stage angle of a
    frame is its joint's reading ``r``, interpolated at ``stamp +
    joint_time_offset_ns``, through the encoder model ``scale * r + sum_k (c_k
    cos(k r) + s_k sin(k r))``.

    Attributes
    ----------
    id : str
        Camera id.
    image_topic : str
        Topic of its frames.
    pan_joint, tilt_joint : str
        Names of its joints in the joint states.
    joint_scale : tuple of float, shape (2,)
        Gains ``(pan, tilt)``; ``(1.0, 1.0)`` for raw readings.
    joint_time_offset_ns : int
        Added to a frame's stamp to read its joints.
    pan_harmonics, tilt_harmonics : tuple of (k, c_k, s_k)
        Harmonic terms of the encoder model, radians; empty for none.

    Raises
    ------
    RecordingError
        If ``joint_scale`` does not hold 2 values.
    """

    id: str
    image_topic: str
    pan_joint: str
    tilt_joint: str
    joint_scale: tuple[float, float] = (1.0, 1.0)
    joint_time_offset_ns: int = 0
    pan_harmonics: tuple[tuple[float, float, float], ...] = ()
    tilt_harmonics: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        scale = tuple(float(v) for v in self.joint_scale)
        _check_scale(self.id, scale)
        object.__setattr__(self, "joint_scale", scale)
        object.__setattr__(self, "joint_time_offset_ns", int(self.joint_time_offset_ns))
        for name in ("pan_harmonics", "tilt_harmonics"):
            terms = tuple((float(k), float(c), float(s)) for k, c, s in getattr(self, name))
            object.__setattr__(self, name, terms)

    def raw(self) -> "CameraJoints":
        """The same camera read through its raw joint readings: gains 1, no harmonics, same time offset."""
        return replace(self, joint_scale=(1.0, 1.0), pan_harmonics=(), tilt_harmonics=())

    @classmethod
    def of(cls, camera: Any) -> "CameraJoints":
        """The joint mapping of ``camera``: a :class:`CameraJoints` as it is, or any object with
        ``id``, ``image_topic``, ``pan_joint``, ``tilt_joint``, ``joint_scale`` (pan, tilt),
        ``joint_time_offset_ns`` and optionally ``joint_harmonics`` (``{"pan": [(k, c_k, s_k),
        ...], "tilt": [...]}``), as a :class:`~mocaptools.rig.RigCamera` has them.

        Raises
        ------
        RecordingError
            If one of those is missing or not of its type.
        """
        if isinstance(camera, cls):
            return camera
        try:
            scale = tuple(float(v) for v in camera.joint_scale)
            cam_id, topic = str(camera.id), str(camera.image_topic)
            joints = (str(camera.pan_joint), str(camera.tilt_joint))
            offset = int(camera.joint_time_offset_ns)
        except (AttributeError, TypeError, ValueError) as exc:
            raise RecordingError(
                "Expected cameras with id, image_topic, pan_joint, tilt_joint, "
                f"joint_scale and joint_time_offset_ns, got {camera!r}: {exc}."
            ) from None
        _check_scale(cam_id, scale)
        terms: tuple = ((), ())
        harmonics = getattr(camera, "joint_harmonics", None)
        if harmonics:
            try:
                terms = tuple(tuple((float(h), float(c), float(s)) for h, c, s in harmonics.get(joint, ()))
                              for joint in ("pan", "tilt"))
            except (AttributeError, TypeError, ValueError) as exc:
                raise RecordingError(
                    f"camera {cam_id!r}: expected joint_harmonics as {{'pan': [(k, c_k, s_k), ...], "
                    f"'tilt': [...]}}, got {harmonics!r:.80}: {exc}."
                ) from None
        return cls(cam_id, topic, *joints, scale, offset, *terms)  # type: ignore[arg-type]


def _check_scale(cam_id: str, scale: tuple) -> None:
    if len(scale) != 2:
        raise RecordingError(
            f"camera {cam_id!r}: expected joint_scale of 2 values (pan, tilt), got {len(scale)}."
        )


def cameras_by_topic(path: Path, cameras: Iterable[CameraJoints]) -> dict[str, CameraJoints]:
    """``cameras`` by image topic.

    Parameters
    ----------
    path : Path
        The recording, for the message.
    cameras : iterable of CameraJoints
        The cameras read.

    Returns
    -------
    dict of str to CameraJoints
        Each camera by its ``image_topic``, in the order given.

    Raises
    ------
    RecordingError
        Naming ``path``, if two cameras share an image topic.
    """
    by_topic: dict[str, CameraJoints] = {}
    for cam in cameras:
        if cam.image_topic in by_topic:
            raise RecordingError(
                f"{path}: cameras {by_topic[cam.image_topic].id!r} and {cam.id!r} "
                f"share the image topic {cam.image_topic!r}."
            )
        by_topic[cam.image_topic] = cam
    return by_topic


def joint_mapping(cameras: Iterable[Any], *, raw: bool = False) -> list[CameraJoints]:
    """The joint mapping of ``cameras`` (a :class:`~mocaptools.rig.Rig`, rig cameras or
    :class:`CameraJoints`), one :class:`CameraJoints` each, in their order.

    Parameters
    ----------
    cameras : iterable
        See :meth:`CameraJoints.of`.
    raw : bool
        Map to the raw joint readings (gains 1, no harmonics; the time offsets kept).

    Raises
    ------
    RecordingError
        On a camera without the fields of a joint mapping.
    """
    mapping = [CameraJoints.of(cam) for cam in cameras]
    return [cam.raw() for cam in mapping] if raw else mapping


# ----------------------------------------------------------------------------- stamps


def frame_is_new(where: str, key, stamp: int, last: dict, repeated: dict, topic: str) -> bool:
    """Whether a frame's stamp is newer than the last of its topic (``last[key]``, then
    updated). A repeated stamp is a duplicate, counted in ``repeated``; an older one is
    an error.

    Parameters
    ----------
    where : str
        The recording and topic, for the message.
    key : hashable
        What ``last`` holds the topic's last stamp under (its topic or its channel id).
    stamp : int
        The frame's header stamp, nanoseconds.
    last : dict
        The last stamp of each topic by ``key``, nanoseconds; updated for a new frame.
    repeated : dict of str to int
        Duplicates counted by topic; incremented for a repeated stamp.
    topic : str
        The frame's topic, the key of ``repeated``.

    Returns
    -------
    bool
        True for a newer stamp; False for a duplicate, to be skipped.

    Raises
    ------
    RecordingError
        Naming ``where``, if ``stamp`` is older than the topic's last.
    """
    previous = last.get(key)
    if previous is not None and stamp <= previous:
        if stamp < previous:
            raise RecordingError(f"{where}: stamps go backwards: {previous} ns, then {stamp} ns.")
        repeated[topic] = repeated.get(topic, 0) + 1
        return False
    last[key] = stamp
    return True



def warn_repeated(path: Path, repeated: Mapping[str, int]) -> None:
    """One warning for the frames :func:`frame_is_new` found repeating a stamp, counted by topic.

    Parameters
    ----------
    path : Path
        The recording, named by the warning.
    repeated : mapping of str to int
        The duplicate frames by topic; nothing is logged where it is empty.
    """
    if repeated:
        detail = ", ".join(f"{n} on {topic!r}" for topic, n in sorted(repeated.items()))
        logger.warning("%s: skipped %d frames repeating the stamp of the frame before them (duplicates): %s",
                       path, sum(repeated.values()), detail)


def check_joint_sample(where: str, name: str, stamp: int, value: float, last: dict[str, int]) -> None:
    """Check a joint sample: a finite position, a stamp not before the last of the joint
    (``last[name]``, then updated).

    Parameters
    ----------
    where : str
        The recording and topic, for the message.
    name : str
        The joint's name.
    stamp : int
        The sample's header stamp, nanoseconds.
    value : float
        The joint's position (raw encoder reading, radians for the stages).
    last : dict of str to int
        The last stamp of each joint by name, nanoseconds; updated with ``stamp``.

    Raises
    ------
    RecordingError
        Naming ``where`` and the joint, otherwise.
    """
    if not math.isfinite(value):
        raise RecordingError(f"{where}: joint {name!r}: expected a finite position, got {value}.")
    previous = last.get(name)
    if previous is not None and stamp < previous:
        raise RecordingError(
            f"{where}: joint {name!r}: stamps go backwards: {previous} ns, then {stamp} ns."
        )
    last[name] = stamp


# ----------------------------------------------------------------------------- assembly


@dataclass(frozen=True)
class _CamSpec:
    """A camera's joint mapping as the assembly reads it, frame after frame."""

    id: str
    topic: str
    joints: tuple[str, str]
    scale: tuple[float, float]
    offset: int
    #: ``(pan terms, tilt terms)``, each a tuple of ``(k, c_k, s_k)``; ``()`` when the camera has none.
    harmonics: tuple = ()

    @classmethod
    def of(cls, cam: CameraJoints) -> "_CamSpec":
        harmonics = (cam.pan_harmonics, cam.tilt_harmonics)
        return cls(id=cam.id, topic=cam.image_topic, joints=(cam.pan_joint, cam.tilt_joint),
                   scale=cam.joint_scale, offset=cam.joint_time_offset_ns,
                   harmonics=harmonics if any(harmonics) else ())


class _JointBuffer:
    """The samples of one joint that waiting frames may still need (``t[head:]``, ``p[head:]``)."""

    __slots__ = ("t", "p", "head", "first", "dropped")

    def __init__(self) -> None:
        self.t: list[int] = []
        self.p: list[float] = []
        self.head = 0
        self.first: tuple[int, float] | None = None
        self.dropped = False

    def add(self, t: int, p: float) -> None:
        if len(self.t) > self.head and self.t[-1] == t:
            self.p[-1] = p
            if self.first[0] == t:
                self.first = (t, p)
        else:
            if self.first is None:
                self.first = (t, p)
            self.t.append(t)
            self.p.append(p)

    def __len__(self) -> int:
        return len(self.t) - self.head

    def trim(self, cutoff: int) -> None:
        """Drop samples older than the last one at or before ``cutoff``."""
        i = bisect.bisect_right(self.t, cutoff, self.head) - 1
        if i > self.head:
            self.head = i
            self.dropped = True
            if self.head > 512 and self.head * 2 > len(self.t):
                del self.t[: self.head]
                del self.p[: self.head]
                self.head = 0


_WAIT = object()


class _Pending:
    """A frame waiting for its angles (``q``: the time its joints are read at) and its time step."""

    __slots__ = ("frame", "spec", "q", "angles", "skip", "group")

    def __init__(self, frame: Frame, spec: _CamSpec):
        self.frame = frame
        self.spec = spec
        self.q = frame.stamp_ns + spec.offset
        self.angles: list[float | None] = [None, None]
        self.skip: str | None = None
        self.group: _Group | None = None

    @property
    def done(self) -> bool:
        return self.skip is not None or (self.angles[0] is not None and self.angles[1] is not None)


class _Group:
    """A time step being filled: its frames by camera, around the stamp ``ref``."""

    __slots__ = ("ref", "members", "closed")

    def __init__(self, ref: int):
        self.ref = ref
        self.members: dict[str, _Pending] = {}
        self.closed = False


class StepAssembler:
    """Time steps from the decoded messages of one recording: one pass's state.

    A frame joins the open time step nearest to it within the tolerance that has no
    frame of its camera yet. Each frame's ``pan_rad`` and ``tilt_rad`` are its
    camera's joints interpolated linearly at ``stamp + joint_time_offset_ns``, then
    mapped through the encoder model (:class:`CameraJoints`). Frames more than 5 ms
    outside the span of their joint states (or inside a gap of more than 0.25 s), or
    arriving more than 0.25 s of stream time late, get no angles: they are skipped,
    counted, and reported in one warning at the end.

    Parameters
    ----------
    path : Path
        The recording, named by errors and warnings.
    cameras : sequence of CameraJoints
        The cameras' joint mapping; time steps list their frames in this order.
    tolerance_ns : int, optional
        Largest stamp difference within a time step; default 0.4 times the median
        frame period seen so far.
    max_frames_held : int
        The most frames held at once waiting for their joint states (more is an error).

    Attributes
    ----------
    stats : dict of str to int
        The most frames (``max_frames_held``), joint samples (``max_joint_samples``)
        and open time steps (``max_groups``) held at once so far.

    Raises
    ------
    RecordingError
        If two cameras share an image topic.
    """

    def __init__(self, path: Path, cameras: Sequence[CameraJoints], tolerance_ns: int | None = None, *,
                 max_frames_held: int = MAX_FRAMES_HELD):
        specs = [_CamSpec.of(cam) for cam in cameras_by_topic(path, cameras).values()]
        self.path = path
        self.specs = specs
        self.by_topic = {spec.topic: spec for spec in specs}
        self.max_frames_held = int(max_frames_held)
        self.order = {spec.id: i for i, spec in enumerate(specs)}
        self.fixed_tol = None if tolerance_ns is None else int(tolerance_ns)
        self.min_offset = min(0, min((spec.offset for spec in specs), default=0))
        self.joints: dict[str, _JointBuffer] = {
            j: _JointBuffer() for spec in specs for j in spec.joints
        }
        self.unresolved: list[_Pending] = []
        self.unassigned: list[_Pending] = []
        self.groups: list[_Group] = []
        self.last_stamp: dict[str, int] = {}
        self.periods: deque[int] = deque()      # the last 63 frame periods, oldest first
        self.ranked: list[int] = []             # the same, sorted
        self.period: float | None = None        # their median
        self.next_trim: int | None = None
        self.tol: float | None = self.fixed_tol
        self.held = 0
        self.index = 0
        self.last_emitted: int | None = None
        self.missing_since: dict[str, tuple[int, str]] = {}
        self.skipped: dict[str, int] = {}
        self.stats = {"max_frames_held": 0, "max_joint_samples": 0, "max_groups": 0}

    def assemble(self, events: Iterable[tuple], start_ns: int | None = None, end_ns: int | None = None, *,
                 require_topics: bool = False) -> Iterator[TimeStep]:
        """The time steps of ``events``, in order of time.

        Parameters
        ----------
        events : iterable of tuple
            The messages of the recording in file order:
            ``(image topic, stamp_ns, image, data)`` for a frame (``image`` None
            where a hook made ``data`` of it, or where it is stamped before
            ``start_ns``), ``(topic, stamp_ns, names, positions)`` for a measured
            joint state.
        start_ns, end_ns : int, optional
            Keep frames whose stamp lies in ``[start_ns, end_ns]``. Reading stops
            once the stream time is 0.25 s (and the largest joint time offset) past
            ``end_ns`` and no frame waits.
        require_topics : bool
            Raise at the end for a camera none of whose frames came (where the
            recording's topics were not known beforehand).

        Yields
        ------
        TimeStep

        Raises
        ------
        RecordingError
            On stamps going backwards within a topic (a joint, for joint states), a
            non-finite joint position, a joint on two topics, a camera's joint that
            never appears (raised once frames have waited 2 s of stream time for it,
            or at the end), or too many frames waiting.
        """
        if not self.specs:
            return
        by_topic, joints, missing = self.by_topic, self.joints, self.missing_since
        stop_after = None
        if end_ns is not None:
            stop_after = end_ns + max(abs(s.offset) for s in self.specs) + _LAG_NS
        last_frame: dict[str, int] = {}
        last_joint: dict[str, int] = {}
        joint_topic: dict[str, str] = {}
        seen_topics: set[str] = set()
        repeated: dict[str, int] = {}
        wheres: dict[str, str] = {}
        now = None
        try:
            for topic, stamp, payload, extra in events:
                spec = by_topic.get(topic)
                where = wheres.get(topic) or wheres.setdefault(topic, f"{self.path}: topic {topic!r}")
                if spec is None:        # a joint state: names and positions
                    for name, value in zip(payload, extra):
                        check_joint_sample(where, name, stamp, value, last_joint)
                        other = joint_topic.setdefault(name, topic)
                        if other != topic:
                            raise RecordingError(
                                f"{self.path}: joint {name!r} appears on two topics, "
                                f"{other!r} and {topic!r}."
                            )
                        buffer = joints.get(name)
                        if buffer is not None:
                            buffer.add(stamp, value)
                            if missing:
                                missing.pop(name, None)
                else:                   # a frame: its image and what a hook made of it
                    seen_topics.add(topic)
                    if not frame_is_new(where, topic, stamp, last_frame, repeated, topic):
                        continue
                    if (start_ns is None or stamp >= start_ns) and (end_ns is None or stamp <= end_ns):
                        self._add_frame(Frame(camera=spec.id, topic=topic, stamp_ns=stamp, image=payload,
                                              data=extra), spec)
                if now is None or stamp > now:
                    now = stamp
                yield from self._advance(now)
                if stop_after is not None and now > stop_after and self.held == 0:
                    break
            if require_topics:
                self._check_topics(seen_topics)
            yield from self._finish()
        finally:
            warn_repeated(self.path, repeated)

    def _check_topics(self, seen_topics: set[str]) -> None:
        for spec in self.specs:
            if spec.topic not in seen_topics:
                raise RecordingError(
                    f"{self.path}: camera {spec.id!r} has no image topic in the recording "
                    f"(expected {spec.topic!r})."
                )

    # -- input
    def _add_frame(self, frame: Frame, spec: _CamSpec) -> None:
        previous = self.last_stamp.get(spec.id)
        if previous is not None and frame.stamp_ns > previous:
            period = frame.stamp_ns - previous
            if len(self.periods) == 63:
                del self.ranked[bisect.bisect_left(self.ranked, self.periods.popleft())]
            self.periods.append(period)
            bisect.insort(self.ranked, period)
            ranked, mid = self.ranked, len(self.ranked) // 2
            self.period = ranked[mid] if len(ranked) % 2 else (ranked[mid - 1] + ranked[mid]) / 2
            if self.fixed_tol is None:
                self.tol = 0.4 * self.period
        self.last_stamp[spec.id] = frame.stamp_ns
        pending = _Pending(frame, spec)
        self.held += 1
        if self.held > self.max_frames_held:
            raise RecordingError(
                f"{self.path}: more than {self.max_frames_held} frames wait at once for the joint states "
                f"around their stamps (frames within {_LAG_NS / 1e9:g} s of stream time, at "
                f"{frame.stamp_ns} ns); the stamps cannot be those of a camera."
            )
        self.unresolved.append(pending)
        self.unassigned.append(pending)
        self.stats["max_frames_held"] = max(self.stats["max_frames_held"], self.held)

    # -- processing
    def _skip(self, pending: _Pending, reason: str) -> None:
        pending.skip = reason
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def _angle(self, pending: _Pending, k: int, now: int, final: bool) -> Any:
        name = pending.spec.joints[k]
        buffer = self.joints[name]
        q = pending.q
        if buffer.first is None:
            if final or now > q + _LAG_NS:
                since = self.missing_since.get(name)
                if since is None or q < since[0]:
                    self.missing_since[name] = (q, pending.spec.id)
                return "before the first joint state"
            return _WAIT
        first_t, first_p = buffer.first
        if q < first_t:
            return first_p if first_t - q <= _MARGIN_NS else "before the first joint state"
        t, p, head = buffer.t, buffer.p, buffer.head
        if q < t[head]:
            return "arrived too late in the file"
        if t[-1] >= q:
            i = bisect.bisect_left(t, q, head)
            if t[i] == q:
                return p[i]
            t0, t1 = t[i - 1], t[i]
            return p[i - 1] + (p[i] - p[i - 1]) * ((q - t0) / (t1 - t0))
        if final or now > q + _LAG_NS:
            return p[-1] if q - t[-1] <= _MARGIN_NS else "after the last joint state"
        return _WAIT

    def _resolve(self, now: int, final: bool) -> None:
        keep = []
        for pending in self.unresolved:
            for k in (0, 1):
                if pending.angles[k] is None:
                    value = self._angle(pending, k, now, final)
                    if value is _WAIT:
                        continue
                    if isinstance(value, str):
                        self._skip(pending, value)
                        break
                    angle = value * pending.spec.scale[k]
                    if pending.spec.harmonics:
                        for h, c, s in pending.spec.harmonics[k]:
                            angle += c * math.cos(h * value) + s * math.sin(h * value)
                    pending.angles[k] = angle
            if not pending.done:
                keep.append(pending)
        self.unresolved = keep

    def _assign(self, final: bool) -> None:
        tol = self.tol
        if tol is None:
            if not final:
                return
            tol = math.inf
        for pending in self.unassigned:
            stamp = pending.frame.stamp_ns
            cam = pending.spec.id
            best, best_d = None, None
            for group in self.groups:
                if group.closed or cam in group.members:
                    continue
                d = abs(group.ref - stamp)
                if d <= tol and (best_d is None or d < best_d):
                    best, best_d = group, d
            if best is None:
                if self.last_emitted is not None and stamp <= self.last_emitted:
                    if pending.skip is None:
                        self._skip(pending, "arrived too late in the file")
                    self.held -= 1
                    continue
                best = _Group(stamp)
                refs = [g.ref for g in self.groups]
                self.groups.insert(bisect.bisect_right(refs, stamp), best)
            best.members[cam] = pending
            pending.group = best
        self.unassigned = []
        self.stats["max_groups"] = max(self.stats["max_groups"], len(self.groups))

    def _close(self, now: int, final: bool) -> None:
        tol = self.tol if self.tol is not None else math.inf
        wait = _LAG_NS
        if self.period is not None:
            wait = min(_LAG_NS, 10 * self.period)
        for group in self.groups:
            if group.closed:
                continue
            if final or now > group.ref + wait:
                group.closed = True
                continue
            limit = group.ref + tol
            for spec in self.specs:
                if spec.id in group.members:
                    continue
                last = self.last_stamp.get(spec.id)
                if last is None or last <= limit:
                    break
            else:
                group.closed = True

    def _emit(self) -> Iterator[TimeStep]:
        while self.groups:
            group = self.groups[0]
            if not group.closed or not all(m.done for m in group.members.values()):
                return
            self.groups.pop(0)
            self.held -= len(group.members)
            members = sorted(
                (m for m in group.members.values() if m.skip is None),
                key=lambda m: self.order[m.spec.id],
            )
            self.last_emitted = max(self.last_emitted or group.ref, group.ref)
            if not members:
                continue
            frames = {}
            for m in members:
                m.frame.pan_rad, m.frame.tilt_rad = float(m.angles[0]), float(m.angles[1])
                frames[m.spec.id] = m.frame
            stamps = sorted(m.frame.stamp_ns for m in members)
            mid = len(stamps) // 2
            stamp = stamps[mid] if len(stamps) % 2 else (stamps[mid - 1] + stamps[mid]) // 2
            yield TimeStep(stamp_ns=stamp, frames=frames, index=self.index)
            self.index += 1

    def _trim(self, now: int) -> None:
        needed: dict[str, int] = {}
        for pending in self.unresolved:
            for k in (0, 1):
                if pending.angles[k] is None:
                    name = pending.spec.joints[k]
                    if name not in needed or pending.q < needed[name]:
                        needed[name] = pending.q
        horizon = now - _LAG_NS - _MARGIN_NS + self.min_offset
        total = 0
        for name, buffer in self.joints.items():
            cutoff = min(horizon, needed.get(name, horizon))
            if len(buffer) > 1:
                buffer.trim(cutoff)
            total += len(buffer)
        self.stats["max_joint_samples"] = max(self.stats["max_joint_samples"], total)

    def _check_missing(self, now: int) -> None:
        for name, (since, cam) in self.missing_since.items():
            if self.joints[name].first is None and now - since > _MISSING_JOINT_NS:
                raise RecordingError(
                    f"{self.path}: camera {cam!r}: joint {name!r} has no measured state: "
                    f"no topic ending in 'joint_states' named it within "
                    f"{_MISSING_JOINT_NS / 1e9:g} s of stream time."
                )

    def _advance(self, now: int, final: bool = False) -> Iterator[TimeStep]:
        self._resolve(now, final)
        self._check_missing(now)
        self._assign(final)
        self._close(now, final)
        yield from self._emit()
        if self.next_trim is None or now >= self.next_trim:
            self._trim(now)
            self.next_trim = now + _TRIM_NS

    def _finish(self) -> Iterator[TimeStep]:
        now = max(self.last_stamp.values(), default=0)
        for buffer in self.joints.values():
            if buffer.t:
                now = max(now, buffer.t[-1])
        yield from self._advance(now, final=True)
        for spec in self.specs:
            for name in spec.joints:
                if self.joints[name].first is None:
                    raise RecordingError(
                        f"{self.path}: camera {spec.id!r}: joint {name!r} never appears "
                        f"in a topic ending in 'joint_states'."
                    )
        if self.skipped:
            total = sum(self.skipped.values())
            reasons = ", ".join(f"{n} {r}" for r, n in sorted(self.skipped.items()))
            logger.warning(
                "%s: skipped %d frames that could not be given stage angles (more than "
                "%g ms outside the span of their joint states): %s",
                self.path,
                total,
                _MARGIN_NS / 1e6,
                reasons,
            )
