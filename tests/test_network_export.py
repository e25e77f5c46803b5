"""The paper's actor–critic, the explicit adaptive pooling, ONNX export and the checkpoint command."""

import onnx
import pytest
import torch
from torch import nn

from oralscan.drivers.config import to_dict
from oralscan.policy_models.export import (PARITY_TOL, ExportError, config_hash, export_actor,
                                           export_random_policy, load_checkpoint, main, onnx_parity,
                                           save_checkpoint)
from oralscan.policy_models.network import ActorCritic, AdaptiveAvgPool3dExplicit, NetworkConfig
from oralscan.runtime.policy import OnnxPolicy


@pytest.mark.parametrize("shape", [(7, 7, 4), (5, 9, 3), (8, 8, 8), (2, 3, 11), (13, 14, 8)])
def test_explicit_pooling_equals_torch_adaptive_pooling(shape):
    x = torch.randn(2, 5, *shape, dtype=torch.float64)
    for out in (1, 2, 3):
        assert torch.allclose(AdaptiveAvgPool3dExplicit(out)(x), nn.AdaptiveAvgPool3d(out)(x), atol=1e-12)


def test_network_follows_the_paper_table():
    torch.manual_seed(0)
    model = ActorCritic()
    for net in (model.actor.net, model.critic.net):
        convs = [m for m in net.voxel_encoder if isinstance(m, nn.Conv3d)]
        assert [(c.in_channels, c.out_channels) for c in convs] == [(3, 16), (16, 32), (32, 64)]
        assert all(c.kernel_size == (3, 3, 3) and c.stride == (2, 2, 2) and c.padding == (1, 1, 1) for c in convs)
        kinds = [type(m) for m in net.voxel_encoder]
        assert kinds == [nn.Conv3d, nn.BatchNorm3d, nn.ReLU] * 3
        lin = lambda seq: [(m.in_features, m.out_features) for m in seq if isinstance(m, nn.Linear)]  # noqa: E731
        assert lin(net.voxel_mlp) == [(512, 256), (256, 128)]
        assert lin(net.proprio_mlp) == [(21, 128), (128, 64)]
        assert lin(net.fusion) == [(192, 256), (256, 128)]
        assert all(isinstance(m, nn.ELU) for seq in (net.voxel_mlp, net.proprio_mlp, net.fusion) for m in seq[1::2])
        assert sum(isinstance(m, nn.BatchNorm3d) for m in net.modules()) == 3  # only in the voxel encoder
        feat = net.voxel_encoder(torch.zeros(1, 3, 51, 55, 30))
        assert feat.shape == (1, 64, 7, 7, 4)
    assert model.actor.net.head.out_features == 6 and model.critic.net.head.out_features == 1
    actor_params = {id(p) for p in model.actor.parameters()}
    assert not actor_params & {id(p) for p in model.critic.parameters()}  # separate parameters
    assert model.actor.log_std.numel() == 1 and float(model.actor.log_std.detach().exp()) == 1.0
    mem, prop = torch.zeros(2, 3, 51, 55, 30), torch.zeros(2, 21)
    mem[:, 0] = 1
    assert model.actor(mem, prop).shape == (2, 6) and model.critic(mem, prop).shape == (2,)
    dist = model.actor.distribution(mem, prop)
    assert torch.allclose(dist.stddev, torch.ones(2, 6))


def _perturbed_actor(seed=3, cfg=NetworkConfig()):
    """A random actor whose BatchNorm statistics are not the identity (a stricter parity check)."""
    torch.manual_seed(seed)
    model = ActorCritic(cfg)
    for m in model.actor.modules():
        if isinstance(m, nn.BatchNorm3d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    return model


def test_export_parity_and_metadata(tmp_path):
    model = _perturbed_actor()
    path = export_actor(model.actor, tmp_path / "a.onnx", "test-1", "0" * 64)
    assert onnx_parity(model.actor, path, n=6, seed=11) <= PARITY_TOL
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["oralscan.grid_shape"] == "51,55,30" and meta["oralscan.memory_encoding"] == "tristate"
    assert meta["oralscan.policy_version"] == "test-1"
    g = onnx.load(str(path)).graph
    assert [i.name for i in g.input] == ["memory", "proprio"] and [o.name for o in g.output] == ["action"]
    assert all(n.op_type != "AdaptiveAvgPool3d" for n in g.node)


@pytest.mark.slow  # the torch.export-based exporter takes ~4 s
def test_dynamo_exporter_gives_the_same_model(tmp_path):
    model = _perturbed_actor(seed=4)
    path = export_actor(model.actor, tmp_path / "d.onnx", "test-dyn", "1" * 64, dynamo=True)
    assert onnx_parity(model.actor, path, n=2) <= PARITY_TOL


def test_random_policy_binary_variant(tmp_path):
    pol = OnnxPolicy(export_random_policy(tmp_path / "b.onnx", seed=1, binary=True))
    assert pol.memory_encoding == "binary"


def test_checkpoint_round_trip_through_the_command(tmp_path, capsys):
    model = _perturbed_actor(seed=5)
    model.actor.eval()
    training = {"lr": 3e-4, "envs": 32, "seed": 5}
    ckpt = save_checkpoint(tmp_path / "c.pt", model, training, "ppo-test")
    actor, raw = load_checkpoint(ckpt)
    assert raw["network_config"] == to_dict(model.cfg)
    assert main([str(ckpt), str(tmp_path / "c.onnx")]) == 0
    assert "wrote" in capsys.readouterr().out
    pol = OnnxPolicy(tmp_path / "c.onnx")
    assert pol.metadata["oralscan.training_config_hash"] == config_hash(training)
    assert pol.metadata["oralscan.policy_version"] == "ppo-test"
    assert onnx_parity(model.actor, tmp_path / "c.onnx") <= PARITY_TOL


def test_bad_checkpoints_are_refused(tmp_path, capsys):
    with pytest.raises(ExportError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ExportError, match="cannot be read"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ExportError, match="format"):
        load_checkpoint(tmp_path / "other.pt")
    model = ActorCritic()
    save_checkpoint(tmp_path / "bad.pt", model, {}, "v")
    ckpt = torch.load(tmp_path / "bad.pt", weights_only=True)
    ckpt["actor"].pop("log_std")
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(ExportError, match="do not fit"):
        load_checkpoint(tmp_path / "bad.pt")
    assert main([str(tmp_path / "junk.pt"), str(tmp_path / "x.onnx")]) == 2
    assert "oralscan-export" in capsys.readouterr().err


def test_config_hash_is_canonical():
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})
    assert len(config_hash({})) == 64
