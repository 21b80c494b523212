import dataclasses
import hashlib
import json
import math

import cv2
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from mocaptools import simulation as sim
from mocaptools.camera import project
from mocaptools.cli import main
from mocaptools.imaging import BackgroundParams, background_field
from mocaptools.pantilt import encoder_angle
from mocaptools.recording import Recording
from mocaptools.rig import Rig, load_rig

DEG = math.pi / 180
DEPARTURES = ("blobs", "blur", "lens", "encoders", "background")
QUIET = sim.Realism(background=False)          # no glints or defects near the blobs measured


def _angle_between(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.acos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))


def _truth(files) -> dict:
    return json.loads(files.truth_json.read_text())


def _true_angles(files) -> dict:
    """(camera, stamp_ns) -> (pan, tilt, pan rate, tilt rate)."""
    table = pd.read_csv(files.truth_angles)
    return {(row.camera, int(row.stamp_ns)): (row.pan_rad, row.tilt_rad, row.pan_rate_rad_s, row.tilt_rate_rad_s)
            for row in table.itertuples()}


def _marker_positions(files) -> dict:
    """step -> (33, 3) true marker positions."""
    truth = pd.read_csv(files.truth)
    return {step: group.set_index("marker").loc[list(sim.MARKER_NAMES), ["x", "y", "z"]].to_numpy()
            for step, group in truth.groupby("step")}


def _frames_by_step(files):
    """(step, frame) in step order, frames of one step in camera order."""
    recording = Recording(files.recording)
    for step in recording.steps(list(load_rig(files.true_rig))):
        for frame in step.frames.values():
            yield step.index, frame


def _depth(cam, points_world, pan, tilt):
    R, t = cam.stage.cam_from_world(pan, tilt)
    return (points_world @ R.T + t)[:, 2]


def _isolated(uv, min_gap_px):
    gaps = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(len(uv)) * 1e9
    return np.min(np.nan_to_num(gaps, nan=1e9), axis=1) >= min_gap_px


