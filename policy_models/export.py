"""Export the actor's deterministic mean to ONNX, with the metadata the runtime checks.

Checkpoint format (``torch.save`` of a dict, written by :func:`save_checkpoint`)::

    {
        "format": "oralscan-actor-critic/1",
        "network_config": {...},        # NetworkConfig as a plain dict (to_dict)
        "actor": actor.state_dict(),
        "critic": critic.state_dict(),  # optional, not exported
        "training_config": {...},       # JSON-serialisable; hashed into the ONNX metadata
        "version": "…",                 # free text, e.g. "ppo-2025-01-03-step120000"
    }

The ONNX file has inputs ``memory`` (1, C, 51, 55, 30) and ``proprio`` (1, 21) float32 and the
output ``action`` (1, 6) float32, unscaled; its metadata is listed in
:mod:`oralscan.runtime.policy`. The graph computes the actor's mean exactly, rewritten for speed
(BatchNorm folded, 3-D convolutions as depth-sliced 2-D ones: :class:`_InferenceActor`). Every
export is checked against torch on random inputs (max abs difference ≤ 1e-5, else
:class:`ExportError`).

Command: ``oralscan-export CHECKPOINT OUT.onnx`` (:func:`main`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import nn

from oralscan.drivers.config import ConfigError, from_dict, to_dict
from oralscan.policy_models.network import Actor, ActorCritic, NetworkConfig
from oralscan.runtime.observation import OBS_SPEC
from oralscan.runtime.policy import OnnxPolicy, spec_metadata
from oralscan.drivers.cli_common import finish_parser

__all__ = ["CHECKPOINT_FORMAT", "PARITY_TOL", "ExportError", "config_hash", "save_checkpoint",
           "load_checkpoint", "export_actor", "export_checkpoint", "export_random_policy",
           "onnx_parity", "main"]

CHECKPOINT_FORMAT = "oralscan-actor-critic/1"
PARITY_TOL = 1e-5
OPSET = 18


class ExportError(RuntimeError):
    """A checkpoint cannot be exported, or the export disagrees with torch."""


def config_hash(training_config: dict[str, Any]) -> str:
    """sha256 hex of the canonical JSON of ``training_config`` (sorted keys, no spaces)."""
    text = json.dumps(training_config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def save_checkpoint(path: str | Path, model: ActorCritic, training_config: dict[str, Any], version: str) -> Path:
    """Write a checkpoint in the format above."""
    path = Path(path)
    torch.save({"format": CHECKPOINT_FORMAT, "network_config": to_dict(model.cfg),
                "actor": model.actor.state_dict(), "critic": model.critic.state_dict(),
                "training_config": training_config, "version": version}, path)
    return path


def load_checkpoint(path: str | Path) -> tuple[Actor, dict[str, Any]]:
    """The actor (eval mode) and the raw checkpoint dict. Raises ExportError for a bad file."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        raise ExportError(f"checkpoint {path} cannot be read: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ExportError(f"checkpoint {path} has format {got!r}, expected {CHECKPOINT_FORMAT!r}")
    for key in ("network_config", "actor", "training_config", "version"):
        if key not in ckpt:
            raise ExportError(f"checkpoint {path} lacks the key {key!r}")
    try:
        cfg = from_dict(NetworkConfig, ckpt["network_config"], prefix="network_config")
    except ConfigError as exc:
        raise ExportError(f"checkpoint {path}: {exc}") from exc
    actor = Actor(cfg)
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise ExportError(f"checkpoint {path}: actor weights do not fit the network: {exc}") from exc
    return actor.eval(), ckpt


