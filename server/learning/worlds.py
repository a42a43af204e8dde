"""What a world is: the objects its cells hold, which of them block, its region types (the
task's alphabet) and how cells get their labels, and its moves (DESIGN.md, "Worlds").

A :class:`World` is plain data, carried by every map (:class:`~.world.GridMap`); each layer
of the learning core reads the alphabet, the moves and the object count from it. The
paper's world (:data:`PAPER`) is the default and is built from the same definition as any
other: six objects, none blocking, four region types labelled by the 3x3 majority rule, and
four moves. Its JSON is what ``GET /api/maps/{id}`` returns under ``world``; its fingerprint
(a hash of the canonical JSON of everything learning depends on: names, ``blocks``, the
region objects, the labelling and the moves; not the colours) tells maps of one world apart
from another's.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

#: every move a world may have, in DESIGN.md's order: a 4-move world has the first four
MOVE_NAMES: tuple[str, ...] = ("up", "down", "left", "right",
                               "up-left", "up-right", "down-left", "down-right")
MOVE_DELTAS: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1),
                                            (-1, -1), (-1, 1), (1, -1), (1, 1))
LABELLINGS = ("majority", "cell")
MIN_OBJECTS, MAX_OBJECTS = 2, 16
MIN_REGIONS, MAX_REGIONS = 1, 8
MAX_NAME = 40
NO_LABEL = -1
#: the majority rule: a centre's 3x3 neighbourhood holds at least this many of the object
MAJORITY = 7
_COLOUR = re.compile(r"^#[0-9a-fA-F]{6}$")


class WorldError(ValueError):
    """A world definition that breaks DESIGN.md's rules."""


@dataclass(frozen=True)
class WorldObject:
    name: str
    blocks: bool = False
    colour: str | None = None


@dataclass(frozen=True)
class RegionType:
    name: str
    #: index of the object this region type is made of
    object: int
    colour: str | None = None


