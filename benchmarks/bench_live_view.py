"""Cost of the live view's work per publisher pass (``oralscan-view``, a process of its own).

Run: ``.venv/bin/python benchmarks/bench_live_view.py [--mcap RUN/scan.mcap]``. Prints median and
p95 wall time of: validating one depth frame (what each republished depth image costs), building
and encoding the coloured view cloud, and — for the ``MemoryVoxels`` message — what the runtime's
perception worker pays to build and encode it (:func:`memory_voxel_indices` + encode, at most
``recording.memory_voxels_rate_hz``, 1 Hz) and what the view pays to decode it and draw its cubes
(at most ``max_voxels`` of each kind). Input: the final cloud and MemoryVoxels of a recording
(``--mcap``) or, without one, the real memory after 12 synthetic depth frames. The view does the
cloud and voxel work at most ``cloud_rate_hz`` (1 Hz) and the per-topic work at most ``rate_hz``
(10 Hz). The paper has no operator view, so no figure is printed beside ours.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from oralscan.drivers import protocol
from oralscan.runtime.live_view import LiveViewConfig, cloud_message, voxel_update
from oralscan.runtime.memory import TriStateMemory
from oralscan.runtime.recorder import read_messages
from oralscan.runtime.runtime_config import CONFIG_DIR, load_runtime_config
from oralscan.runtime.view_scene import colour_ramp, evenly, memory_voxel_indices, point_density

WS = load_runtime_config(CONFIG_DIR / "twin.toml").workspace
K = np.array([[103.5, 0.0, 72.0], [0.0, 103.5, 60.0], [0.0, 0.0, 1.0]])


def _synthetic_memory() -> TriStateMemory:
    memory = TriStateMemory(WS)
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:120, 0:144]
    for i in range(12):
        depth = (0.0115 + 0.002 * np.sin(u / 9.0 + i) * np.cos(v / 11.0)).astype(np.float32)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = np.asarray(WS.centre) + [0.012 * (i % 4) - 0.018, 0.01 * (i // 4) - 0.01, 0.0115]
        T[:3, 3] += rng.normal(0, 0.0005, 3)
        memory.update(depth, K, T)
    return memory


def _memory_voxels(memory: TriStateMemory) -> bytes:
    occupied, frontier = memory_voxel_indices(memory.states())
    return protocol.encode(protocol.MEMORY_VOXELS, protocol.memory_voxels(
        1, 12, WS.grid_origin, WS.voxel_size, memory.shape, occupied, frontier))


def _from_recording(mcap: Path) -> tuple[np.ndarray, bytes]:
    last: dict[str, object] = {}
    for rec in read_messages(mcap, ["/oralscan/runtime/cloud", "/oralscan/runtime/memory_voxels"]):
        last[rec.topic] = rec
    if len(last) < 2:
        raise SystemExit(f"{mcap}: the recording lacks /oralscan/runtime/cloud or /oralscan/runtime/memory_voxels")
    voxels = protocol.encode(protocol.MEMORY_VOXELS, last["/oralscan/runtime/memory_voxels"].msg)
    return protocol.pointcloud2_arrays(last["/oralscan/runtime/cloud"].msg)[1], voxels


def _time(fn, reps: int) -> tuple[float, float]:
    fn()
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t) * 1e3), float(np.percentile(t, 95) * 1e3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mcap", type=Path, default=None, help="use the final cloud of this recording")
    p.add_argument("--reps", type=int, default=30)
    args = p.parse_args()
    memory = None if args.mcap else _synthetic_memory()
    cloud, voxel_payload = _from_recording(args.mcap) if args.mcap else (np.array(memory.cloud()), _memory_voxels(memory))
    cap = LiveViewConfig().max_voxels
    depth = protocol.encode(protocol.IMAGE, protocol.depth_image(1, np.full((120, 144), 0.01, np.float32)))

    def view_cloud() -> bytes:
        density = point_density(cloud, WS)
        rgba = colour_ramp(np.log1p(density) / np.log1p(64.0))
        return cloud_message(1, cloud, rgba, density, np.full(len(cloud), np.nan, np.float32)).encode()

    def voxel_cubes() -> bytes:
        mv = protocol.memory_voxels_arrays(protocol.decode(protocol.MEMORY_VOXELS, voxel_payload))
        drawn = replace(mv, occupied=evenly(mv.occupied, cap), frontier=evenly(mv.frontier, cap))
        return voxel_update(1, drawn.centres("occupied"), drawn.centres("frontier"), mv.voxel_size).encode()

    mv = protocol.memory_voxels_arrays(protocol.decode(protocol.MEMORY_VOXELS, voxel_payload))
    print(f"cloud: {len(cloud)} points; memory: {len(mv.occupied)} occupied, {len(mv.frontier)} frontier voxels, "
          f"MemoryVoxels {len(voxel_payload)} B ({'recording' if args.mcap else 'synthetic'}); cube cap {cap} per kind")
    cases = [("validate one depth frame (120x144)", lambda: protocol.decode(protocol.IMAGE, depth)),
             ("view cloud build + encode", view_cloud)]
    if memory is not None:
        cases.append(("runtime: MemoryVoxels build + encode", lambda: _memory_voxels(memory)))
    cases.append(("view: MemoryVoxels decode + cubes", voxel_cubes))
    for name, fn in cases:
        med, p95 = _time(fn, args.reps)
        print(f"{name:38s} median {med:8.2f} ms   p95 {p95:8.2f} ms   (paper: —)")


if __name__ == "__main__":
    main()
