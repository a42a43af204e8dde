"""Figures for the reproduction: training curves, test success, learned DFAs (matplotlib, Agg)."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Circle, FancyArrowPatch

from server.learning.dfa import DFA

METHOD_STYLE = {
    "atig-dirl": ("ATIG-DIRL", "tab:blue"),
    "irl-ib": ("IRL-IB", "tab:orange"),
    "memoryless": ("Memoryless IRL", "tab:gray"),
}
DPI = 100


def slug(name: str) -> str:
    """A file-name-safe form of a task name (a task file becomes its stem)."""
    stem = Path(name).stem if ("/" in name or name.endswith(".json")) else name
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", stem).strip("-") or "task"


def _held(curve: Sequence[Sequence[float]], steps: Sequence[int]) -> list[float]:
    """The curve at ``steps``, a stopped run holding its last value."""
    out, i = [], 0
    for s in steps:
        while i + 1 < len(curve) and curve[i + 1][0] <= s:
            i += 1
        out.append(float(curve[i][1]))
    return out


def training_curves(results: Mapping[str, Any], tasks: Sequence[str], out_dir: Path
                    ) -> dict[str, Path]:
    """Per task: training success ratio against gradient steps, three methods."""
    paths: dict[str, Path] = {}
    for t in tasks:
        fig, ax = plt.subplots(figsize=(5.6, 3.6), dpi=DPI)
        for m, (label, colour) in METHOD_STYLE.items():
            runs = results[t][m]["per_training_map"]
            curves = [r["curve"] for r in runs if r["curve"]]
            if not curves:
                continue
            for c in curves:
                ax.plot([p[0] for p in c], [p[1] for p in c], color=colour, lw=0.8, alpha=0.35)
            steps = sorted({int(p[0]) for c in curves for p in c})
            held = [_held(c, steps) for c in curves]
            mean = [sum(v) / len(v) for v in zip(*held, strict=True)]
            ax.plot(steps, mean, color=colour, lw=2.2,
                    label=f"{label} (n={len(curves)})", marker="o", ms=3)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("success ratio (training map)")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(f"Training performance, {t}")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        path = out_dir / f"results-training-{slug(t)}.png"
        fig.savefig(path)
        plt.close(fig)
        paths[t] = path
    return paths


def test_bars(results: Mapping[str, Any], tasks: Sequence[str],
              paper: Mapping[str, Mapping[str, tuple[float, float]]], out_dir: Path) -> Path:
    """Mean test success ratio (with std) per task and method, ours next to the paper's."""
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=DPI)
    n = len(METHOD_STYLE)
    width = 0.8 / (2 * n)
    for i, t in enumerate(tasks):
        for j, (m, (label, colour)) in enumerate(METHOD_STYLE.items()):
            e = results[t][m]
            x = i + (2 * j - n + 0.5) * width
            ax.bar(x, e["test_mean"], width, yerr=e["test_std"], color=colour, capsize=2,
                   label=f"{label} (ours)" if i == 0 else None)
            ref = paper.get(t, {}).get(m)
            if ref is not None:
                ax.bar(x + width, ref[0], width, yerr=ref[1], color="white", edgecolor=colour,
                       hatch="//", capsize=2, label=f"{label} (paper)" if i == 0 else None)
    ax.set_xticks(range(len(tasks)), list(tasks))
    ax.set_ylabel("success ratio (unseen test maps)")
    ax.set_ylim(0, 1.1)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    ax.set_title("Test performance: ours (filled) vs the paper (hatched)")
    fig.tight_layout()
    path = out_dir / "results-test.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def draw_dfa(dfa: DFA, path: Path, title: str | None = None,
             use_graphviz: bool = True) -> tuple[Path, str]:
    """Render ``dfa`` to PNG with Graphviz ``dot`` if present, else with matplotlib.

    Returns the path and the renderer used ("graphviz" or "matplotlib").
    """
    dot = shutil.which("dot") if use_graphviz else None
    if dot is not None:
        try:
            subprocess.run([dot, "-Tpng", f"-Gdpi={DPI}", "-o", str(path)],
                           input=dfa.to_dot(title=title).encode(), check=True,
                           capture_output=True, timeout=60)
            if path.exists() and path.stat().st_size > 0:
                return path, "graphviz"
        except (OSError, subprocess.SubprocessError):
            pass
    _draw_dfa_matplotlib(dfa, path, title)
    return path, "matplotlib"


