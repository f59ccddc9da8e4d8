"""Compile time of the fleet's numba kernels: a machine's first run beside a run from the cache.

Run: ``/work/venv/bin/python benchmarks/bench_compile.py``

For each module of :data:`fleet.launch.kernels.KERNELS`, in the fork server's order, a fresh
Python process imports the fleet's modules, then times the module's ``warm_up()`` in CPU
(``process_time``) and wall. First with numba's cache in a new empty folder
(``NUMBA_CACHE_DIR``): every kernel compiles, as on a fresh clone. Then again with that
folder, now filled: the kernels load (the baseline, in the same run). Printed per module and
in all, with the load average.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fleet.launch.kernels import kernel_modules  # noqa: E402

CHILD = """
import importlib, json, sys, time
import numba, numpy, scipy  # imported before the timing, as the fork server has them
import fleet.grid, robot_agent.planner, simworld.raycast
out = {}
for name in sys.argv[1:]:
    c, w = time.process_time(), time.perf_counter()
    importlib.import_module(name).warm_up()
    out[name] = (time.process_time() - c, time.perf_counter() - w)
print(json.dumps(out))
"""


def timings(cache_dir: str) -> dict[str, tuple[float, float]]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", CHILD, *kernel_modules()], env=env, capture_output=True, text=True,
                          check=True, cwd=tempfile.gettempdir())
    return {k: (v[0], v[1]) for k, v in json.loads(done.stdout.strip().splitlines()[-1]).items()}


def main() -> None:
    print(f"bench_compile: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as cache:
        cold = timings(cache)
        warm = timings(cache)
    print(f"  {'module':20s} {'compile CPU':>12s} {'wall':>7s} | {'from cache CPU':>14s} {'wall':>7s}")
    for name in kernel_modules():
        (cc, cw), (wc, ww) = cold[name], warm[name]
        print(f"  {name:20s} {cc:10.2f} s {cw:5.2f} s | {wc:12.2f} s {ww:5.2f} s")
    total = [sum(t[i] for t in d.values()) for d in (cold, warm) for i in (0, 1)]
    print(f"  {'all':20s} {total[0]:10.2f} s {total[1]:5.2f} s | {total[2]:12.2f} s {total[3]:5.2f} s")


if __name__ == "__main__":
    main()
