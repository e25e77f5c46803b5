"""The policy interface and the ONNX runner.

A :class:`Policy` maps the memory tensor (3, 51, 55, 30) float32 (unknown, free, occupied) and
the proprioception (21,) float32 (:mod:`oralscan.runtime.observation`) to an *unscaled* 6-D
action (translation xyz, rotation vector xyz, TCP frame); the session multiplies by the action
scales. Learned and scripted policies implement the same interface.

:class:`OnnxPolicy` loads a file written by ``oralscan.policy_models.export`` and refuses,
with a :class:`PolicyError` naming the problem, a missing or corrupt file, inputs or outputs of
another name, type or shape, and metadata that is missing or disagrees with the runtime's
:data:`~oralscan.runtime.observation.OBS_SPEC`. The metadata (ONNX ``metadata_props``, all
strings) is defined here, by the runtime that consumes it (:func:`spec_metadata`):

=================================  =========================================================
key                                value
=================================  =========================================================
oralscan.format_version            "1"
oralscan.grid_shape                "51,55,30" (world x, y, z)
oralscan.voxel_size                "0.002" (m)
oralscan.channels                  "unknown,free,occupied"
oralscan.proprio_layout            "q_rad:7,dq_rad_s:7,tcp_pos_rel_centre_world_m:3,tcp_quat_wxyz_world:4"
oralscan.action_scale              "0.01,0.01,0.01,0.04,0.04,0.04" (m, m, m, rad, rad, rad)
oralscan.action_frame              "tcp"
oralscan.memory_encoding           "tristate" (input (1, 3, …)) or "binary" (input (1, 1, …):
                                   the occupied channel only, the paper's ablation)
oralscan.policy_version            free text, not empty
oralscan.training_config_hash      sha256 hex of the training configuration
=================================  =========================================================
"""

from __future__ import annotations

import abc
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oralscan.drivers.config import param
from oralscan.runtime.memory import OCCUPIED
from oralscan.runtime.observation import OBS_SPEC, ObservationSpec

__all__ = ["PolicyError", "Policy", "OnnxPolicyConfig", "OnnxPolicy", "spec_metadata",
           "META_FORMAT_VERSION", "REQUIRED_METADATA"]

META_FORMAT_VERSION = "1"
REQUIRED_METADATA = (
    "oralscan.format_version", "oralscan.grid_shape", "oralscan.voxel_size", "oralscan.channels",
    "oralscan.proprio_layout", "oralscan.action_scale", "oralscan.action_frame",
    "oralscan.memory_encoding", "oralscan.policy_version", "oralscan.training_config_hash",
)
ENCODINGS = {"tristate": None, "binary": OCCUPIED}
"""Memory encodings: None = all channels, an int = only that channel (the occupied one)."""


class PolicyError(RuntimeError):
    """A policy cannot be loaded or run (bad file, contract mismatch, bad input shape)."""


class Policy(abc.ABC):
    """Chooses the next relative scanner motion."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget any per-episode state (called at the start of every scan)."""

    @abc.abstractmethod
    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """The unscaled action.

        Args:
            memory: (3, 51, 55, 30) float32 one-hot (unknown, free, occupied).
            proprio: (21,) float32, layout in :mod:`oralscan.runtime.observation`.

        Returns:
            (6,) float64: translation (3) then rotation vector (3), TCP frame, unscaled.
        """


def _csv(values) -> str:
    return ",".join(repr(float(v)) if isinstance(v, float) else str(v) for v in values)


def spec_metadata(spec: ObservationSpec = OBS_SPEC) -> dict[str, str]:
    """The metadata values an ONNX policy must declare for ``spec`` (all but the encoding,
    the version and the training hash, which describe the model itself)."""
    return {
        "oralscan.format_version": META_FORMAT_VERSION,
        "oralscan.grid_shape": _csv(spec.grid_shape),
        "oralscan.voxel_size": repr(float(spec.voxel_size)),
        "oralscan.channels": _csv(spec.channels),
        "oralscan.proprio_layout": ",".join(f"{name}:{n}" for name, n in spec.proprio_layout),
        "oralscan.action_scale": _csv(spec.action_scale),
        "oralscan.action_frame": spec.action_frame,
    }


def _same_numbers(a: str, b: str) -> bool:
    try:
        x = np.array([float(v) for v in a.split(",")])
        y = np.array([float(v) for v in b.split(",")])
    except ValueError:
        return False
    return x.shape == y.shape and bool(np.allclose(x, y, rtol=1e-9, atol=0.0))


@dataclass(frozen=True)
class OnnxPolicyConfig:
    """onnxruntime settings for the policy."""

    intra_op_threads: int = param(1, lo=1, hi=64, doc="threads per operator (1 leaves cores to the control loop)")
    inter_op_threads: int = param(1, lo=1, hi=64, doc="threads across operators")


