"""The robot interface of the FR3 driver: exactly the pylibfranka calls it uses, and three robots.

:class:`RobotInterface` and :class:`ActiveControl` describe the subset of pylibfranka the driver
(:mod:`oralscan.drivers.fr3.driver`) calls, with plain Python / NumPy types in place of the
pybind11 ones:

==============================================  ===============================================
pylibfranka                                     here
==============================================  ===============================================
``Robot(ip, RealtimeConfig)``                   :class:`PylibfrankaRobot` ``(ip, realtime=…)``
``robot.read_once() -> RobotState``             ``read_once() -> RobotState`` (ours)
``robot.start_joint_position_control(mode)``    ``start_joint_position_control()`` (the mode is
                                                fixed when the adapter is built)
``control.readOnce() -> (RobotState, Duration)``  ``readOnce() -> (RobotState, period s)``
``control.writeOnce(JointPositions(q))``        ``writeOnce(q (7,) rad, motion_finished=False)``
``robot.set_collision_behavior(4 arrays)``      same arguments, sequences of floats
``robot.set_load(mass, F_x_Cload, inertia)``    same
``robot.automatic_error_recovery()``            same
``robot.stop()``                                same
==============================================  ===============================================

libfranka's exceptions become :class:`RobotError` subclasses (:class:`RobotControlError` for
``ControlException`` — a reflex or aborted motion, :class:`RobotNetworkError`,
:class:`RobotRealtimeError`, :class:`RobotCommandError` for ``CommandException`` /
``InvalidOperationException``), so the driver never imports pylibfranka.

Implementations:

- :class:`PylibfrankaRobot`: the real arm; imports pylibfranka lazily (only when built), so this
  package works where pylibfranka is not installed.
- :class:`SimulatedRobot`: libfranka's behaviour around a simulated arm — the command checks of
  the control box (:class:`CommandMonitor`: position limits, position-dependent velocity limits,
  acceleration and jerk of the 1 kHz command stream, a violation aborts the motion with a
  reflex on the next read, as on the robot), reflex and network fault injection, error recovery,
  wall-clock pacing (``realtime=True``: each read waits for the next 1 ms tick, like the robot)
  or free running. Subclasses supply the arm: :class:`FakeRobot` (ideal tracking, records every
  command; for tests and fault injection) and the twin's
  :class:`oralscan.sim_twin.mujoco_robot.MujocoRobot` (the MuJoCo world).

All arrays are ``(7,)`` float64 in joint order ``fr3_joint1`` … ``fr3_joint7``, SI units; robot
time stamps are int nanoseconds of the robot's own clock.
"""

from __future__ import annotations

import abc
import collections
import enum
import importlib
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np

from oralscan.drivers.fr3 import limits as fr3
from oralscan.drivers.fr3.otg import LIBFRANKA_DT

__all__ = [
    "RobotMode", "RobotState", "RobotError", "RobotControlError", "RobotNetworkError",
    "RobotRealtimeError", "RobotCommandError", "ActiveControl", "RobotInterface",
    "PylibfrankaRobot", "parse_errors", "CommandMonitor", "Pacer", "SimulatedRobot", "FakeRobot",
]


class RobotMode(enum.IntEnum):
    """libfranka's ``RobotMode``; values are the ``MODE_*`` constants of ``ArmStatus.msg``."""

    OTHER = 0
    IDLE = 1
    MOVE = 2
    GUIDING = 3
    REFLEX = 4
    USER_STOPPED = 5
    AUTOMATIC_ERROR_RECOVERY = 6


#: pylibfranka ``RobotMode`` member names → ours
_MODE_BY_NAME = {
    "Other": RobotMode.OTHER, "Idle": RobotMode.IDLE, "Move": RobotMode.MOVE,
    "Guiding": RobotMode.GUIDING, "Reflex": RobotMode.REFLEX, "UserStopped": RobotMode.USER_STOPPED,
    "AutomaticErrorRecovery": RobotMode.AUTOMATIC_ERROR_RECOVERY,
}


