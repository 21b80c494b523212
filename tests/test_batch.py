"""mocap batch: discovery, pairing, the summary, resuming, kill safety, Dask."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from mocaptools.batch import MANIFEST, SUMMARY_COLUMNS, session_kind
from mocaptools.cli import main
from mocaptools.recording import Recording
from mocaptools.simulation import shifted_copy

HOUR = 3600

# what the archive holds: path -> (kind, status, paired calibration)
EXPECTED = {
    "day1/calibration.mcap": ("calibration", "ok", ""),
    "day1/early.mcap": ("capture", "failed", ""),            # starts before day1's calibration
    "day1/garbage.mcap": ("unknown", "failed", ""),
    "day1/walk1.mcap": ("capture", "ok", "day1/calibration.mcap"),
    "day1/walk2.mcap": ("capture", "ok", "day1/calibration.mcap"),   # truncated; later than day2/cal_b
    "day2/bag": ("capture", "ok", "day2/cal_b.mcap"),        # a rosbag2 folder
    "day2/cal_a.mcap": ("calibration", "ok", ""),
    "day2/cal_b.mcap": ("calibration", "ok", ""),
    "day2/walk3.mcap": ("capture", "ok", "day2/cal_a.mcap"),
    "day2/walk4.mcap": ("capture", "ok", "day2/cal_b.mcap"),
    "day3/calibration.mcap": ("calibration", "failed", ""),  # too few poses to calibrate
    "day3/walk5.mcap": ("capture", "failed", "day3/calibration.mcap"),
}
N_FAILED = sum(status == "failed" for _, status, _ in EXPECTED.values())


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """One small calibration, one that cannot calibrate, and one capture (3 cameras)."""
    from mocaptools.simulation import simulate_calibration, simulate_capture

    base = tmp_path_factory.mktemp("sources")
    return {
        "calibration": simulate_calibration(base / "cal", seed=1, fps=4.0, seconds=6.0, n_cameras=3).recording,
        "bad_calibration": simulate_calibration(base / "bad", seed=1, fps=2.0, seconds=2.0, n_cameras=3).recording,
        "capture": simulate_capture(base / "cap", seed=1, fps=50.0, seconds=0.3, n_cameras=3).recording,
    }


@pytest.fixture(scope="module")
def archive(sources, tmp_path_factory):
    """Two folders with calibrations at different times, captures paired with them, a
    truncated capture, a garbage file, a capture before any calibration, a rosbag2
    folder, and a folder whose calibration fails."""
    root = tmp_path_factory.mktemp("archive")
    cal, bad, cap = sources["calibration"], sources["bad_calibration"], sources["capture"]
    shifted_copy(cal, root / "day1/calibration.mcap", 0)
    shifted_copy(cap, root / "day1/walk1.mcap", 1 * HOUR)
    walk2 = shifted_copy(cap, root / "day1/walk2.mcap", 5 * HOUR)
    data = walk2.read_bytes()
    walk2.write_bytes(data[: int(len(data) * 0.6)])
    shifted_copy(cap, root / "day1/early.mcap", -1 * HOUR)
    (root / "day1/garbage.mcap").write_bytes(os.urandom(4096))
    (root / "day1/notes.txt").write_text("not a recording\n")
    shifted_copy(cal, root / "day2/cal_a.mcap", 0)
    shifted_copy(cap, root / "day2/walk3.mcap", 1 * HOUR)
    shifted_copy(cal, root / "day2/cal_b.mcap", 2 * HOUR)
    shifted_copy(cap, root / "day2/walk4.mcap", 3 * HOUR)
    shifted_copy(cap, root / "day2/bag/bag_0.mcap", 4 * HOUR)
    (root / "day2/bag/metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n")
    shifted_copy(bad, root / "day3/calibration.mcap", 0)
    shifted_copy(cap, root / "day3/walk5.mcap", 1 * HOUR)
    return root


def run(*args):
    return CliRunner().invoke(main, ["batch", *map(str, args)])


@pytest.fixture(scope="module")
def reference(archive, tmp_path_factory):
    """An uninterrupted run with two jobs."""
    out = tmp_path_factory.mktemp("reference") / "out"
    result = run(archive, "-o", out, "--jobs", 2)
    return result, out


def summary(out: Path) -> dict[str, dict]:
    with open(out / "summary.csv", newline="") as f:
        return {row["path"]: row for row in csv.DictReader(f)}


def deterministic(rows: dict[str, dict]) -> dict[str, dict]:
    return {path: {k: v for k, v in row.items() if k not in ("status", "wall_s")} for path, row in rows.items()}


def tree(out: Path) -> dict[str, bytes]:
    """Every file of an output folder but the summary, with its bytes."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "summary.csv"}


