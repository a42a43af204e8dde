"""The worlds ``benchmarks/worlds.py`` runs are the ones it claims (sizes, walls, region
types and counts, moves), and the paper's world gets the task family's own tasks."""

from __future__ import annotations

import importlib.util

import pytest

from benchmarks.task_family import make_tasks
from benchmarks.worlds import TEST_MAPS, TEST_SEED, doable, map_facts, map_of, unseen_seeds

SEEDS = [0, 1, *(TEST_SEED + j for j in range(TEST_MAPS))]


def test_warehouse_and_eight_region_worlds():
    w = map_facts("warehouse", SEEDS)
    assert (w["size"], w["labelling"], w["moves"], len(w["regions"])) == ("24x24", "cell", 8, 6)
    assert w["wall_share_min"] >= 0.15 and w["fewest_regions_of_a_type"] >= 2
    e = map_facts("eight", SEEDS)
    assert (e["size"], e["labelling"], len(e["regions"])) == ("32x32", "majority", 8)
    assert e["fewest_regions_of_a_type"] >= 2


@pytest.mark.skipif(importlib.util.find_spec("minigrid") is None, reason="no minigrid extra")
@pytest.mark.parametrize("world", ["minigrid", "minigrid-rooms"])
def test_minigrid_maps_hold_three_kinds_of_object(world):
    m = map_facts(world, [0, 1, *unseen_seeds(world)])
    assert len(m["regions"]) >= 3 and m["fewest_regions_of_a_type"] >= 1


def test_generated_worlds_test_on_the_first_seeds():
    for world in ("paper", "warehouse", "eight"):
        assert unseen_seeds(world) == tuple(TEST_SEED + j for j in range(TEST_MAPS))


def test_paper_tasks_are_the_task_familys():
    default = make_tasks(3, 0)
    via = make_tasks(3, 0, lambda s: map_of("paper", s))
    assert [(s, t.description) for s, t in default] == [(s, t.description) for s, t in via]


def test_doable_is_the_share_of_starts_a_task_can_be_done_from():
    from testkit.taskgen import GeneratedTask, sequences_task
    reach_one = GeneratedTask("disjunction", "enter 0", sequences_task([(0,)]))
    assert doable("paper", reach_one) == 1.0  # every region is reachable on a map of no walls
    # "key, then ball" straight after: on KeyCorridor's maps a door stands between the two
    # from most starts, so the best any policy can do is less than every start
    if importlib.util.find_spec("minigrid") is not None:
        rooms = map_of("minigrid-rooms", unseen_seeds("minigrid-rooms")[0])
        key, ball = rooms.world.region_names.index("key"), rooms.world.region_names.index("ball")
        task = GeneratedTask("disjunction", "key, ball", sequences_task(
            [(key, ball)], n_symbols=rooms.n_symbols))
        assert 0.0 <= doable("minigrid-rooms", task) < 1.0
