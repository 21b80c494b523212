"""The simulated frames (mocaptools.simulation.frames): markers where the true rig projects them, disks,
motion blur, glints, pixel defects and the background."""

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from mocaptools import simulation as sim
from mocaptools.imaging import BackgroundParams, background_field
from mocaptools.recording import Recording
from mocaptools.rig import load_rig
from simulated_sessions import (DEG, QUIET, angle_between, depth_m, frames_by_step, isolated, patch_around,
                                read_marker_positions, read_true_angles, read_truth, without)


def _blob_centroid(image, u, v, r=3):
    patch, background, (u0, v0) = patch_around(image, u, v, r + 2)
    patch = np.clip(patch[2:-2, 2:-2] - background, 0, None)
    vv, uu = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    return (patch * uu).sum() / patch.sum(), (patch * vv).sum() / patch.sum(), patch.max()


def test_images_show_the_markers_where_the_true_rig_projects_them(capture_session):
    files = capture_session
    rig = load_rig(files.true_rig)
    positions = read_marker_positions(files)
    errors, faint, checked_steps = [], 0, set()
    for step, frame in frames_by_step(files):
        checked_steps.add(step)
        cam = rig[frame.camera]
        assert frame.image.shape == (528, 512) and frame.image.dtype == np.uint8
        uv = cam.project(positions[step], frame.pan_rad, frame.tilt_rad)
        keep = cam.in_image(uv, margin_px=8) & isolated(uv, 9)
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
    positions = read_marker_positions(files)
    angles = read_true_angles(files)
    truth = read_truth(files)
    rows = []
    for step, frame in frames_by_step(files):
        cam = rig[frame.camera]
        pan, tilt = angles[(frame.camera, frame.stamp_ns)][:2]
        uv = cam.project(positions[step], pan, tilt)
        depth = depth_m(cam, positions[step], pan, tilt)
        keep = cam.in_image(uv, margin_px=window + 3) & isolated(uv, min_gap_px)
        for m in np.flatnonzero(keep):
            patch, background, _ = patch_around(frame.image, *uv[m], window)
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
    halo = read_truth(still_session)["brightness"]["halo_fraction"]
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
    assert read_truth(files)["marker_diameter_m"] == 0.04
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
    assert all(entry["exposure_s"] == 0.02 for entry in read_truth(files)["cameras"].values())
    rig = load_rig(files.true_rig)
    points = pd.read_csv(files.truth)[["x", "y", "z"]].to_numpy()
    angles = read_true_angles(files)
    centred, along, checked = [], [], 0
    for _, frame in frames_by_step(files):
        cam = rig[frame.camera]
        pan, tilt, pan_rate, tilt_rate = angles[(frame.camera, frame.stamp_ns)]
        half = 0.01        # half the exposure, s
        uv = cam.project(points, pan, tilt)
        start = cam.project(points, pan - pan_rate * half, tilt - tilt_rate * half)
        end = cam.project(points, pan + pan_rate * half, tilt + tilt_rate * half)
        keep = cam.in_image(uv, margin_px=16) & isolated(uv, 30)
        for m in np.flatnonzero(keep):
            path = end[m] - start[m]
            length = np.linalg.norm(path)
            patch, background, (u0, v0) = patch_around(frame.image, *uv[m], 12)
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
            along.append((angle_between(vectors[:, 1], path), values[1] - values[0], length ** 2 / 12))
    assert checked > 20
    assert np.median(centred) < 0.15                       # centred on the mid-exposure projection
    angle, elongation, expected = np.array(along).T
    assert np.median(angle) < 3 * DEG and np.mean(angle < 10 * DEG) > 0.9
    assert 0.7 < np.median(elongation / expected) < 1.3    # a streak of the path's length


def test_blur_is_off_without_the_switch(tmp_path):
    files = sim.simulate_calibration(tmp_path, seed=5, fps=2.0, seconds=1.0, n_cameras=1, sweep=True,
                                     realism=without("blur"))
    assert all(entry["exposure_s"] == 0.0 for entry in read_truth(files)["cameras"].values())
    with pytest.raises(ValueError, match="motion blur"):
        sim.simulate_calibration(tmp_path, seed=5, fps=2.0, seconds=1.0, n_cameras=1, exposure_s=0.01,
                                 realism=without("blur"))


@pytest.fixture(scope="module")
def background_session(tmp_path_factory):
    """Glints and defects: 6 cameras, 4 time steps of a tracking capture."""
    return sim.simulate_capture(tmp_path_factory.mktemp("background"), seed=6, fps=10.0, seconds=0.4)


def test_glints_are_in_the_truth_and_in_the_frames(background_session):
    files = background_session
    truth = read_truth(files)
    glints = np.array(truth["glints_world"])
    assert 6 <= len(glints) <= 12 and len(truth["glint_diameter_m"]) == len(glints)
    assert (glints[:, 2] > 1.5).all() and (glints[:, 2] < sim.CEILING_M).all()
    rig = load_rig(files.true_rig)
    angles = read_true_angles(files)
    views = {}
    bright = []
    for step, frame in frames_by_step(files):
        cam = rig[frame.camera]
        pan, tilt = angles[(frame.camera, frame.stamp_ns)][:2]
        uv, seen = cam.sees(glints, pan, tilt, margin_px=4)
        for g in np.flatnonzero(seen):
            views[step, g] = views.get((step, g), 0) + 1
            patch, background, _ = patch_around(frame.image, *uv[g], 10)
            bright.append(patch[8:13, 8:13].max() - background)
    assert max(views.values()) >= 3                                 # a glint seen by three cameras at once
    assert len(bright) > 20 and np.mean(np.array(bright) > 60) > 0.9


def test_hot_and_stuck_pixels_sit_in_every_frame_of_their_camera(background_session):
    files = background_session
    truth = read_truth(files)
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
    truth = read_truth(background_session)
    params = truth["cameras"]["cam1"]["background"]
    field = background_field((528, 512), 0.2, params)
    assert 3 < field.min() and field.max() < 45 and field.max() - field.min() > 3
    cached = sim.BackgroundLevel(load_rig(background_session.true_rig)["cam1"], BackgroundParams(**params))
    np.testing.assert_allclose(cached.at(0.2), field, atol=1e-4)
