"""``fleet montecarlo --cluster ADDRESS``: the trials as tasks on a Dask distributed cluster.

Each trial is one task, and each task is a whole fleet (``fleet up``, about eight processes)
on the one worker that runs it; a worker therefore takes one trial at a time (start workers
with ``--nthreads 1``, one or two per machine: a fleet keeps about two cores busy). The
worker runs the trial in a folder of its own, computes the trial's row there (the same
:func:`fleet.launch.montecarlo.trial_row` as a local run) and sends back the row and the
trial's folder as a tar archive (its ``summary.json``, logs and ``run.mcap``), which this
side unpacks into ``OUT/trial_<seed>``: the experiment folder is the same as a local run's.

Why Dask and not Ray: a trial is a plain function call that runs a subprocess and returns
bytes; Dask's ``Client.submit``/``as_completed`` is all that needs, it installs from PyPI as
pure Python with no daemon of its own beyond ``dask scheduler``/``dask worker``, and its
``LocalCluster`` runs the same code in tests. Ray's actors, object store and placement
groups buy nothing here and bring a large native runtime.

What the workers need: this package installed (the same version), and the scenario's
files at the same path when the scenario is not a built-in. The configuration file given
with ``--config`` is sent with each task.
"""

from __future__ import annotations

import io
import os
import subprocess
import tarfile
import tempfile
import time
import uuid
from collections.abc import Mapping
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fleet.errors import ConfigError, FleetError
from fleet.files import read_text
from fleet.launch.montecarlo import MonteCarloOptions, Reporter, _analyse, _Running, _write_json, totals, trial_command


def run_trial(opts: MonteCarloOptions, seed: int, namespace: str, config_text: str | None) -> dict[str, Any]:
    """On a worker: run one trial in a fresh folder; return its row and the folder as a tar.

    Pure of the client: everything it needs comes in its arguments, so Dask can send it.
    """
    with tempfile.TemporaryDirectory(prefix=f"fleet_trial_{seed}_") as tmp:
        tdir = Path(tmp) / f"trial_{seed}"
        tdir.mkdir()
        local = opts
        if config_text is not None:
            (Path(tmp) / "config.toml").write_text(config_text)
            local = replace(opts, config=Path(tmp) / "config.toml")
        local = replace(local, out=Path(tmp))
        log_path = tdir / "fleet_up.log"
        t0 = time.monotonic()
        timed_out = False
        with open(log_path, "wb") as fh:
            proc = subprocess.Popen(trial_command(local, seed, namespace, tdir), stdin=subprocess.DEVNULL, stdout=fh,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    env=dict(os.environ, PYTHONUNBUFFERED="1"))
            try:
                proc.wait(local.timeout_s())
            except subprocess.TimeoutExpired:
                timed_out = True
                proc.kill()
                proc.wait()
        wall = time.monotonic() - t0
        running = _Running(seed, proc, tdir, log_path, namespace, t0, t0 + local.timeout_s(), timed_out)
        code = proc.returncode
        error = f"timed out after {local.timeout_s():.0f} s wall" if timed_out else None
        row = _analyse(running, code if code is not None and code >= 0 else None, wall, error)
        row["worker"] = os.uname().nodename
        archive = io.BytesIO()
        with tarfile.open(fileobj=archive, mode="w") as tar:
            tar.add(tdir, arcname=tdir.name)
        return {"row": row, "tar": archive.getvalue()}


def _unpack(tar_bytes: bytes, out: Path) -> None:
    with tarfile.open(fileobj=io.BytesIO(tar_bytes), mode="r") as tar:
        tar.extractall(out, filter="data")  # "data": no absolute paths, links out of OUT or devices


def run_montecarlo_on_cluster(opts: MonteCarloOptions, address: str, reporter: Reporter,
                              client_factory: Any = None) -> dict[str, Any]:
    """Run the trials on the Dask cluster at ``address`` (``tcp://HOST:8786``), gathering
    each into ``OUT/trial_<seed>``; returns (and writes) ``OUT/summary.json`` as
    :func:`fleet.launch.montecarlo.run_montecarlo` does. ``client_factory(address)``
    makes the Dask client (tests pass a LocalCluster's)."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise FleetError("--cluster needs Dask: pip install 'rgbrhc-fleet[cluster]'", field="--cluster") from None
    if not opts.seeds:
        raise ConfigError("no trials to run", field="--trials")
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    config_text = read_text(opts.config, "configuration") if opts.config is not None else None
    run_id = opts.run_id or uuid.uuid4().hex[:6]
    t_start = time.monotonic()
    experiment = {
        "scenario": opts.scenario, "robots": opts.robots, "duration_s": opts.duration_s, "cluster": address,
        "seeds": list(opts.seeds), "mode": "realtime" if opts.realtime else "lockstep", "sets": list(opts.sets),
        "config": str(opts.config) if opts.config is not None else None, "run_id": run_id,
        "trial_timeout_s": opts.timeout_s(), "started": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    rows: dict[int, dict[str, Any]] = {}
    state = {"interrupted": False}

    def write() -> dict[str, Any]:
        ordered = [rows[s] for s in opts.seeds if s in rows]
        data = {"experiment": {**experiment, "elapsed_wall_time_s": round(time.monotonic() - t_start, 3)},
                "totals": totals(ordered), "trials": ordered, "interrupted": state["interrupted"],
                "not_run_seeds": [s for s in opts.seeds if s not in rows]}
        _write_json(out / "summary.json", data)
        return data

    try:
        client = client_factory(address) if client_factory is not None else Client(address, timeout=30)
    except OSError as exc:
        raise FleetError(f"no Dask scheduler answered at {address}: {exc}", field="--cluster") from None
    write()
    try:
        futures = {}
        for seed in opts.seeds:
            # pure=False: the same seed twice is two runs; the key names the trial in Dask's dashboard
            future = client.submit(run_trial, replace(opts, out=Path(".")), seed, f"mc_{run_id}_{seed}", config_text,
                                   key=f"fleet-trial-{run_id}-{seed}", pure=False)
            futures[future] = seed
            reporter.started(seed)
        for future in as_completed(list(futures)):
            seed = futures[future]
            try:
                result: Mapping[str, Any] = future.result()
            except Exception as exc:  # the task itself failed on its worker
                rows[seed] = {"seed": seed, "dir": f"trial_{seed}", "error": f"the worker failed: {exc}",
                              "exit_code": None}
            else:
                _unpack(result["tar"], out)
                rows[seed] = dict(result["row"])
            future.release()
            write()
            reporter.finished(rows[seed], len(rows), len(opts.seeds))
    except KeyboardInterrupt:
        state["interrupted"] = True
        reporter.message("interrupted: cancelling the trials still on the cluster")
        client.cancel(list(futures))
        write()
        raise
    finally:
        client.close()
        reporter.close()
    return write()
