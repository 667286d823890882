"""adaptdrive's driving env as a plain gymnasium env, for other RL libraries (SB3, CleanRL, RLlib).

:func:`make_gym_env` builds one backend env (:func:`adaptdrive.envs.base.make_env`) and wraps it
so that every ``reset`` puts it on a task drawn from a task list -- multi-task RL over the seen
tasks, conditions changing between episodes. Reward, episode end, observation and ``info`` are
the backend's own (the same as adaptdrive's learners get).

MetaDrive allows one engine per process: build each env inside its own worker process, e.g.::

    from stable_baselines3.common.vec_env import SubprocVecEnv
    from adaptdrive import make_gym_env

    venv = SubprocVecEnv([lambda i=i: make_gym_env("urban", env={"observation": "state"}, seed=i,
                                                    worker_index=i) for i in range(2)],
                         start_method="forkserver")
"""

from __future__ import annotations

from typing import Any, Literal, Sequence

import gymnasium as gym
import numpy as np

from adaptdrive.envs.base import EnvConfig, make_env
from adaptdrive.errors import ConfigError
from adaptdrive.tasks import GROUPS, DrivingTask, load_taskset


class MultiTaskEnv(gym.Wrapper):
    """A backend env that draws its task at every reset (``random``) or cycles through them (``cycle``).

    ``reset(options={"task": task})`` uses that task instead; ``info['task']`` names the task.
    """

    def __init__(self, env: gym.Env, tasks: Sequence[DrivingTask], seed: int = 0,
                 schedule: Literal["random", "cycle"] = "random") -> None:
        super().__init__(env)
        if not tasks:
            raise ConfigError("tasks", [], "make_gym_env needs at least one task")
        if schedule not in ("random", "cycle"):
            raise ConfigError("schedule", schedule, "must be 'random' or 'cycle'")
        self.tasks = list(tasks)
        self.schedule = schedule
        self._rng = np.random.default_rng(seed)
        self._count = 0

    def next_task(self) -> DrivingTask:
        """The task of the next episode under the schedule."""
        if self.schedule == "cycle":
            task = self.tasks[self._count % len(self.tasks)]
        else:
            task = self.tasks[int(self._rng.integers(len(self.tasks)))]
        self._count += 1
        return task

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        task = (options or {}).get("task") or self.next_task()
        self.env.unwrapped.set_task(task)
        return self.env.reset(seed=seed)


def make_gym_env(tasks: str | Sequence[DrivingTask] = "urban", *, group: str = "seen",
                 env: EnvConfig | dict[str, Any] | None = None, seed: int = 0, worker_index: int = 0,
                 schedule: Literal["random", "cycle"] = "random") -> MultiTaskEnv:
    """A gymnasium env on adaptdrive's tasks: one backend env, a task drawn per episode.

    Args:
        tasks: a suite name (``urban``, ``point``, ...), a task YAML path, or a list of tasks.
        group: with a suite or file: which group's tasks to draw (one of :data:`adaptdrive.tasks.GROUPS`).
        env: the env config (an :class:`~adaptdrive.envs.base.EnvConfig` or a dict of its keys,
            e.g. ``{"observation": "state"}``); its backend defaults to the suite's.
        seed: seeds the task draws (resets are seeded by the caller, as usual in gymnasium).
        worker_index: the env's worker index (seeds backend-internal randomness).
        schedule: ``random`` (a uniform draw per episode) or ``cycle``.

    Raises:
        ConfigError: unknown suite or group, bad env keys, no tasks.
    """
    from adaptdrive.schema import from_dict

    if isinstance(tasks, str):
        taskset = load_taskset(tasks)
        if group not in GROUPS:
            raise ConfigError("group", group, "must be one of " + ", ".join(repr(g) for g in GROUPS))
        task_list = taskset.group(group)
        if not task_list:
            raise ConfigError("group", group, f"task set {taskset.name!r} has no {group} tasks")
        backend = taskset.backend
    else:
        task_list, backend = list(tasks), None
    if env is None or isinstance(env, dict):
        data = dict(env or {})
        if backend is not None:
            data.setdefault("backend", backend)
        cfg = from_dict(EnvConfig, data, "env")
    else:
        cfg = env
    return MultiTaskEnv(make_env(cfg, worker_index), task_list, seed=seed, schedule=schedule)
