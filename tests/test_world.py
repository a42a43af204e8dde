"""Tests for server/learning/world.py: maps, region labels, subgoal events, replay.

The reference implementations below (labels, events) are written from DESIGN.md's domain
rules, independently of the code under test.
"""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.learning.world import (
    NO_LABEL,
    GridMap,
    ReplayError,
    check_demonstration,
    emits,
    event_word,
    parse_action,
    replay,
)
from testkit.paper import (
    ACTIONS,
    BARREL,
    BUILDING,
    DELTAS,
    DOWN,
    GRASS,
    LEFT,
    N_ACTIONS,
    N_OBJECTS,
    N_SYMBOLS,
    OBJECTS,
    REGION_NAMES,
    REGION_OBJECT,
    RIGHT,
    ROCK,
    TILE,
    TREE,
    UP,
    compute_labels,
)

# ----------------------------------------------------------------------------- helpers

CHARS = {"B": BUILDING, ".": GRASS, "T": TREE, "R": ROCK, "X": BARREL, "_": TILE}


def grid_of(text: str) -> np.ndarray:
    rows = [line.strip() for line in text.strip().splitlines()]
    return np.array([[CHARS[ch] for ch in row] for row in rows], dtype=np.int64)


def world_of(text: str) -> GridMap:
    return GridMap(grid_of(text))


def ref_labels(grid: np.ndarray) -> list[list[int | None]]:
    """DESIGN.md: centre of a type-k region iff its 3x3 neighbourhood lies inside the grid and
    holds 7 or more cells of that type's object (R0 building, R1 tree, R2 barrel, R3 rock)."""
    obj_of_type = {0: 0, 1: 2, 2: 4, 3: 3}
    h, w = grid.shape
    out: list[list[int | None]] = [[None] * w for _ in range(h)]
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            for k, obj in obj_of_type.items():
                n = sum(
                    int(grid[r + dr, c + dc] == obj) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                )
                if n >= 7:
                    assert out[r][c] is None  # two types can't share a centre
                    out[r][c] = k
    return out


def ref_word(labels: list[list[int | None]], states) -> tuple[int, ...]:
    word = []
    for t, s in enumerate(states):
        k = labels[s[0]][s[1]]
        if k is None:
            continue
        if t == 0 or labels[states[t - 1][0]][states[t - 1][1]] != k:
            word.append(k)
    return tuple(word)


def ref_step(h: int, w: int, cell, action: int):
    dr, dc = {0: (-1, 0), 1: (1, 0), 2: (0, -1), 3: (0, 1)}[action]
    r, c = cell[0] + dr, cell[1] + dc
    return (r, c) if 0 <= r < h and 0 <= c < w else tuple(cell)


# A 7x9 map: a 3x4 building block (two centres, (1,1) and (1,2)), a 3x3 tree block with one
# centre (4,6), and grass/tile elsewhere.
TWO_REGIONS = """
BBBB_._._
BBBB._._.
BBBB_._._
._._.TTT.
_._._TTT_
._._.TTT.
_._._._._
"""


# ------------------------------------------------------------------------ constants


def test_object_and_action_orders():
    assert OBJECTS == ("building", "grass", "tree", "rock", "barrel", "tile")
    assert (BUILDING, GRASS, TREE, ROCK, BARREL, TILE) == (0, 1, 2, 3, 4, 5)
    assert N_OBJECTS == 6
    assert ACTIONS == ("up", "down", "left", "right")
    assert (UP, DOWN, LEFT, RIGHT) == (0, 1, 2, 3)
    assert N_ACTIONS == 4
    assert DELTAS == ((-1, 0), (1, 0), (0, -1), (0, 1))


def test_region_object_mapping():
    # R0 building=0, R1 tree=2, R2 barrel=4, R3 rock=3
    assert REGION_OBJECT == (0, 2, 4, 3)
    assert REGION_NAMES == ("building", "tree", "barrel", "rock")
    assert N_SYMBOLS == 4


