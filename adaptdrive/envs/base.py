"""The contract every driving backend keeps.

A backend is a real :class:`gymnasium.Env`:

* ``observation_space`` (``EnvConfig.observation``):

  - ``topdown`` (default): ``Box(0, 255, (C, H, W), uint8)``, the top-down semantic view
    (C = 2 + frame_stack: road with the route drawn in, past ego positions, traffic frames),
    H = W = ``EnvConfig.obs_size`` (64 or 84). With ``EnvConfig.speed_bar`` the ego's own speed
    is drawn into the past-positions channel (:func:`draw_speed_bar`): the raster alone shows no
    speed otherwise.
  - ``state``: ``Box(0, 1, (D,), float32)``, a state vector (MetaDrive: its 259-d lidar/state
    observation; ``point``: position, heading, speed). :data:`STATE_DIMS` gives D per backend;
    CARLA has none and refuses it. With ``EnvConfig.state_history`` K > 0 the ego entries of the K
    previous observations follow (:class:`StateHistory`): D + K x :data:`STATE_EGO` entries.
* ``action_space``: ``Box(-1, 1, (2,), float32)``: steering and throttle/brake.
* ``reset(*, seed=None, options=None) -> (obs, info)``; ``step(a) -> (obs, r, terminated,
  truncated, info)``. ``terminated``: target reached, collision or (``EnvConfig.terminate_off_road``) off road.
  ``truncated``: the task's horizon (never both).
* ``set_task(task)``: re-configure for a :class:`~adaptdrive.tasks.DrivingTask`; takes effect at
  the next ``reset``. ``get_task()`` returns it.
* The reward is :func:`adaptdrive.envs.reward.reward` of the backend's :class:`StepEvents`.
* ``info`` carries :data:`INFO_KEYS` at every step, each reward term as ``reward/<term>``, and
  at reset ``task_fields``: which task fields were honoured ``exact``, ``approx`` or ``refused``.

Backends are built by :func:`make_env` from a backend name and an :class:`EnvConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Literal

import gymnasium as gym
import numpy as np

from adaptdrive.envs.reward import TERMS, RewardWeights, reward
from adaptdrive.errors import ConfigError
from adaptdrive.schema import field

#: Lane discipline of the episode so far, as the CARLA leaderboard reports infractions: the fraction of
#: steps in a lane of the opposite direction, on the centre line, on the sidewalk or its edge line, and
#: ``clean_success`` (see :data:`CLEAN_MAX_OVER_CENTRE`).
LANE_KEYS = ("opposite_lane_fraction", "centre_line_fraction", "sidewalk_fraction", "clean_success")
#: A success is *clean* when at most this fraction of its steps were over the centre line (on it or beyond it).
CLEAN_MAX_OVER_CENTRE = 0.05

#: Keys every backend puts in ``info`` at every step (episode metrics for the reports).
INFO_KEYS = ("success", "collision", "off_road", "route_completion", "speed_kmh", "distance_to_target",
             "episode_reward", "episode_length", "mean_speed_kmh", *LANE_KEYS)

BACKENDS = ("metadrive", "carla", "point")

#: Length D of the ``state`` observation per backend (CARLA has none).
STATE_DIMS = {"metadrive": 259, "point": 5}
#: How many leading entries of the state vector describe the ego itself (MetaDrive: distances to the left and
#: right road edge, heading error, speed, steering, the last action's two entries, yaw rate, lane offset;
#: ``point``: all of it). :class:`StateHistory` keeps these of the previous steps.
STATE_EGO = {"metadrive": 9, "point": 5}
#: Speed at which the speed bar spans the whole view width (km/h).
SPEED_BAR_FULL_KMH = 80.0
#: Rows of the speed bar, at the bottom of the past-positions channel.
SPEED_BAR_ROWS = 2


@dataclass
class StepEvents:
    """Backend-neutral facts about the ego vehicle after a step, from which the reward is made."""

    distance_to_target: float = 0.0
    speed_kmh: float = 0.0
    collision_damage: float = 0.0  # cumulative over the episode
    sidewalk_overlap: float = 0.0  # fraction of the car's footprint on the sidewalk, 0..1
    opposite_overlap: float = 0.0  # fraction in the opposite lane, 0..1
    arrived: bool = False
    collided: bool = False
    off_road: bool = False
    route_completion: float = 0.0

    def ends_episode(self, terminate_off_road: bool = True) -> bool:
        """Whether these events terminate the episode: target reached, collision, off road (optional)."""
        return bool(self.arrived or self.collided or (terminate_off_road and self.off_road))


@dataclass
class CarlaServer:
    """One CARLA server (host and port)."""

    host: str = field("127.0.0.1", doc="CARLA server host")
    port: int = field(2000, doc="CARLA server RPC port", ge=1, le=65535)


@dataclass
class EnvConfig:
    """How environments are built (shared by all tasks of a run)."""

    backend: Literal["metadrive", "carla", "point"] = field("metadrive", doc="simulator backend")
    observation: Literal["topdown", "state"] = field(
        "topdown", doc="topdown: the top-down semantic raster (CNN); state: the backend's state vector (MLP; "
                       "MetaDrive: 259-d lidar/state; not on carla)")
    speed_bar: bool = field(True, doc="topdown: draw the ego's speed as a bar in the past-positions channel")
    terminate_off_road: bool = field(True, doc="end the episode when the car leaves the road (paper: only at the "
                                               "target or on a collision; see docs/architecture.md 'Observations, episode end and reward')")
    obs_size: Literal[64, 84] = field(64, doc="top-down observation side in pixels")
    frame_stack: int = field(3, doc="number of traffic frames stacked in the observation", ge=1, le=8)
    top_down_distance: float = field(30.0, doc="top-down view: metres from the ego to the view's edge (MetaDrive's 'distance' is a radius: "
                                                      "30 m gives a view about 60 m across)", gt=5, le=200)
    raster: Literal["metadrive", "adaptdrive"] = field(
        "metadrive", doc="which top-down renderer (MetaDrive backend): metadrive (its pygame TopDownMultiChannel) or "
                         "adaptdrive (the same view with numpy + OpenCV, adaptdrive/envs/md_raster.py; faster)")
    reward: RewardWeights = field(doc="reward weights", factory=RewardWeights)
    perception_effects: bool = field(True, doc="approximate weather/lighting on the top-down view (fog, night, rain)")
    map_cache: int = field(16, doc="MetaDrive: generated maps a worker keeps besides its current one, least recently "
                                   "used dropped first (each about 4-6 MB; see docs/metadrive.md)", ge=0, le=4096)
    success_on_route_completion: float = field(0.95, doc="route completion at which an episode counts as arrived", gt=0, le=1)
    carla_servers: list[CarlaServer] = field(doc="CARLA servers, one per worker (CARLA backend)",
                                             factory=lambda: [CarlaServer()])
    carla_timeout: float = field(10.0, doc="seconds to wait for a CARLA server before failing", gt=0, le=600)
    carla_tm_port: int = field(8000, doc="CARLA Traffic Manager port", ge=1, le=65535)
    carla_camera: bool = field(False, doc="CARLA: add an RGB camera observation under info['rgb']")
    state_history: int = field(0, doc="state: append the ego entries (speed, steering, last action, yaw rate, lane "
                                      "position; envs/base.py STATE_EGO) of the K previous steps, so the policy "
                                      "can tell the car's response to its actions (grip, mass, steering) while it "
                                      "drives (0: none; docs/architecture.md 'Observations')", ge=0, le=16)
    state_stack: int = field(0, doc="state: append the whole state vector (lidar and navigation included) of the K "
                                    "previous steps, so the policy sees how the traffic around it moves (the lidar "
                                    "of one step shows where other vehicles are, not where they go; 0: none)",
                             ge=0, le=4)
    time_feature: bool = field(False, doc="state: append the fraction of the episode's step limit still left (1 at "
                                          "reset, 0 at the limit), so the policy and the critic know how much time "
                                          "the route has left (Pardo et al. 2018; docs/architecture.md 'Observations')")
    time_limit: Literal["bootstrap", "terminal"] = field(
        "bootstrap", doc="what the step limit is to the learner: bootstrap (the episode is truncated, the critic's "
                         "value continues past it: the limit is not part of the task) or terminal (the episode "
                         "terminates there with no value after it: the limit is part of the task, so a driver too "
                         "slow for it loses the progress and the success it did not reach; needs time_feature)")

    def validate(self, path: str = "env") -> None:
        """Cross-field checks: ``state_history`` needs the ``state`` observation.

        Raises:
            ConfigError: naming the offending key.
        """
        if self.state_history and self.observation != "state":
            raise ConfigError(f"{path}.state_history", self.state_history,
                              "needs env.observation: state (the history is of the state vector's ego entries); "
                              "use 0 with env.observation: topdown")
        if self.state_stack and self.observation != "state":
            raise ConfigError(f"{path}.state_stack", self.state_stack,
                              "needs env.observation: state (the top-down view stacks its own traffic frames: "
                              "env.frame_stack)")
        if self.time_feature and self.observation != "state":
            raise ConfigError(f"{path}.time_feature", self.time_feature,
                              "needs env.observation: state (the feature is appended to the state vector); "
                              "use false with env.observation: topdown")
        if self.time_limit == "terminal" and not self.time_feature:
            raise ConfigError(f"{path}.time_limit", self.time_limit,
                              "needs env.time_feature: true (a limit the observation does not show cannot be "
                              "a terminal the critic predicts); use bootstrap, or set env.time_feature: true")

    @property
    def state_dim(self) -> int:
        """D of the backend's own state vector, before :attr:`state_history` (:data:`STATE_DIMS`).

        Raises:
            ConfigError: a backend without a state vector (CARLA).
        """
        if self.backend not in STATE_DIMS:
            raise ConfigError("env.observation", "state",
                              f"the {self.backend} backend has no state vector; use env.observation: topdown "
                              f"(state is available on: {', '.join(STATE_DIMS)})")
        return STATE_DIMS[self.backend]

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """(C, H, W) of the top-down observation, or (D,) of the state vector.

        Raises:
            ConfigError: the ``state`` observation on a backend that has none (CARLA).
        """
        if self.observation == "state":
            return (self.state_dim * (1 + self.state_stack) + self.state_history * STATE_EGO[self.backend]
                    + int(self.time_feature),)
        return (2 + self.frame_stack, self.obs_size, self.obs_size)

    @property
    def obs_dtype(self) -> type:
        """Numpy dtype of the observation: uint8 (topdown) or float32 (state)."""
        return np.float32 if self.observation == "state" else np.uint8


def observation_space(cfg: EnvConfig) -> gym.spaces.Box:
    """The observation space every backend uses for ``cfg``."""
    if cfg.observation == "state":
        return gym.spaces.Box(0.0, 1.0, cfg.obs_shape, np.float32)
    return gym.spaces.Box(0, 255, cfg.obs_shape, np.uint8)


def draw_speed_bar(obs: np.ndarray, speed_kmh: float) -> np.ndarray:
    """Draw the ego's speed into a top-down view, in place: the bottom rows of channel 1.

    The bar starts at the left edge and spans ``speed / SPEED_BAR_FULL_KMH`` of the width (full
    at 80 km/h and above), value 255; the rows are cleared first, so the bar replaces the oldest
    part of the past-positions trail there (the ego sits at the view's centre).

    Args:
        obs: (C, H, W) uint8 view.
        speed_kmh: the ego's speed.

    Returns:
        ``obs``.
    """
    width = obs.shape[-1]
    n = int(round(width * float(np.clip(speed_kmh / SPEED_BAR_FULL_KMH, 0.0, 1.0))))
    obs[1, -SPEED_BAR_ROWS:, :] = 0
    obs[1, -SPEED_BAR_ROWS:, :n] = 255
    return obs


def action_space() -> gym.spaces.Box:
    """Steering and throttle/brake in [-1, 1]."""
    return gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


class StateHistory:
    """The state observation with the ego entries of the K previous steps appended (``EnvConfig.state_history``).

    At step t a backend returns ``[s_t, e_{t-1}, ..., e_{t-K}]``, e the first :data:`STATE_EGO`
    entries of a state vector (speed, steering, last action, yaw rate, ...): from them a policy can
    tell how the car answers its actions (acceleration for a throttle, yaw rate for a steering angle),
    what a change of grip, mass or steering alters, without a gradient step -- the proprioceptive
    history of policies trained under dynamics randomisation (Peng et al. 2018; RMA, Kumar et al. 2021,
    learns an estimator from 50 such steps; here the raw K steps go to the policy). Before the first
    step the episode's first entries stand in for the missing ones (as a frame stack starts). K = 0
    (and the top-down observation) returns the observation unchanged.

    With ``EnvConfig.state_stack`` M > 0 the whole state vectors of the M previous steps follow,
    ``[s_t, e_{t-1..t-K}, s_{t-1}, ..., s_{t-M}]``: a frame stack of the state (Mnih et al. 2015 stack
    frames for motion), from which the policy can tell how the vehicles its lidar sees move.

    With ``EnvConfig.time_feature`` the last entry is the fraction of the episode's step limit left,
    ``1 - t / horizon`` after t steps (the horizon given at :meth:`reset`; Pardo et al. 2018, "Time
    limits in reinforcement learning": a limit that is part of the task belongs in the state).
    """

    def __init__(self, cfg: EnvConfig) -> None:
        self.k = int(cfg.state_history) if cfg.observation == "state" else 0
        self.ego = STATE_EGO.get(cfg.backend, 0)
        self.timed = bool(cfg.time_feature) and cfg.observation == "state"
        self.m = int(cfg.state_stack) if cfg.observation == "state" else 0
        self._past = np.zeros((self.k, self.ego), np.float32)
        self._frames = np.zeros((self.m, 0), np.float32)
        self._raw = np.zeros(0, np.float32)
        self._t, self._horizon = 0, 1

    def reset(self, obs: np.ndarray, horizon: int = 1) -> np.ndarray:
        """The first observation of an episode (``horizon``: its step limit): its own entries fill the history."""
        self._t, self._horizon = 0, max(1, int(horizon))
        if not (self.k or self.m):
            return self._timed(obs)
        self._raw = np.array(obs, np.float32)
        self._past = np.tile(self._raw[: self.ego], (self.k, 1))
        self._frames = np.tile(self._raw, (self.m, 1))
        return self._out()

    def step(self, obs: np.ndarray) -> np.ndarray:
        """The observation after a step: the previous observation's entries join the history."""
        self._t += 1
        if not (self.k or self.m):
            return self._timed(obs)
        if self.k:
            self._past = np.concatenate([self._raw[None, : self.ego], self._past[:-1]])
        if self.m:
            self._frames = np.concatenate([self._raw[None], self._frames[:-1]])
        self._raw = np.array(obs, np.float32)
        return self._out()

    def _out(self) -> np.ndarray:
        return self._timed(np.concatenate([self._raw, self._past.reshape(-1), self._frames.reshape(-1)])
                           .astype(np.float32))

    def _timed(self, obs: np.ndarray) -> np.ndarray:
        if not self.timed:
            return obs
        left = min(1.0, max(0.0, 1.0 - self._t / self._horizon))
        return np.concatenate([obs, np.array([left], np.float32)]).astype(np.float32)


def time_limit_ends(cfg: EnvConfig, terminated: bool, t: int, horizon: int) -> tuple[bool, bool]:
    """``(terminated, truncated)`` after step ``t`` of ``horizon`` (``EnvConfig.time_limit``).

    At the limit an episode that did not end otherwise is truncated (``bootstrap``, the default)
    or terminated (``terminal``: the limit is part of the task and the critic sees no value after it).
    """
    at_limit = not terminated and t >= horizon
    if cfg.time_limit == "terminal":
        return terminated or at_limit, False
    return terminated, at_limit


class EpisodeTracker:
    """Turns a stream of :class:`StepEvents` into the reward, terms and the ``info`` metrics.

    Backends call :meth:`reset` at reset and :meth:`step` after each simulator step; it keeps the
    bookkeeping (episode reward, length, mean speed) identical across backends.
    """

    def __init__(self, weights: RewardWeights) -> None:
        self.weights = weights
        self.prev = StepEvents()
        self.ep_reward = 0.0
        self.ep_len = 0
        self.speed_sum = 0.0
        self.term_sums = {k: 0.0 for k in TERMS}
        self.lane_steps = {"opposite": 0, "centre": 0, "sidewalk": 0}

    def reset(self, events: StepEvents) -> dict[str, Any]:
        self.prev = events
        self.ep_reward, self.ep_len, self.speed_sum = 0.0, 0, 0.0
        self.term_sums = {k: 0.0 for k in TERMS}
        self.lane_steps = {"opposite": 0, "centre": 0, "sidewalk": 0}
        return self._info(events)

    def step(self, events: StepEvents) -> tuple[float, dict[str, Any]]:
        r, terms = reward(self.prev, events, self.weights)
        self.prev = events
        self.ep_reward += r
        self.ep_len += 1
        self.speed_sum += events.speed_kmh
        self._count_lane(events)
        info = self._info(events)
        for k, v in terms.items():
            info[f"reward/{k}"] = v
            self.term_sums[k] += v
        info["episode_terms"] = dict(self.term_sums)
        return r, info

    def _count_lane(self, ev: StepEvents) -> None:
        """Count a step in the opposite lane (overlap 1), on the centre line (0 < overlap < 1), on the sidewalk or its edge."""
        if ev.opposite_overlap >= 1.0:
            self.lane_steps["opposite"] += 1
        elif ev.opposite_overlap > 0.0:
            self.lane_steps["centre"] += 1
        if ev.sidewalk_overlap > 0.0:
            self.lane_steps["sidewalk"] += 1

    def lane_info(self, success: bool) -> dict[str, Any]:
        """The :data:`LANE_KEYS` of the episode so far (fractions of its steps; 0 before the first step)."""
        n = max(1, self.ep_len)
        frac = {k: v / n for k, v in self.lane_steps.items()}
        return {"opposite_lane_fraction": frac["opposite"], "centre_line_fraction": frac["centre"],
                "sidewalk_fraction": frac["sidewalk"],
                "clean_success": bool(success and frac["opposite"] + frac["centre"] <= CLEAN_MAX_OVER_CENTRE)}

    def _info(self, ev: StepEvents) -> dict[str, Any]:
        success = bool(ev.arrived and not ev.collided)
        return {
            "success": success,
            "collision": bool(ev.collided),
            "off_road": bool(ev.off_road),
            "route_completion": float(ev.route_completion),
            "speed_kmh": float(ev.speed_kmh),
            "distance_to_target": float(ev.distance_to_target),
            "episode_reward": self.ep_reward,
            "episode_length": self.ep_len,
            "mean_speed_kmh": self.speed_sum / max(1, self.ep_len),
            **self.lane_info(success),
        }


EnvFactory = Callable[[EnvConfig, int], gym.Env]
_REGISTRY: dict[str, str] = {
    "metadrive": "adaptdrive.envs.metadrive:MetaDriveEnv",
    "carla": "adaptdrive.envs.carla:CarlaEnv",
    "point": "adaptdrive.envs.point:PointDriveEnv",
}


def make_env(cfg: EnvConfig, worker_index: int = 0) -> gym.Env:
    """Build the backend named by ``cfg.backend`` in this process.

    MetaDrive allows one engine per process: call this inside a worker process
    (``adaptdrive.sampling``) except in tests and debugging.
    """
    if cfg.backend not in _REGISTRY:
        raise ConfigError("env.backend", cfg.backend, "must be one of " + ", ".join(_REGISTRY))
    module, cls = _REGISTRY[cfg.backend].split(":")
    import importlib

    env_cls = getattr(importlib.import_module(module), cls)
    return env_cls(cfg, worker_index=worker_index)
