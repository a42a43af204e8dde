"""Deterministic, seeded generator of navigation maps of a world (the paper's by default).

A generated map has at least two regions of every type, every region can be reached and
left through unlabelled cells (the unlabelled cells one can stand on form one set connected
by the world's moves that touches every region), and no region forms by accident: every
labelled cell lies in a region the generator placed on purpose. The floor is the world's
objects that neither block nor make a region; a world with blocking objects gets straight
wall segments (:data:`WALL_SHARE` of the cells), each kept only while everything stays
reachable.

Spacious maps get rectangular blocks of a region's object (3x3 up to 3x5, so a region may
have several centre cells), each kept one cell away from the others with its ring cleared
of region objects. Maps too small for that (8x8, say) get tightly packed 3x3 windows
holding seven or eight of the object, checked cell by cell.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .world import NO_LABEL, PAPER, GridMap, World

MIN_SIZE, MAX_SIZE = 8, 128
DEFAULT_SIZE = 16
#: share of a walled world's cells the generator makes walls (where reachability allows)
WALL_SHARE = 0.2


@dataclass(frozen=True)
class _Palette:
    """The objects the generator draws with, for one world."""

    world: World
    #: floor objects (neither blocking nor a region's), the first also clears rings
    floor: tuple[int, ...]
    #: the region types' objects, by symbol
    region: tuple[int, ...]
    wall: int | None

    @classmethod
    def of(cls, world: World) -> _Palette:
        regions = world.region_object
        floor = tuple(o for o in range(world.n_objects)
                      if o not in regions and not world.blocking[o])
        if not floor:
            raise GenerationError("the world needs an object that neither blocks nor makes a "
                                  "region, for the floor")
        walls = np.flatnonzero(world.blocking)
        return cls(world, floor, regions, int(walls[0]) if len(walls) else None)

    @property
    def n(self) -> int:
        return len(self.region)

    def labels(self, grid: np.ndarray) -> np.ndarray:
        return self.world.compute_labels(grid)

    def floor_grid(self, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
        u = rng.random((h, w))
        if len(self.floor) == 1:
            return np.full((h, w), self.floor[0], dtype=np.int8)
        if len(self.floor) == 2:
            return np.where(u < 0.55, *self.floor).astype(np.int8)
        return np.asarray(self.floor, dtype=np.int8)[
            np.minimum((u * len(self.floor)).astype(np.int64), len(self.floor) - 1)]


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
    height: int = DEFAULT_SIZE, width: int | None = None, seed: int = 0, slip: float = 0.0,
    world: World = PAPER,
) -> GridMap:
    """A random map of ``world`` for ``seed`` (same seed, same map)."""
    return generate_layout(height, width, seed, slip, world).world


def generate_layout(
    height: int = DEFAULT_SIZE, width: int | None = None, seed: int = 0, slip: float = 0.0,
    world: World = PAPER,
) -> GeneratedMap:
    width = height if width is None else width
    pal = _Palette.of(world)
    for side in (height, width):
        if not MIN_SIZE <= side <= MAX_SIZE:
            raise ValueError(f"map sides must be {MIN_SIZE}..{MAX_SIZE}, got {height}x{width}")
    # Two regions of every type is guaranteed from 9x9 up; an 8x8 map has room for it only
    # now and then, so there the generator settles for one of each after a fair search.
    for min_per_type in (2, 1):
        for attempt in range(200 if min_per_type == 2 and min(height, width) > 8 else 40):
            rng = np.random.default_rng([seed, height, width, attempt, min_per_type])
            layout = _spacious(pal, height, width, rng)
            if layout is None:
                layout = _packed(pal, height, width, rng, min_per_type)
            if layout is None:
                continue
            grid, regions = layout
            if pal.wall is not None:
                grid = _walls(pal, grid, rng)
            gm = GridMap(grid, slip=slip, world=world)
            if not map_problems(gm, regions, min_per_type=min_per_type):
                return GeneratedMap(gm, tuple(regions))
    raise GenerationError(f"could not generate a valid {height}x{width} map for seed {seed}")


def _background(pal: _Palette, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Floor with a sprinkle of region objects that form no region (under the majority
    rule; where every cell of a region's object is a region, no sprinkle)."""
    grid = pal.floor_grid(h, w, rng)
    if pal.world.labelling == "cell":
        return grid
    sprinkle = rng.random((h, w)) < 0.10
    grid[sprinkle] = rng.choice(pal.region, size=int(sprinkle.sum()))
    # Three or more of one object in a 3x3 window would make a ring cell risky later; the
    # generator keeps the background well below the region threshold everywhere.
    while True:
        labels = pal.labels(grid)
        bad = np.argwhere(labels != NO_LABEL)
        if len(bad) == 0:
            return grid
        for r, c in bad:
            grid[r - 1 : r + 2, c - 1 : c + 2] = pal.floor[0]


