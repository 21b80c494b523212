"""The matcher of unlabelled markers across the cameras of one time step.

The cameras move every frame, so the epipolar geometry does too: everything
here works from one time step's camera poses and rays
(:class:`mocaptools.triangulation.views.StepViews`), in compiled kernels; :func:`match_step`
runs a whole step.

1. *Pair candidates.* For every pair of cameras, every pair of rays is
   intersected (the closest points of two lines). A pair whose gap would show
   as less than ``gate_px`` in both images, in front of both cameras, gives a
   candidate point.
2. *Support.* Every candidate collects, in every camera, the nearest ray within
   ``gate_px`` of it (the reprojection distance). Its score is the number of
   cameras that agree, then the mean distance.
3. *Greedy selection.* The best candidate takes its rays; candidates that
   relied on a taken ray lose that view and are re-ranked. A candidate is
   accepted while it keeps at least ``min_views`` views. Because real markers
   are seen by more cameras than chance intersections, and every ray is used
   once, ghosts (points from wrongly matched rays) need three chance agreements
   and stay rare.
4. *Every view a point predicts.* Each accepted point is triangulated at once
   and checked (below); then it takes, in each camera where it has no view, the
   nearest free ray within ``gate_px`` of it: views the candidate's first
   estimate missed. Rays a point gives up (a view dropped, a point rejected)
   are free again.

The passes, each selecting, triangulating, checking and extending as above:

- the markers of the previous frames, predicted where they are now (constant
  velocity), are the first candidates. Two rays within the gate of a
  prediction are enough to start: their point, triangulated, gathers the
  rest. A predicted marker whose residual is beyond the step's limit (a blob
  off by more than the noise) is held back, and comes back at the end if no
  other point took any of its rays (within ``max_residual_px``);
- the rays left over are intersected pair by pair;
- if rays were given back since, a second pass pairs them with the free rays:
  a marker whose rays a rejected candidate took first is found there;
- two markers in line with one camera make one blob there: pairs of the rays
  still free may borrow a ray of a point, so the marker behind keeps that view
  (such a point needs two rays no other point holds, and a ray a point dropped
  is none of its own).

Checking
--------
Each point is triangulated from its own views alone
(:mod:`mocaptools.triangulation.solver`) and its residuals measured through the full
lens model. The residuals of the step's points, as first solved, set the
scale of the noise (:func:`residual_limit`): while a point has a view beyond
six robust standard deviations, and more than ``min_views`` views, it loses
the view whose removal leaves the smallest RMS residual (a ray of a
neighbouring marker pulls the least-squares point towards itself, so it need
not be the view with the largest residual); a point whose RMS residual is
beyond the limit is rejected.

This module owns the matching; :func:`mocaptools.triangulation.match_and_triangulate`
is its entry point on a :class:`mocaptools.triangulation.views.StepViews`.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit

from .solver import lens_residuals, triangulate_pairs

__all__ = ["match_step", "residual_limit"]


@njit(cache=True, nogil=True)
def match_step(centres, rays, ray_camera, R_cam_world, t_cam_world, xy_ideal, uv_px, lens, predicted, min_views,
               gate_px, ceiling_px, min_depth_m):
    """Match and triangulate the rays of one time step (compiled), as the module docstring tells.

    Parameters
    ----------
    centres, rays, ray_camera, R_cam_world, t_cam_world, xy_ideal, uv_px, lens
        The step's arrays (:class:`mocaptools.triangulation.views.StepViews`: ``centres_world``,
        ``rays_world``, ...), contiguous, float64 (``ray_camera`` int64).
    predicted : ndarray, shape (q, 3)
        Where markers of the previous steps are expected now, world frame, metres.
    min_views : int
    gate_px, ceiling_px : float
        The gate of a view, and the largest residual accepted.
    min_depth_m : float
        The nearest a pair of rays may meet in front of a camera.

    Returns
    -------
    markers_world : ndarray, shape (p, 3)
    n_views : ndarray, shape (p,) int
    residual_px : ndarray, shape (p,)
    rays : ndarray, shape (sum(n_views),) int
        The points' rays, point after point, each point's in camera order.
    """
    n_rays, n_cams = len(rays), len(centres)
    focal = 0.5 * (lens[:, 0] + lens[:, 1])
    starts = _camera_starts(ray_camera, n_cams)
    geometry = (ray_camera, R_cam_world, t_cam_world, xy_ideal, focal, lens, uv_px)
    # the points found so far: each one's ray per camera (-1: none), position and residuals
    capacity = 8
    view = np.full((capacity, n_cams), -1, dtype=np.int64)
    markers_world = np.zeros((capacity, 3))
    res = np.full((capacity, n_cams), np.inf)
    alive = np.zeros(capacity, dtype=np.bool_)
    leeway = np.zeros(capacity)                     # an RMS residual a point may have beyond the step's limit
    fallback = np.zeros(capacity, dtype=np.bool_)   # a predicted marker held back (beyond the limit)
    borrower = np.zeros(capacity, dtype=np.bool_)   # a point that may share rays with others
    n_points = 0
    n_users = np.zeros(n_rays, dtype=np.int64)      # how many points hold each ray
    dropped = np.zeros(n_rays, dtype=np.bool_)      # rays a point gave up as beyond the limit
    first = np.zeros(0)                             # the residuals of every point as first solved
    held = np.zeros(n_rays, dtype=np.bool_)         # rays held by a point during the first pass of pairs
    limit = ceiling_px
    released = False
    for stage in range(4):
        # 0: the predictions (seeds of two rays are enough: their point, triangulated,
        # gathers the rest); 1: pairs of free rays; 2: pairs of the rays given back
        # since; 3: pairs of free rays that may borrow a ray of a point (two markers
        # in line with one camera make one blob there)
        if stage == 0 and len(predicted) == 0:
            continue
        if stage == 2 and not released:
            continue
        chosen, counts = _candidates_of_stage(stage, predicted, centres, rays, ray_camera, n_users, dropped, held,
                                              focal, gate_px, min_depth_m, min_views)
        if len(counts) == 0:
            continue
        if n_points + len(counts) > len(view):
            view, markers_world, res, alive, leeway, fallback, borrower = _grown(
                2 * (n_points + len(counts)), view, markers_world, res, alive, leeway, fallback, borrower)
        new = np.arange(n_points, n_points + len(counts))
        _take(new, chosen, counts, view, alive, n_users, ray_camera)
        n_points += len(counts)
        if stage == 1:
            _mark_held(held, n_users)
        first, limit, released = _check_new_points(
            stage, new, counts, first, view, markers_world, res, alive, leeway, fallback, borrower, n_users, dropped,
            held, geometry, centres, rays, starts, min_views, gate_px, ceiling_px)
    _restore_held_back(n_points, fallback, view, alive, leeway, n_users, ceiling_px)
    if n_points:
        _prune(np.arange(n_points), view, markers_world, res, alive, n_users, dropped, limit, leeway, min_views,
               geometry)
        _keep_own_rays(np.flatnonzero(borrower[:n_points]), view, alive, n_users, dropped)
    return _kept_points(n_points, view, markers_world, res, alive)


@njit(cache=True, nogil=True)
def _camera_starts(ray_camera, n_cams):
    """Each camera's first ray, and the number of rays at the end, shape (c + 1,) (rays are sorted by camera)."""
    starts = np.zeros(n_cams + 1, dtype=np.int64)
    for j in range(len(ray_camera)):
        starts[ray_camera[j] + 1] += 1
    return np.cumsum(starts)


