"""Deep maximum-entropy IRL on a product MDP with the exact likelihood gradient.

Soft value iteration gives Q(z,a) = R(z,a) + gamma * E_{z'}[V(z')], V = logsumexp_a Q
(V = 0 at terminal product states) and the soft-Bellman policy pi = softmax(Q). The
demonstrations' log-likelihood L = sum_i log pi(a_i | z_i) has gradient

    dL/dtheta = sum_{z,a} rho(z,a) dR(z,a)/dtheta,
    rho = s0 (I - gamma P_pi)^-1,   s0 = sum_i [e(z_i,a_i) - pi(.|z_i) e(z_i)],

which is the paper's dQ/dtheta fixed point contracted with the demonstrations: rho is the
signed discounted occupancy of "demonstrated action minus policy" pushed forward through
the dynamics. One forward propagation gives rho, one backward pass through the reward
network gives the gradient; dQ/dtheta itself is never formed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .product import ProductMDP


@dataclass
class SoftVIResult:
    q: torch.Tensor  # (Z, A)
    v: torch.Tensor  # (Z,)
    iterations: int


class Dynamics:
    """Tensors of a product MDP for soft VI and occupancy propagation."""

    def __init__(self, mdp: ProductMDP, dtype: torch.dtype = torch.float32) -> None:
        self.mdp = mdp
        self.dtype = dtype
        self.next = torch.from_numpy(mdp.next_state)  # (Z, D)
        self.terminal = torch.from_numpy(mdp.terminal)
        self.live = (~self.terminal).to(dtype)
        self.deterministic = mdp.deterministic
        self.p = torch.from_numpy(mdp.direction_probs).to(dtype)  # (A, D)
        self.n_states = mdp.n_states

    def expected_next(self, v: torch.Tensor) -> torch.Tensor:
        """E[V(z') | z, a] for all (z, a): (Z, A)."""
        vn = v[self.next]  # (Z, D)
        if self.deterministic:
            return vn
        return vn @ self.p.T

    def push(self, flow: torch.Tensor) -> torch.Tensor:
        """State mass after one step: sum_{z,a} flow(z,a) P(z'|z,a), zero at terminal z'."""
        if self.deterministic:
            by_dir = flow
        else:
            by_dir = flow @ self.p  # (Z, D): mass moving in direction d
        mass = torch.zeros(self.n_states, dtype=flow.dtype)
        mass.index_add_(0, self.next.reshape(-1), by_dir.reshape(-1))
        return mass * self.live


def soft_value_iteration(
    dyn: Dynamics, r: torch.Tensor, gamma: float, q0: torch.Tensor | None = None,
    tol: float = 1e-6, max_iter: int = 5000,
) -> SoftVIResult:
    """Soft VI to ``tol`` in the sup norm of Q, warm-started from ``q0`` when given."""
    q = r.clone() if q0 is None else q0.clone()
    live = dyn.live
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        v = torch.logsumexp(q, dim=1) * live
        q_new = r + gamma * dyn.expected_next(v)
        delta = float((q_new - q).abs().max())
        q = q_new
        if delta < tol:
            break
    v = torch.logsumexp(q, dim=1) * live
    return SoftVIResult(q, v, it)


def policy_from_q(q: torch.Tensor) -> torch.Tensor:
    return torch.softmax(q, dim=1)


def signed_occupancy(
    dyn: Dynamics, pi: torch.Tensor, demo_z: torch.Tensor, demo_a: torch.Tensor, gamma: float,
    tol: float = 1e-8, max_iter: int = 5000,
) -> torch.Tensor:
    """rho = s0 (I - gamma P_pi)^-1 by forward propagation until the flow is below ``tol``."""
    s0 = torch.zeros_like(pi)
    ones = torch.ones(len(demo_z), dtype=pi.dtype)
    s0.index_put_((demo_z, demo_a), ones, accumulate=True)
    counts = torch.zeros(pi.shape[0], dtype=pi.dtype).index_add_(0, demo_z, ones)
    s0 -= counts[:, None] * pi
    rho = s0.clone()
    flow = s0
    for _ in range(max_iter):
        mass = gamma * dyn.push(flow)
        flow = mass[:, None] * pi
        rho += flow
        if float(mass.abs().sum()) < tol:
            break
    return rho


def log_likelihood(q: torch.Tensor, demo_z: torch.Tensor, demo_a: torch.Tensor) -> float:
    logp = q - torch.logsumexp(q, dim=1, keepdim=True)
    return float(logp[demo_z, demo_a].sum())


@dataclass
class GradientStep:
    log_likelihood: float
    vi_iterations: int
    q: torch.Tensor
    policy: torch.Tensor


@dataclass
class DemoPairs:
    z: torch.Tensor
    a: torch.Tensor

    @classmethod
    def from_arrays(cls, pairs: list[tuple[np.ndarray, np.ndarray]]) -> DemoPairs:
        z = np.concatenate([p[0] for p in pairs]) if pairs else np.zeros(0, dtype=np.int64)
        a = np.concatenate([p[1] for p in pairs]) if pairs else np.zeros(0, dtype=np.int64)
        return cls(torch.from_numpy(z.astype(np.int64)), torch.from_numpy(a.astype(np.int64)))

    def __len__(self) -> int:
        return len(self.z)


@dataclass
class IRLObjective:
    """Computes the likelihood gradient for a reward network on one product MDP."""

    dyn: Dynamics
    patches: torch.Tensor
    memory_features: torch.Tensor
    demos: DemoPairs
    gamma: float = 0.95
    vi_tol: float = 1e-4
    occ_tol: float = 1e-6
    _q: torch.Tensor | None = field(default=None, repr=False)

    def reward_table(self, net) -> torch.Tensor:
        """R as (Z, A) with z = m * S + s."""
        r = net.table(self.patches, self.memory_features)  # (M, S, A)
        return r.reshape(-1, r.shape[-1])

    def accumulate_gradient(self, net) -> GradientStep:
        """Set ``param.grad`` to -dL/dtheta (for a minimising optimiser)."""
        r = self.reward_table(net)
        with torch.no_grad():
            rd = r.detach()
            warm = self._q if self._q is not None and self._q.shape == rd.shape else None
            vi = soft_value_iteration(self.dyn, rd, self.gamma, q0=warm, tol=self.vi_tol)
            self._q = vi.q
            pi = policy_from_q(vi.q)
            rho = signed_occupancy(self.dyn, pi, self.demos.z, self.demos.a, self.gamma,
                                   tol=self.occ_tol)
            ll = log_likelihood(vi.q, self.demos.z, self.demos.a)
        r.backward(-rho.to(r.dtype))
        return GradientStep(ll, vi.iterations, vi.q, pi)

    def policy(self, net, tol: float | None = None) -> torch.Tensor:
        with torch.no_grad():
            r = self.reward_table(net)
            warm = self._q if self._q is not None and self._q.shape == r.shape else None
            vi = soft_value_iteration(self.dyn, r, self.gamma, q0=warm,
                                      tol=self.vi_tol if tol is None else tol)
            self._q = vi.q
            return policy_from_q(vi.q)
