"""The exact likelihood gradient (signed occupancy + one backward) against autograd through
unrolled soft value iteration and against the dense reference solver, in float64."""

import numpy as np
import pytest
import torch

from server.learning.dfa import task2
from server.learning.irl import DemoPairs, IRLObjective, LayeredSoftVI
from server.learning.mapgen import generate_map
from server.learning.planner import plan
from server.learning.product import ProductMDP, dfa_memory, visited_bits
from server.learning.reward_net import RewardNet, map_from_patches, neighbourhoods
from server.learning.soft_bellman import Dynamics
from server.learning.world import GridMap, parse_action
from testkit.irl_reference import DenseSoftVI
from testkit.paper import N_SYMBOLS

#: the service's solvers, each held to autograd and to the dense reference
SOLVER_CLASSES = pytest.mark.parametrize("solver", [IRLObjective, LayeredSoftVI],
                                         ids=["soft-vi", "layered-vi"])


def _objective(slip: float, memory, solver=IRLObjective):
    world = GridMap(generate_map(9, 9, seed=1).grid, slip=slip)
    mdp = ProductMDP(world, memory)
    rng = np.random.default_rng(0)
    pairs = []
    for _ in range(3):
        start, actions = plan(world, (0, 1, 2, 3), rng=rng)
        pairs.append(mdp.project(start, [parse_action(a) for a in actions]))
    dyn = Dynamics(mdp, torch.float64)
    obj = solver(dyn, neighbourhoods(world, torch.float64),
                 torch.from_numpy(memory.features).double(), DemoPairs.from_arrays(pairs),
                 gamma=0.9, vi_tol=1e-13, occ_tol=1e-15)
    return obj


def _flat_grad(net):
    return torch.cat([p.grad.reshape(-1) for p in net.parameters()]).clone()


def _unrolled_soft_vi(mdp: ProductMDP, r: torch.Tensor, gamma: float) -> torch.Tensor:
    """Q after 500 plain soft VI sweeps from the successor table, differentiable in ``r``."""
    nxt, probs = torch.from_numpy(mdp.next_state), torch.from_numpy(mdp.direction_probs)
    live = torch.from_numpy(~mdp.terminal).double()
    q = r
    for _ in range(500):
        q = r + gamma * (torch.logsumexp(q, 1) * live)[nxt] @ probs.T
    return q


@SOLVER_CLASSES
@pytest.mark.parametrize("slip", [0.0, 0.2])
@pytest.mark.parametrize("memory", [dfa_memory(task2()), visited_bits(N_SYMBOLS)], ids=["dfa", "irl-ib"])
def test_gradient_matches_autograd_through_unrolled_soft_vi(slip, memory, solver):
    torch.manual_seed(0)
    obj = _objective(slip, memory, solver)
    net = RewardNet(memory.feature_dim).double()
    # give the reward some scale so the policy is far from uniform
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(3.0)
    net.zero_grad()
    obj.accumulate_gradient(net)
    ours = _flat_grad(net)

    net.zero_grad()
    r = DenseSoftVI(obj.dyn.mdp, obj.demos, obj.gamma).reward_table(net)
    q = _unrolled_soft_vi(obj.dyn.mdp, r, obj.gamma)
    logp = q - torch.logsumexp(q, 1, keepdim=True)
    (-logp[obj.demos.z, obj.demos.a].sum()).backward()
    reference = _flat_grad(net)

    assert reference.norm() > 1e-3
    assert float((ours - reference).abs().max()) < 1e-8


def _small_problem(slip: float, memory, n_demos: int = 40):
    """A 6 x 7 map (small enough for the reference's dense solve over all (z, a)) and random
    demonstrated pairs, some of them at terminal states (both solvers drop those)."""
    world = GridMap(generate_map(8, 8, seed=1).grid[:6, :7], slip=slip)
    mdp = ProductMDP(world, memory)
    rng = np.random.default_rng(0)
    z, a = rng.integers(0, mdp.n_states, n_demos), rng.integers(0, 4, n_demos)
    return mdp, DemoPairs(torch.from_numpy(z), torch.from_numpy(a))


def _scaled_net(memory) -> RewardNet:
    torch.manual_seed(0)
    net = RewardNet(memory.feature_dim).double()
    with torch.no_grad():  # some scale, so the policy is far from uniform
        for p in net.parameters():
            p.mul_(3.0)
    return net


SLOW = pytest.mark.slow  # the fast lane keeps the service's discount and one irl-ib case


