"""``atig reproduce``'s options, apart from the experiment so that building the ``atig``
parser imports no torch (every command would otherwise pay for it)."""

from __future__ import annotations

import argparse
from pathlib import Path

TASKS: tuple[str, ...] = ("task1", "task2", "task3")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", default=",".join(TASKS),
                        help="comma-separated task names or task files (default: %(default)s)")
    parser.add_argument("--test-maps", type=int, default=None,
                        help="unseen test maps (default: 10, or 1 with --quick)")
    parser.add_argument("--training-maps", type=int, default=None,
                        help="training maps per task (default: 3, or 1 with --quick)")
    parser.add_argument("--robustness-maps", type=int, default=None,
                        help="further training maps for ATIG-DIRL alone, a check of its "
                             "headline number (default: 6, or 0 with --quick)")
    parser.add_argument("--seed", type=int, default=0, help="experiment seed (default: 0)")
    parser.add_argument("--gamma", type=float, default=None,
                        help="discount of soft value iteration, for training and planning "
                             "(default: 0.995, or 0.95 with --quick)")
    parser.add_argument("--compare-gamma", default=None, metavar="G|none",
                        help="run everything again with this discount and report it next to "
                             "the main one (default: 0.95, the core's default; none with "
                             "--quick)")
    parser.add_argument("--quick", action="store_true",
                        help="short budgets and one test map (a smoke test, not a result)")
    parser.add_argument("--out", type=Path, default=Path("docs"),
                        help="output folder (default: %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
