"""Load an ATIG-DIRL reward bundle and use the learned reward R(s, q, a) on any map of its world.

Needs only numpy, torch and safetensors, and imports nothing else of the project: copy this one
file next to your code and it works there too. A bundle is a directory with ``card.json`` and
``reward.safetensors`` (``atig export JOB DIR``; docs/bundle.md describes the format).

    bundle = load("bundle")                       # BundleFormatError if it can't be read
    m = bundle.map(grid)                           # any grid of the bundle's world
    R = bundle.reward_table(m)                     # (memory states, H, W, moves)
    q = bundle.start_memory(m, (r, c))             # the DFA state after the start cell
    (r, c), e = m.move((r, c), a)                  # a move: where it leads, what it emits
    q = bundle.step_memory(q, e)                   # track q as the agent moves
    policy = bundle.soft_policy(m)                 # soft value iteration with R, gamma
    V, Q = bundle.soft_values(m)                   # its values

The network is rebuilt exactly as trained (same parameter names as the service's): the 7x7
window around the agent, one-hot over the world's objects (all zeros off the map) -> conv 6
2x2 -> ReLU -> conv 8 2x2 -> ReLU -> flatten (200) -> [memory features | move one-hot] ->
214 -> ReLU -> 50 -> ReLU -> 1.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn

FORMAT = "atig-reward-bundle"
#: the card format versions this loader reads
SUPPORTED_VERSIONS = (1,)
CARD_FILE = "card.json"
NO_LABEL = -1
WINDOW = 7
MAJORITY = 7  # a 3x3 neighbourhood with at least this many of a region's object is its centre
MOVE_DELTAS = {"up": (-1, 0), "down": (1, 0), "left": (0, -1), "right": (0, 1),
               "up-left": (-1, -1), "up-right": (-1, 1), "down-left": (1, -1), "down-right": (1, 1)}

__all__ = ["BundleFormatError", "BundleMap", "RewardBundle", "RewardNetwork", "load",
           "read_card"]


class BundleFormatError(ValueError):
    """A directory or card this loader can't read, and why."""


def read_card(card: dict[str, Any]) -> dict[str, Any]:
    """``card`` when it is a bundle card of a version this loader reads; BundleFormatError
    saying why not otherwise."""
    if not isinstance(card, dict):
        raise BundleFormatError("a bundle card is a JSON object")
    if "state_dict_pt_base64" in card:
        raise BundleFormatError(
            "this is the model response of ATIG-DIRL before reward bundles (a base64 torch.save "
            "state dict, no card); export the job again: atig export JOB DIR")
    if card.get("format") != FORMAT:
        raise BundleFormatError(f"not an ATIG-DIRL reward bundle card (format {card.get('format')!r},"
                                f" expected {FORMAT!r})")
    version = card.get("format_version")
    if version not in SUPPORTED_VERSIONS:
        newest = max(SUPPORTED_VERSIONS)
        why = ("written by a newer ATIG-DIRL; update this loader"
               if isinstance(version, int) and version > newest else "not a version there ever was")
        raise BundleFormatError(f"bundle format version {version!r}: {why} (this loader reads "
                                f"version{'s' if len(SUPPORTED_VERSIONS) > 1 else ''} "
                                f"{', '.join(map(str, SUPPORTED_VERSIONS))})")
    for key in ("world", "features", "memory", "gamma", "weights"):
        if key not in card:
            raise BundleFormatError(f"the card has no {key!r}")
    return card


class RewardNetwork(nn.Module):
    """The paper's reward network (parameter names as in the bundle's weights)."""

    def __init__(self, n_objects: int, memory_width: int, n_moves: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(n_objects, 6, kernel_size=2), nn.ReLU(),
                                  nn.Conv2d(6, 8, kernel_size=2), nn.ReLU(), nn.Flatten())
        self.fc1 = nn.Linear(8 * (WINDOW - 2) ** 2 + memory_width + n_moves, 214)
        self.fc2 = nn.Linear(214, 50)
        self.out = nn.Linear(50, 1)

    def forward(self, window: torch.Tensor, memory: torch.Tensor, move: torch.Tensor) -> torch.Tensor:
        """R for a batch: window (N, objects, 7, 7), memory features (N, width), move one-hot
        (N, moves) -> (N,)."""
        x = torch.cat([self.conv(window), memory, move], dim=1)
        return self.out(torch.relu(self.fc2(torch.relu(self.fc1(x))))).squeeze(1)


