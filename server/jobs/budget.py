"""Time and memory budgets for learning steps, and prompt cancellation of a running one.

A learning step (a session step, a job's restore, a training run) is plain Python and
torch code running in a worker thread; nothing in it checks a clock. :class:`StepGuard`
runs such a call under a watchdog thread that looks every ``tick`` seconds at the step's
wall-clock time, at how far the process's resident memory has grown since the step began,
and at the job's cancel flag. When one of them trips it raises an exception *inside the
step's thread* (``PyThreadState_SetAsyncExc``), at the next bytecode boundary; the step
unwinds like any other failure (open database transactions roll back) and the call raises
:class:`BudgetExceeded` or :class:`StepCancelled`. The exception is only ever delivered
inside :meth:`StepGuard.call`: a step that ends first clears it, so a pool thread is never
left with a stray one. Sections that must not be interrupted (a checkpoint being written)
run under :meth:`StepGuard.shield`, and the watchdog waits for them to end.
"""

from __future__ import annotations

import contextlib
import ctypes
import resource
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from ..settings import Settings

T = TypeVar("T")


class StepCancelled(Exception):
    """The job was cancelled while the step ran."""


class BudgetExceeded(Exception):
    """The step ran past its time or memory budget; the message says which, for the user."""


class _Interrupt(BaseException):
    """Raised asynchronously inside the step (a BaseException: ``except Exception`` in the
    step does not swallow it); turned into one of the two above by :meth:`StepGuard.call`."""


def resident_bytes() -> int:
    """This process's resident set size (0 where /proc is not there)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return 0
    return pages * resource.getpagesize()


def _raise_in(thread_id: int, exc: type[BaseException] | None) -> None:
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id),
                                               ctypes.py_object(exc) if exc else None)


@dataclass(frozen=True)
class StepBudget:
    seconds: float
    memory_bytes: int
    tick: float = 0.1

    @classmethod
    def of(cls, settings: Settings) -> StepBudget:
        """The configured budget (``step_time_budget_s``, ``step_memory_budget_mb``)."""
        return cls(settings.step_time_budget_s, int(settings.step_memory_budget_mb * 2**20))


#: no step budget given: generous enough never to stop a real job
UNBOUNDED = StepBudget(seconds=24 * 3600.0, memory_bytes=1 << 40)


@dataclass
class _Step:
    label: str
    deadline: float
    rss0: int
    cancel: threading.Event | None
    shielded: int = 0
    fired: bool = False
    error: Exception | None = None


@dataclass
class StepGuard:
    budget: StepBudget
    _steps: dict[int, _Step] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _watchdog: threading.Thread | None = None
    _stop: threading.Event = field(default_factory=threading.Event)

    def call(self, fn: Callable[[], T], label: str, cancel: threading.Event | None = None) -> T:
        """Run ``fn()`` in this thread under the budget (call it from the worker thread)."""
        tid = threading.get_ident()
        step = _Step(label, time.monotonic() + self.budget.seconds, resident_bytes(), cancel)
        with self._lock:
            self._steps[tid] = step
            self._start_watchdog()
        try:
            try:
                return fn()
            finally:
                self._leave(tid, step)
        except _Interrupt:
            self._leave(tid, step)
            assert step.error is not None
            raise step.error from None

    def rearm(self) -> None:
        """Restart the current step's clock (training calls this at each gradient step)."""
        step = self._steps.get(threading.get_ident())
        if step is not None:
            step.deadline = time.monotonic() + self.budget.seconds

    @contextlib.contextmanager
    def shield(self) -> Iterator[None]:
        """No interruption of the current step inside this block (it is delivered after)."""
        step = self._steps.get(threading.get_ident())
        if step is None:
            yield
            return
        with self._lock:
            step.shielded += 1
        try:
            yield
        finally:
            with self._lock:
                step.shielded -= 1

    def stop(self) -> None:
        self._stop.set()

    # -- internals --------------------------------------------------------------------------
    def _leave(self, tid: int, step: _Step) -> None:
        with self._lock:
            if self._steps.get(tid) is step:
                del self._steps[tid]
                if step.fired:
                    _raise_in(tid, None)  # fired but maybe not delivered yet: withdraw it

    def _start_watchdog(self) -> None:
        if self._watchdog is None or not self._watchdog.is_alive():
            self._stop.clear()
            self._watchdog = threading.Thread(target=self._watch, name="atig-step-watchdog",
                                              daemon=True)
            self._watchdog.start()

    def _watch(self) -> None:
        limit = self.budget.memory_bytes
        while not self._stop.wait(self.budget.tick):
            now = time.monotonic()
            rss = resident_bytes()
            with self._lock:
                for tid, step in self._steps.items():
                    if step.fired or step.shielded:
                        continue
                    if step.cancel is not None and step.cancel.is_set():
                        step.error = StepCancelled(f"{step.label}: cancelled")
                    elif now > step.deadline:
                        step.error = BudgetExceeded(
                            f"{step.label} ran past its time budget of "
                            f"{self.budget.seconds:g} s (setting ATIG_STEP_TIME_BUDGET_S)")
                    elif rss and step.rss0 and rss - step.rss0 > limit:
                        step.error = BudgetExceeded(
                            f"{step.label} ran past its memory budget: the server grew by "
                            f"{(rss - step.rss0) / 2**20:.0f} MiB, more than "
                            f"{limit / 2**20:g} MiB (setting ATIG_STEP_MEMORY_BUDGET_MB)")
                    else:
                        continue
                    step.fired = True
                    _raise_in(tid, _Interrupt)