@njit(cache=True, nogil=True)
def _candidates_of_stage(stage, predicted, centres, rays, ray_camera, n_users, dropped, held, focal, gate_px,
                         min_depth_m, min_views):
    """The candidates a pass of `match_step` accepts (`_greedy_kernel`'s ``chosen, n_views``).

    Pass 0 gathers the views of the predictions, pass 1 pairs the free rays,
    pass 2 pairs them with the rays given back since pass 1 (``held`` then),
    and pass 3 pairs the free rays that no point dropped, letting them borrow a
    ray of a point.
    """
    n_rays, n_cams = len(rays), len(centres)
    free = n_users == 0
    if stage == 0:
        ray, dist = _support_kernel(predicted, centres, rays, ray_camera, free, focal, gate_px, n_cams)
        return _greedy_kernel(ray, dist, ~free, np.zeros(n_rays, dtype=np.bool_), 0, min(2, min_views))
    if stage == 3:
        if not (n_users > 0).any():
            return _no_candidates(n_cams)            # no ray to borrow
        free = free & ~dropped                       # a ray a point dropped is none of its own for a borrower
    # the second pass pairs only rays given back since the first: other pairs would be the same
    fresh = free & held if stage == 2 else free
    candidates_world = _pairs_kernel(centres, rays, ray_camera, free, fresh, focal, gate_px, min_depth_m, n_cams)
    if len(candidates_world) == 0:
        return _no_candidates(n_cams)
    if stage < 3:
        ray, dist = _support_kernel(candidates_world, centres, rays, ray_camera, free, focal, gate_px, n_cams)
        return _greedy_kernel(ray, dist, ~free, np.zeros(n_rays, dtype=np.bool_), 0, min_views)
    ray, dist = _support_kernel(candidates_world, centres, rays, ray_camera, np.ones(n_rays, dtype=np.bool_), focal,
                                gate_px, n_cams)
    return _greedy_kernel(ray, dist, ~free, ~free, 2, min_views)


