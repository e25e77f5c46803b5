"""Per-view registration and joint ICP refinement on synthetic depth views of a jaw phantom.

The phantom is a procedural lower jaw (``oralscan.sim_twin.jaws.generate_jaw``, ~92 × 58 mm);
views are ray-cast from scanner poses 12 mm from points on its teeth (tilted up to 35°, any roll)
through a 60 × 72 pinhole grid covering ~14 × 12 mm, with 10 µm Gaussian depth noise, exactly as
a depth frame gives them (z-depth × ray). The true X is the nominal mount
(``oralscan.drivers.fr3.description``) perturbed by 4.4 mm and 2.7°.

Reached here (10 views, seed 3): from the nominal guess 8 views register (within 7 µm / 0.05°)
and 2 fall into local minima 6.5–6.8 mm off, which the fitness / RMSE checks reject; AX = XB on
the 8 is within 5 µm / 0.016° (all three methods); the joint refinement reaches 0.23 µm /
0.0006° of the truth at a final RMS of 7.6 µm, from the AX = XB result or straight from the
nominal mount. ``solve_and_refine`` re-registers the rejected views from the solved X and uses
all 10 (0.20 µm / 0.0005°); with the phantom placement also unknown (2.7 mm / 2.4° off) it
recovers X within 0.24 µm / 0.0009° and the placement within 0.26 µm / 0.0005°. Asserted: the issue's 0.1 mm /
0.05°, and a tighter 10 µm / 0.01°.
"""

import math

import numpy as np
import open3d as o3d
import pytest

from oralscan.calibration.handeye import (
    estimate_T_base_phantom, invert_pose, make_pose, pose_error, so3_exp, solve_hand_eye)
from oralscan.calibration.refine import (
    RefineConfig, refine_hand_eye, solve_and_refine, view_residuals)
from oralscan.calibration.views import (
    Phantom, ViewRegistrationConfig, coarse_guesses, register_view, register_views)
from oralscan.drivers.fr3.description import T_flange_scanner
from oralscan.sim_twin.jaws.generator import generate_jaw

X_NOMINAL = T_flange_scanner()
X_TRUE = X_NOMINAL @ make_pose(so3_exp(np.radians([2.0, -1.5, 1.0])),
                               np.array([3e-3, -2.5e-3, 2e-3]))
T_BASE_PHANTOM = make_pose(so3_exp(np.array([0.0, 0.0, 0.4])), np.array([0.5, 0.05, 0.1]))


def flat_plate_mesh(size=0.04, step=2e-3):
    """A flat (size × size) m square mesh in the z = 0 plane, facing +z."""
    n = int(round(size / step)) + 1
    xs = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([a, c, d], -1).reshape(-1, 3)])
    verts = np.stack([X, Y, np.zeros_like(X)], -1).reshape(-1, 3)
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts),
                                     o3d.utility.Vector3iVector(tris))


def look_at(target, direction, dist, roll):
    """Scanner pose (4, 4) whose optical axis (+z) points along -direction at ``target``."""
    z = -direction / np.linalg.norm(direction)
    x = np.cross(np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0]), z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], 1) @ so3_exp(np.array([0, 0, roll]))
    return make_pose(R, target - z * dist)


def scanner_poses(n, rng, targets, tilt=math.radians(35), dist=0.012):
    """n scanner poses 12 mm from random ``targets`` (K, 3), tilted from +z, any roll."""
    poses = []
    for _ in range(n):
        target = targets[rng.integers(len(targets))]
        th, ph = rng.uniform(0, tilt), rng.uniform(0, 2 * math.pi)
        d = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        poses.append(look_at(target, d, dist, rng.uniform(-math.pi, math.pi)))
    return np.array(poses)


