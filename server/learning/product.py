"""The product of a map and a memory automaton (a task DFA, or a baseline's memory).

Z = S x M, indexed ``z = m * n_cells + s``. The memory moves only on subgoal events: a move
s -> s' that emits event e takes m to delta(m, e); any other move leaves it. Terminal
product states (an accepting DFA state) end the episode.

Transitions are stored as successor indices per *move actually taken* (Z x D, D the world's
4 or 8 moves) plus the D x D matrix of move probabilities per chosen action, so a slippery map
costs D gathers instead of one and no dense |Z| x |A| x |Z| tensor exists anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .dfa import DFA
from .world import NO_LABEL, GridMap


@dataclass(frozen=True, eq=False)
class Memory:
    """A finite memory over subgoal events, with the features the reward network sees."""

    #: transitions[m, e] = next memory state on event e
    transitions: np.ndarray
    #: terminal[m]: the episode ends on reaching m
    terminal: np.ndarray
    #: features[m] = the network's memory input (width 0 for the memoryless baseline)
    features: np.ndarray
    initial: int = 0
    kind: str = "dfa"

    @property
    def n_states(self) -> int:
        return int(self.transitions.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    def run(self, word) -> int:
        m = self.initial
        for e in word:
            m = int(self.transitions[m, e])
        return m


DFA_ONE_HOT = 10  # the paper pads the DFA one-hot to 10


def dfa_memory(dfa: DFA, width: int = DFA_ONE_HOT, terminal_accepting: bool = True) -> Memory:
    """The hypothesis DFA as memory: one-hot state (zero padded to ``width``, wider if needed)."""
    width = max(width, dfa.n_states)
    feats = np.zeros((dfa.n_states, width), dtype=np.float32)
    feats[np.arange(dfa.n_states), np.arange(dfa.n_states)] = 1.0
    term = dfa.accepting_mask if terminal_accepting else np.zeros(dfa.n_states, dtype=bool)
    return Memory(np.asarray(dfa.transitions), term, feats, dfa.initial, "dfa")


def memoryless(n_symbols: int) -> Memory:
    """The memoryless baseline: a single memory state, no memory input."""
    return Memory(np.zeros((1, n_symbols), dtype=np.int64), np.zeros(1, dtype=bool),
                  np.zeros((1, 0), dtype=np.float32), 0, "memoryless")


def visited_bits(n_symbols: int) -> Memory:
    """IRL-IB: a 'visited' bit per region type, set on events (4 bits, 16 memory states in
    the paper's world), the bits as input."""
    n = 1 << n_symbols
    t = np.array([[m | (1 << e) for e in range(n_symbols)] for m in range(n)], dtype=np.int64)
    feats = np.array([[(m >> e) & 1 for e in range(n_symbols)] for m in range(n)],
                     dtype=np.float32)
    return Memory(t, np.zeros(n, dtype=bool), feats, 0, "irl-ib")


@dataclass(frozen=True, eq=False)
class ProductMDP:
    world: GridMap
    memory: Memory

    @property
    def n_cells(self) -> int:
        return self.world.n_cells

    @property
    def n_states(self) -> int:
        return self.world.n_cells * self.memory.n_states

    @cached_property
    def cell_events(self) -> np.ndarray:
        """Event emitted by moving from cell s by move d (S x D), NO_LABEL if none."""
        labels = self.world.flat_labels.astype(np.int64)
        nxt = self.world.next_cell
        lab2 = labels[nxt]
        emit = (lab2 != NO_LABEL) & (lab2 != labels[:, None])
        return np.where(emit, lab2, NO_LABEL)

    @cached_property
    def next_state(self) -> np.ndarray:
        """Successor product state for each (z, move taken): Z x D, int64."""
        S, M = self.n_cells, self.memory.n_states
        nxt_cell = self.world.next_cell  # S x D
        ev = self.cell_events  # S x D
        m = np.arange(M)[:, None, None]
        m2 = np.where(ev[None] >= 0, self.memory.transitions[m, np.maximum(ev, 0)[None]], m)
        out = m2 * S + nxt_cell[None]
        return out.reshape(M * S, self.world.n_actions).astype(np.int64)

    @cached_property
    def direction_probs(self) -> np.ndarray:
        """P[a, d]: probability that choosing action a makes move d."""
        return np.stack([self.world.action_probabilities(a) for a in range(self.world.n_actions)])

    @property
    def deterministic(self) -> bool:
        return self.world.slip == 0.0

    @cached_property
    def terminal(self) -> np.ndarray:
        """Terminal mask over Z."""
        return np.repeat(self.memory.terminal, self.n_cells)

    def initial_state(self, cell_index: int) -> int:
        """z_0 for a start cell: the memory takes the start cell's event, if it has one."""
        k = int(self.world.flat_labels[cell_index])
        m = self.memory.initial
        if k != NO_LABEL:
            m = int(self.memory.transitions[m, k])
        return m * self.n_cells + int(cell_index)

    def initial_states(self, cells: np.ndarray) -> np.ndarray:
        k = self.world.flat_labels[cells].astype(np.int64)
        m0 = self.memory.initial
        m = np.where(k >= 0, self.memory.transitions[m0, np.maximum(k, 0)], m0)
        return m * self.n_cells + cells

    def project(self, start: tuple[int, int], actions: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """A demonstration as product (z, a) pairs, stopping at a terminal product state.

        Replays intended moves (a demonstration records what happened, so slips are not
        re-sampled); pairs taken in terminal states are dropped since the episode is over.
        """
        z = self.initial_state(self.world.index(start))
        zs, as_ = [], []
        term = self.terminal
        nxt = self.next_state
        for a in actions:
            if term[z]:
                break
            zs.append(z)
            as_.append(a)
            z = int(nxt[z, a])
        return np.asarray(zs, dtype=np.int64), np.asarray(as_, dtype=np.int64)