@njit(cache=True, nogil=True)
def _no_candidates(n_cams):
    """`_greedy_kernel`'s answer when no candidate is accepted."""
    chosen = np.full((0, n_cams), -1, dtype=np.int64)
    n_views = np.zeros(0, dtype=np.int64)
    return chosen[:0], n_views[:0]


@njit(cache=True, nogil=True)
def _grown(capacity, view, markers_world, res, alive, leeway, fallback, borrower):
    """The table of points of `match_step` with room for ``capacity`` points."""
    n_cams = view.shape[1]
    view = np.concatenate((view, np.full((capacity - len(view), n_cams), -1, dtype=np.int64)))
    markers_world = np.concatenate((markers_world, np.zeros((capacity - len(markers_world), 3))))
    res = np.concatenate((res, np.full((capacity - len(res), n_cams), np.inf)))
    alive = np.concatenate((alive, np.zeros(capacity - len(alive), dtype=np.bool_)))
    leeway = np.concatenate((leeway, np.zeros(capacity - len(leeway))))
    fallback = np.concatenate((fallback, np.zeros(capacity - len(fallback), dtype=np.bool_)))
    borrower = np.concatenate((borrower, np.zeros(capacity - len(borrower), dtype=np.bool_)))
    return view, markers_world, res, alive, leeway, fallback, borrower


@njit(cache=True, nogil=True)
def _take(new, chosen, counts, view, alive, n_users, ray_camera):
    """The accepted candidates become the points ``new``, holding their rays."""
    for i in range(len(counts)):
        p = new[i]
        alive[p] = True
        for v in range(counts[i]):
            j = chosen[i, v]
            view[p, ray_camera[j]] = j
            n_users[j] += 1


@njit(cache=True, nogil=True)
def _mark_held(held, n_users):
    """Mark the rays some point holds."""
    for j in range(len(held)):
        if n_users[j] > 0:
            held[j] = True


@njit(cache=True, nogil=True)
def _check_new_points(stage, new, counts, first, view, markers_world, res, alive, leeway, fallback, borrower, n_users,
                      dropped, held, geometry, centres, rays, starts, min_views, gate_px, ceiling_px):
    """Triangulate the points ``new`` of a pass and check them, then let them take the
    views they predict (`_extend`); a borrower keeps two rays of its own.

    Returns
    -------
    first : ndarray
        The residuals of every point as first solved, the new ones' added.
    limit : float
        The step's residual limit (`residual_limit` of ``first``).
    released : bool
        Whether the pass gave rays back.
    """
    focal = geometry[4]
    _solve_points(new, view, geometry, markers_world, res)
    full = new[counts >= min_views]
    first = np.concatenate((first, _residuals_of(full, view, res)))
    limit = residual_limit(first, ceiling_px)
    # seeds of two rays wait for the views their point gathers
    released = _prune(full, view, markers_world, res, alive, n_users, dropped, limit, leeway, min_views, geometry)
    if stage < 3:
        # every view the triangulated points predict: the nearest free ray in their other cameras
        gained = _extend(new, view, markers_world, alive, n_users, dropped, centres, rays, starts, focal, gate_px)
        if stage == 1:
            _mark_held(held, n_users)
        if len(gained):
            _solve_points(gained, view, geometry, markers_world, res)
        if len(gained) or len(full) < len(new):
            released |= _prune(new, view, markers_world, res, alive, n_users, dropped, limit, leeway, min_views,
                               geometry)
    else:
        borrower[new] = True
        _keep_own_rays(new, view, alive, n_users, dropped)
    if stage == 0:
        # a predicted marker beyond the limit (a blob off by more than the noise) comes back
        # at the end, if no point has taken any of its rays by then
        for p in new:
            rms, n = _rms(res, view, p)
            fallback[p] = not alive[p] and rms <= ceiling_px and n >= min_views
    return first, limit, released


