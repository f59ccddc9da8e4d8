"""Benchmark of the RGB-RHC: one online step (goal <= 50 us) and the offline design.

Run: ``/work/venv/bin/python benchmarks/bench_controller.py [--n 20000] [--write docs/benchmarks.md]``

Compared per step, on the same random states (virtual point within 1.5 r_jn of a way-point):

* ``closed_form``: the default Controller (projection onto U(theta));
* ``osqp``: the Controller with its OSQP problem set up once and warm-started;
* baseline ``osqp-fresh``: a new OSQP problem set up for every step (what a naive port does);
* baseline ``slsqp``: scipy.optimize.minimize with SLSQP on the same QP.

The design is timed from a cold cache (the SDPs) and from a warm in-memory cache.
``--write`` replaces (or appends) the ``## Controller`` section of a markdown file.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.optimize as so
import scipy.sparse as sp

from fleet.config import FleetConfig
from robot_agent import design as dz
from robot_agent.controller import Controller


def _cases(des: dz.Design, n: int, rng: np.random.Generator) -> list[tuple]:
    out = []
    for _ in range(n):
        wp = rng.integers(-3, 4, 2) * des.resolution_m
        wc = wp + rng.integers(-1, 2, 2) * des.resolution_m
        th = rng.uniform(-np.pi, np.pi)
        r = 1.5 * des.max_radius * math.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        z = wc + r * np.array([math.cos(a), math.sin(a)])
        p = z - des.b * np.array([math.cos(th), math.sin(th)])
        out.append((float(p[0]), float(p[1]), float(th), wp, wc))
    return out


def _time_each(fn, cases) -> list[float]:
    """Per-call wall times in microseconds."""
    ts = []
    pc = time.perf_counter_ns
    for c in cases:
        t0 = pc()
        fn(*c)
        ts.append((pc() - t0) / 1000.0)
    return ts


def _osqp_fresh(des: dz.Design):
    import osqp

    def step(x, y, th, wp, wc):
        z = dz.virtual_point(x, y, th, des.b)
        t = (wc - z) / des.T_s
        h = dz.input_matrix_q(th, des.b, des.v_max, des.w_max)
        prob = osqp.OSQP()
        prob.setup(sp.csc_matrix(2.0 * np.eye(2)), -2.0 * t, sp.csc_matrix(h), np.full(4, -np.inf), np.ones(4),
                   verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=False)
        q = prob.solve(raise_error=False).x
        return dz.jacobian_inv(th, des.b) @ q

    return step


def _slsqp(des: dz.Design):
    def step(x, y, th, wp, wc):
        z = dz.virtual_point(x, y, th, des.b)
        t = (wc - z) / des.T_s
        h = dz.input_matrix_q(th, des.b, des.v_max, des.w_max)
        res = so.minimize(lambda q: float((q - t) @ (q - t)), np.zeros(2), jac=lambda q: 2 * (q - t),
                          constraints=[{"type": "ineq", "fun": lambda q: 1.0 - h @ q, "jac": lambda q: -h}],
                          method="SLSQP", options={"ftol": 1e-12})
        return dz.jacobian_inv(th, des.b) @ res.x

    return step


def run(n: int, seed: int = 0) -> dict:
    cfg = FleetConfig()
    t0 = time.perf_counter()
    cache = dz.MemoryDesignCache()
    des = dz.design_controller(cfg, cache)
    cold = time.perf_counter() - t0
    warm_ts = []
    for _ in range(20):
        t0 = time.perf_counter()
        dz.design_controller(cfg, cache)
        warm_ts.append(time.perf_counter() - t0)
    rng = np.random.default_rng(seed)
    cases = _cases(des, n, rng)
    few = cases[: max(n // 20, 200)]
    cf = Controller(des, cfg, "closed_form")
    qp = Controller(des, cfg, "osqp")
    # Warm up (imports, caches), then time.
    _time_each(cf.step, cases[:200])
    _time_each(qp.step, cases[:200])
    rows = {
        "closed_form (default)": _time_each(cf.step, cases),
        "osqp, set up once, warm-started": _time_each(qp.step, cases),
        "baseline: osqp set up per step": _time_each(_osqp_fresh(des), few),
        "baseline: scipy SLSQP per step": _time_each(_slsqp(des), few),
    }
    # Agreement of the two controller solvers on the same states.
    diff = 0.0
    cf2, qp2 = Controller(des, cfg, "closed_form"), Controller(des, cfg, "osqp")
    for c in cases[:2000]:
        a, b = cf2.step(*c), qp2.step(*c)
        diff = max(diff, abs(a.v - b.v), des.b * abs(a.w - b.w))
    return {"design_cold_s": cold, "design_warm_s": statistics.median(warm_ts), "rows": rows, "n": n,
            "agree": diff, "clipped_osqp": qp.stats.clipped, "steps_osqp": qp.stats.steps}


def markdown(res: dict) -> str:
    rows = res["rows"]
    base = statistics.median(rows["closed_form (default)"])
    lines = [
        "## Controller",
        "",
        f"`benchmarks/bench_controller.py --n {res['n']}` on {platform.machine()} / Python "
        f"{platform.python_version()} (2 shared cores; medians of per-call wall times).",
        "",
        "| one controller step | median (us) | p90 (us) | ratio to default |",
        "|---|---:|---:|---:|",
    ]
    for name, ts in rows.items():
        med = statistics.median(ts)
        p90 = float(np.percentile(ts, 90))
        lines.append(f"| {name} | {med:.1f} | {p90:.1f} | {med / base:.1f}x |")
    med_cf = statistics.median(rows["closed_form (default)"])
    med_qp = statistics.median(rows["osqp, set up once, warm-started"])

    def verdict(m: float) -> str:
        return f"meets it ({m:.1f} us)" if m <= 50.0 else f"misses it ({m:.1f} us)"

    lines += [
        "",
        f"Goal <= 50 us per step: the default closed form {verdict(med_cf)}; the warm-started "
        f"OSQP path {verdict(med_qp)}. The two agree to {res['agree']:.1e} (m/s, w scaled by b) on 2000 states; "
        f"OSQP's result sat within 1e-9 of a bound of U and was clipped on {res['clipped_osqp']} of "
        f"{res['steps_osqp']} steps.",
        "",
        "| offline design | time |",
        "|---|---:|",
        f"| cold cache (4 directions, (35) + robust (35f) with a line search on lambda) | {res['design_cold_s'] * 1000:.0f} ms |",
        f"| warm in-memory cache (hash, JSON decode) | {res['design_warm_s'] * 1e6:.0f} us |",
        "",
    ]
    return "\n".join(lines)


def write_section(path: Path, section: str) -> None:
    """Replace the ``## Controller`` section of ``path`` (up to the next ``## ``), or append it."""
    text = path.read_text() if path.exists() else "# Benchmarks\n\n"
    lines = text.splitlines(keepends=True)
    start = next((i for i, l in enumerate(lines) if l.strip() == "## Controller"), None)
    if start is None:
        if not text.endswith("\n\n"):
            text = text.rstrip("\n") + "\n\n"
        path.write_text(text + section)
        return
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    path.write_text("".join(lines[:start]) + section + ("\n" if end < len(lines) else "") + "".join(lines[end:]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="states timed per solver")
    ap.add_argument("--write", type=Path, default=None, help="markdown file whose ## Controller section to write")
    args = ap.parse_args(argv)
    res = run(args.n)
    md = markdown(res)
    print(md)
    if args.write is not None:
        write_section(args.write, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
