import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from mocaptools.errors import ShapeError
from mocaptools.imaging import BackgroundParams, PixelDefects, background_field, expose, render_disks


def _moments(image):
    v, u = np.mgrid[:image.shape[0], :image.shape[1]]
    flux = image.sum()
    return flux, (image * u).sum() / flux, (image * v).sum() / flux


def _brute_force(shape, u, v, radius, peak, sigma, ss=24):
    """The same image by supersampling: disk coverage on a fine grid, Gaussian blur, binning."""
    h, w = shape
    x = (np.arange(w * ss) + 0.5) / ss - 0.5
    y = (np.arange(h * ss) + 0.5) / ss - 0.5
    fine = ((x[None, :] - u) ** 2 + (y[:, None] - v) ** 2 <= radius ** 2) * float(peak)
    fine = gaussian_filter(fine, sigma * ss, mode="constant", truncate=6.0)
    return fine.reshape(h, ss, w, ss).mean(axis=(1, 3))


@pytest.mark.parametrize("radius, sigma", [(0.4, 0.6), (1.0, 0.5), (3.0, 0.6), (6.0, 0.8)])
def test_flux_and_centroid(rng, radius, sigma):
    for _ in range(3):
        u, v = rng.uniform(20, 21, 2)
        image = np.zeros((40, 42), np.float32)
        render_disks(image, [[u, v]], radius, 100.0, sigma)
        flux, cu, cv = _moments(image.astype(np.float64))
        assert abs(flux / (100.0 * math.pi * radius ** 2) - 1) < 1e-4
        assert abs(cu - u) < 0.005 and abs(cv - v) < 0.005


@pytest.mark.parametrize("radius, sigma", [(0.5, 0.6), (2.5, 0.6), (5.0, 0.7)])
def test_matches_supersampled_image(radius, sigma):
    image = np.zeros((30, 30))
    render_disks(image, [[14.3, 15.2]], radius, 200.0, sigma)
    reference = _brute_force(image.shape, 14.3, 15.2, radius, 200.0, sigma)
    assert np.abs(image - reference).max() < 0.01 * image.max()


def test_flat_top_and_symmetry():
    image = np.zeros((41, 41))
    render_disks(image, [[20.0, 20.0]], 6.0, 150.0, 0.6)
    # a plateau at the surface brightness, symmetric under flips (to rounding) and under
    # transposition (to the strips' quadrature)
    assert abs(image[20, 20] - 150.0) < 0.01
    assert abs(image[20, 23] - 150.0) < 0.1
    assert image[20, 28] < 1.0
    for other in (image[::-1], image[:, ::-1]):
        assert np.allclose(image, other, atol=1e-9)
    assert np.abs(image - image.T).max() < 1e-4 * 150.0


def test_halo_keeps_the_flux_and_spreads_it():
    plain, halo = np.zeros((60, 60)), np.zeros((60, 60))
    render_disks(plain, [[30.2, 29.6]], 2.0, 100.0, 0.6)
    render_disks(halo, [[30.2, 29.6]], 2.0, 100.0, 0.6, halo_fraction=0.05, halo_sigma_px=4.0)
    assert abs(halo.sum() - plain.sum()) < 1e-6 * plain.sum()
    # 5 % of the light moved out of the core into a broad skirt
    assert abs(halo[29:31, 30:32].sum() / plain[29:31, 30:32].sum() - 0.95) < 0.01
    assert halo[30, 40] > 0.01 and plain[30, 40] < 1e-6
    _, cu, cv = _moments(halo)
    assert abs(cu - 30.2) < 0.005 and abs(cv - 29.6) < 0.005


def test_motion_blur_is_the_mean_over_the_path():
    path = np.stack([np.linspace(20.0, 26.0, 9), np.linspace(30.0, 27.0, 9)], axis=1)
    streak = np.zeros((60, 60))
    render_disks(streak[None].reshape(60, 60), path[None], 1.5, 90.0, 0.6)
    mean = np.zeros((60, 60))
    for uv in path:
        one = np.zeros((60, 60))
        render_disks(one, uv[None], 1.5, 90.0, 0.6)
        mean += one / len(path)
    assert np.allclose(streak, mean, atol=1e-9)
    flux, cu, cv = _moments(streak)
    assert abs(flux / (90.0 * math.pi * 1.5 ** 2) - 1) < 1e-4
    assert abs(cu - 23.0) < 0.005 and abs(cv - 28.5) < 0.005      # the mid-exposure position


def test_many_disks_add_and_border_clips():
    image = np.zeros((20, 30), np.float32)
    render_disks(image, [[5.0, 5.0], [-1.0, 10.0], [100.0, 100.0]], np.array([1.0, 2.0, 1.0]), 50.0, 0.6)
    alone = np.zeros((20, 30), np.float32)
    render_disks(alone, [[5.0, 5.0]], 1.0, 50.0, 0.6)
    flux_left = image.sum() - alone.sum()
    # the disk on the border shows about its inner half; the one far outside nothing
    assert 0.2 * 50 * math.pi * 4 < flux_left < 0.5 * 50 * math.pi * 4
    assert np.allclose(image[:, 15:], alone[:, 15:])


