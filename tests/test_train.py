"""oralscan-train on a tiny config: rsl-rl PPO iterations change the policy, checkpoints resume,
the trained checkpoint exports with ONNX parity; behaviour cloning; ablation switches."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from oralscan.policy_models.export import PARITY_TOL, export_checkpoint, load_checkpoint, onnx_parity
from oralscan.policy_models.train import (BCConfig, PPOConfig, TrainConfig, _parser, behaviour_cloning,
                                          collect_demonstrations, config_from_args, make_runner, rsl_config,
                                          train)
from oralscan.runtime.policy import OnnxPolicy
from oralscan.runtime.session import SessionConfig
from oralscan.sim_twin.coverage import CoverageConfig
from oralscan.sim_twin.env import EnvConfig, ScanEnv, VecScanEnv
from oralscan.sim_twin.rollout import RolloutConfig


def tiny(**kw) -> TrainConfig:
    env = EnvConfig(rollout=RolloutConfig(session=SessionConfig(horizon=5), coverage=CoverageConfig(gate="normal")),
                    jaw_seeds=(0,))
    base = dict(env=env, num_envs=2, num_steps_per_env=4, max_iterations=2, save_interval=1,
                ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=2), bc=BCConfig(enabled=False))
    base.update(kw)
    return TrainConfig(**base)


def test_rsl_config_carries_the_papers_ppo():
    alg = rsl_config(TrainConfig())["algorithm"]
    assert alg["class_name"] == "PPO" and alg["schedule"] == "adaptive"
    assert (alg["learning_rate"], alg["num_learning_epochs"], alg["num_mini_batches"], alg["clip_param"]) == (3e-4, 4, 4, 0.2)
    assert (alg["gamma"], alg["lam"], alg["value_loss_coef"], alg["entropy_coef"], alg["max_grad_norm"]) == (0.99, 0.95, 1.0, 0.001, 1.0)
    cfg = rsl_config(TrainConfig())
    assert cfg["actor"]["distribution_cfg"]["init_std"] == 1.0 and cfg["num_steps_per_env"] == 16


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, dict, dict]:
    out = tmp_path_factory.mktemp("train")
    torch.manual_seed(0)
    env = VecScanEnv(2, tiny().env, seed=0)
    before = {k: v.clone() for k, v in make_runner(env, tiny(), None).alg.actor.state_dict().items()}
    res = train(tiny(), out, export=False, tensorboard=False, progress=False)
    ckpt = torch.load(out / "checkpoints" / "rsl_latest.pt", weights_only=False)
    return out, before, {"res": res, "ckpt": ckpt}


def test_ppo_iterations_run_and_change_the_policy(run):
    out, before, r = run
    assert r["res"].iterations == 2 and r["res"].env_steps == 2 * 2 * 4
    after = r["ckpt"]["actor_state_dict"]
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert any(k.startswith("net.head") for k in changed) and any("voxel_encoder" in k for k in changed)
    rows = list(csv.DictReader(open(out / "curves.csv")))
    assert [int(x["iteration"]) for x in rows] == [1, 2] and rows[-1]["env_steps"] == "16"
    assert r["ckpt"]["infos"]["curriculum"]["stage"] == 0 and r["ckpt"]["infos"]["iteration"] == 2


def test_resume_continues_the_count(run):
    out, _, r = run
    res = train(tiny(max_iterations=1), out, resume=out / "checkpoints" / "rsl_latest.pt", export=False,
                tensorboard=False, progress=False)
    assert res.iterations == 3 and res.env_steps == 24
    rows = list(csv.DictReader(open(out / "curves.csv")))
    assert [int(x["iteration"]) for x in rows] == [1, 2, 3]


def test_trained_checkpoint_exports_with_onnx_parity(run, tmp_path):
    out, _, _ = run
    onnx = export_checkpoint(out / "checkpoints" / "policy_latest.pt", tmp_path / "p.onnx")
    actor, ckpt = load_checkpoint(out / "checkpoints" / "policy_latest.pt")
    assert onnx_parity(actor, onnx, n=2, seed=3) <= PARITY_TOL
    pol = OnnxPolicy(onnx)
    assert pol.metadata["oralscan.policy_version"].startswith("ppo-it")
    a = pol.act(np.eye(3, dtype=np.float32)[np.zeros((51, 55, 30), int)].transpose(3, 0, 1, 2).copy(),
                np.zeros(21, np.float32))
    assert a.shape == (6,) and np.all(np.isfinite(a))
    assert ckpt["training_config"]["num_envs"] == 2


def test_behaviour_cloning_fits_the_dense_sweep():
    cfg = tiny(bc=BCConfig(episodes=1, epochs=6, batch_size=4, learning_rate=3e-3, std_after=0.25))
    env = ScanEnv(cfg.env)
    demos = collect_demonstrations(env, 1)
    assert demos["states"].shape == (4, 51, 55, 30) and demos["actions"].shape == (4, 6)   # horizon 5: 4 actions
    assert np.abs(demos["actions"]).max() <= 1.0 + 1e-9 and np.abs(demos["actions"]).max() > 0.1
    runner = make_runner(VecScanEnv(2, cfg.env), cfg, None)
    losses = behaviour_cloning(runner.alg.actor, demos, cfg.bc, channels=3)
    assert len(losses) == 6 and losses[-1] < losses[0]
    assert float(runner.alg.actor.distribution.log_std.exp()) == pytest.approx(0.25)
    # DAgger: the clone drives, the planner labels; the clone's own moves are not the labels
    dagger = collect_demonstrations(env, 1, learner=runner.alg.actor)
    assert dagger["actions"].shape == (4, 6) and dagger["states"].shape == (4, 51, 55, 30)
    assert not np.allclose(dagger["proprio"][1:], demos["proprio"][1:])


def test_warm_start_in_train_writes_the_cloned_policy(tmp_path):
    bc = BCConfig(episodes=1, epochs=1, batch_size=4, dagger_rounds=1, dagger_episodes=1, dagger_epochs=1)
    res = train(tiny(bc=bc, max_iterations=1), tmp_path, export=False, tensorboard=False, progress=False)
    actor, ckpt = load_checkpoint(tmp_path / "checkpoints" / "policy_bc.pt")
    assert ckpt["version"].startswith("bc-dense-sweep") and float(actor.log_std.exp()) == pytest.approx(0.3)
    assert res.iterations == 1
    import json
    summary = json.loads((tmp_path / "train_summary.json").read_text())
    assert [r["kind"] for r in summary["bc"]["rounds"]] == ["bc", "dagger1"] and 4 < summary["bc"]["demo_steps"] <= 8


def test_ablation_switches():
    args = _parser().parse_args(["--out", "x", "--binary", "--reward-off", "equity", "--reward-off", "safety",
                                 "--no-curriculum", "--no-bc", "--envs", "3", "--iterations", "7"])
    cfg = config_from_args(args)
    assert cfg.env.memory_encoding == "binary" and cfg.env.channels == 1
    assert not cfg.env.reward.equity and not cfg.env.reward.safety and cfg.env.reward.coverage
    assert not cfg.curriculum.enabled and not cfg.bc.enabled
    assert cfg.num_envs == 3 and cfg.max_iterations == 7
    default = config_from_args(_parser().parse_args(["--out", "x", "--config", "policy_models/configs/train.toml"]))
    assert default.env.memory_encoding == "tristate" and default.curriculum.enabled and default.bc.enabled


WEIGHTS = Path(__file__).resolve().parents[1] / "policy_models" / "weights"


def test_shipped_policy_holds_its_recorded_coverage():
    """CI guard: the shipped policy on its two CI held-out jaws stays within the stated margin
    of the coverage recorded when it was shipped (policy_models/weights/roboralscan.json)."""
    import json

    from oralscan.sim_twin.jaws import HELD_OUT_SEEDS, generate_jaw
    from oralscan.sim_twin.rollout import LockstepRollout

    record = json.loads((WEIGHTS / "roboralscan.json").read_text())
    ci = record["ci_check"]
    policy = OnnxPolicy(WEIGHTS / "roboralscan.onnx")
    assert policy.metadata["oralscan.training_config_hash"] == record["training_config_hash"]
    for jaw in ci["jaws"]:
        assert jaw["seed"] in HELD_OUT_SEEDS
        cfg = RolloutConfig(session=SessionConfig(horizon=ci["horizon"]), coverage=CoverageConfig(gate="none"),
                            seed=jaw["noise_seed"])
        m = LockstepRollout(generate_jaw(jaw["seed"], "lower"), cfg).run(policy).metrics
        assert 100 * m.avg_coverage >= jaw["avg_cov"] - ci["margin_pct"], (jaw, m.avg_coverage)
        assert 100 * m.q10 >= jaw["q10"] - ci["margin_pct"], (jaw, m.q10)
