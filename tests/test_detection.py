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