@dataclass(frozen=True)
class RobotState:
    """The part of libfranka's ``RobotState`` the driver uses.

    Attributes:
        q: (7,) rad measured joint positions.
        q_d: (7,) rad desired joint positions (the last command); a motion starts from here.
        dq: (7,) rad/s measured joint velocities.
        tau_J: (7,) N m measured link-side joint torques.
        time_ns: robot clock (int ns; libfranka ``RobotState.time``, 1 ms resolution).
        robot_mode: the robot's mode.
        current_errors: names of the libfranka error flags that are set now.
        control_command_success_rate: fraction (0..1) of the last 100 commands that arrived.
        tau_ext_hat_filtered: (7,) N m estimated external joint torques (filtered).
        O_F_ext_hat_K: (6,) estimated external wrench (force N, torque N m) acting on the
            stiffness frame K, expressed in the base frame O.
        K_F_ext_hat_K: (6,) the same wrench expressed in K.
    """

    q: np.ndarray
    q_d: np.ndarray
    dq: np.ndarray
    tau_J: np.ndarray
    time_ns: int
    robot_mode: RobotMode
    current_errors: tuple[str, ...]
    control_command_success_rate: float
    tau_ext_hat_filtered: np.ndarray = field(default_factory=lambda: np.zeros(7))
    O_F_ext_hat_K: np.ndarray = field(default_factory=lambda: np.zeros(6))
    K_F_ext_hat_K: np.ndarray = field(default_factory=lambda: np.zeros(6))


