"""The twin with a known true hand-eye offset: a scanner mount perturbed from nominal.

To prove a calibration, the twin must render from a scanner that does *not* sit where the
nominal mount says. This module

- makes such a mount: :func:`perturbed_mount` moves the nominal ``T_flange_scanner`` by a
  right perturbation ``X_true = X_nominal · [Exp(ω) | t]`` (``t`` m and ``ω`` rad in scanner
  axes) and writes it as a ``[scanner_mount]`` TOML (:func:`write_mount`), the same format as the
  shipped ``scanner_mount.toml``;
- exports the twin's jaw as the calibration phantom (:func:`write_phantom`: a PLY mesh in the
  jaw frame, metres; the twin places it at ``T_world_jaw`` = translation ``--centre``);
- runs the twin node on that mount (:func:`main`): the production FR3 driver on the MuJoCo
  world built from ``render_urdf(true mount)`` (so the wand's collision capsule moves with it)
  and the production scanner driver on a :class:`~oralscan.sim_twin.node.TwinDepthSource` whose
  kinematics is the true mount's — ``joint_states``, ``depth`` + ``camera_info`` (scanner noise
  on unless ``--no-noise``), liveliness and scanner–jaw ``twin/contact`` events, like
  ``oralscan-twin`` but without its evaluator.

::

    python -m oralscan.sim_twin.perturbed --jaw seed:0 --export-phantom phantom.ply \\
        --export-mount true_mount.toml --offset-mm 3 -2.5 2 --offset-deg 2 -1.5 1
    python -m oralscan.sim_twin.perturbed --listen tcp/127.0.0.1:7560 --jaw seed:0 \\
        --true-mount true_mount.toml
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
import pinocchio as pin

from oralscan.drivers import bus, protocol
from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3 import description
from oralscan.drivers.fr3.description import ScannerMountConfig
from oralscan.drivers.fr3.driver import FR3Driver
from oralscan.drivers.protocol import Keys
from oralscan.drivers.scanner.driver import ScannerDriver
from oralscan.drivers.transforms import make_pose, so3_exp
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.jaws import JawModel
from oralscan.sim_twin.node import SimClock, TwinArm, TwinDepthSource, resolve_jaw
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig
from oralscan.sim_twin.world import World

__all__ = ["perturbed_mount", "write_mount", "write_phantom", "main"]

_READY_Q = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])


def perturbed_mount(nominal: ScannerMountConfig, translation: np.ndarray,
                    rotation_vector: np.ndarray) -> ScannerMountConfig:
    """The mount whose ``T_flange_scanner`` is ``T_nominal · [Exp(rotation_vector) | translation]``.

    Args:
        nominal: the design mount.
        translation: (3,) m, offset in the nominal scanner frame.
        rotation_vector: (3,) rad, rotation in the nominal scanner frame.

    Raises:
        ConfigError: the perturbed window leaves the wand (see :class:`ScannerMountConfig`).
    """
    X = description.T_flange_scanner(nominal) @ make_pose(so3_exp(np.asarray(rotation_vector, float)),
                                                          np.asarray(translation, float))
    rpy = pin.rpy.matrixToRpy(X[:3, :3])  # URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)
    return replace(nominal, window_offset=tuple(float(v) for v in X[:3, 3]),
                   rotation_rpy=tuple(float(v) for v in rpy))


def write_mount(path: str | Path, mount: ScannerMountConfig) -> Path:
    """Write ``mount`` as a ``[scanner_mount]`` TOML (readable by ``description.load_mount``)."""
    def value(v) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]" if isinstance(v, tuple) else repr(float(v))

    lines = ["# Scanner mount (oralscan.drivers.fr3.description.ScannerMountConfig), m and rad",
             "[scanner_mount]"]
    lines += [f"{name} = {value(getattr(mount, name))}" for name in
              ("wand_length", "wand_radius", "window_offset", "rotation_rpy", "tcp_offset", "mass")]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    description.load_mount(path)  # refuse to leave an unreadable file behind
    return path


def write_phantom(path: str | Path, jaw: JawModel) -> Path:
    """Write the jaw mesh (jaw frame, metres, +z occlusal) as the calibration phantom (PLY)."""
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(jaw.vertices, dtype=float)),
                                     o3d.utility.Vector3iVector(np.array(jaw.faces, dtype=np.int32)))
    path = Path(path)
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False):
        raise OSError(f"could not write the phantom mesh {path}")
    return path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m oralscan.sim_twin.perturbed",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint(s) to connect to")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint(s) to listen on")
    p.add_argument("--namespace", default="oralscan")
    p.add_argument("--jaw", default="seed:0", help="held-out:N, train:N, seed:N or a Teeth3DS .obj")
    p.add_argument("--arch", choices=("lower", "upper"), default="lower")
    p.add_argument("--centre", type=float, nargs=3, default=WorkspaceConfig().centre,
                   help="where the jaw's dental centre sits in world (m; default: the twin's placement)")
    p.add_argument("--true-mount", type=Path, default=None,
                   help="[scanner_mount] TOML the twin's scanner really sits at (default: nominal)")
    p.add_argument("--no-noise", action="store_true", help="switch the scanner noise model off")
    p.add_argument("--seed", type=int, default=0, help="scanner noise seed")
    p.add_argument("--export-phantom", type=Path, default=None,
                   help="write the jaw as the calibration phantom (PLY, m) and exit")
    p.add_argument("--export-mount", type=Path, default=None,
                   help="write the nominal mount perturbed by --offset-mm/--offset-deg and exit")
    p.add_argument("--offset-mm", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   help="translation of the exported mount, mm, nominal scanner axes")
    p.add_argument("--offset-deg", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   help="rotation vector of the exported mount, deg, nominal scanner axes")
    return p


def _serve(args: argparse.Namespace, jaw: JawModel, mount: ScannerMountConfig) -> int:
    keys = Keys(args.namespace)
    T_world_jaw = np.eye(4)
    T_world_jaw[:3, 3] = args.centre
    urdf = description.render_urdf(mount)
    world = World(np.array(jaw.vertices), np.array(jaw.faces), T_world_jaw, urdf_text=urdf)
    world.reset(_READY_Q)
    arm = TwinArm(world, realtime=True)
    scanner = SimScanner(SimScannerConfig(noise=not args.no_noise))
    scanner.set_mesh(np.asarray(jaw.vertices) + T_world_jaw[:3, 3], np.array(jaw.faces))
    clock = SimClock(world)
    source = TwinDepthSource(arm, scanner, Kinematics(urdf), clock, seed=args.seed)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with bus.open_session(listen=args.listen, connect=args.connect) as session:
        driver = FR3Driver(session, arm, keys=keys, clock=clock.now)
        scan_driver = ScannerDriver(session, source, keys)
        contact_pub = bus.Publisher(session, keys.contact, protocol.CONTACT_EVENT)
        point = protocol.msg_class("geometry_msgs/msg/Point")
        driver.start()
        scan_thread = threading.Thread(target=scan_driver.run, name="scanner-driver", daemon=True)
        scan_thread.start()
        try:
            while not stop.wait(0.01):
                for ev in arm.take_contacts():
                    T = world.T_world_frame("scanner")
                    contact_pub.put(protocol.make(
                        protocol.CONTACT_EVENT, header=protocol.header(clock.stamp(ev.time_ns), "world"),
                        body_a=str(ev.robot_geom), body_b=str(ev.jaw_geom),
                        position=point(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                        penetration=max(float(ev.penetration), 0.0)))
        finally:
            scan_driver.stop()
            source.close()
            driver.stop()
            scan_thread.join(timeout=2.0)
            contact_pub.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    prog = "oralscan.sim_twin.perturbed"
    try:
        if args.export_mount is not None:
            mount = perturbed_mount(description.load_mount(), np.asarray(args.offset_mm) * 1e-3,
                                    np.radians(args.offset_deg))
            write_mount(args.export_mount, mount)
        if args.export_phantom is not None:
            write_phantom(args.export_phantom, resolve_jaw(args.jaw, args.arch))
        if args.export_mount is not None or args.export_phantom is not None:
            return 0
        mount = description.load_mount(args.true_mount) if args.true_mount else description.load_mount()
        jaw = resolve_jaw(args.jaw, args.arch)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return _serve(args, jaw, mount)


if __name__ == "__main__":
    sys.exit(main())
