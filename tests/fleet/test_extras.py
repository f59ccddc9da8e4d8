"""The optional parts of the install (issue 16 item 6): a robot machine has no matplotlib and
no foxglove-sdk, so nothing the processes import may need them, and a log command that does
says in one line which extra to install (exit 2, no traceback).

The extras are hidden, not uninstalled: a ``sitecustomize`` on ``PYTHONPATH`` puts a finder
in front of ``sys.meta_path`` that refuses them, in the test's interpreter and in every
process it starts, and notes each attempt in a file.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from fleet.errors import MissingExtraError
from fleet.extras import DISTRIBUTION, missing_extra_message, require_extra
from tests.fleet.synthetic_log import build_run

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("fleet", "map_server", "robot_agent", "simworld")

_SITECUSTOMIZE = '''
import os, sys

class _HideExtras:
    """Refuses the packages in FLEET_TEST_HIDE, as if they were not installed."""

    hidden = tuple(os.environ.get("FLEET_TEST_HIDE", "").split(","))

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.hidden:
            with open(os.environ["FLEET_TEST_HIDE_LOG"], "a") as f:
                f.write(f"{os.getpid()} {name}\\n")
            raise ModuleNotFoundError(f"No module named {name!r} (hidden by the test)", name=name)
        return None

sys.meta_path.insert(0, _HideExtras())
'''


#: What only the extras bring: [report], [foxglove], [ros2], [cluster] (and the tests' own decoder).
EXTRAS_ONLY = "matplotlib,foxglove,rosbags,xxhash,dask,distributed,mcap_ros2"


def _hiding_env(tmp_path: Path, hide: str = EXTRAS_ONLY) -> tuple[dict[str, str], Path]:
    site = tmp_path / "hide_site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    log = tmp_path / "hidden_imports.log"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(REPO)]), FLEET_TEST_HIDE=hide,
               FLEET_TEST_HIDE_LOG=str(log))
    return env, log


def _fleet(env: dict[str, str], *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_the_hiding_works(tmp_path: Path) -> None:
    """The finder really hides matplotlib (else the tests below prove nothing)."""
    env, log = _hiding_env(tmp_path)
    p = subprocess.run([sys.executable, "-c", "import matplotlib"], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode != 0 and "hidden by the test" in p.stderr
    assert "matplotlib" in log.read_text()


def test_require_extra_names_the_extra() -> None:
    assert require_extra("json", "report", "x").__name__ == "json"
    with pytest.raises(MissingExtraError) as e:
        require_extra("no_such_module_3f9c", "report", "fleet report")
    assert e.value.one_line() == "fleet report needs the [report] extra: pip install 'rgbrhc-fleet[report]'"
    assert e.value.one_line() == missing_extra_message("report", "fleet report")


def test_a_broken_install_says_what_is_broken(monkeypatch: pytest.MonkeyPatch) -> None:
    """A package that is there but lacks one of its own dependencies is not 'a missing extra' only."""
    def broken(name: str) -> None:
        raise ModuleNotFoundError("No module named 'kiwisolver'", name="kiwisolver")

    monkeypatch.setattr(importlib, "import_module", broken)
    with pytest.raises(MissingExtraError) as e:
        require_extra("matplotlib", "report", "fleet report")
    assert "[report]" in e.value.one_line() and "kiwisolver" in e.value.one_line()


def test_the_extras_are_declared() -> None:
    """pyproject: the processes' dependencies only; report, foxglove, ros2 and all as extras; test brings all."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core = " ".join(project["dependencies"])
    assert "matplotlib" not in core and "foxglove" not in core and "rosbags" not in core
    for needed in ("eclipse-zenoh", "numpy", "scipy", "osqp", "clarabel", "pymunk", "msgpack", "mcap", "zstandard",
                   "typer", "rich", "tcod"):
        assert needed in core
    extras = project["optional-dependencies"]
    assert any(d.startswith("matplotlib") for d in extras["report"])
    assert any(d.startswith("foxglove-sdk") for d in extras["foxglove"])
    assert "ros2" in extras

    def expand(name: str) -> set[str]:
        """The requirements of an extra, self-references (rgbrhc-fleet[a,b]) expanded."""
        out: set[str] = set()
        for req in extras[name]:
            if req.startswith(f"{DISTRIBUTION}["):
                for sub in req[len(DISTRIBUTION) + 1:-1].split(","):
                    out |= expand(sub.strip())
            else:
                out.add(req)
        return out

    every = set().union(*(expand(n) for n in extras if n not in ("all", "test")))
    assert expand("all") == every  # [all] is every extra
    assert expand("test") >= every  # and the tests bring them all