@pytest.mark.parametrize(("obj", "label"), [(0, 0), (2, 1), (4, 2), (3, 3), (1, None), (5, None)])
def test_full_block_of_each_object_gets_its_type(obj, label):
    grid = np.full((5, 5), GRASS if obj != GRASS else TILE)
    grid[1:4, 1:4] = obj
    world = GridMap(grid)
    expected = np.full((5, 5), NO_LABEL)
    if label is not None:
        expected[2, 2] = label
    assert np.array_equal(world.labels, expected)
    assert world.label((2, 2)) == label


# --------------------------------------------------------------------------- labels


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("holes", [*list(itertools.combinations(range(9), 2))[:12], (4, 0)])
def test_seven_of_nine_labels(k, holes):
    """Exactly 7 of the object (any two other cells, even the centre) makes a centre."""
    grid = np.full((5, 5), TILE)
    window = np.full(9, REGION_OBJECT[k])
    window[list(holes)] = GRASS
    grid[1:4, 1:4] = window.reshape(3, 3)
    labels = compute_labels(grid)
    assert labels[2, 2] == k
    assert (labels != NO_LABEL).sum() == 1


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("holes", list(itertools.combinations(range(9), 3))[::7])
def test_six_of_nine_does_not_label(k, holes):
    grid = np.full((5, 5), TILE)
    window = np.full(9, REGION_OBJECT[k])
    window[list(holes)] = GRASS
    grid[1:4, 1:4] = window.reshape(3, 3)
    assert (compute_labels(grid) == NO_LABEL).all()


def test_six_vs_seven_with_other_region_objects_filling():
    # 6 buildings + 3 trees: nothing; 7 buildings + 2 trees: building centre.
    six = grid_of("""
    .....
    .BBT.
    .BBT.
    .BBT.
    .....
    """)
    seven = grid_of("""
    .....
    .BBT.
    .BBB.
    .BBT.
    .....
    """)
    assert (compute_labels(six) == NO_LABEL).all()
    lab = compute_labels(seven)
    assert lab[2, 2] == 0 and (lab != NO_LABEL).sum() == 1


def test_border_centres_never_labelled():
    for h, w in [(3, 3), (4, 5), (6, 4), (9, 9)]:
        for obj, k in zip(REGION_OBJECT, range(4), strict=True):
            world = GridMap(np.full((h, w), obj))
            lab = world.labels
            assert (lab[0, :] == NO_LABEL).all() and (lab[-1, :] == NO_LABEL).all()
            assert (lab[:, 0] == NO_LABEL).all() and (lab[:, -1] == NO_LABEL).all()
            assert (lab[1:-1, 1:-1] == k).all()


def test_border_cell_with_many_objects_unlabelled():
    # Row 0 cells have 6 in-grid neighbours + themselves; even if all are buildings, no label.
    grid = grid_of("""
    BBBBB
    BBBBB
    .....
    .....
    """)
    assert (compute_labels(grid) == NO_LABEL).all()


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (2, 2), (2, 9), (9, 2)])
def test_tiny_grids_have_no_labels(shape):
    world = GridMap(np.zeros(shape, dtype=int))
    assert world.labels.shape == shape
    assert (world.labels == NO_LABEL).all()


def test_label_arrays_and_lists():
    world = world_of(TWO_REGIONS)
    assert world.label((1, 1)) == 0 and world.label((1, 2)) == 0
    assert world.label((4, 6)) == 1
    assert world.label((0, 0)) is None
    assert world.region_cells() == {0: [(1, 1), (1, 2)], 1: [(4, 6)], 2: [], 3: []}
    lists = world.labels_lists()
    assert lists[1][1] == 0 and lists[4][6] == 1 and lists[0][0] is None
    assert sum(x is not None for row in lists for x in row) == 3
    assert world.to_lists() == grid_of(TWO_REGIONS).tolist()
    assert world.labels.dtype.kind == "i"


grids = st.builds(
    lambda h, w, seed, bias: _random_grid(h, w, seed, bias),
    st.integers(1, 9),
    st.integers(1, 9),
    st.integers(0, 2**32 - 1),
    st.sampled_from(REGION_OBJECT),
)


