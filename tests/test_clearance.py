"""The clearance shield (runtime/clearance.py) and its rules in the supervisor: the distance
field against brute force, the wand check, the `clearance` HOLD, the contact-force rule and the
one contact path that the real arm's state and the twin's MuJoCo contacts both take."""

from __future__ import annotations

import types
from dataclasses import replace

import numpy as np
import pytest

from oralscan.drivers import protocol
from oralscan.drivers.config import ConfigError, from_dict
from oralscan.drivers.fr3.robot_interface import PylibfrankaRobot, RobotMode
from oralscan.runtime.clearance import ClearanceConfig, ClearanceField, ClearanceShield, MotionShield
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.memory import FREE, OCCUPIED, UNKNOWN
from oralscan.runtime.safety import (ProposedCommand, Reaction, Rule, SafetyConfig, Supervisor, TickInputs,
                                     load_safety_config)
from oralscan.runtime.workspace import WorkspaceConfig

WS = WorkspaceConfig()


def _brute(mask: np.ndarray, field: ClearanceField) -> np.ndarray:
    """Distances (m) of every voxel centre to the nearest True of mask, capped like the field."""
    idx = np.argwhere(mask).astype(float)
    grid = np.indices(field.shape).reshape(3, -1).T.astype(float)
    d = np.full(len(grid), np.inf)
    for chunk in np.array_split(idx, max(1, len(idx) // 64)):
        d = np.minimum(d, np.sqrt(((grid[:, None, :] - chunk[None]) ** 2).sum(-1)).min(axis=1))
    return np.minimum(d, field.cfg.band_voxels).reshape(field.shape) * field.voxel


@pytest.mark.parametrize("band_voxels", [9, 12])      # uint8 and uint16 squared distances
def test_incremental_field_equals_brute_force_over_both_channels(band_voxels):
    rng = np.random.default_rng(3)
    small = replace(WS, grid_shape=(30, 30, 20))
    field = ClearanceField(small, ClearanceConfig(unknown_band=1, band_voxels=band_voxels))
    states = np.full(small.grid_shape, UNKNOWN, dtype=np.uint8)
    for _ in range(3):                       # three refreshes, as three frames
        x, y = rng.integers(2, 20, size=2)
        patch = rng.random((8, 8)) < 0.6
        states[x:x + 8, y:y + 8, 9][patch] = OCCUPIED
        states[x:x + 8, y:y + 8, 11:16] = np.where(states[x:x + 8, y:y + 8, 11:16] == UNKNOWN, FREE,
                                                    states[x:x + 8, y:y + 8, 11:16])
        field.refresh(states)
    occ = states == OCCUPIED
    np.testing.assert_allclose(field.distances[..., 0], _brute(occ, field), atol=1e-6)
    # the unknown band: unknown 6-neighbours of occupied voxels (sticky from the refresh that saw them)
    band = field.obstacles[1]
    assert band.any() and not (band & (states == FREE)).any()
    np.testing.assert_allclose(field.distances[..., 1], _brute(band, field), atol=1e-6)


def test_lookup_interpolates_between_centres_and_bounds_points_off_the_grid():
    field = ClearanceField(WS, ClearanceConfig(unknown_band=0))
    states = np.full(WS.grid_shape, UNKNOWN, dtype=np.uint8)
    states[:, :, 5] = OCCUPIED                            # a plane at the centre of voxel layer 5
    field.refresh(states)
    z_plane = field.origin[2] + 5 * field.voxel
    p = np.array([[WS.centre[0], WS.centre[1], z_plane + h] for h in (0.001, 0.0043, 0.0117)])
    np.testing.assert_allclose(field.lookup(p)[:, 0], [0.001, 0.0043, 0.0117], atol=1e-6)
    # beside the grid (x beyond its last centre by 0.05 m): the bound sqrt(e² + f²), below the truth
    q = np.array([[field.origin[0] + (WS.grid_shape[0] - 1) * field.voxel + 0.05, WS.centre[1], z_plane + 0.004]])
    assert field.lookup(q)[0, 0] == pytest.approx(np.hypot(0.05, 0.004), abs=1e-6)


def test_nearest_lookup_is_a_lower_bound_within_a_voxel_diagonal():
    rng = np.random.default_rng(5)
    field = ClearanceField(WS, ClearanceConfig(unknown_band=0))
    states = np.full(WS.grid_shape, UNKNOWN, dtype=np.uint8)
    mask = rng.random(WS.grid_shape) < 2e-4
    states[mask] = OCCUPIED
    field.refresh(states)
    centres = field.origin + np.argwhere(mask) * field.voxel
    lo, hi = field.origin - 0.01, field.origin + (np.asarray(WS.grid_shape) - 1) * field.voxel + 0.01
    p = rng.uniform(lo, hi, size=(4000, 3))                        # on the grid and beside it
    truth = np.sqrt(((p[:, None, :] - centres[None]) ** 2).sum(-1)).min(axis=1)
    near = field.lookup_nearest(p)[:, 0]
    assert (near <= truth + 1e-6).all()                          # never more than the truth (off the grid too)
    on_grid = ((p >= field.origin) & (p <= hi - 0.01)).all(axis=1)
    inside = on_grid & (truth < 0.8 * field.cap)                   # on the grid, below the ceiling
    assert inside.sum() > 100 and (near[on_grid] <= field.cap + 1e-6).all()
    # looser than the truth by at most a voxel diagonal (half to the centre, half back)
    assert (near[inside] >= truth[inside] - np.sqrt(3.0) * field.voxel - 1e-6).all()


def _down(p: np.ndarray) -> np.ndarray:
    """T_world_scanner looking down world −z with its window at p (3,) m."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = p
    return T


def _plane_shield(cfg: ClearanceConfig = ClearanceConfig(unknown_band=0)) -> tuple[ClearanceShield, float]:
    shield = ClearanceShield(WS, cfg)
    states = np.full(WS.grid_shape, UNKNOWN, dtype=np.uint8)
    states[:, :, 10] = OCCUPIED
    shield.refresh(states)
    return shield, float(shield.field.origin[2] + 10 * shield.field.voxel)


def test_wand_clearance_is_the_distance_from_its_capsule_and_approaches_are_held():
    shield, z = _plane_shield()
    c = np.array([WS.centre[0], WS.centre[1], 0.0])
    # the window is on the capsule's surface, so looking straight down its clearance is the height
    assert shield.clearance_at(_down(c + [0, 0, z + 0.005]))[0] == pytest.approx(0.005, abs=5e-5)
    down = shield.check_motion(_down(c + [0, 0, z + 0.0035]), _down(c + [0, 0, z + 0.0025]))
    assert not down.ok and down.clearance == pytest.approx(0.0025, abs=1e-4)   # the wand lies flat: any part
    assert "held" in down.detail and down.limit == shield.cfg.clearance
    assert shield.activations == 1
    up = shield.check_motion(_down(c + [0, 0, z + 0.0025]), _down(c + [0, 0, z + 0.0028]))
    assert up.ok and "moving away" in up.detail                   # backing off is always allowed
    side = shield.check_motion(_down(c + [0, 0, z + 0.006]), _down(c + [0.004, 0, z + 0.006]))
    assert side.ok and side.detail == ""
    # a fast step straight through the margin is caught along the way, not only at its end
    through = shield.check_motion(_down(c + [0, 0, z + 0.02]), _down(c + [0, 0, z + 0.004]))
    assert through.ok
    through = shield.check_motion(_down(c + [0, 0, z + 0.02]), _down(c + [0, 0, z + 0.001]))
    assert not through.ok


def test_unknown_band_has_its_own_clearance():
    shield, z = _plane_shield(ClearanceConfig(unknown_band=1, unknown_clearance=0.0015))
    c = np.array([WS.centre[0], WS.centre[1], 0.0])
    seen, unknown = shield.clearance_at(_down(c + [0, 0, z + 0.004]))
    assert seen == pytest.approx(0.004, abs=5e-5) and unknown == pytest.approx(0.002, abs=5e-5)
    v = shield.check_motion(_down(c + [0, 0, z + 0.0045]), _down(c + [0, 0, z + 0.0031]))
    assert not v.ok and v.surface == "unknown" and v.limit == 0.0015


def test_shield_config_is_in_the_safety_file_and_validated():
    cfg = load_safety_config()
    assert cfg.clearance == ClearanceConfig() and cfg.contact.force_threshold == 6.0
    with pytest.raises(ConfigError, match="safety.clearance.clearance"):
        from_dict(SafetyConfig, {"clearance": {"clearance": 0.5}}, prefix="safety")
    with pytest.raises(ConfigError, match="band_voxels"):
        ClearanceShield(WS, ClearanceConfig(band_voxels=5))


# ----------------------------------------------------------------------------- the supervisor

KIN = Kinematics()
Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


def _supervisor_over_surface(gap: float) -> Supervisor:
    """A supervisor whose shield sees a horizontal plane ``gap`` m below the wand at Q0 (the
    grid moved there, the plane on the centres of its voxel layer 10)."""
    probe = ClearanceShield(WS, ClearanceConfig(unknown_band=0))
    pts = (KIN.fk(Q0, "scanner") @ np.c_[probe.points, np.ones(len(probe.points))].T).T[:, :3]
    low = pts[np.argmin(pts[:, 2])]
    z_plane = low[2] - probe.wand.radius - gap
    half_z = 0.5 * WS.grid_shape[2] * WS.voxel_size
    ws = replace(WS, centre=(float(low[0]), float(low[1]), float(z_plane + half_z - 10.5 * WS.voxel_size)))
    shield = ClearanceShield(ws, ClearanceConfig(unknown_band=0))
    states = np.full(ws.grid_shape, UNKNOWN, dtype=np.uint8)
    states[:, :, 10] = OCCUPIED
    shield.refresh(states)
    return Supervisor(load_safety_config(), 0.01, shield=MotionShield(shield, lambda q: KIN.fk(q, "scanner")))


def _tick(sup: Supervisor, t: int, q: np.ndarray, dq: np.ndarray, **kw) -> object:
    J = KIN.jacobian(q, "tcp")
    proposal = ProposedCommand(q, dq, np.zeros(7), KIN.fk(q, "tcp")[:3, 3], J @ dq)
    return sup.on_tick(TickInputs(now_ns=t, joint_state_stamp_ns=t, q_meas=q, dq_meas=np.zeros(7),
                                  alive={"fr3_driver": True, "scanner_driver": True},
                                  proposed=proposal, **kw))


def test_supervisor_holds_a_command_that_would_bring_the_wand_too_close_and_never_escalates():
    sup = _supervisor_over_surface(gap=0.0034)
    alive = {"fr3_driver": True, "scanner_driver": True}
    d = sup.on_tick(TickInputs(now_ns=0, joint_state_stamp_ns=0, q_meas=Q0, dq_meas=np.zeros(7), alive=alive))
    assert d.command is not None                                  # seeded at Q0
    # a slow joint-4 motion that lowers the wand
    dq = np.zeros(7)
    lower = KIN.fk(Q0 + [0, 0, 0, 0.01, 0, 0, 0], "tcp")[2, 3] < KIN.fk(Q0, "tcp")[2, 3]
    dq[3] = 0.01 if lower else -0.01
    events, t = [], 0
    for _ in range(80):                                           # 0.8 s: past reject_fault_ticks
        t += 10_000_000
        d = _tick(sup, t, sup.last_command.q + dq * 0.01, dq)
        events += d.events
        if d.reaction is Reaction.HOLD:
            dq_hold = d.command.dq
    onsets = [e for e in events if e.rule is Rule.CLEARANCE and e.active]
    assert len(onsets) == 1 and 0.0 < onsets[0].value < 0.003 and onsets[0].limit == 0.003
    assert d.reaction is Reaction.HOLD and d.reasons == (Rule.CLEARANCE,) and d.adopt_targets
    assert not np.any(dq_hold) and sup.scan.state.value != "fault"
    # backing off passes at once
    t += 10_000_000
    d = _tick(sup, t, sup.last_command.q - dq * 0.01, -dq)
    assert d.reaction is Reaction.PASS, d.reasons


def test_contact_force_above_the_threshold_faults():
    sup = Supervisor(load_safety_config(), 0.01)
    base = dict(joint_state_stamp_ns=0, q_meas=Q0, dq_meas=np.zeros(7),
                alive={"fr3_driver": True, "scanner_driver": True})
    assert sup.on_tick(TickInputs(now_ns=0, contact_force=5.9, **base)).reaction is Reaction.PASS
    d = sup.on_tick(TickInputs(now_ns=10_000_000, contact_force=6.5, **base))
    assert d.reaction is Reaction.FAULT and Rule.CONTACT in d.reasons
    onset = [e for e in d.events if e.rule is Rule.CONTACT][0]
    assert (onset.value, onset.limit) == (6.5, 6.0) and "6.5 N" in onset.detail
    sup2 = Supervisor(load_safety_config(), 0.01)
    assert sup2.on_tick(TickInputs(now_ns=0, contact_force=float("nan"), **base)).reaction is Reaction.FAULT


def _status_force(state) -> float:
    """The runtime's path: a RobotState → the driver's ArmStatus (real codec) → |force| (N)."""
    from oralscan.drivers.fr3.driver import _floats
    msg = protocol.make(protocol.ARM_STATUS, header=protocol.header(1, ""), robot_mode=int(state.robot_mode),
                        active_errors=[], fault_latched=False, fault_text="", control_command_success_rate=1.0,
                        commands_received=0, commands_rejected=0, commands_foreign=0, commander="",
                        tau_j=_floats(state, "tau_J", 7), tau_ext_hat_filtered=_floats(state, "tau_ext_hat_filtered", 7),
                        o_f_ext_hat_k=_floats(state, "O_F_ext_hat_K", 6), k_f_ext_hat_k=_floats(state, "K_F_ext_hat_K", 6))
    back = protocol.decode(protocol.ARM_STATUS, protocol.encode(protocol.ARM_STATUS, msg))
    return float(np.linalg.norm(np.asarray(back.o_f_ext_hat_k)[:3]))


def test_one_contact_path_for_the_real_arm_and_the_twin():
    # the real arm: pylibfranka's RobotState field names, converted by the driver's adapter
    fake = types.SimpleNamespace(
        q=Q0, q_d=Q0, dq=np.zeros(7), tau_J=np.ones(7), time=types.SimpleNamespace(to_sec=lambda: 1.0),
        robot_mode=types.SimpleNamespace(name="Move"), current_errors="[]", control_command_success_rate=1.0,
        tau_ext_hat_filtered=np.zeros(7), O_F_ext_hat_K=np.array([0.0, 3.0, 9.0, 0.1, 0.0, 0.0]),
        K_F_ext_hat_K=np.zeros(6))
    adapter = PylibfrankaRobot.__new__(PylibfrankaRobot)
    real = adapter.convert_state(fake)
    assert real.robot_mode is RobotMode.MOVE
    # the twin: the MuJoCo world pressed into the jaw, read through the same robot interface
    from oralscan.sim_twin.jaws import generate_jaw
    from oralscan.sim_twin.mujoco_robot import MujocoRobot
    from oralscan.sim_twin.rollout import LockstepRollout, RolloutConfig
    ro = LockstepRollout(generate_jaw(0, "lower"), RolloutConfig(mujoco=True))
    world = ro.arm.world
    world.reset(ro.q_start)
    T = KIN.fk(ro.q_start, "tcp")
    T[2, 3] -= 0.02
    q_in = KIN.solve_ik(ro.q_start, T, max_iters=300).q
    robot = MujocoRobot(world, realtime=False)
    assert _status_force(robot.read_once()) == 0.0
    for k in range(250):
        world.set_target(ro.q_start + (q_in - ro.q_start) * min(1.0, k / 200))
        twin = robot.read_once()                                  # one 1 ms libfranka period
    for state, expect_fault in ((real, True), (twin, True)):
        force = _status_force(state)
        sup = Supervisor(load_safety_config(), 0.01)
        d = sup.on_tick(TickInputs(now_ns=0, joint_state_stamp_ns=0, q_meas=Q0, dq_meas=np.zeros(7),
                                   alive={"fr3_driver": True, "scanner_driver": True}, contact_force=force))
        assert (Rule.CONTACT in d.reasons) is expect_fault, force
