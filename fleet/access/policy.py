"""Access-control policy and per-process Zenoh files for a fleet that spans machines.

The policy and the json5 texts are built by pure functions (:func:`acl_policy`,
:func:`router_config`, :func:`client_config`, :func:`render_json5`); :func:`write_bundle` and
``python -m fleet.access.policy DIR`` write what they return, and ``fleet deploy``
(:mod:`fleet.cli.deploy`) wires them to the command line.
Certificates are made by :mod:`fleet.access.certs` (``openssl``).

The access-control model (Zenoh 1.x, enforced by the hub router; see docs/security.md):

* every process has its own identity: a username (``transport/auth/usrpwd``) or the common
  name of its client certificate (mutual TLS): ``world``, ``map_server``, ``scheduler``,
  ``recorder``, ``admin`` and ``robot1`` ... ``robotN``;
* ``default_permission`` is ``deny``; each identity is allowed exactly the puts,
  subscriptions, queries and liveliness tokens its role needs, on *ingress* (what the router
  accepts from it) and on *egress* (what the router forwards to it);
* a robot may put only under ``NS/robot/N/**`` and ``NS/stats/robotN`` and hold only the
  token ``NS/alive/robot/N``; only the map server puts ``NS/map/**`` and answers
  ``NS/map/snapshot``, only the scheduler puts ``NS/scheduler/**``, only the world puts
  ``NS/world/**``;
* subscriber and queryable *declarations* are forwarded to every fleet identity on
  ``NS/**`` (egress ``declare_subscriber``/``declare_queryable``): a Zenoh 1.x client
  publisher only sends when it has heard of a matching subscriber, and what it hears is the
  subscriber's own key expression (``NS/robot/*/cmd`` for the world). A declaration carries
  no data; the data itself is filtered by the put/reply rules.
"""

from __future__ import annotations

import json
import re
import secrets
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from fleet.access.certs import SERVICE_NAMES, make_certificates, robot_name
from fleet.errors import ConfigError
from fleet.limits import MAX_GRID_CELLS
from fleet.messages import (ALIVE, ALL_MESSAGES, ANY, EVERYTHING, MAP_SERVER, OWNS, QUERIES, RECORDER, ROBOT, SCHEDULER,
                            SERVES, SUBSCRIBES, WORLD, MapSnapshot, alive_key, key_of, robot_token, role_keys, stats_key,
                            under)

IdentifyBy = Literal["username", "cert"]
Security = Literal["none", "tls", "usrpwd", "tls-usrpwd", "mtls"]
SECURITY_MODES: tuple[str, ...] = ("none", "tls", "usrpwd", "tls-usrpwd", "mtls")

#: Identities that are not robots and are not the router (the router is never a subject).
ROLE_NAMES: tuple[str, ...] = tuple(n for n in SERVICE_NAMES if n != "router")


# ----------------------------------------------------------------------------- robot ids


def parse_robot_ids(spec: str) -> tuple[int, ...]:
    """Robot ids from ``spec``: ``"3"`` means robots 1..3 (as ``fleet up --robots 3``);
    ``"1-10"``, ``"2,5,7-9"`` or ``"4-4"`` name ids explicitly. Sorted, without repeats."""
    text = spec.strip()
    if re.fullmatch(r"\d+", text):
        n = int(text)
        if n < 1:
            raise ConfigError(f"must be at least 1, got {n}", field="--robots")
        return tuple(range(1, n + 1))
    ids: set[int] = set()
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if m is None:
            raise ConfigError(f"expected a count (3), a range (1-10) or a list (1,4-6), got {spec!r}", field="--robots")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if lo < 1 or hi < lo:
            raise ConfigError(f"bad range {part.strip()!r}: ids are positive and ranges go up", field="--robots")
        if hi - lo > 100_000:
            raise ConfigError(f"range {part.strip()!r} is too large", field="--robots")
        ids.update(range(lo, hi + 1))
    return tuple(sorted(ids))


