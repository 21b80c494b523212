"""Calibration accuracy and speed, our fit against the paper's method, on the same sessions.

For each seed a full calibration session is simulated (6 cameras, 22.5 s at 20 fps,
about 2,700 frames), then calibrated with both methods. Per method it prints the
model error (pixel distance between the true and the fitted projection of points
over both joints' whole range and depths 2-8 m: median and 99th percentile over
all cameras), the axis direction error (deg), the camera-centre error at home (mm),
the focal-length error (%), the wall time of the whole calibration (reading,
detection, correspondences, fit) and of its stages (detection, the cameras' fits,
static reflections), and whether ours meets the goal of < 10 s wall.

    python benchmarks/calibration.py [--seeds 0 1 2] [--workers 2]
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time

import numpy as np

from mocaptools.calibration import calibrate_recording, model_error_px
from mocaptools.rig import load_rig
from mocaptools.simulation import simulate_calibration


def _angle_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b))))))


def _errors(truth, fitted) -> dict:
    model, axis, centre, focal = [], [], [], []
    for true_cam in truth:
        cam = fitted[true_cam.id]
        model.append(model_error_px(true_cam, cam, n=20000))
        axis += [_angle_deg(cam.stage.pan_axis.direction, true_cam.stage.pan_axis.direction),
                 _angle_deg(cam.stage.tilt_axis.direction, true_cam.stage.tilt_axis.direction)]
        centre.append(1000 * np.linalg.norm(cam.stage.t_world_cam_home - true_cam.stage.t_world_cam_home))
        focal.append(100 * abs(cam.intrinsics.fx / true_cam.intrinsics.fx - 1))
    model = np.concatenate(model)
    return {"median_px": float(np.median(model)), "p99_px": float(np.percentile(model, 99)),
            "axis_deg": float(np.max(axis)), "centre_mm": float(np.max(centre)), "focal_pct": float(np.max(focal))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=22.5)
    args = parser.parse_args()
    rows = []
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as tmp:
            files = simulate_calibration(tmp, seed=seed, seconds=args.seconds)
            truth = load_rig(files.true_rig)
            for method in ("ours", "paper"):
                start = time.perf_counter()
                result = calibrate_recording(files.recording, method=method, workers=args.workers)
                wall = time.perf_counter() - start
                rows.append((seed, method, files.n_frames, wall, _errors(truth, result.rig), result.stage_s))
    print(f"{'seed':>4} {'method':<6} {'frames':>6} {'wall s':>7} {'model median px':>16} {'model p99 px':>13} "
          f"{'axis deg (max)':>15} {'centre mm (max)':>16} {'focal % (max)':>14}")
    for seed, method, n, wall, e, stages in rows:
        print(f"{seed:>4} {method:<6} {n:>6} {wall:7.1f} {e['median_px']:16.4f} {e['p99_px']:13.4f} "
              f"{e['axis_deg']:15.4f} {e['centre_mm']:16.2f} {e['focal_pct']:14.4f}  "
              + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()))
    for method in ("ours", "paper"):
        sel = [r for r in rows if r[1] == method]
        stages = {k: statistics.median(r[5].get(k, 0.0) for r in sel) for k in sel[0][5]}
        wall = statistics.median(r[3] for r in sel)
        print(f"{method}: median over seeds of the wall time {wall:.1f} s "
              f"({', '.join(f'{k} {v:.1f} s' for k, v in stages.items())}), "
              f"worst model median {max(r[4]['median_px'] for r in sel):.4f} px, "
              f"worst model p99 {max(r[4]['p99_px'] for r in sel):.4f} px")
        if method == "ours":
            print(f"  target: a session of about 2,700 frames in < 10 s wall on {args.workers} workers: "
                  f"{'PASS' if wall < 10.0 else 'FAIL'}")


if __name__ == "__main__":
    main()
