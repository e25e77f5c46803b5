"""The scripted baselines: shared view checks, planners' building blocks, short real episodes."""

import numpy as np
import pytest

from oralscan.policy_models.baselines import (DenseSweepPolicy, FrontierNBVPolicy, HoldPolicy, ViewFilter,
                                              ViewFilterConfig, VolumetricNBVPolicy, relative_action)
from oralscan.policy_models.baselines.nbv_frontier import frontier_seeds
from oralscan.runtime.memory import frontier_mask
from oralscan.drivers.transforms import matrix_from_quat_wxyz, quat_wxyz_from_matrix, so3_exp
from oralscan.policy_models.baselines.view_filter import tcp_pose_from_proprio, view_poses
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.memory import FREE, OCCUPIED, UNKNOWN
from oralscan.runtime.observation import OBS_SPEC, build_proprio
from oralscan.runtime.session import SessionConfig
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.jaws import generate_jaw
from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig

WS = WorkspaceConfig()
SCALE = np.asarray(OBS_SPEC.action_scale)


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


@pytest.fixture(scope="module")
def rollout(kin):
    jaw = generate_jaw(10_003, "lower")
    return LockstepRollout(jaw, RolloutConfig(session=SessionConfig(horizon=12)), kinematics=kin)


def _pose(rng, centre=WS.centre_array):
    T = np.eye(4)
    T[:3, :3] = so3_exp(rng.normal(size=3))
    T[:3, 3] = centre + rng.uniform(-0.02, 0.02, 3)
    return T


# ------------------------------------------------------------------------------ pose helpers
def test_relative_action_is_the_sessions_inverse_for_small_moves():
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = _pose(rng)
        a_true = rng.uniform(-0.9, 0.9, 6)
        delta = np.eye(4)
        delta[:3, :3] = so3_exp(a_true[3:] * SCALE[3:])
        delta[:3, 3] = a_true[:3] * SCALE[:3]
        a = relative_action(T, T @ delta)
        np.testing.assert_allclose(a, a_true, atol=1e-9)


def test_relative_action_clamps_each_block_keeping_its_direction():
    T = np.eye(4)
    goal = np.eye(4)
    goal[:3, 3] = (0.05, -0.02, 0.0)            # 5 cm: five times the translation scale
    goal[:3, :3] = so3_exp(np.array([0.0, 0.0, 0.01]))   # a quarter of the rotation scale
    a = relative_action(T, goal)
    assert np.max(np.abs(a[:3])) == pytest.approx(1.0)
    np.testing.assert_allclose(a[:3] / np.linalg.norm(a[:3]), np.array([0.05, -0.02, 0.0]) / np.hypot(0.05, 0.02))
    np.testing.assert_allclose(a[3:], [0.0, 0.0, 0.25], atol=1e-12)


def test_tcp_pose_from_proprio_round_trips(kin):
    q = np.array([0.43, 0.63, 0.24, -1.83, -1.14, 1.1, -0.55])
    T = kin.fk(q, "tcp")
    p = build_proprio(q, np.zeros(7), T, WS.centre_array)
    np.testing.assert_allclose(tcp_pose_from_proprio(p, WS), T, atol=1e-6)
    qw = quat_wxyz_from_matrix(T[:3, :3])
    np.testing.assert_allclose(matrix_from_quat_wxyz(qw), T[:3, :3], atol=1e-12)


def test_view_poses_look_at_the_target_from_the_depth_with_minimal_roll():
    rng = np.random.default_rng(2)
    targets = rng.normal(size=(50, 3))
    dirs = rng.normal(size=(50, 3))
    depth = rng.uniform(0.002, 0.02, 50)
    hint = np.array([1.0, 0.0, 0.0])
    T = view_poses(targets, dirs, depth, hint, 0.0115)
    z = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    for i in range(50):
        R = T[i, :3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], z[i], atol=1e-12)
        camera = T[i, :3, 3] - 0.0115 * R[:, 2]
        np.testing.assert_allclose(camera + depth[i] * z[i], targets[i], atol=1e-12)
        # x is the hint's projection onto the image plane: no other unit x is closer to it
        proj = hint - (hint @ z[i]) * z[i]
        np.testing.assert_allclose(R[:, 0], proj / np.linalg.norm(proj), atol=1e-12)


# ------------------------------------------------------------------------------ view filter
def _project(vf, T_tcp, p):
    """Reference pinhole projection with divisions: (u, v, z)."""
    R, o = T_tcp[:3, :3], T_tcp[:3, 3] - vf.tcp_offset * T_tcp[:3, 2]
    X = R.T @ (p - o)
    u = vf.K[0, 0] * X[0] / X[2] + vf.K[0, 1] * X[1] / X[2] + vf.K[0, 2]
    v = vf.K[1, 1] * X[1] / X[2] + vf.K[1, 2]
    return u, v, X[2]


