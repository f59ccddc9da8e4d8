"""Floor tiles: which neighbours' statuses a robot hears (issue 17 item 1, docs/traffic.md).

The floor is cut into square tiles of side ``S`` (``traffic.tile_side_m``) in the world
frame, tile ``(tx, ty)`` holding the points ``tx S <= x < (tx + 1) S``, ``ty S <= y <
(ty + 1) S``. A robot publishes its status under the tile its pose is in
(``robot/N/status/TX/TY``) and subscribes to the block of tiles around its *home* tile,
``reach`` tiles each way (3 x 3 tiles for reach 1), the home being the tile it is in with a
hysteresis band ``h`` (``traffic.tile_hysteresis_m``): the home moves only once the robot
is more than ``h`` outside it, so a robot on a border does not flip between two blocks
every tick.

Why the block holds every neighbour that matters. The robot is within ``h`` of its home
tile, and the block holds every point within ``reach S`` of the home tile, so it holds
every point within ``reach S - h`` of the robot. The robot uses the neighbours within a
radius ``R`` (``traffic.comm_radius_m``, R_C, for the traffic rule; the space-time planner's
radius when it plans) of its pose of tick k, from their statuses of k-1; the block a status
is received on was chosen from the pose two ticks back in lockstep, and a realtime status
may be up to ``tau`` (``traffic.neighbour_timeout_s``) old. Both robots move at most
``v_max`` per second, so ``reach S - h >= R + v_max (2 T_s + tau)`` puts every neighbour
within R of the robot in its block, with the status periods and the message age as margin
(:func:`reach_tiles`; :func:`min_tile_side_m` for reach 1).

Pure: no I/O, no clock.
"""

from __future__ import annotations

import math

#: A tile's integer coordinates (tx, ty).
Tile = tuple[int, int]


def tile_of(x_m: float, y_m: float, side_m: float) -> Tile:
    """The tile that holds the point (x, y) (world frame, m)."""
    return math.floor(x_m / side_m), math.floor(y_m / side_m)


def home_tile(prev: Tile | None, x_m: float, y_m: float, side_m: float, hysteresis_m: float) -> Tile:
    """The robot's home tile at pose (x, y): ``prev`` while the pose stays within
    ``hysteresis_m`` of it, else the tile the pose is in."""
    if prev is not None:
        tx, ty = prev
        if (tx * side_m - hysteresis_m <= x_m < (tx + 1) * side_m + hysteresis_m
                and ty * side_m - hysteresis_m <= y_m < (ty + 1) * side_m + hysteresis_m):
            return prev
    return tile_of(x_m, y_m, side_m)


def block(tile: Tile, reach: int = 1) -> tuple[Tile, ...]:
    """The (2 reach + 1)^2 tiles around ``tile`` (itself included), row by row."""
    tx, ty = tile
    span = range(-reach, reach + 1)
    return tuple((tx + dx, ty + dy) for dy in span for dx in span)


def min_tile_side_m(comm_radius_m: float, hysteresis_m: float, v_max_mps: float, sample_time_s: float,
                    neighbour_timeout_s: float) -> float:
    """The smallest tile side (m) for which the 3 x 3 block round a robot's home tile holds
    every neighbour within ``comm_radius_m`` (see the module docstring)."""
    return comm_radius_m + hysteresis_m + v_max_mps * (2.0 * sample_time_s + neighbour_timeout_s)


def reach_tiles(radius_m: float, side_m: float, hysteresis_m: float, v_max_mps: float, sample_time_s: float,
                neighbour_timeout_s: float) -> int:
    """How many tiles each way the block must reach to hold every neighbour within
    ``radius_m`` (see the module docstring): 1 (3 x 3 tiles) when ``side_m`` is at least
    :func:`min_tile_side_m`."""
    need = min_tile_side_m(radius_m, hysteresis_m, v_max_mps, sample_time_s, neighbour_timeout_s)
    return max(1, math.ceil(need / side_m - 1e-9))


class TileSubscriptions:
    """Which tiles a robot listens to, and when to add and drop them.

    A robot starts subscribed to every tile (it knows its pose only from its first state,
    and its neighbours may publish their statuses of that tick before it has one).
    :meth:`move` is called once per processed tick with the robot's pose, before the robot
    publishes the command of that tick (so before any neighbour can publish the statuses of
    the next tick, which the new block is for). A tile that leaves the block is dropped one
    tick later, once the statuses of the tick it was for have been used, and the starting
    subscription to every tile goes the same way: new tiles are subscribed before old ones
    are undeclared, so no neighbour in range is lost in a move.
    """

    def __init__(self, side_m: float, hysteresis_m: float, reach: int = 1) -> None:
        self.side_m, self.hysteresis_m, self.reach = side_m, hysteresis_m, reach
        self.home: Tile | None = None
        self.blocks: dict[int, frozenset[Tile]] = {}  # tick -> block chosen at that tick
        self.held: set[Tile] = set()  # tiles subscribed now
        self.everything = True  # the starting subscription to every tile is held
        self.first_tick: int | None = None

    def move(self, tick: int, x_m: float, y_m: float) -> tuple[list[Tile], list[Tile], bool]:
        """Record the pose of ``tick``; return (tiles to subscribe now, tiles to undeclare
        now, whether to undeclare the starting subscription to every tile now).

        The block chosen at tick k is the one the statuses of k+1 are heard on; the tiles
        of the block of k-1 that are in neither stay one tick longer (the statuses of k,
        heard on it, are used at tick k+1) and go at the next call.
        """
        if self.first_tick is None:
            self.first_tick = tick
        self.home = home_tile(self.home, x_m, y_m, self.side_m, self.hysteresis_m)
        self.blocks[tick] = frozenset(block(self.home, self.reach))
        for t in [t for t in self.blocks if t < tick - 1]:
            del self.blocks[t]
        wanted: set[Tile] = set().union(*self.blocks.values())
        add = sorted(wanted - self.held)
        drop = sorted(self.held - wanted)
        self.held = wanted
        drop_everything = self.everything and tick > self.first_tick
        self.everything = self.everything and not drop_everything
        return add, drop, drop_everything

    def heard_on(self, tick: int) -> frozenset[Tile] | None:
        """The tiles the statuses of ``tick`` are heard on: the block chosen at tick - 1;
        None (every tile) while the starting subscription is the one in force; after a gap
        in the ticks (a late robot), the tiles held now."""
        chosen = self.blocks.get(tick - 1)
        if chosen is not None:
            return chosen
        return None if self.everything else frozenset(self.held)
