"""The detector's interface: `detect` and `detect_centres` on whole frames (its steps have their own tests)."""

import math

import numpy as np
import pytest
import blob_frames as bf
from blob_frames import SHAPE
from hypothesis import given, settings
from hypothesis.extra import numpy as hnp

from mocaptools.detection import Blobs, detect, detect_centres
from mocaptools.errors import ShapeError


def test_size_peak_and_flux_are_recovered(rng):
    uv = bf.grid(rng)
    blobs = detect(bf.gaussian_frame(rng, uv, 1.5, 150.0, 2.0))
    assert blobs.fitted.all() and not blobs.saturated.any()
    np.testing.assert_allclose(np.median(blobs.size_px), 1.5, rtol=0.02)
    np.testing.assert_allclose(np.median(blobs.peak_dn), 150.0, rtol=0.03)
    np.testing.assert_allclose(np.median(blobs.flux_dn), 2 * math.pi * 1.5**2 * 150.0, rtol=0.03)
    assert (blobs.area_px > 10).all() and (blobs.elongation < 1.3).all()


def test_two_far_apart_blobs_give_two(rng):
    uv = np.array([[100.2, 100.9], [400.6, 420.1]])
    blobs = detect(bf.gaussian_frame(rng, uv, 1.2, 180.0))
    assert len(blobs) == 2
    assert np.abs(bf.errors(blobs, uv)).max() < 0.05


def test_blobs_cut_by_the_edge_do_not_crash(rng):
    w, h = SHAPE[1], SHAPE[0]
    inside = np.array([[0.4, 100.2], [w - 1.2, 300.6], [250.3, 0.1], [0.6, h - 0.8]])
    outside = np.array([[-2.5, 400.0], [300.0, h + 2.0]])
    blobs = detect(bf.gaussian_frame(rng, np.concatenate([inside, outside]), 1.5, 150.0))
    assert len(blobs) == len(inside)
    assert np.abs(bf.errors(blobs, inside)).max() < 0.1
    assert ((blobs.uv_px >= -0.5) & (blobs.uv_px <= [w - 0.5, h - 0.5])).all()
    # the plain centroid is kept on request, pulled inwards
    assert len(detect(bf.gaussian_frame(rng, inside, 1.5, 150.0), fit="never")) == len(inside)


def test_empty_image_gives_no_blobs_with_the_right_shapes(rng):
    for image in (np.zeros(SHAPE, np.uint8), bf.gaussian_frame(rng, np.zeros((0, 2)), 1.0, 1.0)):
        blobs = detect(image)
        assert isinstance(blobs, Blobs) and len(blobs) == 0
        assert blobs.uv_px.shape == (0, 2)
        for name in ("size_px", "peak_dn", "flux_dn", "area_px", "elongation", "fitted", "saturated"):
            assert getattr(blobs, name).shape == (0,)


def test_detect_centres_equal_detect_uv(rng):
    w, h = SHAPE[1], SHAPE[0]
    frames = [
        bf.gaussian_frame(rng, bf.grid(rng), 1.2, 150.0),
        bf.gaussian_frame(rng, np.array([[200.3, 150.7], [300.2, 310.6]]), 1.5, [1500.0, 120.0]),       # one saturated
        bf.gaussian_frame(rng, np.array([[200.0, 200.0], [204.0, 202.0], [400.3, 100.8]]), 1.0, 150.0),  # a pair split
        bf.gaussian_frame(rng, np.array([[0.4, 100.2], [w - 1.2, 300.6], [250.3, 0.1], [0.6, h - 0.8]]), 1.5, 150.0),
        bf.gaussian_frame(rng, np.zeros((0, 2)), 1.0, 1.0),
    ]
    options = [{}, {"fit": "never"}, {"fit": "always"}, {"threshold_dn": 60}, {"max_elongation": 10.0}]
    for image in frames:
        for kwargs in options:
            uv_px = detect_centres(image, **kwargs)
            assert uv_px.shape[1:] == (2,) and uv_px.dtype == np.float64 and uv_px.flags.c_contiguous
            np.testing.assert_array_equal(uv_px, detect(image, **kwargs).uv_px)
    assert len(detect_centres(frames[2])) == 3 and len(detect_centres(frames[0])) == len(bf.grid(rng))


def test_detect_centres_raises_as_detect():
    with pytest.raises(ShapeError, match=r"dtype uint8.*got float32"):
        detect_centres(np.zeros(SHAPE, np.float32))
    with pytest.raises(ValueError, match="one of"):
        detect_centres(np.zeros((8, 8), np.uint8), fit="sometimes")
    with pytest.raises(ValueError, match="finite"):
        detect_centres(np.zeros((8, 8), np.uint8), threshold_dn=float("inf"))


@pytest.mark.parametrize("bad, match", [
    (np.zeros(SHAPE, np.float32), r"dtype uint8.*got float32"),
    (np.zeros(SHAPE, np.uint16), r"dtype uint8.*got uint16"),
    (np.zeros(SHAPE + (3,), np.uint8), r"shape \(h, w\).*got \(528, 512, 3\)"),
    (np.zeros(10, np.uint8), r"shape \(h, w\).*got \(10,\)"),
    ([[0, 1], [2, 3]], r"numpy array.*got list"),
])
def test_wrong_image_raises_shape_error(bad, match):
    with pytest.raises(ShapeError, match=match):
        detect(bad)


def test_bad_options_raise():
    image = np.zeros((8, 8), np.uint8)
    with pytest.raises(ValueError, match="one of"):
        detect(image, fit="sometimes")
    with pytest.raises(ValueError, match="finite"):
        detect(image, threshold_dn=float("nan"))


