"""The figures: each written whole as PNG, PDF or SVG, with its axes and its numbers; bad paths refused."""

from __future__ import annotations

import math
import re
from pathlib import Path

import matplotlib.figure
import matplotlib.image
import matplotlib.pyplot as plt
import numpy as np
import pytest

from mocaptools.calibration import CameraFit
from mocaptools.coverage import PAPER_RATIO
from mocaptools.errors import MocapError, OutputError
from mocaptools.plots import calibration_report, check_figure_path, coverage_figure, motors_figure
from mocaptools.recording import JointSeries

def svg_axes(path: Path) -> list[str]:
    """The ids of the axes drawn in an SVG figure (hidden axes are not drawn)."""
    return re.findall(r'<g id="(axes_\d+)"', path.read_text())


def svg_texts(path: Path) -> list[str]:
    """Every text of an SVG figure (matplotlib puts each one in a comment beside its glyphs)."""
    return re.findall(r"<!-- (.*?) -->", path.read_text())


def png_pixels(path: Path) -> np.ndarray:
    """The RGB pixels of a PNG as integers 0-255, shape (h, w, 3)."""
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    return np.rint(image[..., :3] * 255).astype(int)


def bluish(pixels: np.ndarray) -> int:
    """How many pixels are of the blue of the figures (drawn over white with some transparency)."""
    r, g, b = np.moveaxis(pixels, -1, 0)
    return int(((b - r > 40) & (b > g)).sum())


def reddish(pixels: np.ndarray) -> int:
    """How many pixels are of the vermillion of the figures."""
    r, g, b = np.moveaxis(pixels, -1, 0)
    return int(((r - b > 40) & (r > g)).sum())


def assert_whole_pdf(path: Path) -> None:
    data = path.read_bytes()
    assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF") and len(data) > 1000


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture(autouse=True)
def no_figure_left_open():
    """Every figure function closes its figure, drawn or failed."""
    plt.close("all")
    yield
    assert plt.get_fignums() == []


# ----------------------------------------------------------------------------- inputs


@pytest.fixture
def fits(studio, rng):
    """Two cameras' fits: 200 and 50 residuals of known size, readings over the stage's range."""
    out = {}
    for cam_id, n, rms in (("cam1", 200, 0.12), ("cam2", 50, 0.3)):
        residuals = rng.normal(0, rms / math.sqrt(2), (n, 2))
        out[cam_id] = CameraFit(camera=studio.true_rig[cam_id], n_frames=n, n_observations=n, n_rejected=0,
                                rms_px=float(np.sqrt(np.mean(np.sum(residuals**2, axis=1)))), rms_mm=0.5, std={},
                                warnings=[], residuals_px=residuals, pan_rad=rng.uniform(-1.5, 1.5, n),
                                tilt_rad=rng.uniform(-0.7, 0.7, n), method="ours" if cam_id == "cam1" else "paper")
    return out


def circle(center, radius_m, n_points):
    return {"center": list(center), "radius_m": radius_m, "area_m2": math.pi * radius_m**2, "n_points": n_points}


@pytest.fixture
def floor():
    """Fixed points within 1 m of the middle, tracked ones within 2 m, six cameras around: its report."""
    rng = np.random.default_rng(3)
    angle, radius = rng.uniform(0, 2 * math.pi, 3000), np.sqrt(rng.uniform(0, 1, 3000))
    disk = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    fixed_xy, tracked_xy = disk[:1000], 2 * disk[1000:]
    around = np.linspace(0, 2 * math.pi, 6, endpoint=False)
    cameras_xy = 4.5 * np.column_stack([np.cos(around), np.sin(around)])
    report = {"fixed": circle((0, 0), 1.0, 1000), "tracked": circle((0, 0), 2.0, 2000), "ratio": 4.0}
    return fixed_xy, tracked_xy, report, cameras_xy


def series(t_s, position_rad):
    return JointSeries(np.asarray(np.asarray(t_s) * 1e9 + 5e9, np.int64), np.asarray(position_rad, float), "/js")


@pytest.fixture
def joints():
    """Two cameras' pan and tilt, commanded and measured (0.02 rad behind) over 2 s."""
    t = np.linspace(0, 2, 201)
    commands = {f"{cam}_{kind}": series(t, amplitude * np.sin(t))
                for cam in ("cam1", "cam2") for kind, amplitude in (("pan", 1.0), ("tilt", 0.4))}
    states = {name: series(t, c.position - 0.02) for name, c in commands.items()}
    return states, commands


# ----------------------------------------------------------------------------- calibration report


