"""Arch form: a generalised beta function (Braun et al. 1998) through the crown centres.

Half arch (x ≥ 0, metres): ``y(x) = D · (1 − |2x/W|^p)^e`` for x in [0, W/2], continued past
x = W/2 by a straight line heading posteriorly. ``e = 0.8, p = 2`` is Braun's beta curve; ``p``
controls how square the anterior segment is. Positions along the arch are arc lengths ``s``
from the midline (s ≥ 0 on either side); ``side`` = ±1 mirrors x.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["ArchCurve"]

_N = 1500


@dataclass(frozen=True)
class ArchCurve:
    """Sampled half arch.

    Attributes:
        width: W (m); depth: D (m); exponent_e, exponent_p: beta-curve exponents.
    """

    width: float
    depth: float
    exponent_e: float
    exponent_p: float

    @cached_property
    def _samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = np.linspace(0.0, 1.0, _N)
        u = np.sin(0.5 * np.pi * v)          # dense near the posterior end where dy/dx → ∞
        x = 0.5 * self.width * u
        y = self.depth * np.clip(1.0 - u ** self.exponent_p, 0.0, None) ** self.exponent_e
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        return x, y, s

    @property
    def length(self) -> float:
        """Arc length (m) of the beta-curve part of the half arch."""
        return float(self._samples[2][-1])

    def frame(self, s: np.ndarray, side: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Points and distal unit tangents at arc lengths ``s`` (n,) m on ``side`` (±1).

        Returns:
            (points (n, 2) m, tangents (n, 2)) in the jaw's (x, y) plane.
        """
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        side = np.broadcast_to(np.asarray(side, dtype=np.float64), s.shape)
        x, y, arc = self._samples
        end = arc[-1]
        sc = np.clip(s, 0.0, end)
        px, py = np.interp(sc, arc, x), np.interp(sc, arc, y)
        h = 1e-4
        lo, hi = np.clip(sc - h, 0.0, end), np.clip(sc + h, 0.0, end)
        tx = np.interp(hi, arc, x) - np.interp(lo, arc, x)
        ty = np.interp(hi, arc, y) - np.interp(lo, arc, y)
        norm = np.hypot(tx, ty)
        tx, ty = tx / norm, ty / norm
        # past the end: continue straight along the end tangent
        ex, ey = x[-1] - x[-2], y[-1] - y[-2]
        en = np.hypot(ex, ey)
        ex, ey = ex / en, ey / en
        extra = np.maximum(s - end, 0.0)
        beyond = s > end
        tx = np.where(beyond, ex, tx)
        ty = np.where(beyond, ey, ty)
        px = px + extra * ex
        py = py + extra * ey
        pts = np.stack([side * px, py], axis=-1)
        tan = np.stack([side * tx, ty], axis=-1)
        return pts, tan