def test_render_errors():
    with pytest.raises(ShapeError, match="image"):
        render_disks(np.zeros((4, 4), np.uint8), [[1.0, 1.0]], 1.0, 1.0, 0.6)
    with pytest.raises(ShapeError, match="centres_px"):
        render_disks(np.zeros((4, 4)), [[1.0, 1.0, 1.0]], 1.0, 1.0, 0.6)
    with pytest.raises(ShapeError, match="radius_px"):
        render_disks(np.zeros((4, 4)), [[1.0, 1.0]], [1.0, 2.0], 1.0, 0.6)
    with pytest.raises(ValueError, match="radius_px"):
        render_disks(np.zeros((4, 4)), [[1.0, 1.0]], 0.0, 1.0, 0.6)
    with pytest.raises(ValueError, match="halo_fraction"):
        render_disks(np.zeros((4, 4)), [[1.0, 1.0]], 1.0, 1.0, 0.6, halo_fraction=1.5)
    image = np.zeros((4, 4))
    render_disks(image, np.zeros((0, 2)), np.zeros(0), np.zeros(0), 0.6)
    assert not image.any()


def test_expose_noise_saturation_and_background(rng):
    signal = np.zeros((200, 300), np.float32)
    signal[:, 150:] = 100.0
    signal[:10, :10] = 1000.0
    frame = expose(signal, rng, read_noise_dn=2.0, gain_dn_per_e=0.5, background_dn=12.0)
    assert frame.dtype == np.uint8 and frame.shape == (200, 300)
    dark, lit = frame[20:, :150].astype(float), frame[20:, 150:].astype(float)
    assert abs(dark.mean() - 12.0) < 0.05 and abs(dark.std() - math.hypot(2.0, 1 / math.sqrt(12))) < 0.1
    # shot noise: variance gain * signal on top of the read noise
    assert abs(lit.mean() - 112.0) < 0.2
    assert abs(lit.var() - (2.0 ** 2 + 0.5 * 100.0 + 1 / 12)) < 3.0
    assert np.all(frame[:10, :10] == 255)
    field = background_field((200, 300), 0.0, BackgroundParams())
    frame = expose(np.zeros((200, 300)), rng, read_noise_dn=0.0, gain_dn_per_e=0.0, background_dn=field)
    assert np.array_equal(frame, np.clip(np.rint(field), 0, 255).astype(np.uint8))


def test_expose_errors(rng):
    with pytest.raises(ShapeError, match="signal_dn"):
        expose(np.zeros(5), rng, read_noise_dn=1.0, gain_dn_per_e=0.5, background_dn=0.0)
    with pytest.raises(ShapeError, match="background_dn"):
        expose(np.zeros((4, 5)), rng, read_noise_dn=1.0, gain_dn_per_e=0.5, background_dn=np.zeros((5, 4)))
    with pytest.raises(ValueError, match="read_noise_dn"):
        expose(np.zeros((4, 5)), rng, read_noise_dn=-1.0, gain_dn_per_e=0.5, background_dn=0.0)


def test_pixel_defects(rng):
    defects = PixelDefects.random(rng, (50, 60), n_hot=20, n_stuck=5)
    assert len(defects) == 25 and defects.stuck.sum() == 5
    assert len(set(zip(defects.rows.tolist(), defects.cols.tolist()))) == 25
    assert np.all(defects.rows < 50) and np.all(defects.cols < 60)
    image = np.full((50, 60), 10, np.uint8)
    defects.apply(image)
    hot = ~defects.stuck
    assert np.array_equal(image[defects.rows[hot], defects.cols[hot]], np.minimum(10 + defects.values[hot], 255))
    assert np.all(image[defects.rows[defects.stuck], defects.cols[defects.stuck]] == 255)
    mask = np.ones((50, 60), bool)
    mask[defects.rows, defects.cols] = False
    assert np.all(image[mask] == 10)
    again = PixelDefects.from_dict(defects.to_dict())
    assert np.array_equal(again.rows, defects.rows) and np.array_equal(again.values, defects.values)
    with pytest.raises(ShapeError, match="one length"):
        PixelDefects([1, 2], [1], [50, 60], [False, True])
    with pytest.raises(ShapeError, match="uint8"):
        defects.apply(np.zeros((50, 60)))


def test_background_field_smooth_and_in_range(rng):
    for _ in range(20):
        params = BackgroundParams.random(rng)
        field = background_field((528, 512), float(rng.uniform(0, 100)), params)
        assert field.dtype == np.float32 and field.shape == (528, 512)
        assert field.min() > 3.0 and field.max() < 45.0
        assert np.abs(np.diff(field, axis=0)).max() < 0.5 and np.abs(np.diff(field, axis=1)).max() < 0.5
    params = BackgroundParams(drift=0.2, drift_period_s=40.0)
    a, b = background_field((64, 64), 0.0, params), background_field((64, 64), 10.0, params)
    assert 0.5 < np.abs(a - b).max() < params.glow_dn * 0.25
    assert np.allclose(background_field((64, 64), 3.0, params.to_dict()), background_field((64, 64), 3.0, params))
    with pytest.raises(ValueError, match="background parameters"):
        background_field((8, 8), 0.0, {"level": 3.0})
