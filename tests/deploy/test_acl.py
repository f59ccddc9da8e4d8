"""Access control, authentication and TLS for real: a ``fleet router`` process with a
generated bundle, and sessions holding the identities of the bundle.

What is shown (docs/security.md):

* with the policy on, robot 1's identity can put its own command but not robot 2's, nor a
  map delta, nor a task, nor robot 2's liveliness token: the admin identity (which may
  subscribe to everything) sees none of them within 2 s, while robot 1's own traffic flows;
  without the policy the same forgeries do arrive (so the test can fail);
* a wrong password, an unknown user, no credentials, a certificate from another CA, no
  client certificate, or plain TCP to a TLS router: the client **cannot open a session at
  all** (``open_session`` raises), while a good client next to it can;
* a whole fleet (recorder, map server, scheduler, two robots, lockstep world), each process
  with its own identity, completes its tasks under the deny-by-default policy.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh

from fleet.errors import FleetError
from fleet.runtime.loopback import free_tcp_port, unique_namespace
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session
from tests.deploy.conftest import (Launcher, client_config, make_bundle, read_text, run_fleet, session_as,
                                   start_router, wait_until, write_scenario)

pytestmark = [pytest.mark.process, pytest.mark.timeout(90)]


#: Keys under robot 1's own prefix that no message has.
UNDEFINED_OWN_KEYS = ("robot/1/anything", "robot/1/cmd/x", "robot/1/status", "robot/1/status/0/0/x")


class Seen:
    """Keys received by a subscriber, thread-safe."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))

    def snapshot(self) -> list[str]:
        with self._lock:
            return list(self.keys)


def _forgery_run(tmp_path: Path, launcher: Launcher, security: str, acl: bool) -> tuple[list[str], list[str], list[str]]:
    """robot 1 puts its own status and command, four forgeries and two keys of its own the
    protocol does not define; returns what the admin
    (everything), the world (commands) and robot 2 (map deltas, its task) received, and the
    liveliness tokens the admin saw."""
    ns = unique_namespace("acl")
    bundle = make_bundle(tmp_path / "bundle", ns, security, acl=acl)
    proto = "tls" if security in ("mtls", "tls-usrpwd") else "tcp"
    endpoint = f"{proto}/127.0.0.1:{free_tcp_port()}"
    start_router(launcher, bundle, endpoint)
    admin_seen, world_seen, robot2_seen, tokens = Seen(), Seen(), Seen(), Seen()
    with session_as(bundle, "admin", endpoint) as admin, session_as(bundle, "world", endpoint) as world, \
            session_as(bundle, "robot2", endpoint) as robot2, session_as(bundle, "robot1", endpoint) as robot1:
        subs = [admin.declare_subscriber(f"{ns}/**", admin_seen),
                admin.liveliness().declare_subscriber(f"{ns}/alive/**", tokens, history=True),
                world.declare_subscriber(f"{ns}/robot/*/cmd", world_seen),
                robot2.declare_subscriber(f"{ns}/map/delta", robot2_seen),
                robot2.declare_subscriber(f"{ns}/scheduler/task/2", robot2_seen)]
        # Barrier: robot 1's own status reaches the admin, so every route is in place.
        assert wait_until(lambda: (robot1.put(f"{ns}/robot/1/status/0/0", b"s") or f"{ns}/robot/1/status/0/0"
                                   in admin_seen.snapshot()), 10.0, poll_s=0.1), "robot 1's own status never arrived"
        own = robot1.liveliness().declare_token(f"{ns}/alive/robot/1")
        forged_token = robot1.liveliness().declare_token(f"{ns}/alive/robot/2")
        # Issue 12: keys under robot 1's own prefix that the protocol does not define were
        # accepted by the router and recorded (the pass had robot/1/** in the policy).
        for key in ("robot/2/cmd", "map/delta", "scheduler/task/2", "world/robot/2/state", *UNDEFINED_OWN_KEYS):
            robot1.put(f"{ns}/{key}", b"forged")
        robot1.put(f"{ns}/robot/1/cmd", b"own")
        time.sleep(2.0)
        result = (admin_seen.snapshot(), world_seen.snapshot(), robot2_seen.snapshot(), tokens.snapshot())
        for s in subs:
            s.undeclare()
        own.undeclare()
        forged_token.undeclare()
    launcher.check_running()
    return tuple(sorted(set(k[len(ns) + 1:] for k in r)) for r in result)  # type: ignore[return-value]