def test_sessions_are_found_classified_and_paired(reference):
    _, out = reference
    rows = summary(out)
    assert list(rows) == sorted(EXPECTED)                          # notes.txt is no recording
    got = {path: (row["kind"], row["status"], row["calibration"]) for path, row in rows.items()}
    assert got == EXPECTED
    assert "no calibration session in folder 'day1' started before" in rows["day1/early.mcap"]["error"]
    assert "expected an MCAP recording" in rows["day1/garbage.mcap"]["error"]
    assert rows["day3/calibration.mcap"]["error"].startswith("calibrate: ")
    assert rows["day3/walk5.mcap"]["error"] == "its calibration day3/calibration.mcap failed"


def test_the_summary_describes_every_session(reference):
    result, out = reference
    with open(out / "summary.csv", newline="") as f:
        assert tuple(next(csv.reader(f))) == SUMMARY_COLUMNS
    rows = summary(out)
    for path, row in rows.items():
        kind, status, _ = EXPECTED[path]
        assert float(row["wall_s"]) >= 0
        assert bool(row["error"]) == (status == "failed")
        if status != "ok":
            continue
        folder = out / path.removesuffix(".mcap")
        assert float(row["duration_s"]) > 0
        if kind == "calibration":
            assert 0 < float(row["rms_px"]) < 0.1 and row["markers"] == row["coverage_ratio"] == ""
        else:
            n_rows = len((folder / "markers.csv").read_text().splitlines()) - 1
            assert int(row["markers"]) == n_rows > 0
            import json

            ratio = json.loads((folder / "coverage.json").read_text())["ratio"]
            assert float(row["coverage_ratio"]) == pytest.approx(ratio, abs=1e-4)
    assert "truncated" in rows["day1/walk2.mcap"]["note"]
    assert float(rows["day1/walk2.mcap"]["duration_s"]) < float(rows["day1/walk1.mcap"]["duration_s"])
    assert all(not row["note"] for path, row in rows.items() if path != "day1/walk2.mcap")
    # and printed
    assert "day2/walk4.mcap" in result.stdout and f"{N_FAILED} failed" in result.stdout


def test_outputs_mirror_the_archive_with_manifests(reference):
    import hashlib
    import json

    _, out = reference
    files = set(tree(out))
    calibration = {"rig.json", "calibration.txt", "calibration_residuals.png", MANIFEST}
    capture = {"markers.csv", "coverage.json", "motors.png", "motors.json", "motors.csv", MANIFEST}
    expected = set()
    for path, (kind, status, _) in EXPECTED.items():
        if status == "ok":
            folder = path.removesuffix(".mcap")
            expected |= {f"{folder}/{name}" for name in (calibration if kind == "calibration" else capture)}
    assert files == expected                    # failed sessions leave nothing, no temporary files
    manifest = json.loads((out / "day2/walk4" / MANIFEST).read_text())
    assert manifest["session"] == "day2/walk4.mcap" and manifest["calibration"] == "day2/cal_b.mcap"
    rig = (out / "day2/cal_b/rig.json").read_bytes()
    assert manifest["inputs"]["rig"] == hashlib.sha256(rig).hexdigest()
    for name, meta in manifest["outputs"].items():
        data = (out / "day2/walk4" / name).read_bytes()
        assert meta == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def test_failures_exit_1_with_one_error_line(reference):
    result, _ = reference
    assert result.exit_code == 1
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert errors == [f"error: {N_FAILED} of {len(EXPECTED)} sessions failed"]
    assert result.stderr.rstrip().endswith(errors[0]) and "Traceback" not in result.stderr


