"""Tri-state memory against an exact Amanatides–Woo voxel traversal on raycast scenes.

The reference lives here, in the tests: a scalar Amanatides–Woo walk (clear, one ray at a time)
and the same algorithm stepped in lockstep over all rays with numpy (fast enough for full
120 × 144 frames); both are checked against each other and against dense sampling.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from oralscan.drivers.config import ConfigError
from oralscan.runtime.memory import FREE, OCCUPIED, UNKNOWN, MemoryConfig, TriStateMemory
from oralscan.runtime.observation import DepthError
from oralscan.runtime.workspace import WorkspaceConfig

H, W = 120, 144
K = np.array([[104.0, 0.0, 71.5], [0.0, 104.0, 59.5], [0.0, 0.0, 1.0]])
WS = WorkspaceConfig(centre=(0.01, -0.02, 0.005))


# --------------------------------------------------------------------------- reference traversal
def _clip_to_box(a: np.ndarray, b: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip segments a→b (m, 3) in voxel units to the box [0, n]. Returns (t0, t1, ok)."""
    d = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = np.where(d != 0, (0.0 - a) / d, -np.inf)
        tb = np.where(d != 0, (n - a) / d, np.inf)
    lo = np.where(d != 0, np.minimum(ta, tb), np.where((a >= 0) & (a <= n), -np.inf, np.inf))
    hi = np.where(d != 0, np.maximum(ta, tb), np.where((a >= 0) & (a <= n), np.inf, -np.inf))
    t0 = np.maximum(lo.max(axis=1), 0.0)
    t1 = np.minimum(hi.min(axis=1), 1.0)
    return t0, t1, t0 <= t1


def aw_ray(a: np.ndarray, b: np.ndarray, shape: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    """Scalar Amanatides–Woo: voxels (voxel units, unit voxels from 0) crossed by segment a→b."""
    n = np.asarray(shape, dtype=np.float64)
    t0, t1, ok = _clip_to_box(a[None], b[None], n)
    if not ok[0]:
        return []
    d = b - a
    s, e = a + t0[0] * d, a + t1[0] * d
    cur = np.clip(np.floor(s), 0, n - 1).astype(int)
    end = np.clip(np.floor(e), 0, n - 1).astype(int)
    step = np.sign(d).astype(int)
    t_max = np.full(3, np.inf)
    t_delta = np.full(3, np.inf)
    for i in range(3):
        if d[i] != 0:
            nxt = cur[i] + (1 if d[i] > 0 else 0)
            t_max[i] = (nxt - a[i]) / d[i]
            t_delta[i] = abs(1.0 / d[i])
    out = [tuple(cur)]
    while not np.array_equal(cur, end):
        i = int(np.argmin(t_max))
        if t_max[i] > t1[0]:
            break
        cur[i] += step[i]
        if cur[i] < 0 or cur[i] >= shape[i]:
            break
        t_max[i] += t_delta[i]
        out.append(tuple(cur))
    return out


def aw_rays(a: np.ndarray, b: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """The same traversal for many segments at once. Returns flat indices of crossed voxels."""
    n = np.asarray(shape, dtype=np.float64)
    t0, t1, ok = _clip_to_box(a, b, n)
    a, b, t1 = a[ok], b[ok], t1[ok]
    t0 = t0[ok]
    d = b - a
    s, e = a + t0[:, None] * d, a + t1[:, None] * d
    cur = np.clip(np.floor(s), 0, n - 1).astype(np.int64)
    end = np.clip(np.floor(e), 0, n - 1).astype(np.int64)
    step = np.sign(d).astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        nxt = cur + (d > 0)
        t_max = np.where(d != 0, (nxt - a) / d, np.inf)
        t_delta = np.where(d != 0, np.abs(1.0 / d), np.inf)
    shp = np.asarray(shape)
    marked = [np.ravel_multi_index(cur.T, shape)]
    active = np.flatnonzero(np.any(cur != end, axis=1))
    while active.size:
        tm = t_max[active]
        i = np.argmin(tm, axis=1)
        r = np.arange(active.size)
        go = tm[r, i] <= t1[active]
        active, i, r = active[go], i[go], r[go]
        cur[active, i] += step[active, i]
        inside = (cur[active, i] >= 0) & (cur[active, i] < shp[i])
        active, i = active[inside], i[inside]
        t_max[active, i] += t_delta[active, i]
        marked.append(np.ravel_multi_index(cur[active].T, shape))
        active = active[np.any(cur[active] != end[active], axis=1)]
    return np.unique(np.concatenate(marked))


class ReferenceMemory:
    """Tri-state memory by definition: occupied = holds a point; free = crossed by a ray (A–W)."""

    def __init__(self, ws: WorkspaceConfig) -> None:
        self.ws = ws
        self.shape = tuple(ws.grid_shape)
        self.occ = np.zeros(self.shape, dtype=bool)
        self.ray = np.zeros(self.shape, dtype=bool)

    def update(self, depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> None:
        v, u = np.nonzero((depth >= 0.001) & (depth <= 0.022))
        d = depth[v, u].astype(np.float64)
        pc = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], axis=1)
        pw = pc @ T[:3, :3].T + T[:3, 3]
        g = (pw - self.ws.grid_origin) / self.ws.voxel_size
        o = (T[:3, 3] - self.ws.grid_origin) / self.ws.voxel_size
        ijk = np.floor(g).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        self.occ[tuple(ijk[inside].T)] = True
        if len(g):
            self.ray.reshape(-1)[aw_rays(np.repeat(o[None], len(g), axis=0), g, self.shape)] = True

    def states(self) -> np.ndarray:
        s = np.full(self.shape, UNKNOWN, dtype=np.uint8)
        s[self.ray] = FREE
        s[self.occ] = OCCUPIED
        return s


# --------------------------------------------------------------------------- scenes
def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(4, 4) T_world_camera with +z from eye to target."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def make_scene(rng: np.random.Generator, centre: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """A 'gum' slab with 'teeth' (spheres and boxes) on it, a few cm across."""
    scene = o3d.t.geometry.RaycastingScene()
    slab = o3d.geometry.TriangleMesh.create_box(0.08, 0.08, 0.004)
    slab.translate(centre - np.array([0.04, 0.04, 0.008]))
    meshes = [slab]
    for _ in range(10):
        if rng.random() < 0.5:
            m = o3d.geometry.TriangleMesh.create_sphere(radius=rng.uniform(0.002, 0.006), resolution=12)
        else:
            m = o3d.geometry.TriangleMesh.create_box(*rng.uniform(0.002, 0.008, 3))
        m.translate(centre + rng.uniform(-0.02, 0.02, 3) * [1, 1, 0.15])
        meshes.append(m)
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene


def render(scene: o3d.t.geometry.RaycastingScene, T: np.ndarray) -> np.ndarray:
    """(H, W) float32 z-depth (ray directions have z = 1 in the camera, so t_hit is z-depth)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    rays = np.hstack([np.repeat(T[:3, 3][None], len(d), 0), d @ T[:3, :3].T]).astype(np.float32)
    z = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float32)
    z[~np.isfinite(z) | (z < 0.001) | (z > 0.022)] = np.nan
    return z.reshape(H, W)


