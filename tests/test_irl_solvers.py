"""Soft value iteration and the signed occupancy against the dense reference solver (float64)."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from server.learning import soft_bellman
from server.learning.dfa import task2
from server.learning.irl import (
    DEFAULT_SOLVER,
    SOLVERS,
    DemoPairs,
    IRLObjective,
    LayeredSoftVI,
    SoftBellmanSolver,
    make_solver,
)
from server.learning.mapgen import generate_map
from server.learning.params import TrainingParams
from server.learning.product import ProductMDP, dfa_memory
from server.learning.reward_net import RewardNet
from server.learning.soft_bellman import Dynamics, signed_occupancy_live, soft_vi_live
from server.learning.world import GridMap
from testkit.irl_reference import DenseSoftVI


def _dynamics(slip: float, seed: int = 1, size: int = 9) -> Dynamics:
    world = GridMap(generate_map(size, size, seed=seed).grid, slip=slip)
    return Dynamics(ProductMDP(world, dfa_memory(task2())), torch.float64)


def soft_value_iteration(dyn: Dynamics, r: torch.Tensor, gamma: float,
                         q0: torch.Tensor | None = None, tol: float = 1e-6,
                         max_iter: int = 5000) -> SimpleNamespace:
    """The live-state soft VI on (Z, A) tables, warm-started from ``q0``'s soft values: q
    (zero at terminal states), v and the sweeps."""
    v0 = None if q0 is None else torch.logsumexp(q0[dyn.live_states], dim=1)
    q, v, it = soft_vi_live(dyn, dyn.to_live(r), gamma, v0, tol, max_iter)
    return SimpleNamespace(q=dyn.from_live(q), v=dyn.from_live(v[None, :])[:, 0], iterations=it)


def signed_occupancy(dyn: Dynamics, pi: torch.Tensor, demo_z: torch.Tensor,
                     demo_a: torch.Tensor, gamma: float, tol: float) -> torch.Tensor:
    """rho (Z, A) from a (Z, A) policy, the demonstrated pairs at terminal states left out."""
    li = dyn.live_index[demo_z]
    keep = li >= 0
    return dyn.from_live(signed_occupancy_live(dyn, dyn.to_live(pi), li[keep], demo_a[keep],
                                               gamma, tol, 5000))


def _reference(dyn: Dynamics, gamma: float) -> DenseSoftVI:
    return DenseSoftVI(dyn.mdp, DemoPairs.from_arrays([]), gamma)


def _jacobi_vi(ref: DenseSoftVI, r: torch.Tensor) -> torch.Tensor:
    """V of the reward table ``r`` by the reference's plain soft VI."""
    return torch.logsumexp(ref.solve(r.double())[0], 1) * ref.live


@pytest.mark.parametrize("slip", [0.0, 0.2])
@pytest.mark.parametrize("warm", [None, 50.0, -50.0], ids=["cold", "above", "below"])
def test_gauss_seidel_anderson_vi_reaches_the_jacobi_fixed_point(slip, warm):
    dyn = _dynamics(slip)
    gen = torch.Generator().manual_seed(0)
    r = 3.0 * torch.randn(dyn.n_states, dyn.n_actions, generator=gen, dtype=torch.float64) - 1.0
    gamma = 0.9
    ref = _reference(dyn, gamma)
    reference = _jacobi_vi(ref, r)
    q0 = None
    if warm is not None:  # a warm start far off, in some states only
        q0 = r + gamma * ref.expected_next(reference) + warm * (torch.arange(
            dyn.n_states, dtype=torch.float64) % 3 == 0)[:, None]
    out = soft_value_iteration(dyn, r, gamma, q0=q0, tol=1e-12)
    assert float((out.v - reference).abs().max()) < 1e-10
    expected_q = r + gamma * ref.expected_next(reference)
    live = ref.live.bool()
    assert float((out.q[live] - expected_q[live]).abs().max()) < 1e-10
    assert out.iterations < 200


