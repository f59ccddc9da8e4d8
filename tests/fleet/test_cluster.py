"""``fleet montecarlo --cluster``: trials as tasks on a Dask cluster (issue 17 item 5).

A LocalCluster of two single-thread worker processes stands for the machines; the command
line runs against its scheduler's address, as a user would against ``dask scheduler``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fleet.launch.montecarlo import MonteCarloOptions, PlainReporter, run_montecarlo

pytestmark = [pytest.mark.process, pytest.mark.timeout(420)]

SEEDS = (3, 11)
COMPARED = ("sim_time_s", "collisions", "collisions_robot_caused", "min_inter_robot_distance_m",
            "min_obstacle_clearance_m", "tasks_assigned", "tasks_completed", "cmd_bound_violations", "error")


def test_trials_on_a_dask_cluster_equal_the_same_trials_run_here(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed", reason="Dask distributed comes with the [cluster] extra")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        out = tmp_path / "on_cluster"
        res = subprocess.run([sys.executable, "-m", "fleet.cli", "montecarlo", "--scenario", "default", "--seeds",
                              ",".join(map(str, SEEDS)), "--duration", "6", "--out", str(out), "--cluster",
                              cluster.scheduler_address, "--no-progress"], capture_output=True, text=True,
                             timeout=360, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        assert res.returncode == 0, res.stderr[-3000:]
    remote = json.loads((out / "summary.json").read_text())
    assert [t["seed"] for t in remote["trials"]] == list(SEEDS)
    for t in remote["trials"]:
        folder = out / t["dir"]
        assert (folder / "summary.json").is_file() and (folder / "run.mcap").is_file()  # gathered as a local run's
        assert t["worker"]
    local = run_montecarlo(MonteCarloOptions(out=tmp_path / "here", seeds=SEEDS, scenario="default", duration_s=6.0,
                                             jobs=2), PlainReporter(sys.stderr))
    # Lockstep: the same seed gives the same run wherever it runs.
    for a, b in zip(remote["trials"], local["trials"]):
        assert {k: a.get(k) for k in COMPARED} == {k: b.get(k) for k in COMPARED}
    assert remote["totals"]["trials_failed"] == 0


def test_no_scheduler_at_the_address_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "montecarlo", "--scenario", "default", "--trials", "1",
                          "--duration", "1", "--out", str(tmp_path / "x"), "--cluster", "tcp://127.0.0.1:9",
                          "--no-progress"], capture_output=True, text=True, timeout=120)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and "--cluster" in lines[-1] and "Traceback" not in res.stderr, res.stderr[-2000:]