@njit(cache=True, nogil=True)
def _restore_held_back(n_points, fallback, view, alive, leeway, n_users, ceiling_px):
    """The predicted markers held back come back, up to ``ceiling_px``, where no point took any of their rays."""
    n_cams = view.shape[1]
    for p in range(n_points):
        if fallback[p]:
            free = True
            for c in range(n_cams):
                if view[p, c] >= 0 and n_users[view[p, c]] > 0:
                    free = False
            if free:
                alive[p] = True
                leeway[p] = ceiling_px
                for c in range(n_cams):
                    if view[p, c] >= 0:
                        n_users[view[p, c]] += 1


@njit(cache=True, nogil=True)
def _kept_points(n_points, view, markers_world, res, alive):
    """The points alive as `match_step` returns them."""
    n_cams = view.shape[1]
    n_kept, n_kept_rays = 0, 0
    for p in range(n_points):
        if alive[p]:
            n_kept += 1
            for c in range(n_cams):
                if view[p, c] >= 0:
                    n_kept_rays += 1
    out_markers = np.empty((n_kept, 3))
    out_n = np.empty(n_kept, dtype=np.int64)
    out_rms = np.empty(n_kept)
    out_rays = np.empty(n_kept_rays, dtype=np.int64)
    k = n = 0
    for p in range(n_points):
        if not alive[p]:
            continue
        out_markers[k] = markers_world[p]
        out_rms[k], out_n[k] = _rms(res, view, p)
        for c in range(n_cams):
            if view[p, c] >= 0:
                out_rays[n] = view[p, c]
                n += 1
        k += 1
    return out_markers, out_n, out_rms, out_rays


