"""Access control on the OralScan bus: Zenoh ACL, mutual TLS and user/password authentication.

Topology (see ``docs/security.md``): one Zenoh **router** is the only node that listens; every
other node (runtime, FR3 driver, scanner driver, twin, operator consoles, monitors) runs in
``client`` mode and connects to it, so all traffic crosses the router, and the router enforces an
ACL with ``default_permission: "deny"``. A node's identity is the common name (CN) of its TLS
certificate (mutual TLS, ``identity = "certificate"``) or its user name checked against the
router's password dictionary (``identity = "password"``). Unauthenticated nodes cannot connect;
authenticated ones may only do what their **role** is granted (:data:`ROLE_GRANTS`), e.g. only the
``runtime`` role may put on ``<ns>/arm/joint_command`` and only ``operator`` may put on
``<ns>/runtime/estop`` or query ``<ns>/runtime/scan/start|stop`` and ``<ns>/runtime/reset``.

The router sees each message twice: *ingress* from the sender's link and *egress* toward each
receiver's link; both must be allowed. :func:`access_control` therefore turns each grant into
rules on both flows (a publisher also needs the subscribers' declarations to reach it, or its
client session never sends).

- :class:`AccessControlConfig` (TOML ``[access_control]``): namespace, identity kind and which
  certificate CNs / user names hold each role. :func:`access_control` builds the Zenoh
  ``access_control`` object from it.
- :class:`NodeSecurity` (TOML ``[security]``): how one node authenticates (certificate and key
  files, or user and password file). :meth:`NodeSecurity.config_entries` gives the Zenoh config
  entries; pass the object as ``oralscan.drivers.bus.open_session(..., security=node)``.
- :class:`RouterSecurity`: the router's node security plus the ACL;
  :func:`write_router_config` writes the same as a ``zenohd`` JSON5 config file.
"""

from __future__ import annotations

import dataclasses
import json
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

from .config import ConfigError, load_toml, param
from .protocol import TOPIC_TYPES, Keys

__all__ = [
    "Grant", "ROLE_GRANTS", "ROLES", "ALL_TOPICS", "AccessControlConfig", "NodeSecurity",
    "RouterSecurity", "access_control", "router_config", "write_router_config",
    "load_access_control", "load_node_security", "tls_endpoint", "IDENTITIES", "TRANSPORTS",
    "resolve_security_paths",
]

IDENTITIES = ("certificate", "password")
"""How the router tells nodes apart: TLS certificate common name, or user name + password."""

TRANSPORTS = ("tls", "tcp")
"""Link protocol of a node: TLS (encrypted, server authenticated) or plain TCP (loopback only)."""

_NAME_RE = re.compile(r"^[A-Za-z0-9_.@\-]{1,64}$")


@dataclass(frozen=True)
class Grant:
    """What one role may do on the bus. Every entry is a :class:`Keys` attribute name.

    Attributes:
        publish: topics the role may put (and delete) on.
        subscribe: topics the role may receive.
        serve: queries the role may answer (declare a queryable, receive queries, reply).
        call: queries the role may send (and receive the replies of).
        alive: liveliness node names (``<ns>/alive/<node>``) the role may declare.
        watch: whether the role may watch every node's liveliness (``<ns>/alive/*``).
    """

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    call: tuple[str, ...] = ()
    alive: tuple[str, ...] = ()
    watch: bool = False


ALL_TOPICS: tuple[str, ...] = tuple(TOPIC_TYPES)
"""Every pub/sub topic (Keys attribute names)."""

ROLE_GRANTS: Mapping[str, Grant] = {
    # The only node that commands the arm; it serves the scan / status / reset queries.
    "runtime": Grant(
        publish=("joint_command", "status", "tcp_target", "policy_step", "safety_event", "cloud",
                 "tf", "tf_static", "memory_voxels"),
        # joint_command: it watches its own key for samples it did not send (foreign_command)
        subscribe=("joint_states", "arm_status", "depth", "camera_info", "estop", "contact",
                   "tooth_coverage", "joint_command"),
        serve=("scan_start", "scan_stop", "status_query", "reset", "tf_static"),   # tf_static: latched
        call=("arm_recover",), alive=("runtime",), watch=True),
    # FR3 driver: publishes the arm state, follows joint_command, brakes on estop.
    "arm_driver": Grant(
        publish=("joint_states", "arm_status"), subscribe=("joint_command", "estop"),
        serve=("arm_recover",), alive=("arm_driver", "fr3_driver"), watch=True),
    # Scanner driver: publishes depth frames and intrinsics.
    "scanner_driver": Grant(publish=("depth", "camera_info"), alive=("scanner_driver",)),
    # The MuJoCo twin stands in for both drivers and also reports contacts.
    "twin": Grant(
        publish=("joint_states", "arm_status", "depth", "camera_info", "contact", "tooth_coverage"),
        # policy_step, cloud, status: its evaluator scores the runtime's scan
        subscribe=("joint_command", "estop", "policy_step", "cloud", "status"), serve=("arm_recover",),
        alive=("twin", "arm_driver", "fr3_driver", "scanner_driver"), watch=True),
    # An authorised operator console (oralscan-ctl): scan control, reset, recover and e-stop.
    "operator": Grant(
        publish=("estop",), subscribe=ALL_TOPICS,
        call=("scan_start", "scan_stop", "status_query", "reset", "arm_recover", "tf_static"), watch=True),
    # Read-only viewers (dashboards, a Foxglove bridge): every topic and the status query.
    "monitor": Grant(subscribe=ALL_TOPICS, call=("status_query", "tf_static"), watch=True),
}
"""Role → what it may do. Anything not granted is denied (``default_permission: "deny"``)."""

