"""Benchmark: Recording.frames() against a bare mcap loop over the same file.

Writes a synthetic recording (N cameras of 512x528 mono8 at 262 fps, joint states at
1 kHz) to a temporary folder, then times K runs of

(a) ``Recording(path).frames()`` over every frame (decoding each image), and
(b) ``mcap.reader.make_reader(f).iter_messages()`` over every message, decoding
    nothing,

and prints the medians (frames/s and MB/s of image data) and their ratio.

Usage::

    python benchmarks/read.py [--seconds S] [--cameras N] [--repeat K] [--compression zstd|lz4|none]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mocaptools.recording import Recording, RecordingWriter  # noqa: E402

WIDTH, HEIGHT = 512, 528
FPS = 262
JOINT_RATE = 1000


def synthetic_frames(rng: np.random.Generator, n_cameras: int, n_noise: int = 16):
    """Return a function (camera, index) -> (HEIGHT, WIDTH) uint8 image.

    Dark noisy background (sensor noise) with a few bright moving blobs, as an
    infrared mocap camera sees markers.
    """
    noise = [
        (rng.random((HEIGHT, WIDTH)) < 0.15).astype(np.uint8) * rng.integers(1, 12, (HEIGHT, WIDTH), dtype=np.uint8)
        for _ in range(n_noise)
    ]
    yy, xx = np.mgrid[-6:7, -6:7]
    blob = np.clip(255 * np.exp(-(xx**2 + yy**2) / 8.0), 0, 255).astype(np.uint8)
    centres = rng.uniform([20, 20], [HEIGHT - 20, WIDTH - 20], size=(n_cameras, 12, 2))
    speeds = rng.uniform(-1.5, 1.5, size=(n_cameras, 12, 2))

    def frame(camera: int, index: int) -> np.ndarray:
        image = noise[(index + 5 * camera) % n_noise].copy()
        pos = centres[camera] + speeds[camera] * index
        pos[:, 0] = 20 + np.mod(pos[:, 0] - 20, HEIGHT - 40)
        pos[:, 1] = 20 + np.mod(pos[:, 1] - 20, WIDTH - 40)
        for r, c in pos.astype(int):
            np.maximum(image[r - 6 : r + 7, c - 6 : c + 7], blob, out=image[r - 6 : r + 7, c - 6 : c + 7])
        return image

    return frame


def write_recording(path: Path, seconds: float, n_cameras: int, compression: str, seed: int = 0) -> int:
    """Write the synthetic recording; return the number of frames."""
    rng = np.random.default_rng(seed)
    frame = synthetic_frames(rng, n_cameras)
    n_frames = int(seconds * FPS)
    n_joints = int(seconds * JOINT_RATE)
    period = 1_000_000_000 / FPS
    names = [f"cam{c + 1}_{axis}" for c in range(n_cameras) for axis in ("pan", "tilt")]
    events = [(int(round(i * period)) + 20_000 * c, 0, c, i) for i in range(n_frames) for c in range(n_cameras)]
    events += [(j * 1_000_000, 1, 0, j) for j in range(n_joints)]
    events.sort()
    with RecordingWriter(path, compression=compression) as writer:
        writer.add_metadata("session", {"kind": "capture"})
        for stamp, kind, camera, index in events:
            if kind == 0:
                writer.write_image(f"/cam{camera + 1}/image_raw", stamp, frame(camera, index), log_time_ns=stamp + 2_000_000)
            else:
                t = stamp * 1e-9
                position = [0.3 * np.sin(t + k) for k in range(len(names))]
                writer.write_joint_state("/stage/joint_states", stamp, names, position, log_time_ns=stamp + 500_000)
    return n_frames * n_cameras


def run_frames(path: Path) -> tuple[int, float]:
    start = time.perf_counter()
    n = 0
    for f in Recording(path).frames():
        n += 1
    return n, time.perf_counter() - start


def run_bare(path: Path) -> tuple[int, float]:
    from mcap.reader import make_reader

    start = time.perf_counter()
    n = 0
    with open(path, "rb") as f:
        for _schema, channel, _message in make_reader(f).iter_messages():
            if channel.topic.endswith("image_raw"):
                n += 1
    return n, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="recording length (default 2)")
    parser.add_argument("--cameras", type=int, default=6, help="number of cameras (default 6)")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs of each reader (default 3)")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        n_frames = write_recording(path, args.seconds, args.cameras, args.compression)
        size_mb = path.stat().st_size / 1e6
        print(
            f"wrote {n_frames} frames ({args.cameras} cameras x {args.seconds:g} s at {FPS} fps, "
            f"{WIDTH}x{HEIGHT} mono8, joints at {JOINT_RATE} Hz, {args.compression}): "
            f"{size_mb:.1f} MB in {time.perf_counter() - t0:.1f} s"
        )
        frame_mb = WIDTH * HEIGHT / 1e6
        results = {}
        for name, run in (("Recording.frames()", run_frames), ("bare mcap loop", run_bare)):
            times = []
            for _ in range(args.repeat):
                n, dt = run(path)
                if n != n_frames:
                    print(f"error: {name} gave {n} frames, expected {n_frames}", file=sys.stderr)
                    return 1
                times.append(dt)
            t = statistics.median(times)
            results[name] = t
            print(
                f"{name:>20}: {n_frames / t:9.0f} frames/s  {n_frames * frame_mb / t:8.0f} MB/s "
                f"of image data  ({size_mb / t:6.0f} MB/s of file; median of {args.repeat})"
            )
        ratio = results["bare mcap loop"] / results["Recording.frames()"]
        print(f"ratio frames()/bare speed: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
