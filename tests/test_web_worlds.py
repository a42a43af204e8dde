"""The browser in a world of one's own: a map of an 8-region, walled, 8-move world is drawn
with the world's names and colours (its own where it gives them, an AA palette where not),
walls stop the agent, and a demonstration with diagonal moves is flown and stored, on a
desktop with the keys (Q E Z C and the keypad) and on a phone with the pad's diagonal buttons
and a diagonal swipe. A paper-world page shows and takes only its 4 moves. Chromium and the
fixtures as in test_web.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import test_web as web
from test_web import ADMIN, PARAMS, PHONE, cell_centre, open_context, screenshot, swipe

from server.learning.demonstrator import shortest_completion
from server.learning.world import GridMap, World, replay
from testkit.taskgen import sequences_task

pytestmark = pytest.mark.browser
# test_web.py's fixtures: Chromium, an embedded server and an admin client (one per module)
browser, server, client = web.browser, web.server, web.client

NAMES = ["charger", "shelf", "dock", "sink", "desk", "door", "ramp", "bench"]
#: two regions bring their own colours; the other six take the page's palette
OWN_COLOURS = {"charger": "#a61e4d", "dock": "#ffd43b"}
WORLD = {
    "objects": [{"name": "floor"}, {"name": "wall", "blocks": True}] + [{"name": n} for n in NAMES],
    "regions": [{"name": n, "object": n, **({"colour": OWN_COLOURS[n]} if n in OWN_COLOURS else {})}
                for n in NAMES],
    "labelling": "cell",
    "moves": 8,
}
TASK = sequences_task([(0, 2)], len(NAMES))  # charger, then dock
DIAGONAL_KEYS = {"up-left": "q", "up-right": "E", "down-left": "z", "down-right": "C"}
NUMPAD = {"up-left": "Numpad7", "up-right": "Numpad9", "down-left": "Numpad1", "down-right": "Numpad3",
          "up": "Numpad8", "down": "Numpad2", "left": "Numpad4", "right": "Numpad6"}
ARROWS = {"up": "ArrowUp", "down": "ArrowDown", "left": "ArrowLeft", "right": "ArrowRight"}
DIRS = {"up": (-1, 0), "down": (1, 0), "left": (0, -1), "right": (0, 1), "up-left": (-1, -1),
        "up-right": (-1, 1), "down-left": (1, -1), "down-right": (1, 1)}


@pytest.fixture(scope="module")
def walled(client):
    m = client.create_map({"generate": {"height": 12, "width": 12, "seed": 1}, "world": WORLD})
    gm = GridMap(np.asarray(m["grid"]), world=World.from_json(m["world"]))
    assert gm.blocked.any() and all((gm.labels == k).any() for k in range(len(NAMES)))
    return m, gm


def luminance(rgb) -> float:
    c = [x / 255 for x in rgb]
    c = [x / 12.92 if x <= 0.03928 else ((x + 0.055) / 1.055) ** 2.4 for x in c]
    return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]


def contrast(a, b) -> float:
    la, lb = sorted((luminance(a), luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def hex_rgb(h: str) -> tuple[int, int, int]:
    return tuple(int(h[i:i + 2], 16) for i in (1, 3, 5))


def flight(gm: GridMap) -> tuple[tuple[int, int], list[str]]:
    """A start and a shortest way to do TASK from it that has diagonal moves, with one bump
    into a wall put in (the agent stays where it is)."""
    for start in ((r, c) for r in range(gm.height) for c in range(gm.width)):
        if gm.label(start) is not None or gm.blocked[start]:
            continue
        actions = shortest_completion(gm, TASK, start)
        if not actions or sum("-" in a for a in actions) < 2:
            continue
        states = replay(gm, start, actions).states
        for i, (r, c) in enumerate(states[:-1]):
            for a, (dr, dc) in DIRS.items():
                r2, c2 = r + dr, c + dc
                if 0 <= r2 < gm.height and 0 <= c2 < gm.width and gm.blocked[r2, c2]:
                    return start, [*actions[:i], a, *actions[i:]]
    raise AssertionError("no start on this map has a diagonal route past a wall")


def pixel(page, canvas: str, height: int, cell, fx: float = 0.25, fy: float = 0.25):
    """The colour drawn at a point of a cell (``fx``, ``fy`` of the way across and down) of a
    map ``height`` cells high."""
    return page.evaluate(
        """([sel, h, r, c, fx, fy]) => {
          const cv = document.querySelector(sel), s = cv.clientHeight / h, d = cv.width / cv.clientWidth;
          const at = (v) => Math.floor(v * s * d);
          return [...cv.getContext("2d").getImageData(at(c + fx), at(r + fy), 1, 1).data].slice(0, 3);
        }""",
        [canvas, height, cell[0], cell[1], fx, fy],
    )


def check_drawn(page, gm: GridMap, canvas: str = "#map", legend: str = "#legend-slot .legend",
                near: tuple = ()) -> None:
    """The legend, the canvas colours and the label ink are the world's (colours sampled off
    the path's lines, away from the cells ``near`` where the agent or a mark is drawn)."""
    legend = page.locator(legend).inner_text()
    for k, n in enumerate(NAMES):
        assert f"R{k} {n}" in legend
    assert "wall" in legend
    look = page.evaluate("async () => { const m = await import('/static/map.js'); return m.shownWorld(); }")
    assert [r["name"] for r in look["regions"]] == NAMES
    colours = [r["color"] for r in look["regions"]]
    assert colours[0] == OWN_COLOURS["charger"] and colours[2] == OWN_COLOURS["dock"]
    assert len(set(colours)) == len(NAMES)  # one colour per region type
    for r in look["regions"]:  # every label drawn on a region's colour reads at AA contrast
        assert contrast(hex_rgb(r["color"]), hex_rgb(r["ink"])) >= 4.5, r
    def clear(cell) -> bool:
        return all(max(abs(cell[0] - r), abs(cell[1] - c)) > 1 for r, c in near)

    for k in range(len(NAMES)):
        cell = next(tuple(int(x) for x in rc) for rc in np.argwhere(gm.labels == k) if clear(rc))
        got = pixel(page, canvas, gm.height, cell, 0.15, 0.3)
        assert max(abs(a - b) for a, b in zip(got, hex_rgb(colours[k]), strict=True)) <= 2, (k, got)
    wall = tuple(int(x) for x in np.argwhere(gm.blocked)[0])
    fill = hex_rgb(look["objects"][1]["fill"])
    assert look["objects"][1]["blocks"] and luminance(fill) < 0.1  # walls read as walls
    got = pixel(page, canvas, gm.height, wall, 0.15, 0.3)
    assert max(abs(a - b) for a, b in zip(got, fill, strict=True)) <= 2


