"""The policy generator, robot-id ranges, json5 merging, the committed examples and the CLI.

The policy is checked against the brief's table of who may do what, written here on its
own (:func:`expected`) and evaluated on the generated rules with Zenoh's own key-expression
inclusion (:func:`allowed`), which is how the router matches them (a rule applies to a
message when one of its key expressions *includes* the message's key).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import typer
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from fleet.access.policy import (MAX_GRID_CELLS, Paths, message_size_limit, router_limits, acl_policy, format_robot_ids, client_config, dictionary_text, example_files, make_passwords,
                              merge_json5, parse_robot_ids, render_json5, router_config, write_bundle)
from fleet.cli.deploy import register
from fleet.errors import ConfigError, FleetError

REPO = Path(__file__).resolve().parents[2]
NS = "fleet"
ROBOTS = (1, 2, 3, 12)
ROLES = ("world", "map_server", "scheduler", "recorder", "admin")


# ----------------------------------------------------------------------------- oracle


def zget(config: zenoh.Config, key: str):  # type: ignore[no-untyped-def]
    """``key`` of a parsed Zenoh configuration, without the fields Zenoh fills with null."""
    def strip(v):  # type: ignore[no-untyped-def]
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if x is not None}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v
    return strip(json.loads(config.get_json(key)))


def allowed(policy: dict, subject: str, flow: str, message: str, key: str) -> bool:  # type: ignore[type-arg]
    """Zenoh's decision with default deny and allow rules only: some rule of a policy naming
    the subject lists the flow and message and has a key expression including ``key``."""
    assert policy["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in policy["rules"])
    subjects = {s["id"] for s in policy["subjects"] if subject in s.get("usernames", s.get("cert_common_names", []))}
    rules = {r["id"]: r for r in policy["rules"]}
    ke = zenoh.KeyExpr(key)
    for p in policy["policies"]:
        if not subjects & set(p["subjects"]):
            continue
        for rid in p["rules"]:
            r = rules[rid]
            if flow in r["flows"] and message in r["messages"] and any(zenoh.KeyExpr(k).includes(ke)
                                                                        for k in r["key_exprs"]):
                return True
    return False


def _robot(subject: str) -> int | None:
    m = re.fullmatch(r"robot(\d+)", subject)
    return int(m.group(1)) if m else None


def expected(subject: str, flow: str, message: str, key: str) -> bool:
    """The brief's table, from the key alone (``NS/...``)."""
    if not key.startswith(NS + "/"):
        return False
    k = key[len(NS) + 1:]
    parts = k.split("/")
    n = _robot(subject)
    reads_all = subject in ("recorder", "admin")

    def robot_reads() -> bool:
        return (k in ("world/clock", "map/delta", f"scheduler/task/{n}")
                or k == f"world/robot/{n}/scan"  # its state is its row of the clock
                or (parts[0] == "robot" and len(parts) == 3 and parts[2] == "path")
                or (parts[0] == "robot" and len(parts) == 5 and parts[2] == "status"))

    reads = {
        "world": lambda: (parts[0] == "robot" and len(parts) == 3 and parts[2] == "cmd") or k in ("map/delta",
                                                                                                  "scheduler/tick"),
        # The robots' poses too (the clock's states, the statuses): a ray batch's origin is checked against them.
        "map_server": lambda: (parts[0] == "robot" and len(parts) == 3 and parts[2] == "rays")
        or (parts[0] == "robot" and len(parts) == 5 and parts[2] == "status")
        or k == "world/clock",
        "scheduler": lambda: (parts[0] == "robot" and len(parts) == 3 and parts[2] == "report") or k == "world/reports",
    }
    if (flow, message) == ("ingress", "put"):
        if n is not None:
            # Exactly the protocol's keys of its own id, nothing else under robot/N/.
            # (a status under its tile: robot/N/status/TX/TY, any tile)
            return (parts[:2] == ["robot", str(n)] and len(parts) == 3
                    and parts[2] in ("cmd", "rays", "report", "path")) or k == f"stats/robot{n}" or (
                parts[:3] == ["robot", str(n), "status"] and len(parts) == 5)
        own = {"world": "world", "map_server": "map", "scheduler": "scheduler"}.get(subject)
        return own is not None and (parts[0] == own and len(parts) > 1 or k == f"stats/{subject}")
    if (flow, message) in (("ingress", "declare_subscriber"), ("egress", "put")):
        if reads_all:
            return True
        if n is not None:
            return robot_reads()
        return reads[subject]()
    if (flow, message) == ("ingress", "liveliness_token"):
        if n is not None:
            return k == f"alive/robot/{n}"
        return subject != "admin" and k == f"alive/{subject}"
    if (flow, message) == ("ingress", "query"):
        return (n is not None or subject == "admin") and k == "map/snapshot" or \
            subject == "map_server" and k == "world/map_version"
    if (flow, message) in (("ingress", "declare_queryable"), ("ingress", "reply")):
        return subject == "map_server" and k == "map/snapshot" or subject == "world" and k == "world/map_version"
    if (flow, message) in (("ingress", "declare_liveliness_subscriber"), ("ingress", "liveliness_query"),
                           ("egress", "liveliness_token")):
        return parts[0] == "alive"
    raise AssertionError((flow, message))


