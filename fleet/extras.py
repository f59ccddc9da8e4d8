"""The optional parts of the install (pyproject.toml's extras) and the one line that says
which one a command lacks.

A robot machine installs only what the processes need (``pip install .``); the figures
(``[report]``: matplotlib), the Foxglove export and live view (``[foxglove]``: foxglove-sdk)
and the ROS 2 bag export (``[ros2]``: rosbags) are extras, imported only when used.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from fleet.errors import MissingExtraError

#: The distribution name that ``pip install`` takes.
DISTRIBUTION = "rgbrhc-fleet"


def missing_extra_message(extra: str, what: str) -> str:
    """``fleet report needs the [report] extra: pip install 'rgbrhc-fleet[report]'``."""
    return f"{what} needs the [{extra}] extra: pip install '{DISTRIBUTION}[{extra}]'"


def require_extra(module: str, extra: str, what: str) -> ModuleType:
    """Import ``module`` (a package of the extra ``extra``) for the command ``what``, or raise
    :class:`MissingExtraError` saying which extra to install.

    A module that is present but fails to import for want of another module says which one,
    so a broken install is not mistaken for a missing extra.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        message = missing_extra_message(extra, what)
        name = getattr(exc, "name", None)
        if name and name != module and not name.startswith(module + ".") and not module.startswith(name + "."):
            message += f" ({module} could not import {name})"
        raise MissingExtraError(message) from None
