"""glibc malloc settings for the runtime service, and heap trimming for the twin.

Why: the runtime runs a dozen native threads (Zenoh's, onnxruntime's, the perception worker, the
control ticker) that allocate and free depth frames, point clouds, voxel grids and payloads of
varying sizes. With glibc's defaults each thread gets its own malloc arena (up to 8 per core)
and the mmap threshold rises to the size of every large block freed, so later blocks of that
size come out of the arenas instead of fresh mappings; what a thread frees there stays with its
arena, fragmented. The runtime's RSS grew by ~100–120 MB/h in a soak that way while the memory
Python held stayed flat (tracemalloc) and ``malloc_trim`` gave back little. Two arenas and a
fixed 128 KiB mmap threshold (every larger block is its own mapping, returned to the OS when
freed) stopped it (docs/safety.md "Soak").

Only the runtime calls :func:`bound_heap`. The twin does not: with the same settings its
process (MuJoCo at 1 kHz, the renderer, the evaluator) took 70–105 % of a core against 57–77 %
without them, and the scanner touched a tooth in each of three 7-minute soaks (in none of the
soaks without them); its own growth is handled by a periodic :func:`trim_heap`.

A variable the user set in the environment (``MALLOC_ARENA_MAX``, ``MALLOC_MMAP_THRESHOLD_``,
glibc's own tunables) wins: :func:`bound_heap` leaves that setting alone. On a C library without
``mallopt`` (not glibc) both functions do nothing and return False.
"""

from __future__ import annotations

import ctypes
import os

__all__ = ["ARENA_MAX", "MMAP_THRESHOLD", "bound_heap", "trim_heap"]

ARENA_MAX = 2
"""malloc arenas the whole process may use (glibc's default: 8 per core)."""
MMAP_THRESHOLD = 128 * 1024
"""bytes: blocks at least this large are mmapped and unmapped on free (fixed: no dynamic rise)."""

_M_MMAP_THRESHOLD = -3   # <malloc.h> mallopt parameters
_M_ARENA_MAX = -8
_ENV = {_M_ARENA_MAX: "MALLOC_ARENA_MAX", _M_MMAP_THRESHOLD: "MALLOC_MMAP_THRESHOLD_"}


def _libc():
    return ctypes.CDLL(None)


def bound_heap(environ: dict[str, str] | None = None) -> bool:
    """Cap the malloc arenas at :data:`ARENA_MAX` and fix the mmap threshold at
    :data:`MMAP_THRESHOLD`; call it first thing in ``main``, before the process starts threads.

    Args:
        environ: the environment whose ``MALLOC_*`` variables take precedence (default
            ``os.environ``).

    Returns:
        True when both settings are in force (set here or by the environment), False where the
        C library has no ``mallopt`` or refused a value.
    """
    env = os.environ if environ is None else environ
    mallopt = getattr(_libc(), "mallopt", None)
    if mallopt is None:
        return False
    ok = True
    for param, value in ((_M_ARENA_MAX, ARENA_MAX), (_M_MMAP_THRESHOLD, MMAP_THRESHOLD)):
        if _ENV[param] not in env:
            ok = mallopt(param, value) == 1 and ok
    return ok


def trim_heap() -> bool:
    """Return the free memory at the top and inside glibc's malloc arenas to the OS
    (``malloc_trim(0)``); False where the C library has no ``malloc_trim`` (not glibc)."""
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return False
    trim(0)
    return True
