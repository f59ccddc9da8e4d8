"""The layering and the code checks are part of the suite: import contracts (import-linter),
ruff and mypy, each with its settings in pyproject.toml (docs/architecture.md)."""

from __future__ import annotations

import ast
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


#: What a key looks like inside a string: a key of the protocol (``world/clock``,
#: ``robot/{}``, ``robot/*/cmd``, ``alive/...``, ``stats/...``, also after a namespace or the
#: node's ``!`` of liveliness), or the last chunk of a robot's key tested on its own (``"/cmd"``).
_KEY_IN_TEXT = re.compile(
    r"(?:^|[/!])(?:world/(?:clock|robot|reports|collision|obstacles|map_version)|robot/[{*]|map/(?:delta|snapshot)"
    r"|scheduler/(?:task|tick)|replay/clock|alive/|stats/)"
    r"|^/(?:cmd|rays|status|report|path|state|scan|replica)$")


def _strings_outside_docstrings(tree: ast.AST) -> list[tuple[int, str]]:
    """Every string literal but docstrings and ``help=`` texts (documentation: a command's help
    may show a key pattern), f-strings with ``{}`` for their fields."""
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
        if isinstance(node, ast.keyword) and node.arg == "help":
            docstrings.update(id(n) for n in ast.walk(node.value))
    out = []
    inner = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr) and id(node) not in docstrings:
            text = "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
            inner.update(id(v) for v in node.values)
            out.append((node.lineno, text))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings \
                and id(node) not in inner:
            out.append((node.lineno, node.value))
    return out


def test_key_pattern_catches_keys_spelled_by_hand() -> None:
    """The check below can fail: each of these ways of spelling a key is caught."""
    code = '''
"""A docstring may name world/clock."""
a = "world/clock"
b = f"{ns}/map/snapshot"
c = f"robot/{rid}"
d = key.endswith("/cmd")
e = "!alive/map_server"
f = f"stats/{name}"
g = "robot/*/status"
'''
    caught = {n for n, text in _strings_outside_docstrings(ast.parse(code)) if _KEY_IN_TEXT.search(text)}
    assert caught == set(range(3, 10))


def test_no_key_is_spelled_by_hand_outside_the_key_table() -> None:
    """Every Zenoh key comes from fleet.messages' table (issue 13): a literal such as
    ``"/robot/"`` or ``f"{ns}/world/clock"`` in a process or the policy is a defect."""
    offenders = []
    for folder in ("fleet", "map_server", "robot_agent", "simworld"):
        for path in sorted((REPO / folder).rglob("*.py")):
            if path.name == "messages.py" and path.parent.name == "fleet":
                continue
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for n, text in _strings_outside_docstrings(tree):
                if _KEY_IN_TEXT.search(text):
                    offenders.append(f"{path.relative_to(REPO)}:{n}: {text!r}")
    assert not offenders, "keys spelled by hand:\n" + "\n".join(sorted(offenders))


@pytest.mark.timeout(600)
def test_mypy_is_clean_on_the_vocabulary_and_the_pure_cores() -> None:
    out = _run("mypy", timeout_s=540.0)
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


def test_mypy_checks_every_vocabulary_module_and_pure_core() -> None:
    """The vocabulary and the pure cores of the import contracts are the files mypy checks."""
    import tomllib

    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    contracts = pyproject["tool"]["importlinter"]["contracts"]
    checked = {f.removesuffix(".py").replace("/", ".") for f in pyproject["tool"]["mypy"]["files"]}
    for name in ("The vocabulary", "Pure cores"):
        contract = next(c for c in contracts if c["name"].startswith(name))
        for module in contract["source_modules"]:
            folder = REPO / module.replace(".", "/")
            inside = [f"{module}.{p.stem}" for p in folder.glob("*.py") if p.stem != "__init__"] if folder.is_dir() \
                else [module]  # a subpackage: every module in it
            assert set(inside) <= checked, sorted(set(inside) - checked)


PROJECT_PACKAGES = ("fleet", "map_server", "robot_agent", "simworld")


def imports_inside_functions(source: str) -> list[tuple[int, str]]:
    """(line, module) of every project import inside a function body of ``source``."""
    found = []
    for fn in ast.walk(ast.parse(source)):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            if isinstance(node, ast.ImportFrom) and (node.level > 0 or (
                    node.module or "").split(".")[0] in PROJECT_PACKAGES):
                found.append((node.lineno, "." * node.level + (node.module or "")))
            elif isinstance(node, ast.Import):
                found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] in PROJECT_PACKAGES]
    return sorted(set(found))


def test_the_import_counter_sees_imports_in_functions_and_methods() -> None:
    src = ("from fleet.grid import GridGraph\n"
           "def f():\n    from fleet.mapio import read_ros_map\n    import numpy\n"
           "class C:\n    def m(self):\n        import robot_agent.design\n        from . import x\n")
    assert imports_inside_functions(src) == [(3, "fleet.mapio"), (7, "robot_agent.design"), (8, ".")]


def test_project_imports_sit_at_the_top_of_modules_outside_the_cli() -> None:
    """Issue 13: an import inside a function hid two import loops; only ``fleet/cli/`` keeps
    lazy imports, so that ``fleet --help`` stays fast."""
    lazy = []
    for package in PROJECT_PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            if path.relative_to(REPO).parts[:2] == ("fleet", "cli"):
                continue
            lazy += [f"{path.relative_to(REPO)}:{line} {module}"
                     for line, module in imports_inside_functions(path.read_text())]
    assert not lazy, "move these imports to the top of their module:\n" + "\n".join(lazy)