def _window(image, u, v, r):
    u0, v0 = int(round(u)), int(round(v))
    patch = image[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(float)
    ring = np.concatenate([patch[0], patch[-1], patch[1:-1, 0], patch[1:-1, -1]])
    return patch, float(np.median(ring)), (u0, v0)


# -- the studio -------------------------------------------------------------------

def test_true_rig_differs_from_nominal_by_build_tolerances(studio):
    assert len(studio.true_rig) == 6
    for true, nominal in zip(studio.true_rig, studio.nominal_rig):
        ts, ns = true.stage, nominal.stage
        assert 0 < _angle_between(ts.pan_axis.direction, ns.pan_axis.direction) <= 1.0 * DEG
        assert 0 < _angle_between(ts.tilt_axis.direction, ns.tilt_axis.direction) <= 1.0 * DEG
        dR = ts.R_world_cam_home @ ns.R_world_cam_home.T
        assert 0 < math.acos((np.trace(dR) - 1) / 2) <= 3.0 * DEG
        assert 0 < np.linalg.norm(ts.t_world_cam_home - ns.t_world_cam_home) <= 0.06
        assert abs(true.intrinsics.fx / nominal.intrinsics.fx - 1) <= 0.03
        assert 0 < abs(true.intrinsics.cx - nominal.intrinsics.cx) <= 4
        # a real barrel lens: the image's corner shows a ray further out than a pinhole would
        corner = np.array([[0.0, 0.0]])
        ray = true.rays_world(corner)[1][0] @ ts.R_world_cam_home        # home pose: back to the camera frame
        pinhole = (corner[0] - [true.intrinsics.cx, true.intrinsics.cy]) / [true.intrinsics.fx, true.intrinsics.fy]
        assert np.hypot(*ray[:2] / ray[2]) > 1.03 * np.hypot(*pinhole)
        # the axes are offset by centimetres from each other and from the optical centre
        axis_gap = np.linalg.norm(np.cross(ts.tilt_axis.point - ts.pan_axis.point, ts.pan_axis.direction))
        assert 0.005 < axis_gap < 0.2
        centre_gap = np.linalg.norm(np.cross(ts.t_world_cam_home - ts.tilt_axis.point, ts.tilt_axis.direction))
        assert 0.02 < centre_gap < 0.2
        assert (true.width, true.height) == (512, 528)
        assert ts.t_world_cam_home[2] > 2.5                            # on the ceiling


def test_studio_depends_on_the_seed_alone():
    a, b, c = sim.make_studio(4), sim.make_studio(4), sim.make_studio(5)
    assert a.true_rig.to_dict() == b.true_rig.to_dict()
    assert a.true_rig.to_dict() != c.true_rig.to_dict()
    np.testing.assert_array_equal(a.control_points_world, b.control_points_world)
    np.testing.assert_array_equal(a.glints_world, b.glints_world)
    assert [hw.to_dict() for hw in a.hardware] == [hw.to_dict() for hw in b.hardware]


def test_realism_is_on_by_default_and_ideal_turns_it_all_off():
    assert all(sim.Realism().to_dict().values())
    assert not any(sim.Realism.ideal().to_dict().values())
    assert list(sim.Realism().to_dict()) == list(DEPARTURES)


def _without(name):
    return dataclasses.replace(sim.Realism(), **{name: False})


def test_each_switch_turns_off_exactly_its_departure():
    full = sim.make_studio(3)
    rig_full = full.true_rig.to_dict()
    for name in DEPARTURES:
        studio = sim.make_studio(3, realism=_without(name))
        rig = studio.true_rig.to_dict()
        for cam_full, cam, hw_full, hw in zip(rig_full["cameras"], rig["cameras"], full.hardware, studio.hardware):
            changed = {k for k in cam_full if cam_full[k] != cam[k]}
            hw_changed = {k for k, v in hw_full.to_dict().items() if hw.to_dict()[k] != v}
            if name == "lens":
                assert changed == {"intrinsics"} and hw_changed == set()
                assert len(cam["intrinsics"]["dist"]) == 5 and len(cam_full["intrinsics"]["dist"]) == 12
                assert {k: v for k, v in cam["intrinsics"].items() if k != "dist"} == \
                    {k: v for k, v in cam_full["intrinsics"].items() if k != "dist"}
            elif name == "encoders":
                assert changed == {"joint_scale", "joint_time_offset_ns", "joint_harmonics"}
                assert (cam["joint_scale"], cam["joint_time_offset_ns"]) == ([1.0, 1.0], 0)
                assert cam["joint_harmonics"] == {"pan": [], "tilt": []}
                assert hw_changed == {"backlash_rad"} and hw.backlash_rad == (0.0, 0.0)
            else:
                assert changed == set()
                expected = {"blobs": {"psf_sigma_px", "gain_dn_per_e"}, "blur": {"exposure_s"},
                            "background": {"pixel_defects", "background"}}[name]
                assert hw_changed == expected
        if name == "background":
            assert len(studio.glints_world) == 0 and len(full.glints_world) >= 6
        else:
            np.testing.assert_array_equal(studio.glints_world, full.glints_world)
        np.testing.assert_array_equal(studio.control_points_world, full.control_points_world)
    # the parts every switch leaves alone are the ideal studio's
    ideal = sim.make_studio(3, realism=sim.Realism.ideal()).true_rig.to_dict()
    for cam_full, cam in zip(rig_full["cameras"], ideal["cameras"]):
        same = {"R_world_cam_home", "t_world_cam_home", "pan_axis", "tilt_axis"}
        assert {k: cam_full[k] for k in same} == {k: cam[k] for k in same}


def test_ideal_sessions_are_those_of_the_ideal_simulator(tmp_path):
    # the frames and joint states of this session, as the simulator made them before it had real
    # hardware: Realism.ideal() keeps its random streams and its arithmetic
    files = sim.simulate_capture(tmp_path, seed=9, fps=30.0, seconds=0.1, n_cameras=2, realism=sim.Realism.ideal())
    digest = hashlib.sha256()
    recording = Recording(files.recording)
    for f in recording.frames():
        digest.update(f.camera.encode())
        digest.update(int(f.stamp_ns).to_bytes(8, "little"))
        digest.update(f.image.tobytes())
    for name, series in sorted(recording.joint_states().items()):
        digest.update(name.encode())
        digest.update(np.asarray(series.t_ns, np.int64).tobytes())
        digest.update(np.asarray(series.position, np.float64).tobytes())
    assert digest.hexdigest() == "dd7f1045a0621057757d4982cd24a4a6a796b5973a2334cc5ef9e8133d0e71bc"


# -- the lens -----------------------------------------------------------------------

def test_true_lens_has_twelve_terms_beyond_the_best_five_term_fit(calibration_session):
    rig = load_rig(calibration_session.true_rig)
    truth = _truth(calibration_session)
    rng = np.random.default_rng(0)
    for cam in rig:
        assert len(cam.intrinsics.dist) == 12
        # the rig's projection is OpenCV's 12-term model
        points = np.column_stack([rng.uniform(-1.5, 1.5, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(2, 8, 50)])
        expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), cam.intrinsics.matrix, cam.intrinsics.dist)
        np.testing.assert_allclose(project(points, cam.intrinsics), expected[:, 0], atol=1e-6)
        departure = sim.lens_departure_px(cam)
        assert 0.1 <= max(departure["corners_px"]) <= 0.3
        assert departure["rms_px"] < 0.15
        np.testing.assert_allclose(truth["cameras"][cam.id]["lens_departure_px"], departure["corners_px"], atol=1e-6)
    ideal_lens = sim.make_studio(3, realism=_without("lens")).true_rig
    for cam in ideal_lens:
        assert max(sim.lens_departure_px(cam)["corners_px"]) < 1e-6


