"""What a job cost its demonstrator: answers, demonstrations, actions, and minutes.

The minutes are an estimate for a person in the browser: seconds per answer (read the word,
click), per demonstration (find a start, think the route through) and per action (a key
press or tap while flying the agent). The three rates were fitted to a timed session in which
a person answered a whole task-3 job in the browser (81 answers, 2 demonstrations, 128 key
presses in 5 min 29 s); a scripted demonstrator takes none of that time, so for it the figure
says what the same job would cost a person.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from .ledger import VoterStats
from .votes import Ballot

SECONDS_PER_ANSWER = 3.0
SECONDS_PER_DEMONSTRATION = 10.0
SECONDS_PER_ACTION = 0.5


@dataclass(frozen=True)
class Effort:
    answers: int = 0
    demonstrations: int = 0
    actions: int = 0

    @property
    def minutes_estimate(self) -> float:
        seconds = (self.answers * SECONDS_PER_ANSWER
                   + self.demonstrations * SECONDS_PER_DEMONSTRATION
                   + self.actions * SECONDS_PER_ACTION)
        return round(seconds / 60.0, 1)

    def to_dict(self) -> dict[str, float | int]:
        return {**asdict(self), "minutes_estimate": self.minutes_estimate}


@dataclass
class Contributions:
    """What each demonstrator (voter) gave a session: answers (membership answers, free
    demonstrations, "another way?" answers) and demonstrations."""

    by: dict[str, list[int]] = field(default_factory=dict)

    def count(self, voter: str, answered: bool, demonstrations: int) -> None:
        tally = self.by.setdefault(voter, [0, 0])
        tally[0] += answered
        tally[1] += demonstrations

    def stats(self, ballot: Ballot) -> list[VoterStats]:
        """Each voter's counts, with the ballot's estimate of their error rate and their
        votes against its beliefs."""
        rates = ballot.error_rates() if ballot.votes else {}
        against = ballot.against()
        return [VoterStats(v, given[0], given[1], round(rates.get(v, ballot.error_rate), 4),
                           against.get(v, 0)) for v, given in self.by.items()]
