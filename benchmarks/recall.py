"""Recall and ghosts of `mocap reconstruct` on simulated captures, and why markers are lost.

Three captures of the same studio and walk (6 cameras at 262 fps, --seconds
long, --seed): "ideal" (`Realism.ideal()`), "realistic" (the simulator's
default realism) and "large" (the default realism with 40 mm markers: large
blobs that touch). Each is simulated once into --dir and reused from there.
Each is reconstructed with the true rig, and with the true rig whose encoder
time offsets are set to 0 ("offset 0": a time calibration off by the true
offsets, 0.6-2.6 ms in these studios) and, with --calibrated, the rig
`mocap calibrate` fits (its defaults) from a realistic calibration session of
the same studio (22.5 s at 20 fps, simulated once into --dir). For each, this
prints:

- ``reconstruct``: the output's recall (of the true positions at least three
  cameras see) and ghosts (rows more than 2 cm from every true marker), as
  ``score_markers(radius_m=0.02)`` gives them; then the same with the rows and
  the true markers of a time step paired to count the pairs within 2 cm first
  ("capped": ``score_markers`` minimises the summed distance, which can pair a
  far ghost with a true marker and the point of that marker with its
  neighbour), and the ghosts not within 2 cm of a static reflection of the
  room (``truth.json``'s ``glints_world``; the static filter's part);
- ``matching``: the same for the points of the matching alone (before tracks
  and the static filter), and its CPU time per time step and per frame (the
  best of --repeat runs over all steps, poses and rays computed beforehand);
- with --causes, the true markers seen by three cameras or more that the
  matching missed, by cause. Each camera that sees such a marker is "good"
  when a blob lies within the gate of the marker's projection (through the
  rig's pose); otherwise its blob is missing ("not detected"), shared with
  another marker whose disk touches it (their edges less than half the sum
  of their radii apart: blur joins them; "merged"), missing while such a
  marker is near ("touching, no blob"), within the gate of the true
  projection but not of the rig's ("pose"), or off ("centre off"). A marker
  with three good views or more is a miss of the matching: its rays held by
  another point, or free, with a residual beyond the step's limit or not
  formed; the others are misses of the detection, by the cause of most of
  their views.

    python benchmarks/recall.py [--dir DIR] [--seconds 1] [--seed 3] [--only realistic large ideal]
                                [--workers 2] [--repeat 5] [--causes] [--calibrated]
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from mocaptools import triangulation as tri
from mocaptools.calibration import calibrate_recording
from mocaptools.camera import project
from mocaptools.evaluation import score_markers
from mocaptools.detection import detect_centres
from mocaptools.reconstruction import reconstruct
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig
from mocaptools.simulation import EPOCH_NS, Realism, Walk, simulate_calibration, simulate_capture

CONFIGURATIONS = {
    "ideal": {"realism": Realism.ideal()},
    "realistic": {},
    "large": {"marker_diameter_m": 0.04},
}
RADIUS_M = 0.02
GATE_PX = 1.0
MIN_VIEWS = 3
BATCH_STEPS, WARM_STEPS = 128, 8          # as reconstruct matches its steps


def rigs(true_rig: Rig, calibrated: Rig | None) -> dict[str, Rig]:
    out = {"true rig": true_rig,
           "offset 0": Rig(tuple(c.replace(joint_time_offset_ns=0) for c in true_rig), true_rig.extra)}
    if calibrated is not None:
        out["calibrated"] = calibrated
    return out


def calibrated_rig(folder: Path, seed: int) -> Rig:
    """The rig calibrated from a realistic calibration session of the studio of ``seed`` (cached in ``folder``)."""
    path = folder / "fitted_rig.json"
    if not path.exists():
        started = time.perf_counter()
        session = simulate_calibration(folder, seed=seed)
        calibrate_recording(session.recording).rig.save(path)
        print(f"calibrated the studio of seed {seed} into {path} in {time.perf_counter() - started:.0f} s")
    return load_rig(path)


def capped_score(xyz_of_step: dict, truth: pd.DataFrame, glints: np.ndarray) -> tuple[float, int, int, int]:
    """Recall, ghosts and ghosts not near a glint, pairing rows within ``RADIUS_M`` first."""
    stamps = np.sort(truth["time_ns"].unique())
    by_time = {t: g for t, g in truth.groupby("time_ns")}
    found = ghosts = at_glints = rows = 0
    for stamp, xyz in xyz_of_step.items():
        true = by_time[stamps[np.argmin(np.abs(stamps - stamp))]]
        T = true[["x", "y", "z"]].to_numpy()
        rows += len(xyz)
        if not len(xyz):
            continue
        D = np.linalg.norm(xyz[:, None] - T[None], axis=2)
        r, c = linear_sum_assignment(np.where(D <= RADIUS_M, D, 1e6))
        good = D[r, c] <= RADIUS_M
        found += int((true["n_views"].to_numpy()[c[good]] >= MIN_VIEWS).sum())
        lost = np.setdiff1d(np.arange(len(xyz)), r[good])
        ghosts += len(lost)
        if len(lost) and len(glints):
            at_glints += int((np.linalg.norm(xyz[lost][:, None] - glints[None], axis=2).min(axis=1)
                              <= RADIUS_M).sum())
    visible = int((truth["n_views"] >= MIN_VIEWS).sum())
    return found / visible, ghosts, ghosts - at_glints, rows


def read_events(recording: Path, rig: Rig) -> list:
    """The recording's frames (their blobs detected) and joint states, as `Recording.step_events`."""
    return list(Recording(recording).step_events(list(rig), hook=detect_centres))


