"""Certificates: checked with ``openssl`` itself (verify, text dump), not with our own code."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from fleet.access.certs import make_certificates, plan_certificates, san_entries
from fleet.errors import ConfigError, FleetError

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")


def openssl(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return make_certificates(tmp_path_factory.mktemp("certs"), [1, 2, 10], ["hub.local", "10.1.2.3", "fd00::1"],
                             days=30)


def test_every_certificate_verifies_against_the_ca(bundle) -> None:  # type: ignore[no-untyped-def]
    assert sorted(bundle.certs) == sorted(["router", "world", "map_server", "scheduler", "recorder", "admin",
                                           "robot1", "robot2", "robot10"])
    for name, files in bundle.certs.items():
        for purpose in (["sslclient"] if name != "router" else ["sslserver", "sslclient"]):
            r = openssl("verify", "-purpose", purpose, "-CAfile", str(bundle.ca_certificate), str(files.certificate))
            assert r.returncode == 0 and ": OK" in r.stdout, (name, purpose, r.stdout, r.stderr)
        text = openssl("x509", "-in", str(files.certificate), "-noout", "-subject", "-ext",
                       "subjectAltName,extendedKeyUsage").stdout
        assert f"CN = {name}" in text or f"CN={name}" in text, text
        assert "DNS:localhost" in text and "IP Address:127.0.0.1" in text and "DNS:hub.local" in text
        assert "IP Address:10.1.2.3" in text and "IP ADDRESS:FD00:0:0:0:0:0:0:1" in text.upper()
        # The key belongs to the certificate.
        pub_cert = openssl("x509", "-in", str(files.certificate), "-noout", "-pubkey").stdout
        pub_key = openssl("pkey", "-in", str(files.private_key), "-pubout").stdout
        assert pub_cert == pub_key and pub_cert
        assert files.private_key.stat().st_mode & 0o777 == 0o600


def test_robot_certificates_cannot_serve(bundle) -> None:  # type: ignore[no-untyped-def]
    r = openssl("verify", "-purpose", "sslserver", "-CAfile", str(bundle.ca_certificate),
                str(bundle.certs["robot1"].certificate))
    assert r.returncode != 0


def test_another_ca_does_not_verify(bundle, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    other = make_certificates(tmp_path, [1], days=1)
    r = openssl("verify", "-CAfile", str(other.ca_certificate), str(bundle.certs["robot1"].certificate))
    assert r.returncode != 0
    assert bundle.ca_private_key.stat().st_mode & 0o777 == 0o600


def test_existing_ca_is_not_replaced(bundle) -> None:  # type: ignore[no-untyped-def]
    before = bundle.ca_certificate.read_bytes()
    with pytest.raises(FleetError, match="overwrite"):
        make_certificates(bundle.directory, [1])
    assert bundle.ca_certificate.read_bytes() == before


def test_planning_and_errors() -> None:
    assert san_entries(["localhost", "a.b", "::1", "a.b"]) == ("DNS:localhost", "IP:127.0.0.1", "DNS:a.b", "IP:::1")
    specs = plan_certificates([3, 1, 3])
    assert [s.name for s in specs][-2:] == ["robot1", "robot3"]
    assert [s.server for s in specs].count(True) == 1
    for bad in (["a,b"], ["-x"], ["a b"]):
        with pytest.raises(ConfigError):
            san_entries(bad)
    with pytest.raises(ConfigError):
        plan_certificates([0])
    with pytest.raises(FleetError, match="not installed"):
        make_certificates(Path("/tmp/never"), [1], openssl="/nonexistent/openssl")
