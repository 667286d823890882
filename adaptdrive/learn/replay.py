"""Scenario replay for Pre-RL: prioritized level replay over the seen (condition, map) scenarios.

Prioritized Level Replay (PLR; Jiang, Grefenstette and Rocktaeschel, ICML 2021) trains more on
the levels a policy still fails, picked by a score of each level seen so far. Here a *level* is
a seen scenario: a seen condition (task name) on one map seed of its pool. The score is the
failure of its last training episode: ``0`` when it arrived, else ``1 - route_completion`` (a
crash early on the route scores near 1, one just short of the target near 0). PLR's regret
proxy (the mean positive GAE) needs per-step values in every record; the failure score uses
what an episode record already carries.

Each Pre-RL iteration (:class:`~adaptdrive.learn.baselines.PretrainLearner`) with
``PretrainConfig.replay_fraction`` > 0 replays that fraction of its segments: a scenario drawn
with PLR's probabilities (:meth:`ScenarioReplay.probabilities`), driven as its condition on a
pool of its one map seed (so each episode of the segment is that map; the spawn lane and the
noise stay per episode). The other segments are fresh draws, as without replay. Replay starts
once ``4 x`` as many scenarios as it replays per iteration have a score.

Only seen training episodes feed the scores: no held-out, validation or unseen map is ever
replayed or weighted.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from adaptdrive.errors import ConfigError
from adaptdrive.tasks import DrivingTask

#: (task name, map seed): one seen scenario.
Key = tuple[str, int]


def failure_score(record: dict[str, Any]) -> float:
    """The replay score of one finished episode: 0 if it arrived, else ``1 - route_completion`` (in [0, 1])."""
    if record.get("success"):
        return 0.0
    return float(min(1.0, max(0.0, 1.0 - float(record.get("route_completion") or 0.0))))


def on_map(task: DrivingTask, map_seed: int) -> DrivingTask:
    """``task`` with its pool cut to the one map ``map_seed`` (a pool of one seed: that map, every episode).

    Raises:
        ConfigError: ``task`` has no map pool, or ``map_seed`` is outside it.
    """
    pool = task.map.pool
    if pool is None:
        raise ConfigError(f"{task.name}.map.pool", None, "scenario replay needs seen tasks with a map pool")
    if not pool.seeds[0] <= map_seed <= pool.seeds[1]:
        raise ConfigError(f"{task.name}.map.pool.seeds", pool.seeds, f"does not hold the replayed map seed {map_seed}")
    return dataclasses.replace(task, map=dataclasses.replace(
        task.map, pool=dataclasses.replace(pool, seeds=[int(map_seed), int(map_seed)])))


class ScenarioReplay:
    """PLR's buffer of scored seen scenarios (Jiang et al. 2021, Algorithm 1 and eq. 1-2).

    Args:
        temperature: beta of the rank prioritisation, P_S(i) proportional to (1 / rank_i)^(1 / beta).
        staleness: rho, the weight of P_C(i) proportional to (now - last_i), the staleness term.
        capacity: at most this many scenarios are kept; the stalest go first.
    """

    def __init__(self, temperature: float = 0.3, staleness: float = 0.3, capacity: int = 2000) -> None:
        self.temperature, self.staleness, self.capacity = float(temperature), float(staleness), int(capacity)
        self.scores: dict[Key, float] = {}
        self.last: dict[Key, int] = {}

    def update(self, episodes: Sequence[dict[str, Any]], iteration: int) -> None:
        """Score each finished seen episode's scenario (its latest episode wins) at ``iteration``."""
        for rec in episodes:
            if rec.get("map_seed") is None or rec.get("task") is None:
                continue
            key = (str(rec["task"]), int(rec["map_seed"]))
            self.scores[key] = failure_score(rec)
            self.last[key] = int(iteration)
        if len(self.scores) > self.capacity:
            for key in sorted(self.last, key=lambda k: (self.last[k], k))[: len(self.scores) - self.capacity]:
                del self.scores[key], self.last[key]

    def keys(self) -> list[Key]:
        """The scored scenarios, in a fixed order (sorted), so draws do not depend on insertion order."""
        return sorted(self.scores)

    def probabilities(self, iteration: int) -> np.ndarray:
        """P_replay = (1 - rho) P_S + rho P_C over :meth:`keys` (PLR eq. 1-2); ties in score share a rank by order."""
        keys = self.keys()
        score = np.array([self.scores[k] for k in keys])
        order = np.argsort(-score, kind="stable")
        rank = np.empty(len(keys))
        rank[order] = np.arange(1, len(keys) + 1)
        p_s = (1.0 / rank) ** (1.0 / self.temperature)
        p_s /= p_s.sum()
        age = np.array([iteration - self.last[k] for k in keys], float)
        p_c = age / age.sum() if age.sum() > 0 else np.full(len(keys), 1.0 / len(keys))
        return (1.0 - self.staleness) * p_s + self.staleness * p_c

    def draw(self, rng: np.random.Generator, n: int, iteration: int) -> list[Key]:
        """``n`` distinct scenarios drawn with :meth:`probabilities` (fewer than ``4 n`` scored: none yet)."""
        if n <= 0 or len(self.scores) < 4 * n:
            return []
        keys = self.keys()
        idx = rng.choice(len(keys), size=n, replace=False, p=self.probabilities(iteration))
        return [keys[int(i)] for i in idx]

    def state_dict(self) -> dict[str, Any]:
        """Plain data: the scores and when each was last seen (checkpointed with the learner)."""
        return {"scores": [[k[0], k[1], v, self.last[k]] for k, v in sorted(self.scores.items())]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`."""
        self.scores = {(str(n), int(s)): float(v) for n, s, v, _ in state["scores"]}
        self.last = {(str(n), int(s)): int(t) for n, s, _, t in state["scores"]}