def _edge_labels(dfa: DFA) -> dict[tuple[int, int], str]:
    groups: dict[tuple[int, int], list[int]] = {}
    for q in range(dfa.n_states):
        for a in range(dfa.n_symbols):
            groups.setdefault((q, int(dfa.transitions[q, a])), []).append(a)
    return {k: ",".join(f"R{a}" for a in v) for k, v in groups.items()}


def _draw_dfa_matplotlib(dfa: DFA, path: Path, title: str | None) -> None:
    """States on a circle, labelled arrows, self-loops as small arcs, accepting doubled."""
    n = dfa.n_states
    radius = 1.0 if n > 1 else 0.0
    r_node = 0.16 if n <= 8 else max(0.08, 1.1 / n)
    pos = {}
    for q in range(n):
        # the initial state on the left, the others clockwise from it
        k = (q - dfa.initial) % n
        ang = math.pi - 2 * math.pi * k / n
        pos[q] = (radius * math.cos(ang), radius * math.sin(ang))
    fig, ax = plt.subplots(figsize=(5.5, 5.0), dpi=DPI)
    ax.set_aspect("equal")
    ax.axis("off")
    for q, (x, y) in pos.items():
        ax.add_patch(Circle((x, y), r_node, fill=True, fc="white", ec="black", lw=1.2, zorder=3))
        if q in dfa.accepting:
            ax.add_patch(Circle((x, y), r_node * 0.8, fill=False, ec="black", lw=1.0, zorder=4))
        ax.text(x, y, dfa.name(q), ha="center", va="center", fontsize=9, zorder=5)
    x0, y0 = pos[dfa.initial]
    ax.annotate("", xy=(x0 - r_node, y0), xytext=(x0 - r_node - 0.35, y0),
                arrowprops={"arrowstyle": "->", "lw": 1.2})
    lim = radius + 0.75
    pts_per_unit = 5.0 * 72 * 0.85 / (2 * lim)  # the axes span about 85% of the figure
    shrink = r_node * pts_per_unit
    labels = _edge_labels(dfa)
    for (q, r), lab in labels.items():
        (x1, y1), (x2, y2) = pos[q], pos[r]
        if q == r:
            # a loop outside the ring
            nx, ny = (x1, y1) if (x1, y1) != (0.0, 0.0) else (0.0, 1.0)
            norm = math.hypot(nx, ny) or 1.0
            ux, uy = nx / norm, ny / norm
            cx, cy = x1 + ux * r_node * 1.6, y1 + uy * r_node * 1.6
            ax.add_patch(Circle((cx, cy), r_node * 0.7, fill=False, ec="dimgray", lw=0.9,
                                zorder=2))
            ax.text(cx + ux * r_node * 1.2, cy + uy * r_node * 1.2, lab, fontsize=7,
                    ha="center", va="center", color="darkblue")
            continue
        both = (r, q) in labels
        rad = 0.25 if both else 0.08
        arrow = FancyArrowPatch((x1, y1), (x2, y2), connectionstyle=f"arc3,rad={rad}",
                                arrowstyle="-|>", mutation_scale=10, lw=0.9, color="dimgray",
                                shrinkA=shrink, shrinkB=shrink, zorder=1)
        ax.add_patch(arrow)
        # label near the arc's midpoint, offset to the side the arc bends to
        mx, my = (x1 + x2) / 2, (y1 + y2) / 2
        dx, dy = x2 - x1, y2 - y1
        ox, oy = dy * rad * 0.5, -dx * rad * 0.5
        ax.text(mx + ox, my + oy, lab, fontsize=7, ha="center", va="center", color="darkblue",
                bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 0.5})
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
