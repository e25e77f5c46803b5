"""Dental anatomy tables and FDI helpers for the procedural jaws.

Crown sizes are the standard dental-anatomy table values (Wheeler's/Ash's averages; see
``/work/shared/REFERENCE.md``) in millimetres, indexed by tooth position 1..8 (central incisor …
third molar). Arch-width targets are the Class I cast cohort means and standard deviations.

FDI numbering: quadrant 1 upper right, 2 upper left, 3 lower left, 4 lower right; the second
digit is the position (1 central incisor … 8 third molar); label 0 is gingiva.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ToothType", "TOOTH_TYPES", "CROWN_TABLE_MM", "ARCH_TARGETS_MM", "fdi",
    "quadrants", "position_of", "mesial_sign", "side_sign", "arch_of", "type_of", "valid_labels", "ALL_FDI",
]

#: tooth position (second FDI digit) → type name.
TOOTH_TYPES = {1: "incisor", 2: "incisor", 3: "canine", 4: "premolar", 5: "premolar",
               6: "molar", 7: "molar", 8: "molar"}


@dataclass(frozen=True)
class ToothType:
    """Standard crown dimensions of one tooth position (millimetres).

    Attributes:
        crown_height: anatomical crown length, cervical line (mid-buccal) to cusp tip / incisal edge.
        width_md: mesiodistal crown width at the contact areas.
        width_bl: buccolingual (labiolingual) crown width at the height of contour.
        inclination_deg: labial (+) / lingual (−) crown tilt about the mesiodistal axis.
    """

    crown_height: float
    width_md: float
    width_bl: float
    inclination_deg: float


#: arch → position → ToothType, in millimetres.
CROWN_TABLE_MM: dict[str, dict[int, ToothType]] = {
    "upper": {
        1: ToothType(10.5, 8.5, 7.0, 15.0), 2: ToothType(9.0, 6.5, 6.0, 12.0),
        3: ToothType(10.0, 7.5, 8.0, 5.0), 4: ToothType(8.5, 7.0, 9.0, 0.0),
        5: ToothType(8.5, 7.0, 9.0, 0.0), 6: ToothType(7.5, 10.0, 11.0, 2.0),
        7: ToothType(7.0, 9.0, 11.0, 3.0), 8: ToothType(6.5, 8.5, 10.0, 4.0),
    },
    "lower": {
        1: ToothType(9.0, 5.0, 6.0, 8.0), 2: ToothType(9.5, 5.5, 6.5, 8.0),
        3: ToothType(11.0, 7.0, 7.5, 3.0), 4: ToothType(8.5, 7.0, 7.5, -4.0),
        5: ToothType(8.0, 7.0, 8.0, -6.0), 6: ToothType(7.5, 11.0, 10.5, -8.0),
        7: ToothType(7.0, 10.5, 10.0, -10.0), 8: ToothType(7.0, 10.0, 9.5, -12.0),
    },
}

#: Arch-width cohort statistics (mean, sd) in millimetres: intercanine width at the canine cusp
#: tips and intermolar width at the first molars' mesiobuccal cusp tips (Class I casts).
ARCH_TARGETS_MM = {
    "upper": {"intercanine": (35.4, 1.5), "intermolar": (53.8, 2.8)},
    "lower": {"intercanine": (26.9, 1.6), "intermolar": (51.7, 2.6)},
}


def fdi(quadrant: int, position: int) -> int:
    """FDI number of ``position`` (1..8) in ``quadrant`` (1..4)."""
    if quadrant not in (1, 2, 3, 4) or not 1 <= position <= 8:
        raise ValueError(f"no FDI tooth for quadrant {quadrant!r}, position {position!r}")
    return 10 * quadrant + position


def quadrants(arch: str) -> tuple[int, int]:
    """(right, left) quadrant numbers of ``arch``: upper → (1, 2), lower → (4, 3)."""
    if arch == "upper":
        return (1, 2)
    if arch == "lower":
        return (4, 3)
    raise ValueError(f"arch must be 'upper' or 'lower', got {arch!r}")


def position_of(label: int) -> int:
    """Tooth position 1..8 of an FDI label."""
    return int(label) % 10


def arch_of(label: int) -> str:
    """'upper' for quadrants 1–2, 'lower' for 3–4."""
    return "upper" if int(label) // 10 in (1, 2) else "lower"


def type_of(label: int) -> str:
    """'incisor' | 'canine' | 'premolar' | 'molar'."""
    return TOOTH_TYPES[position_of(label)]


ALL_FDI = tuple(fdi(q, p) for q in (1, 2, 3, 4) for p in range(1, 9))


def valid_labels(arch: str | None = None) -> np.ndarray:
    """Allowed vertex labels (0 and the FDI numbers of ``arch``, or of both arches), int32."""
    qs = (1, 2, 3, 4) if arch is None else quadrants(arch)
    return np.array([0] + [fdi(q, p) for q in qs for p in range(1, 9)], dtype=np.int32)


def side_sign(label: int) -> int:
    """+1 if tooth ``label`` lies on the jaw frame's +x side, −1 otherwise.

    The jaw frame is right-handed with +y anterior and +z occlusal, so +x is the patient's left
    on an upper jaw (quadrant 2) and the patient's right on a lower jaw (quadrant 4).
    """
    return 1 if int(label) // 10 in (2, 4) else -1


def mesial_sign(label: int) -> int:
    """+1 if the tooth frame's x axis (= y_buccal × z_occlusal) points mesially, −1 if distally."""
    return -side_sign(label)