@njit(cache=True, nogil=True)
def _pairs_kernel(centres, rays, ray_camera, free, fresh, focal, gate_px, min_depth_m, n_cams):
    """Midpoints of pairs of free rays from different cameras that nearly meet, (m, 3);
    at least one of the two rays of each pair is ``fresh``.

    Two rays (camera centres ``Ca, Cb``, unit directions ``Da, Db``) meet
    closest at depths ``s, t`` along them; the pair is a candidate when both
    depths exceed ``min_depth_m`` and half the gap between the two closest
    points, seen from the nearer camera, is within ``gate_px``. Candidates come
    in the order of the camera pairs, then of the rays.
    """
    starts = np.zeros(n_cams + 1, dtype=np.int64)
    for j in range(len(ray_camera)):
        starts[ray_camera[j] + 1] += 1
    starts = np.cumsum(starts)                       # rays are sorted by camera
    n_max = 0
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            n_max += (starts[a + 1] - starts[a]) * (starts[b + 1] - starts[b])
    out = np.empty((n_max, 3))
    k = 0
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            wx, wy, wz = centres[a, 0] - centres[b, 0], centres[a, 1] - centres[b, 1], centres[a, 2] - centres[b, 2]
            for i in range(starts[a], starts[a + 1]):
                if not free[i]:
                    continue
                ax, ay, az = rays[i, 0], rays[i, 1], rays[i, 2]
                d = ax * wx + ay * wy + az * wz
                for j in range(starts[b], starts[b + 1]):
                    if not free[j] or not (fresh[i] or fresh[j]):
                        continue
                    bx, by, bz = rays[j, 0], rays[j, 1], rays[j, 2]
                    bb = ax * bx + ay * by + az * bz
                    denom = 1.0 - bb * bb
                    if not denom > 1e-9:
                        continue
                    e = bx * wx + by * wy + bz * wz
                    s = (bb * e - d) / denom
                    t = (e - bb * d) / denom
                    if not (s > min_depth_m and t > min_depth_m):
                        continue
                    pax, pay, paz = centres[a, 0] + s * ax, centres[a, 1] + s * ay, centres[a, 2] + s * az
                    pbx, pby, pbz = centres[b, 0] + t * bx, centres[b, 1] + t * by, centres[b, 2] + t * bz
                    gap = math.sqrt((pax - pbx) ** 2 + (pay - pby) ** 2 + (paz - pbz) ** 2)
                    if 0.5 * gap * max(focal[a] / s, focal[b] / t) < gate_px:
                        out[k, 0], out[k, 1], out[k, 2] = 0.5 * (pax + pbx), 0.5 * (pay + pby), 0.5 * (paz + pbz)
                        k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def _support_kernel(candidates_world, centres, rays, ray_camera, free, focal, gate_px, n_cams):
    """For every candidate and camera, the nearest free ray and its reprojection distance.

    The distance of a ray from a point is the angle between the ray and the
    direction to the point, in pixels of that camera (``tan * focal``); rays
    pointing away from the point do not count. Ties go to the first ray.

    Returns
    -------
    ray : ndarray, shape (m, c) int, -1 where no ray is within the gate
    dist : ndarray, shape (m, c)
    """
    m = len(candidates_world)
    ray = np.full((m, n_cams), -1, dtype=np.int64)
    dist = np.full((m, n_cams), np.inf)
    # a ray surely beyond the gate (a margin above it for rounding) is passed over without its
    # square root and division: only rays within the gate count, so the result is the same
    beyond = np.empty(n_cams)
    for c in range(n_cams):
        beyond[c] = (gate_px / focal[c]) ** 2 * (1.0 + 1e-6)
    v = np.empty((n_cams, 4))                        # the point from each camera, and its squared length
    for i in range(m):
        for c in range(n_cams):
            vx = candidates_world[i, 0] - centres[c, 0]
            vy = candidates_world[i, 1] - centres[c, 1]
            vz = candidates_world[i, 2] - centres[c, 2]
            v[c, 0], v[c, 1], v[c, 2], v[c, 3] = vx, vy, vz, vx * vx + vy * vy + vz * vz
        for j in range(len(rays)):
            if not free[j]:
                continue
            c = ray_camera[j]
            along = v[c, 0] * rays[j, 0] + v[c, 1] * rays[j, 1] + v[c, 2] * rays[j, 2]
            if not along > 0:
                continue
            across2 = v[c, 3] - along * along
            if across2 > beyond[c] * along * along:
                continue
            err = math.sqrt(max(across2, 0.0)) / along * focal[c]
            if err < dist[i, c]:
                dist[i, c] = err
                ray[i, c] = j
    for i in range(m):
        for c in range(n_cams):
            if not dist[i, c] < gate_px:
                ray[i, c] = -1
                dist[i, c] = np.inf
    return ray, dist


@njit(cache=True, nogil=True)
def _greedy_kernel(ray, dist, used, shared, own_needed, min_views):
    """Take candidates best first (most views, then smallest mean distance), each ray once.

    ``ray, dist`` are `_support_kernel`'s; ``used`` is updated in place. A
    candidate that lost views to a better one is re-ranked with what it has
    left. Rays marked in ``shared`` (taken by points already accepted) may be
    used again, by candidates that also claim at least ``own_needed`` rays of
    their own: two markers that overlap in one camera share its blob.

    Returns
    -------
    chosen : ndarray, shape (k, c) int
        Each accepted point's rays in camera order, then -1.
    n_views : ndarray, shape (k,) int
    """
    m, n_cams = ray.shape
    heap = [(0.0, 0.0, 0.0)]           # (-views, mean distance, candidate): the first is the best
    heap.pop()
    for i in range(m):
        n, total = 0, 0.0
        for c in range(n_cams):
            if ray[i, c] >= 0:
                n += 1
                total += dist[i, c]
        if n >= min_views:
            heap.append((-float(n), total / max(n, 1), float(i)))
    heapq.heapify(heap)
    chosen = np.full((m, n_cams), -1, dtype=np.int64)
    n_views = np.zeros(m, dtype=np.int64)
    k = 0
    free = np.empty(n_cams, dtype=np.int64)
    while len(heap):
        i = int(heapq.heappop(heap)[2])
        n_rays = n_free = n_own = 0
        for c in range(n_cams):
            j = ray[i, c]
            if j < 0:
                continue
            n_rays += 1
            if not used[j] or shared[j]:
                free[n_free] = j
                n_free += 1
                if not shared[j]:
                    n_own += 1
        if n_own < own_needed:
            continue
        if n_free < n_rays:
            if n_free >= min_views:
                total = 0.0
                for c in range(n_cams):
                    j = ray[i, c]
                    if j < 0:
                        continue
                    if used[j] and not shared[j]:
                        ray[i, c] = -1
                        dist[i, c] = np.inf
                    else:
                        total += dist[i, c]
                heapq.heappush(heap, (-float(n_free), total / max(n_free, 1), float(i)))
            continue
        for v in range(n_free):
            used[free[v]] = True
            chosen[k, v] = free[v]
        n_views[k] = n_free
        k += 1
    return chosen[:k], n_views[:k]