def _random_grid(h, w, seed, bias):
    rng = np.random.default_rng(seed)
    grid = rng.integers(0, N_OBJECTS, size=(h, w))
    grid[rng.random((h, w)) < 0.7] = bias  # make regions common
    return grid


@settings(max_examples=200, deadline=None)
@given(grids)
def test_labels_match_reference(grid):
    world = GridMap(grid)
    expected = ref_labels(grid)
    assert world.labels_lists() == expected
    assert np.array_equal(compute_labels(grid), world.labels)


@settings(max_examples=200, deadline=None)
@given(grids)
def test_adjacent_labelled_cells_share_a_type(grid):
    """Counting argument (6 shared cells, 4+4 needed): differently labelled centres are never
    4-adjacent, so moving from one type straight into another is only possible in theory."""
    lab = compute_labels(grid)
    h, w = lab.shape
    for r in range(h):
        for c in range(w):
            for r2, c2 in ((r + 1, c), (r, c + 1)):
                if r2 < h and c2 < w and lab[r, c] != NO_LABEL and lab[r2, c2] != NO_LABEL:
                    assert lab[r, c] == lab[r2, c2]


# --------------------------------------------------------------------------- GridMap


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((0, 3), dtype=int),
        np.zeros((3, 0), dtype=int),
        np.zeros(5, dtype=int),
        np.zeros((2, 2, 2), dtype=int),
        np.full((3, 3), 6),
        np.full((3, 3), -1),
        np.zeros((3, 3), dtype=float),
        np.zeros((3, 3), dtype=bool),
    ],
)
def test_gridmap_rejects_bad_grids(bad):
    with pytest.raises(ValueError):
        GridMap(bad)


@pytest.mark.parametrize("slip", [-0.1, 1.0, 1.5, float("nan")])
def test_gridmap_rejects_bad_slip(slip):
    with pytest.raises(ValueError):
        GridMap(np.ones((3, 3), dtype=int), slip=slip)


def test_gridmap_copies_and_freezes():
    src = np.ones((4, 5), dtype=np.int64)
    world = GridMap(src, slip=0.2)
    src[0, 0] = BUILDING
    assert world.grid[0, 0] == GRASS
    assert world.shape == (4, 5) and world.height == 4 and world.width == 5
    assert world.n_cells == 20 and world.slip == 0.2
    with pytest.raises(ValueError):
        world.grid[0, 0] = 0
    with pytest.raises(ValueError):
        world.labels[0, 0] = 0
    with pytest.raises(ValueError):
        world.next_cell[0, 0] = 0
    assert GridMap([[0, 1], [2, 3]]).to_lists() == [[0, 1], [2, 3]]


def test_cell_index_roundtrip_and_inside():
    world = GridMap(np.ones((3, 5), dtype=int))
    for r in range(3):
        for c in range(5):
            i = world.index((r, c))
            assert 0 <= i < 15 and world.cell(i) == (r, c)
            assert world.inside((r, c))
    for cell in [(-1, 0), (0, -1), (3, 0), (0, 5), (3, 5)]:
        assert not world.inside(cell)


def test_moves_and_border_bumps():
    world = GridMap(np.ones((3, 4), dtype=int))
    assert world.step((1, 1), UP) == (0, 1)
    assert world.step((1, 1), DOWN) == (2, 1)
    assert world.step((1, 1), LEFT) == (1, 0)
    assert world.step((1, 1), RIGHT) == (1, 2)
    assert world.step((0, 2), UP) == (0, 2)
    assert world.step((2, 2), DOWN) == (2, 2)
    assert world.step((1, 0), LEFT) == (1, 0)
    assert world.step((1, 3), RIGHT) == (1, 3)
    assert world.step((0, 0), UP) == (0, 0) and world.step((0, 0), LEFT) == (0, 0)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 8), st.integers(1, 8))
def test_next_cell_matches_step(h, w):
    world = GridMap(np.ones((h, w), dtype=int))
    assert world.next_cell.shape == (h * w, 4)
    for i in range(h * w):
        for a in range(4):
            expected = ref_step(h, w, world.cell(i), a)
            assert world.step(world.cell(i), a) == expected
            assert world.cell(int(world.next_cell[i, a])) == expected
    assert np.array_equal(world.flat_labels, world.labels.reshape(-1))


