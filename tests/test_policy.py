"""OnnxPolicy: runs an exported actor, refuses files that break the observation contract."""

import warnings

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from oralscan.drivers.config import ConfigError, from_dict
from oralscan.policy_models.export import export_random_policy
from oralscan.runtime.policy import OnnxPolicy, OnnxPolicyConfig, PolicyError, spec_metadata


@pytest.fixture(scope="module")
def random_onnx(tmp_path_factory):
    return export_random_policy(tmp_path_factory.mktemp("pol") / "random.onnx", seed=0)


def onehot(rng):
    s = rng.integers(0, 3, (51, 55, 30))
    return np.eye(3, dtype=np.float32)[s].transpose(3, 0, 1, 2).copy()


def full_metadata(**override):
    meta = dict(spec_metadata())
    meta.update({"oralscan.memory_encoding": "tristate", "oralscan.policy_version": "t",
                 "oralscan.training_config_hash": "a" * 64})
    meta.update(override)
    return {k: v for k, v in meta.items() if v is not None}


class Tiny(nn.Module):
    def __init__(self, n_out=6):
        super().__init__()
        self.lin = nn.Linear(21 + 3, n_out)

    def forward(self, memory, proprio):
        return self.lin(torch.cat([proprio, memory.mean(dim=(2, 3, 4))], dim=1))


def write_onnx(path, module, mem_shape, meta, prop_dim=21, names=("memory", "proprio"), out="action"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, (torch.zeros(mem_shape), torch.zeros(1, prop_dim)), str(path),
                          input_names=list(names), output_names=[out], opset_version=18, dynamo=False)
    model = onnx.load(str(path))
    for k, v in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.save(model, str(path))
    return path


def test_runs_the_exported_actor(random_onnx):
    pol = OnnxPolicy(random_onnx)
    rng = np.random.default_rng(0)
    mem, prop = onehot(rng), rng.normal(size=21).astype(np.float32)
    a = pol.act(mem, prop)
    assert a.shape == (6,) and a.dtype == np.float64 and np.all(np.isfinite(a))
    assert np.array_equal(a, pol.act(mem, prop))  # deterministic mean
    ref = ort.InferenceSession(str(random_onnx), providers=["CPUExecutionProvider"]).run(
        ["action"], {"memory": mem[None], "proprio": prop[None]})[0][0]
    assert np.allclose(a, ref, atol=1e-6)
    pol.reset()


def test_binary_policy_reads_only_the_occupied_channel(tmp_path):
    path = export_random_policy(tmp_path / "bin.onnx", seed=2, binary=True)
    pol = OnnxPolicy(path)
    rng = np.random.default_rng(1)
    mem, prop = onehot(rng), np.zeros(21, dtype=np.float32)
    ref = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        ["action"], {"memory": mem[None, 2:3], "proprio": prop[None]})[0][0]
    assert np.allclose(pol.act(mem, prop), ref, atol=1e-6)


def test_refuses_missing_and_corrupt_files(tmp_path, random_onnx):
    with pytest.raises(PolicyError, match="does not exist"):
        OnnxPolicy(tmp_path / "nope.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x01garbage" * 10)
    with pytest.raises(PolicyError, match="not a loadable ONNX model"):
        OnnxPolicy(tmp_path / "junk.onnx")
    data = random_onnx.read_bytes()
    (tmp_path / "cut.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyError, match="not a loadable ONNX model"):
        OnnxPolicy(tmp_path / "cut.onnx")


def test_refuses_other_shapes_names_and_outputs(tmp_path):
    with pytest.raises(PolicyError, match=r"input memory has shape \(1, 3, 20, 20, 20\)"):
        OnnxPolicy(write_onnx(tmp_path / "a.onnx", Tiny(), (1, 3, 20, 20, 20), full_metadata()))
    with pytest.raises(PolicyError, match="input proprio has shape"):
        OnnxPolicy(write_onnx(tmp_path / "b.onnx", _TinyProp(20), (1, 3, 51, 55, 30), full_metadata(),
                              prop_dim=20))
    with pytest.raises(PolicyError, match="output action has shape"):
        OnnxPolicy(write_onnx(tmp_path / "c.onnx", Tiny(n_out=7), (1, 3, 51, 55, 30), full_metadata()))
    with pytest.raises(PolicyError, match="inputs"):
        OnnxPolicy(write_onnx(tmp_path / "d.onnx", Tiny(), (1, 3, 51, 55, 30), full_metadata(),
                              names=("voxels", "proprio")))
    with pytest.raises(PolicyError, match=r"input memory has shape \(1, 3, 51, 55, 30\), expected \(1, 1"):
        OnnxPolicy(write_onnx(tmp_path / "e.onnx", Tiny(), (1, 3, 51, 55, 30),
                              full_metadata(**{"oralscan.memory_encoding": "binary"})))


class _TinyProp(nn.Module):
    def __init__(self, n):
        super().__init__()
        self.lin = nn.Linear(n + 3, 6)

    def forward(self, memory, proprio):
        return self.lin(torch.cat([proprio, memory.mean(dim=(2, 3, 4))], dim=1))


@pytest.mark.parametrize("override, match", [
    ({"oralscan.voxel_size": None}, "lacks metadata key.*oralscan.voxel_size"),
    ({"oralscan.training_config_hash": None, "oralscan.policy_version": None}, "lacks metadata"),
    ({"oralscan.voxel_size": "0.003"}, "oralscan.voxel_size = '0.003'"),
    ({"oralscan.channels": "free,unknown,occupied"}, "oralscan.channels"),
    ({"oralscan.action_scale": "0.02,0.01,0.01,0.04,0.04,0.04"}, "oralscan.action_scale"),
    ({"oralscan.proprio_layout": "q_rad:7,dq_rad_s:7,pos:3,quat_xyzw:4"}, "oralscan.proprio_layout"),
    ({"oralscan.memory_encoding": "rgb"}, "memory_encoding"),
    ({"oralscan.training_config_hash": "abc"}, "sha256"),
    ({"oralscan.policy_version": " "}, "policy_version is empty"),
    ({"oralscan.format_version": "2"}, "format_version"),
])
def test_refuses_missing_or_mismatched_metadata(tmp_path, override, match):
    path = write_onnx(tmp_path / "m.onnx", Tiny(), (1, 3, 51, 55, 30), full_metadata(**override))
    with pytest.raises(PolicyError, match=match):
        OnnxPolicy(path)


def test_act_rejects_bad_inputs(random_onnx):
    pol = OnnxPolicy(random_onnx)
    mem = np.zeros((3, 51, 55, 30), np.float32)
    with pytest.raises(PolicyError, match="memory"):
        pol.act(mem[:, :50], np.zeros(21, np.float32))
    with pytest.raises(PolicyError, match="memory"):
        pol.act(mem.astype(np.float64), np.zeros(21, np.float32))
    with pytest.raises(PolicyError, match="proprio"):
        pol.act(mem, np.zeros(20, np.float32))


def test_thread_config_is_validated():
    assert from_dict(OnnxPolicyConfig, {"intra_op_threads": 2}).intra_op_threads == 2
    with pytest.raises(ConfigError, match="intra_op_threads"):
        from_dict(OnnxPolicyConfig, {"intra_op_threads": 0})