def test_non_contiguous_view_works(rng):
    uv = np.array([[100.3, 50.2], [300.7, 400.4]])
    frame = bf.gaussian_frame(rng, uv, 1.3, 160.0)
    wide = np.zeros((SHAPE[0], 2 * SHAPE[1]), np.uint8)
    wide[:, ::2] = frame
    view = wide[:, ::2]
    assert not view.flags.c_contiguous
    blobs = detect(view)
    np.testing.assert_array_equal(blobs.uv_px, detect(frame).uv_px)
    assert np.abs(bf.errors(blobs, uv)).max() < 0.05
    transposed = detect(np.ascontiguousarray(frame.T).T)  # a Fortran-ordered frame
    np.testing.assert_allclose(transposed.uv_px, blobs.uv_px)


def test_threshold_can_be_given(rng):
    image = bf.gaussian_frame(rng, np.array([[100.0, 100.0], [300.0, 300.0]]), 1.2, [150.0, 40.0])
    assert len(detect(image)) == 2
    assert len(detect(image, threshold_dn=60)) == 1        # absolute DN: the faint blob stays below


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.uint8, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=40)))
def test_any_small_frame_gives_consistent_blobs(image):
    blobs = detect(image)
    n = len(blobs)
    assert blobs.uv_px.shape == (n, 2) and blobs.size_px.shape == (n,) and blobs.area_px.shape == (n,)
    h, w = image.shape
    assert ((blobs.uv_px >= -0.5) & (blobs.uv_px <= [w - 0.5, h - 0.5])).all()
    assert np.isfinite(blobs.uv_px).all() and (blobs.size_px > 0).all()


def test_public_names_stay_importable_from_detection():
    import mocaptools.detection as detection
    from mocaptools.detection.background import estimate_background
    from mocaptools.detection.gaussfit import fit_gaussians

    assert detection.estimate_background is estimate_background and detection.fit_gaussians is fit_gaussians
    assert set(detection.__all__) == {"Blobs", "detect", "detect_centres", "estimate_background", "fit_gaussians",
                                      "SATURATED_DN", "THRESHOLD_SIGMAS"}
    assert detection.SATURATED_DN == 255 and detection.THRESHOLD_SIGMAS == 5.5


def test_detections_in_a_realistic_capture_lie_on_the_true_projections(capture_session):
    """On the realistic simulator's frames (saturated disks, blur, shot noise, a varying
    background, glints, hot and stuck pixels), every detection lies on a true projection of
    a marker or a glint, isolated markers come out within hundredths of a pixel, and no
    pixel defect is ever a blob."""
    import json

    import pandas as pd
    from scipy.spatial.distance import cdist

    from mocaptools.recording import Recording
    from mocaptools.rig import load_rig

    rig = load_rig(capture_session.true_rig)
    truth = pd.read_csv(capture_session.truth)
    markers_of_step = {step: rows[["x", "y", "z"]].to_numpy() for step, rows in truth.groupby("step")}
    angles = {(row.camera, int(row.stamp_ns)): row for row in pd.read_csv(capture_session.truth_angles).itertuples()}
    about = json.loads(capture_session.truth_json.read_text())
    glints_world = np.array(about["glints_world"], float).reshape(-1, 3)
    errors_px, n_detected, n_stray, n_on_defects, n_isolated, n_found = [], 0, 0, 0, 0, 0
    for frame in Recording(capture_session.recording).frames():
        true = angles[(frame.camera, frame.stamp_ns)]
        cam = rig[frame.camera]
        uv_markers, seen = cam.sees(markers_of_step[true.step], true.pan_rad, true.tilt_rad, margin_px=8)
        uv_glints, glint_seen = cam.sees(glints_world, true.pan_rad, true.tilt_rad)
        projections = np.vstack([uv_markers[seen], uv_glints[glint_seen]])
        uv_px = detect_centres(frame.image)
        n_detected += len(uv_px)
        if len(uv_px):
            nearest = cdist(uv_px, projections).min(axis=1) if len(projections) else np.full(len(uv_px), np.inf)
            n_stray += int((nearest > 3).sum())
            defects = about["cameras"][frame.camera]["pixel_defects"]
            defects_px = np.column_stack([defects["cols"], defects["rows"]]).astype(float)
            far_defects = defects_px[cdist(defects_px, projections).min(axis=1) > 10] if len(projections) \
                else defects_px
            if len(far_defects):
                n_on_defects += int((cdist(uv_px, far_defects).min(axis=1) < 1.5).sum())
        marker_uv = uv_markers[seen]
        for k, uv in enumerate(marker_uv):
            others = np.delete(projections, k, axis=0)
            if len(others) and np.hypot(*(others - uv).T).min() < 10:
                continue                                 # two projections close: which is which is ambiguous
            n_isolated += 1
            if len(uv_px):
                distance = np.hypot(*(uv_px - uv).T)
                if distance.min() < 3:
                    n_found += 1
                    errors_px.append(distance.min())
    errors_px = np.array(errors_px)
    assert n_detected > 1000 and n_isolated > 1000
    assert np.median(errors_px) < 0.03 and np.percentile(errors_px, 99) < 0.15, (np.median(errors_px),
                                                                                np.percentile(errors_px, 99))
    assert n_stray / n_detected < 0.01
    assert n_on_defects == 0
    assert n_found / n_isolated > 0.4                    # markers on the body's far side are not drawn
