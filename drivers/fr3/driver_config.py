"""Configuration of the FR3 driver (``driver.toml`` beside this module holds the defaults).

Sections: top-level keys (:class:`DriverConfig`), ``[streamer]``
(:class:`~oralscan.drivers.fr3.streamer.StreamerConfig`), ``[collision]``
(:class:`CollisionConfig`) and ``[load]`` (:class:`LoadConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from oralscan.drivers.config import load_toml, param
from oralscan.drivers.fr3.otg import LIBFRANKA_DT
from oralscan.drivers.fr3.streamer import StreamerConfig

__all__ = ["CollisionConfig", "LoadConfig", "DriverConfig", "DRIVER_CONFIG_PATH", "load_driver_config"]

DRIVER_CONFIG_PATH = Path(__file__).with_name("driver.toml")

_T7 = tuple[float, float, float, float, float, float, float]
_T6 = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class CollisionConfig:
    """Section ``collision``: libfranka ``set_collision_behavior`` thresholds (contact above the
    lower threshold is flagged, above the upper one the robot stops with a reflex)."""

    lower_torque_thresholds: _T7 = param((20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0), lo=0.0, hi=200.0,
                                         unit="N m", doc="joint torque contact thresholds")
    upper_torque_thresholds: _T7 = param((20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0), lo=0.0, hi=200.0,
                                         unit="N m", doc="joint torque collision (reflex) thresholds")
    lower_force_thresholds: _T6 = param((20.0, 20.0, 20.0, 25.0, 25.0, 25.0), lo=0.0, hi=200.0,
                                        unit="N, N m", doc="Cartesian force/moment contact thresholds")
    upper_force_thresholds: _T6 = param((20.0, 20.0, 20.0, 25.0, 25.0, 25.0), lo=0.0, hi=200.0,
                                        unit="N, N m", doc="Cartesian force/moment collision (reflex) thresholds")

    def __post_init__(self) -> None:
        for lower, upper, name in ((self.lower_torque_thresholds, self.upper_torque_thresholds, "torque"),
                                   (self.lower_force_thresholds, self.upper_force_thresholds, "force")):
            if any(lo > hi for lo, hi in zip(lower, upper)):
                raise ValueError(f"lower_{name}_thresholds = {lower} must not exceed "
                                 f"upper_{name}_thresholds = {upper}")


@dataclass(frozen=True)
class LoadConfig:
    """Section ``load``: the payload (scanner and mount) for libfranka ``set_load``.

    Defaults: the 0.45 kg of ``scanner_mount.toml`` lumped at the wand's centre (0.1075 m along
    flange z), inertia of a 0.215 m × 10 mm-radius solid cylinder; replace with the weighed wand.
    """

    mass: float = param(0.45, lo=0.0, hi=3.0, unit="kg", doc="payload mass")
    center_of_mass: tuple[float, float, float] = param((0.0, 0.0, 0.1075), lo=-0.5, hi=0.5, unit="m",
                                                       doc="payload centre of mass in the flange frame")
    inertia: tuple[float, float, float, float, float, float, float, float, float] = param(
        (0.00175, 0.0, 0.0, 0.0, 0.00175, 0.0, 0.0, 0.0, 0.0000225), lo=-1.0, hi=1.0, unit="kg m^2",
        doc="payload inertia about its centre of mass, 3x3 column-major")


@dataclass(frozen=True)
class DriverConfig:
    """The FR3 driver (top-level keys of ``driver.toml``)."""

    streamer: StreamerConfig = param(default_factory=StreamerConfig,
                                     doc="1 kHz streamer toward the latest setpoint")
    collision: CollisionConfig = param(default_factory=CollisionConfig, doc="collision thresholds")
    load: LoadConfig = param(default_factory=LoadConfig, doc="payload")
    node: str = param("fr3_driver", doc="liveliness node name (<ns>/alive/<node>)")
    controller_mode: str = param("joint_impedance", choices=("joint_impedance", "cartesian_impedance"),
                                 doc="libfranka's internal controller tracking the joint positions")
    realtime: bool = param(True, doc="require real-time scheduling (libfranka RealtimeConfig.kEnforce)")
    realtime_priority: int = param(0, lo=0, hi=99,
                                   doc="SCHED_FIFO priority of the control thread; 0 leaves it unchanged")
    state_decimation: int = param(4, lo=1, hi=10,
                                  doc="publish joint_states every N cycles (1 kHz / N, >= 100 Hz)")
    status_decimation: int = param(100, lo=10, hi=10000,
                                   doc="publish arm status every N cycles (100 = 10 Hz at 1 kHz)")
    clock_drift: float = param(1e-4, lo=0.0, hi=0.01,
                               doc="robot→bus clock offset may rise this much per second of robot time")
    cycle_budget: float = param(0.0005, lo=0.00005, hi=0.001, unit="s",
                                doc="readOnce→writeOnce compute time above which a cycle counts late")
    reconnect_backoff: float = param(0.1, lo=0.001, hi=10.0, unit="s",
                                     doc="wait between read attempts while the connection is down")
    commander_timeout: float = param(0.5, lo=0.05, hi=10.0, unit="s",
                                     doc="follow another joint_command publisher only after the current one is silent this long (robot time)")
    command_stamp_tolerance: float = param(0.5, lo=0.01, hi=60.0, unit="s",
                                           doc="reject a joint_command stamped further than this from this host's clock at receipt (future or past; the bus clock is the host clock)")
    brake_timeout: float = param(2.0, lo=0.1, hi=10.0, unit="s",
                                 doc="on shutdown, brake for at most this long (robot time) before ending the motion")

    def __post_init__(self) -> None:
        if abs(self.streamer.dt - LIBFRANKA_DT) > 1e-12:
            raise ValueError(f"streamer.dt = {self.streamer.dt!r} must be libfranka's period {LIBFRANKA_DT} s")


def load_driver_config(path: str | Path | None = None) -> DriverConfig:
    """The driver config from ``path`` (default: the shipped ``driver.toml``).

    Raises:
        ConfigError: missing file, invalid TOML or an invalid value (names the key).
    """
    return load_toml(DriverConfig, DRIVER_CONFIG_PATH if path is None else path)
