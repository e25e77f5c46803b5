"""The planned teacher (privileged): valid actions, re-planning on failure, a real short episode."""

import numpy as np
import pytest

from oralscan.policy_models.baselines import HoldPolicy, PlannedTeacherConfig, PlannedTeacherPolicy
from oralscan.policy_models.baselines.planned_teacher import FAMILIES, candidate_views, step_cost
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import build_proprio
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.jaws import generate_jaw
from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig

MEMORY = np.zeros((3, 51, 55, 30), np.float32)


@pytest.fixture(scope="module")
def rollout():
    return LockstepRollout(generate_jaw(3, "lower"), RolloutConfig(session=SessionConfig(horizon=12)),
                           kinematics=Kinematics())


@pytest.fixture(scope="module")
def teacher(rollout):
    return _teacher(rollout)


def _teacher(rollout, **overrides):
    cfg = PlannedTeacherConfig(**overrides)
    return PlannedTeacherPolicy(rollout.jaw, rollout.T_world_jaw, rollout.cfg.workspace, rollout.tracker,
                                rollout.q_start, rollout.kinematics, cfg)


def _start_proprio(rollout):
    return build_proprio(rollout.q_start, np.zeros(7), rollout.T_world_tcp_start, rollout.cfg.workspace.centre_array)


def test_candidate_views_cover_every_family_at_the_working_distance(rollout):
    cfg = PlannedTeacherConfig()
    v = candidate_views(rollout.jaw, rollout.T_world_jaw, rollout.reference, 0.0115, cfg)
    assert set(v.family.tolist()) == set(range(len(FAMILIES)))
    assert set(v.tooth.tolist()) == set(rollout.reference.tooth_ids)
    # the scanner origin sits working_distance before the target along the optical axis
    origin = v.T[:, :3, 3] - 0.0115 * v.T[:, :3, 2]
    depth = np.einsum("ij,ij->i", v.target - origin, v.T[:, :3, 2])
    np.testing.assert_allclose(depth, cfg.working_distance, atol=1e-9)


class _Recording(HoldPolicy):
    """Runs ``inner`` and keeps every action it returned."""

    def __init__(self, inner):
        self.inner, self.actions = inner, []

    def reset(self):
        self.inner.reset()

    def act(self, memory, proprio):
        a = self.inner.act(memory, proprio)
        self.actions.append(np.array(a))
        return a


def test_episode_actions_are_finite_in_limit_and_beat_holding_still(rollout, teacher):
    rec = _Recording(teacher)
    r = rollout.run(rec, "planned-teacher")
    hold = rollout.run(HoldPolicy(), "hold")
    a = np.stack(rec.actions)
    assert a.shape == (12, 6) and np.all(np.isfinite(a)) and np.max(np.abs(a)) <= 1.0 + 1e-12
    assert r.invalid_actions == 0 and r.clamped_steps == 0
    assert r.metrics.avg_coverage > hold.metrics.avg_coverage + 0.05, (r.metrics.avg_coverage,
                                                                       hold.metrics.avg_coverage)
    # the backbone keyframes are consecutive single actions apart once densified
    path, _ = teacher._backbone_path
    assert max(step_cost(path[i], path[i + 1]) for i in range(len(path) - 1)) <= 1.0


def test_a_stalled_backbone_keyframe_is_skipped_and_replanned(rollout, teacher):
    teacher.reset()
    proprio = _start_proprio(rollout)           # the arm never moves: every commanded pose stalls
    first = teacher.act(MEMORY, proprio)
    for _ in range(teacher.cfg.stall_steps):
        teacher.act(MEMORY, proprio)
    assert np.any(first != 0.0)
    assert teacher.replans == 1 and teacher.phase == "backbone"
    assert len(teacher._keyframes) < len(teacher.backbone)


def test_a_failed_gap_view_is_marked_and_another_is_chosen(rollout):
    rollout.tracker.reset()                     # true coverage: nothing seen yet
    teacher = _teacher(rollout, passes=())      # no backbone: gap views from the first act
    proprio = _start_proprio(rollout)
    teacher.act(MEMORY, proprio)
    assert teacher.phase == "gaps"
    first = teacher._view
    for _ in range(teacher.cfg.stall_steps):
        teacher.act(MEMORY, proprio)
    assert teacher._spent[first] and teacher.replans == 1
    teacher.act(MEMORY, proprio)
    assert teacher.phase == "gaps" and teacher._view != first