def assemble(recording: Path, rig: Rig, events: list) -> list:
    """Every time step's ``(stamp_ns, [(camera, pan_rad, tilt_rad, uv_px), ...])`` with ``rig``'s angles."""
    return [(s.stamp_ns, [(cam, f.pan_rad, f.tilt_rad, f.data) for cam, f in s.frames.items()])
            for s in Recording(recording).assemble_steps(list(rig), iter(events))]


def match(steps: list, rig: Rig, repeat: int) -> tuple[dict, float]:
    """Each step's (views, points), batched as reconstruct does, and the best CPU seconds of matching them."""
    batches = []
    for start in range(0, len(steps), BATCH_STEPS):
        warm = min(start, WARM_STEPS)
        batch = steps[start - warm:start + BATCH_STEPS]
        views = tri.views_of_steps([[tri.CameraDetections(rig[cam], pan, tilt, uv) for cam, pan, tilt, uv in frames]
                                    for _, frames in batch])
        batches.append((start - warm, warm, views))
    best, out = np.inf, {}
    for _ in range(max(repeat, 1)):
        cpu = 0.0
        for first, warm, views in batches:
            matcher = tri.StepMatcher(MIN_VIEWS, GATE_PX)
            started = time.process_time()
            points = [matcher(v) for v in views]
            cpu += time.process_time() - started
            for k in range(warm, len(views)):
                out[first + k] = (views[k], points[k])
        best = min(best, cpu)
    return out, best


class Truth:
    """The true markers of a capture, and which camera sees which (in field, facing it)."""

    def __init__(self, folder: Path, true_rig: Rig):
        self.table = pd.read_csv(folder / "truth_markers.csv")
        meta = json.loads((folder / "truth.json").read_text())
        self.glints = np.asarray(meta["glints_world"], dtype=float).reshape(-1, 3)
        self.diameter_m = float(meta["marker_diameter_m"])
        names = list(dict.fromkeys(self.table["marker"]))
        self.stamps = np.sort(self.table["time_ns"].unique())
        self.xyz = self.table[["x", "y", "z"]].to_numpy().reshape(len(self.stamps), len(names), 3)
        self.n_views = self.table["n_views"].to_numpy().reshape(len(self.stamps), len(names))
        angles = pd.read_csv(folder / "truth_angles.csv")
        self.angles = {(int(r.step), r.camera): (r.pan_rad, r.tilt_rad) for r in angles.itertuples()}
        # the walk of simulate_capture (its default start): the markers' normals
        seed = int(meta["seed"])
        start_s = float(np.random.default_rng([seed, 5]).uniform(0, 26.0))
        markers, normals = Walk.random(np.random.default_rng([seed, 4])).markers(
            start_s + (self.stamps - EPOCH_NS) / 1e9)
        if np.abs(markers - self.xyz).max() > 1e-5:
            normals = None              # not the default walk: facing unknown, every camera in field counts
        self.sees = {}
        for cam in true_rig:
            pan = np.array([self.angles[(k, cam.id)][0] for k in range(len(self.stamps))])
            tilt = np.array([self.angles[(k, cam.id)][1] for k in range(len(self.stamps))])
            _, seen = cam.sees(self.xyz, pan, tilt)
            if normals is not None:
                _, centre = cam.world_from_cam(pan, tilt)
                seen &= np.einsum("kmi,kmi->km", centre[:, None, :] - self.xyz, normals) > 0
            self.sees[cam.id] = seen

    def step_of(self, stamp_ns: int) -> int:
        return int(np.argmin(np.abs(self.stamps - stamp_ns)))