def test_a_rerun_skips_every_complete_session_and_touches_nothing(archive, reference, tmp_path):
    _, reference_out = reference
    out = tmp_path / "out"
    shutil.copytree(reference_out, out, copy_function=shutil.copy2)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.name != "summary.csv"}
    result = run(archive, "-o", out, "--jobs", 2)
    assert result.exit_code == 1
    rows = summary(out)
    for path, (_, status, _) in EXPECTED.items():
        assert rows[path]["status"] == ("skipped" if status == "ok" else "failed"), path
    assert deterministic(rows) == deterministic(summary(reference_out))
    after = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.name != "summary.csv"}
    assert after == before


def test_a_changed_recording_or_option_is_processed_again(archive, tmp_path):
    small = tmp_path / "archive"
    (small / "lab").mkdir(parents=True)
    for name in ("cal_b.mcap", "walk4.mcap"):
        shutil.copy2(archive / "day2" / name, small / "lab" / name)
    out = tmp_path / "out"
    assert run(small, "-o", out, "--jobs", 1).exit_code == 0
    def status():
        return {path: row["status"] for path, row in summary(out).items()}

    assert status() == {"lab/cal_b.mcap": "ok", "lab/walk4.mcap": "ok"}
    markers = (out / "lab/walk4/markers.csv").read_bytes()
    os.utime(small / "lab/walk4.mcap", ns=(time.time_ns(), time.time_ns()))       # touched
    assert run(small, "-o", out, "--jobs", 1).exit_code == 0
    assert status() == {"lab/cal_b.mcap": "skipped", "lab/walk4.mcap": "ok"}
    assert (out / "lab/walk4/markers.csv").read_bytes() == markers
    motors = (out / "lab/walk4/motors.png").stat().st_mtime_ns
    assert run(small, "-o", out, "--jobs", 2, "--min-views", 2).exit_code == 0     # a capture option
    assert status() == {"lab/cal_b.mcap": "skipped", "lab/walk4.mcap": "ok"}
    assert (out / "lab/walk4/motors.png").stat().st_mtime_ns == motors     # depends on the recording alone
    assert run(small, "-o", out, "--jobs", 1, "--min-views", 2).exit_code == 0
    assert status() == {"lab/cal_b.mcap": "skipped", "lab/walk4.mcap": "skipped"}
    (out / "lab/walk4/coverage.json").unlink()                                     # an output lost
    assert run(small, "-o", out, "--jobs", 1, "--min-views", 2).exit_code == 0
    assert status() == {"lab/cal_b.mcap": "skipped", "lab/walk4.mcap": "ok"}
    # with --rig the capture is paired with that rig instead
    rig = tmp_path / "rig.json"
    shutil.copy(out / "lab/cal_b/rig.json", rig)
    assert run(small, "-o", out, "--jobs", 1, "--min-views", 2, "--rig", rig).exit_code == 0
    rows = summary(out)
    assert rows["lab/walk4.mcap"]["calibration"] == str(rig)
    assert rows["lab/walk4.mcap"]["status"] == "skipped"       # the same rig content: nothing to redo


