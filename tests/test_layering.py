"""The layering and the code checks are part of the suite: import contracts (import-linter),
ruff and mypy, each with its settings in pyproject.toml (docs/architecture.md)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(tool: str, *args: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess[str]:
    exe = shutil.which(tool, path=str(Path(sys.executable).parent)) or shutil.which(tool)
    if exe is None:
        pytest.skip(f"{tool} is not installed (it comes with the [test] extra)")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([exe, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s, env=env)


@pytest.mark.timeout(300)
def test_import_contracts_are_kept() -> None:
    out = _run("lint-imports")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "BROKEN" not in out.stdout and re.search(r"\d+ kept, 0 broken", out.stdout), out.stdout[-2000:]


@pytest.mark.timeout(300)
def test_ruff_is_clean() -> None:
    out = _run("ruff", "check", ".")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


def test_every_vocabulary_module_is_under_the_vocabulary_contract() -> None:
    """A module added to fleet/'s top level is vocabulary, and the contract must name it."""
    import tomllib

    contracts = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    vocabulary = next(c for c in contracts if c["name"].startswith("The vocabulary"))
    modules = {f"fleet.{p.stem}" for p in (REPO / "fleet").glob("*.py") if p.stem != "__init__"}
    named = set(vocabulary["source_modules"])
    assert modules <= named, sorted(modules - named)
    for name in named:  # and nothing named is gone (a vocabulary subpackage such as fleet.ros2 may be named too)
        path = REPO / name.replace(".", "/")
        assert path.with_suffix(".py").is_file() or (path / "__init__.py").is_file(), name