def _region_kinds(n_types: int, n: int, rng: np.random.Generator) -> list[int]:
    kinds = [k for k in range(n_types) for _ in range(2)]
    kinds += [int(k) for k in rng.integers(0, n_types, size=max(0, n - len(kinds)))]
    rng.shuffle(kinds)
    # the guaranteed two of each first, so crowding only ever drops extras
    base = [k for k in range(n_types) for _ in range(2)]
    rng.shuffle(base)
    extras = kinds[len(base) :]
    return base + extras


def _spacious(pal: _Palette, h: int, w: int, rng: np.random.Generator):
    grid = _background(pal, h, w, rng)
    taken = np.zeros((h, w), dtype=bool)  # cells of placed blocks, dilated by one
    n = pal.n
    target = max(2 * n, round(h * w / 36))
    regions: list[PlacedRegion] = []
    for i, kind in enumerate(_region_kinds(n, target, rng)):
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
            obj = pal.region[kind]
            ring = grid[max(r0 - 1, 0) : r1 + 2, max(c0 - 1, 0) : c1 + 2]
            ring[np.isin(ring, pal.region)] = pal.floor[0]
            grid[r0 : r1 + 1, c0 : c1 + 1] = obj
            taken[r0 : r1 + 1, c0 : c1 + 1] = True
            regions.append(PlacedRegion(kind, (r0, c0, r1, c1)))
            placed = True
            break
        if not placed and i < 2 * n:
            return None
    return grid, regions


def _packed(pal: _Palette, h: int, w: int, rng: np.random.Generator, min_per_type: int = 2):
    """Small maps: 3x3 windows of seven to nine cells of the object, which may share edges.

    Placed one at a time at random spots; a window is kept only if the map stays valid
    (every placed region keeps a centre, nothing labelled outside a placed window).
    """
    grid = pal.floor_grid(h, w, rng)
    n = pal.n
    regions: list[PlacedRegion] = []
    needed = [k for k in range(n) for _ in range(min_per_type)]
    rng.shuffle(needed)
    target = max(len(needed), round(h * w / 16))
    for _ in range(100 * target):
        if len(regions) >= target:
            break
        kind = needed[0] if needed else int(rng.integers(0, n))
        r0 = int(rng.integers(0, h - 2))
        c0 = int(rng.integers(0, w - 2))
        trial = grid.copy()
        window = trial[r0 : r0 + 3, c0 : c0 + 3]
        keep = rng.permutation(9)[: int(rng.integers(0, 3))]
        mask = np.ones(9, dtype=bool)
        mask[keep] = False
        mask[4] = True
        window[mask.reshape(3, 3)] = pal.region[kind]
        candidate = [*regions, PlacedRegion(kind, (r0, c0, r0 + 2, c0 + 2))]
        if _packed_ok(pal, trial, candidate):
            grid = trial
            regions = candidate
            counts = [0] * n
            for k, _ in labelled_components(pal.labels(grid), pal.world.deltas):
                counts[k] += 1
            needed = [k for k in range(n) for _ in range(max(0, min_per_type - counts[k]))]
    if needed:
        return None
    return grid, regions