@njit(cache=True, nogil=True)
def residual_limit(residual_px, ceiling_px, floor_px=0.05):
    """How far a view may lie from its point (compiled).

    Six robust standard deviations of this step's residuals (the noise of
    detection and calibration), within ``[floor_px, ceiling_px]``; ``ceiling_px``
    while fewer than 8 are finite.

    Parameters
    ----------
    residual_px : ndarray, shape (n,)
        The residuals of the step's views, pixels.
    ceiling_px, floor_px : float

    Returns
    -------
    float
        Pixels.
    """
    finite = residual_px[np.isfinite(residual_px)]
    if len(finite) < 8:
        return ceiling_px
    sigma = 1.4826 * np.median(finite)
    return min(ceiling_px, max(6.0 * sigma, floor_px))


@njit(cache=True, nogil=True)
def _solve_points(which, view, geometry, markers_world, res):
    """Triangulate the points ``which`` from their views into ``markers_world``, their residuals into ``res``.

    ``view[p, c]`` is point ``p``'s ray in camera ``c`` (-1: none); ``res[p, c]``
    becomes that view's distance through the full lens (px; inf behind the
    camera, and where there is no view). ``geometry`` is the step's
    ``(ray_camera, R_cam_world, t_cam_world, xy_ideal, focal, lens, uv_px)``.
    """
    ray_camera, R_cam_world, t_cam_world, xy_ideal, focal, lens, uv_px = geometry
    n_pairs = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0:
                n_pairs += 1
    point_of = np.empty(n_pairs, dtype=np.int64)
    ray_of = np.empty(n_pairs, dtype=np.int64)
    n = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0:
                point_of[n] = w
                ray_of[n] = view[which[w], c]
                n += 1
    X = triangulate_pairs(point_of, ray_of, len(which), ray_camera, R_cam_world, t_cam_world, xy_ideal, focal,
                          4)
    pix = lens_residuals(X, point_of, ray_of, ray_camera, R_cam_world, t_cam_world, lens, uv_px)
    for w in range(len(which)):
        markers_world[which[w]] = X[w]
        res[which[w]] = np.inf
    for n in range(n_pairs):
        p = which[point_of[n]]
        res[p, ray_camera[ray_of[n]]] = np.inf if np.isnan(pix[n]) else pix[n]


@njit(cache=True, nogil=True)
def _residuals_of(which, view, res):
    """The finite residuals of the views of the points ``which``, shape (n,)."""
    n = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0 and np.isfinite(res[which[w], c]):
                n += 1
    out = np.empty(n)
    n = 0
    for w in range(len(which)):
        for c in range(view.shape[1]):
            if view[which[w], c] >= 0 and np.isfinite(res[which[w], c]):
                out[n] = res[which[w], c]
                n += 1
    return out


@njit(cache=True, nogil=True)
def _rms(res, view, p):
    """The RMS residual of point ``p`` over its views and their number (NaN without views)."""
    total, n = 0.0, 0
    for c in range(view.shape[1]):
        if view[p, c] >= 0:
            total += res[p, c] ** 2
            n += 1
    return (math.sqrt(total / n) if n else np.nan), n