def cells_of(page, *attrs: str) -> list[tuple[int, int]]:
    """The cells the map canvas names in its ``data-`` attributes (empty ones left out)."""
    out = []
    for a in attrs:
        v = page.locator("#map").get_attribute(f"data-{a}")
        if v:
            out.append(tuple(int(x) for x in v.split(",")))
    return out


def agent(page) -> tuple[int, int]:
    return cells_of(page, "agent")[0]


def open_demonstration(page, job) -> None:
    page.goto(job["answer_url"])
    page.wait_for_selector("#question[data-kind='demonstrate']:not([hidden])")
    page.wait_for_selector("#answer-card:not(.arming)")


def test_a_walled_8_move_world_on_a_desktop_keys_and_the_job_page(client, browser, walled):
    m, gm = walled
    job = client.create_job(m["id"], params=PARAMS)
    context, watch = open_context(browser)
    page = context.new_page()
    try:
        open_demonstration(page, job)
        check_drawn(page, gm, near=cells_of(page, "cursor", "suggested"))
        assert page.locator(".pad-btn:visible").count() == 8
        assert page.locator("#keys .if-diagonal[hidden]").count() == 0  # the keys help names them
        start, actions = flight(gm)
        x, y, _ = cell_centre(page, gm, start)
        page.mouse.click(x, y)
        assert page.locator("#map").get_attribute("data-start") == f"{start[0]},{start[1]}"
        states = replay(gm, start, actions).states
        bumps = 0
        for i, a in enumerate(actions):
            if "-" in a:
                key = NUMPAD[a] if i % 2 else DIAGONAL_KEYS[a]
            else:
                key = NUMPAD[a] if i % 3 == 0 else ARROWS[a]
            page.keyboard.press(key)
            assert page.locator("#map").get_attribute("data-steps") == str(i + 1), (i, a, key)
            assert agent(page) == states[i + 1], (i, a)  # the page replays as the server does
            bumps += states[i + 1] == states[i]
        assert bumps >= 1  # the wall stopped the agent
        produced = page.locator("#q-word .produced .chip")
        assert [c.inner_text().split() for c in produced.all()] == [["R0", "charger"], ["R2", "dock"]]
        assert "charger" in page.inner_text("#log") and "dock" in page.inner_text("#log")
        screenshot(page, "screenshot-world.png", full_page=False)
        page.keyboard.press("y")
        web.send_reviewed(page, [(0, 2)], m["regions"])
        page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
        stored = client.demonstrations(job["id"])
        assert [(d["start"], d["actions"], d["word"]) for d in stored] == [(list(start), actions, [0, 2])]
        assert any("-" in a for a in stored[0]["actions"])

        # the job page: the same world's legend, colours and walls; the demonstration in its names
        page.goto(f"{client.http.base_url}/jobs/{job['id']}#token={ADMIN}")
        page.wait_for_selector("#demo-select option", state="attached")
        assert "charger → dock" in page.locator("#demo-select option").first.inner_text()
        check_drawn(page, gm, "#demo-map", "#demo-legend .legend", near=[states[-1]])
        # the DFA drawings name edges as the world does (region names); the page colours them
        symbols = page.evaluate("""async () => { const m = await import('/static/map.js');
          return ['dock', 'R7', 'bench', 'lava'].map(m.symbolOf); }""")
        assert symbols == [2, 7, 7, -1]

        # the jobs page previews the map in its world: its region names, walls and moves
        page.goto(f"{client.http.base_url}/#token={ADMIN}")
        page.wait_for_selector("#jobs-body tr")
        page.check("input[name='map-source'][value='existing']")
        page.wait_for_selector(f"#map-select option[value='{m['id']}']", state="attached")
        page.select_option("#map-select", m["id"])
        info = page.wait_for_selector(f"#preview-info:has-text('Map {m['id']}')").inner_text()
        assert "R0 charger" in info and "R7 bench" in info and "wall cells" in info and "8 moves" in info
        legend = page.inner_text("#preview-legend")
        assert all(n in legend for n in NAMES) and "wall" in legend
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])


