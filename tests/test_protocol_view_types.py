"""The operator view's bus types: ToothCoverage (the twin's evaluator) and MemoryVoxels (the
runtime's memory), their keys, round trips, refusals, and the runtime's real memory as voxels."""

import numpy as np
import pytest

from oralscan.drivers import protocol as p
from oralscan.drivers.protocol import Keys, ProtocolError
from oralscan.runtime.memory import FREE, OCCUPIED, UNKNOWN, TriStateMemory
from oralscan.runtime.runtime_config import CONFIG_DIR, load_runtime_config
from oralscan.runtime.memory import frontier_mask
from oralscan.runtime.view_scene import memory_voxel_indices

WORKSPACE = load_runtime_config(CONFIG_DIR / "twin.toml").workspace
K = np.array([[103.5, 0.0, 72.0], [0.0, 103.5, 60.0], [0.0, 0.0, 1.0]])


def test_keys_and_topic_types_of_the_view_types():
    k = Keys("ns")
    assert k.tooth_coverage == "ns/twin/coverage" and k.typename(k.tooth_coverage) == p.TOOTH_COVERAGE
    assert k.memory_voxels == "ns/runtime/memory_voxels" and k.typename(k.memory_voxels) == p.MEMORY_VOXELS
    assert "MSG: geometry_msgs/Point" in p.msgdef(p.MEMORY_VOXELS)


def test_tooth_coverage_round_trip_and_refusals():
    tc = p.ToothCoverage(7, 4, np.array([31, 41]), np.array([0.5, 1.0]), np.zeros((2, 3)), 0.7, 0.4, 0.55, 3e-4)
    back = p.decode_tooth_coverage(p.encode_tooth_coverage(tc), p.TOOTH_COVERAGE)
    assert back.stamp_ns == 7 and back.step_index == 4 and back.tooth_ids.tolist() == [31, 41]
    assert np.allclose(back.coverage, [0.5, 1.0]) and back.centroids.shape == (2, 3)
    with pytest.raises(ProtocolError, match="schema"):
        p.decode_tooth_coverage(p.encode_tooth_coverage(tc), p.STRING)
    for bad, match in ((dict(coverage=np.array([0.5, 1.5])), "0..1"),
                       (dict(coverage=np.array([0.5, np.nan])), "non-finite"),
                       (dict(tooth_ids=np.array([31, 31])), "distinct"),
                       (dict(tooth_ids=np.array([31, 9])), "distinct"),
                       (dict(tooth_ids=np.array([31, 300])), "uint8"),
                       (dict(centroids=np.zeros((1, 3))), "must match"),
                       (dict(avg_coverage=1.5), "0..1")):
        with pytest.raises(ProtocolError, match=match):
            p.encode_tooth_coverage(p.ToothCoverage(**{**tc.__dict__, **bad}))
    with pytest.raises(ProtocolError, match="malformed"):
        p.decode_tooth_coverage(b"\x00\x01\x00\x00\x01\x02")


def _voxels(**overrides):
    args = dict(stamp=11, step_index=2, origin=[0.4, -0.05, 0.17], voxel_size=0.002, shape=(3, 4, 5),
                occupied=[0, 7, 59], frontier=[1, 2])
    args.update(overrides)
    return p.memory_voxels(**args)


def test_memory_voxels_round_trip_and_centres():
    back = p.memory_voxels_arrays(p.decode(p.MEMORY_VOXELS, p.encode(p.MEMORY_VOXELS, _voxels()), p.MEMORY_VOXELS))
    assert back.stamp_ns == 11 and back.step_index == 2 and back.shape == (3, 4, 5)
    assert back.occupied.tolist() == [0, 7, 59] and back.frontier.tolist() == [1, 2]
    assert back.ijk("occupied").tolist() == [[0, 0, 0], [0, 1, 2], [2, 3, 4]]
    np.testing.assert_allclose(back.centres("frontier")[1], [0.401, -0.049, 0.175])


