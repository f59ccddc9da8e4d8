"""Issue 6, item 10: bad files through the CLI.

Each case runs the real ``fleet`` command in a subprocess and must end with exit code 2 and
exactly ONE line on stderr naming the file, the field and the reason: never a traceback,
never a process started (``fleet up`` checks before it starts anything).
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import pytest

from tests.faults.harness import load_factor

pytestmark = [pytest.mark.timeout(600)]  # a guard against a hang; each case has its own bound


MAPS = Path(str(resources.files("fleet") / "data" / "maps"))
DEFAULT_SCENARIO = Path(str(resources.files("fleet") / "data" / "scenarios" / "default.toml"))
#: A cell of the packaged factory map that is a wall, and a free one within the inflation
#: radius of a wall (not a vertex of G_0); checked against the map in the test.
WALL_XY = (0.025, -3.525)
NEAR_WALL_XY = (0.025, -3.175)
YAML_TAIL = "resolution: 0.05\norigin: [-16.25, -16.25, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


@dataclass(frozen=True)
class Case:
    name: str
    argv: list[str]
    file: str | tuple[str, ...]  # each must appear in the one stderr line (a tuple: any one of them)
    field: str
    reason: str


def scenario(tmp: Path, name: str, *, map_yaml: Path | None = None, edit: tuple[str, str] | None = None,
             first_only: bool = True) -> Path:
    text = DEFAULT_SCENARIO.read_text().replace("../maps/factory.yaml", str(map_yaml or MAPS / "factory.yaml"))
    if edit is not None:
        assert edit[0] in text, edit
        text = text.replace(edit[0], edit[1], 1 if first_only else -1)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def truncated_mcap(tmp: Path) -> Path:
    """A real fleet log (the made-up run of tests/fleet), cut in the middle of a chunk."""
    from tests.fleet.synthetic_log import build_run

    run = build_run(tmp / "synthetic", ticks=60, chunk_size=4096)
    data = run.mcap.read_bytes()
    cut = run.dir / "cut.mcap"  # beside the run's map, which the report looks for
    cut.write_bytes(data[: len(data) // 2 + 7])
    return cut


def run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *argv], capture_output=True, text=True, timeout=120,
                          cwd=str(cwd), stdin=subprocess.DEVNULL)


def test_wall_and_near_wall_points_are_what_the_cases_say() -> None:
    """The oracle for the pose and zone cases: the map says so, independently of the CLI."""
    from fleet.config import FleetConfig
    from fleet.grid import GridGraph
    from fleet.mapio import OCCUPIED, read_ros_map

    m = read_ros_map(MAPS / "factory.yaml")
    g = GridGraph.from_occupancy(m, FleetConfig().grid.inflation_radius_m, True)

    def rc(x: float, y: float) -> tuple[int, int]:
        return int((y - m.origin_xy_m[1]) // m.resolution_m), int((x - m.origin_xy_m[0]) // m.resolution_m)

    assert m.data[rc(*WALL_XY)] == OCCUPIED
    assert m.data[rc(*NEAR_WALL_XY)] != OCCUPIED and not g.vertices[rc(*NEAR_WALL_XY)]


def test_bad_files_get_one_line_and_exit_code_2(tmp_path: Path, make_rig) -> None:  # type: ignore[no-untyped-def]
    t = tmp_path
    (t / "junk.pgm").write_bytes((MAPS / "factory.pgm").read_bytes()[:300])
    (t / "missing.yaml").write_text("image: missing.pgm\n" + YAML_TAIL)
    (t / "junk.yaml").write_text("image: junk.pgm\n" + YAML_TAIL)
    (t / "badres.yaml").write_text("image: " + str(MAPS / "factory.pgm") + "\n" + YAML_TAIL.replace("0.05", "-1"))
    (t / "unknown.toml").write_text("[grid]\ninflation_radius = 0.4\n")
    out = ["--duration", "1", "--no-progress"]
    wall = f"pose = [{WALL_XY[0]}, {WALL_XY[1]}, 0.0]"
    cut = truncated_mcap(t)
    rig = make_rig("badfiles")
    rig.router()  # replay needs somewhere to connect to before it reads past the damage
    cases = [
        Case("missing pgm", ["up", "--scenario", str(scenario(t, "s_missing", map_yaml=t / "missing.yaml")),
                             "--out", str(t / "o1"), *out], "missing.yaml", "image", "no such file"),
        Case("malformed pgm", ["up", "--scenario", str(scenario(t, "s_junk", map_yaml=t / "junk.yaml")),
                               "--out", str(t / "o2"), *out], "junk.pgm", "data", "truncated"),
        Case("bad map yaml", ["map-server", "--scenario", str(scenario(t, "s_badres", map_yaml=t / "badres.yaml")),
                              "--connect", rig.endpoint], "badres.yaml", "resolution", ""),
        Case("unknown scenario key", ["up", "--scenario", str(scenario(t, "s_key", edit=('name = "default"',
                                      'name = "default"\ncolour = "red"'))), "--out", str(t / "o3"), *out],
             "s_key.toml", "colour", "unknown key"),
        Case("unknown scenario key (world)", ["world", "--scenario", str(scenario(t, "s_key2", edit=(
            "pose = [0.0, 0.0, 0.0]", "pos = [0.0, 0.0, 0.0]"))), "--connect", rig.endpoint],
             "s_key2.toml", "robots[0].pos", "did you mean 'pose'"),
        Case("pose outside the map", ["up", "--scenario", str(scenario(t, "s_out", edit=(
            "pose = [0.0, 0.0, 0.0]", "pose = [40.0, 0.0, 0.0]"))), "--out", str(t / "o4"), *out],
             "s_out.toml", "robots[0].pose", "outside the map"),
        Case("pose inside a wall", ["up", "--scenario", str(scenario(t, "s_wall", edit=(
            "pose = [0.0, 0.0, 0.0]", wall))), "--out", str(t / "o5"), *out],
             "s_wall.toml", "robots[0].pose", "inside a wall"),
        Case("zone off the graph", ["up", "--scenario", str(scenario(t, "s_zone", edit=(
            "D = [9.0, 11.0]", f"D = [{NEAR_WALL_XY[0]}, {NEAR_WALL_XY[1]}]"))), "--out", str(t / "o6"), *out],
             "s_zone.toml", "zones.D", "not on the graph"),
        Case("zone outside the map", ["scheduler", "--scenario", str(scenario(t, "s_zone2", edit=(
            "D = [9.0, 11.0]", "D = [30.0, 30.0]"))), "--connect", rig.endpoint],
             "s_zone2.toml", "zones.D", "outside the map"),
        Case("safety inequality (up)", ["up", "--set", "grid.inflation_radius_m=0.25", "--out", str(t / "o7"), *out],
             # No file holds a --set value; "--set" is the better name, the defaults the value replaced also do.
             ("--set", "<defaults>"), "grid.inflation_radius_m", "must be at least"),
        Case("safety inequality (design)", ["design", "--config", str(_config(t, "grid", "inflation_radius_m = 0.25"))],
             "cfg_grid.toml", "grid.inflation_radius_m", "must be at least"),
        Case("unknown config key", ["up", "--config", str(t / "unknown.toml"), "--out", str(t / "o8"), *out],
             "unknown.toml", "grid.inflation_radius", "did you mean 'inflation_radius_m'"),
        Case("truncated mcap (replay)", ["replay", str(cut), "--speed", "0", "--connect", rig.endpoint,
                                         "--namespace", rig.namespace, "--settle", "0"], "cut.mcap", "", "truncated"),
    ]
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda c: run(c.argv, t), cases))
    failures = []
    for c, r in zip(cases, results):
        lines = r.stderr.strip().splitlines()
        problems = []
        if r.returncode != 2:
            problems.append(f"exit code {r.returncode}")
        if len(lines) != 1:
            problems.append(f"{len(lines)} stderr lines")
        if "Traceback" in r.stderr:
            problems.append("a traceback")
        line = lines[-1] if lines else ""
        for what, text in (("file", c.file), ("field", c.field), ("reason", c.reason)):
            if not any(t in line for t in ((text,) if isinstance(text, str) else text)):
                problems.append(f"no {what} {text!r}")
        if problems:
            failures.append(f"{c.name}: {', '.join(problems)}\n  stderr: {r.stderr.strip()[:600]}")
    assert not failures, "\n".join(failures)
    # Nothing was started for a refused ``fleet up``: no run folder with logs.
    for i in range(1, 9):
        assert not (t / f"o{i}" / "logs").exists(), i


def test_truncated_mcap_report_gets_one_line(tmp_path: Path) -> None:
    cut = truncated_mcap(tmp_path)
    r = run(["report", str(cut), "--out", str(tmp_path / "rep")], tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert "cut.mcap" in lines[-1] and "truncated" in lines[-1]
    assert len(lines) == 1, r.stderr


def _config(tmp: Path, section: str, line: str) -> Path:
    path = tmp / f"cfg_{section}.toml"
    path.write_text(f"[{section}]\n{line}\n")
    return path


DURATIONS = ("nan", "-5.0", "0.0", "inf")  # as the error echoes them back


def test_inputs_are_bounded_before_they_are_read(tmp_path: Path) -> None:
    """Issue 12 item 5: a FIFO, a binary file, absurd sizes and ids each end in one line and
    exit 2 at once (before: a hang, a UnicodeDecodeError traceback, a 22.7 PiB allocation, a
    misleading error after 9 processes had started, or a world that crawls)."""
    import os
    import time

    t = tmp_path
    fifo = t / "fifo"
    os.mkfifo(fifo)
    (t / "binary.toml").write_bytes(bytes(range(256)) * 4)
    big = t / "big.toml"
    with open(big, "wb") as fh:
        fh.truncate(5 * 1024 * 1024)  # sparse: 5 MB of zeros over the 4 MB limit
    out = ["--duration", "1", "--no-progress"]
    cases = [
        Case("FIFO as the configuration", ["up", "--config", str(fifo), "--out", str(t / "o1"), *out],
             "fifo", "", "not a regular file: it is a FIFO"),
        Case("FIFO as the scenario", ["up", "--scenario", str(fifo), "--out", str(t / "o2"), *out],
             "fifo", "", "a FIFO"),
        Case("FIFO as the log", ["report", str(fifo), "--out", str(t / "rep")], "fifo", "", "a FIFO"),
        Case("FIFO as the log (info)", ["info", str(fifo)], "fifo", "", "a FIFO"),
        Case("binary configuration", ["design", "--config", str(t / "binary.toml")], "binary.toml", "",
             "not a UTF-8 text configuration"),
        Case("huge configuration", ["up", "--config", str(big), "--out", str(t / "o3"), *out], "big.toml", "",
             "the limit is 4194304"),
        Case("inflation 1e6 m", ["up", "--set", "grid.inflation_radius_m=1e6", "--out", str(t / "o4"), *out],
             "--set", "grid.inflation_radius_m", "the limit is 200 cells"),
        Case("range 1e9 m", ["up", "--set", "lidar.range_max_m=1e9", "--out", str(t / "o5"), *out],
             "--set", "lidar.range_max_m", "the limit is 2000 cells"),
        Case("robot id 2^40", ["up", "--scenario", str(scenario(t, "s_id", edit=("id = 1", f"id = {2**40}"))),
                               "--out", str(t / "o6"), *out], "s_id.toml", "robots[0].id", "int32"),
        Case("--id 2^40", ["robot", "--id", str(2**40), "--connect", "tcp/127.0.0.1:9"], "", "--id", "from 1 to"),
        *(Case(f"up --duration {v}", ["up", "--duration", v, "--out", str(t / f"o{7 + i}"), "--no-progress"], "",
               "--duration", f"must be a positive number of seconds, got {v}") for i, v in enumerate(DURATIONS)),
        *(Case(f"world --duration {v}", ["world", "--duration", v, "--connect", "tcp/127.0.0.1:9"], "", "--duration",
               "positive number of seconds (or inf: until stopped)") for v in ("nan", "-5")),
    ]
    started = time.monotonic()
    slow = load_factor()  # a Python start-up with numpy and scipy alone takes 20 s at load 15 on two cores
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda c: (time.monotonic(), run(c.argv, t), time.monotonic()), cases))
    failures = []
    for c, (t0, r, t1) in zip(cases, results):
        lines = r.stderr.strip().splitlines()
        line = lines[-1] if lines else ""
        problems = [p for p, bad in (
            (f"exit code {r.returncode}", r.returncode != 2), (f"{len(lines)} stderr lines", len(lines) != 1),
            ("a traceback", "Traceback" in r.stderr), (f"took {t1 - t0:.1f} s", t1 - t0 > 20 * slow),
            *((f"no {what} {text!r}", text not in line) for what, text in (("file", c.file), ("field", c.field),
                                                                          ("reason", c.reason)))) if bad]
        if problems:
            failures.append(f"{c.name}: {', '.join(problems)}\n  stderr: {r.stderr.strip()[:600]}")
    assert not failures, "\n".join(failures)
    assert time.monotonic() - started < 120 * max(slow, load_factor())
    for i in range(1, 7 + len(DURATIONS)):
        assert not (t / f"o{i}" / "logs").exists(), i
    for i in range(7, 7 + len(DURATIONS)):
        assert not (t / f"o{i}").exists(), i  # a refused --duration makes no run folder either


def test_map_files_get_one_line_and_exit_code_2(tmp_path: Path) -> None:
    """Issue 14 item 4 and issue 12 item 5: map files a user brings, through ``fleet up``. Before:
    ``/dev/zero`` filled the memory until the OOM killer came, a FIFO hung, resolution 0.0001
    ran 90 s with no output."""
    t = tmp_path
    os.mkfifo(t / "fifo.pgm")
    (t / "devzero.yaml").write_text("image: /dev/zero\n" + YAML_TAIL)
    (t / "fifo.yaml").write_text("image: fifo.pgm\n" + YAML_TAIL)
    (t / "text.pgm").write_text("this is not an image\n")
    (t / "text.yaml").write_text("image: text.pgm\n" + YAML_TAIL)
    (t / "binary.yaml").write_bytes((MAPS / "factory.pgm").read_bytes()[:2000])
    (t / "latin1.yaml").write_bytes("image: caf\xe9.pgm\n".encode("latin-1") + YAML_TAIL.encode())
    (t / "fine.yaml").write_text("image: " + str(MAPS / "factory.pgm") + "\n" + YAML_TAIL.replace("0.05", "0.0001"))
    (t / "huge.pgm").write_bytes(b"P5\n40000 400\n255\n" + b"\x00" * 64)
    (t / "huge.yaml").write_text("image: huge.pgm\n" + YAML_TAIL)
    (t / "mode.yaml").write_text("image: " + str(MAPS / "factory.pgm") + "\n" + YAML_TAIL + "mode: fancy\n")
    out = ["--duration", "1", "--no-progress"]
    cases = [
        Case(f"map: {name}", ["up", "--scenario", str(scenario(t, f"s_{stem}", map_yaml=t / f"{stem}.yaml")),
                              "--out", str(t / f"o_{stem}"), *out], file, field, reason)
        for name, stem, file, field, reason in (
            ("image is /dev/zero", "devzero", "devzero.yaml", "image", "not a regular file: it is a character device"),
            ("image is a FIFO", "fifo", "fifo.yaml", "image", "not a regular file: it is a FIFO"),
            ("image is text", "text", "text.pgm", "image", "not an image that can be read"),
            ("binary yaml", "binary", "binary.yaml", "", "binary"),
            ("latin-1 yaml", "latin1", "latin1.yaml", "", "not UTF-8"),
            ("resolution too fine", "fine", "fine.yaml", "resolution", "limit of 0.001 m"),
            ("grid too large", "huge", "huge.pgm", "size", "exceeds the limit of 20000 cells a side"),
            ("unknown mode", "mode", "mode.yaml", "mode", "trinary, scale, raw"),
        )
    ]
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda c: run(c.argv, t), cases))
    failures = []
    for c, r in zip(cases, results):
        lines = r.stderr.strip().splitlines()
        line = lines[-1] if lines else ""
        problems = [p for p, bad in ((f"exit code {r.returncode}", r.returncode != 2),
                                     (f"{len(lines)} stderr lines", len(lines) != 1),
                                     ("a traceback", "Traceback" in r.stderr),
                                     *((f"no {what} {text!r}", text not in line)
                                       for what, text in (("file", c.file), ("field", c.field), ("reason", c.reason))))
                    if bad]
        if problems:
            failures.append(f"{c.name}: {', '.join(problems)}\n  stderr: {r.stderr.strip()[:600]}")
    assert not failures, "\n".join(failures)
    assert not list(t.glob("o_*/logs"))  # nothing was started
