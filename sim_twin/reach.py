"""``oralscan-reach``: which of the views that see each tooth region can the arm take?

Usage::

    oralscan-reach --jaws held-out --arch both --jobs 2            # the twin's default placement
    oralscan-reach --jaws 10000,10003 --arch lower --centre 0.5 0 0.2 --yaw 30

For every jaw the twin places it exactly as a lockstep rollout does (dental centre on the
workspace centre, ``--yaw`` about world z, :func:`~oralscan.sim_twin.rollout.T_world_jaw_for`) and
starts the arm where a rollout starts it (``LockstepRollout.q_start``); the views of each tooth
region are sampled on the jaw's reference surface (tooth samples, the eight reference regions
merged into occlusal / buccal / lingual / mesial / distal) with the jaw mesh occluding, and
IK-checked, all by :mod:`oralscan.runtime.reach` (its module docstring defines a clear and a
reachable view). Printed: per jaw the reachable fraction of the clear views of every tooth
region (only regions below 100 % are listed), per jaw a summary line, then the totals and the
worst tooth region; the exit status is 1 when a tooth region is below ``--goal``.

Public API for other twin code (e.g. a planner that wants IK-feasible views):
:func:`jaw_surface`, :func:`sample_views`, :func:`jaw_reach`.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from oralscan.drivers.cli_common import finish_parser
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.reach import REGION_NAMES, ReachConfig, ReachResult, ReachSurface, ViewSet, reachable
from oralscan.runtime.reach import sample_views as sample_surface_views
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.jaws import JawModel, ReferenceSurfaces, jaws_from_spec, spec_ids
from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig

__all__ = ["REGION_OF_REFERENCE", "jaw_surface", "sample_views", "jaw_reach", "JawReach", "main"]

REGION_OF_REFERENCE = np.array([0, 0, 1, 1, 2, 2, 3, 4], dtype=np.int8)
"""Reference region (``jaws.REGIONS`` index) → reachability region (``REGION_NAMES`` index)."""

_SPACING = 0.001
"""m, reference-surface sample spacing for the view targets (targets only need to be spread)."""


def jaw_surface(jaw: JawModel, T_world_jaw: np.ndarray, reference: ReferenceSurfaces | None = None) -> ReachSurface:
    """The jaw's tooth samples (regions merged to :data:`REGION_NAMES`) and its mesh, in world.

    Args:
        jaw: the jaw (its own frame).
        T_world_jaw: (4, 4) its placement.
        reference: its reference surfaces in the jaw frame (default: sampled at 1 mm).
    """
    ref = reference or ReferenceSurfaces.from_jaw(jaw, spacing=_SPACING)
    teeth = ~ref.is_gum
    surf = ReachSurface(jaw.id, ref.points[teeth], ref.normals[teeth], ref.tooth[teeth],
                        REGION_OF_REFERENCE[ref.region[teeth]], jaw.vertices, jaw.faces)
    return surf.transformed(T_world_jaw)


def _rollout_config(centre, yaw_deg: float) -> RolloutConfig:
    ws = replace(WorkspaceConfig(), centre=tuple(float(c) for c in centre))
    return RolloutConfig(workspace=ws, jaw_rpy=(0.0, 0.0, math.radians(float(yaw_deg))))


def sample_views(jaw: JawModel, rollout: RolloutConfig = RolloutConfig(), cfg: ReachConfig = ReachConfig(),
                 kinematics: Kinematics | None = None,
                 reference: ReferenceSurfaces | None = None) -> tuple[ViewSet, np.ndarray]:
    """The views of every tooth region of ``jaw`` placed as a lockstep rollout with ``rollout``
    places it, and the rollout's start configuration.

    Args:
        jaw: the jaw. rollout: placement (workspace centre, ``jaw_rpy``) and start pose settings.
        cfg: view sampling and clearance settings. kinematics: the robot (default: shipped URDF).
        reference: the jaw's reference surfaces in the jaw frame (default: sampled at 1 mm).

    Returns:
        (:class:`~oralscan.runtime.reach.ViewSet` in world with per-view ``tooth`` (FDI),
        ``region`` (index into ``REGION_NAMES``), ``T_world_scanner`` (V, 4, 4) m;
        ``q_start`` (7,) rad, the rollout's start joints, for :func:`~oralscan.runtime.reach.reachable`).
    """
    kin = kinematics or Kinematics()
    ref = reference or ReferenceSurfaces.from_jaw(jaw, spacing=_SPACING)
    ro = LockstepRollout(jaw, rollout, kin, reference=ref)
    views = sample_surface_views(jaw_surface(jaw, ro.T_world_jaw, ref), kin, ro.T_world_base, cfg,
                                 ro.T_world_base @ kin.fk(ro.q_start, "scanner"))
    return views, ro.q_start.copy()


@dataclass
class JawReach:
    """One jaw's reachability (picklable summary of a :class:`ReachResult`).

    Attributes:
        jaw_id: the jaw. table: (FDI, region, clear views, reachable views) per tooth region.
        clear, reachable: view counts. wall_s: seconds it took.
    """

    jaw_id: str
    table: list[tuple[int, str, int, int]]
    clear: int
    reachable: int
    wall_s: float

    @property
    def fraction(self) -> float:
        """Reachable / clear views."""
        return self.reachable / self.clear if self.clear else 1.0

    def worst(self) -> tuple[int, str, float]:
        """(FDI, region, fraction) of the tooth region with the smallest reachable fraction."""
        t, r, n, ok = min(self.table, key=lambda row: row[3] / row[2])
        return t, r, ok / n


def jaw_reach(jaw: JawModel, centre=WorkspaceConfig().centre, yaw_deg: float = 0.0,
              cfg: ReachConfig = ReachConfig()) -> ReachResult:
    """The reachability of ``jaw`` with its dental centre at ``centre`` (3,) m, turned ``yaw_deg``."""
    kin = Kinematics()
    views, q_start = sample_views(jaw, _rollout_config(centre, yaw_deg), cfg, kin)
    return reachable(views, kin, q_start, cfg)


def _task(args: tuple) -> JawReach:
    spec, arch, centre, yaw, cfg = args
    t0 = time.perf_counter()
    jaw = next(iter(jaws_from_spec(spec, arch)))
    res = jaw_reach(jaw, centre, yaw, cfg)
    return JawReach(jaw.id, res.table(), res.n_clear, res.n_reachable, time.perf_counter() - t0)


def _parse_jaws(text: str):
    if text in ("train", "held-out"):
        return text
    if Path(text).exists():
        return Path(text)
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--jaws {text!r}: expected train, held-out, comma-separated seeds or a Teeth3DS folder/file")


def _jobs_for(spec, arch: str) -> list[tuple]:
    """One (spec, arch) per jaw, in ``spec_ids`` order."""
    arches = ("upper", "lower") if arch == "both" else (arch,)
    if isinstance(spec, Path):
        return [(Path(p), a) for a in arches for p in sorted(spec.rglob(f"*_{a}.obj"))] if spec.is_dir() \
            else [(spec, arches[0])]
    seeds = {"train": range(0, 80), "held-out": range(10_000, 10_010)}.get(spec, spec) \
        if isinstance(spec, str) else spec
    return [([int(s)], a) for s in seeds for a in arches]


def format_jaw(r: JawReach, goal: float) -> str:
    """The per-jaw block: regions below 100 % and the jaw's summary line."""
    lines = [f"  {t} {name:<8} {ok:4d}/{n:<4d} {100 * ok / n:6.1f} %{'  < goal' if ok / n < goal else ''}"
             for t, name, n, ok in r.table if ok < n]
    t, name, f = r.worst()
    lines.append(f"{r.jaw_id}: {r.reachable}/{r.clear} clear views reachable ({100 * r.fraction:.2f} %), "
                 f"worst region {t} {name} {100 * f:.1f} %, {len(r.table)} tooth regions, {r.wall_s:.1f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="oralscan-reach", description=__doc__.split("\n\n")[0])
    p.add_argument("--jaws", default="held-out", help="train | held-out | comma-separated seeds | Teeth3DS folder or file")
    p.add_argument("--arch", default="both", choices=("lower", "upper", "both"), help="arch (default both)")
    p.add_argument("--centre", type=float, nargs=3, default=WorkspaceConfig().centre,
                   help="the jaw's dental centre in world / base (m; default: the twin's placement)")
    p.add_argument("--yaw", type=float, default=0.0, help="jaw turn about world z (deg; default 0)")
    p.add_argument("--goal", type=float, default=0.98, help="least reachable fraction of every tooth region")
    p.add_argument("--targets-per-region", type=int, default=ReachConfig().targets_per_region,
                   help="target samples per tooth region (default %(default)s)")
    p.add_argument("--directions", type=int, default=ReachConfig().directions_per_ring,
                   help="tilted view directions per target besides the normal (default %(default)s)")
    p.add_argument("--jobs", type=int, default=1, help="parallel jaw processes (default 1)")
    p.add_argument("--json", type=Path, default=None, help="also write every jaw's table to this JSON file")
    args = finish_parser(p).parse_args(argv)
    spec = _parse_jaws(args.jaws)
    spec_ids(spec, args.arch)                    # fail now on a bad set
    cfg = replace(ReachConfig(), targets_per_region=args.targets_per_region, directions_per_ring=args.directions)
    tasks = [(s, a, tuple(args.centre), args.yaw, cfg) for s, a in _jobs_for(spec, args.arch)]
    print(f"oralscan-reach: {len(tasks)} jaws, dental centre {list(args.centre)} m, yaw {args.yaw} deg, "
          f"goal {100 * args.goal:.0f} % per tooth region", flush=True)
    t0 = time.perf_counter()
    results: list[JawReach] = []
    if args.jobs <= 1:
        it = map(_task, tasks)
        for r in it:
            results.append(r)
            print(format_jaw(r, args.goal), flush=True)
    else:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        with mp.get_context("spawn").Pool(processes=args.jobs) as pool:
            for r in pool.imap(_task, tasks):
                results.append(r)
                print(format_jaw(r, args.goal), flush=True)
    clear = sum(r.clear for r in results)
    ok = sum(r.reachable for r in results)
    regions = [(r.jaw_id, t, name, k / n) for r in results for t, name, n, k in r.table]
    worst_jaw, worst_tooth, worst_region, worst = min(regions, key=lambda x: x[3])
    below = [x for x in regions if x[3] < args.goal]
    by_region = {name: [0, 0] for name in REGION_NAMES}
    for r in results:
        for _, name, n, k in r.table:
            by_region[name][0] += n
            by_region[name][1] += k
    print(f"summary: {len(results)} jaws, {ok}/{clear} clear views reachable ({100 * ok / max(clear, 1):.2f} %, "
          f"{clear - ok} unreachable); lowest jaw {min(100 * r.fraction for r in results):.2f} %; "
          f"worst tooth region {worst_jaw} {worst_tooth} {worst_region} {100 * worst:.1f} %; "
          f"{len(below)} of {len(regions)} tooth regions below {100 * args.goal:.0f} %; "
          f"{time.perf_counter() - t0:.0f} s")
    print("by region: " + ", ".join(f"{name} {k}/{n}" for name, (n, k) in by_region.items()))
    if args.json is not None:
        args.json.write_text(json.dumps({"centre": list(args.centre), "yaw_deg": args.yaw,
                                         "jaws": [r.__dict__ for r in results]}, indent=1))
    return 1 if below else 0


if __name__ == "__main__":
    sys.exit(main())
