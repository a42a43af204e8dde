"""Maps of a world: region labels, subgoal events and replay.

Everything here follows DESIGN.md's domain rules to the letter, for the map's world
(:mod:`.worlds`; the paper's by default): a move off the grid or into a blocking cell stays
put, cells are labelled by the world's rule (or given their labels outright), and a state
sequence emits a region's symbol when it enters a labelled cell from a cell with a different
label (or starts on one).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .worlds import NO_LABEL, PAPER, World

Cell = tuple[int, int]
Word = tuple[int, ...]

__all__ = ["NO_LABEL", "PAPER", "Cell", "Demonstration", "GridMap", "Replay", "ReplayError",
           "Word", "World", "check_demonstration", "emits", "event_word", "parse_action", "replay"]


@dataclass(frozen=True, eq=False)
class GridMap:
    """An H x W grid of the world's objects with an optional slip probability, and labels
    given outright (``NO_LABEL`` for none) where the map overrides the world's rule.

    With probability ``slip`` a move goes in a uniformly random *other* of the world's moves.
    """

    grid: np.ndarray
    slip: float = 0.0
    world: World = PAPER
    given_labels: np.ndarray | None = None

    def __post_init__(self) -> None:
        grid = np.asarray(self.grid)
        if grid.ndim != 2 or grid.shape[0] < 1 or grid.shape[1] < 1:
            raise ValueError("a map is a non-empty 2-D grid")
        if not np.issubdtype(grid.dtype, np.integer):
            raise ValueError("map cells must be integer object ids")
        n = self.world.n_objects
        if grid.min() < 0 or grid.max() >= n:
            raise ValueError(f"map cells must be object ids 0..{n - 1}")
        if not 0.0 <= self.slip < 1.0:
            raise ValueError("slip probability must be in [0, 1)")
        grid = grid.astype(np.int8, copy=True)
        grid.setflags(write=False)
        object.__setattr__(self, "grid", grid)
        if self.blocked.all():
            raise ValueError("every cell of the map blocks")
        if self.given_labels is not None:
            object.__setattr__(self, "given_labels", self._check_labels(self.given_labels))

    def _check_labels(self, given: np.ndarray) -> np.ndarray:
        labels = np.asarray(given)
        if labels.shape != self.grid.shape:
            raise ValueError(f"labels must be {self.height}x{self.width} like the grid")
        if not np.issubdtype(labels.dtype, np.integer):
            raise ValueError("labels must be region symbols (integers) or null")
        bad = (labels != NO_LABEL) & ((labels < 0) | (labels >= self.world.n_symbols))
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise ValueError(f"label {int(labels[r, c])} at ({r}, {c}) is not a symbol of the "
                             f"world (0..{self.world.n_symbols - 1})")
        walls = (labels != NO_LABEL) & self.blocked
        if walls.any():
            r, c = np.argwhere(walls)[0]
            raise ValueError(f"cell ({r}, {c}) blocks and can't carry a label")
        out = labels.astype(np.int8, copy=True)
        out.setflags(write=False)
        return out

    @cached_property
    def blocked(self) -> np.ndarray:
        """Whether each cell's object blocks movement (H x W, read-only)."""
        b = self.world.blocking[self.grid]
        b.setflags(write=False)
        return b

    @property
    def n_actions(self) -> int:
        return self.world.n_actions

    @property
    def n_symbols(self) -> int:
        return self.world.n_symbols

    @property
    def actions(self) -> tuple[str, ...]:
        return self.world.actions

    @property
    def height(self) -> int:
        return int(self.grid.shape[0])

    @property
    def width(self) -> int:
        return int(self.grid.shape[1])

    @property
    def n_cells(self) -> int:
        return self.height * self.width

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @cached_property
    def labels(self) -> np.ndarray:
        labels = (self.world.compute_labels(self.grid) if self.given_labels is None
                  else self.given_labels.copy())
        labels.setflags(write=False)
        return labels

    @cached_property
    def next_cell(self) -> np.ndarray:
        """Deterministic successor index of every (cell index, move): shape (H*W, moves).

        A move off the grid or into a blocking cell stays put; a blocking cell (where nothing
        ever stands) has every move stay put, so no move leads out of it either.
        """
        h, w = self.shape
        rows, cols = np.divmod(np.arange(h * w), w)
        blocked = self.blocked.reshape(-1)
        here = rows * w + cols
        out = np.empty((h * w, self.n_actions), dtype=np.int64)
        for a, (dr, dc) in enumerate(self.world.deltas):
            r2, c2 = rows + dr, cols + dc
            inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
            target = np.where(inside, r2 * w + c2, here)
            out[:, a] = np.where(blocked[target] | blocked, here, target)
        out.setflags(write=False)
        return out

    @cached_property
    def fingerprint(self) -> bytes:
        """A digest of the grid, its shape, its world and any given labels: maps with equal
        contents have equal fingerprints (what a per-map cache is keyed by; the slip is not
        part of it)."""
        h = hashlib.blake2b(digest_size=16)
        h.update(np.asarray(self.grid.shape, dtype=np.int64).tobytes())
        h.update(np.ascontiguousarray(self.grid).tobytes())
        if not self.world.is_paper:
            h.update(self.world.fingerprint.encode())
        if self.given_labels is not None:
            h.update(b"labels")
            h.update(np.ascontiguousarray(self.given_labels).tobytes())
        return h.digest()

    def standable(self, cell: Sequence[int]) -> bool:
        """On the map and not blocking: where a demonstration or rollout may start."""
        return self.inside(cell) and not bool(self.blocked[int(cell[0]), int(cell[1])])

    @cached_property
    def flat_labels(self) -> np.ndarray:
        return self.labels.reshape(-1)

    def inside(self, cell: Sequence[int]) -> bool:
        return 0 <= cell[0] < self.height and 0 <= cell[1] < self.width

    def index(self, cell: Cell) -> int:
        return cell[0] * self.width + cell[1]

    def cell(self, index: int) -> Cell:
        r, c = divmod(int(index), self.width)
        return (r, c)

    def label(self, cell: Cell) -> int | None:
        k = int(self.labels[cell])
        return None if k == NO_LABEL else k

    def step(self, cell: Cell, action: int) -> Cell:
        """The intended (non-slipping) move."""
        return self.cell(int(self.next_cell[self.index(cell), action]))

    def action_probabilities(self, action: int) -> np.ndarray:
        """Distribution over the move actually taken when ``action`` is chosen."""
        n = self.n_actions
        p = np.full(n, self.slip / (n - 1))
        p[action] = 1.0 - self.slip
        return p

    def region_cells(self) -> dict[int, list[Cell]]:
        """Labelled cells by region type."""
        out: dict[int, list[Cell]] = {k: [] for k in range(self.n_symbols)}
        for r, c in zip(*np.nonzero(self.labels != NO_LABEL), strict=True):
            out[int(self.labels[r, c])].append((int(r), int(c)))
        return out

    @classmethod
    def from_json(cls, m: dict) -> GridMap:
        """A map as ``GET /api/maps/{id}`` shows it: grid, world, slip, and its labels (kept
        as given only where they differ from the world's rule)."""
        world = World.from_json(m.get("world"))
        grid = np.asarray(m["grid"], dtype=np.int64)
        out = cls(grid, slip=float(m.get("slip") or 0.0), world=world)
        labels = m.get("labels")
        if labels is not None:
            given = np.asarray([[NO_LABEL if k is None else k for k in row] for row in labels],
                               dtype=np.int64)
            if given.shape != out.labels.shape or (given != out.labels).any():
                out = cls(grid, slip=out.slip, world=world, given_labels=given)
        return out

    def to_lists(self) -> list[list[int]]:
        return self.grid.astype(int).tolist()

    def labels_lists(self) -> list[list[int | None]]:
        return [[None if k == NO_LABEL else int(k) for k in row] for row in self.labels]


