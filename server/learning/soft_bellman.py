"""Soft value iteration and the signed occupancy on a product MDP's live states: the kernels
of the service's IRL solver (:class:`~.irl.IRLObjective`; what a solver provides is
:class:`~.irl.SoftBellmanSolver`).

How the kernels are laid out (this is what makes a step cheap):

* They work on the *live* product states only. Terminal states are whole memory states
  (accepting DFA states), so the live ones are the blocks ``m * S .. m * S + S - 1`` of the
  non-terminal memory states: V is 0 at a terminal state, no flow ever sits there, the
  reward there never matters and the network does not evaluate it. A successor that is
  terminal points at one extra slot that holds 0.
* Tensors are action-major, ``(A, L)``: a logsumexp or softmax over the 4 actions is then a
  few vectorised passes over L instead of a reduction over rows of 4.
* Soft VI iterates V (L numbers), not Q, in red-black Gauss-Seidel sweeps (the cells of
  one checkerboard colour, then the other: a move always lands on the other colour, so a
  sweep does the work of two Jacobi iterations) with Anderson acceleration, from a warm
  start the caller gives.
* The occupancy is summed over state masses, mu = gamma push(s0) + gamma P_pi^T mu, one
  sparse (CSR) matrix-vector product a term, and rho = s0 + pi mu; it stops when the mass
  still moving is ``occ_tol`` of the initial signed mass. The entries of rho that together
  hold at most ``occ_tol`` of its L1 mass are dropped before the backward pass
  (:func:`drop_small`), which then recomputes the network only where rho is not zero (see
  :mod:`.reward_net`).
* Two CPU effects cost more than the arithmetic and are avoided: exp of an exponent below
  about -87 (a subnormal result) is ~100x slower, so exponents are clamped at -80 (no
  result changes: such a term is below float64's resolution next to the largest), and
  the decaying occupancy fills with subnormal numbers, so a gradient step flushes them to
  zero (:func:`no_subnormals`).

The tolerances are what they say they are (sup norm of successive V for soft VI; relative
L1 mass for the occupancy), except that the VI tolerance is never taken below what the
dtype can resolve at the values' scale, so a float32 solve with large rewards still stops.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np
import torch

from .product import ProductMDP

# The occupancy push is a CSR matrix-vector product. torch warns once a process that CSR
# tensors are a beta feature; that once is spent here, silenced, instead of in a user's log.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    torch.sparse_csr_tensor(torch.zeros(2, dtype=torch.int64), torch.zeros(0, dtype=torch.int64),
                            torch.zeros(0), (1, 1), check_invariants=False)


@contextmanager
def no_subnormals() -> Iterator[None]:
    """Flush subnormal floats to zero on this thread while the block runs.

    The signed occupancy decays geometrically and is multiplied by small probabilities, so
    its last iterations are full of subnormal numbers, which the CPU handles many times
    slower than normal ones; flushed, they are zero, which changes no result above 1e-38
    (float32) or 1e-308 (float64). The setting is per thread; on leaving, it is set back to
    torch's default (off).
    """
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


class Dynamics:
    """Tensors of a product MDP for soft VI and occupancy propagation."""

    def __init__(self, mdp: ProductMDP, dtype: torch.dtype = torch.float32) -> None:
        self.mdp = mdp
        self.dtype = dtype
        self.deterministic = mdp.deterministic
        self.p = torch.from_numpy(mdp.direction_probs).to(dtype)  # (A, D)
        self.n_states = mdp.n_states
        self.n_actions = int(self.p.shape[0])
        # -- the live, action-major layout
        s, n_dirs = mdp.n_cells, mdp.next_state.shape[1]
        live_memory = np.flatnonzero(~np.asarray(mdp.memory.terminal, dtype=bool))
        live_z = (live_memory[:, None] * s + np.arange(s)[None, :]).reshape(-1)
        n_live = len(live_z)
        compact = np.full(mdp.n_states, n_live, dtype=np.int64)  # terminal -> the zero slot
        compact[live_z] = np.arange(n_live)
        idx_dtype = np.int32 if (n_live + 1) * n_dirs < 2**31 else np.int64
        self.n_cells = s
        self.n_live = n_live
        self.live_memory = torch.from_numpy(live_memory.astype(np.int64))
        self.live_states = torch.from_numpy(live_z.astype(np.int64))  # (L,)
        #: live index of every product state, -1 at terminal states
        self.live_index = torch.from_numpy(np.where(compact < n_live, compact, -1))
        flat_next = np.ascontiguousarray(compact[mdp.next_state[live_z]].T).reshape(-1)
        #: successor (live index, n_live for a terminal one) per direction: (D * L,), d-major
        self.next_live = torch.from_numpy(flat_next.astype(idx_dtype))
        self.p_t = self.p.T.contiguous()  # (D, A)
        # -- the push as a CSR matrix (L x L), row z' holding an entry for every (direction,
        # source) whose successor is z': its values are per-step weights, its shape is fixed
        entries = np.flatnonzero(flat_next < n_live)
        sources = entries % max(n_live, 1)
        order = np.lexsort((sources, flat_next[entries]))
        csr_idx = np.int32 if len(entries) < 2**31 else np.int64
        crow = np.zeros(n_live + 1, dtype=np.int64)
        np.cumsum(np.bincount(flat_next[entries], minlength=n_live), out=crow[1:])
        self._push_entries = torch.from_numpy(entries[order].astype(np.int64))
        self._push_cols = torch.from_numpy(sources[order].astype(csr_idx))
        self._push_crow = torch.from_numpy(crow.astype(csr_idx))
        # -- soft VI sweeps the live states in two halves, Gauss-Seidel: the cells of one
        # colour of the checkerboard, then the other. A move lands on the other colour (or
        # stays put), so the second half already sees every new value of the first, and a
        # sweep contracts the error about as much as two Jacobi iterations.
        width = mdp.world.width
        cell = live_z % s
        colour = (cell // width + cell % width) % 2
        sweep = np.argsort(colour, kind="stable")
        position = np.full(n_live + 1, n_live, dtype=np.int64)
        position[sweep] = np.arange(n_live)
        succ = position[compact[mdp.next_state[live_z[sweep]]]]  # (L, D) in sweep positions
        self.sweep_order = torch.from_numpy(sweep.astype(np.int64))  # live index per position
        self.sweep_split = int((colour == 0).sum())
        self.sweep_next = tuple(
            torch.from_numpy(np.ascontiguousarray(part.T).reshape(-1).astype(idx_dtype))
            for part in (succ[: self.sweep_split], succ[self.sweep_split:]))

    def expected_next_live(self, v_ext: torch.Tensor) -> torch.Tensor:
        """E[V(z') | z, a] on live states, (A, L); ``v_ext`` is (L + 1,) with a trailing 0."""
        vn = torch.index_select(v_ext, 0, self.next_live).view(-1, self.n_live)  # (D, L)
        if self.deterministic:
            return vn
        return self.p.to(v_ext.dtype) @ vn

    def push_live(self, flow: torch.Tensor) -> torch.Tensor:
        """Live state mass after one step from a live (A, L) flow: (L,)."""
        by_dir = flow if self.deterministic else self.p_t.to(flow.dtype) @ flow  # (D, L)
        mass = torch.zeros(self.n_live + 1, dtype=flow.dtype)
        mass.index_add_(0, self.next_live, by_dir.reshape(-1))
        return mass[: self.n_live]

    def push_matrix(self, flow: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
        """The push of a live (A, L) per-unit-mass flow as a sparse (L, L) matrix M, so that
        ``M @ mu`` is :meth:`push_live` of ``flow * mu`` (times ``scale``)."""
        by_dir = flow if self.deterministic else self.p_t.to(flow.dtype) @ flow  # (D, L)
        values = torch.index_select(by_dir.reshape(-1), 0, self._push_entries)
        if scale != 1.0:
            values.mul_(scale)
        return torch.sparse_csr_tensor(self._push_crow, self._push_cols, values,
                                       (self.n_live, self.n_live), check_invariants=False)

    def to_live(self, x: torch.Tensor) -> torch.Tensor:
        """A (Z, A) table as live (A, L)."""
        return x[self.live_states].T.contiguous()

    def from_live(self, x: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """A live (A, L) table as (Z, A), ``fill`` at terminal states."""
        out = torch.full((self.n_states, x.shape[0]), fill, dtype=x.dtype)
        m, s = len(self.live_memory), self.n_cells
        if m == 0:  # every state terminal: the task is complete before anything happens
            return out
        out.view(-1, s, x.shape[0])[self.live_memory] = x.view(-1, m, s).permute(1, 2, 0)
        return out


#: exponents are clamped from below here before exp: exp of a float below about -87 (float32)
#: is a subnormal number, which CPUs compute a hundred times slower than a normal one, and
#: a policy that has learned anything has many actions that far below the best. Clamped,
#: such a term is e^-80 ~ 2e-35 of the largest one instead of less: below float64's
#: resolution, so no sum, logsumexp or probability changes.
EXP_FLOOR = -80.0


def exp_shifted(t: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """exp(t - shift) in place with the exponent clamped at :data:`EXP_FLOOR`; returns ``t``."""
    return t.sub_(shift).clamp_min_(EXP_FLOOR).exp_()


def logsumexp0(t: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """logsumexp over dim 0 of an (A, L) tensor, consuming ``t``."""
    m = t.amax(0)
    exp_shifted(t, m)
    s = t.sum(0)
    out = torch.log(s, out=out)
    return out.add_(m)


#: Anderson acceleration depth of soft VI (0: plain sweeps). With Gauss-Seidel sweeps two
#: suffice: deeper histories cut few sweeps and cost more per sweep than they save.
ANDERSON_DEPTH = 2
#: below this residual a sweep shifts each backup by the previous values instead of by the
#: maximum over actions (one pass less); a shifted sweep whose residual comes out at or above
#: SHIFT_CHECK is redone with the maximum (see :meth:`_Half.backup`)
SHIFT_BELOW, SHIFT_CHECK = 20.0, 30.0


def _sup_norm(x: torch.Tensor) -> float:
    """max |x| in one pass (torch's inf-norm takes several times longer); inf if x holds a nan."""
    lo, hi = torch.aminmax(x)
    out = max(-float(lo), float(hi))
    return out if out == out else float("inf")


class _Half:
    """One half of a Gauss-Seidel sweep: its rewards, successors and scratch space."""

    def __init__(self, dyn: Dynamics, r: torch.Tensor, succ: torch.Tensor, part: slice,
                 x: torch.Tensor) -> None:
        self.r, self.succ, self.part = r, succ, part
        self.x = x[part]  # this half's values in the sweep's point (a view)
        self.p = None if dyn.deterministic else dyn.p.to(r.dtype)
        self.vn = torch.empty((succ.numel() // max(r.shape[1], 1), r.shape[1]), dtype=r.dtype)
        self.vn_flat = self.vn.view(-1)
        self.t = torch.empty_like(r)

    def backup(self, x: torch.Tensor, gamma: float, out: torch.Tensor, shifted: bool) -> None:
        """out = logsumexp_a(r + gamma E[x(z')]) for this half's states.

        ``shifted`` takes the exponents relative to this half's previous values instead of to
        the maximum over actions. That is exact while the result is within SHIFT_CHECK of the
        previous value (no exponent overflows, the largest is far above the clamp); past it
        the residual shows it (inf, or at least 80 - ln A in size), and the caller redoes the
        sweep unshifted.
        """
        torch.index_select(x, 0, self.succ, out=self.vn_flat)
        if self.p is None:
            torch.add(self.r, self.vn, alpha=gamma, out=self.t)
        else:
            torch.addmm(self.r, self.p, self.vn, alpha=gamma, out=self.t)
        m = self.x if shifted else self.t.amax(0)
        exp_shifted(self.t, m)
        torch.sum(self.t, 0, out=out)
        out.log_().add_(m)


def _sweep(halves: Sequence[_Half], x: torch.Tensor, gamma: float, g: torch.Tensor,
           f: torch.Tensor, shifted: bool) -> float:
    """One Gauss-Seidel sweep from the point ``x``, group after group: its image into ``g``,
    the residual g - x into ``f``; every group but the last is left holding its image in
    ``x`` (the later ones read it). Returns the residual's sup norm."""
    for i, half in enumerate(halves):
        p = half.part
        half.backup(x, gamma, g[p], shifted)
        torch.sub(g[p], half.x, out=f[p])
        if i < len(halves) - 1:
            half.x.copy_(g[p])
    return _sup_norm(f)


def soft_vi_live(
    dyn: Dynamics, r: torch.Tensor, gamma: float, v0: torch.Tensor | None, tol: float,
    max_iter: int, depth: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Soft VI on live states: r (A, L) -> Q (A, L), V (L,), sweeps.

    Iterates V <- G(V), one red-black Gauss-Seidel sweep of the soft Bellman backup
    logsumexp_a(r + gamma E[V']) (see :class:`Dynamics`), with Anderson acceleration (the next
    point is the combination of the last ``depth`` + 1 images G(V_i) whose residuals
    G(V_i) - V_i combine to the least-squares smallest; reset whenever the residual grows),
    and stops when a residual ||G(V) - V||_inf is below ``tol``. G is a gamma-contraction in
    the sup norm with the same fixed point as the Jacobi backup T, so plain VI's bound
    ||V - V*|| <= gamma / (1 - gamma) tol holds for the V returned, with several times
    fewer sweeps. Q and V are then one Jacobi backup of it.
    """
    n = dyn.n_live
    depth = ANDERSON_DEPTH if depth is None else depth
    if n == 0:
        return r.clone(), torch.zeros(0, dtype=r.dtype), 0
    if not bool(torch.isfinite(r).all()):
        raise FloatingPointError("soft value iteration: the reward is not finite everywhere")
    order, n1 = dyn.sweep_order, dyn.sweep_split
    rs = r.index_select(1, order)  # (A, L) in sweep positions
    x = torch.zeros(n + 1, dtype=r.dtype)  # the point G is applied to, with the zero slot
    halves = (_Half(dyn, rs[:, :n1].contiguous(), dyn.sweep_next[0], slice(0, n1), x),
              _Half(dyn, rs[:, n1:].contiguous(), dyn.sweep_next[1], slice(n1, n), x))
    if v0 is None:
        logsumexp0(rs.clone(), out=x[:n])
    else:
        torch.index_select(v0.to(r.dtype), 0, order, out=x[:n])
    tol = vi_tolerance(tol, r, x[:n], gamma)
    g, it = gauss_seidel_anderson(halves, x, n, gamma, tol, max_iter, depth)
    v_ext = torch.zeros(n + 1, dtype=r.dtype)
    v_ext[order] = g
    q = torch.add(r, dyn.expected_next_live(v_ext), alpha=gamma)
    v = logsumexp0(q.clone())
    return q, v, it


def vi_tolerance(tol: float, r: torch.Tensor, x: torch.Tensor, gamma: float) -> float:
    """``tol``, but never below what the dtype resolves at the values' scale."""
    eps = torch.finfo(r.dtype).eps
    scale = max(float(r.abs().max()) / (1.0 - gamma), float(x.abs().max()))
    return max(tol, 4.0 * eps * scale)


def gauss_seidel_anderson(halves: Sequence[_Half], x: torch.Tensor, n: int, gamma: float,
                          tol: float, max_iter: int, depth: int) -> tuple[torch.Tensor, int]:
    """Soft VI by :func:`_sweep` from the point ``x[:n]`` (``x`` also holds what the sweeps
    read and do not change), Anderson-accelerated: the last image and the sweeps."""
    first = slice(0, halves[-1].part.start)  # the groups a sweep leaves holding their image
    n1, dt = first.stop, x.dtype
    # images and residuals of this sweep and the last, swapped every sweep
    g, f = torch.empty(n, dtype=dt), torch.empty(n, dtype=dt)
    g_prev, f_prev = torch.empty_like(g), torch.empty_like(f)
    saved = torch.empty(n1, dtype=dt)  # their point, while a sweep is shifted
    dg = torch.empty((depth, n), dtype=dt)  # differences of images
    df = torch.empty((depth, n), dtype=dt)  # differences of residuals
    have_prev = False
    k = 0  # history length
    head = 0
    res_prev = float("inf")
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        shifted = res_prev < SHIFT_BELOW
        if shifted:
            saved.copy_(x[first])
        res = _sweep(halves, x, gamma, g, f, shifted)
        if shifted and not res < SHIFT_CHECK:
            x[first] = saved  # back to the sweep's point, then the sweep unshifted
            res = _sweep(halves, x, gamma, g, f, False)
        if res < tol:
            break
        if depth > 0 and have_prev and res < 2.0 * res_prev:
            torch.sub(g, g_prev, out=dg[head])
            torch.sub(f, f_prev, out=df[head])
            head = (head + 1) % depth
            k = min(k + 1, depth)
        else:
            k = head = 0  # first sweep, or the residual grew: plain step, fresh history
        res_prev = res
        if k == 0:
            x[:n] = g
        else:
            dfk = df[:k]
            gram = (dfk @ dfk.T).numpy().astype(np.float64)
            rhs = (dfk @ f).numpy().astype(np.float64)
            gram[np.diag_indices(k)] += 1e-10 * gram.diagonal().max() + 1e-300
            try:
                coef = np.linalg.solve(gram, rhs)
            except np.linalg.LinAlgError:
                k = head = 0
                x[:n] = g
            else:
                torch.addmv(g, dg[:k].T, torch.from_numpy(coef).to(dt), alpha=-1.0,
                            out=x[:n])
        have_prev = depth > 0
        g, g_prev = g_prev, g
        f, f_prev = f_prev, f
    else:
        g, g_prev = g_prev, g  # the last sweep's image
    return g, it


def signed_occupancy_live(
    dyn: Dynamics, pi: torch.Tensor, demo_l: torch.Tensor, demo_a: torch.Tensor, gamma: float,
    tol: float, max_iter: int,
) -> torch.Tensor:
    """rho on live states, (A, L), from a live policy (A, L) and live demo indices.

    rho = s0 + pi * mu, where mu (L,) is the discounted signed mass arriving at each state:
    mu = gamma push(s0) + gamma P_pi^T mu, summed term by term. Iterating on state masses
    (one sparse matrix-vector product a term) instead of state-action flows moves a quarter
    of the numbers and no scatter.
    """
    s0 = torch.zeros_like(pi)
    ones = torch.ones(len(demo_l), dtype=pi.dtype)
    s0.index_put_((demo_a, demo_l), ones, accumulate=True)
    counts = torch.zeros(pi.shape[1], dtype=pi.dtype).index_add_(0, demo_l, ones)
    s0 -= counts[None, :] * pi
    stop = tol * max(float(s0.abs().sum()), 1e-300)
    term = dyn.push_live(s0).mul_(gamma)  # the mass arriving after one step
    mu = term.clone()
    if max_iter > 0 and float(term.abs().sum()) >= stop:
        step = dyn.push_matrix(pi, gamma)
        for _ in range(max_iter - 1):
            term = step @ term
            mu += term
            if float(term.abs().sum()) < stop:
                break
    return s0.addcmul_(pi, mu[None, :])


def drop_small(x: torch.Tensor, rel: float) -> torch.Tensor:
    """``x`` with its smallest entries zeroed, at most ``rel`` of its L1 mass in all.

    Entries are grouped by binary exponent (one pass, no sort); whole groups are dropped from
    the smallest up while their total stays within the budget.
    """
    if rel <= 0.0 or x.numel() == 0:
        return x
    a = x.abs().reshape(-1)
    total = float(a.sum())
    if total == 0.0:
        return x
    _, e = torch.frexp(a)
    lo = int(e.min())
    mass = torch.bincount(e - lo, weights=a.to(torch.float64))
    cum = torch.cumsum(mass, 0)
    k = int((cum <= rel * total).sum())  # groups 0..k-1 fit in the budget
    if k == 0:
        return x
    return torch.where((e >= lo + k).view(x.shape), x, torch.zeros((), dtype=x.dtype))


