"""Wand calibration against its targets: accuracy, world frame, wand length, speed.

Three sessions of the same studio (--seed, --cameras) are simulated once into
--cache and reused from there: a realistic wand session (--seconds at --fps,
60 s at 100 fps by default: about 5 GB; or an existing one given with
--wand-dir, whose seed and cameras then hold for the other two), a
control-point calibration session (the simulator's defaults: 22.5 s at 20 fps)
and a short capture (--capture-seconds at 262 fps). Then:

- the wand session is calibrated --runs times (`calibrate_wand_recording`, as
  `mocap calibrate WAND.mcap` does); the wall time of each run (reading,
  detection, finding the wand and the ground frame, the bundle adjustment,
  the static reflections) and of each of its stages (the report's
  ``stage_s``), medians over the runs; the fitted rig is saved in --cache as
  ``<wand session folder>-wand_rig.json``;
- the control-point session is calibrated once (`calibrate_recording`, its
  defaults; the rig and its wall time are cached) as the baseline;
- per camera and over all of them, the model error of both rigs (pixel
  distance between the true and the fitted projection over both joints' whole
  range and depths 2-8 m: median and 99th percentile); for the wand rig also
  after moving it by the world frame's transform below ("aligned": most of the
  error of the world frame taken out), and each camera's centre error at home
  (mm);
- the world frame: the rigid transform (no scale) that best takes the wand
  rig's cameras onto the true ones (each camera's centre at home and the
  points 1 m along its three axes, least squares), its translation (mm: where
  the fitted origin lies in the true world, whose frame is the ground frame's)
  and rotation (deg); the same for the control-point rig, whose world the
  surveyed points fix, as the floor of this measure;
- the wand's length measured over the session (the report's mean and std)
  against the wand file's;
- the capture reconstructed (`mocap reconstruct`'s library call) with the true
  rig, the control-point rig and the wand rig, scored against the truth
  (RMSE of the rows within 2 cm of a true marker, recall, ghosts), and the
  ratio of the wand rig's RMSE to the control-point rig's;
- PASS or FAIL per target: model error median <= 0.03 px and 99th percentile
  <= 0.15 px, RMSE ratio <= 1.2, wand length std <= 0.1 mm, world frame within
  1 mm and 0.02 deg, wall time < 60 s (the last only for a 60 s session at
  100 fps; on 2 cores).

    python benchmarks/wand.py [--cache DIR] [--seed 0] [--seconds 60] [--fps 100] [--cameras 6]
                              [--wand-dir DIR] [--capture-seconds 2] [--runs 1] [--workers 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from mocaptools.calibration import calibrate_recording, model_error_px
from mocaptools.errors import MocapError
from mocaptools.evaluation import score_markers
from mocaptools.pantilt import Axis
from mocaptools.reconstruction import reconstruct
from mocaptools.rig import Rig, RigCamera, load_rig
from mocaptools.simulation import simulate_calibration, simulate_capture, simulate_wand
from mocaptools.wand import calibrate_wand_recording

DEFAULT_CACHE = Path(tempfile.gettempdir()) / "mocaptools-wand"
RADIUS_M = 0.02                  # a reconstructed row farther than this from every true marker is a ghost
MODEL_SAMPLES = 20000            # model_error_px's points per camera
AXIS_M = 1.0                     # the world frame's fit: each camera's centre and the points this far along its axes
TARGETS = {"model_median_px": 0.03, "model_p99_px": 0.15, "rmse_ratio": 1.2, "length_std_mm": 0.1,
           "frame_mm": 1.0, "frame_deg": 0.02, "wall_s": 60.0}
TARGET_SESSION = (60.0, 100.0)   # the wall time target's session: seconds, fps


# ----------------------------------------------------------------------------- the sessions

def simulated(folder: Path, recording: str, simulate, **options) -> Path:
    """``folder``, simulated by ``simulate(folder, **options)`` unless it already holds ``recording``.

    The session is written into a sibling folder first and renamed when whole, so
    that an interrupted run leaves no session that looks complete.
    """
    if (folder / recording).exists():
        return folder
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    started = time.perf_counter()
    simulate(partial, **options)
    partial.rename(folder)
    print(f"simulated {folder} in {time.perf_counter() - started:.0f} s", flush=True)
    return folder


def wand_session(args) -> tuple[Path, int, int]:
    """The wand session's folder, its seed and its number of cameras."""
    if args.wand_dir is not None:
        folder = args.wand_dir
        if not (folder / "wand.mcap").exists() or not (folder / "true_rig.json").exists():
            raise SystemExit(f"error: expected a simulated wand session (wand.mcap, true_rig.json) in {folder}")
        seed = int(json.loads((folder / "truth.json").read_text())["seed"])
        return folder, seed, len(load_rig(folder / "true_rig.json"))
    folder = args.cache / f"wand-seed{args.seed}-{args.cameras}cam-{args.seconds:g}s-{args.fps:g}fps"
    simulated(folder, "wand.mcap", simulate_wand, seed=args.seed, fps=args.fps, seconds=args.seconds,
              n_cameras=args.cameras)
    return folder, args.seed, args.cameras


