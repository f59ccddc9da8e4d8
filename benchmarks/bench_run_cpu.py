"""CPU of every process of one whole ``fleet up`` run: this tree beside a baseline revision.

Run: ``/work/venv/bin/python benchmarks/bench_run_cpu.py [--baseline REV] [--scenario paper]
[--duration 300] [--robots N] [--pairs] [--abba N]``

Each tree runs ``python -m fleet.cli up --scenario S --duration D`` (lockstep) with
``PYTHONPATH`` at that tree (the baseline's packages extracted with ``git archive`` into a
folder beside the repository, so that ``../shared`` resolves), one run after the other. While a run goes, the CPU seconds (user + system) of every
descendant of its ``fleet up`` are read from ``/proc`` every 0.2 s; a process is named by
its ``fleet.cli`` role or, when forked by the fork server, by its ``comm``. Printed: CPU
per process and in all, wall time, and the messages per key of the recorded log (the
scheduler's ticks, the reports). ``--pairs`` also times two runs side by side (seeds 0 and
1, as ``fleet montecarlo --jobs 2`` runs them): wall and CPU of the pair.

The last samples of a process are taken just before it exits, so each figure is a few
tens of ms short; both trees are measured the same way.

The first run of each tree pays its compile (the baseline's cache is new) and always runs
the baseline first, while this machine's speed drifts by more than small changes. ``--abba N``
therefore adds N pairs in alternating order (baseline, tree; tree, baseline; ...) after a
discarded warm-up run of each tree, and prints per pair the whole run's CPU and the
summary's real-time factor, the ratios tree / baseline and their geometric means.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("fleet", "map_server", "robot_agent", "simworld")
TICK = os.sysconf("SC_CLK_TCK")
#: CLI roles under the names fleet up gives its processes (fleet.json, the fork server's comm).
ROLE_NAMES = {"map-server": "map_server", "record": "recorder"}


def _procs() -> dict[int, tuple[int, float, str]]:
    """Every process: pid -> (parent pid, CPU s, name)."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            words = Path(f"/proc/{d}/cmdline").read_bytes().decode(errors="replace").split("\0")
            comm = Path(f"/proc/{d}/comm").read_text().strip()
        except OSError:
            continue
        if not words[0]:
            name = ""  # exiting: its name was taken while it ran
        elif "fleet.launch.forkserver" in words:
            # Before "fleet.cli": the fork server's command line lists the modules it preloads,
            # fleet.cli among them; its children keep that command line and have their role as comm.
            name = "forkserver" if comm.startswith("python") else comm
        elif "fleet.cli" in words:
            name = ROLE_NAMES.get(words[words.index("fleet.cli") + 1], words[words.index("fleet.cli") + 1])
            if name == "robot" and "--id" in words:
                name += words[words.index("--id") + 1]
        else:
            name = comm
        out[int(d)] = (int(stat[1]), (int(stat[11]) + int(stat[12])) / TICK, name)
    return out


def _watch(procs: list[subprocess.Popen[bytes]]) -> dict[str, float]:
    """CPU s per process name over the lives of ``procs`` and their descendants."""
    best: dict[int, tuple[float, str]] = {}
    roots = {p.pid for p in procs}
    while any(p.poll() is None for p in procs):
        table = _procs()
        family = set(roots)
        grew = True
        while grew:
            grew = False
            for pid, (ppid, _, _) in table.items():
                if ppid in family and pid not in family:
                    family.add(pid)
                    grew = True
        for pid in family & table.keys():
            name = best[pid][1] if pid in best and best[pid][1] else table[pid][2]
            best[pid] = (table[pid][1], name)
        time.sleep(0.2)
    per: dict[str, float] = collections.defaultdict(float)
    for cpu, name in best.values():
        per[name] += cpu
    return dict(per)


def _up(tree: Path, out: Path, scenario: str, duration_s: float, seed: int,
        robots: int | None = None) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    more = ["--robots", str(robots)] if robots else []
    return subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--scenario", scenario, "--duration",
                             str(duration_s), "--seed", str(seed), "--out", str(out), "--no-progress", *more],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tempfile.gettempdir())


