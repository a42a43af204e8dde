"""Maps of Farama's MiniGrid environments (DESIGN.md, "Worlds", MiniGrid).

``minigrid_map(env_id, seed)`` is the map of that environment's grid after ``reset(seed)``:
walls block, doors don't (a door is a region one stands in), empty cells and MiniGrid's
coloured floor tiles are the floor. By default (``regions_by="type"``) each object type the
environment can hold, in the canonical order :data:`TYPES`, is an object and a ``cell``
region named by its type. Which types an environment can hold is read off its first
:data:`PROBE_SEEDS` seeds, so the world depends on the ``env_id`` only and every seed of it
is a map of the same world (a seed that holds a type none of those do is refused).
``regions_by="type_and_colour"`` makes each coloured kind present in that seed's grid a
region of its own ("red ball"); that world depends on the seed, and past the limits (8
region types) it is refused.

Only the grid is taken: the service models full observability and absolute moves (up, down,
left, right); MiniGrid's turn/forward actions, partial view, carrying, toggling and its
agent's start are out of scope. ``minigrid`` and ``gymnasium`` are an optional extra and
are imported only here, only when a MiniGrid map is asked for.
"""

from __future__ import annotations

import contextlib
import re
import sys
import warnings
from functools import lru_cache
from typing import Any

import numpy as np

from .world import GridMap
from .worlds import MAX_REGIONS, RegionType, World, WorldError, WorldObject

#: the object types a MiniGrid map's regions are made of, in their canonical order
TYPES: tuple[str, ...] = ("goal", "lava", "key", "ball", "box", "door")
#: MiniGrid types that are the floor here
FLOOR_TYPES = frozenset({"empty", "floor", "unseen"})
REGIONS_BY = ("type", "type_and_colour")
#: seeds whose grids say which types an environment can hold
PROBE_SEEDS = 8
MAX_SIDE = 128
#: registered MiniGrid and BabyAI ids only (never gymnasium's "module:Env" form, which imports)
_ENV_ID = re.compile(r"^(MiniGrid|BabyAI)-[A-Za-z0-9_]+(-[A-Za-z0-9_]+)*-v[0-9]+$")
_INSTALL = "pip install 'atig[minigrid]' (or bash scripts/setup.sh --dev)"


class MiniGridUnavailable(RuntimeError):
    """The optional ``minigrid`` extra is not installed."""


class MiniGridError(ValueError):
    """An env id, seed or layout that can't be a map."""


def minigrid_map(env_id: str, seed: int, regions_by: str = "type",
                 slip: float = 0.0) -> GridMap:
    """The map of ``env_id``'s grid after ``reset(seed)``; MiniGridUnavailable or
    MiniGridError (a one-line reason) otherwise."""
    if regions_by not in REGIONS_BY:
        raise MiniGridError(f"regions_by must be one of {', '.join(REGIONS_BY)}, "
                            f"got {regions_by!r}")
    _import()  # before any cached layout: the extra may have gone
    cells = _cells(env_id, seed)
    if regions_by == "type":
        world = minigrid_world(env_id)
        names = [t for t, _ in cells if t not in ("floor", "wall")]
        extra = sorted(set(names) - set(world.object_names), key=TYPES.index)
        if extra:
            raise MiniGridError(f"seed {seed} of {env_id} holds {', '.join(extra)}, which its "
                                f"first {PROBE_SEEDS} seeds never do; use "
                                "\"regions_by\": \"type_and_colour\"")
        index = {n: i for i, n in enumerate(world.object_names)}
        keys = [t for t, _ in cells]
    else:
        kinds = sorted({(t, c) for t, c in cells if t not in ("floor", "wall")},
                       key=lambda tc: (TYPES.index(tc[0]), _colour_order(tc[1])))
        if len(kinds) > MAX_REGIONS:
            raise MiniGridError(f"seed {seed} of {env_id} holds {len(kinds)} coloured kinds; "
                                f"a world has at most {MAX_REGIONS} region types")
        world = _world([(f"{c} {t}", _hex(c)) for t, c in kinds])
        index = {n: i for i, n in enumerate(world.object_names)}
        keys = [t if t in ("floor", "wall") else f"{c} {t}" for t, c in cells]
    w = _width(env_id, seed)
    grid = np.asarray([index[k] for k in keys], dtype=np.int64).reshape(-1, w)
    try:
        return GridMap(grid, slip=slip, world=world)
    except ValueError as exc:
        raise MiniGridError(f"{env_id} seed {seed}: {exc}") from None