# -- encoders -----------------------------------------------------------------------

def test_encoder_readings_invert_the_encoder_model(rng):
    harmonics = ((1, 1.2e-4, -0.7e-4), (2, 2e-5, 1e-5))
    angles = rng.uniform(-1.6, 1.6, 200)
    readings = sim.encoder_readings(angles, 1.0023, harmonics)
    np.testing.assert_allclose(encoder_angle(readings, 1.0023, harmonics), angles, atol=1e-15)


@pytest.fixture(scope="module")
def tracking_session(tmp_path_factory):
    """A capture that tracks the subject: 3 cameras, 0.6 s at 20 fps, every departure on."""
    return sim.simulate_capture(tmp_path_factory.mktemp("tracking"), seed=4, fps=20.0, seconds=0.6, n_cameras=3)


def test_joint_states_through_the_true_encoder_model_give_the_true_angles(tracking_session):
    files = tracking_session
    rig = load_rig(files.true_rig)
    truth = _truth(files)
    angles = _true_angles(files)
    joints = Recording(files.recording).joint_states()
    for cam in rig:
        assert 500_000 <= cam.joint_time_offset_ns <= 3_000_000
        assert all(0.001 <= abs(s - 1) <= 0.003 for s in cam.joint_scale)
        for joint in ("pan", "tilt"):
            (k, c, s), = cam.joint_harmonics[joint]
            assert k == 1 and 0.002 * DEG <= math.hypot(c, s) <= 0.01 * DEG
        backlash = truth["cameras"][cam.id]["backlash_rad"]
        assert all(0.002 * DEG <= b <= 0.006 * DEG for b in backlash)
        stamps = np.array(sorted(t for (cid, t) in angles if cid == cam.id))
        true = np.array([angles[(cam.id, t)][:2] for t in stamps])
        pan_js, tilt_js = joints[cam.pan_joint], joints[cam.tilt_joint]
        at = stamps + cam.joint_time_offset_ns
        readings = (np.interp(at, pan_js.t_ns, pan_js.position), np.interp(at, tilt_js.t_ns, tilt_js.position))
        got = np.stack(cam.joint_angles(*readings), axis=1)
        bound = 4 * sim.JOINT_NOISE_RAD + 0.5 * np.array(backlash) + 2e-6
        assert np.all(np.abs(got - true) <= bound)
        # the readings themselves are off by far more: gain, eccentricity and the late stamps
        raw = np.stack([np.interp(stamps, pan_js.t_ns, pan_js.position),
                        np.interp(stamps, tilt_js.t_ns, tilt_js.position)], axis=1)
        assert np.abs(raw - true).mean() > 2 * np.abs(got - true).mean()


def test_recording_steps_with_the_true_rig_give_the_true_angles(tracking_session):
    angles = _true_angles(tracking_session)
    truth = _truth(tracking_session)
    for _, frame in _frames_by_step(tracking_session):
        pan, tilt = angles[(frame.camera, frame.stamp_ns)][:2]
        half = 0.5 * np.array(truth["cameras"][frame.camera]["backlash_rad"])
        assert abs(frame.pan_rad - pan) <= half[0] + 4 * sim.JOINT_NOISE_RAD
        assert abs(frame.tilt_rad - tilt) <= half[1] + 4 * sim.JOINT_NOISE_RAD


def test_fixed_capture_holds_every_stage_at_home(tmp_path):
    files = sim.simulate_capture(tmp_path, seed=2, fps=50.0, seconds=0.1, fixed=True, n_cameras=2)
    rig = load_rig(files.true_rig)
    joints = Recording(files.recording).joint_states()
    for cam in rig:
        pan, tilt = cam.joint_angles(joints[cam.pan_joint].position, joints[cam.tilt_joint].position)
        for series, angle in ((joints[cam.pan_joint], pan), (joints[cam.tilt_joint], tilt)):
            assert np.abs(angle).max() < 6 * sim.JOINT_NOISE_RAD          # at home, through the encoder model
            assert np.std(series.position) > 0                             # encoder noise is there
    angles = pd.read_csv(files.truth_angles)
    assert np.abs(angles[["pan_rad", "tilt_rad"]].to_numpy()).max() < 1e-12


