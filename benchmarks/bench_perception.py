"""Perception-to-action timing: tri-state memory update and the full decision step.

Frames: the simulated scanner (noise on) sweeping a generated lower jaw at 20 Hz — occlusal,
buccal and lingual passes along the arch, ≈1.5 mm per frame, so most frames add new surface.
Frames are rendered first; only the perception path is timed (batch 1, one ONNX thread):

- memory: ``TriStateMemory.update`` (depth → world points, downsampled cloud, occupied
  indexing, free-space carving) — the paper's "tri-state preprocessing";
- step: memory update + proprioception + ``OnnxPolicy.act`` (random-init exported actor) —
  the paper's full step less its coverage tracker (simulation-only, not on this path);
- session: ``ScanSession.step`` end to end (adds capture-pose lookup, FK, target composition
  and clamping).

Run: ``.venv/bin/python benchmarks/bench_perception.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from oralscan.policy_models.export import export_random_policy
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.memory import TriStateMemory
from oralscan.runtime.observation import DepthFrame, build_proprio
from oralscan.runtime.policy import OnnxPolicy, OnnxPolicyConfig
from oralscan.runtime.pose_history import JointStateHistory
from oralscan.drivers.transforms import so3_exp
from oralscan.runtime.session import ScanSession, SessionConfig
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.jaws.generator import generate_jaw
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig

JAW_AT = np.array([0.45, 0.0, 0.2])
Q_SEED = np.array([0.366, 0.52, 0.305, -2.025, -1.093, 1.115, -0.455])
PAPER = {"memory": (22.25, 23.47), "step": (27.5, 29.0)}
ARCH_ORDER = [38, 37, 36, 35, 34, 33, 32, 31, 41, 42, 43, 44, 45, 46, 47, 48]


def sweep_poses(jaw, step: float = 0.0015) -> list[np.ndarray]:
    """T_world_tcp along the arch: an occlusal pass, then buccal and lingual passes (tilted)."""
    centres = np.array([jaw.tooth_frames[t][:3, 3] for t in ARCH_ORDER if t in jaw.tooth_frames])
    top = float(np.max(jaw.vertices[jaw.labels != 0][:, 2])) - 0.002
    pts = [centres[0]]
    for a, b in zip(centres[:-1], centres[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts += [a + (b - a) * (i + 1) / n for i in range(n)]
    path = np.array(pts)
    path[:, 2] = top
    poses = []
    for tilt in (0.0, 0.5, -0.5):
        for i, p in enumerate(path):
            tangent = path[min(i + 1, len(path) - 1)] - path[max(i - 1, 0)]
            tangent[2] = 0.0
            tangent /= np.linalg.norm(tangent)
            R = np.column_stack([tangent, np.cross([0.0, 0.0, -1.0], tangent), [0.0, 0.0, -1.0]])
            T = np.eye(4)
            T[:3, :3] = so3_exp(tangent * tilt) @ R
            T[:3, 3] = p + JAW_AT
            poses.append(T)
    return poses


def stats(ms: list[float]) -> tuple[float, float]:
    a = np.asarray(ms)
    return float(np.median(a)), float(np.percentile(a, 95))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="passes over the frame sequence")
    args = parser.parse_args()

    jaw = generate_jaw(0, "lower")
    scanner = SimScanner(SimScannerConfig(noise=True))
    scanner.set_mesh(jaw.vertices + JAW_AT, jaw.faces)
    kin = Kinematics()
    T_tcp_scanner = np.linalg.inv(kin.T_scanner_tcp)
    ws = WorkspaceConfig(centre=tuple(float(c) for c in jaw.dental_centre + JAW_AT))
    rng = np.random.default_rng(0)
    poses = sweep_poses(jaw)
    frames = [scanner.render(T @ T_tcp_scanner, rng) for T in poses]
    valid = np.mean([np.isfinite(f).mean() for f in frames])

    # joints for every pose (for proprioception and the session); IK outside the timed region
    qs, q = [], Q_SEED
    for T in poses:
        q = kin.solve_ik(q, T, max_iters=100).q
        qs.append(q)

    with tempfile.TemporaryDirectory() as tmp:
        path = export_random_policy(Path(tmp) / "random.onnx", seed=0)
        policy = OnnxPolicy(path, OnnxPolicyConfig(intra_op_threads=1, inter_op_threads=1))

    mem = TriStateMemory(ws)
    t_mem, t_step, t_sess = [], [], []
    for _ in range(args.repeats):
        mem.reset()
        for f, T in zip(frames, poses):
            t0 = time.perf_counter()
            mem.update(f, scanner.K, T @ T_tcp_scanner)
            t_mem.append((time.perf_counter() - t0) * 1e3)
        mem.reset()
        for f, T, q in zip(frames, poses, qs):
            t0 = time.perf_counter()
            mem.update(f, scanner.K, T @ T_tcp_scanner)
            proprio = build_proprio(q, np.zeros(7), T, ws.centre_array)
            policy.act(mem.onehot(), proprio)
            t_step.append((time.perf_counter() - t0) * 1e3)
        session = ScanSession(policy, kin, SessionConfig(horizon=len(frames) + 1, far_patience=len(frames) + 1))
        session.reset(ws)
        history = JointStateHistory()
        for k, (f, q) in enumerate(zip(frames, qs)):
            stamp = (k + 1) * 50_000_000
            history.push(stamp, q, np.zeros(7))
            frame = DepthFrame(stamp, f, scanner.K)
            t0 = time.perf_counter()
            session.step(frame, history)
            t_sess.append((time.perf_counter() - t0) * 1e3)

    print(f"{len(frames)} frames x {args.repeats} passes, {valid:.0%} valid pixels, "
          f"{mem.n_occupied} occupied / {mem.n_free} free voxels, cloud {len(mem.cloud())} points")
    print(f"{'component':38s} {'median ms':>10s} {'p95 ms':>8s}   {'paper mean':>10s} {'paper p95':>9s}")
    rows = [("memory update (tri-state preprocessing)", t_mem, PAPER["memory"]),
            ("full step (memory + proprio + ONNX)", t_step, PAPER["step"]),
            ("ScanSession.step end to end", t_sess, PAPER["step"])]
    for name, ms, (pm, pp) in rows:
        med, p95 = stats(ms)
        print(f"{name:38s} {med:10.3f} {p95:8.3f}   {pm:10.2f} {pp:9.2f}")
    print("targets on this machine: memory <= 1 ms p95, full step <= 4 ms p95; "
          "paper full step includes its 4.73 ms coverage tracker")


if __name__ == "__main__":
    main()