def protocol_keys(robot_ids: tuple[int, ...]) -> list[str]:
    """Every concrete key of docs/protocol.md for these robots, and a few near misses."""
    keys = ["world/clock", "world/reports", "world/map_version", "world/collision", "world/obstacles", "map/delta", "map/snapshot", "scheduler/tick",
            *(f"stats/{p}" for p in ROLES), "alive/world", "alive/map_server", "alive/scheduler", "alive/recorder",
            "alive/admin"]
    for r in (*robot_ids, 4, 120):
        keys += [f"world/robot/{r}/state", f"world/robot/{r}/scan", f"robot/{r}/cmd", f"robot/{r}/rays",
                 f"robot/{r}/status", f"robot/{r}/status/0/-1", f"robot/{r}/status/12/3/x", f"robot/{r}/report", f"robot/{r}/path", f"scheduler/task/{r}", f"stats/robot{r}",
                 f"alive/robot/{r}", f"robot/{r}/anything", f"robot/{r}/cmd/x", f"robot/{r}/replica"]
    return [f"{NS}/{k}" for k in keys] + ["other/robot/1/cmd", "other/map/delta", f"{NS}x/robot/1/cmd"]


CASES = [("ingress", "put"), ("ingress", "declare_subscriber"), ("egress", "put"), ("ingress", "liveliness_token"),
         ("ingress", "query"), ("ingress", "declare_queryable"), ("ingress", "reply"),
         ("ingress", "declare_liveliness_subscriber"), ("egress", "liveliness_token")]


@pytest.mark.parametrize("identify_by", ["username", "cert"])
def test_policy_matches_the_table_on_every_protocol_key(identify_by: str) -> None:
    policy = acl_policy(NS, ROBOTS, identify_by=identify_by)  # type: ignore[arg-type]
    subjects = [*ROLES, *(f"robot{r}" for r in ROBOTS)]
    wrong = [(s, f, m, k) for s in subjects for f, m in CASES for k in protocol_keys(ROBOTS)
             if allowed(policy, s, f, m, k) != expected(s, f, m, k)]
    assert wrong == []