def _key_counts(tree: Path, mcap: Path) -> dict[str, int]:
    """Messages per key pattern (robot ids as N) in the run's log, read with that tree's code."""
    # Revisions before the layout move (fleet/logs/ a package) had the reader in fleet/logs.py.
    code = ("import collections, json, sys\ntry:\n    from fleet.logs.reader import iter_messages\n"
            "except ImportError:\n    from fleet.logs import iter_messages\nc = collections.Counter()\n"
            "for m in iter_messages(sys.argv[1]):\n    p = m.key.split('/')[1:]\n"
            "    c['/'.join('N' if s.lstrip('-').isdigit() else s for s in p)] += 1\nprint(json.dumps(c))\n")
    res = subprocess.run([sys.executable, "-c", code, str(mcap)], capture_output=True, text=True, check=True,
                         env=dict(os.environ, PYTHONPATH=str(tree)), cwd=tempfile.gettempdir())
    return dict(json.loads(res.stdout))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default="HEAD~1", help="git revision to compare with (default HEAD~1)")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--duration", type=float, default=300.0, help="simulated s per run")
    ap.add_argument("--robots", type=int, default=None, help="fleet up --robots N")
    ap.add_argument("--pairs", action="store_true", help="also two runs side by side per tree")
    ap.add_argument("--abba", type=int, default=0, metavar="N", help="also N pairs in alternating order")
    args = ap.parse_args()
    # The baseline tree goes beside the repository: scenarios find ../shared (the paper's
    # map) relative to the tree.
    with tempfile.TemporaryDirectory() as tmp_s, \
            tempfile.TemporaryDirectory(dir=REPO.parent, prefix=".bench_run_cpu_") as base_s:
        tmp, base = Path(tmp_s), Path(base_s)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", args.baseline, *PACKAGES], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        trees = {f"baseline {args.baseline}": base, "this tree": REPO}
        results = {}
        for label, tree in trees.items():
            out = tmp / label.replace(" ", "_")
            t0 = time.monotonic()
            cpu = _watch([_up(tree, out, args.scenario, args.duration, 0, args.robots)])
            wall = time.monotonic() - t0
            results[label] = (cpu, wall, _key_counts(tree, out / "run.mcap"))
        print(f"bench_run_cpu: {args.scenario}, {args.duration:.0f} s lockstep, {os.cpu_count()} cores, "
              f"load {os.getloadavg()[0]:.1f}")
        names = sorted({n for cpu, _, _ in results.values() for n in cpu}, key=lambda n: (not n.startswith("robot"), n))
        labels = list(results)
        print(f"  {'process':14s}" + "".join(f" {lab:>22s}" for lab in labels))
        for n in names:
            print(f"  {n:14s}" + "".join(f" {results[lab][0].get(n, 0.0):20.2f} s" for lab in labels))
        print(f"  {'all':14s}" + "".join(f" {sum(results[lab][0].values()):20.2f} s" for lab in labels))
        print(f"  {'wall':14s}" + "".join(f" {results[lab][1]:20.1f} s" for lab in labels))
        keys = sorted({k for _, _, c in results.values() for k in c}, key=lambda k: -results[labels[-1]][2].get(k, 0))
        print("  messages per key in the log:")
        for k in keys:
            print(f"    {k:22s}" + "".join(f" {results[lab][2].get(k, 0):20d}" for lab in labels))
        if args.abba:
            _abba(trees, tmp, args)
        if args.pairs:
            for label, tree in trees.items():
                out = tmp / (label.replace(" ", "_") + "_pair")
                t0 = time.monotonic()
                cpu = _watch([_up(tree, out / f"s{s}", args.scenario, args.duration, s) for s in (0, 1)])
                print(f"  two runs side by side, {label}: wall {time.monotonic() - t0:.1f} s, "
                      f"CPU {sum(cpu.values()):.1f} s")


def _abba(trees: dict[str, Path], tmp: Path, args: argparse.Namespace) -> None:
    """``args.abba`` pairs of runs in alternating order: CPU, real-time factor, ratios."""
    (base_label, base), (_, tree) = trees.items()

    def one(which: Path, out: Path) -> tuple[float, float]:
        cpu = sum(_watch([_up(which, out, args.scenario, args.duration, 0, args.robots)]).values())
        return cpu, float(json.loads((out / "summary.json").read_text())["rtf"])

    for which in (base, tree):  # warm-up: the compile caches, discarded
        one(which, tmp / f"warm_{which.name}")
    print(f"  ABBA pairs ({base_label} = b, this tree = t; CPU of the whole run, summary rtf):")
    ratios: list[tuple[float, float]] = []
    for i in range(args.abba):
        order = ("b", "t") if i % 2 == 0 else ("t", "b")
        got = {w: (os.getloadavg()[0], one(base if w == "b" else tree, tmp / f"abba{i}_{w}")) for w in order}
        (lb, (cb, rb)), (lt, (ct, rt)) = got["b"], got["t"]
        ratios.append((ct / cb, rt / rb))
        print(f"    pair {i + 1} ({'-'.join(order)}): b {cb:6.1f} s x{rb:5.2f} (load {lb:.1f}) | "
              f"t {ct:6.1f} s x{rt:5.2f} (load {lt:.1f}) | CPU t/b {ct / cb:.3f}, rtf t/b {rt / rb:.3f}")
    geo = [math.exp(sum(math.log(r[k]) for r in ratios) / len(ratios)) for k in (0, 1)]
    print(f"    geometric mean over {len(ratios)} pairs: CPU t/b {geo[0]:.3f}, rtf t/b {geo[1]:.3f}")


if __name__ == "__main__":
    main()
