"""The gingiva: a band of gum along the arch with a scalloped margin around the crowns.

The band is a grid over (s, n): s the signed arc length along the crown-centre curve (negative
on the jaw's −x side), n the horizontal offset along the outward (buccal) normal. Its height is
the margin height (cervical line + ``margin_above_cej``), raised by an interdental papilla at
every contact between neighbouring teeth (the scallop), and falling off buccally toward the
vestibule and lingually toward the floor of the mouth / palate. Grid vertices lying deeper
than 1.5 grid cells inside a crown are removed, so the gum meets every crown under its wall
with no gap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .arch import ArchCurve
from .crown import CrownShape

__all__ = ["PlacedTooth", "GumParams", "gingiva_mesh"]


@dataclass(frozen=True)
class PlacedTooth:
    """A crown placed in the arch.

    Attributes:
        fdi: FDI number; s: signed arc length of its centre (m); shape: its crown;
        T: (4, 4) T_arch_tooth (x = y × z, y buccal, z crown axis); mesial: +1 if tooth x is
        mesial, −1 if distal.
    """

    fdi: int
    s: float
    shape: CrownShape
    T: np.ndarray
    mesial: int

    def to_crown_local(self, p: np.ndarray) -> np.ndarray:
        """(n, 3) arch-frame points → crown-local (X mesial, Y buccal, Z up) coordinates."""
        local = (p - self.T[:3, 3]) @ self.T[:3, :3]
        local[:, 0] *= self.mesial
        return local


@dataclass(frozen=True)
class GumParams:
    """Gingiva shape (metres): grid spacing, band widths, margin, papilla, falloff."""

    spacing: float
    buccal_width: float
    lingual_width: float
    margin_above_cej: float
    papilla_height: float
    distal_extension: float


def gingiva_mesh(curve: ArchCurve, teeth: list[PlacedTooth], s_ends: tuple[float, float],
                 p: GumParams) -> tuple[np.ndarray, np.ndarray]:
    """The gum band in the arch frame.

    Args:
        curve: the crown-centre arch curve; teeth: the present crowns, sorted by signed s.
        s_ends: (s_min < 0, s_max > 0) signed arc lengths of the outermost distal surfaces (m).
        p: shape parameters.

    Returns:
        (vertices (N, 3) float64 m, faces (M, 3) int32), normals facing +z.
    """
    s_lo, s_hi = s_ends[0] - p.distal_extension, s_ends[1] + p.distal_extension
    s = np.linspace(s_lo, s_hi, max(int(np.ceil((s_hi - s_lo) / p.spacing)) + 1, 2))
    n = np.linspace(-p.lingual_width, p.buccal_width,
                    max(int(np.ceil((p.buccal_width + p.lingual_width) / p.spacing)) + 1, 2))
    side = np.where(s >= 0.0, 1.0, -1.0)
    pts, tan = curve.frame(np.abs(s), side)
    normal = side[:, None] * np.stack([-tan[:, 1], tan[:, 0]], axis=-1)   # outward (buccal)

    ts = np.array([t.s for t in teeth])
    half_bl = np.array([0.5 * t.shape.width_bl for t in teeth])
    z_cej = np.array([t.T[2, 3] for t in teeth])
    n0 = np.interp(s, ts, half_bl)[:, None]
    margin = (np.interp(s, ts, z_cej) + p.margin_above_cej)[:, None]

    d = np.maximum(np.abs(n)[None, :] - n0, 0.0)
    radius = 0.0015
    slope = np.where(n[None, :] > 0.0, 1.1, 1.3)
    z = margin - slope * (np.sqrt(d ** 2 + radius ** 2) - radius)
    # interdental papillae at every contact between neighbouring present teeth
    for a, b in zip(teeth[:-1], teeth[1:]):
        ends_a = a.s + np.sign(b.s - a.s) * 0.5 * a.shape.width_md
        ends_b = b.s - np.sign(b.s - a.s) * 0.5 * b.shape.width_md
        gap = abs(ends_b - ends_a)
        if gap > 0.002:                       # a missing tooth: healed ridge, no papilla
            continue
        sc = 0.5 * (ends_a + ends_b)
        width = 0.16 * min(a.shape.width_md, b.shape.width_md) + 0.0004
        along = np.exp(-(((s - sc) / width) ** 2))[:, None]
        across = np.exp(-((d / 0.0015) ** 2))
        z = z + p.papilla_height * along * across
    beyond = np.maximum(np.maximum(s_ends[0] - s, s - s_ends[1]), 0.0)[:, None]
    z = z - 0.6 * beyond

    xy = pts[:, None, :] + n[None, :, None] * normal[:, None, :]
    verts = np.concatenate([xy, z[..., None]], axis=-1).reshape(-1, 3)

    keep = np.ones(len(verts), dtype=bool)
    shrink = 1.5 * p.spacing
    flat_s = np.repeat(s, len(n))
    for t in teeth:
        near = np.nonzero(np.abs(flat_s - t.s) < t.shape.width_md + 0.002)[0]
        inside = t.shape.inside(t.to_crown_local(verts[near]), shrink)
        keep[near[inside]] = False

    ns, nn = len(s), len(n)
    i, j = np.meshgrid(np.arange(ns - 1), np.arange(nn - 1), indexing="ij")
    v00 = (i * nn + j).ravel()
    v10, v01, v11 = v00 + nn, v00 + 1, v00 + nn + 1
    faces = np.concatenate([np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)])
    faces = faces[keep[faces].all(axis=1)]
    keep[:] = False                          # drop vertices left without a face
    keep[faces.ravel()] = True
    index = np.cumsum(keep) - 1
    return verts[keep], index[faces].astype(np.int32)
