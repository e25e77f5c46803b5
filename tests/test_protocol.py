"""Bus contract: keys, every message type round-trips, malformed payloads raise ProtocolError."""

import math

import numpy as np
import pytest

from oralscan.drivers import protocol as p
from oralscan.drivers.protocol import ProtocolError
from oralscan.drivers.transforms import matrix_from_quat_xyzw, quat_xyzw_from_matrix

RNG_SEED = 20240601


def _rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return matrix_from_quat_xyzw(q)


def _transform(rng):
    T = np.eye(4)
    T[:3, :3] = _rotation(rng)
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def sample_messages():
    """One valid, non-trivial message of every bus type."""
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.001, 0.022, (120, 144)).astype(np.float32)
    depth[::7, ::5] = np.nan
    K = np.array([[150.0, 0, 72], [0, 150.0, 60], [0, 0, 1]])
    hdr = p.header(1_700_000_000_123_456_789, "world")
    return {
        p.JOINT_STATE: p.joint_state(42, rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7), rng.uniform(-5, 5, 7)),
        p.IMAGE: p.depth_image(43, depth),
        p.CAMERA_INFO: p.camera_info(44, K, 144, 120),
        p.POSE_STAMPED: p.pose_stamped(45, _transform(rng)),
        p.TF_MESSAGE: p.tf_message([(46, "world", "base", _transform(rng)),
                                    (46, "flange", "scanner", _transform(rng))]),
        p.POINT_CLOUD2: p.pointcloud2(47, rng.uniform(-0.05, 0.05, (200, 3)).astype(np.float32),
                                      extra={"coverage": rng.uniform(0, 1, 200)}),
        p.STRING: p.make(p.STRING, data='{"jaw": "lower", "seed": 3}'),
        p.RUNTIME_STATUS: p.make(p.RUNTIME_STATUS, header=hdr, state=2, fault_text="", step_index=17,
                                 coverage=0.375, control_ticks=1000, depth_frames_dropped=3),
        p.ARM_STATUS: p.make(p.ARM_STATUS, header=hdr, robot_mode=4,
                             active_errors=["joint_velocity_violation"], fault_latched=True,
                             fault_text="reflex", control_command_success_rate=0.75),
        p.ESTOP: p.make(p.ESTOP, header=hdr, engaged=True, source="ctl", reason="test"),
        p.CONTACT_EVENT: p.make(p.CONTACT_EVENT, header=hdr, body_a="scanner", body_b="jaw",
                                penetration=1e-4, force=2.5),
        p.POLICY_STEP: p.make(p.POLICY_STEP, header=hdr, step_index=3,
                              raw_action=np.array([0.1, -0.2, 0.3, 0, 1, -1], np.float32),
                              scaled_action=np.array([1e-3, 0, 0, 0, 0, 0.04], np.float32),
                              target_pose=p.pose_msg(_transform(rng)), termination=1, coverage=0.875),
        p.SAFETY_EVENT: p.make(p.SAFETY_EVENT, header=hdr, rule=3, reaction=1,
                               detail="tcp speed 0.2 m/s > 0.05 m/s", value=0.2, limit=0.05),
        p.TOOTH_COVERAGE: p.tooth_coverage(p.ToothCoverage(
            48, 5, np.array([31, 32, 41]), np.array([0.25, 1.0, 0.5]), rng.uniform(-0.05, 0.05, (3, 3)),
            0.6, 0.4, 0.5, 3e-4)),
        p.MEMORY_VOXELS: p.memory_voxels(49, 6, [0.4, -0.05, 0.17], 0.002, (51, 55, 30),
                                         np.arange(100, 40_000, 38), np.arange(101, 40_000, 102)),
    }


SAMPLES = sample_messages()


def test_every_type_has_a_sample_and_a_msgdef():
    assert set(SAMPLES) == set(p.MESSAGE_TYPES)
    for typename in p.MESSAGE_TYPES:
        text = p.msgdef(typename)
        assert text.strip(), typename
    assert "MSG: std_msgs/Header" in p.msgdef(p.RUNTIME_STATUS)


