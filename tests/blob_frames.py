"""Frames with blobs of known centres, for the tests of detection and its modules.

Two kinds: Gaussian blobs as the ideal simulator draws them (`gaussian_frame`),
and disks, streaks and saturation as the realistic one does (`disk_frame`, by
`mocaptools.imaging`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from mocaptools.detection import Blobs, detect_centres
from mocaptools.imaging import expose, render_disks
from mocaptools.simulation import BACKGROUND_DN, IMAGE_HEIGHT, IMAGE_WIDTH, render_blobs

SHAPE = (IMAGE_HEIGHT, IMAGE_WIDTH)
PSF_PX = 0.55
GAIN_DN_PER_E = 0.08


def gaussian_frame(rng, uv_px, sigma_px, peak_dn, noise_dn=2.0, shape=SHAPE):
    """A mono8 frame made as the simulator makes one (background, read noise, clip, round)."""
    image = rng.standard_normal(shape, dtype=np.float32) * np.float32(noise_dn) + np.float32(BACKGROUND_DN)
    uv_px = np.atleast_2d(np.asarray(uv_px, dtype=float))
    n = len(uv_px)
    render_blobs(image, uv_px, np.broadcast_to(sigma_px, (n,)), np.broadcast_to(peak_dn, (n,)))
    np.clip(image, 0, 255, out=image)
    return np.rint(image).astype(np.uint8)


def grid(rng, spacing=60):
    """Blob centres on a grid over the frame, each moved by up to half a pixel, (n, 2)."""
    gu, gv = np.meshgrid(np.arange(40, IMAGE_WIDTH - 30, spacing), np.arange(40, IMAGE_HEIGHT - 30, spacing))
    base = np.column_stack([gu.ravel(), gv.ravel()]).astype(float)
    return base + rng.uniform(-0.5, 0.5, base.shape)


def errors(blobs, uv_true):
    """Error of the nearest detection to each true centre, (n, 2)."""
    _, idx = cKDTree(blobs.uv_px).query(uv_true)
    return blobs.uv_px[idx] - uv_true


def crb_per_axis(uv_px, sigma_px, peak_dn, noise_dn):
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


def disk_frame(rng, centres_px, radius_px, surface_dn, noise_dn=2.0, background_dn=BACKGROUND_DN, halo=0.02):
    """A mono8 frame as the realistic simulator makes one: blurred disks (paths for streaks), halo, shot noise."""
    signal = np.zeros(SHAPE, np.float32)
    render_disks(signal, centres_px, radius_px, surface_dn, PSF_PX, halo_fraction=halo, halo_sigma_px=4.0)
    return expose(signal, rng, read_noise_dn=noise_dn, gain_dn_per_e=GAIN_DN_PER_E, background_dn=background_dn)


def surface(radius_px, times_saturation):
    """Surface brightness whose blurred disk peaks at this many times the headroom to 255."""
    probe = np.zeros((41, 41))
    render_disks(probe, [[20.0, 20.0]], radius_px, 1.0, PSF_PX)
    return times_saturation * (255.0 - BACKGROUND_DN) / probe.max()


def paths(rng, uv_px, length_px):
    """Straight paths of ``length_px`` at random orientations centred on ``uv_px``, (n, k, 2)."""
    k = int(math.ceil(length_px / 0.25)) + 1
    angle = rng.uniform(0, math.pi, len(uv_px))
    d = np.stack([np.cos(angle), np.sin(angle)], axis=1) * length_px
    return uv_px[:, None, :] + np.linspace(-0.5, 0.5, k)[None, :, None] * d[:, None, :]


def systematic(rng, make_frame, uv_px, repeats=3):
    """Errors (repeats, n, 2) of the nearest detection to each true centre over noise draws."""
    out = []
    for _ in range(repeats):
        found = detect_centres(make_frame())
        assert len(found) == len(uv_px)
        out.append(errors(Blobs(found, *([np.zeros(len(found))] * 8)), uv_px))
    return np.array(out)