def test_the_subscriptions_processes_really_declare() -> None:
    """The wildcard keys the nodes subscribe to (robot_agent/node.py, ...) pass; broader ones do not."""
    p = acl_policy(NS, (1, 2))
    ok = {"robot1": ["world/robot/1/scan", "world/clock", "map/delta", "robot/*/status/*/*",
                     "robot/*/status/-1/2", "robot/*/path", "scheduler/task/1"],
          "world": ["robot/*/cmd", "map/delta", "scheduler/tick"],
          "map_server": ["robot/*/rays", "world/clock", "robot/*/status/*/*"],
          "scheduler": ["robot/*/report", "world/reports"], "recorder": ["**"], "admin": ["**"]}
    for who, keys in ok.items():
        for k in keys:
            assert allowed(p, who, "ingress", "declare_subscriber", f"{NS}/{k}"), (who, k)
    for who, k in [("robot1", "robot/*/cmd"), ("robot1", "world/robot/*/state"), ("robot1", "world/robot/1/state"),
                   ("robot1", "**"),
                   ("robot1", "scheduler/task/*"), ("world", "**"), ("map_server", "robot/**")]:
        assert not allowed(p, who, "ingress", "declare_subscriber", f"{NS}/{k}"), (who, k)
    # Liveliness subscriptions of the nodes, and the declarations a publisher must hear of.
    for who in ("robot1", "world", "map_server", "scheduler"):
        for k in ("alive/robot/*", "alive/map_server", "alive/**"):
            assert allowed(p, who, "ingress", "declare_liveliness_subscriber", f"{NS}/{k}")
        for k in ("robot/*/cmd", "**", "robot/*/status/*/*"):
            assert allowed(p, who, "egress", "declare_subscriber", f"{NS}/{k}")
    assert not allowed(p, "robot1", "egress", "declare_subscriber", "other/**")


def test_policy_structure_and_zenoh_accepts_it() -> None:
    p = acl_policy("ns", parse_robot_ids("1-10"))
    assert len({r["id"] for r in p["rules"]}) == len(p["rules"])
    assert len({s["id"] for s in p["subjects"]}) == len(p["subjects"])
    ids = {r["id"] for r in p["rules"]}
    for pol in p["policies"]:
        assert set(pol["rules"]) <= ids and set(pol["subjects"]) <= {s["id"] for s in p["subjects"]}
    # Zenoh's schema (deny_unknown_fields) accepts it, in a router configuration.
    config = zenoh.Config()
    config.insert_json5("access_control", json.dumps(p))
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    assert allowed(p, "robot10", "ingress", "put", "ns/robot/10/cmd")
    assert not allowed(p, "robot1", "ingress", "put", "ns/robot/10/cmd")


def test_policy_errors() -> None:
    with pytest.raises(ConfigError, match="namespace"):
        acl_policy("a/*", (1,))
    with pytest.raises(ConfigError, match="identify"):
        acl_policy("a", (1,), identify_by="zid")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unknown identity"):
        acl_policy("a", (1,), extra=("intruder",))


# ----------------------------------------------------------------------------- robot ids


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 60), st.integers(0, 8)), min_size=1, max_size=5))
def test_parse_robot_ids_against_brute_force(ranges: list[tuple[int, int]]) -> None:
    spec = ",".join(f"{lo}-{lo + w}" if w else str(lo) for lo, w in ranges)
    want = sorted({i for lo, w in ranges for i in range(lo, lo + w + 1)})
    if len(ranges) == 1 and ranges[0][1] == 0:
        want = list(range(1, ranges[0][0] + 1))  # a lone number is a count
    assert list(parse_robot_ids(spec)) == want
    assert list(parse_robot_ids(format_robot_ids(want))) == want


@pytest.mark.parametrize("bad", ["", "0", "a", "3-1", "1-", "-2", "1,,2", "1-2-3", "0-4"])
def test_parse_robot_ids_errors(bad: str) -> None:
    with pytest.raises(ConfigError):
        parse_robot_ids(bad)


# ----------------------------------------------------------------------------- json5


BASES = [
    "{}",
    "{\n  // a comment with a } brace\n  mode: 'router',\n}\n// trailing comment }\n",
    "/* head */ {\"transport\": {\"link\": {\"tls\": {\"listen_certificate\": \"/a/}b.pem\"}}}} /* tail { */",
    "{ transport: { auth: { usrpwd: { dictionary_file: \"/x//y.txt\" } } } }",
]