def _same(a, b):
    if hasattr(a, "__msgtype__"):
        assert a.__msgtype__ == b.__msgtype__
        for name in a.__dataclass_fields__:
            _same(getattr(a, name), getattr(b, name))
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b)
    else:
        assert a == b


@pytest.mark.parametrize("typename", p.MESSAGE_TYPES)
def test_round_trip(typename):
    msg = SAMPLES[typename]
    payload = p.encode(typename, msg)
    back = p.decode(typename, payload, schema=typename)
    _same(msg, back)
    assert p.encode(typename, back) == payload


def test_extractors_invert_builders():
    rng = np.random.default_rng(2)
    q, dq = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)
    stamp, q2, dq2 = p.joint_state_arrays(p.decode(p.JOINT_STATE, p.encode(p.JOINT_STATE, p.joint_state(9, q, dq))))
    assert stamp == 9 and np.array_equal(q, q2) and np.array_equal(dq, dq2)

    depth = rng.uniform(0.001, 0.02, (120, 144)).astype(np.float32)
    depth[3, 4] = np.nan
    stamp, d2 = p.depth_array(p.decode(p.IMAGE, p.encode(p.IMAGE, p.depth_image(1_000_000_007, depth))))
    assert stamp == 1_000_000_007 and d2.dtype == np.float32 and d2.shape == (120, 144)
    assert np.array_equal(depth, d2, equal_nan=True)

    K = np.array([[140.0, 0, 70], [0, 141.0, 61], [0, 0, 1]])
    _, K2, w, h = p.camera_info_arrays(p.decode(p.CAMERA_INFO, p.encode(p.CAMERA_INFO, p.camera_info(5, K, 144, 120))))
    assert np.array_equal(K, K2) and (w, h) == (144, 120)

    for _ in range(50):
        T = _transform(rng)
        T2 = p.pose_matrix(p.decode(p.POSE_STAMPED, p.encode(p.POSE_STAMPED, p.pose_stamped(1, T))))
        np.testing.assert_allclose(T, T2, atol=1e-12)
        q = quat_xyzw_from_matrix(T[:3, :3])
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12

    items = [(7, "world", "base", _transform(rng)), (8, "base", "flange", _transform(rng))]
    back = p.tf_transforms(p.decode(p.TF_MESSAGE, p.encode(p.TF_MESSAGE, p.tf_message(items))))
    for (s, a, b, T), (s2, a2, b2, T2) in zip(items, back):
        assert (s, a, b) == (s2, a2, b2)
        np.testing.assert_allclose(T, T2, atol=1e-12)

    pts = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
    cov = rng.uniform(0, 1, 50).astype(np.float32)
    stamp, pts2, extra = p.pointcloud2_arrays(
        p.decode(p.POINT_CLOUD2, p.encode(p.POINT_CLOUD2, p.pointcloud2(3, pts, extra={"coverage": cov}))))
    assert stamp == 3 and np.array_equal(pts, pts2) and np.array_equal(extra["coverage"], cov)


def test_keys_follow_the_ros_name_mapping():
    k = p.Keys()
    assert k.joint_states == "oralscan/arm/joint_states"
    assert k.joint_command == "oralscan/arm/joint_command"
    assert k.arm_status == "oralscan/arm/status"
    assert k.depth == "oralscan/scanner/depth"
    assert k.camera_info == "oralscan/scanner/camera_info"
    assert k.status == k.status_query == "oralscan/runtime/status"
    assert k.estop == "oralscan/runtime/estop"
    assert k.tcp_target == "oralscan/runtime/tcp_target"
    assert k.contact == "oralscan/twin/contact"
    assert (k.scan_start, k.scan_stop, k.reset, k.arm_recover) == (
        "oralscan/runtime/scan/start", "oralscan/runtime/scan/stop", "oralscan/runtime/reset",
        "oralscan/arm/recover")
    assert k.alive("fr3_driver") == "oralscan/alive/fr3_driver"
    assert k.node_of("oralscan/alive/fr3_driver") == "fr3_driver"
    assert p.Keys.topic(k.depth) == "/oralscan/scanner/depth"
    assert p.Keys("lab/cell2").joint_states == "lab/cell2/arm/joint_states"
    assert k.typename(k.depth) == p.IMAGE
    for bad in ("", "/oralscan", "oral*", "a//b", "x/"):
        with pytest.raises(ProtocolError):
            p.Keys(bad)
    with pytest.raises(ProtocolError):
        k.alive("a/b")
    with pytest.raises(ProtocolError):
        k.typename("oralscan/nope")