@njit(cache=True, nogil=True)
def _prune(which, view, markers_world, res, alive, n_users, dropped, limit, leeway, min_views, geometry):
    """Check the points ``which`` against the residual ``limit``.

    While a point has a view beyond the limit and more than ``min_views``
    views, it loses the view whose removal leaves the smallest RMS residual
    (each leave-one-out solution is computed: a wrong ray pulls the least-squares
    point towards itself, so it need not be the view with the largest
    residual). A point whose RMS residual is beyond the limit, or with fewer
    than ``min_views`` views, is rejected. The rays of dropped views and
    rejected points are given back (``n_users``). Returns whether any was.
    ``geometry`` is as for `_solve_points`.
    """
    ray_camera, R_cam_world, t_cam_world, xy_ideal, focal, lens, uv_px = geometry
    n_cams = view.shape[1]
    released = False
    cams = np.empty(n_cams, dtype=np.int64)
    for w in range(len(which)):
        p = which[w]
        if not alive[p]:
            continue
        while True:
            n, worst = 0, 0.0
            for c in range(n_cams):
                if view[p, c] >= 0:
                    cams[n] = c
                    n += 1
                    if not res[p, c] <= worst:
                        worst = res[p, c]
            if worst <= limit or n <= min_views:
                break
            # every solution without one of the views, as n points of n - 1 views
            point_of = np.empty(n * (n - 1), dtype=np.int64)
            ray_of = np.empty(n * (n - 1), dtype=np.int64)
            k = 0
            for left_out in range(n):
                for v in range(n):
                    if v != left_out:
                        point_of[k] = left_out
                        ray_of[k] = view[p, cams[v]]
                        k += 1
            X = triangulate_pairs(point_of, ray_of, n, ray_camera, R_cam_world, t_cam_world, xy_ideal, focal, 4)
            pix = lens_residuals(X, point_of, ray_of, ray_camera, R_cam_world, t_cam_world, lens, uv_px)
            best, best_cost = 0, np.inf
            for left_out in range(n):
                cost = 0.0
                for k in range(left_out * (n - 1), (left_out + 1) * (n - 1)):
                    cost += pix[k] ** 2 if not np.isnan(pix[k]) else np.inf
                if cost < best_cost:
                    best, best_cost = left_out, cost
            c = cams[best]
            n_users[view[p, c]] -= 1
            dropped[view[p, c]] = True
            released = True
            view[p, c] = -1
            markers_world[p] = X[best]
            res[p] = np.inf
            for k in range(best * (n - 1), (best + 1) * (n - 1)):
                res[p, ray_camera[ray_of[k]]] = np.inf if np.isnan(pix[k]) else pix[k]
        rms, n = _rms(res, view, p)
        if not (rms <= max(limit, leeway[p]) and n >= min_views):
            alive[p] = False
            for c in range(n_cams):
                if view[p, c] >= 0:
                    n_users[view[p, c]] -= 1
                    released = True
    return released


@njit(cache=True, nogil=True)
def _keep_own_rays(which, view, alive, n_users, dropped):
    """Reject the points ``which`` that hold fewer than two rays of their own: held by no
    other point and dropped by none (a point that shares a blob with another must be
    seen apart from it in two cameras)."""
    for w in range(len(which)):
        p = which[w]
        if not alive[p]:
            continue
        own = 0
        for c in range(view.shape[1]):
            if view[p, c] >= 0 and n_users[view[p, c]] == 1 and not dropped[view[p, c]]:
                own += 1
        if own < 2:
            alive[p] = False
            for c in range(view.shape[1]):
                if view[p, c] >= 0:
                    n_users[view[p, c]] -= 1


@njit(cache=True, nogil=True)
def _extend(which, view, markers_world, alive, n_users, dropped, centres, rays, starts, focal, gate_px):
    """Give the points ``which``, in their cameras without a view, the nearest free ray
    within ``gate_px`` of the point (as `_support_kernel` measures), but for rays
    some point has dropped as beyond the residual limit. Returns the points that
    gained a view."""
    n_cams = view.shape[1]
    gained = np.zeros(len(which), dtype=np.bool_)
    for w in range(len(which)):
        p = which[w]
        if not alive[p]:
            continue
        for c in range(n_cams):
            if view[p, c] >= 0:
                continue
            vx = markers_world[p, 0] - centres[c, 0]
            vy = markers_world[p, 1] - centres[c, 1]
            vz = markers_world[p, 2] - centres[c, 2]
            v2 = vx * vx + vy * vy + vz * vz
            nearest, best = -1, gate_px
            for j in range(starts[c], starts[c + 1]):
                if n_users[j] > 0 or dropped[j]:
                    continue
                along = vx * rays[j, 0] + vy * rays[j, 1] + vz * rays[j, 2]
                if not along > 0:
                    continue
                err = math.sqrt(max(v2 - along * along, 0.0)) / along * focal[c]
                if err < best:
                    nearest, best = j, err
            if nearest >= 0:
                view[p, c] = nearest
                n_users[nearest] += 1
                gained[w] = True
    return which[gained]
