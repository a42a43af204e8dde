"""Tests for server/learning/mapgen.py: the seeded map generator and its validity checks.

Connectivity and components are recomputed here with independent flood fills.
"""

from __future__ import annotations

import functools
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.learning.mapgen import (
    DEFAULT_SIZE,
    MAX_SIZE,
    MIN_SIZE,
    GeneratedMap,
    PlacedRegion,
    generate_layout,
    generate_map,
    labelled_components,
    map_problems,
)
from server.learning.world import NO_LABEL, GridMap
from testkit.paper import REGION_OBJECT

# ----------------------------------------------------------------------------- helpers

NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


@functools.cache
def layout(h: int, w: int, seed: int) -> GeneratedMap:
    return generate_layout(h, w, seed=seed)


def flood(mask: np.ndarray, start: tuple[int, int]) -> set[tuple[int, int]]:
    h, w = mask.shape
    seen = {start}
    stack = [start]
    while stack:
        r, c = stack.pop()
        for dr, dc in NEIGHBOURS:
            n = (r + dr, c + dc)
            if 0 <= n[0] < h and 0 <= n[1] < w and mask[n] and n not in seen:
                seen.add(n)
                stack.append(n)
    return seen


def components(labels: np.ndarray) -> list[tuple[int, set[tuple[int, int]]]]:
    done: set[tuple[int, int]] = set()
    out = []
    for r, c in zip(*np.nonzero(labels != NO_LABEL), strict=True):
        cell = (int(r), int(c))
        if cell in done:
            continue
        k = int(labels[cell])
        comp = flood(labels == k, cell)
        done |= comp
        out.append((k, comp))
    return out


def check_valid(gen: GeneratedMap, h: int, w: int, min_per_type: int) -> None:
    world = gen.world
    assert isinstance(world, GridMap)
    assert world.shape == (h, w) and world.grid.shape == (h, w)
    assert np.issubdtype(world.grid.dtype, np.integer)
    assert world.grid.min() >= 0 and world.grid.max() <= 5
    labels = world.labels
    comps = components(labels)
    counts = Counter(k for k, _ in comps)
    for k in range(4):
        assert counts[k] >= min_per_type, (k, counts)
    # unlabelled cells: one 4-connected set
    free = labels == NO_LABEL
    first = tuple(int(x) for x in np.argwhere(free)[0])
    assert len(flood(free, first)) == int(free.sum())
    # every region touches an unlabelled cell
    for _, cells in comps:
        assert any(
            0 <= r + dr < h and 0 <= c + dc < w and free[r + dr, c + dc]
            for r, c in cells
            for dr, dc in NEIGHBOURS
        )
    # placed regions: well-formed, each keeps a centre of its type, and every labelled
    # component lies inside a placed box of its own type (no accidental region)
    assert gen.regions
    for p in gen.regions:
        r0, c0, r1, c1 = p.box
        assert 0 <= p.kind < 4
        assert 0 <= r0 <= r1 < h and 0 <= c0 <= c1 < w
        assert r1 - r0 >= 2 and c1 - c0 >= 2
        assert (labels[r0 : r1 + 1, c0 : c1 + 1] == p.kind).any()
    for k, cells in comps:
        assert any(
            p.kind == k
            and all(p.box[0] <= r <= p.box[2] and p.box[1] <= c <= p.box[3] for r, c in cells)
            for p in gen.regions
        ), (k, sorted(cells)[0])
    assert map_problems(world, list(gen.regions), min_per_type=min_per_type) == []
    # the module's own components agree with the independent ones
    ours = sorted((k, sorted(c)) for k, c in comps)
    theirs = sorted((k, sorted(c)) for k, c in labelled_components(labels))
    assert ours == theirs


#: the smallest maps take the generator many tries (an 8x8 one settles for one region of
#: each type): seconds each, so the fast lane leaves them out
SLOW = pytest.mark.slow
CASES = (
    [pytest.param(8, 8, s, marks=SLOW) for s in range(4)]
    + [pytest.param(9, 9, s, marks=SLOW) for s in range(6)]
    + [(h, w, s) for h, w in [(12, 12), (16, 16), (31, 31), (10, 17), (20, 8), (8, 20)]
       for s in range(12)]
    + [(64, 64, s) for s in range(4)]
    + [(128, 128, 0), (128, 77, 3)]
)


# ------------------------------------------------------------------------ generator


