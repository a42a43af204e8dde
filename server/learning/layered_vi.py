"""Soft VI layer by layer: the kernels of the ``"layered-vi"`` solver (:class:`~.irl.LayeredSoftVI`).

The live memory states fall into strongly connected classes of the memory automaton (as the
moves on this map drive it), and a move only ever stays in its class or goes on to a class
downstream. So V on a class depends only on that class and those downstream of it: solved
downstream first (a *layer* is every class at the same distance from the sinks), each layer
is a soft VI of its own whose successors outside it are already solved and held fixed.

That is the same fixed point, to the same tolerance on the same residual: once a layer's
residual is below ``tol`` nothing it reads changes again, so the whole table's residual is
the largest of the layers' last ones. What changes is the work. Soft VI over the whole
product sweeps every state as often as its slowest part needs, and the slowest part is
typically a sink with no terminal state (a task's failure state: the agent lingers there
for ever, and VI contracts there by about gamma a sweep, hundreds of sweeps at gamma
0.995), while the layers that lead to a terminal state settle in a few dozen. Layer by
layer, each is swept only as often as it needs, with its own Anderson history.

Within a layer the sweep is Gauss-Seidel over colour groups of cells, the first of a few
lattice colourings in which no move joins two cells of one colour (the checkerboard while the
moves are the four axis moves); a move that does join two is only a Jacobi step between
them, so any colouring gives the same fixed point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .soft_bellman import (
    ANDERSON_DEPTH,
    Dynamics,
    _Half,
    gauss_seidel_anderson,
    logsumexp0,
    vi_tolerance,
)


@dataclass(frozen=True)
class Layer:
    """One layer's sweep: its live states in sweep order, its colour groups (slices of that
    order), each group's successors as positions (d-major, ``(D * n_g,)``) in the layer's point
    ``[layer | boundary | 0]``, and the boundary: the live states outside it that it reads."""

    order: torch.Tensor
    parts: tuple[slice, ...]
    succ: tuple[torch.Tensor, ...]
    boundary: torch.Tensor


def cell_colours(world) -> np.ndarray:
    """A colour per cell, no move joining two cells of one colour where a lattice colouring
    of 2 or 4 colours allows it (else the 4-colouring, which is still correct)."""
    s = world.n_cells
    row, col = np.divmod(np.arange(s), world.width)
    nxt = world.next_cell  # (S, D)
    moved = nxt != np.arange(s)[:, None]
    for colour in ((row + col) % 2, 2 * (row % 2) + col % 2):
        if not (colour[nxt] == colour[:, None])[moved].any():
            break
    return colour


def memory_layers(dyn: Dynamics) -> list[np.ndarray]:
    """The live memory states (positions in ``dyn.live_memory``) by layer, downstream first:
    a state's layer is the longest chain of classes strictly downstream of its class."""
    k, s = len(dyn.live_memory), dyn.n_cells
    nxt = dyn.next_live.view(-1, dyn.n_live).numpy().astype(np.int64)  # (D, L)
    src = np.broadcast_to(np.arange(dyn.n_live) // s, nxt.shape)
    live = nxt < dyn.n_live
    reach = np.eye(k, dtype=np.int64)
    reach[src[live], nxt[live] // s] = 1
    for _ in range(max(1, math.ceil(math.log2(max(k, 2))))):  # transitive closure
        reach = np.minimum(reach @ reach, 1)
    below = (reach > 0) & (reach.T == 0)  # below[i, j]: j strictly downstream of i
    depth = np.zeros(k, dtype=np.int64)
    for _ in range(k):
        depth = np.where(below.any(1), np.max(np.where(below, depth[None, :] + 1, 0), 1), 0)
    return [np.flatnonzero(depth == d) for d in np.unique(depth)]


def build_layers(dyn: Dynamics) -> list[Layer]:
    """The sweeps of :func:`layered_soft_vi` for ``dyn``, downstream first."""
    s, n_live = dyn.n_cells, dyn.n_live
    colour = cell_colours(dyn.mdp.world)
    nxt_all = dyn.next_live.view(-1, n_live).numpy().astype(np.int64)  # (D, L)
    layers = []
    for ks in memory_layers(dyn):
        states = (ks[:, None] * s + np.arange(s)[None, :]).reshape(-1)
        by_colour = np.argsort(colour[states % s], kind="stable")
        order, n = states[by_colour], len(states)
        nxt = nxt_all[:, order]
        pos = np.full(n_live + 1, -1, dtype=np.int64)
        pos[order] = np.arange(n)
        boundary = np.unique(nxt[(pos[nxt] < 0) & (nxt < n_live)])
        pos[boundary] = n + np.arange(len(boundary))
        pos[n_live] = n + len(boundary)
        succ = pos[nxt]
        idx = np.int32 if succ.size < 2**31 else np.int64
        ends = np.cumsum(np.bincount(colour[order % s]))
        parts = [slice(int(a), int(b)) for a, b in zip([0, *ends[:-1]], ends, strict=True) if b > a]
        layers.append(Layer(torch.from_numpy(order), tuple(parts), tuple(
            torch.from_numpy(np.ascontiguousarray(succ[:, p]).reshape(-1).astype(idx))
            for p in parts), torch.from_numpy(boundary)))
    return layers


def layered_soft_vi(
    dyn: Dynamics, layers: list[Layer], r: torch.Tensor, gamma: float,
    v0: torch.Tensor | None, tol: float, max_iter: int, depth: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Soft VI on live states layer by layer: r (A, L) -> Q (A, L), V (L,), and the sweeps in
    whole-table equivalents (a layer's sweeps weighted by its share of the states).

    Each layer iterates as :func:`~.soft_bellman.soft_vi_live` does (Gauss-Seidel, Anderson,
    stop when its residual is below ``tol``, at most ``max_iter`` sweeps), from ``v0`` (or
    logsumexp_a r); Q and V are then one Jacobi backup of the layers' last images.
    """
    n = dyn.n_live
    depth = ANDERSON_DEPTH if depth is None else depth
    if n == 0:
        return r.clone(), torch.zeros(0, dtype=r.dtype), 0
    if not bool(torch.isfinite(r).all()):
        raise FloatingPointError("soft value iteration: the reward is not finite everywhere")
    v_ext = torch.zeros(n + 1, dtype=r.dtype)
    if v0 is None:
        logsumexp0(r.clone(), out=v_ext[:n])
    else:
        v_ext[:n] = v0
    work = 0
    for layer in layers:
        m, nb = len(layer.order), len(layer.boundary)
        rs = r.index_select(1, layer.order)
        x = torch.zeros(m + nb + 1, dtype=r.dtype)
        torch.index_select(v_ext, 0, layer.order, out=x[:m])
        torch.index_select(v_ext, 0, layer.boundary, out=x[m : m + nb])
        halves = [_Half(dyn, rs[:, p].contiguous(), succ, p, x)
                  for p, succ in zip(layer.parts, layer.succ, strict=True)]
        g, it = gauss_seidel_anderson(halves, x, m, gamma, vi_tolerance(tol, rs, x[:m], gamma),
                                      max_iter, depth)
        v_ext[layer.order] = g
        work += it * m
    q = torch.add(r, dyn.expected_next_live(v_ext), alpha=gamma)
    return q, logsumexp0(q.clone()), math.ceil(work / n)