def random_views(rng: np.random.Generator, centre: np.ndarray, n: int) -> list[np.ndarray]:
    views = []
    for _ in range(n):
        target = centre + rng.uniform(-0.012, 0.012, 3) * [1, 1, 0.2]
        direction = rng.normal(size=3) * [0.4, 0.4, 0.0] + [0.0, 0.0, 1.0]
        eye = target + direction / np.linalg.norm(direction) * rng.uniform(0.008, 0.016)
        views.append(look_at(eye, target, rng.normal(size=3)))
    return views


# --------------------------------------------------------------------------- tests
def test_vectorised_traversal_equals_scalar_and_covers_dense_samples():
    rng = np.random.default_rng(1)
    shape = (12, 9, 7)
    a = rng.uniform(-2, 14, (300, 3))
    b = rng.uniform(-2, 14, (300, 3))
    for i in range(300):
        scalar = aw_ray(a[i], b[i], shape)
        vec = aw_rays(a[i:i + 1], b[i:i + 1], shape)
        assert sorted(np.ravel_multi_index(np.array(scalar).T, shape)) == list(vec) if scalar else vec.size == 0
        # Dense samples along the segment (away from voxel faces) lie only in traversed voxels,
        # and every traversed voxel holds one.
        t = np.linspace(0, 1, 20001)[:, None]
        p = a[i] + t * (b[i] - a[i])
        ok = np.all((p >= 0) & (p < shape), axis=1) & np.all(np.abs(p - np.round(p)) > 1e-6, axis=1)
        sampled = set(np.unique(np.ravel_multi_index(np.floor(p[ok]).astype(int).T, shape)).tolist())
        assert sampled == set(vec.tolist())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_memory_matches_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    centre = WS.centre_array + rng.uniform(-0.01, 0.01, 3)
    scene = make_scene(rng, centre)
    mem, ref = TriStateMemory(WS), ReferenceMemory(WS)
    for T in random_views(rng, centre, 6):
        depth = render(scene, T)
        mem.update(depth, K, T)
        ref.update(depth, K, T)
    fast, exact = mem.states(), ref.states()
    assert np.array_equal(fast == OCCUPIED, exact == OCCUPIED)
    assert np.mean(fast == exact) >= 0.995
    touched = (fast != UNKNOWN) | (exact != UNKNOWN)
    assert np.mean(fast[touched] == exact[touched]) >= 0.97
    assert mem.n_free == int(np.sum(fast == FREE)) and mem.n_occupied == int(np.sum(fast == OCCUPIED))
    assert np.sum(exact == FREE) > 300  # the scenes really carve free space


