"""The reward learning module (the paper's Alg. 2): Adam on the exact likelihood gradient,
a Monte Carlo success ratio every N steps, stop once it changes by less than epsilon.

Training is resumable: :class:`TrainingState` holds the network and optimiser state, the
step count and the success curve, and ``on_checkpoint`` is called with it every few steps.
"""

from __future__ import annotations

import copy
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from .evaluate import CachedJudge, Word, default_horizon, policy_on, score
from .irl import DemoPairs, make_solver
from .params import TrainingParams
from .product import Memory, ProductMDP
from .reward_net import RewardNet
from .world import Demonstration, GridMap


@dataclass
class TrainingState:
    """A training run as a checkpoint keeps it (:meth:`to_bytes`).

    The checkpoint format is stable (stored jobs resume from it): ``torch.save`` of a dict with
    the keys net, opt, step, curve, ll, done and q, the last the solver's warm start in the
    format of :mod:`.irl` (or None).
    """

    net_state: dict
    optimiser_state: dict
    step: int = 0
    #: (step, success ratio) pairs
    curve: list[tuple[int, float]] = field(default_factory=list)
    log_likelihood: list[tuple[int, float]] = field(default_factory=list)
    done: bool = False
    #: the solver's warm start (:meth:`~.irl.SoftBellmanSolver.warm_start`): with it a
    #: resumed run repeats an uninterrupted one exactly
    q: torch.Tensor | None = None

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        torch.save({"net": self.net_state, "opt": self.optimiser_state, "step": self.step,
                    "curve": self.curve, "ll": self.log_likelihood, "done": self.done,
                    "q": self.q}, buf)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> TrainingState:
        d = torch.load(io.BytesIO(data), weights_only=False)
        return cls(d["net"], d["opt"], d["step"], [tuple(x) for x in d["curve"]],
                   [tuple(x) for x in d["ll"]], d["done"], d.get("q"))

    @property
    def success_ratio(self) -> float:
        return self.curve[-1][1] if self.curve else 0.0


def build_net(memory: Memory, seed: int, world: GridMap) -> RewardNet:
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    net = RewardNet.for_world(memory.feature_dim, world)
    torch.random.set_rng_state(gen_state)
    return net


def warm_up() -> None:
    """Load what torch loads only on a process's first optimiser: its compiler stack, over a
    second of CPU that the first training run would otherwise spend (a worker calls this
    before it takes work, so a person's first wait doesn't include it)."""
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])


class Trainer:
    """Trains one reward network on one product MDP from given demonstrations."""

    def __init__(self, world: GridMap, memory: Memory, demos: Sequence[Demonstration],
                 params: TrainingParams, judge: Callable[[Word], bool],
                 state: TrainingState | None = None) -> None:
        self.world = world
        self.memory = memory
        self.params = params
        #: rollout words recur from one evaluation to the next: each is judged once per run
        self.judge = CachedJudge(judge)
        self.mdp = ProductMDP(world, memory)
        pairs = [self.mdp.project(d.start, list(d.actions)) for d in demos]
        self.demos = DemoPairs.from_arrays([p for p in pairs if len(p[0])])
        self.solver = make_solver(self.mdp, self.demos, params.gamma, params.vi_tol,
                                  kind=params.solver)
        self.net = build_net(memory, params.seed, world)
        self.optimiser = torch.optim.Adam(self.net.parameters(), lr=params.learning_rate)
        if state is not None:
            self.net.load_state_dict(state.net_state)
            if state.optimiser_state:  # (a finished run's checkpoint has none)
                self.optimiser.load_state_dict(state.optimiser_state)
            self.state = state
            self.solver.set_warm_start(state.q)
        else:
            self.state = TrainingState(self.net.state_dict(), self.optimiser.state_dict())
        self.horizon = params.horizon or default_horizon(self.mdp)

    def evaluate(self, policy: torch.Tensor, step: int) -> float:
        rng = np.random.default_rng([self.params.seed, 7, step])
        return score(self.mdp, policy.numpy(), self.judge, self.params.rollouts, rng,
                     self.horizon).success_ratio

    def _snapshot(self) -> None:
        self.state.net_state = {k: v.clone() for k, v in self.net.state_dict().items()}
        # Adam's moments are two thirds of a checkpoint, and a finished run never resumes
        self.state.optimiser_state = ({} if self.state.done
                                      else copy.deepcopy(self.optimiser.state_dict()))
        self.state.q = self.solver.warm_start()

    def run(self, on_checkpoint: Callable[[TrainingState], None] | None = None,
            should_stop: Callable[[], bool] | None = None,
            on_step: Callable[[int, float], None] | None = None) -> TrainingState:
        p = self.params
        st = self.state
        if len(self.demos) == 0:
            # no state-action pair to imitate (every demonstration starts where the task is
            # already complete): the untrained policy is the result; measure it once
            if not st.curve:
                st.curve.append((st.step, self.evaluate(self.policy(), st.step)))
            st.done = True
            return st
        while not st.done:
            if should_stop is not None and should_stop():
                break
            self.optimiser.zero_grad()
            g = self.solver.accumulate_gradient(self.net)
            if st.step % p.eval_every == 0:
                beta = self.evaluate(g.policy, st.step)
                st.curve.append((st.step, beta))
                st.log_likelihood.append((st.step, g.log_likelihood))
                if on_step is not None:
                    on_step(st.step, beta)
                if st.step >= p.min_steps and len(st.curve) >= 2 and \
                        abs(st.curve[-1][1] - st.curve[-2][1]) < p.epsilon:
                    st.done = True
            if not st.done:
                self.optimiser.step()
                st.step += 1
                if st.step >= p.max_steps:
                    pol = self.solver.policy(self.net)
                    st.curve.append((st.step, self.evaluate(pol, st.step)))
                    st.done = True
            if on_checkpoint is not None and (st.done or st.step % p.checkpoint_every == 0):
                self._snapshot()
                on_checkpoint(st)
        self._snapshot()
        return st

    def policy(self) -> torch.Tensor:
        return self.solver.policy(self.net)


def plan_policy(net: RewardNet, world: GridMap, memory: Memory, gamma: float,
                tol: float = 1e-5) -> tuple[ProductMDP, torch.Tensor]:
    """Soft VI with a trained reward on any map: the product MDP and its policy (a tensor;
    :func:`~.evaluate.policy_on` is the same with a numpy policy, from a state dict too)."""
    mdp, policy = policy_on(world, memory, net, gamma, tol)
    return mdp, torch.from_numpy(policy)
