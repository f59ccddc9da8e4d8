"""The systemd units: systemd accepts them, their command lines are accepted by the ``fleet``
CLI, they point at the files ``fleet deploy bundle`` writes, and the restart policies are the
documented ones."""

from __future__ import annotations

import configparser
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fleet.access.policy import identities

UNITS = Path(__file__).resolve().parents[2] / "deploy" / "systemd"
SERVICES = ["fleet-router.service", "fleet-world.service", "fleet-map-server.service", "fleet-scheduler.service",
            "fleet-recorder.service", "fleet-robot@.service"]
RESTART = {"fleet-router.service": "always", "fleet-world.service": "no", "fleet-map-server.service": "on-failure",
           "fleet-scheduler.service": "on-failure", "fleet-recorder.service": "on-failure",
           "fleet-robot@.service": "on-failure"}


def unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(interpolation=None, strict=False, delimiters=("=",))
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string((UNITS / name).read_text())
    return cp


def env() -> dict[str, str]:
    out = {}
    for line in (UNITS / "fleet.env.example").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            k, v = line.split("=", 1)
            out[k] = v
    return out


def command(name: str, instance: str = "3") -> list[str]:
    """The ``fleet`` arguments of a unit's ExecStart, with systemd's expansion done by hand."""
    line = unit(name)["Service"]["ExecStart"]
    words = shlex.split(line)
    if words[:2] == ["/bin/sh", "-c"]:
        inner = words[2].replace("$$(date -u +%%Y%%m%%dT%%H%%M%%SZ)", "20260101T000000Z")
        assert "$$(" not in inner and "$(" not in inner, inner  # the only shell substitution is the date
        words = shlex.split(inner)[1:]  # drop "exec"
    e = env()
    out: list[str] = []
    for w in words:
        w = w.replace("%i", instance)
        if re.fullmatch(r"\$[A-Z_]+", w):  # $VAR: split on whitespace
            out += e[w[1:]].split()
            continue
        out.append(re.sub(r"\$\{([A-Z_]+)\}", lambda m: e[m.group(1)], w))
    assert out[0] == "/opt/fleet/venv/bin/fleet", out
    return out[1:]


@pytest.mark.parametrize("name", SERVICES)
def test_command_lines_parse(name: str) -> None:
    from fleet.cli import app

    args = command(name)
    r = CliRunner().invoke(app, [*args, "--help"])
    assert r.exit_code == 0, (args, r.output)
    z = args[args.index("--zenoh-config") + 1]
    stem = Path(z).stem
    assert Path(z).parent == Path("/etc/fleet")
    assert stem == "router" or stem in identities([3]), stem


@pytest.mark.parametrize("name", SERVICES)
def test_restart_policy_and_hardening(name: str) -> None:
    s = unit(name)["Service"]
    assert s["Restart"] == RESTART[name]
    assert s["User"] == "fleet" and s["NoNewPrivileges"] == "yes" and s["ProtectSystem"] == "strict"
    assert s["EnvironmentFile"] == "/etc/fleet/fleet.env"


def test_the_robot_template_names_its_own_identity() -> None:
    args = command("fleet-robot@.service", "17")
    assert args[args.index("--id") + 1] == "17"
    assert args[args.index("--zenoh-config") + 1] == "/etc/fleet/robot17.json5"


def test_hub_target_wants_every_hub_service() -> None:
    wants = unit("fleet-hub.target")["Unit"]["Wants"].split()
    assert sorted(wants) == sorted(s for s in SERVICES if "robot" not in s)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_accepts_the_units(tmp_path: Path) -> None:
    """``systemd-analyze verify`` on copies pointing at this machine's fleet and env file."""
    import sys

    fleet_bin = Path(sys.executable).parent / "fleet"
    if not fleet_bin.exists():
        pytest.skip(f"no fleet script next to {sys.executable}")
    for f in UNITS.iterdir():
        text = f.read_text().replace("/opt/fleet/venv/bin/fleet", str(fleet_bin))
        text = text.replace("/etc/fleet/fleet.env", str(UNITS / "fleet.env.example"))
        (tmp_path / f.name).write_text(text)
    names = [str(tmp_path / n) for n in SERVICES if "@" not in n] + [str(tmp_path / "fleet-robot@3.service"),
                                                                    str(tmp_path / "fleet-hub.target")]
    shutil.copy(tmp_path / "fleet-robot@.service", tmp_path / "fleet-robot@3.service")
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *names], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # verify also logs (and may not fail on) unknown keys and unparsable values.
    bad = [line for line in r.stderr.splitlines()
           if any(w in line for w in ("Unknown key", "Failed to parse", "not executable", "Invalid", "Missing"))]
    assert bad == [], r.stderr
