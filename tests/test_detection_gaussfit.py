"""Fits of pixel-integrated Gaussians: one per window (`fit_gaussians`) and two of one width (`fit_two`)."""

import math

import numpy as np
import pytest

from mocaptools.errors import ShapeError
from mocaptools.detection.gaussfit import fit_gaussians, fit_two
from mocaptools.simulation import render_blobs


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


def test_fit_gaussians_raises_on_wrong_shapes():
    with pytest.raises(ShapeError, match=r"\(m, n, n\)"):
        fit_gaussians(np.zeros((2, 5, 6)), np.ones((2, 5, 6)), np.zeros((2, 5)))
    with pytest.raises(ShapeError, match=r"`p0` of shape \(2, 5\)"):
        fit_gaussians(np.zeros((2, 5, 5)), np.ones((2, 5, 5)), np.zeros((2, 4)))


def test_fit_two_recovers_two_touching_blobs(rng):
    background, sigma = 12.0, 1.2
    truth = np.array([[6.3, 7.8], [11.1, 9.4]])
    window = np.full((17, 19), background)
    render_blobs(window, truth, np.full(2, sigma), np.array([200.0, 120.0]))
    window += rng.standard_normal(window.shape) * 0.5
    use = np.ones(window.shape, bool)
    use[7:9, 6:8] = False                                   # pixels left out (a clipped core)
    p = np.array([6.0, 7.5, 11.5, 9.0, 1.0, 1500.0, 1500.0])
    converged, mean_sq = fit_two(window, use, p, background, 60)
    assert converged and mean_sq < 0.5
    np.testing.assert_allclose(p[:4].reshape(2, 2), truth, atol=0.03)
    np.testing.assert_allclose(p[4], sigma, rtol=0.02)
    np.testing.assert_allclose(p[5:], 2 * math.pi * sigma**2 * np.array([200.0, 120.0]), rtol=0.03)


def test_fit_two_needs_eight_pixels():
    p = np.array([1.0, 1.0, 2.0, 2.0, 1.0, 100.0, 100.0])
    converged, mean_sq = fit_two(np.zeros((3, 3)), np.eye(3, dtype=bool) | np.eye(3, k=1, dtype=bool), p, 0.0, 10)
    assert not converged and mean_sq == np.inf
