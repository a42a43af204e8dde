"""The paper's CNN reward network R(s, m, a) and its once-per-cell evaluation.

Input: the 7x7 neighbourhood of the agent, one-hot over the world's objects (6 in the
paper's world; cells off the map are all zeros) -> conv 6 kernels 2x2 -> ReLU -> conv 8
kernels 2x2 -> ReLU -> flatten (200) -> concatenate the memory features (the DFA one-hot
padded to 10; nothing for the memoryless baseline; a visited bit per region type for
IRL-IB) and the action one-hot (the world's 4 or 8 moves) -> FC 214 -> ReLU -> FC 50 ->
ReLU -> 1.

:meth:`RewardNet.table` evaluates the whole product at once without repeating work: the
convolutions run once per cell, and the first fully connected layer is split into its
cell, memory and action blocks, so its cell part is one (S x 200) @ (200 x 214) product and
the memory and action parts are a (A x M x 214) bias. Only the 214 -> 50 -> 1 tail runs per
(action, memory, cell), in a custom autograd function (:class:`_Tail`) that keeps none of
the (A*M*S x 214) hidden activations: the forward pass streams them chunk by chunk through
the cache, and the backward pass recomputes them chunk by chunk, only for the rows whose
incoming gradient is non-zero (the IRL gradient is the signed occupancy measure, which is
concentrated on a few per cent of the product once the policy is decent).

On a CPU with bfloat16 matrix units (AVX-512 BF16 / AMX) the forward pass of a float32
network may run its 214 -> 50 product in bfloat16 (``fast_matmul``); the inputs are rounded
to 8 mantissa bits and the products accumulated in float32, a relative error of about 1e-3
on R. The backward pass and every float64 network stay in the parameters' dtype.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .world import PAPER, GridMap

PATCH = 7
CONV_OUT = 8 * (PATCH - 2) * (PATCH - 2)  # 200
HIDDEN1, HIDDEN2 = 214, 50
#: rows (action, memory, cell) per chunk of the tail: chunk x 214 floats stay cache-sized
TAIL_CHUNK = 1 << 13


def _bf16_matmul_available() -> bool:
    cpu = getattr(torch, "cpu", None)
    try:
        return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())
    except AttributeError:  # pragma: no cover - older torch
        return False


BF16_AVAILABLE = _bf16_matmul_available()


def neighbourhoods(world: GridMap, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """One-hot 7x7 patches around every cell: (S, objects, 7, 7), zeros off the map."""
    r = PATCH // 2
    h, w = world.shape
    n_objects = world.world.n_objects
    padded = np.full((h + 2 * r, w + 2 * r), -1, dtype=np.int64)
    padded[r : r + h, r : r + w] = world.grid
    onehot = np.zeros((n_objects, h + 2 * r, w + 2 * r), dtype=np.float32)
    for o in range(n_objects):
        onehot[o] = padded == o
    windows = np.lib.stride_tricks.sliding_window_view(onehot, (PATCH, PATCH), axis=(1, 2))
    # windows: (objects, h, w, 7, 7) -> (h*w, objects, 7, 7)
    patches = np.ascontiguousarray(windows.transpose(1, 2, 0, 3, 4)).reshape(
        h * w, n_objects, PATCH, PATCH)
    return torch.from_numpy(patches).to(dtype)


def map_from_patches(patches: torch.Tensor) -> torch.Tensor | None:
    """The zero-padded one-hot map (objects, H + 6, W + 6) whose :func:`neighbourhoods` are
    ``patches`` (row-major cells), or None when they are not the windows of one map."""
    if patches.ndim != 4 or tuple(patches.shape[2:]) != (PATCH, PATCH):
        return None
    n_objects = patches.shape[1]
    s, r = patches.shape[0], PATCH // 2
    if s == 0:
        return None
    above = torch.nonzero(patches[:, :, r - 1, r].sum(1) > 0)
    w = int(above[0]) if len(above) else s
    if w == 0 or s % w:
        return None
    h = s // w
    padded = torch.zeros((n_objects, h + 2 * r, w + 2 * r), dtype=patches.dtype)
    padded[:, r : r + h, r : r + w] = patches[:, :, r, r].T.reshape(n_objects, h, w)
    rebuilt = padded.unfold(1, PATCH, 1).unfold(2, PATCH, 1).permute(1, 2, 0, 3, 4)
    if not torch.equal(rebuilt.reshape(s, n_objects, PATCH, PATCH), patches):
        return None
    return padded


WINDOW = PATCH - 2  # a cell's window of the conv output: 5 x 5


def _n_cells(u: torch.Tensor, from_map: bool) -> int:
    return (u.shape[2] - WINDOW + 1) * (u.shape[3] - WINDOW + 1) if from_map else u.shape[0]


def _cell_block(u: torch.Tensor, w1c: torch.Tensor, b1: torch.Tensor, dtype: torch.dtype,
                from_map: bool) -> torch.Tensor:
    """u W1c^T + b1 for every cell, (S, H1), in ``dtype``."""
    if not from_map:
        return torch.addmm(b1.to(dtype), u.to(dtype), w1c.T.to(dtype))
    last = torch.channels_last
    weight = w1c.reshape(w1c.shape[0], u.shape[1], WINDOW, WINDOW)
    out = F.conv2d(u.to(dtype).contiguous(memory_format=last),
                   weight.to(dtype).contiguous(memory_format=last), b1.to(dtype))
    return out.permute(0, 2, 3, 1).reshape(-1, out.shape[1])  # channels last: (H, W, H1)


def _window_index(u: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Flat indices into the map's conv output ``u`` (1, C, H + 4, W + 4) of the windows of
    ``cells`` (row-major cell indices): (n, C * 25), ordered as nn.Flatten orders a patch."""
    _, c, hp, wp = u.shape
    width = wp - WINDOW + 1
    base = torch.div(cells, width, rounding_mode="floor") * wp + cells % width
    k = torch.arange(WINDOW)
    offsets = (torch.arange(c)[:, None, None] * (hp * wp) + k[None, :, None] * wp
               + k[None, None, :]).reshape(-1)
    return base[:, None] + offsets[None, :]


