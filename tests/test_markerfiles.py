"""Streaming point writers: CSV, C3D (read back by ezc3d and by a reader of the C3D
specification written here), TRC (read back by a reader of the TRC layout written here)
and Parquet. Further readers (OpenSim, py-c3d) are in test_markerfiles_readers.py."""

from __future__ import annotations

import struct
import sys
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocaptools.errors import MocapError
from mocaptools.markerfiles import COLUMNS, SUFFIXES, open_points_writer

try:  # the reference C3D reader; test-only
    import ezc3d
except ImportError:  # pragma: no cover
    ezc3d = None
needs_ezc3d = pytest.mark.skipif(ezc3d is None, reason="needs ezc3d, the reference C3D reader")

RATE_HZ = 262.0
PERIOD_NS = 3_816_794  # ~1 / 262 s


def tracked_rows(rng, n_frames, tracks, *, p_absent=0.2, p_filled=0.1, first_frame=0, t0_ns=10**18,
                 static_tracks=()):
    """Random tracked rows, sorted by frame then track; absent points left out; the rows
    of ``static_tracks`` flagged static. Measured rows have a ray residual (mm) and a
    camera set of up to nine cameras; filled rows have neither."""
    tracks = np.asarray(tracks)
    frame, track = np.meshgrid(first_frame + np.arange(n_frames), tracks, indexing="ij")
    keep = rng.random(frame.shape) >= p_absent
    frame, track = frame[keep], track[keep]
    n = frame.size
    filled = rng.random(n) < p_filled
    xyz = rng.uniform(-3.0, 3.0, (n, 3))
    return pd.DataFrame(
        {
            "time_ns": t0_ns + (frame - first_frame) * PERIOD_NS,
            "frame": frame,
            "x": xyz[:, 0],
            "y": xyz[:, 1],
            "z": xyz[:, 2],
            "track": track,
            "n_views": np.where(filled, 0, rng.integers(3, 7, n)),
            "residual_px": np.where(filled, np.nan, rng.uniform(0.05, 0.5, n)),
            "residual_mm": np.where(filled, np.nan, rng.uniform(0.02, 3.0, n)),
            "cameras": np.where(filled, 0, rng.integers(1, 1 << 9, n)),
            "filled": filled,
            "static": np.isin(track, static_tracks),
        }
    )


def write_chunks(path, rows, chunk_rows=97, **kw):
    """Write ``rows`` in chunks that split frames across chunk boundaries."""
    with open_points_writer(path, rate_hz=kw.pop("rate_hz", RATE_HZ), **kw) as writer:
        for start in range(0, len(rows), chunk_rows):
            writer.write(rows.iloc[start:start + chunk_rows])
    return writer


def dense(rows, first_frame, n_frames, tracks, factor=1000.0):
    """(n_frames, n_tracks, 3) coordinates times ``factor``, NaN where absent."""
    out = np.full((n_frames, len(tracks), 3), np.nan)
    fi = rows["frame"].to_numpy() - first_frame
    ti = np.searchsorted(tracks, rows["track"].to_numpy())
    out[fi, ti] = rows[["x", "y", "z"]].to_numpy() * factor
    return out


def c3d_labels(c3d) -> list[str]:
    point = c3d["parameters"]["POINT"]
    labels = list(point["LABELS"]["value"])
    i = 2
    while f"LABELS{i}" in point:
        labels += list(point[f"LABELS{i}"]["value"])
        i += 1
    return labels


