"""The reward bundle: a trained reward network as a file pair anyone can load (docs/bundle.md).

``reward.safetensors`` holds the network's weights (float32, the names of
:class:`~.reward_net.RewardNet`'s state dict); ``card.json`` says everything needed to use
them without this code: the world, how the network's input is laid out, the memory it was
trained with (the DFA, or a baseline's memory) as plain tables, gamma, the reward's range on
the training product and where it came from. :mod:`client.reward_bundle` reads it with
torch and safetensors alone.

The card's format is versioned (:data:`FORMAT_VERSION`); a change to what a field means, or a
new required field, is a new version, and the loader says which versions it reads.
"""

from __future__ import annotations

import functools
import importlib.metadata
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save as safetensors_save

from .dfa import DFA
from .product import DFA_ONE_HOT, Memory
from .reward_net import CONV_OUT, HIDDEN1, HIDDEN2, PATCH, RewardNet, neighbourhoods
from .world import GridMap

FORMAT = "atig-reward-bundle"
FORMAT_VERSION = 1
CARD_FILE = "card.json"
WEIGHTS_FILE = "reward.safetensors"

_MEMORY_TEXT = {
    "dfa": "one-hot of the DFA state (the index of its name in dfa.states), zero padded to "
           "width",
    "memoryless": "none: the network has no memory input (width 0)",
    "irl-ib": "a visited bit per region type: bit k is 1 once an event of symbol k happened "
              "(the start cell's own event included); memory state m has bit k = (m >> k) & 1",
}


@dataclass(frozen=True)
class Bundle:
    """A bundle in memory: the card (JSON-ready) and the safetensors bytes."""

    card: dict[str, Any]
    weights: bytes

    def write(self, directory: str | Path) -> Path:
        """Write ``card.json`` and ``reward.safetensors`` into ``directory`` (made if needed)."""
        import json

        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        (out / WEIGHTS_FILE).write_bytes(self.weights)
        (out / CARD_FILE).write_text(json.dumps(self.card, indent=2) + "\n")
        return out


@functools.cache
def code_version() -> str:
    """The package's version, and the source's git commit where it is a checkout."""
    try:
        version = importlib.metadata.version("atig")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - not installed
        version = "unknown"
    try:
        commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"],
                                cwd=Path(__file__).parent, capture_output=True, text=True,
                                timeout=5, check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):  # pragma: no cover - no git
        commit = ""
    return f"{version}+g{commit}" if commit else version


def memory_card(memory: Memory, dfa: DFA | None) -> dict[str, Any]:
    """The memory as tables: what the loader steps and what the network reads of it."""
    out: dict[str, Any] = {
        "kind": memory.kind,
        "width": memory.feature_dim,
        "features": _MEMORY_TEXT.get(memory.kind, memory.kind),
        "states": memory.n_states,
        "initial": int(memory.initial),
        "transitions": np.asarray(memory.transitions).astype(int).tolist(),
        "terminal": [bool(t) for t in memory.terminal],
        "feature_table": np.asarray(memory.features).astype(float).tolist(),
    }
    if dfa is None:
        out["instead_of_a_dfa"] = _MEMORY_TEXT.get(memory.kind, memory.kind)
    return out


def reward_range(net: RewardNet, world: GridMap, memory: Memory) -> tuple[float, float]:
    """min and max of R(s, m, a) over the training map's standable cells and live memory
    states (the reward at a terminal state never mattered in training)."""
    with torch.no_grad():
        table = net.table(neighbourhoods(world, net.fc1.weight.dtype),
                          torch.as_tensor(memory.features)).numpy()  # (M, S, A)
    live = ~np.asarray(memory.terminal, dtype=bool)
    cells = ~world.blocked.reshape(-1)
    part = table[live][:, cells] if live.any() else table[:, cells]
    return float(part.min()), float(part.max())


def make_bundle(world: GridMap, memory: Memory, dfa: DFA | None,
                net_state: Mapping[str, torch.Tensor], gamma: float,
                provenance: Mapping[str, Any]) -> Bundle:
    """The bundle of a trained network: ``world`` is its training map (the reward's range is
    measured there), ``memory`` the memory it was trained with (``dfa`` for a DFA memory)."""
    state = {k: v.detach().to(torch.float32).contiguous() for k, v in net_state.items()}
    with torch.random.fork_rng(devices=[]):
        net = RewardNet.from_state(memory.feature_dim, state)
    lo, hi = reward_range(net, world, memory)
    w = world.world
    card: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "weights": WEIGHTS_FILE,
        "world": w.to_json(),
        "world_fingerprint": w.fingerprint,
        "features": {
            "window": PATCH,
            "window_centre": "the agent's cell, at row 3, column 3 of the window",
            "objects": list(w.object_names),
            "encoding": "one-hot over the world's objects, channel k = object k "
                        "(tensor objects x 7 x 7, rows top to bottom)",
            "outside_map": "all zeros (every channel 0)",
            "moves": list(w.actions),
            "move_deltas": [list(d) for d in w.deltas],
            "memory_width": memory.feature_dim,
            "dfa_one_hot_width": memory.feature_dim if memory.kind == "dfa" else None,
            "dfa_one_hot_min_width": DFA_ONE_HOT,
            "action_encoding": "one-hot over the world's moves, in 'moves' order",
        },
        "network": {
            "architecture": f"window {w.n_objects}x7x7 -> conv 6 2x2 -> ReLU -> conv 8 2x2 -> "
                            f"ReLU -> flatten ({CONV_OUT}) -> concat [memory ({memory.feature_dim})"
                            f", action ({w.n_actions})] -> FC {HIDDEN1} -> ReLU -> FC {HIDDEN2} "
                            "-> ReLU -> FC 1",
            "input_order": ["conv features", "memory", "action"],
            "dtype": "float32",
            "tensors": {k: list(v.shape) for k, v in state.items()},
        },
        "memory": memory_card(memory, dfa),
        "dfa": dfa.to_json() if dfa is not None and memory.kind == "dfa" else None,
        "events": "a move into a labelled cell emits its symbol when the label differs from "
                  "the cell it came from (unlabelled counts as different); the start cell "
                  "emits its own label; the memory steps on each event",
        "episode_end": "a terminal memory state (an accepting DFA state) ends the episode",
        "gamma": float(gamma),
        "reward_range": [lo, hi],
        "provenance": {**provenance, "code_version": code_version()},
    }
    return Bundle(card, safetensors_save(state, metadata={"format": FORMAT,
                                                           "format_version": str(FORMAT_VERSION)}))
