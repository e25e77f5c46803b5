"""Named jaw sets: training and held-out generator seeds, or a folder of Teeth3DS files.

Like the paper (80 training jaws, 10 held-out from unseen patients): ``TRAIN_SEEDS`` are
0–79 and ``HELD_OUT_SEEDS`` 10000–10009, disjoint by construction.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

from .generator import JawGenConfig, generate_jaw
from .model import JawModel
from .teeth3ds import Teeth3DSError, load_teeth3ds

__all__ = ["TRAIN_SEEDS", "HELD_OUT_SEEDS", "jaws_from_spec", "spec_ids"]

TRAIN_SEEDS: tuple[int, ...] = tuple(range(0, 80))
HELD_OUT_SEEDS: tuple[int, ...] = tuple(range(10_000, 10_010))

_ARCHES = {"lower": ("lower",), "upper": ("upper",), "both": ("upper", "lower")}


def _arches(arch: str) -> tuple[str, ...]:
    if arch not in _ARCHES:
        raise ValueError(f"arch must be one of {sorted(_ARCHES)}, got {arch!r}")
    return _ARCHES[arch]


def _files(path: Path, arches: tuple[str, ...]) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ValueError(f"jaw spec {str(path)!r} is neither 'train', 'held-out', a seed list, "
                         "nor an existing folder / .obj file")
    files = sorted(p for a in arches for p in path.rglob(f"*_{a}.obj"))
    if not files:
        raise Teeth3DSError(f"{path}: no Teeth3DS files '*_<{'|'.join(arches)}>.obj' found")
    return files


def _seeds(spec) -> tuple[int, ...] | None:
    if isinstance(spec, str):
        return {"train": TRAIN_SEEDS, "held-out": HELD_OUT_SEEDS}.get(spec)
    if isinstance(spec, Path):
        return None
    return tuple(int(s) for s in spec)


def spec_ids(spec: str | Path | Iterable[int], arch: str = "lower") -> list[str]:
    """The jaw ids ``jaws_from_spec`` would yield, without building any jaw."""
    arches = _arches(arch)
    seeds = _seeds(spec)
    if seeds is not None:
        return [f"gen{s:05d}_{a}" for s in seeds for a in arches]
    return [p.stem for p in _files(Path(spec), arches)]


def jaws_from_spec(spec: str | Path | Iterable[int], arch: str = "lower",
                   config: JawGenConfig | None = None) -> Iterator[JawModel]:
    """Jaws named by ``spec``, built lazily one at a time.

    Args:
        spec: "train" | "held-out" | a sequence of seeds | a folder of Teeth3DS files
            (searched recursively for ``*_<arch>.obj``) | one ``.obj`` file.
        arch: "lower" | "upper" | "both" (seeds: upper then lower per seed).
        config: generator variation (seeds only).
    """
    arches = _arches(arch)
    seeds = _seeds(spec)
    if seeds is not None:
        for s in seeds:
            for a in arches:
                yield generate_jaw(s, a, config)
        return
    for path in _files(Path(spec), arches):
        yield load_teeth3ds(path)
