"""Tests of fleet.logs.report on the synthetic run: figure data against the closed-form motion and
an independent re-merge of the recorded rays; the files of a report; Monte Carlo folders."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fleet.config import FleetConfig
from fleet.grid import GridGraph
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.report import (
    Delta,
    check_map_hash,
    collect,
    map_at_data,
    pair_distance_data,
    replay_map,
    tracking_data,
    trials_data,
    velocity_data,
    write_report,
)
from fleet.logs.run_info import find_prior_map
from fleet.logs.summary import summarize
from fleet.mapio import read_ros_map
from fleet.messages import RayBatch
from tests.fleet import synthetic_log as syn
from tests.fleet.synthetic_log import build_run

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    return build_run(tmp_path_factory.mktemp("run"), ticks=50)


@pytest.fixture(scope="module")
def data(run):
    return collect(iter_messages(run.mcap), "fleet")


def test_pair_distances_follow_the_motion(data) -> None:
    d = pair_distance_data(data, 0.42)
    assert list(d.pairs) == [(1, 2)]
    assert len(d.t_s) == 50
    for t, got in zip(d.t_s, d.pairs[(1, 2)]):
        (x1, y1, _), (x2, y2, _) = syn.pose(1, t), syn.pose(2, t)
        assert got == pytest.approx(math.hypot(x1 - x2, y1 - y2), abs=1e-9)
    # the robots close at 0.35 m/s: the minimum is at the last tick
    (pair, t_min, d_min) = d.minimum
    brute = min(math.hypot(syn.pose(1, k * 0.1)[0] - syn.pose(2, k * 0.1)[0], 1.0) for k in range(50))
    assert pair == (1, 2) and d_min == pytest.approx(brute) and t_min == pytest.approx(4.9)


def test_velocities_and_tracking(data) -> None:
    cfg = FleetConfig()
    for v in velocity_data(data, cfg):
        speed = syn.MOTION[v.robot_id][3]
        assert len(v.cmd) == len(v.actual) == 50
        assert np.allclose(v.cmd[:, 1], speed + syn.V_CMD_EXTRA) and np.allclose(v.actual[:, 1], speed)
        assert np.allclose(v.cmd[:, 2], [0.05 * math.sin(k / 5.0) for k in range(50)])
        assert (v.v_max, v.w_max) == (cfg.robot.v_max_mps, cfg.robot.w_max_radps)
    tr = tracking_data(data, {"r": 0.05}, b_m=0.03)
    for rid, e in tr.errors.items():
        # the way-point is 0.1 m ahead on the heading, the virtual point 0.03 m ahead
        assert np.allclose(e[:, 2], 0.1) and np.allclose(e[:, 1], 0.07)


def _oracle_map(run, t_s: float) -> GridGraph:
    """M(k) rebuilt from the recorded rays (not the deltas): tick by tick, robots in id order."""
    occ = read_ros_map(run.map_yaml)
    cfg = run.config
    g = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    per_tick: dict[int, dict[int, RayBatch]] = {}
    for m in iter_messages(run.mcap, topics=["*/robot/*/rays"], end_s=t_s):
        b = RayBatch.decode(m.payload)
        per_tick.setdefault(b.tick, {})[b.robot_id] = b
    for tick in sorted(per_tick):
        bs = [per_tick[tick][r] for r in sorted(per_tick[tick]) if len(per_tick[tick][r].hit)]
        if bs:
            g.update(np.concatenate([np.broadcast_to(b.origin, (len(b.hit), 2)) for b in bs]),
                     np.concatenate([b.ends.astype(np.float64) for b in bs]),
                     np.concatenate([b.hit.astype(bool) for b in bs]))
    return g


def test_map_at_times_equals_a_re_merge_of_the_rays(run, data) -> None:
    occ = read_ros_map(run.map_yaml)
    times = [0.0, 1.05, 2.5, 3.95, 4.9]
    maps = replay_map(occ, run.config, data.deltas, times)
    for t in times:
        g = _oracle_map(run, t)
        img = maps[t]
        assert np.array_equal(img.state == -1, ~g.known)
        assert np.array_equal(img.state == 1, g.occ)
        assert np.array_equal(img.vertices, g.vertices)
    # the box stands from 2 s to 4 s: new evidence while it stands (seen around 2.5 s)
    at = {d.t_s: d for d in map_at_data(data, occ, run.config, [1.05, 2.5])}
    assert at[1.05].appeared.sum() == 0 and at[2.5].appeared.sum() > 0
    lo = np.array(syn.BOX_CENTER) - np.array(syn.BOX_SIZE) / 2 - 0.05
    hi = np.array(syn.BOX_CENTER) + np.array(syn.BOX_SIZE) / 2 + 0.05
    rows, cols = np.nonzero(at[2.5].appeared)
    xy = np.stack([syn.ORIGIN[0] + (cols + 0.5) * syn.RES, syn.ORIGIN[1] + (rows + 0.5) * syn.RES], 1)
    assert ((xy >= lo) & (xy <= hi)).all()  # every new evidence cell is on the box
    assert at[2.5].obstacles and at[1.05].obstacles == []


def test_map_hash_check(run, data) -> None:
    occ = read_ros_map(run.map_yaml)
    ok, msg = check_map_hash(occ, run.config, data.deltas)
    assert ok is True and run.final_hash[:12] in msg
    busy = [d for d in data.deltas if len(d.cells)]
    # a delta whose cell states are not what the server merged
    last = busy[-1]
    bad = Delta(last.stamp, last.tick, last.version, last.cells, last.values ^ np.uint8(1), last.hash)
    ok, msg = check_map_hash(occ, run.config, [bad if d is last else d for d in data.deltas])
    assert ok is False
    # a lost delta that changed nothing is harmless but shows as a gap in the versions
    empty = next(d for d in data.deltas[1:] if not len(d.cells))
    ok, msg = check_map_hash(occ, run.config, [d for d in data.deltas if d is not empty])
    assert ok is True and "1 versions missing" in msg
    # with no hash recorded there is nothing to compare
    bare = [Delta(d.stamp, d.tick, d.version, d.cells, d.values, "") for d in data.deltas]
    assert check_map_hash(occ, run.config, bare)[0] is None


def test_prior_map_is_found_beside_the_log_or_given(run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = read_metadata(run.mcap)["fleet"]
    occ, note = find_prior_map(rec, run.mcap)
    assert occ is not None and str(run.map_yaml) in note
    moved = tmp_path / "elsewhere.mcap"
    moved.write_bytes(run.mcap.read_bytes())
    monkeypatch.chdir(tmp_path)
    occ, note = find_prior_map(rec, moved)
    assert occ is None and "--map" in note
    occ, note = find_prior_map(rec, moved, run.map_yaml)
    assert occ is not None and occ.shape == (syn.CELLS, syn.CELLS)


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_write_report_files(run, tmp_path: Path) -> None:
    out = tmp_path / "rep"
    res = write_report(run.dir, out, at_s=(1.0, 3.0))
    assert res.error is None
    expected = {"floor_map.png", "map_at_1s.png", "map_at_3s.png", "distances.png", "velocities_robot_1.png",
                "velocities_robot_2.png", "tracking.png", "tasks.png"}
    assert set(res.figures) == expected
    for name in expected:
        w, h = _png_size(out / name)
        assert w > 300 and h > 200
    truth = summarize(iter_messages(run.mcap), read_metadata(run.mcap), read_ros_map(run.map_yaml))
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(truth))
    page = (out / "index.html").read_text()
    for name in expected:
        assert f"src='{name}'" in page
    assert "min_inter_robot_distance_m" in page and "recorded hashes match" in page


def test_task_timeline_shows_the_summary_numbers(run) -> None:
    from fleet.logs.report import task_timeline_data

    truth = summarize(iter_messages(run.mcap), read_metadata(run.mcap), read_ros_map(run.map_yaml))
    data = task_timeline_data(truth)
    assert len(data.bars) == truth["tasks"]["assigned"] == len(truth["task_log"]) > 0
    assert data.counts["completed"] == truth["tasks"]["completed"]
    assert data.counts["failed"] == truth["tasks"]["failed"]
    assert sorted({b[5] for b in data.bars}) == sorted({t["outcome"] for t in truth["task_log"]})


def test_truncated_log_reports_what_it_can(run, tmp_path: Path) -> None:
    data = run.mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = write_report(cut, tmp_path / "rep", map_yaml=run.map_yaml)
    assert res.error is not None and "floor_map.png" in res.figures
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "report", str(cut), "--out", str(tmp_path / "rep2"),
                        "--map", str(run.map_yaml)], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith("fleet: error:")]
    assert len(errors) == 1 and "truncated" in errors[0]
    assert (tmp_path / "rep2" / "index.html").is_file()


def test_monte_carlo_folder(tmp_path: Path) -> None:
    mc = tmp_path / "mc"
    summaries = []
    for i, ticks in enumerate((6, 10, 8)):
        r = build_run(mc / f"trial_{i}", ticks=ticks)
        s = summarize(iter_messages(r.mcap), read_metadata(r.mcap))
        s["tasks"] = {"assigned": 4, "completed": i + 1}
        (r.dir / "summary.json").write_text(json.dumps(s))
        summaries.append(s)
    (mc / "summary.json").write_text(json.dumps({"trials": [{"dir": f"trial_{i}", "seed": i} for i in range(3)]}))
    res = write_report(mc, tmp_path / "rep")
    assert "trials.png" in res.figures and _png_size(tmp_path / "rep" / "trials.png")[0] > 300
    got = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert got["trials"] == 3
    for i, s in enumerate(summaries):
        row = got["per_trial"][f"trial_{i}"]
        assert row["tasks_per_hour"] == pytest.approx((i + 1) / s["sim_time_s"] * 3600)
        assert row["min_inter_robot_distance_m"] == pytest.approx(s["min_inter_robot_distance_m"])
    # the robots approach each other, so the longest trial (10 ticks) came closest
    assert any(f.startswith("worst_trial/") for f in res.figures)
    assert "trial_1" in (tmp_path / "rep" / "worst_trial" / "index.html").read_text()
    td = trials_data([("a", {"sim_time_s": 0, "tasks": {"completed": 3}})], 0.4)
    assert math.isnan(td.tasks_per_hour[0]) and math.isnan(td.min_distance_m[0])
    # the flat rows of `fleet montecarlo` (tasks_completed, collisions as a number)
    td = trials_data([("b", {"sim_time_s": 120.0, "tasks_completed": 4, "collisions": 2,
                             "min_inter_robot_distance_m": 0.5})], 0.4)
    assert td.tasks_per_hour[0] == pytest.approx(4 / 120 * 3600) and td.collisions[0] == 2
    assert td.min_distance_m[0] == 0.5


def test_report_tells_its_progress(run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Issue 16 item 4: fleet report shows progress (it took 13 to 50 s with no sign of life)."""
    heard: list[tuple[str, int, int | None]] = []
    res = write_report(run.mcap, tmp_path / "rep", progress=lambda s, d, t: heard.append((s, d, t)))
    reading = [h for h in heard if h[0] == "reading"]
    drawing = [h for h in heard if h[0] == "drawing"]
    assert reading and reading[-1][1] == reading[-1][2] > 0  # every message read
    assert [d for _, d, _ in drawing] == sorted(d for _, d, _ in drawing) and len(drawing) >= 3
    assert heard.index(reading[-1]) < heard.index(drawing[0]) and res.figures
