"""The online correction inside ScanSession (the hook) and in the runtime's configuration.

Real parts: the FR3 kinematics (pinocchio), the SimScanner rendering a generated jaw, the
TriStateMemory, a random ONNX policy through onnxruntime, a Zenoh session on loopback.
"""

from __future__ import annotations

import numpy as np
import pytest

from oralscan.drivers import bus
from oralscan.drivers.transforms import make_pose, so3_exp
from oralscan.policy_models.export import export_random_policy
from oralscan.runtime.kinematics import Kinematics
from oralscan.runtime.observation import DepthFrame
from oralscan.runtime.policy import OnnxPolicy
from oralscan.runtime.pose_history import JointHistoryConfig, JointStateHistory
from oralscan.runtime.registration import PoseCorrector, RegistrationConfig
from oralscan.runtime.runtime_config import CONFIG_DIR, load_runtime_config
from oralscan.runtime.session import ScanSession
from oralscan.runtime.workspace import WorkspaceConfig
from oralscan.sim_twin.jaws.generator import generate_jaw
from oralscan.sim_twin.scanner import SimScanner, SimScannerConfig

PERIOD_NS = 50_000_000
Q_SEED = np.array([0.366, 0.52, 0.305, -2.025, -1.093, 1.115, -0.455])
JAW_AT = np.array([0.45, 0.0, 0.2])
PROBE = np.array([[x, y, 0.0115] for x in (-0.008, 0.0, 0.008) for y in (-0.0066, 0.0, 0.0066)])
E = make_pose(so3_exp(np.array([0.004, -0.003, 0.005])), np.array([0.0004, -0.0003, 0.0002]))
"""The injected hand-eye error (scanner side): 0.54 mm, 0.40°."""
ZENOH_PORT = 7851


def _surface_error(T: np.ndarray, T_true: np.ndarray) -> float:
    """m, RMS displacement of the field of view at 11.5 mm between two scanner poses."""
    d = PROBE @ (T[:3, :3] - T_true[:3, :3]).T + (T[:3, 3] - T_true[:3, 3])
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    jaw = generate_jaw(0, "lower")
    scanner = SimScanner(SimScannerConfig(noise=False))
    scanner.set_mesh(jaw.vertices + JAW_AT, jaw.faces)
    kin = Kinematics()
    believed = Kinematics(T_flange_scanner=kin.T_flange_scanner @ E, T_scanner_tcp=kin.T_scanner_tcp)
    ws = WorkspaceConfig(centre=tuple(float(c) for c in jaw.dental_centre + JAW_AT))
    T0 = np.eye(4)
    T0[:3, :3] = np.diag([1.0, -1.0, -1.0])          # scanner looking straight down
    T0[:3, 3] = jaw.landmarks["mb_cusp_36"] + JAW_AT
    qs, q = [], Q_SEED
    for k in range(8):                              # 0.7 mm steps along world y, over the molar
        T = T0.copy()
        T[1, 3] += 0.0007 * k
        ik = kin.solve_ik(q, T, max_iters=300)
        assert ik.ok
        q = ik.q
        qs.append(q)
    policy = OnnxPolicy(export_random_policy(tmp_path_factory.mktemp("pol") / "random.onnx", seed=0))
    return dict(scanner=scanner, kin=kin, believed=believed, ws=ws, qs=qs, policy=policy, T0=T0)


def _session(world, corrector: PoseCorrector) -> tuple[ScanSession, JointStateHistory]:
    """A session on the *believed* kinematics (hand-eye error E) whose memory already holds
    three frames integrated with the true poses (a model of the molar to register to)."""
    session = ScanSession(world["policy"], world["believed"], corrector=corrector)
    session.reset(world["ws"])
    sc, kin = world["scanner"], world["kin"]
    for q in world["qs"][:3]:
        T = kin.fk(q, "scanner")
        session.memory.update(sc.render(T), sc.K, T)
    history = JointStateHistory(JointHistoryConfig(max_gap=0.2))
    return session, history


