"""Tests for server/learning/planner.py: shortest demonstrations of a word, executability.

Optimality is checked against two brute forces written here from DESIGN.md's rules, with
their own labels and moves: a plain enumeration of every action sequence up to a depth, and
a breadth-first search over (cell, whole event word so far) that never prunes on the target;
and the planner is held to the same answers as the plain BFS it replaced
(testkit/planner_reference.py) on random maps and words.
"""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.learning.mapgen import generate_map, labelled_components
from server.learning.planner import executable, plan
from server.learning.world import GridMap, check_demonstration
from testkit import planner_reference as reference
from testkit.paper import ACTIONS, compute_labels

# ----------------------------------------------------------------------------- helpers

OBJ_OF_TYPE = {0: 0, 1: 2, 2: 4, 3: 3}
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))  # up, down, left, right


def small_world(seed: int, h: int, w: int, n_blocks: int) -> GridMap:
    """Grass/tile background with up to ``n_blocks`` 3x3 windows holding 7-9 cells of a random
    region object; a window is kept only when it adds a region (it may touch or overlap
    others, so regions of different types can end up two cells apart)."""
    rng = np.random.default_rng(seed)
    grid = np.where(rng.random((h, w)) < 0.5, 1, 5)
    n_regions = 0
    for _ in range(n_blocks):
        for _ in range(20):
            obj = OBJ_OF_TYPE[int(rng.integers(4))]
            r, c = int(rng.integers(h - 2)), int(rng.integers(w - 2))
            window = np.full(9, obj)
            window[rng.permutation(9)[: int(rng.integers(0, 3))]] = int(rng.choice([1, 5]))
            trial = grid.copy()
            trial[r : r + 3, c : c + 3] = window.reshape(3, 3)
            n = len(labelled_components(compute_labels(trial)))
            if n > n_regions:
                grid, n_regions = trial, n
                break
    return GridMap(grid)


def ref_labels(world: GridMap) -> dict[tuple[int, int], int]:
    grid = world.to_lists()
    h, w = len(grid), len(grid[0])
    out = {}
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            for k, obj in OBJ_OF_TYPE.items():
                if sum(grid[r + i][c + j] == obj for i in (-1, 0, 1) for j in (-1, 0, 1)) >= 7:
                    out[(r, c)] = k
    return out


class Brute:
    def __init__(self, world: GridMap) -> None:
        self.h, self.w = world.shape
        self.labels = ref_labels(world)
        self.cells = [(r, c) for r in range(self.h) for c in range(self.w)]

    def step(self, cell, a):
        r, c = cell[0] + MOVES[a][0], cell[1] + MOVES[a][1]
        return (r, c) if 0 <= r < self.h and 0 <= c < self.w else cell

    def event(self, prev, cur):
        k = self.labels.get(cur)
        if k is None or (prev is not None and self.labels.get(prev) == k):
            return ()
        return (k,)

    def enumerate(self, start, depth: int, max_word: int) -> dict[tuple[int, ...], int]:
        """Every action sequence of length <= depth from start: the fewest actions that end
        with each event word (of length <= max_word)."""
        best: dict[tuple[int, ...], int] = {}

        def go(cell, word, d):
            if len(word) > max_word:
                return
            if word not in best or best[word] > d:
                best[word] = d
            if d == depth:
                return
            for a in range(4):
                nxt = self.step(cell, a)
                go(nxt, word + self.event(cell, nxt), d + 1)

        go(start, self.event(None, start), 0)
        return best

    def shortest(self, word: tuple[int, ...], starts) -> int | None:
        """BFS over (cell, full event word so far); words only grow, so drop longer ones."""
        n = len(word)
        seen = set()
        queue = deque()
        for s in starts:
            state = (s, self.event(None, s))
            if len(state[1]) <= n and state not in seen:
                seen.add(state)
                queue.append((state, 0))
        while queue:
            (cell, got), d = queue.popleft()
            if got == word:
                return d
            for a in range(4):
                nxt = self.step(cell, a)
                got2 = got + self.event(cell, nxt)
                if len(got2) > n or (nxt, got2) in seen:
                    continue
                seen.add((nxt, got2))
                queue.append(((nxt, got2), d + 1))
        return None


def assert_realises(world: GridMap, result, word, start=None) -> None:
    assert result is not None
    s, actions = result
    assert isinstance(s, tuple) and len(s) == 2 and all(type(x) is int for x in s)
    assert world.inside(s)
    if start is not None:
        assert s == tuple(start)
    assert all(a in ACTIONS for a in actions)
    rep = check_demonstration(world, s, actions, word)
    assert rep.word == tuple(word)
    # the demonstration stops the moment the word is complete
    if word and actions:
        assert rep.step_events[-1] == len(word) - 1