# -- images -------------------------------------------------------------------------

def test_capture_session_files_and_truth(capture_session):
    files = capture_session
    truth = pd.read_csv(files.truth)
    assert list(truth.columns) == ["step", "time_ns", "marker", "x", "y", "z", "n_views"]
    assert truth["marker"].nunique() == len(sim.MARKER_NAMES) == 33
    assert truth["step"].nunique() == files.n_steps == 25
    assert truth["n_views"].between(0, 6).all()
    assert (truth["n_views"] >= 3).mean() > 0.4                       # tracked cameras see the subject
    assert (truth["n_views"] < 6).any()                                # self-occlusion
    assert truth["z"].between(0.0, 1.9).all()
    recording = Recording(files.recording)
    assert sorted(recording.cameras) == [f"cam{i}" for i in range(1, 7)]
    assert recording.metadata["session"]["kind"] == "capture"
    nominal = Rig.from_json(recording.attachments["rig.json"])
    assert nominal.to_dict() == load_rig(files.nominal_rig).to_dict()
    assert recording.truncation is None
    facts = _truth(files)
    assert facts["format"] == "mocaptools-simulation-truth" and facts["kind"] == "capture"
    assert facts["realism"] == sim.Realism().to_dict() and facts["marker_diameter_m"] == 0.014
    assert set(facts["cameras"]) == set(recording.cameras)
    for entry in facts["cameras"].values():
        assert 0.001 <= entry["exposure_s"] <= 0.002 and 0.45 <= entry["psf_sigma_px"] <= 0.65
    angles = pd.read_csv(files.truth_angles)
    assert len(angles) == files.n_frames


def _blob_centroid(image, u, v, r=3):
    patch, background, (u0, v0) = _window(image, u, v, r + 2)
    patch = np.clip(patch[2:-2, 2:-2] - background, 0, None)
    vv, uu = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    return (patch * uu).sum() / patch.sum(), (patch * vv).sum() / patch.sum(), patch.max()


def test_images_show_the_markers_where_the_true_rig_projects_them(capture_session):
    files = capture_session
    rig = load_rig(files.true_rig)
    positions = _marker_positions(files)
    errors, faint, checked_steps = [], 0, set()
    for step, frame in _frames_by_step(files):
        checked_steps.add(step)
        cam = rig[frame.camera]
        assert frame.image.shape == (528, 512) and frame.image.dtype == np.uint8
        uv = cam.project(positions[step], frame.pan_rad, frame.tilt_rad)
        keep = cam.in_image(uv, margin_px=8) & _isolated(uv, 9)
        for u, v in uv[keep]:
            cu, cv, peak = _blob_centroid(frame.image, u, v)
            if peak < 25:     # on the far side of the body: not drawn
                faint += 1
                continue
            errors.append(math.hypot(cu - u, cv - v))
    assert len(checked_steps) == files.n_steps
    errors = np.array(errors)
    assert len(errors) > 300
    # a plain centroid of a rendered blob sits on the true projection (the angles from the
    # joint states through the true rig's encoder model; blur is centred on the stamp)
    assert np.median(errors) < 0.1
    assert faint > 0


@pytest.fixture(scope="module")
def still_session(tmp_path_factory):
    """Round, unblurred disks of 14 mm markers: 6 cameras, 3 time steps."""
    return sim.simulate_capture(tmp_path_factory.mktemp("still"), seed=1, fps=5.0, seconds=0.6, start_s=3.0,
                                realism=dataclasses.replace(QUIET, blur=False))


def _drawn_markers(files, min_gap_px=12, window=5):
    """Per drawn, isolated marker: depth, predicted radius, peak, flux above the local background."""
    rig = load_rig(files.true_rig)
    positions = _marker_positions(files)
    angles = _true_angles(files)
    truth = _truth(files)
    rows = []
    for step, frame in _frames_by_step(files):
        cam = rig[frame.camera]
        pan, tilt = angles[(frame.camera, frame.stamp_ns)][:2]
        uv = cam.project(positions[step], pan, tilt)
        depth = _depth(cam, positions[step], pan, tilt)
        keep = cam.in_image(uv, margin_px=window + 3) & _isolated(uv, min_gap_px)
        for m in np.flatnonzero(keep):
            patch, background, _ = _window(frame.image, *uv[m], window)
            if patch.max() < background + 20:
                continue          # the far side of the body
            radius = 0.5 * truth["marker_diameter_m"] * cam.intrinsics.fx / depth[m]
            surface = truth["brightness"]["surface_dn_at_1m"] * truth["marker_reflectivity"][m] / depth[m] ** 2
            rows.append({"depth": depth[m], "radius": radius, "surface": surface, "peak": patch.max(),
                         "flux": (patch - background).sum(), "psf": truth["cameras"][frame.camera]["psf_sigma_px"],
                         "over_128": int((patch >= 128).sum()), "background": background})
    return pd.DataFrame(rows)