def test_calibration_report_has_three_axes_per_camera_and_says_each_fit(fits, tmp_path):
    path = tmp_path / "residuals.svg"
    calibration_report(fits, path)
    assert svg_axes(path) == [f"axes_{i}" for i in range(1, 7)]
    texts = svg_texts(path)
    for cam_id, fit in fits.items():
        assert f"{cam_id} ({fit.method}): rms {fit.rms_px:.3f} px, {fit.n_observations} obs" in texts
    assert texts.count("pan (deg)") == 2 and texts.count("tilt (deg)") == 2 and texts.count("du (px)") == 2


def test_calibration_report_png_shows_the_residuals(fits, tmp_path):
    path = tmp_path / "residuals.png"
    calibration_report(fits, path)
    pixels = png_pixels(path)
    assert bluish(pixels) > 100 and reddish(pixels) > 500     # the scatter, and the sizes against the angles
    assert listing(tmp_path) == ["residuals.png"]


def test_calibration_report_pdf_and_a_camera_without_observations(fits, tmp_path):
    empty = fits["cam2"]
    fits["cam2"] = CameraFit(**{**empty.__dict__, "residuals_px": np.zeros((0, 2)), "pan_rad": np.zeros(0),
                                "tilt_rad": np.zeros(0), "n_observations": 0})
    path = tmp_path / "residuals.pdf"
    calibration_report(fits, path)
    assert_whole_pdf(path)


# ----------------------------------------------------------------------------- coverage figure


def test_coverage_figure_has_fixed_and_tracked_side_by_side(floor, tmp_path):
    path = tmp_path / "fig3.svg"
    coverage_figure(*floor, path)
    assert svg_axes(path) == ["axes_1", "axes_2"]
    texts = svg_texts(path)
    assert f"Measured area, tracked / fixed = 4.000 (the paper: {PAPER_RATIO})" in texts
    assert "fixed cameras: 3.14 m$^2$, 1000 points" in texts
    assert "pan-tilt tracking: 12.57 m$^2$, 2000 points" in texts


def test_coverage_figure_png_and_pdf(floor, tmp_path):
    coverage_figure(*floor, tmp_path / "fig3.png")
    pixels = png_pixels(tmp_path / "fig3.png")
    assert bluish(pixels) > 400 and reddish(pixels) > 700    # fixed and tracked points
    coverage_figure(*floor, tmp_path / "fig3.pdf")
    assert_whole_pdf(tmp_path / "fig3.pdf")
    assert listing(tmp_path) == ["fig3.pdf", "fig3.png"]


def test_coverage_figure_with_two_cameras_draws_them_without_an_outline(floor, tmp_path):
    fixed_xy, tracked_xy, report, cameras_xy = floor
    coverage_figure(fixed_xy, tracked_xy, report, cameras_xy[:2], tmp_path / "fig3.svg")
    assert svg_axes(tmp_path / "fig3.svg") == ["axes_1", "axes_2"]


# ----------------------------------------------------------------------------- motors figure


def test_motors_figure_has_pan_and_tilt_per_camera(joints, tmp_path):
    path = tmp_path / "fig4.svg"
    motors_figure(*joints, path)
    assert svg_axes(path) == [f"axes_{i}" for i in range(1, 5)]
    texts = svg_texts(path)
    assert {"pan", "tilt", "target", "measured", "time (s)"} <= set(texts)
    assert {f"{cam}_{kind} (deg)" for cam in ("cam1", "cam2") for kind in ("pan", "tilt")} <= set(texts)


def test_motors_figure_leaves_out_what_is_not_both_commanded_and_measured(joints, tmp_path):
    states, commands = joints
    del commands["cam2_tilt"]                                   # measured only
    states["cam3_pan"] = states["cam1_pan"]                     # measured only: no row for cam3
    commands["cam4_pan"] = commands["cam1_pan"]                 # commanded only: no row for cam4
    states["cam2_pan"] = JointSeries(np.zeros(0, np.int64), np.zeros(0), "/js")   # measured, but no sample
    states["cam5_pan"], commands["cam5_pan"] = states["cam1_pan"], commands["cam1_pan"]
    path = tmp_path / "fig4.svg"
    motors_figure(states, commands, path)
    texts = svg_texts(path)
    assert svg_axes(path) == ["axes_1", "axes_2", "axes_3"]     # cam1 pan, tilt; cam5 pan (its tilt hidden)
    assert {"cam1_pan (deg)", "cam1_tilt (deg)", "cam5_pan (deg)"} <= set(texts)
    assert not [t for t in texts if t.startswith(("cam2", "cam3", "cam4"))]