def depth_points(phantom, T_phantom_scanner, rng, noise=1e-5, hw=(60, 72), half=(0.5, 0.6)):
    """Scanner-frame points (P, 3) m of one simulated depth frame (valid depth 1–22 mm)."""
    v, u = np.meshgrid(np.linspace(-half[0], half[0], hw[0]), np.linspace(-half[1], half[1], hw[1]),
                       indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    R, t = T_phantom_scanner[:3, :3], T_phantom_scanner[:3, 3]
    z = phantom.cast(np.tile(t, (len(rays), 1)), rays @ R.T)  # unit-z rays: t_hit is z-depth
    ok = np.isfinite(z) & (z > 0.001) & (z < 0.022)
    return rays[ok] * (z[ok] + rng.normal(0.0, noise, ok.sum()))[:, None]


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    jaw = generate_jaw(0, "lower")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(jaw.vertices)),
                                     o3d.utility.Vector3iVector(np.array(jaw.faces)))
    phantom = Phantom(mesh, n_samples=100_000)
    C = scanner_poses(10, rng, np.array(jaw.vertices[jaw.labels != 0]))
    F = np.einsum("ij,njk,kl->nil", T_BASE_PHANTOM, C, invert_pose(X_TRUE))  # F X = P C
    points = [depth_points(phantom, c, rng) for c in C]
    regs = register_views(points, phantom, coarse_guesses(F, X_NOMINAL, T_BASE_PHANTOM))
    return dict(phantom=phantom, C=C, F=F, points=points, regs=regs)


def _within(T, T_ref, max_t, max_r_deg):
    dt, dr = pose_error(T, T_ref)
    return dt < max_t and math.degrees(dr) < max_r_deg


def test_nominal_guess_is_several_mm_off():
    dt, dr = pose_error(X_NOMINAL, X_TRUE)
    assert dt > 4e-3 and math.degrees(dr) > 2.5


def test_views_register_or_are_rejected(scene):
    accepted = 0
    for reg, C in zip(scene["regs"], scene["C"]):
        if reg.accepted:
            accepted += 1
            assert reg.fitness > 0.99 and 5e-6 < reg.rmse < 15e-6  # ~ the 10 µm depth noise
            assert _within(reg.T_phantom_scanner, C, 20e-6, 0.05)
        else:  # a rejected view really is misregistered (a local minimum), never a good one
            assert pose_error(reg.T_phantom_scanner, C)[0] > 1e-3
            assert reg.reason.startswith(("fitness ", "rmse "))
    assert accepted >= 6


def _accepted(scene):
    ok = [i for i, r in enumerate(scene["regs"]) if r.accepted]
    return ok, np.array([scene["regs"][i].T_phantom_scanner for i in ok])


def test_solve_then_refine_recovers_hand_eye(scene):
    ok, C = _accepted(scene)
    F = scene["F"][ok]
    he = solve_hand_eye(F, C, "park_martin")
    assert _within(he.X, X_TRUE, 50e-6, 0.03)
    res = refine_hand_eye([scene["points"][i] for i in ok], F, he.X, T_BASE_PHANTOM,
                          scene["phantom"])
    assert res.converged
    assert _within(res.X, X_TRUE, 0.1e-3, 0.05)  # the bound
    assert _within(res.X, X_TRUE, 10e-6, 0.01)
    assert 6e-6 < res.rms < 11e-6 and res.per_view_rms.shape == (len(ok),)
    assert np.all(res.per_view_rms < 13e-6) and np.all(res.per_view_inlier_fraction > 0.99)


def test_refine_from_nominal_mount_directly(scene):
    res = refine_hand_eye(scene["points"], scene["F"], X_NOMINAL, T_BASE_PHANTOM, scene["phantom"])
    assert res.initial_rms > 1e-3 and res.rms < 11e-6
    assert _within(res.X, X_TRUE, 10e-6, 0.01)


def test_solve_and_refine_reregisters_rejected_views(scene):
    sol = solve_and_refine(scene["points"], scene["F"], scene["phantom"], X_NOMINAL,
                           T_BASE_PHANTOM, method="tsai_lenz")
    assert sol.used_views == tuple(range(10))  # the first pass's rejects recovered
    assert all(r.accepted for r in sol.registrations)
    assert _within(sol.X, X_TRUE, 10e-6, 0.01)
    assert sol.hand_eye.method == "tsai_lenz" and sol.refinement.converged


