"""Access control on the bus over real loopback Zenoh sessions (ports 7482–7485).

A router enforces the deny-by-default ACL of :mod:`oralscan.drivers.security`; every other node is
a client. Certificates (a CA, one leaf per node, and a rogue CA) are made here with the
``openssl`` command line; the TLS tests are skipped where it is missing.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from oralscan.drivers import bus
from oralscan.drivers import protocol as p
from oralscan.drivers.config import ConfigError
from oralscan.drivers.protocol import ProtocolError
from oralscan.drivers.security import (ROLE_GRANTS, AccessControlConfig, NodeSecurity,
                                       RouterSecurity, access_control, load_access_control,
                                       load_node_security, router_config, tls_endpoint,
                                       write_router_config)

KEYS = p.Keys("acl_test")
RUNTIME_STAMP = 1_000_000_000       # stamps of authorised joint commands, ns
INTRUDER_STAMP = 900_000_000_000    # stamps of every forged message, ns
QUIET_S = 1.5                       # how long forged traffic gets to (not) arrive
LEAVES = ("router", "runtime", "arm_driver", "operator", "viewer", "stranger")


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------

def _wait(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _make_ca(d: Path, name: str, cn: str):
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={cn}",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _make_leaf(d: Path, name: str, cn: str, ca: str):
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}", cwd=d)
    (d / f"{name}.ext").write_text(
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext",
             cwd=d)
    os.chmod(d / f"{name}.key", 0o600)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA with one certificate per node (CN = file name), plus a rogue CA's 'runtime'."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is needed to make test certificates")
    d = tmp_path_factory.mktemp("pki")
    _make_ca(d, "ca", "oralscan-test-ca")
    for cn in LEAVES:
        _make_leaf(d, cn, cn, "ca")
    _make_ca(d, "rogue_ca", "rogue-ca")
    _make_leaf(d, "rogue_runtime", "runtime", "rogue_ca")
    return d


def _cert_node(pki: Path, name: str, ca: str = "ca") -> NodeSecurity:
    return NodeSecurity(identity="certificate", transport="tls",
                        root_ca_certificate=str(pki / f"{ca}.pem"),
                        certificate=str(pki / f"{name}.pem"), private_key=str(pki / f"{name}.key"))


def _cannot_connect(connect, security=None, extra=None):
    try:
        s = bus.open_session(connect=[connect], mode="client", security=security, extra=extra)
    except zenoh.ZError:
        return True
    s.close()
    return False


class Bench:
    """A driver stand-in (joint_command, estop) and a runtime stand-in (estop, scan queries)."""

    def __init__(self, driver, runtime):
        self.commands = bus.RingBuffer(10_000)
        self.driver_estops = bus.RingBuffer(1000)
        self.runtime_estops = bus.RingBuffer(1000)
        self.queries: list[str] = []
        bus.subscribe(driver, KEYS.joint_command, p.JOINT_STATE, self.commands.put)
        bus.subscribe(driver, KEYS.estop, p.ESTOP, self.driver_estops.put)
        bus.subscribe(runtime, KEYS.estop, p.ESTOP, self.runtime_estops.put)
        for key in (KEYS.scan_start, KEYS.scan_stop, KEYS.reset):
            runtime.declare_queryable(key, self._on_query)

    def _on_query(self, query):
        self.queries.append(str(query.key_expr))
        bus.reply(query, str(query.key_expr), p.RUNTIME_STATUS,
                  p.make(p.RUNTIME_STATUS, header=p.header(1, "world"), state=1))

    def command_stamps(self):
        """Stamps of the joint commands that arrived; undecodable ones count as forged."""
        stamps = []
        for received in self.commands.drain():
            try:
                stamps.append(p.stamp_ns(received.decode()))
            except ProtocolError:
                stamps.append(INTRUDER_STAMP)
        return stamps


def _command(stamp):
    return p.joint_state(stamp, np.full(7, 0.1), np.zeros(7))


def _estop(source):
    return p.make(p.ESTOP, header=p.header(INTRUDER_STAMP, ""), engaged=True, source=source)


def _runtime_commands_arrive(pub, bench):
    """Resend an authorised command until the driver has one (declarations propagate
    asynchronously); True once it arrived."""
    return _wait(lambda: (pub.put(_command(RUNTIME_STAMP)),
                          RUNTIME_STAMP in bench.command_stamps())[1], 5.0)


def _forge(session, name, *, operator_rights=False):
    """Everything a stranger would try: joint commands (valid and garbage), a fake liveliness
    token of the arm driver and — unless the session holds them (``operator_rights``) — an
    e-stop and scan / reset queries. Returns the token (keep it referenced)."""
    pub = bus.Publisher(session, KEYS.joint_command, p.JOINT_STATE)
    estop = None if operator_rights else bus.Publisher(session, KEYS.estop, p.ESTOP)
    token = bus.declare_alive(session, KEYS, "arm_driver")
    for i in range(20):
        pub.put(_command(INTRUDER_STAMP + i))
        session.put(KEYS.joint_command, b"\x00\x01\x00\x00garbage")
        if estop is not None:
            estop.put(_estop(name))
        time.sleep(0.005)
    if not operator_rights:
        for key in (KEYS.scan_start, KEYS.reset):
            assert bus.request(session, key, p.RUNTIME_STATUS, timeout_s=0.3) == []
    return token


# --------------------------------------------------------------------------------------------
# The ACL itself
# --------------------------------------------------------------------------------------------

def _allowed(acl, subject, flow, message, key):
    """Whether ``acl`` has an allow rule for (subject, flow, message, exact key)."""
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        if subject not in policy["subjects"]:
            continue
        for rid in policy["rules"]:
            r = rules[rid]
            if flow in r["flows"] and message in r["messages"] and key in r["key_exprs"]:
                return True
    return False


def test_acl_denies_by_default_and_grants_commands_to_the_runtime_only():
    acl = access_control(AccessControlConfig(namespace=KEYS.namespace, twin=("twin",),
                                             monitor=("viewer",)))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    roles = [s["id"] for s in acl["subjects"]]
    assert sorted(roles) == sorted(ROLE_GRANTS)
    putters = {r for r in roles if _allowed(acl, r, "ingress", "put", KEYS.joint_command)}
    assert putters == {"runtime"}
    assert {r for r in roles if _allowed(acl, r, "ingress", "put", KEYS.estop)} == {"operator"}
    for key in (KEYS.scan_start, KEYS.scan_stop, KEYS.reset):
        assert {r for r in roles if _allowed(acl, r, "ingress", "query", key)} == {"operator"}
        servers = {r for r in roles if _allowed(acl, r, "ingress", "declare_queryable", key)}
        assert servers == {"runtime"}
    # who receives commands: the drivers, viewers, and the runtime itself (it watches its own key)
    assert {r for r in roles if _allowed(acl, r, "egress", "put", KEYS.joint_command)} == {
        "arm_driver", "twin", "operator", "monitor", "runtime"}
    # Nothing grants anything outside the namespace but ROS 2's global TF names (the keys
    # zenoh-bridge-ros2dds maps to /tf and /tf_static), and every grant names a real key.
    for rule in acl["rules"]:
        assert all(k.startswith(KEYS.namespace + "/") or k in ("tf", "tf_static") for k in rule["key_exprs"])
    assert {r for r in roles if _allowed(acl, r, "ingress", "put", KEYS.tf_static)} == {"runtime"}
    assert {r for r in roles if _allowed(acl, r, "ingress", "declare_queryable", KEYS.tf_static)} == {"runtime"}
    for grant in ROLE_GRANTS.values():
        for name in grant.publish + grant.subscribe:
            assert name in p.TOPIC_TYPES
        for name in grant.serve + grant.call:
            assert name in p.QUERY_TYPES


def test_acl_is_accepted_by_zenoh_and_subjects_follow_the_identity_kind():
    for identity, field in (("certificate", "cert_common_names"), ("password", "usernames")):
        acl = access_control(AccessControlConfig(identity=identity, monitor=("a", "b")))
        assert {s["id"]: s[field] for s in acl["subjects"]}["monitor"] == ["a", "b"]
        config = zenoh.Config()
        config.insert_json5("access_control", json.dumps(acl))  # zenoh validates the schema
        assert json.loads(config.get_json("access_control"))["default_permission"] == "deny"
    empty = access_control(AccessControlConfig(runtime=(), arm_driver=(), scanner_driver=(),
                                               operator=()))
    assert empty["subjects"] == [] and empty["rules"] == []
    assert empty["default_permission"] == "deny"


@pytest.mark.parametrize("bad, match", [
    ({"runtime": ["ok", "no spaces"]}, "identity"),
    ({"operator": ["x", "x"]}, "duplicate"),
    ({"namespace": "/bad/"}, "namespace"),
    ({"identity": "zid"}, "choose one of"),
    ({"tyop": ["x"]}, "unknown key"),
])
def test_access_control_config_refuses_bad_values(tmp_path, bad, match):
    path = tmp_path / "acl.toml"
    lines = ["[access_control]"] + [f"{k} = {json.dumps(v)}" for k, v in bad.items()]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=match):
        load_access_control(path)


def test_node_security_validation_and_file_checks(tmp_path):
    with pytest.raises(ValueError, match="needs transport = 'tls'"):
        NodeSecurity(identity="certificate", transport="tcp", certificate="c", private_key="k")
    with pytest.raises(ValueError, match="root_ca_certificate"):
        NodeSecurity(identity="certificate", root_ca_certificate="", certificate="c",
                     private_key="k")
    with pytest.raises(ValueError, match="together"):
        NodeSecurity(identity="none", transport="tcp", certificate="c", private_key="")
    with pytest.raises(ValueError, match="password_file"):
        NodeSecurity(identity="password", transport="tcp", user="runtime")
    (tmp_path / "ca.pem").write_text("x")
    (tmp_path / "n.pem").write_text("x")
    key = tmp_path / "n.key"
    key.write_text("x")
    key.chmod(0o644)
    (tmp_path / "node.toml").write_text(
        '[security]\nidentity = "certificate"\nroot_ca_certificate = "ca.pem"\n'
        'certificate = "n.pem"\nprivate_key = "n.key"\n')
    node = load_node_security(tmp_path / "node.toml")
    assert node.private_key == str(key.resolve())  # relative to the file's folder
    with pytest.raises(ConfigError, match="readable by group or others"):
        node.config_entries()
    key.chmod(0o600)
    entries = node.config_entries()
    assert entries["transport/link/protocols"] == ["tls"]
    assert entries["transport/link/tls/enable_mtls"] is True
    assert entries["transport/link/tls/connect_private_key"] == str(key.resolve())
    key.unlink()
    with pytest.raises(ConfigError, match="private_key"):
        node.config_entries()
    pw = tmp_path / "pw"
    pw.write_text("\n")
    pw.chmod(0o600)
    with pytest.raises(ConfigError, match="empty"):
        NodeSecurity(identity="password", transport="tcp", user="u",
                     password_file=str(pw)).config_entries()


def test_router_config_file_loads_in_zenoh(tmp_path, pki):
    router = RouterSecurity(_cert_node(pki, "router"), AccessControlConfig())
    path = write_router_config(tmp_path / "router.json5", [tls_endpoint(7484, "0.0.0.0")], router)
    loaded = zenoh.Config.from_file(str(path))
    direct = zenoh.Config()
    direct.insert_json5("access_control", json.dumps(
        router_config([tls_endpoint(7484)], router)["access_control"]))
    assert loaded.get_json("access_control") == direct.get_json("access_control")
    assert loaded.get_json("transport/link/tls") == direct.get_json("transport/link/tls") or \
        json.loads(loaded.get_json("transport/link/tls"))["enable_mtls"] is True
    assert json.loads(loaded.get_json("mode")) == "router"
    with pytest.raises(ConfigError, match="names subjects by"):
        RouterSecurity(_cert_node(pki, "router"), AccessControlConfig(identity="password"))


# --------------------------------------------------------------------------------------------
# Real sessions
# --------------------------------------------------------------------------------------------

def test_mtls_only_the_runtime_commands_the_arm_and_only_operators_scan_or_estop(pki):
    port = 7482
    ep = tls_endpoint(port)
    access = AccessControlConfig(namespace=KEYS.namespace, monitor=("viewer",))
    router = bus.open_session(listen=[ep], mode="router",
                              security=RouterSecurity(_cert_node(pki, "router"), access))
    sessions = [router]
    try:
        def client(name, ca="ca"):
            s = bus.open_session(connect=[ep], mode="client", security=_cert_node(pki, name, ca))
            sessions.append(s)
            return s

        driver, runtime, operator = client("arm_driver"), client("runtime"), client("operator")
        viewer, stranger = client("viewer"), client("stranger")
        bench = Bench(driver, runtime)
        watcher = bus.LivelinessWatcher(runtime, KEYS)
        driver_token = bus.declare_alive(driver, KEYS, "fr3_driver")
        assert watcher.wait("fr3_driver", True, 5.0)  # the real driver's liveliness is seen

        # Not even a connection: a certificate from another CA, no client certificate, plain TCP.
        assert _cannot_connect(ep, _cert_node(pki, "rogue_runtime", "rogue_ca"))
        no_cert = NodeSecurity(identity="none", transport="tls", certificate="", private_key="",
                               root_ca_certificate=str(pki / "ca.pem"))
        assert _cannot_connect(ep, no_cert)
        assert _cannot_connect(bus.endpoint(port))

        # The authorised path works: runtime → driver, operator → runtime's scan query, e-stop.
        command = bus.Publisher(runtime, KEYS.joint_command, p.JOINT_STATE)
        assert _runtime_commands_arrive(command, bench)
        replies = bus.request(operator, KEYS.scan_start, p.RUNTIME_STATUS, timeout_s=3.0)
        assert [r.state for r in replies] == [1] and bench.queries == [KEYS.scan_start]
        estop = bus.Publisher(operator, KEYS.estop, p.ESTOP)
        assert _wait(lambda: (estop.put(_estop("operator")), len(bench.driver_estops) > 0
                              and len(bench.runtime_estops) > 0)[1])
        # The viewer is connected and may read (status reaches it) ...
        statuses = bus.RingBuffer(100)
        bus.subscribe(viewer, KEYS.status, p.RUNTIME_STATUS, statuses.put)
        status = bus.Publisher(runtime, KEYS.status, p.RUNTIME_STATUS)
        assert _wait(lambda: (status.put(p.make(p.RUNTIME_STATUS, header=p.header(1, ""))),
                              len(statuses) > 0)[1])

        # ... but nobody else may command, e-stop, scan or fake a driver's liveliness.
        tokens = [_forge(viewer, "viewer"), _forge(stranger, "stranger"),
                  _forge(operator, "operator", operator_rights=True)]
        runtime_estop = bus.Publisher(runtime, KEYS.estop, p.ESTOP)
        for _ in range(20):
            runtime_estop.put(_estop("runtime"))
        time.sleep(QUIET_S)
        assert all(s < INTRUDER_STAMP for s in bench.command_stamps())
        # (The runtime's own e-stops reach its own subscriber: same-session delivery never
        # crosses the router, so only the driver's view of them is asserted.)
        assert not {"viewer", "stranger", "runtime"} & {r.decode().source
                                                        for r in bench.driver_estops.drain()}
        assert not {"viewer", "stranger"} & {r.decode().source
                                             for r in bench.runtime_estops.drain()}
        assert bench.queries == [KEYS.scan_start]
        assert not watcher.alive("arm_driver")
        # The authorised runtime still gets through after the forgeries.
        assert _runtime_commands_arrive(command, bench)
        del tokens, driver_token
    finally:
        for s in reversed(sessions):
            s.close()


@pytest.mark.parametrize("transport, port", [("tcp", 7483), ("tls", 7485)])
def test_user_password_router_refuses_strangers(tmp_path, request, transport, port):
    tls = {}
    if transport == "tls":  # server-authenticated TLS, identity by password
        pki = request.getfixturevalue("pki")
        tls = dict(root_ca_certificate=str(pki / "ca.pem"))
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("runtime:rt-secret\narm_driver:drv-secret\nguest:guest-secret\n")
    dictionary.chmod(0o600)

    def node(user, password):
        pw = tmp_path / f"{user}-{password}.pw"
        pw.write_text(password + "\n")
        pw.chmod(0o600)
        return NodeSecurity(identity="password", transport=transport, certificate="",
                            private_key="", user=user, password_file=str(pw), **tls)

    router_files = {}
    if transport == "tls":
        router_files = dict(certificate=str(pki / "router.pem"),
                            private_key=str(pki / "router.key"))
    router_node = NodeSecurity(identity="password", transport=transport,
                               dictionary_file=str(dictionary),
                               **{"certificate": "", "private_key": "", **tls, **router_files})
    access = AccessControlConfig(namespace=KEYS.namespace, identity="password")
    ep = tls_endpoint(port) if transport == "tls" else bus.endpoint(port)
    router = bus.open_session(listen=[ep], mode="router",
                              security=RouterSecurity(router_node, access))
    sessions = [router]
    try:
        assert _cannot_connect(ep, NodeSecurity(identity="none", transport=transport,
                                                certificate="", private_key="", **tls))
        assert _cannot_connect(ep, node("runtime", "guessed"))  # wrong password
        for user, pw in (("arm_driver", "drv-secret"), ("runtime", "rt-secret"),
                         ("guest", "guest-secret")):
            sessions.append(bus.open_session(connect=[ep], mode="client", security=node(user, pw)))
        driver, runtime, guest = sessions[1:]
        bench = Bench(driver, runtime)
        command = bus.Publisher(runtime, KEYS.joint_command, p.JOINT_STATE)
        assert _runtime_commands_arrive(command, bench)
        token = _forge(guest, "guest")  # a valid account without a role
        time.sleep(QUIET_S)
        assert all(s < INTRUDER_STAMP for s in bench.command_stamps())
        assert {r.decode().source for r in bench.driver_estops.drain()} == set()
        assert bench.queries == []
        del token
    finally:
        for s in reversed(sessions):
            s.close()
