"""MiniGrid maps (the optional ``minigrid`` extra): the converter on FourRooms, KeyCorridor and
LavaCrossing layouts, one world per env id, ``type_and_colour`` regions and their limit,
``POST /api/maps {"minigrid": ...}`` with its 422s (an unknown env id, the extra missing), and
a task learned on a MiniGrid map and carried to the env's other seeds. Skipped where
``minigrid`` isn't installed (``bash scripts/setup.sh --dev`` installs it), except the test of
what the service says then."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings

HAVE_MINIGRID = importlib.util.find_spec("minigrid") is not None
needs_minigrid = pytest.mark.skipif(not HAVE_MINIGRID, reason="the 'minigrid' extra is not "
                                    "installed (bash scripts/setup.sh --dev installs it)")
TOKEN = "minigrid-test-admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    data = tmp_path_factory.mktemp("minigrid-api")
    with TestClient(create_app(Settings(data_dir=data, admin_token=TOKEN,
                                        run_jobs=False))) as c:
        yield c


def native(env_id: str, seed: int):
    """The environment's own grid after reset(seed), as (type or None) rows."""
    import gymnasium as gym
    env = gym.make(env_id)
    env.reset(seed=seed)
    g = env.unwrapped.grid
    rows = [[None if g.get(i, j) is None else g.get(i, j).type for i in range(g.width)]
            for j in range(g.height)]
    env.close()
    return rows


@needs_minigrid
def test_four_rooms_walls_block_and_the_goal_is_a_region():
    from server.learning.minigrid_maps import minigrid_map

    m = minigrid_map("MiniGrid-FourRooms-v0", 1)
    rows = native("MiniGrid-FourRooms-v0", 1)
    assert m.shape == (19, 19) and m.world.region_names == ("goal",)
    assert m.world.object_names == ("floor", "wall", "goal")
    assert m.world.labelling == "cell" and m.world.moves == 4
    walls = np.array([[t == "wall" for t in r] for r in rows])
    assert (m.blocked == walls).all() and walls.sum() > 0.2 * walls.size
    goal = np.array([[t == "goal" for t in r] for r in rows])
    assert ((m.labels == 0) == goal).all() and goal.sum() == 1
    # a move into a wall stays put: the corner cell (1, 1) can't go up or left
    assert m.next_cell[1 * 19 + 1][0] == 1 * 19 + 1 and m.next_cell[1 * 19 + 1][2] == 1 * 19 + 1


@needs_minigrid
def test_key_corridor_has_keys_balls_and_doors_and_doors_do_not_block():
    from server.learning.minigrid_maps import minigrid_map

    m = minigrid_map("MiniGrid-KeyCorridorS3R3-v0", 3)
    rows = native("MiniGrid-KeyCorridorS3R3-v0", 3)
    assert m.world.region_names == ("key", "ball", "door")
    doors = np.array([[t == "door" for t in r] for r in rows])
    assert doors.any() and not m.blocked[doors].any()
    assert set(np.unique(m.labels[m.labels >= 0])) == {0, 1, 2}
    # every free cell is reachable from every other through the doors
    free = np.flatnonzero(~m.blocked.reshape(-1))
    seen = {int(free[0])}
    frontier = [int(free[0])]
    while frontier:
        frontier = [int(n) for c in frontier for n in m.next_cell[c] if int(n) not in seen]
        seen.update(frontier)
    assert seen == set(free.tolist())


@needs_minigrid
def test_lava_crossing_lava_is_a_region_one_can_enter():
    from server.learning.minigrid_maps import minigrid_map

    m = minigrid_map("MiniGrid-LavaCrossingS9N2-v0", 4)
    rows = native("MiniGrid-LavaCrossingS9N2-v0", 4)
    assert m.world.region_names == ("goal", "lava")
    lava = np.array([[t == "lava" for t in r] for r in rows])
    assert lava.sum() >= 6 and ((m.labels == 1) == lava).all() and not m.blocked[lava].any()