def test_in_frustum_matches_a_reference_projection(kin):
    vf = ViewFilter(WS, kin)
    rng = np.random.default_rng(3)
    views = np.stack([_pose(rng) for _ in range(6)])
    pts = np.concatenate([views[i, :3, 3] + rng.normal(size=(300, 3)) * 0.008 for i in range(6)])
    got = vf.in_frustum(views, pts)
    H, W = vf.image_shape
    m = vf.cfg.fov_margin
    lo, hi = vf.depth_range[0] + vf.cfg.depth_margin, vf.depth_range[1] - vf.cfg.depth_margin
    for i in range(6):
        want = []
        for p in pts:
            u, v, z = _project(vf, views[i], p)
            want.append(lo <= z <= hi and abs(u - (W - 1) / 2) <= (1 - m) * W / 2 and abs(v - (H - 1) / 2) <= (1 - m) * H / 2)
        # float32 arithmetic may flip points within ~1e-6 of a border; none of these are there
        assert np.count_nonzero(got[i] != np.array(want)) <= 1
        assert 20 < np.count_nonzero(want) < len(pts)


def test_geometric_checks_reject_each_violation(kin):
    vf = ViewFilter(WS, kin)
    c = WS.centre_array
    down = np.diag([1.0, -1.0, -1.0])
    def view(tcp, depth=0.0115):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = down, tcp
        target = tcp + (depth - vf.tcp_offset) * down[:, 2]
        return T, target
    good = view(c + [0.0, 0.02, 0.005])
    outside_box = view(c + [0.0, 0.0, 0.035])                      # box is ±0.03 m in z
    outside_support = view(c + [0.048, 0.0, 0.0])                  # inside the box, support is ±0.045 in x
    too_deep = view(c + [0.0, 0.02, 0.005], depth=0.0215)           # beyond depth_max − margin
    T = np.stack([v[0] for v in (good, outside_box, outside_support, too_deep)])
    tg = np.stack([v[1] for v in (good, outside_box, outside_support, too_deep)])
    assert vf.geometric_ok(T, tg).tolist() == [True, False, False, False]
    off_axis = tg[0] + 0.0075 * down[:, 0]                         # 7.5 mm sideways at 11.5 mm: outside
    assert not vf.geometric_ok(T[:1], off_axis[None])[0]


def test_select_skips_ik_infeasible_and_worthless_candidates(kin):
    vf = ViewFilter(WS, kin, ViewFilterConfig(max_ik_checks=3))
    q = np.array([0.43, 0.63, 0.24, -1.83, -1.14, 1.1, -0.55])
    T_now = kin.fk(q, "tcp")
    near = T_now.copy()
    near[:3, 3] += (0.003, 0.0, 0.0)
    far = T_now.copy()
    far[:3, 3] = (1.5, 0.0, 0.2)                                   # beyond the arm's reach
    views = np.stack([near, far, T_now])
    assert vf.select(q, views, np.array([1.0, 5.0, 0.0]), np.ones(3, bool)) == 0
    assert vf.select(q, views, np.array([1.0, 5.0, 0.0]), np.array([False, True, True])) is None


# ------------------------------------------------------------------------------ planners
def test_volumetric_candidate_grid_has_192_views_on_the_paper_grid():
    pol = VolumetricNBVPolicy(WS)
    assert pol.n_candidates == 192
    target = WS.centre_array + [0.0, 0.01, 0.0]
    views = pol.candidates(target, np.array([1.0, 0.0, 0.0]))
    cams = views[:, :3, 3] - pol.filter.tcp_offset * views[:, :3, 2]
    dist = np.linalg.norm(cams - target, axis=1)
    assert sorted(set(np.round(dist, 6))) == sorted(pol.cfg.radii)
    np.testing.assert_allclose(np.einsum("ij,ij->i", views[:, :3, 2], (target - cams) / dist[:, None]), 1.0)


def test_observable_unknown_is_the_boundary_of_free_space():
    s = np.full((5, 5, 5), UNKNOWN, dtype=np.uint8)
    s[2, 2, 2] = FREE
    s[2, 2, 3] = OCCUPIED
    obs = frontier_mask(s)
    assert obs.sum() == 5                                      # 6 face neighbours minus the occupied one
    assert obs[1, 2, 2] and obs[2, 2, 1] and not obs[2, 2, 3] and not obs[0, 0, 0]


