"""Which compiled (numba) kernels each process runs, in one table.

A process started on its own warms its kernels up before it opens its session
(:func:`warm_up`), so that it does not compile them at its first plan or merge; ``fleet up``'s
fork server warms all of them up once before it forks (:data:`fleet.launch.up.PRELOAD`).
Each module named has a ``warm_up()`` that compiles its kernels, or loads them from numba's
on-disk cache, with the argument types the process passes.
"""

from __future__ import annotations

import importlib

#: Process role (its ``fleet`` command) -> the modules whose kernels it runs.
KERNELS: dict[str, tuple[str, ...]] = {
    "world": ("simworld.raycast",),
    "tb3-emulator": ("simworld.raycast",),
    "map-server": ("fleet.grid",),
    "robot": ("fleet.grid", "robot_agent.astar"),
}


def kernel_modules() -> tuple[str, ...]:
    """Every module of :data:`KERNELS`, once each, in the table's order."""
    return tuple(dict.fromkeys(m for modules in KERNELS.values() for m in modules))


def warm_up(role: str) -> None:
    """Warm up the kernels of process ``role``. Forked from the fork server, which warmed
    them up already, this costs microseconds."""
    for name in KERNELS[role]:
        importlib.import_module(name).warm_up()