def test_shifted_backup_falls_back_when_the_shift_is_far_off(monkeypatch):
    """Shifting every backup by the previous values, from a start 1000 off, still converges to
    the right values: backups whose exponents would overflow or underflow are redone."""
    monkeypatch.setattr(soft_bellman, "SHIFT_BELOW", float("inf"))
    dyn = _dynamics(0.0)
    gen = torch.Generator().manual_seed(1)
    r = 2.0 * torch.randn(dyn.n_states, dyn.n_actions, generator=gen, dtype=torch.float64)
    reference = _jacobi_vi(_reference(dyn, 0.9), r)
    for offset in (1000.0, -1000.0):
        q0 = r + offset
        out = soft_value_iteration(dyn, r, 0.9, q0=q0, tol=1e-12)
        assert torch.isfinite(out.v).all()
        assert float((out.v - reference).abs().max()) < 1e-10


def test_float32_vi_stops_and_is_accurate_at_large_reward_scale():
    dyn = Dynamics(ProductMDP(generate_map(16, 16, seed=2), dfa_memory(task2())), torch.float32)
    gen = torch.Generator().manual_seed(2)
    r = 40.0 * torch.randn(dyn.n_states, dyn.n_actions, generator=gen) - 60.0
    out = soft_value_iteration(dyn, r, 0.95, tol=1e-4, max_iter=5000)
    assert out.iterations < 5000
    ref = _jacobi_vi(_reference(dyn, 0.95), r)
    assert float((out.v.double() - ref).abs().max()) < 1e-3 * float(ref.abs().max())


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_signed_occupancy_solves_the_linear_system(slip):
    dyn = _dynamics(slip)
    gen = torch.Generator().manual_seed(3)
    pi = torch.softmax(torch.randn(dyn.n_states, dyn.n_actions, generator=gen,
                                   dtype=torch.float64), 1)
    live = np.flatnonzero(~dyn.mdp.terminal)
    rng = np.random.default_rng(3)
    demo_z = torch.from_numpy(rng.choice(live, 40))
    demo_a = torch.from_numpy(rng.integers(0, dyn.n_actions, 40))
    gamma = 0.9
    rho = signed_occupancy(dyn, pi, demo_z, demo_a, gamma, tol=1e-15)

    # rho(z', a') = s0(z', a') + pi(a'|z') gamma sum_{z, a} rho(z, a) P(z' | z, a): dL/dR
    expected = DenseSoftVI(dyn.mdp, DemoPairs(demo_z, demo_a), gamma).reward_gradient(pi)
    assert float((rho - expected).abs().max()) < 1e-10


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_push_matrix_is_the_push_of_a_policy_flow(slip):
    dyn = _dynamics(slip)
    gen = torch.Generator().manual_seed(4)
    pi = torch.rand(dyn.n_actions, dyn.n_live, generator=gen, dtype=torch.float64)
    mu = torch.randn(dyn.n_live, generator=gen, dtype=torch.float64)
    by_matrix = dyn.push_matrix(pi, 0.5) @ mu
    by_scatter = 0.5 * dyn.push_live(pi * mu[None, :])
    assert torch.allclose(by_matrix, by_scatter, atol=1e-12)


SOLVER_CLASSES = pytest.mark.parametrize("solver", [IRLObjective, LayeredSoftVI],
                                         ids=["soft-vi", "layered-vi"])


def _solvers(slip: float, gamma: float = 0.9, solver=IRLObjective):
    """A service solver and the reference on one small product, with demonstrations."""
    mdp = ProductMDP(GridMap(generate_map(8, 8, seed=1).grid[:6, :7], slip=slip),
                     dfa_memory(task2()))
    rng = np.random.default_rng(5)
    live = np.flatnonzero(~mdp.terminal)
    demos = DemoPairs(torch.from_numpy(rng.choice(live, 30)),
                      torch.from_numpy(rng.integers(0, 4, 30)))
    torch.manual_seed(0)
    net = RewardNet(mdp.memory.feature_dim).double()
    return (mdp, demos, net, solver.for_product(mdp, demos, gamma, 1e-12, torch.float64),
            DenseSoftVI(mdp, demos, gamma))


