"""Deep maximum-entropy IRL on a product MDP: the exact likelihood gradient and the solvers'
contract.

Soft value iteration gives Q(z,a) = R(z,a) + gamma * E_{z'}[V(z')], V = logsumexp_a Q
(V = 0 at terminal product states) and the soft-Bellman policy pi = softmax(Q). The
demonstrations' log-likelihood L = sum_i log pi(a_i | z_i) has gradient

    dL/dtheta = sum_{z,a} rho(z,a) dR(z,a)/dtheta,
    rho = s0 (I - gamma P_pi)^-1,   s0 = sum_i [e(z_i,a_i) - pi(.|z_i) e(z_i)],

which is the paper's dQ/dtheta fixed point contracted with the demonstrations: rho is the
signed discounted occupancy of "demonstrated action minus policy" pushed forward through
the dynamics. One forward propagation gives rho, one backward pass through the reward
network gives the gradient; dQ/dtheta itself is never formed.

Training and evaluation use a solver only through :class:`SoftBellmanSolver`, built by
:func:`make_solver`. Its warm start, which checkpoints store (``TrainingState.q``), has one
format for every solver: Q of the last solve, (Z, A), z = m * S + s, zero at terminal states.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from .layered_vi import build_layers, layered_soft_vi
from .params import Solver, TrainingParams
from .product import ProductMDP
from .reward_net import RewardNet, map_from_patches, neighbourhoods
from .soft_bellman import (
    Dynamics,
    drop_small,
    exp_shifted,
    logsumexp0,
    no_subnormals,
    signed_occupancy_live,
    soft_vi_live,
)


@dataclass
class GradientStep:
    """What one gradient step saw; the policy is built on first use (training reads it only
    every few steps)."""

    log_likelihood: float
    iterations: int
    build_policy: Callable[[], torch.Tensor] = field(repr=False)

    @cached_property
    def policy(self) -> torch.Tensor:
        return self.build_policy()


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


@runtime_checkable
class SoftBellmanSolver(Protocol):
    """The soft Bellman equation of one product MDP (discount, tolerance and demonstrations
    fixed when built, :data:`SolverFactory`) for a reward network's reward. Policies are (Z, A),
    uniform at terminal states."""

    def policy(self, net: RewardNet) -> torch.Tensor:
        """The soft-optimal policy of the network's reward."""
        ...

    def accumulate_gradient(self, net: RewardNet) -> GradientStep:
        """Add -dL/dtheta to every parameter's ``grad`` (for a minimising optimiser)."""
        ...

    def warm_start(self) -> torch.Tensor | None:
        """The warm start (a new tensor, None before the first solve). The solver continues
        from exactly this table, so a run resumed from it repeats this one."""
        ...

    def set_warm_start(self, q: torch.Tensor | None) -> None:
        """Continue from a :meth:`warm_start`; None or another shape (map): a cold start."""
        ...


#: how a solver is built: (product MDP, demonstrations, gamma, tolerance) -> solver
SolverFactory = Callable[[ProductMDP, DemoPairs, float, float], SoftBellmanSolver]