@pytest.mark.parametrize("slip", [0.0, 0.1, 0.3, 0.75])
def test_action_probabilities(slip):
    world = GridMap(np.ones((3, 3), dtype=int), slip=slip)
    for a in range(4):
        p = world.action_probabilities(a)
        assert p.shape == (4,)
        assert p.sum() == pytest.approx(1.0)
        assert p[a] == pytest.approx(1 - slip)
        others = [p[b] for b in range(4) if b != a]
        assert others == pytest.approx([slip / 3] * 3)


# --------------------------------------------------------------------------- events


def test_start_on_region_emits_at_t0():
    world = world_of(TWO_REGIONS)
    assert emits(world.labels, None, (1, 1)) == 0
    assert emits(world.labels, None, (4, 6)) == 1
    assert emits(world.labels, None, (0, 0)) is None
    assert event_word(world, [(1, 1)]) == (0,)
    assert event_word(world, [(0, 0)]) == ()
    assert event_word(world, []) == ()
    rep = replay(world, (4, 6), [])
    assert rep.word == (1,) and rep.states == ((4, 6),) and rep.step_events == ()


def test_walking_inside_one_region_emits_once():
    world = world_of(TWO_REGIONS)
    # (1,1) and (1,2) are both building centres
    states = [(1, 1), (1, 2), (1, 1), (1, 2)]
    assert event_word(world, states) == (0,)
    rep = replay(world, (1, 0), ["right", "right", "left", "right", "right", "left"])
    assert rep.states == ((1, 0), (1, 1), (1, 2), (1, 1), (1, 2), (1, 3), (1, 2))
    assert rep.word == (0, 0)
    assert rep.step_events == (0, None, None, None, None, 1)
    assert emits(world.labels, (1, 1), (1, 2)) is None


def test_leaving_and_reentering_emits_again():
    world = world_of(TWO_REGIONS)
    states = [(4, 6), (4, 7), (4, 6), (3, 6), (4, 6)]
    assert event_word(world, states) == (1, 1, 1)
    rep = replay(world, (4, 6), ["right", "left", "up", "down", "down", "up"])
    assert rep.word == (1, 1, 1, 1)
    assert rep.step_events == (None, 1, None, 2, None, 3)


def test_region_to_region_via_unlabelled_cells():
    world = world_of(TWO_REGIONS)
    # building centre (1,2) -> down/right through unlabelled cells -> tree centre (4,6)
    actions = ["down", "down", "down", "right", "right", "right", "right"]
    rep = replay(world, (1, 2), actions)
    assert rep.states[-1] == (4, 6)
    assert rep.word == (0, 1)
    assert rep.step_events == (None,) * 6 + (1,)


def test_direct_move_between_adjacent_regions_of_different_types():
    # Impossible on a real map (see test_adjacent_labelled_cells_share_a_type), so use a
    # labels array directly: the rule is "label differs from the previous label".
    labels = np.array(
        [
            [NO_LABEL, NO_LABEL, NO_LABEL, NO_LABEL],
            [NO_LABEL, 0, 1, NO_LABEL],
            [NO_LABEL, 3, 2, NO_LABEL],
            [NO_LABEL, NO_LABEL, NO_LABEL, NO_LABEL],
        ],
        dtype=np.int8,
    )
    assert emits(labels, (1, 1), (1, 2)) == 1
    assert emits(labels, (1, 2), (2, 2)) == 2
    assert emits(labels, (2, 2), (2, 1)) == 3
    assert emits(labels, (2, 1), (1, 1)) == 0
    assert emits(labels, (1, 1), (1, 1)) is None
    assert emits(labels, (0, 1), (1, 1)) == 0
    assert emits(labels, (1, 1), (0, 1)) is None
    stub = SimpleNamespace(labels=labels)
    assert event_word(stub, [(1, 1), (1, 2), (2, 2), (2, 1), (1, 1), (0, 1), (1, 1)]) == (
        0, 1, 2, 3, 0, 0,
    )