@pytest.mark.parametrize(("h", "w", "seed"), CASES)
def test_generated_maps_are_valid(h, w, seed):
    gen = layout(h, w, seed)
    check_valid(gen, h, w, min_per_type=1 if (h, w) == (8, 8) else 2)
    if (h, w) != (8, 8):
        assert map_problems(gen.world, list(gen.regions)) == []


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_8x8_settles_for_one_region_of_each_type(seed):
    """generate_layout's documented fallback: an 8x8 map only guarantees one of each type,
    and then its only complaint under the default (two of each) is the region count."""
    gen = layout(8, 8, seed)
    counts = Counter(k for k, _ in components(gen.world.labels))
    assert all(counts[k] >= 1 for k in range(4))
    assert map_problems(gen.world, list(gen.regions), min_per_type=1) == []
    for problem in map_problems(gen.world, list(gen.regions)):
        assert problem.startswith("only 1 region(s) of type")


@pytest.mark.parametrize(("h", "w"), [pytest.param(8, 8, marks=SLOW), pytest.param(9, 9, marks=SLOW),
                                      (12, 12), (16, 16), (31, 31), (64, 64), (10, 17), (128, 128)])
def test_deterministic_for_a_seed(h, w):
    seed = 5
    a = generate_layout(h, w, seed=seed)
    b = generate_layout(h, w, seed=seed)
    assert np.array_equal(a.world.grid, b.world.grid)
    assert a.regions == b.regions
    assert np.array_equal(generate_map(h, w, seed=seed).grid, a.world.grid)


@pytest.mark.parametrize(("h", "w", "n"), [pytest.param(8, 8, 4, marks=SLOW),
                                           pytest.param(9, 9, 6, marks=SLOW),
                                           (12, 12, 12), (16, 16, 12), (31, 31, 12),
                                           (10, 17, 12), (64, 64, 4)])
def test_different_across_seeds(h, w, n):
    grids = {layout(h, w, s).world.grid.tobytes() for s in range(n)}
    assert len(grids) == n


def test_defaults_width_and_slip():
    assert DEFAULT_SIZE == 16 and (MIN_SIZE, MAX_SIZE) == (8, 128)
    assert generate_map().shape == (16, 16)
    assert generate_map(12, seed=3).shape == (12, 12)
    assert np.array_equal(generate_map(12, seed=3).grid, generate_map(12, 12, seed=3).grid)
    tall = generate_map(17, 10, seed=1)
    wide = generate_map(10, 17, seed=1)
    assert tall.shape == (17, 10) and wide.shape == (10, 17)
    slippery = generate_map(12, seed=3, slip=0.2)
    assert slippery.slip == 0.2 and generate_map(12, seed=3).slip == 0.0
    assert np.array_equal(slippery.grid, generate_map(12, seed=3).grid)


@pytest.mark.parametrize(
    "size", [(7,), (0,), (-3,), (129,), (1000,), (16, 7), (7, 16), (8, 129), (129, 8), (5, 5)]
)
def test_out_of_range_sizes_raise(size):
    with pytest.raises(ValueError):
        generate_map(*size)
    with pytest.raises(ValueError):
        generate_layout(*size)


def test_out_of_range_slip_raises():
    with pytest.raises(ValueError):
        generate_map(12, seed=0, slip=1.0)


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(st.integers(9, 40), st.integers(9, 40), st.integers(0, 2**63 - 1))
def test_random_sizes_and_seeds(h, w, seed):
    gen = generate_layout(h, w, seed=seed)
    check_valid(gen, h, w, min_per_type=2)


# ---------------------------------------------------------------------- map_problems


def _block(grid, r, c, obj, h=3, w=3):
    grid[r : r + h, c : c + w] = obj


def _hand_map():
    """12x12 grass with two 3x3 blocks of each region object, one cell apart or more."""
    grid = np.full((12, 12), 1)
    regions = []
    spots = [(0, 0), (0, 4), (0, 8), (4, 0), (4, 4), (4, 8), (8, 0), (8, 4)]
    for i, (r, c) in enumerate(spots):
        k = i % 4
        _block(grid, r, c, REGION_OBJECT[k])
        regions.append(PlacedRegion(k, (r, c, r + 2, c + 2)))
    return grid, regions


def test_map_problems_accepts_a_hand_made_valid_map():
    grid, regions = _hand_map()
    world = GridMap(grid)
    assert map_problems(world, regions) == []
    assert map_problems(world) == []
    assert sorted(k for k, _ in labelled_components(world.labels)) == [0, 0, 1, 1, 2, 2, 3, 3]