@needs_minigrid
@pytest.mark.parametrize("env_id", ["MiniGrid-FourRooms-v0", "MiniGrid-KeyCorridorS3R3-v0",
                                    "MiniGrid-LavaCrossingS9N1-v0"])
def test_every_seed_of_an_env_id_is_a_map_of_one_world(env_id):
    from server.learning.minigrid_maps import minigrid_map, minigrid_world

    maps = [minigrid_map(env_id, s) for s in (0, 1, 9, 123)]
    assert {m.world.fingerprint for m in maps} == {minigrid_world(env_id).fingerprint}
    assert len({m.grid.tobytes() for m in maps}) > 1  # the seeds are different layouts


@needs_minigrid
def test_minigrids_level_generator_prints_nothing_on_stdout(capfd):
    # BabyAI's GoToLocal retries its level on seed 48 and prints so: a command's --json
    # lines on stdout must stay JSON
    from server.learning.minigrid_maps import _layout, minigrid_map
    _layout.cache_clear()  # built afresh here, whatever this process built before
    minigrid_map("BabyAI-GoToLocalS8N7-v0", 48)
    out, err = capfd.readouterr()
    assert out == "" and "Sampling rejected" in err


@needs_minigrid
def test_regions_by_type_and_colour_and_its_limit():
    from server.learning.minigrid_maps import MiniGridError, minigrid_map

    m = minigrid_map("MiniGrid-KeyCorridorS3R3-v0", 3, "type_and_colour")
    names = m.world.region_names
    assert names[0].endswith(" key") and any(n.endswith(" door") for n in names)
    assert len([n for n in names if n.endswith(" door")]) >= 2
    assert all(r.colour and r.colour.startswith("#") for r in m.world.regions)
    with pytest.raises(MiniGridError, match="at most 8 region types"):
        minigrid_map("MiniGrid-Playground-v0", 0, "type_and_colour")


@needs_minigrid
def test_post_a_minigrid_map(client):
    r = client.post("/api/maps", headers=AUTH, json={
        "minigrid": {"env_id": "MiniGrid-KeyCorridorS3R3-v0", "seed": 3}, "slip": 0.1})
    assert r.status_code == 201, r.text
    m = client.get(f"/api/maps/{r.json()['id']}", headers=AUTH).json()
    assert m["regions"] == ["R0 key", "R1 ball", "R2 door"]
    assert m["world"]["objects"][1] == {"name": "wall", "blocks": True, "colour": "#646464"}
    assert m["slip"] == 0.1 and (m["height"], m["width"]) == (7, 7)
    other = client.post("/api/maps", headers=AUTH, json={
        "minigrid": {"env_id": "MiniGrid-KeyCorridorS3R3-v0", "seed": 4}}).json()
    assert other["world"]["fingerprint"] == m["world"]["fingerprint"]
    coloured = client.post("/api/maps", headers=AUTH, json={"minigrid": {
        "env_id": "MiniGrid-KeyCorridorS3R3-v0", "seed": 3, "regions_by": "type_and_colour"}})
    assert coloured.status_code == 201 and "door" in coloured.json()["regions"][-1]


@needs_minigrid
@pytest.mark.parametrize(("minigrid", "words"), [
    ({"env_id": "MiniGrid-NoSuchThing-v0"}, "unknown MiniGrid environment"),
    ({"env_id": "CartPole-v1"}, "unknown MiniGrid environment"),
    ({"env_id": "os:system"}, "unknown MiniGrid environment"),
    ({"env_id": "MiniGrid-Playground-v0", "regions_by": "type_and_colour"}, "at most 8"),
])
def test_bad_minigrid_maps_get_422(client, minigrid, words):
    r = client.post("/api/maps", headers=AUTH, json={"minigrid": minigrid})
    assert r.status_code == 422, r.text
    assert words in r.text


