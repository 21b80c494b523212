"""mocap batch with wand sessions: a wand session is calibrated as a calibration session is, its rig
serves the captures after it (checked against the simulator's truth), a wand session without its
wand file fails alone, and ``--wand`` gives the wand file for the sessions without one."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from scipy.spatial.distance import cdist

from mocaptools.archive import discover
from mocaptools.batch import MANIFEST, BatchOptions, run_batch
from mocaptools.cli import main
from mocaptools.errors import MocapError
from mocaptools.simulation import shifted_copy

HOUR = 3600
SEED = 2

# what the archive holds: path -> (kind, status, paired calibration), without --wand
EXPECTED = {
    "lab/walk.mcap": ("capture", "ok", "lab/wand.mcap"),
    "lab/wand.mcap": ("wand", "ok", ""),
    "lost/walk.mcap": ("capture", "failed", "lost/wand.mcap"),
    "lost/wand.mcap": ("wand", "failed", ""),           # no attachments: its nominal rig given, its wand not
}


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """A short wand session and a short capture of the same studio."""
    from mocaptools.simulation import simulate_capture, simulate_wand

    base = tmp_path_factory.mktemp("sources")
    return {"wand": simulate_wand(base / "wand", seed=SEED, fps=25.0, seconds=4.0),
            "capture": simulate_capture(base / "cap", seed=SEED, fps=25.0, seconds=0.5)}


@pytest.fixture(scope="module")
def archive(sources, tmp_path_factory):
    """``lab/``: a wand session and a capture an hour later; ``lost/``: the same without the wand
    session's attachments."""
    root = tmp_path_factory.mktemp("archive")
    wand, cap = sources["wand"].recording, sources["capture"].recording
    shifted_copy(wand, root / "lab/wand.mcap", 0)
    shifted_copy(cap, root / "lab/walk.mcap", 1 * HOUR)
    shifted_copy(wand, root / "lost/wand.mcap", 0, attachments=False)
    shifted_copy(cap, root / "lost/walk.mcap", 1 * HOUR)
    return root


def run(*args):
    return CliRunner().invoke(main, ["batch", *map(str, args)])


@pytest.fixture(scope="module")
def reference(archive, sources, tmp_path_factory):
    """A run with two jobs, the nominal rig given for all, no wand file."""
    out = tmp_path_factory.mktemp("reference") / "out"
    result = run(archive, "-o", out, "--jobs", 2, "--nominal-rig", sources["wand"].nominal_rig)
    return result, out


def summary(out: Path) -> dict[str, dict]:
    with open(out / "summary.csv", newline="") as f:
        return {row["path"]: row for row in csv.DictReader(f)}


def marker_errors_mm(markers_csv: Path, truth_csv: Path, shift_s: int) -> np.ndarray:
    """Each reconstructed marker's distance to the nearest true marker of its time step, mm."""
    markers = pd.read_csv(markers_csv)
    markers = markers[~markers["static"]]
    truth = pd.read_csv(truth_csv)
    steps = np.sort(truth["time_ns"].unique())
    errors = []
    for t_ns, rows in markers.groupby("time_ns"):
        step = steps[np.argmin(np.abs(steps - (t_ns - shift_s * 10**9)))]
        true_xyz = truth.loc[truth["time_ns"] == step, ["x", "y", "z"]].to_numpy()
        errors.append(cdist(rows[["x", "y", "z"]].to_numpy(), true_xyz).min(axis=1))
    return np.concatenate(errors) * 1e3


