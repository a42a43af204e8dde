"""Maps of a world of one's own over REST: made, stored, read back with their world, and
every way a world, its grid or its labels can be wrong answered with a 422; a job's
evaluation maps must be of its world. The app in this process, through Starlette's test
client, with no job runner (jobs stay queued)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.learning.world import PAPER, World
from server.settings import Settings

TOKEN = "worlds-test-admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WORLD = {"objects": [{"name": "floor"}, {"name": "wall", "blocks": True},
                     {"name": "charger", "colour": "#aa3300"}, {"name": "shelf"},
                     {"name": "dock"}],
         "regions": [{"name": "charger", "object": "charger"}, {"name": "shelf", "object": "shelf"},
                     {"name": "dock", "object": "dock"}],
         "labelling": "cell", "moves": 8}
GRID = [[0, 0, 1, 2], [0, 1, 1, 0], [3, 0, 0, 4]]


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    data = tmp_path_factory.mktemp("worlds-api")
    with TestClient(create_app(Settings(data_dir=data, admin_token=TOKEN,
                                        run_jobs=False))) as c:
        yield c


def post_map(client, body: dict):
    return client.post("/api/maps", json=body, headers=AUTH)


def test_a_map_of_its_own_world_is_stored_and_read_back(client):
    r = post_map(client, {"grid": GRID, "world": WORLD})
    assert r.status_code == 201, r.text
    m = client.get(f"/api/maps/{r.json()['id']}", headers=AUTH).json()
    assert m["objects"] == ["floor", "wall", "charger", "shelf", "dock"]
    assert m["regions"] == ["R0 charger", "R1 shelf", "R2 dock"]
    assert m["labels"] == [[None, None, None, 0], [None, None, None, None], [1, None, None, 2]]
    world = World.from_json(m["world"])
    assert m["world"]["fingerprint"] == world.fingerprint == World.from_json(WORLD).fingerprint
    assert m["world"]["objects"][1] == {"name": "wall", "blocks": True}
    assert m["world"]["objects"][2]["colour"] == "#aa3300" and m["world"]["moves"] == 8


def test_the_paper_world_is_the_default(client):
    r = post_map(client, {"generate": {"height": 10, "width": 10, "seed": 3}})
    assert r.status_code == 201
    m = r.json()
    assert m["objects"] == list(PAPER.object_names)
    assert m["regions"] == ["R0 building", "R1 tree", "R2 barrel", "R3 rock"]
    assert m["world"]["fingerprint"] == PAPER.fingerprint
    named = post_map(client, {"generate": {"height": 10, "width": 10, "seed": 3},
                              "world": "paper"}).json()
    assert named["grid"] == m["grid"] and named["world"] == m["world"]


def test_generated_maps_of_a_world_have_its_walls_and_regions(client):
    r = post_map(client, {"generate": {"height": 16, "width": 16, "seed": 1}, "world": WORLD})
    assert r.status_code == 201, r.text
    m = r.json()
    cells = [c for row in m["grid"] for c in row]
    assert cells.count(1) > 0.1 * len(cells)
    labels = {k for row in m["labels"] for k in row if k is not None}
    assert labels == {0, 1, 2}


def test_labels_given_outright_override_the_rule(client):
    labels = [[None, None, None, None], [2, None, None, None], [None, None, None, 0]]
    r = post_map(client, {"grid": GRID, "world": WORLD, "labels": labels})
    assert r.status_code == 201, r.text
    assert client.get(f"/api/maps/{r.json()['id']}", headers=AUTH).json()["labels"] == labels


@pytest.mark.parametrize(("body", "words"), [
    ({"grid": GRID, "world": {**WORLD, "moves": 6}}, "moves must be 4 or 8"),
    ({"grid": GRID, "world": {**WORLD, "regions": []}}, "1 to 8 region"),
    ({"grid": GRID, "world": {**WORLD, "regions": [{"name": "w", "object": "wall"}]}}, "blocks"),
    ({"grid": GRID, "world": {"objects": "floor"}}, "objects"),
    ({"grid": [[0, 5]], "world": WORLD}, "object ids 0..4"),
    ({"grid": [[0, 6]]}, "object ids 0..5"),
    ({"grid": GRID, "world": WORLD, "labels": [[0]]}, "labels must be 3x4"),
    ({"grid": GRID, "world": WORLD, "labels": [[None, None, 0, None]] * 3}, "blocks"),
    ({"grid": GRID, "world": WORLD, "labels": [[None, None, None, 3]] * 3}, "not a symbol"),
    ({"grid": GRID, "world": WORLD, "labels": [[None], [None, None]]}, "same length"),
    ({"grid": [[1, 1], [1, 1]], "world": WORLD}, "every cell"),
    ({"generate": {"height": 12, "width": 12, "seed": 0},
      "world": {"objects": [{"name": "a"}, {"name": "w", "blocks": True}],
                "regions": [{"name": "a", "object": "a"}], "labelling": "cell"}}, "floor"),
])
def test_bad_worlds_grids_and_labels_get_422(client, body, words):
    r = post_map(client, body)
    assert r.status_code == 422, r.text
    assert words in r.text


def test_label_symbols_past_any_world_are_refused_by_the_schema(client):
    r = post_map(client, {"grid": GRID, "world": WORLD, "labels": [[None, None, None, 9]] * 3})
    assert r.status_code == 422


def test_a_job_on_a_world_map_and_evaluations_of_another_world(client):
    own = post_map(client, {"generate": {"height": 12, "width": 12, "seed": 2},
                            "world": WORLD}).json()
    paper = post_map(client, {"generate": {"height": 12, "width": 12, "seed": 2}}).json()
    r = client.post("/api/jobs", json={"map_id": own["id"], "method": "atig-dirl"}, headers=AUTH)
    assert r.status_code == 201, r.text
    job = r.json()
    r = client.post(f"/api/jobs/{job['id']}/evaluations", json={"maps": [paper["id"]]},
                    headers=AUTH, params={"wait": 0})
    assert r.status_code == 422, r.text
    assert "another world" in r.text
    # a map of the same world is taken (and then waits for a trained model: 409)
    same = post_map(client, {"generate": {"height": 12, "width": 12, "seed": 3},
                             "world": WORLD}).json()
    r = client.post(f"/api/jobs/{job['id']}/evaluations", json={"maps": [same["id"]]},
                    headers=AUTH, params={"wait": 0})
    assert r.status_code == 409, r.text
