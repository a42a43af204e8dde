"""The Gymnasium environment of a reward bundle (client/gym_env.py, the ``gym`` extra): it
passes Gymnasium's own checker on a paper-world map and on a walled 8-move world's map, it
steps the product as the learning core does, rewards by option, and ends when the DFA accepts
(or is truncated at the horizon)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402
from test_bundle import WAREHOUSE  # noqa: E402

from client import gym_env  # noqa: E402
from client.reward_bundle import load  # noqa: E402
from server.learning.bundle import make_bundle  # noqa: E402
from server.learning.dfa import DFA, load_task  # noqa: E402
from server.learning.mapgen import generate_map  # noqa: E402
from server.learning.product import ProductMDP, dfa_memory, visited_bits  # noqa: E402
from server.learning.reward_net import RewardNet, neighbourhoods  # noqa: E402

#: charger, then dock (a shelf in between changes nothing)
CHARGER_THEN_DOCK = {"states": ["a", "b", "c"], "initial": "a", "accepting": ["c"],
                     "transitions": {"a": {"charger": "b", "shelf": "a", "dock": "a"},
                                     "b": {"charger": "b", "shelf": "b", "dock": "c"},
                                     "c": {"charger": "c", "shelf": "c", "dock": "c"}}}


def bundle_dir(tmp_path, world_map, dfa, memory=None):
    memory = memory or dfa_memory(dfa)
    torch.manual_seed(0)
    net = RewardNet.for_world(memory.feature_dim, world_map)
    net.fast_matmul = False
    make_bundle(world_map, memory, dfa, net.state_dict(), 0.95, {}).write(tmp_path / "b")
    return tmp_path / "b", net, memory


@pytest.mark.parametrize("world", ["paper", "warehouse"])
def test_check_env_passes_on_maps_the_reward_was_not_learned_on(tmp_path, world):
    if world == "paper":
        train, other, dfa = generate_map(12, 12, 1), generate_map(16, 16, 9, slip=0.1), load_task("task3")
    else:
        train, other = generate_map(12, 12, 1, world=WAREHOUSE), generate_map(16, 14, 9, world=WAREHOUSE)
        dfa = DFA.from_json(CHARGER_THEN_DOCK, symbols=WAREHOUSE.region_names)
    path, _, _ = bundle_dir(tmp_path, train, dfa)
    for reward in gym_env.REWARDS:
        env = gym.make(gym_env.ENV_ID, bundle=str(path), grid=other.grid, slip=other.slip,
                       reward=reward)
        check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs)
        assert env.action_space.n == (8 if world == "warehouse" else 4)


def test_steps_rewards_and_observation_are_the_products(tmp_path):
    train, other = generate_map(12, 12, 1), generate_map(14, 14, 5)
    dfa = load_task("task1")
    path, net, memory = bundle_dir(tmp_path, train, dfa)
    env = gym_env.ProductGridEnv(path, other.grid, reward="learned-raw")
    scaled = gym_env.ProductGridEnv(path, other.grid, reward="learned")
    lo, hi = env.bundle.reward_range
    with torch.no_grad():
        table = net.table(neighbourhoods(other), torch.as_tensor(memory.features)).numpy()
    mdp = ProductMDP(other, memory)
    rng = np.random.default_rng(1)
    obs, info = env.reset(seed=4)
    scaled.reset(seed=4)
    z = mdp.initial_state(other.index(info["cell"]))
    assert other.flat_labels[other.index(info["cell"])] < 0  # starts on no region
    lay = env.layout
    for _ in range(60):
        s, m = z % other.n_cells, z // other.n_cells
        assert np.argmax(obs[slice(*lay["memory"])]) == m and obs[slice(*lay["memory"])].sum() == 1
        assert np.argmax(obs[slice(*lay["row"])]) == s // 14
        assert np.argmax(obs[slice(*lay["column"])]) == s % 14
        np.testing.assert_array_equal(obs[slice(*lay["window"])],
                                      neighbourhoods(other)[s].reshape(-1).numpy())
        a = int(rng.integers(4))
        obs, r, term, _, info = env.step(a)
        _, r2, *_ = scaled.step(a)
        assert r == pytest.approx(float(table[m, s, a]), abs=1e-4)
        assert r2 == pytest.approx(r / (hi - lo))
        z = int(mdp.next_state[z, a])
        assert info["cell"] == other.cell(z % other.n_cells)
        assert term == bool(mdp.terminal[z])
        if term:
            break


def test_the_episode_ends_when_the_task_is_done_and_sparse_pays_once(tmp_path):
    grid = np.zeros((5, 7), dtype=np.int64)
    grid[2, 1], grid[2, 5], grid[0, 3] = 2, 4, 1  # charger, dock, a wall
    from server.learning.world import GridMap
    world_map = GridMap(grid, world=WAREHOUSE)
    dfa = DFA.from_json(CHARGER_THEN_DOCK, symbols=WAREHOUSE.region_names)
    path, _, _ = bundle_dir(tmp_path, world_map, dfa)
    env = gym_env.ProductGridEnv(path, grid, reward="sparse", start=(2, 2), horizon=20)
    env.reset(seed=0)
    right, left = WAREHOUSE.actions.index("right"), WAREHOUSE.actions.index("left")
    steps = [env.step(a) for a in (left, right, right, right)]
    assert [s[1] for s in steps] == [0.0, 0.0, 0.0, 0.0] and steps[0][4]["word"] == (0,)
    _, r, term, trunc, info = env.step(right)
    assert (r, term, trunc, info["q"], info["is_success"]) == (1.0, True, False, "c", True)
    assert info["word"] == (0, 2)
    # the horizon truncates
    env.reset(seed=0)
    for t in range(20):
        _, _, term, trunc, _ = env.step(WAREHOUSE.actions.index("up"))
        assert not term and trunc == (t == 19)


def test_a_baselines_bundle_needs_the_task(tmp_path):
    train = generate_map(12, 12, 1)
    path, _, _ = bundle_dir(tmp_path, train, None, memory=visited_bits(4))
    with pytest.raises(ValueError, match="give the task"):
        gym_env.ProductGridEnv(path, train.grid)
    env = gym_env.ProductGridEnv(load(path), train.grid, task=load_task("task2").to_json())
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    assert env.layout["memory"][1] - env.layout["memory"][0] == 4


def test_the_shaped_reward_adds_the_learned_rewards_own_soft_value_as_a_potential(tmp_path):
    train, other = generate_map(12, 12, 1), generate_map(12, 12, 6)
    path, _, _ = bundle_dir(tmp_path, train, load_task("task1"))
    raw = gym_env.ProductGridEnv(path, other.grid, reward="learned-raw", start=(0, 0))
    shaped = gym_env.ProductGridEnv(path, other.grid, reward="learned-shaped", start=(0, 0))
    b = raw.bundle
    V, _ = b.soft_values(raw.map)
    width = b.reward_range[1] - b.reward_range[0]
    _, info = raw.reset(seed=0)
    shaped.reset(seed=0)
    rng = np.random.default_rng(2)
    for _ in range(40):
        q, cell = raw._memory, other.index(info["cell"])
        a = int(rng.integers(4))
        _, r, term, _, info = raw.step(a)
        _, r_shaped, *_ = shaped.step(a)
        phi_next = 0.0 if term else V[raw._memory, other.index(info["cell"])]
        assert r_shaped == pytest.approx((r + b.gamma * phi_next - V[q, cell]) / width, rel=1e-6)
        if term:
            break
