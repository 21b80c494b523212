import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis.extra import numpy as hnp
from scipy.spatial import cKDTree

from mocaptools.detection import Blobs, detect, detect_centres, estimate_background, fit_gaussians
from mocaptools.errors import ShapeError
from mocaptools.simulation import BACKGROUND_DN, IMAGE_HEIGHT, IMAGE_WIDTH, render_blobs

SHAPE = (IMAGE_HEIGHT, IMAGE_WIDTH)


def _frame(rng, uv_px, sigma_px, peak_dn, noise_dn=2.0, shape=SHAPE):
    """A mono8 frame made as the simulator makes one (background, read noise, clip, round)."""
    image = rng.standard_normal(shape, dtype=np.float32) * np.float32(noise_dn) + np.float32(BACKGROUND_DN)
    uv_px = np.atleast_2d(np.asarray(uv_px, dtype=float))
    n = len(uv_px)
    render_blobs(image, uv_px, np.broadcast_to(sigma_px, (n,)), np.broadcast_to(peak_dn, (n,)))
    np.clip(image, 0, 255, out=image)
    return np.rint(image).astype(np.uint8)


def _grid(rng, spacing=60):
    gu, gv = np.meshgrid(np.arange(40, IMAGE_WIDTH - 30, spacing), np.arange(40, IMAGE_HEIGHT - 30, spacing))
    base = np.column_stack([gu.ravel(), gv.ravel()]).astype(float)
    return base + rng.uniform(-0.5, 0.5, base.shape)


def _errors(blobs, uv_true):
    """Error of the nearest detection to each true centre, (n, 2)."""
    _, idx = cKDTree(blobs.uv_px).query(uv_true)
    return blobs.uv_px[idx] - uv_true


def _crb_per_axis(uv_px, sigma_px, peak_dn, noise_dn):
    """Cramer-Rao variances of u and v, (n, 2).

    The simulator's own model (``render_blobs``); unknown u, v, sigma, peak, background.
    """
    out = []
    for u, v in uv_px:
        half = int(math.ceil(5 * sigma_px)) + 4
        origin = np.array([round(u) - half, round(v) - half], dtype=float)

        def render(params):
            image = np.zeros((2 * half + 1, 2 * half + 1))
            render_blobs(image, params[None, :2] - origin, params[2:3], params[3:4])
            return image.ravel()

        p = np.array([u, v, sigma_px, peak_dn])
        cols = []
        for k, h in enumerate([1e-4, 1e-4, 1e-4, 1e-3]):
            dp = np.zeros(4)
            dp[k] = h
            cols.append((render(p + dp) - render(p - dp)) / (2 * h))
        jac = np.column_stack(cols + [np.ones_like(cols[0])])
        cov = np.linalg.inv(jac.T @ jac) * noise_dn**2
        out.append([cov[0, 0], cov[1, 1]])
    return np.array(out)


@pytest.mark.slow
@pytest.mark.parametrize("sigma_px", [0.8, 1.5, 2.5])
def test_centres_match_ground_truth_near_the_cramer_rao_bound(rng, sigma_px):
    peak, noise = 150.0, 2.0
    errors, bound = [], []
    for _ in range(3):
        uv = _grid(rng)
        blobs = detect(_frame(rng, uv, sigma_px, peak, noise))
        assert len(blobs) == len(uv)
        errors.append(_errors(blobs, uv))
        bound.append(_crb_per_axis(uv, sigma_px, peak, math.sqrt(noise**2 + 1 / 12)))
    errors, bound = np.concatenate(errors), np.concatenate(bound)
    assert np.abs(errors).max() < 0.06                      # every blob well under 0.1 px
    rms, crb = np.sqrt(np.mean(errors**2)), np.sqrt(np.mean(bound))
    assert rms < 1.5 * crb, (rms, crb)
    assert abs(errors.mean()) < 0.003                       # no overall bias


def test_size_peak_and_flux_are_recovered(rng):
    uv = _grid(rng)
    blobs = detect(_frame(rng, uv, 1.5, 150.0, 2.0))
    assert blobs.fitted.all() and not blobs.saturated.any()
    np.testing.assert_allclose(np.median(blobs.size_px), 1.5, rtol=0.02)
    np.testing.assert_allclose(np.median(blobs.peak_dn), 150.0, rtol=0.03)
    np.testing.assert_allclose(np.median(blobs.flux_dn), 2 * math.pi * 1.5**2 * 150.0, rtol=0.03)
    assert (blobs.area_px > 10).all() and (blobs.elongation < 1.3).all()


