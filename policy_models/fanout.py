"""Ray fan-out for training and evaluation (never imported by the runtime service).

One place starts and stops Ray for ``oralscan-train`` (DAgger collection) and ``oralscan-eval``
(episode fan-out): :func:`ray_cluster` starts a local instance with one worker slot per core
(``address=None``) or joins an existing cluster (``address="auto"`` or ``"host:port"``), which is
how a user with more machines trains and evaluates. Workers are Ray actors that each own one
environment; the caller batches policy inference itself.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

__all__ = ["ray_cluster", "default_workers", "adopt_priority"]


def adopt_priority(nice: int) -> None:
    """Run this (worker) process at the driver's ``nice`` value: Ray starts its workers at nice 15,
    so on a busy host any other job would starve the fan-out it was asked to speed up. Raising
    the priority needs privilege; without it the worker keeps Ray's."""
    if os.getpriority(os.PRIO_PROCESS, 0) != nice:
        with contextlib.suppress(PermissionError):
            os.setpriority(os.PRIO_PROCESS, 0, nice)


def default_workers() -> int:
    """Worker actors by default: one per core of this machine."""
    return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def ray_cluster(address: str | None = None, num_cpus: int | None = None) -> Iterator["object"]:
    """Ray, initialised for the block and shut down after it (the ``ray`` module is yielded).

    Args:
        address: None = start a local instance on this machine; otherwise the address of an
            existing cluster to join (``"auto"``, ``"host:port"``, ``"ray://host:10001"``).
        num_cpus: CPU slots of a local instance (default: every core); ignored when joining.

    A Ray already initialised by the caller is used as it is and left running.
    """
    if num_cpus is not None and num_cpus < 1:
        raise ValueError(f"num_cpus must be >= 1, got {num_cpus}")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray
    if ray.is_initialized():
        yield ray
        return
    try:      # shut down also when init fails half way (processes started, connection refused)
        if address is None:
            ray.init(address="local", num_cpus=num_cpus or default_workers(), include_dashboard=False,
                     log_to_driver=False)   # "local": never a cluster named by RAY_ADDRESS or `ray start`
        else:
            ray.init(address=address, log_to_driver=False)
        yield ray
    finally:
        ray.shutdown()