ROLES: tuple[str, ...] = tuple(ROLE_GRANTS)


def _check_names(role: str, names: tuple[str, ...]) -> None:
    for name in names:
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ValueError(f"{role}: identity {name!r} must be 1-64 letters, digits or '_.@-'")
    if len(set(names)) != len(names):
        raise ValueError(f"{role}: identities {list(names)} hold a duplicate")


_ROLE_DOC = ("certificate common names (identity = certificate) or user names (identity = "
             "password) of the {} role")


@dataclass(frozen=True)
class AccessControlConfig:
    """The router's ACL: which identities hold which role (``[access_control]`` in TOML)."""

    namespace: str = param("oralscan", doc="bus namespace the rules cover (key prefix)")
    identity: str = param("certificate", choices=IDENTITIES,
                          doc="subjects by TLS certificate common name or by user name")
    runtime: tuple[str, ...] = param(("runtime",), doc=_ROLE_DOC.format("runtime") +
                                     "; the only identities that may command the arm")
    arm_driver: tuple[str, ...] = param(("arm_driver",), doc=_ROLE_DOC.format("FR3 driver"))
    scanner_driver: tuple[str, ...] = param(("scanner_driver",),
                                            doc=_ROLE_DOC.format("scanner driver"))
    twin: tuple[str, ...] = param((), doc=_ROLE_DOC.format("simulation twin"))
    operator: tuple[str, ...] = param(("operator",), doc=_ROLE_DOC.format("operator") +
                                      "; the only identities that may start/stop scans and e-stop")
    monitor: tuple[str, ...] = param((), doc=_ROLE_DOC.format("read-only monitor"))

    def __post_init__(self) -> None:
        Keys(self.namespace)  # raises ProtocolError (a ValueError) for a bad namespace
        for role in ROLES:
            _check_names(role, getattr(self, role))

    def identities(self, role: str) -> tuple[str, ...]:
        """The identities holding ``role`` (one of :data:`ROLES`)."""
        if role not in ROLE_GRANTS:
            raise ConfigError(f"unknown role {role!r}; roles are {list(ROLES)}")
        return getattr(self, role)


_PUBLISH = (("ingress", ("put", "delete")), ("egress", ("declare_subscriber",)))
_SUBSCRIBE = (("ingress", ("declare_subscriber",)), ("egress", ("put", "delete")))
_SERVE = (("ingress", ("declare_queryable", "reply")), ("egress", ("query",)))
_CALL = (("ingress", ("query",)), ("egress", ("declare_queryable", "reply")))
_ALIVE = (("ingress", ("liveliness_token",)),)
_WATCH = (("ingress", ("declare_liveliness_subscriber", "liveliness_query")),
          ("egress", ("liveliness_token", "reply")))


def _role_rules(role: str, grant: Grant, keys: Keys) -> list[dict[str, Any]]:
    def topics(names: Iterable[str]) -> list[str]:
        return sorted({getattr(keys, n) for n in names})

    parts = [("publish", _PUBLISH, topics(grant.publish)),
             ("subscribe", _SUBSCRIBE, topics(grant.subscribe)),
             ("serve", _SERVE, topics(grant.serve)),
             ("call", _CALL, topics(grant.call)),
             ("alive", _ALIVE, sorted(keys.alive(n) for n in grant.alive)),
             ("watch", _WATCH, [keys.alive_all] if grant.watch else [])]
    rules = []
    for what, flows, key_exprs in parts:
        if not key_exprs:
            continue
        for flow, messages in flows:
            rules.append({"id": f"{role}/{what}/{flow}", "permission": "allow", "flows": [flow],
                          "messages": list(messages), "key_exprs": key_exprs})
    return rules