def test_a_wand_session_calibrates_and_its_rig_serves_the_capture(reference, sources):
    result, out = reference
    rows = summary(out)
    got = {path: (row["kind"], row["status"], row["calibration"]) for path, row in rows.items()}
    assert got == EXPECTED
    wand_row = rows["lab/wand.mcap"]
    assert wand_row["error"] == "" and 0 < float(wand_row["rms_px"]) < 0.2
    assert float(wand_row["duration_s"]) == pytest.approx(4.0, abs=0.1)
    assert wand_row["markers"] == wand_row["coverage_ratio"] == ""
    # its outputs are a calibration session's, the rig fitted from the wand
    folder = out / "lab/wand"
    assert {p.name for p in folder.iterdir()} == {"rig.json", "calibration.txt", "calibration_residuals.png",
                                                  MANIFEST}
    rig = json.loads((folder / "rig.json").read_text())
    assert rig["calibration"]["method"] == "wand"
    assert all(cam["calibration"]["method"] == "wand" for cam in rig["cameras"])
    assert "wand: 500.00 mm long" in (folder / "calibration.txt").read_text()
    assert (folder / "calibration_residuals.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    manifest = json.loads((folder / MANIFEST).read_text())
    assert manifest["kind"] == "wand" and manifest["inputs"]["kind"] == "wand"
    assert manifest["inputs"]["wand"] is None and "points" not in manifest["inputs"]    # attached
    # the capture was reconstructed with that rig, to within a few mm of the truth
    walk = json.loads((out / "lab/walk" / MANIFEST).read_text())
    assert walk["calibration"] == "lab/wand.mcap"
    assert walk["inputs"]["rig"] == manifest["outputs"]["rig.json"]["sha256"]
    errors = marker_errors_mm(out / "lab/walk/markers.csv", sources["capture"].truth, 1 * HOUR)
    assert len(errors) == int(rows["lab/walk.mcap"]["markers"]) > 100
    assert np.median(errors) < 2.0 and np.percentile(errors, 95) < 4.0
    assert "lab/walk.mcap" in result.stdout


def test_a_wand_session_without_its_wand_file_fails_alone(reference):
    result, out = reference
    rows = summary(out)
    error = "lost/wand.mcap: a wand session without a wand.json attachment; give it with --wand"
    assert rows["lost/wand.mcap"]["error"] == error
    assert rows["lost/walk.mcap"]["error"] == "its calibration lost/wand.mcap failed"
    assert not (out / "lost").exists()                     # failed sessions leave nothing
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert f"failed: lost/wand.mcap: {error}" in result.stdout.splitlines()
    assert result.stderr.strip().splitlines()[-1] == "error: 2 of 4 sessions failed"


def test_the_wand_file_given_for_all_calibrates_the_session_without_one(archive, sources, reference, tmp_path):
    _, reference_out = reference
    out = tmp_path / "out"
    shutil.copytree(reference_out, out, copy_function=shutil.copy2)
    lab = {p: p.stat().st_mtime_ns for p in (out / "lab").rglob("*")}
    wand_json = Path(sources["wand"].extra["wand_json"])
    result = run(archive, "-o", out, "--jobs", 2, "--nominal-rig", sources["wand"].nominal_rig, "--wand", wand_json)
    assert result.exit_code == 0, result.output
    rows = summary(out)
    assert {path: row["status"] for path, row in rows.items()} == {
        "lab/walk.mcap": "skipped", "lab/wand.mcap": "skipped",      # the attachment wins: nothing changed
        "lost/walk.mcap": "ok", "lost/wand.mcap": "ok"}
    assert {p: p.stat().st_mtime_ns for p in (out / "lab").rglob("*")} == lab
    manifest = json.loads((out / "lost/wand" / MANIFEST).read_text())
    assert manifest["inputs"]["wand"] is not None
    # the same wand and the same frames: the same cameras as from the attachment
    given, attached = (json.loads((out / f"{folder}/wand/rig.json").read_text()) for folder in ("lost", "lab"))
    for a, b in zip(given["cameras"], attached["cameras"]):
        assert {k: v for k, v in a.items() if k != "calibration"} == {k: v for k, v in b.items()
                                                                       if k != "calibration"}
    errors = marker_errors_mm(out / "lost/walk/markers.csv", sources["capture"].truth, 1 * HOUR)
    assert np.median(errors) < 2.0


def test_discovery_pairs_captures_with_wand_sessions(archive, sources, tmp_path):
    wand_json = Path(sources["wand"].extra["wand_json"])
    sessions = {s.path: s for s in discover(archive, tmp_path / "out", nominal_rig=sources["wand"].nominal_rig,
                                            wand=wand_json)}
    assert all(not s.error for s in sessions.values())
    assert sessions["lab/wand.mcap"].wand is None and sessions["lab/wand.mcap"].nominal_rig is None
    assert sessions["lost/wand.mcap"].wand == os.path.abspath(wand_json)
    assert sessions["lost/wand.mcap"].points is None
    assert sessions["lost/walk.mcap"].calibration == "lost/wand.mcap"
    # without the nominal rig, the library names its parameter
    [lost] = [s for s in discover(archive, tmp_path / "out") if s.path == "lost/wand.mcap"]
    assert lost.error == "lost/wand.mcap: a wand session without a rig.json attachment; give it with `nominal_rig`"


def test_a_bad_wand_file_stops_the_batch_before_it_starts(archive, tmp_path):
    result = run(archive, "-o", tmp_path / "out", "--wand", tmp_path / "missing.json")
    assert result.exit_code == 1 and result.stderr.startswith("error: ") and "no such wand file" in result.stderr
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "mocaptools-wand", "version": 1, "wand_m": [[0, 0, 0], [0.1, 0, 0]]}')
    with pytest.raises(MocapError):
        run_batch(archive, tmp_path / "out2", wand=bad)
    assert not (tmp_path / "out").exists() and not (tmp_path / "out2").exists()


def test_the_papers_method_fails_a_wand_session_with_its_reason(sources, tmp_path):
    root = tmp_path / "archive"
    shifted_copy(sources["wand"].recording, root / "wand.mcap", 0)
    report = run_batch(root, tmp_path / "out", jobs=1, options=BatchOptions(method="paper"))
    (row,) = report.sessions
    assert row.kind == "wand" and row.status == "failed"
    assert row.error.startswith("calibrate: ") and "needs control points" in row.error
