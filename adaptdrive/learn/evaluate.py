"""Evaluation episodes: the policy's mean action, no learning (and Meta-RL's after one inner step).

Training and adaptation log episodes of the *sampled* policy, whose noise hides what the policy
itself does; :func:`evaluate_policy` runs the mean action (the Gaussian's mean, clipped) for one
whole episode per (task, repeat). :func:`evaluate_adapted` is MAML's post-adaptation test on seen
tasks: one inner step (eq. 5-8) on a fresh segment of each task, then the mean-action episode of
theta'_i.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from adaptdrive.config import InnerConfig
from adaptdrive.envs.base import LANE_KEYS
from adaptdrive.learn.common import derive_seeds, leaf_copies
from adaptdrive.learn.inner import inner_step, segment_tensors
from adaptdrive.learn.policy import Networks, Params, make_act_fn
from adaptdrive.sampling.base import ActFn, Sampler
from adaptdrive.tasks import DrivingTask

#: Fields of an evaluation row taken from the episode record.
EPISODE_FIELDS = ("success", "collision", "off_road", "route_completion", "episode_reward", "episode_length",
                  "mean_speed_kmh", *LANE_KEYS, "map_seed")


def evaluate_policy(nets: Networks, thetas: Sequence[Params], sampler: Sampler, tasks: Sequence[DrivingTask], *,
                    seed: int, episodes: int = 1) -> list[dict[str, Any]]:
    """One mean-action episode per (task, repeat) for each task's policy; returns one row per episode.

    Args:
        nets: the networks.
        thetas: the policy of each task (one per entry of ``tasks``; the same dict may repeat).
        sampler: any sampler (episodes run ``len(tasks) * episodes`` envs in waves).
        tasks: the tasks.
        seed: seeds the resets.
        episodes: episodes per task.

    Returns:
        Rows with ``task``, ``repeat`` and :data:`EPISODE_FIELDS` (``reward``, ``length`` so named).
    """
    runs = [(i, k) for i in range(len(tasks)) for k in range(episodes)]
    act = make_act_fn(nets, [thetas[i] for i, _ in runs], deterministic=True)
    return evaluate_act(act, sampler, tasks, seed=seed, episodes=episodes)


def evaluate_act(act: ActFn, sampler: Sampler, tasks: Sequence[DrivingTask], *, seed: int,
                 episodes: int = 1) -> list[dict[str, Any]]:
    """:func:`evaluate_policy` for any actor function (e.g. another library's policy, for comparisons).

    ``act`` sees ``task_ids`` indexing the runs ``(task, repeat)`` in task-major order; it should
    return the deterministic (mean) action. Each run is one env reset on its task and stepped for
    the longest horizon of ``tasks``; the run's first episode is its row.
    """
    runs = [(i, k) for i in range(len(tasks)) for k in range(episodes)]
    horizon = max(int(t.horizon) for t in tasks)
    segs = sampler.collect(act, [tasks[i] for i, _ in runs], horizon, envs_per_task=1, reset=True, seed=seed)
    rows = []
    for (i, k), seg in zip(runs, segs, strict=True):
        ep = seg.episodes[0] if seg.episodes else {}
        row = {"task": tasks[i].name, "repeat": k, **{f: ep.get(f) for f in EPISODE_FIELDS}}
        row["reward"], row["length"] = row.pop("episode_reward"), row.pop("episode_length")
        rows.append(row)
    return rows


def evaluate_adapted(nets: Networks, theta: Params, phi: Params, sampler: Sampler, tasks: Sequence[DrivingTask],
                     inner: InnerConfig, *, seed: int, episodes: int = 1) -> list[dict[str, Any]]:
    """Post-adaptation evaluation: ``inner.steps`` inner steps per task from (theta, phi), then mean-action episodes.

    Each inner step uses a fresh segment of ``inner.segment_steps`` sampled steps per task, as in
    meta-training (:class:`~adaptdrive.learn.meta.MetaLearner`); the adapted theta'_i then drives
    :func:`evaluate_policy`. Rows carry ``adapted: True``.
    """
    import torch

    seeds = derive_seeds(seed, inner.steps + 2)
    gen = torch.Generator(device=nets.device)
    gen.manual_seed(seeds[-1])
    cur = [(theta, phi) for _ in tasks]
    for step in range(inner.steps):
        act = make_act_fn(nets, [th for th, _ in cur], generator=gen)
        segs = sampler.collect(act, list(tasks), inner.segment_steps, envs_per_task=1, seed=seeds[step])
        nxt = []
        for (th, ph), s in zip(cur, segs, strict=True):
            res = inner_step(nets, leaf_copies(th), leaf_copies(ph), segment_tensors(s, nets), inner)
            nxt.append(({k: v.detach() for k, v in res.theta.items()}, {k: v.detach() for k, v in res.phi.items()}))
        cur = nxt
    rows = evaluate_policy(nets, [th for th, _ in cur], sampler, tasks, seed=seeds[inner.steps], episodes=episodes)
    for r in rows:
        r["adapted"] = True
    return rows


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Success rate, route completion, reward, how episodes ended and lane discipline, over evaluation rows.

    Lane discipline: the mean fraction of steps in the opposite lane, on the centre line and on
    the sidewalk (or its edge line), and ``clean_success_rate`` (arrived, no collision, at most
    5 % of the steps over the centre line; ``envs/base.py: LANE_KEYS``). Rows without these keys
    (runs from before they existed) leave them out.
    """
    if not rows:
        return {}

    def mean(key: str) -> float:
        return float(np.mean([float(r.get(key) or 0.0) for r in rows]))

    out = {"success_rate": mean("success"), "route_completion": mean("route_completion"),
           "reward": mean("reward"), "collision_rate": mean("collision"), "off_road_rate": mean("off_road"),
           "mean_speed_kmh": mean("mean_speed_kmh"), "episodes": float(len(rows))}
    if all(r.get("clean_success") is not None for r in rows):
        out.update({k: mean(k) for k in ("opposite_lane_fraction", "centre_line_fraction", "sidewalk_fraction")})
        out["clean_success_rate"] = mean("clean_success")
    return out
