"""The bus contract: key expressions, message types and validating CDR codecs.

Every message on the OralScan bus is a ROS 2 message serialized as little-endian CDR by the
rosbags typestore (``Stores.ROS2_HUMBLE``), so the same bytes cross a Zenoh–ROS 2 bridge and go
into an MCAP recording unchanged. Standard types are used where they fit; project types live as
``.msg`` files in ``drivers/msg/`` and are registered as ``oralscan_msgs/msg/<FileStem>``.

Key expressions follow the bridge's ROS-name mapping (ROS name ``/oralscan/arm/joint_states`` ↔
key ``oralscan/arm/joint_states``); :class:`Keys` builds them from a namespace and
:data:`TOPIC_TYPES` says which message type travels on each topic.

:func:`encode` and :func:`decode` validate everything a consumer relies on and raise one exception
type, :class:`ProtocolError` (a ``ValueError``), for anything malformed:

- the payload size against a per-type bound, before any parsing;
- the schema name carried by the Zenoh encoding (``application/cdr;<typename>``);
- array lengths: a JointState carries the 7 FR3 joints by name with 7 positions and velocities
  (efforts 7 or none); a 32FC1 Image has ``step = width·4`` and ``height·step`` data bytes;
  CameraInfo ``d`` matches its distortion model;
- finiteness: every float in every message must be finite, except depth pixels (NaN = no return;
  ±Inf and negative depths are refused) and ``PolicyStep.raw_action`` (the raw policy output is
  recorded as produced, so a non-finite action can be shown in the recording);
- unit quaternions, enumerations against the constants of the ``.msg`` files, time stamps with
  ``sec >= 0`` and ``nanosec < 1e9``;
- ToothCoverage: equal array lengths, distinct FDI tooth ids 11..48, coverage in 0..1;
  MemoryVoxels: a grid shape of >= 1 voxels per axis, a voxel size > 0, voxel indices strictly
  ascending, inside the grid and occupied / frontier disjoint.

Conventions: stamps are int nanoseconds (:func:`time_msg` / :func:`stamp_ns`); ROS quaternions
are (x, y, z, w); ``T_a_b`` (4, 4) maps points in frame b into frame a.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.serde import SerdeError

from oralscan.drivers.transforms import matrix_from_quat_xyzw, quat_xyzw_from_matrix
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

from oralscan.drivers.fr3.description import JOINT_NAMES

__all__ = [
    "ProtocolError", "Keys", "JOINT_NAMES", "TOPIC_TYPES", "QUERY_TYPES", "MESSAGE_TYPES",
    "MAX_PAYLOAD_BYTES", "CDR_ENCODING",
    "JOINT_STATE", "IMAGE", "CAMERA_INFO", "POSE_STAMPED", "TF_MESSAGE", "POINT_CLOUD2", "STRING",
    "RUNTIME_STATUS", "ARM_STATUS", "ESTOP", "CONTACT_EVENT", "POLICY_STEP", "SAFETY_EVENT",
    "TOOTH_COVERAGE", "MEMORY_VOXELS",
    "typestore", "msg_class", "msgdef", "make", "encode", "decode", "validate",
    "schema_from_encoding", "time_msg", "stamp_ns", "header",
    "joint_state", "joint_state_arrays", "depth_image", "depth_array", "camera_info",
    "camera_info_arrays", "pose_stamped", "pose_matrix", "pose_msg", "tf_message", "tf_transforms",
    "pointcloud2", "pointcloud2_arrays",
    "ToothCoverage", "tooth_coverage", "tooth_coverage_arrays", "encode_tooth_coverage",
    "decode_tooth_coverage", "MemoryVoxels", "memory_voxels", "memory_voxels_arrays",
]

N_JOINTS = len(JOINT_NAMES)

CDR_ENCODING = "application/cdr"
"""Zenoh encoding prefix; the full encoding is ``application/cdr;<typename>``."""

JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
STRING = "std_msgs/msg/String"
RUNTIME_STATUS = "oralscan_msgs/msg/RuntimeStatus"
ARM_STATUS = "oralscan_msgs/msg/ArmStatus"
ESTOP = "oralscan_msgs/msg/EStop"
CONTACT_EVENT = "oralscan_msgs/msg/ContactEvent"
POLICY_STEP = "oralscan_msgs/msg/PolicyStep"
SAFETY_EVENT = "oralscan_msgs/msg/SafetyEvent"
TOOTH_COVERAGE = "oralscan_msgs/msg/ToothCoverage"
MEMORY_VOXELS = "oralscan_msgs/msg/MemoryVoxels"

_KIB = 1024
_MIB = 1024 * 1024
MAX_PAYLOAD_BYTES: Mapping[str, int] = {
    JOINT_STATE: 4 * _KIB,
    IMAGE: 64 * _MIB,
    CAMERA_INFO: 4 * _KIB,
    POSE_STAMPED: 1 * _KIB,
    TF_MESSAGE: 256 * _KIB,
    POINT_CLOUD2: 128 * _MIB,
    STRING: 256 * _KIB,
    RUNTIME_STATUS: 16 * _KIB,
    ARM_STATUS: 16 * _KIB,
    ESTOP: 16 * _KIB,
    CONTACT_EVENT: 4 * _KIB,
    POLICY_STEP: 1 * _KIB,
    SAFETY_EVENT: 16 * _KIB,
    TOOTH_COVERAGE: 16 * _KIB,
    MEMORY_VOXELS: 16 * _MIB,         # 4 Mi indices: any grid of <= 4 000 000 voxels fits
}
"""Largest accepted CDR payload per type, bytes; larger payloads are refused unparsed."""

MESSAGE_TYPES: tuple[str, ...] = tuple(MAX_PAYLOAD_BYTES)
"""Every type the bus carries."""

_MAX_IMAGE_SIDE = 8192
_MAX_SEQUENCE = 2**26
_QUAT_TOL = 1e-6
_MSG_DIR = Path(__file__).with_name("msg")
_PROJECT_PACKAGE = "oralscan_msgs"


class ProtocolError(ValueError):
    """A bus message is malformed: wrong schema, size, array length, non-finite value, …

    The message names the type and the problem.
    """


# --------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------

_NAMESPACE_RE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
_NODE_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class Keys:
    """Zenoh key expressions of one OralScan system under ``namespace``.

    Topics (pub/sub) and their types are listed in :data:`TOPIC_TYPES`; queries in
    :data:`QUERY_TYPES`. MCAP topic names are the keys with a leading ``/`` (:meth:`topic`).
    TF is the exception to the namespace: ``tf`` and ``tf_static`` are the keys that
    zenoh-bridge-ros2dds maps to the ROS 2 topics ``/tf`` and ``/tf_static`` (a ROS topic's
    key is its name without the leading ``/``), so rviz2 and tf2 see the tree without remapping
    (docs/ros2_bridge.md). ``tf_static`` is latched (:class:`~oralscan.drivers.bus.LatchedPublisher`).
    """

    namespace: str = "oralscan"
    # pub/sub
    joint_states: str = field(init=False)
    joint_command: str = field(init=False)
    arm_status: str = field(init=False)
    depth: str = field(init=False)
    camera_info: str = field(init=False)
    status: str = field(init=False)
    estop: str = field(init=False)
    tcp_target: str = field(init=False)
    policy_step: str = field(init=False)
    safety_event: str = field(init=False)
    cloud: str = field(init=False)
    tf: str = field(init=False)
    tf_static: str = field(init=False)
    contact: str = field(init=False)
    tooth_coverage: str = field(init=False)
    memory_voxels: str = field(init=False)
    # recording only (not on the bus): received samples that did not decode, as std_msgs/String
    rejected_input: str = field(init=False)
    # recording only: a session step that dropped its frame (std_msgs/String JSON), for replay
    step_dropped: str = field(init=False)
    # queries
    scan_start: str = field(init=False)
    scan_stop: str = field(init=False)
    status_query: str = field(init=False)
    reset: str = field(init=False)
    arm_recover: str = field(init=False)
    # liveliness
    alive_prefix: str = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.namespace, str) or not _NAMESPACE_RE.match(self.namespace):
            raise ProtocolError(
                f"namespace {self.namespace!r} is not a valid key prefix: use letters, digits, "
                "'_' and '-' in '/'-separated chunks, no leading or trailing '/'")
        ns = self.namespace
        values = dict(
            joint_states=f"{ns}/arm/joint_states", joint_command=f"{ns}/arm/joint_command",
            arm_status=f"{ns}/arm/status", depth=f"{ns}/scanner/depth",
            camera_info=f"{ns}/scanner/camera_info", status=f"{ns}/runtime/status",
            estop=f"{ns}/runtime/estop", tcp_target=f"{ns}/runtime/tcp_target",
            policy_step=f"{ns}/runtime/policy_step", safety_event=f"{ns}/runtime/safety_event",
            cloud=f"{ns}/runtime/cloud", tf="tf", tf_static="tf_static", contact=f"{ns}/twin/contact",
            tooth_coverage=f"{ns}/twin/coverage", memory_voxels=f"{ns}/runtime/memory_voxels",
            rejected_input=f"{ns}/runtime/rejected_input", step_dropped=f"{ns}/runtime/step_dropped",
            scan_start=f"{ns}/runtime/scan/start", scan_stop=f"{ns}/runtime/scan/stop",
            status_query=f"{ns}/runtime/status", reset=f"{ns}/runtime/reset",
            arm_recover=f"{ns}/arm/recover", alive_prefix=f"{ns}/alive",
        )
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def alive(self, node: str) -> str:
        """Liveliness token key of ``node`` (e.g. ``fr3_driver``): ``<ns>/alive/<node>``."""
        if not isinstance(node, str) or not _NODE_RE.match(node):
            raise ProtocolError(f"node name {node!r} must be letters, digits, '_' or '-'")
        return f"{self.alive_prefix}/{node}"

    @property
    def alive_all(self) -> str:
        """Key expression matching every liveliness token of this namespace."""
        return f"{self.alive_prefix}/*"

    def node_of(self, alive_key: str) -> str:
        """The node name in a liveliness key ``<ns>/alive/<node>``."""
        prefix = self.alive_prefix + "/"
        if not alive_key.startswith(prefix) or not _NODE_RE.match(alive_key[len(prefix):]):
            raise ProtocolError(f"{alive_key!r} is not a liveliness key under {prefix!r}")
        return alive_key[len(prefix):]

    def topics(self) -> dict[str, str]:
        """Every pub/sub key of this namespace → its message type name."""
        return {getattr(self, attr): typename for attr, typename in TOPIC_TYPES.items()}

    def typename(self, key: str) -> str:
        """The message type published on ``key``."""
        try:
            return self.topics()[key]
        except KeyError:
            raise ProtocolError(f"{key!r} is not a topic of namespace {self.namespace!r}") from None

    @staticmethod
    def topic(key: str) -> str:
        """ROS / MCAP topic name of a key: ``oralscan/arm/joint_states`` → ``/oralscan/arm/joint_states``."""
        return "/" + key.strip("/")


TOPIC_TYPES: Mapping[str, str] = {
    "joint_states": JOINT_STATE,      # FR3 driver / twin → runtime, >= 100 Hz
    "joint_command": JOINT_STATE,     # runtime → driver, 100 Hz setpoints (position, velocity)
    "arm_status": ARM_STATUS,
    "depth": IMAGE,                   # 32FC1 metres, NaN = no return, 20 Hz
    "camera_info": CAMERA_INFO,
    "status": RUNTIME_STATUS,
    "estop": ESTOP,
    "tcp_target": POSE_STAMPED,       # TCP target in world
    "policy_step": POLICY_STEP,
    "safety_event": SAFETY_EVENT,
    "cloud": POINT_CLOUD2,            # accumulated reconstruction, every N steps
    "tf": TF_MESSAGE,                 # ROS /tf (not namespaced): base → flange, base → tcp_target
    "tf_static": TF_MESSAGE,          # ROS /tf_static, latched: world → base, flange → scanner → tcp
    "contact": CONTACT_EVENT,         # twin only
    "tooth_coverage": TOOTH_COVERAGE, # twin only: the evaluator's per-tooth coverage, each scored step
    "memory_voxels": MEMORY_VOXELS,   # occupied + frontier voxels of the memory, <= 1 Hz by default
}
"""Keys attribute name → message type of that topic."""

QUERY_TYPES: Mapping[str, tuple[str, str]] = {
    "scan_start": (STRING, RUNTIME_STATUS),   # request: JSON object of jaw/workspace parameters
    "scan_stop": (STRING, RUNTIME_STATUS),
    "status_query": (STRING, RUNTIME_STATUS),
    "reset": (STRING, RUNTIME_STATUS),
    "arm_recover": (STRING, ARM_STATUS),
    "tf_static": (STRING, TF_MESSAGE),        # the latched /tf_static (bus.LatchedPublisher), empty request
}
"""Keys attribute name → (request type, reply type) of each query; an empty request is allowed."""


# --------------------------------------------------------------------------------------------
# Typestore
# --------------------------------------------------------------------------------------------

def _build_typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    project: dict[str, Any] = {}
    for path in sorted(_MSG_DIR.glob("*.msg")):
        project.update(get_types_from_msg(path.read_text(encoding="utf-8"),
                                          f"{_PROJECT_PACKAGE}/msg/{path.stem}"))
    store.register(project)
    store.max_sequence_length = _MAX_SEQUENCE
    missing = [t for t in MESSAGE_TYPES if t not in store.types]
    if missing:
        raise RuntimeError(f"message definitions missing from {_MSG_DIR}: {missing}")
    return store


_STORE = _build_typestore()


def typestore():
    """The rosbags ``Typestore`` holding the ROS 2 Humble types and the project types."""
    return _STORE


def msg_class(typename: str) -> type:
    """The rosbags message class of ``typename`` (e.g. ``sensor_msgs/msg/JointState``)."""
    try:
        return _STORE.types[typename]
    except KeyError:
        raise ProtocolError(f"unknown message type {typename!r}") from None


def msgdef(typename: str) -> str:
    """The ROS 2 ``.msg`` definition text of ``typename`` with its dependencies concatenated —
    the ``ros2msg`` schema data of an MCAP channel."""
    _check_known(typename)
    text, _ = _STORE.generate_msgdef(typename, ros_version=2)
    return text


def _check_known(typename: str) -> None:
    if typename not in MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"{typename!r} is not a bus message type; known: {list(MESSAGE_TYPES)}")


def _fields(typename: str) -> list[tuple[str, tuple]]:
    return _STORE.fielddefs[typename][1]


def _constants(typename: str, prefix: str) -> frozenset[int]:
    return frozenset(value for name, _, value in _STORE.fielddefs[typename][0]
                     if name.startswith(prefix))


_NUMPY_DTYPES = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
    "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
    "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64,
}


def _default_base(base: str) -> Any:
    if base == "string":
        return ""
    if base == "bool":
        return False
    if base.startswith("float"):
        return 0.0
    return 0


def _default(desc: tuple) -> Any:
    kind, arg = desc
    if kind == Nodetype.BASE:
        return _default_base(arg[0])
    if kind == Nodetype.NAME:
        return make(arg)
    (sub_kind, sub_arg), count = arg
    length = count if kind == Nodetype.ARRAY else 0
    if sub_kind == Nodetype.BASE and sub_arg[0] != "string":
        return np.zeros(length, dtype=_NUMPY_DTYPES[sub_arg[0]])
    return [_default((sub_kind, sub_arg)) for _ in range(length)]


_QUATERNION = "geometry_msgs/msg/Quaternion"


def make(typename: str, **fields: Any) -> Any:
    """A message of ``typename`` with the given fields; the rest take zero / empty defaults
    (quaternions default to the identity, as in ROS 2).

    Example: ``make(SAFETY_EVENT, header=header(t, "world"), rule=4, reaction=3, detail="…")``.
    """
    cls = msg_class(typename)
    names = [name for name, _ in _fields(typename)]
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise ProtocolError(f"{typename}: unknown field(s) {unknown}; fields are {names}")
    values = {name: fields[name] if name in fields else _default(desc)
              for name, desc in _fields(typename)}
    if typename == _QUATERNION and "w" not in fields:
        values["w"] = 1.0  # the ROS 2 default: the identity rotation
    return cls(**values)


# --------------------------------------------------------------------------------------------
# Encode / decode
# --------------------------------------------------------------------------------------------

_PARSE_ERRORS = (SerdeError, struct.error, IndexError, UnicodeDecodeError, ValueError, TypeError,
                 OverflowError, KeyError, AttributeError, MemoryError)
_SERIALIZE_ERRORS = (SerdeError, struct.error, IndexError, UnicodeEncodeError, ValueError,
                     TypeError, OverflowError, KeyError, AttributeError, AssertionError)


def schema_from_encoding(encoding: Any) -> str:
    """The schema (type name) of a Zenoh encoding ``application/cdr;<typename>``.

    ``encoding`` is a ``zenoh.Encoding`` or its string form. Raises ProtocolError when the
    encoding is not CDR or carries no schema.
    """
    text = str(encoding)
    prefix, sep, schema = text.partition(";")
    if prefix != CDR_ENCODING or not sep or not schema:
        raise ProtocolError(f"encoding {text!r} is not {CDR_ENCODING};<typename>")
    return schema


def encode(typename: str, msg: Any) -> bytes:
    """Validate ``msg`` and serialize it as little-endian CDR.

    Raises:
        ProtocolError: unknown type, ``msg`` of another type, invalid content, or a payload
            larger than :data:`MAX_PAYLOAD_BYTES`.
    """
    _check_known(typename)
    if getattr(msg, "__msgtype__", None) != typename:
        raise ProtocolError(f"{typename}: cannot encode a {type(msg).__name__} "
                            f"({getattr(msg, '__msgtype__', 'not a message')})")
    validate(typename, msg)
    try:
        payload = bytes(_STORE.serialize_cdr(msg, typename, little_endian=True))
    except _SERIALIZE_ERRORS as exc:
        raise ProtocolError(f"{typename}: cannot serialize: {type(exc).__name__}: {exc}") from exc
    if len(payload) > MAX_PAYLOAD_BYTES[typename]:
        raise ProtocolError(f"{typename}: payload of {len(payload)} bytes exceeds the "
                            f"{MAX_PAYLOAD_BYTES[typename]}-byte limit")
    return payload


def decode(typename: str, payload: bytes | bytearray | memoryview, schema: str | None = None) -> Any:
    """Parse and validate a CDR payload of ``typename``.

    Args:
        typename: the type the consumer expects on this key.
        payload: the raw CDR bytes (with the 4-byte encapsulation header).
        schema: the type name the sender declared (the Zenoh encoding's schema, or an MCAP
            channel's schema name); ``None`` when there is none to check.

    Raises:
        ProtocolError: schema mismatch, payload too small or too large, unparseable bytes, or
            content that fails validation.
    """
    _check_known(typename)
    if schema is not None and schema != typename:
        raise ProtocolError(f"{typename}: payload declares schema {schema!r}")
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"{typename}: payload must be bytes, got {type(payload).__name__}")
    size = memoryview(payload).nbytes
    if size > MAX_PAYLOAD_BYTES[typename]:
        raise ProtocolError(f"{typename}: payload of {size} bytes exceeds the "
                            f"{MAX_PAYLOAD_BYTES[typename]}-byte limit")
    if size < 4:
        raise ProtocolError(f"{typename}: payload of {size} bytes is shorter than the CDR header")
    try:
        msg = _STORE.deserialize_cdr(bytes(payload), typename)
    except _PARSE_ERRORS as exc:
        raise ProtocolError(f"{typename}: malformed CDR: {type(exc).__name__}: {exc}") from exc
    validate(typename, msg)
    return msg


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

_NONFINITE_ALLOWED = frozenset({(POLICY_STEP, "raw_action")})
_TIME = "builtin_interfaces/msg/Time"


def _fail(typename: str, problem: str) -> None:
    raise ProtocolError(f"{typename}: {problem}")


def _check_finite_tree(root: str, typename: str, msg: Any, path: str) -> None:
    """Recursively require finite floats and valid time stamps in ``msg`` of ``typename``."""
    if typename == _TIME:
        if msg.sec < 0 or not 0 <= msg.nanosec < 1_000_000_000:
            _fail(root, f"{path or 'stamp'} = ({msg.sec} s, {msg.nanosec} ns) is not a valid "
                        "time stamp (sec >= 0, 0 <= nanosec < 1e9)")
        return
    for name, (kind, arg) in _fields(typename):
        value = getattr(msg, name)
        where = f"{path}.{name}" if path else name
        if (typename, name) in _NONFINITE_ALLOWED:
            continue
        if kind == Nodetype.BASE:
            if arg[0].startswith("float") and not math.isfinite(value):
                _fail(root, f"{where} = {value!r} is not finite")
        elif kind == Nodetype.NAME:
            _check_finite_tree(root, arg, value, where)
        else:
            (sub_kind, sub_arg), _ = arg
            if sub_kind == Nodetype.BASE:
                if sub_arg[0].startswith("float"):
                    values = np.asarray(value)
                    if not np.isfinite(values).all():
                        _fail(root, f"{where} holds non-finite values {values[~np.isfinite(values)][:3]}")
            elif sub_kind == Nodetype.NAME:
                for i, item in enumerate(value):
                    _check_finite_tree(root, sub_arg, item, f"{where}[{i}]")


def _check_enum(typename: str, msg: Any, name: str, prefix: str) -> None:
    allowed = _constants(typename, prefix)
    if getattr(msg, name) not in allowed:
        _fail(typename, f"{name} = {getattr(msg, name)} is not one of {sorted(allowed)} ({prefix}*)")


def _check_quaternion(typename: str, q: Any, where: str) -> None:
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if abs(norm - 1.0) > _QUAT_TOL:
        _fail(typename, f"{where} has norm {norm:.9g}, expected a unit quaternion")


def _validate_joint_state(typename: str, msg: Any) -> None:
    if tuple(msg.name) != JOINT_NAMES:
        _fail(typename, f"name = {list(msg.name)} must be the {N_JOINTS} FR3 joints {list(JOINT_NAMES)}")
    for name in ("position", "velocity"):
        if len(getattr(msg, name)) != N_JOINTS:
            _fail(typename, f"{name} has {len(getattr(msg, name))} values, expected {N_JOINTS}")
    if len(msg.effort) not in (0, N_JOINTS):
        _fail(typename, f"effort has {len(msg.effort)} values, expected 0 or {N_JOINTS}")


_IMAGE_BYTES_PER_PIXEL = {"32FC1": 4, "16UC1": 2, "mono8": 1, "mono16": 2, "rgb8": 3, "bgr8": 3,
                          "rgba8": 4, "bgra8": 4}


def _validate_image(typename: str, msg: Any) -> None:
    bpp = _IMAGE_BYTES_PER_PIXEL.get(msg.encoding)
    if bpp is None:
        _fail(typename, f"encoding {msg.encoding!r} is not one of {sorted(_IMAGE_BYTES_PER_PIXEL)}")
    for name in ("height", "width"):
        if not 1 <= getattr(msg, name) <= _MAX_IMAGE_SIDE:
            _fail(typename, f"{name} = {getattr(msg, name)} is outside 1..{_MAX_IMAGE_SIDE}")
    if msg.is_bigendian not in (0, 1):
        _fail(typename, f"is_bigendian = {msg.is_bigendian} must be 0 or 1")
    exact = msg.encoding == "32FC1"
    if (msg.step != msg.width * bpp) if exact else (msg.step < msg.width * bpp):
        _fail(typename, f"step = {msg.step} does not fit width {msg.width} × {bpp} bytes ({msg.encoding})")
    if len(msg.data) != msg.height * msg.step:
        _fail(typename, f"data has {len(msg.data)} bytes, expected height·step = {msg.height * msg.step}")
    if exact:
        depth = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(),
                              dtype=">f4" if msg.is_bigendian else "<f4")
        if np.any(np.isinf(depth)) or np.any(depth < 0):
            _fail(typename, "depth holds infinite or negative values (only NaN marks no return)")


_DISTORTION_LENGTHS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4, "": 0}


def _validate_camera_info(typename: str, msg: Any) -> None:
    for name in ("height", "width"):
        if not 1 <= getattr(msg, name) <= _MAX_IMAGE_SIDE:
            _fail(typename, f"{name} = {getattr(msg, name)} is outside 1..{_MAX_IMAGE_SIDE}")
    want = _DISTORTION_LENGTHS.get(msg.distortion_model)
    if want is None:
        _fail(typename, f"distortion_model {msg.distortion_model!r} is not one of {sorted(_DISTORTION_LENGTHS)}")
    if len(msg.d) != want:
        _fail(typename, f"d has {len(msg.d)} coefficients, {msg.distortion_model!r} needs {want}")
    k = np.asarray(msg.k)
    if not (k[0] > 0 and k[4] > 0 and k[8] == 1.0):
        _fail(typename, f"k = {k.tolist()} is not a camera matrix (fx > 0, fy > 0, k[8] = 1)")


def _validate_pose_stamped(typename: str, msg: Any) -> None:
    _check_quaternion(typename, msg.pose.orientation, "pose.orientation")


def _validate_tf(typename: str, msg: Any) -> None:
    for i, tr in enumerate(msg.transforms):
        if not tr.header.frame_id or not tr.child_frame_id:
            _fail(typename, f"transforms[{i}] needs a parent frame_id and a child_frame_id")
        _check_quaternion(typename, tr.transform.rotation, f"transforms[{i}].transform.rotation")


_POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _validate_pointcloud2(typename: str, msg: Any) -> None:
    if not msg.fields:
        _fail(typename, "has no fields")
    names = [f.name for f in msg.fields]
    if len(set(names)) != len(names):
        _fail(typename, f"duplicate field names {names}")
    formats, offsets = [], []
    for f in msg.fields:
        code = _POINT_FIELD_TYPES.get(f.datatype)
        if code is None or f.count < 1:
            _fail(typename, f"field {f.name!r} has datatype {f.datatype} / count {f.count}")
        if f.offset + np.dtype(code).itemsize * f.count > msg.point_step:
            _fail(typename, f"field {f.name!r} at offset {f.offset} overruns point_step {msg.point_step}")
        formats.append((">" if msg.is_bigendian else "<") + code if f.count == 1
                       else (f"({f.count},)" + (">" if msg.is_bigendian else "<") + code))
        offsets.append(f.offset)
    if msg.row_step != msg.point_step * msg.width:
        _fail(typename, f"row_step = {msg.row_step} != point_step·width = {msg.point_step * msg.width}")
    if len(msg.data) != msg.row_step * msg.height:
        _fail(typename, f"data has {len(msg.data)} bytes, expected row_step·height = {msg.row_step * msg.height}")
    if msg.width * msg.height == 0:
        return
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                          "itemsize": msg.point_step})
    except ValueError as exc:
        raise ProtocolError(f"{typename}: field layout is invalid: {exc}") from exc
    points = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dtype)
    for name, code in zip(names, (_POINT_FIELD_TYPES[f.datatype] for f in msg.fields)):
        if code.startswith("f") and not np.all(np.isfinite(points[name])):
            _fail(typename, f"field {name!r} holds non-finite values")


def _validate_runtime_status(typename: str, msg: Any) -> None:
    _check_enum(typename, msg, "state", "STATE_")
    _check_enum(POLICY_STEP, msg, "termination", "TERMINATION_")
    _check_enum(SAFETY_EVENT, msg, "fault_code", "RULE_")
    if not 0.0 <= msg.coverage <= 1.0:
        _fail(typename, f"coverage = {msg.coverage} is outside 0..1")


def _validate_arm_status(typename: str, msg: Any) -> None:
    _check_enum(typename, msg, "robot_mode", "MODE_")
    if not 0.0 <= msg.control_command_success_rate <= 1.0:
        _fail(typename, f"control_command_success_rate = {msg.control_command_success_rate} is outside 0..1")


def _validate_contact(typename: str, msg: Any) -> None:
    if msg.penetration < 0 or msg.force < 0:
        _fail(typename, f"penetration = {msg.penetration} m and force = {msg.force} N must be >= 0")


def _validate_policy_step(typename: str, msg: Any) -> None:
    _check_enum(typename, msg, "termination", "TERMINATION_")
    _check_quaternion(typename, msg.target_pose.orientation, "target_pose.orientation")
    if not 0.0 <= msg.coverage <= 1.0:
        _fail(typename, f"coverage = {msg.coverage} is outside 0..1")


def _validate_safety_event(typename: str, msg: Any) -> None:
    _check_enum(typename, msg, "rule", "RULE_")
    _check_enum(typename, msg, "reaction", "REACTION_")


_FDI_MIN, _FDI_MAX = 11, 48


def _validate_tooth_coverage(typename: str, msg: Any) -> None:
    ids = np.asarray(msg.tooth_ids, dtype=np.int64)
    cov = np.asarray(msg.coverage, dtype=np.float64)
    if not len(ids) == len(cov) == len(msg.centroids):
        _fail(typename, f"{len(ids)} tooth ids, {len(cov)} coverage values and {len(msg.centroids)} "
                        "centroids must match")
    if np.any((ids < _FDI_MIN) | (ids > _FDI_MAX)) or len(np.unique(ids)) != len(ids):
        _fail(typename, f"tooth_ids {ids.tolist()} must be distinct FDI numbers {_FDI_MIN}..{_FDI_MAX}")
    scalars = np.array([msg.c_teeth, msg.c_adj_gum, msg.avg_coverage], dtype=np.float64)
    if np.any((cov < 0) | (cov > 1)) or np.any((scalars < 0) | (scalars > 1)):
        _fail(typename, f"coverage {cov.tolist()}, c_teeth {msg.c_teeth}, c_adj_gum {msg.c_adj_gum} and "
                        f"avg_coverage {msg.avg_coverage} must lie in 0..1")


def _check_voxel_indices(typename: str, name: str, flat: np.ndarray, n_voxels: int) -> None:
    if flat.size > 1 and not np.all(flat[1:] > flat[:-1]):
        bad = int(np.argmax(flat[1:] <= flat[:-1]))
        _fail(typename, f"{name} indices must be strictly ascending: [{bad}] = {int(flat[bad])}, "
                        f"[{bad + 1}] = {int(flat[bad + 1])}")
    if flat.size and int(flat[-1]) >= n_voxels:
        _fail(typename, f"{name} index {int(flat[-1])} is outside the grid of {n_voxels} voxels")


def _validate_memory_voxels(typename: str, msg: Any) -> None:
    shape = [int(n) for n in msg.shape]
    if len(shape) != 3 or min(shape) < 1:
        _fail(typename, f"shape = {shape} must be 3 voxel counts >= 1")
    if not msg.voxel_size > 0:
        _fail(typename, f"voxel_size = {msg.voxel_size} m must be > 0")
    n_voxels = shape[0] * shape[1] * shape[2]
    occupied = np.asarray(msg.occupied, dtype=np.int64)
    frontier = np.asarray(msg.frontier, dtype=np.int64)
    _check_voxel_indices(typename, "occupied", occupied, n_voxels)
    _check_voxel_indices(typename, "frontier", frontier, n_voxels)
    both = np.intersect1d(occupied, frontier, assume_unique=True)
    if both.size:
        _fail(typename, f"{both.size} voxels are both occupied and frontier (first: {int(both[0])})")


_VALIDATORS: Mapping[str, Callable[[str, Any], None]] = {
    JOINT_STATE: _validate_joint_state,
    IMAGE: _validate_image,
    CAMERA_INFO: _validate_camera_info,
    POSE_STAMPED: _validate_pose_stamped,
    TF_MESSAGE: _validate_tf,
    POINT_CLOUD2: _validate_pointcloud2,
    RUNTIME_STATUS: _validate_runtime_status,
    ARM_STATUS: _validate_arm_status,
    CONTACT_EVENT: _validate_contact,
    POLICY_STEP: _validate_policy_step,
    SAFETY_EVENT: _validate_safety_event,
    TOOTH_COVERAGE: _validate_tooth_coverage,
    MEMORY_VOXELS: _validate_memory_voxels,
}


def validate(typename: str, msg: Any) -> None:
    """Check ``msg`` against the rules of :func:`decode` (finiteness first, then the type's own).

    Raises:
        ProtocolError: naming the type, the field and the problem.
    """
    _check_known(typename)
    if getattr(msg, "__msgtype__", None) != typename:
        raise ProtocolError(f"{typename}: got a {getattr(msg, '__msgtype__', type(msg).__name__)}")
    try:
        _check_finite_tree(typename, typename, msg, "")
        check = _VALIDATORS.get(typename)
        if check is not None:
            check(typename, msg)
    except ProtocolError:
        raise
    except (AttributeError, TypeError, IndexError, ValueError, KeyError) as exc:
        # a field of the wrong type or size (only possible for messages built in-process)
        raise ProtocolError(f"{typename}: malformed field: {type(exc).__name__}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# Builders and extractors
# --------------------------------------------------------------------------------------------

_Time = msg_class("builtin_interfaces/msg/Time")
_Header = msg_class("std_msgs/msg/Header")


def time_msg(stamp_ns: int) -> Any:
    """``builtin_interfaces/Time`` of an int-nanosecond stamp (>= 0)."""
    stamp_ns = int(stamp_ns)
    if not 0 <= stamp_ns < 2**31 * 1_000_000_000:
        raise ProtocolError(f"stamp {stamp_ns} ns is outside 0 .. 2^31 s")
    return _Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def stamp_ns(stamped: Any) -> int:
    """Int nanoseconds of a ``Time``, a ``Header`` or any message with a ``header``."""
    t = getattr(stamped, "header", stamped)
    t = getattr(t, "stamp", t)
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def header(stamp: int, frame_id: str) -> Any:
    """``std_msgs/Header`` with ``stamp`` (int ns) and ``frame_id``."""
    return _Header(stamp=time_msg(stamp), frame_id=str(frame_id))


def _as_float_vector(name: str, values: Any, length: int) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (length,):
        raise ProtocolError(f"{name} has shape {np.shape(values)}, expected ({length},)")
    return arr.copy()


def joint_state(stamp: int, q: Any, dq: Any, effort: Any | None = None,
                names: Sequence[str] = JOINT_NAMES) -> Any:
    """``sensor_msgs/JointState`` of the arm.

    Args:
        stamp: int ns. q: (7,) rad. dq: (7,) rad/s. effort: (7,) N·m or None (sent empty).
    """
    msg = msg_class(JOINT_STATE)(
        header=header(stamp, ""), name=list(names),
        position=_as_float_vector("q", q, N_JOINTS), velocity=_as_float_vector("dq", dq, N_JOINTS),
        effort=(np.zeros(0) if effort is None else _as_float_vector("effort", effort, N_JOINTS)))
    validate(JOINT_STATE, msg)
    return msg


def joint_state_arrays(msg: Any) -> tuple[int, np.ndarray, np.ndarray]:
    """``(stamp ns, q (7,) rad, dq (7,) rad/s)`` of a validated JointState (copies)."""
    return (stamp_ns(msg), np.array(msg.position, dtype=np.float64),
            np.array(msg.velocity, dtype=np.float64))


def depth_image(stamp: int, depth: Any, frame_id: str = "scanner") -> Any:
    """``sensor_msgs/Image`` 32FC1 of a depth map.

    Args:
        depth: (H, W) float32 metres along the optical axis, NaN = no return.
    """
    arr = np.asarray(depth)
    if arr.ndim != 2 or arr.dtype != np.float32:
        raise ProtocolError(f"depth must be a (H, W) float32 array, got {arr.shape} {arr.dtype}")
    height, width = arr.shape
    data = np.frombuffer(np.ascontiguousarray(arr, dtype="<f4").tobytes(), dtype=np.uint8)
    msg = msg_class(IMAGE)(header=header(stamp, frame_id), height=height, width=width,
                           encoding="32FC1", is_bigendian=0, step=width * 4, data=data)
    validate(IMAGE, msg)
    return msg


def depth_array(msg: Any) -> tuple[int, np.ndarray]:
    """``(stamp ns, depth (H, W) float32 m)`` of a validated 32FC1 Image (a writable copy)."""
    if msg.encoding != "32FC1":
        raise ProtocolError(f"{IMAGE}: encoding {msg.encoding!r} is not a 32FC1 depth image")
    raw = np.asarray(msg.data, dtype=np.uint8).tobytes()
    depth = np.frombuffer(raw, dtype=">f4" if msg.is_bigendian else "<f4")
    return stamp_ns(msg), depth.astype(np.float32).reshape(msg.height, msg.width)


def camera_info(stamp: int, K: Any, width: int, height: int, frame_id: str = "scanner") -> Any:
    """``sensor_msgs/CameraInfo`` of an undistorted pinhole camera.

    Args:
        K: (3, 3) intrinsics in pixels. width, height: image size in pixels.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ProtocolError(f"K has shape {K.shape}, expected (3, 3)")
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg = make(CAMERA_INFO, header=header(stamp, frame_id), height=int(height), width=int(width),
               distortion_model="plumb_bob", d=np.zeros(5), k=K.reshape(9).copy(),
               r=np.eye(3).reshape(9), p=P.reshape(12))
    validate(CAMERA_INFO, msg)
    return msg


def camera_info_arrays(msg: Any) -> tuple[int, np.ndarray, int, int]:
    """``(stamp ns, K (3, 3) px, width px, height px)`` of a validated CameraInfo."""
    return stamp_ns(msg), np.array(msg.k, dtype=np.float64).reshape(3, 3), int(msg.width), int(msg.height)


def _check_transform(T: Any) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ProtocolError(f"transform must be a finite (4, 4) array, got shape {T.shape}")
    R = T[:3, :3]
    if (not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9)
            or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0):
        raise ProtocolError(f"transform is not a rigid motion (rotation block orthonormal, "
                            f"last row [0 0 0 1]): {T.tolist()}")
    return T


def pose_msg(T: Any) -> Any:
    """``geometry_msgs/Pose`` of a rigid transform T (4, 4)."""
    T = _check_transform(T)
    x, y, z, w = quat_xyzw_from_matrix(T[:3, :3])
    point = msg_class("geometry_msgs/msg/Point")(x=T[0, 3], y=T[1, 3], z=T[2, 3])
    quat = msg_class("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w)
    return msg_class("geometry_msgs/msg/Pose")(position=point, orientation=quat)


def pose_stamped(stamp: int, T: Any, frame_id: str = "world") -> Any:
    """``geometry_msgs/PoseStamped`` of ``T_frame_pose`` (4, 4), m."""
    msg = msg_class(POSE_STAMPED)(header=header(stamp, frame_id), pose=pose_msg(T))
    validate(POSE_STAMPED, msg)
    return msg


def pose_matrix(msg: Any) -> np.ndarray:
    """(4, 4) transform of a PoseStamped or Pose (position in m)."""
    pose = getattr(msg, "pose", msg)
    o, p = pose.orientation, pose.position
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat_xyzw([o.x, o.y, o.z, o.w])
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def tf_message(transforms: Iterable[tuple[int, str, str, Any]]) -> Any:
    """``tf2_msgs/TFMessage`` of ``(stamp ns, parent, child, T_parent_child (4, 4))`` items."""
    items = []
    for stamp, parent, child, T in transforms:
        T = _check_transform(T)
        x, y, z, w = quat_xyzw_from_matrix(T[:3, :3])
        tr = msg_class("geometry_msgs/msg/Transform")(
            translation=msg_class("geometry_msgs/msg/Vector3")(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=msg_class("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w))
        items.append(msg_class("geometry_msgs/msg/TransformStamped")(
            header=header(stamp, parent), child_frame_id=str(child), transform=tr))
    msg = msg_class(TF_MESSAGE)(transforms=items)
    validate(TF_MESSAGE, msg)
    return msg


def tf_transforms(msg: Any) -> list[tuple[int, str, str, np.ndarray]]:
    """The ``(stamp ns, parent, child, T_parent_child (4, 4))`` items of a TFMessage."""
    out = []
    for tr in msg.transforms:
        t, r = tr.transform.translation, tr.transform.rotation
        T = np.eye(4)
        T[:3, :3] = matrix_from_quat_xyzw([r.x, r.y, r.z, r.w])
        T[:3, 3] = [t.x, t.y, t.z]
        out.append((stamp_ns(tr), tr.header.frame_id, tr.child_frame_id, T))
    return out


def pointcloud2(stamp: int, points: Any, frame_id: str = "world",
                extra: Mapping[str, Any] | None = None) -> Any:
    """Unorganized ``sensor_msgs/PointCloud2`` with float32 fields x, y, z and ``extra``.

    Args:
        points: (N, 3) float32 m. extra: field name → (N,) values stored as float32
            (e.g. ``{"coverage": c}``).
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ProtocolError(f"points has shape {pts.shape}, expected (N, 3)")
    n = pts.shape[0]
    columns = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    for name, values in (extra or {}).items():
        values = np.asarray(values).reshape(-1)
        if name in columns or values.shape != (n,):
            raise ProtocolError(f"extra field {name!r} has shape {values.shape}, expected ({n},) "
                                "and a name other than x, y, z")
        columns[name] = values
    PointField = msg_class("sensor_msgs/msg/PointField")
    fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, name in enumerate(columns)]
    table = np.stack([np.asarray(v, dtype="<f4") for v in columns.values()], axis=1)
    step = 4 * len(columns)
    msg = msg_class(POINT_CLOUD2)(
        header=header(stamp, frame_id), height=1, width=n, fields=fields, is_bigendian=False,
        point_step=step, row_step=step * n,
        data=np.frombuffer(np.ascontiguousarray(table).tobytes(), dtype=np.uint8), is_dense=True)
    validate(POINT_CLOUD2, msg)
    return msg


def pointcloud2_arrays(msg: Any) -> tuple[int, np.ndarray, dict[str, np.ndarray]]:
    """``(stamp ns, points (N, 3) float32 m, {extra field: (N,) float32})`` of a PointCloud2
    whose fields are single float32 values."""
    names = [f.name for f in msg.fields]
    if any(f.datatype != 7 or f.count != 1 for f in msg.fields) or names[:3] != ["x", "y", "z"]:
        raise ProtocolError(f"{POINT_CLOUD2}: fields {names} are not float32 x, y, z, …")
    dtype = np.dtype({"names": names, "formats": [">f4" if msg.is_bigendian else "<f4"] * len(names),
                      "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    table = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dtype)
    points = np.stack([table[a].astype(np.float32) for a in ("x", "y", "z")], axis=1)
    return stamp_ns(msg), points, {n: table[n].astype(np.float32) for n in names[3:]}


@dataclass(frozen=True)
class ToothCoverage:
    """The twin evaluator's per-tooth coverage (``ToothCoverage.msg``, on :attr:`Keys.tooth_coverage`).

    Attributes:
        stamp_ns: int ns, capture time of the scored step's depth frame.
        step_index: decision steps scored so far.
        tooth_ids: (K,) FDI numbers 11..48, distinct. coverage: (K,) 0..1, same order.
        centroids: (K, 3) m, each tooth's reference-surface centroid in world.
        c_teeth, c_adj_gum, avg_coverage: 0..1 (c̄ = ½(c_teeth + c_adj_gum)). tau_cov: m.
    """

    stamp_ns: int
    step_index: int
    tooth_ids: np.ndarray
    coverage: np.ndarray
    centroids: np.ndarray
    c_teeth: float
    c_adj_gum: float
    avg_coverage: float
    tau_cov: float


def _f32(value: Any) -> float:
    """``value`` rounded to float32 (what a float32 field carries), as a Python float."""
    return float(np.float32(value))


def tooth_coverage(tc: ToothCoverage) -> Any:
    """The validated ``ToothCoverage`` message (frame_id = world) of ``tc``.

    Raises:
        ProtocolError: unequal lengths, tooth ids outside 11..48 or repeated, coverage outside
            0..1, non-finite values.
    """
    Point = msg_class("geometry_msgs/msg/Point")
    centroids = np.asarray(tc.centroids, dtype=np.float64).reshape(-1, 3)
    msg = msg_class(TOOTH_COVERAGE)(
        header=header(tc.stamp_ns, "world"), step_index=int(tc.step_index),
        tooth_ids=np.asarray(tc.tooth_ids).astype(np.uint8),
        coverage=np.asarray(tc.coverage, dtype=np.float32).reshape(-1),
        centroids=[Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in centroids],
        c_teeth=_f32(tc.c_teeth), c_adj_gum=_f32(tc.c_adj_gum), avg_coverage=_f32(tc.avg_coverage),
        tau_cov=_f32(tc.tau_cov))
    if not np.array_equal(np.asarray(msg.tooth_ids, dtype=np.int64), np.asarray(tc.tooth_ids).astype(np.int64)):
        raise ProtocolError(f"{TOOTH_COVERAGE}: tooth_ids {np.asarray(tc.tooth_ids).tolist()} do not fit uint8")
    validate(TOOTH_COVERAGE, msg)
    return msg


def tooth_coverage_arrays(msg: Any) -> ToothCoverage:
    """The :class:`ToothCoverage` of a validated ``ToothCoverage`` message (float64 copies)."""
    return ToothCoverage(
        stamp_ns(msg), int(msg.step_index), np.asarray(msg.tooth_ids, dtype=np.int64),
        np.asarray(msg.coverage, dtype=np.float64),
        np.array([[p.x, p.y, p.z] for p in msg.centroids], dtype=np.float64).reshape(-1, 3),
        float(msg.c_teeth), float(msg.c_adj_gum), float(msg.avg_coverage), float(msg.tau_cov))


def encode_tooth_coverage(tc: ToothCoverage) -> bytes:
    """CDR bytes of ``tc`` (:func:`tooth_coverage` then :func:`encode`); raises ProtocolError."""
    return encode(TOOTH_COVERAGE, tooth_coverage(tc))


def decode_tooth_coverage(payload: bytes | bytearray | memoryview, schema: str | None = None) -> ToothCoverage:
    """:func:`decode` a ``ToothCoverage`` payload into a :class:`ToothCoverage`; raises ProtocolError."""
    return tooth_coverage_arrays(decode(TOOTH_COVERAGE, payload, schema))


@dataclass(frozen=True)
class MemoryVoxels:
    """The memory's occupied and frontier voxels (``MemoryVoxels.msg``, on :attr:`Keys.memory_voxels`).

    Attributes:
        stamp_ns: int ns, capture time of the newest frame in the memory.
        step_index: decision steps taken so far.
        origin: (3,) m, world position of the grid's minimum corner. voxel_size: m.
        shape: (nx, ny, nz) voxel counts.
        occupied, frontier: (n,) / (m,) int64 flat C-order indices ``(i·ny + j)·nz + k``, ascending.
    """

    stamp_ns: int
    step_index: int
    origin: np.ndarray
    voxel_size: float
    shape: tuple[int, int, int]
    occupied: np.ndarray
    frontier: np.ndarray

    def ijk(self, which: str) -> np.ndarray:
        """(n, 3) int64 voxel indices of ``which`` (``"occupied"`` or ``"frontier"``)."""
        flat = {"occupied": self.occupied, "frontier": self.frontier}[which]
        return np.stack(np.unravel_index(flat, self.shape), axis=1).astype(np.int64).reshape(-1, 3)

    def centres(self, which: str) -> np.ndarray:
        """(n, 3) float64 m world centres of the ``which`` voxels."""
        return self.origin + (self.ijk(which) + 0.5) * self.voxel_size


def memory_voxels(stamp: int, step_index: int, origin: Any, voxel_size: float, shape: Sequence[int],
                  occupied: Any, frontier: Any, frame_id: str = "world") -> Any:
    """The validated ``MemoryVoxels`` message of a grid and its voxel sets.

    Args:
        stamp: int ns. origin: (3,) m, the grid's minimum corner in world. voxel_size: m.
        shape: (nx, ny, nz). occupied, frontier: flat C-order voxel indices, ascending, disjoint.

    Raises:
        ProtocolError: as :func:`decode` (bad shape or size, indices out of the grid, unsorted,
            repeated or in both sets, non-finite origin).
    """
    o = _as_float_vector("origin", origin, 3)
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 1 or max(shape) >= 2**32:
        raise ProtocolError(f"{MEMORY_VOXELS}: shape = {list(shape)} must be 3 voxel counts 1..2^32-1")
    index_lists = []
    for name, values in (("occupied", occupied), ("frontier", frontier)):
        flat = np.asarray(values).reshape(-1)
        if flat.size and (flat.dtype.kind not in "iu" or flat.min() < 0 or flat.max() >= 2**32):
            raise ProtocolError(f"{MEMORY_VOXELS}: {name} must be non-negative integer indices below 2^32")
        index_lists.append(flat.astype(np.uint32))
    msg = msg_class(MEMORY_VOXELS)(
        header=header(stamp, frame_id), step_index=int(step_index),
        origin=msg_class("geometry_msgs/msg/Point")(x=o[0], y=o[1], z=o[2]),
        voxel_size=float(voxel_size), shape=np.asarray(shape, dtype=np.uint32),
        occupied=index_lists[0], frontier=index_lists[1])
    validate(MEMORY_VOXELS, msg)
    return msg


def memory_voxels_arrays(msg: Any) -> MemoryVoxels:
    """The :class:`MemoryVoxels` of a validated ``MemoryVoxels`` message (copies)."""
    return MemoryVoxels(
        stamp_ns(msg), int(msg.step_index), np.array([msg.origin.x, msg.origin.y, msg.origin.z]),
        float(msg.voxel_size), tuple(int(n) for n in msg.shape),
        np.asarray(msg.occupied, dtype=np.int64), np.asarray(msg.frontier, dtype=np.int64))