def read_trc(path):
    """A small reader of the TRC layout: (header dict, marker names, frame numbers, times, coords).

    Every data row must have a Frame# and a Time and three cells per marker, none
    empty; ``NaN`` cells are a missing marker.
    """
    lines = Path(path).read_text().split("\n")
    assert lines[0].split("\t")[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    header = dict(zip(keys, values))
    names_row = lines[3].split("\t")
    assert names_row[:2] == ["Frame#", "Time"]
    names = [name for name in names_row[2::3]]
    n = len(names)
    assert lines[4].split("\t") == ["", ""] + [f"{a}{i}" for i in range(1, n + 1) for a in "XYZ"]
    assert lines[5] == ""
    body = [line.split("\t") for line in lines[6:] if line]
    assert all(len(r) == 2 + 3 * n and "" not in r for r in body)
    frames = np.array([int(r[0]) for r in body], dtype=int)
    times = np.array([float(r[1]) for r in body])
    coords = np.array([[float(v) for v in r[2:]] for r in body])
    coords = coords.reshape(len(body), n, 3)
    return header, names, frames, times, coords


def read_c3d_words(path):
    """A reader of the C3D specification's floating-point 3-D data (Intel, no analog).

    Returns ``scale`` (POINT:SCALE from the header), ``xyz`` (frames, points, 3) and
    ``word`` (frames, points): the fourth word, which must be a float holding a
    16-bit signed integer.
    """
    data = Path(path).read_bytes()
    n_points, n_analog, first, last = struct.unpack_from("<4H", data, 2)
    scale, data_start = struct.unpack_from("<fH", data, 12)
    assert n_analog == 0 and scale < 0
    n_frames = last - first + 1
    values = np.frombuffer(data, "<f4", count=n_frames * n_points * 4, offset=(data_start - 1) * 512)
    values = values.reshape(n_frames, n_points, 4)
    word = values[..., 3]
    assert (word == np.round(word)).all() and (word >= -32768).all() and (word <= 32767).all()
    return float(scale), values[..., :3], word.astype(np.int64)


def expected_word_bytes(rows, first_frame, n_frames, points, scale):
    """From the rows: each point's residual and camera bits, as the specification has
    them, with ``absent`` and ``filled`` (all shape (frames, points)).

    ``points`` are the point keys ``2 * track + static`` in file order. Residuals are
    in units of ``|scale|`` (before rounding), within 1-255 (1 when unknown); the bits
    keep the first seven cameras.
    """
    fi = rows["frame"].to_numpy() - first_frame
    keys = 2 * rows["track"].to_numpy() + rows["static"].to_numpy().astype(int)
    pi = np.searchsorted(points, keys)
    absent = np.ones((n_frames, len(points)), bool)
    filled = np.zeros_like(absent)
    residual_mm = np.full(absent.shape, np.nan)
    cameras = np.zeros(absent.shape, np.int64)
    absent[fi, pi] = False
    filled[fi, pi] = rows["filled"].to_numpy()
    residual_mm[fi, pi] = rows["residual_mm"].to_numpy()
    cameras[fi, pi] = rows["cameras"].to_numpy()
    units = residual_mm / abs(scale)
    residual_units = np.where(np.isnan(units), 1.0, np.clip(units, 1.0, 255.0))
    return residual_units, cameras & 0x7F, absent, filled


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# --------------------------------------------------------------------- CSV
def test_csv_round_trip(tmp_path, rng):
    rows = tracked_rows(rng, 60, [0, 1, 4, 7])
    path = tmp_path / "markers.csv"
    writer = write_chunks(path, rows)
    assert writer.n_rows == len(rows)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)
    back = pd.read_csv(path)
    assert list(back.columns) == list(COLUMNS)
    np.testing.assert_array_equal(back["time_ns"], rows["time_ns"])
    np.testing.assert_array_equal(back["frame"], rows["frame"])
    np.testing.assert_array_equal(back["track"], rows["track"])
    np.testing.assert_allclose(back[["x", "y", "z"]], rows[["x", "y", "z"]], atol=5.1e-7, rtol=0)
    np.testing.assert_array_equal(back["n_views"], rows["n_views"])
    np.testing.assert_allclose(back["residual_px"], rows["residual_px"], atol=5.1e-7)
    assert back["filled"].dtype == bool
    np.testing.assert_array_equal(back["filled"], rows["filled"])
    assert back["static"].dtype == bool and not back["static"].any()


def test_static_rows_are_flagged_in_csv_and_parquet_and_points_of_their_own_in_c3d_and_trc(tmp_path, rng):
    rows = tracked_rows(rng, 40, [0, 2, 5], p_filled=0.0, static_tracks=[2])
    # a track whose rows near a reflection are static, the others not
    rows.loc[(rows["track"] == 5) & (rows["frame"] >= 30), "static"] = True
    write_chunks(tmp_path / "m.csv", rows)
    back = pd.read_csv(tmp_path / "m.csv")
    np.testing.assert_array_equal(back["static"], rows["static"])
    if pytest.importorskip("pyarrow") is not None:
        write_chunks(tmp_path / "m.parquet", rows)
        np.testing.assert_array_equal(pd.read_parquet(tmp_path / "m.parquet")["static"], rows["static"])
    write_chunks(tmp_path / "m.trc", rows)
    _, names, _, _, coords = read_trc(tmp_path / "m.trc")
    assert names == ["T0000", "S0002", "T0005", "S0005"]
    keys = 2 * rows["track"].to_numpy() + rows["static"].to_numpy()
    expected = dense(rows.assign(track=keys), 0, 40, np.array([0, 5, 10, 11]), factor=1.0)
    np.testing.assert_allclose(coords, expected, atol=5.1e-7, rtol=0)
    if ezc3d is not None:
        write_chunks(tmp_path / "m.c3d", rows)
        c3d = ezc3d.c3d(str(tmp_path / "m.c3d"))
        assert c3d_labels(c3d) == names
        descriptions = list(c3d["parameters"]["POINT"]["DESCRIPTIONS"]["value"])
        assert [d.strip() for d in descriptions] == ["", "static reflection", "", "static reflection"]
        points = np.moveaxis(c3d["data"]["points"][:3], [0, 1, 2], [2, 1, 0])    # (frames, points, 3)
        np.testing.assert_allclose(points, 1000.0 * expected, atol=1e-3, rtol=0)