def test_disks_dim_with_depth_and_near_ones_saturate(still_session):
    blobs = _drawn_markers(still_session)
    assert len(blobs) > 100 and blobs["depth"].min() < 4.0 and blobs["depth"].max() > 7.0
    near, far = blobs[blobs["depth"] < 4.0], blobs[blobs["depth"] > 7.0]
    assert (near["peak"] == 255).all()                                 # saturated
    assert (far["peak"] < 255).all()
    # unsaturated disks hold the flux of their surface brightness (1 / depth^2) over their area
    # (1 / depth^2), less the part of the halo outside the window
    halo = _truth(still_session)["brightness"]["halo_fraction"]
    model = blobs["surface"] * np.pi * blobs["radius"] ** 2 * (1 - 0.6 * halo)
    unsaturated = blobs["peak"] < 240
    ratio = (blobs["flux"] / model)[unsaturated]
    assert unsaturated.sum() > 20
    assert 0.9 < ratio.median() < 1.1
    assert (np.abs(ratio - 1) < 0.15 + 60 / model[unsaturated]).all()
    # and the peak falls with depth
    assert np.corrcoef(np.log(blobs["depth"][unsaturated]), np.log(blobs["peak"][unsaturated]))[0, 1] < -0.8


def test_disk_radius_follows_depth(tmp_path):
    from scipy.stats import norm

    files = sim.simulate_capture(tmp_path, seed=1, fps=5.0, seconds=0.4, start_s=3.0, marker_diameter_m=0.04,
                                 realism=dataclasses.replace(QUIET, blur=False))
    assert _truth(files)["marker_diameter_m"] == 0.04
    blobs = _drawn_markers(files, min_gap_px=14, window=6)
    blobs = blobs[blobs["surface"] > 300]
    assert len(blobs) > 30 and blobs["radius"].max() > 1.6 * blobs["radius"].min()
    # a blurred flat-top disk of surface brightness S is above T out to r - sigma * Phi^-1(T / S)
    expected = blobs["radius"] - blobs["psf"] * norm.ppf((128 - blobs["background"]) / blobs["surface"])
    measured = np.sqrt(blobs["over_128"] / np.pi)
    assert np.abs(measured - expected).median() < 0.1
    assert np.abs(measured - expected).max() < 0.35


def test_motion_blur_streaks_along_the_predicted_path(tmp_path):
    files = sim.simulate_calibration(tmp_path, seed=5, fps=4.0, seconds=3.0, n_cameras=3, sweep=True,
                                     exposure_s=0.02, realism=QUIET)
    assert all(entry["exposure_s"] == 0.02 for entry in _truth(files)["cameras"].values())
    rig = load_rig(files.true_rig)
    points = pd.read_csv(files.truth)[["x", "y", "z"]].to_numpy()
    angles = _true_angles(files)
    centred, along, checked = [], [], 0
    for _, frame in _frames_by_step(files):
        cam = rig[frame.camera]
        pan, tilt, pan_rate, tilt_rate = angles[(frame.camera, frame.stamp_ns)]
        half = 0.01        # half the exposure, s
        uv = cam.project(points, pan, tilt)
        start = cam.project(points, pan - pan_rate * half, tilt - tilt_rate * half)
        end = cam.project(points, pan + pan_rate * half, tilt + tilt_rate * half)
        keep = cam.in_image(uv, margin_px=16) & _isolated(uv, 30)
        for m in np.flatnonzero(keep):
            path = end[m] - start[m]
            length = np.linalg.norm(path)
            patch, background, (u0, v0) = _window(frame.image, *uv[m], 12)
            weight = np.clip(patch - background - 6, 0, None)
            if weight.sum() < 200 or length < 3:
                continue
            vv, uu = np.mgrid[v0 - 12:v0 + 13, u0 - 12:u0 + 13]
            cu, cv = (weight * uu).sum() / weight.sum(), (weight * vv).sum() / weight.sum()
            du, dv = uu - cu, vv - cv
            cov = np.array([[(weight * du * du).sum(), (weight * du * dv).sum()],
                            [(weight * du * dv).sum(), (weight * dv * dv).sum()]]) / weight.sum()
            values, vectors = np.linalg.eigh(cov)
            checked += 1
            centred.append(math.hypot(cu - uv[m, 0], cv - uv[m, 1]))
            along.append((_angle_between(vectors[:, 1], path), values[1] - values[0], length ** 2 / 12))
    assert checked > 20
    assert np.median(centred) < 0.15                       # centred on the mid-exposure projection
    angle, elongation, expected = np.array(along).T
    assert np.median(angle) < 3 * DEG and np.mean(angle < 10 * DEG) > 0.9
    assert 0.7 < np.median(elongation / expected) < 1.3    # a streak of the path's length


