"""The rig file (FORMAT.md section 2): load, validate, save.

A rig is a list of cameras, each with its intrinsics (OpenCV's lens model with 4,
5, 8, 12 or 14 distortion coefficients, :mod:`mocaptools.camera`), its home pose,
both stage axes, the names of its two joints and their encoder model (gains, time
offset and harmonic errors, :meth:`RigCamera.joint_angles`). The same format holds
a nominal rig (as designed) and a calibrated one; keys this module does not know
are kept in :attr:`RigCamera.extra` (per camera) and :attr:`Rig.extra` (top level),
so a calibrated rig's report survives a load and save. A file's ``dist`` is saved
with the length it was read with (4 coefficients as 5, ``k3 = 0``).
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from . import camera as _camera
from .camera import DIST_LENGTHS, Intrinsics
from .errors import RigError
from .files import atomic_write, read_input
from .pantilt import Axis, PanTilt, encoder_angle

__all__ = ["Rig", "RigCamera", "load_rig", "save_rig"]

FORMAT_NAME = "mocaptools-rig"
FORMAT_VERSION = 1
_MAX_IMAGE_SIDE = 1 << 16         # pixels
_MAX_OFFSET_NS = 10**15           # about 11.6 days: beyond any clock offset, within int64
_MAX_HARMONIC = 2**53             # the largest k kept exactly as a float
_JOINTS = ("pan", "tilt")
_KNOWN_CAMERA_KEYS = {
    "id", "image_topic", "width", "height", "intrinsics", "R_world_cam_home",
    "t_world_cam_home", "pan_axis", "tilt_axis", "pan_joint", "tilt_joint",
    "joint_scale", "joint_time_offset_ns", "joint_harmonics",
}


def _harmonics_of(value: Any) -> dict[str, tuple[tuple[int, float, float], ...]]:
    """``{"pan": ((k, c, s), ...), "tilt": (...)}`` from a mapping with optional keys (None: none)."""
    value = {} if value is None else value
    return {joint: tuple((int(k), float(c), float(s)) for k, c, s in value.get(joint, ())) for joint in _JOINTS}


@dataclass(frozen=True)
class RigCamera:
    """One pan-tilt camera of the rig."""

    id: str
    image_topic: str
    width: int
    height: int
    intrinsics: Intrinsics
    stage: PanTilt
    pan_joint: str
    tilt_joint: str
    joint_scale: tuple[float, float] = (1.0, 1.0)
    joint_time_offset_ns: int = 0
    #: Encoder errors per joint, ``{"pan": ((k, c_k, s_k), ...), "tilt": (...)}``, radians.
    joint_harmonics: Mapping[str, tuple] = field(default_factory=lambda: _harmonics_of(None))
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "joint_harmonics", _harmonics_of(self.joint_harmonics))

    def joint_angles(self, pan_reading_rad, tilt_reading_rad) -> tuple[np.ndarray, np.ndarray]:
        """The angles used for encoder readings: gains and harmonics (FORMAT.md section 2).

        Parameters
        ----------
        pan_reading_rad, tilt_reading_rad : float or ndarray, shape (...)
            The joints' readings, radians.

        Returns
        -------
        pan_rad, tilt_rad : ndarray, shape (...)
            ``scale * r + sum_k (c_k cos(k r) + s_k sin(k r))`` of each joint.
        """
        return (encoder_angle(pan_reading_rad, self.joint_scale[0], self.joint_harmonics["pan"]),
                encoder_angle(tilt_reading_rad, self.joint_scale[1], self.joint_harmonics["tilt"]))

    def world_from_cam(self, pan_rad, tilt_rad) -> tuple[np.ndarray, np.ndarray]:
        """Camera pose ``(R_world_cam, t_world_cam)`` for the angles used (:meth:`joint_angles`)."""
        return self.stage.world_from_cam(pan_rad, tilt_rad)

    def project(self, points_world: np.ndarray, pan_rad=0.0, tilt_rad=0.0) -> np.ndarray:
        """Project world points to pixels at the given stage angles.

        Parameters
        ----------
        points_world : ndarray, shape (..., n, 3)
            Points in the world frame; leading dimensions broadcast with the angles'.
        pan_rad, tilt_rad : float or ndarray, shape (...)
            Stage angles.

        Returns
        -------
        uv_px : ndarray, shape (..., n, 2)
            NaN for points behind the camera.
        """
        R_cam_world, t_cam_world = self.stage.cam_from_world(pan_rad, tilt_rad)
        points_world = np.asarray(points_world, dtype=float)
        points_cam = np.einsum("...ij,...nj->...ni", R_cam_world, points_world) + t_cam_world[..., None, :]
        return _camera.project(points_cam, self.intrinsics)

    def rays_world(self, uv_px: np.ndarray, pan_rad=0.0, tilt_rad=0.0) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays through pixels, in the world frame.

        Parameters
        ----------
        uv_px : ndarray, shape (..., n, 2)
        pan_rad, tilt_rad : float or ndarray, shape (...)

        Returns
        -------
        origins_world : ndarray, shape (..., 3)
            The camera centre.
        rays_world : ndarray, shape (..., n, 3)
            Unit directions.
        """
        R, t = self.world_from_cam(pan_rad, tilt_rad)
        rays_cam = _camera.unproject(uv_px, self.intrinsics)
        return t, np.einsum("...ij,...nj->...ni", R, rays_cam)

    def field_radius(self) -> float:
        """The largest ideal (undistorted) normalised radius the image shows, plus 10 %.

        Points beyond it are outside the lens's field even where a distortion
        polynomial, extrapolated, would fold them back into the image.
        """
        w, h = self.width - 0.5, self.height - 0.5
        border = np.array([[-0.5, -0.5], [w, -0.5], [-0.5, h], [w, h], [w / 2, -0.5], [w / 2, h], [-0.5, h / 2],
                           [w, h / 2]])
        rays = _camera.unproject(border, self.intrinsics)
        return 1.1 * float(np.max(np.hypot(rays[:, 0], rays[:, 1]) / rays[:, 2]))

    def sees(self, points_world: np.ndarray, pan_rad=0.0, tilt_rad=0.0,
             margin_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Project world points and tell which the camera sees (geometrically).

        A point is seen when it is in front of the camera, inside the lens's field
        (:meth:`field_radius`) and its projection lies inside the image,
        ``margin_px`` away from the border (negative: beyond it).

        Returns
        -------
        uv_px : ndarray, shape (..., n, 2)
        seen : ndarray of bool, shape (..., n)
        """
        R_cam_world, t_cam_world = self.stage.cam_from_world(pan_rad, tilt_rad)
        points_world = np.asarray(points_world, dtype=float)
        points_cam = np.einsum("...ij,...nj->...ni", R_cam_world, points_world) + t_cam_world[..., None, :]
        uv = _camera.project(points_cam, self.intrinsics)
        z = points_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            radius = np.hypot(points_cam[..., 0], points_cam[..., 1]) / z
        seen = (z > 0) & (radius < self.field_radius()) & self.in_image(uv, margin_px)
        return uv, seen

    def in_image(self, uv_px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Whether pixels lie inside the image, ``margin_px`` away from its border."""
        uv_px = np.asarray(uv_px, dtype=float)
        u, v = uv_px[..., 0], uv_px[..., 1]
        return (
            (u >= -0.5 + margin_px) & (u <= self.width - 0.5 - margin_px)
            & (v >= -0.5 + margin_px) & (v <= self.height - 0.5 - margin_px)
        )

    def to_dict(self) -> dict:
        """The camera as a FORMAT.md rig-file entry (unknown keys of a loaded file kept)."""
        intr = self.intrinsics
        entry = {
            "id": self.id,
            "image_topic": self.image_topic,
            "width": int(self.width),
            "height": int(self.height),
            "intrinsics": {
                "fx": float(intr.fx), "fy": float(intr.fy), "cx": float(intr.cx), "cy": float(intr.cy),
                "dist": [float(d) for d in intr.dist],
            },
            "R_world_cam_home": np.asarray(self.stage.R_world_cam_home, float).tolist(),
            "t_world_cam_home": np.asarray(self.stage.t_world_cam_home, float).tolist(),
            "pan_axis": {"direction": self.stage.pan_axis.direction.tolist(),
                         "point": self.stage.pan_axis.point.tolist()},
            "tilt_axis": {"direction": self.stage.tilt_axis.direction.tolist(),
                          "point": self.stage.tilt_axis.point.tolist()},
            "pan_joint": self.pan_joint,
            "tilt_joint": self.tilt_joint,
            "joint_scale": [float(s) for s in self.joint_scale],
            "joint_time_offset_ns": int(self.joint_time_offset_ns),
            "joint_harmonics": {joint: [[int(k), float(c), float(s)] for k, c, s in self.joint_harmonics[joint]]
                                for joint in _JOINTS},
        }
        entry.update({k: v for k, v in self.extra.items() if k not in entry})
        return entry

    def replace(self, **changes) -> "RigCamera":
        """A copy with some fields changed."""
        return replace(self, **changes)


@dataclass(frozen=True)
class Rig:
    """All cameras of a studio."""

    cameras: tuple[RigCamera, ...]
    extra: Mapping[str, Any] = field(default_factory=dict)
    #: Where the rig was read from (a file), for messages; empty for a rig made in memory.
    source: str = field(default="", compare=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "cameras", tuple(self.cameras))

    @property
    def ids(self) -> list[str]:
        """The camera ids, in the rig's order."""
        return [cam.id for cam in self.cameras]

    def __getitem__(self, camera_id: str) -> RigCamera:
        for cam in self.cameras:
            if cam.id == camera_id:
                return cam
        raise RigError(f"rig has no camera {camera_id!r}; it has {', '.join(self.ids)}")

    def __iter__(self):
        return iter(self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def check_recorded(self, recorded: Mapping[str, str], source: str) -> None:
        """Raise RigError unless every camera has an image topic in a recording.

        ``recorded`` maps the recording's camera ids to their image topics; a rig
        camera is found by its id or its ``image_topic``.
        """
        missing = [c.id for c in self.cameras if c.id not in recorded and c.image_topic not in recorded.values()]
        if missing:
            rig = f"rig {self.source}" if self.source else "the rig"
            raise RigError(f"{source}: the cameras of {rig} do not match the recording's: rig camera(s) "
                           f"{', '.join(missing)} have no image topic in it (it has {', '.join(recorded) or 'none'})")

    def select(self, camera_ids: Iterable[str]) -> "Rig":
        """The rig restricted to ``camera_ids``, in that order."""
        return Rig(tuple(self[c] for c in camera_ids), self.extra, self.source)

    def to_dict(self) -> dict:
        """The rig file's content as JSON-ready data.

        Returns
        -------
        dict
            ``format``, ``version`` and ``cameras`` (one entry per camera, in order), then the
            rig's extra keys as they were read.
        """
        out = {"format": FORMAT_NAME, "version": FORMAT_VERSION,
               "cameras": [cam.to_dict() for cam in self.cameras]}
        out.update({k: v for k, v in self.extra.items() if k not in out})
        return out

    def to_json(self) -> str:
        """The rig file's text: :meth:`to_dict` as JSON indented by two, ending in a newline."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def save(self, path: str | os.PathLike) -> None:
        """Write the rig file atomically."""
        with atomic_write(path) as stream:
            stream.write(self.to_json())

    @classmethod
    def from_dict(cls, data: Any, source: str = "rig") -> "Rig":
        """Validate a parsed rig file; errors name ``source``, the camera and the key."""
        if not isinstance(data, dict):
            raise RigError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT_NAME:
            raise RigError(f"{source}: key 'format': expected {FORMAT_NAME!r}, got {data.get('format')!r}")
        if data.get("version") != FORMAT_VERSION:
            raise RigError(f"{source}: key 'version': expected {FORMAT_VERSION}, got {data.get('version')!r}")
        cams = data.get("cameras")
        if not isinstance(cams, list) or not cams:
            raise RigError(f"{source}: key 'cameras': expected a non-empty list, got {cams!r:.60}")
        cameras = tuple(_parse_camera(entry, i, source) for i, entry in enumerate(cams))
        for key in ("id", "image_topic"):
            seen: dict[str, int] = {}
            for cam in cameras:
                value = getattr(cam, key)
                if value in seen:
                    raise RigError(f"{source}: camera {cam.id!r}: key {key!r}: {value!r} is used twice")
                seen[value] = 1
        joints = Counter(j for cam in cameras for j in (cam.pan_joint, cam.tilt_joint))
        for cam in cameras:
            for key in ("pan_joint", "tilt_joint"):
                if joints[getattr(cam, key)] > 1:
                    raise RigError(f"{source}: camera {cam.id!r}: key {key!r}: joint "
                                   f"{getattr(cam, key)!r} is used twice")
        extra = {k: v for k, v in data.items() if k not in ("format", "version", "cameras")}
        return cls(cameras, extra, "" if source == "rig" else source)

    @classmethod
    def from_json(cls, text: str | bytes, source: str = "rig") -> "Rig":
        """Parse and validate a rig file's text.

        Parameters
        ----------
        text : str or bytes
            The rig file's content (bytes as UTF-8, -16 or -32).
        source : str
            What the text came from (usually its path), named by errors and kept as the rig's
            ``source``; the default ``"rig"`` leaves ``source`` empty.

        Returns
        -------
        Rig
            The validated rig.

        Raises
        ------
        RigError
            If the text is not JSON, is nested too deeply, or is not a valid rig file
            (see :meth:`from_dict`).
        """
        try:
            data = json.loads(text)
        except (ValueError, UnicodeDecodeError) as exc:
            raise RigError(f"{source}: not valid JSON: {exc}") from None
        except RecursionError:
            raise RigError(f"{source}: not a rig file: JSON nested too deeply") from None
        return cls.from_dict(data, source)


def load_rig(path: str | os.PathLike) -> Rig:
    """Read and validate a rig file."""
    return Rig.from_json(read_input(path, RigError, "rig file"), str(path))


def save_rig(rig: Rig, path: str | os.PathLike) -> None:
    """Write ``rig`` to ``path`` atomically.

    Parameters
    ----------
    rig : Rig
        The rig to write.
    path : str or os.PathLike
        The rig file; replaced whole, or left as it was if writing fails.

    Raises
    ------
    OutputError
        If ``path`` cannot be written (its folder is missing, it is a folder, no permission,
        a full disk).
    """
    rig.save(path)


# -- validation -------------------------------------------------------------------

class _Where:
    def __init__(self, source: str, camera: str):
        self.prefix = f"{source}: camera {camera}"

    def fail(self, key: str, expected: str, got: Any) -> RigError:
        return RigError(f"{self.prefix}: key {key!r}: expected {expected}, got {_short(got)}")


def _short(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _finite(value: Any) -> float | None:
    """``value`` as a finite float, or None (not a number, a bool, infinite, NaN, or too large)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return None
    try:
        number = float(value)
    except OverflowError:       # an integer beyond the float range
        return None
    return number if math.isfinite(number) else None


def _number(where: _Where, key: str, value: Any, positive: bool = False) -> float:
    number = _finite(value)
    if number is None or (positive and number <= 0):
        raise where.fail(key, "a positive number" if positive else "a finite number", value)
    return number


def _vector(where: _Where, key: str, value: Any, size: int | Sequence[int]) -> np.ndarray:
    sizes = (size,) if isinstance(size, int) else tuple(size)
    if (not isinstance(value, list) or len(value) not in sizes
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise where.fail(key, f"a list of {_alternatives(sizes)} numbers", value)
    numbers = [_finite(v) for v in value]
    if any(v is None for v in numbers):
        raise where.fail(key, "finite numbers", value)
    return np.asarray(numbers, dtype=float)


def _alternatives(sizes: Sequence[int]) -> str:
    """``4, 5 or 8`` for (4, 5, 8)."""
    words = [str(n) for n in sizes]
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"


def _harmonics(where: _Where, value: Any) -> dict[str, tuple[tuple[int, float, float], ...]]:
    """``joint_harmonics``: an object with optional lists "pan" and "tilt" of [k, c_k, s_k]."""
    if not isinstance(value, dict):
        raise where.fail("joint_harmonics", "an object with optional lists 'pan' and 'tilt'", value)
    out = {}
    for joint in _JOINTS:
        key = f"joint_harmonics.{joint}"
        terms = value.get(joint, [])
        if not isinstance(terms, list):
            raise where.fail(key, "a list of [k, c_k, s_k]", terms)
        parsed = []
        for i, term in enumerate(terms):
            if not isinstance(term, list) or len(term) != 3:
                raise where.fail(f"{key}[{i}]", "[k, c_k, s_k]", term)
            k = term[0]
            if isinstance(k, float) and k.is_integer():
                k = int(k)
            if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= _MAX_HARMONIC:
                raise where.fail(f"{key}[{i}]", "k a positive integer (times a revolution)", term)
            c, s = _finite(term[1]), _finite(term[2])
            if c is None or s is None:
                raise where.fail(f"{key}[{i}]", "c_k and s_k finite numbers (radians)", term)
            parsed.append((k, c, s))
        out[joint] = tuple(parsed)
    return out


def _string(where: _Where, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise where.fail(key, "a non-empty string", value)
    return value


def _rotation(where: _Where, key: str, value: Any) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3:
        raise where.fail(key, "a 3 x 3 rotation matrix", value)
    R = np.stack([_vector(where, key, row, 3) for row in value])
    if np.abs(R).max() > 1.001:     # no entry of a rotation exceeds 1 (and R.T @ R cannot overflow)
        raise where.fail(key, "a rotation matrix (orthonormal, determinant +1)", value)
    error = np.abs(R.T @ R - np.eye(3)).max()
    if error > 1e-4 or np.linalg.det(R) < 0:
        raise where.fail(key, "a rotation matrix (orthonormal, determinant +1)", value)
    if error > 1e-12:  # remove the rounding of printed digits
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
    return R


def _axis(where: _Where, key: str, value: Any) -> Axis:
    if not isinstance(value, dict):
        raise where.fail(key, "an object with 'direction' and 'point'", value)
    direction = _vector(where, f"{key}.direction", value.get("direction"), 3)
    scale = np.abs(direction).max()
    norm = scale * np.linalg.norm(direction / scale) if scale > 0 else 0.0
    if not 1e-12 <= norm < 1e150:
        raise where.fail(f"{key}.direction", "a non-zero direction of reasonable length", value.get("direction"))
    return Axis(direction, _vector(where, f"{key}.point", value.get("point"), 3))


def _parse_camera(entry: Any, index: int, source: str) -> RigCamera:
    where = _Where(source, f"#{index}")
    if not isinstance(entry, dict):
        raise where.fail("cameras", "a JSON object", entry)
    cam_id = _string(where, "id", entry.get("id"))
    where = _Where(source, repr(cam_id))
    for key in ("width", "height"):
        value = entry.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise where.fail(key, "a positive integer", value)
        if value > _MAX_IMAGE_SIDE:
            raise where.fail(key, f"at most {_MAX_IMAGE_SIDE} pixels", value)
    intr = entry.get("intrinsics")
    if not isinstance(intr, dict):
        raise where.fail("intrinsics", "an object with fx, fy, cx, cy, dist", intr)
    intrinsics = Intrinsics(
        fx=_number(where, "intrinsics.fx", intr.get("fx"), positive=True),
        fy=_number(where, "intrinsics.fy", intr.get("fy"), positive=True),
        cx=_number(where, "intrinsics.cx", intr.get("cx")),
        cy=_number(where, "intrinsics.cy", intr.get("cy")),
        dist=_vector(where, "intrinsics.dist", intr.get("dist", [0.0] * 5), DIST_LENGTHS),
    )
    stage = PanTilt(
        pan_axis=_axis(where, "pan_axis", entry.get("pan_axis")),
        tilt_axis=_axis(where, "tilt_axis", entry.get("tilt_axis")),
        R_world_cam_home=_rotation(where, "R_world_cam_home", entry.get("R_world_cam_home")),
        t_world_cam_home=_vector(where, "t_world_cam_home", entry.get("t_world_cam_home"), 3),
    )
    scale = _vector(where, "joint_scale", entry.get("joint_scale", [1.0, 1.0]), 2)
    if np.any(scale == 0):
        raise where.fail("joint_scale", "non-zero gains", entry.get("joint_scale"))
    offset = entry.get("joint_time_offset_ns", 0)
    if isinstance(offset, float) and offset.is_integer():
        offset = int(offset)
    if not isinstance(offset, int) or isinstance(offset, bool) or abs(offset) > _MAX_OFFSET_NS:
        raise where.fail("joint_time_offset_ns", f"an integer (nanoseconds) of at most {_MAX_OFFSET_NS:.0e} "
                         f"in size", offset)
    image_topic = entry.get("image_topic", f"/{cam_id}/image_raw")
    return RigCamera(
        id=cam_id,
        image_topic=_string(where, "image_topic", image_topic),
        width=entry["width"],
        height=entry["height"],
        intrinsics=intrinsics,
        stage=stage,
        pan_joint=_string(where, "pan_joint", entry.get("pan_joint", f"{cam_id}_pan")),
        tilt_joint=_string(where, "tilt_joint", entry.get("tilt_joint", f"{cam_id}_tilt")),
        joint_scale=(float(scale[0]), float(scale[1])),
        joint_time_offset_ns=offset,
        joint_harmonics=_harmonics(where, entry.get("joint_harmonics", {})),
        extra={k: v for k, v in entry.items() if k not in _KNOWN_CAMERA_KEYS},
    )
