"""Joint-state history and the scanner pose at capture time."""

import threading

import numpy as np
import pytest

from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.pose_history import (CapturePoseResolver, DropCounter, JointHistoryConfig,
                                           JointStateHistory, StampError)

MS = 1_000_000
Q0 = np.array([0.366, 0.52, 0.305, -2.025, -1.093, 1.115, -0.455])


def filled(n=10, cfg=JointHistoryConfig(), period_ns=MS):
    h = JointStateHistory(cfg)
    for i in range(n):
        h.push(i * period_ns, Q0 + 0.01 * i, np.full(7, float(i)))
    return h


def test_interpolates_linearly_and_hits_samples_exactly():
    h = filled()
    s = h.at(3 * MS)
    assert s.stamp_ns == 3 * MS and np.allclose(s.q, Q0 + 0.03) and np.allclose(s.dq, 3.0)
    s = h.at(3 * MS + MS // 4)
    assert np.allclose(s.q, Q0 + 0.0325) and np.allclose(s.dq, 3.25)
    assert np.allclose(h.at(9 * MS).q, Q0 + 0.09)  # the newest stamp itself is not "future"
    assert h.latest().stamp_ns == 9 * MS


def test_out_of_range_stamps_raise_with_a_reason():
    h = JointStateHistory(JointHistoryConfig(capacity=4, max_gap=0.005))
    with pytest.raises(StampError) as e:
        h.at(0)
    assert e.value.reason == "empty"
    for i in range(10):  # ring of 4: stamps 6..9 ms stay
        h.push(i * MS, Q0, np.zeros(7))
    assert len(h) == 4
    for stamp, reason in [(5 * MS, "stale"), (9 * MS + 1, "future")]:
        with pytest.raises(StampError) as e:
            h.at(stamp)
        assert e.value.reason == reason
    h.push(20 * MS, Q0, np.zeros(7))  # an 11 ms gap > max_gap 5 ms
    with pytest.raises(StampError) as e:
        h.at(15 * MS)
    assert e.value.reason == "gap"


def test_push_rejects_out_of_order_and_bad_values():
    h = filled(3)
    assert not h.push(2 * MS, Q0, np.zeros(7)) and not h.push(MS, Q0, np.zeros(7))
    assert h.rejected["out_of_order"] == 2 and len(h) == 3
    with pytest.raises(ValueError):
        h.push(10 * MS, np.full(7, np.nan), np.zeros(7))
    with pytest.raises(ValueError):
        h.push(10 * MS, Q0[:6], np.zeros(7))


def test_capture_pose_uses_interpolated_joints_and_the_hand_eye():
    h = filled()
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = [0.1, -0.2, 0.05]
    kin = Kinematics()
    res = CapturePoseResolver(kin, T_world_base)
    drops = DropCounter()
    pose = res.resolve(h, 4 * MS + MS // 2, drops)
    assert np.allclose(pose.joints.q, Q0 + 0.045)
    assert np.allclose(pose.T_world_scanner, T_world_base @ kin.fk(Q0 + 0.045, "scanner"), atol=1e-12)
    # a calibrated hand-eye moves the camera by exactly that transform
    X = kin.T_flange_scanner.copy()
    X[:3, 3] += [0.001, -0.002, 0.0005]
    calibrated = CapturePoseResolver(Kinematics(T_flange_scanner=X), T_world_base).resolve(h, 4 * MS, drops)
    assert np.allclose(calibrated.T_world_scanner, T_world_base @ kin.fk(Q0 + 0.04, "flange") @ X, atol=1e-12)
    assert drops.total == 0


def test_resolver_counts_drops_by_reason():
    h = filled(5, JointHistoryConfig(capacity=3))
    res = CapturePoseResolver(Kinematics())
    drops = DropCounter()
    assert res.resolve(h, 0, drops) is None
    assert res.resolve(h, 100 * MS, drops) is None
    assert res.resolve(h, 100 * MS, drops) is None
    assert drops.as_dict() == {"stale": 1, "future": 2} and drops.total == 3
    drops.clear()
    assert drops.total == 0


def test_concurrent_push_and_lookup_stay_consistent():
    h = JointStateHistory(JointHistoryConfig(capacity=64))
    h.push(0, np.zeros(7), np.zeros(7))
    errors = []

    def writer():
        for i in range(1, 3000):
            h.push(i * MS, np.full(7, float(i)), np.zeros(7))

    def reader():
        for _ in range(3000):
            s = h.latest()
            try:
                mid = h.at(s.stamp_ns - MS // 2)
            except StampError as exc:
                if exc.reason not in ("stale",):
                    errors.append(exc)
                continue
            # q equals the stamp in ms along this history, interpolation included
            if not np.allclose(mid.q, mid.stamp_ns / MS):
                errors.append(mid)

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
