"""Elongated regions: streaks are one blob at mid-exposure, touching pairs are split."""

import math

import numpy as np
import pytest
import blob_frames as bf
from blob_frames import PSF_PX
from scipy.spatial import cKDTree

from mocaptools.detection.pairs import AxisProfile, is_touching_pair, major_axis, moment_eigenvalues
from mocaptools.detection import detect, detect_centres


def test_merged_pair_is_split_and_streak_kept(rng):
    pair = np.array([[200.0, 200.0], [204.0, 202.0]])      # 4.5 px apart, sigma 1: one region
    image = bf.gaussian_frame(rng, pair, 1.0, 150.0)
    split = detect(image)
    assert len(split) == 2 and split.fitted.all()
    assert np.abs(bf.errors(split, pair)).max() < 0.06               # each marker where it is
    assert len(detect(image, fit="never")) == 0                   # without fits: rejected, not merged
    loose = detect(image, max_elongation=10.0)
    assert len(loose) == 1 and loose.elongation[0] > 2.0
    # motion blur: one marker, reported at the middle of its path
    streak = np.column_stack([np.linspace(100, 112, 13), np.full(13, 300.4)])
    blobs = detect(bf.gaussian_frame(rng, streak, 1.0, 60.0))
    assert len(blobs) == 1 and blobs.streak[0] and blobs.elongation[0] > 3.0
    assert np.abs(blobs.uv_px[0] - [106.0, 300.4]).max() < 0.05


@pytest.mark.parametrize("radius_px, times_saturation, length_px", [(1.0, 0.6, 3.0), (2.0, 0.6, 8.0),
                                                                     (2.0, 3.0, 3.0), (4.0, 15.0, 8.0)])
def test_streaks_are_one_blob_at_mid_exposure(rng, radius_px, times_saturation, length_px):
    uv = bf.grid(rng, spacing=70)
    surface = bf.surface(radius_px, times_saturation)
    paths = bf.paths(rng, uv, length_px)
    errors = bf.systematic(rng, lambda: bf.disk_frame(rng, paths, radius_px, surface, noise_dn=1.0), uv)
    assert np.abs(errors.mean(axis=(0, 1))).max() < 0.01          # no bias over phases and orientations
    assert np.abs(errors.mean(axis=0)).max() < 0.05               # nor at any (3 draws' mean)
    blobs = detect(bf.disk_frame(rng, paths, radius_px, surface))
    assert len(blobs) == len(uv)
    if length_px >= 8.0:
        assert blobs.streak.mean() > 0.9


@pytest.mark.parametrize("radius_px, times_saturation", [(4.0, 0.6), (6.0, 15.0), (10.0, 15.0)])
def test_touching_disks_are_split(rng, radius_px, times_saturation):
    surface = bf.surface(radius_px, times_saturation)
    sigma = math.sqrt(PSF_PX**2 + radius_px**2 / 4)
    for d_sigmas in (4.0, 5.0):
        centre = np.array([250.0, 260.0]) + rng.uniform(-0.5, 0.5, 2)
        angle = rng.uniform(0, math.pi)
        offset = 0.5 * d_sigmas * sigma * np.array([math.cos(angle), math.sin(angle)])
        truth = np.array([centre - offset, centre + offset])
        found = detect_centres(bf.disk_frame(rng, truth, radius_px, surface))
        assert len(found) == 2
        dist, _ = cKDTree(found).query(truth)
        assert dist.max() < 0.3


def test_moment_eigenvalues_and_major_axis():
    angle = math.radians(30.0)
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moments = rotation @ np.diag([9.0, 1.0]) @ rotation.T
    l_big, l_small = moment_eigenvalues(moments[0, 0], moments[1, 1], moments[0, 1])
    assert l_big == pytest.approx(9.0) and l_small == pytest.approx(1.0)
    eu, ev = major_axis(moments[0, 0], moments[1, 1], moments[0, 1], l_big)
    assert eu * math.cos(angle) + ev * math.sin(angle) == pytest.approx(1.0)
    assert major_axis(4.0, 1.0, 0.0, 4.0) == (1.0, 0.0) and major_axis(1.0, 4.0, 0.0, 4.0) == (0.0, 1.0)


def test_a_dip_or_a_skew_makes_a_pair_a_flat_symmetric_profile_a_streak():
    assert not is_touching_pair(AxisProfile(0.0, 1.0), 2.0)
    assert is_touching_pair(AxisProfile(0.0, 0.5), 2.0)
    assert is_touching_pair(AxisProfile(0.8, 1.0), 2.0)
    # beyond 4 excess variances the cut falls: a long faint streak broken by noise stays a streak
    assert not is_touching_pair(AxisProfile(0.0, 0.5), 4.0)
