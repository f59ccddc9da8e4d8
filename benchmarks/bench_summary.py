"""CPU of the post-run analysis of one log, this tree against a baseline commit, in one run.

After each trial ``fleet up`` computes the run summary from the MCAP log and ``fleet
montecarlo`` the goal distances; both are CPU that the Monte Carlo pays per trial. This
times both (``time.process_time``, best of ``--repeat``) with the code of this tree and with
the code of ``--baseline`` (a git revision, extracted with ``git archive`` to a temporary
folder), each in its own interpreter, alternating, and checks that the outputs are equal.

    PYTHONPATH=. python benchmarks/bench_summary.py /tmp/summary_run/run.mcap --baseline HEAD~3

Make a log with ``fleet up --scenario paper --duration 300 --out /tmp/summary_run``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
# Statuses under their tiles (robot/N/status/TX/TY), and as a baseline before tiles recorded them;
# the states in the clock, and as messages of their own before they moved there.
GOAL_TOPICS = ["*/world/clock", "*/world/robot/*/state", "*/robot/*/status", "*/robot/*/status/*/*"]


def _child(mcap: str, map_yaml: str) -> None:
    """Time the analysis with whatever ``fleet`` is on the path; print JSON."""
    from fleet.logs.reader import iter_messages, read_metadata
    from fleet.mapio import read_ros_map
    from fleet.launch.montecarlo import goal_distances
    from fleet.logs.summary import summarize

    occ = read_ros_map(map_yaml)
    t0 = time.process_time()
    summary = summarize(iter_messages(mcap), read_metadata(mcap), occupancy=occ)  # as fleet up does
    t1 = time.process_time()
    goals = goal_distances(iter_messages(mcap, topics=GOAL_TOPICS))  # as fleet montecarlo does
    t2 = time.process_time()
    print(json.dumps({"summary": summary, "goals": [goals.final, goals.arrival, goals.error],
                      "summary_s": t1 - t0, "goals_s": t2 - t1}))


def _run(tree: Path, mcap: str, map_yaml: str) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, __file__, "--child", mcap, "--map", map_yaml], env=env, check=True,
                         capture_output=True, text=True, cwd=tempfile.gettempdir())
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mcap")
    ap.add_argument("--baseline", default="HEAD", help="git revision to compare with")
    ap.add_argument("--scenario", default="paper", help="the scenario whose map the run used")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--map", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.mcap, args.map)
        return
    from fleet.launch.options import scenario_path
    from fleet.scenario import load_scenario

    map_yaml = str(load_scenario(scenario_path(args.scenario), None).map_yaml)
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "-C", str(REPO), "archive", args.baseline, "fleet"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        runs: dict[str, list[dict[str, Any]]] = {"baseline": [], "this tree": []}
        for _ in range(args.repeat):
            runs["baseline"].append(_run(Path(tmp), args.mcap, map_yaml))
            runs["this tree"].append(_run(REPO, args.mcap, map_yaml))
    old, new = runs["baseline"][0], runs["this tree"][0]
    same = old["summary"] == new["summary"] and old["goals"] == new["goals"]
    print(f"{args.mcap}: outputs {'identical' if same else 'DIFFER'}")
    best = {name: {k: min(r[k] for r in rs) for k in ("summary_s", "goals_s")} for name, rs in runs.items()}
    for k in ("summary_s", "goals_s"):
        print(f"  {k[:-2]:8s} baseline {best['baseline'][k]:6.3f} s   this tree {best['this tree'][k]:6.3f} s   "
              f"x{best['baseline'][k] / best['this tree'][k]:.2f}")
    b = sum(best["baseline"].values())
    t = sum(best["this tree"].values())
    print(f"  total    baseline {b:6.3f} s   this tree {t:6.3f} s   x{b / t:.2f}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
