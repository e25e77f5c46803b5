"""``oralscan-pki``: make a lab PKI for the hardened bus (a CA, one certificate per node).

::

    oralscan-pki --out /etc/oralscan/pki                       # router on this PC (localhost)
    oralscan-pki --out pki --host router.lab --host 192.168.10.2 --operator alice --operator bob

Writes into ``--out`` (which must not hold a PKI already):

- ``ca.pem`` / ``ca.key``: the CA (EC P-256). Keep ``ca.key`` offline once the leaves are made.
- ``<name>.pem`` / ``<name>.key`` for ``router``, ``runtime``, ``arm_driver``,
  ``scanner_driver``, ``twin``, ``monitor`` and each operator (``operator`` by default, or
  ``operator-<name>`` per ``--operator``). The certificate CN is the node's identity; every
  leaf carries the router's subject alternative names (``localhost``, ``127.0.0.1`` and each
  ``--host``), so ``verify_name_on_connect`` holds wherever they connect to.
- ``<name>.toml``: that node's ``[security]`` table (role, files, router endpoint), for
  ``--security FILE`` of every program.
- ``router.toml``: ``[router]``, ``[security]`` and ``[access_control]`` (each role's CN) for
  ``oralscan-router --config``.

Keys are written mode 600. It uses the ``openssl`` command line (the ``cryptography`` package is
not a dependency). Exit status: 0 done, 2 bad arguments, an existing PKI or openssl failing.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Sequence

from oralscan.drivers.cli_common import finish_parser
from oralscan.drivers.security import ROLES, AccessControlConfig, tls_endpoint

__all__ = ["make_pki", "main", "NODE_ROLES"]

NODE_ROLES = {"runtime": "runtime", "arm_driver": "arm_driver", "scanner_driver": "scanner_driver",
              "twin": "twin", "monitor": "monitor"}
"""Certificate name → role of the fixed nodes (operators are added per ``--operator``)."""

_OPENSSL_TIMEOUT_S = 30.0


class PKIError(RuntimeError):
    """openssl failed or the output folder already holds a PKI."""


def _openssl(args: list[str], cwd: Path) -> None:
    try:
        done = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True,
                              timeout=_OPENSSL_TIMEOUT_S, stdin=subprocess.DEVNULL,
                              start_new_session=True)
    except subprocess.TimeoutExpired:
        raise PKIError(f"openssl {args[0]} did not finish within {_OPENSSL_TIMEOUT_S} s") from None
    if done.returncode != 0:
        raise PKIError(f"openssl {' '.join(args[:2])} failed: {done.stderr.strip()[:400]}")


def _san(hosts: Sequence[str]) -> str:
    names = []
    for host in ("localhost", "127.0.0.1", *hosts):
        try:
            ipaddress.ip_address(host)
            entry = f"IP:{host}"
        except ValueError:
            entry = f"DNS:{host}"
        if entry not in names:
            names.append(entry)
    return ",".join(names)


def _security_toml(name: str, role: str, router: str) -> str:
    return (f"# {name}: hardened bus identity (made by oralscan-pki); see docs/security.md\n"
            "[security]\n"
            'identity = "certificate"        # mutual TLS: the certificate CN is the identity\n'
            'transport = "tls"               # TLS only\n'
            'root_ca_certificate = "ca.pem"  # the CA that signs every bus certificate\n'
            f'certificate = "{name}.pem"     # this node\'s certificate (CN = {name})\n'
            f'private_key = "{name}.key"     # its private key (mode 600)\n'
            "verify_name_on_connect = true   # the router certificate must name the host\n"
            f'role = "{role}"                # the ACL role of this identity\n'
            f'router = ["{router}"]          # the router this node connects to\n')


def _router_toml(listen: str, roles: dict[str, list[str]], namespace: str) -> str:
    lines = ["# OralScan Zenoh router (made by oralscan-pki): oralscan-router --config router.toml",
             "[router]", f'listen = ["{listen}"]', "",
             "[security]", 'identity = "certificate"', 'transport = "tls"',
             'root_ca_certificate = "ca.pem"', 'certificate = "router.pem"',
             'private_key = "router.key"', "",
             "[access_control]", f'namespace = "{namespace}"', 'identity = "certificate"']
    for role in ROLES:
        names = ", ".join(f'"{n}"' for n in roles.get(role, []))
        lines.append(f"{role} = [{names}]")
    return "\n".join(lines) + "\n"


def make_pki(out: str | Path, hosts: Sequence[str] = (), operators: Sequence[str] = (),
             port: int = 7447, days: int = 365, namespace: str = "oralscan") -> Path:
    """Make the CA, the leaves and the TOML files in ``out`` (see the module docstring).

    Args:
        out: folder (created); must not contain ``ca.pem`` already.
        hosts: extra names / IPs of the router for the certificates' SANs; the first is the
            host the nodes' ``router`` endpoint names (default ``localhost``).
        operators: operator console names; each gets ``operator-<name>``. Default: one
            ``operator``.
        port: the router's TLS port.
        days: validity of the leaves (the CA: ten times as long).
        namespace: bus namespace of the ACL.

    Raises:
        PKIError: ``out`` holds a PKI, openssl is missing or fails.
        ValueError: a bad operator name or port.
    """
    if shutil.which("openssl") is None:
        raise PKIError("the openssl command line is needed (apt install openssl)")
    out = Path(out)
    if (out / "ca.pem").exists():
        raise PKIError(f"{out} already holds a PKI (ca.pem); choose another --out")
    ops = [f"operator-{o}" for o in operators] or ["operator"]
    AccessControlConfig(namespace=namespace, operator=tuple(ops))  # ValueError names a bad one
    router_ep = tls_endpoint(port, hosts[0] if hosts else "localhost")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl(["req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", str(10 * days),
              "-subj", "/CN=oralscan-lab-ca", "-addext", "basicConstraints=critical,CA:TRUE",
              "-addext", "keyUsage=critical,keyCertSign,cRLSign"], out)
    os.chmod(out / "ca.key", 0o600)
    (out / "leaf.ext").write_text(
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={_san(hosts)}\n")
    leaves = {"router": "", **NODE_ROLES, **{name: "operator" for name in ops}}
    for name, role in leaves.items():
        _openssl(["req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}"], out)
        os.chmod(out / f"{name}.key", 0o600)
        _openssl(["x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                  "-CAcreateserial", "-out", f"{name}.pem", "-days", str(days),
                  "-extfile", "leaf.ext"], out)
        (out / f"{name}.csr").unlink()
        if role:
            (out / f"{name}.toml").write_text(_security_toml(name, role, router_ep))
    (out / "leaf.ext").unlink()
    roles: dict[str, list[str]] = {"operator": ops}
    for name, role in NODE_ROLES.items():
        roles.setdefault(role, []).append(name)
    listen = tls_endpoint(port, "127.0.0.1" if not hosts else "0.0.0.0")
    (out / "router.toml").write_text(_router_toml(listen, roles, namespace))
    return out


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="oralscan-pki", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="folder to write the PKI into")
    ap.add_argument("--host", action="append", default=[],
                    help="router DNS name or IP for the certificates (repeatable; the first is "
                         "what the nodes connect to; default localhost, router on 127.0.0.1)")
    ap.add_argument("--operator", action="append", default=[], metavar="NAME",
                    help="one operator console certificate operator-NAME (repeatable)")
    ap.add_argument("--port", type=int, default=7447, help="router TLS port (default 7447)")
    ap.add_argument("--days", type=int, default=365, help="leaf validity in days (default 365)")
    ap.add_argument("--namespace", default="oralscan", help="bus namespace (default oralscan)")
    return finish_parser(ap)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oralscan-pki``."""
    args = _parser().parse_args(argv)
    if args.days < 1:
        print(f"oralscan-pki: error: --days {args.days} must be >= 1", file=sys.stderr)
        return 2
    try:
        out = make_pki(args.out, args.host, args.operator, args.port, args.days, args.namespace)
    except (PKIError, ValueError, OSError) as exc:
        print(f"oralscan-pki: error: {exc}", file=sys.stderr)
        return 2
    print(f"oralscan-pki: wrote the CA, certificates and security files to {out}; "
          f"start the router with: oralscan-router --config {out / 'router.toml'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
