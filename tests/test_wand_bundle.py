"""The wand calibration's bundle adjustment (mocaptools.wand.bundle) on synthetic problems with known
answers: the true cameras of a simulated studio and a wand waved in front of them, observed by projecting
with the true rig plus Gaussian noise, started off the truth. The cameras and the wand's poses come back,
the covariance matches the errors' spread, and the Schur complement's step and covariance equal those of
the full normal equations (their Jacobian taken here by central differences)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocaptools import simulation as sim
from mocaptools.calibration import model_error_px
from mocaptools.calibration.correspondences import Matches
from mocaptools.calibration.model import PARAMETER_INDEX, CameraModel, FitOptions, JointReadings, free_mask
from mocaptools.wand.bundle import CameraBlock, WandPoses, adjust

FREE = ("fx", "fy", "cx", "cy", "k1", "k2", "home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z")
NOISE_PX = 0.02
ALONG_M = sim.WAND_M[:, 0]
GROUND_WORLD = sim.ground_frame_m(0.014)


@dataclasses.dataclass
class Problem:
    truth: list            # the true cameras (RigCamera)
    start: list            # CameraBlock per camera, started off the truth
    true_x: list           # the true parameters in each start's model
    poses: WandPoses       # the truth
    start_poses: WandPoses


def _true_cameras(ids) -> list:
    """The studio's true cameras without the encoders' harmonics (the fit here holds them at zero)."""
    rig = sim.make_studio(0).true_rig
    return [rig[c].replace(joint_harmonics={"pan": (), "tilt": ()}) for c in ids]


def _perturbed(cam, rng):
    """``cam`` with its home pose turned by 0.5 deg and moved by 1 cm, its focal lengths off by 1 %."""
    axis = rng.normal(size=3)
    turn = Rotation.from_rotvec(math.radians(0.5) * axis / np.linalg.norm(axis)).as_matrix()
    shift = rng.normal(size=3)
    stage = dataclasses.replace(cam.stage, R_world_cam_home=cam.stage.R_world_cam_home @ turn,
                                t_world_cam_home=cam.stage.t_world_cam_home + 0.01 * shift / np.linalg.norm(shift))
    intr = dataclasses.replace(cam.intrinsics, fx=cam.intrinsics.fx * 1.01, fy=cam.intrinsics.fy * 0.99)
    return cam.replace(stage=stage, intrinsics=intr)


def _true_parameters(model: CameraModel, truth) -> np.ndarray:
    """The parameters of ``model`` (around a perturbed reference) that give ``truth``."""
    x = model.x0.copy()
    x[0:4] = [truth.intrinsics.fx, truth.intrinsics.fy, truth.intrinsics.cx, truth.intrinsics.cy]
    R_ref = model.ref.stage.R_world_cam_home
    x[PARAMETER_INDEX["home_rx"]:PARAMETER_INDEX["home_rz"] + 1] = Rotation.from_matrix(
        R_ref.T @ truth.stage.R_world_cam_home).as_rotvec()
    x[PARAMETER_INDEX["home_x"]:PARAMETER_INDEX["home_z"] + 1] = truth.stage.t_world_cam_home \
        - model.ref.stage.t_world_cam_home
    return x


def _observe(cam, poses: WandPoses, rng, noise_px: float, n_ground_frames: int) -> tuple[Matches, JointReadings]:
    """``cam`` aimed off the wand at every step (and off the ground frame a few times), its projections of
    the wand's (and ground frame's) markers plus noise, the raw readings its gains turn into those angles."""
    n = len(poses.along_m)
    markers = poses.markers_world()
    targets = np.concatenate([markers.mean(axis=1), np.repeat(GROUND_WORLD.mean(axis=0)[None], n_ground_frames, 0)])
    pan_rad, tilt_rad = sim.aim(cam, targets)
    # aimed off it by up to 20 deg, so that the wand crosses the whole image
    off_rad = math.radians(20.0) * np.sqrt(rng.uniform(size=len(targets)))
    phase = rng.uniform(0.0, 2 * math.pi, len(targets))
    pan_rad = pan_rad + off_rad * np.cos(phase)
    tilt_rad = tilt_rad + off_rad * np.sin(phase)
    ground_points = poses.n_steps * n + np.arange(len(GROUND_WORLD))
    rows_frame, rows_point, rows_uv = [], [], []
    points_world = poses.points_world()
    for f in range(len(targets)):
        points = np.arange(f * n, f * n + n) if f < poses.n_steps else ground_points
        uv, seen = cam.sees(points_world[points], pan_rad[f], tilt_rad[f], margin_px=2.0)
        for p, u in zip(points[seen], uv[seen]):
            rows_frame.append(f)
            rows_point.append(p)
            rows_uv.append(u)
    frame = np.array(rows_frame)
    uv_px = np.array(rows_uv) + rng.normal(0.0, noise_px, (len(rows_uv), 2))
    pan_reading = pan_rad[frame] / cam.joint_scale[0]
    tilt_reading = tilt_rad[frame] / cam.joint_scale[1]
    return Matches(frame, np.array(rows_point), uv_px, pan_reading, tilt_reading), \
        JointReadings.fixed(pan_reading, tilt_reading)


def _true_poses(n_steps: int, seed: int) -> WandPoses:
    wave = sim.WandWave.random(np.random.default_rng([seed, 21]))
    markers = wave.markers_world(np.linspace(0.0, 30.0, n_steps))
    direction = markers[:, -1] - markers[:, 0]
    return WandPoses(markers[:, 0], direction / np.linalg.norm(direction, axis=1)[:, None], ALONG_M, GROUND_WORLD)


def make_problem(ids, n_steps: int, seed: int, noise_px: float = NOISE_PX, free=FREE) -> Problem:
    rng = np.random.default_rng(seed)
    truth = _true_cameras(ids)
    poses = _true_poses(n_steps, seed)
    blocks, true_x = [], []
    for cam in truth:
        matches, readings = _observe(cam, poses, rng, noise_px, n_ground_frames=12)
        model = CameraModel(_perturbed(cam, rng))
        blocks.append(CameraBlock(model, model.x0.copy(), free_mask(free, FitOptions()), matches, readings))
        true_x.append(_true_parameters(model, cam))
    # the start of the poses: 1 cm off, turned by 1 cm over the wand's length
    off = rng.normal(size=(n_steps, 3))
    turn = rng.normal(size=(n_steps, 3))
    direction = poses.direction_world + 0.02 * turn / np.linalg.norm(turn, axis=1)[:, None]
    start_poses = WandPoses(poses.origin_world + 0.01 * off / np.linalg.norm(off, axis=1)[:, None],
                            direction / np.linalg.norm(direction, axis=1)[:, None], ALONG_M, GROUND_WORLD)
    return Problem(truth, blocks, true_x, poses, start_poses)


@pytest.fixture(scope="module")
def problem():
    return make_problem(["cam1", "cam2", "cam3", "cam4"], 150, seed=2)


@pytest.fixture(scope="module")
def solved(problem):
    costs = []
    result = adjust(problem.start, problem.start_poses, None, max_iterations=30,
                    progress=lambda i, cost: costs.append((i, cost)))
    return result, costs


# -- the poses ------------------------------------------------------------------------------

def test_wand_poses_place_every_marker_and_move_on_the_sphere():
    poses = _true_poses(5, 0)
    markers = poses.markers_world()
    assert markers.shape == (5, 3, 3)
    assert np.allclose(np.linalg.norm(markers[:, 2] - markers[:, 0], axis=1), 0.5)
    assert np.allclose(np.linalg.norm(markers[:, 1] - markers[:, 0], axis=1), 0.12)
    points = poses.points_world()
    assert points.shape == (5 * 3 + 4, 3)
    assert np.allclose(points[3 * 2 + 1], markers[2, 1]) and np.allclose(points[15:], GROUND_WORLD)
    assert np.allclose(poses.moved(np.zeros((5, 5))).markers_world(), markers)
    bases = poses.bases()
    assert bases.shape == (5, 2, 3)
    assert np.allclose(np.einsum("skj,sj->sk", bases, poses.direction_world), 0.0)
    assert np.allclose(np.einsum("sij,skj->sik", bases, bases), np.eye(2))
    delta = np.zeros((5, 5))
    delta[:, :3] = [0.01, -0.02, 0.03]
    delta[1, 3] = 0.1
    moved = poses.moved(delta)
    assert np.allclose(moved.origin_world - poses.origin_world, [0.01, -0.02, 0.03])
    assert np.allclose(np.linalg.norm(moved.direction_world, axis=1), 1.0)
    expected = poses.direction_world[1] + 0.1 * bases[1, 0]
    assert np.allclose(moved.direction_world[1], expected / np.linalg.norm(expected))
    assert np.allclose(moved.direction_world[[0, 2, 3, 4]], poses.direction_world[[0, 2, 3, 4]])
    sub = poses.subset(np.array([4, 1]))
    assert sub.n_steps == 2 and np.allclose(sub.markers_world(), markers[[4, 1]])
    assert np.allclose(sub.ground_world, GROUND_WORLD)


# -- the adjustment -------------------------------------------------------------------------

def test_adjust_recovers_the_cameras_and_the_poses(problem, solved):
    result, costs = solved
    for block, cam in zip(problem.start, problem.truth):
        start_error = np.median(model_error_px(cam, block.model.camera(block.x), n=3000))
        assert start_error > 2.0, start_error                               # the start is far off
    for block, fitted, cam, x_true in zip(problem.start, result.cameras, problem.truth, problem.true_x):
        error = model_error_px(cam, fitted.model.camera(fitted.x), n=5000)
        assert np.median(error) < 0.03 and np.percentile(error, 99) < 0.5, (cam.id, np.percentile(error, [50, 99]))
        dx = fitted.x - x_true
        home = PARAMETER_INDEX["home_x"]
        assert np.linalg.norm(dx[home:home + 3]) < 0.6e-3, cam.id                  # metres
        assert np.linalg.norm(dx[PARAMETER_INDEX["home_rx"]:home]) < math.radians(0.03), cam.id
        assert abs(dx[0]) < 0.1 and abs(dx[1]) < 0.1, cam.id                        # px, of ~600
        assert np.array_equal(fitted.x[~fitted.mask], block.x[~block.mask])           # held where not freed
    error_m = np.linalg.norm(result.poses.markers_world() - problem.poses.markers_world(), axis=2)
    start_m = np.linalg.norm(problem.start_poses.markers_world() - problem.poses.markers_world(), axis=2)
    assert np.median(start_m) > 5e-3
    assert np.median(error_m) < 0.3e-3 and error_m.max() < 1e-3, np.percentile(error_m, [50, 100])
    assert np.allclose(result.poses.ground_world, GROUND_WORLD)
    # the residuals are the noise's, less the parameters' share
    residuals = np.concatenate(result.residuals_px)
    assert residuals.shape == (sum(len(b.matches) for b in problem.start), 2)
    n_free = sum(b.n_free for b in problem.start) + 5 * problem.poses.n_steps
    expected_px = NOISE_PX * math.sqrt(1.0 - n_free / residuals.size)
    assert abs(math.sqrt(np.mean(residuals ** 2)) / expected_px - 1.0) < 0.05
    assert np.isclose(result.cost, 0.5 * np.sum(residuals ** 2), rtol=1e-6)
    assert [c for _, c in costs] == sorted((c for _, c in costs), reverse=True) and result.iterations == len(costs)
    assert costs[-1][1] == pytest.approx(result.cost)


def test_the_covariance_matches_the_errors_spread(problem, solved):
    result, _ = solved
    z = []
    for fitted, cov, x_true in zip(result.cameras, result.covariance, problem.true_x):
        assert cov.shape == (fitted.n_free, fitted.n_free) == (len(FREE), len(FREE))
        assert np.allclose(cov, cov.T, rtol=1e-6, atol=0)
        assert np.all(np.diag(cov) > 0) and np.all(np.linalg.eigvalsh(cov) > -1e-12 * np.diag(cov).max())
        free = np.flatnonzero(fitted.mask)
        z.append((fitted.x[free] - x_true[free]) / np.sqrt(np.diag(cov)))
    z = np.concatenate(z)
    assert 0.4 < np.mean(z ** 2) < 2.0, np.round(z, 2)
    assert np.max(np.abs(z)) < 4.5


def test_the_huber_loss_keeps_outliers_from_pulling_the_cameras():
    free = ("fx", "fy", "home_rx", "home_ry", "home_rz", "home_x", "home_y", "home_z")
    problem = make_problem(["cam1", "cam2", "cam5"], 80, seed=4, free=free)
    rng = np.random.default_rng(9)
    blocks = []
    for block in problem.start:
        uv = block.matches.uv_px.copy()
        bad = rng.choice(len(uv), len(uv) // 30, replace=False)            # 3 % of the blobs 5-15 px off
        uv[bad] += rng.choice([-1.0, 1.0], (len(bad), 2)) * rng.uniform(5.0, 15.0, (len(bad), 2))
        blocks.append(dataclasses.replace(block, matches=dataclasses.replace(block.matches, uv_px=uv)))
    robust = adjust(blocks, problem.start_poses, 0.1, max_iterations=40)
    plain = adjust(blocks, problem.start_poses, None, max_iterations=40)
    for cam, r, p in zip(problem.truth, robust.cameras, plain.cameras):
        e_robust = np.median(model_error_px(cam, r.model.camera(r.x), n=3000))
        e_plain = np.median(model_error_px(cam, p.model.camera(p.x), n=3000))
        assert e_robust < 0.05 and e_robust < 0.1 * e_plain, (cam.id, e_robust, e_plain)
    # its cost is the Huber loss of the residuals
    norm = np.linalg.norm(np.concatenate(robust.residuals_px), axis=1)
    huber = np.where(norm <= 0.1, 0.5 * norm ** 2, 0.1 * (norm - 0.05))
    assert np.isclose(robust.cost, huber.sum(), rtol=1e-6)


# -- against the full normal equations ------------------------------------------------------

def _stacked_residuals(blocks, xs, poses: WandPoses, delta_pose) -> np.ndarray:
    points = poses.moved(delta_pose).points_world()
    return np.concatenate([b.residuals(x, points) for b, x in zip(blocks, xs)])


def _dense_jacobian(blocks, poses: WandPoses) -> tuple[np.ndarray, np.ndarray]:
    """Every residual's derivative by every free camera parameter and every pose's five numbers (central
    differences), and the residuals."""
    frees = [np.flatnonzero(b.mask) for b in blocks]
    xs = [b.x.copy() for b in blocks]
    zero = np.zeros((poses.n_steps, 5))
    r0 = _stacked_residuals(blocks, xs, poses, zero)
    columns = []
    for c, free in enumerate(frees):
        for j in free:
            h = 1e-4 * max(1.0, abs(xs[c][j])) if j < 4 else 1e-6
            plus = [x.copy() for x in xs]
            minus = [x.copy() for x in xs]
            plus[c][j] += h
            minus[c][j] -= h
            columns.append((_stacked_residuals(blocks, plus, poses, zero)
                            - _stacked_residuals(blocks, minus, poses, zero)) / (2 * h))
    for s in range(poses.n_steps):
        for k in range(5):
            h = 1e-6
            plus, minus = zero.copy(), zero.copy()
            plus[s, k] += h
            minus[s, k] -= h
            columns.append((_stacked_residuals(blocks, xs, poses, plus)
                            - _stacked_residuals(blocks, xs, poses, minus)) / (2 * h))
    return np.stack(columns, axis=1), r0


def _pose_delta(before: WandPoses, after: WandPoses) -> np.ndarray:
    """The (n_steps, 5) delta that :meth:`WandPoses.moved` turns ``before`` into ``after`` with."""
    along = after.direction_world / np.einsum("si,si->s", after.direction_world, before.direction_world)[:, None]
    turn = np.einsum("ski,si->sk", before.bases(), along - before.direction_world)
    return np.concatenate([after.origin_world - before.origin_world, turn], axis=1)


@pytest.fixture(scope="module")
def tiny():
    return make_problem(["cam3", "cam6"], 20, seed=6)


def test_the_schur_step_is_the_full_normal_equations_step(tiny):
    J, r = _dense_jacobian(tiny.start, tiny.start_poses)
    n_cam = sum(b.n_free for b in tiny.start)
    assert J.shape == (len(r), n_cam + 5 * 20)
    H = J.T @ J
    lam = 1e-3                                       # the first damping of adjust
    step = -np.linalg.solve(H + lam * np.diag(np.diag(H)), J.T @ r)
    xs = []
    at = 0
    for b in tiny.start:
        x = b.x.copy()
        x[b.mask] += step[at:at + b.n_free]
        at += b.n_free
        xs.append(x)
    delta_pose = step[n_cam:].reshape(20, 5)
    assert np.sum(_stacked_residuals(tiny.start, xs, tiny.start_poses, delta_pose) ** 2) < np.sum(r ** 2)
    one = adjust(tiny.start, tiny.start_poses, None, max_iterations=1)
    assert one.iterations == 1
    # the step adjust took: the cameras' and each pose's five numbers (origin, direction in its bases)
    taken = np.concatenate([np.concatenate([c.x[c.mask] - b.x[b.mask] for c, b in zip(one.cameras, tiny.start)]),
                            _pose_delta(tiny.start_poses, one.poses).ravel()])
    A = H + lam * np.diag(np.diag(H))
    error = taken - step
    assert math.sqrt(error @ A @ error) < 1e-5 * math.sqrt(step @ A @ step)
    well = np.abs(step) > 1e-3 * np.abs(step).max()
    assert np.allclose(taken[:n_cam], step[:n_cam], rtol=2e-3, atol=1e-9 * np.abs(step).max())
    assert np.allclose(taken[n_cam:], step[n_cam:], rtol=1e-4, atol=1e-6 * np.abs(step[n_cam:]).max())
    assert well.sum() > n_cam
    # the inputs are left alone
    assert all(np.array_equal(b.x, b.model.x0) for b in tiny.start)


def test_the_covariance_is_that_of_the_full_normal_equations(tiny):
    result = adjust(tiny.start, tiny.start_poses, None, max_iterations=30)
    J, r = _dense_jacobian(result.cameras, result.poses)
    n_cam = sum(b.n_free for b in result.cameras)
    n_obs = sum(len(b.matches) for b in result.cameras)
    sigma2 = float(r @ r) / (2 * n_obs - J.shape[1])
    full = sigma2 * np.linalg.inv(J.T @ J)
    at = 0
    for block, cov in zip(result.cameras, result.covariance):
        dense = full[at:at + block.n_free, at:at + block.n_free]
        at += block.n_free
        assert np.allclose(np.sqrt(np.diag(cov)), np.sqrt(np.diag(dense)), rtol=2e-3)
        corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
        corr_dense = dense / np.sqrt(np.outer(np.diag(dense), np.diag(dense)))
        assert np.abs(corr - corr_dense).max() < 2e-3
    assert at == n_cam
