"""One robot per machine, simulated with Linux network namespaces.

The router, world, map server, scheduler and recorder run in one namespace ("the hub
machine"); robot 1 and robot 2 each run in a namespace of their own ("the robots"). The
namespaces share one private /24 made for the test: a bridge in the hub namespace holds
``.1``, each robot namespace has a veth end at ``.11``, ``.12``. Nothing is added to the
host's own network namespace, and everything is deleted in ``finally``.

The fleet runs with mutual TLS and the deny-by-default access-control policy (every process
presents its own certificate; the router's certificate carries the hub's address), over the
veth links, and must complete at least one task in a short lockstep run. If ``iptables``
works in the namespace, the hub also drops every inbound connection except to the router's
port, to show that nothing else is needed.

Needs root and ``ip netns`` (Debian package ``iproute2``; ``iptables`` is optional); skipped
with the reason otherwise.
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from fleet.runtime.loopback import unique_namespace
from tests.deploy.conftest import Launcher, Placement, make_bundle, read_text, run_fleet, start_router, write_scenario

from fleet.launch.netns import ip, skip_reason

pytestmark = [pytest.mark.timeout(150)]

PORT = 7447


# The namespace helpers are fleet.launch.netns's (the mesh benchmark builds its hosts with them too).
_ip = ip
_skip_reason = skip_reason


def _free_subnet() -> str:
    """A 10.x.y.0/24 prefix ("10.x.y") not used by any address of the host namespace."""
    used = _ip("-4", "-o", "addr", "show").stdout
    rng = random.Random()
    for _ in range(100):
        prefix = f"10.{rng.randint(100, 250)}.{rng.randint(0, 255)}"
        if f" {prefix}." not in used:
            return prefix
    raise RuntimeError("no free 10.x.y.0/24 found")


@dataclass(frozen=True)
class Net:
    hub: str
    robots: dict[int, str]
    hub_ip: str
    firewall: bool


@contextmanager
def namespaces(robot_ids: tuple[int, ...]) -> Iterator[Net]:
    """The hub namespace with a bridge, one namespace per robot wired to it by a veth pair."""
    tag = uuid.uuid4().hex[:6]
    hub, robots = f"h7hub{tag}", {r: f"h7r{r}{tag}" for r in robot_ids}
    prefix = _free_subnet()
    made: list[str] = []
    try:
        for ns in (hub, *robots.values()):
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", hub, "addr", "add", f"{prefix}.1/24", "dev", "br0")
        _ip("-n", hub, "link", "set", "br0", "up")
        for r, ns in robots.items():
            port = f"veth{r}"
            _ip("-n", hub, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("-n", hub, "link", "set", port, "master", "br0")
            _ip("-n", hub, "link", "set", port, "up")
            _ip("-n", ns, "addr", "add", f"{prefix}.{10 + r}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
        yield Net(hub, robots, f"{prefix}.1", _firewall(hub, prefix))
    finally:
        for ns in reversed(made):
            _ip("netns", "del", ns, check=False)


def _firewall(hub: str, prefix: str) -> bool:
    """In the hub namespace, drop inbound connections except to the router's port. False if iptables cannot."""
    if shutil.which("iptables") is None:
        return False
    rules = [["-A", "INPUT", "-i", "lo", "-j", "ACCEPT"],
             ["-A", "INPUT", "-m", "conntrack", "--ctstate", "ESTABLISHED,RELATED", "-j", "ACCEPT"],
             ["-A", "INPUT", "-p", "tcp", "-s", f"{prefix}.0/24", "--dport", str(PORT), "-j", "ACCEPT"],
             ["-P", "INPUT", "DROP"]]
    for rule in rules:
        r = subprocess.run(["ip", "netns", "exec", hub, "iptables", *rule], capture_output=True, text=True, timeout=20)
        if r.returncode != 0:
            subprocess.run(["ip", "netns", "exec", hub, "iptables", "-P", "INPUT", "ACCEPT"], capture_output=True,
                           timeout=20)
            subprocess.run(["ip", "netns", "exec", hub, "iptables", "-F", "INPUT"], capture_output=True, timeout=20)
            return False
    return True


def _reach(ns: str, host: str, port: int, timeout_s: float = 20.0) -> None:
    """Wait until a TCP connection from namespace ``ns`` to host:port succeeds."""
    code = ("import socket,sys,time\n"
            f"d=time.monotonic()+{timeout_s}\n"
            "while time.monotonic()<d:\n"
            "    try:\n"
            f"        socket.create_connection(({host!r},{port}),timeout=0.5).close(); sys.exit(0)\n"
            "    except OSError: time.sleep(0.1)\n"
            "sys.exit(1)\n")
    r = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=timeout_s + 10)
    assert r.returncode == 0, f"{ns} cannot reach {host}:{port}: {r.stderr}"


def _dropped(ns: str, host: str, port: int) -> bool:
    """Whether a TCP connection from ``ns`` to host:port times out (dropped), rather than being refused."""
    code = ("import socket,sys\n"
            "try:\n"
            f"    socket.create_connection(({host!r},{port}),timeout=1.0).close(); sys.exit(1)\n"
            "except socket.timeout: sys.exit(0)\n"
            "except OSError: sys.exit(2)\n")
    r = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", code], capture_output=True, timeout=20)
    return r.returncode == 0


@pytest.mark.process
def test_fleet_across_network_namespaces(tmp_path: Path, launcher: Launcher, design_cache: Path) -> None:
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    with namespaces((1, 2)) as net:
        try:
            ns = unique_namespace("netns")
            bundle = make_bundle(tmp_path / "bundle", ns, "mtls", hosts=[net.hub_ip])
            endpoint = f"tls/{net.hub_ip}:{PORT}"
            router = start_router(launcher, bundle, endpoint, netns=net.hub)
            for robot_ns in net.robots.values():
                _reach(robot_ns, net.hub_ip, PORT)
            # The robots' namespaces really are apart: the hub's loopback is not theirs.
            r = subprocess.run(["ip", "netns", "exec", net.robots[1], "ip", "-4", "-o", "addr"], capture_output=True,
                               text=True, timeout=20)
            assert f"{net.hub_ip}/" not in r.stdout and "eth0" in r.stdout
            if net.firewall:
                assert _dropped(net.robots[1], net.hub_ip, PORT + 1), "the hub's firewall lets other ports through"
            t0 = time.monotonic()
            summary = run_fleet(launcher, bundle, endpoint, ns, write_scenario(tmp_path / "s.toml"), tmp_path,
                                design_cache,
                                place=Placement(router=net.hub, services=net.hub, robots=dict(net.robots)),
                                timeout_s=100.0)
            print(f"netns fleet: {time.monotonic() - t0:.1f} s wall, firewall {'on' if net.firewall else 'off'}, "
                  f"tasks {summary['tasks']}")
            assert summary["tasks"]["completed"] >= 1, summary
            assert summary["messages_logged"] == summary["messages_published"], summary
            assert router.proc.poll() is None, read_text(router.log)[-1500:]
        finally:
            launcher.kill_all()  # before the namespaces go


def test_skip_reasons(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without root, or without the ip command, the test above skips and says why."""
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert "root" in (_skip_reason() or "")
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert "iproute2" in (_skip_reason() or "")