def _frame(world, history: JointStateHistory, k: int, q: np.ndarray) -> DepthFrame:
    history.push(k * PERIOD_NS, q, np.zeros(7))
    return DepthFrame(k * PERIOD_NS, world["scanner"].render(world["kin"].fk(q, "scanner")), world["scanner"].K)


def test_session_corrector_recovers_a_known_offset_over_a_few_frames(world):
    corrector = PoseCorrector(RegistrationConfig(enabled=True))
    session, history = _session(world, corrector)
    n_before = len(session.memory.cloud())
    errors = []
    for k, q in enumerate(world["qs"][1:6]):
        record = session.step(_frame(world, history, k, q), history)
        assert record is not None
        T_true = world["kin"].fk(q, "scanner")
        np.testing.assert_allclose(record.T_world_scanner_kinematic, T_true @ E, atol=1e-9)
        assert record.registration is not None and record.registration.status == "accepted"
        errors.append((_surface_error(record.T_world_scanner_kinematic, T_true),
                       _surface_error(record.T_world_scanner_capture, T_true)))
        # proprioception and the TCP stay kinematic (the believed model), not corrected
        np.testing.assert_allclose(record.T_world_tcp, world["believed"].fk(q, "tcp"), atol=1e-12)
    kin_err, used_err = np.array(errors).T
    assert np.all(kin_err > 4e-4)
    assert np.all(used_err[1:] < 3e-5), used_err          # from the second frame on: within 30 µm
    assert corrector.accepted == 5 and session.drops.total == 0
    # each accepted pair keeps the measured joints and the stamp its kinematic pose came from
    np.testing.assert_allclose(np.array(corrector.pair_joints), np.array(world["qs"][1:6]), atol=1e-12)
    assert corrector.pair_stamps == [k * PERIOD_NS for k in range(5)]
    assert len(session.memory.cloud()) > n_before         # the frames were integrated
    # the filtered offset is the inverse of the injected error
    np.testing.assert_allclose(corrector.T_corr, np.linalg.inv(E), atol=5e-4)


def test_session_frame_with_too_little_overlap_is_rejected_not_applied(world):
    corrector = PoseCorrector(RegistrationConfig(enabled=True))
    session, history = _session(world, corrector)
    far = world["T0"].copy()
    far[:3, 3] += np.array([0.0, -0.016, 0.0])                # 16 mm along the arch: a sliver
    ik = world["kin"].solve_ik(world["qs"][0], far, max_iters=300)
    assert ik.ok
    record = session.step(_frame(world, history, 0, ik.q), history)
    assert record is not None                                  # new surface: integrated ...
    rep = record.registration
    assert rep.status == "rejected" and rep.reason in ("no_overlap", "low_fitness"), rep
    np.testing.assert_array_equal(record.T_world_scanner_capture, record.T_world_scanner_kinematic)
    np.testing.assert_array_equal(corrector.T_corr, np.eye(4))    # ... and nothing applied
    assert corrector.rejected[rep.reason] == 1 and corrector.accepted == 0


def test_session_drops_a_frame_the_corrector_will_not_integrate(world):
    corrector = PoseCorrector(RegistrationConfig(enabled=True, max_step_translation=1e-5))
    session, history = _session(world, corrector)
    n_cloud = len(session.memory.cloud())
    assert session.step(_frame(world, history, 0, world["qs"][1]), history) is None
    assert session.drops["registration"] == 1 and session.steps == 0
    assert corrector.rejected["step_too_large"] == 1
    assert len(session.memory.cloud()) == n_cloud              # the memory did not change
    session.reset(world["ws"])
    assert corrector.rejected.total() == 0 and session.drops.total == 0


