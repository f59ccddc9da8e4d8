"""Fixtures of the fault tests: a design cache shared by the whole run, and rigs that always
die with the test."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.faults.harness import FleetRig


@pytest.fixture(scope="session")
def design_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One controller-design cache for every fleet of the run (the design is keyed by its parameters)."""
    return tmp_path_factory.mktemp("design_cache")


@pytest.fixture
def make_rig(tmp_path: Path, design_cache: Path) -> Iterator[Callable[..., FleetRig]]:
    """``make_rig(**kw)`` returns a :class:`FleetRig` under ``tmp_path``; every rig is closed
    (all its process groups SIGKILLed) when the test ends, passed or not."""
    rigs: list[FleetRig] = []

    def make(name: str = "rig", **kw: Any) -> FleetRig:
        kw.setdefault("cache_dir", design_cache)
        rig = FleetRig(tmp_path / f"{name}{len(rigs)}", name=name, **kw)
        rigs.append(rig)
        return rig

    try:
        yield make
    finally:
        for rig in rigs:
            rig.close()
