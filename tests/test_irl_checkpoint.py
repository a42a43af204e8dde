"""Training checkpoints: the stored format, and a run resumed from one repeats the run."""

import io

import numpy as np
import torch

from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import load_task
from server.learning.evaluate import policy_on, task_judge
from server.learning.mapgen import generate_map
from server.learning.product import ProductMDP, dfa_memory
from server.learning.training import Trainer, TrainingParams, TrainingState
from server.learning.world import GridMap

#: the keys of a stored checkpoint (torch.save of a dict): jobs in databases have these
STORED_KEYS = {"net", "opt", "step", "curve", "ll", "done", "q"}


def _setup():
    torch.set_num_threads(1)
    world = GridMap(generate_map(10, 10, seed=3).grid, slip=0.1)
    task = load_task("task1")
    memory = dfa_memory(task)
    demos = ScriptedDemonstrator(world, task, 4, seed=0).demonstrate(4)
    params = TrainingParams(max_steps=12, min_steps=12, eval_every=3, rollouts=20,
                            checkpoint_every=4)
    return world, task, memory, demos, params


def test_a_checkpoint_in_the_stored_format_resumes_the_run_exactly():
    world, task, memory, demos, params = _setup()
    saved: list[bytes] = []
    full = Trainer(world, memory, demos, params, task_judge(task)).run(
        on_checkpoint=lambda st: saved.append(st.to_bytes()))
    stored = torch.load(io.BytesIO(saved[0]), weights_only=False)
    assert set(stored) == STORED_KEYS and stored["step"] == 4
    n_states = ProductMDP(world, memory).n_states
    assert stored["q"].shape == (n_states, 4) and stored["q"].dtype == torch.float32
    # the dict written as the stored checkpoints were, read back and resumed
    buf = io.BytesIO()
    torch.save({k: stored[k] for k in STORED_KEYS}, buf)
    state = TrainingState.from_bytes(buf.getvalue())
    resumed = Trainer(world, memory, demos, params, task_judge(task), state=state).run(
        on_checkpoint=lambda st: None)
    assert resumed.curve == full.curve and resumed.log_likelihood == full.log_likelihood
    assert all(torch.equal(resumed.net_state[k], v) for k, v in full.net_state.items())
    assert torch.equal(resumed.q, full.q)
    # and the finished state plans the trained policy on its own
    expected = Trainer(world, memory, [], params, lambda w: False, state=full).policy()
    _, policy = policy_on(world, memory, full.net_state, params.gamma, tol=params.vi_tol,
                          warm_q=full.q)
    assert np.array_equal(policy, expected.numpy())


def test_a_checkpoint_without_a_warm_start_still_resumes():
    world, task, memory, demos, params = _setup()
    saved: list[bytes] = []
    Trainer(world, memory, demos, params, task_judge(task)).run(
        on_checkpoint=lambda st: saved.append(st.to_bytes()))
    stored = torch.load(io.BytesIO(saved[0]), weights_only=False)
    del stored["q"]
    buf = io.BytesIO()
    torch.save(stored, buf)
    state = TrainingState.from_bytes(buf.getvalue())
    assert state.q is None and state.step == 4
    resumed = Trainer(world, memory, demos, params, task_judge(task), state=state).run()
    assert resumed.done and resumed.step == params.max_steps and resumed.q is not None