def test_bumping_the_border_emits_nothing_new():
    # A labelled cell on the border is impossible; staying put on a labelled cell is the same
    # transition as a bump, so check both the real bump and the stay-put rule.
    world = world_of(TWO_REGIONS)
    rep = replay(world, (0, 0), ["up", "left", "up", "left"])
    assert rep.states == ((0, 0),) * 5
    assert rep.word == () and rep.step_events == (None,) * 4
    # in the region and bumping the border of the map at the far side
    rep = replay(world, (6, 8), ["down", "right", "up", "up", "left", "left", "down", "down"])
    assert rep.states[1:3] == ((6, 8), (6, 8))
    assert rep.word == (1,)
    labels = np.full((3, 3), NO_LABEL, dtype=np.int8)
    labels[0, 0] = 2
    assert emits(labels, (0, 0), (0, 0)) is None
    assert event_word(SimpleNamespace(labels=labels), [(0, 0), (0, 0), (0, 0)]) == (2,)


walks = st.tuples(
    grids.filter(lambda g: g.size > 1),
    st.integers(0, 2**32 - 1),
    st.lists(st.sampled_from([0, 1, 2, 3, *ACTIONS]), max_size=40),
)


@settings(max_examples=150, deadline=None)
@given(walks)
def test_replay_matches_reference(walk):
    grid, s, actions = walk
    world = GridMap(grid)
    h, w = grid.shape
    rng = np.random.default_rng(s)
    start = (int(rng.integers(h)), int(rng.integers(w)))
    states = [start]
    for a in actions:
        ai = ACTIONS.index(a) if isinstance(a, str) else a
        states.append(ref_step(h, w, states[-1], ai))
    expected = ref_word(ref_labels(grid), states)
    rep = replay(world, start, actions)
    assert rep.states == tuple(states)
    assert rep.word == expected
    assert event_word(world, states) == expected
    assert len(rep.step_events) == len(actions)
    indices = [e for e in rep.step_events if e is not None]
    first = 1 if world.label(start) is not None else 0
    assert indices == list(range(first, len(expected)))
    # the demonstration checks against its own word, and as a free demonstration
    assert check_demonstration(world, start, actions, expected).word == expected
    assert check_demonstration(world, list(start), actions, list(expected)).word == expected
    assert check_demonstration(world, start, actions, None).word == expected
    # and it fails against any other word of the same length or one symbol longer
    for other in [(*expected, 0), expected[:-1]] if expected else [(0,), (1, 2)]:
        with pytest.raises(ReplayError):
            check_demonstration(world, start, actions, other)


# ---------------------------------------------------------------------- parse_action


def test_parse_action():
    for i, name in enumerate(ACTIONS):
        assert parse_action(name) == i
        assert parse_action(i) == i
    for bad in ["UP", "north", "", " up", -1, 4, 10, True, False, None, 1.0, np.int64(4)]:
        with pytest.raises(ValueError):
            parse_action(bad)


def test_parse_action_numpy_integers():
    # actions coming out of numpy arrays (rollouts) are indices too
    for i in range(4):
        for t in (np.int8, np.int32, np.int64, np.uint8):
            got = parse_action(t(i))
            assert got == i and type(got) is int
    world = world_of(TWO_REGIONS)
    rep = replay(world, (1, 0), np.array([3, 3, 2]))
    assert rep.states[-1] == (1, 1) and rep.word == (0,)


# ------------------------------------------------------------------ check_demonstration


@pytest.mark.parametrize("start", [(-1, 0), (0, -1), (7, 0), (0, 9), (7, 9), (100, 100), (1,),
                                   (1, 2, 3), ()])
def test_start_off_the_map(start):
    world = world_of(TWO_REGIONS)
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, start, ["up"], None)
    assert exc.value.step == -1
    assert isinstance(exc.value, ValueError)
    with pytest.raises(ReplayError):
        replay(world, start, [])