@pytest.mark.parametrize("overrides, match", [
    (dict(occupied=[0, 60]), "outside the grid of 60 voxels"),
    (dict(frontier=[2, 1]), "strictly ascending"),
    (dict(occupied=[3, 3]), "strictly ascending"),
    (dict(frontier=[7]), "both occupied and frontier"),
    (dict(shape=(3, 0, 5)), "shape"),
    (dict(shape=(3, 4)), "shape"),
    (dict(voxel_size=0.0), "voxel_size"),
    (dict(voxel_size=float("nan")), "voxel_size"),
    (dict(origin=[0.0, float("inf"), 0.0]), "not finite"),
    (dict(occupied=[-1, 2]), "non-negative"),
    (dict(occupied=[0.5]), "integer"),
])
def test_memory_voxels_refusals(overrides, match):
    with pytest.raises(ProtocolError, match=match):
        _voxels(**overrides)


def test_memory_voxels_decoder_refuses_bad_indices_on_the_wire():
    """A message that left a sender unchecked (hand-built) is refused by the receiver."""
    msg = _voxels()
    msg.occupied = np.array([0, 7, 60], dtype=np.uint32)           # beyond 3·4·5
    raw = bytes(p.typestore().serialize_cdr(msg, p.MEMORY_VOXELS, little_endian=True))
    with pytest.raises(ProtocolError, match="outside the grid"):
        p.decode(p.MEMORY_VOXELS, raw)
    msg = _voxels()
    msg.origin.x = float("nan")
    raw = bytes(p.typestore().serialize_cdr(msg, p.MEMORY_VOXELS, little_endian=True))
    with pytest.raises(ProtocolError, match="origin.x"):
        p.decode(p.MEMORY_VOXELS, raw)


def test_frontier_is_unknown_voxels_with_a_free_6_neighbour():
    rng = np.random.default_rng(5)
    states = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], np.uint8), size=(6, 7, 5), p=[0.6, 0.2, 0.2])
    want = np.zeros(states.shape, dtype=bool)
    for i, j, k in np.ndindex(states.shape):
        if states[i, j, k] != UNKNOWN:
            continue
        for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            n = (i + d[0], j + d[1], k + d[2])
            if all(0 <= n[a] < states.shape[a] for a in range(3)) and states[n] == FREE:
                want[i, j, k] = True
    assert np.array_equal(frontier_mask(states), want) and want.any()
    occupied, frontier = memory_voxel_indices(states)
    assert occupied.dtype == frontier.dtype == np.uint32
    assert np.array_equal(occupied, np.flatnonzero(states == OCCUPIED))
    assert np.array_equal(frontier, np.flatnonzero(want))


def test_the_real_memory_publishes_as_memory_voxels():
    """Frames integrated by the real memory → MemoryVoxels → decoded: the same occupied set,
    the frontier lies on unknown voxels next to carved free space."""
    memory = TriStateMemory(WORKSPACE)
    rng = np.random.default_rng(3)
    for _ in range(3):
        depth = (0.008 + 0.006 * rng.random((120, 144))).astype(np.float32)
        depth[rng.random(depth.shape) < 0.2] = np.nan
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])          # looking down -z at the workspace centre
        T[:3, 3] = np.asarray(WORKSPACE.centre) + rng.normal(0, 0.004, 3) + [0, 0, 0.012]
        memory.update(depth, K, T)
    occupied, frontier = memory_voxel_indices(memory.states())
    msg = p.memory_voxels(5, 3, WORKSPACE.grid_origin, WORKSPACE.voxel_size, memory.shape, occupied, frontier)
    mv = p.memory_voxels_arrays(p.decode(p.MEMORY_VOXELS, p.encode(p.MEMORY_VOXELS, msg)))
    states = memory.states()
    assert len(mv.occupied) == memory.n_occupied > 50 and len(mv.frontier) > 50
    assert np.array_equal(mv.ijk("occupied"), np.argwhere(states == OCCUPIED))
    assert np.all(states[tuple(mv.ijk("frontier").T)] == UNKNOWN)
    np.testing.assert_allclose(np.sort(mv.centres("occupied"), axis=0),
                               np.sort(memory.occupied_centres(), axis=0), atol=1e-12)