def test_blur_is_off_without_the_switch(tmp_path):
    files = sim.simulate_calibration(tmp_path, seed=5, fps=2.0, seconds=1.0, n_cameras=1, sweep=True,
                                     realism=_without("blur"))
    assert all(entry["exposure_s"] == 0.0 for entry in _truth(files)["cameras"].values())
    with pytest.raises(ValueError, match="motion blur"):
        sim.simulate_calibration(tmp_path, seed=5, fps=2.0, seconds=1.0, n_cameras=1, exposure_s=0.01,
                                 realism=_without("blur"))


# -- background ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def background_session(tmp_path_factory):
    """Glints and defects: 6 cameras, 4 time steps of a tracking capture."""
    return sim.simulate_capture(tmp_path_factory.mktemp("background"), seed=6, fps=10.0, seconds=0.4)


def test_glints_are_in_the_truth_and_in_the_frames(background_session):
    files = background_session
    truth = _truth(files)
    glints = np.array(truth["glints_world"])
    assert 6 <= len(glints) <= 12 and len(truth["glint_diameter_m"]) == len(glints)
    assert (glints[:, 2] > 1.5).all() and (glints[:, 2] < sim.CEILING_M).all()
    rig = load_rig(files.true_rig)
    angles = _true_angles(files)
    views = {}
    bright = []
    for step, frame in _frames_by_step(files):
        cam = rig[frame.camera]
        pan, tilt = angles[(frame.camera, frame.stamp_ns)][:2]
        uv, seen = cam.sees(glints, pan, tilt, margin_px=4)
        for g in np.flatnonzero(seen):
            views[step, g] = views.get((step, g), 0) + 1
            patch, background, _ = _window(frame.image, *uv[g], 10)
            bright.append(patch[8:13, 8:13].max() - background)
    assert max(views.values()) >= 3                                 # a glint seen by three cameras at once
    assert len(bright) > 20 and np.mean(np.array(bright) > 60) > 0.9


def test_hot_and_stuck_pixels_sit_in_every_frame_of_their_camera(background_session):
    files = background_session
    truth = _truth(files)
    counts = {}
    for frame in Recording(files.recording).frames():
        d = truth["cameras"][frame.camera]["pixel_defects"]
        rows, cols, values, stuck = (np.array(d[k]) for k in ("rows", "cols", "values", "stuck"))
        assert 20 <= (~stuck).sum() <= 60 and 1 <= stuck.sum() <= 5
        assert ((values[~stuck] >= 30) & (values[~stuck] <= 200)).all()
        pixels = frame.image[rows, cols]
        assert (pixels[stuck] == 255).all()
        assert (pixels[~stuck] >= values[~stuck]).all()
        counts[frame.camera] = counts.get(frame.camera, 0) + 1
    assert len(counts) == 6 and set(counts.values()) == {files.n_steps}


def test_background_level_varies_slowly_over_the_image(background_session):
    truth = _truth(background_session)
    params = truth["cameras"]["cam1"]["background"]
    field = background_field((528, 512), 0.2, params)
    assert 3 < field.min() and field.max() < 45 and field.max() - field.min() > 3
    cached = sim._Background(load_rig(background_session.true_rig)["cam1"], BackgroundParams(**params))
    np.testing.assert_allclose(cached.at(0.2), field, atol=1e-4)


# -- sessions -----------------------------------------------------------------------

def test_aim_puts_the_target_on_the_optical_axis(studio, rng):
    cam = studio.true_rig["cam3"]
    targets = np.column_stack([rng.uniform(-3, 3, 20), rng.uniform(-2, 2, 20), rng.uniform(0.5, 1.5, 20)])
    pan, tilt = sim.aim(cam, targets)
    inside = (np.abs(pan) < math.pi / 2 - 1e-6) & (np.abs(tilt) < math.pi / 4 - 1e-6)
    assert inside.sum() > 10
    R, t = cam.stage.cam_from_world(pan[inside], tilt[inside])
    p_cam = np.einsum("nij,nj->ni", R, targets[inside]) + t
    np.testing.assert_allclose(p_cam[:, :2] / p_cam[:, 2:], 0, atol=1e-9)