@pytest.mark.parametrize(("memory", "slip", "gamma"), [
    pytest.param(dfa_memory(task2()), 0.0, 0.9, marks=SLOW),
    pytest.param(dfa_memory(task2()), 0.2, 0.9, marks=SLOW),
    (dfa_memory(task2()), 0.0, 0.995), (dfa_memory(task2()), 0.2, 0.995),
    pytest.param(visited_bits(N_SYMBOLS), 0.0, 0.9, marks=SLOW), (visited_bits(N_SYMBOLS), 0.2, 0.9),
], ids=["dfa-0.9", "dfa-slip-0.9", "dfa-0.995", "dfa-slip-0.995", "irl-ib-0.9", "irl-ib-slip-0.9"])
@SOLVER_CLASSES
def test_policy_and_gradient_match_the_dense_reference(memory, slip, gamma, solver):
    mdp, demos = _small_problem(slip, memory)
    ours = solver.for_product(mdp, demos, gamma, 1e-13, dtype=torch.float64)
    ours.occ_tol = 1e-15
    ref = DenseSoftVI(mdp, demos, gamma)
    net = _scaled_net(memory)
    steps, grads = [], []
    for solver in (ours, ref):
        net.zero_grad()
        steps.append(solver.accumulate_gradient(net))
        grads.append(_flat_grad(net))
    scale = float(grads[1].abs().max())
    assert grads[1].norm() > 1e-3
    assert float((grads[0] - grads[1]).abs().max()) < 1e-9 * max(1.0, scale)
    ll = steps[1].log_likelihood
    assert abs(steps[0].log_likelihood - ll) < 1e-10 * max(1.0, abs(ll))
    assert float((steps[0].policy - steps[1].policy).abs().max()) < 1e-10
    assert float((ours.policy(net) - ref.policy(net)).abs().max()) < 1e-10


def test_reference_gradient_is_autograd_through_unrolled_soft_vi():
    """The oracle itself: its dense solve for dL/dR against autograd through 500 plain sweeps."""
    memory = dfa_memory(task2())
    mdp, demos = _small_problem(0.2, memory)
    ref = DenseSoftVI(mdp, demos, 0.9)
    net = _scaled_net(memory)
    net.zero_grad()
    ref.accumulate_gradient(net)
    dense = _flat_grad(net)
    net.zero_grad()
    q = _unrolled_soft_vi(mdp, ref.reward_table(net), 0.9)
    logp = q - torch.logsumexp(q, 1, keepdim=True)
    (-logp[ref.demo_z, ref.demo_a].sum()).backward()
    assert float((dense - _flat_grad(net)).abs().max()) < 1e-10 * float(dense.abs().max())


def test_table_equals_per_sample_network():
    world = generate_map(10, 10, seed=3)
    mem = dfa_memory(task2())
    net = RewardNet(mem.feature_dim).double()
    patches = neighbourhoods(world, torch.float64)
    feats = torch.from_numpy(mem.features).double()
    table = net.table(patches, feats, chunk=512)  # (M, S, A)
    m_idx, s_idx, a_idx = np.meshgrid(np.arange(mem.n_states), np.arange(world.n_cells),
                                      np.arange(4), indexing="ij")
    m_idx, s_idx, a_idx = (torch.from_numpy(x.reshape(-1)) for x in (m_idx, s_idx, a_idx))
    direct = net(patches[s_idx], feats[m_idx], torch.eye(4, dtype=torch.float64)[a_idx])
    assert torch.allclose(table.reshape(-1), direct, atol=1e-12)


def test_neighbourhood_is_one_hot_and_zero_off_map():
    world = generate_map(8, 8, seed=0)
    patches = neighbourhoods(world)
    assert patches.shape == (64, 6, 7, 7)
    centre = patches[:, :, 3, 3]
    assert torch.equal(centre.argmax(1), torch.from_numpy(world.grid.reshape(-1).astype(np.int64)))
    # the corner cell sees three rows and columns off the map
    assert float(patches[0, :, :3, :].sum()) == 0.0
    assert float(patches[0, :, :, :3].sum()) == 0.0
    assert torch.all(patches.sum(1) <= 1)


@pytest.mark.parametrize("from_map", [False, True], ids=["patches", "map"])
@pytest.mark.parametrize(("chunk", "shape"), [(64, (8, 12)), (1 << 13, (10, 10))])
def test_table_backward_equals_autograd_of_per_sample_network(chunk, shape, from_map):
    """The tail's hand-written backward (recomputing chunk by chunk, only rows with a
    gradient) against autograd through the plain network, for a sparse incoming gradient;
    from the cells' patches and from the whole map (cell block as a convolution)."""
    torch.manual_seed(1)
    world = generate_map(*shape, seed=4)
    mem = dfa_memory(task2())
    net = RewardNet(mem.feature_dim).double()
    patches = neighbourhoods(world, torch.float64)
    feats = torch.from_numpy(mem.features).double()
    gen = torch.Generator().manual_seed(2)
    shape = (4, mem.n_states, world.n_cells)
    weight = torch.randn(shape, generator=gen, dtype=torch.float64)
    weight *= torch.rand(shape, generator=gen, dtype=torch.float64) < 0.2

    onehot_map = map_from_patches(patches) if from_map else None
    assert not from_map or onehot_map is not None
    net.zero_grad()
    table = net.action_major_table(patches, feats, chunk=chunk, onehot_map=onehot_map)
    (table * weight).sum().backward()
    ours = _flat_grad(net)

    net.zero_grad()
    a_idx, m_idx, s_idx = (torch.from_numpy(x.reshape(-1)) for x in np.meshgrid(
        np.arange(4), np.arange(mem.n_states), np.arange(world.n_cells), indexing="ij"))
    direct = net(patches[s_idx], feats[m_idx], torch.eye(4, dtype=torch.float64)[a_idx])
    (direct * weight.reshape(-1)).sum().backward()
    reference = _flat_grad(net)
    assert torch.allclose(table.reshape(-1), direct, atol=1e-12)
    assert float((ours - reference).abs().max()) < 1e-10


