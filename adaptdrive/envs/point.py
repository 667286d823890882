"""``point``: a tiny, fast, dependency-free driving backend with the full env contract.

A car (position, heading, speed) on a 60 m x 60 m plane drives toward a target that the
observation does *not* show: the task's route kind and map seed place it (straight ahead, or
after a left or right turn), so a policy must adapt to each task from reward alone, as in the 2D
navigation tasks of MAML. Vehicle characteristics change the dynamics (engine force -> acceleration,
max steering -> turn rate, tyre friction -> how much steering takes effect), weather wetness lowers
friction. Leaving the arena is "off road" (terminates, counts as a collision).

It exists for tests, smoke runs and learning checks that must run in seconds; it is not a
driving simulator. Observation: (2 + frame_stack, H, W) uint8 top-down raster: channel 0 the
drivable arena, channel 1 the past positions (and the speed bar), then the last ``frame_stack``
ego positions; or with ``EnvConfig.observation = 'state'`` the vector (x, y) / arena scaled to
[0, 1], (cos, sin) of the heading scaled to [0, 1], speed / max speed.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from adaptdrive.envs.base import (
    EnvConfig,
    EpisodeTracker,
    StateHistory,
    StepEvents,
    action_space,
    draw_speed_bar,
    observation_space,
    time_limit_ends,
)
from adaptdrive.tasks import DrivingTask, draw_scenario, episode_horizon

ARENA = 30.0  # half side in metres
DT = 0.1
MAX_SPEED = 12.0  # m/s


def _target(task: DrivingTask) -> np.ndarray:
    """Target position of a task: a hidden function of route kind and map seed."""
    rng = np.random.default_rng(task.map.seed)
    dist = task.route.length or 20.0
    base = {"straight": 0.0, "left": math.pi / 2, "right": -math.pi / 2}.get(task.route.kind)
    if base is None:
        base = rng.uniform(-math.pi * 0.75, math.pi * 0.75)
    angle = base * 0.5 + rng.normal(0, 0.15)
    return np.array([math.cos(angle), math.sin(angle)]) * min(dist, ARENA * 0.9)


class PointDriveEnv(gym.Env):
    """Point-car driving toward a hidden, task-dependent target (see module docstring)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, cfg: EnvConfig | None = None, worker_index: int = 0) -> None:
        self.cfg = cfg or EnvConfig(backend="point")
        self.observation_space = observation_space(self.cfg)
        self.action_space = action_space()
        self.tracker = EpisodeTracker(self.cfg.reward)
        self._history = StateHistory(self.cfg)
        self.task = DrivingTask(name="point-default")
        self.episode_task = self.task  # the task, or the episode's draw from its map pool
        self.horizon = self.task.horizon
        self._np_random = np.random.default_rng(worker_index)
        self._frames: list[tuple[int, int]] = []
        self._trail = np.zeros((self.cfg.obs_size, self.cfg.obs_size), np.uint8)
        self.pos = np.zeros(2)
        self.heading = 0.0
        self.speed = 0.0
        self.t = 0

    # ------------------------------------------------------------------ task
    def set_task(self, task: DrivingTask) -> None:
        """Use ``task`` from the next reset on."""
        self.task = task

    def get_task(self) -> DrivingTask:
        return self.task

    def task_fields(self) -> dict[str, str]:
        """How each task field is realised here."""
        return {"map": "approx", "route": "approx", "traffic": "refused", "weather": "approx",
                "vehicle": "approx", "horizon": "exact"}

    # ------------------------------------------------------------------ dynamics
    def _params(self) -> tuple[float, float, float]:
        v = self.episode_task.vehicle
        wet = self.episode_task.weather.resolved()["wetness"] / 100.0
        accel = 4.0 * (v.engine_force or 800.0) / 800.0 * (1100.0 / (v.mass or 1100.0))
        steer = math.radians(v.max_steering or 40.0)
        grip = min(1.0, (v.tyre_friction or 0.9) / 0.9) * (1.0 - 0.5 * wet)
        return accel, steer, grip

    def _events(self) -> StepEvents:
        d = float(np.linalg.norm(self.target - self.pos))
        off = bool(np.any(np.abs(self.pos) > ARENA))
        arrived = d < 2.0
        return StepEvents(distance_to_target=d, speed_kmh=self.speed * 3.6, collision_damage=1000.0 * off,
                          arrived=arrived, collided=off, off_road=off,
                          route_completion=float(np.clip(1 - d / self.start_dist, 0, 1)))

    def _px(self) -> tuple[int, int]:
        n = self.cfg.obs_size
        x = int(np.clip((self.pos[0] + ARENA) / (2 * ARENA) * (n - 1), 0, n - 1))
        y = int(np.clip((ARENA - self.pos[1]) / (2 * ARENA) * (n - 1), 0, n - 1))
        return y, x

    def _state(self) -> np.ndarray:
        p = np.clip(self.pos / ARENA, -1.0, 1.0)
        h = np.array([math.cos(self.heading), math.sin(self.heading)])
        return np.concatenate([(p + 1.0) / 2.0, (h + 1.0) / 2.0, [self.speed / MAX_SPEED]]).astype(np.float32)

    def _obs(self) -> np.ndarray:
        if self.cfg.observation == "state":
            return self._state()
        n = self.cfg.obs_size
        obs = np.zeros(self.cfg.obs_shape, np.uint8)
        obs[0, 1:-1, 1:-1] = 255
        obs[1] = self._trail
        for k, (y, x) in enumerate(self._frames[-self.cfg.frame_stack:][::-1]):
            obs[2 + k, max(0, y - 1): y + 2, max(0, x - 1): x + 2] = 255
        if n and self.cfg.perception_effects:
            fog = self.task.weather.resolved()["fog_density"] / 100.0
            if fog > 0:
                obs[0] = (obs[0] * (1 - 0.6 * fog)).astype(np.uint8)
        if self.cfg.speed_bar:
            draw_speed_bar(obs, self.speed * 3.6)
        return obs

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        if self.task.map.pool is not None:  # a map pool: the episode's map seed (its target) drawn from the seed
            drawn = seed if seed is not None else int(self._np_random.integers(0, 2**31 - 1))
            self.episode_task = draw_scenario(self.task, drawn)
        else:
            self.episode_task = self.task
        self.target = _target(self.episode_task)
        self.pos = self._np_random.normal(0, 0.5, 2)
        self.heading = float(self._np_random.normal(0, 0.1))
        self.speed = 0.0
        self.t = 0
        self.start_dist = float(np.linalg.norm(self.target - self.pos))
        self.horizon = episode_horizon(self.episode_task, self.start_dist)
        self._trail = np.zeros((self.cfg.obs_size, self.cfg.obs_size), np.uint8)
        self._frames = [self._px()]
        info = self.tracker.reset(self._events())
        info["task"] = self.task.name
        info["task_fields"] = self.task_fields()
        info["map_seed"], info["horizon"] = int(self.episode_task.map.seed), self.horizon
        return self._history.reset(self._obs(), self.horizon), info

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), -1, 1)
        accel, steer, grip = self._params()
        self.speed = float(np.clip(self.speed + DT * accel * a[1] - DT * 0.3 * self.speed, 0.0, MAX_SPEED))
        self.heading += DT * self.speed * math.tan(steer * a[0]) / 2.5 * grip
        self.pos = self.pos + DT * self.speed * np.array([math.cos(self.heading), math.sin(self.heading)])
        self.t += 1
        y, x = self._px()
        self._trail[y, x] = 255
        self._frames.append((y, x))
        self._frames = self._frames[-self.cfg.frame_stack:]
        ev = self._events()
        r, info = self.tracker.step(ev)
        terminated, truncated = time_limit_ends(self.cfg, bool(ev.arrived or ev.collided), self.t, self.horizon)
        info["task"], info["map_seed"] = self.task.name, int(self.episode_task.map.seed)
        return self._history.step(self._obs()), r, terminated, truncated, info

    def render(self) -> np.ndarray:
        obs = self._obs() if self.cfg.observation == "topdown" else np.zeros((3, 8, 8), np.uint8)
        return np.stack([obs[0], obs[1], obs[2]], -1)
