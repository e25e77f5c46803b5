"""Parametric tooth crowns: side walls with cervical constriction and height of contour, and an
occlusal/incisal cap with cusps, fossa and ridges.

Crown-local coordinates (metres) are (X mesial, Y buccal, Z up the crown axis), Z = 0 at the
cervical line. A crown is a superellipse cross-section swept up the wall (parameter u = Z /
rim height, 0 at the cervix, 1 at the occlusal rim), closed by a cap whose height field
``cap_height(X, Y)`` carries the cusps. The surface is a polar grid: ``n_theta`` columns around
the axis, ``n_wall`` wall rings, ``n_cap`` cap rings and one apex vertex.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CrownShape", "crown_shape", "crown_grid_faces"]


@dataclass(frozen=True)
class _TypeProfile:
    exponent: float          # superellipse exponent of the cross-section
    cervical_md: float       # MD width at the cervix / max MD width
    cervical_bl: float       # BL width at the cervix / max BL width
    contour_md: float        # u of the MD height of contour (contact areas)
    contour_bl: float        # u of the BL height of contour
    rim_md: float            # MD width of the occlusal rim / max MD width
    rim_bl: float            # BL width of the occlusal rim / max BL width
    cusp_relief: float       # cusp tip height above the fossa / crown height
    fossa: float             # lingual fossa depth as a fraction of BL half-width (anterior teeth)


_PROFILES = {
    "incisor": _TypeProfile(2.6, 0.70, 0.90, 0.78, 0.25, 0.96, 0.20, 0.05, 0.35),
    "canine": _TypeProfile(2.4, 0.70, 0.90, 0.70, 0.30, 0.50, 0.42, 0.18, 0.20),
    "premolar": _TypeProfile(2.5, 0.72, 0.85, 0.68, 0.30, 0.82, 0.62, 0.26, 0.0),
    "molar": _TypeProfile(3.2, 0.80, 0.86, 0.66, 0.32, 0.88, 0.68, 0.30, 0.0),
}

# Cusps as (X, Y, relative height, sigma_x, sigma_y) in rim-normalised coordinates
# (X, Y in [-1, 1], +X mesial, +Y buccal).
_CUSPS = {
    ("upper", "molar"): ((0.45, 0.5, 1.0, 0.32, 0.28), (-0.5, 0.5, 0.9, 0.3, 0.28),
                         (0.35, -0.45, 1.0, 0.36, 0.3), (-0.55, -0.5, 0.7, 0.28, 0.26)),
    ("lower", "molar"): ((0.55, 0.5, 1.0, 0.3, 0.3), (0.0, 0.55, 0.9, 0.3, 0.3),
                         (-0.62, 0.35, 0.75, 0.25, 0.3), (0.5, -0.5, 1.0, 0.32, 0.3),
                         (-0.4, -0.5, 0.95, 0.32, 0.3)),
    ("upper", "premolar"): ((0.0, 0.5, 1.0, 0.5, 0.28), (0.0, -0.5, 0.85, 0.45, 0.28)),
    ("lower", "premolar"): ((0.0, 0.45, 1.0, 0.5, 0.3), (0.0, -0.55, 0.6, 0.4, 0.26)),
    ("upper", "canine"): ((0.0, 0.15, 1.0, 0.6, 0.6),),
    ("lower", "canine"): ((0.0, 0.15, 1.0, 0.6, 0.6),),
}


def _wall_scale(u: np.ndarray, cervical: float, contour: float, rim: float) -> np.ndarray:
    """Width fraction along the wall: cervix → max at ``contour`` → occlusal rim."""
    u = np.clip(u, 0.0, 1.0)
    rise = cervical + (1.0 - cervical) * np.sin(0.5 * np.pi * np.minimum(u / contour, 1.0))
    fall = 1.0 - (1.0 - rim) * (np.maximum(u - contour, 0.0) / (1.0 - contour)) ** 2
    return np.where(u < contour, rise, fall)


def _superellipse_radius(theta: np.ndarray, a: np.ndarray, b: np.ndarray, n: float) -> np.ndarray:
    c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
    return ((c / a) ** n + (s / b) ** n) ** (-1.0 / n)


@dataclass(frozen=True)
class CrownShape:
    """One crown's geometry in crown-local coordinates (metres).

    Attributes:
        arch: "upper" | "lower"; kind: tooth type name.
        height: crown height (cervix to highest cusp) m; width_md, width_bl: max widths m.
        profile: the type's shape constants; cusps: the cusp table used for the cap.
    """

    arch: str
    kind: str
    height: float
    width_md: float
    width_bl: float
    profile: _TypeProfile
    cusps: tuple

    @property
    def _relief(self) -> float:
        return self.profile.cusp_relief * self.height

    def _field(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Cap height fraction in [0, 1] (1 at the highest cusp tip)."""
        if self.kind == "incisor":
            return np.exp(-(Y ** 2) / 0.72) * (1.0 - 0.3 * np.abs(X) ** 4)
        miss = np.ones_like(X)
        for cx, cy, amp, sx, sy in self.cusps:
            g = np.exp(-0.5 * (((X - cx) / sx) ** 2 + ((Y - cy) / sy) ** 2))
            miss = miss * (1.0 - amp * g)
        ridge = 0.35 * np.clip(np.maximum(np.abs(X), np.abs(Y)) - 0.6, 0.0, None) / 0.4
        return np.clip(1.0 - miss + ridge * miss, 0.0, 1.0)

    def cap_height(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Z (m) of the occlusal surface at rim-normalised (X, Y)."""
        return self.height - self._relief * (1.0 - self._field(X, Y))

    def rim_axes(self) -> tuple[float, float]:
        """Semi-axes (m) of the occlusal rim cross-section."""
        p = self.profile
        return 0.5 * self.width_md * p.rim_md, 0.5 * self.width_bl * p.rim_bl

    def wall_axes(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Semi-axes (m) of the wall cross-section at wall parameter u."""
        p = self.profile
        a = 0.5 * self.width_md * _wall_scale(u, p.cervical_md, p.contour_md, p.rim_md)
        b = 0.5 * self.width_bl * _wall_scale(u, p.cervical_bl, p.contour_bl, p.rim_bl)
        return a, b

    def surface(self, n_theta: int, n_wall: int, n_cap: int) -> np.ndarray:
        """(n_theta·(n_wall + n_cap) + 1, 3) m: the crown grid vertices, apex last."""
        theta = np.linspace(0.0, 2.0 * np.pi, n_theta, endpoint=False)
        ar, br = self.rim_axes()
        r_rim = _superellipse_radius(theta, ar, br, self.profile.exponent)
        rim_x, rim_y = r_rim * np.cos(theta), r_rim * np.sin(theta)
        z_rim = self.cap_height(rim_x / ar, rim_y / br)
        # wall: rings u = 0 .. 1 (exclusive of the rim, which is the first cap ring)
        u = np.linspace(0.0, 1.0, n_wall, endpoint=False)[:, None]
        a, b = self.wall_axes(u)
        r = _superellipse_radius(theta[None, :], a, b, self.profile.exponent)
        wx, wy = r * np.cos(theta), r * np.sin(theta)
        if self.profile.fossa > 0.0:       # concave lingual surface of anterior teeth
            lingual = np.clip(-np.sin(theta), 0.0, None)[None, :] ** 2
            bump = np.sin(np.pi * np.clip((u - 0.3) / 0.7, 0.0, 1.0))
            wy = wy * (1.0 - self.profile.fossa * bump * lingual)
        wz = u * z_rim[None, :]
        # cap: rings from the rim (v = 0) toward the apex
        v = np.linspace(0.0, 1.0, n_cap, endpoint=False)[:, None]
        cx, cy = rim_x[None, :] * (1.0 - v), rim_y[None, :] * (1.0 - v)
        cz = self.cap_height(cx / ar, cy / br)
        apex = np.array([[0.0, 0.0, float(self.cap_height(np.zeros(1), np.zeros(1))[0])]])
        walls = np.stack([wx, wy, np.broadcast_to(wz, wx.shape)], axis=-1).reshape(-1, 3)
        caps = np.stack([cx, cy, cz], axis=-1).reshape(-1, 3)
        return np.concatenate([walls, caps, apex], axis=0)

    def inside(self, local: np.ndarray, shrink: float) -> np.ndarray:
        """(n,) bool: points (n, 3) m strictly inside the crown wall shrunk by ``shrink`` (m).

        Points below the cervix are tested against the cervical cross-section (the root stump),
        points above the rim against the rim section, below the cap height.
        """
        z_top = self.cap_height(np.zeros(1), np.zeros(1))[0]
        u = np.clip(local[:, 2] / max(z_top, 1e-9), 0.0, 1.0)
        a, b = self.wall_axes(u)
        a, b = np.maximum(a - shrink, 1e-6), np.maximum(b - shrink, 1e-6)
        n = self.profile.exponent
        rho = (np.abs(local[:, 0] / a) ** n + np.abs(local[:, 1] / b) ** n) ** (1.0 / n)
        return (rho < 1.0) & (local[:, 2] < z_top - shrink)

    def point(self, X: float, Y: float) -> np.ndarray:
        """(3,) m: the cap surface point at rim-normalised (X, Y)."""
        ar, br = self.rim_axes()
        z = self.cap_height(np.array([X]), np.array([Y]))[0]
        return np.array([X * ar, Y * br, z])

    def contact_point(self, mesial: bool) -> np.ndarray:
        """(3,) m: the mesial (or distal) contact area at the MD height of contour."""
        u = self.profile.contour_md
        a, _ = self.wall_axes(np.array([u]))
        z_rim = self.cap_height(np.array([1.0]), np.array([0.0]))[0]
        return np.array([a[0] if mesial else -a[0], 0.0, u * z_rim])


def crown_shape(arch: str, kind: str, height: float, width_md: float, width_bl: float) -> CrownShape:
    """The crown of a tooth of ``kind`` on ``arch`` with the given sizes (m)."""
    return CrownShape(arch, kind, height, width_md, width_bl, _PROFILES[kind],
                      _CUSPS.get((arch, kind), ()))


def crown_grid_faces(n_theta: int, n_rings: int) -> np.ndarray:
    """(M, 3) int32 faces of the polar grid (rings × n_theta, then an apex), outward for
    counter-clockwise theta seen from +Z."""
    r = np.arange(n_rings - 1)[:, None]
    t = np.arange(n_theta)[None, :]
    a = r * n_theta + t
    b = r * n_theta + (t + 1) % n_theta
    c = a + n_theta
    d = b + n_theta
    quads = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)])
    apex = n_rings * n_theta
    last = (n_rings - 1) * n_theta + np.arange(n_theta)
    fan = np.stack([last, (last + 1 - (n_rings - 1) * n_theta) % n_theta + (n_rings - 1) * n_theta,
                    np.full(n_theta, apex)], -1)
    return np.concatenate([quads, fan]).astype(np.int32)
