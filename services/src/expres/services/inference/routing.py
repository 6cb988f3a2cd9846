"""Which site an episode is at, when the robot does not say: the memory's nearest experiences vote.

The episode's first frame embedding queries the memory's top-k (both buffers); each neighbour votes for
its site (its `domain`) with its similarity. The winner's adapter serves the episode; the base serves
when the best neighbour is less similar than `min_similarity` (a place the memory has never seen gets
the generalist). The choice is kept per episode, so a chunk sequence never changes adapter midway.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

from expres.schemas.inference import CanaryArm, RouteInfo, RouteKind


@dataclass(frozen=True)
class RouteChoice:
    site: str | None  # None: the base, no site
    how: RouteKind
    margin: float | None = None
    similarity: float | None = None


def explicit(site: str) -> RouteChoice:
    return RouteChoice(site, "explicit")


FALLBACK = RouteChoice(None, "fallback")


def vote(hits: Iterable[tuple[str, float]], k: int, min_similarity: float) -> RouteChoice:
    """(site, similarity) of the retrieved neighbours -> the site whose `k` nearest weigh most."""
    nearest = sorted(hits, key=lambda hit: -hit[1])[:k]
    if not nearest or nearest[0][1] < min_similarity:
        return RouteChoice(None, "fallback", None, nearest[0][1] if nearest else None)
    weights: dict[str, float] = {}
    for site, similarity in nearest:
        weights[site] = weights.get(site, 0.0) + max(similarity, 0.0)
    ranked = sorted(weights.items(), key=lambda item: (-item[1], item[0]))
    total = sum(weights.values())
    if total <= 0:
        return RouteChoice(None, "fallback", None, nearest[0][1])
    runner_up = ranked[1][1] if len(ranked) > 1 else 0.0
    return RouteChoice(ranked[0][0], "routed", (ranked[0][1] - runner_up) / total, nearest[0][1])


@dataclass(frozen=True)
class EpisodeRoute:
    choice: RouteChoice
    adapter_id: str | None
    arm: CanaryArm | None

    def info(self) -> RouteInfo:
        choice = self.choice
        return RouteInfo(
            site=choice.site,
            how=choice.how,
            margin=choice.margin,
            similarity=choice.similarity,
            canary_arm=self.arm,
        )


class EpisodeRoutes:
    """The route of each running episode, most recently used last; bounded in count and idle time."""

    def __init__(self, capacity: int, ttl_s: float, clock: object = time.monotonic) -> None:
        self.capacity, self.ttl_s = capacity, ttl_s
        self._clock = clock
        self._routes: OrderedDict[str, tuple[float, EpisodeRoute]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._routes)

    def get(self, episode_id: str) -> EpisodeRoute | None:
        entry = self._routes.get(episode_id)
        if entry is None:
            return None
        now = self._now()
        if now - entry[0] > self.ttl_s:
            del self._routes[episode_id]
            return None
        self._routes[episode_id] = (now, entry[1])
        self._routes.move_to_end(episode_id)
        return entry[1]

    def put(self, episode_id: str, route: EpisodeRoute) -> None:
        self._routes[episode_id] = (self._now(), route)
        self._routes.move_to_end(episode_id)
        while len(self._routes) > self.capacity:
            self._routes.popitem(last=False)

    def pop(self, episode_id: str) -> EpisodeRoute | None:
        entry = self._routes.pop(episode_id, None)
        return None if entry is None else entry[1]

    def _now(self) -> float:
        return float(self._clock())  # type: ignore[operator]
