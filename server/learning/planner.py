"""Shortest demonstrations that realise a subgoal word, and executability of words.

Executability is a walk over the map's region-component graph (:mod:`.regions`), without
touching cells. A demonstration needs cells: for a word w the planner computes, for every
progress i and cell c, D_i(c), the fewest actions that take the agent from c with the first
i symbols of w emitted to the moment the last one is emitted, entering a labelled cell only
where that emits nothing or emits w[i] (so every path realises exactly w). Layer i depends
only on the suffix w[i:]: it is a breadth-first search backwards over the map's event-free
moves from many sources at once, each move that emits w[i] seeding its cell with 1 + D_{i+1}
of the cell it enters (D_{len w} = 0). It runs vectorised, one frontier per distance, and is
cached per suffix. A plan walks down D from its start cell: an action that lowers the cost by
one is on a shortest path (ties: the first in action order, or random with ``rng``). The
search ends the moment the last symbol is emitted (the task may be complete then, and a
demonstration ends there).

The structure is per map and cached by the map's contents, so the several ``GridMap``
objects a service builds for one stored map share it. ``testkit/planner_reference.py`` keeps the
plain BFS this replaced; the tests hold the two to the same answers.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from threading import Lock

import numpy as np

from .regions import RegionGraph
from .world import NO_LABEL, Cell, GridMap, Word

INF = 2**30  # "can't": larger than any path, and INF + 1 still fits int32
_CACHE_BYTES = 16 * 2**20  # cost-to-go tables kept per map (at most _MAPS_KEPT maps)
_MAPS_KEPT = 8


class MapPlanner:
    """Everything the planner precomputes for one map."""

    def __init__(self, world: GridMap) -> None:
        self.graph = RegionGraph(world)
        self.n_cells = world.n_cells
        self.n_actions = world.n_actions
        self.blocked = world.blocked.reshape(-1)
        labels = world.flat_labels.astype(np.int64)
        nxt = world.next_cell
        self.labels = labels
        self.next_cell = nxt
        lab2 = labels[nxt]
        #: event of each (cell, action), NO_LABEL for none
        self.emit = np.where((lab2 != NO_LABEL) & (lab2 != labels[:, None]), lab2, NO_LABEL)
        # the cells p with an event-free move into c, as (c, a) -> p or -1: p = next[c, a] (the
        # moves are symmetric, walls included: the opposite move takes p back to c, and a
        # blocking cell moves nowhere) when entering c from p emits nothing
        here = labels[:, None]
        quiet = (nxt != np.arange(self.n_cells)[:, None]) & ((here == NO_LABEL) | (lab2 == here))
        self.quiet_pred = np.where(quiet, nxt, -1)
        self._tables: OrderedDict[Word, np.ndarray] = OrderedDict()
        self._max_tables = max(16, _CACHE_BYTES // (4 * self.n_cells))
        self._lock = Lock()

    # -- cost-to-go tables ------------------------------------------------------------------
    def layers(self, word: Word) -> list[np.ndarray]:
        """D_0 .. D_{n-1} for ``word`` (see the module docstring), int32 with INF for "can't"."""
        out: list[np.ndarray] = [None] * len(word)  # type: ignore[list-item]
        after: np.ndarray | None = None
        for i in range(len(word) - 1, -1, -1):
            key = word[i:]
            with self._lock:
                d = self._tables.get(key)
                if d is not None:
                    self._tables.move_to_end(key)
            if d is None:
                d = self._layer(word[i], after)
                with self._lock:
                    self._tables[key] = d
                    while len(self._tables) > self._max_tables:
                        self._tables.popitem(last=False)
            out[i] = d
            after = d
        return out

    def _layer(self, symbol: int, after: np.ndarray | None) -> np.ndarray:
        seeds = np.full(self.n_cells, INF, dtype=np.int64)
        for a in range(self.n_actions):
            m = self.emit[:, a] == symbol
            if m.any():
                v = 1 if after is None else after[self.next_cell[m, a]].astype(np.int64) + 1
                seeds[m] = np.minimum(seeds[m], v)
        return self._spread(np.minimum(seeds, INF)).astype(np.int32)

    def _spread(self, seeds: np.ndarray) -> np.ndarray:
        """Shortest distances by event-free moves to sources with costs ``seeds`` (Dial's
        buckets: each distance t's frontier is expanded once, sources join at their cost)."""
        d = seeds.copy()
        src = np.nonzero(seeds < INF)[0]
        if not len(src):
            return d
        src = src[np.argsort(seeds[src], kind="stable")]
        vals = seeds[src]
        k, t = 0, int(vals[0])
        frontier = src[:0]
        pred = self.quiet_pred
        while True:
            j = int(np.searchsorted(vals, t, side="right"))
            if j > k:
                joining = src[k:j]
                joining = joining[d[joining] == t]
                frontier = np.concatenate([frontier, joining])
                k = j
            if not len(frontier):
                if k >= len(vals):
                    return d
                t = int(vals[k])
                continue
            cand = pred[frontier].reshape(-1)
            cand = cand[cand >= 0]
            cand = cand[d[cand] > t + 1]
            if len(cand):
                cand = np.unique(cand)
                d[cand] = t + 1
            frontier = cand
            t += 1

    # -- plans ------------------------------------------------------------------------------
    def start_costs(self, word: Word, layers: list[np.ndarray]) -> np.ndarray:
        """Fewest actions to realise ``word`` from each start cell (INF: impossible)."""
        labels = self.labels
        if not word:
            return np.where((labels == NO_LABEL) & ~self.blocked, 0, INF)
        after_first = layers[1] if len(word) > 1 else np.zeros(self.n_cells, dtype=np.int32)
        return np.where(self.blocked, INF, np.where(labels == NO_LABEL, layers[0],
                        np.where(labels == word[0], after_first, INF)))

    def start_cost(self, word: Word, layers: list[np.ndarray], c: int) -> int:
        """:meth:`start_costs` of one cell."""
        k = int(self.labels[c])
        if self.blocked[c]:
            return INF
        if k == NO_LABEL:
            return int(layers[0][c]) if word else 0
        if word and k == word[0]:
            return int(layers[1][c]) if len(word) > 1 else 0
        return INF

    def descend(self, word: Word, layers: list[np.ndarray], c: int,
                rng: np.random.Generator | None) -> list[int]:
        """Actions of a shortest realisation of ``word`` from cell ``c`` (one must exist)."""
        n = len(word)
        i = 0 if self.labels[c] == NO_LABEL else 1
        nxt = self.next_cell
        emit = self.emit
        actions: list[int] = []
        order = range(self.n_actions)
        while i < n:
            here = int(layers[i][c])
            for a in (order if rng is None else rng.permutation(self.n_actions).tolist()):
                c2 = int(nxt[c, a])
                e = int(emit[c, a])
                if e == NO_LABEL:
                    i2 = i
                elif e == word[i]:
                    i2 = i + 1
                else:
                    continue
                if (0 if i2 == n else int(layers[i2][c2])) == here - 1:
                    break
            else:  # pragma: no cover - D is a shortest-path table
                raise AssertionError("no action lowers the cost to go")
            actions.append(a)
            c, i = c2, i2
        return actions


_maps: OrderedDict[bytes, MapPlanner] = OrderedDict()
_maps_lock = Lock()


def planner_for(world: GridMap) -> MapPlanner:
    """The map's planner structure, built once per map contents (a few maps are kept)."""
    key = world.fingerprint
    with _maps_lock:
        hit = _maps.get(key)
        if hit is not None:
            _maps.move_to_end(key)
            return hit
    built = MapPlanner(world)
    with _maps_lock:
        hit = _maps.setdefault(key, built)
        _maps.move_to_end(key)
        while len(_maps) > _MAPS_KEPT:
            _maps.popitem(last=False)
    return hit


def plan(
    world: GridMap,
    word: Sequence[int],
    start: Cell | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[Cell, list[str]] | None:
    """A shortest (start cell, action names) whose event word is exactly ``word``.

    With ``start=None`` the best start cell over the whole map is chosen. ``rng`` breaks ties
    between equally short paths (and best start cells) at random; otherwise the first in
    action (and cell) order wins. Returns None when the word can't be realised (from that
    start); ValueError for a start cell off the map.
    """
    word = tuple(int(x) for x in word)
    if start is not None and (len(start) != 2 or not world.inside(start)):
        raise ValueError(f"start cell {list(start)} is not on the {world.height}x{world.width} map")
    mp = planner_for(world)
    if not mp.graph.executable(word):
        return None
    layers = mp.layers(word)
    if start is not None:
        c = world.index((int(start[0]), int(start[1])))
        if mp.start_cost(word, layers, c) >= INF:
            return None
    else:
        costs = mp.start_costs(word, layers)
        best = np.flatnonzero(costs == costs.min())
        c = int(best[0] if rng is None else rng.choice(best))
    actions = mp.descend(word, layers, c, rng)
    return world.cell(c), [world.actions[a] for a in actions]


def executable(world: GridMap, word: Sequence[int]) -> bool:
    """Whether some state sequence from some start cell has event word exactly ``word``."""
    return planner_for(world).graph.executable(tuple(int(x) for x in word))
