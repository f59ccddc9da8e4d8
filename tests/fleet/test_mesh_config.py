"""The mesh runner's Zenoh settings and command line (no namespaces needed)."""

from __future__ import annotations

import json

import pytest
import zenoh

from fleet.launch.mesh import RouterSpec, client_json5, mesh_command, router_json5
from fleet.launch.up import ROUTER_JSON5


def _get(text: str, key: str) -> object:
    return json.loads(zenoh.Config.from_json5(text).get_json(key))


def test_router_keeps_the_hub_settings_and_opens_a_read_only_admin_space() -> None:
    hub_key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    for shm in (False, True):
        text = router_json5(shm)
        assert _get(text, hub_key) == _get(ROUTER_JSON5, hub_key)
        assert _get(text, "adminspace/enabled") is True
        assert _get(text, "adminspace/permissions") == {"read": True, "write": False}
        assert _get(text, "transport/shared_memory/enabled") is shm


def test_clients_turn_shared_memory_off_unless_asked() -> None:
    # Zenoh's default is on: namespaces on one machine would pass large messages through
    # /dev/shm and not over the link between the routers.
    assert _get("{}", "transport/shared_memory/enabled") is True
    assert _get(client_json5(False), "transport/shared_memory/enabled") is False
    assert _get(client_json5(True), "transport/shared_memory/enabled") is True


def test_router_spec_and_command_line() -> None:
    spec = RouterSpec.parse("ns1,10.1.2.2,veth1")
    assert (spec.netns, spec.addr, spec.link, spec.endpoint) == ("ns1", "10.1.2.2", "veth1", "tcp/10.1.2.2:7447")
    local = RouterSpec.parse("-,127.0.0.1:7500,-")
    assert (local.netns, local.link, local.endpoint) == (None, None, "tcp/127.0.0.1:7500")
    cmd = mesh_command([RouterSpec("ns0", "10.1.2.1"), spec], ["--robots", "3"])
    assert cmd[:4] == ["ip", "netns", "exec", "ns0"]
    # "-,..." must not be read as an option: the value is joined to --router.
    assert "--router=ns0,10.1.2.1,-" in cmd and "--router=ns1,10.1.2.2,veth1" in cmd
    assert [RouterSpec.parse(a.split("=", 1)[1]) for a in cmd if a.startswith("--router=")] == \
        [RouterSpec("ns0", "10.1.2.1"), spec]
    assert mesh_command([local], [])[1:3] == ["-m", "fleet.launch.mesh"]


def test_robots_go_round_robin_or_in_bands_west_to_east() -> None:
    from fleet.errors import FleetError
    from fleet.launch.mesh import placement_of

    poses = {7: (5.0, 0.0, 0.0), 1: (-25.0, 3.0, 0.0), 3: (25.0, 0.0, 0.0), 2: (-25.0, -3.0, 0.0), 9: (-5.0, 0.0, 0.0),
             4: (15.0, 1.0, 0.0)}
    assert placement_of(poses, 2, "round-robin") == {7: 0, 1: 1, 3: 0, 2: 1, 9: 0, 4: 1}
    # west half (x -25, -25, -5) behind router 0, east half behind router 1
    assert placement_of(poses, 2, "bands") == {2: 0, 1: 0, 9: 0, 7: 1, 4: 1, 3: 1}
    assert placement_of(poses, 3, "bands") == {2: 0, 1: 0, 9: 1, 7: 1, 4: 2, 3: 2}
    with pytest.raises(FleetError, match="--placement"):
        placement_of(poses, 2, "by-colour")
