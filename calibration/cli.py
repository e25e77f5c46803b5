"""``oralscan-calibrate``: collect calibration views, solve the hand-eye transform, verify it.

::

    oralscan-calibrate collect --robot twin --out runs/cal/collect.mcap      # the twin (child process)
    oralscan-calibrate collect --robot fr3 --config lab_cal.toml --out collect.mcap
    oralscan-calibrate solve runs/cal/collect.mcap --out runs/cal/handeye.toml
    oralscan-calibrate verify runs/cal/fresh.mcap --calibration runs/cal/handeye.toml

``collect`` plans views of the phantom (:mod:`~oralscan.calibration.plan`), drives the arm
through them on the runtime's safe motion path and records every view
(:mod:`~oralscan.calibration.collect`); ``--robot twin`` starts the twin with a scanner mount of
your choice (``--true-mount``, see :mod:`oralscan.sim_twin.perturbed`) as a child process on a
private loopback endpoint. ``solve`` reads the recording offline, writes the calibration TOML the
runtime loads through ``[robot].calibration`` (:mod:`oralscan.runtime.handeye_file`) and refuses
a result too far from the nominal mount. ``verify`` measures a calibration file on fresh views.
Progress goes to stderr (one refreshed line on a terminal); results to stdout, and with
``--json FILE`` as JSON.

Exit status: 0 done (verify: within bounds), 1 the run or the solve failed (verify: outside
bounds), 2 bad configuration, phantom, recording or calibration file.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from oralscan.drivers import bus
from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3 import description
from oralscan.drivers.protocol import Keys
from oralscan.drivers.secure_bus import add_security_arguments, load_security_file, plan_bus
from oralscan.drivers.transforms import invert_pose, pose_error
from oralscan.runtime.handeye_file import (CalibrationError, CalibrationResiduals, HandEyeCalibration,
                                           check_against_nominal, load_checked_calibration,
                                           write_calibration)
from oralscan.runtime.cli import free_port
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DEPTH_MAX, DEPTH_MIN
from oralscan.runtime.recorder import RecordingError
from oralscan.runtime.runtime_config import (CONFIG_DIR, RuntimeConfig, load_runtime_config,
                                             pose_matrix_from_config)
from oralscan.runtime.safety import WorkspaceFrame

from .collect import CollectError, CollectSequencer, Progress, run_collect, wait_camera_info
from .config import CalibrateConfig, load_calibrate_config, load_phantom
from .handeye import HandEyeDegenerateError
from .offline import solve_views, verify_views
from .plan import PlanError, plan_poses
from .recording import CollectRecording, CollectedData, load_views
from oralscan.drivers.cli_common import finish_parser, shared_options

__all__ = ["main"]

PROG = "oralscan-calibrate"


class _Line:
    """The progress display: one refreshed stderr line on a terminal, plain lines otherwise."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self._last = ""

    def show(self, text: str) -> None:
        if self.quiet or text == self._last:
            return
        self._last = text
        if self.tty:
            sys.stderr.write("\r" + text.ljust(100)[:100])
        else:
            sys.stderr.write(text + "\n")
        sys.stderr.flush()

    def bar(self, done: int, total: int, text: str) -> None:
        n = int(24 * done / max(total, 1))
        self.show(f"[{'#' * n:<24}] {done:3d}/{total:<3d} {text}")

    def end(self) -> None:
        if self.tty and self._last and not self.quiet:
            sys.stderr.write("\n")
        self._last = ""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--config", type=Path, default=None,
                        help="calibration TOML ([phantom], [plan], [collect], [solve], [verify])")
        sp.add_argument("--phantom", type=Path, default=None, help="phantom mesh (overrides [phantom].mesh)")
        sp.add_argument("--json", type=Path, default=None, help="also write the result as JSON here")
        sp.add_argument("--quiet", action="store_true", help="no progress display")

    c = sub.add_parser("collect", help="plan and record calibration views (moves the robot)")
    c.add_argument("--robot", choices=("twin", "fr3"), required=True,
                   help="twin: start the twin as a child process; fr3: the real drivers")
    add_security_arguments(c, real_arm=True)
    c.add_argument("--runtime-config", type=Path, default=None,
                   help="runtime TOML for the motion path (default: the shipped configs/<robot>.toml)")
    c.add_argument("--out", type=Path, required=True, help="the recording to write (.mcap, new)")
    c.add_argument("--jaw", default="seed:0", help="twin only: the phantom jaw (seed:N, held-out:N, …)")
    c.add_argument("--true-mount", type=Path, default=None,
                   help="twin only: [scanner_mount] TOML where the twin's scanner really sits")
    c.add_argument("--no-noise", action="store_true", help="twin only: scanner noise off")
    c.add_argument("--seed", type=int, default=0, help="twin only: scanner noise seed")

    s = sub.add_parser("solve", help="solve and refine X from a recording; write the calibration TOML")
    s.add_argument("recording", type=Path)
    s.add_argument("--out", type=Path, required=True, help="calibration TOML to write")
    s.add_argument("--method", default=None, help="AX = XB solver (overrides [solve].method)")
    s.add_argument("--truth", type=Path, default=None,
                   help="twin only: the true [scanner_mount] TOML, to report the error against it")

    v = sub.add_parser("verify", help="measure a calibration file on fresh views")
    v.add_argument("recording", type=Path)
    v.add_argument("--calibration", type=Path, required=True, help="calibration TOML to check")
    v.add_argument("--truth", type=Path, default=None,
                   help="twin only: the true [scanner_mount] TOML, to report the error against it")
    shared_options(p, [c, s, v], common)      # before or after the subcommand
    return finish_parser(p)


