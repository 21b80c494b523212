"""Regions of a frame: labelled once each, measured, and rejected by area."""

import numpy as np
import blob_frames as bf
from blob_frames import SHAPE

from mocaptools.detection.background import BACKGROUND_STEP, TILE_PX, background_map, block_levels
from mocaptools.detection.regions import clear_labels, find_blobs, label_regions
from mocaptools.detection.table import (BLOB_U_PX, BLOB_V_PX, DEFECT_LABEL, FIT_AUTO, REGION_AREA_PX, REGION_U_PX,
                                  REGION_V_PX, THRESHOLD_SIGMAS)
from mocaptools.detection import detect


def test_too_small_and_too_big_regions_are_rejected(rng):
    image = bf.gaussian_frame(rng, np.zeros((0, 2)), 1.0, 100.0)
    image[100, 100] = 200                                  # a hot pixel
    yy, xx = np.mgrid[: SHAPE[0], : SHAPE[1]]
    image[(xx - 300) ** 2 + (yy - 300) ** 2 <= 25**2] = 180   # a reflection of ~2000 px
    assert len(detect(image)) == 0
    assert len(detect(image, min_area_px=1)) == 0          # a lone hot pixel is a defect, whatever the area
    assert len(detect(image, max_area_px=2500)) == 1


def test_small_faint_markers_are_found(rng):
    uv = bf.grid(rng)
    surface = bf.surface(0.4, 0.2)                                     # ~50 DN above the background
    blobs = detect(bf.disk_frame(rng, uv, 0.4, surface))
    assert len(blobs) == len(uv)
    assert np.sqrt(np.mean(bf.errors(blobs, uv) ** 2)) < 0.06


def _levels(image):
    h, w = image.shape
    n_tiles = ((h + TILE_PX - 1) // TILE_PX) * ((w + TILE_PX - 1) // TILE_PX)
    segment_max = np.empty(((h + 7) // 8, (w + TILE_PX - 1) // TILE_PX), np.uint8)
    background = background_map(image, BACKGROUND_STEP, segment_max, np.zeros((n_tiles, 256), np.uint16))
    return background, block_levels(background, h, w, THRESHOLD_SIGMAS * background.noise_dn, np.nan, segment_max)


def test_label_regions_labels_each_region_once_and_clear_labels_undoes_it():
    for width in (72, 75):                                  # rows searched 8 pixels at a time, and pixel by pixel
        image = np.full((40, width), 10, np.uint8)
        image[5:8, 5:8] = 100                               # 9 pixels
        image[20:22, 60:66] = 120                           # 12 pixels
        image[30, 30] = 200                                 # a lone hot pixel: a defect
        background, thresholds = _levels(image)
        labels = np.zeros(image.shape, np.int32)
        stack = np.empty(image.size, np.int64)
        found = label_regions(image, thresholds, background, labels, stack)
        assert found.n_regions == 3 and found.n_visited == 22
        np.testing.assert_array_equal(found.stats[:3, REGION_AREA_PX], [9, 12, 0])
        np.testing.assert_allclose(found.stats[:2, [REGION_U_PX, REGION_V_PX]], [[6.0, 6.0], [62.5, 20.5]])
        assert (labels[5:8, 5:8] == 1).all() and (labels[20:22, 60:66] == 2).all()
        assert labels[30, 30] == DEFECT_LABEL and (labels != 0).sum() == 22
        clear_labels(labels, stack, found.n_visited)
        assert not labels.any()
        blobs = find_blobs(image, thresholds, background, 2, 1500, 1.5, FIT_AUTO, labels, stack)
        assert len(blobs.candidates) == 0 and blobs.n_visited == 22
        np.testing.assert_allclose(blobs.blobs[:, [BLOB_U_PX, BLOB_V_PX]], [[6.0, 6.0], [62.5, 20.5]], atol=1e-3)
        clear_labels(labels, stack, blobs.n_visited)
