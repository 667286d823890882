"""Evaluation episodes: the policy's mean action, no learning (and Meta-RL's after one inner step).

Training and adaptation log episodes of the *sampled* policy, whose noise hides what the policy
itself does; :func:`evaluate_policy` runs the mean action (the Gaussian's mean, clipped) for one
whole episode per (task, repeat). :func:`evaluate_adapted` is MAML's post-adaptation test on seen
tasks: one inner step (eq. 5-8) on a fresh segment of each task, then the mean-action episode of
theta'_i.

:func:`evaluate_episodes` runs one episode per concrete scenario (e.g. :func:`adaptdrive.tasks.distinct_draws`
of a held-out group: a hundred episodes on a hundred maps) at a bounded cost: the scenarios run
in rounds of as many as the sampler has envs, each round in chunks of ``chunk`` steps that
continue the same episodes (``reset=False``) until every episode of the round has ended, so a
round costs its longest episode (rounded up to a chunk), not the longest horizon of the group.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

from adaptdrive.config import InnerConfig
from adaptdrive.envs.base import LANE_KEYS
from adaptdrive.learn.common import derive_seeds, leaf_copies
from adaptdrive.learn.inner import inner_step, segment_tensors
from adaptdrive.learn.policy import Networks, Params, make_act_fn
from adaptdrive.sampling.base import ActFn, CollectSeed, Sampler, reset_seed
from adaptdrive.tasks import DrivingTask

#: Fields of an evaluation row taken from the episode record.
EPISODE_FIELDS = ("success", "collision", "off_road", "route_completion", "episode_reward", "episode_length",
                  "mean_speed_kmh", *LANE_KEYS, "map_seed")


def evaluate_policy(nets: Networks, thetas: Sequence[Params], sampler: Sampler, tasks: Sequence[DrivingTask], *,
                    seed: CollectSeed, episodes: int = 1) -> list[dict[str, Any]]:
    """One mean-action episode per (task, repeat) for each task's policy; returns one row per episode.

    Args:
        nets: the networks.
        thetas: the policy of each task (one per entry of ``tasks``; the same dict may repeat).
        sampler: any sampler (episodes run ``len(tasks) * episodes`` envs in waves).
        tasks: the tasks.
        seed: seeds the resets: one seed, or one per (task, repeat) run in task-major order (each
            run's episode then does not depend on which other runs share the call).
        episodes: episodes per task.

    Returns:
        Rows with ``task``, ``repeat`` and :data:`EPISODE_FIELDS` (``reward``, ``length`` so named).
    """
    runs = [(i, k) for i in range(len(tasks)) for k in range(episodes)]
    act = make_act_fn(nets, [thetas[i] for i, _ in runs], deterministic=True)
    return evaluate_act(act, sampler, tasks, seed=seed, episodes=episodes)


def evaluate_act(act: ActFn, sampler: Sampler, tasks: Sequence[DrivingTask], *, seed: CollectSeed,
                 episodes: int = 1) -> list[dict[str, Any]]:
    """:func:`evaluate_policy` for any actor function (e.g. another library's policy, for comparisons).

    ``act`` sees ``task_ids`` indexing the runs ``(task, repeat)`` in task-major order; it should
    return the deterministic (mean) action. Each run is one env reset on its task and stepped for
    the longest horizon of ``tasks``; the run's first episode is its row. ``seed``: one seed, or
    one per run (:func:`~adaptdrive.sampling.base.pair_seeding`).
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
    thetas = adapted_params(nets, theta, phi, sampler, tasks, inner, seed=seed)
    rows = evaluate_policy(nets, thetas, sampler, tasks, seed=derive_seeds(seed, inner.steps + 2)[inner.steps],
                           episodes=episodes)
    for r in rows:
        r["adapted"] = True
    return rows


def adapted_params(nets: Networks, theta: Params, phi: Params, sampler: Sampler, tasks: Sequence[DrivingTask],
                   inner: InnerConfig, *, seed: int) -> list[Params]:
    """theta'_i of each task: ``inner.steps`` inner steps (eq. 5-8) from (theta, phi), each on a fresh segment.

    The adaptation half of :func:`evaluate_adapted` (the same seeds), for evaluations that drive
    the adapted policies some other way (:func:`evaluate_episodes`).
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
    return [th for th, _ in cur]


def evaluate_episodes(make_act: Callable[[Sequence[int]], ActFn], sampler: Sampler,
                      scenarios: Sequence[DrivingTask], *, seed: int | Sequence[int],
                      chunk: int = 64) -> list[dict[str, Any]]:
    """One mean-action episode per scenario, in rounds of ``sampler.num_envs``, each round until all its episodes end.

    Args:
        make_act: ``make_act(indices)`` gives the actor of a round whose runs are the scenarios at
            ``indices`` (its ``task_ids`` index that list), e.g. ``lambda ix: make_act_fn(nets,
            [theta] * len(ix), deterministic=True)``.
        sampler: any sampler that continues an env's episode with ``reset=False`` when the same
            tasks come again in the same order (inline, process).
        scenarios: concrete tasks, one episode each (a scenario with a map pool draws its map).
        seed: seeds the resets (each chunk's collection is seeded; later chunks only continue). One
            seed: a round's reset seeds follow from it and the round's place, so samplers of the
            same width (``num_envs``) drive the same episodes. One seed per scenario: each
            scenario's episode follows from its own seed alone, wherever it falls in the rounds.
        chunk: env steps per collection inside a round.

    Returns:
        One row per scenario, in order: ``task``, ``episode`` (its index) and :data:`EPISODE_FIELDS`
        (``reward``, ``length`` so named).
    """
    if not isinstance(seed, (int, np.integer)) and len(seed) != len(scenarios):
        raise ValueError(f"evaluate_episodes: {len(seed)} seeds for {len(scenarios)} scenarios (one each, or one int)")
    width = max(1, int(getattr(sampler, "num_envs", 1)))
    rows: list[dict[str, Any]] = []
    for start in range(0, len(scenarios), width):
        idx = list(range(start, min(len(scenarios), start + width)))
        tasks = [scenarios[i] for i in idx]
        act = make_act(idx)
        first: dict[int, dict[str, Any]] = {}
        cap, done = max(int(t.horizon) for t in tasks), 0
        while len(first) < len(idx) and done < cap:
            steps = min(chunk, cap - done)
            # seeded throughout: a continuing chunk moves no unseeded reset counter of the sampler
            round_seed = (reset_seed(seed, start, done, 7) if isinstance(seed, (int, np.integer))
                          else [reset_seed(int(seed[i]), 0, done, 7) for i in idx])
            segs = sampler.collect(act, tasks, steps, envs_per_task=1, reset=done == 0, seed=round_seed)
            for j, seg in enumerate(segs):
                if j not in first and seg.episodes:
                    first[j] = seg.episodes[0]
            done += steps
        for j, i in enumerate(idx):
            ep = first.get(j, {})
            row = {"task": scenarios[i].name, "episode": i, **{f: ep.get(f) for f in EPISODE_FIELDS}}
            row["reward"], row["length"] = row.pop("episode_reward"), row.pop("episode_length")
            rows.append(row)
    return rows


def group_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """:func:`summarise` of a group's evaluation rows with the success rate's 95 % interval and the maps driven."""
    wins = sum(bool(r.get("success")) for r in rows)
    return {**summarise(rows), "success_interval": list(proportion_interval(wins, len(rows))),
            "maps": len({r.get("map_seed") for r in rows})}


def proportion_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a proportion ``successes / n``; (0, 1) when ``n`` is 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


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