# -------------------------------------------------------------------------------- helpers

def _pose_text(dt: float, dr: float) -> str:
    return f"{dt * 1e3:.4f} mm, {math.degrees(dr):.4f}°"


def _write_json(path: Path | None, data: dict[str, Any]) -> None:
    if path is not None:
        path.write_text(json.dumps(data, indent=2), encoding="utf-8")


def _truth(path: Path | None) -> np.ndarray | None:
    return None if path is None else description.T_flange_scanner(description.load_mount(path))


def _phantom_for(args: argparse.Namespace, cfg: CalibrateConfig, data: CollectedData | None):
    mesh = args.phantom or (Path(cfg.phantom.mesh) if cfg.phantom.mesh else None)
    scale = cfg.phantom.mesh_scale
    if mesh is None and data is not None and data.info.get("phantom_mesh"):
        mesh, scale = Path(data.info["phantom_mesh"]), float(data.info.get("phantom_mesh_scale", 1.0))
    if mesh is None:
        raise ConfigError("no phantom mesh: give --phantom or [phantom].mesh")
    return mesh, load_phantom(mesh, scale, cfg.phantom.n_samples)


def _workspace(rt: RuntimeConfig) -> tuple[np.ndarray, WorkspaceFrame]:
    T_world_base = pose_matrix_from_config(rt.robot.base_position, rt.robot.base_quaternion)
    T_base_world = invert_pose(T_world_base)
    centre = (T_base_world @ np.r_[rt.workspace.centre_array, 1.0])[:3]
    return T_base_world, WorkspaceFrame(centre, T_base_world[:3, :3])


# -------------------------------------------------------------------------------- collect

