"""The view-cover ceiling lands on every view it jumps to, under the settings oralscan-eval gives it.

Regression (issue 19, after this round's merge): the ceiling ran with the clearance shield on,
the shield held its jumps (the joint-space line from one view to the next passes through or
beside the jaw) and the tour stayed stuck beside the surface — held-out Avg. Cov. fell from
86.9 to 74.9 % while every planned view was still reachable.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from oralscan.policy_models import eval as ev
from oralscan.policy_models.baselines import ViewCoverConfig, ViewCoverPolicy
from oralscan.runtime.reach import ReachConfig
from oralscan.sim_twin.rollout import LockstepRollout

HORIZON = 12


class _Landings:
    """Rollout observer: the measured TCP pose (4, 4) in world at each decision."""

    def __init__(self) -> None:
        self.poses: list[np.ndarray] = []

    def on_tick(self, stamp_ns, q, dq) -> None:
        pass

    def on_step(self, frame, T_world_scanner, record, c_bar) -> None:
        self.poses.append(np.array(record.T_world_tcp))


def test_the_ceiling_lands_on_every_view_it_jumps_to():
    # gen10001_lower: with the shield on, its 9th jump (decision 8) was the first one held
    settings = ev.EvalSettings(horizon=HORIZON, tau_cov=3e-4, jaws="held-out", arch="lower", episodes=1, seed=0,
                               mujoco=False, reference_spacing=5e-4)
    cfg = settings.rollout_config(0, "view-cover")
    # only the ceiling runs unlimited; the planned teacher moves under the plain settings
    assert settings.rollout_config(0, "planned-teacher") == settings.rollout_config(0)
    assert settings.rollout_config(0).shield.enabled
    rollout = LockstepRollout(ev.jaw_refs("held-out", "lower")[1].build(), cfg)
    policy = ViewCoverPolicy(rollout, ViewCoverConfig(views=ReachConfig(targets_per_region=1, directions_per_ring=2)))
    assert len(policy.views) >= HORIZON           # the whole episode is jumps between planned views
    seen = _Landings()
    result = rollout.run(policy, "view-cover", seen, seed=0)
    assert result.metrics.executed_steps == HORIZON
    # decision k (k >= 1) is taken where the action of decision k - 1 sent the arm: planned view k - 1
    for k, T in enumerate(seen.poses[1:], start=1):
        view = policy.views[k - 1]
        dp = float(np.linalg.norm(T[:3, 3] - view[:3, 3]))
        dr = float(np.linalg.norm(pin.log3(T[:3, :3].T @ view[:3, :3])))
        assert dp < 2e-3 and dr < 0.02, f"decision {k}: {dp * 1e3:.1f} mm, {dr:.3f} rad from planned view {k - 1}"
    assert result.shield_events == 0 and result.ik_failures == 0 and result.clamped_steps == 0
    assert result.metrics.avg_coverage > 0.5      # 11 views of ~40: more than half of the reference