# ------------------------------------------------------------- exhaustive enumeration


# R0 centre (1,1) and R1 centre (1,3), two cells apart with an unlabelled cell between.
CLOSE_PAIR = np.array([
    [0, 0, 0, 2, 2],
    [0, 0, 0, 2, 2],
    [0, 0, 2, 2, 2],
    [1, 5, 1, 5, 1],
    [5, 1, 5, 1, 5],
])


def _world_with_two_types(h, w, n_blocks, base_seed):
    for seed in itertools.count(base_seed):
        world = small_world(seed, h, w, n_blocks)
        if len(set(ref_labels(world).values())) >= 2:
            return world
    raise AssertionError  # pragma: no cover


def test_close_pair_labels():
    world = GridMap(CLOSE_PAIR)
    assert ref_labels(world) == {(1, 1): 0, (1, 3): 1}
    assert plan(world, (0, 1), (1, 1)) == ((1, 1), ["right", "right"])
    assert plan(world, (1, 0)) == ((1, 3), ["left", "left"])


@pytest.mark.parametrize(("h", "w", "n_blocks", "seed"),
                         [(5, 5, 3, 0), (5, 6, 3, 100), (6, 6, 3, 200), (6, 7, 4, 300),
                          (7, 7, 4, 400), (6, 6, 4, 500), (0, 0, 0, 0)])
def test_plan_matches_exhaustive_enumeration(h, w, n_blocks, seed):
    if h == 0:
        world = GridMap(CLOSE_PAIR)
        h, w = world.shape
    else:
        world = _world_with_two_types(h, w, n_blocks, seed)
    brute = Brute(world)
    assert len(set(brute.labels.values())) >= 2, "the map should have two region types"
    depth = 8
    alphabet_words = [x for n in range(4) for x in itertools.product(range(4), repeat=n)]
    rng = np.random.default_rng(seed)
    labelled = sorted(brute.labels)
    starts = {brute.cells[int(i)] for i in rng.choice(len(brute.cells), 6, replace=False)}
    starts |= {labelled[0], labelled[-1], (0, 0), (h - 1, w - 1)}
    n_found = 0
    for start in sorted(starts):
        best = brute.enumerate(start, depth, max_word=3)
        for word in alphabet_words:
            result = plan(world, word, start)
            if word in best:
                n_found += 1
                assert_realises(world, result, word, start)
                assert len(result[1]) == best[word], (start, word)
            else:
                assert result is None or len(result[1]) > depth, (start, word)
    assert n_found > 3 * len(starts)


# ----------------------------------------------------------- (cell, word) brute force