def test_frontier_seeds_on_a_half_scanned_plate():
    """A floor of occupied voxels seen from above on x < 6 only: seeds sit on the edge toward
    the unseen half, normals point up into the free space."""
    s = np.full((12, 8, 6), UNKNOWN, dtype=np.uint8)
    s[:6, :, 3:] = FREE
    s[:6, :, 2] = OCCUPIED
    seeds = frontier_seeds(s, WS)
    ijk = np.floor((seeds.points - WS.grid_origin) / WS.voxel_size).astype(int)
    assert len(seeds.weights) > 0 and np.all(seeds.weights > 0)
    np.testing.assert_allclose(seeds.normals[:, 2], 1.0, atol=0.3)
    edge = ijk[:, 0] == 5
    interior = (ijk[:, 0] > 0) & (ijk[:, 0] < 5) & (ijk[:, 1] > 0) & (ijk[:, 1] < 7)
    assert np.count_nonzero(edge) == 8                       # the whole edge row
    assert not np.any(interior)                              # fully seen, dense interior: no seeds
    # the grid's own border is sparse (low density) but weighs less than the edge toward the unseen half
    assert seeds.weights[edge].mean() > seeds.weights[~edge].mean()


def test_dense_sweep_plans_every_region_along_the_arch(rollout):
    pol = DenseSweepPolicy(rollout.jaw, rollout.T_world_jaw, WS, rollout.kinematics)
    q = rollout.q_start
    proprio = build_proprio(q, np.zeros(7), rollout.T_world_tcp_start, WS.centre_array)
    a = pol.act(np.zeros((3, 51, 55, 30), np.float32), proprio)
    assert a.shape == (6,) and np.all(np.abs(a) <= 1.0 + 1e-12)
    wp = np.stack(pol.waypoints)
    assert len(wp) >= 3 * len(rollout.jaw.tooth_ids) - pol.rejected
    z = wp[:, :3, 2]
    assert np.count_nonzero(z[:, 2] < -0.9) >= len(rollout.jaw.tooth_ids) // 2     # occlusal: looking down
    assert np.count_nonzero(np.abs(z[:, 2]) < 0.8) >= len(rollout.jaw.tooth_ids)    # buccal / lingual: tilted
    # every kept waypoint passes the shared checks
    assert np.all(pol.filter.geometric_ok(wp, wp[:, :3, 3]))


def test_dense_sweep_planned_up_front_matches_planning_on_the_first_act(rollout):
    ws = rollout.cfg.workspace
    lazy = DenseSweepPolicy(rollout.jaw, rollout.T_world_jaw, ws, rollout.kinematics)
    eager = DenseSweepPolicy(rollout.jaw, rollout.T_world_jaw, ws, rollout.kinematics, q_plan=rollout.q_start)
    proprio = build_proprio(rollout.q_start, np.zeros(7), rollout.T_world_tcp_start, ws.centre_array)
    memory = np.zeros((3, 51, 55, 30), np.float32)
    checks = eager.filter.ik_checks
    np.testing.assert_allclose(eager.act(memory, proprio), lazy.act(memory, proprio), atol=1e-5)
    assert eager.filter.ik_checks == checks                       # no planning inside act
    assert len(eager.waypoints) == len(lazy.waypoints)
    np.testing.assert_allclose(np.stack(eager.waypoints), np.stack(lazy.waypoints), atol=1e-5)
    eager.reset()
    assert eager.index == 0 and len(eager.waypoints) == len(lazy.waypoints)


def test_every_baseline_beats_holding_still(rollout):
    hold = rollout.run(HoldPolicy(), "hold")
    ws = rollout.cfg.workspace
    policies = {"dense-sweep": DenseSweepPolicy(rollout.jaw, rollout.T_world_jaw, ws, rollout.kinematics),
                "nbv-volumetric": VolumetricNBVPolicy(ws, rollout.kinematics),
                "nbv-frontier": FrontierNBVPolicy(ws, rollout.kinematics)}
    assert hold.executed_steps == 12 and np.ptp(hold.tcp_positions, axis=0).max() < 1e-9
    for name, pol in policies.items():
        r = rollout.run(pol, name)
        assert r.executed_steps == 12, name
        assert r.metrics.avg_coverage > hold.metrics.avg_coverage + 0.03, (name, r.metrics.avg_coverage,
                                                                             hold.metrics.avg_coverage)
        assert r.metrics.auc > hold.metrics.auc, name
        assert np.linalg.norm(np.ptp(r.tcp_positions, axis=0)) > 0.003, name    # it moved


def test_a_planner_episode_is_deterministic(rollout):
    ws = rollout.cfg.workspace
    a = rollout.run(FrontierNBVPolicy(ws, rollout.kinematics), "f")
    b = rollout.run(FrontierNBVPolicy(ws, rollout.kinematics), "f")
    np.testing.assert_array_equal(a.c_bar, b.c_bar)
    np.testing.assert_array_equal(a.tcp_positions, b.tcp_positions)
