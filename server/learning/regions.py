"""Which subgoal words a map can execute, from a small graph over its region components.

The cells of a map fall into components of equal label, connected by the world's moves (4 or
8; walls cut them, and a blocking cell is a component of its own that no move enters): *region components*
(labelled cells of one type) and *free components* (unlabelled cells). Inside a component
the agent moves without emitting anything, so by the event rule only the component walk
matters: entering a region component emits its type, whether from a free component or
directly from an adjacent region component (adjacent labelled cells of the *same* type are
one component, so a direct move between two components always changes the type), and leaving
a region for a free component emits nothing. A walk's event word is therefore the list of
types of the region components it enters, re-entries included, plus the start's own type when
it starts inside a region.

One event takes the agent from region component x to region component y exactly when y is
adjacent to x, or both touch a common free component (y == x is the re-entry "out to an
unlabelled cell and back in"). A word is executable iff the set of region components it can
have just entered stays non-empty: it starts as every component of the first symbol's type
(start inside one, or walk into it from a free component that touches it) and each further
symbol maps it through that relation. Sets are Python ints used as bitsets and each
(set, symbol) step is memoised, so a check costs one dictionary look-up per symbol.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from .world import NO_LABEL, GridMap


def components(world: GridMap) -> tuple[np.ndarray, np.ndarray, int]:
    """Component id of every cell (region components first, then free ones), the type of each
    region component, and the number of free components."""
    labels = world.flat_labels
    nxt = world.next_cell.tolist()
    lab = labels.tolist()
    n = world.n_cells
    comp = [-1] * n
    kinds: list[int] = []
    free_seeds: list[int] = []
    # region components get the low ids; free cells are gathered for a second pass
    for c0 in range(n):
        if comp[c0] >= 0:
            continue
        if lab[c0] == NO_LABEL:
            free_seeds.append(c0)
            continue
        _flood(c0, len(kinds), comp, lab, nxt)
        kinds.append(lab[c0])
    n_regions = len(kinds)
    n_free = 0
    for c0 in free_seeds:
        if comp[c0] < 0:
            _flood(c0, n_regions + n_free, comp, lab, nxt)
            n_free += 1
    return np.asarray(comp, dtype=np.int64), np.asarray(kinds, dtype=np.int64), n_free


def _flood(c0: int, cid: int, comp: list[int], lab: list[int], nxt: list[list[int]]) -> None:
    k = lab[c0]
    comp[c0] = cid
    queue = deque([c0])
    while queue:
        c = queue.popleft()
        for c2 in nxt[c]:
            if comp[c2] < 0 and lab[c2] == k:
                comp[c2] = cid
                queue.append(c2)


class RegionGraph:
    """Executability of subgoal words on one map (see the module docstring)."""

    def __init__(self, world: GridMap) -> None:
        comp, kinds, n_free = components(world)
        self.component = comp
        self.kinds = kinds
        self.n_free = n_free
        r = len(kinds)
        self.n_regions = r
        n_sym = world.n_symbols
        self.n_symbols = n_sym
        #: whether the empty word is executable: an unlabelled cell to stand on
        self.free_start = bool(((world.flat_labels == NO_LABEL)
                                & ~world.blocked.reshape(-1)).any())
        # adjacency between components: pairs (component of a cell, component of a neighbour)
        a = np.repeat(comp, world.n_actions)
        b = comp[world.next_cell.reshape(-1)]
        pairs = np.unique(np.stack([a, b], axis=1)[a != b], axis=0)
        region_region = np.zeros((r, r), dtype=bool)
        region_free = np.zeros((r, max(n_free, 1)), dtype=bool)
        rr = pairs[(pairs[:, 0] < r) & (pairs[:, 1] < r)]
        region_region[rr[:, 0], rr[:, 1]] = True
        rf = pairs[(pairs[:, 0] < r) & (pairs[:, 1] >= r)]
        region_free[rf[:, 0], rf[:, 1] - r] = True
        via_free = (region_free.astype(np.int32) @ region_free.T.astype(np.int32)) > 0
        reach = region_region | via_free
        #: first[a]: every region component of type a (bitset)
        self.first: tuple[int, ...] = tuple(_bits(np.nonzero(kinds == s)[0])
                                            for s in range(n_sym))
        #: follow[x][a]: region components of type a one event away from component x
        self.follow: tuple[tuple[int, ...], ...] = tuple(
            tuple(_bits(np.nonzero(reach[x] & (kinds == s))[0]) for s in range(n_sym))
            for x in range(r))
        self._steps: dict[tuple[int, int], int] = {}

    def after(self, word: Sequence[int]) -> int:
        """Bitset of the region components a walk with event word ``word`` can have just
        entered (0: no such walk; for the empty word, 0 too: use :meth:`executable`)."""
        if not word:
            return 0
        s = self._first(int(word[0]))
        for a in word[1:]:
            if not s:
                return 0
            s = self.step(s, int(a))
        return s

    def executable(self, word: Sequence[int]) -> bool:
        """Whether some state sequence from some start cell has event word exactly ``word``."""
        if len(word) == 0:
            return self.free_start
        return self.after(word) != 0

    def step(self, s: int, symbol: int) -> int:
        """The components reachable from set ``s`` by one event of type ``symbol``."""
        key = (s, symbol)
        hit = self._steps.get(key)
        if hit is not None:
            return hit
        out = 0
        if 0 <= symbol < self.n_symbols:
            rest = s
            while rest:
                low = rest & -rest
                out |= self.follow[low.bit_length() - 1][symbol]
                rest ^= low
        self._steps[key] = out
        return out

    def _first(self, symbol: int) -> int:
        return self.first[symbol] if 0 <= symbol < self.n_symbols else 0


def _bits(ids: np.ndarray) -> int:
    out = 0
    for i in ids.tolist():
        out |= 1 << i
    return out
