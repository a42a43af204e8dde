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

    def pick(self, not_for: Iterable[str] = ()) -> tuple[str, Demonstrator]:
        """The next demonstrator in turn who is not in ``not_for``, and their name."""
        names, barred = list(self.members), set(not_for)
        for k in range(len(names)):
            name = names[(self._turn + k) % len(names)]
            if name not in barred:
                self._turn = (self._turn + k + 1) % len(names)
                return name, self.members[name]
        raise LookupError(f"every demonstrator on the panel ({', '.join(names)}) has voted on "
                          "this word, and it needs another person's vote")