@st.composite
def problems(draw):
    """A small map with regions, a word of length 0..3 mostly over the types present, and a
    start cell (None three times in ten); drawn from one seed for an even spread."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    h, w = int(rng.integers(5, 8)), int(rng.integers(5, 8))
    world = small_world(int(rng.integers(2**32)), h, w, int(rng.integers(2, 5)))
    present = sorted(set(ref_labels(world).values())) or [0]
    word = tuple(
        int(rng.choice(present)) if rng.random() < 0.8 else int(rng.integers(4))
        for _ in range(int(rng.integers(0, 4)))
    )
    start = None if rng.random() < 0.3 else (int(rng.integers(h)), int(rng.integers(w)))
    return world, word, start


@settings(max_examples=150, deadline=None)
@given(problems())
def test_plan_is_shortest_and_replays(problem):
    world, word, start = problem
    brute = Brute(world)
    starts = brute.cells if start is None else [start]
    expected = brute.shortest(word, starts)
    result = plan(world, word, start)
    if expected is None:
        assert result is None
    else:
        assert_realises(world, result, word, start)
        assert len(result[1]) == expected
    # executable agrees with brute force over all starts
    anywhere = brute.shortest(word, brute.cells)
    assert executable(world, word) == (anywhere is not None)
    assert executable(world, list(word)) == (anywhere is not None)


@settings(max_examples=60, deadline=None)
@given(problems(), st.integers(0, 2**32 - 1))
def test_random_tie_breaking_keeps_length(problem, seed):
    world, word, start = problem
    plain = plan(world, word, start)
    shuffled = plan(world, word, start, rng=np.random.default_rng(seed))
    assert (plain is None) == (shuffled is None)
    if plain is not None:
        assert len(plain[1]) == len(shuffled[1])
        assert_realises(world, shuffled, word, start)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 4), st.lists(st.integers(0, 3), max_size=3))
def test_best_start_is_the_best_over_all_starts(seed, n_blocks, word):
    world = small_world(seed, 6, 6, n_blocks)
    word = tuple(word)
    per_start = [plan(world, word, s) for s in Brute(world).cells]
    lengths = [len(r[1]) for r in per_start if r is not None]
    best = plan(world, word)
    if not lengths:
        assert best is None and not executable(world, word)
    else:
        assert_realises(world, best, word)
        assert len(best[1]) == min(lengths)
        assert executable(world, word)


# -------------------------------------------------------------------- hand-made cases


def _two_region_world() -> GridMap:
    # R0 (building) centre (1,1); R1 (tree) centre (4,5); grass elsewhere. No R2, R3.
    grid = np.full((7, 7), 1)
    grid[0:3, 0:3] = 0
    grid[3:6, 4:7] = 2
    return GridMap(grid)


def test_absent_types_are_unexecutable():
    world = _two_region_world()
    for word in [(2,), (3,), (0, 2), (2, 0), (0, 1, 3), (3, 3)]:
        assert plan(world, word) is None
        assert not executable(world, word)
        for r in range(7):
            for c in range(7):
                assert plan(world, word, (r, c)) is None


def test_simple_words():
    world = _two_region_world()
    # empty word from an unlabelled start: nothing to do
    assert plan(world, (), (6, 0)) == ((6, 0), [])
    # empty word from a labelled start can't be done (the start already emits)
    assert plan(world, (), (1, 1)) is None
    s, actions = plan(world, ())
    assert actions == [] and world.label(s) is None
    assert executable(world, ())
    # a one-symbol word from inside that region: done at t=0
    assert plan(world, (0,), (1, 1)) == ((1, 1), [])
    assert plan(world, (1,), (1, 1)) is None  # the start emits R0 first
    assert len(plan(world, (0, 1), (1, 1))[1]) == 7
    # start=None picks a start on the region
    assert plan(world, (0,)) == ((1, 1), [])
    s, actions = plan(world, (0, 1))
    assert s == (1, 1) and len(actions) == 7  # (1,1) -> (4,5): 3 down, 4 right
    # re-entering the same region needs one step out and one back
    for word in [(0, 0), (1, 1), (0, 0, 0)]:
        s, actions = plan(world, word)
        assert len(actions) == 2 * (len(word) - 1)
        assert_realises(world, (s, actions), word)
    s, actions = plan(world, (1, 0, 1))
    assert_realises(world, (s, actions), (1, 0, 1))
    assert len(actions) == 2 * 7


def test_plan_accepts_sequences_and_numpy_words():
    world = _two_region_world()
    a = plan(world, [0, 1], (6, 6))
    b = plan(world, np.array([0, 1]), (6, 6))
    c = plan(world, (0, 1), [6, 6])
    assert a == b == c
    assert_realises(world, a, (0, 1), (6, 6))


@pytest.mark.parametrize("start", [(-1, 0), (0, -1), (7, 0), (0, 7), (9, 9), (3,), (1, 2, 3)])
def test_start_off_the_map_raises(start):
    world = _two_region_world()
    with pytest.raises(ValueError):
        plan(world, (0,), start)


def test_tiny_maps_without_regions():
    world = GridMap(np.ones((1, 1), dtype=int))
    assert plan(world, ()) == ((0, 0), [])
    assert plan(world, (0,)) is None
    assert executable(world, ()) and not executable(world, (0,))


# ----------------------------------------------------------------- generated maps


@pytest.mark.parametrize(("size", "seed"), [(9, 0), (12, 1), (16, 2), (10, 3)])
def test_every_short_word_is_executable_on_generated_maps(size, seed):
    """Two regions of every type, connected unlabelled cells touching every region: any word
    can be walked."""
    world = generate_map(size, seed=seed)
    for n in range(3):
        for word in itertools.product(range(4), repeat=n):
            assert executable(world, word)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        word = tuple(int(x) for x in rng.integers(0, 4, size=5))
        assert_realises(world, plan(world, word), word)


def test_plan_on_a_large_generated_map():
    world = generate_map(64, seed=7)
    word = (0, 2, 1, 3, 0)
    result = plan(world, word, (0, 0))
    assert_realises(world, result, word, (0, 0))
    best = plan(world, word)
    assert len(best[1]) <= len(result[1])


# ------------------------------------------- the fast planner against the reference BFS


@st.composite
def walked_problems(draw):
    """A small map and a word: the event word of a random walk from a random start (starts
    inside regions and re-entries included), often mutated (a symbol changed, dropped or
    added, so unexecutable words come up too), and a start cell or None."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    h, w = int(rng.integers(4, 10)), int(rng.integers(4, 10))
    if rng.random() < 0.7:
        world = small_world(int(rng.integers(2**32)), h, w, int(rng.integers(1, 6)))
    else:  # unstructured: any object anywhere, regions where they happen to form
        world = GridMap(rng.choice([0, 2, 3, 4, 1, 5], size=(h, w),
                                   p=[0.3, 0.25, 0.1, 0.1, 0.15, 0.1]))
    labelled = np.argwhere(world.labels != -1)
    if len(labelled) and rng.random() < 0.5:  # start inside a region
        start = tuple(int(x) for x in labelled[int(rng.integers(len(labelled)))])
    else:
        start = (int(rng.integers(h)), int(rng.integers(w)))
    actions = rng.integers(0, 4, size=int(rng.integers(0, 60))).tolist()
    word = list(replay_word(world, start, actions))[:5]
    mutation = rng.random()
    if word and mutation < 0.2:
        word[int(rng.integers(len(word)))] = int(rng.integers(4))
    elif word and mutation < 0.3:
        del word[int(rng.integers(len(word)))]
    elif mutation < 0.4:
        word.insert(int(rng.integers(len(word) + 1)), int(rng.integers(4)))
    given = None if rng.random() < 0.4 else (
        start if rng.random() < 0.5 else (int(rng.integers(h)), int(rng.integers(w))))
    return world, tuple(word), given


