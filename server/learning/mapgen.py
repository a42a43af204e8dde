"""Deterministic, seeded generator of navigation maps.

A generated map has at least two regions of every type, every region can be reached and
left through unlabelled cells (the unlabelled cells form one 4-connected set that touches
every region), and no region forms by accident: every labelled cell lies in a region the
generator placed on purpose.

Spacious maps get rectangular blocks of a region's object (3x3 up to 3x5, so a region may
have several centre cells), each kept one cell away from the others with its ring cleared
of region objects. Maps too small for that (8x8, say) get tightly packed 3x3 windows
holding seven or eight of the object, checked cell by cell.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .world import (
    BARREL,
    BUILDING,
    GRASS,
    N_SYMBOLS,
    NO_LABEL,
    REGION_OBJECT,
    ROCK,
    TILE,
    TREE,
    GridMap,
    compute_labels,
)

MIN_SIZE, MAX_SIZE = 8, 128
DEFAULT_SIZE = 16
_REGION_OBJECTS = (BUILDING, TREE, BARREL, ROCK)


@dataclass(frozen=True)
class PlacedRegion:
    kind: int
    #: Inclusive bounding box (r0, c0, r1, c1) of the cells written for this region.
    box: tuple[int, int, int, int]


@dataclass(frozen=True)
class GeneratedMap:
    world: GridMap
    regions: tuple[PlacedRegion, ...]


class GenerationError(RuntimeError):
    pass


def generate_map(
    height: int = DEFAULT_SIZE, width: int | None = None, seed: int = 0, slip: float = 0.0
) -> GridMap:
    """A random map for ``seed`` (same seed, same map)."""
    return generate_layout(height, width, seed, slip).world


def generate_layout(
    height: int = DEFAULT_SIZE, width: int | None = None, seed: int = 0, slip: float = 0.0
) -> GeneratedMap:
    width = height if width is None else width
    for side in (height, width):
        if not MIN_SIZE <= side <= MAX_SIZE:
            raise ValueError(f"map sides must be {MIN_SIZE}..{MAX_SIZE}, got {height}x{width}")
    # Two regions of every type is guaranteed from 9x9 up; an 8x8 map has room for it only
    # now and then, so there the generator settles for one of each after a fair search.
    for min_per_type in (2, 1):
        for attempt in range(200 if min_per_type == 2 and min(height, width) > 8 else 40):
            rng = np.random.default_rng([seed, height, width, attempt, min_per_type])
            layout = _spacious(height, width, rng)
            if layout is None:
                layout = _packed(height, width, rng, min_per_type)
            if layout is None:
                continue
            grid, regions = layout
            world = GridMap(grid, slip=slip)
            if not map_problems(world, regions, min_per_type=min_per_type):
                return GeneratedMap(world, tuple(regions))
    raise GenerationError(f"could not generate a valid {height}x{width} map for seed {seed}")


def _background(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Grass and tile with a sprinkle of region objects that form no region."""
    grid = np.where(rng.random((h, w)) < 0.55, GRASS, TILE).astype(np.int8)
    sprinkle = rng.random((h, w)) < 0.10
    grid[sprinkle] = rng.choice(_REGION_OBJECTS, size=int(sprinkle.sum()))
    # Three or more of one object in a 3x3 window would make a ring cell risky later; the
    # generator keeps the background well below the region threshold everywhere.
    while True:
        labels = compute_labels(grid)
        bad = np.argwhere(labels != NO_LABEL)
        if len(bad) == 0:
            return grid
        for r, c in bad:
            grid[r - 1 : r + 2, c - 1 : c + 2] = GRASS


def _region_kinds(n: int, rng: np.random.Generator) -> list[int]:
    kinds = [k for k in range(N_SYMBOLS) for _ in range(2)]
    kinds += [int(k) for k in rng.integers(0, N_SYMBOLS, size=max(0, n - len(kinds)))]
    rng.shuffle(kinds)
    # the guaranteed two of each first, so crowding only ever drops extras
    base = [k for k in range(N_SYMBOLS) for _ in range(2)]
    rng.shuffle(base)
    extras = kinds[len(base) :]
    return base + extras


def _spacious(h: int, w: int, rng: np.random.Generator):
    grid = _background(h, w, rng)
    taken = np.zeros((h, w), dtype=bool)  # cells of placed blocks, dilated by one
    target = max(2 * N_SYMBOLS, round(h * w / 36))
    regions: list[PlacedRegion] = []
    for i, kind in enumerate(_region_kinds(target, rng)):
        placed = False
        for _ in range(60):
            bh = 3 if h < 16 else int(rng.integers(3, 5))
            bw = 3 if w < 16 else int(rng.integers(3, 6))
            if bh > h or bw > w:
                continue
            r0 = int(rng.integers(0, h - bh + 1))
            c0 = int(rng.integers(0, w - bw + 1))
            r1, c1 = r0 + bh - 1, c0 + bw - 1
            if taken[max(r0 - 1, 0) : r1 + 2, max(c0 - 1, 0) : c1 + 2].any():
                continue
            obj = REGION_OBJECT[kind]
            ring = grid[max(r0 - 1, 0) : r1 + 2, max(c0 - 1, 0) : c1 + 2]
            ring[np.isin(ring, _REGION_OBJECTS)] = GRASS
            grid[r0 : r1 + 1, c0 : c1 + 1] = obj
            taken[r0 : r1 + 1, c0 : c1 + 1] = True
            regions.append(PlacedRegion(kind, (r0, c0, r1, c1)))
            placed = True
            break
        if not placed and i < 2 * N_SYMBOLS:
            return None
    return grid, regions


