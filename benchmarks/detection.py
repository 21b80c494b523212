"""Accuracy and speed of ``mocaptools.detection.detect`` against the Cramer-Rao bound.

For each blob sigma and noise level, frames of 512 x 528 pixels carry a grid of
isolated blobs (60 px apart) at random sub-pixel positions, rendered as the
simulator does: ``render_blobs`` on a 12 DN background, Gaussian read noise,
clipped and rounded to uint8. Each set of positions is rendered with several
independent noise draws, which separates the random error from the systematic
one (the error that depends on where the centre falls within its pixel).

Columns, per axis (u and v pooled), in pixels:

- ``rms``: root-mean-square error of the centre.
- ``bias``: the systematic part, the RMS over positions of the error averaged
  over the noise draws (with the averaged noise's share taken out). The mean
  signed error over random positions is ~0 for every method and is not shown.
- ``crb``: the Cramer-Rao bound, from the Fisher information of the
  pixel-integrated Gaussian with unknown u, v, sigma, amplitude and background
  (sigma unknown, as our fit estimates it), under Gaussian noise of variance
  ``read_noise**2 + 1/12`` (the 8-bit rounding counted as noise), averaged over
  the same positions. ``crb_s`` is the same with sigma known, for reference.
- ``ours``: ``detect`` with its defaults (``detect_centres`` gives the same centres); ``cc``: the plain centroid of the
  thresholded region from ``cv2.connectedComponentsWithStats`` (no background
  subtraction, no intensity weights), with the same threshold.

Run ``python benchmarks/detection.py [--trials N]``.
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.special import erf

from mocaptools.detection import detect, detect_centres, estimate_background
from mocaptools.simulation import BACKGROUND_DN, IMAGE_HEIGHT, IMAGE_WIDTH, render_blobs

SIGMAS_PX = (0.6, 0.8, 1.0, 1.5, 2.0, 3.0)
NOISES_DN = (1.0, 2.0, 4.0)
PEAK_DN = 150.0
LOW_PEAK_DN = 40.0
LOW_NOISE_DN = 2.0
SPACING_PX = 60
REPEATS = 4                      # noise draws per set of positions
MATCH_PX = 1.5


def grid_centres() -> np.ndarray:
    gu, gv = np.meshgrid(np.arange(40, IMAGE_WIDTH - 30, SPACING_PX),
                         np.arange(40, IMAGE_HEIGHT - 30, SPACING_PX))
    return np.column_stack([gu.ravel(), gv.ravel()]).astype(float)


def render(rng: np.random.Generator, uv_px: np.ndarray, sigma_px, peak_dn, noise_dn: float) -> np.ndarray:
    """One mono8 frame, as ``simulation._render_frame`` makes it."""
    image = rng.standard_normal((IMAGE_HEIGHT, IMAGE_WIDTH), dtype=np.float32)
    image *= noise_dn
    image += BACKGROUND_DN
    n = len(uv_px)
    render_blobs(image, uv_px, np.broadcast_to(sigma_px, (n,)), np.broadcast_to(peak_dn, (n,)))
    np.clip(image, 0, 255, out=image)
    return np.rint(image).astype(np.uint8)


def crb_per_axis(uv_px: np.ndarray, sigma_px: float, peak_dn: float, noise_dn: float,
                 sigma_known: bool = False) -> np.ndarray:
    """Cramer-Rao variances of u and v, (n, 2), for blobs at ``uv_px``.

    Parameters: u, v, [sigma,] amplitude, background; Gaussian noise ``noise_dn``
    per pixel. The derivatives are central differences of the exact pixel
    integrals (independent of the detector's analytic ones).
    """
    half = int(math.ceil(5 * sigma_px)) + 4
    out = np.empty((len(uv_px), 2))

    def model(params, j, i):
        u, v, s, a, b = params
        k = 1.0 / (math.sqrt(2) * s)
        eu = np.diff(erf((np.arange(j[0], j[-1] + 2) - 0.5 - u) * k))
        ev = np.diff(erf((np.arange(i[0], i[-1] + 2) - 0.5 - v) * k))
        return b + a * 2 * math.pi * s * s / 4.0 * np.outer(ev, eu)

    for n, (u, v) in enumerate(uv_px):
        j = np.arange(round(u) - half, round(u) + half + 1)
        i = np.arange(round(v) - half, round(v) + half + 1)
        p = np.array([u, v, sigma_px, peak_dn, BACKGROUND_DN])
        steps = np.array([1e-4, 1e-4, 1e-4, 1e-3, 1e-3])
        cols = []
        for k in range(5):
            if sigma_known and k == 2:
                continue
            dp = np.zeros(5)
            dp[k] = steps[k]
            cols.append(((model(p + dp, j, i) - model(p - dp, j, i)) / (2 * steps[k])).ravel())
        jac = np.stack(cols, axis=1)
        cov = np.linalg.inv(jac.T @ jac / noise_dn**2)
        out[n] = cov[0, 0], cov[1, 1]
    return out


def plain_centroids(image: np.ndarray) -> np.ndarray:
    """Centroids of the thresholded regions, cv2's components (no background subtraction)."""
    background, noise = estimate_background(image)
    level = int(math.floor(background + 5.5 * noise))
    _, binary = cv2.threshold(image, level, 255, cv2.THRESH_BINARY)
    n, _, stats, centroids = cv2.connectedComponentsWithStats(binary, connectivity=8)
    keep = stats[1:, cv2.CC_STAT_AREA] >= 2
    return centroids[1:][keep]


def match(found_px: np.ndarray, true_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Error (n, 2) of the nearest detection to each true centre, and whether one was within MATCH_PX."""
    if len(found_px) == 0:
        return np.full(true_px.shape, np.nan), np.zeros(len(true_px), dtype=bool)
    dist, idx = cKDTree(found_px).query(true_px)
    ok = dist < MATCH_PX
    err = found_px[idx] - true_px
    err[~ok] = np.nan
    return err, ok


def error_stats(err: np.ndarray) -> tuple[float, float]:
    """``err`` (sets, repeats, blobs, 2) with NaN for misses -> (rms, systematic rms) per axis."""
    rms = float(np.sqrt(np.nanmean(err**2)))
    found = np.isfinite(err)
    n_rep = found.sum(axis=1)                                               # (sets, blobs, 2)
    good = n_rep >= 2
    filled = np.where(found, err, 0.0)
    mean = filled.sum(axis=1)[good] / n_rep[good]
    var = (np.where(found, err - filled.sum(axis=1, keepdims=True) / np.maximum(n_rep, 1)[:, None], 0.0) ** 2
           ).sum(axis=1)[good] / (n_rep[good] - 1)
    sys2 = np.mean(mean**2 - var / n_rep[good])
    return rms, float(math.sqrt(max(sys2, 0.0)))


def run_case(rng, sigma_px: float, peak_dn: float, noise_dn: float, trials: int) -> dict:
    base = grid_centres()
    n_blobs = len(base)
    ours = np.full((trials, REPEATS, n_blobs, 2), np.nan)
    plain = np.full_like(ours, np.nan)
    crb = np.empty((trials, n_blobs, 2))
    crb_s = np.empty((trials, n_blobs, 2))
    noise_eff = math.sqrt(noise_dn**2 + 1.0 / 12.0)
    for t in range(trials):
        uv = base + rng.uniform(-0.5, 0.5, base.shape)
        crb[t] = crb_per_axis(uv, sigma_px, peak_dn, noise_eff)
        crb_s[t] = crb_per_axis(uv, sigma_px, peak_dn, noise_eff, sigma_known=True)
        for r in range(REPEATS):
            image = render(rng, uv, sigma_px, peak_dn, noise_dn)
            ours[t, r], _ = match(detect(image).uv_px, uv)
            plain[t, r], _ = match(plain_centroids(image), uv)
    ours_rms, ours_sys = error_stats(ours)
    plain_rms, plain_sys = error_stats(plain)
    return {
        "found": float(np.mean(np.isfinite(ours[..., 0]))),
        "ours_rms": ours_rms, "ours_sys": ours_sys, "cc_rms": plain_rms, "cc_sys": plain_sys,
        "crb": float(np.sqrt(np.mean(crb))), "crb_s": float(np.sqrt(np.mean(crb_s))),
    }


def time_frame(rng, repeats: int = 200) -> dict:
    """Milliseconds per 512 x 528 frame with 30 blobs, one thread."""
    cv2.setNumThreads(1)
    uv = grid_centres()[rng.permutation(len(grid_centres()))[:30]] + rng.uniform(-0.5, 0.5, (30, 2))
    image = render(rng, uv, rng.uniform(0.8, 2.5, 30), rng.uniform(120, 250, 30), 2.0)
    out = {}
    for name, fn in [("detect (fit=auto)", lambda: detect(image)),
                     ("detect_centres (fit=auto)", lambda: detect_centres(image)),
                     ("detect (fit=never)", lambda: detect(image, fit="never")),
                     ("cv2 components centroid", lambda: plain_centroids(image))]:
        fn()
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        out[name] = (time.perf_counter() - t0) / repeats * 1e3
    out["blobs found"] = len(detect(image))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=6,
                        help=f"sets of random positions per case, each {REPEATS} noise draws of "
                             f"{len(grid_centres())} blobs (default 6)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    cases = [(s, PEAK_DN, n) for n in NOISES_DN for s in SIGMAS_PX]
    cases += [(s, LOW_PEAK_DN, LOW_NOISE_DN) for s in SIGMAS_PX]
    n_blobs = args.trials * REPEATS * len(grid_centres())
    print(f"isolated blobs, {n_blobs} per case; errors per axis in px; crb: sigma unknown "
          f"(crb_s: sigma known); noise for the bound = sqrt(read^2 + 1/12)")
    header = (f"{'sigma':>5} {'noise':>5} {'peak':>5} {'found':>6} | {'ours rms':>8} {'bias':>7} | "
              f"{'cc rms':>7} {'bias':>7} | {'crb':>7} {'crb_s':>7} | {'ours/crb':>8} {'cc/crb':>7}")
    print(header)
    print("-" * len(header))
    for sigma, peak, noise in cases:
        r = run_case(rng, sigma, peak, noise, args.trials)
        print(f"{sigma:5.1f} {noise:5.1f} {peak:5.0f} {100 * r['found']:5.1f}% | {r['ours_rms']:8.4f} "
              f"{r['ours_sys']:7.4f} | {r['cc_rms']:7.4f} {r['cc_sys']:7.4f} | {r['crb']:7.4f} "
              f"{r['crb_s']:7.4f} | {r['ours_rms'] / r['crb']:8.2f} {r['cc_rms'] / r['crb']:7.1f}")
    print()
    print("speed, 512 x 528 frame, 30 blobs (sigma 0.8-2.5 px, peak 120-250 DN), one thread:")
    for name, value in time_frame(rng).items():
        print(f"  {name:<26} {value:.3f} ms" if isinstance(value, float) else f"  {name:<26} {value}")


if __name__ == "__main__":
    main()
