"""Tests for server/learning/evaluate.py: judges over rollout words, a learned reward's policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import load_task
from server.learning.evaluate import (
    CachedJudge,
    judge_words,
    policy_on,
    rollout,
    score,
    success_on,
    success_ratio,
    task_judge,
)
from server.learning.mapgen import generate_map
from server.learning.product import dfa_memory
from server.learning.reward_net import RewardNet
from server.learning.training import Trainer, TrainingParams, plan_policy
from testkit.taskgen import random_dfa

words = st.lists(st.lists(st.integers(0, 3), max_size=8).map(tuple), max_size=40)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), words)
def test_the_vectorised_task_judge_agrees_with_the_dfa(seed, ws):
    rng = np.random.default_rng(seed)
    task = random_dfa(int(rng.integers(1, 8)), 4, rng)
    judge = task_judge(task)
    expected = [task.first_acceptance(w) is not None for w in ws]
    assert judge.many(ws).tolist() == expected
    assert [judge(w) for w in ws] == expected
    assert judge_words(ws, judge).tolist() == expected
    assert judge_words(ws, lambda w: task.first_acceptance(w) is not None).tolist() == expected
    assert success_ratio(ws, judge) == (sum(expected) / len(ws) if ws else 0.0)


def test_a_cached_judge_asks_each_word_once():
    asked: list[tuple[int, ...]] = []

    def judge(w):
        asked.append(w)
        return sum(w) % 2 == 0

    cached = CachedJudge(judge)
    ws = [(0,), (1,), (0,), (1, 1), (1,)]
    assert cached.many(ws).tolist() == [True, False, True, True, False]
    assert success_ratio([*ws, (2,)], cached) == 4 / 6
    assert cached((1, 1)) is True
    assert asked == [(0,), (1,), (1, 1), (2,)]


@pytest.mark.slow
def test_policy_on_a_trained_state_is_the_trained_policy():
    """What the conjecture check needs: the policy from the stored state alone, exactly."""
    torch.set_num_threads(1)
    world = generate_map(10, 10, seed=3)
    task = load_task("task1")
    memory = dfa_memory(task)
    demos = ScriptedDemonstrator(world, task, 4, seed=0).demonstrate(4)
    params = TrainingParams(max_steps=6, min_steps=6, eval_every=3, rollouts=20)
    trainer = Trainer(world, memory, demos, params, task_judge(task))
    state = trainer.run()
    expected = Trainer(world, memory, [], params, lambda w: False, state=state).policy().numpy()
    _, policy = policy_on(world, memory, state.net_state, params.gamma, tol=params.vi_tol,
                          warm_q=state.q)
    assert np.array_equal(policy, expected)
    # with the network itself, on another map: the same as plan_policy
    other = generate_map(9, 11, seed=4)
    mdp2, p2 = policy_on(other, memory, trainer.net, params.gamma)
    _, p3 = plan_policy(trainer.net, other, memory, params.gamma)
    assert np.array_equal(p2, p3.numpy())
    # scoring: the rollouts a fresh rng gives, and their success ratio
    got = score(mdp2, p2, task_judge(task), 30, np.random.default_rng(5))
    ro = rollout(mdp2, p2, 30, np.random.default_rng(5))
    assert got.rollouts.words == ro.words
    assert got.success_ratio == success_ratio(ro.words, task_judge(task))


def test_success_on_is_policy_on_and_score_per_map_with_a_fresh_rng_each():
    """What evaluations on other maps report: each map's figure as if it were measured alone."""
    torch.set_num_threads(1)
    memory = dfa_memory(load_task("task1"))
    torch.manual_seed(0)
    reward = RewardNet(memory.feature_dim).state_dict()  # untrained: figures strictly inside (0, 1)

    def judge(w):  # "the first region visited is a tree"
        return w[:1] == (1,)

    worlds = [generate_map(9, 11, seed=4), generate_map(10, 10, seed=8), generate_map(10, 10, seed=3)]
    expected = []
    for w in worlds:
        mdp, pol = policy_on(w, memory, reward, 0.9)
        expected.append(score(mdp, pol, judge, 60, np.random.default_rng(11)).success_ratio)
    assert len(set(expected)) == 3  # the maps are told apart, so order is visible
    assert list(success_on(iter(worlds), memory, reward, 0.9, judge, 60, 11)) == expected
    # order does not matter: every map's rollouts come from a fresh rng
    assert list(success_on(worlds[::-1], memory, reward, 0.9, judge, 60, 11)) == expected[::-1]
    assert list(success_on([], memory, reward, 0.9, judge, 60, 11)) == []