def test_onehot_binary_and_counts_track_states():
    rng = np.random.default_rng(5)
    scene = make_scene(rng, WS.centre_array)
    mem = TriStateMemory(WS)
    for T in random_views(rng, WS.centre_array, 3):
        mem.update(render(scene, T), K, T)
    oh, st = mem.onehot(), mem.states()
    assert oh.shape == (3, 51, 55, 30) and oh.dtype == np.float32
    assert np.array_equal(oh.argmax(axis=0), st) and np.all(oh.sum(axis=0) == 1.0)
    assert mem.binary().shape == (1, 51, 55, 30)
    assert np.array_equal(mem.binary()[0] == 1.0, st == OCCUPIED)
    with pytest.raises(ValueError):
        oh[0, 0, 0, 0] = 5.0  # read-only view


def test_cloud_is_downsampled_and_gives_the_same_occupancy():
    rng = np.random.default_rng(7)
    scene = make_scene(rng, WS.centre_array)
    mem = TriStateMemory(WS)
    raw = []
    views = random_views(rng, WS.centre_array, 4)
    for T in views + views[:1]:  # a repeated view adds no new points
        stats = mem.update(render(scene, T), K, T)
        raw.append(mem.last_points())
    assert stats.n_new_points == 0 and stats.n_new_occupied == 0
    cloud = mem.cloud()
    raw = np.concatenate(raw)
    # each kept point is a raw measurement (stored as float32): find it, and use its float64 cell
    index = {p.tobytes(): i for i, p in enumerate(raw.astype(np.float32))}
    source = raw[[index[p.tobytes()] for p in cloud]]
    cell = lambda p: np.floor((p - WS.grid_origin) / 0.00025).astype(np.int64)  # noqa: E731
    assert len(np.unique(cell(source), axis=0)) == len(cloud)  # one point per fine cell
    assert len(np.unique(cell(raw), axis=0)) == len(cloud)  # ... and every fine cell seen
    vox = np.unique(np.floor((source - WS.grid_origin) / 0.002).astype(int), axis=0)
    assert len(vox) == mem.n_occupied


def test_no_return_pixels_carry_no_evidence():
    mem = TriStateMemory(WS)
    T = look_at(WS.centre_array + [0, 0, 0.012], WS.centre_array, np.array([0.0, 1.0, 0.0]))
    depth = np.full((H, W), np.nan, dtype=np.float32)
    stats = mem.update(depth, K, T)
    assert stats.n_no_return == H * W and mem.n_free == 0 and mem.n_occupied == 0
    depth[:] = 0.05  # finite but beyond the valid range: ignored too
    stats = mem.update(depth, K, T)
    assert stats.n_out_of_range == H * W and mem.n_free == 0 and mem.n_occupied == 0
    depth[:] = 0.012  # a plane: free in front of it, occupied at it
    stats = mem.update(depth, K, T)
    assert stats.n_valid == H * W and mem.n_free > 0 and mem.n_occupied > 0


def test_bad_frames_raise_and_leave_the_memory_unchanged():
    rng = np.random.default_rng(3)
    scene = make_scene(rng, WS.centre_array)
    T = random_views(rng, WS.centre_array, 1)[0]
    mem = TriStateMemory(WS)
    mem.update(render(scene, T), K, T)
    before = mem.states().copy(), mem.cloud().copy()
    good = render(scene, T)
    bad_inputs = [
        (good.astype(np.float64), K, T),
        (np.where(np.isnan(good), np.inf, good).astype(np.float32), K, T),
        (-good, K, T),
        (good, np.eye(3) * 0, T),
        (good, K, np.full((4, 4), np.nan)),
        (good, K, np.diag([2.0, 1.0, 1.0, 1.0])),
        (good, K, np.array([[1.0, 0, 0, 1e4], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])),
    ]
    for depth, k, t in bad_inputs:
        with pytest.raises((DepthError, ValueError)):
            mem.update(depth, k, t)
    assert np.array_equal(mem.states(), before[0]) and np.array_equal(mem.cloud(), before[1])


def test_config_rejects_cloud_voxel_that_does_not_nest():
    with pytest.raises(ConfigError, match="cloud_voxel"):
        TriStateMemory(WS, MemoryConfig(cloud_voxel=0.0003))


def test_reset_forgets_everything():
    rng = np.random.default_rng(4)
    scene = make_scene(rng, WS.centre_array)
    mem = TriStateMemory(WS)
    for T in random_views(rng, WS.centre_array, 2):
        mem.update(render(scene, T), K, T)
    mem.reset()
    assert mem.n_free == 0 and mem.n_occupied == 0 and len(mem.cloud()) == 0
    assert np.all(mem.onehot()[UNKNOWN] == 1.0) and np.isinf(mem.nearest_occupied_distance(WS.centre_array))