def test_unknown_phantom_placement_solved_jointly(scene):
    P_guess = T_BASE_PHANTOM @ make_pose(so3_exp(np.radians([1.0, -1.0, 2.0])),
                                         np.array([-2e-3, 1.5e-3, 1e-3]))
    sol = solve_and_refine(scene["points"], scene["F"], scene["phantom"], X_NOMINAL, P_guess,
                           method="daniilidis", refine_config=RefineConfig(estimate_phantom_pose=True))
    assert len(sol.used_views) >= 8
    assert _within(sol.X, X_TRUE, 10e-6, 0.01)
    assert _within(sol.refinement.T_base_phantom, T_BASE_PHANTOM, 10e-6, 0.01)


def test_joint_refinement_from_offsets_in_both_unknowns(scene):
    rng = np.random.default_rng(11)
    ok, C = _accepted(scene)
    points, F = [scene["points"][i] for i in ok], scene["F"][ok]
    he = solve_hand_eye(F, C, "daniilidis")
    P0 = estimate_T_base_phantom(F, C, he.X)
    assert _within(P0, T_BASE_PHANTOM, 50e-6, 0.05)
    X0 = he.X @ make_pose(so3_exp(rng.normal(size=3) * 0.01), rng.normal(size=3) * 5e-4)
    P0 = P0 @ make_pose(so3_exp(rng.normal(size=3) * 0.005), rng.normal(size=3) * 5e-4)
    res = refine_hand_eye(points, F, X0, P0, scene["phantom"],
                          RefineConfig(estimate_phantom_pose=True))
    assert res.converged
    assert _within(res.X, X_TRUE, 10e-6, 0.01)
    assert _within(res.T_base_phantom, T_BASE_PHANTOM, 10e-6, 0.01)


def test_wrong_calibration_shows_in_view_residuals(scene):
    args = (scene["points"], scene["F"])
    good, frac = view_residuals(*args, X_TRUE, T_BASE_PHANTOM, scene["phantom"])
    assert np.all(good < 13e-6) and np.all(frac > 0.99)
    X_bad = X_TRUE @ make_pose(so3_exp(np.radians([0.0, 0.3, 0.0])), np.array([3e-4, 0, 0]))
    bad, _ = view_residuals(*args, X_bad, T_BASE_PHANTOM, scene["phantom"])
    assert np.median(bad) > 5 * np.median(good)


def test_refine_refuses_start_far_from_phantom(scene):
    far = X_TRUE @ make_pose(np.eye(3), np.array([0.0, 0.0, -0.05]))
    with pytest.raises(ValueError, match="refinement lost the phantom"):
        refine_hand_eye(scene["points"], scene["F"], far, T_BASE_PHANTOM, scene["phantom"])


def test_joint_offsets_need_the_views_joints(scene):
    cfg = RefineConfig(estimate_joint_offsets=True)
    args = (scene["points"], scene["F"], X_TRUE, T_BASE_PHANTOM, scene["phantom"], cfg)
    with pytest.raises(ValueError, match="needs the views' joints and the flange FK"):
        refine_hand_eye(*args)
    with pytest.raises(ValueError, match=r"joints must be finite \(\d+, 7\) rad"):
        refine_hand_eye(*args, np.zeros((len(scene["F"]), 6)), lambda q: np.eye(4))


def test_poor_views_rejected_with_reason(scene):
    phantom, C, points = scene["phantom"], scene["C"], scene["points"]
    few = register_view(points[0][:100], phantom, C[0])
    assert not few.accepted and few.reason == "only 100 valid points (need 300)"
    # points that do not come from the phantom (a view of something else)
    rng = np.random.default_rng(5)
    junk = points[0] + rng.normal(0, 1e-3, points[0].shape)
    bad = register_view(junk, phantom, C[0])
    assert not bad.accepted and bad.reason.startswith("fitness ")
    # a flat phantom: in-plane position unconstrained
    flat = Phantom(flat_plate_mesh(), n_samples=20_000)
    pose = look_at(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.012, 0.3)
    flat_view = register_view(depth_points(flat, pose, rng), flat, pose,
                              ViewRegistrationConfig(min_normal_spread=1e-3))
    assert not flat_view.accepted and flat_view.reason.startswith("surface too flat")
    with pytest.raises(ValueError, match=r"view points must be \(P, 3\)"):
        register_view(points[0][:, :2], phantom, C[0])
