"""The hardened bus end to end: ``oralscan-pki`` certificates, the ``oralscan-router`` process with
the deny-by-default ACL, and real client sessions on loopback (router port 7643, open-bus port
7644). The FR3 driver runs on the FakeRobot; every node opens its session the way the programs do
(:func:`oralscan.drivers.secure_bus.plan_bus` on the ``--security`` files ``oralscan-pki`` wrote).

The default run shows a stranger (a CA-signed certificate that holds no role, a client without a
certificate, plain TCP) refused — join, queries, joint commands under a forged Zenoh id, fake
status, fault injection, e-stop — while the runtime's identity still commands and the
operator's e-stop still brakes. ``test_secured_twin_scan_refuses_a_stranger`` (slow) runs a
whole twin scan through the CLI with TLS + ACL on.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from oralscan.drivers import bus
from oralscan.drivers import protocol as p
from oralscan.drivers.config import ConfigError
from oralscan.drivers.fr3.driver import FR3Driver
from oralscan.drivers.fr3.robot_interface import FakeRobot
from oralscan.drivers.pki import PKIError, make_pki
from oralscan.drivers.router import load_router
from oralscan.drivers.secure_bus import BusPlan, load_security_file, plan_bus
from oralscan.drivers.security import NodeSecurity, tls_endpoint
from oralscan.runtime import cli as runtime_cli
from oralscan.runtime.runtime_config import load_runtime_config
from oralscan.sim_twin.node import inject_key

NS = "sectest"
KEYS = p.Keys(NS)
ROUTER_PORT = 7643
OPEN_PORT = 7644
Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
AWAY = Q0 + np.array([0.15, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # what the stranger wants: joint 1 +0.15 rad
QUIET_S = 1.0          # how long refused traffic gets to (not) arrive
PROC_TIMEOUT_S = 120.0  # bound on any child process (a loaded CI host starts Python slowly)


def _wait(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _kill(proc: subprocess.Popen) -> None:
    """SIGTERM the child's process group, SIGKILL it if it lingers."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10.0)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A lab PKI from make_pki (router on 127.0.0.1:ROUTER_PORT), plus a CA-signed 'stranger'
    certificate that no ACL role names."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is needed to make certificates")
    d = make_pki(tmp_path_factory.mktemp("pki") / "lab", port=ROUTER_PORT, namespace=NS)
    run = lambda *a: subprocess.run(["openssl", *a], cwd=d, check=True, capture_output=True,
                                 timeout=30, start_new_session=True)
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", "stranger.key", "-out", "stranger.csr", "-subj", "/CN=stranger")
    (d / "stranger.ext").write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                                    "extendedKeyUsage=clientAuth\nsubjectAltName=DNS:localhost\n")
    run("x509", "-req", "-in", "stranger.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "stranger.pem", "-days", "2", "-extfile", "stranger.ext")
    os.chmod(d / "stranger.key", 0o600)
    (d / "stranger.toml").write_text((d / "monitor.toml").read_text().replace("monitor.", "stranger."))
    return d


@pytest.fixture(scope="module")
def router(pki):
    """``oralscan-router`` as a child process (own session, killed by group)."""
    log_path = pki / "router.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "oralscan.drivers.router", "--config",
                                 str(pki / "router.toml")], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        up = _wait(lambda: proc.poll() is not None or "listening" in log_path.read_text(), PROC_TIMEOUT_S)
        assert up and proc.poll() is None, f"router did not come up: {log_path.read_text()[-2000:]}"
        yield proc
    finally:
        _kill(proc)


def _answered(session: zenoh.Session, key: str, timeout_s: float = 0.5) -> int:
    """How many good replies a query on ``key`` gets (a refused query gets none: no reply at all,
    or zenoh's own 'Timeout' error reply when the router dropped it)."""
    return sum(1 for rep in session.get(key, timeout=timeout_s) if rep.ok is not None)


def _node(pki: Path, name: str, role: str, program: str = "test") -> BusPlan:
    return plan_bus(program, load_security_file(pki / f"{name}.toml"), (role,))