class RobotError(RuntimeError):
    """A libfranka exception. ``errors``: the error flags it names (may be empty)."""

    def __init__(self, message: str, errors: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.errors: tuple[str, ...] = tuple(errors)


class RobotControlError(RobotError):
    """``ControlException``: the motion was aborted (a reflex); the active control is over."""


class RobotNetworkError(RobotError):
    """``NetworkException``: the connection to the control box failed or timed out."""


class RobotRealtimeError(RobotError):
    """``RealtimeException``: real-time scheduling was required but is not available."""


class RobotCommandError(RobotError):
    """``CommandException`` / ``InvalidOperationException``: a command was refused."""


class ActiveControl(Protocol):
    """A running joint position control (pylibfranka ``ActiveControlBase``)."""

    def readOnce(self) -> tuple[RobotState, float]:  # noqa: N802 (pylibfranka's name)
        """Wait for the next robot state: ``(state, seconds since the previous read)``.

        Raises:
            RobotControlError: the motion was aborted (reflex); RobotNetworkError.
        """

    def writeOnce(self, q: np.ndarray, motion_finished: bool = False) -> None:  # noqa: N802
        """Command joint positions ``q`` (7,) rad for the next cycle; ``motion_finished`` ends
        the motion after this command."""


class RobotInterface(Protocol):
    """The pylibfranka ``Robot`` calls the FR3 driver makes."""

    def read_once(self) -> RobotState:
        """The current state while no control runs (blocks until the next state)."""

    def start_joint_position_control(self) -> ActiveControl:
        """Start external joint position control; raises RobotControlError /
        RobotCommandError when the robot cannot move (e.g. in reflex)."""

    def set_collision_behavior(self, lower_torque_thresholds: Sequence[float],
                               upper_torque_thresholds: Sequence[float],
                               lower_force_thresholds: Sequence[float],
                               upper_force_thresholds: Sequence[float]) -> None:
        """Collision thresholds: torques (7,) N m, forces/moments (6,) N, N m."""

    def set_load(self, load_mass: float, F_x_Cload: Sequence[float],  # noqa: N803
                 load_inertia: Sequence[float]) -> None:
        """Payload: mass kg, centre of mass (3,) m in the flange frame, inertia (9,) kg m²
        column-major about the centre of mass."""

    def automatic_error_recovery(self) -> None:
        """Clear a reflex / error state (raises RobotCommandError if that fails)."""

    def stop(self) -> None:
        """Stop any running motion."""


def parse_errors(text: str) -> tuple[str, ...]:
    """Error flag names of libfranka's ``str(Errors)`` (``["a", "b"]``, ``[a, b]`` or ``{a, b}``)."""
    body = text.strip().strip("[]{}")
    return tuple(name.strip().strip('"').strip() for name in body.split(",") if name.strip().strip('"'))


# ---------------------------------------------------------------------------------------------
# The real arm
# ---------------------------------------------------------------------------------------------

_CONTROLLER_MODES = {"joint_impedance": "JointImpedance", "cartesian_impedance": "CartesianImpedance"}
# pylibfranka exception class name → ours, most specific first
_EXCEPTIONS = (
    ("ControlException", RobotControlError), ("NetworkException", RobotNetworkError),
    ("RealtimeException", RobotRealtimeError), ("CommandException", RobotCommandError),
    ("InvalidOperationException", RobotCommandError), ("FrankaException", RobotError),
)


def _import_pylibfranka() -> Any:
    try:
        return importlib.import_module("pylibfranka")
    except ImportError as exc:
        raise ImportError("pylibfranka is not installed: install Franka's Python bindings "
                          "(PyPI 'pylibfranka', matching the robot's system version) to drive a "
                          f"real FR3 ({exc})") from exc


class _Translator:
    """Maps pylibfranka exceptions onto :class:`RobotError` subclasses."""

    def __init__(self, module: Any) -> None:
        pairs = [(getattr(module, name), ours) for name, ours in _EXCEPTIONS if hasattr(module, name)]
        self.classes = tuple(cls for cls, _ in pairs)
        self._pairs = pairs

    def error(self, what: str, exc: BaseException) -> RobotError:
        ours = next(o for cls, o in self._pairs if isinstance(exc, cls))
        text = str(exc)
        start = text.find("[")
        errors = parse_errors(text[start:text.find("]", start) + 1]) if start >= 0 else ()
        return ours(f"{what}: {text}", errors)


class _PylibfrankaControl:
    """Wraps a pylibfranka active control (see :class:`ActiveControl`)."""

    def __init__(self, robot: "PylibfrankaRobot", control: Any) -> None:
        self._robot = robot
        self._control = control
        self._JointPositions = robot.module.JointPositions

    def readOnce(self) -> tuple[RobotState, float]:  # noqa: N802
        try:
            state, period = self._control.readOnce()
            return self._robot.convert_state(state), float(period.to_sec())
        except self._robot.translator.classes as exc:
            raise self._robot.translator.error("readOnce", exc) from exc

    def writeOnce(self, q: np.ndarray, motion_finished: bool = False) -> None:  # noqa: N802
        command = self._JointPositions([float(x) for x in q])
        command.motion_finished = bool(motion_finished)
        try:
            self._control.writeOnce(command)
        except self._robot.translator.classes as exc:
            raise self._robot.translator.error("writeOnce", exc) from exc


class PylibfrankaRobot:
    """The real FR3 through pylibfranka (imported here, lazily).

    Args:
        robot_ip: the control box's FCI address.
        realtime: ``RealtimeConfig.kEnforce`` (needs a PREEMPT_RT kernel) if True, else kIgnore.
        controller_mode: ``joint_impedance`` or ``cartesian_impedance`` (libfranka's internal
            controller that tracks the joint position commands).
        module: the pylibfranka module (default: ``import pylibfranka``).

    Raises:
        ImportError: pylibfranka is not installed. RobotNetworkError: no connection.
        RobotRealtimeError: ``realtime=True`` without a real-time kernel.
    """

    def __init__(self, robot_ip: str, *, realtime: bool = True,
                 controller_mode: str = "joint_impedance", module: Any = None) -> None:
        if controller_mode not in _CONTROLLER_MODES:
            raise ValueError(f"controller_mode {controller_mode!r} must be one of {sorted(_CONTROLLER_MODES)}")
        self.module = fr = module if module is not None else _import_pylibfranka()
        self.translator = _Translator(fr)
        self._mode = getattr(fr.ControllerMode, _CONTROLLER_MODES[controller_mode])
        config = fr.RealtimeConfig.kEnforce if realtime else fr.RealtimeConfig.kIgnore
        try:
            self._robot = fr.Robot(robot_ip, config)
        except self.translator.classes as exc:
            raise self.translator.error(f"connect to {robot_ip}", exc) from exc

    def convert_state(self, state: Any) -> RobotState:
        """Our :class:`RobotState` of a pylibfranka ``RobotState``."""
        return RobotState(
            q=np.array(state.q, dtype=float), q_d=np.array(state.q_d, dtype=float),
            dq=np.array(state.dq, dtype=float), tau_J=np.array(state.tau_J, dtype=float),
            time_ns=int(round(float(state.time.to_sec()) * 1e9)),
            robot_mode=_MODE_BY_NAME.get(getattr(state.robot_mode, "name", ""), RobotMode.OTHER),
            current_errors=parse_errors(str(state.current_errors)),
            control_command_success_rate=float(state.control_command_success_rate),
            tau_ext_hat_filtered=np.array(state.tau_ext_hat_filtered, dtype=float),
            O_F_ext_hat_K=np.array(state.O_F_ext_hat_K, dtype=float),
            K_F_ext_hat_K=np.array(state.K_F_ext_hat_K, dtype=float))

    def _call(self, what: str, fn, *args) -> Any:
        try:
            return fn(*args)
        except self.translator.classes as exc:
            raise self.translator.error(what, exc) from exc

    def read_once(self) -> RobotState:
        return self.convert_state(self._call("read_once", self._robot.read_once))

    def start_joint_position_control(self) -> ActiveControl:
        control = self._call("start_joint_position_control", self._robot.start_joint_position_control,
                             self._mode)
        return _PylibfrankaControl(self, control)

    def set_collision_behavior(self, lower_torque_thresholds, upper_torque_thresholds,
                               lower_force_thresholds, upper_force_thresholds) -> None:
        self._call("set_collision_behavior", self._robot.set_collision_behavior,
                   list(lower_torque_thresholds), list(upper_torque_thresholds),
                   list(lower_force_thresholds), list(upper_force_thresholds))

    def set_load(self, load_mass, F_x_Cload, load_inertia) -> None:  # noqa: N803
        self._call("set_load", self._robot.set_load, float(load_mass), list(F_x_Cload), list(load_inertia))

    def automatic_error_recovery(self) -> None:
        self._call("automatic_error_recovery", self._robot.automatic_error_recovery)

    def stop(self) -> None:
        self._call("stop", self._robot.stop)


# ---------------------------------------------------------------------------------------------
# Simulated arms
# ---------------------------------------------------------------------------------------------

class CommandMonitor:
    """The FR3 control box's checks of a joint position command stream, by finite differences.

    Each command ``q_k`` (sent every ``dt``) is checked against the position limits; its velocity
    ``(q_k - q_{k-1})/dt`` against libfranka's position-dependent velocity limits at both ends of
    the step; acceleration and jerk (second and third differences) against 10 rad/s² and
    5000 rad/s³. A stream starts at rest at the position given to :meth:`reset`.

    Args:
        dt: s, command period.
        rtol: relative slack on every limit (floating-point rounding only).
    """

    def __init__(self, dt: float = LIBFRANKA_DT, rtol: float = 1e-6) -> None:
        self.dt = float(dt)
        self._slack = 1.0 + float(rtol)
        self._q = self._v = self._a = None

    def reset(self, q: np.ndarray) -> None:
        """Start a stream at rest at ``q`` (7,) rad."""
        self._q = np.array(q, dtype=float)
        self._v = np.zeros(7)
        self._a = np.zeros(7)

    def check(self, q: np.ndarray) -> tuple[str, ...]:
        """libfranka error flags ``q`` (7,) rad would raise (empty if none); accepted commands
        become the new reference, rejected ones do not."""
        if self._q is None:
            raise RuntimeError("CommandMonitor.reset(q) must be called before check")
        dt, s = self.dt, self._slack
        v = (q - self._q) / dt
        a = (v - self._v) / dt
        j = (a - self._a) / dt
        errors = []
        if np.any(q < fr3.Q_MIN - 1e-9) or np.any(q > fr3.Q_MAX + 1e-9):
            errors.append("joint_motion_generator_position_limits_violation")
        else:
            lo0, hi0 = fr3.velocity_limits(self._q)
            lo1, hi1 = fr3.velocity_limits(q)
            lo, hi = np.maximum(lo0, lo1) * s - 1e-9, np.minimum(hi0, hi1) * s + 1e-9
            if np.any(v < lo) or np.any(v > hi):
                errors.append("joint_motion_generator_velocity_limits_violation")
        if np.any(np.abs(a) > fr3.DDQ_MAX * s):
            errors.append("joint_motion_generator_velocity_discontinuity")
        if np.any(np.abs(j) > fr3.DDDQ_MAX * s):
            errors.append("joint_motion_generator_acceleration_discontinuity")
        if not errors:
            self._q, self._v, self._a = np.array(q, dtype=float), v, a
        return tuple(errors)

    @property
    def velocity(self) -> np.ndarray:
        """(7,) rad/s finite-difference velocity of the last accepted command."""
        return self._v.copy()


class Pacer:
    """Releases a caller once per ``period_s`` of wall clock (``time.monotonic``).

    A late caller is released at once and the schedule restarts from now (no burst of catch-up
    ticks, as a robot that missed a packet does not send two states at once).
    """

    def __init__(self, period_s: float) -> None:
        self.period_ns = int(round(period_s * 1e9))
        self._next: int | None = None
        self.late = 0

    def wait(self) -> None:
        """Sleep until the next tick."""
        now = time.monotonic_ns()
        if self._next is None:
            self._next = now
        delay = self._next - now
        if delay > 0:
            time.sleep(delay * 1e-9)
            self._next += self.period_ns
        else:
            if delay < -self.period_ns:
                self.late += 1
            self._next = now + self.period_ns


class _SimControl:
    """The active control of a :class:`SimulatedRobot`."""

    def __init__(self, robot: "SimulatedRobot") -> None:
        self._robot = robot

    def readOnce(self) -> tuple[RobotState, float]:  # noqa: N802
        return self._robot._control_read(self), self._robot.dt

    def writeOnce(self, q: np.ndarray, motion_finished: bool = False) -> None:  # noqa: N802
        self._robot._control_write(self, q, motion_finished)


class SimulatedRobot(abc.ABC):
    """libfranka's behaviour around a simulated arm (see the module docstring).

    Subclasses implement :meth:`_advance` (one period of the arm), :meth:`_measure` and
    :meth:`_command`. Thread-safe: the driver's control thread calls the robot while a test or
    the twin node injects faults or reads the record.

    Args:
        dt: s, the control period (libfranka: 1 ms).
        realtime: pace every read to the wall clock (one ``dt`` each) like the real robot;
            False runs as fast as the caller loops (simulated time only).
        record: keep this many of the latest commands (``writes``); 0 keeps none.
    """

    def __init__(self, dt: float = LIBFRANKA_DT, realtime: bool = False, record: int = 0) -> None:
        self.dt = float(dt)
        self._pacer = Pacer(self.dt) if realtime else None
        self._lock = threading.RLock()
        self._monitor = CommandMonitor(self.dt)
        self._mode = RobotMode.IDLE
        self._errors: tuple[str, ...] = ()
        self._pending: RobotError | None = None
        self._active: _SimControl | None = None
        self._q_d: np.ndarray | None = None
        self._wrote = False
        self._sent = collections.deque(maxlen=100)
        self._writes: collections.deque[np.ndarray] = collections.deque(maxlen=max(int(record), 1))
        self._record = int(record) > 0
        self.collision_behavior: tuple[tuple[float, ...], ...] | None = None
        self.load: tuple[float, tuple[float, ...], tuple[float, ...]] | None = None
        self.recoveries = 0
        self.reflexes = 0

    # -- the arm (subclasses) -------------------------------------------------------------
    @abc.abstractmethod
    def _advance(self) -> None:
        """Advance the arm by one period ``dt``."""

    @abc.abstractmethod
    def _measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """``(q (7,) rad, dq (7,) rad/s, tau_J (7,) N m, time ns)`` now."""

    @abc.abstractmethod
    def _command(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Drive the arm toward ``q`` (7,) rad moving at ``dq`` (7,) rad/s."""

    def _external(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(tau_ext_hat_filtered (7,) N m, O_F_ext_hat_K (6,), K_F_ext_hat_K (6,))`` now: what
        acts on the arm from outside (none unless a subclass's arm can be touched)."""
        return np.zeros(7), np.zeros(6), np.zeros(6)

    # -- fault injection ------------------------------------------------------------------
    def inject_reflex(self, errors: Sequence[str] = ("joint_reflex",)) -> None:
        """The next read raises a reflex (``RobotControlError``) naming ``errors``."""
        with self._lock:
            self._pending = RobotControlError(f"Motion aborted by reflex! {list(errors)}", errors)

    def inject_network_error(self) -> None:
        """The next read raises ``RobotNetworkError`` (once); a running motion ends in a
        communication-constraints reflex."""
        with self._lock:
            self._pending = RobotNetworkError("libfranka: UDP receive: Timeout",
                                              ("communication_constraints_violation",))

    # -- the record -----------------------------------------------------------------------
    @property
    def writes(self) -> np.ndarray:
        """(N, 7) rad every recorded command in order (``record`` latest)."""
        with self._lock:
            return np.array(self._writes).reshape(-1, 7)

    @property
    def mode(self) -> RobotMode:
        """The robot mode now."""
        with self._lock:
            return self._mode

    @property
    def moving(self) -> bool:
        """Whether a joint position control is running."""
        with self._lock:
            return self._active is not None

    # -- RobotInterface -------------------------------------------------------------------
    def _tick(self) -> None:
        if self._pacer is not None:
            self._pacer.wait()
        with self._lock:
            self._advance()

    def _state(self) -> RobotState:
        q, dq, tau, t = self._measure()
        rate = sum(self._sent) / len(self._sent) if self._sent else 1.0
        tau_ext, f_o, f_k = self._external()
        return RobotState(q=q, q_d=(q.copy() if self._q_d is None else self._q_d.copy()), dq=dq,
                          tau_J=tau, time_ns=t, robot_mode=self._mode,
                          current_errors=self._errors, control_command_success_rate=rate,
                          tau_ext_hat_filtered=tau_ext, O_F_ext_hat_K=f_o, K_F_ext_hat_K=f_k)

    def _raise_pending(self) -> None:
        err, self._pending = self._pending, None
        if err is None:
            return
        if self._active is not None or isinstance(err, RobotControlError):
            self._abort(err.errors)
        raise err

    def _abort(self, errors: Sequence[str]) -> None:
        """A reflex: the motion ends, the arm brakes and holds where it is."""
        self._active = None
        self._mode = RobotMode.REFLEX
        self._errors = tuple(errors)
        self.reflexes += 1
        q, _, _, _ = self._measure()
        self._q_d = q
        self._command(q, np.zeros(7))

    def read_once(self) -> RobotState:
        self._tick()
        with self._lock:
            if isinstance(self._pending, RobotNetworkError):
                self._raise_pending()
            return self._state()

    def _control_read(self, control: _SimControl) -> RobotState:
        self._tick()
        with self._lock:
            if self._active is not control:
                raise RobotControlError("readOnce: the motion is not running")
            self._sent.append(1.0 if self._wrote else 0.0)
            self._wrote = False
            self._raise_pending()
            return self._state()

    def _control_write(self, control: _SimControl, q: np.ndarray, motion_finished: bool) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"writeOnce: q must be 7 finite values, got {q}")
        with self._lock:
            if self._active is not control:
                raise RobotControlError("writeOnce: the motion is not running")
            self._wrote = True
            if self._record:
                self._writes.append(q.copy())
            errors = self._monitor.check(q)
            if errors:  # the control box answers the next state with the reflex
                self._pending = RobotControlError(f"Motion aborted by reflex! {list(errors)}", errors)
                return
            self._q_d = q.copy()
            self._command(q, self._monitor.velocity)
            if motion_finished:
                self._active = None
                self._mode = RobotMode.IDLE

    def start_joint_position_control(self) -> ActiveControl:
        with self._lock:
            if self._active is not None:
                raise RobotCommandError("start_joint_position_control: a motion is already running")
            if self._mode is RobotMode.REFLEX or self._errors:
                raise RobotControlError(f"start_joint_position_control: the robot is in reflex "
                                        f"{list(self._errors)}; call automatic_error_recovery()",
                                        self._errors)
            q, _, _, _ = self._measure()
            self._q_d = q
            self._monitor.reset(q)
            self._command(q, np.zeros(7))
            self._sent.clear()
            self._wrote = True
            self._active = _SimControl(self)
            self._mode = RobotMode.MOVE
            return self._active

    def set_collision_behavior(self, lower_torque_thresholds, upper_torque_thresholds,
                               lower_force_thresholds, upper_force_thresholds) -> None:
        arrays = (lower_torque_thresholds, upper_torque_thresholds, lower_force_thresholds,
                  upper_force_thresholds)
        if [len(a) for a in arrays] != [7, 7, 6, 6]:
            raise RobotCommandError(f"set_collision_behavior: expected 7, 7, 6, 6 values, got "
                                    f"{[len(a) for a in arrays]}")
        with self._lock:
            self.collision_behavior = tuple(tuple(float(x) for x in a) for a in arrays)

    def set_load(self, load_mass, F_x_Cload, load_inertia) -> None:  # noqa: N803
        if len(F_x_Cload) != 3 or len(load_inertia) != 9:
            raise RobotCommandError("set_load: F_x_Cload needs 3 values and load_inertia 9")
        with self._lock:
            self.load = (float(load_mass), tuple(map(float, F_x_Cload)), tuple(map(float, load_inertia)))

    def automatic_error_recovery(self) -> None:
        with self._lock:
            if self._active is not None:
                raise RobotCommandError("automatic_error_recovery: a motion is running")
            self._errors = ()
            self._mode = RobotMode.IDLE
            self.recoveries += 1

    def stop(self) -> None:
        with self._lock:
            if self._active is not None:
                self._active = None
                self._mode = RobotMode.IDLE
                q, _, _, _ = self._measure()
                self._q_d = q
                self._command(q, np.zeros(7))


class FakeRobot(SimulatedRobot):
    """An FR3 that tracks every accepted command exactly (``q`` = last command, ``dq`` its
    finite-difference velocity, ``tau_J`` = 0), with libfranka's checks and fault injection.

    Args:
        q0: (7,) rad initial position (default: a neutral pose inside the limits).
        realtime: pace reads to the wall clock (1 kHz), see :class:`SimulatedRobot`.
        record: keep this many of the latest commands in ``writes``.
    """

    def __init__(self, q0: np.ndarray | None = None, realtime: bool = False, record: int = 100_000) -> None:
        super().__init__(LIBFRANKA_DT, realtime, record)
        q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]) if q0 is None else np.asarray(q0, dtype=float)
        if q0.shape != (7,) or np.any(q0 < fr3.Q_MIN) or np.any(q0 > fr3.Q_MAX):
            raise ValueError(f"q0 = {q0} must be (7,) inside the FR3 position limits")
        self._q = q0.copy()
        self._dq = np.zeros(7)
        self._target = (q0.copy(), np.zeros(7))
        self._ticks = 0

    def _advance(self) -> None:
        q_new = self._target[0]
        self._dq = (q_new - self._q) / self.dt
        self._q = q_new.copy()
        self._ticks += 1

    def _measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        return self._q.copy(), self._dq.copy(), np.zeros(7), self._ticks * int(round(self.dt * 1e9))

    def _command(self, q: np.ndarray, dq: np.ndarray) -> None:
        self._target = (np.array(q, dtype=float), np.array(dq, dtype=float))