@pytest.mark.parametrize("base", BASES + [t for n, t in example_files().items() if "acl" not in n])
def test_merge_json5_keeps_the_base_and_adds_the_policy(base: str) -> None:
    acl = acl_policy(NS, (1, 2))
    merged = merge_json5(base, "access_control", acl)
    got = zenoh.Config.from_json5(merged)
    assert zget(got, "access_control") == acl
    want = zenoh.Config.from_json5(base)
    for key in ("transport", "mode"):
        assert got.get_json(key) == want.get_json(key)


def test_merge_json5_refuses() -> None:
    with pytest.raises(ConfigError, match="valid"):
        merge_json5("{ nonsense: 1 }", "access_control", {})
    with pytest.raises(ConfigError, match="already"):
        merge_json5(example_files()["router-mtls-acl.json5"], "access_control", acl_policy(NS, (1,)))


def test_committed_examples_match_the_generator_and_parse() -> None:
    folder = REPO / "deploy" / "zenoh"
    files = example_files()
    assert sorted(p.name for p in folder.glob("*.json5")) == sorted(files)
    for name, text in files.items():
        assert (folder / name).read_text(encoding="utf-8") == text, f"{name} is stale: python -m fleet.access.policy {folder}"
        zenoh.Config.from_json5(text)  # Zenoh's schema accepts every file


def test_client_and_router_configs() -> None:
    p = Paths(certs_dir="/c", dictionary_file="/d.txt")
    limits = router_limits()
    assert router_config("none", p) == limits == {"transport": {"link": {"rx": {
        "max_message_size": message_size_limit(MAX_GRID_CELLS)}}}}
    assert router_config("none", p, limits={}) == {}
    rated = router_limits((1, 3), "fleet")
    assert [r["key_expr"] for r in rated["downsampling"][0]["rules"]] == [
        f"fleet/robot/{n}/{k}" for n in (1, 3) for k in ("cmd", "rays", "status/*/*", "report", "path")]
    assert router_config("mtls", p)["transport"]["link"]["rx"] == limits["transport"]["link"]["rx"]
    assert router_config("mtls", p)["transport"]["link"]["tls"] == {
        "listen_private_key": "/c/router.key", "listen_certificate": "/c/router.pem",
        "root_ca_certificate": "/c/ca.pem", "enable_mtls": True}
    assert router_config("usrpwd", p)["transport"]["auth"]["usrpwd"] == {"dictionary_file": "/d.txt"}
    m = client_config("robot4", "mtls", p)["transport"]["link"]
    assert m["protocols"] == ["tls"] and m["tls"]["connect_certificate"] == "/c/robot4.pem"
    assert client_config("world", "tls-usrpwd", p, "pw")["transport"]["auth"]["usrpwd"] == {"user": "world",
                                                                                           "password": "pw"}
    with pytest.raises(ConfigError, match="password"):
        client_config("world", "usrpwd", p)
    with pytest.raises(ConfigError, match="security"):
        router_config("ssh", p)  # type: ignore[arg-type]


def test_passwords_and_dictionary() -> None:
    pw = make_passwords(["a", "b"])
    assert len(set(pw.values())) == 2 and all(len(v) >= 24 for v in pw.values())
    assert dictionary_text({"a": "x", "b": "y"}) == "a:x\nb:y\n"
    with pytest.raises(ConfigError):
        make_passwords(["a"], token=lambda: "has:colon")


def test_bundle_files(tmp_path: Path) -> None:
    tokens = iter(f"pw{i}" for i in range(100))
    b = write_bundle(tmp_path / "b", "ns", (1, 2), "usrpwd", install_dir="/etc/fleet", token=lambda: next(tokens))
    assert sorted(b.client_configs) == ["admin", "map_server", "recorder", "robot1", "robot2", "scheduler", "world"]
    lines = b.dictionary_file.read_text().splitlines()  # type: ignore[union-attr]
    assert sorted(lines) == sorted(f"{n}:pw{i}" for i, n in enumerate(["world", "map_server", "scheduler",
                                                                         "recorder", "admin", "robot1", "robot2"]))
    for path in [b.router_config, b.dictionary_file, *b.client_configs.values()]:
        assert path.stat().st_mode & 0o777 == 0o600, path  # type: ignore[union-attr]
    router = zenoh.Config.from_json5(b.router_config.read_text())
    assert json.loads(router.get_json("transport/auth/usrpwd/dictionary_file")) == "/etc/fleet/usrpwd.txt"
    assert zget(router, "access_control/subjects")[5] == {"id": "robot1", "usernames": ["robot1"]}
    with pytest.raises(ConfigError, match="identity"):
        write_bundle(tmp_path / "c", "ns", (1,), "tls")
    assert write_bundle(tmp_path / "c", "ns", (1,), "none", acl=False).dictionary_file is None