def _start_twin(args: argparse.Namespace, rt: RuntimeConfig, cfg: CalibrateConfig, port: int,
                log_path: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "oralscan.sim_twin.perturbed", "--connect", bus.endpoint(port),
           "--namespace", rt.bus.namespace, "--jaw", args.jaw, "--seed", str(args.seed),
           "--centre", *(repr(c) for c in cfg.phantom.position)]
    if args.true_mount is not None:
        cmd += ["--true-mount", str(args.true_mount)]
    if args.no_noise:
        cmd.append("--no-noise")
    log = open(log_path, "w")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _export_twin_phantom(args: argparse.Namespace, path: Path) -> None:
    cmd = [sys.executable, "-m", "oralscan.sim_twin.perturbed", "--jaw", args.jaw, "--export-phantom", str(path)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise ConfigError(f"could not export the twin's jaw {args.jaw!r} as the phantom: "
                          f"{done.stderr.strip()}")


def _stop_child(child: subprocess.Popen) -> None:
    if child.poll() is None:
        child.send_signal(signal.SIGTERM)
        try:
            child.wait(timeout=15.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def _collect(args: argparse.Namespace, cfg: CalibrateConfig, line: _Line) -> int:
    rt = load_runtime_config(args.runtime_config or CONFIG_DIR / f"{args.robot}.toml")
    if args.out.exists():
        raise ConfigError(f"{args.out} already exists: a recording is never overwritten")
    twin = args.robot == "twin"
    if twin and (not np.allclose(cfg.phantom.quaternion_wxyz, (1.0, 0.0, 0.0, 0.0))
                 or not np.allclose(rt.robot.base_quaternion, (1.0, 0.0, 0.0, 0.0))
                 or not np.allclose(rt.robot.base_position, 0.0)):
        raise ConfigError("--robot twin places the jaw unrotated in world = base: "
                          "[phantom].quaternion_wxyz and the runtime's robot base must be identity")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if twin and args.phantom is None and not cfg.phantom.mesh:
        args.phantom = args.out.with_name(args.out.stem + "_phantom.ply")
        line.show(f"exporting the twin's jaw {args.jaw} as the phantom → {args.phantom}")
        _export_twin_phantom(args, args.phantom)
    mesh_path, phantom = _phantom_for(args, cfg, None)
    _, workspace = _workspace(rt)
    kin = Kinematics()  # plan and move with the nominal mount: the truth is what is measured
    keys = Keys(rt.bus.namespace)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    listen, connect, mode = list(rt.bus.listen), list(rt.bus.connect), rt.bus.mode
    security = load_security_file(args.security) if args.security else rt.security
    if twin:
        if args.security is not None:
            raise ConfigError("collect --robot twin runs on a private loopback bus; --security is "
                              "for --robot fr3")
        port = free_port()
        listen, connect, security = [bus.endpoint(port)], [], None
    elif security is not None and security.identity != "none":
        listen, connect, mode = [], [], "client"  # a client of security.router
    plan = plan_bus(PROG, security, ("runtime",), listen=listen, connect=connect, mode=mode,
                    real_arm=not twin, insecure=args.insecure_open_bus)
    child = None
    recording = None
    try:
        with plan.open() as session:
            if twin:
                child = _start_twin(args, rt, cfg, port, args.out.with_suffix(".twin.log"))
            try:
                line.show("waiting for the scanner driver …")
                K, width, height = wait_camera_info(session, keys, cfg.collect.ready_timeout_s)
                line.show("planning calibration views …")
                plan = plan_poses(kin, phantom, cfg.phantom.T_base_phantom, description.load_mount(),
                                  rt.safety, workspace, np.asarray(rt.control.seed_q),
                                  (K, width, height, (DEPTH_MIN, DEPTH_MAX)),
                                  rt.trajectory.position_margin, cfg.plan, cfg.solve.handeye)
                line.show(f"planned {len(plan.poses)} views (candidates rejected: {plan.rejected})")
                info = {"robot_id": cfg.robot_id, "scanner_id": cfg.scanner_id, "robot": args.robot,
                        "T_flange_scanner_nominal": kin.T_flange_scanner.reshape(-1).tolist(),
                        "T_base_phantom": cfg.phantom.T_base_phantom.reshape(-1).tolist(),
                        "phantom_mesh": str(mesh_path.resolve()),
                        "phantom_mesh_scale": cfg.phantom.mesh_scale,
                        "plan": [p.T_base_tcp.reshape(-1).tolist() for p in plan.poses]}
                recording = CollectRecording(args.out, keys, info)
                n = len(plan.poses)
                started = time.monotonic()

                def on_progress(p: Progress) -> None:
                    line.bar(p.captured, n, f"view {min(p.view + 1, n)}/{n} {p.phase:<8} "
                                           f"{time.monotonic() - started:6.1f} s {p.detail}")

                seq = CollectSequencer(plan, kin, rt, cfg.collect, workspace, on_progress)
                captured = run_collect(session, seq, recording, keys, stop)
            finally:
                if child is not None:
                    _stop_child(child)
    finally:
        if recording is not None:
            recording.close()
        for s, h in previous.items():
            signal.signal(s, h)
        line.end()
    result = {"recording": str(args.out), "views": captured, "planned": n,
              "seconds": round(time.monotonic() - started, 1)}
    print(f"recorded {captured} views in {result['seconds']} s → {args.out}")
    _write_json(args.json, result)
    return 0


# -------------------------------------------------------------------------------- solve / verify

def _load_data(args: argparse.Namespace, cfg: CalibrateConfig, line: _Line) -> CollectedData:
    line.show(f"reading {args.recording} …")
    try:
        data = load_views(args.recording, cfg.solve.max_frames_per_view)
    except (RecordingError, OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"recording {args.recording}: {exc}") from None
    if not data.views:
        raise ConfigError(f"recording {args.recording} holds no views")
    return data


def _step_printer(line: _Line):
    names = {"register": "registering view", "handeye": "AX = XB", "reregister": "re-registering",
             "refine": "joint refinement", "verify": "verifying view"}
    return lambda s: line.bar(s.done, s.total, f"{names[s.stage]}: {s.detail}")


def _solve(args: argparse.Namespace, cfg: CalibrateConfig, line: _Line) -> int:
    solve_cfg = cfg.solve
    if args.method is not None:
        from dataclasses import replace
        from .handeye import METHODS
        if args.method not in METHODS:
            raise ConfigError(f"--method {args.method!r}: choose one of {list(METHODS)}")
        solve_cfg = replace(solve_cfg, method=args.method)
    data = _load_data(args, cfg, line)
    _, phantom = _phantom_for(args, cfg, data)
    try:
        rep = solve_views(data, phantom, cfg.phantom.T_base_phantom, Kinematics(), solve_cfg,
                          _step_printer(line))
    except (ValueError, HandEyeDegenerateError) as exc:
        line.end()
        print(f"{PROG}: solve failed: {exc}", file=sys.stderr)
        return 1
    line.end()
    X_nom = data.T_flange_scanner_nominal
    ref = rep.refinement
    result: dict[str, Any] = {
        "X": rep.X.tolist(), "method": f"{solve_cfg.method}+refine", "views_used": list(rep.used_views),
        "views_skipped": {str(k): v for k, v in rep.skipped.items()},
        "surface_rms": ref.rms, "per_view_rms": ref.per_view_rms.tolist(),
        "handeye_rotation_rms": rep.hand_eye.rotation_rms,
        "handeye_translation_rms": rep.hand_eye.translation_rms,
        "from_nominal": dict(zip(("translation", "rotation"), pose_error(rep.X, X_nom))),
        "joint_offsets": ref.joint_offsets.tolist(), "joint_offsets_sd": ref.joint_offsets_sd.tolist()}
    truth = _truth(args.truth)
    if truth is not None:
        result["error_vs_truth"] = dict(zip(("translation", "rotation"), pose_error(rep.X, truth)))
        result["handeye_error_vs_truth"] = dict(zip(("translation", "rotation"),
                                                    pose_error(rep.hand_eye.X, truth)))
    _write_json(args.json, result)
    lines = [f"views used {len(rep.used_views)} of {len(data.views)}"
             + ("".join(f"\n  view {i} left out: {why}" for i, why in rep.skipped.items())),
             f"AX = XB ({solve_cfg.method}): residual RMS {rep.hand_eye.translation_rms * 1e6:.2f} µm, "
             f"{math.degrees(rep.hand_eye.rotation_rms):.5f}°",
             f"refined: surface RMS {ref.rms * 1e6:.2f} µm ({ref.iterations} iterations"
             f"{', converged' if ref.converged else ', NOT converged'})",
             f"X differs from the nominal mount by {_pose_text(*pose_error(rep.X, X_nom))}"]
    if solve_cfg.refine.estimate_joint_offsets:
        lines.append("joint offsets (measured − true) mrad: " + ", ".join(
            f"{b * 1e3:+.3f} ± {sd * 1e3:.3f}" for b, sd in zip(ref.joint_offsets, ref.joint_offsets_sd)))
    if truth is not None:
        lines.append(f"error against the true mount: {_pose_text(*pose_error(rep.X, truth))} "
                     f"(AX = XB alone: {_pose_text(*pose_error(rep.hand_eye.X, truth))})")
    print("\n".join(lines))
    try:
        check_against_nominal(rep.X, X_nom, source="solved calibration")
    except CalibrationError as exc:
        print(f"{PROG}: not written: {exc}", file=sys.stderr)
        return 1
    cal = HandEyeCalibration.from_matrix(
        rep.X, method=f"{solve_cfg.method}+refine", robot_id=str(data.info["robot_id"]),
        scanner_id=str(data.info["scanner_id"]),
        residuals=CalibrationResiduals(
            surface_rms=ref.rms, per_view_rms=tuple(float(r) for r in ref.per_view_rms),
            rotation_rms=rep.hand_eye.rotation_rms, translation_rms=rep.hand_eye.translation_rms,
            n_views=len(rep.used_views)),
        joint_offsets=ref.joint_offsets)
    write_calibration(args.out, cal)
    print(f"wrote {args.out} (set [robot].calibration = \"{args.out}\" in the runtime config)")
    return 0


def _verify(args: argparse.Namespace, cfg: CalibrateConfig, line: _Line) -> int:
    cal = load_checked_calibration(args.calibration)
    data = _load_data(args, cfg, line)
    _, phantom = _phantom_for(args, cfg, data)
    X = cal.matrix()
    try:
        rep = verify_views(data, phantom, cfg.phantom.T_base_phantom, cal.kinematics(), X, cfg.solve,
                           cfg.verify, _step_printer(line))
    except ValueError as exc:
        line.end()
        print(f"{PROG}: verify failed: {exc}", file=sys.stderr)
        return 1
    line.end()
    v = cfg.verify
    result: dict[str, Any] = {
        "calibration": str(args.calibration), "views": list(rep.views),
        "views_skipped": {str(k): w for k, w in rep.skipped.items()},
        "translation": rep.translation.tolist(), "rotation": rep.rotation.tolist(),
        "surface_rms": rep.surface_rms.tolist(), "median_translation": rep.median_translation,
        "median_rotation": rep.median_rotation, "passed": rep.passed}
    lines = [f"view {i}: own X differs by {_pose_text(dt, dr)}, surface RMS {rms * 1e6:.2f} µm"
             for i, dt, dr, rms in zip(rep.views, rep.translation, rep.rotation, rep.surface_rms)]
    lines += [f"view {i} not used: {why}" for i, why in rep.skipped.items()]
    lines.append(f"median disagreement {_pose_text(rep.median_translation, rep.median_rotation)} "
                 f"(accepted up to {_pose_text(v.max_translation, v.max_rotation)}): "
                 f"{'PASS' if rep.passed else 'FAIL'}")
    truth = _truth(args.truth)
    if truth is not None:
        result["error_vs_truth"] = dict(zip(("translation", "rotation"), pose_error(X, truth)))
        lines.append(f"calibration against the true mount: {_pose_text(*pose_error(X, truth))}")
    print("\n".join(lines))
    _write_json(args.json, result)
    return 0 if rep.passed else 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    line = _Line(args.quiet)
    try:
        cfg = load_calibrate_config(args.config)
        run = {"collect": _collect, "solve": _solve, "verify": _verify}[args.command]
        return run(args, cfg, line)
    except (ConfigError, RecordingError) as exc:  # CalibrationError is a ConfigError
        line.end()
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except (PlanError, CollectError) as exc:
        line.end()
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
