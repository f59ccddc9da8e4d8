"""deploy/scripts/install.sh into a scratch root: each machine gets only its own secrets."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from fleet.access.policy import write_bundle

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "scripts" / "install.sh"

pytestmark = pytest.mark.skipif(shutil.which("sh") is None or shutil.which("install") is None,
                                reason="needs a POSIX shell and install(1)")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["sh", str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bundle")
    write_bundle(out, "fleet", (1, 2), "mtls", install_dir="/etc/fleet")
    return out


def test_robot_gets_its_own_files_only(bundle: Path, tmp_path: Path) -> None:
    r = run("robot", "2", str(bundle), "--root", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert files(tmp_path) == {"etc/fleet/robot2.json5", "etc/fleet/certs/ca.pem", "etc/fleet/certs/robot2.pem",
                               "etc/fleet/certs/robot2.key", "etc/fleet/fleet.env",
                               "etc/systemd/system/fleet-robot@.service"}
    assert (tmp_path / "etc/fleet/certs/robot2.key").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "etc/fleet/certs/robot2.key").read_bytes() == (bundle / "certs/robot2.key").read_bytes()


def test_hub_gets_the_services_and_never_the_ca_key(bundle: Path, tmp_path: Path) -> None:
    r = run("hub", str(bundle), "--root", str(tmp_path))
    assert r.returncode == 0, r.stderr
    got = files(tmp_path)
    names = ["router", "world", "map_server", "scheduler", "recorder"]
    assert {f"etc/fleet/{n}.json5" for n in names} <= got
    assert {f"etc/fleet/certs/{n}.{e}" for n in names for e in ("pem", "key")} <= got
    assert not any("robot" in f and "etc/fleet" in f for f in got)
    assert "etc/fleet/certs/ca.key" not in got and "etc/fleet/certs/ca.pem" in got
    assert {f"etc/systemd/system/{u}" for u in ("fleet-router.service", "fleet-world.service", "fleet-hub.target",
                                                 "fleet-map-server.service", "fleet-scheduler.service",
                                                 "fleet-recorder.service")} <= got


def test_existing_env_file_is_kept(bundle: Path, tmp_path: Path) -> None:
    (tmp_path / "etc/fleet").mkdir(parents=True)
    (tmp_path / "etc/fleet/fleet.env").write_text("FLEET_HUB=tls/mine:7447\n")
    assert run("robot", "1", str(bundle), "--root", str(tmp_path)).returncode == 0
    assert (tmp_path / "etc/fleet/fleet.env").read_text() == "FLEET_HUB=tls/mine:7447\n"


@pytest.mark.parametrize("args", [["robot", "x", "B"], ["robot", "0", "B"], ["nope", "B"], ["robot", "9", "B"],
                                  ["hub", "/nonexistent"]])
def test_refusals(bundle: Path, tmp_path: Path, args: list[str]) -> None:
    r = run(*[a.replace("B", str(bundle)) if a == "B" else a for a in args], "--root", str(tmp_path))
    assert r.returncode == 2, (r.stdout, r.stderr)
