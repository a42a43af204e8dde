"""The reward bundle (server.learning.bundle) read back by the stand-alone loader
(client.reward_bundle): the same rewards, labels, moves, memory and soft policy as the learning
core's, on maps of the paper's world and of a walled 8-move world; versions it can't read are
refused with the reason."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from client import reward_bundle
from server.learning.bundle import make_bundle
from server.learning.dfa import DFA, load_task
from server.learning.evaluate import policy_on
from server.learning.mapgen import generate_map
from server.learning.product import dfa_memory, visited_bits
from server.learning.reward_net import RewardNet, neighbourhoods
from server.learning.worlds import World

WAREHOUSE = World.from_json({
    "objects": [{"name": "floor"}, {"name": "wall", "blocks": True}, {"name": "charger"},
                {"name": "shelf"}, {"name": "dock"}],
    "regions": [{"name": "charger", "object": "charger"}, {"name": "shelf", "object": "shelf"},
                {"name": "dock", "object": "dock"}],
    "labelling": "cell", "moves": 8})


def random_bundle(tmp_path, world_map, memory, dfa, seed=0):
    torch.manual_seed(seed)
    net = RewardNet.for_world(memory.feature_dim, world_map)
    net.fast_matmul = False  # the reference in float32 throughout, as the loader computes
    bundle = make_bundle(world_map, memory, dfa, net.state_dict(), 0.95, {"job_id": "test"})
    return net, bundle.write(tmp_path / "bundle")


@pytest.mark.parametrize("world", ["paper", "warehouse"])
def test_the_loader_gives_the_learning_cores_rewards_moves_and_policy(tmp_path, world):
    if world == "paper":
        train, other = generate_map(12, 12, 1), generate_map(14, 10, 2, slip=0.2)
        dfa = load_task("task3")
    else:
        train = generate_map(12, 12, 1, world=WAREHOUSE)
        other = generate_map(14, 12, 2, slip=0.2, world=WAREHOUSE)
        dfa = DFA.from_json({"states": ["a", "b", "c"], "initial": "a", "accepting": ["c"],
                             "transitions": {"a": {"0": "b", "1": "a", "2": "a"},
                                             "b": {"0": "b", "1": "b", "2": "c"},
                                             "c": {"0": "c", "1": "c", "2": "c"}}}, n_symbols=3)
    memory = dfa_memory(dfa)
    net, path = random_bundle(tmp_path, train, memory, dfa)
    b = reward_bundle.load(path)
    assert b.n_memory == dfa.n_states and b.dfa == dfa.to_json()
    m = b.map(other.grid, slip=other.slip)
    # the world's rules, rebuilt from the card alone
    assert np.array_equal(m.labels, other.labels)
    assert np.array_equal(m.next_cell, other.next_cell)
    # the rewards
    with torch.no_grad():
        want = net.table(neighbourhoods(other), torch.as_tensor(memory.features)).numpy()
    got = b.reward_table(m).reshape(want.shape)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert b.reward(m, (3, 4), 1, 2) == pytest.approx(float(want[1, 3 * other.width + 4, 2]), abs=1e-4)
    lo, hi = b.reward_range
    assert lo < hi
    # the policy the service plans with this reward
    _, pol = policy_on(other, memory, net, 0.95, tol=1e-8)
    mine = b.soft_policy(m, tol=1e-8).reshape(pol.shape)
    live = np.repeat(~memory.terminal, other.n_cells)
    np.testing.assert_allclose(mine[live], pol[live], atol=2e-3)


def test_memory_tracking_matches_the_product():
    from server.learning.product import ProductMDP

    world = generate_map(12, 12, 4)
    dfa = load_task("task1")
    card = make_bundle(world, dfa_memory(dfa), dfa, RewardNet.for_world(10, world).state_dict(),
                       0.9, {}).card
    b = reward_bundle.RewardBundle(card, RewardNet.for_world(10, world).state_dict())
    mdp = ProductMDP(world, dfa_memory(dfa))
    m = b.map(world.grid)
    rng = np.random.default_rng(0)
    for _ in range(20):
        cell = tuple(int(x) for x in rng.integers(0, 12, size=2))
        z = mdp.initial_state(world.index(cell))
        q = b.start_memory(m, cell)
        for a in rng.integers(0, 4, size=40):
            assert z == q * world.n_cells + cell[0] * 12 + cell[1]
            z = int(mdp.next_state[z, a])
            cell, e = m.move(cell, int(a))
            q = b.step_memory(q, e)


def test_a_baselines_bundle_says_which_memory_it_has(tmp_path):
    world = generate_map(12, 12, 1)
    memory = visited_bits(4)
    _, path = random_bundle(tmp_path, world, memory, None)
    card = json.loads((path / "card.json").read_text())
    assert card["dfa"] is None and card["memory"]["kind"] == "irl-ib"
    assert "visited bit" in card["memory"]["instead_of_a_dfa"]
    b = reward_bundle.load(path)
    assert b.n_memory == 16 and b.features.shape == (16, 4)
    assert b.step_memory(0, 2) == 4 and b.step_memory(4, 0) == 5


def test_unreadable_bundles_say_why(tmp_path):
    world = generate_map(12, 12, 1)
    dfa = load_task("task1")
    _, path = random_bundle(tmp_path, world, dfa_memory(dfa), dfa)
    card = json.loads((path / "card.json").read_text())
    for version, words in ((2, "newer"), (0, "not a version"), (None, "not a version")):
        (path / "card.json").write_text(json.dumps({**card, "format_version": version}))
        with pytest.raises(reward_bundle.BundleFormatError, match=words):
            reward_bundle.load(path)
    (path / "card.json").write_text(json.dumps({"job_id": "x", "state_dict_pt_base64": "AA=="}))
    with pytest.raises(reward_bundle.BundleFormatError, match="before reward bundles"):
        reward_bundle.load(path)
    with pytest.raises(reward_bundle.BundleFormatError, match=r"no card\.json"):
        reward_bundle.load(tmp_path / "nowhere")