def _random_inputs(cfg: NetworkConfig, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """n random one-hot memories (or binary grids) and proprioception vectors, batch 1."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        if cfg.in_channels == 1:
            mem = (rng.random((1, 1, *cfg.grid_shape)) < 0.3).astype(np.float32)
        else:
            states = rng.integers(0, cfg.in_channels, cfg.grid_shape)
            mem = np.eye(cfg.in_channels, dtype=np.float32)[states].transpose(3, 0, 1, 2)[None].copy()
        out.append((mem, rng.normal(size=(1, cfg.proprio_dim)).astype(np.float32)))
    return out


def onnx_parity(actor: Actor, path: str | Path, n: int = 4, seed: int = 0) -> float:
    """Max abs difference between torch and onnxruntime actions on ``n`` random inputs."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    with torch.no_grad():
        for mem, prop in _random_inputs(actor.cfg, n, seed):
            ref = actor(torch.from_numpy(mem), torch.from_numpy(prop)).numpy()
            got = sess.run(["action"], {"memory": mem, "proprio": prop})[0]
            worst = max(worst, float(np.max(np.abs(ref - got))))
    return worst


class _InferenceActor(nn.Module):
    """The actor's mean as exported: the same function, laid out for a fast CPU runtime.

    Two exact rewrites, both checked by the parity test:

    - BatchNorm (eval statistics) is folded into the preceding convolution;
    - each Conv3d (kernel 3, stride 2, padding 1) runs as a Conv2d over "depth slices": the
      grid's first axis (world x) becomes the batch, and output slice j sees input slices
      2j−1, 2j, 2j+1 stacked on the channel axis, with the kernel re-laid out as
      ``W2[o, k·C + c] = W3[o, c, k]``. Between layers the tensor stays (D, C, H, W), so no
      transposes are needed. onnxruntime's 2-D convolution kernels are ≈ 1.8× faster than its
      3-D path on this network (one thread).
    """

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        net = actor.net
        layers = list(net.voxel_encoder)
        self.convs = nn.ModuleList()
        for conv, bn in zip(layers[0::3], layers[1::3]):
            if conv.kernel_size != (3, 3, 3) or conv.stride != (2, 2, 2) or conv.padding != (1, 1, 1):
                raise ExportError(f"cannot rewrite {conv}: only kernel 3, stride 2, padding 1")
            scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
            w = conv.weight.detach() * scale[:, None, None, None, None]
            b = (conv.bias.detach() - bn.running_mean) * scale + bn.bias.detach()
            c_out, c_in = w.shape[:2]
            conv2d = nn.Conv2d(3 * c_in, c_out, kernel_size=3, stride=2, padding=1)
            conv2d.weight.data = w.permute(0, 2, 1, 3, 4).reshape(c_out, 3 * c_in, 3, 3).contiguous()
            conv2d.bias.data = b.contiguous()
            self.convs.append(conv2d)
        self.pool, self.voxel_mlp, self.proprio_mlp = net.pool, net.voxel_mlp, net.proprio_mlp
        self.fusion, self.head = net.fusion, net.head

    def forward(self, memory: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """memory (1, C, 51, 55, 30), proprio (1, 21) → action mean (1, 6)."""
        x = memory[0].permute(1, 0, 2, 3)  # (D, C, H, W)
        for conv in self.convs:
            d_out = (int(x.shape[0]) - 1) // 2 + 1
            xp = nn.functional.pad(x, (0, 0, 0, 0, 0, 0, 1, 1))
            x = torch.relu(conv(torch.cat([xp[k:k + 2 * d_out - 1:2] for k in range(3)], dim=1)))
        v = self.pool(x.permute(1, 0, 2, 3).unsqueeze(0)).flatten(1)
        z = torch.cat([self.voxel_mlp(v), self.proprio_mlp(proprio)], dim=1)
        return self.head(self.fusion(z))


def export_actor(actor: Actor, path: str | Path, version: str, training_config_hash: str,
                 dynamo: bool = False) -> Path:
    """Export ``actor``'s mean to ``path`` with metadata, check parity and the runtime contract.

    Args:
        dynamo: use torch's ``torch.export``-based exporter (≈ 4 s) instead of the TorchScript
            tracer (≈ 0.3 s, deprecated upstream but supported by the pinned torch 2.13). Both
            give the same graph ops here (Conv, Relu, Slice, ReduceMean, Gemm, Elu, …).

    Returns:
        the path. Raises ExportError if the parity check fails or OnnxPolicy refuses the file.
    """
    path = Path(path)
    cfg = actor.cfg
    if tuple(cfg.grid_shape) != OBS_SPEC.grid_shape or cfg.proprio_dim != OBS_SPEC.proprio_dim \
            or cfg.action_dim != OBS_SPEC.action_dim or cfg.in_channels not in (1, len(OBS_SPEC.channels)):
        raise ExportError(f"network {to_dict(cfg)} does not match the observation spec {OBS_SPEC}")
    actor = actor.eval()
    mem, prop = _random_inputs(cfg, 1, seed=0)[0]
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        # The tracer warns that the pooling bins are fixed at trace time: they are, by design
        # (the grid is fixed), and the legacy exporter announces its own deprecation.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", message="Constant folding", category=UserWarning)
        torch.onnx.export(_InferenceActor(actor).eval(), (torch.from_numpy(mem), torch.from_numpy(prop)), str(path),
                          input_names=["memory", "proprio"], output_names=["action"],
                          opset_version=OPSET, dynamo=dynamo, external_data=False,
                          **({"verbose": False} if dynamo else {}))
    model = onnx.load(str(path))
    meta = dict(spec_metadata(OBS_SPEC))
    meta["oralscan.memory_encoding"] = "binary" if cfg.in_channels == 1 else "tristate"
    meta["oralscan.policy_version"] = version
    meta["oralscan.training_config_hash"] = training_config_hash
    del model.metadata_props[:]
    for k, v in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    err = onnx_parity(actor, path)
    if err > PARITY_TOL:
        raise ExportError(f"{path}: ONNX differs from torch by {err:.3g} > {PARITY_TOL}")
    OnnxPolicy(path)  # the runtime accepts it (raises PolicyError otherwise)
    return path


def export_checkpoint(checkpoint: str | Path, out: str | Path) -> Path:
    """Export a checkpoint file (format above) to ONNX."""
    actor, ckpt = load_checkpoint(checkpoint)
    return export_actor(actor, out, str(ckpt["version"]), config_hash(ckpt["training_config"]))


def export_random_policy(path: str | Path, seed: int = 0, binary: bool = False) -> Path:
    """A randomly initialised actor (torch seed ``seed``) exported to ``path``.

    The runtime's default policy until a trained one ships, and the tests' policy. ``binary``
    exports the binary-occupancy ablation (1 input channel).
    """
    torch.manual_seed(seed)
    cfg = NetworkConfig(in_channels=1 if binary else 3)
    training = {"kind": "random-init", "seed": seed, "network": to_dict(cfg)}
    return export_actor(Actor(cfg), path, f"random-init-seed{seed}", config_hash(training))


def main(argv: list[str] | None = None) -> int:
    """``oralscan-export CHECKPOINT OUT.onnx``: export a training checkpoint for the runtime."""
    parser = argparse.ArgumentParser(prog="oralscan-export", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path, help="torch checkpoint (format: see oralscan.policy_models.export)")
    parser.add_argument("out", type=Path, help="ONNX file to write")
    args = finish_parser(parser).parse_args(argv)
    try:
        path = export_checkpoint(args.checkpoint, args.out)
    except ExportError as exc:
        print(f"oralscan-export: {exc}", file=sys.stderr)
        return 2
    meta = OnnxPolicy(path).metadata
    print(f"wrote {path} (version {meta['oralscan.policy_version']}, "
          f"training config {meta['oralscan.training_config_hash'][:12]}…)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