def emits(labels: np.ndarray, prev: Cell | None, cur: Cell) -> int | None:
    """The event of entering ``cur`` from ``prev`` (``prev=None`` at t=0), if any."""
    k = int(labels[cur])
    if k == NO_LABEL:
        return None
    if prev is not None and int(labels[prev]) == k:
        return None
    return k


def event_word(world: GridMap, states: Sequence[Cell]) -> Word:
    """The subgoal word of a state sequence s_0..s_n."""
    word: list[int] = []
    prev: Cell | None = None
    for s in states:
        e = emits(world.labels, prev, s)
        if e is not None:
            word.append(e)
        prev = s
    return tuple(word)


def parse_action(action: str | int, world: World = PAPER) -> int:
    """One of the world's moves by name or index; ValueError for anything else."""
    if isinstance(action, bool):
        raise ValueError(f"not an action: {action!r}")
    if isinstance(action, int | np.integer):
        if 0 <= action < world.n_actions:
            return int(action)
        raise ValueError(f"action index out of range: {action}")
    try:
        return world.actions.index(action)
    except ValueError:
        raise ValueError(
            f"unknown action {action!r}; expected one of {', '.join(world.actions)}"
        ) from None


@dataclass(frozen=True)
class Demonstration:
    """A demonstration as stored: start cell and action indices."""

    start: tuple[int, int]
    actions: tuple[int, ...]

    @classmethod
    def of(cls, start: Sequence[int], actions: Sequence[str | int],
           world: World = PAPER) -> Demonstration:
        return cls((int(start[0]), int(start[1])), tuple(parse_action(a, world) for a in actions))