def test_unknown_action_names_the_step():
    world = world_of(TWO_REGIONS)
    for word in [None, (), (0,)]:
        with pytest.raises(ReplayError) as exc:
            check_demonstration(world, (0, 0), ["up", "down", "jump", "left"], word)
        assert exc.value.step == 2
        assert "step 2" in str(exc.value) and "jump" in str(exc.value)
    with pytest.raises(ReplayError) as exc:
        replay(world, (0, 0), [0, 7])
    assert exc.value.step == 1


def test_wrong_region_entered_names_the_step():
    world = world_of(TWO_REGIONS)
    actions = ["down", "down", "down", "right", "right", "right", "right"]  # (1,2) -> tree
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (1, 2), actions, (0, 2))
    assert exc.value.step == 6
    assert "step 6" in str(exc.value)
    assert "R1" in exc.value.reason and "R2" in exc.value.reason
    # from an unlabelled start: first event at step 1, word wants something else
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (1, 0), ["right", "right"], (3,))
    assert exc.value.step == 0 and "R0" in exc.value.reason and "R3" in exc.value.reason


def test_start_cell_emitting_the_wrong_symbol():
    world = world_of(TWO_REGIONS)
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (1, 1), ["left"], (1,))
    assert exc.value.step == -1
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (1, 1), [], ())
    assert exc.value.step == -1


def test_entering_a_region_after_the_word_is_complete():
    world = world_of(TWO_REGIONS)
    actions = ["right", "right", "down", "down"]  # (1,0) -> building at step 0; leaves at 2
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (1, 0), actions, ())
    assert exc.value.step == 0
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (4, 6), ["up", "down"], (1,))
    assert exc.value.step == 1 and "complete" in exc.value.reason


def test_unfinished_word():
    world = world_of(TWO_REGIONS)
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (1, 0), ["right", "right"], (0, 1))
    assert "1 of the word's 2" in exc.value.reason
    assert exc.value.step == 1
    with pytest.raises(ReplayError) as exc:
        check_demonstration(world, (0, 0), [], (0,))
    assert "0 of the word's 1" in exc.value.reason


def test_valid_demonstrations_accepted():
    world = world_of(TWO_REGIONS)
    actions = ["down", "down", "down", "right", "right", "right", "right"]
    rep = check_demonstration(world, (1, 2), actions, (0, 1))
    assert rep.word == (0, 1) and rep.states[-1] == (4, 6)
    # keeps going after the word, emitting nothing more: still exactly the word
    rep = check_demonstration(world, (1, 2), [*actions, "down", "down"], [0, 1])
    assert rep.states[-1] == (6, 6)
    # integer actions and a numpy start
    rep = check_demonstration(world, np.array([1, 2]), [1, 1, 1, 3, 3, 3, 3], (0, 1))
    assert rep.word == (0, 1)
    assert check_demonstration(world, (0, 0), [], ()).word == ()


def test_free_demonstration_accepts_any_word():
    world = world_of(TWO_REGIONS)
    for start, actions, word in [
        ((0, 0), [], ()),
        ((1, 1), [], (0,)),
        ((1, 2), ["down", "down", "down", "right", "right", "right", "right"], (0, 1)),
        ((4, 6), ["up", "down", "up", "down"], (1, 1, 1)),
    ]:
        rep = check_demonstration(world, start, actions, None)
        assert rep.word == word


@pytest.mark.parametrize("word", [(7,), (-1,), (0, 9), (4,)])
def test_words_with_symbols_outside_the_alphabet_fail_cleanly(word):
    world = world_of(TWO_REGIONS)
    for start, actions in [((1, 1), []), ((1, 0), ["right"]), ((0, 0), []),
                           ((1, 2), ["down", "down", "down", "right", "right", "right", "right"])]:
        with pytest.raises(ReplayError):
            check_demonstration(world, start, actions, word)


def test_replay_error_fields():
    err = ReplayError(3, "bad")
    assert err.step == 3 and err.reason == "bad" and str(err) == "step 3: bad"
    err = ReplayError(-1, "off")
    assert err.step == -1 and str(err) == "off"
    assert isinstance(err, ValueError)