def test_a_walled_8_move_world_on_a_phone_pad_and_swipes(client, browser, walled):
    m, gm = walled
    job = client.create_job(m["id"], params=PARAMS)
    context, watch = open_context(browser, **PHONE)
    page = context.new_page()
    try:
        open_demonstration(page, job)
        check_drawn(page, gm, near=cells_of(page, "cursor", "suggested"))
        pads = page.locator(".pad-btn:visible")
        assert sorted(b.get_attribute("data-move") for b in pads.all()) == sorted(DIRS)
        for b in pads.all():
            box = b.bounding_box()
            assert box["width"] >= 44 and box["height"] >= 44  # a thumb's size
        start, actions = flight(gm)
        x, y, _ = cell_centre(page, gm, start)
        page.touchscreen.tap(x, y)
        assert page.locator("#map").get_attribute("data-start") == f"{start[0]},{start[1]}"
        page.evaluate(
            "window.scrollBy(0, document.getElementById('pad').getBoundingClientRect().bottom"
            " - document.getElementById('answer-card').getBoundingClientRect().top + 8)"
        )
        cdp = context.new_cdp_session(page)
        states = replay(gm, start, actions).states
        swiped = False
        for i, a in enumerate(actions):
            if "-" in a and not swiped:  # one diagonal by a swipe, the rest on the pad
                x, y, size = cell_centre(page, gm, (gm.height // 2, gm.width // 2))
                dr, dc = DIRS[a]
                swipe(cdp, x, y, dc * size * 1.3, dr * size * 1.3)
                swiped = True
            else:
                page.tap(f"[data-move='{a}']")
            assert page.locator("#map").get_attribute("data-steps") == str(i + 1), (i, a)
            assert agent(page) == states[i + 1], (i, a)
        assert swiped
        page.tap("#btn-yes")
        web.send_reviewed(page, [(0, 2)], m["regions"], tap=True)
        page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
        stored = client.demonstrations(job["id"])
        assert [(d["start"], d["actions"], d["word"]) for d in stored] == [(list(start), actions, [0, 2])]
        assert page.evaluate("document.documentElement.scrollWidth") <= 390
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])


def test_a_4_move_world_shows_and_takes_only_4_moves(client, browser):
    m = client.generate_map(12, 12, seed=3)
    job = client.create_job(m["id"], params=PARAMS)
    context, watch = open_context(browser)
    page = context.new_page()
    try:
        open_demonstration(page, job)
        assert sorted(b.get_attribute("data-move") for b in page.locator(".pad-btn:visible").all()) == \
            ["down", "left", "right", "up"]
        assert page.locator("#keys .if-diagonal:not([hidden])").count() == 0
        page.keyboard.press("Enter")
        before = page.locator("#map").get_attribute("data-agent")
        for key in ("q", "e", "z", "c", "Numpad7", "Numpad3"):
            page.keyboard.press(key)
        assert page.locator("#map").get_attribute("data-steps") == "0"
        assert page.locator("#map").get_attribute("data-agent") == before
        page.keyboard.press("Numpad2")  # the keypad's orthogonal moves are moves in any world
        assert page.locator("#map").get_attribute("data-steps") == "1"
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])
