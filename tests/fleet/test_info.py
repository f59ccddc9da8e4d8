"""``fleet info`` (issue 16 item 4, issue 12 item 7). Damaged logs through the CLI, and the
refusal of a log whose stored configuration cannot be read: tests/faults/test_damaged_logs.py."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from fleet.cli import app
from fleet.logs.info import format_info, log_info
from fleet.logs.reader import read_metadata
from tests.fleet.synthetic_log import build_run


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return build_run(tmp_path_factory.mktemp("info"), ticks=40)


def _oracle_counts(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        for _schema, channel, _message in make_reader(fh).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_info_counts_every_topic_as_the_mcap_package_reads_it(run) -> None:  # type: ignore[no-untyped-def]
    found = log_info(run.mcap)
    oracle = _oracle_counts(run.mcap)
    assert found.messages == sum(oracle.values())
    assert {t.topic: t.count for t in found.topics} == oracle  # the recorded topics: no namespace in them
    assert found.topics_relative
    assert found.namespace == "fleet" and found.damage is None and found.messages_lost == 0
    assert found.seed == "7" and found.size_bytes == run.mcap.stat().st_size
    config = read_metadata(run.mcap)["fleet"]["config"]
    assert found.config_sha256 == hashlib.sha256(config.encode()).hexdigest()
    assert found.duration_s == pytest.approx((run.ticks - 1) * 0.1, abs=0.11)
    by_topic = {t.topic: t.type for t in found.topics}
    assert by_topic["world/clock"] == "fleet/Clock" and by_topic["robot/1/cmd"] == "fleet/Command"
    text = format_info(found)
    assert "Damage:" in text and "none" in text and "robot/1/cmd" in text
    assert text.count("fleet/robot") == 0 and "Namespace:" in text and "older log" not in text


def test_info_of_an_older_log_shows_the_same_topics(run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A log recorded before the namespace left the topics: the same topics under the
    namespace, and the namespace named once, with a word on where it is."""
    old = build_run(tmp_path, ticks=40, with_namespace_meta=False)
    assert all(t.startswith("fleet/") for t in _oracle_counts(old.mcap))
    found, new = log_info(old.mcap), log_info(run.mcap)
    assert [(t.topic, t.type, t.count) for t in found.topics] == [(t.topic, t.type, t.count) for t in new.topics]
    assert not found.topics_relative and found.namespace == "fleet"  # from the keys: the log records none
    assert "fleet (an older log: in every recorded topic)" in format_info(found)


def test_info_says_what_a_damaged_log_lost(run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    data = bytearray(run.mcap.read_bytes())
    with open(run.mcap, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 3
    index = sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset)[1]
    data[index.chunk_start_offset + index.chunk_length - 10] ^= 0xFF  # inside its compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    found = log_info(bad)
    assert found.damage is not None and "messages lost" in found.damage
    assert found.messages_lost is not None and found.messages_lost > 0
    assert found.messages + found.messages_lost == sum(_oracle_counts(run.mcap).values())
    result = CliRunner().invoke(app, ["info", str(bad)])
    assert result.exit_code == 0 and "messages lost" in result.output
