"""The long-lived processes' malloc settings (drivers/allocator.py): arenas are really capped.

Each case runs in a fresh interpreter (the settings are process-wide): eight threads malloc at
once, then glibc's own ``malloc_info`` report says how many arenas (``<heap nr=...>``) exist.
"""

from __future__ import annotations

import ctypes
import os
import re
import subprocess
import sys

import pytest

from oralscan.drivers import allocator

pytestmark = pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "malloc_info"), reason="needs glibc")

_PROBE = r"""
import ctypes, sys, tempfile, threading
from oralscan.drivers.allocator import bound_heap
if sys.argv[1] == "bound":
    assert bound_heap()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.fopen.restype = ctypes.c_void_p
barrier = threading.Barrier(8)
def work():
    barrier.wait()
    blocks = [libc.malloc(4096) for _ in range(64)]
    barrier.wait()
    for b in blocks:
        libc.free(ctypes.c_void_p(b))
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads: t.start()
for t in threads: t.join()
with tempfile.NamedTemporaryFile("r", suffix=".xml") as f:
    fp = libc.fopen(f.name.encode(), b"w")
    libc.malloc_info(0, ctypes.c_void_p(fp))
    libc.fclose(ctypes.c_void_p(fp))
    print(f.read())
"""


def _arenas(mode: str, env: dict[str, str] | None = None) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True,
                         timeout=120, env=env)
    return len(re.findall(r"<heap nr=", out.stdout))


def test_bound_heap_caps_the_arenas_that_busy_threads_get():
    assert _arenas("bound") <= allocator.ARENA_MAX
    assert _arenas("default") > allocator.ARENA_MAX     # the probe does create arenas without the cap


_THREADS = r"""
import sys, threading
import numpy as np
from oralscan.drivers.allocator import bound_heap
if sys.argv[1] == "bound":
    assert bound_heap()
def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmRSS")) / 1024
rng = np.random.default_rng(0)
sizes = rng.integers(1000, 400_000, size=(100, 30))
keep = []
def scan(row):      # what a short-lived worker thread does: big temporaries, one small survivor
    blocks = [np.ones(int(n)) for n in row]
    keep.append(np.zeros(100))
    del blocks
r0 = rss_mb()
for row in sizes:
    t = threading.Thread(target=scan, args=(row,))
    t.start()
    t.join()
print(rss_mb() - r0)
"""


def _growth_mb(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", _THREADS, mode], capture_output=True, text=True, check=True,
                         timeout=300)
    return float(out.stdout.strip())


def test_bound_heap_stops_the_growth_of_short_lived_threads():
    """The runtime's soak growth in small: 100 threads, one after another, each allocating 30
    blocks of 8 kB-3 MB and keeping one small array. With glibc's defaults the blocks come out of
    arena memory (the mmap threshold has risen to the largest block freed, and threads spread over
    up to 8 arenas per core) that the small survivors keep from being returned: +38 to +59 MB in
    three runs on the 2-core machine, but it depends on which arena each thread happens to get
    (+1.2 MB in one CI run), so only the bounded case is asserted. Bounded: +0.6 to +7.6 MB."""
    assert _growth_mb("bound") < 20.0


def test_an_arena_cap_set_in_the_environment_wins():
    env = dict(os.environ, MALLOC_ARENA_MAX="4")
    assert allocator.ARENA_MAX < _arenas("bound", env) <= 4


def test_the_runtime_bounds_its_heap_before_anything_else():
    """The runtime's entry point calls bound_heap before it parses its arguments (before threads);
    the twin's does not (module docstring of drivers/allocator.py)."""
    import inspect

    from oralscan.runtime import cli
    from oralscan.sim_twin import node
    source = inspect.getsource(cli.main)
    assert 0 < source.find("bound_heap()") < source.find("parse_args(")
    assert "bound_heap" not in inspect.getsource(node.main)