def test_minigrid_with_a_world_or_another_source_is_refused(client):
    mg = {"env_id": "MiniGrid-FourRooms-v0", "seed": 0}
    for extra in ({"world": "paper"}, {"labels": [[None]]}, {"grid": [[0]]},
                  {"generate": {"height": 8, "width": 8}}):
        r = client.post("/api/maps", headers=AUTH, json={"minigrid": mg, **extra})
        assert r.status_code == 422, (extra, r.text)
    r = client.post("/api/maps", headers=AUTH, json={"minigrid": {**mg, "regions_by": "colour"}})
    assert r.status_code == 422


def test_without_the_extra_a_minigrid_map_is_a_clear_422(client, monkeypatch):
    """As if ``minigrid`` weren't installed: importing it fails."""
    monkeypatch.setitem(sys.modules, "minigrid", None)
    r = client.post("/api/maps", headers=AUTH, json={
        "minigrid": {"env_id": "MiniGrid-FourRooms-v0", "seed": 0}})
    assert r.status_code == 422, r.text
    assert "optional 'minigrid' extra" in r.json()["detail"]


@needs_minigrid
def test_atig_learns_a_task_on_a_minigrid_map_and_it_carries_to_other_seeds():
    """A key and a door in any order, never the ball, on a 16x16 KeyCorridor: the exact DFA,
    and its policy does it on the env's other seeds (maps of the same world)."""
    from server.learning.atig import run_atig
    from server.learning.demonstrator import ScriptedDemonstrator
    from server.learning.evaluate import success_on, task_judge
    from server.learning.minigrid_maps import minigrid_map
    from server.learning.params import AtigParams
    from server.learning.training import TrainingParams
    from testkit.taskgen import any_order_task

    m = minigrid_map("MiniGrid-KeyCorridorS6R3-v0", 3)
    task = any_order_task([0, 2], [1], m.n_symbols)
    demonstrator = ScriptedDemonstrator(m, task, demonstrations_per_word=6, seed=1)
    params = AtigParams(training=TrainingParams(max_steps=60), seed=0)
    result = run_atig(m, demonstrator, params)
    assert result.dfa is not None and result.dfa.equivalent(task)
    assert result.iterations[-1]["success_ratio"] >= 0.9
    for d in result.demonstrations:
        assert not m.blocked[d.start]
    unseen = [minigrid_map("MiniGrid-KeyCorridorS6R3-v0", s) for s in (10, 11)]
    scores = list(success_on(unseen, result.memory, result.training.net_state,
                             params.training.gamma, task_judge(task), n=50, seed=0))
    assert min(scores) >= 0.8, scores


@needs_minigrid
def test_atig_run_takes_a_minigrid_map_file(tmp_path):
    import argparse

    from client.cli import _map_request

    f = tmp_path / "corridor.json"
    f.write_text('{"minigrid": {"env_id": "MiniGrid-KeyCorridorS3R3-v0", "seed": 3}}')
    args = argparse.Namespace(map=str(f), world=None, slip=0.2, size=(16, 16), map_seed=0)
    body, world = _map_request(args)
    assert body == {"minigrid": {"env_id": "MiniGrid-KeyCorridorS3R3-v0", "seed": 3}, "slip": 0.2}
    assert world.region_names == ("key", "ball", "door")
    f.write_text('{"minigrid": {"env_id": "MiniGrid-Nowhere-v0"}}')
    with pytest.raises(ValueError, match="unknown MiniGrid environment"):
        _map_request(args)


def test_atig_run_without_the_extra_says_so_in_one_line(tmp_path, monkeypatch):
    import argparse

    from client.cli import _map_request

    monkeypatch.setitem(sys.modules, "minigrid", None)
    f = tmp_path / "corridor.json"
    f.write_text('{"minigrid": {"env_id": "MiniGrid-KeyCorridorS3R3-v0", "seed": 3}}')
    args = argparse.Namespace(map=str(f), world=None, slip=None, size=(16, 16), map_seed=0)
    with pytest.raises(ValueError, match=r"optional 'minigrid' extra"):
        _map_request(args)