def test_bfloat16_tail_stays_close_to_float64():
    """The float32 network's bfloat16 products (used where the CPU has bfloat16 matrix
    units) change the table and its gradient by well under a per cent."""
    torch.manual_seed(2)
    world = generate_map(16, 16, seed=5)
    mem = dfa_memory(task2())
    net = RewardNet(mem.feature_dim)
    patches = neighbourhoods(world)
    onehot_map = map_from_patches(patches)
    feats = torch.from_numpy(mem.features)
    gen = torch.Generator().manual_seed(3)
    weight = torch.randn((4, mem.n_states, world.n_cells), generator=gen, dtype=torch.float64)

    def table_and_grad(model, dtype, fast):
        model.fast_matmul = fast
        model.zero_grad()
        t = model.action_major_table(patches.to(dtype), feats.to(dtype),
                                     onehot_map=onehot_map.to(dtype))
        (t * weight.to(dtype)).sum().backward()
        return t.detach().double(), _flat_grad(model).double()

    fast_t, fast_g = table_and_grad(net, torch.float32, True)
    ref_t, ref_g = table_and_grad(net.double(), torch.float64, False)
    assert float((fast_t - ref_t).abs().max()) < 1e-2 * float(ref_t.abs().max())
    assert float((fast_g - ref_g).norm()) < 1e-2 * float(ref_g.norm())


@pytest.mark.parametrize("seed", range(4))
def test_trainer_reward_factored_by_cell_equals_the_plain_network(seed):
    """What the trainer evaluates (``live_reward``: the convolutions once over the map, FC 1
    split into its cell block and a per-(action, memory) bias) against the plain network on
    every live (cell, memory state, action), values and gradients, on random products with
    random weights (float64, so equal to rounding)."""
    from testkit.taskgen import random_dfa

    rng = np.random.default_rng(seed)
    dfa = random_dfa(int(rng.integers(3, 7)), N_SYMBOLS, rng, absorbing_accepting=seed % 2 == 0)
    h, w = (int(x) for x in rng.integers(5, 13, size=2))
    mdp = ProductMDP(GridMap(generate_map(13, 13, seed=seed).grid[:h, :w]), dfa_memory(dfa))
    torch.manual_seed(seed)
    net = RewardNet(mdp.memory.feature_dim).double()
    with torch.no_grad():  # wider than the initialisation: many units on both sides of 0
        for p in net.parameters():
            p.normal_(0.0, 0.5)
    solver = IRLObjective.for_product(mdp, DemoPairs.from_arrays([]), 0.995, 1e-8, torch.float64)
    dyn = solver.dyn
    live_m = dyn.live_states // dyn.n_cells  # (L,) the memory state of each
    cells = dyn.live_states % dyn.n_cells
    weight = torch.randn((dyn.n_actions, dyn.n_live), dtype=torch.float64,
                         generator=torch.Generator().manual_seed(seed))
    weight *= torch.rand(weight.shape, generator=torch.Generator().manual_seed(seed + 9)) < 0.3

    net.zero_grad()
    table = solver.live_reward(net)  # (A, L)
    (table * weight).sum().backward()
    ours = _flat_grad(net)

    net.zero_grad()
    a_idx = torch.arange(dyn.n_actions).repeat_interleave(dyn.n_live)
    l_idx = torch.arange(dyn.n_live).repeat(dyn.n_actions)
    feats = solver.memory_features[live_m[l_idx]]
    direct = net(solver.patches[cells[l_idx]], feats,
                 torch.eye(dyn.n_actions, dtype=torch.float64)[a_idx])
    (direct * weight.reshape(-1)).sum().backward()
    reference = _flat_grad(net)
    assert torch.allclose(table.reshape(-1), direct, rtol=1e-12, atol=1e-12)
    assert float((ours - reference).abs().max()) < 1e-10 * max(1.0, float(reference.abs().max()))
