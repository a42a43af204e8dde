"""A dependency-free SVG drawing of a DFA: states in breadth-first columns, accepting
states as double circles, parallel edges merged into one label, self-loops as arcs."""

from __future__ import annotations

import hashlib
import math
from collections import deque
from html import escape

from .dfa import DFA

R = 22  # state radius
DX, DY = 140, 90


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


def dfa_svg(dfa: DFA, symbol_names: list[str] | None = None, id_prefix: str | None = None) -> str:
    """``id_prefix`` keeps element ids unique when several drawings share a page."""
    names = symbol_names or [f"R{a}" for a in range(dfa.n_symbols)]
    mid = f"{id_prefix or 'dfa-' + hashlib.sha1(dfa.dumps().encode()).hexdigest()[:8]}-arrow"
    pos = _layers(dfa)
    height_rows = max(r for _, r in pos.values()) + 1
    width = (max(d for d, _ in pos.values()) + 1) * DX + 80
    height = height_rows * DY + 60

    def xy(q: int) -> tuple[float, float]:
        d, r = pos[q]
        return 70 + d * DX, 50 + r * DY

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" class="dfa" width="{width}" '
             f'height="{height}" viewBox="0 0 {width} {height}" font-family="sans-serif" '
             f'font-size="12">',
             f'<defs><marker id="{mid}" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="7" '
             'markerHeight="7" orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z"/>'
             '</marker></defs>']
    x0, y0 = xy(dfa.initial)
    parts.append(f'<line x1="{x0 - R - 28}" y1="{y0}" x2="{x0 - R}" y2="{y0}" stroke="black" '
                 f'marker-end="url(#{mid})"/>')
    for q in range(dfa.n_states):
        groups: dict[int, list[int]] = {}
        for a in range(dfa.n_symbols):
            groups.setdefault(dfa.step(q, a), []).append(a)
        for r, syms in groups.items():
            label = escape(",".join(names[a] for a in syms))
            x1, y1 = xy(q)
            if r == q:
                parts.append(f'<path class="edge" d="M{x1 - 10},{y1 - R + 2} C{x1 - 25},{y1 - R - 35} '
                             f'{x1 + 25},{y1 - R - 35} {x1 + 10},{y1 - R + 2}" fill="none" '
                             f'stroke="black" marker-end="url(#{mid})"/>')
                parts.append(f'<text x="{x1}" y="{y1 - R - 30}" text-anchor="middle">{label}</text>')
                continue
            x2, y2 = xy(r)
            ang = math.atan2(y2 - y1, x2 - x1)
            # bend edges so opposite directions don't overlap
            bend = 18 if (r > q) else -18
            sx, sy = x1 + R * math.cos(ang), y1 + R * math.sin(ang)
            ex, ey = x2 - R * math.cos(ang), y2 - R * math.sin(ang)
            mx, my = (sx + ex) / 2 - bend * math.sin(ang), (sy + ey) / 2 + bend * math.cos(ang)
            parts.append(f'<path class="edge" d="M{sx:.1f},{sy:.1f} Q{mx:.1f},{my:.1f} '
                         f'{ex:.1f},{ey:.1f}" fill="none" stroke="black" '
                         f'marker-end="url(#{mid})"/>')
            parts.append(f'<text x="{mx:.1f}" y="{my - 4:.1f}" text-anchor="middle">{label}</text>')
    for q in range(dfa.n_states):
        x, y = xy(q)
        acc = q in dfa.accepting
        cls = "state accepting" if acc else "state"
        parts.append(f'<g class="{cls}" data-state="{escape(dfa.name(q))}">'
                     f'<circle cx="{x}" cy="{y}" r="{R}" fill="white" stroke="black"/>')
        if acc:
            parts.append(f'<circle cx="{x}" cy="{y}" r="{R - 4}" fill="none" stroke="black"/>')
        parts.append(f'<text x="{x}" y="{y + 4}" text-anchor="middle">{escape(dfa.name(q))}</text></g>')
    parts.append("</svg>")
    return "\n".join(parts)
