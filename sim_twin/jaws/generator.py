"""Procedural labelled jaws, deterministic per seed.

``generate_jaw(seed, arch)`` draws a patient (tooth sizes, arch widths, rotations, crowding,
missing teeth, third molars), fits the arch form so the canine cusp tips and the first molars'
mesiobuccal cusp tips land on the drawn intercanine / intermolar widths, places touching
crowns along it (incisor inclination, curve of Spee) and wraps them in a scalloped gingiva.
The mesh is returned in the jaw frame (see ``model.py``); all inputs and outputs in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oralscan.drivers.config import param

from . import anatomy
from .arch import ArchCurve
from .crown import crown_grid_faces, crown_shape
from .gingiva import GumParams, PlacedTooth, gingiva_mesh
from .model import JawModel

__all__ = ["JawGenConfig", "generate_jaw", "arch_measurements"]

_MM = 1e-3
_ARCH_SALT = {"upper": 1, "lower": 2}


@dataclass(frozen=True)
class JawGenConfig:
    """Seeded variation and mesh resolution of the procedural jaws."""

    tooth_size_sd: float = param(0.04, lo=0.0, hi=0.2, doc="relative sd of the patient's overall tooth-size factor")
    tooth_size_tooth_sd: float = param(0.025, lo=0.0, hi=0.2, doc="relative sd of each tooth's size around the patient's factor")
    crown_height_sd: float = param(0.06, lo=0.0, hi=0.3, doc="relative sd of each crown height")
    arch_width_sd_scale: float = param(1.0, lo=0.0, hi=2.0, doc="multiplies the cohort sd of the intercanine / intermolar width targets")
    rotation_sd_deg: float = param(4.0, lo=0.0, hi=30.0, unit="deg", doc="sd of each tooth's rotation about its crown axis")
    inclination_sd_deg: float = param(2.5, lo=0.0, hi=15.0, unit="deg", doc="sd of each crown's buccolingual inclination around the table value")
    crowding_prob: float = param(0.3, lo=0.0, hi=1.0, doc="probability that the anterior segment is crowded")
    crowding_max: float = param(0.08, lo=0.0, hi=0.25, doc="largest fraction of the anterior teeth's width lost to crowding")
    missing_prob: float = param(0.04, lo=0.0, hi=0.5, doc="probability that each lateral incisor, premolar or second molar is missing")
    third_molar_prob: float = param(0.35, lo=0.0, hi=1.0, doc="probability of a third molar on each side")
    spee_depth: float = param(0.0015, lo=0.0, hi=0.004, unit="m", doc="mean depth of the curve of Spee at the premolars")
    n_theta: int = param(40, lo=12, hi=160, doc="crown grid columns around the axis")
    n_wall: int = param(12, lo=4, hi=64, doc="crown grid rings on the side wall")
    n_cap: int = param(9, lo=3, hi=64, doc="crown grid rings on the occlusal cap")
    gum_spacing: float = param(0.0004, lo=0.0001, hi=0.002, unit="m", doc="gingiva grid spacing")
    gum_buccal_width: float = param(0.008, lo=0.002, hi=0.02, unit="m", doc="gingiva band width buccal of the crowns' centre line")
    gum_lingual_width: float = param(0.008, lo=0.002, hi=0.02, unit="m", doc="gingiva band width lingual of the crowns' centre line")
    margin_above_cej: float = param(0.001, lo=0.0, hi=0.003, unit="m", doc="mid-facial gingival margin height above the cervical line")
    papilla_height: float = param(0.0025, lo=0.0, hi=0.005, unit="m", doc="interdental papilla height above the mid-facial margin")
    distal_extension: float = param(0.005, lo=0.0, hi=0.015, unit="m", doc="gum beyond the last tooth's distal surface")


def _draw_patient(rng: np.random.Generator, arch: str, cfg: JawGenConfig) -> dict:
    """All random choices for one jaw (sizes in metres, angles in radians)."""
    table = anatomy.CROWN_TABLE_MM[arch]
    size = 1.0 + cfg.tooth_size_sd * np.clip(rng.standard_normal(), -2.5, 2.5)
    base = size * (1.0 + cfg.tooth_size_tooth_sd * np.clip(rng.standard_normal(8), -2.5, 2.5))
    asym = 1.0 + 0.01 * np.clip(rng.standard_normal((2, 8)), -2.5, 2.5)
    hfac = 1.0 + cfg.crown_height_sd * np.clip(rng.standard_normal((2, 8)), -2.5, 2.5)
    md = np.array([[table[p].width_md for p in range(1, 9)]]) * _MM * base * asym
    bl = np.array([[table[p].width_bl for p in range(1, 9)]]) * _MM * base * asym
    height = np.array([[table[p].crown_height for p in range(1, 9)]]) * _MM * size * hfac
    incl = np.radians(np.array([[table[p].inclination_deg for p in range(1, 9)]])
                      + cfg.inclination_sd_deg * np.clip(rng.standard_normal((2, 8)), -2.5, 2.5))
    crowded = rng.random() < cfg.crowding_prob
    crowding = cfg.crowding_max * rng.uniform(0.3, 1.0) if crowded else 0.0
    rot = np.radians(cfg.rotation_sd_deg * np.clip(rng.standard_normal((2, 8)), -2.5, 2.5))
    rot[:, :3] *= 1.0 + 8.0 * crowding
    present = np.ones((2, 8), dtype=bool)
    present[:, [1, 3, 4, 6]] = rng.random((2, 4)) >= cfg.missing_prob
    present[:, 7] = rng.random(2) < cfg.third_molar_prob
    targets = anatomy.ARCH_TARGETS_MM[arch]
    z = np.clip(rng.standard_normal(2), -2.0, 2.0) * cfg.arch_width_sd_scale
    icw = (targets["intercanine"][0] + targets["intercanine"][1] * z[0]) * _MM * np.sqrt(size)
    imw = (targets["intermolar"][0] + targets["intermolar"][1] * z[1]) * _MM * np.sqrt(size)
    spee = cfg.spee_depth * rng.uniform(0.5, 1.5) * (1.0 if arch == "lower" else -0.7)
    displacement = crowding * rng.choice([-1.0, 1.0], size=(2, 3)) * md[:, :3] * 0.9
    return dict(md=md, bl=bl, height=height, incl=incl, rot=rot, present=present, icw=icw,
                imw=imw, crowding=crowding, spee=spee, displacement=displacement,
                tip_jitter=0.0003 * np.clip(rng.standard_normal((2, 8)), -2.5, 2.5))


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _place(curve: ArchCurve, pat: dict, arch: str, which: tuple[int, ...] | None = None) -> list[PlacedTooth]:
    """Crowns placed along ``curve``: side index 0 = jaw −x side, 1 = +x side."""
    right, left = anatomy.quadrants(arch)
    quads = (right, left) if anatomy.side_sign(anatomy.fdi(right, 1)) < 0 else (left, right)
    out = []
    for k, quad in enumerate(quads):
        side = -1.0 if k == 0 else 1.0
        md = pat["md"][k]
        spacing = md.copy()
        spacing[:3] *= 1.0 - pat["crowding"]
        centre_s = np.cumsum(spacing) - 0.5 * spacing
        total = centre_s[-1] + 0.5 * spacing[-1]
        positions = range(8) if which is None else which
        pts, tan = curve.frame(centre_s, side)
        for i in positions:
            if which is None and not pat["present"][k, i]:
                continue
            label = anatomy.fdi(quad, i + 1)
            buccal = side * np.array([-tan[i, 1], tan[i, 0], 0.0])
            zax = np.array([0.0, 0.0, 1.0])
            R0 = np.stack([np.cross(buccal, zax), buccal, zax], axis=1)
            R = R0 @ _rot_z(pat["rot"][k, i]) @ _rot_x(-pat["incl"][k, i])
            kind = anatomy.type_of(label)
            shape = crown_shape(arch, kind, pat["height"][k, i], md[i], pat["bl"][k, i])
            u = centre_s[i] / total
            z_tip = -pat["spee"] * np.sin(np.pi * min(u / 0.8, 1.0)) ** 2 + pat["tip_jitter"][k, i]
            origin = np.array([pts[i, 0], pts[i, 1], z_tip - shape.height * np.cos(pat["incl"][k, i])])
            if i < 3:
                origin[:2] += pat["displacement"][k, i] * buccal[:2]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, origin
            out.append(PlacedTooth(label, side * centre_s[i], shape, T, anatomy.mesial_sign(label)))
    return out


def _landmarks(teeth: list[PlacedTooth]) -> dict[str, np.ndarray]:
    """Canine cusp tips, first-molar mesiobuccal cusps and distal contacts, incisal points."""
    marks = {}
    for t in teeth:
        pos = anatomy.position_of(t.fdi)

        def world(local: np.ndarray) -> np.ndarray:
            q = local.copy()
            q[0] *= t.mesial
            return t.T[:3, :3] @ q + t.T[:3, 3]

        if pos == 3:
            cx, cy = t.shape.cusps[0][:2]
            marks[f"cusp_tip_{t.fdi}"] = world(t.shape.point(cx, cy))
        elif pos == 6:
            cx, cy = t.shape.cusps[0][:2]
            marks[f"mb_cusp_{t.fdi}"] = world(t.shape.point(cx, cy))
            marks[f"distal_contact_{t.fdi}"] = world(t.shape.contact_point(mesial=False))
        elif pos == 1:
            marks[f"incisal_mesial_{t.fdi}"] = world(t.shape.point(0.9, 0.0))
    return marks


def arch_measurements(landmarks: dict[str, np.ndarray], arch: str) -> dict[str, float]:
    """Intercanine width, intermolar width and arch depth (m) from the landmarks.

    Intercanine: horizontal distance between the canine cusp tips. Intermolar: between the
    first molars' mesiobuccal cusp tips. Depth: horizontal distance from the incisal point (midpoint
    of the central incisors' mesio-incisal points) to the line through the first molars' distal
    contact points. A value is NaN when a tooth it needs is absent.
    """
    r, l = anatomy.quadrants(arch)

    def pair(name: str, pos: int):
        a, b = landmarks.get(f"{name}_{r}{pos}"), landmarks.get(f"{name}_{l}{pos}")
        return (None, None) if a is None or b is None else (a[:2], b[:2])

    out = {"intercanine": np.nan, "intermolar": np.nan, "depth": np.nan}
    a, b = pair("cusp_tip", 3)
    if a is not None:
        out["intercanine"] = float(np.linalg.norm(a - b))
    a, b = pair("mb_cusp", 6)
    if a is not None:
        out["intermolar"] = float(np.linalg.norm(a - b))
    a, b = pair("distal_contact", 6)
    i, j = pair("incisal_mesial", 1)
    if a is not None and i is not None:
        inc = 0.5 * (i + j)
        d = b - a
        out["depth"] = float(abs(d[0] * (inc[1] - a[1]) - d[1] * (inc[0] - a[0])) / np.linalg.norm(d))
    return out


def _curve_for(width: float, p: float, length: float) -> ArchCurve:
    """The beta curve (e = 0.8) of ``width`` and exponent ``p`` whose half-arc is ``length`` m."""
    d0, d1 = 0.5 * width, 0.7 * width
    l0, l1 = ArchCurve(width, d0, 0.8, p).length, ArchCurve(width, d1, 0.8, p).length
    for _ in range(8):                      # secant: the arc length is smooth and monotone in D
        if abs(l1 - length) < 1e-7 or l1 == l0:
            break
        d0, d1 = d1, max(d1 + (length - l1) * (d1 - d0) / (l1 - l0), 0.05 * width)
        l0, l1 = l1, ArchCurve(width, d1, 0.8, p).length
    return ArchCurve(width, d1, 0.8, p)


def _fit_curve(pat: dict, arch: str) -> ArchCurve:
    """Solve (W, p) of the beta curve for the drawn ICW and IMW.

    The curve ends at the second molars' distal surfaces (Braun's W and D), so its depth D
    follows from the arc length the crowns need.
    """
    target = np.array([pat["icw"], pat["imw"]])
    spacing = pat["md"][:, :7].copy()
    spacing[:, :3] *= 1.0 - pat["crowding"]
    length = float(np.mean(spacing.sum(axis=1)))
    which = (2, 5)
    bounds = np.array([[0.04, 0.095], [np.log(1.2), np.log(8.0)]])

    def widths(x: np.ndarray) -> np.ndarray:
        curve = _curve_for(x[0], float(np.exp(x[1])), length)
        m = arch_measurements(_landmarks(_place(curve, pat, arch, which)), arch)
        return np.array([m["intercanine"], m["intermolar"]])

    # Levenberg–Marquardt: the intermolar width is always reachable through W; where the
    # crowns are too wide for the drawn intercanine width, it ends as close as the arch allows.
    x = np.array([0.058, np.log(2.0)])
    f = widths(x) - target
    lam = 1e-3
    for _ in range(14):
        if np.max(np.abs(f)) < 5e-6:
            break
        J = np.empty((2, 2))
        for k, h in enumerate((1e-4, 1e-3)):
            dx = np.zeros(2)
            dx[k] = h
            J[:, k] = (widths(x + dx) - target - f) / h
        A = J.T @ J
        step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), J.T @ f)
        new = np.clip(x + np.clip(step, [-0.01, -0.5], [0.01, 0.5]), bounds[:, 0], bounds[:, 1])
        f_new = widths(new) - target
        if f_new @ f_new < f @ f:
            x, f, lam = new, f_new, lam / 3.0
        else:
            lam *= 4.0
    return _curve_for(x[0], float(np.exp(x[1])), length)


def generate_jaw(seed: int, arch: str = "lower", config: JawGenConfig | None = None) -> JawModel:
    """A procedural labelled jaw, identical for the same (seed, arch, config).

    Args:
        seed: any non-negative integer; arch: "upper" | "lower"; config: variation ranges.

    Returns:
        JawModel with id ``gen<seed:05d>_<arch>``, in the jaw frame (dental centre at 0).
    """
    if arch not in ("upper", "lower"):
        raise ValueError(f"arch must be 'upper' or 'lower', got {arch!r}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed!r}")
    cfg = config or JawGenConfig()
    rng = np.random.default_rng([int(seed), _ARCH_SALT[arch]])
    pat = _draw_patient(rng, arch, cfg)
    curve = _fit_curve(pat, arch)
    teeth = sorted(_place(curve, pat, arch), key=lambda t: t.s)

    faces_grid = crown_grid_faces(cfg.n_theta, cfg.n_wall + cfg.n_cap)
    verts, faces, labels = [], [], []
    offset = 0
    for t in teeth:
        local = t.shape.surface(cfg.n_theta, cfg.n_wall, cfg.n_cap)
        local[:, 0] *= t.mesial
        f = faces_grid if t.mesial > 0 else faces_grid[:, ::-1]
        verts.append(local @ t.T[:3, :3].T + t.T[:3, 3])
        faces.append(f + offset)
        labels.append(np.full(len(local), t.fdi, dtype=np.int32))
        offset += len(local)
    gum_params = GumParams(cfg.gum_spacing, cfg.gum_buccal_width, cfg.gum_lingual_width,
                           cfg.margin_above_cej, cfg.papilla_height, cfg.distal_extension)
    s_ends = (teeth[0].s - 0.5 * teeth[0].shape.width_md, teeth[-1].s + 0.5 * teeth[-1].shape.width_md)
    gv, gf = gingiva_mesh(curve, teeth, s_ends, gum_params)
    verts.append(gv)
    faces.append(gf + offset)
    labels.append(np.zeros(len(gv), dtype=np.int32))

    vertices = np.concatenate(verts)
    label_arr = np.concatenate(labels)
    teeth_v = vertices[label_arr != 0]
    centre = 0.5 * (teeth_v.min(axis=0) + teeth_v.max(axis=0))
    T_jaw_arch = np.eye(4)
    T_jaw_arch[:3, 3] = -centre
    frames = {t.fdi: T_jaw_arch @ t.T for t in teeth}
    marks = {k: p - centre for k, p in _landmarks(teeth).items()}
    return JawModel(id=f"gen{int(seed):05d}_{arch}", arch=arch, vertices=vertices - centre,
                    faces=np.concatenate(faces), labels=label_arr, tooth_frames=frames,
                    landmarks=marks)