def test_map_problems_counts_regions_per_type():
    grid, regions = _hand_map()
    grid[8:11, 4:7] = 1  # drop the second R3
    world = GridMap(grid)
    assert map_problems(world, regions[:7]) == ["only 1 region(s) of type 3"]
    assert map_problems(world, regions[:7], min_per_type=1) == []
    grid[0:3, 0:3] = 1  # and the first R0
    world = GridMap(grid)
    assert map_problems(world) == ["only 1 region(s) of type 0", "only 1 region(s) of type 3"]
    assert map_problems(world, min_per_type=1) == []
    assert map_problems(world, min_per_type=3) == [
        "only 1 region(s) of type 0", "only 2 region(s) of type 1",
        "only 2 region(s) of type 2", "only 1 region(s) of type 3",
    ]
    empty = GridMap(np.full((9, 9), 5))
    probs = map_problems(empty, [], min_per_type=1)
    assert probs == [f"only 0 region(s) of type {k}" for k in range(4)]
    assert map_problems(empty, [], min_per_type=0) == []


def test_map_problems_finds_accidental_regions():
    grid, regions = _hand_map()
    world = GridMap(grid)
    # a placed region missing from the list
    probs = map_problems(world, regions[1:])
    assert len(probs) == 1 and "accidental type-0" in probs[0]
    # a box of the wrong type
    wrong = [PlacedRegion(1, regions[0].box), *regions[1:]]
    assert any("accidental type-0" in p for p in map_problems(world, wrong))
    # a box of the right type elsewhere
    moved = [PlacedRegion(0, (2, 2, 4, 4)), *regions[1:]]
    assert map_problems(world, moved) == ["an accidental type-0 region at (1, 1)"]
    # a box that does not contain the whole component
    grid2 = grid.copy()
    _block(grid2, 0, 0, REGION_OBJECT[0], 3, 4)  # R0 block widened: centres (1,1), (1,2)
    assert GridMap(grid2).label((1, 2)) == 0
    assert map_problems(GridMap(grid2), [PlacedRegion(0, (0, 0, 2, 3)), *regions[1:]]) == []
    shrunk = [PlacedRegion(0, (0, 0, 2, 1)), *regions[1:]]
    probs = map_problems(GridMap(grid2), shrunk)
    assert any("accidental type-0" in p for p in probs)
    # without a region list nothing counts as accidental
    assert map_problems(world, None) == []


def test_map_problems_finds_disconnected_unlabelled_cells():
    # A 2x2 grass hole inside a big building block: unlabelled, but ringed by R0 centres.
    grid = np.full((10, 10), 0)
    grid[4:6, 4:6] = 1
    world = GridMap(grid)
    assert world.label((4, 4)) is None and world.label((3, 4)) == 0
    probs = map_problems(world, min_per_type=1)
    assert "the unlabelled cells are not connected" in probs
    assert "the unlabelled cells are not connected" not in map_problems(GridMap(_hand_map()[0]))


def test_map_problems_finds_a_region_that_cannot_be_left():
    # Not realisable by the majority rule (differently labelled cells are never 4-adjacent),
    # so the labels are given outright: an R0 cell walled in by R1 cells.
    labels = np.full((5, 5), NO_LABEL, dtype=np.int8)
    labels[1:4, 1:4] = 1
    labels[2, 2] = 0
    given = GridMap(np.ones((5, 5), dtype=np.int64), given_labels=labels)
    probs = map_problems(given, min_per_type=0)
    assert probs == ["a type-0 region at (2, 2) can't be left"]


def test_labelled_components():
    n = NO_LABEL
    labels = np.array(
        [
            [n, 0, 0, n, 1],
            [n, n, 0, n, 1],
            [2, n, n, 0, n],  # (2,3) touches (1,2) only diagonally: separate
            [2, 2, n, 0, n],
        ],
        dtype=np.int8,
    )
    comps = sorted((k, sorted(cells)) for k, cells in labelled_components(labels))
    assert comps == [
        (0, [(0, 1), (0, 2), (1, 2)]),
        (0, [(2, 3), (3, 3)]),
        (1, [(0, 4), (1, 4)]),
        (2, [(2, 0), (3, 0), (3, 1)]),
    ]
    assert labelled_components(np.full((3, 3), NO_LABEL, dtype=np.int8)) == []