def _packed_ok(pal: _Palette, grid: np.ndarray, regions: list[PlacedRegion]) -> bool:
    labels = pal.labels(grid)
    for p in regions:
        r0, c0, r1, c1 = p.box
        if not (labels[r0 : r1 + 1, c0 : c1 + 1] == p.kind).any():
            return False
    return not map_problems(GridMap(grid, world=pal.world), regions, min_per_type=0)


def _walls(pal: _Palette, grid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Straight wall segments on floor cells away from the regions, each kept only while the
    map stays valid (every free cell reachable, every region reachable and leavable)."""
    h, w = grid.shape
    assert pal.wall is not None
    near = pal.labels(grid) != NO_LABEL
    near = np.isin(grid, pal.region) | near
    grown = near.copy()  # keep a ring around each region clear
    grown[1:] |= near[:-1]
    grown[:-1] |= near[1:]
    grown[:, 1:] |= near[:, :-1]
    grown[:, :-1] |= near[:, 1:]
    want = round(WALL_SHARE * h * w)
    placed = 0
    for _ in range(4 * want + 40):
        if placed >= want:
            break
        length = int(rng.integers(2, 7))
        r, c = int(rng.integers(0, h)), int(rng.integers(0, w))
        dr, dc = ((0, 1), (1, 0))[int(rng.integers(0, 2))]
        cells = [(r + i * dr, c + i * dc) for i in range(length)]
        cells = [(a, b) for a, b in cells if a < h and b < w and not grown[a, b]
                 and grid[a, b] != pal.wall]
        if not cells:
            continue
        trial = grid.copy()
        for a, b in cells:
            trial[a, b] = pal.wall
        if not map_problems(GridMap(trial, world=pal.world), None, min_per_type=0):
            grid = trial
            placed += len(cells)
    return grid


def map_problems(
    world: GridMap, regions: list[PlacedRegion] | None = None, min_per_type: int = 2
) -> list[str]:
    """What keeps ``world`` from being a valid generated map (empty when it is valid)."""
    labels = world.labels
    problems: list[str] = []
    comps = labelled_components(labels, world.world.deltas)
    for k in range(world.n_symbols):
        n = sum(1 for kind, _ in comps if kind == k)
        if n < min_per_type:
            problems.append(f"only {n} region(s) of type {k}")
    free = ((labels == NO_LABEL) & ~world.blocked).reshape(-1)
    if not free.any():
        return [*problems, "no unlabelled cell"]
    nxt = world.next_cell
    seen = np.zeros_like(free)
    frontier = np.flatnonzero(free)[:1]
    seen[frontier] = True
    while len(frontier):
        cand = nxt[frontier].reshape(-1)
        cand = np.unique(cand[free[cand] & ~seen[cand]])
        seen[cand] = True
        frontier = cand
    if (free & ~seen).any():
        problems.append("the unlabelled cells are not connected")
    w = world.width
    for kind, cells in comps:
        idx = np.asarray([r * w + c for r, c in cells])
        if not free[nxt[idx]].any():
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


_FOUR = ((1, 0), (-1, 0), (0, 1), (0, -1))


def labelled_components(labels: np.ndarray, deltas: tuple[tuple[int, int], ...] | None = None
                        ) -> list[tuple[int, list[tuple[int, int]]]]:
    """Components of equally labelled cells, connected by ``deltas`` (the world's moves;
    4-connected by default): (type, cells)."""
    steps = _FOUR if deltas is None or len(deltas) == 4 else deltas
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
            for dr, dc in steps:
                r2, c2 = r + dr, c + dc
                if 0 <= r2 < h and 0 <= c2 < w and not seen[r2, c2] and labels[r2, c2] == k:
                    seen[r2, c2] = True
                    queue.append((r2, c2))
        out.append((int(k), cells))
    return out