# ----------------------------------------------------------------------------- CLI


@pytest.fixture
def cli() -> typer.Typer:
    from fleet.cli.app import user_errors

    app = typer.Typer()

    @app.callback()
    def _root() -> None:  # a group, so that "deploy" stays a subcommand
        pass

    register(app, user_errors)
    return app


def test_cli_policy(cli: typer.Typer, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["deploy", "policy", "--robots", "1-10", "--namespace", "fleet"])
    assert r.exit_code == 0, r.output
    text = r.output
    got = zget(zenoh.Config.from_json5(text), "access_control")
    assert got == acl_policy("fleet", tuple(range(1, 11)))
    base = tmp_path / "router.json5"
    base.write_text(example_files()["router-mtls.json5"])
    out = tmp_path / "full.json5"
    r = CliRunner().invoke(cli, ["deploy", "policy", "--robots", "3", "--identify-by", "cert", "--base", str(base),
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    full = zenoh.Config.from_json5(out.read_text())
    assert zget(full, "access_control") == acl_policy("fleet", (1, 2, 3), identify_by="cert")
    assert json.loads(full.get_json("transport/link/tls/enable_mtls")) is True


@pytest.mark.parametrize("args, message", [
    (["deploy", "policy", "--robots", "x"], "--robots"),
    (["deploy", "policy", "--robots", "2", "--namespace", "a/*"], "--namespace"),
    (["deploy", "policy", "--robots", "2", "--base", "/nonexistent.json5"], "cannot read"),
    (["deploy", "bundle", "--out", "OUT", "--robots", "2", "--security", "tls"], "identity"),
])
def test_cli_errors_are_one_line(cli: typer.Typer, tmp_path: Path, args: list[str], message: str) -> None:
    r = CliRunner().invoke(cli, [a.replace("OUT", str(tmp_path / "o")) for a in args])
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output


def test_cli_bundle_and_certs(cli: typer.Typer, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["deploy", "bundle", "--out", str(tmp_path / "b"), "--robots", "2", "--security",
                                 "mtls", "--host", "hub.local", "--install-dir", "/etc/fleet"])
    assert r.exit_code == 0, r.output
    robot2 = zenoh.Config.from_json5((tmp_path / "b" / "robot2.json5").read_text())
    assert json.loads(robot2.get_json("transport/link/tls/connect_certificate")) == "/etc/fleet/certs/robot2.pem"
    assert (tmp_path / "b" / "certs" / "robot2.pem").exists()
    r = CliRunner().invoke(cli, ["deploy", "certs", "--out", str(tmp_path / "b" / "certs"), "--robots", "2"])
    assert r.exit_code == 2 and "overwrite" in r.output  # an existing CA is not replaced silently
    r = CliRunner().invoke(cli, ["deploy", "certs", "--out", str(tmp_path / "c"), "--robots", "1,3"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "c").glob("robot*.pem")) == ["robot1.pem", "robot3.pem"]


def test_render_json5_is_json_with_comments() -> None:
    obj = {"a": [1, "x"], "b": {"c": [{"d": None}]}, "e": {}}
    text = render_json5(obj, "line one\nline two")
    assert text.startswith("// line one\n// line two\n")
    assert json.loads("\n".join(line for line in text.splitlines() if not line.startswith("//"))) == obj
    assert isinstance(FleetError("x"), Exception)