def control_point_rig(folder: Path, workers: int) -> tuple[Rig, float, bool]:
    """The rig calibrated from the control-point session in ``folder`` (cached there), its calibration's wall
    seconds and whether it came from the cache."""
    rig_path, record = folder / "fitted_rig.json", folder / "fitted.json"
    if rig_path.exists() and record.exists():
        return load_rig(rig_path), float(json.loads(record.read_text())["wall_s"]), True
    started = time.perf_counter()
    result = calibrate_recording(folder / "calibration.mcap", workers=workers)
    wall = time.perf_counter() - started
    result.rig.save(rig_path)
    record.write_text(json.dumps({"wall_s": wall}) + "\n")
    return result.rig, wall, False


def session_rate(truth_markers: Path) -> tuple[int, float]:
    """A simulated session's time steps and frame rate (frames per second), from its ``truth_markers.csv``."""
    step_ns = np.unique(pd.read_csv(truth_markers, usecols=["time_ns"])["time_ns"].to_numpy())
    return len(step_ns), 1e9 / float(np.median(np.diff(step_ns))) if len(step_ns) > 1 else float("nan")


def calibrate_wand_runs(recording: Path, runs: int, workers: int):
    """The last run's result, the wall seconds of every run and each stage's median seconds."""
    walls, stages, result = [], {}, None
    for _ in range(max(runs, 1)):
        started = time.perf_counter()
        try:
            result = calibrate_wand_recording(recording, workers=workers)
        except MocapError as e:
            raise SystemExit(f"error: the wand calibration of {recording} failed: {e}") from None
        walls.append(time.perf_counter() - started)
        for name, seconds in result.wand.stage_s.items():
            stages.setdefault(name, []).append(seconds)
    return result, walls, {name: statistics.median(s) for name, s in stages.items()}


# ----------------------------------------------------------------------------- the world frame

def frame_points(cam: RigCamera) -> np.ndarray:
    """The camera's centre at home and the points ``AXIS_M`` along its three axes, shape (4, 3), world."""
    centre = np.asarray(cam.stage.t_world_cam_home, float)
    R_world_cam = np.asarray(cam.stage.R_world_cam_home, float)
    return np.vstack([centre, centre + AXIS_M * R_world_cam.T])