def test_fit_beats_the_centroid(rng):
    uv = _grid(rng)
    image = _frame(rng, uv, 1.0, 150.0, 2.0)
    fitted = np.sqrt(np.mean(_errors(detect(image, fit="always"), uv) ** 2))
    centroid = np.sqrt(np.mean(_errors(detect(image, fit="never"), uv) ** 2))
    assert fitted < 0.6 * centroid
    assert not detect(image, fit="never").fitted.any()


def test_saturated_blob_is_found_with_small_error(rng):
    uv = np.array([[200.3, 150.7]])
    image = _frame(rng, uv, 1.5, 1500.0)
    assert (image == 255).sum() >= 9
    blobs = detect(image)
    assert len(blobs) == 1 and blobs.saturated[0] and blobs.fitted[0]
    assert np.abs(blobs.uv_px - uv).max() < 0.03
    assert blobs.peak_dn[0] > 255                          # fitted through the clipped core


def test_two_far_apart_blobs_give_two(rng):
    uv = np.array([[100.2, 100.9], [400.6, 420.1]])
    blobs = detect(_frame(rng, uv, 1.2, 180.0))
    assert len(blobs) == 2
    assert np.abs(_errors(blobs, uv)).max() < 0.05


def test_merged_pair_is_split_and_streak_kept(rng):
    pair = np.array([[200.0, 200.0], [204.0, 202.0]])      # 4.5 px apart, sigma 1: one region
    image = _frame(rng, pair, 1.0, 150.0)
    split = detect(image)
    assert len(split) == 2 and split.fitted.all()
    assert np.abs(_errors(split, pair)).max() < 0.06               # each marker where it is
    assert len(detect(image, fit="never")) == 0                   # without fits: rejected, not merged
    loose = detect(image, max_elongation=10.0)
    assert len(loose) == 1 and loose.elongation[0] > 2.0
    # motion blur: one marker, reported at the middle of its path
    streak = np.column_stack([np.linspace(100, 112, 13), np.full(13, 300.4)])
    blobs = detect(_frame(rng, streak, 1.0, 60.0))
    assert len(blobs) == 1 and blobs.streak[0] and blobs.elongation[0] > 3.0
    assert np.abs(blobs.uv_px[0] - [106.0, 300.4]).max() < 0.05


def test_too_small_and_too_big_regions_are_rejected(rng):
    image = _frame(rng, np.zeros((0, 2)), 1.0, 100.0)
    image[100, 100] = 200                                  # a hot pixel
    yy, xx = np.mgrid[: SHAPE[0], : SHAPE[1]]
    image[(xx - 300) ** 2 + (yy - 300) ** 2 <= 25**2] = 180   # a reflection of ~2000 px
    assert len(detect(image)) == 0
    assert len(detect(image, min_area_px=1)) == 0          # a lone hot pixel is a defect, whatever the area
    assert len(detect(image, max_area_px=2500)) == 1


def test_blobs_cut_by_the_edge_do_not_crash(rng):
    w, h = SHAPE[1], SHAPE[0]
    inside = np.array([[0.4, 100.2], [w - 1.2, 300.6], [250.3, 0.1], [0.6, h - 0.8]])
    outside = np.array([[-2.5, 400.0], [300.0, h + 2.0]])
    blobs = detect(_frame(rng, np.concatenate([inside, outside]), 1.5, 150.0))
    assert len(blobs) == len(inside)
    assert np.abs(_errors(blobs, inside)).max() < 0.1
    assert ((blobs.uv_px >= -0.5) & (blobs.uv_px <= [w - 0.5, h - 0.5])).all()
    # the plain centroid is kept on request, pulled inwards
    assert len(detect(_frame(rng, inside, 1.5, 150.0), fit="never")) == len(inside)


def test_empty_image_gives_no_blobs_with_the_right_shapes(rng):
    for image in (np.zeros(SHAPE, np.uint8), _frame(rng, np.zeros((0, 2)), 1.0, 1.0)):
        blobs = detect(image)
        assert isinstance(blobs, Blobs) and len(blobs) == 0
        assert blobs.uv_px.shape == (0, 2)
        for name in ("size_px", "peak_dn", "flux_dn", "area_px", "elongation", "fitted", "saturated"):
            assert getattr(blobs, name).shape == (0,)