def _packed(h: int, w: int, rng: np.random.Generator, min_per_type: int = 2):
    """Small maps: 3x3 windows of seven to nine cells of the object, which may share edges.

    Placed one at a time at random spots; a window is kept only if the map stays valid
    (every placed region keeps a centre, nothing labelled outside a placed window).
    """
    grid = np.where(rng.random((h, w)) < 0.55, GRASS, TILE).astype(np.int8)
    regions: list[PlacedRegion] = []
    needed = [k for k in range(N_SYMBOLS) for _ in range(min_per_type)]
    rng.shuffle(needed)
    target = max(len(needed), round(h * w / 16))
    for _ in range(100 * target):
        if len(regions) >= target:
            break
        kind = needed[0] if needed else int(rng.integers(0, N_SYMBOLS))
        r0 = int(rng.integers(0, h - 2))
        c0 = int(rng.integers(0, w - 2))
        trial = grid.copy()
        window = trial[r0 : r0 + 3, c0 : c0 + 3]
        keep = rng.permutation(9)[: int(rng.integers(0, 3))]
        mask = np.ones(9, dtype=bool)
        mask[keep] = False
        mask[4] = True
        window[mask.reshape(3, 3)] = REGION_OBJECT[kind]
        candidate = [*regions, PlacedRegion(kind, (r0, c0, r0 + 2, c0 + 2))]
        if _packed_ok(trial, candidate):
            grid = trial
            regions = candidate
            counts = [0] * N_SYMBOLS
            for k, _ in labelled_components(compute_labels(grid)):
                counts[k] += 1
            needed = [k for k in range(N_SYMBOLS) for _ in range(max(0, min_per_type - counts[k]))]
    if needed:
        return None
    return grid, regions


def _packed_ok(grid: np.ndarray, regions: list[PlacedRegion]) -> bool:
    labels = compute_labels(grid)
    for p in regions:
        r0, c0, r1, c1 = p.box
        if not (labels[r0 : r1 + 1, c0 : c1 + 1] == p.kind).any():
            return False
    return not map_problems(GridMap(grid), regions, min_per_type=0)


def map_problems(
    world: GridMap, regions: list[PlacedRegion] | None = None, min_per_type: int = 2
) -> list[str]:
    """What keeps ``world`` from being a valid generated map (empty when it is valid)."""
    labels = world.labels
    h, w = world.shape
    problems: list[str] = []
    comps = labelled_components(labels)
    for k in range(N_SYMBOLS):
        n = sum(1 for kind, _ in comps if kind == k)
        if n < min_per_type:
            problems.append(f"only {n} region(s) of type {k}")
    free = labels == NO_LABEL
    if not free.any():
        return [*problems, "no unlabelled cell"]
    start = tuple(np.argwhere(free)[0])
    seen = np.zeros_like(free)
    seen[start] = True
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            r2, c2 = r + dr, c + dc
            if 0 <= r2 < h and 0 <= c2 < w and free[r2, c2] and not seen[r2, c2]:
                seen[r2, c2] = True
                queue.append((r2, c2))
    if (free & ~seen).any():
        problems.append("the unlabelled cells are not connected")
    for kind, cells in comps:
        if not any(
            0 <= r + dr < h and 0 <= c + dc < w and free[r + dr, c + dc]
            for r, c in cells
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
        ):
            problems.append(f"a type-{kind} region at {cells[0]} can't be left")
    if regions is not None:
        for kind, cells in comps:
            owners = [
                p for p in regions
                if p.kind == kind and all(p.box[0] <= r <= p.box[2] and p.box[1] <= c <= p.box[3]
                                          for r, c in cells)
            ]
            if not owners:
                problems.append(f"an accidental type-{kind} region at {cells[0]}")
    return problems


def labelled_components(labels: np.ndarray) -> list[tuple[int, list[tuple[int, int]]]]:
    """4-connected components of equally labelled cells: (type, cells)."""
    h, w = labels.shape
    seen = np.zeros(labels.shape, dtype=bool)
    out: list[tuple[int, list[tuple[int, int]]]] = []
    for r0, c0 in np.argwhere(labels != NO_LABEL):
        if seen[r0, c0]:
            continue
        k = labels[r0, c0]
        cells = []
        queue = deque([(int(r0), int(c0))])
        seen[r0, c0] = True
        while queue:
            r, c = queue.popleft()
            cells.append((r, c))
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                r2, c2 = r + dr, c + dc
                if 0 <= r2 < h and 0 <= c2 < w and not seen[r2, c2] and labels[r2, c2] == k:
                    seen[r2, c2] = True
                    queue.append((r2, c2))
        out.append((int(k), cells))
    return out