def test_servo_respects_its_limits():
    servo = sim.Servo()
    commands = np.zeros((4000, 2))
    commands[400:, 0] = 1.2
    commands[400:, 1] = -0.5
    theta = sim.run_servo(commands, servo, np.array([-1.5, -0.7]), np.array([1.5, 0.7]))
    velocity = np.diff(theta, axis=0) * servo.rate_hz
    assert np.abs(velocity).max() <= servo.max_velocity + 1e-9
    assert np.abs(theta[-1] - [1.2, -0.5]).max() < 1e-3                # settles on the command
    assert theta[420, 0] < 0.2                                          # and lags behind it


def test_stages_track_the_subject(capture_session):
    recording = Recording(capture_session.recording)
    measured = recording.joint_states()
    commanded = recording.joint_commands()
    assert set(measured) == set(commanded) == {f"cam{i}_{j}" for i in range(1, 7) for j in ("pan", "tilt")}
    for name, series in measured.items():
        assert np.all(np.diff(series.t_ns) > 0)
        assert 900 < len(series.t_ns) / ((series.t_ns[-1] - series.t_ns[0]) / 1e9) < 1100    # 1 kHz
        target = np.interp(series.t_ns, commanded[name].t_ns, commanded[name].position)
        assert np.median(np.abs(series.position - target)) < 2 * DEG


def test_calibration_grid_comes_to_its_poses_from_both_sides():
    # what shows the gears' play: from one side only it is a constant that the home pose takes up
    for n_poses in (12, 45, 200):
        pan, tilt = sim.calibration_grid(n_poses)
        for seq in (pan, tilt):
            steps = np.sign(np.diff(seq))
            steps = steps[steps != 0]
            assert np.count_nonzero(steps > 0) >= len(steps) // 3 and np.count_nonzero(steps < 0) >= len(steps) // 3
        # every pose of the grid, once
        assert len({(round(p, 9), round(t, 9)) for p, t in zip(pan, tilt)}) == len(pan)


def test_calibration_session_sweeps_the_whole_range(calibration_session, studio):
    files = calibration_session
    recording = Recording(files.recording)
    assert recording.metadata["session"]["kind"] == "calibration"
    points = recording.attachments["control_points.csv"].decode()
    assert points.splitlines()[0] == "id,x,y,z"
    assert points == files.truth.read_text()
    assert len(points.splitlines()) > 40
    for name, series in recording.joint_states().items():
        span = np.ptp(series.position)
        assert span > (150 * DEG if name.endswith("pan") else 75 * DEG)
        # the stage holds still at its poses (moving between them smoothly)
        speed = np.abs(series.position[10:] - series.position[:-10]) / (series.t_ns[10:] - series.t_ns[:-10]) * 1e9
        assert np.mean(speed < 0.02) > 0.3
    assert files.n_frames == 6 * files.n_steps == 6 * 60
    assert _truth(files)["sweep"] is False and _truth(files)["marker_diameter_m"] == 0.019


def test_sweeping_calibration_moves_during_every_exposure(tmp_path):
    files = sim.simulate_calibration(tmp_path, seed=3, fps=5.0, seconds=12.0, n_cameras=2, sweep=True)
    truth = _truth(files)
    assert truth["sweep"] is True
    angles = pd.read_csv(files.truth_angles)
    for cam_id, entry in truth["cameras"].items():
        rows = angles[angles["camera"] == cam_id]
        t_s = (rows["stamp_ns"].to_numpy() - sim.EPOCH_NS) / 1e9
        for joint in ("pan", "tilt"):
            knots = np.array(entry["sweep_knots"][joint])
            speeds = np.abs(np.diff(knots[:, 1]) / np.diff(knots[:, 0]))
            lo, hi = sim.SWEEP_PAN_RAD_S if joint == "pan" else sim.SWEEP_TILT_RAD_S
            assert np.all((speeds >= lo) & (speeds <= hi))
            # passes at constant speeds: the stage follows its pass's speed at nearly every frame
            pass_speed = speeds[np.searchsorted(knots[:, 0], t_s) - 1]
            rate = np.abs(rows[f"{joint}_rate_rad_s"].to_numpy())
            assert np.mean(np.abs(rate - pass_speed) < 0.03) > 0.75
            # and several speeds both ways
            inside = (knots[1:, 0] > t_s[0]) & (knots[:-1, 0] < t_s[-1])
            assert np.ptp(speeds[inside]) > 0.03
        assert np.ptp(rows["pan_rad"]) > 60 * DEG and np.ptp(rows["tilt_rad"]) > 30 * DEG
        assert np.any(np.diff(np.sign(rows["tilt_rate_rad_s"])) != 0)
    recording = Recording(files.recording)
    for name, series in recording.joint_states().items():
        speed = np.abs(np.diff(series.position)) / np.diff(series.t_ns) * 1e9
        assert np.median(speed) > 0.15