def test_motors_figure_png_and_pdf(joints, tmp_path):
    motors_figure(*joints, tmp_path / "fig4.png")
    pixels = png_pixels(tmp_path / "fig4.png")
    assert bluish(pixels) > 200 and reddish(pixels) > 200    # targets and measurements
    motors_figure(*joints, tmp_path / "fig4.pdf")
    assert_whole_pdf(tmp_path / "fig4.pdf")


def test_motors_figure_without_a_joint_to_draw_is_an_error_and_writes_nothing(joints, tmp_path):
    states, commands = joints
    with pytest.raises(MocapError, match="no joint is both commanded and measured: nothing to plot"):
        motors_figure(states, {"cam9_pan": commands["cam1_pan"]}, tmp_path / "fig4.png")
    assert listing(tmp_path) == []


# ----------------------------------------------------------------------------- paths


@pytest.mark.parametrize("name, kind", [("a.png", "png"), ("a.PDF", "pdf"), ("a.svg", "svg"), ("a", "png"),
                                        ("a.b.jpeg", "jpeg")])
def test_check_figure_path_gives_the_format_of_the_suffix(tmp_path, name, kind):
    assert check_figure_path(tmp_path / name) == kind
    assert listing(tmp_path) == []


@pytest.mark.parametrize("name, kind", [("motors.xyz", "xyz"), ("motors.json", "json"), ("motors.csv", "csv")])
def test_check_figure_path_refuses_what_matplotlib_cannot_draw(tmp_path, name, kind):
    with pytest.raises(OutputError) as exc:
        check_figure_path(tmp_path / name)
    message = str(exc.value)
    assert message.startswith(f"{tmp_path / name}: cannot draw a figure as '{kind}'; expected one of ")
    formats = message.rsplit("expected one of ", 1)[1].split(", ")
    assert {"pdf", "png", "svg"} <= set(formats) and formats == sorted(formats) and kind not in formats


def test_check_figure_path_in_a_missing_folder_or_of_a_folder(tmp_path):
    with pytest.raises(OutputError, match=r"fig\.png: cannot write the output: the folder .*nowhere does not exist"):
        check_figure_path(tmp_path / "nowhere" / "fig.png")
    with pytest.raises(OutputError, match=r"cannot write the output: it is a folder"):
        check_figure_path(tmp_path)


def test_a_figure_of_a_bad_type_writes_nothing(joints, fits, floor, tmp_path):
    for draw in (lambda p: motors_figure(*joints, p), lambda p: calibration_report(fits, p),
                 lambda p: coverage_figure(*floor, p)):
        with pytest.raises(OutputError, match=r"cannot draw a figure as 'txt'"):
            draw(tmp_path / "figure.txt")
    assert listing(tmp_path) == []


def test_a_failure_while_saving_keeps_the_old_figure(joints, tmp_path, monkeypatch):
    old = tmp_path / "fig4.png"
    old.write_bytes(b"the previous figure")

    def broken_savefig(self, fname, **kwargs):
        Path(fname).write_bytes(b"half a PN")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken_savefig)
    with pytest.raises(OutputError) as exc:
        motors_figure(*joints, old)
    assert str(exc.value) == f"{old}: cannot write the output: No space left on device"
    assert listing(tmp_path) == ["fig4.png"] and old.read_bytes() == b"the previous figure"


# ----------------------------------------------------------------------------- one drawing, several files


def test_a_figure_drawn_once_for_several_paths_is_the_figure_drawn_for_each(fits, floor, joints, tmp_path):
    draws = {"residuals": lambda path: calibration_report(fits, path),
             "coverage": lambda path: coverage_figure(*floor, path),
             "motors": lambda path: motors_figure(*joints, path)}
    for name, draw in draws.items():
        apart = [tmp_path / f"{name}-apart.{suffix}" for suffix in ("png", "svg")]
        for path in apart:
            draw(path)
        together = [tmp_path / f"{name}-together.{suffix}" for suffix in ("png", "svg")]
        draw(together)
        assert png_pixels(together[0]).shape == png_pixels(apart[0]).shape
        assert together[0].read_bytes() == apart[0].read_bytes(), name
        assert svg_texts(together[1]) == svg_texts(apart[1]), name
    with pytest.raises(OutputError, match="bad.xyz"):      # a path it cannot draw: none written
        motors_figure(*joints, [tmp_path / "bad.png", tmp_path / "bad.xyz"])
    assert not (tmp_path / "bad.png").exists()
