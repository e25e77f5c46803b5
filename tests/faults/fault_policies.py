"""Faulty policies for the fault suite: ONNX files built here, and Python policies.

ONNX files (run by the real ``oralscan-runtime --policy``) carry the runtime's full metadata
contract, so they load like a shipped policy and misbehave only when run:

* :func:`constant_action_onnx` — every action component is ``value`` (NaN, Inf, 1e6 …);
* :func:`runtime_error_onnx` — a ``Gather`` whose index is computed from the input at run time
  and lies outside the data, so every ``InferenceSession.run`` raises onnxruntime's own error.

Python policies (:class:`FaultyPolicy`, run by ``runtime_proc.py``) wrap the shipped ONNX policy
and, from decision ``after`` on, raise (``raise_runtime``: RuntimeError, ``raise_type``:
TypeError) or hang (``hang``: block for ``hang_s`` s, releasing the GIL).
"""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from oralscan.runtime.observation import OBS_SPEC
from oralscan.runtime.policy import Policy, spec_metadata

__all__ = ["constant_action_onnx", "runtime_error_onnx", "FaultyPolicy", "MODES"]

MODES = ("raise_runtime", "raise_type", "hang")


def _model(nodes: list, initializers: list, path: Path, version: str) -> Path:
    grid = OBS_SPEC.grid_shape
    inputs = [helper.make_tensor_value_info("memory", TensorProto.FLOAT, [1, len(OBS_SPEC.channels), *grid]),
              helper.make_tensor_value_info("proprio", TensorProto.FLOAT, [1, OBS_SPEC.proprio_dim])]
    output = helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, OBS_SPEC.action_dim])
    graph = helper.make_graph(nodes, f"fault_{version}", inputs, [output], initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    meta = {**spec_metadata(), "oralscan.memory_encoding": "tristate", "oralscan.policy_version": version,
            "oralscan.training_config_hash": hashlib.sha256(version.encode()).hexdigest()}
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _first_six() -> tuple[list, list]:
    """Nodes computing ``zero6`` = 0 · proprio[:, :6] + 0 · sum(memory): (1, 6), depends on both inputs."""
    inits = [helper.make_tensor("starts", TensorProto.INT64, [1], [0]),
             helper.make_tensor("ends", TensorProto.INT64, [1], [6]),
             helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
             helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])]
    nodes = [helper.make_node("Slice", ["proprio", "starts", "ends", "axes"], ["p6"]),
             helper.make_node("ReduceSum", ["memory"], ["msum"], keepdims=0),
             helper.make_node("Add", ["p6", "msum"], ["mixed"]),
             helper.make_node("Mul", ["mixed", "zero"], ["zero6"])]
    return nodes, inits


def constant_action_onnx(path: Path, value: float) -> Path:
    """An ONNX policy whose action is ``value`` in every component (NaN stays NaN). Returns path."""
    nodes, inits = _first_six()
    inits.append(helper.make_tensor("value", TensorProto.FLOAT, [], [float(value)]))
    nodes.append(helper.make_node("Add", ["zero6", "value"], ["action"]))
    return _model(nodes, inits, path, f"constant-{value}")


def runtime_error_onnx(path: Path) -> Path:
    """An ONNX policy that loads but raises inside onnxruntime on every run. Returns path."""
    nodes, inits = _first_six()
    inits += [helper.make_tensor("far", TensorProto.FLOAT, [], [1.0e6]),
              helper.make_tensor("flat", TensorProto.INT64, [1], [-1])]
    nodes += [helper.make_node("Add", ["zero6", "far"], ["idx_f"]),
              helper.make_node("Cast", ["idx_f"], ["idx"], to=TensorProto.INT64),
              helper.make_node("Reshape", ["proprio", "flat"], ["pflat"]),
              helper.make_node("Gather", ["pflat", "idx"], ["action"], axis=0)]
    return _model(nodes, inits, path, "runtime-error")


class FaultyPolicy(Policy):
    """``inner`` for the first ``after`` decisions of a scan, then the fault ``mode`` (see
    :data:`MODES`). ``hang`` blocks for ``hang_s`` seconds (or until :meth:`release`)."""

    def __init__(self, inner: Policy, mode: str, after: int = 3, hang_s: float = 30.0) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} must be one of {MODES}")
        self.inner, self.mode, self.after, self.hang_s = inner, mode, int(after), float(hang_s)
        self.calls = 0
        self._release = threading.Event()

    def reset(self) -> None:
        self.calls = 0
        self.inner.reset()

    def release(self) -> None:
        """End a hang now."""
        self._release.set()

    def act(self, memory: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.calls <= self.after:
            return self.inner.act(memory, proprio)
        if self.mode == "raise_runtime":
            raise RuntimeError(f"injected policy failure at decision {self.calls}")
        if self.mode == "raise_type":
            raise TypeError(f"injected policy bug at decision {self.calls}")
        self._release.wait(self.hang_s)
        return np.zeros(OBS_SPEC.action_dim)