def test_a_session_that_kills_its_worker_fails_alone(archive, tmp_path):
    # the batch runs in a fresh single-threaded process, whose pool forks, so that the patch
    # that makes one capture kill its worker reaches the workers whatever the test runner's threads
    small = tmp_path / "archive"
    (small / "lab").mkdir(parents=True)
    for name, to in (("cal_b.mcap", "cal_b.mcap"), ("walk4.mcap", "crash.mcap"), ("walk4.mcap", "walk4.mcap")):
        shutil.copy2(archive / "day2" / name, small / "lab" / to)
    script = textwrap.dedent(f"""
        import json, os, sys
        from mocaptools import batch
        capture = batch._capture

        def crashing(session, *args):
            if session.path.endswith("crash.mcap"):
                os._exit(3)                                  # as a segfault or the OOM killer would
            return capture(session, *args)

        batch._capture = crashing
        report = batch.run_batch({str(small)!r}, {str(tmp_path / "out")!r}, jobs=2)
        print(json.dumps({{s.path: [s.status, s.error] for s in report.sessions}}))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    status = json.loads(done.stdout.strip().splitlines()[-1])
    assert status["lab/cal_b.mcap"] == status["lab/walk4.mcap"] == ["ok", ""]
    assert status["lab/crash.mcap"][0] == "failed" and "worker process running it died" in status["lab/crash.mcap"][1]


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_same_outputs(archive, reference, tmp_path):
    psutil = pytest.importorskip("psutil")
    _, reference_out = reference
    out = tmp_path / "out"
    # run from tmp_path: from the checkout, its source folder (without the cli package, which the
    # install maps into mocaptools) would shadow the installed package
    proc = subprocess.Popen([sys.executable, "-m", "mocaptools.cli", "batch", str(archive), "-o", str(out),
                             "--jobs", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    deadline = time.monotonic() + 120
    workers = []
    while not list(out.rglob(MANIFEST)):
        assert proc.poll() is None and time.monotonic() < deadline, "the batch ended before any session did"
        try:
            workers = psutil.Process(proc.pid).children(recursive=True) or workers
        except psutil.NoSuchProcess:
            pass
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, "pool workers outlived the killed batch"
    done = {p.parent.relative_to(out).as_posix() for p in out.rglob(MANIFEST)}
    assert 0 < len(done) < sum(status == "ok" for _, status, _ in EXPECTED.values())
    assert not (out / "summary.csv").exists()
    reference_files = tree(reference_out)
    for folder in done:                      # what has a manifest is whole and final already
        for name, data in tree(out / folder).items():
            assert data == reference_files[f"{folder}/{name}"]
    (out / "day2/walk3").mkdir(parents=True, exist_ok=True)
    (out / "day2/walk3/.markers.csv.k1ll3d.part").write_bytes(b"time_ns,fra")       # as a kill leaves them
    result = run(archive, "-o", out, "--jobs", 1)
    assert result.exit_code == 1
    rows = summary(out)
    assert {p for p, row in rows.items() if row["status"] == "skipped"} \
        == {p for p in EXPECTED if p.removesuffix(".mcap") in done}
    assert not [p for p in out.rglob("*.part")]
    assert tree(out) == reference_files
    assert deterministic(rows) == deterministic(summary(reference_out))


@pytest.mark.slow
def test_a_dask_cluster_gives_the_same_outputs(archive, reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    _, reference_out = reference
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        result = run(archive, "-o", out, "--scheduler", cluster.scheduler_address)
        assert result.exit_code == 1, result.output
        assert tree(out) == tree(reference_out)
        assert deterministic(summary(out)) == deterministic(summary(reference_out))
        result = run(archive, "-o", out, "--scheduler", cluster.scheduler_address)   # resumes there too
        assert {row["status"] for row in summary(out).values()} == {"skipped", "failed"}


def test_scheduler_without_dask_is_a_clear_error(archive, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    result = run(archive, "-o", tmp_path / "out", "--scheduler", "tcp://127.0.0.1:1")
    assert result.exit_code == 1
    assert result.stderr.startswith("error: --scheduler needs dask.distributed") and "pip install" in result.stderr
    assert run(archive, "-o", tmp_path / "out", "--scheduler", "x", "--jobs", 2).exit_code == 2


def test_mocaptools_imports_without_dask(tmp_path):
    code = ("import sys; sys.modules['dask'] = sys.modules['distributed'] = None\n"
            "import mocaptools.batch, mocaptools.cli\n"
            "from mocaptools.cli import main\n"
            "main(['batch', '--help'])\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "--scheduler" in result.stdout


def test_kind_comes_from_the_content_without_metadata(sources, tmp_path):
    from mocaptools.batch import run_batch

    cal, cap = sources["calibration"], sources["capture"]
    plain = shifted_copy(cal, tmp_path / "a.mcap", metadata=False)
    assert session_kind(Recording(plain)) == ("calibration", "control_points.csv attachment")
    walk = shifted_copy(cap, tmp_path / "c.mcap", metadata=False, attachments=False)
    assert session_kind(Recording(walk))[0] == "capture"
    assert session_kind(Recording(cal)) == ("calibration", "session metadata")
    # a rosbag2 calibration: no metadata, no attachments; the stage sweep tells, the options give the rest
    bag = shifted_copy(cal, tmp_path / "archive/cal/cal_0.mcap", metadata=False, attachments=False)
    (bag.parent / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n")
    assert session_kind(Recording(bag.parent)) == ("calibration", "stage sweep")
    out = tmp_path / "out"
    report = run_batch(tmp_path / "archive", out, jobs=1)
    # the library names its parameter; a caller with other names for them (the command line) gives its own
    assert report.failed[0].error.endswith("without a rig.json attachment; give it with `nominal_rig`")
    report = run_batch(tmp_path / "archive", out, jobs=1, input_names={"nominal_rig": "--nominal-rig"})
    assert report.failed[0].error.endswith("without a rig.json attachment; give it with --nominal-rig")
    assert "give it with --nominal-rig" in (out / "summary.csv").read_text()
    calls = []
    report = run_batch(tmp_path / "archive", out, jobs=1, nominal_rig=cal.parent / "nominal_rig.json",
                       points=cal.parent / "control_points.csv", progress=lambda *a: calls.append(a))
    assert [(s.path, s.kind, s.status) for s in report.sessions] == [("cal", "calibration", "ok")]
    assert (out / "cal/rig.json").is_file() and calls[-1] == (1, 1)


def test_an_unusable_batch_is_refused(archive, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    result = run(empty, "-o", tmp_path / "out")
    assert result.exit_code == 1 and "no recordings found" in result.stderr
    result = run(tmp_path / "missing", "-o", tmp_path / "out")
    assert result.exit_code == 1 and "no such archive folder" in result.stderr
    result = run(archive, "-o", archive)
    assert result.exit_code == 1 and "must not be the archive" in result.stderr
    (tmp_path / "rig.json").write_text("{}")
    result = run(archive, "-o", tmp_path / "out", "--rig", tmp_path / "rig.json")
    assert result.exit_code == 1 and "rig.json" in result.stderr
    out = tmp_path / "busy"
    out.mkdir()
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        result = run(archive, "-o", out)
        assert result.exit_code == 1 and "another mocap batch" in result.stderr
    finally:
        os.close(fd)


def test_bad_up_axis_is_refused(tmp_path):
    from mocaptools.batch import BatchOptions, run_batch
    from mocaptools.errors import MocapError

    (tmp_path / "archive").mkdir()
    with pytest.raises(MocapError, match=r"expected the up axis `up` to be 'z' .* got 'x'"):
        run_batch(tmp_path / "archive", tmp_path / "out", options=BatchOptions(trc=True, up="x"))
    assert not (tmp_path / "out").exists()
    assert run(tmp_path / "archive", "-o", tmp_path / "out", "--up", "x").exit_code == 2


def _c3d_points(path, markers):
    """The C3D file's points at the CSV rows' tracks and frames, read by ezc3d: (n, 3) mm, and
    how many point-frames it holds."""
    import ezc3d
    import numpy as np

    c3d = ezc3d.c3d(str(path))
    assert c3d["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert c3d["parameters"]["POINT"]["Y_SCREEN"]["value"] == ["+Y"]
    column = {label: i for i, label in enumerate(c3d["parameters"]["POINT"]["LABELS"]["value"])}
    points = c3d["data"]["points"]                                   # (4, n_points, n_frames)
    assert points.shape[2] == markers["frame"].max() - markers["frame"].min() + 1
    index = np.array([column[f"T{track:04d}"] for track in markers["track"]])
    return points[:3, index, markers["frame"] - markers["frame"].min()].T, int(np.isfinite(points[0]).sum())


def _trc_points(path, markers):
    """The TRC file's points at the CSV rows' tracks and frames, split on tabs: (n, 3) in its
    units, its units, and how many point-frames it holds."""
    import numpy as np

    lines = path.read_text().split("\n")
    header = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
    names = lines[3].split("\t")[2::3]
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"] and lines[5] == ""
    table = np.array([[float(cell) for cell in line.split("\t")] for line in lines[6:] if line])
    assert len(table) == int(header["NumFrames"]) and len(names) == int(header["NumMarkers"])
    assert (table[:, 0] == np.arange(1, len(table) + 1)).all()
    xyz = table[:, 2:].reshape(len(table), len(names), 3)
    column = {name: i for i, name in enumerate(names)}
    index = np.array([column[f"T{track:04d}"] for track in markers["track"]])
    return xyz[markers["frame"] - markers["frame"].min(), index], header["Units"], int(np.isfinite(xyz[..., 0]).sum())


def test_c3d_and_trc_markers_y_up_beside_the_csv(sources, tmp_path):
    import hashlib
    import json

    import numpy as np
    import pandas as pd

    cap = sources["capture"]
    (tmp_path / "archive").mkdir()
    shutil.copy2(cap, tmp_path / "archive/walk.mcap")
    out, folder = tmp_path / "out", tmp_path / "out/walk"
    base = [tmp_path / "archive", "-o", out, "--rig", cap.parent / "true_rig.json", "--jobs", 1]
    assert run(*base).exit_code == 0                                            # markers.csv alone
    plain = {name: (folder / name).read_bytes() for name in ("markers.csv", MANIFEST)}
    assert not (folder / "markers.c3d").exists() and not (folder / "markers.trc").exists()

    result = run(*base, "--c3d", "--trc", "--up", "y")
    assert result.exit_code == 0, result.output
    assert summary(out)["walk.mcap"]["status"] == "ok"                         # new outputs: processed again
    assert (folder / "markers.csv").read_bytes() == plain["markers.csv"]       # the world frame, as before
    manifest = json.loads((folder / MANIFEST).read_text())
    assert set(manifest["outputs"]) == {"markers.csv", "markers.c3d", "markers.trc", "coverage.json",
                                        "motors.png", "motors.json", "motors.csv"}
    for name, meta in manifest["outputs"].items():
        assert meta["sha256"] == hashlib.sha256((folder / name).read_bytes()).hexdigest()
    assert manifest["inputs"]["options"]["up"] == "y"

    markers = pd.read_csv(folder / "markers.csv")
    assert len(markers) > 50 and not markers["filled"].any()
    y_up_m = markers[["x", "z", "y"]].to_numpy() * [1.0, 1.0, -1.0]          # world (x, y, z) as (x, z, -y)
    c3d_mm, c3d_n = _c3d_points(folder / "markers.c3d", markers)
    np.testing.assert_allclose(c3d_mm, 1000.0 * y_up_m, atol=2e-3)           # CSV's micrometres, float32
    trc, units, trc_n = _trc_points(folder / "markers.trc", markers)
    assert units == "m"
    np.testing.assert_allclose(trc, y_up_m, atol=1.5e-6)
    assert c3d_n == trc_n == len(markers)                                     # every other cell missing

    before = {p: p.stat().st_mtime_ns for p in folder.iterdir()}
    assert run(*base, "--c3d", "--trc", "--up", "y").exit_code == 0
    assert summary(out)["walk.mcap"]["status"] == "skipped"
    assert {p: p.stat().st_mtime_ns for p in folder.iterdir()} == before

    trc_bytes = (folder / "markers.trc").read_bytes()
    (folder / "markers.trc").unlink()                                        # an output gone: made again
    assert run(*base, "--c3d", "--trc", "--up", "y").exit_code == 0
    assert summary(out)["walk.mcap"]["status"] == "ok" and (folder / "markers.trc").read_bytes() == trc_bytes

    assert run(*base).exit_code == 0              # back to markers.csv alone: the others go, as the first run
    assert summary(out)["walk.mcap"]["status"] == "ok"
    assert not (folder / "markers.c3d").exists() and not (folder / "markers.trc").exists()
    assert {name: (folder / name).read_bytes() for name in plain} == plain


def _walk_session(sources, tmp_path, name="walk"):
    """The capture alone in an archive folder ``name``, with the true rig: its session and output folder."""
    from mocaptools.archive import discover

    cap = sources["capture"]
    (tmp_path / name).mkdir()
    shutil.copy2(cap, tmp_path / name / "walk.mcap")
    [session] = discover(tmp_path / name, tmp_path / f"{name}-out", rig=cap.parent / "true_rig.json")
    return session, tmp_path / f"{name}-out/walk"


def test_a_capture_is_read_once_for_reconstruction_coverage_and_motors(sources, tmp_path, monkeypatch):
    """Each joint message of a capture is decoded once (the reconstruction's reading gives
    coverage and motors their joints), and the outputs are those of the single commands."""
    import mocaptools.recording
    from mocaptools.batch import process_session
    from mocaptools.recording import Recording

    cap = sources["capture"]
    session, folder = _walk_session(sources, tmp_path)
    decoded = []
    decode = mocaptools.recording.decode_joint_state

    def counting(*args):
        decoded.append(args[-1])
        return decode(*args)

    monkeypatch.setattr(mocaptools.recording, "decode_joint_state", counting)
    plain = Recording(cap)
    plain.joint_states(), plain.joint_commands()
    n_joint_messages, decoded[:] = len(decoded), []
    result = process_session(session)
    assert result.status == "ok", result.error
    assert len(decoded) == n_joint_messages
    monkeypatch.undo()
    command = CliRunner().invoke(main, ["motors", str(cap), "-o", str(tmp_path / "motors.png")])
    assert command.exit_code == 0, command.output
    for name in ("motors.json", "motors.csv"):
        assert (folder / name).read_bytes() == (tmp_path / name).read_bytes()
    command = CliRunner().invoke(main, ["coverage", str(cap), "--rig", str(cap.parent / "true_rig.json"),
                                        "-o", str(tmp_path / "coverage.json")])
    assert command.exit_code == 0, command.output
    assert (folder / "coverage.json").read_bytes() == (tmp_path / "coverage.json").read_bytes()


def test_a_capture_prepared_early_is_reconstructed_from_the_markers_it_detected(sources, tmp_path, monkeypatch):
    """The early step detects every frame's markers beside the motors; the capture then reads
    no frame again, leaves no temporary file, and writes the outputs of a capture done in one go."""
    import mocaptools.recording
    from mocaptools.batch import DETECTED, prepare_capture, process_session

    session, folder = _walk_session(sources, tmp_path)
    motors = prepare_capture(session)
    assert (motors.status, motors.detected) == ("written", True)
    assert (folder / DETECTED).is_file() and (folder / "motors.json").is_file()
    decoded = []
    decode = mocaptools.recording._decode_image
    monkeypatch.setattr(mocaptools.recording, "_decode_image", lambda *a: decoded.append(1) or decode(*a))
    result = process_session(session, motors=motors)
    assert result.status == "ok", result.error
    assert decoded == [] and not (folder / DETECTED).exists()
    monkeypatch.undo()
    alone, folder_alone = _walk_session(sources, tmp_path, "alone")
    in_one_go = process_session(alone)
    got, expected = tree(folder), tree(folder_alone)
    assert got.keys() == expected.keys() and "markers.csv" in got
    assert all(got[name] == expected[name] for name in got if name != MANIFEST)
    assert result.markers == in_one_go.markers > 50


def test_an_early_step_that_cannot_detect_leaves_the_reading_to_the_capture(sources, tmp_path, monkeypatch):
    """Where the early reading fails (here: made to) or finds the recording truncated, the
    motors are written all the same and the capture reads the recording itself."""
    from mocaptools.batch import DETECTED, prepare_capture, process_session

    from mocaptools.errors import RecordingError

    def damaged(recording, hook):
        yield ("/cam1/image_raw", 0, None, None)
        raise RecordingError("damaged")

    session, folder = _walk_session(sources, tmp_path)
    with monkeypatch.context() as patch:
        patch.setattr(Recording, "camera_events", damaged)
        motors = prepare_capture(session)
    assert (motors.status, motors.detected) == ("written", False)
    assert not (folder / DETECTED).exists() and (folder / "motors.csv").is_file()
    result = process_session(session, motors=motors)
    assert result.status == "ok" and result.markers > 50, result.error
    cut, cut_folder = _walk_session(sources, tmp_path, "cut")
    recording = Path(cut.recording)
    recording.write_bytes(recording.read_bytes()[: int(recording.stat().st_size * 0.6)])
    motors = prepare_capture(cut)
    assert (motors.status, motors.detected) == ("written", False) and not (cut_folder / DETECTED).exists()
    result = process_session(cut, motors=motors)
    whole = process_session(session)          # the first walk, done
    assert result.status == "ok", result.error
    assert 0 < result.markers < whole.markers and result.duration_s < 0.7 * whole.duration_s
