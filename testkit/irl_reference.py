"""The reference IRL solver, the oracle the tests hold the service's solvers to (as
:mod:`.planner_reference` is for the planner; nothing in the service uses it): a
:class:`~server.learning.irl.SoftBellmanSolver` on the dense float64 tensor P[z, a, z'] and the network's
per-sample forward, for small maps only.

* Soft VI: V <- live * logsumexp_a(R + gamma P V) until successive V differ by less than
  ``tol`` max(1, |V|); P's rows and columns at terminal states are zero (V = 0 there).
* Gradient: dL/dQ = s0 (demonstrated one-hot minus pi), and Q = R + gamma P V gives
  dQ = dR + gamma M dQ, M[(z,a), (z',a')] = P[z,a,z'] pi(a'|z'), so dL/dR = s0 (I - gamma M)^-1:
  one dense solve, then one backward through the network.
"""

from __future__ import annotations

import numpy as np
import torch

from server.learning.irl import DemoPairs, GradientStep
from server.learning.product import ProductMDP
from server.learning.reward_net import RewardNet, neighbourhoods


def transition_tensor(mdp: ProductMDP) -> torch.Tensor:
    """P[z, a, z'] in float64, zero in the rows and columns of terminal states."""
    nxt, probs = mdp.next_state, mdp.direction_probs  # (Z, D), (A, D)
    p = np.zeros((mdp.n_states, probs.shape[0], mdp.n_states))
    for a in range(probs.shape[0]):
        for d in range(nxt.shape[1]):
            np.add.at(p, (np.arange(mdp.n_states), a, nxt[:, d]), probs[a, d])
    p[mdp.terminal] = 0.0
    p[:, :, mdp.terminal] = 0.0
    return torch.from_numpy(p)


class DenseSoftVI:
    """The reference :class:`~server.learning.irl.SoftBellmanSolver` (a float64 network's reward)."""

    def __init__(self, mdp: ProductMDP, demos: DemoPairs, gamma: float, tol: float = 1e-13,
                 max_iter: int = 200_000) -> None:
        self.mdp, self.gamma, self.tol, self.max_iter = mdp, gamma, tol, max_iter
        self.p = transition_tensor(mdp)
        self.live = torch.from_numpy(~mdp.terminal).double()
        keep = ~mdp.terminal[demos.z.numpy()]
        self.demo_z, self.demo_a = demos.z[keep], demos.a[keep]
        self.patches = neighbourhoods(mdp.world, torch.float64)
        self.features = torch.from_numpy(mdp.memory.features).double()
        self.q: torch.Tensor | None = None

    def expected_next(self, v: torch.Tensor) -> torch.Tensor:
        """E[V(z') | z, a] as (Z, A); 0 at terminal states."""
        return self.p @ v

    def reward_table(self, net: RewardNet) -> torch.Tensor:
        """R(z, a) as (Z, A), z = m * S + s, from the network's per-sample forward."""
        n_m, n_s, n_a = self.mdp.memory.n_states, self.mdp.n_cells, self.p.shape[1]
        m, s, a = (x.reshape(-1) for x in torch.meshgrid(
            torch.arange(n_m), torch.arange(n_s), torch.arange(n_a), indexing="ij"))
        r = net(self.patches[s], self.features[m], torch.eye(n_a, dtype=torch.float64)[a])
        return r.reshape(n_m * n_s, n_a)

    def solve(self, r: torch.Tensor) -> tuple[torch.Tensor, int]:
        """Q of the reward table ``r`` (Z, A), and the sweeps it took."""
        v = torch.zeros(self.mdp.n_states, dtype=torch.float64)
        if self.q is not None:
            v = torch.logsumexp(self.q, 1) * self.live
        for it in range(1, self.max_iter + 1):
            new = torch.logsumexp(r + self.gamma * self.expected_next(v), 1) * self.live
            done = float((new - v).abs().max()) < self.tol * max(1.0, float(new.abs().max()))
            v = new
            if done:
                self.q = r + self.gamma * self.expected_next(v)
                return self.q, it
        raise RuntimeError(f"soft value iteration did not converge in {self.max_iter} sweeps")

    def policy_of(self, q: torch.Tensor) -> torch.Tensor:
        """softmax(Q), uniform at terminal states."""
        pi = torch.softmax(q, 1)
        pi[torch.from_numpy(self.mdp.terminal)] = 1.0 / q.shape[1]
        return pi

    def reward_gradient(self, pi: torch.Tensor) -> torch.Tensor:
        """dL/dR (Z, A) at the policy ``pi``."""
        n, ones = pi.numel(), torch.ones(len(self.demo_z), dtype=torch.float64)
        s0 = torch.zeros_like(pi).index_put_((self.demo_z, self.demo_a), ones, accumulate=True)
        s0.index_add_(0, self.demo_z, -pi[self.demo_z])
        m = (self.p[:, :, :, None] * pi[None, None, :, :]).reshape(n, n)
        return torch.linalg.solve((torch.eye(n, dtype=torch.float64) - self.gamma * m).T,
                                  s0.reshape(-1)).reshape(pi.shape)

    def policy(self, net: RewardNet) -> torch.Tensor:
        with torch.no_grad():
            return self.policy_of(self.solve(self.reward_table(net))[0])

    def accumulate_gradient(self, net: RewardNet) -> GradientStep:
        r = self.reward_table(net)
        with torch.no_grad():
            q, it = self.solve(r.detach())
            pi = self.policy_of(q)
            ll = float(torch.log_softmax(q, 1)[self.demo_z, self.demo_a].sum())
            rho = self.reward_gradient(pi)
        r.backward(-rho)
        return GradientStep(ll, it, lambda: pi)

    def warm_start(self) -> torch.Tensor | None:
        return None if self.q is None else self.q * self.live[:, None]

    def set_warm_start(self, q: torch.Tensor | None) -> None:
        shape = (self.mdp.n_states, self.p.shape[1])
        self.q = None if q is None or q.shape != shape else q.double()
