"""How many threads torch uses in a process that trains: one decision, made here.

Left alone, torch starts one thread per core in every process, whatever else runs there: on
two cores, two threads made soft value iteration and the reward network about 22x slower
than one, and eight workers on a 32-core machine would each start 32. So every process that
trains (``atig serve`` with its in-process executor, ``atig worker``, ``atig run``,
``atig reproduce``, the benchmarks) calls :func:`apply_torch_threads` with the setting
``ATIG_TORCH_THREADS`` (default 1) or a command line's ``--threads``; ``OMP_NUM_THREADS`` in
the environment is not needed and not looked at.
"""

from __future__ import annotations

import contextlib
import os
import threading


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, e.g. a container's cpuset)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def apply_torch_threads(threads: int | None = None) -> int:
    """Make torch use ``threads`` threads in this process (default: ``ATIG_TORCH_THREADS``)
    for its work in every thread, and return the count torch reports from a thread started
    now (a worker's steps run in threads of their own)."""
    import torch

    if threads is None:
        from .settings import get_settings

        threads = get_settings().torch_threads
    if threads < 1:
        raise ValueError(f"torch threads must be at least 1 (got {threads})")
    torch.set_num_threads(threads)
    # inter-op threads can be set once, before torch ran anything in parallel; they stay at
    # one here (nothing here runs independent torch ops side by side)
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
    seen: list[int] = []
    probe = threading.Thread(target=lambda: seen.append(torch.get_num_threads()),
                             name="torch-threads-probe")
    probe.start()
    probe.join()
    return seen[0]