@dataclass(frozen=True)
class Replay:
    states: tuple[Cell, ...]
    word: Word
    #: Index into ``word`` of each step's event (None where a step emitted nothing).
    step_events: tuple[int | None, ...]


class ReplayError(ValueError):
    """A demonstration that does not replay; ``step`` is the 0-based action index (-1: start)."""

    def __init__(self, step: int, reason: str) -> None:
        super().__init__(f"step {step}: {reason}" if step >= 0 else reason)
        self.step = step
        self.reason = reason


def replay(world: GridMap, start: Sequence[int], actions: Sequence[str | int]) -> Replay:
    """Replay a demonstration with intended moves, raising ReplayError where it goes wrong."""
    if len(start) != 2 or not world.inside(start):
        raise ReplayError(
            -1, f"start cell {list(start)} is not on the {world.height}x{world.width} map"
        )
    if not world.standable(start):
        obj = world.world.objects[int(world.grid[int(start[0]), int(start[1])])].name
        raise ReplayError(-1, f"start cell {list(start)} holds {obj}, which blocks")
    cur: Cell = (int(start[0]), int(start[1]))
    states = [cur]
    word: list[int] = []
    events: list[int | None] = []
    first = emits(world.labels, None, cur)
    if first is not None:
        word.append(first)
    for i, a in enumerate(actions):
        try:
            ai = parse_action(a, world.world)
        except ValueError as exc:
            raise ReplayError(i, str(exc)) from None
        nxt = world.step(cur, ai)
        e = emits(world.labels, cur, nxt)
        if e is not None:
            events.append(len(word))
            word.append(e)
        else:
            events.append(None)
        states.append(nxt)
        cur = nxt
    return Replay(tuple(states), tuple(word), tuple(events))


def check_demonstration(
    world: GridMap, start: Sequence[int], actions: Sequence[str | int], word: Sequence[int] | None
) -> Replay:
    """Replay and check that the demonstration's event word is exactly ``word``.

    ``word=None`` (a free demonstration) accepts any word. The error names the first step
    at which the produced events leave the word, or says the word was left unfinished.
    """
    rep = replay(world, start, actions)
    if word is None:
        return rep
    target = tuple(int(x) for x in word)
    if rep.word == target:
        return rep
    # locate the first divergence
    if rep.states and emits(world.labels, None, rep.states[0]) is not None and (
        not target or target[0] != rep.word[0]
    ):
        raise ReplayError(-1, f"the start cell emits {_sym(world, rep.word[0])}, but the word "
                          f"{'is empty' if not target else 'starts with ' + _sym(world, target[0])}")
    for i, ev in enumerate(rep.step_events):
        if ev is None:
            continue
        if ev >= len(target):
            raise ReplayError(i, f"entered region {_sym(world, rep.word[ev])} after the word was complete")
        if rep.word[ev] != target[ev]:
            raise ReplayError(
                i, f"entered region {_sym(world, rep.word[ev])} where the word expects "
                f"{_sym(world, target[ev])} "
                f"(subgoal {ev + 1} of {len(target)})"
            )
    raise ReplayError(
        max(len(rep.step_events) - 1, 0),
        f"the demonstration ends after {len(rep.word)} of the word's {len(target)} subgoals",
    )


def _sym(world: GridMap, k: int) -> str:
    return world.world.symbol_name(k)