def format_robot_ids(robot_ids: Sequence[int]) -> str:
    """The shortest range list of ``robot_ids``: ``(1, 2, 3, 5)`` -> ``"1-3,5"``; a lone id
    is written ``"5-5"``, since ``"5"`` alone would mean robots 1 to 5 (:func:`parse_robot_ids`)."""
    ids = sorted(set(robot_ids))
    parts: list[str] = []
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        parts.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    if len(parts) == 1 and "-" not in parts[0]:
        return f"{parts[0]}-{parts[0]}"
    return ",".join(parts)


def identities(robot_ids: Sequence[int]) -> list[str]:
    """Every identity of a fleet: the roles, then ``robotN`` in id order."""
    return [*ROLE_NAMES, *(robot_name(r) for r in sorted(set(robot_ids)))]


def _check_namespace(namespace: str) -> None:
    if not namespace or namespace.startswith("/") or namespace.endswith("/") or any(c in namespace for c in "*$?#"):
        raise ConfigError(f"not a usable key prefix: {namespace!r}", field="--namespace")


# ----------------------------------------------------------------------------- the policy


@dataclass(frozen=True)
class Grant:
    """Allow ``messages`` on ``keys`` in direction ``flow`` (ingress: from the subject to the
    router; egress: from the router to the subject). ``what`` names it in the rule id."""

    what: str
    flow: Literal["ingress", "egress"]
    messages: tuple[str, ...]
    keys: tuple[str, ...]


def _reads(keys: Iterable[str]) -> list[Grant]:
    """Subscribe to ``keys`` and receive what is published on them."""
    keys = tuple(keys)
    return [Grant("subscribe", "ingress", ("declare_subscriber",), keys),
            Grant("receive", "egress", ("put", "delete"), keys)]


def _writes(keys: Iterable[str]) -> list[Grant]:
    return [Grant("publish", "ingress", ("put", "delete"), tuple(keys))]


def _token(key: str) -> list[Grant]:
    return [Grant("liveliness token", "ingress", ("liveliness_token",), (key,))]


def _role_table_grants(role: str, ns: str, robot_id: int | str | None, identity: str) -> list[Grant]:
    """What ``role`` does by the key table of :mod:`fleet.messages`: put below the key it owns
    and on its stats key, hold its token, read what it subscribes to, answer and send its
    queries."""
    def full(table: dict[str, Any]) -> tuple[str, ...]:
        return tuple(f"{ns}/{k}" for k in role_keys(table, role, robot_id))

    token = robot_token(robot_id) if role == ROBOT else role
    if role == ROBOT:
        # Exactly the protocol's keys under the robot's own prefix, not robot/N/**: a key the
        # protocol does not define (robot/1/anything) is refused at the router.
        owned = tuple(f"{ns}/{k}" for k in robot_keys(robot_id if robot_id is not None else ANY))
    else:
        owned = tuple(f"{ns}/{under(k)}" for k in role_keys(OWNS, role, robot_id))
    grants = [*_writes((*owned, f"{ns}/{stats_key(identity)}")), *_token(f"{ns}/{alive_key(token)}"),
              *_reads(full(SUBSCRIBES))]
    for keys in _by_head(full(QUERIES), ns):
        what = keys[0][len(ns) + 1:].split("/", 1)[0]  # named as before: "query map", "map replies"
        grants += [Grant(f"query {what}", "ingress", ("query",), keys), Grant(f"{what} replies", "egress", ("reply",), keys)]
    for keys in _by_head(full(SERVES), ns):
        what = keys[0][len(ns) + 1:].split("/", 1)[0]
        grants += [Grant(f"serve {what}", "ingress", ("declare_queryable", "reply"), keys),
                   Grant(f"{what} queries", "egress", ("query",), keys)]
    return grants


def robot_keys(robot_id: int | str) -> tuple[str, ...]:
    """The keys robot ``robot_id`` publishes: every message key under ``robot/{id}/``."""
    own = role_keys(OWNS, ROBOT, robot_id)[0]
    # Other placeholders (a status's tile) are any chunk: a robot puts its status on any tile.
    keys = (re.sub(r"\{[a-z]+\}", ANY, cls.KEY.replace("{id}", str(robot_id))) for cls in ALL_MESSAGES)
    return tuple(k for k in keys if k.startswith(own + "/"))