def test_detect_centres_equal_detect_uv(rng):
    w, h = SHAPE[1], SHAPE[0]
    frames = [
        _frame(rng, _grid(rng), 1.2, 150.0),
        _frame(rng, np.array([[200.3, 150.7], [300.2, 310.6]]), 1.5, [1500.0, 120.0]),       # one saturated
        _frame(rng, np.array([[200.0, 200.0], [204.0, 202.0], [400.3, 100.8]]), 1.0, 150.0),  # a pair split
        _frame(rng, np.array([[0.4, 100.2], [w - 1.2, 300.6], [250.3, 0.1], [0.6, h - 0.8]]), 1.5, 150.0),
        _frame(rng, np.zeros((0, 2)), 1.0, 1.0),
    ]
    options = [{}, {"fit": "never"}, {"fit": "always"}, {"threshold_dn": 60}, {"max_elongation": 10.0}]
    for image in frames:
        for kwargs in options:
            uv_px = detect_centres(image, **kwargs)
            assert uv_px.shape[1:] == (2,) and uv_px.dtype == np.float64 and uv_px.flags.c_contiguous
            np.testing.assert_array_equal(uv_px, detect(image, **kwargs).uv_px)
    assert len(detect_centres(frames[2])) == 3 and len(detect_centres(frames[0])) == len(_grid(rng))


def test_detect_centres_raises_as_detect():
    with pytest.raises(ShapeError, match=r"dtype uint8.*got float32"):
        detect_centres(np.zeros(SHAPE, np.float32))
    with pytest.raises(ValueError, match="one of"):
        detect_centres(np.zeros((8, 8), np.uint8), fit="sometimes")
    with pytest.raises(ValueError, match="finite"):
        detect_centres(np.zeros((8, 8), np.uint8), threshold_dn=float("inf"))


def test_fit_gaussians_recovers_the_blob_and_ignores_unweighted_pixels(rng):
    n, truth = 11, np.array([5.3, 4.8, 1.2, 2 * math.pi * 1.2**2 * 300.0, 12.0])
    windows = np.full((2, n, n), truth[4])
    render_blobs(windows[0], truth[None, :2], truth[2:3], np.array([300.0]))
    windows[0] += rng.standard_normal((n, n)) * 0.5
    windows[1] = windows[0]
    weight = np.ones((2, n, n), bool)
    weight[:, 4:7, 4:7] = False                            # a clipped core
    weight[:, 0, :4] = False                               # a neighbour's pixels
    windows[1][~weight[1]] = rng.uniform(0, 1e4, (~weight[1]).sum())   # whatever they hold
    p0 = np.tile([5.0, 5.0, 1.0, 0.8 * truth[3], 11.0], (2, 1))
    p, ok = fit_gaussians(windows, weight, p0)
    assert ok.all()
    np.testing.assert_allclose(p[1], p[0], rtol=1e-9, atol=1e-9)
    assert np.abs(p[0, :2] - truth[:2]).max() < 0.02
    np.testing.assert_allclose(p[0, 2:], truth[2:], rtol=0.03)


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
    with pytest.raises(ShapeError, match=r"\(m, n, n\)"):
        fit_gaussians(np.zeros((2, 5, 6)), np.ones((2, 5, 6)), np.zeros((2, 5)))


def test_non_contiguous_view_works(rng):
    uv = np.array([[100.3, 50.2], [300.7, 400.4]])
    frame = _frame(rng, uv, 1.3, 160.0)
    wide = np.zeros((SHAPE[0], 2 * SHAPE[1]), np.uint8)
    wide[:, ::2] = frame
    view = wide[:, ::2]
    assert not view.flags.c_contiguous
    blobs = detect(view)
    np.testing.assert_array_equal(blobs.uv_px, detect(frame).uv_px)
    assert np.abs(_errors(blobs, uv)).max() < 0.05
    transposed = detect(np.ascontiguousarray(frame.T).T)  # a Fortran-ordered frame
    np.testing.assert_allclose(transposed.uv_px, blobs.uv_px)