def _uv(cam, pan, tilt, X):
    R, t = cam.stage.cam_from_world(pan, tilt)
    points_cam = X @ R.T + t
    return project(points_cam, cam.intrinsics), points_cam[:, 2]


def _rms(views, rays) -> float:
    rays = np.asarray(rays, dtype=np.int64)
    one = np.zeros(len(rays), dtype=np.int64)
    camera = np.ascontiguousarray(views.ray_camera, np.int64)
    X, _ = tri.triangulate(views, one, rays, 1)
    pix = tri.lens_residuals(X, one, rays, camera, views.R_cam_world, views.t_cam_world, views.lens,
                             np.ascontiguousarray(views.uv_px, dtype=float))
    return float(np.sqrt(np.mean(pix ** 2)))


def _limit(views, points) -> float:
    if not len(points):
        return GATE_PX
    rays = np.concatenate(points.rays).astype(np.int64)
    of = np.repeat(np.arange(len(points)), points.n_views).astype(np.int64)
    pix = tri.lens_residuals(np.ascontiguousarray(points.markers_world), of, rays,
                             np.ascontiguousarray(views.ray_camera, np.int64), views.R_cam_world,
                             views.t_cam_world, views.lens, np.ascontiguousarray(views.uv_px, dtype=float))
    return float(tri.residual_limit(pix, GATE_PX))