def test_solvers_are_soft_bellman_solvers_picked_by_name():
    mdp, demos, _, ours, ref = _solvers(0.0)
    assert isinstance(ours, SoftBellmanSolver) and isinstance(ref, SoftBellmanSolver)
    made = make_solver(mdp, demos, 0.9, 1e-4)
    assert DEFAULT_SOLVER in SOLVERS and TrainingParams().solver == DEFAULT_SOLVER
    assert type(make_solver(mdp, demos, 0.9, 1e-4, kind="soft-vi")) is IRLObjective
    assert type(make_solver(mdp, demos, 0.9, 1e-4, kind="layered-vi")) is LayeredSoftVI
    assert made.dyn.dtype == torch.float32 and made.gamma == 0.9 and made.vi_tol == 1e-4
    with pytest.raises(ValueError, match="unknown IRL solver 'nope'"):
        make_solver(mdp, demos, 0.9, 1e-4, kind="nope")


@SOLVER_CLASSES
@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_warm_start_is_the_last_q_and_carries_from_one_solver_to_another(slip, solver):
    mdp, demos, net, ours, ref = _solvers(slip, solver=solver)
    assert ours.warm_start() is None and ref.warm_start() is None
    policy = ours.policy(net)
    q = ours.warm_start()
    assert q.shape == (mdp.n_states, 4) and q.dtype == torch.float64
    assert not q[torch.from_numpy(mdp.terminal)].any()  # zero at terminal states
    with torch.no_grad():
        expected, _ = ref.solve(ref.reward_table(net))
    live = torch.from_numpy(~mdp.terminal)
    assert float((q[live] - expected[live]).abs().max()) < 1e-9
    # each solver continues from the other's table, to the same policy
    ref.set_warm_start(q)
    assert float((ref.policy(net) - policy).abs().max()) < 1e-10
    other = solver.for_product(mdp, demos, 0.9, 1e-12, torch.float64)
    other.set_warm_start(ref.warm_start())
    assert float((other.policy(net) - policy).abs().max()) < 1e-10
    # a table of another shape (another map's) is a cold start
    other.set_warm_start(q[:-1])
    assert other.warm_start() is None


@SOLVER_CLASSES
def test_a_solver_resumed_from_its_warm_start_repeats_the_run_exactly(solver):
    """What a checkpoint relies on: after warm_start(), the solver and a fresh one given that
    table compute the same next steps bit for bit (the extrapolation history is dropped)."""
    mdp, demos, net, ours, _ = _solvers(0.2, gamma=0.995, solver=solver)
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    for _ in range(3):
        opt.zero_grad()
        ours.accumulate_gradient(net)
        opt.step()
    resumed = solver.for_product(mdp, demos, 0.995, 1e-12, torch.float64)
    resumed.set_warm_start(ours.warm_start())
    for _ in range(3):
        steps = []
        for solver in (ours, resumed):
            opt.zero_grad()
            steps.append((solver.accumulate_gradient(net), [p.grad.clone() for p in net.parameters()]))
        (a, grad_a), (b, grad_b) = steps
        assert a.iterations == b.iterations and a.log_likelihood == b.log_likelihood
        assert all(torch.equal(x, y) for x, y in zip(grad_a, grad_b, strict=True))
        opt.step()


def test_a_job_names_a_solver_or_is_refused():
    from pydantic import ValidationError

    from server.api.schemas import JobParams

    assert JobParams(solver="layered-vi").solver == "layered-vi"
    assert JobParams().solver == TrainingParams().solver
    with pytest.raises(ValidationError, match="solver"):
        JobParams(solver="newton")
