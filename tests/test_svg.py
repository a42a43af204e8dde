"""DFA drawings: Graphviz's layout where ``dot`` is installed, the built-in one otherwise; both
with the structure the job page relies on, readable labels, and nothing the pages' policy
forbids."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from server.learning import svg
from server.learning.dfa import task1, task2, task3
from testkit.taskgen import random_dfa

NS = {"s": "http://www.w3.org/2000/svg"}
LAYOUTS = [
    pytest.param(False, id="builtin"),
    pytest.param(
        True,
        id="dot",
        marks=pytest.mark.skipif(not svg.dot_available(), reason="graphviz (dot) is not installed"),
    ),
]


def structure(text: str):
    root = ET.fromstring(text)
    states = root.findall(".//s:g[@data-state]", NS)
    edges = root.findall(".//s:g[@class='edge']", NS)
    return root, states, edges


@pytest.mark.parametrize("use_dot", LAYOUTS)
@pytest.mark.parametrize("task", [task1, task2, task3])
def test_structure(task, use_dot):
    dfa = task()
    text = svg.dfa_svg(dfa, use_dot=use_dot)
    root, states, edges = structure(text)
    assert root.get("data-layout") == ("dot" if use_dot else "builtin")
    assert sorted(g.get("data-state") for g in states) == sorted(dfa.to_json()["states"])
    acc = [g.get("data-state") for g in states if "accepting" in g.get("class").split()]
    assert acc == dfa.to_json()["accepting"]
    # one edge per pair of states with a move, each labelled with its symbols
    pairs = {(q, dfa.step(q, a)) for q in range(dfa.n_states) for a in range(4)}
    assert len(edges) == len(pairs)
    for e in edges:
        label = e.find("s:text", NS).text
        assert re.fullmatch(r"R\d(,R\d)*", label), label
    assert root.findall(".//s:g[@class='start']", NS)
    # nothing the Content-Security-Policy forbids, and no ids beyond the built-in's marker
    assert "style=" not in text and "<script" not in text
    ids = re.findall(r'\sid="([^"]+)"', text)
    assert ids == ([] if use_dot else [ids[0]])


@pytest.mark.parametrize("use_dot", LAYOUTS)
def test_label_size(use_dot):
    """Labels are 14 drawing units high, whatever the layout (the page keeps them >= 12 px)."""
    root, _, edges = structure(svg.dfa_svg(task3(), use_dot=use_dot))
    assert root.get("data-font") == "14"
    for e in edges:
        t = e.find("s:text", NS)
        size = t.get("font-size") or root.get("font-size")
        assert float(size) == 14


@pytest.mark.skipif(not svg.dot_available(), reason="graphviz (dot) is not installed")
def test_dot_labels_do_not_overlap():
    """Graphviz places every edge label apart: no two label boxes (estimated from the font
    size and text length) intersect."""
    for dfa in (task1(), task2(), task3(), random_dfa(6, 4, np.random.default_rng(3))):
        _, _, edges = structure(svg.dfa_svg(dfa, use_dot=True))
        boxes = []
        for e in edges:
            t = e.find("s:text", NS)
            x, y, w = float(t.get("x")), float(t.get("y")), 0.55 * 14 * len(t.text)
            boxes.append((x - w / 2, y - 11, x + w / 2, y + 2))
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)


@pytest.mark.skipif(not svg.dot_available(), reason="graphviz (dot) is not installed")
def test_top_to_bottom():
    wide = ET.fromstring(svg.dfa_svg(task3(), use_dot=True)).get("viewBox").split()
    tall = ET.fromstring(svg.dfa_svg(task3(), use_dot=True, direction="TB")).get("viewBox").split()
    assert float(wide[2]) > float(wide[3]) and float(tall[3]) > float(tall[2])


def test_fallback_when_dot_is_missing_or_fails(monkeypatch):
    monkeypatch.setattr(svg.shutil, "which", lambda name: None)
    assert ET.fromstring(svg.dfa_svg(task1())).get("data-layout") == "builtin"

    def broken(*args, **kwargs):
        raise OSError("no such file")

    svg._dot_svg.cache_clear()
    monkeypatch.setattr(svg.subprocess, "run", broken)
    assert ET.fromstring(svg.dfa_svg(task2(), use_dot=True)).get("data-layout") == "builtin"
    svg._dot_svg.cache_clear()


def test_odd_state_names_are_escaped():
    dfa = task2()
    names = ('a "quoted" <name>', "back\\slash", "&amp;", "q-3", "ü", "x y")
    odd = type(dfa)(dfa.transitions, dfa.accepting, dfa.initial, names)
    for use_dot in [False, True] if svg.dot_available() else [False]:
        _, states, _ = structure(svg.dfa_svg(odd, use_dot=use_dot))
        assert sorted(g.get("data-state") for g in states) == sorted(names)
