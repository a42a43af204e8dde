"""The reference planner: shortest demonstrations of a word, and executability, by plain BFS.

This was the service's planner until the per-map structure of ``server.learning.regions``
and ``server.learning.planner`` replaced it; it is kept, unchanged, as the reference the
property tests and ``benchmarks/end_to_end.py`` compare the fast planner with.

A breadth-first search over (cell, subgoals done). Entering a cell that emits an event is
allowed only when the event is the word's next symbol, so every path found produces
exactly the word; the search stops the moment the last symbol is emitted (the task may be
complete then, and a demonstration ends there).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np

from server.learning.world import NO_LABEL, Cell, GridMap


def _initial_progress(labels: np.ndarray, cell_index: int, word: Sequence[int]) -> int | None:
    k = int(labels[cell_index])
    if k == NO_LABEL:
        return 0
    if word and word[0] == k:
        return 1
    return None


def plan(
    world: GridMap,
    word: Sequence[int],
    start: Cell | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[Cell, list[str]] | None:
    """A shortest (start cell, action names) whose event word is exactly ``word``.

    With ``start=None`` the best start cell over the whole map is chosen. ``rng`` breaks ties
    between equally short paths at random (otherwise the first in action order wins).
    Returns None when the word can't be realised (from that start); ValueError for a start
    cell off the map.
    """
    word = tuple(int(x) for x in word)
    if start is not None and (len(start) != 2 or not world.inside(start)):
        raise ValueError(f"start cell {list(start)} is not on the {world.height}x{world.width} map")
    starts = range(world.n_cells) if start is None else [world.index(start)]
    found = _bfs(world, word, starts, rng)
    if found is None:
        return None
    cells, actions = found
    return world.cell(cells[0]), [world.actions[a] for a in actions]


def executable(world: GridMap, word: Sequence[int]) -> bool:
    """Whether some state sequence from some start cell has event word exactly ``word``."""
    return _bfs(world, tuple(int(x) for x in word), range(world.n_cells), None) is not None


def _bfs(
    world: GridMap, word: tuple[int, ...], starts: Iterable[int], rng: np.random.Generator | None
) -> tuple[list[int], list[int]] | None:
    labels = world.flat_labels
    nxt = _moves(world)
    n = len(word)
    n_cells = world.n_cells
    # state id = progress * n_cells + cell
    parent: dict[int, tuple[int, int]] = {}
    queue: deque[int] = deque()
    start_list = list(starts)
    if rng is not None:
        rng.shuffle(start_list)
    blocked = world.blocked.reshape(-1)
    for c in start_list:
        if blocked[c]:
            continue
        i = _initial_progress(labels, c, word)
        if i is None:
            continue
        sid = i * n_cells + c
        if sid in parent:
            continue
        parent[sid] = (-1, -1)
        if i == n:
            return [c], []
        queue.append(sid)
    order = list(range(world.n_actions))
    while queue:
        sid = queue.popleft()
        i, c = divmod(sid, n_cells)
        if rng is not None:
            rng.shuffle(order)
        for a in order:
            c2 = nxt[c][a]
            k2 = int(labels[c2])
            if k2 != NO_LABEL and k2 != int(labels[c]):
                if i >= n or word[i] != k2:
                    continue
                i2 = i + 1
            else:
                i2 = i
            sid2 = i2 * n_cells + c2
            if sid2 in parent:
                continue
            parent[sid2] = (sid, a)
            if i2 == n:
                return _unwind(parent, sid2, n_cells)
            queue.append(sid2)
    return None


def _moves(world: GridMap) -> list[list[int]]:
    """Successor of every (cell, move), worked out cell by cell from the world's move deltas
    and its blocking objects (not from ``GridMap.next_cell``, which this checks)."""
    h, w = world.shape
    out = []
    for r in range(h):
        for c in range(w):
            row = []
            for dr, dc in world.world.deltas:
                r2, c2 = r + dr, c + dc
                ok = (0 <= r2 < h and 0 <= c2 < w and not world.world.blocking[world.grid[r2, c2]]
                      and not world.world.blocking[world.grid[r, c]])
                row.append(r2 * w + c2 if ok else r * w + c)
            out.append(row)
    return out


def _unwind(
    parent: dict[int, tuple[int, int]], sid: int, n_cells: int
) -> tuple[list[int], list[int]]:
    cells: list[int] = []
    actions: list[int] = []
    while True:
        prev, a = parent[sid]
        cells.append(sid % n_cells)
        if prev < 0:
            break
        actions.append(a)
        sid = prev
    cells.reverse()
    actions.reverse()
    return cells, actions
