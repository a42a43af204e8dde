"""Soft value iteration and the signed occupancy against the dense reference solver (float64)."""

import numpy as np
import pytest
import torch

from server.learning import soft_bellman
from server.learning.dfa import task2
from server.learning.irl import DemoPairs
from server.learning.irl_reference import DenseSoftVI
from server.learning.mapgen import generate_map
from server.learning.product import ProductMDP, dfa_memory
from server.learning.soft_bellman import Dynamics, signed_occupancy, soft_value_iteration
from server.learning.world import GridMap


def _dynamics(slip: float, seed: int = 1, size: int = 9) -> Dynamics:
    world = GridMap(generate_map(size, size, seed=seed).grid, slip=slip)
    return Dynamics(ProductMDP(world, dfa_memory(task2())), torch.float64)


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
