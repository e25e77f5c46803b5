"""oralscan.sim_twin.jaws — procedural labelled jaws and the Teeth3DS loader/exporter.

Public API: ``JawModel``, ``generate_jaw`` / ``JawGenConfig``, ``load_teeth3ds`` /
``export_teeth3ds`` / ``Teeth3DSError``, ``ReferenceSurfaces`` (+ ``REGIONS``), the visibility
test behind the reference (``visible_views`` / ``VisibilityConfig`` / ``witness_pose``), and the
named splits ``TRAIN_SEEDS`` / ``HELD_OUT_SEEDS`` / ``jaws_from_spec``.
"""

from .generator import JawGenConfig, arch_measurements, generate_jaw
from .model import JawModel
from .reference import BUCCAL, LINGUAL, REGIONS, ReferenceSurfaces
from .splits import HELD_OUT_SEEDS, TRAIN_SEEDS, jaws_from_spec, spec_ids
from .teeth3ds import Teeth3DSError, export_teeth3ds, load_teeth3ds
from .visibility import VisibilityConfig, VisibleViews, visible_views, witness_pose

__all__ = ["JawModel", "JawGenConfig", "generate_jaw", "arch_measurements", "ReferenceSurfaces",
           "REGIONS", "BUCCAL", "LINGUAL", "TRAIN_SEEDS", "HELD_OUT_SEEDS", "jaws_from_spec",
           "spec_ids", "Teeth3DSError", "load_teeth3ds", "export_teeth3ds", "VisibilityConfig",
           "VisibleViews", "visible_views", "witness_pose"]
