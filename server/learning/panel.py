"""Several demonstrators on one in-process session, each a voter of their own
(:mod:`.votes`): questions go round in turn, skipping whoever can't give the vote a word
needs (``min_demonstrators``: another person's)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from .protocol import Demonstrator, require_demonstrator


class Panel:
    """Named demonstrators (each name is a voter); :meth:`pick` says who answers next."""

    def __init__(self, members: Mapping[str, Demonstrator]) -> None:
        if not members:
            raise ValueError("a panel needs at least one demonstrator")
        self.members = {name: require_demonstrator(d) for name, d in members.items()}
        self._turn = 0

    def __len__(self) -> int:
        return len(self.members)

    def pick(self, not_for: Iterable[str] = (), rather_not: Iterable[str] = (),
             rates: Mapping[str, float] | None = None) -> tuple[str, Demonstrator]:
        """Who answers next, and their name: not one of ``not_for``. With ``rates`` (each
        voter's estimated error rate: a word asked again), the most reliable of the others —
        their vote settles it soonest; else, the next in turn, passing over ``rather_not``
        (who voted on the word already) where someone else can answer."""
        names, barred, spared = list(self.members), set(not_for), set(rather_not)
        order = [names[(self._turn + k) % len(names)] for k in range(len(names))]
        candidates = [n for n in [*[n for n in order if n not in spared], *order]
                      if n not in barred]
        if not candidates:
            raise LookupError(f"every demonstrator on the panel ({', '.join(names)}) has voted "
                              "on this word, and it needs another person's vote")
        name = candidates[0]
        if rates:
            name = min(candidates, key=lambda n: rates.get(n, 1.0))  # first of the most reliable
        self._turn = (names.index(name) + 1) % len(names)
        return name, self.members[name]
