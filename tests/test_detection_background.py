"""A frame's background, noise and threshold levels, as the detector estimates them."""

import math

import numpy as np
import blob_frames as bf
from blob_frames import SHAPE

from mocaptools.detection.background import (BACKGROUND_STEP, TILE_PX, BackgroundMap, background_at, background_map,
                                   block_levels, estimate_background)
from mocaptools.detection import detect
from mocaptools.imaging import BackgroundParams, background_field
from mocaptools.simulation import BACKGROUND_DN


def test_estimate_background(rng):
    for noise in (1.0, 2.0, 4.0):
        background, sigma = estimate_background(bf.gaussian_frame(rng, bf.grid(rng), 1.0, 150.0, noise))
        assert abs(background - BACKGROUND_DN) < 0.2
        # the 8-bit rounding makes the estimate ~10 % high at 1 DN
        assert abs(sigma - math.sqrt(noise**2 + 1 / 12)) < 0.15 * noise


def test_varying_background_neither_floods_nor_hides_blobs(rng):
    params = BackgroundParams(level_dn=12.0, vignetting=0.5, glow_dn=28.0, glow_u=0.8, glow_v=0.2, glow_sigma=0.3)
    field = background_field(SHAPE, 0.0, params)
    assert field.min() < 8 and field.max() > 35
    uv = bf.grid(rng)
    image = bf.disk_frame(rng, uv, 0.6, bf.surface(0.6, 0.25), background_dn=field)
    blobs = detect(image)
    assert len(blobs) == len(uv)
    assert np.abs(bf.errors(blobs, uv)).max() < 0.15
    # one threshold for the whole frame would flood the glow and lose the markers in it
    background, noise = estimate_background(image)
    assert len(detect(image, threshold_dn=background + 5.5 * noise)) < 0.5 * len(uv)


def _map(image):
    h, w = image.shape
    n_tiles = ((h + TILE_PX - 1) // TILE_PX) * ((w + TILE_PX - 1) // TILE_PX)
    segment_max = np.empty(((h + 7) // 8, (w + TILE_PX - 1) // TILE_PX), np.uint8)
    hist = np.zeros((n_tiles, 256), np.uint16)
    return background_map(image, BACKGROUND_STEP, segment_max, hist), segment_max, hist


def test_background_map_follows_a_ramp_and_keeps_its_scratch_clean(rng):
    h, w = 200, 300
    ramp_dn = 10.0 + 30.0 * np.arange(w) / (w - 1)
    image = np.rint(ramp_dn + rng.normal(0.0, 2.0, (h, w))).clip(0, 255).astype(np.uint8)
    background, segment_max, hist = _map(image)
    assert background.tiles_dn.shape == (4, 5) and not hist.any()
    np.testing.assert_allclose(background.u_centres_px, [31.5, 95.5, 159.5, 223.5, 277.5])
    np.testing.assert_allclose(background.v_centres_px, [31.5, 95.5, 159.5, 195.5])
    expected_max = [[image[8 * b:8 * b + 8, s * TILE_PX:(s + 1) * TILE_PX].max() for s in range(5)]
                    for b in range(25)]
    np.testing.assert_array_equal(segment_max, expected_max)
    odd = rng.integers(0, 256, (203, 301)).astype(np.uint8)          # bands and segments cut by the edges
    _, odd_max, odd_hist = _map(odd)
    np.testing.assert_array_equal(odd_max, [[odd[8 * b:8 * b + 8, s * TILE_PX:(s + 1) * TILE_PX].max()
                                             for s in range(5)] for b in range(26)])
    assert not odd_hist.any()
    for u in (31.5, 100.0, 200.0, 277.5):
        assert abs(background_at(background, u, 100.0) - np.interp(u, np.arange(w), ramp_dn)) < 1.0
    flat, _, _ = _map(np.rint(12.0 + rng.normal(0.0, 2.0, (h, w))).clip(0, 255).astype(np.uint8))
    assert abs(flat.noise_dn - math.sqrt(4.0 + 1 / 12)) < 0.3


def test_block_levels_from_the_map_and_fixed():
    background = BackgroundMap(np.array([[10.0, 30.0]]), np.array([31.5, 95.5]), np.array([31.5]), 2.0)
    segment_max = np.zeros((8, 2), np.uint8)
    levels = block_levels(background, 64, 128, 11.0, math.nan, segment_max)
    u_px = np.arange(16) * 8 + 3.5
    expected = np.floor(np.interp(u_px, [31.5, 95.5], [10.0, 30.0]) + 11.0)
    np.testing.assert_array_equal(levels.level_dn, np.tile(expected, (8, 1)))
    np.testing.assert_array_equal(levels.band_min_dn, np.tile([expected[:8].min(), expected[8:].min()], (8, 1)))
    assert np.shares_memory(levels.segment_max_dn, segment_max)
    fixed = block_levels(background, 64, 128, 11.0, 60.7, segment_max)
    assert (fixed.level_dn == 60).all() and (fixed.band_min_dn == 60).all()
    assert (block_levels(background, 64, 128, 11.0, 400.0, segment_max).level_dn == 255).all()
