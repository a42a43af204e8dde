"""The paper's CNN reward network R(s, m, a) and its once-per-cell evaluation.

Input: the 7x7 neighbourhood of the agent, one-hot over the 6 objects (cells off the map are
all zeros) -> conv 6 kernels 2x2 -> ReLU -> conv 8 kernels 2x2 -> ReLU -> flatten (200) ->
concatenate the memory features (the DFA one-hot padded to 10; nothing for the memoryless
baseline; 4 visited bits for IRL-IB) and the action one-hot (4) -> FC 214 -> ReLU -> FC 50
-> ReLU -> 1.

:meth:`RewardNet.table` evaluates the whole product at once without repeating work: the
convolutions run once per cell, and the first fully connected layer is split into its
cell, memory and action blocks, so its cell part is one (S x 200) @ (200 x 214) product and
the memory and action parts are a (M x A x 214) bias. Only the 214 -> 50 -> 1 tail runs per
(cell, memory, action), in chunks so the hidden activations stay small.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .world import N_ACTIONS, N_OBJECTS, GridMap

PATCH = 7
CONV_OUT = 8 * (PATCH - 2) * (PATCH - 2)  # 200
HIDDEN1, HIDDEN2 = 214, 50


def neighbourhoods(world: GridMap, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """One-hot 7x7 patches around every cell: (S, 6, 7, 7), zeros off the map."""
    r = PATCH // 2
    h, w = world.shape
    padded = np.full((h + 2 * r, w + 2 * r), -1, dtype=np.int64)
    padded[r : r + h, r : r + w] = world.grid
    onehot = np.zeros((N_OBJECTS, h + 2 * r, w + 2 * r), dtype=np.float32)
    for o in range(N_OBJECTS):
        onehot[o] = padded == o
    windows = np.lib.stride_tricks.sliding_window_view(onehot, (PATCH, PATCH), axis=(1, 2))
    # windows: (6, h, w, 7, 7) -> (h*w, 6, 7, 7)
    patches = np.ascontiguousarray(windows.transpose(1, 2, 0, 3, 4)).reshape(h * w, N_OBJECTS, PATCH, PATCH)
    return torch.from_numpy(patches).to(dtype)


class RewardNet(nn.Module):
    def __init__(self, memory_dim: int, n_actions: int = N_ACTIONS) -> None:
        super().__init__()
        self.memory_dim = memory_dim
        self.n_actions = n_actions
        self.conv = nn.Sequential(
            nn.Conv2d(N_OBJECTS, 6, kernel_size=2), nn.ReLU(),
            nn.Conv2d(6, 8, kernel_size=2), nn.ReLU(),
            nn.Flatten(),
        )
        self.fc1 = nn.Linear(CONV_OUT + memory_dim + n_actions, HIDDEN1)
        self.fc2 = nn.Linear(HIDDEN1, HIDDEN2)
        self.out = nn.Linear(HIDDEN2, 1)

    def forward(self, patch: torch.Tensor, memory: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Plain per-sample evaluation: patch (N,6,7,7), memory (N,F), action one-hot (N,A)."""
        x = torch.cat([self.conv(patch), memory, action], dim=1)
        return self.out(torch.relu(self.fc2(torch.relu(self.fc1(x))))).squeeze(1)

    def table(self, patches: torch.Tensor, memory_features: torch.Tensor,
              chunk: int = 1 << 15) -> torch.Tensor:
        """R for every (memory state, cell, action): (M, S, A), differentiable."""
        cell = self.conv(patches)  # (S, 200)
        w1 = self.fc1.weight
        c, f = CONV_OUT, self.memory_dim
        cell_part = cell @ w1[:, :c].T + self.fc1.bias  # (S, 214)
        mem_part = memory_features.to(w1.dtype) @ w1[:, c : c + f].T  # (M, 214)
        act_part = w1[:, c + f :].T  # (A, 214)
        bias = mem_part[:, None, :] + act_part[None, :, :]  # (M, A, 214)
        m, s, a = bias.shape[0], cell_part.shape[0], self.n_actions
        out = []
        # chunk over cells so (chunk, M, A, 214) activations stay modest
        step = max(1, chunk // (m * a))
        for i in range(0, s, step):
            h1 = torch.relu(cell_part[i : i + step, None, None, :] + bias[None])  # (c, M, A, 214)
            h2 = torch.relu(self.fc2(h1))
            out.append(self.out(h2).squeeze(-1))  # (c, M, A)
        r = torch.cat(out, dim=0)  # (S, M, A)
        return r.permute(1, 0, 2)