def test_csv_sorts_within_chunk_and_defaults_filled(tmp_path, rng):
    rows = tracked_rows(rng, 10, [0, 1, 2]).drop(columns=["filled", "n_views", "residual_px"])
    path = tmp_path / "markers.csv"
    with open_points_writer(path, rate_hz=RATE_HZ) as writer:
        writer.write(rows.iloc[::-1])  # any order inside a chunk
    back = pd.read_csv(path)
    np.testing.assert_array_equal(back["frame"], rows["frame"])
    np.testing.assert_array_equal(back["track"], rows["track"])
    assert not back["filled"].any()
    assert (back["n_views"] == 0).all() and back["residual_px"].isna().all()


def test_csv_is_written_as_chunks_come(tmp_path, rng):
    rows = tracked_rows(rng, 400, np.arange(10))
    path = tmp_path / "markers.csv"
    with open_points_writer(path, rate_hz=RATE_HZ) as writer:
        writer.write(rows.iloc[: len(rows) // 2])
        [temporary] = [p for p in tmp_path.iterdir() if p.name.startswith(".markers.csv")]
        assert temporary.stat().st_size > 50_000  # on disk before the end
        assert not path.exists()
        writer.write(rows.iloc[len(rows) // 2:])
    assert len(pd.read_csv(path)) == len(rows)


# ----------------------------------------------------------------- Parquet
def test_parquet_round_trip(tmp_path, rng):
    pq = pytest.importorskip("pyarrow.parquet")
    rows = tracked_rows(rng, 50, [3, 5, 9])
    path = tmp_path / "markers.parquet"
    write_chunks(path, rows, chunk_rows=40)
    back = pd.read_parquet(path)
    assert list(back.columns) == list(COLUMNS)
    expected = rows[list(COLUMNS)].reset_index(drop=True)
    pd.testing.assert_frame_equal(back, expected, check_dtype=False)
    assert back["filled"].dtype == bool
    assert pq.ParquetFile(path).num_row_groups == -(-len(rows) // 40)


def test_parquet_without_pyarrow(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(MocapError, match="install.*pyarrow"):
        open_points_writer(tmp_path / "markers.parquet", rate_hz=RATE_HZ)
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------- C3D
@needs_ezc3d
def test_c3d_read_by_ezc3d(tmp_path, rng):
    tracks = np.array([0, 2, 3, 11])
    rows = tracked_rows(rng, 120, tracks, first_frame=0)
    path = tmp_path / "markers.c3d"
    write_chunks(path, rows)

    c3d = ezc3d.c3d(str(path))
    points = c3d["data"]["points"]  # (4, n_points, n_frames)
    assert points.shape == (4, 4, 120)
    assert c3d["header"]["points"]["first_frame"] == 0
    assert c3d["header"]["points"]["last_frame"] == 119
    assert c3d_labels(c3d) == ["T0000", "T0002", "T0003", "T0011"]
    assert c3d["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(RATE_HZ)
    assert c3d["header"]["points"]["frame_rate"] == pytest.approx(RATE_HZ)
    assert list(c3d["parameters"]["POINT"]["UNITS"]["value"]) == ["mm"]
    assert c3d["parameters"]["POINT"]["SCALE"]["value"][0] < 0  # floating point

    expected = dense(rows, 0, 120, tracks)  # mm
    got = points[:3].transpose(2, 1, 0)  # (frames, points, 3)
    absent = np.isnan(expected[..., 0])
    assert absent.any()
    np.testing.assert_array_equal(np.isnan(got[..., 0]), absent)
    np.testing.assert_allclose(got[~absent], expected[~absent], rtol=1e-6, atol=1e-3)

    # ezc3d reads absent points as absent (-1) and filled ones as not measured (0),
    # but the two bytes of a measured point's word the other way round from the C3D
    # specification: its residual is our camera byte times |POINT:SCALE| and its
    # camera mask the low seven bits of our residual byte.
    scale = c3d["parameters"]["POINT"]["SCALE"]["value"][0]
    units, camera_bits, absent_too, filled = expected_word_bytes(rows, 0, 120, 2 * tracks, scale)
    np.testing.assert_array_equal(absent_too, absent)
    residual_byte = np.rint(units)   # a tie could round either way; these rows have none
    residuals = c3d["data"]["meta_points"]["residuals"][0].T  # (frames, points)
    masks = c3d["data"]["meta_points"]["camera_masks"].transpose(2, 1, 0)  # (frames, points, 7)
    measured = ~absent & ~filled
    assert (residuals[absent] < 0).all()
    assert (residuals[filled] == 0).all() and not masks[filled].any()
    bits = (residual_byte[..., None].astype(int) >> np.arange(7)) & 1
    np.testing.assert_allclose(residuals[measured], camera_bits[measured] * abs(scale), rtol=1e-6)
    np.testing.assert_array_equal(masks[measured], bits[measured].astype(bool))


def test_c3d_file_structure(tmp_path, rng):
    rows = tracked_rows(rng, 30, [0, 1, 2])
    path = tmp_path / "markers.c3d"
    write_chunks(path, rows)
    data = path.read_bytes()
    assert len(data) % 512 == 0
    parameter_block, key = data[0], data[1]
    assert (parameter_block, key) == (2, 0x50)
    n_points, _, first, last = struct.unpack_from("<4H", data, 2)
    assert (n_points, first, last) == (3, 1, 30)
    scale, data_start = struct.unpack_from("<fH", data, 12)
    assert scale < 0
    section = data[512:]
    assert section[1] == 0x50 and section[3] == 84  # Intel
    n_blocks = section[2]
    assert data_start == 2 + n_blocks
    assert len(data) == (data_start - 1) * 512 + -(-(30 * 3 * 16) // 512) * 512
    # Groups have negative ids; the POINT group comes first.
    name_len, group_id = struct.unpack_from("<bb", section, 4)
    assert group_id < 0 and section[6:6 + name_len] == b"POINT"


def test_c3d_fourth_word_follows_the_specification(tmp_path, rng):
    """Residual (mm / |POINT:SCALE|) in the low byte, cameras in bits 0-6 of the high
    byte; 0 for a filled point, -1 for an absent one."""
    tracks = np.array([1, 4, 6])
    rows = tracked_rows(rng, 90, tracks, first_frame=3, p_absent=0.3, p_filled=0.15)
    path = tmp_path / "word.c3d"
    write_chunks(path, rows)
    scale, xyz, word = read_c3d_words(path)
    units, camera_bits, absent, filled = expected_word_bytes(rows, 3, 90, 2 * tracks, scale)
    measured = ~absent & ~filled
    assert absent.any() and filled.any() and measured.any()
    assert (word[absent] == -1).all() and (word[filled] == 0).all()
    assert (word[measured] > 0).all()
    residual, cameras = word & 0xFF, word >> 8
    np.testing.assert_array_equal(cameras[measured], camera_bits[measured])
    assert np.abs(residual[measured] - units[measured]).max() <= 0.5 + 1e-6
    assert (residual[measured] >= 1).all()
    # the residual, read back as the specification says, in mm
    truth_mm = rows.loc[~rows["filled"], "residual_mm"].to_numpy()
    assert np.abs(np.sort(residual[measured] * abs(scale)) - np.sort(truth_mm)).max() <= abs(scale)
    # the coordinates are untouched
    expected = dense(rows, 3, 90, tracks)
    np.testing.assert_allclose(xyz[~absent], expected[~absent], rtol=1e-6, atol=1e-3)


def test_c3d_camera_bits_keep_the_first_seven_cameras(tmp_path):
    cameras = [0b1, 0b1000_0000, 0b1_1100_0001, 0b111_1111, 1 << 40, 0]
    rows = pd.DataFrame({"time_ns": np.arange(6) * PERIOD_NS, "frame": np.arange(6), "track": 0,
                         "x": 1.0, "y": 2.0, "z": 0.5, "residual_mm": 0.5, "cameras": cameras})
    path = tmp_path / "cams.c3d"
    write_chunks(path, rows)
    _, _, word = read_c3d_words(path)
    np.testing.assert_array_equal(word[:, 0] >> 8, [0b1, 0, 0b100_0001, 0b111_1111, 0, 0])
    # a point seen by later cameras only is still measured: its residual is not 0
    assert (word[:, 0] & 0xFF >= 1).all()


def test_c3d_residuals_outside_the_byte(tmp_path):
    """Tiny residuals keep 1 unit (0 would say 'not measured'), large ones 255, unknown 1."""
    residual_mm = [1e-6, 0.0, 1e6, np.nan, 2.0]
    rows = pd.DataFrame({"time_ns": np.arange(5) * PERIOD_NS, "frame": np.arange(5), "track": 0,
                         "x": 3.2, "y": -1.0, "z": 0.1, "residual_mm": residual_mm, "cameras": 3})
    path = tmp_path / "res.c3d"
    write_chunks(path, rows)
    scale, _, word = read_c3d_words(path)
    assert scale == pytest.approx(-3200.0 / 32000.0, rel=1e-6)   # the largest coordinate / 32000
    np.testing.assert_array_equal(word[:, 0] & 0xFF, [1, 1, 255, 1, 20])
    assert (word[:, 0] >> 8 == 3).all()


@needs_ezc3d
def test_c3d_frames_without_points_exist(tmp_path, rng):
    tracks = np.array([1, 5])
    rows = tracked_rows(rng, 40, tracks, p_absent=0.0, first_frame=7)
    rows = rows[(rows["frame"] < 17) | (rows["frame"] >= 30)]  # frames 17..29: no point at all
    path = tmp_path / "gap.c3d"
    write_chunks(path, rows)
    c3d = ezc3d.c3d(str(path))
    points = c3d["data"]["points"]
    assert points.shape[2] == 40  # frames 7..46, the empty ones included
    assert c3d["header"]["points"]["first_frame"] == 7
    assert np.isnan(points[:3, :, 10:23]).all()
    assert not np.isnan(points[:3, :, :10]).any() and not np.isnan(points[:3, :, 23:]).any()


@needs_ezc3d
def test_c3d_more_than_255_tracks(tmp_path, rng):
    tracks = np.arange(600) * 2
    rows = tracked_rows(rng, 5, tracks)
    path = tmp_path / "many.c3d"
    write_chunks(path, rows, chunk_rows=700)
    c3d = ezc3d.c3d(str(path))
    point = c3d["parameters"]["POINT"]
    assert "LABELS2" in point and "LABELS3" in point and "DESCRIPTIONS3" in point
    assert c3d_labels(c3d) == [f"T{t:04d}" for t in tracks]
    assert c3d["data"]["points"].shape == (4, 600, 5)
    got = c3d["data"]["points"][:3].transpose(2, 1, 0)
    expected = dense(rows, 0, 5, tracks)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-3)


@needs_ezc3d
def test_c3d_more_than_65535_frames(tmp_path, rng):
    """Frame counts past C3D's 16-bit header fields (TRIAL / LONG_FRAMES)."""
    n_frames = 70_000
    rows = tracked_rows(rng, n_frames, [0, 1], p_absent=0.3, p_filled=0.0)
    path = tmp_path / "long.c3d"
    write_chunks(path, rows, chunk_rows=25_000)
    c3d = ezc3d.c3d(str(path))
    points = c3d["data"]["points"]
    assert points.shape == (4, 2, n_frames)
    expected = dense(rows, 0, n_frames, np.array([0, 1]))
    got = points[:3].transpose(2, 1, 0)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got[-100:], expected[-100:], rtol=1e-6, atol=1e-3)


def test_c3d_rejects_two_rows_of_one_track_in_a_frame(tmp_path, rng):
    rows = tracked_rows(rng, 4, [0, 1], p_absent=0.0)
    path = tmp_path / "dup.c3d"
    with pytest.raises(MocapError, match="track 1 twice in frame 3"):
        with open_points_writer(path, rate_hz=RATE_HZ) as writer:
            writer.write(rows)
            writer.write(rows.iloc[-1:])  # frame 3 again, across chunks
    assert leftovers(tmp_path) == []


@needs_ezc3d
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n_frames=st.integers(1, 40),
    tracks=st.lists(st.integers(0, 3000), min_size=1, max_size=8, unique=True),
    p_absent=st.sampled_from([0.0, 0.3, 0.9]),
    chunk_rows=st.integers(1, 50),
    first_frame=st.integers(0, 70_000),
    seed=st.integers(0, 2**32 - 1),
)
def test_c3d_round_trip_property(n_frames, tracks, p_absent, chunk_rows, first_frame, seed):
    rng = np.random.default_rng(seed)
    tracks = np.sort(tracks)
    rows = tracked_rows(rng, n_frames, tracks, p_absent=p_absent, first_frame=first_frame)
    if rows.empty:
        return
    first, last = rows["frame"].min(), rows["frame"].max()
    used = np.unique(rows["track"])
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "p.c3d"
        write_chunks(path, rows, chunk_rows=chunk_rows)
        c3d = ezc3d.c3d(str(path))
    assert c3d_labels(c3d) == [f"T{t:04d}" for t in used]
    got = c3d["data"]["points"][:3].transpose(2, 1, 0)
    expected = dense(rows, first, last - first + 1, used)
    assert got.shape == expected.shape
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-3)


# --------------------------------------------------------------------- TRC
@pytest.mark.parametrize("units, factor", [("mm", 1000.0), ("m", 1.0)])
def test_trc_round_trip(tmp_path, rng, units, factor):
    tracks = np.array([0, 3, 12])
    rows = tracked_rows(rng, 80, tracks, first_frame=5)
    rows = rows[(rows["frame"] < 40) | (rows["frame"] > 44)]  # frames without any point
    path = tmp_path / "markers.trc"
    write_chunks(path, rows, units=units)
    header, names, frames, times, coords = read_trc(path)
    assert header["NumFrames"] == "80" and header["NumMarkers"] == "3"
    assert header["Units"] == units
    assert float(header["DataRate"]) == pytest.approx(RATE_HZ)
    assert names == ["T0000", "T0003", "T0012"]
    np.testing.assert_array_equal(frames, np.arange(1, 81))
    np.testing.assert_allclose(times, np.arange(80) * PERIOD_NS * 1e-9, atol=1e-6)
    expected = dense(rows, 5, 80, tracks, factor=factor)
    np.testing.assert_array_equal(np.isnan(coords), np.isnan(expected))
    np.testing.assert_allclose(coords, expected, atol=1e-3 * factor / 1000.0 + 1e-9)
    assert np.isnan(coords[35:40]).all()


def test_trc_uses_stamps_for_time(tmp_path):
    stamps = np.array([0, 4_000_000, 7_000_000, 12_000_000])  # uneven
    rows = pd.DataFrame({"time_ns": stamps + 5, "frame": [0, 1, 2, 4], "track": 0,
                         "x": 1.0, "y": 2.0, "z": 3.0})
    path = tmp_path / "t.trc"
    write_chunks(path, rows)
    _, _, frames, times, coords = read_trc(path)
    np.testing.assert_array_equal(frames, [1, 2, 3, 4, 5])
    np.testing.assert_allclose(times, [0.0, 0.004, 0.007, 0.0095, 0.012])  # frame 3 interpolated
    assert np.isnan(coords[3]).all()


def test_trc_missing_markers_are_nan_cells(tmp_path):
    """Every row has all its cells, the last marker's too: OpenSim drops empty trailing cells."""
    rows = pd.DataFrame({"time_ns": [0, 0, PERIOD_NS, 2 * PERIOD_NS], "frame": [0, 0, 1, 2],
                         "track": [0, 1, 0, 1], "x": [1.0, 2.0, 3.0, 4.0], "y": 0.5, "z": 1.5})
    path = tmp_path / "gaps.trc"
    write_chunks(path, rows)
    lines = path.read_text().split("\n")
    assert lines[6].split("\t")[2:] == ["1.000000", "0.500000", "1.500000", "2.000000", "0.500000", "1.500000"]
    assert lines[7].split("\t")[2:] == ["3.000000", "0.500000", "1.500000", "NaN", "NaN", "NaN"]
    assert lines[8].split("\t")[2:] == ["NaN", "NaN", "NaN", "4.000000", "0.500000", "1.500000"]
    assert lines[9:] == [""]


@pytest.mark.parametrize("units, factor", [("m", 1.0), ("mm", 1000.0)])
def test_trc_header_units_match_the_data(tmp_path, units, factor):
    rows = pd.DataFrame({"time_ns": [0], "frame": [0], "track": [0], "x": [1.234567], "y": [-0.5], "z": [2.0]})
    path = tmp_path / "u.trc"
    write_chunks(path, rows, units=units)
    header, _, _, _, coords = read_trc(path)
    assert header["Units"] == units
    np.testing.assert_allclose(coords[0, 0], np.array([1.234567, -0.5, 2.0]) * factor, rtol=0, atol=1e-9)


def test_trc_is_in_metres_by_default(tmp_path):
    rows = pd.DataFrame({"time_ns": [0], "frame": [0], "track": [0], "x": [1.5], "y": [0.25], "z": [2.0]})
    write_chunks(tmp_path / "d.trc", rows)
    header, _, _, _, coords = read_trc(tmp_path / "d.trc")
    assert header["Units"] == "m"
    np.testing.assert_array_equal(coords[0, 0], [1.5, 0.25, 2.0])


# ---------------------------------------------------------------- up axis
def test_trc_up_y_writes_x_z_minus_y(tmp_path, rng):
    tracks = np.array([0, 3, 8])
    rows = tracked_rows(rng, 50, tracks)
    write_chunks(tmp_path / "z.trc", rows)
    write_chunks(tmp_path / "y.trc", rows, up="y")
    header_z, names_z, _, _, world = read_trc(tmp_path / "z.trc")
    header_y, names_y, _, _, y_up = read_trc(tmp_path / "y.trc")
    assert header_y == header_z and names_y == names_z
    truth = dense(rows, 0, 50, tracks, factor=1.0)
    mapped = np.stack([truth[..., 0], truth[..., 2], -truth[..., 1]], axis=-1)
    np.testing.assert_array_equal(np.isnan(y_up), np.isnan(mapped))
    np.testing.assert_allclose(y_up, mapped, rtol=0, atol=5.1e-7)
    # the same digits: x as x, z as the second coordinate, y negated as the third
    np.testing.assert_array_equal(y_up, np.stack([world[..., 0], world[..., 2], -world[..., 1]], axis=-1))


@needs_ezc3d
def test_c3d_up_y_writes_x_z_minus_y(tmp_path, rng):
    tracks = np.array([2, 5])
    rows = tracked_rows(rng, 40, tracks)
    write_chunks(tmp_path / "z.c3d", rows)
    write_chunks(tmp_path / "y.c3d", rows, up="y")
    truth_mm = dense(rows, 0, 40, tracks)
    mapped = np.stack([truth_mm[..., 0], truth_mm[..., 2], -truth_mm[..., 1]], axis=-1)
    c3d = ezc3d.c3d(str(tmp_path / "y.c3d"))
    got = c3d["data"]["points"][:3].transpose(2, 1, 0)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(mapped))
    present = ~np.isnan(mapped)
    np.testing.assert_array_equal(got[present], mapped[present].astype(np.float32))  # exactly
    point = c3d["parameters"]["POINT"]
    assert [point["X_SCREEN"]["value"][0], point["Y_SCREEN"]["value"][0]] == ["+X", "+Y"]
    point_z = ezc3d.c3d(str(tmp_path / "z.c3d"))["parameters"]["POINT"]
    assert [point_z["X_SCREEN"]["value"][0], point_z["Y_SCREEN"]["value"][0]] == ["+X", "+Z"]
    # the fourth words do not depend on the up axis
    assert (read_c3d_words(tmp_path / "y.c3d")[2] == read_c3d_words(tmp_path / "z.c3d")[2]).all()


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_csv_and_parquet_stay_in_the_world_frame(tmp_path, rng, suffix):
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    rows = tracked_rows(rng, 20, [0, 1])
    write_chunks(tmp_path / f"z{suffix}", rows)
    write_chunks(tmp_path / f"y{suffix}", rows, up="y")
    assert (tmp_path / f"y{suffix}").read_bytes() == (tmp_path / f"z{suffix}").read_bytes()


@pytest.mark.parametrize("up", ["x", "Y", "-y", "", None, 1])
@pytest.mark.parametrize("suffix", SUFFIXES)
def test_bad_up_axis(tmp_path, suffix, up):
    with pytest.raises(MocapError, match=r"up axis `up` to be 'z' .* or 'y' .*got"):
        open_points_writer(tmp_path / f"a{suffix}", rate_hz=RATE_HZ, up=up)
    assert leftovers(tmp_path) == []


# ------------------------------------------------------ shared behaviour
@pytest.mark.parametrize("suffix", SUFFIXES)
def test_empty_output(tmp_path, suffix):
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    path = tmp_path / f"empty{suffix}"
    with open_points_writer(path, rate_hz=RATE_HZ) as writer:
        writer.write(pd.DataFrame(columns=["time_ns", "frame", "track", "x", "y", "z"]))
    assert path.exists() and leftovers(tmp_path) == [path.name]
    if suffix == ".c3d" and ezc3d is not None:
        c3d = ezc3d.c3d(str(path))
        assert c3d["data"]["points"].shape[1] == 0
    elif suffix == ".trc":
        header, names, frames, _, _ = read_trc(path)
        assert header["NumFrames"] == "0" and names == [] and len(frames) == 0
    elif suffix == ".csv":
        assert pd.read_csv(path).empty


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_exception_leaves_nothing(tmp_path, rng, suffix):
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    rows = tracked_rows(rng, 20, [0, 1])
    path = tmp_path / f"markers{suffix}"
    with pytest.raises(RuntimeError, match="boom"):
        with open_points_writer(path, rate_hz=RATE_HZ) as writer:
            writer.write(rows)
            raise RuntimeError("boom")
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_failed_write_keeps_existing_file(tmp_path, rng, suffix):
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    path = tmp_path / f"markers{suffix}"
    path.write_bytes(b"old content")
    rows = tracked_rows(rng, 20, [0, 1])
    with pytest.raises(MocapError, match="frame order"):
        with open_points_writer(path, rate_hz=RATE_HZ) as writer:
            writer.write(rows.iloc[len(rows) // 2:])
            writer.write(rows.iloc[: len(rows) // 4])
    assert path.read_bytes() == b"old content"
    assert leftovers(tmp_path) == [path.name]


def test_unknown_extension(tmp_path):
    with pytest.raises(MocapError, match=r"'\.xyz'.*\.c3d, \.csv, \.parquet, \.trc"):
        open_points_writer(tmp_path / "markers.xyz", rate_hz=RATE_HZ)
    with pytest.raises(MocapError, match="no extension"):
        open_points_writer(tmp_path / "markers", rate_hz=RATE_HZ)
    assert leftovers(tmp_path) == []


@needs_ezc3d
def test_extension_case_insensitive(tmp_path, rng):
    path = tmp_path / "MARKERS.C3D"
    write_chunks(path, tracked_rows(rng, 5, [0]))
    assert ezc3d.c3d(str(path))["data"]["points"].shape == (4, 1, 5)


def test_bad_arguments(tmp_path, rng):
    with pytest.raises(MocapError, match="rate_hz"):
        open_points_writer(tmp_path / "a.c3d", rate_hz=0)
    with pytest.raises(MocapError, match="rate_hz"):
        open_points_writer(tmp_path / "a.trc", rate_hz=float("nan"))
    with pytest.raises(MocapError, match="rate_hz"):
        open_points_writer(tmp_path / "a.csv", rate_hz=-1)
    open_points_writer(tmp_path / "a.csv", rate_hz=0).abort()  # CSV does not record it
    with pytest.raises(MocapError, match="units"):
        open_points_writer(tmp_path / "a.trc", rate_hz=RATE_HZ, units="cm")
    with pytest.raises(MocapError, match="cannot write"):
        open_points_writer(tmp_path / "missing" / "a.csv", rate_hz=RATE_HZ)
    with pytest.raises(MocapError, match=r"missing \['track'\]"):
        with open_points_writer(tmp_path / "a.csv", rate_hz=RATE_HZ) as writer:
            writer.write(tracked_rows(rng, 3, [0]).drop(columns=["track"]))
    with pytest.raises(MocapError, match="finite x, y, z"):
        with open_points_writer(tmp_path / "a.c3d", rate_hz=RATE_HZ) as writer:
            writer.write(tracked_rows(rng, 3, [0], p_absent=0.0).assign(x=np.nan))
    assert leftovers(tmp_path) == []
    writer = open_points_writer(tmp_path / "a.csv", rate_hz=RATE_HZ)
    writer.close()
    writer.close()  # a second close does nothing
    with pytest.raises(MocapError, match="closed"):
        writer.write(tracked_rows(rng, 3, [0]))


@needs_ezc3d
def test_linked_tracks_to_c3d(tmp_path, rng):
    """The tracker's output goes straight into a writer."""
    from mocaptools.tracking import link_tracks

    n_frames, offsets = 200, np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.3, 1.2]])
    t = np.arange(n_frames) / RATE_HZ
    truth = offsets[None] + np.stack([np.sin(t), np.cos(t), 0 * t], -1)[:, None] * 0.5
    frame, marker = np.nonzero(rng.random((n_frames, 3)) > 0.05)
    xyz = truth[frame, marker]
    table = pd.DataFrame({"time_ns": frame * PERIOD_NS, "frame": frame, "x": xyz[:, 0],
                          "y": xyz[:, 1], "z": xyz[:, 2], "n_views": 3, "residual_px": 0.2})
    linked = link_tracks(table, fill_gaps=3)
    path = tmp_path / "walk.c3d"
    with open_points_writer(path, rate_hz=RATE_HZ) as writer:
        writer.write(linked)
    c3d = ezc3d.c3d(str(path))
    assert c3d["data"]["points"].shape[2] == n_frames
    assert c3d_labels(c3d) == [f"T{t:04d}" for t in np.unique(linked["track"])]


# -------------------------------------------------------------- streaming
@pytest.mark.parametrize("suffix", SUFFIXES)
def test_streaming_memory_is_bounded(tmp_path, suffix):
    """50,000 frames x 30 points (~110 MB as float64 columns) through a small peak."""
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    n_frames, n_tracks, frames_per_chunk = 50_000, 30, 2_000
    data_bytes = n_frames * n_tracks * 9 * 8
    rng = np.random.default_rng(5)
    chunk = tracked_rows(rng, frames_per_chunk, np.arange(n_tracks), p_absent=0.05)
    path = tmp_path / f"big{suffix}"
    tracemalloc.start()
    try:
        with open_points_writer(path, rate_hz=RATE_HZ) as writer:
            for i in range(n_frames // frames_per_chunk):
                shift = i * frames_per_chunk
                writer.write(chunk.assign(frame=chunk["frame"] + shift,
                                          time_ns=chunk["time_ns"] + shift * PERIOD_NS))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert writer.n_rows == len(chunk) * (n_frames // frames_per_chunk)
    assert peak < data_bytes / 8, f"peak {peak / 1e6:.1f} MB for {data_bytes / 1e6:.0f} MB of data"
    if suffix == ".c3d" and ezc3d is not None:
        c3d = ezc3d.c3d(str(path))
        assert c3d["data"]["points"].shape == (4, n_tracks, n_frames)
        last = chunk[chunk["frame"] == frames_per_chunk - 1]
        got = c3d["data"]["points"][:3, last["track"].to_numpy(), -1].T
        expected = last[["x", "y", "z"]].to_numpy() * 1000
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-3)