def access_control(cfg: AccessControlConfig) -> dict[str, Any]:
    """The Zenoh ``access_control`` object: deny by default, each role's grants allowed for its
    identities. Roles with no identity are left out."""
    keys = Keys(cfg.namespace)
    subject_field = "cert_common_names" if cfg.identity == "certificate" else "usernames"
    rules, subjects, policies = [], [], []
    for role, grant in ROLE_GRANTS.items():
        names = cfg.identities(role)
        if not names:
            continue
        role_rules = _role_rules(role, grant, keys)
        rules.extend(role_rules)
        subjects.append({"id": role, subject_field: list(names)})
        policies.append({"id": role, "rules": [r["id"] for r in role_rules], "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# --------------------------------------------------------------------------------------------
# Node security (authentication of one node)
# --------------------------------------------------------------------------------------------

_PATH_FIELDS = ("root_ca_certificate", "certificate", "private_key", "password_file",
                "dictionary_file")
_SECRET_FIELDS = ("private_key", "password_file", "dictionary_file")


@dataclass(frozen=True)
class NodeSecurity:
    """How one node authenticates on the bus (``[security]`` in TOML).

    Paths may be relative to the TOML file (:func:`load_node_security` resolves them). Secrets
    (private key, password file, dictionary) must not be readable by group or others.
    """

    identity: str = param("certificate", choices=IDENTITIES + ("none",),
                          doc="certificate: mutual TLS, the certificate CN is the identity; "
                              "password: user + password; none: open bus (loopback development)")
    transport: str = param("tls", choices=TRANSPORTS,
                           doc="link protocol; a TLS node refuses every other protocol")
    root_ca_certificate: str = param("/etc/oralscan/pki/ca.pem",
                                     doc="PEM file of the CA that signs every bus certificate")
    certificate: str = param("/etc/oralscan/pki/node.pem",
                             doc="PEM certificate of this node (its CN is its identity); for a "
                                 "password-identity router, its TLS server certificate")
    private_key: str = param("/etc/oralscan/pki/node.key",
                             doc="PEM private key of ``certificate``")
    user: str = param("", doc="user name of this node (identity = password)")
    password_file: str = param("", doc="file whose first line is this node's password")
    dictionary_file: str = param("", doc="router only: file of 'user:password' lines, one per "
                                         "node that may connect (identity = password)")
    verify_name_on_connect: bool = param(True, doc="check that the router's certificate names the "
                                                   "host connected to (DNS or IP SAN)")
    role: str = param("", choices=("",) + tuple(ROLE_GRANTS),
                      doc="the ACL role this node's identity holds (runtime, arm_driver, "
                          "scanner_driver, twin, operator, monitor); each program refuses a file "
                          "of a role it does not play; empty for the router")
    router: tuple[str, ...] = param((), doc="endpoint(s) of the Zenoh router this node connects "
                                            "to in client mode, e.g. tls/localhost:7447 "
                                            "(--connect overrides)")

    def __post_init__(self) -> None:
        missing = []
        if self.transport == "tls" and not self.root_ca_certificate:
            missing.append("root_ca_certificate (transport = tls)")
        if self.identity == "certificate":
            if self.transport != "tls":
                raise ValueError("identity = 'certificate' needs transport = 'tls'")
            missing += [f"{n} (identity = certificate)" for n in ("certificate", "private_key")
                        if not getattr(self, n)]
        if self.identity == "password":
            if not self.dictionary_file and not (self.user and self.password_file):
                missing.append("user and password_file, or dictionary_file for a router "
                               "(identity = password)")
            if self.user and not _NAME_RE.match(self.user):
                raise ValueError(f"user {self.user!r} must be 1-64 letters, digits or '_.@-'")
        if bool(self.certificate) != bool(self.private_key):
            missing.append("certificate and private_key together")
        for ep in self.router:
            if not isinstance(ep, str) or not ep.startswith(f"{self.transport}/") or ":" not in ep:
                raise ValueError(f"router endpoint {ep!r} must be '{self.transport}/<host>:<port>' "
                                 f"(transport = {self.transport!r})")
        if missing:
            raise ValueError("missing " + "; ".join(missing))

    def _file(self, name: str) -> str:
        path = Path(getattr(self, name))
        try:
            st = path.stat()
        except OSError as exc:
            raise ConfigError(f"security.{name} = {str(path)!r} cannot be read: {exc}") from None
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"security.{name} = {str(path)!r} is not a regular file")
        if name in _SECRET_FIELDS and st.st_mode & 0o077:
            raise ConfigError(f"security.{name} = {str(path)!r} is readable by group or others "
                              f"(mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
        return str(path)

    def _password(self) -> str:
        path = self._file("password_file")
        try:
            lines = Path(path).read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"security.password_file = {path!r} cannot be read: {exc}") from None
        if not lines or not lines[0].strip():
            raise ConfigError(f"security.password_file = {path!r} is empty")
        return lines[0].strip()

    def config_entries(self) -> dict[str, Any]:
        """Zenoh config entries (dotted path → JSON value) for this node.

        Raises:
            ConfigError: a named file is missing, not a regular file, or a secret is readable by
                group or others; the password file is empty.
        """
        entries: dict[str, Any] = {}
        if self.transport == "tls":
            tls = "transport/link/tls/"
            entries["transport/link/protocols"] = ["tls"]
            entries[tls + "root_ca_certificate"] = self._file("root_ca_certificate")
            entries[tls + "verify_name_on_connect"] = self.verify_name_on_connect
            if self.certificate:
                cert, key = self._file("certificate"), self._file("private_key")
                for side in ("listen", "connect"):
                    entries[f"{tls}{side}_certificate"] = cert
                    entries[f"{tls}{side}_private_key"] = key
            entries[tls + "enable_mtls"] = self.identity == "certificate"
        if self.identity == "password":
            if self.user:
                entries["transport/auth/usrpwd/user"] = self.user
                entries["transport/auth/usrpwd/password"] = self._password()
            if self.dictionary_file:
                entries["transport/auth/usrpwd/dictionary_file"] = self._file("dictionary_file")
        return entries


@dataclass(frozen=True)
class RouterSecurity:
    """The router's authentication (``node``) plus the ACL it enforces (``access``).

    Use it as ``bus.open_session(listen=[...], mode="router", security=RouterSecurity(...))``.
    """

    node: NodeSecurity
    access: AccessControlConfig

    def __post_init__(self) -> None:
        if self.node.identity != self.access.identity:
            raise ConfigError(f"router authenticates by {self.node.identity!r} but the ACL names "
                              f"subjects by {self.access.identity!r}")
        if self.node.identity == "password" and not self.node.dictionary_file:
            raise ConfigError("a password-identity router needs security.dictionary_file")
        if self.node.transport == "tls" and not self.node.certificate:
            raise ConfigError("a TLS router needs security.certificate and security.private_key")

    def config_entries(self) -> dict[str, Any]:
        """The node's entries plus ``access_control``."""
        return {**self.node.config_entries(), "access_control": access_control(self.access)}


def tls_endpoint(port: int, host: str = "localhost") -> str:
    """A TLS endpoint string, e.g. ``tls/localhost:7447`` (the host must be named in the
    router certificate's subject alternative names)."""
    if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
        raise ValueError(f"port {port!r} must be an integer in 1..65535")
    return f"tls/{host}:{port}"


def _nest(entries: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for dotted, value in entries.items():
        *parents, leaf = dotted.split("/")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def router_config(listen: Iterable[str], router: RouterSecurity) -> dict[str, Any]:
    """A complete ``zenohd`` configuration (nested mapping): router mode, multicast scouting off,
    ``listen`` endpoints, authentication and the ACL."""
    listen = list(listen)
    if not listen:
        raise ConfigError("the router needs at least one listen endpoint")
    entries = {"mode": "router", "scouting/multicast/enabled": False, "listen/endpoints": listen,
               **router.config_entries()}
    return _nest(entries)


def write_router_config(path: str | Path, listen: Iterable[str], router: RouterSecurity) -> Path:
    """Write :func:`router_config` as a JSON5 file for ``zenohd -c <path>``."""
    path = Path(path)
    text = ("// OralScan Zenoh router: deny-by-default ACL (generated by "
            "oralscan.drivers.security)\n" + json.dumps(router_config(listen, router), indent=2)
            + "\n")
    path.write_text(text, encoding="utf-8")
    return path


def resolve_security_paths(cfg: NodeSecurity, base: str | Path) -> NodeSecurity:
    """``cfg`` with its relative file paths taken relative to the folder ``base``."""
    return _resolve(cfg, Path(base))


def _resolve(cfg: NodeSecurity, base: Path) -> NodeSecurity:
    changes = {name: str((base / getattr(cfg, name)).resolve()) for name in _PATH_FIELDS
               if getattr(cfg, name) and not Path(getattr(cfg, name)).is_absolute()}
    return dataclasses.replace(cfg, **changes)


def load_node_security(path: str | Path, section: str = "security") -> NodeSecurity:
    """:class:`NodeSecurity` from the ``[section]`` of a TOML file; relative paths are taken
    relative to the file's folder. Raises :class:`ConfigError`."""
    path = Path(path)
    return _resolve(load_toml(NodeSecurity, path, section=section), path.parent)


def load_access_control(path: str | Path, section: str = "access_control") -> AccessControlConfig:
    """:class:`AccessControlConfig` from the ``[section]`` of a TOML file. Raises
    :class:`ConfigError`."""
    return load_toml(AccessControlConfig, path, section=section)
