"""The task-oriented navigation world: maps, region labels, subgoal events and replay.

Everything here follows DESIGN.md's domain rules to the letter: six objects, four actions
(a move off the grid stays put), a cell is the centre of a type-k region when its 3x3
neighbourhood lies inside the grid and holds more than six cells of that region's object,
and a state sequence emits a region's symbol when it enters a labelled cell from a cell
with a different label (or starts on one).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

OBJECTS: tuple[str, ...] = ("building", "grass", "tree", "rock", "barrel", "tile")
BUILDING, GRASS, TREE, ROCK, BARREL, TILE = range(6)
N_OBJECTS = len(OBJECTS)

#: Region type k is made of this object: R0 building, R1 tree, R2 barrel, R3 rock.
REGION_OBJECT: tuple[int, ...] = (BUILDING, TREE, BARREL, ROCK)
REGION_NAMES: tuple[str, ...] = tuple(OBJECTS[o] for o in REGION_OBJECT)
N_SYMBOLS = len(REGION_OBJECT)

ACTIONS: tuple[str, ...] = ("up", "down", "left", "right")
UP, DOWN, LEFT, RIGHT = range(4)
N_ACTIONS = len(ACTIONS)
DELTAS: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))

NO_LABEL = -1
REGION_THRESHOLD = 7  # "more than 6" of the object in the 3x3 neighbourhood

Cell = tuple[int, int]
Word = tuple[int, ...]


def compute_labels(grid: np.ndarray) -> np.ndarray:
    """Region label of every cell (``NO_LABEL`` where none), by the 3x3 majority rule."""
    h, w = grid.shape
    labels = np.full((h, w), NO_LABEL, dtype=np.int8)
    if h < 3 or w < 3:
        return labels
    for k, obj in enumerate(REGION_OBJECT):
        is_obj = (grid == obj).astype(np.int16)
        windows = np.lib.stride_tricks.sliding_window_view(is_obj, (3, 3))
        counts = windows.sum(axis=(2, 3))  # (h-2, w-2): centre (r+1, c+1)
        inner = labels[1:-1, 1:-1]
        inner[counts >= REGION_THRESHOLD] = k
    return labels


@dataclass(frozen=True, eq=False)
class GridMap:
    """An H x W grid of objects with an optional slip probability.

    With probability ``slip`` a move goes in a uniformly random *other* direction.
    """

    grid: np.ndarray
    slip: float = 0.0

    def __post_init__(self) -> None:
        grid = np.asarray(self.grid)
        if grid.ndim != 2 or grid.shape[0] < 1 or grid.shape[1] < 1:
            raise ValueError("a map is a non-empty 2-D grid")
        if not np.issubdtype(grid.dtype, np.integer):
            raise ValueError("map cells must be integer object ids")
        if grid.min() < 0 or grid.max() >= N_OBJECTS:
            raise ValueError(f"map cells must be object ids 0..{N_OBJECTS - 1}")
        if not 0.0 <= self.slip < 1.0:
            raise ValueError("slip probability must be in [0, 1)")
        grid = grid.astype(np.int8, copy=True)
        grid.setflags(write=False)
        object.__setattr__(self, "grid", grid)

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
        labels = compute_labels(self.grid)
        labels.setflags(write=False)
        return labels

    @cached_property
    def next_cell(self) -> np.ndarray:
        """Deterministic successor index of every (cell index, action): shape (H*W, 4)."""
        h, w = self.shape
        rows, cols = np.divmod(np.arange(h * w), w)
        out = np.empty((h * w, N_ACTIONS), dtype=np.int64)
        for a, (dr, dc) in enumerate(DELTAS):
            r2, c2 = rows + dr, cols + dc
            inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
            out[:, a] = np.where(inside, r2 * w + c2, rows * w + cols)
        out.setflags(write=False)
        return out

    @cached_property
    def fingerprint(self) -> bytes:
        """A digest of the grid and its shape: maps with equal grids have equal fingerprints
        (what a per-map cache is keyed by; the slip is not part of it)."""
        h = hashlib.blake2b(digest_size=16)
        h.update(np.asarray(self.grid.shape, dtype=np.int64).tobytes())
        h.update(np.ascontiguousarray(self.grid).tobytes())
        return h.digest()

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
        dr, dc = DELTAS[action]
        r, c = cell[0] + dr, cell[1] + dc
        if 0 <= r < self.height and 0 <= c < self.width:
            return (r, c)
        return cell

    def action_probabilities(self, action: int) -> np.ndarray:
        """Distribution over the direction actually taken when ``action`` is chosen."""
        p = np.full(N_ACTIONS, self.slip / (N_ACTIONS - 1))
        p[action] = 1.0 - self.slip
        return p

    def region_cells(self) -> dict[int, list[Cell]]:
        """Labelled cells by region type."""
        out: dict[int, list[Cell]] = {k: [] for k in range(N_SYMBOLS)}
        for r, c in zip(*np.nonzero(self.labels != NO_LABEL), strict=True):
            out[int(self.labels[r, c])].append((int(r), int(c)))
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


def parse_action(action: str | int) -> int:
    """An action by name or index; ValueError for anything else."""
    if isinstance(action, bool):
        raise ValueError(f"not an action: {action!r}")
    if isinstance(action, int | np.integer):
        if 0 <= action < N_ACTIONS:
            return int(action)
        raise ValueError(f"action index out of range: {action}")
    try:
        return ACTIONS.index(action)
    except ValueError:
        raise ValueError(
            f"unknown action {action!r}; expected one of {', '.join(ACTIONS)}"
        ) from None


@dataclass(frozen=True)
class Demonstration:
    """A demonstration as stored: start cell and action indices."""

    start: tuple[int, int]
    actions: tuple[int, ...]

    @classmethod
    def of(cls, start: Sequence[int], actions: Sequence[str | int]) -> Demonstration:
        return cls((int(start[0]), int(start[1])), tuple(parse_action(a) for a in actions))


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
    cur: Cell = (int(start[0]), int(start[1]))
    states = [cur]
    word: list[int] = []
    events: list[int | None] = []
    first = emits(world.labels, None, cur)
    if first is not None:
        word.append(first)
    for i, a in enumerate(actions):
        try:
            ai = parse_action(a)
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
        raise ReplayError(-1, f"the start cell emits {_sym(rep.word[0])}, but the word "
                          f"{'is empty' if not target else 'starts with ' + _sym(target[0])}")
    for i, ev in enumerate(rep.step_events):
        if ev is None:
            continue
        if ev >= len(target):
            raise ReplayError(i, f"entered region {_sym(rep.word[ev])} after the word was complete")
        if rep.word[ev] != target[ev]:
            raise ReplayError(
                i, f"entered region {_sym(rep.word[ev])} where the word expects {_sym(target[ev])} "
                f"(subgoal {ev + 1} of {len(target)})"
            )
    raise ReplayError(
        max(len(rep.step_events) - 1, 0),
        f"the demonstration ends after {len(rep.word)} of the word's {len(target)} subgoals",
    )


def _sym(k: int) -> str:
    if 0 <= k < N_SYMBOLS:
        return f"R{k} ({REGION_NAMES[k]})"
    return f"symbol {k} (no such region type)"