def causes(matched: dict, steps: list, rig: Rig, true_rig: Rig, truth: Truth) -> tuple[dict, dict, dict]:
    """The misses of the matching by cause, those of the detection by cause, and the causes of bad views."""
    in_matching, in_detection, bad_views = collections.Counter(), collections.Counter(), collections.Counter()
    order = ["merged", "touching, no blob", "not detected", "centre off", "pose"]
    for k, (views, points) in sorted(matched.items()):
        kt = truth.step_of(steps[k][0])
        X = truth.xyz[kt]
        owner = np.full(len(points), -1)
        if len(points):
            D = np.linalg.norm(points.xyz[:, None] - X[None], axis=2)
            r, c = linear_sum_assignment(np.where(D <= RADIUS_M, D, 1e6))
            good = D[r, c] <= RADIUS_M
            owner[r[good]] = c[good]
        holder = np.full(len(views.rays_world), -1)
        for i, rays in enumerate(points.rays):
            holder[rays] = i
        first_ray = np.concatenate([[0], np.cumsum([len(uv) for *_, uv in steps[k][1]])])
        cameras = []
        for f, (cam_id, pan, tilt, uv) in enumerate(steps[k][1]):
            uv_true, depth = _uv(true_rig[cam_id], *truth.angles[(kt, cam_id)], X)
            uv_rig, _ = _uv(rig[cam_id], pan, tilt, X)
            radius_px = 0.5 * truth.diameter_m * true_rig[cam_id].intrinsics.fx / np.maximum(depth, 1e-3)
            cameras.append((np.asarray(uv).reshape(-1, 2), uv_true, uv_rig, radius_px, truth.sees[cam_id][kt],
                            first_ray[f]))
        for m in np.flatnonzero(truth.n_views[kt] >= MIN_VIEWS):
            if m in owner:
                continue
            good, reasons = [], []
            for uv, uv_true, uv_rig, radius_px, seen, ray0 in cameras:
                if not seen[m]:
                    continue
                if len(uv) == 0:
                    reasons.append("not detected")
                    continue
                d_rig = np.linalg.norm(uv - uv_rig[m], axis=1)
                if d_rig.min() < GATE_PX:
                    good.append(ray0 + int(d_rig.argmin()))
                    continue
                d_true = np.linalg.norm(uv - uv_true[m], axis=1)
                b = int(d_true.argmin())
                touching = np.flatnonzero(seen & (np.linalg.norm(uv_true - uv_true[m], axis=1)
                                                  < 1.5 * (radius_px + radius_px[m]) + 1.0))
                touching = touching[touching != m]
                if d_true[b] > max(3.0, 1.5 * radius_px[m]):
                    reasons.append("touching, no blob" if len(touching) else "not detected")
                elif any(int(np.linalg.norm(uv - uv_true[o], axis=1).argmin()) == b for o in touching):
                    reasons.append("merged")
                else:
                    reasons.append("pose" if d_true[b] < GATE_PX else "centre off")
            bad_views.update(reasons)
            if len(good) >= MIN_VIEWS:
                held = [holder[j] for j in good if holder[j] >= 0]
                if held:
                    kind = "a ghost" if any(owner[h] < 0 for h in held) else "another marker's point"
                    in_matching[f"rays held by {kind}"] += 1
                elif _rms(views, good) > _limit(views, points):
                    in_matching["free rays, residual beyond the step's limit"] += 1
                else:
                    in_matching["free rays, not formed"] += 1
            else:
                in_detection[min(reasons, key=order.index) if reasons else "?"] += 1
    return dict(in_matching), dict(in_detection), dict(bad_views)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "mocaptools-recall")
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--only", nargs="+", choices=list(CONFIGURATIONS), default=list(CONFIGURATIONS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--causes", action="store_true")
    parser.add_argument("--calibrated", action="store_true")
    args = parser.parse_args()
    calibrated = calibrated_rig(args.dir / f"calibration-seed{args.seed}", args.seed) if args.calibrated else None
    for name in args.only:
        folder = args.dir / f"{name}-seed{args.seed}-{args.seconds:g}s"
        if not (folder / "capture.mcap").exists():
            started = time.perf_counter()
            simulate_capture(folder, seed=args.seed, seconds=args.seconds, **CONFIGURATIONS[name])
            print(f"{name}: simulated into {folder} in {time.perf_counter() - started:.0f} s")
        true_rig = load_rig(folder / "true_rig.json")
        truth = Truth(folder, true_rig)
        events = read_events(folder / "capture.mcap", true_rig)
        for rig_name, rig in rigs(true_rig, calibrated).items():
            out = folder / f"markers-{rig_name.replace(' ', '-')}.csv"
            reconstruct(folder / "capture.mcap", rig, out, workers=args.workers)
            rows = pd.read_csv(out)
            score = score_markers(rows, truth.table, radius_m=RADIUS_M)
            recall, ghosts, ghosts_away, n_rows = capped_score(
                {t: g[["x", "y", "z"]].to_numpy() for t, g in rows.groupby("time_ns")}, truth.table, truth.glints)
            print(f"{name}, {rig_name}: reconstruct recall {100 * score.recall:.2f} %, ghosts "
                  f"{100 * score.ghost_fraction:.3f} % of {score.n_rows} rows, RMSE {score.rmse_mm:.3f} mm; capped: "
                  f"recall {100 * recall:.2f} %, ghosts {100 * ghosts / n_rows:.3f} %, not at static reflections "
                  f"{100 * ghosts_away / n_rows:.3f} % ({ghosts_away})")
            steps = assemble(folder / "capture.mcap", rig, events)
            matched, cpu_s = match(steps, rig, args.repeat)
            n_frames = sum(len(frames) for _, frames in steps)
            recall, ghosts, ghosts_away, n_rows = capped_score(
                {steps[k][0]: p.xyz for k, (_, p) in matched.items()}, truth.table, truth.glints)
            print(f"{name}, {rig_name}: matching recall {100 * recall:.2f} %, ghosts {100 * ghosts / n_rows:.3f} % "
                  f"of {n_rows} points, not at static reflections {100 * ghosts_away / n_rows:.3f} % "
                  f"({ghosts_away}); CPU {1e3 * cpu_s / len(steps):.3f} ms per step, "
                  f"{1e3 * cpu_s / n_frames:.4f} ms per frame")
            if args.causes:
                in_matching, in_detection, bad_views = causes(matched, steps, rig, true_rig, truth)
                print(f"    misses of the matching: {in_matching or 'none'}; of the detection: "
                      f"{in_detection or 'none'}; bad views of the markers missed: {bad_views or 'none'}")


if __name__ == "__main__":
    main()