def test_threshold_can_be_given(rng):
    image = _frame(rng, np.array([[100.0, 100.0], [300.0, 300.0]]), 1.2, [150.0, 40.0])
    assert len(detect(image)) == 2
    assert len(detect(image, threshold_dn=60)) == 1        # absolute DN: the faint blob stays below


def test_estimate_background(rng):
    for noise in (1.0, 2.0, 4.0):
        background, sigma = estimate_background(_frame(rng, _grid(rng), 1.0, 150.0, noise))
        assert abs(background - BACKGROUND_DN) < 0.2
        # the 8-bit rounding makes the estimate ~10 % high at 1 DN
        assert abs(sigma - math.sqrt(noise**2 + 1 / 12)) < 0.15 * noise


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.uint8, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=40)))
def test_any_small_frame_gives_consistent_blobs(image):
    blobs = detect(image)
    n = len(blobs)
    assert blobs.uv_px.shape == (n, 2) and blobs.size_px.shape == (n,) and blobs.area_px.shape == (n,)
    h, w = image.shape
    assert ((blobs.uv_px >= -0.5) & (blobs.uv_px <= [w - 0.5, h - 0.5])).all()
    assert np.isfinite(blobs.uv_px).all() and (blobs.size_px > 0).all()



# -- real blobs: imaging's disks, motion blur, saturation, defects, background ---------------

from mocaptools.imaging import BackgroundParams, PixelDefects, background_field, expose, render_disks  # noqa: E402

PSF_PX = 0.55
GAIN_DN_PER_E = 0.08


def _disk_frame(rng, centres_px, radius_px, surface_dn, noise_dn=2.0, background_dn=BACKGROUND_DN, halo=0.02):
    """A mono8 frame as the realistic simulator makes one: blurred disks (paths for streaks), halo, shot noise."""
    signal = np.zeros(SHAPE, np.float32)
    render_disks(signal, centres_px, radius_px, surface_dn, PSF_PX, halo_fraction=halo, halo_sigma_px=4.0)
    return expose(signal, rng, read_noise_dn=noise_dn, gain_dn_per_e=GAIN_DN_PER_E, background_dn=background_dn)


def _surface(radius_px, times_saturation):
    """Surface brightness whose blurred disk peaks at this many times the headroom to 255."""
    probe = np.zeros((41, 41))
    render_disks(probe, [[20.0, 20.0]], radius_px, 1.0, PSF_PX)
    return times_saturation * (255.0 - BACKGROUND_DN) / probe.max()


def _paths(rng, uv_px, length_px):
    k = int(math.ceil(length_px / 0.25)) + 1
    angle = rng.uniform(0, math.pi, len(uv_px))
    d = np.stack([np.cos(angle), np.sin(angle)], axis=1) * length_px
    return uv_px[:, None, :] + np.linspace(-0.5, 0.5, k)[None, :, None] * d[:, None, :]


def _systematic(rng, make_frame, uv_px, repeats=3):
    """Errors (repeats, n, 2) of the nearest detection to each true centre over noise draws."""
    errors = []
    for _ in range(repeats):
        found = detect_centres(make_frame())
        assert len(found) == len(uv_px)
        errors.append(_errors(Blobs(found, *([np.zeros(len(found))] * 8)), uv_px))
    return np.array(errors)


@pytest.mark.parametrize("radius_px, times_saturation", [(1.0, 3.0), (2.0, 15.0), (4.0, 3.0), (8.0, 15.0)])
def test_saturated_disks_are_centred(rng, radius_px, times_saturation):
    uv = _grid(rng, spacing=70)
    surface = _surface(radius_px, times_saturation)
    errors = _systematic(rng, lambda: _disk_frame(rng, uv, radius_px, surface, noise_dn=1.0), uv)
    image = _disk_frame(rng, uv, radius_px, surface)
    assert (image == 255).sum() >= len(uv)                          # saturated indeed
    assert np.abs(errors.mean(axis=(0, 1))).max() < 0.01            # no bias over phases
    assert np.abs(errors.mean(axis=0)).max() < 0.05                 # nor at any phase (3 draws' mean)


@pytest.mark.parametrize("radius_px, times_saturation, length_px", [(1.0, 0.6, 3.0), (2.0, 0.6, 8.0),
                                                                     (2.0, 3.0, 3.0), (4.0, 15.0, 8.0)])