def test_schema_mismatch_and_encoding():
    payload = p.encode(p.JOINT_STATE, SAMPLES[p.JOINT_STATE])
    with pytest.raises(ProtocolError, match="schema"):
        p.decode(p.JOINT_STATE, payload, schema=p.IMAGE)
    assert p.schema_from_encoding("application/cdr;sensor_msgs/msg/Image") == p.IMAGE
    for bad in ("application/cdr", "zenoh/bytes", "application/json;sensor_msgs/msg/Image"):
        with pytest.raises(ProtocolError):
            p.schema_from_encoding(bad)
    with pytest.raises(ProtocolError, match="cannot encode"):
        p.encode(p.IMAGE, SAMPLES[p.JOINT_STATE])
    with pytest.raises(ProtocolError, match="unknown"):
        p.msg_class("nope_msgs/msg/Nope")


@pytest.mark.parametrize("typename", p.MESSAGE_TYPES)
def test_truncated_payloads_are_refused(typename):
    payload = p.encode(typename, SAMPLES[typename])
    for cut in sorted({0, 1, 3, 4, 5, len(payload) // 2, len(payload) - 4, len(payload) - 5}):
        if 0 <= cut < len(payload) - 3:
            with pytest.raises(ProtocolError):
                p.decode(typename, payload[:cut])


@pytest.mark.parametrize("typename", p.MESSAGE_TYPES)
def test_oversized_payloads_are_refused_before_parsing(typename):
    limit = p.MAX_PAYLOAD_BYTES[typename]
    with pytest.raises(ProtocolError, match="exceeds"):
        p.decode(typename, b"\x00\x01\x00\x00" + bytes(limit))


def test_oversized_message_is_refused_at_encode():
    text = "x" * p.MAX_PAYLOAD_BYTES[p.STRING]
    with pytest.raises(ProtocolError, match="exceeds"):
        p.encode(p.STRING, p.make(p.STRING, data=text))


def _joint_state_with(**overrides):
    msg = SAMPLES[p.JOINT_STATE]
    fields = {n: getattr(msg, n) for n in ("header", "name", "position", "velocity", "effort")}
    fields.update(overrides)
    return p.msg_class(p.JOINT_STATE)(**fields)


def _raw_encode(typename, msg):
    return bytes(p.typestore().serialize_cdr(msg, typename))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_refused(bad):
    q = np.zeros(7)
    q[3] = bad
    msg = _joint_state_with(position=q)
    with pytest.raises(ProtocolError, match="position"):
        p.decode(p.JOINT_STATE, _raw_encode(p.JOINT_STATE, msg))
    with pytest.raises(ProtocolError):
        p.encode(p.JOINT_STATE, msg)
    with pytest.raises(ProtocolError):
        p.joint_state(0, q, np.zeros(7))

    pose = p.pose_stamped(1, np.eye(4))
    pose.pose.position.x = bad
    with pytest.raises(ProtocolError, match="position.x"):
        p.decode(p.POSE_STAMPED, _raw_encode(p.POSE_STAMPED, pose))

    tf = p.tf_message([(1, "a", "b", np.eye(4))])
    tf.transforms[0].transform.translation.z = bad
    with pytest.raises(ProtocolError, match="translation.z"):
        p.decode(p.TF_MESSAGE, _raw_encode(p.TF_MESSAGE, tf))

    step = p.make(p.POLICY_STEP, raw_action=np.full(6, bad, np.float32),
                  scaled_action=np.zeros(6, np.float32))
    p.decode(p.POLICY_STEP, p.encode(p.POLICY_STEP, step))  # the raw action is recorded as produced
    step.scaled_action[0] = bad
    with pytest.raises(ProtocolError, match="scaled_action"):
        p.encode(p.POLICY_STEP, step)

    cloud = p.pointcloud2(1, np.zeros((4, 3), np.float32))
    data = np.frombuffer(bytes(cloud.data), np.float32).copy()
    data[5] = bad
    cloud.data = np.frombuffer(data.tobytes(), np.uint8)
    with pytest.raises(ProtocolError, match="non-finite"):
        p.decode(p.POINT_CLOUD2, _raw_encode(p.POINT_CLOUD2, cloud))


def test_depth_allows_nan_only():
    depth = np.full((4, 5), 0.01, np.float32)
    depth[1, 1] = np.nan
    p.decode(p.IMAGE, p.encode(p.IMAGE, p.depth_image(0, depth)))
    for bad in (np.inf, -np.inf, -0.001):
        d = depth.copy()
        d[2, 2] = bad
        with pytest.raises(ProtocolError, match="depth"):
            p.depth_image(0, d)


def test_array_lengths_are_checked():
    with pytest.raises(ProtocolError, match="name"):
        p.decode(p.JOINT_STATE, _raw_encode(p.JOINT_STATE, _joint_state_with(name=list(p.JOINT_NAMES[:6]))))
    with pytest.raises(ProtocolError, match="position"):
        p.decode(p.JOINT_STATE, _raw_encode(p.JOINT_STATE, _joint_state_with(position=np.zeros(6))))
    with pytest.raises(ProtocolError, match="effort"):
        p.decode(p.JOINT_STATE, _raw_encode(p.JOINT_STATE, _joint_state_with(effort=np.zeros(3))))
    with pytest.raises(ProtocolError):
        p.joint_state(0, np.zeros(6), np.zeros(7))

    img = p.depth_image(0, np.zeros((4, 5), np.float32))
    img.step = 24
    with pytest.raises(ProtocolError, match="step"):
        p.decode(p.IMAGE, _raw_encode(p.IMAGE, img))
    img = p.depth_image(0, np.zeros((4, 5), np.float32))
    img.data = img.data[:-4]
    with pytest.raises(ProtocolError, match="data"):
        p.decode(p.IMAGE, _raw_encode(p.IMAGE, img))
    img = p.depth_image(0, np.zeros((4, 5), np.float32))
    img.encoding = "32FC3"
    with pytest.raises(ProtocolError, match="encoding"):
        p.decode(p.IMAGE, _raw_encode(p.IMAGE, img))

    info = p.camera_info(0, np.eye(3), 10, 10)
    info.d = np.zeros(4)
    with pytest.raises(ProtocolError, match="d has 4"):
        p.decode(p.CAMERA_INFO, _raw_encode(p.CAMERA_INFO, info))

    cloud = p.pointcloud2(0, np.zeros((4, 3), np.float32))
    cloud.row_step += 1
    with pytest.raises(ProtocolError, match="row_step"):
        p.decode(p.POINT_CLOUD2, _raw_encode(p.POINT_CLOUD2, cloud))


def test_semantic_checks():
    pose = p.pose_stamped(1, np.eye(4))
    pose.pose.orientation.w = 0.9
    with pytest.raises(ProtocolError, match="unit quaternion"):
        p.decode(p.POSE_STAMPED, _raw_encode(p.POSE_STAMPED, pose))
    with pytest.raises(ProtocolError, match="rule"):
        p.encode(p.SAFETY_EVENT, p.make(p.SAFETY_EVENT, rule=200))
    with pytest.raises(ProtocolError, match="state"):
        p.encode(p.RUNTIME_STATUS, p.make(p.RUNTIME_STATUS, state=9))
    with pytest.raises(ProtocolError, match="robot_mode"):
        p.encode(p.ARM_STATUS, p.make(p.ARM_STATUS, robot_mode=7))
    with pytest.raises(ProtocolError, match="penetration"):
        p.encode(p.CONTACT_EVENT, p.make(p.CONTACT_EVENT, penetration=-1.0))
    bad_time = p.make(p.ESTOP)
    bad_time.header.stamp.nanosec = 1_000_000_000
    with pytest.raises(ProtocolError, match="time stamp"):
        p.decode(p.ESTOP, _raw_encode(p.ESTOP, bad_time))
    with pytest.raises(ProtocolError):
        p.time_msg(-1)
    with pytest.raises(ProtocolError, match="rigid"):
        p.pose_stamped(0, np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ProtocolError, match="unknown field"):
        p.make(p.ESTOP, engagd=True)


def test_big_endian_payload_decodes():
    msg = SAMPLES[p.IMAGE]
    be = bytes(p.typestore().serialize_cdr(msg, p.IMAGE, little_endian=False))
    back = p.decode(p.IMAGE, be)
    assert np.array_equal(p.depth_array(back)[1], p.depth_array(msg)[1], equal_nan=True)


def _mutations(payload, rng, n):
    data = np.frombuffer(payload, np.uint8)
    for i in range(n):
        buf = bytearray(data)
        kind = i % 6
        if kind == 0:  # flip random bits
            for pos in rng.integers(0, len(buf), rng.integers(1, 4)):
                buf[pos] ^= 1 << int(rng.integers(0, 8))
        elif kind == 1:  # random bytes in a window
            start = int(rng.integers(0, len(buf)))
            stop = min(len(buf), start + int(rng.integers(1, 16)))
            buf[start:stop] = rng.integers(0, 256, stop - start, dtype=np.uint8).tobytes()
        elif kind == 2:  # truncate
            buf = buf[: int(rng.integers(0, len(buf)))]
        elif kind == 3:  # insert or append garbage
            pos = int(rng.integers(0, len(buf) + 1))
            buf[pos:pos] = rng.integers(0, 256, int(rng.integers(1, 32)), dtype=np.uint8).tobytes()
        elif kind == 4:  # overwrite an aligned 4-byte word (lengths, counts) with an extreme value
            pos = 4 + 4 * int(rng.integers(0, max(1, (len(buf) - 8) // 4)))
            buf[pos:pos + 4] = int(rng.choice([0, 1, 7, 0x7FFFFFFF, 0xFFFFFFFF, 0x80000000])).to_bytes(4, "little")
        else:  # overwrite an aligned 8-byte word with NaN / Inf
            pos = 4 + 8 * int(rng.integers(0, max(1, (len(buf) - 12) // 8)))
            buf[pos:pos + 8] = np.array([rng.choice([np.nan, np.inf, -np.inf, 1e308])]).tobytes()
        yield bytes(buf)


@pytest.mark.parametrize("typename", p.MESSAGE_TYPES)
def test_fuzz_only_protocol_error_escapes(typename):
    rng = np.random.default_rng(RNG_SEED + p.MESSAGE_TYPES.index(typename))
    valid = p.encode(typename, SAMPLES[typename])
    candidates = [rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
                  for _ in range(1500)]
    candidates += [b"\x00\x01\x00\x00" + rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
                   for _ in range(1500)]
    candidates += list(_mutations(valid, rng, 1500 if len(valid) < 10_000 else 300))
    accepted = 0
    for payload in candidates:
        try:
            msg = p.decode(typename, payload)
        except ProtocolError:
            continue
        accepted += 1
        p.validate(typename, msg)  # whatever decodes is valid and re-encodes
        p.encode(typename, msg)
    assert accepted < len(candidates)