def _connects(connect, security=None):
    try:
        s = bus.open_session(connect=[connect], mode="client", security=security)
    except zenoh.ZError:
        return False
    try:
        return bus.wait_for_peers(s, 1, 2.0)
    finally:
        s.close()


# --------------------------------------------------------------------------------------------
# Configuration: which programs may open which bus
# --------------------------------------------------------------------------------------------

def test_the_real_arm_refuses_an_open_bus_unless_told_and_roles_are_checked(pki, tmp_path):
    with pytest.raises(ConfigError, match="--insecure-open-bus"):
        plan_bus("oralscan-runtime", None, ("runtime",), listen=("tcp/127.0.0.1:7447",), real_arm=True)
    plan = plan_bus("oralscan-runtime", None, ("runtime",), listen=("tcp/127.0.0.1:7447",),
                    real_arm=True, insecure=True)
    assert not plan.hardened and "OPEN bus" in plan.describe()
    assert not plan_bus("oralscan-twin", None, ("twin",), listen=("tcp/127.0.0.1:7447",)).hardened
    runtime = load_security_file(pki / "runtime.toml")
    plan = plan_bus("oralscan-runtime", runtime, ("runtime",), real_arm=True)
    assert plan.hardened and plan.mode == "client" and plan.listen == ()
    assert plan.connect == (tls_endpoint(ROUTER_PORT, "localhost"),)
    with pytest.raises(ConfigError, match="oralscan-ctl plays 'operator' or 'monitor'"):
        plan_bus("oralscan-ctl", runtime, ("operator", "monitor"))
    with pytest.raises(ConfigError, match="must not listen"):
        plan_bus("oralscan-runtime", runtime, ("runtime",), listen=("tls/127.0.0.1:1",))
    with pytest.raises(ConfigError, match="not security.transport"):
        plan_bus("oralscan-runtime", runtime, ("runtime",), connect=("tcp/127.0.0.1:1",))
    with pytest.raises(ValueError, match="router endpoint"):
        NodeSecurity(role="runtime", router=("tcp/localhost:7447",))
    # [security] in a runtime config is accepted, its paths relative to the config file
    text = (pki / "runtime.toml").read_text().replace('"runtime.', f'"{pki}/runtime.')
    text = text.replace('"ca.pem"', '"../' + os.path.relpath(pki / "ca.pem", tmp_path) + '"')
    cfg_dir = tmp_path / "cfg"
    cfg_dir.mkdir()
    (cfg_dir / "rt.toml").write_text(text)
    cfg = load_runtime_config(cfg_dir / "rt.toml")
    assert cfg.security.role == "runtime" and Path(cfg.security.root_ca_certificate) == pki / "ca.pem"
    (cfg_dir / "bad.toml").write_text(text.replace('role = "runtime"', 'role = "admin"'))
    with pytest.raises(ConfigError, match="security.role = 'admin' is not allowed"):
        load_runtime_config(cfg_dir / "bad.toml")


