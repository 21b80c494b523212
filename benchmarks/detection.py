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

Then the same detector on real blobs, drawn as ``imaging.render_disks`` and
``imaging.expose`` draw them (flat-top disks blurred by a 0.55 px PSF, a 2 %
halo, shot noise at 0.08 DN per electron, read noise, rounding and saturation):

- a grid of disk radius, brightness (the blurred disk's peak over the 243 DN
  between the background and saturation: 0.6 unsaturated, 3 and 15
  saturated), streak length (the disk's straight path over the exposure, at a
  random orientation; the truth is its middle, the mid-exposure position) and
  read noise. Per configuration, in pixels per axis: ``bias`` the mean error
  over all blobs (random sub-pixel phases and orientations), ``sys`` the RMS of
  the systematic error (each blob's error averaged over its noise draws, the
  averaged noise's share taken out), ``worst`` the largest systematic error
  of a blob (its noise draws' mean: it still holds their noise, ``noise``
  being the largest such mean that noise alone would give), ``rms`` the error;
- touching pairs of large disks (radius 4-10 px), their centres 3.5-5 blob
  sigmas apart: how many come out as two centres, and how well;
- hot and stuck pixels: blobs reported on frames holding only defects, and
  how far a hot pixel beside a blob moves its centre;
- a slowly varying background (``imaging.background_field``, 5-40 DN): faint
  small markers found and false blobs, with the default local threshold and
  with one global threshold (the frame's median plus 5.5 noise sigmas);
- the time of ``detect_centres`` per frame on realistic frames (disks with
  motion blur, glints, hot pixels, a varying background) against ideal ones
  (Gaussian blobs on a flat background) with the same layout.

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
from mocaptools.imaging import BackgroundParams, PixelDefects, background_field, expose, render_disks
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
    """One mono8 frame, as ``mocaptools.simulation.frames.render_frame`` makes it."""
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


# -- real blobs ------------------------------------------------------------------------

REAL_RADII_PX = (0.5, 1.0, 2.0, 4.0, 8.0)
REAL_BRIGHTNESS = (0.6, 3.0, 15.0)      # the blurred disk's peak over the headroom to saturation
REAL_STREAKS_PX = (0.0, 1.0, 3.0, 8.0)
REAL_NOISES_DN = (1.0, 3.0)
REAL_PSF_PX = 0.55
REAL_HALO = (0.02, 4.0)                 # fraction, sigma px
REAL_GAIN_DN_PER_E = 0.08
REAL_SPACING_PX = 64
REAL_REPEATS = 4
BLUR_STEP_PX = 0.25                     # one instant of the path per quarter pixel


def real_grid() -> np.ndarray:
    gu, gv = np.meshgrid(np.arange(44, IMAGE_WIDTH - 40, REAL_SPACING_PX),
                         np.arange(44, IMAGE_HEIGHT - 40, REAL_SPACING_PX))
    return np.column_stack([gu.ravel(), gv.ravel()]).astype(float)


def surface_for(radius_px: float, brightness: float) -> float:
    """The surface brightness whose still disk peaks at ``brightness`` times the headroom."""
    probe = np.zeros((41, 41))
    render_disks(probe, [[20.0, 20.0]], radius_px, 1.0, REAL_PSF_PX)
    return brightness * (255.0 - BACKGROUND_DN) / probe.max()


def streak_paths(rng, uv_px: np.ndarray, length_px: float) -> np.ndarray:
    """Straight paths of ``length_px`` at random orientations centred on ``uv_px``: (n, k, 2)."""
    if length_px <= 0:
        return uv_px[:, None, :]
    k = int(math.ceil(length_px / BLUR_STEP_PX)) + 1
    angle = rng.uniform(0.0, math.pi, len(uv_px))
    direction = np.stack([np.cos(angle), np.sin(angle)], axis=1) * length_px
    return uv_px[:, None, :] + np.linspace(-0.5, 0.5, k)[None, :, None] * direction[:, None, :]


def real_frame(rng, centres_px, radius_px, surface_dn, noise_dn: float, background_dn=BACKGROUND_DN) -> np.ndarray:
    signal = np.zeros((IMAGE_HEIGHT, IMAGE_WIDTH), np.float32)
    render_disks(signal, centres_px, radius_px, surface_dn, REAL_PSF_PX, halo_fraction=REAL_HALO[0],
                 halo_sigma_px=REAL_HALO[1])
    return expose(signal, rng, read_noise_dn=noise_dn, gain_dn_per_e=REAL_GAIN_DN_PER_E, background_dn=background_dn)


def systematic_stats(err: np.ndarray) -> dict:
    """``err`` (sets, repeats, blobs, 2), NaN for misses -> bias, sys, worst, noise, rms (per axis)."""
    found = np.isfinite(err[..., 0])
    out = {"found": float(found.mean())}
    if not found.any():
        return out | {k: math.nan for k in ("bias", "sys", "worst", "noise", "rms")}
    out["rms"] = float(np.sqrt(np.nanmean(err ** 2)))
    out["bias"] = float(np.abs(np.nanmean(err.reshape(-1, 2), axis=0)).max())
    _, out["sys"] = error_stats(err)
    n_rep = found.sum(axis=1)                                               # (sets, blobs)
    good = n_rep >= 2
    mean = np.where(found[..., None], err, 0.0).sum(axis=1)[good] / n_rep[good][:, None]
    out["worst"] = float(np.abs(mean).max())
    # the largest mean of its noise draws that noise alone would give a blob, about
    random = math.sqrt(max(out["rms"] ** 2 - out["sys"] ** 2, 0.0))
    out["noise"] = random / math.sqrt(REAL_REPEATS) * math.sqrt(2.0 * math.log(2.0 * mean.size))
    return out


def run_real_case(rng, radius_px: float, brightness: float, streak_px: float, noise_dn: float, trials: int) -> dict:
    base = real_grid()
    surface = surface_for(radius_px, brightness)
    err = np.full((trials, REAL_REPEATS, len(base), 2), np.nan)
    for t in range(trials):
        uv = base + rng.uniform(-0.5, 0.5, base.shape)
        paths = streak_paths(rng, uv, streak_px)
        for r in range(REAL_REPEATS):
            image = real_frame(rng, paths, radius_px, surface, noise_dn)
            err[t, r], _ = match(detect_centres(image), uv)
    return systematic_stats(err)


def print_real_table(rng, trials: int) -> None:
    print(f"real blobs: disks blurred by a {REAL_PSF_PX} px PSF, {REAL_HALO[0]:.0%} halo, shot noise, "
          f"{len(real_grid())} blobs x {trials} x {REAL_REPEATS} noise draws per case; px per axis")
    header = (f"{'radius':>6} {'bright':>6} {'streak':>6} {'noise':>5} {'found':>6} | {'bias':>7} {'sys':>7} "
              f"{'worst':>7} {'noise':>7} | {'rms':>7}")
    print(header)
    print("-" * len(header))
    worst_case = []
    for radius in REAL_RADII_PX:
        for brightness in REAL_BRIGHTNESS:
            for streak in REAL_STREAKS_PX:
                for noise in REAL_NOISES_DN:
                    r = run_real_case(rng, radius, brightness, streak, noise, trials)
                    print(f"{radius:6.1f} {brightness:6.1f} {streak:6.1f} {noise:5.1f} {100 * r['found']:5.1f}% | "
                          f"{r['bias']:7.4f} {r['sys']:7.4f} {r['worst']:7.4f} {r['noise']:7.4f} | {r['rms']:7.4f}",
                          flush=True)
                    worst_case.append((r["bias"], r["sys"], r["worst"] - r["noise"]))
    worst_case = np.array(worst_case)
    print(f"over all cases: largest bias {np.nanmax(worst_case[:, 0]):.4f} px, largest sys "
          f"{np.nanmax(worst_case[:, 1]):.4f} px, largest worst - noise {np.nanmax(worst_case[:, 2]):.4f} px")


def print_pairs(rng) -> None:
    print("touching pairs of disks (radius 1-10 px), centres d blob sigmas apart (sigma^2 = psf^2 + r^2 / 4), "
          "16 pairs per case, noise 2 DN:")
    print(f"{'radius':>6} {'bright':>6} {'d':>4} | {'two found':>9} {'blobs/true':>10} {'rms':>7} {'max':>7}")
    for radius in (1.0, 2.0, 4.0, 6.0, 8.0, 10.0):
        for brightness in (0.6, 15.0):
            surface = surface_for(radius, brightness)
            for d_sigmas in (3.5, 4.0, 5.0):
                uv = real_grid()[:16] + rng.uniform(-0.5, 0.5, (16, 2))
                d = d_sigmas * math.sqrt(REAL_PSF_PX ** 2 + radius ** 2 / 4)
                angle = rng.uniform(0.0, math.pi, 16)
                offset = 0.5 * d * np.stack([np.cos(angle), np.sin(angle)], axis=1)
                truth = np.concatenate([uv - offset, uv + offset])
                found = detect_centres(real_frame(rng, truth, radius, surface, 2.0))
                if len(found):
                    dist, idx = cKDTree(found).query(truth)
                    ok = dist < min(MATCH_PX, 0.45 * d)
                    e = np.where(ok[:, None], found[idx] - truth, np.nan)
                    both = float(np.mean(ok[:16] & ok[16:]))
                    rms, top = float(np.sqrt(np.nanmean(e ** 2))), float(np.nanmax(np.abs(e))) if ok.any() else math.nan
                else:
                    both, rms, top = 0.0, math.nan, math.nan
                print(f"{radius:6.1f} {brightness:6.1f} {d_sigmas:4.1f} | {100 * both:8.0f}% "
                      f"{len(found) / len(truth):10.2f} {rms:7.4f} {top:7.4f}")


def print_defects(rng) -> None:
    shape = (IMAGE_HEIGHT, IMAGE_WIDTH)
    false = 0
    for _ in range(20):
        image = real_frame(rng, np.zeros((0, 2)), np.zeros(0), np.zeros(0), 2.0)
        PixelDefects.random(rng, shape, 60, 5, hot_dn=(30, 255)).apply(image)
        for _ in range(3):                                  # adjacent defects too
            v, u = rng.integers(10, IMAGE_HEIGHT - 10), rng.integers(10, IMAGE_WIDTH - 11)
            image[v, u], image[v, u + 1] = 255, rng.integers(100, 256)
        false += len(detect_centres(image))
    print(f"defects: {false} blobs reported on 20 frames holding 65 hot or stuck pixels and 3 adjacent pairs each")
    print("a hot pixel (+30..+230 DN) on the first pixel outside the blob's region, 40 blobs per case, noise 2 DN:")
    for radius, brightness in ((0.5, 0.6), (1.0, 0.6), (2.0, 0.6), (2.0, 15.0)):
        surface = surface_for(radius, brightness)
        moved, clean = [], []
        for _ in range(40):
            uv = np.array([[100.0, 100.0]]) + rng.uniform(-0.5, 0.5, 2)
            image = real_frame(rng, uv, radius, surface, 2.0)
            before = detect_centres(image)
            angle = rng.uniform(0.0, 2.0 * math.pi)
            reach = radius + 1.5 * REAL_PSF_PX + 0.7
            v, u = int(round(uv[0, 1] + reach * math.sin(angle))), int(round(uv[0, 0] + reach * math.cos(angle)))
            image[v, u] = min(255, int(image[v, u]) + int(rng.integers(30, 231)))
            after = detect_centres(image)
            if len(before) == 1 and len(after) == 1:
                clean.append(np.hypot(*(before[0] - uv[0])))
                moved.append(np.hypot(*(after[0] - before[0])))
        print(f"  radius {radius:.1f} brightness {brightness:4.1f}: centre moved by the hot pixel: median "
              f"{np.median(moved):.4f} max {np.max(moved):.4f} px (error without it: max {np.max(clean):.4f} px)")


def print_background(rng) -> None:
    print("a varying background (imaging.background_field, BackgroundParams.random), 49 faint small markers "
          "(radius 0.6 px, peak ~60 DN), noise 2 DN, 6 frames:")
    shape = (IMAGE_HEIGHT, IMAGE_WIDTH)
    surface = surface_for(0.6, 0.25)
    for name in ("local threshold (default)", "global threshold"):
        found, false, total, span = 0, 0, 0, []
        local = np.random.default_rng(7)
        for _ in range(6):
            params = BackgroundParams.random(local)
            params = BackgroundParams(**(params.to_dict() | {"glow_dn": 28.0, "level_dn": 12.0}))
            field = background_field(shape, 0.0, params)
            span.append((field.min(), field.max()))
            uv = real_grid() + local.uniform(-0.5, 0.5, (len(real_grid()), 2))
            image = real_frame(local, uv, 0.6, surface, 2.0, background_dn=field)
            kwargs = {}
            if name.startswith("global"):
                background, noise = estimate_background(image)
                kwargs["threshold_dn"] = background + 5.5 * noise
            uv_found = detect_centres(image, **kwargs)
            err, ok = match(uv_found, uv)
            found += ok.sum()
            total += len(uv)
            false += len(uv_found) - ok.sum()
        span = np.array(span)
        print(f"  {name:<26} background {span[:, 0].min():.0f}-{span[:, 1].max():.0f} DN: "
              f"found {100 * found / total:5.1f}%, false blobs {false}")


def speed_frames(rng, n_frames: int = 20):
    """Pairs of frames with one layout: ideal (Gaussian blobs, flat background) and realistic."""
    shape = (IMAGE_HEIGHT, IMAGE_WIDTH)
    defects = PixelDefects.random(rng, shape, 40, 3, hot_dn=(30, 200))
    field = background_field(shape, 0.0, BackgroundParams.random(rng))
    ideal, real = [], []
    for _ in range(n_frames):
        n, n_glints = 30, 8
        uv = np.column_stack([rng.uniform(10, IMAGE_WIDTH - 10, n + n_glints),
                              rng.uniform(10, IMAGE_HEIGHT - 10, n + n_glints)])
        depth = rng.uniform(2.0, 9.0, n)
        radius = 0.5 * 0.019 * 600.0 / depth                    # 19 mm markers, f = 600 px
        glint_radius = rng.uniform(0.3, 1.5, n_glints)
        # ideal: Gaussian blobs as simulation's ideal frames draw them
        image = rng.standard_normal(shape, dtype=np.float32) * np.float32(2.0) + np.float32(BACKGROUND_DN)
        render_blobs(image, uv[:n], np.sqrt((0.5 * radius) ** 2 + 0.36),
                     np.clip(230.0 * (4.0 / depth) ** 0.5, 120, 250) * rng.uniform(0.85, 1.0, n))
        render_blobs(image, uv[n:], np.sqrt((0.5 * glint_radius) ** 2 + 0.36), rng.uniform(150, 250, n_glints))
        np.clip(image, 0, 255, out=image)
        ideal.append(np.rint(image).astype(np.uint8))
        # realistic: disks (a third of them streaked 0.5-3 px, a few 8 px), glints, defects, a varying background
        signal = np.zeros(shape, np.float32)
        length = np.where(rng.random(n) < 0.3, rng.uniform(0.5, 3.0, n), 0.0)
        length[rng.random(n) < 0.05] = 8.0
        angle = rng.uniform(0.0, math.pi, n)
        t = np.linspace(-0.5, 0.5, 16)
        paths = uv[:n, None, :] + (t[None, :, None] * length[:, None, None]) * np.stack(
            [np.cos(angle), np.sin(angle)], axis=1)[:, None, :]
        render_disks(signal, paths, radius, 20000.0 * rng.uniform(0.8, 1.0, n) / depth ** 2, REAL_PSF_PX,
                     halo_fraction=REAL_HALO[0], halo_sigma_px=REAL_HALO[1])
        render_disks(signal, uv[n:], glint_radius, rng.uniform(2000, 8000, n_glints), REAL_PSF_PX,
                     halo_fraction=REAL_HALO[0], halo_sigma_px=REAL_HALO[1])
        image = expose(signal, rng, read_noise_dn=2.0, gain_dn_per_e=REAL_GAIN_DN_PER_E, background_dn=field)
        defects.apply(image)
        real.append(image)
    return ideal, real


def paired_ms(first, second, calls: int = 30) -> tuple[float, float]:
    """Mean per-frame times (ms) of ``detect_centres`` on two lists of frames, each frame's
    fastest of ``calls`` calls, the two lists' calls interleaved (so that the machine's
    other load weighs on both alike)."""
    totals = [0.0, 0.0]
    for pair in zip(first, second):
        best = [math.inf, math.inf]
        for image in pair:
            detect_centres(image)
        for _ in range(calls):
            for k, image in enumerate(pair):
                t0 = time.perf_counter()
                detect_centres(image)
                best[k] = min(best[k], time.perf_counter() - t0)
        totals[0] += best[0]
        totals[1] += best[1]
    return totals[0] / len(first) * 1e3, totals[1] / len(second) * 1e3


def print_speed(rng) -> None:
    ideal, real = speed_frames(rng)
    t_ideal, t_real = paired_ms(ideal, real)
    n_ideal = np.mean([len(detect_centres(f)) for f in ideal])
    n_real = np.mean([len(detect_centres(f)) for f in real])
    print("speed of detect_centres, one layout drawn twice (30 markers at 2-9 m, 8 glints), 20 frames, one thread:")
    print(f"  ideal frames (Gaussian blobs, flat background): {t_ideal:.3f} ms per frame, {n_ideal:.1f} blobs")
    print(f"  realistic frames (disks, streaks, glints, hot pixels, varying background): {t_real:.3f} ms per frame, "
          f"{n_real:.1f} blobs ({100 * (t_real / t_ideal - 1):+.0f} %)")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=6,
                        help=f"sets of random positions per case, each {REPEATS} noise draws of "
                             f"{len(grid_centres())} blobs (default 6)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--real-trials", type=int, default=2,
                        help=f"sets of random positions per real-blob case, each {REAL_REPEATS} noise draws "
                             f"(default 2)")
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
    print()
    print_real_table(rng, args.real_trials)
    print()
    print_pairs(rng)
    print()
    print_defects(rng)
    print()
    print_background(rng)
    print()
    print_speed(rng)


if __name__ == "__main__":
    main()