@dataclass(frozen=True, eq=False)
class BundleMap:
    """A map of the bundle's world: its grid, labels, and where each move leads."""

    grid: np.ndarray  # (H, W) object indices
    labels: np.ndarray  # (H, W) region symbol, NO_LABEL for none
    blocked: np.ndarray  # (H, W) bool
    deltas: tuple[tuple[int, int], ...]
    slip: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.grid.shape[0]), int(self.grid.shape[1]))

    @property
    def n_cells(self) -> int:
        return int(self.grid.size)

    @property
    def n_moves(self) -> int:
        return len(self.deltas)

    @cached_property
    def next_cell(self) -> np.ndarray:
        """(H*W, moves): the cell index a move leads to (off the map or into a blocking cell:
        where it was)."""
        h, w = self.shape
        rows, cols = np.divmod(np.arange(h * w), w)
        here = rows * w + cols
        blocked = self.blocked.reshape(-1)
        out = np.empty((h * w, self.n_moves), dtype=np.int64)
        for a, (dr, dc) in enumerate(self.deltas):
            r2, c2 = rows + dr, cols + dc
            inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
            target = np.where(inside, r2 * w + c2, here)
            out[:, a] = np.where(blocked[target] | blocked, here, target)
        return out

    @cached_property
    def events(self) -> np.ndarray:
        """(H*W, moves): the symbol a move emits, NO_LABEL where none."""
        lab = self.labels.reshape(-1).astype(np.int64)
        to = lab[self.next_cell]
        return np.where((to != NO_LABEL) & (to != lab[:, None]), to, NO_LABEL)

    def move_probabilities(self, move: int) -> np.ndarray:
        """The move actually made when ``move`` is chosen: the slip goes to a uniformly
        random other move."""
        p = np.full(self.n_moves, self.slip / (self.n_moves - 1))
        p[move] = 1.0 - self.slip
        return p

    def move(self, cell: Sequence[int], move: int) -> tuple[tuple[int, int], int | None]:
        """Where the intended ``move`` from ``cell`` leads, and the symbol it emits (or None)."""
        s = int(cell[0]) * self.shape[1] + int(cell[1])
        s2, e = int(self.next_cell[s, move]), int(self.events[s, move])
        return divmod(s2, self.shape[1]), None if e == NO_LABEL else e


