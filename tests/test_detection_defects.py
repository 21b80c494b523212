"""Sensor defects (hot and stuck pixels) are told from light through the optics."""

import math

import numpy as np
import blob_frames as bf
from blob_frames import PSF_PX, SHAPE

from mocaptools.detection.defects import drop_outliers, is_defect_pair, is_spike
from mocaptools.detection import detect, detect_centres
from mocaptools.imaging import PixelDefects
from mocaptools.simulation import BACKGROUND_DN


def test_defects_are_never_blobs(rng):
    for _ in range(5):
        image = bf.disk_frame(rng, np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        PixelDefects.random(rng, SHAPE, 80, 10, hot_dn=(30, 255)).apply(image)
        image[300, 200:202] = 255                                   # two stuck pixels side by side
        image[100, 100], image[101, 100] = 255, 120
        assert len(detect(image)) == 0


def test_hot_pixel_beside_a_blob_does_not_move_it(rng):
    for radius_px, times in [(0.5, 0.6), (1.0, 0.6), (2.0, 0.6)]:
        surface = bf.surface(radius_px, times)
        for _ in range(10):
            uv = np.array([[150.0, 150.0]]) + rng.uniform(-0.5, 0.5, 2)
            image = bf.disk_frame(rng, uv, radius_px, surface)
            before = detect_centres(image)
            angle = rng.uniform(0, 2 * math.pi)
            reach = radius_px + 1.5 * PSF_PX + 0.7                  # just outside the blob's region
            v, u = int(round(uv[0, 1] + reach * math.sin(angle))), int(round(uv[0, 0] + reach * math.cos(angle)))
            image[v, u] = min(255, int(image[v, u]) + int(rng.integers(60, 231)))
            after = detect_centres(image)
            assert len(before) == len(after) == 1
            assert np.abs(after - before).max() < 0.02


def test_a_lone_bright_pixel_is_a_spike_and_a_blob_centre_is_not(rng):
    image = np.full((9, 9), 10, np.uint8)
    image[4, 4] = 200
    assert is_spike(image, 4, 4, 10.0, 2.0)
    image[4, 5] = 120                                       # lit along its row, not along its column
    assert is_spike(image, 4, 4, 10.0, 2.0)
    blob = bf.gaussian_frame(rng, [[4.0, 4.0]], 0.6, 150.0, noise_dn=0.0, shape=(9, 9))
    assert not is_spike(blob, 4, 4, float(BACKGROUND_DN), 1.0)


def test_two_stuck_pixels_are_a_defect_pair_unless_their_ring_is_lit():
    image = np.full((8, 8), 10, np.uint8)
    image[3, 3:5] = 200
    pixels = np.array([(3 << 32) | 3, (3 << 32) | 4], np.int64)
    assert is_defect_pair(image, pixels, 10.0, 2.0)
    image[2:5, 2:6] = np.maximum(image[2:5, 2:6], 90)
    assert not is_defect_pair(image, pixels, 10.0, 2.0)


def test_drop_outliers_takes_out_the_region_pixels_standing_above_the_fit():
    n = 7
    y = np.full((n, n), 10.0)
    y[2, 3] = 100.0                                         # a hot pixel of the region
    y[0, 0] = 100.0                                         # one of another region: not judged
    wt = np.ones((n, n), bool)
    labels = np.ones((20, 20), np.int32)
    labels[5, 5] = 2
    p = np.array([3.0, 3.0, 1.0, 0.0, 10.0])                # a flat model at 10 DN
    count = drop_outliers(y, wt, p, np.zeros(n), np.zeros(n), labels, 1, 5, 5, 5, 11, 5, 11, 2.0, 0.5)
    assert count == 1 and not wt[2, 3] and wt.sum() == n * n - 1