def _by_head(keys: tuple[str, ...], ns: str) -> list[tuple[str, ...]]:
    """``keys`` grouped by their first chunk under ``ns`` (one pair of rules per group)."""
    groups: dict[str, list[str]] = {}
    for k in keys:
        groups.setdefault(k[len(ns) + 1:].split("/", 1)[0], []).append(k)
    return [tuple(g) for g in groups.values()]


def role_grants(name: str, ns: str) -> list[Grant]:
    """What identity ``name`` (a role or ``robotN``) may do in namespace ``ns``.

    Liveliness reads and the forwarding of declarations are common to everyone and come
    from :func:`common_grants`.
    """
    m = re.fullmatch(r"robot([1-9]\d*)", name)
    if m is not None:
        return _role_table_grants(ROBOT, ns, m.group(1), name)
    if name in (WORLD, MAP_SERVER, SCHEDULER):
        return _role_table_grants(name, ns, None, name)
    if name == RECORDER:
        return [*_token(f"{ns}/{alive_key(RECORDER)}"), *_reads((f"{ns}/{EVERYTHING}",))]
    if name == "admin":
        # An operator's read-only view: everything, and the map snapshot; it publishes nothing.
        snapshot = (f"{ns}/{key_of(MapSnapshot)}",)
        return [*_reads((f"{ns}/{EVERYTHING}",)), Grant("query map", "ingress", ("query",), snapshot),
                Grant("map replies", "egress", ("reply",), snapshot)]
    raise ConfigError(f"unknown identity {name!r} (expected one of {', '.join(ROLE_NAMES)} or robotN)", field="identity")


def common_grants(ns: str) -> list[Grant]:
    """Liveliness reads and declaration forwarding, which every fleet identity needs."""
    alive = (f"{ns}/{under(ALIVE)}",)
    return [
        Grant("watch liveliness", "ingress", ("declare_liveliness_subscriber", "liveliness_query"), alive),
        Grant("see liveliness", "egress", ("liveliness_token",), alive),
        Grant("hear declarations", "egress", ("declare_subscriber", "declare_queryable"), (f"{ns}/{EVERYTHING}",)),
    ]


def acl_policy(namespace: str, robot_ids: Sequence[int], *, identify_by: IdentifyBy = "username",
               extra: Sequence[str] = ()) -> dict[str, Any]:
    """The router's ``access_control`` section for namespace ``namespace`` and ``robot_ids``.

    ``identify_by`` chooses how a subject is recognised: ``"username"`` (usrpwd auth) or
    ``"cert"`` (the common name of its mutual-TLS certificate). ``extra`` adds more
    identities by name (``robotN`` beyond ``robot_ids``; any other name must be a role).
    Denies by default.
    """
    _check_namespace(namespace)
    if identify_by not in ("username", "cert"):
        raise ConfigError(f"must be 'username' or 'cert', got {identify_by!r}", field="--identify-by")
    names = identities(robot_ids)
    for e in extra:
        if e not in names:
            role_grants(e, namespace)  # raises for an unknown name
            names.append(e)
    field = "usernames" if identify_by == "username" else "cert_common_names"
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def add_rules(owner: str, grants: list[Grant]) -> list[str]:
        ids = []
        for g in grants:
            rid = f"{owner}: {g.what}"
            rules.append({"id": rid, "permission": "allow", "flows": [g.flow], "messages": list(g.messages),
                          "key_exprs": list(g.keys)})
            ids.append(rid)
        return ids

    common = add_rules("common", common_grants(namespace))
    policies.append({"id": "common", "rules": common, "subjects": list(names)})
    for name in names:
        policies.append({"id": name, "rules": add_rules(name, role_grants(name, namespace)), "subjects": [name]})
    subjects = [{"id": name, field: [name]} for name in names]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# ----------------------------------------------------------------------------- json5 files


def render_json5(obj: dict[str, Any], comment: str = "") -> str:
    """``obj`` as a json5 file (plain JSON is valid json5), with ``comment`` as ``//`` lines on
    top; lists of scalars stay on one line so a policy reads as one rule per few lines."""
    head = "".join(f"// {line}".rstrip() + "\n" for line in comment.strip().splitlines()) if comment else ""
    return head + _dump(obj, 0) + "\n"


