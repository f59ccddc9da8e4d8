"""docs/protocol.md lists every message and field the code has, and its key table matches
the key table of fleet/messages.py (keys, message types, publishers and subscribers)."""

import re
from pathlib import Path

import pytest

from fleet.messages import (ALIVE, ALL_MESSAGES, MAP_SERVER, OWNS, RECORDER, REPLICA_KEY, ROBOT, SCHEDULER, SUBSCRIBES,
                            WORLD, alive_key, message_type_for_key, protocol_markdown, robot_token)

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
#: How the key table names each role.
ROLE_WORDS = {WORLD: "world", MAP_SERVER: "map server", SCHEDULER: "scheduler", ROBOT: "robot"}
#: How the key table writes placeholders: robot/N/cmd, stats/PROCESS.
DOC_PLACEHOLDERS = {"N": "{id}", "PROCESS": "{process}", "TX": "{tx}", "TY": "{ty}"}


def test_protocol_doc_matches_code() -> None:
    assert protocol_markdown().strip() in DOC.read_text(), "regenerate the tables: python -m fleet.messages"


def key_table(text: str) -> dict[str, tuple[str, str, str]]:
    """The rows of the doc's key table: key pattern ({id}, {process}) -> (message, publisher, subscribers)."""
    section = text.split("## Keys, publishers and quality of service", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 4 or not cells[0].startswith("`"):
            continue
        for key in re.findall(r"`([^`]+)`", cells[0]):
            pattern = "/".join(DOC_PLACEHOLDERS.get(chunk, chunk) for chunk in key.split("/"))
            rows[pattern] = (cells[1], cells[2], cells[3])
    return rows


def check_key_table(text: str) -> None:
    rows = key_table(text)
    # Every message, under its key and with its name.
    for cls in ALL_MESSAGES:
        assert cls.KEY in rows, f"docs/protocol.md has no row for {cls.KEY} ({cls.__name__})"
        assert rows[cls.KEY][0] == cls.__name__, (cls.KEY, rows[cls.KEY][0])
    # Every row is a message, a query of the table, or a liveliness token of the table.
    tokens = {alive_key(t) for t in (robot_token("{id}"), WORLD, MAP_SERVER, SCHEDULER, RECORDER)}
    known = {cls.KEY for cls in ALL_MESSAGES} | {REPLICA_KEY} | tokens
    assert set(rows) - known == set(), "rows for keys the code does not have"
    assert tokens <= set(rows), f"liveliness tokens missing: {tokens - set(rows)}"
    assert all(k.startswith(ALIVE + "/") for k in tokens)
    # Publishers: the role that owns the key's head; subscribers: every role that subscribes.
    for cls in ALL_MESSAGES:
        owners = [role for role, head in OWNS.items() if cls.KEY.startswith(head + "/")]
        for role in owners:
            assert ROLE_WORDS[role] in rows[cls.KEY][1], f"{cls.KEY}: publisher should be the {ROLE_WORDS[role]}"
    for role, keys in SUBSCRIBES.items():
        for key in keys:
            cls = message_type_for_key(key)  # a wildcard chunk stands for the placeholder it covers
            pattern = cls.KEY if cls is not None and "*" in key.split("/") else \
                "/".join("{id}" if chunk in ("*", "{id}") else chunk for chunk in key.split("/"))
            assert pattern in rows, f"{role} subscribes to {key}, which the doc does not list"
            assert ROLE_WORDS[role] in rows[pattern][2], f"{pattern}: subscribers should name the {ROLE_WORDS[role]}"


def test_doc_key_table_matches_the_key_table() -> None:
    check_key_table(DOC.read_text())


@pytest.mark.parametrize("row, wrong", [
    ("| `robot/N/cmd` | Command | robot N | world |", "| `robot/N/cmd` | Command | robot N | robots |"),
    ("| `map/delta` | MapDelta |", "| `map/deltas` | MapDelta |"),
    ("| `world/clock` | Clock | world,", "| `world/clock` | Clock | robot N,"),
])
def test_doc_key_table_check_can_fail(row: str, wrong: str) -> None:
    text = DOC.read_text()
    assert row in text
    with pytest.raises(AssertionError):
        check_key_table(text.replace(row, wrong))


class _StubWorld:
    tick = 0
    t_s = 0.0

    def robot_ids(self) -> list[int]:
        return [1, 2]


def test_processes_subscribe_to_what_the_key_table_says() -> None:
    """The processes' routing tables (their wiring) against SUBSCRIBES, from which the ACL is
    built: a process that subscribes to a key its role lacks would be refused by the router."""
    import logging
    import threading

    from fleet.config import load_config
    from fleet.messages import role_keys
    from map_server.node import MapServerProcess
    from robot_agent.node import RobotProcess
    from simworld.node import WorldProcess

    cfg, stop, log = load_config(None), threading.Event(), logging.getLogger("test.routes")
    processes = {
        WORLD: WorldProcess(None, "ns", cfg, _StubWorld(), True, stop, log),  # type: ignore[arg-type]
        MAP_SERVER: MapServerProcess(None, "ns", cfg, None, None, stop, log),  # type: ignore[arg-type]
        ROBOT: RobotProcess(None, "ns", cfg, 3, None, stop, log),  # type: ignore[arg-type]
    }
    for role, process in processes.items():
        messages = {k for k, r in process.routes.table.items() if r.message is not None}
        assert messages == set(role_keys(SUBSCRIBES, role, 3)), role
        assert all(k.startswith(ALIVE + "/") for k, r in process.routes.table.items() if r.message is None), role
