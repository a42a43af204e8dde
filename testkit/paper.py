"""The paper's world by name, for tests: every value here is read off
:data:`server.learning.worlds.PAPER`, the one definition of that world."""

from __future__ import annotations

import numpy as np

from server.learning.worlds import PAPER

OBJECTS = PAPER.object_names
BUILDING, GRASS, TREE, ROCK, BARREL, TILE = (
    OBJECTS.index(n) for n in ("building", "grass", "tree", "rock", "barrel", "tile"))
N_OBJECTS = PAPER.n_objects
REGION_OBJECT = PAPER.region_object
REGION_NAMES = PAPER.region_names
N_SYMBOLS = PAPER.n_symbols
ACTIONS = PAPER.actions
N_ACTIONS = PAPER.n_actions
DELTAS = PAPER.deltas
UP, DOWN, LEFT, RIGHT = (ACTIONS.index(n) for n in ("up", "down", "left", "right"))


def compute_labels(grid: np.ndarray) -> np.ndarray:
    """The paper's 3x3 majority labels of ``grid``."""
    return PAPER.compute_labels(grid)
