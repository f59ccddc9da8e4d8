"""Three robots driven over rmw_zenoh: ``fleet robot --ros2`` against the TurtleBot3 emulator,
beside the same scenario run natively (``fleet world --realtime``), as real processes.

Each run: router, recorder, map server, scheduler, three robots; then either the world or
the emulator (the robots then get their states from their ROS link). Compared: collisions
(the world's log / the emulator's ground truth), tasks assigned and completed, that each
robot ends at its zone (ground truth), and the least distance between robots.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest

pytest.importorskip("rosbags")
pytest.importorskip("xxhash")

from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.summary import summarize
from fleet.messages import Clock, RobotStatus
from tests.faults.harness import FleetRig, wait_for

REPO = Path(__file__).resolve().parents[2]
CROSSING = REPO / "fleet" / "data" / "maps" / "crossing.yaml"
#: robot -> (start pose, zone): three arms of the crossing, each to a zone 2.5 m ahead.
LAYOUT = {1: ((1.6, 6.1, 0.0), (4.1, 6.1)), 2: ((6.1, 1.6, math.pi / 2), (6.1, 4.1)),
          3: ((10.6, 6.1, math.pi), (8.1, 6.1))}
BUDGET_S = 60.0


def _scenario(path: Path) -> Path:
    lines = ['name = "ros2_three"', "[map]", f'yaml = "{CROSSING}"']
    for rid, ((x, y, th), _) in LAYOUT.items():
        lines += ["[[robots]]", f"id = {rid}", f"pose = [{x}, {y}, {th}]"]
    lines.append("[zones]")
    lines += [f"Z{rid} = [{zx}, {zy}]" for rid, (_, (zx, zy)) in LAYOUT.items()]
    for rid in LAYOUT:
        lines += ["[[tasks]]", f"robot = {rid}", f'zones = ["Z{rid}"]']
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(root: Path, cache: Path, *, ros2: bool) -> dict[str, object]:
    root.mkdir(parents=True, exist_ok=True)
    scen = _scenario(root / "scenario.toml")
    log = root / "run.mcap"
    with FleetRig(root, scenario=str(scen), cache_dir=cache, max_wall_s=BUDGET_S + 90, log_level="warning",
                  name="ros2" if ros2 else "native") as rig:
        rig.router()
        rig.observe()
        tap = rig.tap("robot/*/status/*/*")
        rig.recorder(log)
        rig.wait_alive(["recorder"], 30)
        rig.map_server()
        rig.scheduler()
        for rid, ((x, y, th), _) in LAYOUT.items():
            extra = ["--ros2", f"/robot_{rid}", "--ros2-domain", "42", "--ros2-odom-origin", f"{x},{y},{th}"] \
                if ros2 else []
            rig.robot(rid, extra=extra)
        if ros2:
            # The emulator is ROS-shaped: it knows no fleet namespace, only the domain.
            rig.start("tb3", ["tb3-emulator", "--scenario", str(scen), "--ros2-domain", "42", "--config",
                              str(rig.config_path), "--log-level", "warning", *rig.connect_args()], with_common=False)
        rig.wait_alive(["map_server", "scheduler", *(f"robot/{r}" for r in LAYOUT)], 60)
        if not ros2:
            rig.world(realtime=True, wait_for=["map_server", "scheduler", *(f"robot/{r}" for r in LAYOUT)])

        def arrived() -> set[int]:
            return {st.robot_id for st in (RobotStatus.decode(s.payload) for s in tap.items())
                    if st.phase == "arrived" and st.task_id >= 0}

        t0 = time.monotonic()
        try:
            wait_for(lambda: arrived() == set(LAYOUT), BUDGET_S, what="every robot at its zone")
        except AssertionError:
            pass
        took = time.monotonic() - t0
        done = arrived()
        time.sleep(1.0)
        order = (["tb3"] if ros2 else ["world"]) + [f"robot{r}" for r in LAYOUT] + ["scheduler", "map_server",
                                                                                     "recorder"]
        codes = rig.stop(order)
        emu = json.loads(rig.proc("tb3").text().strip().splitlines()[-1]) if ros2 else None
    msgs = list(iter_messages(log))
    summary = summarize(msgs, read_metadata(log))
    final: dict[int, tuple[float, float]] = {}
    if emu is not None:
        final = {int(r): (p[0], p[1]) for r, p in emu["final"].items()}
    else:
        for m in msgs:
            if m.key.endswith("/world/clock"):
                for st in Clock.decode(m.payload).robot_states():
                    final[st.robot_id] = (st.x, st.y)
    collisions = emu["collisions"] if emu is not None else sum(summary["collisions"].values())  # type: ignore[union-attr]
    return {"arrived": done, "took_s": took, "final": final, "collisions": collisions, "summary": summary,
            "codes": codes}


@pytest.mark.process
@pytest.mark.slow
@pytest.mark.timeout(400)
def test_three_ros2_robots_through_the_emulator_match_the_native_run(tmp_path: Path) -> None:
    cache = tmp_path / "design_cache"
    native = _run(tmp_path / "native", cache, ros2=False)
    ros = _run(tmp_path / "ros2", cache, ros2=True)
    report = {k: {n: (r["arrived"], round(r["took_s"], 1), r["collisions"],  # type: ignore[arg-type]
                      r["summary"]["tasks"], r["summary"]["min_inter_robot_distance_m"])}  # type: ignore[index]
              for k, r in (("native", native), ("ros2", ros)) for n in [0]}
    print(report)
    for r in (native, ros):
        assert r["arrived"] == set(LAYOUT), report
        assert r["collisions"] == 0, report
        tasks = r["summary"]["tasks"]  # type: ignore[index]
        assert (tasks["assigned"], tasks["completed"]) == (3, 3), report
        for rid, (_, zone) in LAYOUT.items():
            x, y = r["final"][rid]  # type: ignore[index]
            assert math.hypot(x - zone[0], y - zone[1]) < 0.35, (rid, (x, y), zone)
        d = r["summary"]["min_inter_robot_distance_m"]  # type: ignore[index]
        assert d is not None and d > 2 * 0.21
