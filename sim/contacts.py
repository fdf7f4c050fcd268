"""Contact episodes between bodies, and the pairs that must part before coupling.

Pure bookkeeping by body pair (a ``frozenset`` of two ids): the world tells it
which pairs touch in each physics step and, after the period, which pairs are
coupled; it decides which contacts to report and which pairs are blocked.

- A contact between two bodies opens an *episode*, judged at the moment of
  impact (the caller's ``judge``: why the nearest port pair would not couple,
  ``reason == ""`` if it would); the episode ends after ``gap_ticks`` control
  periods apart.
- A new episode that does not end in a coupling is reported once and blocks
  the pair; so does an uncoupling. A blocked pair does not couple again until
  its ports have been farther apart than the capture range (the caller's
  ``still_near``) and it is not touching.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

Pair = frozenset[str]
Detail = dict[str, object]


class ContactEpisodes:
    """Episodes and blocks by body pair.

    Parameters
    ----------
    gap_ticks : control periods apart that end an episode.
    """

    def __init__(self, gap_ticks: int) -> None:
        self._gap_ticks = gap_ticks
        self.blocked: set[Pair] = set()
        self._last: dict[Pair, int] = {}  # pair -> last tick touching
        self._touch: set[Pair] = set()  # pairs touching in this period
        self._new: dict[Pair, Detail] = {}  # episodes opened in this period

    def forget(self, body_id: str) -> None:
        """A body left the world."""
        self.blocked = {k for k in self.blocked if body_id not in k}
        self._last = {k: t for k, t in self._last.items() if body_id not in k}

    def released(self, pair: Pair, tick: int) -> None:
        """The pair was just uncoupled: blocked, and a lingering touch is the same episode."""
        self.blocked.add(pair)
        self._last[pair] = tick

    def failed_at_impact(self, pair: Pair) -> bool:
        """Whether the pair hit in this period and failed the coupling rule at impact."""
        impact = self._new.get(pair)
        return impact is not None and impact["reason"] != ""

    def touching(
        self, pairs: Iterable[tuple[str, str]], end_tick: int, judge: Callable[[str, str], Detail]
    ) -> None:
        """Note the body pairs touching in a physics step of the period ending at ``end_tick``."""
        for x, y in pairs:
            key = frozenset((x, y))
            if key in self._touch:
                continue
            self._touch.add(key)
            last = self._last.get(key)
            if last is None or end_tick - last > self._gap_ticks:
                # a new episode: judge the ports at the moment of impact
                self._new.setdefault(key, judge(*sorted(key)))

    def expire(self, still_near: Callable[[str, str], bool]) -> None:
        """Unblock pairs not touching whose ports are all beyond the capture range."""
        for key in sorted(self.blocked, key=sorted):
            if key in self._touch:
                continue
            a, b = sorted(key)
            if not still_near(a, b):
                self.blocked.discard(key)

    def finish(
        self,
        tick: int,
        coupled: Callable[[str, str], bool],
        judge: Callable[[str, str], Detail],
    ) -> list[tuple[str, str, Detail]]:
        """End the period at ``tick``: the new episodes that did not end in a coupling
        (sorted by pair), each then blocked; episodes older than the gap forgotten."""
        out = []
        for key in sorted(self._new, key=sorted):
            a, b = sorted(key)
            if coupled(a, b):
                continue
            detail = self._new[key]
            if detail["reason"] == "":  # fine at impact, yet not coupled: say why now
                detail = judge(a, b)
                if detail["reason"] == "":
                    detail["reason"] = "not_coupled"
            out.append((a, b, detail))
            self.blocked.add(key)
        for key in self._touch:
            self._last[key] = tick
        self._touch.clear()
        self._new.clear()
        if self._last:
            old = tick - self._gap_ticks
            self._last = {k: t for k, t in self._last.items() if t >= old}
        return out
