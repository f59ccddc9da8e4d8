"""A test certificate authority and one certificate per fleet process, made with ``openssl``.

This is a thin adapter around the ``openssl`` command line (OpenSSL 1.1.1 or 3.x; no Python
crypto package is needed): it writes files into the directory it is given and nothing else.
The planning part (:func:`plan_certificates`, :func:`san_entries`, :func:`leaf_extensions`)
is pure and tested on its own.

What Zenoh 1.x (rustls) needs, and why the certificates look the way they do:

* the router's certificate must carry every name and address clients dial in its
  subjectAltName (rustls ignores the CN for name checks), so ``tls/127.0.0.1:7447`` needs
  ``IP:127.0.0.1`` and ``tls/hub.local:7447`` needs ``DNS:hub.local``;
* for mutual TLS the router reads the client certificate's **common name**, which is what
  an access-control subject's ``cert_common_names`` matches: each process gets its own CN
  (``robot3``, ``world``, ...);
* client certificates carry only the ``clientAuth`` extended key usage, so a robot's key
  cannot be used to impersonate the router; the router's has ``serverAuth`` and
  ``clientAuth`` (routers may dial other routers);
* keys are ECDSA P-256 in PKCS#8 PEM, which rustls reads.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from fleet.errors import ConfigError, FleetError

#: The processes that are not robots, in the order their certificates are made.
SERVICE_NAMES: tuple[str, ...] = ("router", "world", "map_server", "scheduler", "recorder", "admin")
#: subjectAltName entries every certificate has, so a one-machine fleet works out of the box.
DEFAULT_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")


@dataclass(frozen=True)
class CertSpec:
    """One certificate to make: its file stem, common name and extensions."""

    name: str
    common_name: str
    san: tuple[str, ...]
    server: bool


@dataclass(frozen=True)
class CertFiles:
    """Where one process's certificate and key went."""

    name: str
    certificate: Path
    private_key: Path


@dataclass(frozen=True)
class CertBundle:
    """The CA and every process's certificate, as written by :func:`make_certificates`."""

    directory: Path
    ca_certificate: Path
    ca_private_key: Path
    certs: dict[str, CertFiles]


def robot_name(robot_id: int) -> str:
    """The identity of robot ``robot_id``: its certificate CN, username and file stem (``robot3``)."""
    if robot_id < 1:
        raise ConfigError(f"robot ids are positive integers, got {robot_id}", field="--robots")
    return f"robot{robot_id}"


def san_entries(hosts: Sequence[str]) -> tuple[str, ...]:
    """subjectAltName entries (``DNS:x`` or ``IP:x``) for the default hosts plus ``hosts``,
    without duplicates, in a stable order."""
    out: list[str] = []
    for host in (*DEFAULT_HOSTS, *hosts):
        host = host.strip()
        if not host:
            continue
        if any(c in host for c in ",/ \t\n") or host.startswith("-"):
            raise ConfigError(f"not a host name or IP address: {host!r}", field="--host")
        try:
            entry = f"IP:{ipaddress.ip_address(host.strip('[]'))}"
        except ValueError:
            entry = f"DNS:{host}"
        if entry not in out:
            out.append(entry)
    return tuple(out)


def plan_certificates(robot_ids: Sequence[int], hosts: Sequence[str] = ()) -> list[CertSpec]:
    """Every certificate a fleet of ``robot_ids`` needs: the services, then one per robot."""
    san = san_entries(hosts)
    names = [*SERVICE_NAMES, *(robot_name(r) for r in sorted(set(robot_ids)))]
    return [CertSpec(name=n, common_name=n, san=san, server=(n == "router")) for n in names]


def leaf_extensions(spec: CertSpec) -> str:
    """The OpenSSL extension section (``-extfile`` text) of ``spec``'s certificate."""
    usage = "serverAuth,clientAuth" if spec.server else "clientAuth"
    return "\n".join([
        "basicConstraints = critical, CA:FALSE",
        "keyUsage = critical, digitalSignature, keyEncipherment",
        f"extendedKeyUsage = {usage}",
        f"subjectAltName = {', '.join(spec.san)}",
        "subjectKeyIdentifier = hash",
        "authorityKeyIdentifier = keyid, issuer",
        "",
    ])


def _openssl(args: list[str], openssl: str) -> None:
    try:
        proc = subprocess.run([openssl, *args], capture_output=True, text=True, timeout=60)
    except FileNotFoundError:
        raise FleetError(f"the {openssl!r} command is not installed (Debian: apt-get install openssl)") from None
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise FleetError(f"openssl {args[0]} failed: {' | '.join(tail)}")


def make_certificates(
    out_dir: Path,
    robot_ids: Sequence[int],
    hosts: Sequence[str] = (),
    *,
    days: int = 365,
    ca_name: str = "fleet test CA",
    openssl: str = "openssl",
    serial: Callable[[], int] = lambda: secrets.randbits(63) | 1,
    overwrite: bool = False,
) -> CertBundle:
    """Write a CA (``ca.pem``, ``ca.key``) and ``NAME.pem``/``NAME.key`` for every process
    into ``out_dir``; private keys are mode 0600. ``days`` is the validity in days.

    Refuses to overwrite an existing ``ca.key`` unless ``overwrite``: a fresh CA silently
    invalidates every certificate already handed out.
    """
    if days < 1:
        raise ConfigError(f"must be at least 1, got {days}", field="--days")
    if shutil.which(openssl) is None and not Path(openssl).exists():
        raise FleetError(f"the {openssl!r} command is not installed (Debian: apt-get install openssl)")
    specs = plan_certificates(robot_ids, hosts)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ca_pem, ca_key = out_dir / "ca.pem", out_dir / "ca.key"
    if ca_key.exists() and not overwrite:
        raise FleetError("a CA key exists already; pass --overwrite to replace the whole set", file=str(ca_key))
    old_umask = os.umask(0o077)  # keys are born private, not chmod-ed after the fact
    try:
        _openssl(["req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                  "-keyout", str(ca_key), "-out", str(ca_pem), "-days", str(days), "-subj", f"/CN={ca_name}",
                  "-set_serial", str(serial()),
                  "-addext", "basicConstraints=critical,CA:TRUE,pathlen:0",
                  "-addext", "keyUsage=critical,keyCertSign,cRLSign",
                  "-addext", "subjectKeyIdentifier=hash"], openssl)
        certs: dict[str, CertFiles] = {}
        with tempfile.TemporaryDirectory(prefix="fleet-certs-") as tmp:
            for spec in specs:
                key, pem = out_dir / f"{spec.name}.key", out_dir / f"{spec.name}.pem"
                csr, ext = Path(tmp) / f"{spec.name}.csr", Path(tmp) / f"{spec.name}.ext"
                ext.write_text(leaf_extensions(spec))
                _openssl(["req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                          "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={spec.common_name}"], openssl)
                _openssl(["x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key),
                          "-set_serial", str(serial()), "-days", str(days), "-sha256", "-extfile", str(ext),
                          "-out", str(pem)], openssl)
                certs[spec.name] = CertFiles(spec.name, pem, key)
    finally:
        os.umask(old_umask)
    for path in (ca_pem, *(c.certificate for c in certs.values())):
        path.chmod(0o644)
    return CertBundle(out_dir, ca_pem, ca_key, certs)
