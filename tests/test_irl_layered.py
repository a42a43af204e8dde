"""The layered soft VI ("layered-vi"): its layers, its colouring, and its values, policies and
gradients against the dense reference on random products (random task DFAs, slip, terminal
states), in float64."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from server.learning.dfa import task1
from server.learning.irl import DemoPairs, IRLObjective, LayeredSoftVI
from server.learning.layered_vi import build_layers, cell_colours, memory_layers
from server.learning.mapgen import generate_map
from server.learning.product import ProductMDP, dfa_memory, memoryless, visited_bits
from server.learning.reward_net import RewardNet
from server.learning.soft_bellman import Dynamics
from server.learning.world import GridMap
from server.learning.worlds import World
from testkit.irl_reference import DenseSoftVI
from testkit.paper import N_SYMBOLS
from testkit.taskgen import random_dfa


def _random_product(seed: int, slip: float, shape=(6, 7)) -> ProductMDP:
    rng = np.random.default_rng(seed)
    dfa = random_dfa(int(rng.integers(3, 7)), N_SYMBOLS, rng, absorbing_accepting=seed % 2 == 0)
    world = GridMap(generate_map(8, 8, seed=seed).grid[: shape[0], : shape[1]], slip=slip)
    return ProductMDP(world, dfa_memory(dfa))


@pytest.mark.parametrize("memory", [dfa_memory(task1()), visited_bits(N_SYMBOLS), memoryless(N_SYMBOLS)],
                         ids=["task1", "irl-ib", "memoryless"])
def test_layers_cover_the_live_states_and_read_only_downstream(memory):
    dyn = Dynamics(ProductMDP(generate_map(12, 12, seed=2), memory), torch.float64)
    layers = build_layers(dyn)
    order = torch.cat([layer.order for layer in layers])
    assert torch.equal(order.sort().values, torch.arange(dyn.n_live))  # each state once
    done = torch.zeros(dyn.n_live + 1, dtype=torch.bool)
    done[-1] = True  # the terminal slot
    nxt = dyn.next_live.view(-1, dyn.n_live).long()
    for layer in layers:
        # what a layer reads outside itself is solved already (or terminal)
        assert bool(done[layer.boundary].all())
        mine = torch.zeros_like(done)
        mine[layer.order] = True
        assert bool((mine | done)[nxt[:, layer.order]].all())
        done |= mine
    if memory.kind == "memoryless":
        assert len(layers) == 1
    if memory.kind == "irl-ib":  # visited bits only grow: a layer per number of bits
        assert len(layers) == 5
    if memory.kind == "dfa":  # task1: the failure sink first, q0 last
        assert [len(ks) for ks in memory_layers(dyn)] == [1, 2, 2, 1]


def test_colouring_is_proper_for_four_and_for_eight_moves():
    world = generate_map(9, 11, seed=1)
    colour = cell_colours(world)
    moved = world.next_cell != np.arange(world.n_cells)[:, None]
    assert set(colour.tolist()) == {0, 1}
    assert not (colour[world.next_cell] == colour[:, None])[moved].any()
    # a world with the diagonal moves too: the checkerboard no longer does, four colours do
    h, w = 5, 6
    row, col = np.divmod(np.arange(h * w), w)
    moves = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]
    nxt = np.stack([np.clip(row + dr, 0, h - 1) * w + np.clip(col + dc, 0, w - 1)
                    for dr, dc in moves], 1)
    kings = cell_colours(SimpleNamespace(n_cells=h * w, width=w, next_cell=nxt))
    assert len(set(kings.tolist())) == 4
    moved = nxt != np.arange(h * w)[:, None]
    assert not (kings[nxt] == kings[:, None])[moved].any()


@pytest.mark.parametrize("slip", [0.0, 0.2])
# the first seed in the fast lane, the others with the slow tests
@pytest.mark.parametrize("seed", [0, *(pytest.param(s, marks=pytest.mark.slow) for s in range(1, 6))])
def test_random_products_match_the_dense_reference(seed, slip):
    """Values, policy, likelihood and gradient of layered VI against the dense oracle and
    against soft-vi, at the service's discount, from random demonstrated pairs (some at
    terminal states, which every solver drops)."""
    mdp = _random_product(seed, slip)
    rng = np.random.default_rng(seed)
    demos = DemoPairs(torch.from_numpy(rng.integers(0, mdp.n_states, 30)),
                      torch.from_numpy(rng.integers(0, 4, 30)))
    torch.manual_seed(seed)
    net = RewardNet(mdp.memory.feature_dim).double()
    with torch.no_grad():  # some scale, so the policy is far from uniform
        for p in net.parameters():
            p.mul_(3.0)
    gamma = 0.995
    solvers = [LayeredSoftVI.for_product(mdp, demos, gamma, 1e-12, torch.float64),
               IRLObjective.for_product(mdp, demos, gamma, 1e-12, torch.float64),
               DenseSoftVI(mdp, demos, gamma)]
    for s in solvers[:2]:
        s.occ_tol = 1e-15
    steps, grads = [], []
    for s in solvers:
        net.zero_grad()
        steps.append(s.accumulate_gradient(net))
        grads.append(torch.cat([p.grad.reshape(-1) for p in net.parameters()]))
    ours, reference = grads[0], grads[2]
    assert float((ours - reference).abs().max()) < 1e-8 * max(1.0, float(reference.abs().max()))
    assert float((ours - grads[1]).abs().max()) < 1e-8 * max(1.0, float(reference.abs().max()))
    ll = steps[2].log_likelihood
    assert abs(steps[0].log_likelihood - ll) < 1e-9 * max(1.0, abs(ll))
    assert float((steps[0].policy - steps[2].policy).abs().max()) < 1e-9
    live = torch.from_numpy(~mdp.terminal)
    q, q_ref = solvers[0].warm_start(), solvers[2].warm_start()
    assert float((q[live] - q_ref[live]).abs().max()) < 1e-8 * max(1.0, float(q_ref.abs().max()))


def test_layered_vi_takes_fewer_sweeps_where_a_sink_converges_slowly():
    """task1's failure state holds the sweep count of the whole product in soft-vi; layer by
    layer only that layer pays for it."""
    mdp = ProductMDP(generate_map(16, 16, seed=3), dfa_memory(task1()))
    torch.manual_seed(0)
    net = RewardNet(mdp.memory.feature_dim)
    demos = DemoPairs.from_arrays([])
    layered = LayeredSoftVI.for_product(mdp, demos, 0.995, 1e-4)
    plain = IRLObjective.for_product(mdp, demos, 0.995, 1e-4)
    with torch.no_grad():
        r = layered.live_reward(net)
        (_, v1, it1), (_, v2, it2) = layered._vi(r, None), plain._vi(r, None)
    assert it1 < 0.6 * it2
    # both within gamma / (1 - gamma) tol (float32: the tolerance floor) of the fixed point
    assert float((v1 - v2).abs().max()) < 0.1


#: eight moves and a blocking object: a move into a wall stays put, and no two-colouring of
#: the cells is proper
KINGS = World.from_json({
    "objects": [{"name": "floor"}, {"name": "wall", "blocks": True}, {"name": "a"},
                {"name": "b"}, {"name": "c"}, {"name": "d"}],
    "regions": [{"name": k, "object": k} for k in "abcd"],
    "labelling": "cell", "moves": 8})


def _kings_map(slip: float) -> GridMap:
    rng = np.random.default_rng(5)
    grid = rng.choice(6, size=(6, 7), p=[0.45, 0.2, 0.1, 0.1, 0.1, 0.05])
    return GridMap(grid, slip=slip, world=KINGS)


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_eight_moves_and_walls_match_the_dense_reference(slip):
    """Eight moves (no proper two-colouring: the 4-colouring, or any, gives the same fixed
    point) and walls: values, policy, likelihood and gradient against the dense oracle."""
    rng = np.random.default_rng(7)
    dfa = random_dfa(4, KINGS.n_symbols, rng, absorbing_accepting=True)
    world = _kings_map(slip)
    assert world.blocked.any()
    mdp = ProductMDP(world, dfa_memory(dfa))
    assert mdp.next_state.shape == (mdp.n_states, 8)
    assert len(set(cell_colours(world).tolist())) == 4
    demos = DemoPairs(torch.from_numpy(rng.integers(0, mdp.n_states, 30)),
                      torch.from_numpy(rng.integers(0, 8, 30)))
    torch.manual_seed(3)
    net = RewardNet(mdp.memory.feature_dim, n_actions=8).double()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(3.0)
    layered = LayeredSoftVI.for_product(mdp, demos, 0.995, 1e-12, torch.float64)
    layered.occ_tol = 1e-15
    dense = DenseSoftVI(mdp, demos, 0.995)
    grads, steps = [], []
    for s in (layered, dense):
        net.zero_grad()
        steps.append(s.accumulate_gradient(net))
        grads.append(torch.cat([p.grad.reshape(-1) for p in net.parameters()]))
    scale = max(1.0, float(grads[1].abs().max()))
    assert float((grads[0] - grads[1]).abs().max()) < 1e-8 * scale
    assert abs(steps[0].log_likelihood - steps[1].log_likelihood) < 1e-9 * max(
        1.0, abs(steps[1].log_likelihood))
    assert float((steps[0].policy - steps[1].policy).abs().max()) < 1e-9