@pytest.mark.parametrize("security", ["usrpwd", "mtls"])
def test_robot_cannot_forge_with_acl(tmp_path: Path, launcher: Launcher, security: str) -> None:
    admin, world, robot2, tokens = _forgery_run(tmp_path, launcher, security, acl=True)
    assert admin == ["robot/1/cmd", "robot/1/status/0/0"]
    assert world == ["robot/1/cmd"]
    assert robot2 == []
    assert tokens == ["alive/robot/1"]


def test_forgeries_arrive_without_acl(tmp_path: Path, launcher: Launcher) -> None:
    """The control: same identities, no policy; every forgery gets through."""
    admin, world, robot2, tokens = _forgery_run(tmp_path, launcher, "usrpwd", acl=False)
    assert {"robot/2/cmd", "map/delta", "scheduler/task/2", "world/robot/2/state", *UNDEFINED_OWN_KEYS} <= set(admin)
    assert world == ["robot/1/cmd", "robot/2/cmd"]
    assert robot2 == ["map/delta", "scheduler/task/2"]
    assert tokens == ["alive/robot/1", "alive/robot/2"]


def _cannot_open(config: zenoh.Config) -> str | None:
    """None if the session could not be opened (expected); else a description."""
    try:
        with open_session(config) as session:
            return f"opened, routers {session.info.routers_zid()}"
    except FleetError:
        return None


def _override(config_text: str, edits: dict[str, str]) -> str:
    """The json5 ``config_text`` with some keys replaced (through Zenoh's own parser)."""
    import json

    base = zenoh.Config.from_json5(config_text)
    for key, value in edits.items():
        base.insert_json5(key, value)
    return json.dumps({k: json.loads(base.get_json(k)) for k in ("connect", "transport")})


