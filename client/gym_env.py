"""A Gymnasium environment on any map of a reward bundle's world (the optional ``gym`` extra).

Importing this module registers ``atig/ProductGrid-v0``::

    import gymnasium as gym
    import client.gym_env  # noqa: F401  (registers atig/ProductGrid-v0)
    env = gym.make("atig/ProductGrid-v0", bundle="bundle", grid=grid)

The state is the product of the map and the task DFA: the agent's cell and the DFA state,
which moves on the subgoal events the agent's moves emit (docs/bundle.md, "Gymnasium").

Observation (``Box(0, 1, float32)``, one flat vector; :attr:`ProductGridEnv.layout` names its
slices): the network's 7x7 window around the agent, one-hot over the world's objects (all zeros
off the map), flattened channel-major (objects x 7 x 7); then the network's memory features
(the DFA state one-hot, padded as in training; a baseline's own memory for a baseline's bundle);
then the agent's row one-hot (H) and column one-hot (W), since a policy that sees only its
window can't tell two places with the same surroundings apart.

Reward (``reward=``): ``"learned"`` (default) is the learned R(s, q, a) of the state the move
is made from, divided by the width of the reward's range in training (a positive scale, which
leaves the optimal policy as it is; the values are then of order 1, as PPO's defaults expect);
``"learned-shaped"`` adds to that the potential-based shaping gamma' Phi(s') - Phi(s) with Phi
the learned reward's own soft value on this map (soft value iteration at the bundle's gamma,
scaled alike; 0 once the task is done) and gamma' = ``shaping_gamma``: by default the bundle's
gamma, which makes the step's reward the soft advantage Q - V of the learned reward on a
deterministic map (0 for the planner's best move, below 0 for worse ones); set to the RL
algorithm's own discount, the optimal policy is provably that of ``"learned"`` (Ng, Harada and
Russell 1999). Either way it puts what planning with the learned reward knows about the way to
the goal into every step;
``"learned-raw"`` is R as the network gives it; ``"sparse"`` is 1 on the move that completes the
task, else 0. ``terminated`` is True when the task DFA accepts, ``truncated`` when ``horizon``
moves were made (default 4 (H + W) + 50, the service's rollout horizon). An episode starts on
a uniformly random standable cell on no region (``start=`` fixes it), as the service's rollouts
do. ``info`` has ``cell``, ``q`` (the DFA state's name), ``word`` (the events so far) and
``is_success``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .reward_bundle import NO_LABEL, RewardBundle, load

ENV_ID = "atig/ProductGrid-v0"
REWARDS = ("learned", "learned-shaped", "learned-raw", "sparse")

__all__ = ["ENV_ID", "REWARDS", "ProductGridEnv", "TaskDFA"]


class TaskDFA:
    """A task file's DFA (states, initial, accepting, transitions by symbol index or region
    name), as the environment steps it."""

    def __init__(self, task: dict[str, Any], region_names: tuple[str, ...]) -> None:
        self.states: list[str] = list(task["states"])
        index = {s: i for i, s in enumerate(self.states)}
        self.initial = index[task["initial"]]
        self.accepting = np.zeros(len(self.states), dtype=bool)
        self.accepting[[index[s] for s in task["accepting"]]] = True
        n = len(region_names)
        self.table = np.full((len(self.states), n), -1, dtype=np.int64)
        for q, moves in task["transitions"].items():
            for key, to in moves.items():
                k = region_names.index(key) if key in region_names else int(key)
                self.table[index[q], k] = index[to]
        if (self.table < 0).any():
            raise ValueError("the task DFA must have a transition on every symbol from every state")

    def step(self, q: int, event: int) -> int:
        return q if event == NO_LABEL else int(self.table[q, event])


class ProductGridEnv(gym.Env):
    """The product of a map of the bundle's world and the task DFA (module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, bundle: RewardBundle | str | Path, grid: Any, labels: Any = None,
                 slip: float | None = None, reward: str = "learned", horizon: int | None = None,
                 start: tuple[int, int] | None = None, task: dict[str, Any] | None = None,
                 shaping_gamma: float | None = None, render_mode: str | None = None) -> None:
        self.bundle = bundle if isinstance(bundle, RewardBundle) else load(bundle)
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, not {reward!r}")
        b = self.bundle
        if isinstance(grid, dict):  # a map as GET /api/maps/{id} returns it
            m = b.map(grid)
            m = m if slip is None else replace(m, slip=float(slip))
        else:
            m = b.map(grid, labels, slip or 0.0)
        self.map = m
        task = task if task is not None else b.dfa
        if task is None:
            raise ValueError(f"a {b.memory_kind} bundle has no DFA: give the task (task-file JSON)")
        self.task = TaskDFA(task, b.region_names)
        self.reward_kind = reward
        self.render_mode = render_mode
        h, w = m.shape
        self.horizon = 4 * (h + w) + 50 if horizon is None else int(horizon)
        self.start = start
        standable = ~m.blocked.reshape(-1)
        free = np.flatnonzero(standable & (m.labels.reshape(-1) == NO_LABEL))
        self._starts = free if len(free) else np.flatnonzero(standable)
        table = b.reward_table(m).reshape(b.n_memory, m.n_cells, m.n_moves)
        lo, hi = b.reward_range
        scale = 1.0 / (hi - lo) if reward in ("learned", "learned-shaped") and hi > lo else 1.0
        self._rewards = (table * scale).astype(np.float64)
        # the potential of learned-shaped: the learned reward's own soft value on this map
        self._potential = (b.soft_values(m, table=table)[0] * scale if reward == "learned-shaped"
                           else np.zeros((b.n_memory, m.n_cells)))
        self.shaping_gamma = b.gamma if shaping_gamma is None else float(shaping_gamma)
        # the observation: per cell [window | row one-hot | column one-hot]; memory in between
        n_win = len(b.object_names) * 49
        windows = b.windows(m).reshape(m.n_cells, n_win).numpy()
        rows, cols = np.divmod(np.arange(m.n_cells), w)
        self._cell_part = np.concatenate([windows, np.eye(h, dtype=np.float32)[rows],
                                          np.eye(w, dtype=np.float32)[cols]], axis=1)
        width = b.features.shape[1]
        self.layout = {"window": (0, n_win), "memory": (n_win, n_win + width),
                       "row": (n_win + width, n_win + width + h),
                       "column": (n_win + width + h, n_win + width + h + w)}
        self.observation_space = spaces.Box(0.0, 1.0, (n_win + width + h + w,), np.float32)
        self.action_space = spaces.Discrete(m.n_moves)
        self._cdf = np.cumsum(np.stack([m.move_probabilities(a) for a in range(m.n_moves)]), axis=1)
        self._cell = self._memory = self._q = self._t = 0
        self._word: list[int] = []

    # -- the product state -------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        c = self._cell_part[self._cell]
        n = self.layout["window"][1]
        return np.concatenate([c[:n], self.bundle.features[self._memory], c[n:]]).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        return {"cell": divmod(self._cell, self.map.shape[1]), "q": self.task.states[self._q],
                "word": tuple(self._word), "is_success": bool(self.task.accepting[self._q])}

    def _event(self, e: int) -> None:
        if e == NO_LABEL:
            return
        self._word.append(e)
        self._memory = self.bundle.step_memory(self._memory, e)
        self._q = self.task.step(self._q, e)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("start", self.start)
        if start is None:
            self._cell = int(self.np_random.choice(self._starts))
        else:
            self._cell = int(start[0]) * self.map.shape[1] + int(start[1])
        self._memory, self._q, self._t, self._word = self.bundle.initial, self.task.initial, 0, []
        self._event(int(self.map.labels.reshape(-1)[self._cell]))
        return self._obs(), self._info()

    def step(self, action):
        a = int(action)
        learned = self._rewards[self._memory, self._cell, a] - self._potential[self._memory, self._cell]
        d = a if self.map.slip == 0.0 else int((self.np_random.random() > self._cdf[a]).sum())
        e = int(self.map.events[self._cell, d])
        self._cell = int(self.map.next_cell[self._cell, d])
        was = bool(self.task.accepting[self._q])
        self._event(e)
        self._t += 1
        done = bool(self.task.accepting[self._q])
        if self.reward_kind == "sparse":
            reward = float(done and not was)
        else:  # the potential is 0 once the task is done: nothing comes after
            reward = float(learned + (0.0 if done else self.shaping_gamma
                                      * self._potential[self._memory, self._cell]))
        return self._obs(), reward, done, self._t >= self.horizon and not done, self._info()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        h, w = self.map.shape
        rows = []
        for r in range(h):
            line = []
            for c in range(w):
                k = int(self.map.labels[r, c])
                ch = "#" if self.map.blocked[r, c] else "." if k == NO_LABEL else str(k)
                line.append("@" if r * w + c == self._cell else ch)
            rows.append("".join(line))
        return "\n".join(rows) + f"\nq={self.task.states[self._q]} word={self._word}\n"


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="client.gym_env:ProductGridEnv")
