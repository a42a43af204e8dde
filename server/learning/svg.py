"""A DFA drawn as SVG: laid out by Graphviz ``dot`` when it is installed, else by a small
built-in layout (breadth-first columns).

Both drawings have the same structure, which the job page styles and annotates: one
``<g class="state" data-state=NAME>`` per state (``accepting`` added to the class of accepting
states, drawn as double circles), one ``<g class="edge">`` per pair of states with a move
(its ``<text>`` lists the symbols, e.g. ``R0,R2``), and ``<g class="start">`` for the arrow
into the initial state. No element ids besides the arrow marker's (so several drawings can
share a page), no scripts, no style attributes (the pages' Content-Security-Policy forbids
inline style).
"""

from __future__ import annotations

import functools
import hashlib
import math
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from collections import deque
from html import escape
from typing import Literal

from .dfa import DFA

R = 22  # state radius
DX, DY = 150, 96
FONT = 14  # label size in drawing units
SVG_NS = "http://www.w3.org/2000/svg"
XLINK_NS = "http://www.w3.org/1999/xlink"
#: how long one ``dot`` run may take before the built-in layout is used instead
DOT_TIMEOUT_S = 10.0

Direction = Literal["LR", "TB"]


def dfa_svg(
    dfa: DFA,
    symbol_names: list[str] | None = None,
    id_prefix: str | None = None,
    direction: Direction = "LR",
    use_dot: bool | None = None,
) -> str:
    """The drawing; ``use_dot`` None: Graphviz when ``dot`` is on the PATH, else the built-in
    layout. ``direction`` is the flow of the graph (left to right, or top to bottom for narrow
    screens; the built-in layout is always left to right). ``id_prefix`` keeps the arrow
    marker's id unique when several drawings share a page."""
    names = symbol_names or [f"R{a}" for a in range(dfa.n_symbols)]
    if use_dot is None:
        use_dot = dot_available()
    if use_dot:
        drawn = _dot_svg(
            _dot_source(dfa, names, direction),
            tuple(dfa.name(q) for q in range(dfa.n_states)),
            tuple(sorted(dfa.accepting)),
        )
        if drawn is not None:
            return drawn
    return builtin_svg(dfa, names, id_prefix)


def dot_available() -> bool:
    return shutil.which("dot") is not None


def _dot_source(dfa: DFA, names: list[str], direction: Direction) -> str:
    """:meth:`DFA.to_dot`, sized and spaced for the pages."""
    return dfa.to_dot(names, direction=direction, font_size=14,
                      graph_attrs='bgcolor="transparent", pad="0.15", nodesep="0.35", '
                                  'ranksep="0.55"')


