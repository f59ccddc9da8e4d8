"""A damaged log as an operator meets it, through the commands they would run (issue 12 item 7;
docs/reliability.md row 13).

* One flipped bit inside a chunk's compressed data. The red-team pass's case (chunk 1 of 26)
  left 345 of 8,770 messages readable. Now ``fleet info`` and ``fleet report`` read every
  other chunk, and both say how many messages the damaged chunk held (the report draws its
  figures and exits 2, in one line). That count comes from
  the mcap package's own chunk parser run on the intact file.
* A log whose stored configuration cannot be read. ``fleet report`` refuses it in one line
  that names ``--config``; with ``--config`` it draws.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from fleet.logs.record import McapRecorder, fleet_metadata
from tests.fleet.synthetic_log import SyntheticRun, build_run, chunk_ends

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> SyntheticRun:
    return build_run(tmp_path_factory.mktemp("damaged"), ticks=40, chunk_size=4096)


def fleet(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True, timeout=150,
                          cwd=str(cwd), stdin=subprocess.DEVNULL)


def _messages(path: Path) -> int:
    with open(path, "rb") as fh:
        return sum(1 for _ in make_reader(fh).iter_messages())


def test_one_flipped_bit_loses_that_chunk_and_info_and_report_say_how_many(run: SyntheticRun) -> None:
    ends = chunk_ends(run.mcap)
    assert len(ends) >= 4, "the test needs a chunk with chunks after it"
    k = 1
    bad = run.dir / "flipped.mcap"  # beside the run's map, which the report looks for
    data = bytearray(run.mcap.read_bytes())
    data[ends[k][0] - 20] ^= 0x04  # one bit, inside chunk 1's compressed records
    bad.write_bytes(bytes(data))
    lost, total = ends[k][1], _messages(run.mcap)
    assert 0 < lost < total

    info = fleet("info", str(bad), cwd=run.dir)
    assert info.returncode == 0, info.stderr
    assert f"{lost} messages lost" in info.stdout, info.stdout
    assert "Traceback" not in info.stdout + info.stderr

    report = fleet("report", str(bad), "--out", str(run.dir / "rep"), "--no-progress", cwd=run.dir)
    # Drawn, and exit 2 with one line: the figures lack what the damaged chunk held.
    lines = report.stderr.strip().splitlines()
    assert report.returncode == 2 and len(lines) == 1, report.stderr
    assert "readable part" in lines[0] and f"{lost} messages lost" in lines[0], lines[0]
    assert (run.dir / "rep" / "index.html").is_file()
    # Every intact message was read: the chunks after the damaged one count in the figures.
    metrics = json.loads((run.dir / "rep" / "metrics.json").read_text())
    whole = fleet("report", str(run.mcap), "--out", str(run.dir / "rep_ok"), "--no-progress", cwd=run.dir)
    assert whole.returncode == 0, whole.stderr
    intact = json.loads((run.dir / "rep_ok" / "metrics.json").read_text())
    assert metrics["sim_time_s"] == pytest.approx(intact["sim_time_s"]), (metrics, intact)
    assert metrics["messages_logged"] == intact["messages_logged"] - lost, (metrics, intact)
    print(f"measured: one flipped bit in chunk {k} of {len(ends)}: {total - lost} of {total} messages read, "
          f"'{lost} messages lost' said by fleet info and fleet report")


def _log_with_config(path: Path, config_text: str) -> Path:
    with open(path, "wb") as fh:
        McapRecorder(fh, fleet_metadata(config_text, "", 0, {"namespace": "fleet"})).finish()
    return path


def test_report_refuses_a_log_whose_stored_config_cannot_be_read_unless_given_one(tmp_path: Path) -> None:
    bad = _log_with_config(tmp_path / "bad.mcap", "[grid]\nno_such_key = 1\n")
    refused = fleet("report", str(bad), "--out", str(tmp_path / "rep"), "--no-progress", cwd=tmp_path)
    lines = refused.stderr.strip().splitlines()
    assert refused.returncode == 2 and len(lines) == 1, refused.stderr
    assert "bad.mcap" in lines[0] and "cannot be read" in lines[0] and "--config" in lines[0], lines[0]
    assert not (tmp_path / "rep").exists()
    (tmp_path / "cfg.toml").write_text("")
    drawn = fleet("report", str(bad), "--out", str(tmp_path / "rep2"), "--config", str(tmp_path / "cfg.toml"),
                  "--no-progress", cwd=tmp_path)
    assert drawn.returncode == 0, drawn.stderr
    assert (tmp_path / "rep2" / "index.html").is_file()