def _dump(value: Any, level: int) -> str:
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(str(k))}: {_dump(v, level + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, (list, tuple)):
        if all(not isinstance(v, (dict, list, tuple)) for v in value):
            return "[" + ", ".join(json.dumps(v) for v in value) + "]"
        return "[\n" + ",\n".join(f"{inner}{_dump(v, level + 1)}" for v in value) + f"\n{pad}]"
    return json.dumps(value)


def merge_json5(base_text: str, key: str, value: Any, *, source: str = "<base json5>") -> str:
    """Add top-level ``key: value`` to the json5 object in ``base_text``, keeping its comments.

    The base must not already set ``key``. The result is checked by Zenoh's own parser.
    """
    import zenoh

    try:
        base = json.loads(zenoh.Config.from_json5(base_text).get_json(key))
    except Exception as exc:
        raise ConfigError(f"not a valid Zenoh json5 configuration: {exc}", file=source) from None
    if key == "access_control" and base.get("rules"):
        raise ConfigError("already has access_control rules; generate the policy into a base without them", file=source)
    end = _last_brace(base_text)
    if end < 0:
        raise ConfigError("expected a json5 object ending in '}'", file=source)
    before = base_text[:end].rstrip()
    sep = "" if _ends_open(before) else ","
    body = _dump(value, 1)
    merged = f"{before}{sep}\n  {key}: {body},\n{base_text[end:]}"
    try:
        zenoh.Config.from_json5(merged)
    except Exception as exc:  # pragma: no cover - the text surgery above is meant never to fail
        raise ConfigError(f"cannot merge {key} into it: {exc}", file=source) from None
    return merged


def _strip_comments(text: str) -> str:
    """``text`` with json5 comments blanked out (same length), strings left alone."""
    out = list(text)
    i, n, in_str = 0, len(text), ""
    while i < n:
        c = text[i]
        if in_str:
            if c == "\\":
                i += 2
                continue
            if c == in_str:
                in_str = ""
        elif c in "\"'":
            in_str = c
        elif text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            out[i:j] = " " * (j - i)
            i = j
            continue
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            j = n if j < 0 else j + 2
            out[i:j] = [" " if ch != "\n" else "\n" for ch in text[i:j]]
            i = j
            continue
        i += 1
    return "".join(out)


def _last_brace(text: str) -> int:
    return _strip_comments(text).rstrip().rfind("}")


def _ends_open(text: str) -> bool:
    """Whether the last significant character of ``text`` is ``{`` or ``,`` (no comma needed)."""
    s = _strip_comments(text).rstrip()
    return not s or s[-1] in "{,"


@dataclass(frozen=True)
class Paths:
    """Where a deployment's secrets live on the machine that runs the process."""

    certs_dir: str = "/etc/fleet/certs"
    dictionary_file: str = "/etc/fleet/usrpwd.txt"


def _tls(mode: Security) -> bool:
    return mode in ("tls", "tls-usrpwd", "mtls")


def message_size_limit(n_cells: int) -> int:
    """The router's ``transport/link/rx/max_message_size`` (bytes) for a grid of ``n_cells``:
    its snapshot reply (two bit-packed layers; zlib adds at most a few per mille, msgpack a
    few hundred bytes) with 5 % and 64 KiB to spare, and never below the 4 MiB that the
    largest other message needs (a Path at most 1.6 MB, a RayBatch 0.9 MB by their codecs)."""
    return max(4 * 1024 * 1024, int(1.05 * 2 * ((n_cells + 7) // 8)) + 65536)


#: For the largest grid the fleet builds (fleet.limits.MAX_GRID_CELLS): 26.3 MB.
MAX_MESSAGE_BYTES = message_size_limit(MAX_GRID_CELLS)
#: Each robot key passes the router at most this often per client: lockstep reaches about
#: 80 ticks/s with 3 robots and a few hundred with one, one message per key and tick.
ROBOT_KEY_RATE_HZ = 1000.0


def router_limits(robot_ids: Sequence[int] = (), namespace: str = EVERYTHING, *,
                  max_message_size_b: int = MAX_MESSAGE_BYTES, rate_hz: float = ROBOT_KEY_RATE_HZ) -> dict[str, Any]:
    """What the router itself enforces on every client: the largest message it reassembles
    (``transport/link/rx/max_message_size``), and for each robot of ``robot_ids`` a maximum
    rate of each of its keys (``downsampling`` on ingress: a sample closer than 1/rate_hz
    to the previous one on the same rule and link is dropped). One rule per robot and key,
    since Zenoh keeps one time per rule and link: a rule on ``robot/*/status`` would let a
    session that replays a log (several robots' statuses in the same millisecond) pass only
    the first. ``namespace``: the fleet's, or ``**`` for any."""
    conf: dict[str, Any] = {"transport": {"link": {"rx": {"max_message_size": int(max_message_size_b)}}}}
    rules = [{"key_expr": f"{namespace}/{k}", "freq": float(rate_hz)} for r in sorted(set(robot_ids))
             for k in robot_keys(r)]
    if rules:
        conf["downsampling"] = [{"id": "robot_keys", "flows": ["ingress"], "messages": ["put", "delete"],
                                 "rules": rules}]
    return conf


def router_config(security: Security, paths: Paths = Paths(), acl: dict[str, Any] | None = None, *,
                  limits: dict[str, Any] | None = None) -> dict[str, Any]:
    """The hub router's extra Zenoh configuration for ``security``, with ``acl`` (an
    ``access_control`` section) if given, and ``limits`` (default :func:`router_limits`).
    Endpoints are not here: ``fleet router --listen`` sets them (``tls/HOST:7447`` for the
    TLS modes)."""
    _check_security(security)
    limits = router_limits() if limits is None else limits
    conf: dict[str, Any] = {k: v for k, v in limits.items() if k != "transport"}
    transport: dict[str, Any] = json.loads(json.dumps(limits.get("transport", {})))
    if _tls(security):
        certs = paths.certs_dir
        tls = {"listen_private_key": f"{certs}/router.key", "listen_certificate": f"{certs}/router.pem"}
        if security == "mtls":
            tls.update({"root_ca_certificate": f"{certs}/ca.pem", "enable_mtls": True})
        # Only TLS links: a stray --listen tcp/... fails instead of opening a plain door.
        transport.setdefault("link", {}).update({"protocols": ["tls"], "tls": tls})
    if security in ("usrpwd", "tls-usrpwd"):
        transport["auth"] = {"usrpwd": {"dictionary_file": paths.dictionary_file}}
    if transport:
        conf["transport"] = transport
    if acl is not None:
        conf["access_control"] = acl
    return conf


def client_config(name: str, security: Security, paths: Paths = Paths(), password: str | None = None) -> dict[str, Any]:
    """The extra Zenoh configuration of process ``name`` (``robot3``, ``world``, ...) for
    ``security``. ``password`` is required for the usrpwd modes."""
    _check_security(security)
    transport: dict[str, Any] = {}
    if _tls(security):
        certs = paths.certs_dir
        tls: dict[str, Any] = {"root_ca_certificate": f"{certs}/ca.pem"}
        if security == "mtls":
            tls.update({"connect_private_key": f"{certs}/{name}.key", "connect_certificate": f"{certs}/{name}.pem",
                        "enable_mtls": True})
        transport["link"] = {"protocols": ["tls"], "tls": tls}
    if security in ("usrpwd", "tls-usrpwd"):
        if not password:
            raise ConfigError(f"a password is needed for {name} in mode {security}", field="password")
        transport["auth"] = {"usrpwd": {"user": name, "password": password}}
    conf: dict[str, Any] = {
        # A robot that boots before the hub keeps trying for a while rather than exit at once;
        # after that it exits and its service manager restarts it.
        "connect": {"timeout_ms": 10000, "exit_on_failure": True,
                    "retry": {"period_init_ms": 500, "period_max_ms": 4000, "period_increase_factor": 2}},
    }
    if transport:
        conf["transport"] = transport
    return conf


def _check_security(security: str) -> None:
    if security not in SECURITY_MODES:
        raise ConfigError(f"must be one of {', '.join(SECURITY_MODES)}, got {security!r}", field="--security")


def make_passwords(names: Sequence[str], token: Callable[[], str] = lambda: secrets.token_urlsafe(24)) -> dict[str, str]:
    """A fresh random password per identity (``token`` makes one; URL-safe, no ``:``)."""
    out = {}
    for n in names:
        pw = token()
        if ":" in pw or "\n" in pw or not pw:
            raise ConfigError("a password must be non-empty and contain no ':' or newline", field="password")
        out[n] = pw
    return out


def dictionary_text(passwords: dict[str, str]) -> str:
    """The router's usrpwd dictionary: one ``user:password`` line per identity."""
    return "".join(f"{u}:{p}\n" for u, p in passwords.items())


def endpoint_for(security: str, host: str, port: int = 7447) -> str:
    """The locator clients dial: ``tls/HOST:PORT`` for the TLS modes, else ``tcp/HOST:PORT``."""
    return f"{'tls' if _tls(security) else 'tcp'}/{host}:{port}"  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- examples

#: Where ``deploy/zenoh/`` examples expect the secrets (``fleet deploy bundle --install-dir``).
EXAMPLE_PATHS = Paths(certs_dir="/etc/fleet/certs", dictionary_file="/etc/fleet/usrpwd.txt")
_EXAMPLE_NOTE = ("Endpoints are not set here: fleet router --listen / fleet robot --connect set them (and\n"
                 "override any endpoints in this file). Regenerate with: python -m fleet.access.policy deploy/zenoh")


def example_files() -> dict[str, str]:
    """The committed examples of ``deploy/zenoh/``: file name -> text (a test checks they match)."""
    files: dict[str, str] = {}

    def add(name: str, obj: dict[str, Any], what: str, use: str) -> None:
        files[name] = render_json5(obj, f"{what}\nUse: {use}\n{_EXAMPLE_NOTE}")

    p = EXAMPLE_PATHS
    add("router.json5", router_config("none", p), "Hub router, plain TCP, no authentication (one trusted network only).",
        "fleet router --listen tcp/0.0.0.0:7447 --zenoh-config router.json5")
    add("robot.json5", client_config("robot1", "none", p), "A fleet process (robot, world, ...), client of the hub, "
        "plain TCP.", "fleet robot --id 1 --connect tcp/HUB:7447 --zenoh-config robot.json5")
    add("router-tls.json5", router_config("tls", p), "Hub router, TLS: clients check the router's certificate "
        "against ca.pem; anyone with the CA may connect.", "fleet router --listen tls/0.0.0.0:7447 --zenoh-config "
        "router-tls.json5")
    add("robot-tls.json5", client_config("robot1", "tls", p), "A fleet process over TLS (verifies the router "
        "against ca.pem; HUB must be in the router certificate's subjectAltName).",
        "fleet robot --id 1 --connect tls/HUB:7447 --zenoh-config robot-tls.json5")
    add("router-mtls.json5", router_config("mtls", p), "Hub router, mutual TLS: every client must present a "
        "certificate signed by ca.pem.\nAdd access control with: fleet deploy policy --identify-by cert --robots 1-N "
        "--base router-mtls.json5", "fleet router --listen tls/0.0.0.0:7447 --zenoh-config router-mtls.json5")
    add("robot-mtls.json5", client_config("robot1", "mtls", p), "Robot 1 over mutual TLS (its own certificate, "
        "CN robot1). For robot N use robotN.pem/robotN.key.",
        "fleet robot --id 1 --connect tls/HUB:7447 --zenoh-config robot-mtls.json5")
    add("router-usrpwd.json5", router_config("usrpwd", p), "Hub router with user/password authentication: a "
        "client must log in with a user:password line of the dictionary file.\nAdd access control with: fleet deploy "
        "policy --identify-by username --robots 1-N --base router-usrpwd.json5",
        "fleet router --listen tcp/0.0.0.0:7447 --zenoh-config router-usrpwd.json5")
    add("robot-usrpwd.json5", client_config("robot1", "usrpwd", p, "CHANGE-ME"), "Robot 1 with user/password "
        "authentication (over plain TCP the traffic is not encrypted: prefer tls-usrpwd or mtls).",
        "fleet robot --id 1 --connect tcp/HUB:7447 --zenoh-config robot-usrpwd.json5")
    add("router-mtls-acl.json5", router_config("mtls", p, acl_policy("fleet", (1, 2, 3), identify_by="cert"),
                                               limits=router_limits((1, 2, 3), "fleet")),
        "Hub router, mutual TLS and deny-by-default access control for namespace 'fleet', robots 1-3\n"
        "(subjects by certificate common name). Regenerate for other robots with fleet deploy policy.",
        "fleet router --listen tls/0.0.0.0:7447 --zenoh-config router-mtls-acl.json5")
    return files


# ----------------------------------------------------------------------------- bundle


@dataclass(frozen=True)
class Bundle:
    """What :func:`write_bundle` wrote."""

    directory: Path
    router_config: Path
    client_configs: dict[str, Path]
    dictionary_file: Path | None
    certs_dir: Path | None


def write_bundle(out_dir: Path, namespace: str, robot_ids: Sequence[int], security: Security, *,
                 hosts: Sequence[str] = (), install_dir: str | None = None, acl: bool = True,
                 token: Callable[[], str] = lambda: secrets.token_urlsafe(24),
                 openssl: str = "openssl", overwrite: bool = False) -> Bundle:
    """Write everything one fleet needs into ``out_dir``: ``router.json5``, one
    ``NAME.json5`` per process, ``usrpwd.txt`` (usrpwd modes) and ``certs/`` (TLS modes).

    The json5 files point at ``install_dir`` (default: ``out_dir`` itself), the directory
    the bundle will be copied to on each machine. Secret files are mode 0600.
    """
    _check_namespace(namespace)
    _check_security(security)
    if acl and security in ("none", "tls"):
        raise ConfigError(f"access control needs an identity; mode {security!r} has none (use usrpwd, tls-usrpwd or "
                          "mtls, or --no-acl)", field="--security")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    root = install_dir or str(out_dir.resolve())
    paths = Paths(certs_dir=f"{root}/certs", dictionary_file=f"{root}/usrpwd.txt")
    names = identities(robot_ids)
    certs_dir = None
    if _tls(security):
        certs_dir = out_dir / "certs"
        make_certificates(certs_dir, robot_ids, hosts, openssl=openssl, overwrite=overwrite)
    passwords = make_passwords(names, token) if security in ("usrpwd", "tls-usrpwd") else {}
    dict_file = None
    if passwords:
        dict_file = out_dir / "usrpwd.txt"
        _write_secret(dict_file, dictionary_text(passwords))
    policy = acl_policy(namespace, robot_ids, identify_by="cert" if security == "mtls" else "username") if acl else None
    router_file = out_dir / "router.json5"
    limits = router_limits(robot_ids, namespace)
    _write_secret(router_file, render_json5(router_config(security, paths, policy, limits=limits),
                                            f"Hub router of fleet namespace {namespace!r} ({security}). Generated by "
                                            "'fleet deploy bundle'.\nUse: fleet router --listen "
                                            f"{endpoint_for(security, '0.0.0.0')} --zenoh-config router.json5"))
    clients = {}
    for name in names:
        path = out_dir / f"{name}.json5"
        _write_secret(path, render_json5(client_config(name, security, paths, passwords.get(name)),
                                         f"Zenoh client settings of {name} ({security}). Generated by 'fleet deploy "
                                         "bundle'.\nUse: --zenoh-config " + f"{name}.json5"))
        clients[name] = path
    return Bundle(out_dir, router_file, clients, dict_file, certs_dir)


def _write_secret(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by its owner only (it may hold passwords)."""
    import os

    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.chmod(path, 0o600)


# ----------------------------------------------------------------------------- commands


def _main(argv: Sequence[str]) -> int:
    """``python -m fleet.access.policy DIR``: (re)write the examples of ``deploy/zenoh/`` into DIR."""
    if len(argv) != 1:
        print("usage: python -m fleet.access.policy DIR", flush=True)
        return 2
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    for name, text in example_files().items():
        (out / name).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    import sys

    raise SystemExit(_main(sys.argv[1:]))