@functools.lru_cache(maxsize=256)
def _dot_svg(source: str, states: tuple[str, ...], accepting: tuple[int, ...]) -> str | None:
    """``dot -Tsvg`` on ``source``, restructured (see the module's docstring); None when
    ``dot`` fails, times out or writes something unreadable."""
    try:
        out = subprocess.run(
            ["dot", "-Tsvg"], input=source.encode(), capture_output=True, timeout=DOT_TIMEOUT_S, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    try:
        return _restructure(out.stdout.decode("utf-8"), states, set(accepting))
    except (ET.ParseError, ValueError, UnicodeDecodeError):
        return None


def _restructure(svg: str, states: tuple[str, ...], accepting: set[int]) -> str:
    # the DOCTYPE and comments go before parsing (nothing external is ever read)
    svg = re.sub(r"<\?xml[^>]*\?>|<!DOCTYPE[^>]*>|<!--.*?-->", "", svg, flags=re.S)
    root = ET.fromstring(svg)
    if root.tag != f"{{{SVG_NS}}}svg":
        raise ValueError("not an SVG")
    root.set("class", "dfa")
    root.set("data-layout", "dot")
    root.set("data-font", str(FONT))
    for el in root.iter():
        el.attrib.pop("id", None)
        el.attrib.pop("style", None)
    title_tag = f"{{{SVG_NS}}}title"
    for g in root.iter(f"{{{SVG_NS}}}g"):
        cls = g.get("class", "")
        title = g.find(title_tag)
        name = title.text if title is not None and title.text else ""
        node = re.fullmatch(r"n(\d+)", name)
        if cls == "node" and node and int(node.group(1)) < len(states):
            q = int(node.group(1))
            g.set("class", "state accepting" if q in accepting else "state")
            g.set("data-state", states[q])
        elif (cls == "node" and name == "__start") or (cls == "edge"
                                                       and name.startswith("__start-")):
            g.set("class", "start")
    for parent in root.iter():
        for t in parent.findall(title_tag):
            parent.remove(t)
    ET.register_namespace("", SVG_NS)
    ET.register_namespace("xlink", XLINK_NS)
    return ET.tostring(root, encoding="unicode")


# -- the built-in layout ---------------------------------------------------------------------
def _layers(dfa: DFA) -> dict[int, tuple[int, int]]:
    depth = {dfa.initial: 0}
    queue = deque([dfa.initial])
    while queue:
        q = queue.popleft()
        for a in range(dfa.n_symbols):
            r = dfa.step(q, a)
            if r not in depth:
                depth[r] = depth[q] + 1
                queue.append(r)
    for q in range(dfa.n_states):  # unreachable states last
        depth.setdefault(q, max(depth.values()) + 1)
    rows: dict[int, int] = {}
    pos = {}
    for q in sorted(depth, key=lambda x: (depth[x], x)):
        d = depth[q]
        pos[q] = (d, rows.get(d, 0))
        rows[d] = rows.get(d, 0) + 1
    return pos


def _label(x: float, y: float, text: str) -> str:
    # a white halo under the letters keeps a label legible where it crosses an edge
    return (
        f'<text x="{x:.1f}" y="{y:.1f}" text-anchor="middle" stroke="white" '
        f'stroke-width="4" paint-order="stroke" stroke-linejoin="round">{text}</text>'
    )


def builtin_svg(dfa: DFA, symbol_names: list[str] | None = None, id_prefix: str | None = None) -> str:
    """The dependency-free drawing: states in breadth-first columns, accepting states as
    double circles, parallel edges merged into one label, self-loops as arcs above."""
    names = symbol_names or [f"R{a}" for a in range(dfa.n_symbols)]
    mid = f"{id_prefix or 'dfa-' + hashlib.sha1(dfa.dumps().encode()).hexdigest()[:8]}-arrow"
    pos = _layers(dfa)
    height_rows = max(r for _, r in pos.values()) + 1
    width = (max(d for d, _ in pos.values()) + 1) * DX + 90
    height = height_rows * DY + 70

    def xy(q: int) -> tuple[float, float]:
        d, r = pos[q]
        return 75 + d * DX, 62 + r * DY

    parts = [
        f'<svg xmlns="{SVG_NS}" class="dfa" data-layout="builtin" data-font="{FONT}" '
        f'width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        f'font-family="sans-serif" font-size="{FONT}">',
        f'<defs><marker id="{mid}" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="7" '
        'markerHeight="7" orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z"/>'
        "</marker></defs>",
    ]
    x0, y0 = xy(dfa.initial)
    parts.append(
        f'<g class="start"><path d="M{x0 - R - 30},{y0} L{x0 - R},{y0}" fill="none" '
        f'stroke="black" marker-end="url(#{mid})"/></g>'
    )
    for q in range(dfa.n_states):
        for r, syms in dfa.moves(q).items():
            label = escape(",".join(names[a] for a in syms))
            x1, y1 = xy(q)
            if r == q:
                parts.append(
                    f'<g class="edge"><path d="M{x1 - 10},{y1 - R + 2} '
                    f"C{x1 - 26},{y1 - R - 36} {x1 + 26},{y1 - R - 36} {x1 + 10},"
                    f'{y1 - R + 2}" fill="none" stroke="black" '
                    f'marker-end="url(#{mid})"/>{_label(x1, y1 - R - 32, label)}</g>'
                )
                continue
            x2, y2 = xy(r)
            ang = math.atan2(y2 - y1, x2 - x1)
            # bend edges so opposite directions don't overlap
            bend = 20 if (r > q) else -20
            sx, sy = x1 + R * math.cos(ang), y1 + R * math.sin(ang)
            ex, ey = x2 - R * math.cos(ang), y2 - R * math.sin(ang)
            mx, my = (sx + ex) / 2 - bend * math.sin(ang), (sy + ey) / 2 + bend * math.cos(ang)
            parts.append(
                f'<g class="edge"><path d="M{sx:.1f},{sy:.1f} Q{mx:.1f},{my:.1f} '
                f'{ex:.1f},{ey:.1f}" fill="none" stroke="black" '
                f'marker-end="url(#{mid})"/>{_label(mx, my - 4, label)}</g>'
            )
    for q in range(dfa.n_states):
        x, y = xy(q)
        acc = q in dfa.accepting
        cls = "state accepting" if acc else "state"
        parts.append(
            f'<g class="{cls}" data-state="{escape(dfa.name(q))}">'
            f'<circle cx="{x}" cy="{y}" r="{R}" fill="white" stroke="black"/>'
        )
        if acc:
            parts.append(f'<circle cx="{x}" cy="{y}" r="{R - 4}" fill="none" stroke="black"/>')
        parts.append(f'<text x="{x}" y="{y + 5}" text-anchor="middle">{escape(dfa.name(q))}</text></g>')
    parts.append("</svg>")
    return "\n".join(parts)
