"""What each departure of real hardware costs: calibration, reconstruction, refine, speed.

For each configuration of the simulator (ideal; each departure alone: blobs,
blur, lens, encoders, background; and all on, the default) this simulates a
calibration session (6 cameras, 22.5 s at 20 fps by default), a capture (6
cameras, 4 s at 262 fps) and a walk for refine (10 s at 262 fps) of the same
studio, then:

- calibrates the rig (`mocap calibrate` with its defaults) and prints the model
  error against the true rig (pixel distance between the true projection, with
  the true lens and encoders, and the fitted one, over both joints' whole range
  and depths 2-8 m: median and 99th percentile over all cameras);
- reconstructs the capture with the fitted rig, and with the rig `mocap refine`
  makes from the walk, and scores both against the truth: RMSE (mm), recall (of
  the true positions at least three cameras see) and ghosts (output rows more
  than 2 cm from every true marker);
- prints the largest error of the encoder time offsets, calibrated and refined;
- times the reconstruction per frame against the ideal frames of the same studio:
  the ideal capture and this configuration's are reconstructed in turn,
  --repeat times, so that both see the same load; the ratio of the medians.

    python benchmarks/realism.py [--seed 0] [--capture-seconds 4] [--refine-seconds 10] [--repeat 3] [--only all ideal ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mocaptools.calibration import calibrate_recording, model_error_px
from mocaptools.evaluation import score_markers
from mocaptools.reconstruction import reconstruct
from mocaptools.refine import refine_recording
from mocaptools.rig import load_rig
from mocaptools.simulation import Realism, simulate_calibration, simulate_capture

DEPARTURES = ("blobs", "blur", "lens", "encoders", "background")


def configurations() -> dict[str, Realism]:
    ideal = Realism.ideal()
    out = {"ideal": ideal}
    for name in DEPARTURES:
        out[name] = dataclasses.replace(ideal, **{name: True})
    out["all"] = Realism()
    return out


def _score(markers_csv: Path, truth_csv: Path):
    return score_markers(pd.read_csv(markers_csv), pd.read_csv(truth_csv), min_views=3, radius_m=0.02)


def _ms_per_frame(recording, rig, out: Path, workers: int) -> float:
    summary = reconstruct(recording, rig, out, workers=workers)
    return 1000 * summary.wall_s / max(summary.n_frames, 1)


def run(name: str, realism: Realism, args, tmp: Path, ideal_capture) -> dict:
    row: dict = {"config": name}
    cal = simulate_calibration(tmp / "cal", seed=args.seed, seconds=args.calibration_seconds, realism=realism)
    cap = simulate_capture(tmp / "cap", seed=args.seed, seconds=args.capture_seconds, realism=realism)
    truth = load_rig(cal.true_rig)
    start = time.perf_counter()
    result = calibrate_recording(cal.recording, workers=args.workers)
    row["calibrate_s"] = time.perf_counter() - start
    errors = np.concatenate([model_error_px(cam, result.rig[cam.id], n=20000) for cam in truth])
    row["model_median_px"] = float(np.median(errors))
    row["model_p99_px"] = float(np.percentile(errors, 99))
    row["lens_terms"] = sorted({fit.model.get("lens_terms", 5) for fit in result.fits.values()})
    rig_path = tmp / "rig.json"
    result.rig.save(rig_path)
    walls, ideal_walls = [], []
    out = tmp / "before.csv"
    for _ in range(args.repeat):
        walls.append(_ms_per_frame(cap.recording, result.rig, out, args.workers))
        ideal_walls.append(_ms_per_frame(ideal_capture.recording, truth, tmp / "ideal.csv", args.workers))
    row["ms_per_frame"] = statistics.median(walls)
    row["ideal_ms_per_frame"] = statistics.median(ideal_walls)
    before = _score(out, cap.truth)
    walk = simulate_capture(tmp / "walk", seed=args.seed, seconds=args.refine_seconds, fps=args.refine_fps,
                            realism=realism)
    refined = refine_recording(walk.recording, result.rig)
    after_path = tmp / "after.csv"
    reconstruct(cap.recording, refined.rig, after_path, workers=args.workers)
    after = _score(after_path, cap.truth)
    true_cap = load_rig(cap.true_rig)
    for key, rig in (("calibrated", result.rig), ("refined", refined.rig)):
        row[f"offset_error_ms_{key}"] = max(abs(rig[c.id].joint_time_offset_ns - c.joint_time_offset_ns) / 1e6
                                            for c in true_cap)
    for key, score in (("before", before), ("after", after)):
        row[f"rmse_mm_{key}"] = score.rmse_mm
        row[f"recall_{key}"] = score.recall
        row[f"ghosts_{key}"] = score.ghost_fraction
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--calibration-seconds", type=float, default=22.5)
    parser.add_argument("--capture-seconds", type=float, default=4.0)
    parser.add_argument("--refine-seconds", type=float, default=10.0)
    parser.add_argument("--refine-fps", type=float, default=262.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--only", nargs="+", choices=["ideal", *DEPARTURES, "all"])
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as ideal_dir:
        ideal_capture = simulate_capture(Path(ideal_dir), seed=args.seed, seconds=args.capture_seconds,
                                         realism=Realism.ideal())
        for name, realism in configurations().items():
            if args.only and name not in args.only:
                continue
            with tempfile.TemporaryDirectory() as tmp:
                rows.append(run(name, realism, args, Path(tmp), ideal_capture))
            r = rows[-1]
            print(f"... {name}: model {r['model_median_px']:.4f} / {r['model_p99_px']:.4f} px", flush=True)
    print(f"\n{'config':<11} {'model med px':>12} {'p99 px':>7} {'lens':>7} "
          f"{'RMSE mm before/after':>21} {'recall % before/after':>22} {'ghosts % before/after':>22} "
          f"{'offset err ms cal/ref':>21} {'ms/frame':>8} {'vs ideal':>8}")
    for r in rows:
        print(f"{r['config']:<11} {r['model_median_px']:12.4f} {r['model_p99_px']:7.4f} "
              f"{'/'.join(map(str, r['lens_terms'])):>7} "
              f"{r['rmse_mm_before']:10.3f} /{r['rmse_mm_after']:9.3f} "
              f"{100 * r['recall_before']:10.2f} /{100 * r['recall_after']:10.2f} "
              f"{100 * r['ghosts_before']:10.3f} /{100 * r['ghosts_after']:10.3f} "
              f"{r['offset_error_ms_calibrated']:10.3f} /{r['offset_error_ms_refined']:9.3f} {r['ms_per_frame']:8.3f} {r['ms_per_frame'] / r['ideal_ms_per_frame']:8.2f}")


if __name__ == "__main__":
    main()
