"""The sampler contract: collect trajectory segments of H steps on a batch of tasks.

Vocabulary: a *segment* is H consecutive steps of E parallel envs under one task (episodes may end
and restart inside it); an *actor function* maps a batch of observations to actions in the learner
process, so the policy runs as one batched forward pass for all workers.

Every sampler (in-process for tests, local worker processes, Ray actors) implements
:class:`Sampler`. Learners only see :class:`Segment`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence, Union

import numpy as np

from adaptdrive.envs.base import LANE_KEYS
from adaptdrive.tasks import DrivingTask

#: A collection's seed: None (the sampler's own counters), one int, or one int per task.
CollectSeed = Union[int, Sequence[int], None]

#: ``act(obs, task_ids) -> (actions, extras)``: ``obs`` is (B, C, H, W) uint8, ``task_ids`` (B,) int
#: index into the collected task list; returns env actions (B, A) float32 in [-1, 1] and a dict of
#: per-row arrays to store with the step (e.g. ``raw_action`` before clipping, ``logp``).
ActFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, dict[str, np.ndarray]]]


@dataclass
class Segment:
    """H steps of E envs under one task. Arrays are time-major: (T, E, ...).

    ``next_values`` of a step are computed by the learner from ``obs`` (t+1), ``final_obs`` (the
    true last observation of an episode that was *truncated* at t: bootstrap there) and
    ``last_obs`` (the observation after the segment's last step). Nothing is bootstrapped past a
    ``terminated`` step.
    """

    task: DrivingTask
    obs: np.ndarray  # (T, E, C, H, W) uint8
    actions: np.ndarray  # (T, E, A) float32: what the policy sampled (pre-clip); envs got clip(a, -1, 1)
    rewards: np.ndarray  # (T, E) float32
    terminated: np.ndarray  # (T, E) bool
    truncated: np.ndarray  # (T, E) bool
    last_obs: np.ndarray  # (E, C, H, W) uint8
    final_obs: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # (t, e) -> obs
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # (T, E, ...) from ActFn
    episodes: list[dict[str, Any]] = field(default_factory=list)  # finished episodes' metrics

    @property
    def steps(self) -> int:
        """Number of env steps in this segment (T x E)."""
        return int(self.rewards.size)

    @property
    def dones(self) -> np.ndarray:
        """Episode boundaries: terminated or truncated."""
        return self.terminated | self.truncated


class Sampler(Protocol):
    """Collects segments; keeps its envs (and their engines) alive between calls."""

    num_envs: int

    def collect(self, act: ActFn, tasks: Sequence[DrivingTask], steps: int,
                envs_per_task: int = 1, reset: bool = True, seed: CollectSeed = None) -> list[Segment]:
        """``steps`` steps of ``envs_per_task`` envs on each task; one :class:`Segment` per task.

        With ``reset=False`` an env already on the same task continues its episode (test-time
        adaptation collects consecutive segments of one long stream). With ``seed`` given, the
        j-th reset of the k-th env of task i inside this call uses :func:`reset_seed`
        ``(seed, i, k, j)``, so a collection is reproducible from its arguments alone (exact
        resume); without it the sampler's own counters are used. ``seed`` may also be one seed
        per task (:func:`pair_seeding`): task i's episodes then do not depend on its place in the call.
        """
        ...

    def close(self) -> None:
        """Stop all workers; idempotent."""
        ...


def combine_env_stats(stats: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Workers' map-cache stats (``MetaDriveEnv.runtime_stats``) added up: resets, hits, misses, mean reset times.

    Returns ``{}`` when no worker reports any (a backend without a map cache).
    """
    rows = [s for s in stats if s and s.get("resets")]
    if not rows:
        return {}
    hits, misses = sum(s["hits"] for s in rows), sum(s["misses"] for s in rows)
    hit_s = sum((s["reset_s_hit_mean"] or 0.0) * s["hits"] for s in rows)
    miss_s = sum((s["reset_s_miss_mean"] or 0.0) * s["misses"] for s in rows)
    return {"workers": len(rows), "resets": hits + misses, "hits": hits, "misses": misses,
            "hit_rate": hits / (hits + misses), "reset_s_mean": (hit_s + miss_s) / (hits + misses),
            "reset_s_hit_mean": hit_s / hits if hits else None, "reset_s_miss_mean": miss_s / misses if misses else None,
            "cached_maps": [s["cached_maps"] for s in rows], "map_cache": rows[0]["map_cache"]}


def pair_seeding(seed: CollectSeed, task_index: int, env_index: int) -> tuple[int, int, int] | None:
    """The seeding ``(seed, task index, env index)`` of env ``env_index`` of task ``task_index`` in a collection.

    One seed for the call gives ``(seed, task_index, env_index)``: a task's reset seeds depend on its
    place among the call's tasks. One seed per task gives ``(seed[task_index], 0, env_index)``: the
    same task with the same seed drives the same episodes whichever tasks share the call (the
    adaptation evaluator's fixed scenarios, whose streams are batched differently per rule).
    """
    if seed is None:
        return None
    if isinstance(seed, (int, np.integer)):
        return int(seed), task_index, env_index
    if not 0 <= task_index < len(seed):
        raise ValueError(f"collect seed: {len(seed)} per-task seeds given, task {task_index} has none")
    return int(seed[task_index]), 0, env_index


def reset_seed(seed: int, task_index: int, env_index: int, episode: int) -> int:
    """Deterministic reset seed of one episode of a seeded collection (fits in 31 bits)."""
    h = (seed * 1_000_003 + task_index * 10_007 + env_index * 101 + episode) * 2654435761
    return int(h % (2**31 - 1))


def episode_record(info: dict[str, Any], task: DrivingTask) -> dict[str, Any]:
    """The metrics of a finished episode, from the final step's ``info`` (see ``envs/base.py``)."""
    rec = {k: info.get(k) for k in ("success", "collision", "off_road", "route_completion", "episode_reward",
                                     "episode_length", "mean_speed_kmh", *LANE_KEYS, "map_seed")}
    rec["task"] = task.name
    rec["terms"] = info.get("episode_terms", {})
    return rec


def assemble(task: DrivingTask, obs: list, acts: list, rews: list, terms: list, truncs: list,
             extras: list[dict[str, np.ndarray]], last_obs: np.ndarray,
             finals: dict[tuple[int, int], np.ndarray], episodes: list[dict]) -> Segment:
    """Stack per-step lists (each row: (E, ...)) into a time-major :class:`Segment`."""
    keys = extras[0].keys() if extras else []
    return Segment(task=task, obs=np.stack(obs), actions=np.stack(acts).astype(np.float32),
                   rewards=np.asarray(rews, np.float32), terminated=np.asarray(terms, bool),
                   truncated=np.asarray(truncs, bool), last_obs=last_obs, final_obs=finals,
                   extras={k: np.stack([e[k] for e in extras]) for k in keys}, episodes=episodes)


def merge_envs(segs: list[Segment]) -> Segment:
    """Concatenate segments of one task along the env axis."""
    return _concat(segs, axis=1)


def join_in_time(segs: Sequence[Segment]) -> Segment:
    """Consecutive segments of the same envs (a continuing stream, ``reset=False``) as one, joined in time.

    A segment's ``last_obs`` is the next one's first observation, so the joined segment
    bootstraps only where the last one ends; final observations keep their steps.
    """
    return _concat(segs, axis=0)


def _concat(segs: Sequence[Segment], axis: int) -> Segment:
    """Segments of one task concatenated along time (``axis`` 0) or envs (1)."""
    if len(segs) == 1:
        return segs[0]
    finals: dict[tuple[int, int], np.ndarray] = {}
    offset = 0
    for s in segs:
        for (t, e), v in s.final_obs.items():
            finals[(t + offset, e) if axis == 0 else (t, e + offset)] = v
        offset += s.obs.shape[axis]
    last = segs[-1].last_obs if axis == 0 else np.concatenate([s.last_obs for s in segs], 0)
    return Segment(task=segs[0].task, obs=np.concatenate([s.obs for s in segs], axis),
                   actions=np.concatenate([s.actions for s in segs], axis),
                   rewards=np.concatenate([s.rewards for s in segs], axis),
                   terminated=np.concatenate([s.terminated for s in segs], axis),
                   truncated=np.concatenate([s.truncated for s in segs], axis),
                   last_obs=last, final_obs=finals,
                   extras={k: np.concatenate([s.extras[k] for s in segs], axis) for k in segs[0].extras},
                   episodes=[ep for s in segs for ep in s.episodes])
