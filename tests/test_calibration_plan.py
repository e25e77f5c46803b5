"""The calibration pose plan: varied, IK-feasible views inside the workspace, clear of the phantom.

The phantom is the twin's jaw (``generate_jaw(0)``) with its dental centre on the shipped twin
runtime config's workspace centre; the kinematics carry the nominal mount.
"""

import math

import numpy as np
import open3d as o3d
import pytest

from oralscan.calibration.handeye import check_motions, relative_motions
from oralscan.calibration.plan import (PlanConfig, PlanError, path_samples, plan_poses,
                                       predicted_view_points, wand_points)
from oralscan.calibration.views import Phantom
from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.fr3 import limits as fr3
from oralscan.drivers.fr3.description import load_mount
from oralscan.drivers.transforms import invert_pose, rotation_angle
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DEPTH_MAX, DEPTH_MIN
from oralscan.runtime.runtime_config import load_runtime_config
from oralscan.runtime.safety import Supervisor, WorkspaceFrame
from oralscan.sim_twin.jaws import generate_jaw
from oralscan.sim_twin.scanner import SimScanner

SMALL = PlanConfig(n_poses=6, n_candidates=120)


@pytest.fixture(scope="module")
def setup():
    jaw = generate_jaw(0, "lower")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(jaw.vertices)),
                                     o3d.utility.Vector3iVector(np.array(jaw.faces)))
    rt = load_runtime_config()
    P = np.eye(4)
    P[:3, 3] = rt.workspace.centre
    cam = SimScanner().camera_info
    s = dict(phantom=Phantom(mesh, n_samples=50_000), rt=rt, P=P, kin=Kinematics(), mount=load_mount(),
             ws=WorkspaceFrame(np.array(rt.workspace.centre)),
             camera=(cam.K, cam.width, cam.height, (DEPTH_MIN, DEPTH_MAX)))
    s["plan"] = _plan(s, SMALL)
    return s


def _plan(s, cfg):
    return plan_poses(s["kin"], s["phantom"], s["P"], s["mount"], s["rt"].safety, s["ws"],
                      np.array(s["rt"].control.seed_q), s["camera"],
                      s["rt"].trajectory.position_margin, cfg)


def _legs(plan):
    """Every straight move of the plan, in order, from the approach pose to the retract pose."""
    poses = [plan.T_base_approach]
    for p in plan.poses:
        poses += list(p.via) + [p.T_base_tcp]
    poses.append(plan.T_base_retract)
    return list(zip(poses[:-1], poses[1:]))


def test_views_are_ik_feasible_inside_the_joint_margin(setup):
    plan, kin = setup["plan"], setup["kin"]
    margin = setup["rt"].trajectory.position_margin
    assert len(plan.poses) == SMALL.n_poses
    for p in plan.poses:
        err = kin.pose_error(p.q, p.T_base_tcp)
        assert err[0] < 1e-4 and err[1] < 1e-3
        assert np.all(p.q >= fr3.Q_MIN + margin) and np.all(p.q <= fr3.Q_MAX - margin)
    assert kin.pose_error(plan.q_approach, plan.T_base_approach)[0] < 1e-6


def test_every_waypoint_and_move_stays_in_the_workspace(setup):
    sup = Supervisor(setup["rt"].safety, 0.01)
    for a, b in _legs(setup["plan"]):
        for T in path_samples(a, b, 0.002, 0.0):
            assert sup.check_target(T, setup["ws"]).ok


def test_wand_keeps_clearance_along_every_move(setup):
    s, cfg = setup, SMALL
    wand = wand_points(s["mount"], s["kin"].T_flange_scanner, spacing=0.002)
    T_tcp_scanner = invert_pose(s["kin"].T_scanner_tcp)
    T = np.concatenate([path_samples(a, b, 0.5 * cfg.clearance, 0.25) for a, b in _legs(s["plan"])])
    M = np.einsum("ij,njk,kl->nil", invert_pose(s["P"]), T, T_tcp_scanner)
    pts = (np.einsum("nij,kj->nki", M[:, :3, :3], wand) + M[:, None, :3, 3]).reshape(-1, 3)
    closest, _ = s["phantom"].closest(pts)
    gap = np.linalg.norm(pts - closest, axis=1).min() - s["mount"].wand_radius
    assert gap >= cfg.clearance - 2e-4


def test_views_see_the_phantom_from_varied_orientations(setup):
    s, plan = setup, setup["plan"]
    K, w, h, rng = s["camera"]
    T_ts = invert_pose(s["kin"].T_scanner_tcp)
    for p in plan.poses:
        T_ps = invert_pose(s["P"]) @ p.T_base_tcp @ T_ts
        assert predicted_view_points(s["phantom"], T_ps, K, w, h, rng, 2) >= SMALL.min_view_points
        # looking down within the tilt bound
        assert math.degrees(math.acos(-p.T_base_tcp[2, 2])) <= math.degrees(SMALL.max_tilt) + 1e-6
    R = [p.T_base_tcp[:3, :3] for p in plan.poses]
    angles = [rotation_angle(a.T @ b) for i, a in enumerate(R) for b in R[i + 1:]]
    assert math.degrees(max(angles)) > 40.0 and math.degrees(min(angles)) > 3.0
    F = np.array([s["kin"].fk(p.q, "flange") for p in plan.poses])
    A, _, _ = relative_motions(F, F, "all")
    check_motions(A)  # the motions can determine X


def test_too_little_rotation_is_refused(setup):
    cfg = PlanConfig(n_poses=4, n_candidates=30, min_tilt=0.0, max_tilt=math.radians(1.0),
                     max_roll=math.radians(1.0))
    with pytest.raises(PlanError, match="cannot determine the hand-eye transform"):
        _plan(setup, cfg)


def test_infeasible_views_name_the_failing_check(setup):
    cfg = PlanConfig(n_poses=4, n_candidates=20, min_view_points=1_000_000)
    with pytest.raises(PlanError, match="'view' check"):
        _plan(setup, cfg)


def test_config_is_validated():
    with pytest.raises(ConfigError, match="min_tilt"):
        from_dict(PlanConfig, {"min_tilt": 0.5, "max_tilt": 0.2}, prefix="plan")
    with pytest.raises(ConfigError, match="plan.n_poses"):
        from_dict(PlanConfig, {"n_poses": 1}, prefix="plan")
