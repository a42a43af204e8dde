"""The scripted demonstrator over HTTP: leases a job's queries and answers them from a task it
holds (truthfully, or with a seeded chance of a slip), with shortest-path demonstrations from
random start cells, as many as each query wants."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import DFA
from server.learning.world import PAPER, GridMap, World
from server.vocabulary import FINISHED, QueryKind

from .api import ApiError, AtigClient, Lease


def demo_json(d, world: World = PAPER) -> dict:
    """A demonstration as the API takes it, its moves named as in ``world``."""
    return {"start": [int(d.start[0]), int(d.start[1])],
            "actions": [world.actions[a] for a in d.actions]}


class ScriptedOracle:
    def __init__(self, client: AtigClient, job_id: str, task: DFA, seed: int = 0,
                 stop: threading.Event | None = None,
                 on_answer: Callable[[str, tuple | None, bool], None] | None = None,
                 noise: float = 0.0, slipped_requests: int = 0) -> None:
        self.client = client
        #: the first this many free-demonstration requests get a slipped route (one that
        #: stops a subgoal short), as a person's first try sometimes is
        self.slipped_requests = slipped_requests
        self.job_id = job_id
        self.task = task
        self.seed = seed
        self.noise = noise
        self.stop = stop or threading.Event()
        self.on_answer = on_answer
        self.answered = 0  # answers the server took
        self.refused = 0  # 409s: the query closed meanwhile (or was answered before a restart)
        self._demonstrator: ScriptedDemonstrator | None = None

    def _world(self) -> ScriptedDemonstrator:
        if self._demonstrator is None:
            job = self.client.job(self.job_id)
            m = self.client.get_map(job["map_id"])
            world = GridMap.from_json(m)
            self._demonstrator = ScriptedDemonstrator(world, self.task, seed=self.seed,
                                                      noise=self.noise,
                                                      slipped_requests=self.slipped_requests)
        return self._demonstrator

    def _demos(self, demos) -> list[dict]:
        world = self._world().world.world
        return [demo_json(d, world) for d in demos]

    def _hypothesis(self, hypothesis_id: int | None) -> DFA:
        for h in self.client.hypotheses(self.job_id):
            if h["id"] == hypothesis_id:
                return DFA.from_json(h["dfa"])
        raise ApiError(404, f"the job has no hypothesis {hypothesis_id}")

    def answer_one(self, wait: float = 5.0) -> bool:
        """Lease and answer one query; False when there was none."""
        lease = self.client.lease(self.job_id, wait=wait)
        if lease is None:
            return False
        self.answer_lease(lease)
        return True

    def answer_lease(self, lease: Lease) -> None:
        """Answer a query this oracle holds (a 409 — closed meanwhile — is counted, not raised)."""
        demo = self._world()
        n = lease.demonstrations_wanted
        if lease.kind == QueryKind.DEMONSTRATE:
            demos = demo.demonstrate(max(n, 1), key=lease.seq, start=lease.start)
            body = {"accepted": True, "demonstrations": self._demos(demos)}
        elif lease.kind == QueryKind.ALTERNATIVE:
            demos = demo.alternative(self._hypothesis(lease.hypothesis_id), max(n, 1))
            body = {"accepted": bool(demos), "demonstrations": self._demos(demos)}
        else:
            ans, demos = demo.answer(lease.word or (), n)
            body = {"accepted": ans.accepted, "completed_at": ans.completed_at,
                    "demonstrations": self._demos(demos)}
        try:
            self.client.answer(lease.id, body["accepted"], body.get("completed_at"),
                               body["demonstrations"])
            self.answered += 1
        except ApiError as exc:
            if exc.status != 409:
                raise
            self.refused += 1
        if self.on_answer:
            self.on_answer(lease.kind, lease.word, body["accepted"])

    def run(self, poll: float = 5.0) -> str:
        """Answer until the job ends (or ``stop`` is set); returns the job's final status."""
        while not self.stop.is_set():
            if not self.answer_one(wait=poll):
                status = self.client.job(self.job_id)["status"]
                if status in FINISHED:
                    return status
                time.sleep(0.05)
        return self.client.job(self.job_id)["status"]