def replay_word(world: GridMap, start, actions) -> tuple[int, ...]:
    from server.learning.world import replay

    return replay(world, start, actions).word


@settings(max_examples=300, deadline=None)
@given(walked_problems())
def test_fast_planner_agrees_with_the_reference_bfs(problem):
    world, word, start = problem
    assert executable(world, word) == reference.executable(world, word)
    ours, ref = plan(world, word, start), reference.plan(world, word, start)
    assert (ours is None) == (ref is None)
    if ours is not None:
        assert len(ours[1]) == len(ref[1])
        assert_realises(world, ours, word, start)
    seeded = plan(world, word, start, rng=np.random.default_rng(len(word)))
    assert (seeded is None) == (ref is None)
    if seeded is not None:
        assert len(seeded[1]) == len(ref[1])
        assert_realises(world, seeded, word, start)


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fast_planner_agrees_on_every_start_of_a_generated_map(seed):
    rng = np.random.default_rng(seed)
    world = generate_map(int(rng.integers(8, 13)), seed=int(rng.integers(1000)))
    words = [tuple(int(x) for x in rng.integers(0, 4, size=int(rng.integers(0, 4))))
             for _ in range(3)]
    for word in words:
        assert executable(world, word) == reference.executable(world, word)
        for c in rng.choice(world.n_cells, size=8, replace=False):
            s = world.cell(int(c))
            ours, ref = plan(world, word, s), reference.plan(world, word, s)
            assert (ours is None) == (ref is None), (word, s)
            if ours is not None:
                assert len(ours[1]) == len(ref[1]), (word, s)


def test_component_graph_cases():
    """Hand-made: start inside a region, re-enter the same region (needs an unlabelled cell
    next to it), move directly between adjacent regions of different types."""
    world = GridMap(CLOSE_PAIR)  # R0 at (1,1), R1 at (1,3), (1,2) unlabelled between
    for word, ok in [((0,), True), ((0, 0), True), ((0, 1, 0, 1), True), ((1, 1, 1), True),
                     ((2,), False), ((0, 2), False), ((), True)]:
        assert executable(world, word) is ok is reference.executable(world, word), word
    # Regions of different types can't touch: the 3x3 windows of two neighbouring cells
    # share 6 cells, and 7 of one object in one window and 7 of another in the other would
    # need 8 of those 6. So a direct move between regions of different types never happens
    # on a map; the component graph allows it all the same (regions.py).
    grid = np.full((5, 8), 1)
    grid[:, 0:4] = 0
    grid[:, 4:8] = 2
    world = GridMap(grid)
    assert world.labels[2, 2] == 0 and world.labels[2, 5] == 1
    assert world.labels[2, 3] == world.labels[2, 4] == -1
    for word in [(0, 1), (1, 0), (0, 1, 0, 1, 0), (0, 0), (1, 1, 0), (0, 2)]:
        assert executable(world, word) == reference.executable(world, word), word
        r, o = plan(world, word), reference.plan(world, word)
        assert (r is None) == (o is None) and (r is None or len(r[1]) == len(o[1])), word


@pytest.mark.slow
def test_the_structure_is_per_map_contents_and_evictions_change_no_answer():
    from server.learning import planner as planner_module

    world = generate_map(12, seed=5)
    twin = GridMap(world.grid.copy())
    assert twin.fingerprint == world.fingerprint
    assert planner_module.planner_for(twin) is planner_module.planner_for(world)
    other = GridMap(np.where(world.grid == 0, 1, world.grid))
    assert other.fingerprint != world.fingerprint
    word = (0, 2, 1)
    before = plan(world, word)
    for seed in range(planner_module._MAPS_KEPT + 2):  # push this map's structure out
        executable(generate_map(8, seed=100 + seed), (0,))
    assert plan(twin, word) == before