@dataclass
class IRLObjective:
    """The reference solver (``"soft-vi"``): the kernels of :mod:`.soft_bellman` over the
    whole product (the service's default, and the speed reference of :class:`LayeredSoftVI`,
    which solves the same equation layer by layer).

    Soft VI is warm-started from the previous solve, extrapolated along the last two steps'
    change, with a correction for the change of the mean reward (which moves every value by
    about mean(dR) / (1 - gamma)).
    """

    dyn: Dynamics
    patches: torch.Tensor
    memory_features: torch.Tensor
    demos: DemoPairs
    gamma: float = 0.95
    vi_tol: float = 1e-4
    occ_tol: float = 1e-4
    #: the last solve: q (A, L), v (L,), the reward and its mean, and the previous v and mean
    _warm: dict = field(default_factory=dict, repr=False)

    @classmethod
    def for_product(cls, mdp: ProductMDP, demos: DemoPairs, gamma: float, vi_tol: float,
                    dtype: torch.dtype = torch.float32) -> IRLObjective:
        return cls(Dynamics(mdp, dtype), neighbourhoods(mdp.world, dtype),
                   torch.from_numpy(mdp.memory.features).to(dtype), demos, gamma=gamma,
                   vi_tol=vi_tol)

    def __post_init__(self) -> None:
        li = self.dyn.live_index[self.demos.z]
        keep = li >= 0
        self._demo_l, self._demo_a = li[keep], self.demos.a[keep]
        self._live_features = self.memory_features[self.dyn.live_memory]
        self._onehot_map = map_from_patches(self.patches)

    def warm_start(self) -> torch.Tensor | None:
        if "q" not in self._warm:
            return None
        q = self.dyn.from_live(self._warm["q"])
        self.set_warm_start(q)  # restart from exactly what is handed out
        return q

    def set_warm_start(self, q: torch.Tensor | None) -> None:
        self._warm = {}
        if q is None or q.shape != (self.dyn.n_states, self.dyn.n_actions):
            return
        q_l = self.dyn.to_live(q.to(self.dyn.dtype))
        self._warm = {"q": q_l, "v": logsumexp0(q_l.clone())}

    def _start(self, r: torch.Tensor) -> tuple[torch.Tensor | None, float]:
        w, rmean = self._warm, float(r.mean()) if r.numel() else 0.0
        v = w.get("v")
        if v is None or v.shape != (self.dyn.n_live,):
            return None, rmean
        k = 1.0 / (1.0 - self.gamma)
        if "rmean" not in w:
            return v, rmean
        if "v_prev" not in w:
            return v + (rmean - w["rmean"]) * k, rmean
        dm = (rmean - w["rmean"]) - (w["rmean"] - w["rmean_prev"])
        return torch.add(v, v - w["v_prev"]).add_(dm * k), rmean

    def _vi(self, r: torch.Tensor, v0: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, int]:
        """Soft VI of the live reward ``r`` from ``v0``: Q, V and the sweeps."""
        return soft_vi_live(self.dyn, r, self.gamma, v0, self.vi_tol, 5000)

    def _solve(self, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
        w = self._warm
        if "r" in w and w["r"].shape == r.shape and torch.equal(w["r"], r):
            # the same reward again (a policy asked for between steps): restart from its
            # solution, keep the step history for the next extrapolation
            q, v, it = self._vi(r, w["v"])
            w.update(q=q, v=v)
            return q, v, it
        v0, rmean = self._start(r)
        q, v, it = self._vi(r, v0)
        new = {"q": q, "v": v, "rmean": rmean, "r": r.detach().clone()}
        if "rmean" in w:
            new["v_prev"], new["rmean_prev"] = w["v"], w["rmean"]
        self._warm = new
        return q, v, it

    def _policy_table(self, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        pi = exp_shifted(q.clone(), v[None, :])
        return self.dyn.from_live(pi, fill=1.0 / max(pi.shape[0], 1))

    def live_reward(self, net: RewardNet) -> torch.Tensor:
        """R on live states as (A, L), differentiable."""
        r = net.action_major_table(self.patches, self._live_features,
                                   onehot_map=self._onehot_map)  # (A, M_live, S)
        return r.reshape(r.shape[0], -1)

    def accumulate_gradient(self, net: RewardNet) -> GradientStep:
        with no_subnormals():
            r = self.live_reward(net)
            with torch.no_grad():
                q, v, it = self._solve(r.detach())
                if self.dyn.n_live == 0:
                    return GradientStep(0.0, it, lambda: self._policy_table(q, v))
                pi = exp_shifted(q.clone(), v[None, :])
                rho = signed_occupancy_live(self.dyn, pi, self._demo_l, self._demo_a,
                                            self.gamma, self.occ_tol, 5000)
                ll = float((q[self._demo_a, self._demo_l] - v[self._demo_l]).sum())
                g = drop_small(rho, self.occ_tol).neg_()
            r.backward(g.to(r.dtype))
        return GradientStep(ll, it, lambda: self._policy_table(q, v))

    def policy(self, net: RewardNet) -> torch.Tensor:
        with torch.no_grad(), no_subnormals():
            q, v, _ = self._solve(self.live_reward(net))
            return self._policy_table(q, v)


class LayeredSoftVI(IRLObjective):
    """``"layered-vi"``: :class:`IRLObjective` with its soft VI solved one layer of the
    product's memory classes at a time, downstream first (:mod:`.layered_vi`): the same fixed
    point and tolerance, the same warm start and gradient, several times fewer sweeps where
    a part of the product (a task's failure state) converges slowly."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._layers = build_layers(self.dyn)

    def _vi(self, r: torch.Tensor, v0: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, int]:
        return layered_soft_vi(self.dyn, self._layers, r, self.gamma, v0, self.vi_tol, 5000)


#: the solvers by name; a new one is a class with :data:`SolverFactory`'s signature
SOLVERS: dict[Solver, SolverFactory] = {"soft-vi": IRLObjective.for_product,
                                        "layered-vi": LayeredSoftVI.for_product}
DEFAULT_SOLVER: Solver = TrainingParams.solver


def make_solver(mdp: ProductMDP, demos: DemoPairs, gamma: float, tol: float,
                kind: Solver = DEFAULT_SOLVER) -> SoftBellmanSolver:
    """The solver named ``kind`` for ``mdp`` (soft Bellman tolerance ``tol``)."""
    if kind not in SOLVERS:
        raise ValueError(f"unknown IRL solver {kind!r}: one of {', '.join(SOLVERS)}")
    return SOLVERS[kind](mdp, demos, gamma, tol)
