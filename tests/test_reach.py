"""Reachability: the oralscan-reach command on one jaw, and the runtime's scan/start check."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.policy import Policy
from oralscan.runtime.reach import REGION_NAMES, ReachCheckConfig, ReachConfig, standard_arch
from oralscan.runtime.runtime_config import load_runtime_config
from oralscan.runtime.service import RuntimeService
from oralscan.sim_twin import reach as twin_reach

# one target per region, seen along its normal only: seconds, not minutes
LIGHT = ReachConfig(targets_per_region=1, directions_per_ring=0, rolls=4, max_rolls_tried=1)


class _Still(Policy):
    def reset(self) -> None:
        pass

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        return np.zeros(6)


def _service(centre) -> RuntimeService:
    cfg = load_runtime_config()
    cfg = replace(cfg, workspace=replace(cfg.workspace, centre=centre),
                  reach=ReachCheckConfig(arch="lower", views=LIGHT))
    return RuntimeService(cfg, None, _Still(), Kinematics())   # no bus needed: nothing is published


def test_scan_start_is_refused_naming_the_unreachable_teeth():
    """A jaw 0.62 m out: the start pose is reachable, the molars' and lingual views are not."""
    service = _service((0.62, 0.0, 0.2))
    assert service.reach is not None and not service.reach.ok
    with pytest.raises(ValueError, match=r"out of the arm's reach: .*unreachable teeth .*3[1-7]"):
        service.start_scan()
    assert "unreachable teeth" in service.summary.reach


def test_the_twin_placement_passes_the_check():
    service = _service(load_runtime_config().workspace.centre)
    assert service.reach.ok and service.reach.clear > 20
    assert service.reach.fraction >= 0.98


def test_standard_arch_labels_every_region_and_tooth():
    s = standard_arch("upper")
    assert set(np.unique(s.tooth)) == {10 * q + p for q in (1, 2) for p in range(1, 8)}
    assert set(np.unique(s.region)) == set(range(len(REGION_NAMES)))
    for t in np.unique(s.tooth):                     # normals point out of their crown
        sel = s.tooth == t
        out = np.einsum("ij,ij->i", s.normals[sel], s.points[sel] - s.points[sel].mean(axis=0))
        assert np.mean(out > 0.0) > 0.95


def test_reach_command_on_one_jaw(capsys, tmp_path):
    rc = twin_reach.main(["--jaws", "10000", "--arch", "lower", "--targets-per-region", "1",
                          "--directions", "0", "--goal", "0.5", "--json", str(tmp_path / "reach.json")])
    out = capsys.readouterr().out
    assert "gen10000_lower:" in out and "summary: 1 jaws" in out
    assert rc == 0          # every region at least half reachable at the twin's placement
    report = json.loads((tmp_path / "reach.json").read_text())
    (jaw,) = report["jaws"]
    regions = {name for _, name, _, _ in jaw["table"]}
    assert {"occlusal", "buccal", "lingual"} <= regions <= set(REGION_NAMES)
    assert 0 < jaw["reachable"] <= jaw["clear"]
