"""An in-process sampler: envs live in this process. For tests, debugging and the ``point`` backend.

MetaDrive allows one engine per process, so for MetaDrive use the worker-process sampler
(``adaptdrive.sampling.workers``); this one refuses more than one MetaDrive env.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from adaptdrive.envs.base import EnvConfig, make_env
from adaptdrive.errors import ConfigError
from adaptdrive.sampling.base import (
    ActFn,
    CollectSeed,
    Segment,
    assemble,
    episode_record,
    merge_envs,
    pair_seeding,
    reset_seed,
)
from adaptdrive.tasks import DrivingTask


class EnvSlot:
    """One env with its current task, observation and seed counter."""

    def __init__(self, env: Any, seed: int) -> None:
        self.env = env
        self.task: DrivingTask | None = None
        self.obs: np.ndarray | None = None
        self.seed = seed
        self.episodes = 0  # episodes of unseeded collections: a seeded one does not move this counter
        self.seeding: tuple[int, int, int] | None = None  # (collect seed, task index, env index)
        self.local_episodes = 0

    def next_seed(self) -> int:
        """Reset seed of the next episode (seeded collection, or the slot's own counter)."""
        if self.seeding is not None:
            s = reset_seed(*self.seeding, self.local_episodes)
        else:
            s = reset_seed(self.seed, 0, 0, self.episodes)
            self.episodes += 1
        self.local_episodes += 1
        return s

    def begin(self, seeding: tuple[int, int, int] | None) -> None:
        """Start a collection: seeded (collect seed, task index, env index) or not."""
        self.seeding = seeding
        self.local_episodes = 0

    def ensure(self, task: DrivingTask, reset: bool) -> np.ndarray:
        """Put the env on ``task``; reset when the task changed or ``reset`` is asked."""
        if reset or self.obs is None or self.task is None or self.task != task:
            if self.task is None or self.task != task:
                self.env.set_task(task)
                self.task = task
            self.obs, _ = self.env.reset(seed=self.next_seed())
        return self.obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict, np.ndarray | None]:
        """Step; on episode end reset and return the true final obs separately."""
        obs, r, term, trunc, info = self.env.step(np.clip(action, -1.0, 1.0))
        final = None
        if term or trunc:
            final = obs
            obs, _ = self.env.reset(seed=self.next_seed())
        self.obs = obs
        return obs, float(r), bool(term), bool(trunc), info, final


class InlineSampler:
    """All envs in this process, stepped in lockstep with one batched ``act`` call per step."""

    def __init__(self, env_cfg: EnvConfig, num_envs: int = 2, seed: int = 0) -> None:
        if env_cfg.backend == "metadrive" and num_envs > 1:
            raise ConfigError("sampler.num_workers", num_envs,
                              "the in-process sampler allows one MetaDrive env (one engine per process); "
                              "use sampler.kind: process")
        self.env_cfg = env_cfg
        self.num_envs = num_envs
        self.slots = [EnvSlot(make_env(env_cfg, i), seed * 1000 + i) for i in range(num_envs)]

    def collect(self, act: ActFn, tasks: Sequence[DrivingTask], steps: int,
                envs_per_task: int = 1, reset: bool = True, seed: CollectSeed = None) -> list[Segment]:
        """See :meth:`adaptdrive.sampling.base.Sampler.collect`; tasks are run in waves of ``num_envs``."""
        pairs = [(ti, k) for ti in range(len(tasks)) for k in range(envs_per_task)]
        per_task: dict[int, list[Segment]] = {ti: [] for ti in range(len(tasks))}
        for start in range(0, len(pairs), self.num_envs):
            wave = pairs[start:start + self.num_envs]
            for slot, (ti, k) in zip(self.slots, wave, strict=False):
                slot.begin(pair_seeding(seed, ti, k))
            for seg_ti, seg in self._run_wave(act, tasks, wave, steps, reset):
                per_task[seg_ti].append(seg)
        return [merge_envs(per_task[ti]) for ti in range(len(tasks))]

    def _run_wave(self, act: ActFn, tasks: Sequence[DrivingTask], wave: list[tuple[int, int]], steps: int,
                  reset: bool) -> list[tuple[int, Segment]]:
        slots = self.slots[: len(wave)]
        cur = np.stack([s.ensure(tasks[ti], reset) for s, (ti, _) in zip(slots, wave, strict=True)])
        task_ids = np.array([ti for ti, _ in wave])
        rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "term", "trunc", "extra")}
        finals: dict[tuple[int, int], np.ndarray] = {}
        episodes: list[list[dict]] = [[] for _ in wave]
        for t in range(steps):
            actions, extra = act(cur, task_ids)
            rows["obs"].append(cur)
            out = [s.step(a) for s, a in zip(slots, actions, strict=True)]
            cur = np.stack([o[0] for o in out])
            rows["act"].append(actions)
            rows["rew"].append([o[1] for o in out])
            rows["term"].append([o[2] for o in out])
            rows["trunc"].append([o[3] for o in out])
            rows["extra"].append(extra)
            for e, o in enumerate(out):
                if o[5] is not None:
                    finals[(t, e)] = o[5]
                    episodes[e].append(episode_record(o[4], tasks[wave[e][0]]))
        result = []
        for e, (ti, _) in enumerate(wave):
            seg = assemble(tasks[ti], [x[e: e + 1] for x in rows["obs"]], [x[e: e + 1] for x in rows["act"]],
                           [x[e: e + 1] for x in rows["rew"]], [x[e: e + 1] for x in rows["term"]],
                           [x[e: e + 1] for x in rows["trunc"]],
                           [{k: v[e: e + 1] for k, v in x.items()} for x in rows["extra"]],
                           cur[e: e + 1], {(t, 0): v for (t, ee), v in finals.items() if ee == e}, episodes[e])
            result.append((ti, seg))
        return result

    def env_stats(self) -> list[dict[str, Any]]:
        """Each env's ``runtime_stats()`` (MetaDrive: map-cache hits, reset times; ``{}`` where none)."""
        return [dict(getattr(s.env, "runtime_stats", dict)()) for s in self.slots]

    def close(self) -> None:
        for s in self.slots:
            s.env.close()
        self.slots = []