def kabsch(points_from: np.ndarray, points_to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation ``R`` and translation ``t`` minimising ``sum |R p_from + t - p_to|^2`` (no scale).

    Parameters
    ----------
    points_from, points_to : ndarray, shape (n, 3)

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
    """
    mean_from, mean_to = points_from.mean(axis=0), points_to.mean(axis=0)
    H = (points_from - mean_from).T @ (points_to - mean_to)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, mean_to - R @ mean_from


def world_true_from_fit(truth: Rig, fitted: Rig) -> tuple[np.ndarray, np.ndarray]:
    """The rigid transform taking the fitted rig's world frame onto the true one (:func:`kabsch` of
    :func:`frame_points` of the cameras both rigs have)."""
    ids = [cam.id for cam in truth if cam.id in fitted.ids]
    return kabsch(np.vstack([frame_points(fitted[i]) for i in ids]), np.vstack([frame_points(truth[i]) for i in ids]))


def moved(cam: RigCamera, R: np.ndarray, t: np.ndarray) -> RigCamera:
    """``cam`` with its stage moved by ``p -> R p + t`` (its axes, home pose)."""
    stage = cam.stage
    axis = lambda a: Axis(R @ a.direction, R @ a.point + t)     # noqa: E731
    return cam.replace(stage=dataclasses.replace(
        stage, pan_axis=axis(stage.pan_axis), tilt_axis=axis(stage.tilt_axis),
        R_world_cam_home=R @ np.asarray(stage.R_world_cam_home, float),
        t_world_cam_home=R @ np.asarray(stage.t_world_cam_home, float) + t))


# ----------------------------------------------------------------------------- the figures

def model_errors(truth: Rig, fitted: Rig) -> dict:
    """By camera id, the model error samples (px) of the fitted camera against the true one."""
    return {cam.id: model_error_px(cam, fitted[cam.id], n=MODEL_SAMPLES) for cam in truth}


def centre_mm(truth: Rig, fitted: Rig) -> dict:
    return {cam.id: 1000 * float(np.linalg.norm(np.asarray(fitted[cam.id].stage.t_world_cam_home)
                                                - np.asarray(cam.stage.t_world_cam_home))) for cam in truth}


def stats(errors: np.ndarray) -> tuple[float, float]:
    return float(np.median(errors)), float(np.percentile(errors, 99))


def score(capture: Path, rig: Rig, out: Path, workers: int):
    reconstruct(capture / "capture.mcap", rig, out, workers=workers)
    return score_markers(pd.read_csv(out), pd.read_csv(capture / "truth_markers.csv"), radius_m=RADIUS_M)


def check(name: str, value: float, target: float, unit: str, below: str = "<=") -> bool:
    ok = value < target if below == "<" else value <= target
    print(f"  {name:<36} {value:10.4f} {unit:<3} {below:>2} {target:<5g} {unit:<3} {'PASS' if ok else 'FAIL'}")
    return ok


def print_cameras(truth: Rig, wand: dict, aligned: dict, cp: dict, centre_wand: dict, centre_cp: dict) -> None:
    print(f"{'camera':<8} {'wand median px':>14} {'wand p99 px':>11} {'aligned median':>14} {'aligned p99':>11} "
          f"{'cp median px':>12} {'cp p99 px':>9} {'centre mm wand':>14} {'centre mm cp':>12}")
    for cam in truth:
        i = cam.id
        print(f"{i:<8} {stats(wand[i])[0]:14.4f} {stats(wand[i])[1]:11.4f} {stats(aligned[i])[0]:14.4f} "
              f"{stats(aligned[i])[1]:11.4f} {stats(cp[i])[0]:12.4f} {stats(cp[i])[1]:9.4f} "
              f"{centre_wand[i]:14.3f} {centre_cp[i]:12.3f}")
    every = lambda errors: stats(np.concatenate(list(errors.values())))     # noqa: E731
    print(f"{'all':<8} {every(wand)[0]:14.4f} {every(wand)[1]:11.4f} {every(aligned)[0]:14.4f} "
          f"{every(aligned)[1]:11.4f} {every(cp)[0]:12.4f} {every(cp)[1]:9.4f} "
          f"{max(centre_wand.values()):14.3f} {max(centre_cp.values()):12.3f}   (centres: max)")


def frame_line(label: str, R: np.ndarray, t: np.ndarray) -> str:
    deg = math.degrees(Rotation.from_matrix(R).magnitude())
    return (f"world frame ({label} -> true): translation {1000 * t[0]:.3f}, {1000 * t[1]:.3f}, {1000 * t[2]:.3f} mm "
            f"(|t| {1000 * np.linalg.norm(t):.3f} mm), rotation {deg:.4f} deg")


def print_targets(errors: dict, scores: dict, report, R: np.ndarray, t: np.ndarray, walls: list, n_steps: int,
                  fps: float) -> None:
    """PASS or FAIL per target."""
    wand_all = stats(np.concatenate(list(errors["wand"].values())))
    print("\ntargets:")
    ok = [check("model error median, wand rig", wand_all[0], TARGETS["model_median_px"], "px"),
          check("model error p99, wand rig", wand_all[1], TARGETS["model_p99_px"], "px"),
          check("RMSE wand rig / control-point rig", scores["wand"].rmse_mm / scores["cp"].rmse_mm,
                TARGETS["rmse_ratio"], ""),
          check("wand length std", 1000 * report.measured_std_m, TARGETS["length_std_mm"], "mm"),
          check("world frame translation", 1000 * float(np.linalg.norm(t)), TARGETS["frame_mm"], "mm"),
          check("world frame rotation", math.degrees(Rotation.from_matrix(R).magnitude()), TARGETS["frame_deg"],
                "deg")]
    wall = statistics.median(walls)
    if n_steps == round(TARGET_SESSION[0] * TARGET_SESSION[1]) and round(fps) == TARGET_SESSION[1]:
        ok.append(check(f"wall time (median of {len(walls)})", wall, TARGETS["wall_s"], "s", "<"))
    else:
        print(f"  {'wall time (median of %d)' % len(walls):<36} {wall:10.4f} s   (the target, < 60 s, is for 60 s "
              f"at 100 fps; this session: {n_steps} steps, {n_steps / fps:.1f} s at {fps:.0f} fps)")
    print(f"{sum(ok)} of {len(ok)} targets met")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                        help=f"the simulated sessions and the rigs fitted [default: {DEFAULT_CACHE}]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=60.0, help="the wand session's length")
    parser.add_argument("--fps", type=float, default=100.0, help="the wand session's frame rate")
    parser.add_argument("--cameras", type=int, default=6)
    parser.add_argument("--wand-dir", type=Path, help="an existing simulated wand session's folder to use instead")
    parser.add_argument("--capture-seconds", type=float, default=2.0, help="the capture's length (at 262 fps)")
    parser.add_argument("--runs", type=int, default=1, help="wand calibrations timed (medians)")
    parser.add_argument("--workers", type=int, default=2)
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    wand_dir, seed, n_cameras = wand_session(args)
    cal_dir = simulated(args.cache / f"calibration-seed{seed}-{n_cameras}cam", "calibration.mcap",
                        simulate_calibration, seed=seed, n_cameras=n_cameras)
    cap_dir = simulated(args.cache / f"capture-seed{seed}-{n_cameras}cam-{args.capture_seconds:g}s", "capture.mcap",
                        simulate_capture, seed=seed, seconds=args.capture_seconds, n_cameras=n_cameras)
    truth = load_rig(wand_dir / "true_rig.json")
    for other in (cal_dir, cap_dir):
        if [c.to_dict() for c in load_rig(other / "true_rig.json")] != [c.to_dict() for c in truth]:
            print(f"warning: {other} is not of the wand session's studio (its true rig differs)", file=sys.stderr)
    n_steps, fps = session_rate(wand_dir / "truth_markers.csv")

    cp_rig, cp_wall, cp_cached = control_point_rig(cal_dir, args.workers)
    result, walls, stage_s = calibrate_wand_runs(wand_dir / "wand.mcap", args.runs, args.workers)
    wand_rig, report = result.rig, result.wand
    wand_rig.save(args.cache / f"{wand_dir.name}-wand_rig.json")
    R, t = world_true_from_fit(truth, wand_rig)
    aligned_rig = Rig(tuple(moved(cam, R, t) for cam in wand_rig), wand_rig.extra)
    errors = {"wand": model_errors(truth, wand_rig), "aligned": model_errors(truth, aligned_rig),
              "cp": model_errors(truth, cp_rig)}
    with tempfile.TemporaryDirectory(dir=args.cache) as tmp:
        scores = {name: score(cap_dir, rig, Path(tmp) / f"{name}.csv", args.workers)
                  for name, rig in (("true", truth), ("cp", cp_rig), ("wand", wand_rig))}

    print(f"\nwand session {wand_dir}: seed {seed}, {n_cameras} cameras, {n_steps} steps; "
          f"{report.steps} of {report.steps_seen} steps used; ground frame {report.ground_observations} "
          f"observations until {report.ground_until_s:.2f} s, rms {report.ground_rms_px:.4f} px")
    for cam_id, warnings in result.uncalibrated.items():
        print(f"  {cam_id} left uncalibrated: {'; '.join(warnings)}")
    print(f"wand calibration wall (workers {args.workers}): median {statistics.median(walls):.1f} s of "
          f"{len(walls)} runs ({', '.join(f'{w:.1f}' for w in walls)}); stages (medians): "
          + ", ".join(f"{name} {s:.1f} s" for name, s in stage_s.items()))
    print(f"control-point calibration wall: {cp_wall:.1f} s{' (cached)' if cp_cached else ''}\n")
    print("model error (true vs fitted projection, joints' whole range, depths 2-8 m); aligned: the wand rig "
          "moved onto the true world frame")
    print_cameras(truth, errors["wand"], errors["aligned"], errors["cp"], centre_mm(truth, wand_rig),
                  centre_mm(truth, cp_rig))
    print("\n" + frame_line("wand rig", R, t))
    print(frame_line("control-point rig", *world_true_from_fit(truth, cp_rig)))
    print(f"wand length: file {1000 * report.length_m:.3f} mm, measured over {report.measured_steps} steps: mean "
          f"{1000 * report.measured_mean_m:.4f} mm ({1000 * (report.measured_mean_m - report.length_m):+.4f}), std "
          f"{1000 * report.measured_std_m:.4f} mm")
    print(f"capture {cap_dir.name} reconstructed (rows within {100 * RADIUS_M:g} cm of a true marker):")
    for name, label in (("true", "true rig"), ("cp", "control-point rig"), ("wand", "wand rig")):
        print(f"  {label:<18} {scores[name]}")
    print_targets(errors, scores, report, R, t, walls, n_steps, fps)


if __name__ == "__main__":
    main()
