"""Simulated-world timings: jaw generation, reference sampling, scanner frame, coverage update.

Run: .venv/bin/python benchmarks/bench_sim.py [--frames N]

The scan path visits every tooth with occlusal, buccal and lingual views at the 11.5 mm mid
working distance (scanner noise on), twice: the second pass re-scans covered surface, as a
policy does. Coverage updates use the default gated tracker (τ_cov = 0.3 mm) on the frame's
points in world. Paper (appendix, simulated timing table): coverage-tracker update 4.73 ms
mean, 4.88 ms p95 (KDTree + visibility gate).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from oralscan.sim_twin.coverage import CoverageTracker
from oralscan.sim_twin.jaws import ReferenceSurfaces, generate_jaw
from oralscan.sim_twin.scanner import SimScanner, depth_to_points


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) T_world_scanner: optical z toward ``target``, x right, y down."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def scan_path(jaw, distance: float = 0.0115) -> list[np.ndarray]:
    """Occlusal, buccal and lingual views of every tooth (T_world_scanner, world = jaw)."""
    poses = []
    for tooth in jaw.tooth_ids:
        T = jaw.tooth_frames[tooth]
        top = T[:3, 3] + T[:3, 2] * 0.006
        buccal, z = T[:3, 1], T[:3, 2]
        for direction in (z, (buccal + z) / np.sqrt(2.0), (-buccal + z) / np.sqrt(2.0)):
            poses.append(look_at(top + direction * distance, top, up=T[:3, 0]))
    return poses


def stats(name: str, seconds: list[float], paper: str = "") -> None:
    ms = np.asarray(seconds) * 1e3
    print(f"{name:<34s} median {np.median(ms):7.3f} ms   p95 {np.percentile(ms, 95):7.3f} ms"
          f"   (n={len(ms)}){'   paper: ' + paper if paper else ''}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jaws", type=int, default=5, help="jaws to generate for the generation timing")
    args = ap.parse_args()
    gen, refs = [], []
    for seed in range(args.jaws):
        t = time.perf_counter()
        jaw = generate_jaw(seed, "lower" if seed % 2 else "upper")
        gen.append(time.perf_counter() - t)
        t = time.perf_counter()
        ref = ReferenceSurfaces.from_jaw(jaw)
        refs.append(time.perf_counter() - t)
    jaw = generate_jaw(0, "lower")
    ref = ReferenceSurfaces.from_jaw(jaw)
    print(f"jaw {jaw.id}: {len(jaw.vertices)} vertices, {len(jaw.faces)} faces; reference "
          f"{ref.size} samples ({int((~ref.is_gum).sum())} teeth, {int(ref.is_gum.sum())} adj. gum)")
    stats("generate_jaw", gen)
    stats("ReferenceSurfaces.from_jaw", refs)

    scanner = SimScanner()
    scanner.set_mesh(jaw.vertices, jaw.faces)
    tracker = CoverageTracker(ref)
    rng = np.random.default_rng(0)
    poses = scan_path(jaw)
    render, back, update = [], [], []
    first_pass, second_pass = [], []
    for rep in range(2):
        for T in poses:
            t0 = time.perf_counter()
            depth = scanner.render(T, rng)
            t1 = time.perf_counter()
            pts = depth_to_points(depth, scanner.K) @ T[:3, :3].T + T[:3, 3]
            t2 = time.perf_counter()
            tracker.update(pts, T)
            t3 = time.perf_counter()
            render.append(t1 - t0)
            back.append(t2 - t1)
            update.append(t3 - t2)
            (first_pass if rep == 0 else second_pass).append(t3 - t2)
    stats("scanner frame (120x144 ray cast)", render)
    stats("depth_to_points + to world", back)
    stats("coverage update (all)", update, "4.73 ms mean, 4.88 ms p95")
    stats("coverage update (first pass)", first_pass)
    stats("coverage update (re-scan pass)", second_pass)
    print(f"after the path: c_bar {tracker.c_bar:.3f}, c_teeth {tracker.c_teeth:.3f}, "
          f"c_adj_gum {tracker.c_adj_gum:.3f}, min c_k {np.nanmin(tracker.tooth_coverage):.3f}")


if __name__ == "__main__":
    main()