def test_runtime_cli_for_fr3_exits_2_with_one_line_on_an_open_bus(capsys):
    assert runtime_cli.main(["--robot", "fr3", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--insecure-open-bus" in err and "Traceback" not in err


def test_pki_writes_keys_600_and_a_router_config_that_loads(pki):
    for name in ("ca", "router", "runtime", "arm_driver", "scanner_driver", "twin", "operator", "monitor"):
        assert (pki / f"{name}.pem").is_file()
        assert (pki / f"{name}.key").stat().st_mode & 0o077 == 0
    router, security = load_router(pki / "router.toml")
    assert router.listen == (f"tls/127.0.0.1:{ROUTER_PORT}",)
    assert security.access.namespace == NS and security.access.runtime == ("runtime",)
    assert security.access.operator == ("operator",) and security.access.twin == ("twin",)
    for name, role in (("runtime", "runtime"), ("arm_driver", "arm_driver"), ("twin", "twin")):
        assert load_security_file(pki / f"{name}.toml").role == role
    with pytest.raises(PKIError, match="already holds a PKI"):
        make_pki(pki)


def test_router_refuses_a_busy_port_and_an_open_config_in_one_line(pki, router, tmp_path, capsys):
    from oralscan.drivers import router as router_mod

    assert router_mod.main(["--config", str(pki / "router.toml")]) == 2  # the fixture holds the port
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"tls/127.0.0.1:{ROUTER_PORT}" in err
    (tmp_path / "open.toml").write_text('[router]\nlisten = ["tcp/127.0.0.1:1"]\n'
                                        '[security]\nidentity = "none"\ntransport = "tcp"\n')
    assert router_mod.main(["--config", str(tmp_path / "open.toml")]) == 2
    assert "must authenticate" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# A stranger on the hardened bus
# --------------------------------------------------------------------------------------------

def test_hardened_bus_refuses_a_stranger_and_the_arm_moves_0_rad(pki, router):
    """Through the real router: the stranger cannot join without a certificate or over TCP; with
    a CA-signed certificate that holds no role, its queries (scan start, reset, status, the twin's
    fault injection) go unanswered, its joint commands under the runtime's own Zenoh id and
    source id (stamped ahead) never reach the driver, its fake runtime/arm status reaches no
    monitor and its e-stop no driver. Meanwhile the runtime's commands are applied, the arm moves
    0 rad, and the operator's e-stop makes the driver brake on its own."""
    router_ep = tls_endpoint(ROUTER_PORT, "localhost")
    # join: no certificate, a plain TCP client
    no_cert = NodeSecurity(identity="none", transport="tls",
                           root_ca_certificate=str(pki / "ca.pem"), certificate="", private_key="")
    assert not _connects(router_ep, no_cert)
    assert not _connects(f"tcp/127.0.0.1:{ROUTER_PORT}")

    robot = FakeRobot(Q0, realtime=True)
    sessions: list[zenoh.Session] = []
    driver = None
    try:
        arm = _node(pki, "arm_driver", "arm_driver").open()
        sessions.append(arm)
        runtime = _node(pki, "runtime", "runtime").open()
        sessions.append(runtime)
        operator = _node(pki, "operator", "operator").open()
        sessions.append(operator)
        monitor = _node(pki, "monitor", "monitor").open()
        sessions.append(monitor)
        twin = _node(pki, "twin", "twin").open()
        sessions.append(twin)
        driver = FR3Driver(arm, robot, keys=KEYS)
        driver.start()
        assert driver.wait_ready(30.0)

        # what the runtime and the twin serve; what a monitor sees
        served: list[str] = []
        statuses, arm_statuses = bus.RingBuffer(1000), bus.RingBuffer(1000)

        def serve(query):
            served.append(str(query.key_expr))
            bus.reply(query, str(query.key_expr), p.RUNTIME_STATUS,
                      p.make(p.RUNTIME_STATUS, header=p.header(time.time_ns(), "world"), state=1))

        handles = [runtime.declare_queryable(k, serve) for k in (KEYS.scan_start, KEYS.reset, KEYS.status_query)]
        handles.append(twin.declare_queryable(inject_key(NS), serve))
        bus.subscribe(monitor, KEYS.status, p.RUNTIME_STATUS, statuses.put)
        bus.subscribe(monitor, KEYS.arm_status, p.ARM_STATUS, arm_statuses.put)
        status_pub = bus.Publisher(runtime, KEYS.status, p.RUNTIME_STATUS)
        command_pub = bus.Publisher(runtime, KEYS.joint_command, p.JOINT_STATE)

        # the runtime commands (hold Q0) and is followed; the operator's query is answered
        assert _wait(lambda: (command_pub.put(p.joint_state(time.time_ns(), Q0, np.zeros(7))),
                              driver.stats.commands_applied > 0)[1], 30.0)
        assert driver.status_message().commander == command_pub.source_id
        assert len(bus.request(operator, KEYS.scan_start, p.RUNTIME_STATUS, timeout_s=5.0)) == 1
        assert _wait(lambda: (status_pub.put(p.make(p.RUNTIME_STATUS, header=p.header(time.time_ns(), "world"),
                                                    state=2)), len(statuses) > 0)[1], 10.0)
        statuses.drain()
        arm_statuses.drain()
        served.clear()

        # the stranger: under the runtime's Zenoh id the router does not let it join (the id is
        # taken); under its own id it joins, and forges the runtime's source id on each sample
        stranger_sec = load_security_file(pki / "stranger.toml")
        try:
            stranger = bus.open_session(connect=[router_ep], mode="client", security=stranger_sec,
                                        extra={"id": str(runtime.info.zid())})
        except zenoh.ZError:
            stranger = bus.open_session(connect=[router_ep], mode="client", security=stranger_sec)
        sessions.append(stranger)
        assert bus.wait_for_peers(stranger, 1, 10.0)  # it joined: refusal below is the ACL's

        stop = threading.Event()

        def runtime_holds():
            while not stop.is_set():
                command_pub.put(p.joint_state(time.time_ns(), Q0, np.zeros(7)))
                time.sleep(0.01)

        holder = threading.Thread(target=runtime_holds, daemon=True)
        holder.start()
        try:
            received, foreign = driver.stats.commands_received, driver.stats.commands_foreign
            forged = stranger.declare_publisher(KEYS.joint_command, encoding=bus.encoding_for(p.JOINT_STATE))
            fake_status = bus.Publisher(stranger, KEYS.status, p.RUNTIME_STATUS)
            fake_arm = bus.Publisher(stranger, KEYS.arm_status, p.ARM_STATUS)
            fake_estop = bus.Publisher(stranger, KEYS.estop, p.ESTOP)
            runtime_id = command_pub._pub.id
            deadline = time.monotonic() + QUIET_S
            seq = 10**6
            while time.monotonic() < deadline:
                seq += 1
                payload = p.encode(p.JOINT_STATE, p.joint_state(time.time_ns() + 10**8, AWAY, np.zeros(7)))
                forged.put(payload, source_info=zenoh.SourceInfo(runtime_id, seq))
                fake_status.put(p.make(p.RUNTIME_STATUS, header=p.header(time.time_ns(), "forged"), state=4))
                fake_arm.put(p.make(p.ARM_STATUS, header=p.header(time.time_ns(), "forged"), fault_latched=True))
                fake_estop.put(p.make(p.ESTOP, header=p.header(time.time_ns(), ""), engaged=True,
                                      source="stranger", reason="forged"))
                time.sleep(0.01)
            for key in (KEYS.scan_start, KEYS.reset, KEYS.status_query, inject_key(NS)):
                assert _answered(stranger, key) == 0, key
            time.sleep(0.3)  # anything in flight lands
        finally:
            stop.set()
            holder.join(timeout=5.0)
        stats = driver.stats
        assert stats.commands_received > received        # the runtime's commands still flow
        assert stats.commands_foreign == foreign == 0     # none of the stranger's arrived
        assert not driver.estopped and served == []
        assert all(r.decode().header.frame_id != "forged" for r in statuses.drain())
        assert all(not r.decode().fault_latched for r in arm_statuses.drain())
        assert driver.status_message().commander == command_pub.source_id
        assert np.abs(robot.writes - Q0).max() == 0.0       # 0 rad moved

        # the operator's e-stop reaches the driver without any runtime in between
        estop = bus.Publisher(operator, KEYS.estop, p.ESTOP)
        assert _wait(lambda: (estop.put(p.make(p.ESTOP, header=p.header(time.time_ns(), ""), engaged=True,
                                               source="operator", reason="test")), driver.estopped)[1], 10.0)
        for h in handles:
            h.undeclare()
    finally:
        if driver is not None:
            driver.stop()
        for s in reversed(sessions):
            s.close()


# --------------------------------------------------------------------------------------------
# A whole secured twin scan (slow)
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_secured_twin_scan_refuses_a_stranger(pki, router, tmp_path):
    """``oralscan-runtime --robot twin`` with TLS + ACL on: the runtime and its twin child are
    clients of the router; during the scan a stranger's commands, e-stops, scan-stop queries and
    fault injection change nothing, and the scan ends on its own terms."""
    runs = tmp_path / "runs"
    cmd = [sys.executable, "-m", "oralscan.runtime.cli", "--robot", "twin", "--once", "--quiet",
           "--horizon", "5", "--runs", str(runs), "--security", str(pki / "runtime.toml"),
           "--twin-security", str(pki / "twin.toml")]
    cfg_path = tmp_path / "twin_ns.toml"
    from oralscan.runtime.runtime_config import CONFIG_DIR
    text = (CONFIG_DIR / "twin.toml").read_text().replace('namespace = "oralscan"', f'namespace = "{NS}"')
    # a loaded host slows the twin's approach; this test is about who may act, not about time
    text = text.replace("[control]\n", "[control]\nwaypoint_timeout_s = 300.0\n", 1)
    text = text.replace("joint_state_hold_s = 0.2 ", "joint_state_hold_s = 1.0 ", 1)
    text = text.replace("step_timeout_s = 1.0", "step_timeout_s = 20.0", 1)
    cfg_path.write_text(text.replace("joint_state_fault_s = 0.5 ", "joint_state_fault_s = 5.0 ", 1))
    cmd += ["--config", str(cfg_path)]
    log_path = tmp_path / "runtime.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    stranger = None
    try:
        stranger = bus.open_session(connect=[tls_endpoint(ROUTER_PORT, "localhost")], mode="client",
                                    security=load_security_file(pki / "stranger.toml"))
        pub = bus.Publisher(stranger, KEYS.joint_command, p.JOINT_STATE)
        estop = bus.Publisher(stranger, KEYS.estop, p.ESTOP)
        deadline = time.monotonic() + 600.0
        while proc.poll() is None and time.monotonic() < deadline:
            pub.put(p.joint_state(time.time_ns(), AWAY, np.zeros(7)))
            estop.put(p.make(p.ESTOP, header=p.header(time.time_ns(), ""), engaged=True, source="x", reason="x"))
            for key in (KEYS.scan_stop, inject_key(NS)):
                assert _answered(stranger, key, 0.2) == 0, key
        assert proc.wait(timeout=30.0) == 0, log_path.read_text()[-3000:]
    finally:
        if stranger is not None:
            stranger.close()
        _kill(proc)
    [run_dir] = list(runs.iterdir())
    summary = json.loads((run_dir / "runtime_summary.json").read_text())
    assert summary["termination"] in ("success", "horizon"), summary
    assert not summary["faults"], summary["faults"]
    assert (run_dir / "metrics.json").exists()


# --------------------------------------------------------------------------------------------
# The router's systemd unit
# --------------------------------------------------------------------------------------------

def test_router_unit_parses_and_verifies(tmp_path):
    """Its ExecStart goes through the router's own parser; ``systemd-analyze verify`` (where
    installed) accepts it with the command replaced by /bin/true (the venv is not installed)."""
    import configparser
    import re

    from oralscan.drivers import router as router_mod

    unit = Path(__file__).resolve().parents[1] / "systemd" / "oralscan-router.service"
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read_string(unit.read_text())
    s = cp["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main" and s["WatchdogSec"] == "10s"
    prog, *argv = s["ExecStart"].split()
    assert prog == "/opt/oralscan/.venv/bin/oralscan-router"
    args = router_mod._parser().parse_args(argv)
    assert args.config == Path("/etc/oralscan/pki/router.toml")
    assert cp["Install"]["WantedBy"] == "oralscan.target"
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed")
    copy = tmp_path / unit.name
    copy.write_text(re.sub(r"(?m)^ExecStart=.*$", "ExecStart=/bin/true", unit.read_text()))
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", str(copy)], capture_output=True,
                          text=True, timeout=60, stdin=subprocess.DEVNULL, start_new_session=True)
    ours = [line for line in (done.stdout + done.stderr).splitlines() if "oralscan" in line]
    assert done.returncode == 0 and ours == [], done.stdout + done.stderr
