"""One lockstep fleet across two Zenoh routers, each in its own network namespace.

Namespace 0 (the hub machine) holds router A, the world, the map server, the scheduler, the
recorder and robots 1 and 3; namespace 1 holds router B (``--connect`` to A) and robot 2.
Robot 2 reaches everything over the veth link between the routers only. The run must end
with no collision and every published message logged, robot 2's traffic must really have
crossed the link (its counters: more bytes towards A than robot 2's ray batches, which
shared memory would have carried past the link), and the routers' admin space must show router B holding
robot 2's subscriptions.

Needs root and ``ip netns`` (Debian package ``iproute2``); skipped with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest

from fleet.launch.mesh import RouterSpec, mesh_command
from fleet.logs.reader import iter_messages
from fleet.launch.netns import skip_reason, star

pytestmark = [pytest.mark.timeout(240)]


def _run(cmd: list[str], log: Path, timeout_s: float) -> int:
    """Run ``cmd`` in its own process group; on timeout kill the whole group."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
            raise AssertionError(f"the mesh run did not finish within {timeout_s} s: "
                                 f"{log.read_text(errors='replace')[-2000:]}") from None
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # whatever of the group is left
            except ProcessLookupError:
                pass


@pytest.mark.process
def test_fleet_across_two_routers(tmp_path: Path, design_cache: Path) -> None:
    reason = skip_reason()
    if reason:
        pytest.skip(reason)
    with star(2) as net:
        routers = [RouterSpec(net.names[0], net.addrs[0]), RouterSpec(net.names[1], net.addrs[1], net.links[1])]
        out = tmp_path / "mesh"
        cmd = mesh_command(routers, ["--scenario", "default", "--robots", "3", "--duration", "8", "--out", str(out),
                                     "--design-cache", str(design_cache)])
        code = _run(cmd, tmp_path / "mesh.log", 200.0)
        assert code == 0, (tmp_path / "mesh.log").read_text(errors="replace")[-3000:]
    result = json.loads((out / "mesh.json").read_text())
    summary = result["summary"]
    assert result["placement"] == {"1": 0, "2": 1, "3": 0}
    assert sum(summary["collisions"].values()) == 0, summary["collisions"]
    assert summary["messages_logged"] == summary["messages_published"] > 0, summary
    assert summary["sim_time_s"] >= 7.9, summary["sim_time_s"]
    # Robot 2 sent its rays, commands and statuses and got its scans over the link: its ray
    # batches alone (3.4 kB each) are fewer bytes than the link carried towards router A.
    # With Zenoh's shared memory on they would pass through /dev/shm instead (namespaces
    # share it) and the link would carry less than that.
    link = result["links"]["router1"]
    rays2 = sum(len(m.payload) for m in iter_messages(str(out / "run.mcap"), topics=["*/robot/2/rays"]))
    assert rays2 > 10_000 and link["rx_bytes"] > rays2, (rays2, link)
    assert link["tx_bytes"] > 10_000, link
    # Router B (listening on namespace 1's address) holds robot 2's subscriptions, router A robot 1's.
    by_addr = {next(iter(t["locators"]), ""): t["subscribers"] for t in result["routing"].values()}
    ns = result["namespace"]
    b = by_addr[routers[1].endpoint]
    a = by_addr[routers[0].endpoint]
    assert b[f"{ns}/world/robot/2/scan"]["clients"] == 1 and a[f"{ns}/world/robot/2/scan"]["clients"] == 0
    assert a[f"{ns}/world/robot/1/scan"]["clients"] == 1
    assert b.get(f"{ns}/world/robot/1/scan", {"clients": 0})["clients"] == 0


def test_mesh_skip_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without root the test above skips and says why."""
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert "root" in (skip_reason() or "")