def test_streaks_are_one_blob_at_mid_exposure(rng, radius_px, times_saturation, length_px):
    uv = _grid(rng, spacing=70)
    surface = _surface(radius_px, times_saturation)
    paths = _paths(rng, uv, length_px)
    errors = _systematic(rng, lambda: _disk_frame(rng, paths, radius_px, surface, noise_dn=1.0), uv)
    assert np.abs(errors.mean(axis=(0, 1))).max() < 0.01          # no bias over phases and orientations
    assert np.abs(errors.mean(axis=0)).max() < 0.05               # nor at any (3 draws' mean)
    blobs = detect(_disk_frame(rng, paths, radius_px, surface))
    assert len(blobs) == len(uv)
    if length_px >= 8.0:
        assert blobs.streak.mean() > 0.9


def test_defects_are_never_blobs(rng):
    for _ in range(5):
        image = _disk_frame(rng, np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        PixelDefects.random(rng, SHAPE, 80, 10, hot_dn=(30, 255)).apply(image)
        image[300, 200:202] = 255                                   # two stuck pixels side by side
        image[100, 100], image[101, 100] = 255, 120
        assert len(detect(image)) == 0


def test_hot_pixel_beside_a_blob_does_not_move_it(rng):
    for radius_px, times in [(0.5, 0.6), (1.0, 0.6), (2.0, 0.6)]:
        surface = _surface(radius_px, times)
        for _ in range(10):
            uv = np.array([[150.0, 150.0]]) + rng.uniform(-0.5, 0.5, 2)
            image = _disk_frame(rng, uv, radius_px, surface)
            before = detect_centres(image)
            angle = rng.uniform(0, 2 * math.pi)
            reach = radius_px + 1.5 * PSF_PX + 0.7                  # just outside the blob's region
            v, u = int(round(uv[0, 1] + reach * math.sin(angle))), int(round(uv[0, 0] + reach * math.cos(angle)))
            image[v, u] = min(255, int(image[v, u]) + int(rng.integers(60, 231)))
            after = detect_centres(image)
            assert len(before) == len(after) == 1
            assert np.abs(after - before).max() < 0.02


def test_small_faint_markers_are_found(rng):
    uv = _grid(rng)
    surface = _surface(0.4, 0.2)                                     # ~50 DN above the background
    blobs = detect(_disk_frame(rng, uv, 0.4, surface))
    assert len(blobs) == len(uv)
    assert np.sqrt(np.mean(_errors(blobs, uv) ** 2)) < 0.06


def test_varying_background_neither_floods_nor_hides_blobs(rng):
    params = BackgroundParams(level_dn=12.0, vignetting=0.5, glow_dn=28.0, glow_u=0.8, glow_v=0.2, glow_sigma=0.3)
    field = background_field(SHAPE, 0.0, params)
    assert field.min() < 8 and field.max() > 35
    uv = _grid(rng)
    image = _disk_frame(rng, uv, 0.6, _surface(0.6, 0.25), background_dn=field)
    blobs = detect(image)
    assert len(blobs) == len(uv)
    assert np.abs(_errors(blobs, uv)).max() < 0.15
    # one threshold for the whole frame would flood the glow and lose the markers in it
    background, noise = estimate_background(image)
    assert len(detect(image, threshold_dn=background + 5.5 * noise)) < 0.5 * len(uv)


@pytest.mark.parametrize("radius_px, times_saturation", [(4.0, 0.6), (6.0, 15.0), (10.0, 15.0)])
def test_touching_disks_are_split(rng, radius_px, times_saturation):
    surface = _surface(radius_px, times_saturation)
    sigma = math.sqrt(PSF_PX**2 + radius_px**2 / 4)
    for d_sigmas in (4.0, 5.0):
        centre = np.array([250.0, 260.0]) + rng.uniform(-0.5, 0.5, 2)
        angle = rng.uniform(0, math.pi)
        offset = 0.5 * d_sigmas * sigma * np.array([math.cos(angle), math.sin(angle)])
        truth = np.array([centre - offset, centre + offset])
        found = detect_centres(_disk_frame(rng, truth, radius_px, surface))
        assert len(found) == 2
        dist, _ = cKDTree(found).query(truth)
        assert dist.max() < 0.3
