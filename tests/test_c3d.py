"""The C3D format module: header words, the parameter section read back by a parser of
the specification written here, the fourth word and the point records."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from mocaptools import c3d


def layout(n_points=3, n_frames=30, first_frame=1, up="z", scale=-0.1, rate_hz=262.0):
    labels = [f"T{i:04d}" for i in range(n_points)]
    descriptions = ["static reflection" if i % 2 else "" for i in range(n_points)]
    return c3d.C3dLayout(labels, descriptions, n_frames, first_frame, rate_hz, scale, up)


def read_parameters(section: bytes) -> dict[tuple[str, str], object]:
    """The parameters of a section, ``(group, name) -> value``, as the specification lays them out."""
    assert section[1] == 0x50 and section[3] == 84          # key, Intel
    groups, params, pos = {}, [], 4
    while True:
        name_len, gid = struct.unpack_from("<bb", section, pos)
        name = section[pos + 2:pos + 2 + abs(name_len)].decode()
        (offset,) = struct.unpack_from("<h", section, pos + 2 + abs(name_len))
        body = pos + 4 + abs(name_len)
        if gid < 0:
            groups[-gid] = name
        else:
            kind, n_dims = struct.unpack_from("<bB", section, body)
            dims = list(section[body + 2:body + 2 + n_dims])
            data = body + 2 + n_dims
            count = int(np.prod(dims)) if dims else 1
            if kind == -1:
                raw = section[data:data + count].decode()
                width = dims[0] if dims else 0
                value = raw if len(dims) == 1 else [raw[i:i + width].rstrip() for i in range(0, len(raw), width or 1)]
                if len(dims) == 2 and dims[1] == 0:
                    value = []
            else:
                fmt = {2: "h", 4: "f"}[kind]
                if name in ("FRAMES", "ACTUAL_START_FIELD", "ACTUAL_END_FIELD"):
                    fmt = "H"
                value = list(struct.unpack_from(f"<{count}{fmt}", section, data)) if count else []
                value = value[0] if not dims else value
            params.append((gid, name, value))
        if offset == 0:
            break
        pos += 2 + abs(name_len) + offset
    return {(groups[gid], name): value for gid, name, value in params}


def test_header_words():
    lay = layout(n_points=5, n_frames=70000, first_frame=3)
    block = c3d.header(lay, 7)
    assert len(block) == 512 and block[:2] == bytes([2, 0x50])
    n_points, n_analog, first, last, gap = struct.unpack_from("<5H", block, 2)
    assert (n_points, n_analog, first, last, gap) == (5, 0, 3, 0xFFFF, 0)   # 16-bit words saturate
    scale, data_start, analog, rate = struct.unpack_from("<fHHf", block, 12)
    assert scale == pytest.approx(-0.1) and data_start == 7 and analog == 0 and rate == 262.0
    assert struct.unpack_from("<H", block, 2 * 149)[0] == 12345


def test_header_of_a_file_without_frames():
    block = c3d.header(layout(n_points=0, n_frames=0), 3)
    assert struct.unpack_from("<4H", block, 2) == (0, 0, 1, 0)


@pytest.mark.parametrize("up, y_screen", [("z", "+Z"), ("y", "+Y")])
def test_parameter_section_read_back(up, y_screen):
    lay = layout(n_points=4, n_frames=70000, first_frame=65540, up=up)
    start = c3d.data_start(lay)
    section = c3d.parameter_section(lay, start)
    assert len(section) % 512 == 0 and start == 2 + len(section) // 512 == 2 + section[2]
    p = read_parameters(section)
    assert p["POINT", "USED"] == 4 and p["POINT", "DATA_START"] == start
    assert p["POINT", "FRAMES"] == 0xFFFF and p["POINT", "LONG_FRAMES"] == 70000.0
    assert p["POINT", "LABELS"] == ["T0000", "T0001", "T0002", "T0003"]
    assert p["POINT", "DESCRIPTIONS"] == ["", "static reflection", "", "static reflection"]
    assert p["POINT", "UNITS"] == "mm" and p["POINT", "X_SCREEN"] == "+X" and p["POINT", "Y_SCREEN"] == y_screen
    low, high = p["TRIAL", "ACTUAL_START_FIELD"]
    assert low + (high << 16) == 65540
    low, high = p["TRIAL", "ACTUAL_END_FIELD"]
    assert low + (high << 16) == 65540 + 70000 - 1
    assert p["ANALOG", "USED"] == 0 and p["MANUFACTURER", "SOFTWARE"] == "mocaptools"


def test_labels_past_255_go_on_in_labels2():
    p = read_parameters(c3d.parameter_section(layout(n_points=600), 0))
    labels = p["POINT", "LABELS"] + p["POINT", "LABELS2"] + p["POINT", "LABELS3"]
    assert len(p["POINT", "LABELS"]) == 255 and labels == [f"T{i:04d}" for i in range(600)]
    assert len(p["POINT", "DESCRIPTIONS3"]) == 90


def test_fourth_word():
    present = np.array([False, True, True, True, True, True])
    filled = np.array([False, True, False, False, False, False])
    residual_mm = np.array([0.3, 0.3, 0.25, np.nan, 1e-9, 1e3])
    cameras = np.array([5, 5, 0b1000001, 3, 0, 0x7F], np.uint8)
    word = c3d.fourth_word(present, filled, residual_mm, cameras, 0.1)
    assert word.dtype == np.float32
    np.testing.assert_array_equal(word, [-1, 0, 0b1000001 * 256 + 2, 3 * 256 + 1, 1, 0x7F * 256 + 255])


def test_point_data():
    points_mm = np.arange(2 * 3 * 3, dtype=float).reshape(2, 3, 3)
    word = np.array([[-1, 0, 257], [1, 2, 3]], np.float32)
    data = np.frombuffer(c3d.point_data(points_mm, word), "<f4").reshape(2, 3, 4)
    np.testing.assert_array_equal(data[..., :3], points_mm)
    np.testing.assert_array_equal(data[..., 3], word)