class OnnxPolicy(Policy):
    """A policy exported to ONNX, run with onnxruntime on the CPU.

    Args:
        path: the .onnx file.
        cfg: thread counts.
        spec: the observation contract to check the file against.
    """

    def __init__(self, path: str | Path, cfg: OnnxPolicyConfig = OnnxPolicyConfig(),
                 spec: ObservationSpec = OBS_SPEC) -> None:
        import onnxruntime as ort
        from onnxruntime.capi import onnxruntime_pybind11_state as ort_errors

        self.path = Path(path)
        self.spec = spec
        if not self.path.is_file():
            raise PolicyError(f"policy file {self.path} does not exist")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = cfg.intra_op_threads
        opts.inter_op_num_threads = cfg.inter_op_threads
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self._session = ort.InferenceSession(str(self.path), sess_options=opts,
                                                 providers=["CPUExecutionProvider"])
        except (ort_errors.Fail, ort_errors.InvalidArgument, ort_errors.InvalidProtobuf,
                ort_errors.InvalidGraph, ort_errors.NoSuchFile, ort_errors.RuntimeException,
                ort_errors.NotImplemented) as exc:
            raise PolicyError(f"policy file {self.path} is not a loadable ONNX model: {exc}") from exc
        self.metadata = dict(self._session.get_modelmeta().custom_metadata_map)
        self._channel = self._check_metadata()
        n_ch = len(spec.channels) if self._channel is None else 1
        self._check_io("input", self._session.get_inputs(),
                       {"memory": (1, n_ch, *spec.grid_shape), "proprio": (1, spec.proprio_dim)})
        self._check_io("output", self._session.get_outputs(), {"action": (1, spec.action_dim)})

    def _check_metadata(self) -> int | None:
        missing = [k for k in REQUIRED_METADATA if k not in self.metadata]
        if missing:
            raise PolicyError(f"policy file {self.path} lacks metadata key(s) {', '.join(missing)}")
        numeric = {"oralscan.grid_shape", "oralscan.voxel_size", "oralscan.action_scale"}
        for key, want in spec_metadata(self.spec).items():
            got = self.metadata[key]
            ok = _same_numbers(got, want) if key in numeric else got == want
            if not ok:
                raise PolicyError(f"policy file {self.path}: metadata {key} = {got!r}, the runtime expects {want!r}")
        enc = self.metadata["oralscan.memory_encoding"]
        if enc not in ENCODINGS:
            raise PolicyError(f"policy file {self.path}: metadata oralscan.memory_encoding = {enc!r}, "
                              f"expected one of {sorted(ENCODINGS)}")
        if not self.metadata["oralscan.policy_version"].strip():
            raise PolicyError(f"policy file {self.path}: metadata oralscan.policy_version is empty")
        if not re.fullmatch(r"[0-9a-f]{64}", self.metadata["oralscan.training_config_hash"]):
            raise PolicyError(f"policy file {self.path}: metadata oralscan.training_config_hash = "
                              f"{self.metadata['oralscan.training_config_hash']!r} is not a sha256 hex digest")
        return ENCODINGS[enc]

    def _check_io(self, kind: str, args, want: dict[str, tuple[int, ...]]) -> None:
        got = {a.name: a for a in args}
        if set(got) != set(want):
            raise PolicyError(f"policy file {self.path}: {kind}s {sorted(got)}, expected {sorted(want)}")
        for name, shape in want.items():
            a = got[name]
            if a.type != "tensor(float)":
                raise PolicyError(f"policy file {self.path}: {kind} {name} has type {a.type}, expected tensor(float)")
            if tuple(a.shape) != shape:
                raise PolicyError(f"policy file {self.path}: {kind} {name} has shape {tuple(a.shape)}, "
                                  f"expected {shape}")

    @property
    def memory_encoding(self) -> str:
        """'tristate' or 'binary' (from the file's metadata)."""
        return self.metadata["oralscan.memory_encoding"]

    def reset(self) -> None:
        """Nothing to forget: the exported actor is feed-forward."""

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """Run the model once (batch 1). See :meth:`Policy.act`. Raises PolicyError on bad shapes."""
        memory = np.asarray(memory)
        proprio = np.asarray(proprio)
        if memory.shape != self.spec.memory_shape or memory.dtype != np.float32:
            raise PolicyError(f"memory must be float32 {self.spec.memory_shape}, got {memory.dtype} {memory.shape}")
        if proprio.shape != (self.spec.proprio_dim,) or proprio.dtype != np.float32:
            raise PolicyError(f"proprio must be float32 ({self.spec.proprio_dim},), "
                              f"got {proprio.dtype} {proprio.shape}")
        m = memory[None] if self._channel is None else memory[None, self._channel:self._channel + 1]
        out = self._session.run(["action"], {"memory": m, "proprio": proprio[None]})[0]
        return np.asarray(out[0], dtype=np.float64)
