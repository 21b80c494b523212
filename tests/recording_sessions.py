"""Small sessions written for the tests of the recording modules (test_recording,
test_mcapfile, test_timesteps, test_recordingwriter): the writers, a stand-in rig
camera, the joint ramps they hold, and checks of what is read back."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mocaptools.recording import RecordingWriter

PERIOD_NS = 3_816_794  # 262 fps
JOINTS = [f"cam{c}_{axis}" for c in (1, 2, 3) for axis in ("pan", "tilt")]


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@dataclass
class Cam:
    """Stands for a rig camera: the attributes steps() reads."""

    id: str
    image_topic: str = ""
    pan_joint: str = ""
    tilt_joint: str = ""
    joint_scale: tuple = (1.0, 1.0)
    joint_time_offset_ns: int = 0

    def __post_init__(self):
        self.image_topic = self.image_topic or f"/{self.id}/image_raw"
        self.pan_joint = self.pan_joint or f"{self.id}_pan"
        self.tilt_joint = self.tilt_joint or f"{self.id}_tilt"


def angle(name: str, t_ns) -> np.ndarray:
    """A linear ramp per joint: exact under linear interpolation."""
    k = JOINTS.index(name) if name in JOINTS else 7
    return 0.1 * (k + 1) + (0.5 - 0.07 * k) * (np.asarray(t_ns, dtype=np.float64) * 1e-9)


def write_session(path, rng, n_frames=12, cameras=3, shape=(6, 8), **options):
    """A small session; returns what was written, in file order per kind."""
    frames, states, commands = [], {}, {}
    events = []
    for i in range(n_frames):
        for c in range(1, cameras + 1):
            stamp = 1_000_000_000 + i * PERIOD_NS + (c - 2) * 20_000
            events.append((stamp + 1_000, 0, c, stamp))
    for j in range(int(n_frames * PERIOD_NS / 1e6) + 3):
        stamp = 1_000_000_000 - 1_000_000 + j * 1_000_000
        events.append((stamp + 500, 1, 0, stamp))
        if j % 10 == 0:
            events.append((stamp + 700, 2, 0, stamp))
    events.sort()
    with RecordingWriter(path, **options) as writer:
        writer.attach("rig.json", b'{"format": "mocaptools-rig"}', "application/json")
        writer.attach("control_points.csv", b"id,x,y,z\np1,0,0,0\n", "text/csv")
        writer.add_metadata("session", {"kind": "calibration", "operator": "x"})
        for log_time, kind, c, stamp in events:
            if kind == 0:
                image = rng.integers(0, 256, shape, dtype=np.uint8)
                step = shape[1] + 3 if c == 2 else None
                writer.write_image(f"/cam{c}/image_raw", stamp, image, step=step, log_time_ns=log_time,
                                   frame_id=f"cam{c}")
                frames.append((f"cam{c}", f"/cam{c}/image_raw", stamp, image))
            elif kind == 1:
                names = JOINTS[: 2 * cameras]
                writer.write_joint_state("/stage/joint_states", stamp, names,
                                         [angle(n, stamp) for n in names], log_time_ns=log_time)
                for n in names:
                    states.setdefault(n, []).append((stamp, float(angle(n, stamp))))
            else:
                writer.write_joint_state("/stage/joint_commands", stamp, ["cam1_pan"], [0.25],
                                         velocity=[1.0], effort=[0.0], log_time_ns=log_time)
                commands.setdefault("cam1_pan", []).append((stamp, 0.25))
    return frames, states, commands


def assert_frames(got, expected):
    assert len(got) == len(expected)
    for frame, (cam, topic, stamp, image) in zip(got, expected):
        assert (frame.camera, frame.topic, frame.stamp_ns) == (cam, topic, stamp)
        assert frame.image.dtype == np.uint8
        np.testing.assert_array_equal(frame.image, image)
        assert math.isnan(frame.pan_rad) and math.isnan(frame.tilt_rad)


def assert_joints(got, expected):
    assert sorted(got) == sorted(expected)
    for name, samples in expected.items():
        t, p = zip(*samples)
        assert got[name].t_ns.dtype == np.int64 and got[name].position.dtype == np.float64
        np.testing.assert_array_equal(got[name].t_ns, t)
        np.testing.assert_array_equal(got[name].position, p)


def cut(src: Path, dst: Path, n: int) -> Path:
    dst.write_bytes(src.read_bytes()[:n])
    return dst


def write_rig_session(path, rng, *, seconds=0.3, cameras=("cam1", "cam2", "cam3"), joint_rate=1000,
                      jitter_ns=40_000, drop=(), joint_names=None, joint_span=None, shape=(4, 4),
                      frame_lag_ns=3_000_000, **options):
    """Frames at 262 fps with per-camera stamp jitter, joints as linear ramps."""
    n = int(seconds * 1e9 / PERIOD_NS)
    names = joint_names if joint_names is not None else [f"{c}_{a}" for c in cameras for a in ("pan", "tilt")]
    events, truth = [], {}
    t0 = 10_000_000_000
    image = np.zeros(shape, np.uint8)
    for i in range(n):
        for c in cameras:
            if (i, c) in drop:
                continue
            stamp = t0 + i * PERIOD_NS + int(rng.integers(-jitter_ns, jitter_ns + 1))
            events.append((stamp + frame_lag_ns, 0, c, stamp))
            truth[(i, c)] = stamp
    lo, hi = joint_span or (t0 - 10_000_000, t0 + int(seconds * 1e9) + 10_000_000)
    step = int(1e9 / joint_rate)
    for stamp in range(lo, hi, step):
        events.append((stamp + 200_000, 1, None, stamp))
    events.sort()
    with RecordingWriter(path, **options) as w:
        for log_time, kind, c, stamp in events:
            if kind == 0:
                w.write_image(f"/{c}/image_raw", stamp, image, log_time_ns=log_time)
            else:
                w.write_joint_state("/stage/joint_states", stamp, names,
                                    [angle(nm, stamp) for nm in names], log_time_ns=log_time)
    return truth