def test_one_true_rig_for_calibration_and_capture(tmp_path):
    cal = sim.simulate_calibration(tmp_path / "cal", seed=8, fps=2.0, seconds=2.0, n_cameras=2)
    sweep = sim.simulate_calibration(tmp_path / "sweep", seed=8, fps=2.0, seconds=1.0, n_cameras=2, sweep=True)
    cap = sim.simulate_capture(tmp_path / "cap", seed=8, fps=10.0, seconds=0.1, n_cameras=2)
    assert cal.true_rig.read_text() == sweep.true_rig.read_text() == cap.true_rig.read_text()
    tc, ts, tp = _truth(cal), _truth(sweep), _truth(cap)
    assert tc["glints_world"] == ts["glints_world"] == tp["glints_world"]
    for cam_id, entry in tp["cameras"].items():
        assert {k: v for k, v in ts["cameras"][cam_id].items() if k != "sweep_knots"} == entry
        assert tc["cameras"][cam_id] == entry


def test_simulation_is_deterministic(tmp_path):
    a = sim.simulate_capture(tmp_path / "a", seed=9, fps=30.0, seconds=0.1, n_cameras=2)
    b = sim.simulate_capture(tmp_path / "b", seed=9, fps=30.0, seconds=0.1, n_cameras=2)
    assert a.truth.read_text() == b.truth.read_text()
    assert a.truth_json.read_text() == b.truth_json.read_text()
    frames_a = [(f.stamp_ns, f.image.tobytes()) for f in Recording(a.recording).frames()]
    frames_b = [(f.stamp_ns, f.image.tobytes()) for f in Recording(b.recording).frames()]
    assert frames_a == frames_b and len(frames_a) == 6


def test_frames_of_one_instant_carry_slightly_different_stamps(capture_session):
    steps = list(Recording(capture_session.recording).steps(list(load_rig(capture_session.true_rig))))
    spread = [max(f.stamp_ns for f in s.frames.values()) - min(f.stamp_ns for f in s.frames.values())
              for s in steps]
    assert 0 < max(spread) < 100_000                                   # tens of microseconds


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="fps <= 262"):
        sim.simulate_capture(tmp_path, fps=500.0)
    with pytest.raises(ValueError, match="marker diameter"):
        sim.simulate_capture(tmp_path, marker_diameter_m=-0.01)


# -- the command line ---------------------------------------------------------------

def _run(*args):
    return CliRunner().invoke(main, ["simulate", *map(str, args)])


def test_cli_switches(tmp_path):
    result = _run("capture", tmp_path / "ideal", "--fps", "10", "--seconds", "0.1", "--cameras", "1", "--ideal")
    assert result.exit_code == 0, result.output
    assert "real hardware: none (ideal)" in result.output
    assert not any(json.loads((tmp_path / "ideal" / "truth.json").read_text())["realism"].values())
    for name in DEPARTURES:
        out = tmp_path / name
        result = _run("capture", out, "--fps", "10", "--seconds", "0.1", "--cameras", "1", f"--no-{name}")
        assert result.exit_code == 0, result.output
        realism = json.loads((out / "truth.json").read_text())["realism"]
        assert realism == {**sim.Realism().to_dict(), name: False}
    assert len(load_rig(tmp_path / "lens" / "true_rig.json")["cam1"].intrinsics.dist) == 5
    assert len(load_rig(tmp_path / "blobs" / "true_rig.json")["cam1"].intrinsics.dist) == 12


def test_cli_marker_size_and_sweep(tmp_path):
    result = _run("capture", tmp_path / "big", "--fps", "10", "--seconds", "0.1", "--cameras", "1",
                  "--marker-mm", "40")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "big" / "truth.json").read_text())["marker_diameter_m"] == 0.04
    result = _run("calibration", tmp_path / "sweep", "--fps", "2", "--seconds", "1", "--cameras", "1", "--sweep")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "sweep" / "truth.json").read_text())["sweep"] is True
    assert _run("capture", tmp_path / "x", "--sweep").exit_code == 2
    assert _run("calibration", tmp_path / "x", "--marker-mm", "30").exit_code == 2
    assert _run("capture", tmp_path / "x", "--marker-mm", "0").exit_code == 2
    assert not (tmp_path / "x").exists()
