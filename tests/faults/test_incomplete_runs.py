"""Issue 12 item 6: nothing lost at the end. When the recorder or the router dies, or the
disk fills, ``fleet up`` still writes OUT/summary.json from what the log holds, marked
``incomplete`` with a one-line reason naming the process and the error, and exits 2; an
output folder that cannot be written is refused before anything starts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = [pytest.mark.process, pytest.mark.timeout(240)]


def _up(out: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--out", str(out), "--no-progress", *args],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _finish(proc: subprocess.Popen[str], timeout_s: float = 150.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"fleet up did not end within {timeout_s} s: {err[-2000:]}")
    return proc.returncode, out, err


def _pid_of(out: Path, name: str, timeout_s: float = 60.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            info = json.loads((out / "fleet.json").read_text())
            pid = info["processes"].get(name)
            if pid:
                return int(pid)
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.1)
    pytest.fail(f"{name} never appeared in {out / 'fleet.json'}")


def _wait_for_log(out: Path, min_bytes: int, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if (out / "run.mcap").stat().st_size >= min_bytes:
                return
        except OSError:
            pass
        time.sleep(0.1)
    pytest.fail("the run's log never grew")


def _one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("fleet: error:")]
    assert len(lines) == 1, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    return lines[0]


@pytest.mark.parametrize("victim", ["recorder", "router"])
def test_a_killed_essential_process_leaves_a_summary_marked_incomplete(tmp_path: Path, victim: str) -> None:
    out = tmp_path / "out"
    proc = _up(out, "--duration", "300", "--realtime")
    try:
        _wait_for_log(out, 400_000)
        os.kill(_pid_of(out, victim), signal.SIGKILL)
        code, _, err = _finish(proc)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    line = _one_line_error(err)
    assert code == 2
    assert victim in line and "SIGKILL" in line, line  # never an empty reason
    summary = json.loads((out / "summary.json").read_text())
    assert victim in summary["incomplete"] and "SIGKILL" in summary["incomplete"]
    assert summary["messages_logged"] > 0 and summary["sim_time_s"] > 0, summary  # what the log holds


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    mount = tmp_path / f"disk_{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {made.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def test_a_full_disk_stops_the_recorder_cleanly_and_the_summary_is_still_written(small_disk: Path) -> None:
    out = small_disk / "out"
    code, _, err = _finish(_up(out, "--duration", "120"))
    line = _one_line_error(err)
    assert code == 2
    assert "recorder" in line and "No space left on device" in line, line
    summary = json.loads((out / "summary.json").read_text())  # written into the space reserved at the start
    assert "No space left on device" in summary["incomplete"]
    assert summary["messages_logged"] > 0, summary


def test_the_recorder_ends_a_full_disk_in_one_line_and_keeps_what_it_wrote(small_disk: Path, tmp_path: Path,
                                                                           processes) -> None:  # type: ignore[no-untyped-def]
    # Its log is kept off the full disk, so what it says can be read.
    from fleet.logs.reader import iter_messages, until_damage
    from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace

    ns = unique_namespace()
    log = tmp_path / "recorder.log"
    with loopback_router() as (_, endpoint):
        rec = processes.start(["record", "--out", str(small_disk / "run.mcap"), "--connect", endpoint,
                               "--namespace", ns], log=log)
        with loopback_session(endpoint) as session:
            import msgpack
            import numpy as np

            pub = session.declare_publisher(f"{ns}/world/obstacles")
            noise = np.random.default_rng(7).bytes(100_000)  # incompressible: the disk fills at once
            deadline = time.monotonic() + 60
            seq = 0
            while rec.poll() is None and time.monotonic() < deadline:
                pub.put(msgpack.packb({"stamp": seq * 0.1, "seq": seq, "blob": noise}))
                seq += 1
                time.sleep(0.01)
            pub.undeclare()
        code = rec.wait(30)
    text = log.read_text()
    assert code == 2, text
    assert "Traceback" not in text and text.count("No space left on device") == 1, text
    damage: list = []
    kept = sum(1 for _ in until_damage(iter_messages(small_disk / "run.mcap"), damage))
    assert kept > 0, (kept, damage)  # everything written before the disk filled is readable


def test_an_output_folder_that_cannot_be_written_is_refused_before_anything_starts(tmp_path: Path) -> None:
    mount = tmp_path / "ro"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(mount)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here (needs root): {made.stderr.decode().strip()}")
    try:
        for target in (mount / "out", mount):
            started = time.monotonic()
            code, _, err = _finish(_up(target, "--duration", "10"), timeout_s=30)
            line = _one_line_error(err)
            assert code == 2 and "--out" in line and "Read-only file system" in line, line
            assert time.monotonic() - started < 10  # refused at once, nothing started
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)