def _parallel(checks: dict[str, zenoh.Config]) -> dict[str, str | None]:
    """Run the refusal checks side by side (each waits for its connect timeout)."""
    out: dict[str, str | None] = {}
    threads = [threading.Thread(target=lambda n=n, c=c: out.__setitem__(n, _cannot_open(c))) for n, c in checks.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    return out


def _with_text(text: str, endpoint: str) -> zenoh.Config:
    config = make_zenoh_config(ZenohEndpoints(connect=(endpoint,)), 1000, 4, text)
    config.insert_json5("connect/timeout_ms", "1500")
    return config


def test_bad_credentials_cannot_open_a_session(tmp_path: Path, launcher: Launcher) -> None:
    ns = unique_namespace("auth")
    bundle = make_bundle(tmp_path / "bundle", ns, "usrpwd")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    start_router(launcher, bundle, endpoint)
    robot1 = read_text(bundle.client_configs["robot1"])
    robot2_password = zenoh.Config.from_json5(read_text(bundle.client_configs["robot2"])).get_json(
        "transport/auth/usrpwd/password")
    checks = {
        "wrong password": _with_text(_override(robot1, {"transport/auth/usrpwd/password": '"not-the-password"'}),
                                     endpoint),
        "another robot's password": _with_text(_override(robot1, {"transport/auth/usrpwd/password": robot2_password}),
                                               endpoint),
        "unknown user": _with_text(_override(robot1, {"transport/auth/usrpwd/user": '"robot9"'}), endpoint),
        "no credentials": _with_text("{}", endpoint),
    }
    assert _parallel(checks) == {name: None for name in checks}
    # The router is still there for a good client.
    with open_session(client_config(bundle, "robot1", endpoint)) as s:
        assert len(s.info.routers_zid()) == 1
    launcher.check_running()


def test_mtls_refuses_foreign_and_missing_certificates(tmp_path: Path, launcher: Launcher) -> None:
    ns = unique_namespace("mtls")
    bundle = make_bundle(tmp_path / "bundle", ns, "mtls")
    other = make_bundle(tmp_path / "other", ns, "mtls")  # a second, unrelated CA
    port = free_tcp_port()
    endpoint = f"tls/127.0.0.1:{port}"
    start_router(launcher, bundle, endpoint)
    robot1 = read_text(bundle.client_configs["robot1"])
    o = other.certs_dir
    checks = {
        # Trusts the right CA but presents a robot1 certificate signed by another CA.
        "certificate from another CA": _with_text(_override(robot1, {
            "transport/link/tls/connect_certificate": f'"{o}/robot1.pem"',
            "transport/link/tls/connect_private_key": f'"{o}/robot1.key"'}), endpoint),
        "no client certificate": _with_text(_override(robot1, {"transport/link/tls/enable_mtls": "false"}), endpoint),
        # The whole other fleet: it does not even trust this router.
        "other fleet's files": _with_text(read_text(other.client_configs["robot1"]), endpoint),
        "plain tcp to the tls port": _with_text("{}", f"tcp/127.0.0.1:{port}"),
    }
    assert _parallel(checks) == {name: None for name in checks}
    with open_session(client_config(bundle, "robot1", endpoint)) as s:
        assert len(s.info.routers_zid()) == 1
    launcher.check_running()


def test_tls_clients_verify_the_router(tmp_path: Path, launcher: Launcher) -> None:
    """Server-only TLS: a client that trusts another CA refuses the router; a router that
    presents a robot's certificate (client-auth only) is refused too; the right CA works,
    by IP and by name."""
    ns = unique_namespace("tls")
    bundle = make_bundle(tmp_path / "bundle", ns, "tls", acl=False)
    other = make_bundle(tmp_path / "other", ns, "tls", acl=False)
    port = free_tcp_port()
    start_router(launcher, bundle, f"tls/127.0.0.1:{port}")
    good = read_text(bundle.client_configs["robot1"])
    checks = {"client trusts another CA": _with_text(read_text(other.client_configs["robot1"]),
                                                     f"tls/127.0.0.1:{port}")}
    # A second router in this process, wrongly using robot 1's certificate as its server certificate.
    port2 = free_tcp_port()
    c = bundle.certs_dir
    bad_router = make_zenoh_config(ZenohEndpoints(connect=(), listen=(f"tls/127.0.0.1:{port2}",), mode="router"), 1000,
                                   4, _override(read_text(bundle.router_config), {
                                       "transport/link/tls/listen_certificate": f'"{c}/robot1.pem"',
                                       "transport/link/tls/listen_private_key": f'"{c}/robot1.key"'}))
    with open_session(bad_router):
        checks["router with a robot's certificate"] = _with_text(good, f"tls/127.0.0.1:{port2}")
        assert _parallel(checks) == {name: None for name in checks}
    for host in ("127.0.0.1", "localhost"):
        with open_session(_with_text(good, f"tls/{host}:{port}")) as s:
            assert len(s.info.routers_zid()) == 1, host


@pytest.mark.timeout(120)
def test_fleet_completes_tasks_under_acl(tmp_path: Path, launcher: Launcher, design_cache: Path) -> None:
    """Every process with its own identity (user/password), the deny-by-default policy on."""
    ns = unique_namespace("fleet")
    bundle = make_bundle(tmp_path / "bundle", ns, "usrpwd")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    start_router(launcher, bundle, endpoint)
    summary = run_fleet(launcher, bundle, endpoint, ns, write_scenario(tmp_path / "s.toml"), tmp_path,
                        design_cache)
    assert summary["tasks"]["completed"] >= 1, summary
    assert summary["per_robot"]["1"]["distance_m"] > 0.5 and summary["per_robot"]["2"]["distance_m"] > 0.5, summary
    # Every message a process says it published was recorded: nothing legitimate was filtered.
    assert summary["messages_logged"] == summary["messages_published"], summary