@dataclass(frozen=True, eq=False)
class World:
    objects: tuple[WorldObject, ...]
    regions: tuple[RegionType, ...]
    labelling: str = "majority"
    moves: int = 4

    def __post_init__(self) -> None:
        _check(self)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, World) and other.fingerprint == self.fingerprint

    def __hash__(self) -> int:
        return hash(self.fingerprint)

    # -- what the layers read ---------------------------------------------------------------
    @property
    def n_objects(self) -> int:
        return len(self.objects)

    @property
    def n_symbols(self) -> int:
        """The size of the task's alphabet {0, ..., N-1}."""
        return len(self.regions)

    @property
    def n_actions(self) -> int:
        return self.moves

    @cached_property
    def actions(self) -> tuple[str, ...]:
        return MOVE_NAMES[: self.moves]

    @cached_property
    def deltas(self) -> tuple[tuple[int, int], ...]:
        return MOVE_DELTAS[: self.moves]

    @cached_property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    @cached_property
    def region_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.regions)

    @cached_property
    def region_object(self) -> tuple[int, ...]:
        return tuple(r.object for r in self.regions)

    @cached_property
    def blocking(self) -> np.ndarray:
        """``blocking[o]``: whether object o blocks movement (read-only)."""
        b = np.array([o.blocks for o in self.objects], dtype=bool)
        b.setflags(write=False)
        return b

    @property
    def has_walls(self) -> bool:
        return bool(self.blocking.any())

    @cached_property
    def short_names(self) -> tuple[str, ...]:
        """Edge labels of DFA drawings: the region names (``R0`` ... ``R3`` in the paper's
        world, as its figures have them)."""
        if self.is_paper:
            return tuple(f"R{k}" for k in range(self.n_symbols))
        return self.region_names

    def symbol_name(self, k: int) -> str:
        """``R0 (building)``; ``symbol k (no such region type)`` outside the alphabet."""
        if 0 <= k < self.n_symbols:
            return f"R{k} ({self.regions[k].name})"
        return f"symbol {k} (no such region type)"

    def symbol(self, key: str | int) -> int:
        """A task file's symbol key (a region name, or an index) as a symbol; ValueError else."""
        if isinstance(key, str) and key in self.region_names:
            return self.region_names.index(key)
        try:
            k = int(key)
        except (TypeError, ValueError):
            raise ValueError(f"{key!r} is not a region of this world (its regions: "
                             f"{', '.join(self.region_names)})") from None
        if not 0 <= k < self.n_symbols or isinstance(key, bool):
            raise ValueError(f"symbol {key!r} is not in this world's alphabet 0..{self.n_symbols - 1}")
        return k

    def compute_labels(self, grid: np.ndarray) -> np.ndarray:
        """Region label of every cell (``NO_LABEL`` where none) by the world's labelling rule;
        a blocking cell never has one."""
        grid = np.asarray(grid)
        h, w = grid.shape
        labels = np.full((h, w), NO_LABEL, dtype=np.int8)
        if self.labelling == "cell":
            for k, obj in enumerate(self.region_object):
                labels[grid == obj] = k
        elif h >= 3 and w >= 3:
            for k, obj in enumerate(self.region_object):
                is_obj = (grid == obj).astype(np.int16)
                windows = np.lib.stride_tricks.sliding_window_view(is_obj, (3, 3))
                counts = windows.sum(axis=(2, 3))  # (h-2, w-2): centre (r+1, c+1)
                labels[1:-1, 1:-1][counts >= MAJORITY] = k
        labels[self.blocking[grid]] = NO_LABEL
        return labels

    # -- JSON -------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The world as ``GET /api/maps/{id}`` shows it (region objects by name)."""
        return {
            "objects": [_drop_none({"name": o.name, "blocks": o.blocks, "colour": o.colour})
                        for o in self.objects],
            "regions": [_drop_none({"name": r.name, "object": self.objects[r.object].name,
                                    "colour": r.colour}) for r in self.regions],
            "labelling": self.labelling,
            "moves": self.moves,
        }

    @cached_property
    def canonical(self) -> str:
        """Canonical JSON of what learning depends on (colours left out)."""
        data = {"objects": [{"name": o.name, "blocks": o.blocks} for o in self.objects],
                "regions": [{"name": r.name, "object": r.object} for r in self.regions],
                "labelling": self.labelling, "moves": self.moves}
        return json.dumps(data, sort_keys=True, separators=(",", ":"))

    @cached_property
    def fingerprint(self) -> str:
        return hashlib.sha256(self.canonical.encode()).hexdigest()[:32]

    @property
    def is_paper(self) -> bool:
        return self.fingerprint == PAPER.fingerprint

    @classmethod
    def from_json(cls, data: Any) -> World:
        """A world from its JSON (or ``"paper"``, or None for the paper's); WorldError for
        anything DESIGN.md's rules refuse."""
        if data is None or data == "paper":
            return PAPER
        if isinstance(data, World):
            return data
        if not isinstance(data, Mapping):
            raise WorldError("a world is \"paper\" or an object with objects, regions, "
                             "labelling and moves")
        unknown = set(data) - {"objects", "regions", "labelling", "moves", "fingerprint"}
        if unknown:
            raise WorldError(f"unknown world field(s): {', '.join(sorted(unknown))}")
        objs = data.get("objects")
        if not isinstance(objs, list) or not all(isinstance(o, Mapping) for o in objs):
            raise WorldError("world 'objects' must be a list of {\"name\", \"blocks\"?, \"colour\"?}")
        objects = tuple(WorldObject(_text(o.get("name"), "object name"),
                                    _flag(o.get("blocks", False)), o.get("colour"))
                        for o in objs)
        names = [o.name for o in objects]
        regs = data.get("regions")
        if not isinstance(regs, list) or not all(isinstance(r, Mapping) for r in regs):
            raise WorldError("world 'regions' must be a list of {\"name\", \"object\", \"colour\"?}")
        regions = []
        for r in regs:
            obj = r.get("object")
            if isinstance(obj, str) and obj in names:
                idx = names.index(obj)
            elif isinstance(obj, int) and not isinstance(obj, bool) and 0 <= obj < len(names):
                idx = obj
            else:
                raise WorldError(f"region {r.get('name')!r}: object {obj!r} is not one of the "
                                 "world's objects")
            regions.append(RegionType(_text(r.get("name"), "region name"), idx, r.get("colour")))
        moves = data.get("moves", 4)
        labelling = data.get("labelling", "majority")
        world = cls(objects, tuple(regions), labelling, moves)  # type: ignore[arg-type]
        given = data.get("fingerprint")
        if given is not None and given != world.fingerprint:
            raise WorldError(f"fingerprint {given!r} is not this world's ({world.fingerprint})")
        return world


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


