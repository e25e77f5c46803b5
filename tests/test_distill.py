"""oralscan-distill on a tiny config: the planned teacher labels every visited state, the student
refits each round, a rerun resumes after the last finished round, the result exports to ONNX that
the runtime loads; the episode schedule keeps validation and held-out jaws out of the data; the
Ray workers collect exactly what the in-process worker collects."""

from __future__ import annotations

import json

import numpy as np
import pytest

from oralscan.drivers.config import ConfigError
from oralscan.policy_models.distill import DistillConfig, WorkerPool, distill, round_tasks, run_episodes
from oralscan.runtime.policy import OnnxPolicy
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.coverage import CoverageConfig
from oralscan.sim_twin.env import EnvConfig
from oralscan.sim_twin.jaws import HELD_OUT_SEEDS
from oralscan.sim_twin.rollout import RolloutConfig


def tiny(**kw) -> DistillConfig:
    env = EnvConfig(rollout=RolloutConfig(session=SessionConfig(horizon=4), coverage=CoverageConfig(gate="normal")),
                    jaw_seeds=(0, 1), jaw_cache=2)
    base = dict(env=env, arches=("lower",), validation_jaws=1, rounds=2, episodes=2, epochs=1, batch_size=4,
                validation_episodes=1, workers=0, envs_per_worker=2)
    base.update(kw)
    return DistillConfig(**base)


def test_schedule_keeps_validation_and_held_out_jaws_apart():
    cfg = DistillConfig()
    train = {t["jaw_seed"] for r in range(cfg.rounds) for t in round_tasks(cfg, r)}
    val = {t["jaw_seed"] for t in round_tasks(cfg, 0, validation=True)}
    assert train and val and not train & val
    assert not (train | val) & set(HELD_OUT_SEEDS)
    assert {t["arch"] for t in round_tasks(cfg, 0)} == {"lower", "upper"}
    betas = [round_tasks(cfg, r)[0]["beta"] for r in range(3)]
    assert betas == [1.0, cfg.beta_decay, cfg.beta_decay ** 2]
    assert all(t["beta"] == 0.0 for t in round_tasks(cfg, 2, validation=True))
    assert round_tasks(cfg, 1) == round_tasks(cfg, 1)          # deterministic from the seed
    assert round_tasks(cfg, 1, validation=True) == round_tasks(cfg, 4, validation=True)   # one validation set


def test_config_refuses_no_training_jaw():
    with pytest.raises(ConfigError, match="validation_jaws"):
        tiny(validation_jaws=2)


def test_rounds_label_fit_resume_and_export(tmp_path):
    out = tmp_path / "run"
    rec = distill(tiny(), out, progress=False)
    per_episode = 3      # horizon 4 decisions, the first of them the reset's frame: 3 actions labelled
    assert rec["round"] == 1 and rec["samples"] == 2 * 2 * per_episode
    rows = [json.loads(x) for x in (out / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1] and rows[0]["teacher_share"] == 1.0
    with np.load(out / "data" / "round_00.npz") as z:
        assert z["states"].shape == (2 * per_episode, 51, 55, 30) and z["states"].dtype == np.uint8
        assert z["labels"].shape == (2 * per_episode, 6) and np.all(np.isfinite(z["labels"])) and np.abs(z["labels"]).max() <= 1.0
        assert set(z["episode"].tolist()) == {0, 1}
    assert np.isfinite(rows[1]["validation"]["mse"]) and len(rows[1]["validation"]["episodes"]) == 1
    assert (out / "curves.png").stat().st_size > 0
    pol = OnnxPolicy(out / "policy.onnx")
    a = pol.act(np.zeros((3, 51, 55, 30), np.float32), np.zeros(21, np.float32))
    assert a.shape == (6,) and np.all(np.isfinite(a))
    # a rerun with more rounds goes on after round 1 (round 0's data is not collected again)
    before = (out / "data" / "round_00.npz").stat().st_mtime_ns
    with pytest.raises(ConfigError, match="another configuration"):
        distill(tiny(episodes=3), out, progress=False)
    rec = distill(tiny(rounds=3), out, progress=False)
    assert rec["round"] == 2 and rec["samples"] == 3 * 2 * per_episode
    assert (out / "data" / "round_00.npz").stat().st_mtime_ns == before


@pytest.mark.slow
def test_ray_workers_collect_what_the_local_worker_collects():
    from oralscan.policy_models.fanout import ray_cluster
    cfg = tiny()
    tasks = round_tasks(cfg, 0)
    local, rows_l = run_episodes(WorkerPool(cfg.env, 0, 2, cfg.seed), None, tasks)
    with ray_cluster(num_cpus=1):
        remote, rows_r = run_episodes(WorkerPool(cfg.env, 1, 2, cfg.seed), None, tasks)
    for k in ("states", "proprio", "labels", "episode"):
        np.testing.assert_array_equal(local[k], remote[k])
    assert [r["c_bar"] for r in rows_l] == [r["c_bar"] for r in rows_r]
