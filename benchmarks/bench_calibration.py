"""Hand-eye calibration timings: AX = XB solvers, per-view registration, joint refinement.

Run: ``.venv/bin/python benchmarks/bench_calibration.py``. Prints median and p95 wall time of
each stage on a synthetic set of 12 depth views (60 × 72 rays, 10 µm noise) of a procedural
lower jaw, and the accuracy reached against the known X. The paper reports no timing or accuracy
figure for its hand-eye calibration ("standard hand-eye calibration", appendix), so none is
printed beside ours.
"""

from __future__ import annotations

import math
import time

import numpy as np
import open3d as o3d

from oralscan.calibration.handeye import (METHODS, invert_pose, make_pose, pose_error, so3_exp,
                                          solve_hand_eye)
from oralscan.calibration.refine import refine_hand_eye, solve_and_refine
from oralscan.calibration.views import Phantom, coarse_guesses, register_view
from oralscan.drivers.fr3.description import T_flange_scanner
from oralscan.sim_twin.jaws.generator import generate_jaw


def _look_at(target: np.ndarray, direction: np.ndarray, dist: float, roll: float) -> np.ndarray:
    z = -direction / np.linalg.norm(direction)
    x = np.cross(np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0]), z)
    x /= np.linalg.norm(x)
    return make_pose(np.stack([x, np.cross(z, x), z], 1) @ so3_exp(np.array([0, 0, roll])),
                     target - z * dist)


def _view(phantom: Phantom, T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    v, u = np.meshgrid(np.linspace(-0.5, 0.5, 60), np.linspace(-0.6, 0.6, 72), indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    z = phantom.cast(np.tile(T[:3, 3], (len(rays), 1)), rays @ T[:3, :3].T)
    ok = np.isfinite(z) & (z > 0.001) & (z < 0.022)
    return rays[ok] * (z[ok] + rng.normal(0.0, 1e-5, ok.sum()))[:, None]


def _timed(fn, repeats: int) -> tuple[float, float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.percentile(times, 95)), out


def main() -> None:
    rng = np.random.default_rng(0)
    jaw = generate_jaw(1, "lower")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(jaw.vertices)),
                                     o3d.utility.Vector3iVector(np.array(jaw.faces)))
    phantom = Phantom(mesh)
    X_nom = T_flange_scanner()
    X_true = X_nom @ make_pose(so3_exp(np.radians([2.0, -1.5, 1.0])), np.array([3e-3, -2.5e-3, 2e-3]))
    P = make_pose(so3_exp(np.array([0.0, 0.0, 0.4])), np.array([0.5, 0.05, 0.1]))
    teeth = np.array(jaw.vertices[jaw.labels != 0])
    C = []
    for _ in range(12):
        th, ph = rng.uniform(0, math.radians(35)), rng.uniform(0, 2 * math.pi)
        d = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        C.append(_look_at(teeth[rng.integers(len(teeth))], d, 0.012, rng.uniform(-math.pi, math.pi)))
    C = np.array(C)
    F = np.einsum("ij,njk,kl->nil", P, C, invert_pose(X_true))
    points = [_view(phantom, c, rng) for c in C]
    guesses = coarse_guesses(F, X_nom, P)

    rows = []
    med, p95, _ = _timed(lambda: register_view(points[0], phantom, guesses[0]), 10)
    rows.append(("register one view (ICP, ~4k points)", med, p95, ""))
    regs = [register_view(p, phantom, g) for p, g in zip(points, guesses)]
    ok = [i for i, r in enumerate(regs) if r.accepted]
    Cr = np.array([regs[i].T_phantom_scanner for i in ok])
    for m in METHODS:
        med, p95, he = _timed(lambda m=m: solve_hand_eye(F[ok], Cr, m), 20)
        dt, dr = pose_error(he.X, X_true)
        rows.append((f"AX=XB {m} ({len(ok)} views)", med, p95,
                     f"{dt * 1e6:.2f} µm, {math.degrees(dr):.4f}°"))
    he = solve_hand_eye(F[ok], Cr)
    sub = [points[i] for i in ok]
    med, p95, res = _timed(lambda: refine_hand_eye(sub, F[ok], he.X, P, phantom), 5)
    dt, dr = pose_error(res.X, X_true)
    rows.append(("joint refinement from AX=XB", med, p95,
                 f"{dt * 1e6:.2f} µm, {math.degrees(dr):.4f}°, rms {res.rms * 1e6:.1f} µm"))
    med, p95, sol = _timed(lambda: solve_and_refine(points, F, phantom, X_nom, P), 3)
    dt, dr = pose_error(sol.X, X_true)
    rows.append((f"solve_and_refine (12 views, {len(sol.used_views)} used)", med, p95,
                 f"{dt * 1e6:.2f} µm, {math.degrees(dr):.4f}°"))

    print(f"{'stage':44s} {'median ms':>10s} {'p95 ms':>10s}  error vs. true X")
    for name, med, p95, note in rows:
        print(f"{name:44s} {med * 1e3:10.2f} {p95 * 1e3:10.2f}  {note}")
    print("paper: no figure for hand-eye calibration time or accuracy")


if __name__ == "__main__":
    main()
