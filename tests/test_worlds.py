"""Worlds (server/learning/worlds.py) through every layer that reads one: labels, walls and
8 moves in replay, the planner, the region graph and the product MDP (held to the reference
BFS of testkit/planner_reference.py, which works its moves out cell by cell), the generator,
task files by region name, and that no copy of the paper's world is left outside its
definition."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.learning.dfa import DFA, DFAFormatError, task1
from server.learning.mapgen import generate_layout, generate_map, labelled_components, map_problems
from server.learning.planner import executable, plan
from server.learning.product import ProductMDP, dfa_memory
from server.learning.world import (
    NO_LABEL,
    PAPER,
    GridMap,
    ReplayError,
    World,
    check_demonstration,
    event_word,
    replay,
)
from server.learning.worlds import WorldError
from testkit import planner_reference as reference
from testkit.taskgen import generate_task

ROOT = Path(__file__).resolve().parents[1]

WAREHOUSE = {
    "objects": [{"name": "floor"}, {"name": "wall", "blocks": True}, {"name": "charger"},
                {"name": "shelf"}, {"name": "dock"}, {"name": "wet floor"}],
    "regions": [{"name": "charger", "object": "charger"}, {"name": "shelf", "object": "shelf"},
                {"name": "dock", "object": "dock"}, {"name": "wet", "object": "wet floor"}],
    "labelling": "cell",
    "moves": 8,
}


def world_of(**changes) -> World:
    return World.from_json({**WAREHOUSE, **changes})


# ----------------------------------------------------------------------------- definition

def test_paper_world_is_the_default_and_round_trips():
    assert GridMap(np.ones((4, 4), dtype=np.int64)).world is PAPER
    assert World.from_json("paper") is PAPER and World.from_json(None) is PAPER
    again = World.from_json(PAPER.to_json())
    assert again == PAPER and again.fingerprint == PAPER.fingerprint
    assert PAPER.object_names == ("building", "grass", "tree", "rock", "barrel", "tile")
    assert PAPER.region_names == ("building", "tree", "barrel", "rock")
    assert PAPER.actions == ("up", "down", "left", "right") and not PAPER.has_walls


def test_fingerprint_is_the_canonical_json_and_ignores_colours():
    w = world_of()
    coloured = World.from_json({**WAREHOUSE, "objects": [
        {**o, "colour": "#123456"} for o in WAREHOUSE["objects"]]})
    assert coloured.fingerprint == w.fingerprint
    assert world_of(moves=4).fingerprint != w.fingerprint
    assert world_of(labelling="majority").fingerprint != w.fingerprint
    assert World.from_json({**w.to_json(), "fingerprint": w.fingerprint}) == w
    with pytest.raises(WorldError, match="fingerprint"):
        World.from_json({**w.to_json(), "fingerprint": "0" * 32})


@pytest.mark.parametrize(("change", "message"), [
    ({"objects": [{"name": "only"}], "regions": [{"name": "r", "object": 0}]},
     "2 to 16 objects"),
    ({"objects": [{"name": f"o{i}"} for i in range(17)], "regions": [{"name": "r", "object": 0}]},
     "2 to 16 objects"),
    ({"regions": []}, "1 to 8 region"),
    ({"regions": [{"name": f"r{i}", "object": "floor"} for i in range(9)]}, "1 to 8 region"),
    ({"regions": [{"name": "a", "object": "floor"}, {"name": "b", "object": "floor"}]},
     "another region type"),
    ({"regions": [{"name": "w", "object": "wall"}]}, "blocks"),
    ({"regions": [{"name": "3", "object": "dock"}]}, "integer"),
    ({"regions": [{"name": "x", "object": "lava"}]}, "not one of"),
    ({"moves": 6}, "4 or 8"),
    ({"labelling": "nearest"}, "labelling"),
    ({"objects": [{"name": "a"}, {"name": "a"}], "regions": [{"name": "r", "object": 0}]},
     "twice"),
    ({"objects": [{"name": "a", "colour": "red"}, {"name": "b"}],
      "regions": [{"name": "r", "object": "a"}]}, "#rrggbb"),
    ({"objects": [{"name": "a", "blocks": "yes"}, {"name": "b"}]}, "true or false"),
    ({"regions": [{"name": "r", "object": True}]}, "not one of"),
    ({"colour": "#000000"}, "unknown world field"),
])
def test_bad_worlds_are_refused_with_a_reason(change, message):
    with pytest.raises(WorldError, match=message):
        World.from_json({**WAREHOUSE, **change})


def test_cell_labelling_and_given_labels():
    w = world_of()
    grid = np.array([[0, 2, 0], [1, 3, 4], [5, 0, 0]])
    m = GridMap(grid, world=w)
    assert m.labels.tolist() == [[-1, 0, -1], [-1, 1, 2], [3, -1, -1]]
    given = np.full((3, 3), NO_LABEL)
    given[0, 0] = 2
    g = GridMap(grid, world=w, given_labels=given)
    assert g.labels[0, 0] == 2 and g.labels[0, 1] == NO_LABEL
    assert g.fingerprint != m.fingerprint
    with pytest.raises(ValueError, match="blocks"):
        GridMap(grid, world=w, given_labels=np.where(grid == 1, 0, NO_LABEL))
    with pytest.raises(ValueError, match="not a symbol"):
        GridMap(grid, world=w, given_labels=np.full((3, 3), 7))
    with pytest.raises(ValueError, match=r"object ids 0\.\.5"):
        GridMap(np.full((3, 3), 6), world=w)


# ----------------------------------------------------------------------------- walls, moves

def test_walls_stop_moves_and_replays_stay_put():
    w = world_of()
    grid = np.zeros((3, 3), dtype=np.int64)
    grid[1, 1] = 1  # a wall in the middle
    grid[0, 2] = 4  # dock
    m = GridMap(grid, world=w)
    rep = replay(m, (1, 0), ["right", "right", "up-right", "up", "right"])
    assert rep.states == ((1, 0), (1, 0), (1, 0), (0, 1), (0, 1), (0, 2))
    assert rep.word == (2,)
    with pytest.raises(ReplayError, match="blocks"):
        replay(m, (1, 1), [])
    with pytest.raises(ReplayError, match="unknown action"):
        replay(GridMap(grid, world=world_of(moves=4)), (0, 0), ["down-right"])
    # a diagonal is stopped only by its target cell
    assert m.step((0, 0), m.actions.index("down-right")) == (0, 0)
    assert m.step((1, 0), m.actions.index("up-right")) == (0, 1)


def test_planner_goes_round_walls_and_nothing_starts_on_one():
    w = world_of(moves=4)
    grid = np.zeros((5, 5), dtype=np.int64)
    grid[0:4, 2] = 1  # a wall with a gap at the bottom
    grid[0, 4] = 2  # charger
    m = GridMap(grid, world=w)
    start, actions = plan(m, (0,), start=(0, 0))
    assert check_demonstration(m, start, actions, (0,)).word == (0,)
    assert len(actions) == len(reference.plan(m, (0,), (0, 0))[1]) == 12
    assert plan(m, (0,), start=(1, 2)) is None  # on the wall
    best, _ = plan(m, ())
    assert not m.blocked[best]
    # a walled-in charger: a walk can start on it, but not come to it, nor leave and re-enter
    grid[1, 4] = grid[0, 3] = 1
    closed = GridMap(grid, world=w)
    assert executable(closed, (0,)) and plan(closed, (0,), start=(0, 0)) is None
    assert not executable(closed, (0, 0)) and not reference.executable(closed, (0, 0))


def random_world_map(seed: int) -> GridMap:
    rng = np.random.default_rng(seed)
    labelling = ("cell", "majority")[int(rng.integers(2))]
    moves = (4, 8)[int(rng.integers(2))]
    w = world_of(labelling=labelling, moves=moves)
    h, wd = int(rng.integers(3, 8)), int(rng.integers(3, 8))
    p = np.array([0.45, 0.2, 0.1, 0.1, 0.1, 0.05])
    if labelling == "majority":  # blocks of region objects, so that some regions form
        grid = np.zeros((h, wd), dtype=np.int64)
        for _ in range(3):
            r, c = int(rng.integers(h - 2)), int(rng.integers(wd - 2))
            grid[r:r + 3, c:c + 3] = int(rng.integers(2, 6))
        walls = rng.random((h, wd)) < 0.2
        grid[walls] = 1
    else:
        grid = rng.choice(6, size=(h, wd), p=p)
    if (grid == 1).all():
        grid[0, 0] = 0
    return GridMap(grid, world=w)


@settings(max_examples=120, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.integers(0, 3), max_size=4),
       st.integers(0, 63))
def test_walls_and_8_moves_agree_with_the_reference_bfs(seed, word, start_at):
    m = random_world_map(seed)
    word = tuple(word)
    # the map's successor table is what the reference works out cell by cell
    assert m.next_cell.tolist() == reference._moves(m)
    assert executable(m, word) == reference.executable(m, word)
    start = m.cell(start_at % m.n_cells)
    ours, ref = plan(m, word, start), reference.plan(m, word, start)
    assert (ours is None) == (ref is None)
    if ours is not None:
        assert len(ours[1]) == len(ref[1])
        assert check_demonstration(m, ours[0], ours[1], word).word == word
    free = plan(m, word, rng=np.random.default_rng(seed))
    assert (free is None) == (reference.plan(m, word) is None)
    if free is not None:
        assert not m.blocked[free[0]]
        assert check_demonstration(m, free[0], free[1], word).word == word


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.integers(0, 7), min_size=1, max_size=12),
       st.integers(0, 63))
def test_product_steps_like_a_replay(seed, moves, start_at):
    m = random_world_map(seed)
    moves = [a % m.n_actions for a in moves]
    dfa = DFA(np.asarray(task1().transitions), task1().accepting)
    mdp = ProductMDP(m, dfa_memory(dfa, terminal_accepting=False))
    assert mdp.next_state.shape == (mdp.n_states, m.n_actions)
    assert mdp.direction_probs.shape == (m.n_actions, m.n_actions)
    standable = np.flatnonzero(~m.blocked.reshape(-1))
    start = m.cell(int(standable[start_at % len(standable)]))
    rep = replay(m, start, moves)
    z = mdp.initial_state(m.index(start))
    for a, cell in zip(moves, rep.states[1:], strict=True):
        z = int(mdp.next_state[z, a])
        assert z % m.n_cells == m.index(cell)
    assert z // m.n_cells == dfa.run(rep.word)
    assert event_word(m, rep.states) == rep.word


def test_slip_spreads_over_the_worlds_moves():
    m = GridMap(np.zeros((3, 3), dtype=np.int64), slip=0.35, world=world_of())
    p = m.action_probabilities(0)
    assert len(p) == 8 and p[0] == pytest.approx(0.65) and p[1:] == pytest.approx([0.05] * 7)


# ----------------------------------------------------------------------------- generator

def test_generator_makes_walled_8_move_maps_with_every_region_reachable():
    w = world_of()
    gen = generate_layout(24, 24, seed=3, world=w)
    m = gen.world
    assert m.world == w and not map_problems(m, list(gen.regions))
    assert m.blocked.mean() >= 0.15
    comps = labelled_components(m.labels, w.deltas)
    for k in range(w.n_symbols):
        assert sum(1 for kind, _ in comps if kind == k) >= 2
        assert executable(m, (k,))
    assert np.array_equal(generate_map(24, 24, seed=3, world=w).grid, m.grid)
    eight = World.from_json({
        "objects": [{"name": "ground"}, {"name": "grass"}]
        + [{"name": f"thing {i}"} for i in range(8)],
        "regions": [{"name": f"place {i}", "object": f"thing {i}"} for i in range(8)],
        "labelling": "majority", "moves": 4})
    big = generate_layout(32, 32, seed=1, world=eight)
    assert not map_problems(big.world, list(big.regions))


def test_generator_needs_a_floor_object():
    w = World.from_json({"objects": [{"name": "a"}, {"name": "wall", "blocks": True}],
                         "regions": [{"name": "a", "object": "a"}], "labelling": "cell"})
    with pytest.raises(RuntimeError, match="floor"):
        generate_map(10, 10, world=w)


def test_tasks_of_a_world_use_its_alphabet():
    rng = np.random.default_rng(0)
    for n in (2, 3, 6, 8):
        t = generate_task(rng, n_symbols=n)
        assert t.dfa.n_symbols == n
    with pytest.raises(ValueError, match="fits"):
        generate_task(rng, "avoid_until", n_symbols=2)


def test_task_files_by_region_name():
    w = world_of()
    names = {"charger": "q1", "shelf": "qf", "dock": "qf", "wet": "qf"}
    data = {"states": ["q0", "q1", "q2", "qf"], "initial": "q0", "accepting": ["q2"],
            "transitions": {"q0": names,
                            "q1": {"0": "q1", "1": "q2", "2": "qf", "3": "qf"},
                            "q2": dict.fromkeys(w.region_names, "q2"),
                            "qf": dict.fromkeys(w.region_names, "qf")}}
    dfa = DFA.from_json(data, symbols=w.region_names)
    assert dfa.n_symbols == 4 and dfa.accepts((0, 1)) and not dfa.accepts((1,))
    with pytest.raises(DFAFormatError, match="index"):
        DFA.from_json(data)  # names need a world
    data["transitions"]["q0"] = {**names, "lava": "qf"}
    with pytest.raises(DFAFormatError, match="lava"):
        DFA.from_json(data, symbols=w.region_names)


# ----------------------------------------------------------------------------- one definition

#: the definition, and the tests' names for it (each read off the definition)
DEFINITIONS = {"server/learning/worlds.py", "testkit/paper.py"}
PAPER_COPIES = [
    r"\b_REGION_OBJECTS\b", r"\bREGION_OBJECT\s*[:=]", r"le=5\b", r"object ids 0\.\.5",
    r"N_SYMBOLS\s*=\s*4", r"N_ACTIONS\s*=\s*4", r"N_OBJECTS\s*=\s*6",
    r"[(\[]\s*\"building\",\s*\"grass\"", r"\"R0 building\"", r"action4",
    # the browser's copies: region keys and colours, per-region counts, a fixed set of moves
    r"key:\s*\"R0\"", r"#7c5cd6|#13875f|#d9780b|#2f6db5", r"counts\[3\]",
    r"\[\s*0,\s*0,\s*0,\s*0\s*\]", r"\bOBJECT_(FILL|MARK)\b", r"a\s*<\s*4;",
]


def test_no_copy_of_the_paper_world_outside_its_definition():
    """The paper's objects, region types and moves are defined once, in worlds.py."""
    files = subprocess.run(["git", "ls-files", "server", "client", "benchmarks", "testkit", "web"],
                           cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    found = []
    for f in files:
        if f in DEFINITIONS or not f.endswith((".py", ".js", ".html", ".css")):
            continue
        text = (ROOT / f).read_text()
        found += [f"{f}: {p}" for p in PAPER_COPIES if re.search(p, text)]
    assert not found


# ----------------------------------------------------------------------------- end to end

def test_atig_learns_a_task_of_a_walled_8_move_world():
    """A lab's own floor: charger, then shelf; learned exactly, and its policy does it on the
    training map with a network of the world's widths."""
    from server.learning.atig import run_atig
    from server.learning.demonstrator import ScriptedDemonstrator
    from server.learning.params import AtigParams
    from server.learning.training import TrainingParams
    from testkit.taskgen import sequences_task

    w = world_of()
    m = generate_map(12, 12, seed=2, world=w)
    assert m.blocked.any()
    task = sequences_task([(0, 1)], w.n_symbols)  # charger, then shelf; anything else fails
    demonstrator = ScriptedDemonstrator(m, task, demonstrations_per_word=6, seed=1)
    result = run_atig(m, demonstrator, AtigParams(training=TrainingParams(max_steps=60), seed=0))
    assert result.dfa is not None and result.dfa.equivalent(task)
    assert result.iterations[-1]["success_ratio"] >= 0.9
    assert result.memory is not None and result.training is not None
    state = result.training.net_state
    assert state["conv.0.weight"].shape[1] == w.n_objects
    assert state["fc1.weight"].shape[1] == 200 + result.memory.feature_dim + 8
    for d in result.demonstrations:
        assert not m.blocked[d.start]
