"""Linux network namespaces as stand-in machines, for the mesh benchmark and tests.

A *star*: namespace 0 (the hub machine) holds a bridge ``br0`` at ``PREFIX.1``; every other
namespace i is wired to it by a veth pair, its end ``eth0`` at ``PREFIX.(1 + i)``, the hub's
end ``vethI`` on the bridge. Everything that crosses between namespace i and the rest goes
over ``vethI``, so its counters (read in the hub) are what crossed that link. Nothing is added
to the host's own network namespace, and every namespace is deleted on exit.

Needs root and ``ip`` (Debian package ``iproute2``): :func:`skip_reason` says why not.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run ``ip ARGS`` (20 s timeout); raises RuntimeError with its stderr when ``check``."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


def skip_reason() -> str | None:
    """Why network namespaces cannot be made here, or None if they can."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    if shutil.which("ip") is None:
        return "the 'ip' command is missing (Debian: apt-get install -y iproute2)"
    probe = f"fmprobe{uuid.uuid4().hex[:6]}"
    r = ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"'ip netns add' does not work here: {r.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def _free_subnet(rng: random.Random) -> str:
    """A 10.x.y.0/24 prefix ("10.x.y") not used by any address of the host namespace."""
    used = ip("-4", "-o", "addr", "show").stdout
    for _ in range(100):
        prefix = f"10.{rng.randint(100, 250)}.{rng.randint(0, 255)}"
        if f" {prefix}." not in used:
            return prefix
    raise RuntimeError("no free 10.x.y.0/24 found")


@dataclass(frozen=True)
class Star:
    """The namespaces of one star: ``names[i]`` has address ``addrs[i]``; ``links[i]`` is the
    hub-side interface of namespace i (``links[0]`` is the bridge itself)."""

    names: tuple[str, ...]
    addrs: tuple[str, ...]
    links: tuple[str, ...]

    @property
    def hub(self) -> str:
        return self.names[0]


@contextmanager
def star(count: int, tag: str | None = None) -> Iterator[Star]:
    """``count`` namespaces wired as a star around namespace 0 (see the module docstring)."""
    tag = tag or uuid.uuid4().hex[:6]
    names = tuple(f"fm{i}{tag}" for i in range(count))
    prefix = _free_subnet(random.Random())
    made: list[str] = []
    try:
        for ns in names:
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        hub = names[0]
        ip("-n", hub, "link", "add", "br0", "type", "bridge")
        ip("-n", hub, "addr", "add", f"{prefix}.1/24", "dev", "br0")
        ip("-n", hub, "link", "set", "br0", "up")
        for i, ns in enumerate(names[1:], start=1):
            ip("-n", hub, "link", "add", f"veth{i}", "type", "veth", "peer", "name", "eth0", "netns", ns)
            ip("-n", hub, "link", "set", f"veth{i}", "master", "br0")
            ip("-n", hub, "link", "set", f"veth{i}", "up")
            ip("-n", ns, "addr", "add", f"{prefix}.{1 + i}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")
        yield Star(names, tuple(f"{prefix}.{1 + i}" for i in range(count)),
                   ("br0", *(f"veth{i}" for i in range(1, count))))
    finally:
        for ns in reversed(made):
            ip("netns", "del", ns, check=False)


def link_counters(netns: str | None, link: str) -> dict[str, int]:
    """rx/tx bytes and packets of interface ``link`` in ``netns`` (None: this namespace)."""
    args = (["-n", netns] if netns else []) + ["-s", "-j", "link", "show", "dev", link]
    stats = json.loads(ip(*args).stdout)[0]["stats64"]
    return {"rx_bytes": int(stats["rx"]["bytes"]), "rx_packets": int(stats["rx"]["packets"]),
            "tx_bytes": int(stats["tx"]["bytes"]), "tx_packets": int(stats["tx"]["packets"])}