class RewardBundle:
    """A loaded bundle: the card, the network, the world's rules and the memory (DFA)."""

    def __init__(self, card: dict[str, Any], state: dict[str, torch.Tensor]) -> None:
        self.card = read_card(card)
        world = card["world"]
        self.object_names: tuple[str, ...] = tuple(o["name"] for o in world["objects"])
        self.blocking = np.array([bool(o.get("blocks", False)) for o in world["objects"]])
        self.region_names: tuple[str, ...] = tuple(r["name"] for r in world["regions"])
        self.region_objects = tuple(self.object_names.index(r["object"]) for r in world["regions"])
        self.labelling: str = world.get("labelling", "majority")
        self.moves: tuple[str, ...] = tuple(card["features"]["moves"])
        self.deltas = tuple(MOVE_DELTAS[m] for m in self.moves)
        mem = card["memory"]
        self.memory_kind: str = mem["kind"]
        self.transitions = np.asarray(mem["transitions"], dtype=np.int64)  # (M, symbols)
        self.terminal = np.asarray(mem["terminal"], dtype=bool)
        self.features = np.asarray(mem["feature_table"], dtype=np.float32).reshape(
            len(self.terminal), int(mem["width"]))
        self.initial: int = int(mem["initial"])
        self.dfa: dict[str, Any] | None = card.get("dfa")
        self.gamma = float(card["gamma"])
        self.reward_range: tuple[float, float] = tuple(card.get("reward_range") or (0.0, 0.0))
        self.net = RewardNetwork(len(self.object_names), self.features.shape[1], len(self.moves))
        try:
            self.net.load_state_dict(state)
        except RuntimeError as exc:
            raise BundleFormatError(f"the weights don't fit the card: {exc}") from None
        self.net.eval()

    # -- the memory (the DFA, or a baseline's) ------------------------------------------------
    @property
    def n_memory(self) -> int:
        """Memory states: the DFA's states, in the order of ``dfa["states"]``."""
        return len(self.terminal)

    @property
    def n_symbols(self) -> int:
        return len(self.region_names)

    def state_name(self, q: int) -> str:
        return self.dfa["states"][q] if self.dfa else str(q)

    def step_memory(self, q: int, event: int | None) -> int:
        """The memory state after ``event`` (a region symbol; None: no event, no step)."""
        return q if event is None or event == NO_LABEL else int(self.transitions[q, event])

    def start_memory(self, m: BundleMap, cell: Sequence[int]) -> int:
        """q_0 for an episode starting on ``cell``: the start cell's own label is an event."""
        return self.step_memory(self.initial, int(m.labels[int(cell[0]), int(cell[1])]))

    def accepts(self, q: int) -> bool:
        """Whether q ends the episode (an accepting DFA state)."""
        return bool(self.terminal[q])

    # -- maps ----------------------------------------------------------------------------------
    def map(self, grid: Any, labels: Any = None, slip: float = 0.0) -> BundleMap:
        """A map of this bundle's world: ``grid`` (H x W object indices, or a ``GET
        /api/maps/{id}`` body with ``grid``, ``labels``, ``slip``), its labels by the world's
        rule unless given (None for no label)."""
        if isinstance(grid, dict):
            return self.map(grid["grid"], grid.get("labels"), float(grid.get("slip") or 0.0))
        g = np.asarray(grid, dtype=np.int64)
        if g.ndim != 2 or g.size == 0 or g.min() < 0 or g.max() >= len(self.object_names):
            raise ValueError(f"a map is a non-empty H x W grid of object indices "
                             f"0..{len(self.object_names) - 1}")
        if labels is None:
            lab = self.labels_of(g)
        else:
            lab = np.asarray([[NO_LABEL if k is None else int(k) for k in row] for row in labels],
                             dtype=np.int64)
            if lab.shape != g.shape:
                raise ValueError("labels must have the grid's shape")
        return BundleMap(g, lab, self.blocking[g], self.deltas, float(slip))

    def labels_of(self, grid: np.ndarray) -> np.ndarray:
        """Each cell's region label by the world's rule (``majority``: the centre of a 3x3
        block inside the grid with 7 or more of the region's object; ``cell``: every cell of
        the region's object); blocking cells have none."""
        h, w = grid.shape
        labels = np.full((h, w), NO_LABEL, dtype=np.int64)
        for k, obj in enumerate(self.region_objects):
            if self.labelling == "cell":
                labels[grid == obj] = k
            elif h >= 3 and w >= 3:
                win = np.lib.stride_tricks.sliding_window_view((grid == obj).astype(np.int16), (3, 3))
                labels[1:-1, 1:-1][win.sum(axis=(2, 3)) >= MAJORITY] = k
        labels[self.blocking[grid]] = NO_LABEL
        return labels

    def windows(self, m: BundleMap) -> torch.Tensor:
        """The network's view of every cell, row-major: (H*W, objects, 7, 7), one-hot, zeros
        off the map."""
        r = WINDOW // 2
        h, w = m.shape
        padded = np.full((h + 2 * r, w + 2 * r), -1, dtype=np.int64)
        padded[r:r + h, r:r + w] = m.grid
        onehot = np.stack([padded == o for o in range(len(self.object_names))]).astype(np.float32)
        win = np.lib.stride_tricks.sliding_window_view(onehot, (WINDOW, WINDOW), axis=(1, 2))
        return torch.from_numpy(np.ascontiguousarray(win.transpose(1, 2, 0, 3, 4)).reshape(
            h * w, len(self.object_names), WINDOW, WINDOW))

    # -- the reward ------------------------------------------------------------------------------
    def reward_table(self, m: BundleMap) -> np.ndarray:
        """R(s, q, a) for every memory state, cell and move: (M, H, W, moves), float32."""
        h, w = m.shape
        n, nm = h * w, len(self.moves)
        with torch.no_grad():
            conv = self.net.conv(self.windows(m))  # (S, 200), once per cell
            eye = torch.eye(nm)
            out = np.empty((self.n_memory, n, nm), dtype=np.float32)
            for q in range(self.n_memory):
                mem = torch.from_numpy(self.features[q]).expand(n, -1)
                for a in range(nm):
                    x = torch.cat([conv, mem, eye[a].expand(n, -1)], dim=1)
                    out[q, :, a] = self.net.out(torch.relu(self.net.fc2(torch.relu(
                        self.net.fc1(x))))).squeeze(1).numpy()
        return out.reshape(self.n_memory, h, w, nm)

    def reward(self, m: BundleMap, cell: Sequence[int], q: int, move: int) -> float:
        """R(s, q, a) of one state and move."""
        s = int(cell[0]) * m.shape[1] + int(cell[1])
        with torch.no_grad():
            return float(self.net(self.windows(m)[s:s + 1], torch.from_numpy(self.features[q:q + 1]),
                                  torch.eye(len(self.moves))[move:move + 1])[0])

    def soft_values(self, m: BundleMap, tol: float = 1e-5, max_iter: int = 100_000,
                    table: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Soft value iteration with the learned reward on ``m``, as the service plans:
        Q = R + gamma E[V(next)], V = logsumexp Q, V = 0 at terminal memory states. Returns V
        (M, H*W) and Q (M, H*W, moves)."""
        R = (self.reward_table(m) if table is None else table).reshape(self.n_memory, m.n_cells, -1)
        R = R.astype(np.float64)
        nxt, ev = m.next_cell, m.events
        q_next = np.where(ev[None] >= 0, self.transitions[:, np.maximum(ev, 0)],
                          np.arange(self.n_memory)[:, None, None])  # (M, S, D)
        flat_next = q_next * m.n_cells + nxt[None]  # (M, S, D) successor product index
        P = np.stack([m.move_probabilities(a) for a in range(m.n_moves)])  # (A, D)
        live = ~self.terminal
        V = np.zeros(self.n_memory * m.n_cells)
        Q = R
        for _ in range(max_iter):
            EV = V[flat_next] @ P.T  # (M, S, A): expected V after each chosen move
            Q = R + self.gamma * EV
            top = Q.max(axis=2, keepdims=True)
            V_new = (top[..., 0] + np.log(np.exp(Q - top).sum(axis=2))) * live[:, None]
            V_new = V_new.reshape(-1)
            done = np.abs(V_new - V).max() < tol
            V = V_new
            if done:
                break
        return V.reshape(self.n_memory, m.n_cells), Q

    def soft_policy(self, m: BundleMap, tol: float = 1e-5, max_iter: int = 100_000,
                    table: np.ndarray | None = None) -> np.ndarray:
        """The soft-optimal policy of the learned reward on ``m`` (:meth:`soft_values`):
        (M, H*W, moves) action probabilities, uniform at terminal memory states."""
        _, Q = self.soft_values(m, tol, max_iter, table)
        pol = np.exp(Q - Q.max(axis=2, keepdims=True))
        pol /= pol.sum(axis=2, keepdims=True)
        pol[self.terminal] = 1.0 / m.n_moves
        return pol


def load(directory: str | Path) -> RewardBundle:
    """The bundle in ``directory`` (``card.json`` and the weights file it names)."""
    path = Path(directory)
    try:
        card = json.loads((path / CARD_FILE).read_text())
    except FileNotFoundError:
        raise BundleFormatError(f"no {CARD_FILE} in {path}") from None
    except json.JSONDecodeError as exc:
        raise BundleFormatError(f"{path / CARD_FILE} is not JSON: {exc}") from None
    card = read_card(card)
    weights = path / card["weights"]
    if not weights.is_file():
        raise BundleFormatError(f"the card names {card['weights']!r}, which is not in {path}")
    return RewardBundle(card, load_file(str(weights)))
