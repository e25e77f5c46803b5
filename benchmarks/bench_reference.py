"""The geometric reference surface per jaw: how much of each procedural jaw no scanner could see.

Run: .venv/bin/python benchmarks/bench_reference.py [--jaws held-out|train] [--arch lower|upper|both]

Per jaw: candidate samples (tooth surface + gum within 2 mm of it), the fraction hidden (all,
tooth, gum; `ReferenceSurfaces.hidden_fraction`), the fraction of the mesial/distal (proximal)
and of the buccal/lingual tooth samples hidden (contacts and subgingival crown), and the time of
`ReferenceSurfaces.from_jaw` (sampling + visibility test, no cache).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from oralscan.sim_twin.jaws import REGIONS, ReferenceSurfaces, jaws_from_spec


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jaws", default="held-out", help="held-out | train | folder (default held-out)")
    p.add_argument("--arch", default="both", choices=("lower", "upper", "both"))
    args = p.parse_args()
    proximal = [REGIONS.index("mesial"), REGIONS.index("distal")]
    sides = [REGIONS.index(f"{s}_{h}") for s in ("buccal", "lingual") for h in ("mesial", "distal")]
    print(f"{'jaw':18s} {'cand':>6s} {'hidden':>7s} {'tooth':>6s} {'gum':>6s} {'prox':>6s} {'b/l':>6s} {'occl':>6s} {'s':>6s}")
    rows = []
    for jaw in jaws_from_spec(args.jaws, args.arch):
        t0 = time.perf_counter()
        ref = ReferenceSurfaces.from_jaw(jaw)
        dt = time.perf_counter() - t0
        full = ReferenceSurfaces.from_jaw(dataclasses.replace(jaw, scanned=True))   # all candidates

        def lost(mask_ref, mask_full):
            return 1.0 - mask_ref.sum() / max(mask_full.sum(), 1)

        teeth = lost(~ref.is_gum, ~full.is_gum)
        gum = lost(ref.is_gum, full.is_gum)
        prox = lost(np.isin(ref.region, proximal), np.isin(full.region, proximal))
        bl = lost(np.isin(ref.region, sides), np.isin(full.region, sides))
        occ = lost(np.isin(ref.region, [0, 1]), np.isin(full.region, [0, 1]))
        rows.append((ref.hidden_fraction, teeth, gum, dt))
        print(f"{jaw.id:18s} {full.size:6d} {ref.hidden_fraction:7.1%} {teeth:6.1%} {gum:6.1%} "
              f"{prox:6.1%} {bl:6.1%} {occ:6.1%} {dt:6.2f}", flush=True)
    a = np.array(rows)
    print(f"{'mean':18s} {'':6s} {a[:, 0].mean():7.1%} {a[:, 1].mean():6.1%} {a[:, 2].mean():6.1%} "
          f"{'':6s} {'':6s} {'':6s} {a[:, 3].mean():6.2f}   (hidden range {a[:, 0].min():.1%}–{a[:, 0].max():.1%})")


if __name__ == "__main__":
    main()