def test_no_module_of_the_processes_imports_an_extra(tmp_path: Path) -> None:
    """Every module of the four packages imports without any extra's package, and none even
    tries (the imports of the figures, Foxglove, rosbags and Dask are inside the functions)."""
    env, log = _hiding_env(tmp_path)
    code = (
        "import importlib, pkgutil\n"
        f"for pkg in {PACKAGES!r}:\n"
        "    m = importlib.import_module(pkg)\n"
        "    for info in pkgutil.walk_packages(m.__path__, pkg + '.'):\n"
        "        if not info.name.endswith('__main__'):\n"
        "            importlib.import_module(info.name)\n"
        "print('imported')\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120, cwd=REPO)
    assert p.returncode == 0 and "imported" in p.stdout, p.stderr[-3000:]
    assert not log.exists() or log.read_text() == "", log.read_text()
    # the same walk here counts the modules, so an empty walk cannot pass
    assert sum(1 for pkg in PACKAGES for _ in pkgutil.walk_packages(importlib.import_module(pkg).__path__)) > 20


@pytest.fixture(scope="module")
def log_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_run(tmp_path_factory.mktemp("run"), ticks=5).mcap


@pytest.mark.parametrize("hide, args, what, extra", [
    ("matplotlib", ["report", "{log}", "--out", "{tmp}/rep"], "fleet report", "report"),
    ("foxglove", ["export", "--foxglove", "{log}", "{tmp}/out.mcap"], "fleet export --foxglove", "foxglove"),
    ("foxglove", ["view", "--connect", "tcp/127.0.0.1:9", "--duration", "1"], "fleet view", "foxglove"),
])
def test_a_missing_extra_is_one_line(tmp_path: Path, log_file: Path, hide: str, args: list[str], what: str,
                                     extra: str) -> None:
    env, _ = _hiding_env(tmp_path, hide)
    argv = [a.format(log=log_file, tmp=tmp_path) for a in args]
    p = _fleet(env, *argv)
    assert p.returncode == 2, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == [f"fleet: error: {missing_extra_message(extra, what)}"]
    assert p.stderr.strip() == f"fleet: error: {what} needs the [{extra}] extra: pip install 'rgbrhc-fleet[{extra}]'"
    assert not (tmp_path / "rep").exists() and not (tmp_path / "out.mcap").exists()


def test_the_help_needs_no_extra(tmp_path: Path) -> None:
    env, log = _hiding_env(tmp_path)
    p = _fleet(env, "--help")
    assert p.returncode == 0 and "report" in p.stdout and "up" in p.stdout
    assert not log.exists() or log.read_text() == ""


@pytest.mark.process
@pytest.mark.timeout(240)
def test_fleet_up_runs_without_the_extras(tmp_path: Path) -> None:
    """The README's first command: ``fleet up`` on a machine without the extras (every process
    it starts has their packages hidden, and none tries to import them)."""
    env, log = _hiding_env(tmp_path)
    out = tmp_path / "run"
    p = _fleet(env, "up", "--duration", "3", "--out", str(out), "--no-progress", timeout_s=200)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (out / "run.mcap").is_file() and (out / "summary.json").is_file()
    assert not log.exists() or log.read_text() == "", log.read_text()