def test_runtime_config_registration_section_builds_the_service_corrector(tmp_path, world):
    from oralscan.runtime.service import RuntimeService
    assert not load_runtime_config().registration.enabled      # off by default
    path = tmp_path / "twin_registration.toml"
    path.write_text((CONFIG_DIR / "twin.toml").read_text() + "\n[registration]\nenabled = true\nmin_fitness = 0.5\n")
    cfg = load_runtime_config(path)
    assert cfg.registration == RegistrationConfig(enabled=True, min_fitness=0.5)
    z = bus.open_session(listen=[bus.endpoint(ZENOH_PORT)])
    try:
        service = RuntimeService(cfg, z, world["policy"], world["kin"])
        assert isinstance(service.session.corrector, PoseCorrector)
        assert service.session.corrector.cfg == cfg.registration
        plain = RuntimeService(load_runtime_config(), z, world["policy"], world["kin"])
        assert plain.session.corrector is None
    finally:
        z.close()


def _anchor_data(n: int, P: np.ndarray, Z: np.ndarray, rng: np.random.Generator, axes: str = "xyz"):
    """Kinematic poses K_i (tilted up to ±0.4 rad about the given axes, spread over 3 cm) and
    the model-frame poses M_i = P⁻¹ K_i Z a registration would find (10 µm, 0.1 mrad noise)."""
    K, M = [], []
    for _ in range(n):
        w = np.zeros(3)
        for ax in axes:
            w["xyz".index(ax)] = rng.uniform(-0.4, 0.4)
        Ki = make_pose(so3_exp(w), rng.uniform(-0.015, 0.015, 3))
        noise = make_pose(so3_exp(rng.normal(0.0, 1e-4, 3)), rng.normal(0.0, 1e-5, 3))
        K.append(Ki)
        M.append(np.linalg.inv(P) @ Ki @ Z @ noise)
    return K, M


def test_anchor_recovers_a_constant_handeye_error_in_world(world):
    rng = np.random.default_rng(1)
    P = make_pose(so3_exp(np.array([0.003, -0.004, 0.002])), np.array([0.0012, -0.0007, 0.0004]))
    Z = np.linalg.inv(E)                                 # the hand-eye residual to undo
    corrector = PoseCorrector(RegistrationConfig(enabled=True, anchor=True))
    K, M = _anchor_data(60, P, Z, rng)
    assert corrector.anchor() is None                     # nothing accepted yet
    corrector.pairs = list(zip(K, M))
    off = PoseCorrector(RegistrationConfig(enabled=True, anchor=False))
    off.pairs = list(zip(K, M))
    assert off.anchor() is None                           # switched off
    est = corrector.anchor()
    assert est is not None and est.n_frames == corrector.cfg.anchor_max_frames
    assert est.z_sd[0] < 5e-5 and est.z_sd[1] < 5e-3      # well conditioned: rotations about every axis
    np.testing.assert_allclose(est.T_world_model, P, atol=1e-4)   # of 1.4 mm, 5 mrad
    np.testing.assert_allclose(est.T_camera_correction, Z, atol=1e-4)
    assert est.residual < 3e-5
    # the session's reconstruction is the memory's cloud mapped into world by the estimate
    session, _ = _session(world, corrector)
    corrector.pairs = list(zip(K, M))
    cloud = np.array(session.memory.cloud(), dtype=np.float64)
    recon, applied = session.reconstruction()
    assert applied is not None
    np.testing.assert_allclose(recon, cloud @ est.T_world_model[:3, :3].T + est.T_world_model[:3, 3], atol=1e-6)
    assert len(session.memory.cloud()) == len(cloud)      # the memory is unchanged