@lru_cache(maxsize=64)
def minigrid_world(env_id: str) -> World:
    """The world of ``env_id``'s maps (``regions_by="type"``): floor, wall (blocks), then
    each type its first :data:`PROBE_SEEDS` seeds hold, in :data:`TYPES`' order."""
    held = {t for s in range(PROBE_SEEDS) for t, _ in _cells(env_id, s)}
    types = [t for t in TYPES if t in held]
    if not types:
        raise MiniGridError(f"{env_id} holds none of {', '.join(TYPES)}: no region to visit")
    return _world([(t, None) for t in types])


def _world(kinds: list[tuple[str, str | None]]) -> World:
    objects = (WorldObject("floor"), WorldObject("wall", True, "#646464"),
               *(WorldObject(n, False, c) for n, c in kinds))
    regions = tuple(RegionType(n, i + 2, c) for i, (n, c) in enumerate(kinds))
    try:
        return World(objects, regions, "cell", 4)
    except WorldError as exc:
        raise MiniGridError(str(exc)) from None


@lru_cache(maxsize=256)
def _layout(env_id: str, seed: int) -> tuple[int, tuple[tuple[str, str], ...]]:
    """(width, (type, colour) of every cell row by row), floor and wall normalised."""
    gym, minigrid_env = _import()
    if not isinstance(env_id, str) or not _ENV_ID.match(env_id) or env_id not in gym.registry:
        raise MiniGridError(f"unknown MiniGrid environment {env_id!r} (ids look like "
                            "MiniGrid-FourRooms-v0)")
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**31:
        raise MiniGridError(f"the seed must be an integer 0..2**31-1, got {seed!r}")
    # MiniGrid's level generators print their retries ("Sampling rejected: ...") on stdout,
    # where they would land in the middle of a command's JSON lines: they go to stderr
    with warnings.catch_warnings(), contextlib.redirect_stdout(sys.stderr):
        warnings.simplefilter("ignore")
        try:
            env = gym.make(env_id)
        except Exception as exc:  # an environment that can't be made here is bad input
            raise MiniGridError(f"{env_id} can't be made here: {exc}") from None
        try:
            base = env.unwrapped
            if not isinstance(base, minigrid_env):
                raise MiniGridError(f"{env_id} is not a MiniGrid grid world")
            env.reset(seed=seed)
            g = base.grid
            if not (1 <= g.width <= MAX_SIDE and 1 <= g.height <= MAX_SIDE):
                raise MiniGridError(f"{env_id} is {g.height}x{g.width}; map sides are at "
                                    f"most {MAX_SIDE}")
            cells = []
            for j in range(g.height):
                for i in range(g.width):
                    o = g.get(i, j)
                    kind = "floor" if o is None or o.type in FLOOR_TYPES else o.type
                    if kind not in ("floor", "wall") and kind not in TYPES:
                        raise MiniGridError(f"{env_id} holds a {kind!r}, which no map can")
                    cells.append((kind, "" if kind in ("floor", "wall") else str(o.color)))
            return g.width, tuple(cells)
        finally:
            env.close()


def _cells(env_id: str, seed: int) -> tuple[tuple[str, str], ...]:
    return _layout(env_id, seed)[1]


def _width(env_id: str, seed: int) -> int:
    return _layout(env_id, seed)[0]


def _import() -> tuple[Any, type]:
    try:
        import gymnasium
        import minigrid  # noqa: F401 - registers the environments
        from minigrid.minigrid_env import MiniGridEnv
    except ImportError:
        raise MiniGridUnavailable(f"MiniGrid maps need the optional 'minigrid' extra: "
                                  f"{_INSTALL}") from None
    return gymnasium, MiniGridEnv


def _colour_order(colour: str) -> int:
    from minigrid.core.constants import COLOR_NAMES
    return COLOR_NAMES.index(colour) if colour in COLOR_NAMES else len(COLOR_NAMES)


def _hex(colour: str) -> str | None:
    from minigrid.core.constants import COLORS
    rgb = COLORS.get(colour)
    return None if rgb is None else "#" + "".join(f"{int(v):02x}" for v in rgb)