def _text(v: Any, what: str) -> str:
    if not isinstance(v, str):
        raise WorldError(f"each {what} must be a string")
    return v


def _flag(v: Any) -> bool:
    if not isinstance(v, bool):
        raise WorldError("'blocks' must be true or false")
    return v


def _is_integer(name: str) -> bool:
    try:
        int(name)
    except ValueError:
        return False
    return True


def _check(w: World) -> None:
    if not MIN_OBJECTS <= len(w.objects) <= MAX_OBJECTS:
        raise WorldError(f"a world has {MIN_OBJECTS} to {MAX_OBJECTS} objects, got {len(w.objects)}")
    if not MIN_REGIONS <= len(w.regions) <= MAX_REGIONS:
        raise WorldError(f"a world has {MIN_REGIONS} to {MAX_REGIONS} region types, "
                         f"got {len(w.regions)}")
    for kind, items in (("object", w.objects), ("region", w.regions)):
        seen: set[str] = set()
        for it in items:
            if not it.name.strip() or len(it.name) > MAX_NAME:
                raise WorldError(f"{kind} names are 1 to {MAX_NAME} characters, got {it.name!r}")
            if _is_integer(it.name):
                raise WorldError(f"{kind} name {it.name!r} is an integer; names must not be")
            if it.name in seen:
                raise WorldError(f"{kind} name {it.name!r} appears twice")
            seen.add(it.name)
            if it.colour is not None and (not isinstance(it.colour, str)
                                          or not _COLOUR.match(it.colour)):
                raise WorldError(f"{kind} {it.name!r}: colour must be #rrggbb, got {it.colour!r}")
    used: set[int] = set()
    for r in w.regions:
        if not 0 <= r.object < len(w.objects):
            raise WorldError(f"region {r.name!r}: no object {r.object}")
        if r.object in used:
            raise WorldError(f"region {r.name!r}: object {w.objects[r.object].name!r} makes "
                             "another region type already")
        if w.objects[r.object].blocks:
            raise WorldError(f"region {r.name!r}: object {w.objects[r.object].name!r} blocks")
        used.add(r.object)
    if w.labelling not in LABELLINGS:
        raise WorldError(f"labelling must be one of {', '.join(LABELLINGS)}, got {w.labelling!r}")
    if w.moves not in (4, 8) or isinstance(w.moves, bool):
        raise WorldError(f"moves must be 4 or 8, got {w.moves!r}")
    if all(o.blocks for o in w.objects):
        raise WorldError("every object blocks: the agent could stand nowhere")


def _paper() -> World:
    """The paper's world: ``building=0, grass=1, tree=2, rock=3, barrel=4, tile=5``, none
    blocking; R0 building, R1 tree, R2 barrel, R3 rock by the 3x3 majority rule; 4 moves."""
    fills = ("#e6e0f6", "#eef4e6", "#d6ecdc", "#dde6f1", "#f8ead4", "#f2efe9")
    names = ("building", "grass", "tree", "rock", "barrel", "tile")
    objects = tuple(WorldObject(n, False, c) for n, c in zip(names, fills, strict=True))
    regions = tuple(RegionType(names[o], o, c) for o, c in
                    ((0, "#7c5cd6"), (2, "#13875f"), (4, "#d9780b"), (3, "#2f6db5")))
    return World(objects, regions, "majority", 4)


PAPER = _paper()