class _Tail(torch.autograd.Function):
    """R[a, m, s] = w3 . relu(W2 relu(u[s] W1c^T + b1 + bias[a, m]) + b2) + b3, keeping no
    activations.

    Inputs: u, the conv features of the cells: either (S, 200), one flattened row per cell,
    or, with ``from_map``, the conv output over the whole map (1, 8, H + 4, W + 4), whose 5x5
    windows are the cells' rows (then the cell block of FC 1 is itself a convolution, run
    channels-last, which is several times faster than unfolding the windows and multiplying);
    W1c (H1, 200) and b1 (the cell block of FC 1 and its bias), bias (A, M, H1) (its action
    and memory blocks), W2 (H2, H1), b2 (H2), w3 (1, H2), b3 (1). Output (A, M, S).

    Forward uses relu(c + b) = max(c, -b) + b, so each chunk is one elementwise pass
    (max(c, -b)) and one matrix product; the constant b W2^T + b2 is added per (a, m).
    Backward recomputes the activations only for the rows with a non-zero incoming
    gradient and only the cells those rows touch.
    """

    @staticmethod
    def forward(ctx, u, w1c, b1, bias, w2, b2, w3, b3, chunk: int, fast: bool,
                from_map: bool = False):
        ctx.save_for_backward(u, w1c, b1, bias, w2, b2, w3, b3)
        ctx.backward_chunk = max(1, chunk // 8)  # the backward holds more per row
        ctx.from_map = from_map
        a, m, h1 = bias.shape
        s, dt = _n_cells(u, from_map), u.dtype
        out = torch.empty((a, m, s), dtype=dt)
        if s == 0 or a * m == 0:
            return out
        lo = torch.bfloat16 if fast else dt
        cell = _cell_block(u, w1c, b1, lo, from_map)  # (S, H1)
        neg = -bias[:, :, None, :]  # (A, M, 1, H1)
        const = (torch.matmul(bias, w2.T) + b2)[:, :, None, :]  # (A, M, 1, H2)
        # contiguous: a broadcast over a transposed weight block leaves odd strides, and
        # torch.maximum over them runs several times slower
        cell = cell.contiguous()
        neg = neg.to(lo).contiguous(memory_format=torch.contiguous_format)
        const = const.contiguous()
        w2t = w2.T.contiguous().to(lo)
        step = max(1, chunk // (a * m))
        buf = torch.empty(a * m * min(step, s) * h1, dtype=lo)
        w3v = w3.reshape(-1)
        for i in range(0, s, step):
            n = min(step, s - i)
            x = buf[: a * m * n * h1].view(a, m, n, h1)
            torch.maximum(neg, cell[None, None, i : i + n], out=x)
            h2 = torch.mm(x.view(-1, h1), w2t).to(dt).view(a, m, n, -1).add_(const).relu_()
            out[:, :, i : i + n] = torch.mv(h2.view(a * m * n, -1), w3v).view(a, m, n)
        out += b3
        return out

    @staticmethod
    def backward(ctx, grad):
        u, w1c, b1, bias, w2, b2, w3, b3 = ctx.saved_tensors
        a, m, h1 = bias.shape
        s, dt = _n_cells(u, ctx.from_map), u.dtype
        flat = grad.reshape(-1)
        rows = torch.nonzero(flat).reshape(-1)  # only rows that carry gradient
        am_all = torch.div(rows, s, rounding_mode="floor")
        c_all = rows - am_all * s
        touched = torch.bincount(c_all, minlength=s) > 0
        cells = torch.nonzero(touched).reshape(-1)  # the cells those rows touch
        pos_all = torch.cumsum(touched, 0).sub_(1)[c_all]  # each row's position among cells
        windows = _window_index(u, cells) if ctx.from_map else None
        u_sub = u[cells] if windows is None else torch.take(u, windows)  # (n_cells, 200)
        cell = torch.addmm(b1, u_sub, w1c.T)  # (n_cells, H1)
        bias2 = bias.reshape(a * m, h1)
        w3v = w3.reshape(-1)
        g_cell = torch.zeros((len(cells), h1), dtype=dt)
        g_bias = torch.zeros((a * m, h1), dtype=dt)
        g_w2 = torch.zeros_like(w2)
        g_b2 = torch.zeros_like(b2)
        g_w3 = torch.zeros_like(w3v)
        step = max(1, ctx.backward_chunk)
        for i in range(0, len(rows), step):
            g = flat[rows[i : i + step]]
            pc, am = pos_all[i : i + step], am_all[i : i + step]
            x = torch.index_select(cell, 0, pc).add_(torch.index_select(bias2, 0, am)).relu_()
            h2 = torch.addmm(b2, x, w2.T).relu_()  # (n, H2)
            g_w3.addmv_(h2.T, g)
            # activations are relu outputs, so sign() is the relu derivative (0 or 1)
            g2 = torch.sign(h2).mul_(w3v).mul_(g[:, None])  # d out / d (W2 x + b2)
            g_b2 += g2.sum(0)
            g_w2.addmm_(g2.T, x)
            g1 = torch.mm(g2, w2).mul_(torch.sign(x))  # d out / d (first layer)
            g_cell.index_add_(0, pc, g1)
            g_bias.index_add_(0, am, g1)
        g_w1c = g_cell.T @ u_sub
        g_b1 = g_cell.sum(0)
        g_u = None
        if ctx.needs_input_grad[0]:
            g_u = torch.zeros_like(u)
            if windows is None:
                g_u.index_copy_(0, cells, g_cell @ w1c)
            else:  # windows overlap: add up what each cell's window passes back
                g_u.view(-1).index_add_(0, windows.reshape(-1), (g_cell @ w1c).reshape(-1))
        g_b3 = flat.sum().reshape(b3.shape)
        return (g_u, g_w1c, g_b1, g_bias.reshape(a, m, h1), g_w2, g_b2,
                g_w3.reshape(w3.shape), g_b3, None, None, None)


class RewardNet(nn.Module):
    #: run the forward 214 -> 50 product of a float32 network in bfloat16 where the CPU has
    #: bfloat16 matrix units (see the module docstring)
    fast_matmul: bool = BF16_AVAILABLE

    def __init__(self, memory_dim: int, n_actions: int = PAPER.n_actions,
                 n_objects: int = PAPER.n_objects) -> None:
        super().__init__()
        self.memory_dim = memory_dim
        self.n_actions = n_actions
        self.n_objects = n_objects
        self.conv = nn.Sequential(
            nn.Conv2d(n_objects, 6, kernel_size=2), nn.ReLU(),
            nn.Conv2d(6, 8, kernel_size=2), nn.ReLU(),
            nn.Flatten(),
        )
        self.fc1 = nn.Linear(CONV_OUT + memory_dim + n_actions, HIDDEN1)
        self.fc2 = nn.Linear(HIDDEN1, HIDDEN2)
        self.out = nn.Linear(HIDDEN2, 1)

    @classmethod
    def for_world(cls, memory_dim: int, world: GridMap) -> RewardNet:
        """The network for a map's world: its objects in, its moves' one-hot."""
        return cls(memory_dim, world.world.n_actions, world.world.n_objects)

    @classmethod
    def from_state(cls, memory_dim: int, state) -> RewardNet:
        """A network shaped for trained weights ``state`` (widths read off them), loaded."""
        n_objects = int(state["conv.0.weight"].shape[1])
        n_actions = int(state["fc1.weight"].shape[1]) - CONV_OUT - memory_dim
        net = cls(memory_dim, n_actions, n_objects)
        net.load_state_dict(state)
        return net

    def forward(self, patch: torch.Tensor, memory: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Plain per-sample evaluation: patch (N,6,7,7), memory (N,F), action one-hot (N,A)."""
        x = torch.cat([self.conv(patch), memory, action], dim=1)
        return self.out(torch.relu(self.fc2(torch.relu(self.fc1(x))))).squeeze(1)

    def cell_features(self, patches: torch.Tensor,
                      onehot_map: torch.Tensor | None = None) -> torch.Tensor:
        """The flattened conv output of every cell, (S, 200).

        With the padded one-hot map (:func:`map_from_patches`) the convolutions run once over
        the map instead of once per overlapping patch (the same numbers: a patch is a window
        of the map, zeros off it included) and each cell's 8 x 5 x 5 block is a window of the
        result.
        """
        if onehot_map is None:
            return self.conv(patches)
        x = self.conv[:4](onehot_map[None].to(self.fc1.weight.dtype))  # (1, 8, H+4, W+4)
        return F.unfold(x, PATCH - 2)[0].T  # (S, 200), flattened as nn.Flatten does

    def action_major_table(self, patches: torch.Tensor, memory_features: torch.Tensor,
                           chunk: int = TAIL_CHUNK,
                           onehot_map: torch.Tensor | None = None) -> torch.Tensor:
        """R for every (action, memory state, cell): (A, M, S), differentiable.

        The layout the IRL solvers use (action-major: z = m * S + s is contiguous per action).
        """
        w1 = self.fc1.weight
        from_map = onehot_map is not None
        u = (self.conv[:4](onehot_map[None].to(w1.dtype)) if from_map
             else self.conv(patches))
        c, f = CONV_OUT, self.memory_dim
        mem_part = memory_features.to(w1.dtype) @ w1[:, c : c + f].T  # (M, 214)
        act_part = w1[:, c + f :].T  # (A, 214)
        bias = act_part[:, None, :] + mem_part[None, :, :]  # (A, M, 214)
        fast = self.fast_matmul and w1.dtype == torch.float32
        return _Tail.apply(u, w1[:, :c], self.fc1.bias, bias, self.fc2.weight, self.fc2.bias,
                           self.out.weight, self.out.bias, chunk, fast, from_map)

    def table(self, patches: torch.Tensor, memory_features: torch.Tensor,
              chunk: int = TAIL_CHUNK, onehot_map: torch.Tensor | None = None) -> torch.Tensor:
        """R for every (memory state, cell, action): (M, S, A), differentiable."""
        return self.action_major_table(patches, memory_features, chunk,
                                       onehot_map).permute(1, 2, 0)
