"""A process's wiring in one place: a table from key (under the namespace) to handler.

Each process builds one :class:`Routes` from a mapping ``key -> Route``: the key is a
message key (``robot/*/cmd``) or a liveliness key (``alive/robot/*``), both from the key
table in :mod:`fleet.messages`. :meth:`Routes.subscribe` declares one subscription per
entry; :meth:`Routes.dispatch` decodes an inbox item with the entry's message type and
calls its handler, so a process has one ``on_<message>`` method per message it takes and
no chain of tests on key strings.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from fleet.messages import ALIVE, Message
from fleet.runtime.node import Node

#: Keys remembered with the route they matched (a fleet has a few keys per robot; the bound
#: keeps a flood of made-up keys from growing the cache).
_CACHE_LIMIT = 4096


@dataclass(frozen=True)
class Route:
    """What to do with one key: decode it as ``message`` and call ``handler(key, message)``.

    ``message=None`` marks a liveliness key: the handler gets ``(token, alive)``, the token
    name without ``alive/`` (``robot/3``) and whether it was declared (True) or went away.
    ``remote_only`` leaves out what this process itself publishes on the key. ``declare``
    False: :meth:`Routes.subscribe` does not subscribe to the key, the process declares
    narrower subscriptions itself (a robot's status tiles) and the route only decodes.
    """

    message: type[Message] | None
    handler: Callable[[str, Any], None]
    remote_only: bool = False
    declare: bool = True


def on_message(message: type[Message], handler: Callable[[str, Any], None], *, remote_only: bool = False,
               declare: bool = True) -> Route:
    """A route for messages of type ``message``."""
    return Route(message, handler, remote_only, declare)


def on_liveliness(handler: Callable[[str, bool], None]) -> Route:
    """A route for liveliness tokens."""
    return Route(None, handler)


def _regex(pattern: str) -> re.Pattern[str]:
    """A key expression as a regex: ``*`` is one chunk, a last ``**`` any number of chunks."""
    chunks = pattern.split("/")
    if "**" in chunks[:-1]:
        raise ValueError(f"{pattern!r}: only a last ** is supported")
    body = "/".join("[^/]+" if c == "*" else re.escape(c) for c in chunks if c != "**")
    if chunks[-1] == "**":
        body = f"(?:{body}(?:/.*)?)" if body else ".*"
    return re.compile(body)


class Routes:
    """The table of one process, bound to its :class:`~fleet.runtime.node.Node`."""

    def __init__(self, node: Node, table: Mapping[str, Route]) -> None:
        self.node = node
        self.table = dict(table)
        # The node queues liveliness changes as ("!alive/<token>", b"1" / b"0").
        self._patterns = [(_regex(("!" + key) if route.message is None else key), key, route)
                          for key, route in self.table.items()]
        self._cache: dict[str, Route | None] = {}

    def subscribe(self) -> None:
        """Declare one subscription per entry, in table order."""
        alive_prefix = ALIVE + "/"
        for key, route in self.table.items():
            if route.message is None:
                if not key.startswith(alive_prefix):
                    raise ValueError(f"liveliness route {key!r} is not under {alive_prefix}")
                self.node.subscribe_liveliness(key[len(alive_prefix):])
            elif route.declare:
                self.node.subscribe(key, remote_only=route.remote_only)

    def route_of(self, key: str) -> Route | None:
        """The first entry whose key expression matches ``key`` (an inbox key), or None."""
        try:
            return self._cache[key]
        except KeyError:
            pass
        found = next((route for regex, _, route in self._patterns if regex.fullmatch(key)), None)
        if len(self._cache) < _CACHE_LIMIT:
            self._cache[key] = found
        return found

    def dispatch(self, key: str, payload: bytes) -> None:
        """Hand one inbox item to its handler (a bad payload is counted and dropped)."""
        route = self.route_of(key)
        if route is None:
            self.node.rejections.reject(key, "no handler for this key")
            return
        if route.message is None:
            route.handler(key[len(ALIVE) + 2:], payload == b"1")
            return
        msg = self.node.decode(route.message, key, payload)
        if msg is not None:
            route.handler(key, msg)

    def drain(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for an inbox item, then dispatch it and everything queued."""
        item = self.node.get(timeout_s)
        while item is not None:
            self.dispatch(*item)
            item = self.node.get(0.0)