def test_anchor_reports_what_it_cannot_separate_and_refuses_what_it_cannot_explain():
    rng = np.random.default_rng(2)
    P = make_pose(np.eye(3), np.array([0.001, 0.0, 0.0]))
    corrector = PoseCorrector(RegistrationConfig(enabled=True, anchor=True))
    K, M = _anchor_data(40, P, np.linalg.inv(E), rng, axes="z")
    corrector.pairs = list(zip(K, M))
    est = corrector.anchor()           # one rotation axis: Z's translation along it mixes with P's
    assert est is not None and est.z_sd[0] > 0.5 * corrector.cfg.anchor_prior_translation
    # the placement still agrees with the kinematic poses on average (the prior keeps Z small)
    assert np.linalg.norm(est.T_camera_correction[:3, 3]) < 1e-3
    assert est.residual < corrector.cfg.anchor_max_residual
    K, M = _anchor_data(40, P, np.linalg.inv(E), rng)
    drift = [make_pose(np.eye(3), np.array([0.0, 0.0, 3e-5 * i])) for i in range(40)]  # grows to 1.2 mm
    corrector.pairs = [(k, d @ m) for k, d, m in zip(K, drift, M)]
    corrector.pair_stamps = [100_000_000 * i for i in range(40)]                        # 0.3 mm/s
    est = corrector.anchor()                              # the frames' times: a drift model explains it
    assert est is not None and est.model == "constant+drift" and est.residual < 3e-5
    # placed by where the first frames agree (the drift's zero): to 20 µm over the frames' 3 cm
    x = np.array([[u, v, w] for u in (-0.015, 0.015) for v in (-0.015, 0.015) for w in (-0.015, 0.015)])
    placed = x @ est.T_world_model[:3, :3].T + est.T_world_model[:3, 3]
    assert np.max(np.linalg.norm(placed - (x @ P[:3, :3].T + P[:3, 3]), axis=1)) < 2e-5
    wrong = [make_pose(so3_exp(rng.normal(0.0, 0.02, 3)), rng.normal(0.0, 0.001, 3)) for _ in range(40)]
    corrector.pairs = [(k, w @ m) for k, w, m in zip(K, wrong, M)]                      # ~1 mm apart
    assert corrector.anchor() is None                     # no model explains registered poses this far off
    assert corrector.anchor_fit["constant_drift_residual"] > corrector.cfg.anchor_max_residual
    corrector.pair_stamps = []
    corrector.pairs = list(zip(K, M))[:corrector.cfg.anchor_min_frames - 1]
    assert corrector.anchor() is None                     # too few accepted frames


def test_anchor_compares_models_above_the_per_frame_noise_floor():
    """A hand-eye error under a per-frame jitter as large as the twin's (0.1 mm, 1 mrad): the
    residuals of every model sit on the jitter's floor, and only the part above it shows that
    the camera-side residual explains the poses (the placement alone is what stays wrong)."""
    rng = np.random.default_rng(5)
    P = make_pose(so3_exp(np.array([0.002, 0.001, -0.003])), np.array([0.0005, 0.0008, -0.0004]))
    Z = np.linalg.inv(E)
    K, M = _anchor_data(40, P, Z, rng)
    jitter = [make_pose(so3_exp(rng.normal(0.0, 1e-3, 3)), rng.normal(0.0, 1e-4, 3)) for _ in K]
    corrector = PoseCorrector(RegistrationConfig(enabled=True))
    corrector.pairs = [(k @ j, m) for k, j, m in zip(K, jitter, M)]     # the kinematic poses jitter
    corrector.pair_stamps = [50_000_000 * i for i in range(len(K))]
    est = corrector.anchor()
    fit = corrector.anchor_fit
    assert est is not None and est.model == "constant"
    assert est.noise_floor > 0.8 * est.residual                           # the residual is the jitter
    # compared raw, the residuals look alike: that test alone would refuse Z
    assert fit["constant_residual"] > corrector.cfg.anchor_camera_ratio * fit["placement_residual"]
    np.testing.assert_allclose(est.T_camera_correction[:3, 3], Z[:3, 3], atol=1e-4)


def test_anchor_model_choice_adds_only_the_terms_that_earn_themselves():
    from oralscan.runtime.registration import _choose_model
    r = {"placement": 400e-6, "constant": 390e-6, "placement+drift": 380e-6, "constant+drift": 50e-6}
    assert _choose_model(r, 20e-6, 0.5, 0.8) == "constant+drift"   # neither term alone, both together
    assert _choose_model(r, 20e-6, 0.5, None) == "placement"       # no stamps: no drift models
    r = {"placement": 100e-6, "constant": 20e-6, "placement+drift": 95e-6, "constant+drift": 19e-6}
    assert _choose_model(r, 10e-6, 0.5, 0.8) == "constant"         # the drift explains nothing more
    assert _choose_model(r, 95e-6, 0.5, 0.8) == "placement"        # at the noise floor: nothing more
