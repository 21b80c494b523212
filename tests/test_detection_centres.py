"""Sub-pixel centres of single blobs: Gaussian fits near the Cramer-Rao bound, saturated disks centred."""

import math

import numpy as np
import pytest
import blob_frames as bf

from mocaptools.detection.centres import saturated_start
from mocaptools.detection.table import SATURATED_DN, THRESHOLD_SIGMAS
from mocaptools.detection import detect


@pytest.mark.slow
@pytest.mark.parametrize("sigma_px", [0.8, 1.5, 2.5])
def test_centres_match_ground_truth_near_the_cramer_rao_bound(rng, sigma_px):
    peak, noise = 150.0, 2.0
    errors, bound = [], []
    for _ in range(3):
        uv = bf.grid(rng)
        blobs = detect(bf.gaussian_frame(rng, uv, sigma_px, peak, noise))
        assert len(blobs) == len(uv)
        errors.append(bf.errors(blobs, uv))
        bound.append(bf.crb_per_axis(uv, sigma_px, peak, math.sqrt(noise**2 + 1 / 12)))
    errors, bound = np.concatenate(errors), np.concatenate(bound)
    assert np.abs(errors).max() < 0.06                      # every blob well under 0.1 px
    rms, crb = np.sqrt(np.mean(errors**2)), np.sqrt(np.mean(bound))
    assert rms < 1.5 * crb, (rms, crb)
    assert abs(errors.mean()) < 0.003                       # no overall bias


def test_fit_beats_the_centroid(rng):
    uv = bf.grid(rng)
    image = bf.gaussian_frame(rng, uv, 1.0, 150.0, 2.0)
    fitted = np.sqrt(np.mean(bf.errors(detect(image, fit="always"), uv) ** 2))
    centroid = np.sqrt(np.mean(bf.errors(detect(image, fit="never"), uv) ** 2))
    assert fitted < 0.6 * centroid
    assert not detect(image, fit="never").fitted.any()


def test_saturated_blob_is_found_with_small_error(rng):
    uv = np.array([[200.3, 150.7]])
    image = bf.gaussian_frame(rng, uv, 1.5, 1500.0)
    assert (image == 255).sum() >= 9
    blobs = detect(image)
    assert len(blobs) == 1 and blobs.saturated[0] and blobs.fitted[0]
    assert np.abs(blobs.uv_px - uv).max() < 0.03
    assert blobs.peak_dn[0] > 255                          # fitted through the clipped core


@pytest.mark.parametrize("radius_px, times_saturation", [(1.0, 3.0), (2.0, 15.0), (4.0, 3.0), (8.0, 15.0)])
def test_saturated_disks_are_centred(rng, radius_px, times_saturation):
    uv = bf.grid(rng, spacing=70)
    surface = bf.surface(radius_px, times_saturation)
    errors = bf.systematic(rng, lambda: bf.disk_frame(rng, uv, radius_px, surface, noise_dn=1.0), uv)
    image = bf.disk_frame(rng, uv, radius_px, surface)
    assert (image == 255).sum() >= len(uv)                          # saturated indeed
    assert np.abs(errors.mean(axis=(0, 1))).max() < 0.01            # no bias over phases
    assert np.abs(errors.mean(axis=0)).max() < 0.05                 # nor at any phase (3 draws' mean)


def test_saturated_start_gives_the_sigma_and_flux_of_a_clipped_gaussian():
    sigma_px, amplitude_dn, background_dn, noise_dn = 1.5, 2000.0, 12.0, 2.0
    clip_dn = SATURATED_DN - background_dn
    threshold_dn = THRESHOLD_SIGMAS * noise_dn
    # the disks where the Gaussian is above the threshold and above the clip
    area_px = math.pi * 2 * sigma_px**2 * math.log(amplitude_dn / threshold_dn)
    n_saturated_px = math.pi * 2 * sigma_px**2 * math.log(amplitude_dn / clip_dn)
    s0, f0 = saturated_start(area_px, n_saturated_px, clip_dn, noise_dn, 8.0, 1.0, 1.0)
    assert s0 == pytest.approx(sigma_px) and f0 == pytest.approx(2 * math.pi * sigma_px**2 * amplitude_dn)
    assert saturated_start(area_px, n_saturated_px, clip_dn, noise_dn, 1.0, 1.0, 1.0)[0] == 1.0     # capped
    assert saturated_start(area_px, n_saturated_px, 5.0, noise_dn, 8.0, 0.7, 33.0) == (0.7, 33.0)  # clip too low
