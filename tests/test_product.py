"""The product MDP: the memory moves only on subgoal events; accepting states are terminal."""

import numpy as np

from server.learning.dfa import task3
from server.learning.product import ProductMDP, dfa_memory, memoryless, visited_bits
from server.learning.world import GridMap, replay
from testkit.paper import BUILDING, DOWN, GRASS, N_SYMBOLS, RIGHT, TREE


def _world():
    grid = np.full((7, 9), GRASS)
    grid[0:3, 0:3] = BUILDING  # R0 centre (1,1)
    grid[0:3, 5:8] = TREE  # R1 centre (1,6)
    return GridMap(grid)


def test_memory_follows_event_word_of_the_replay():
    world = _world()
    mdp = ProductMDP(world, dfa_memory(task3()))
    start, actions = (4, 1), [0, 0, 0, RIGHT, RIGHT, RIGHT, RIGHT, RIGHT, DOWN, 0]
    rep = replay(world, start, actions)
    assert rep.word == (0, 1, 1)  # down to the border of R1 and back up re-enters it
    z = mdp.initial_state(world.index(start))
    for a in actions:
        z = int(mdp.next_state[z, a])
    assert z // world.n_cells == task3().run(rep.word)
    assert z % world.n_cells == world.index(rep.states[-1])


def test_start_on_region_steps_memory_and_accepting_is_terminal():
    world = _world()
    mem = dfa_memory(task3())
    mdp = ProductMDP(world, mem)
    z0 = mdp.initial_state(world.index((1, 1)))
    assert z0 // world.n_cells == task3().step(0, 0)
    acc = next(iter(task3().accepting))
    assert mdp.terminal[acc * world.n_cells + 5]
    assert not mdp.terminal[z0]
    assert mdp.next_state.shape == (mdp.n_states, 4)


def test_baseline_memories():
    assert memoryless(N_SYMBOLS).n_states == 1 and memoryless(N_SYMBOLS).feature_dim == 0
    ib = visited_bits(N_SYMBOLS)
    assert ib.n_states == 16 and ib.feature_dim == 4
    assert ib.run([0, 2, 0]) == 0b0101
    assert list(ib.features[0b0101]) == [1, 0, 1, 0]


def test_slip_probabilities_sum_to_one():
    world = GridMap(_world().grid, slip=0.3)
    mdp = ProductMDP(world, memoryless(N_SYMBOLS))
    p = mdp.direction_probs
    assert np.allclose(p.sum(1), 1.0)
    assert np.isclose(p[0, 0], 0.7) and np.isclose(p[0, 1], 0.1)
