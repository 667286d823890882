"""``metadrive``: the embedded default backend, MetaDrive 0.4.3 physics-only with a top-down view.

:class:`MetaDriveEnv` keeps the contract of :mod:`adaptdrive.envs.base` on top of MetaDrive's
``TopDownMetaDrive`` env: headless (no window, no asset download, see
:mod:`adaptdrive.envs.offline`), observation the top-down semantic raster (C = 2 + frame_stack,
H = W = ``cfg.obs_size``, uint8, transposed to (C, H, W), the ego's speed drawn in with
``cfg.speed_bar``) or, with ``cfg.observation = 'state'``, MetaDrive's own 259-d lidar/state
vector (plain ``MetaDriveEnv``), actions (steering, throttle/brake).

**One engine per process.** MetaDrive keeps its engine in a process-wide singleton: only one
:class:`MetaDriveEnv` may live in a process, and building a second raises :class:`RuntimeError`.
Run each env in its own worker process (``adaptdrive.sampling``); tests run it in a subprocess.
Importing this module does not import MetaDrive (it is imported when the first env is built).

**Tasks.** :meth:`MetaDriveEnv.set_task` takes effect at the next reset. Fields realised:

* map: ``blocks`` -> ``map_config`` ``block_sequence``, ``num_blocks`` -> ``block_num``,
  ``lane_num``, ``lane_width``; the map seed is MetaDrive's scenario seed (block shapes, spawn
  lane, destination, traffic all follow from it). ``spawn_lane`` fixes the spawn lane instead
  (MetaDrive's ``random_spawn_lane_index`` off for that episode). ``pool``: each reset plans and
  builds the scenario :func:`adaptdrive.tasks.draw_scenario` draws from the reset seed.
* route: MetaDrive's route runs from the first block to an exit of the last, chosen by the seed.
  For ``straight``/``left``/``right`` the backend takes the first scenario seed in
  ``[map.seed, map.seed + SEED_WINDOW)`` whose start-to-goal heading change matches (straight:
  within +-20 deg, left: >= +45 deg, right: <= -45 deg), caches the choice per (map, kind) in the
  process, and records ``map.seed`` as ``approx`` when it differs from the task's. An all-``S``
  block string is straight for every seed. ``route.length`` cuts the target short along the route.
* traffic: ``vehicle_density`` -> ``traffic_density``; ``obstacles`` -> ``accident_prob``;
  ``behaviour`` aggressive/cautious approximated by the IDM parameters of every traffic vehicle
  (target speed, time gap, jam distance); ``pedestrians`` > 0 refused (PG maps have none).
* vehicle: ``agent_configs`` with ``vehicle_model='varying_dynamics'``: ``max_engine_force``,
  ``max_brake_force``, ``max_steering``, ``wheel_friction`` (tyre friction x the weather's wetness
  factor, :func:`adaptdrive.envs.perception.wetness_friction_factor`) and ``mass``; unset fields
  take MetaDrive's nominal values (:data:`NOMINAL_DYNAMICS`), so a task fixes its dynamics.
* weather/lighting: none in MetaDrive; fog, night and rain are approximated on the view by
  :mod:`adaptdrive.envs.perception` when ``cfg.perception_effects`` (else refused).

MetaDrive builds its engine once (docs/metadrive.md); closing and rebuilding it on every task switch leaks
about 160 MB per rebuild in 0.4.3, so a task switch reconfigures the live engine instead: map,
lanes, traffic density and obstacle probability are read from the global config (the map when it
is generated, traffic at every reset), and a new seed window renews MetaDrive's scenario-index
bounds (:meth:`MetaDriveEnv._reconfigure`). MetaDrive keeps the maps it generated
(``store_map=True``) and the process keeps the generated maps of past layouts across task switches,
at most ``EnvConfig.map_cache`` of them, least recently used out first (:meth:`MetaDriveEnv._swap_maps`;
with map pools every drawn map is its own layout, so this is a per-map LRU), so an episode reset,
or a switch back to a task or map built before, does not generate the map again (generation was
~70 % of a reset's ~0.1 s). :meth:`MetaDriveEnv.runtime_stats` counts the hits and misses and
times the resets.
Vehicle dynamics go through the agent config at each reset. ``MetaDriveEnv.REBUILD = True``
restores the rebuild path.

**Reward and episode end** come from adaptdrive, never MetaDrive's reward:
:class:`~adaptdrive.envs.base.StepEvents` from the simulator each step (remaining route length,
speed, a collision impulse proxy, sidewalk and opposite-lane proxies, arrival) go through
:class:`~adaptdrive.envs.base.EpisodeTracker`. Episodes terminate at the target, on a collision or
off road (``EnvConfig.terminate_off_road``), and truncate at the episode's horizon
(:func:`adaptdrive.tasks.episode_horizon`: ``task.horizon``, or with ``horizon_per_m`` one that
follows the route's length; MetaDrive's own horizon is off).

**Seeds.** The map and traffic follow from the task (with a pool: from the map drawn from the
reset seed); the ``reset`` seed seeds what randomness remains (the perception effects and the
scripted expert). The same seed and actions give the same
observations and rewards, in a fresh process and (objects are rebuilt each episode,
``force_destroy=True``) when a seed is revisited in the same process.
"""

from __future__ import annotations

import gc
import logging
import math
import sys
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from adaptdrive.envs import offline, perception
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
from adaptdrive.errors import ConfigError
from adaptdrive.tasks import DrivingTask, MapSpec, draw_scenario, episode_horizon

#: Entries of the 259-d state vector that are lidar rays (distance / range, 1: nothing hit).
LIDAR_SLICE = slice(19, 259)
#: Scenario seeds searched (from ``map.seed`` on) for a route of the requested kind.
SEED_WINDOW = 32
#: Default of ``EnvConfig.map_cache``: generated maps a worker keeps across task switches (MetaDriveEnv._swap_maps)
MAP_CACHE = 16
#: Blocks per map when a task gives neither ``blocks`` nor ``num_blocks`` (MetaDrive's default).
DEFAULT_NUM_BLOCKS = 3
#: A route is straight when its start-to-goal heading change is within this many degrees.
STRAIGHT_TOLERANCE_DEG = 20.0
#: A route turns left (right) when its heading change is at least (at most minus) this.
TURN_MIN_DEG = 45.0
#: MetaDrive's nominal ego dynamics, used for unset ``vehicle.*`` fields (adaptdrive names).
NOMINAL_DYNAMICS = {"engine_force": 800.0, "brake_force": 130.0, "max_steering": 40.0,
                    "tyre_friction": 0.9, "mass": 1100.0}
#: IDM parameters of traffic vehicles per behaviour (MetaDrive's IDMPolicy: 30 km/h, 1.5 s, 10 m).
BEHAVIOURS: dict[str, dict[str, float]] = {
    "aggressive": {"NORMAL_SPEED": 45.0, "TIME_WANTED": 0.8, "DISTANCE_WANTED": 5.0},
    "cautious": {"NORMAL_SPEED": 20.0, "TIME_WANTED": 2.5, "DISTANCE_WANTED": 15.0},
}
_MD_DYNAMICS_KEYS = {"engine_force": "max_engine_force", "brake_force": "max_brake_force",
                     "max_steering": "max_steering", "tyre_friction": "wheel_friction", "mass": "mass"}
_WEATHER_KEYS = ("precipitation", "wetness", "fog_density", "sun_altitude", "cloudiness")

_LIVE: "MetaDriveEnv | None" = None
_GC_FROZEN = False
_ROUTE_SEEDS: dict[tuple[Any, ...], int] = {}


# ------------------------------------------------------------------------------------ task plan
@dataclass(frozen=True)
class SimSpec:
    """Engine-level settings; a change reconfigures the live engine (or rebuilds it, see ``REBUILD``)."""

    map_type: str  # "block_sequence" or "block_num"
    map_config: str | int
    lane_num: int
    lane_width: float
    start_seed: int
    traffic_density: float
    accident_prob: float

    def map_key(self) -> tuple[Any, ...]:
        """The map part (what the route-seed cache is keyed by)."""
        return (self.map_type, self.map_config, self.lane_num, self.lane_width, self.start_seed)


@dataclass
class TaskPlan:
    """How one task is realised on MetaDrive (pure data, made by :func:`plan_task`)."""

    sim: SimSpec
    dynamics: dict[str, float]  # MetaDrive agent-config keys
    route_kind: str
    route_length: float | None
    behaviour: str
    view: perception.PerceptionParams
    fields: dict[str, str]
    notes: list[str] = field(default_factory=list)
    spawn_lane: int | None = None  # None: MetaDrive draws it from the scenario seed

    @property
    def needs_route_search(self) -> bool:
        """Whether a scenario seed must be searched for the route kind."""
        if self.route_kind not in ("straight", "left", "right"):
            return False
        all_straight = self.sim.map_type == "block_sequence" and set(str(self.sim.map_config)) == {"S"}
        return not (self.route_kind == "straight" and all_straight)


def _map_plan(spec: MapSpec, fields: dict[str, str]) -> tuple[str, str | int]:
    if spec.town is not None:
        raise ConfigError("task.map.town", spec.town,
                          "the metadrive backend has no CARLA towns; give map.blocks or map.num_blocks")
    if spec.blocks is not None:
        fields["map"] = "exact"
        return "block_sequence", spec.blocks
    if spec.num_blocks is not None:
        fields["map"] = "exact"
        return "block_num", int(spec.num_blocks)
    fields["map"] = "approx"
    return "block_num", DEFAULT_NUM_BLOCKS


def _traffic_plan(task: DrivingTask, fields: dict[str, str], notes: list[str]) -> None:
    tr = task.traffic
    fields["traffic.vehicle_density"] = "exact"
    fields["traffic.obstacles"] = "exact"
    if tr.vehicles is not None:
        fields["traffic.vehicles"] = "refused"
        notes.append("traffic.vehicles (a CARLA count) is ignored; MetaDrive uses traffic.vehicle_density")
    if tr.pedestrians > 0:
        fields["traffic.pedestrians"] = "refused"
        notes.append(f"traffic.pedestrians={tr.pedestrians} refused: MetaDrive PG maps have no pedestrians")
    else:
        fields["traffic.pedestrians"] = "exact"
    fields["traffic.behaviour"] = "exact" if tr.behaviour == "normal" else "approx"


def _weather_plan(weather: dict[str, float], effects: bool, fields: dict[str, str], notes: list[str]) -> None:
    view = perception.params_from_weather(weather)
    active = {"precipitation": view.dropout > 0, "fog_density": view.visibility < perception.FULL_VISIBILITY,
              "sun_altitude": view.darkness > 0}
    for key, on in active.items():
        fields[f"weather.{key}"] = ("approx" if effects else "refused") if on else "exact"
    fields["weather.wetness"] = "approx" if weather["wetness"] > 0 else "exact"
    fields["weather.cloudiness"] = "refused" if weather["cloudiness"] > 0 else "exact"
    if not effects and any(active.values()):
        notes.append("weather effects on the view refused: cfg.perception_effects is off")
    fields["weather.preset"] = "exact" if all(fields[f"weather.{k}"] == "exact" for k in _WEATHER_KEYS) else "approx"


def plan_task(task: DrivingTask, cfg: EnvConfig) -> TaskPlan:
    """How ``task`` is realised on MetaDrive; refuses what cannot be run at all.

    Args:
        task: the driving task.
        cfg: the env config (``perception_effects`` decides the weather fields).

    Returns:
        The plan: engine-level spec, ego dynamics, route, view degradation and, per task field,
        ``exact``, ``approx`` or ``refused``.

    A condition with a map pool is planned on one draw of it (the refusals and approximations
    are the same for every draw: the route is 'any' or 'navigation' and every pooled layout is a
    MetaDrive block map); each episode is planned on its own draw at reset.

    Raises:
        ConfigError: a CARLA town, or a turn asked of a map made only of straight blocks.
    """
    pooled = task.map.pool is not None
    if pooled:
        task = draw_scenario(task, 0)
    fields: dict[str, str] = {}
    notes: list[str] = []
    map_type, map_config = _map_plan(task.map, fields)
    fields["map.seed"] = "exact"
    if pooled:
        fields["map.pool"] = "exact"
    if task.map.spawn_lane is not None:
        fields["map.spawn_lane"] = "exact"
    fields["map.lane_num"] = "exact"
    fields["map.lane_width"] = "exact"
    kind = task.route.kind
    if kind in ("left", "right") and map_type == "block_sequence" and set(str(map_config)) == {"S"}:
        raise ConfigError("task.route.kind", kind,
                          f"map.blocks={map_config!r} is all straight; a {kind} route needs a C, X, T, O, r or R block")
    fields["route"] = "approx" if kind == "navigation" else "exact"
    if task.route.length is not None:
        fields["route.length"] = "exact"
    if task.route.start is not None or task.route.end is not None:
        fields["route.start_end"] = "refused"
        notes.append("route.start/route.end (CARLA spawn points) are ignored; the map seed sets the route")
    _traffic_plan(task, fields, notes)
    weather = task.weather.resolved()
    _weather_plan(weather, cfg.perception_effects, fields, notes)
    values = {k: getattr(task.vehicle, k) for k in NOMINAL_DYNAMICS}
    dyn = {k: float(NOMINAL_DYNAMICS[k] if v is None else v) for k, v in values.items()}
    dyn["tyre_friction"] *= perception.wetness_friction_factor(weather["wetness"])
    for k in NOMINAL_DYNAMICS:
        fields[f"vehicle.{k}"] = "exact"
    fields["horizon"] = "exact"
    sim = SimSpec(map_type=map_type, map_config=map_config, lane_num=int(task.map.lane_num),
                  lane_width=float(task.map.lane_width), start_seed=int(task.map.seed),
                  traffic_density=float(task.traffic.vehicle_density), accident_prob=float(task.traffic.obstacles))
    view = perception.params_from_weather(weather) if cfg.perception_effects else perception.PerceptionParams()
    return TaskPlan(sim=sim, dynamics={_MD_DYNAMICS_KEYS[k]: v for k, v in dyn.items()}, route_kind=kind,
                    route_length=task.route.length, behaviour=task.traffic.behaviour, view=view,
                    fields=fields, notes=notes, spawn_lane=task.map.spawn_lane)


def route_matches(kind: str, heading_change_deg: float) -> bool:
    """Whether a route whose heading changes by ``heading_change_deg`` (left positive) is ``kind``."""
    if kind == "straight":
        return abs(heading_change_deg) <= STRAIGHT_TOLERANCE_DEG
    if kind == "left":
        return heading_change_deg >= TURN_MIN_DEG
    if kind == "right":
        return heading_change_deg <= -TURN_MIN_DEG
    return True


def metadrive_config(cfg: EnvConfig, sim: SimSpec, dynamics: dict[str, float]) -> dict[str, Any]:
    """The MetaDrive env config for an engine-level spec (MetaDrive's reward/horizon unused).

    ``TopDownMetaDrive`` for the top-down view; the plain ``MetaDriveEnv`` (its 259-d lidar/state
    vector: 19 ego and navigation entries, 240 lidar rays of 50 m) for ``cfg.observation = 'state'``.

    Args:
        cfg: env config (observation size, frame stack, view distance).
        sim: engine-level spec.
        dynamics: ego dynamics in MetaDrive's agent-config keys.

    Returns:
        A config dict for ``metadrive.envs.top_down_env.TopDownMetaDrive``.
    """
    from metadrive.component.pgblock.first_block import FirstPGBlock

    # norm_pixel=True: MetaDrive doubles the road channel *after* its uint8 cast otherwise, so a
    # gray above 127 would wrap modulo 256; in floats the doubled value is clipped at 1 instead
    # and :func:`view_to_uint8` rounds it to 0..255.
    view = (dict(norm_pixel=True, resolution_size=int(cfg.obs_size), frame_stack=int(cfg.frame_stack),
                 distance=float(cfg.top_down_distance)) if cfg.observation == "topdown" else {})
    return dict(
        use_render=False, log_level=logging.ERROR, **view,
        map_config=dict(type=sim.map_type, config=sim.map_config, lane_num=sim.lane_num, lane_width=sim.lane_width),
        # store_map: a reset of the same task loads its map instead of generating it again (map
        # generation was about 70 % of a reset, ~75 ms); a task switch puts them aside (_swap_maps)
        start_seed=sim.start_seed, num_scenarios=SEED_WINDOW, store_map=True,
        horizon=None, truncate_as_terminate=False,
        # new objects every episode instead of recycled ones: a seed replays exactly in-process too
        force_destroy=True,
        traffic_density=sim.traffic_density, accident_prob=sim.accident_prob,
        # adaptdrive ends episodes itself; MetaDrive's ends are a subset of ours (see _events).
        out_of_road_done=True, on_continuous_line_done=False, crash_vehicle_done=True,
        crash_object_done=True, crash_human_done=True,
        agent_configs={"default_agent": dict(vehicle_model="varying_dynamics",
                                             spawn_lane_index=(FirstPGBlock.NODE_1, FirstPGBlock.NODE_2, 0),
                                             **dynamics)},
    )


def view_to_uint8(md_obs: np.ndarray) -> np.ndarray:
    """MetaDrive's (H, W, C) top-down view as (C, H, W) uint8: floats in [0, 1] rounded to 0..255.

    MetaDrive runs with ``norm_pixel=True`` (see :func:`metadrive_config`), so the road channel's
    doubling saturates at 255 instead of wrapping; uint8 input is taken as it is.
    """
    arr = np.asarray(md_obs)
    if arr.dtype != np.uint8:
        arr = np.rint(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.ascontiguousarray(np.transpose(arr, (2, 0, 1)))


def _default_task() -> DrivingTask:
    return DrivingTask(name="metadrive-default", map=MapSpec(blocks="SS"))


# ------------------------------------------------------------------------------------ the env
def _destroy_maps(maps: dict[int, Any]) -> None:
    """Destroy the generated maps of one stored-map table (seed -> map or None)."""
    for m in maps.values():
        if m is not None:
            m.destroy()


def _built_maps(cache: "OrderedDict[tuple[Any, ...], dict[int, Any]]") -> int:
    """Generated maps held in a cache of stored-map tables."""
    return sum(m is not None for maps in cache.values() for m in maps.values())


@dataclass
class MapCacheStats:
    """Counts and times of one env's resets, split by whether the map was stored (hit) or generated (miss)."""

    hits: int = 0
    misses: int = 0
    hit_s: float = 0.0
    miss_s: float = 0.0
    cached_maps: int = 0

    def record(self, hit: bool, seconds: float, cached_maps: int) -> None:
        """Count one reset."""
        if hit:
            self.hits, self.hit_s = self.hits + 1, self.hit_s + seconds
        else:
            self.misses, self.miss_s = self.misses + 1, self.miss_s + seconds
        self.cached_maps = cached_maps

    def as_dict(self, capacity: int) -> dict[str, Any]:
        """Plain numbers: resets, hit rate, mean reset seconds (all, hits, misses), maps cached and the bound."""
        n = self.hits + self.misses
        return {"resets": n, "hits": self.hits, "misses": self.misses,
                "hit_rate": self.hits / n if n else None,
                "reset_s_mean": (self.hit_s + self.miss_s) / n if n else None,
                "reset_s_hit_mean": self.hit_s / self.hits if self.hits else None,
                "reset_s_miss_mean": self.miss_s / self.misses if self.misses else None,
                "reset_s_total": self.hit_s + self.miss_s, "cached_maps": self.cached_maps,
                "map_cache": int(capacity)}


class MetaDriveEnv(gym.Env):
    """MetaDrive behind the adaptdrive env contract (see the module docstring).

    Args:
        cfg: env config (observation size, frame stack, view distance, reward weights, ...).
        worker_index: index of the worker process; seeds the perception RNG before a seeded reset.

    Raises:
        RuntimeError: when another MetaDrive env or engine is alive in this process.
    """

    metadata = {"render_modes": []}
    #: With ``REBUILD``: move the objects alive at the first engine build (mostly imported modules)
    #: out of the cyclic garbage collector (``gc.freeze``). MetaDrive runs ``gc.collect()`` twice
    #: per engine close, which otherwise scans ~300k long-lived objects and made a rebuilding task
    #: switch 3-4x slower (1.4-2.1 s -> 0.3-0.5 s measured). Unused without ``REBUILD``.
    FREEZE_GC = True
    #: Close and rebuild the MetaDrive env when the map, seed window, traffic density or obstacles
    #: change, instead of reconfiguring the live engine. Off by default: in MetaDrive 0.4.3 every
    #: rebuild leaks about 160 MB of RSS (measured: 12 rebuilds, 620 MB -> 2.4 GB).
    REBUILD = False

    def __init__(self, cfg: EnvConfig | None = None, worker_index: int = 0) -> None:
        global _LIVE
        self._claimed = False
        self._md: Any = None
        _refuse_second_engine()
        _LIVE = self
        self._claimed = True
        try:
            self.cfg = cfg or EnvConfig()
            self.worker_index = int(worker_index)
            self.observation_space = observation_space(self.cfg)
            self.action_space = action_space()
            self.tracker = EpisodeTracker(self.cfg.reward)
            self._history = StateHistory(self.cfg)
            self.task = _default_task()
            self._plan = plan_task(self.task, self.cfg)
            self._task_plan = self._plan
        except BaseException:
            self.close()
            raise
        self._built: SimSpec | None = None
        self._builds = 0
        self._reconfigures = 0
        self._map_cache: OrderedDict[tuple[Any, ...], dict[int, Any]] = OrderedDict()
        self._scenario_seed: int | None = None
        self._rng = np.random.default_rng([self.worker_index, 0x5EED])
        self._expert: Any = None
        #: target speed of the scripted expert in km/h (None: MetaDrive's IDMPolicy default, 30); read
        #: when the expert is made, i.e. at the first expert_action() of an episode
        self.expert_speed_kmh: float | None = None
        self._expert_seed = 0
        self._fields: dict[str, str] = dict(self._plan.fields)
        self._t = 0
        self._damage = 0.0
        self._target_length = 1.0
        self.episode_task = self.task
        self._horizon = int(self.task.horizon)
        self._stats = MapCacheStats()

    # ------------------------------------------------------------------ task
    def set_task(self, task: DrivingTask) -> None:
        """Use ``task`` from the next reset on (refusals raise here, before any simulation).

        Raises:
            ConfigError: when the task cannot be run on MetaDrive (see :func:`plan_task`).
        """
        plan = plan_task(task, self.cfg)
        for note in plan.notes:
            warnings.warn(f"task {task.name!r}: {note}", stacklevel=2)
        self.task, self._plan, self._task_plan = task, plan, plan

    def _draw_episode(self, seed: int | None) -> None:
        """The episode's scenario: the task itself, or a draw from its map pool (:func:`draw_scenario`).

        The draw follows from the reset seed (without one, from the env's own generator), so a
        seeded collection draws the same maps in any worker process.
        """
        if self.task.map.pool is None:
            self.episode_task, self._plan = self.task, self._task_plan
            return
        episode_seed = int(seed) if seed is not None else int(self._rng.integers(0, 2**31 - 1))
        self.episode_task = draw_scenario(self.task, episode_seed)
        self._plan = plan_task(self.episode_task, self.cfg)

    def get_task(self) -> DrivingTask:
        """The current task."""
        return self.task

    def task_fields(self) -> dict[str, str]:
        """How each task field is realised: ``exact``, ``approx`` or ``refused`` (final after a reset)."""
        return dict(self._fields)

    # ------------------------------------------------------------------ engine
    def _build(self, sim: SimSpec) -> None:
        """Close any MetaDrive env of ours and start one for ``sim`` (the dynamics of the plan)."""
        self._close_md()
        offline.ensure_offline()
        from metadrive.engine.engine_utils import engine_initialized

        if engine_initialized():
            raise RuntimeError("a MetaDrive engine is already running in this process; MetaDrive allows one "
                               "engine per process: run each MetaDriveEnv in its own worker process")
        _freeze_gc_once(self.FREEZE_GC and self.REBUILD)
        from adaptdrive.envs import md_raster  # cfg.raster picks the top-down renderer

        env_class = md_raster.env_class(_md_class(self.cfg.observation), self.cfg)
        self._md = env_class(metadrive_config(self.cfg, sim, self._plan.dynamics))
        self._built = sim
        self._builds += 1

    def _reconfigure(self, sim: SimSpec) -> None:
        """Switch the live engine to ``sim`` for the next reset, without a rebuild.

        Map, lanes, traffic density and obstacle probability are read from the global config (the
        map when it is generated), so the map manager gets the stored maps of the new layout, not
        the old one's (:meth:`_swap_maps`); a new seed window also needs MetaDrive's
        scenario-index bounds renewed.
        """
        md = self._md
        md.config["map_config"].update(dict(type=sim.map_type, config=sim.map_config,
                                            lane_num=sim.lane_num, lane_width=sim.lane_width))
        md.config["traffic_density"] = sim.traffic_density
        md.config["accident_prob"] = sim.accident_prob
        if self._built is None or sim.start_seed != self._built.start_seed:
            md.config["start_seed"] = sim.start_seed
            md.start_index = md.start_seed = sim.start_seed
        manager = md.engine.map_manager if md.engine is not None else None
        if manager is not None and self._built is not None:
            self._swap_maps(manager, self._built.map_key(), sim)
        self._built = sim
        self._reconfigures += 1

    def _swap_maps(self, manager: Any, old_key: tuple[Any, ...], sim: SimSpec) -> None:
        """Put the old map's stored maps aside (off the world) and give the manager the new map's.

        MetaDrive's map manager keeps the maps of one seed window; a worker that goes back and forth
        between a meta-batch's tasks would generate each map again at every switch (~45 ms). The
        stored maps of past layouts stay in this process, detached, least recently used first out:
        at most ``cfg.map_cache`` generated maps besides the current layout's (a layout drawn
        from a map pool holds one map, so with pools this is a per-map LRU).
        """
        if manager.current_map is not None:
            manager.unload_map(manager.current_map)  # detached; still in manager.maps
        self._map_cache.pop(old_key, None)
        self._map_cache[old_key] = manager.maps  # most recently used last
        stored = self._map_cache.pop(sim.map_key(), None)  # taken out before the oldest are dropped
        while self._map_cache and _built_maps(self._map_cache) > self.cfg.map_cache:
            _destroy_maps(self._map_cache.popitem(last=False)[1])
        window = range(sim.start_seed, sim.start_seed + SEED_WINDOW)
        manager.start_seed, manager.env_num = sim.start_seed, SEED_WINDOW
        manager.maps = stored or {seed: None for seed in window}

    def _close_md(self) -> None:
        if self._md is not None:
            self._destroy_expert()
            for maps in self._map_cache.values():
                _destroy_maps(maps)
            self._map_cache.clear()
            self._md.close()
            self._md = None
            self._built = None

    def _route_seed(self) -> int:
        """MetaDrive scenario seed for the plan: the map seed, or the first matching the route kind."""
        plan = self._plan
        if not plan.needs_route_search:
            return plan.sim.start_seed
        key = (*plan.sim.map_key(), plan.route_kind)
        if key not in _ROUTE_SEEDS:
            for seed in range(plan.sim.start_seed, plan.sim.start_seed + SEED_WINDOW):
                self._md.reset(seed=seed)
                if route_matches(plan.route_kind, self.route_heading_change()):
                    _ROUTE_SEEDS[key] = seed
                    break
            else:
                raise ConfigError("task.route.kind", plan.route_kind,
                                  f"no MetaDrive scenario seed in [{plan.sim.start_seed}, "
                                  f"{plan.sim.start_seed + SEED_WINDOW}) of map {plan.sim.map_config!r} gives a "
                                  f"{plan.route_kind} route; use route.kind 'any' or a map with an X, T or C block")
        return _ROUTE_SEEDS[key]

    def route_heading_change(self) -> float:
        """Heading change in degrees from the route's start to its goal (left positive)."""
        nav = self._md.agent.navigation
        graph = nav.map.road_network.graph
        first = graph[nav.checkpoints[0]][nav.checkpoints[1]][0]
        last = nav.final_lane
        delta = last.heading_theta_at(last.length) - first.heading_theta_at(0.0)
        return math.degrees((delta + math.pi) % (2 * math.pi) - math.pi)

    def _apply_behaviour(self) -> None:
        params = BEHAVIOURS.get(self._plan.behaviour)
        if not params:
            return
        engine = self._md.engine
        manager = getattr(engine, "traffic_manager", None)
        for obj_id in list(getattr(manager, "spawned_objects", {})):
            policy = engine.get_policy(obj_id)
            if policy is None:
                continue
            for name, value in params.items():
                setattr(policy, name, value)
            policy.target_speed = params["NORMAL_SPEED"]

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode of the current task.

        Args:
            seed: seeds the perception effects and the scripted expert; for a task with a map
                pool it also draws the episode's map (:func:`adaptdrive.tasks.draw_scenario`).
                The map and traffic follow from the (drawn) map seed.
            options: ``{"task": DrivingTask}`` sets the task first.

        Returns:
            The first observation and ``info`` with :data:`~adaptdrive.envs.base.INFO_KEYS`,
            ``task``, ``task_fields``, ``metadrive_seed``, ``map_seed`` (the drawn one),
            ``route_length_m``, ``horizon`` (the episode's step limit,
            :func:`adaptdrive.tasks.episode_horizon`) and ``map_stored`` (a map-cache hit).
        """
        super().reset(seed=seed)
        if options and options.get("task") is not None:
            self.set_task(options["task"])
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._expert_seed = int(self._rng.integers(0, 2**31 - 1))  # drawn whether or not the expert is used
        self._draw_episode(seed)
        plan = self._plan
        t0 = time.perf_counter()
        if self._md is None or (self.REBUILD and self._built != plan.sim):
            self._build(plan.sim)
        else:
            if self._built != plan.sim:
                self._reconfigure(plan.sim)
            self._md.config["agent_configs"]["default_agent"].update(plan.dynamics)
        self._set_spawn_lane(plan.spawn_lane)
        scenario = self._route_seed()
        stored = self._has_stored_map(scenario)
        self._forget_past_positions()
        md_obs, md_info = self._md.reset(seed=scenario)
        self._stats.record(stored, time.perf_counter() - t0, _built_maps(self._map_cache))
        self._scenario_seed = scenario
        self._apply_behaviour()
        self._destroy_expert()
        total = float(self._md.agent.navigation.total_length)
        self._target_length = min(plan.route_length, total) if plan.route_length else total
        self._fields = dict(plan.fields)
        if scenario != plan.sim.start_seed:
            self._fields["map.seed"] = "approx"
        if plan.route_length and plan.route_length > total:
            self._fields["route.length"] = "approx"
        self._horizon = episode_horizon(self.episode_task, self._target_length)
        self._t, self._damage = 0, 0.0
        info = self.tracker.reset(self._events(md_info))
        info.update(task=self.task.name, task_fields=dict(self._fields), metadrive_seed=scenario,
                    map_seed=int(self.episode_task.map.seed), route_length_m=self._target_length,
                    horizon=self._horizon, map_stored=stored)
        return self._history.reset(self._obs(md_obs), self._horizon), info

    def _set_spawn_lane(self, lane: int | None) -> None:
        """Spawn on ``lane`` of the first block, or (None) let MetaDrive draw the lane from the scenario seed."""
        config = self._md.config
        config["random_spawn_lane_index"] = lane is None
        if lane is not None:
            from metadrive.component.pgblock.first_block import FirstPGBlock

            config["agent_configs"]["default_agent"]["spawn_lane_index"] = (FirstPGBlock.NODE_1,
                                                                            FirstPGBlock.NODE_2, int(lane))

    def _has_stored_map(self, scenario: int) -> bool:
        """Whether the map of ``scenario`` is stored already (the reset loads it instead of generating it)."""
        engine = self._md.engine if self._md is not None else None
        manager = getattr(engine, "map_manager", None) if engine is not None else None
        maps = getattr(manager, "maps", None)
        return bool(maps is not None and maps.get(scenario) is not None)

    def runtime_stats(self) -> dict[str, Any]:
        """How resets went in this process: map-cache hits and misses, reset times, maps kept.

        A *hit* is a reset whose map was stored (in the current layout or the cache), a *miss*
        one that generated its map. Times are wall seconds of the whole reset (reconfigure,
        map load or generation, MetaDrive's reset).
        """
        return self._stats.as_dict(self.cfg.map_cache)

    def _forget_past_positions(self) -> None:
        """Empty MetaDrive's past-position stack before a reset draws the first view.

        MetaDrive 0.4.3 renders the first view of an episode before it clears that stack, so the
        previous episode's last positions showed in channel 1 and a collection did not replay
        in the same workers (tests/test_workers.py).
        """
        for obs in getattr(self._md, "observations", {}).values():
            stack = getattr(obs, "stack_past_pos", None)
            if stack is not None:
                stack.clear()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance 0.1 s (5 physics steps of 0.02 s).

        Args:
            action: (steering, throttle/brake), clipped to [-1, 1]; steering > 0 turns left.

        Returns:
            ``obs`` (C, H, W) uint8; ``reward`` (the paper's, from :class:`StepEvents`);
            ``terminated`` (target reached, collision or off road); ``truncated`` (the task's
            horizon reached without termination); ``info`` with the metrics and ``reward/<term>``.

        Raises:
            RuntimeError: when called before :meth:`reset`.
            ValueError: when ``action`` does not have two elements.
        """
        if self._md is None or self._scenario_seed is None:
            raise RuntimeError("MetaDriveEnv.step() called before reset()")
        act = np.asarray(action, dtype=np.float64).reshape(-1)
        if act.shape != (2,):
            raise ValueError(f"action must have 2 elements (steering, throttle), got shape {np.shape(action)}")
        md_obs, _, _, _, md_info = self._md.step(np.clip(act, -1.0, 1.0))
        self._t += 1
        events = self._events(md_info)
        reward, info = self.tracker.step(events)
        terminated, truncated = time_limit_ends(self.cfg, bool(events.ends_episode(self.cfg.terminate_off_road)),
                                                self._t, self._horizon)
        info["task"], info["map_seed"] = self.task.name, int(self.episode_task.map.seed)
        return self._history.step(self._obs(md_obs)), reward, terminated, truncated, info

    def close(self) -> None:
        """Close the MetaDrive engine and free this process for another env."""
        global _LIVE
        self._close_md()
        if self._claimed and _LIVE is self:
            _LIVE = None
        self._claimed = False

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass

    # ------------------------------------------------------------------ observations and events
    def _obs(self, md_obs: np.ndarray) -> np.ndarray:
        if self.cfg.observation == "state":
            vec = np.asarray(md_obs, dtype=np.float32).reshape(-1)
            if vec.shape != (self.cfg.state_dim,):
                raise RuntimeError(f"MetaDrive returned a state of shape {vec.shape}, expected ({self.cfg.state_dim},)")
            return perception.apply_state(vec, self._plan.view, self._rng, LIDAR_SLICE)
        obs = view_to_uint8(md_obs)
        if obs.shape != self.cfg.obs_shape:
            raise RuntimeError(f"MetaDrive returned a view of shape {obs.shape}, expected {self.cfg.obs_shape}")
        if self.cfg.speed_bar:
            draw_speed_bar(obs, float(self._md.agent.speed_km_h))
        return perception.apply(obs, self._plan.view, self._rng)

    def _events(self, md_info: dict[str, Any]) -> StepEvents:
        """Backend-neutral facts of the current simulator state.

        * ``distance_to_target``: target length minus the navigation's travelled length (m);
        * ``collision_damage``: cumulative impulse proxy, mass x speed (N s) per crash kind
          (vehicle, object, building, human) in contact this step;
        * ``sidewalk_overlap``: 1 on the sidewalk, 0.5 on the road's edge line, else 0;
        * ``opposite_overlap``: 1 in a lane of the opposite direction, 0.5 on the centre line;
        * ``off_road``: MetaDrive's ``out_of_road`` (not on any lane) or on the sidewalk.
        """
        agent = self._md.agent
        nav = agent.navigation
        travelled = float(nav.travelled_length)
        completion = float(np.clip(travelled / max(self._target_length, 1e-6), 0.0, 1.0))
        speed = float(agent.speed_km_h)
        crashes = [bool(md_info.get(k, False)) for k in ("crash_vehicle", "crash_object", "crash_building", "crash_human")]
        mass = float(self._plan.dynamics.get("mass", NOMINAL_DYNAMICS["mass"]))
        self._damage += sum(crashes) * mass * max(speed, 0.0) / 3.6
        on_sidewalk = bool(md_info.get("crash_sidewalk", False))
        sidewalk = 1.0 if on_sidewalk else (0.5 if agent.on_white_continuous_line else 0.0)
        lane_index = agent.lane_index
        opposite_lane = bool(lane_index is not None and str(lane_index[0]).startswith("-"))
        opposite = 1.0 if opposite_lane else (0.5 if agent.on_yellow_continuous_line else 0.0)
        arrived = bool(md_info.get("arrive_dest", False)) or completion >= self.cfg.success_on_route_completion
        return StepEvents(
            distance_to_target=max(0.0, self._target_length - travelled), speed_kmh=speed,
            collision_damage=self._damage, sidewalk_overlap=sidewalk, opposite_overlap=opposite,
            arrived=arrived, collided=any(crashes), off_road=bool(md_info.get("out_of_road", False)) or on_sidewalk,
            route_completion=completion,
        )

    # ------------------------------------------------------------------ expert and introspection
    def _destroy_expert(self) -> None:
        if self._expert is not None:
            try:
                self._expert.destroy()
            except Exception:  # noqa: BLE001 - a stale policy must not stop a reset
                pass
            self._expert = None

    def expert_action(self) -> np.ndarray:
        """The action MetaDrive's IDM policy (lane keeping, car following) takes now.

        A scripted expert for tests and demonstrations: step with it to follow the route.

        Returns:
            (steering, throttle/brake) float32 in [-1, 1].
        """
        if self._md is None or self._scenario_seed is None:
            raise RuntimeError("MetaDriveEnv.expert_action() called before reset()")
        if self._expert is None:
            from metadrive.policy.idm_policy import IDMPolicy

            self._expert = IDMPolicy(self._md.agent, self._expert_seed)
            if self.expert_speed_kmh is not None:
                self._expert.NORMAL_SPEED = self._expert.target_speed = float(self.expert_speed_kmh)
        return np.clip(np.asarray(self._expert.act(), dtype=np.float32), -1.0, 1.0)

    def render_frame(self, size: int = 256) -> np.ndarray:
        """A (size, size, 3) uint8 top-down picture of the scene, for recordings (MetaDrive's top-down renderer).

        Not the observation: the ``state`` observation has no picture, and a recording needs one.
        """
        if self._md is None or self._scenario_seed is None:
            raise RuntimeError("MetaDriveEnv.render_frame() called before reset()")
        img = self._md.render(mode="topdown", window=False, screen_size=(size, size), scaling=4,
                              target_agent_heading_up=False)
        return np.ascontiguousarray(np.asarray(img, dtype=np.uint8)[:, :, :3])

    def sim_state(self) -> dict[str, Any]:
        """What the simulator actually runs, read back from it (for tests and run records)."""
        if self._md is None or self._scenario_seed is None:
            raise RuntimeError("MetaDriveEnv.sim_state() called before reset()")
        agent = self._md.agent
        engine = self._md.engine
        system = agent.system
        cmap = engine.current_map
        manager = getattr(engine, "traffic_manager", None)
        block_ids = "".join(str(b.ID) for b in cmap.blocks)
        return {
            "wheel_friction": [float(system.getWheel(i).getFrictionSlip()) for i in range(system.getNumWheels())],
            "max_engine_force": float(agent.config["max_engine_force"]),
            "max_brake_force": float(agent.config["max_brake_force"]),
            "max_steering": float(agent.max_steering),
            "mass": float(system.getChassis().getMass()),
            "traffic_density": float(engine.global_config["traffic_density"]),
            "accident_prob": float(engine.global_config["accident_prob"]),
            "traffic_vehicles": len(getattr(manager, "spawned_objects", {}) or {}),
            "traffic_idm_speeds_kmh": sorted({float(getattr(engine.get_policy(i), "NORMAL_SPEED", -1.0))
                                              for i in getattr(manager, "spawned_objects", {}) or {}}),
            "obstacles": len(getattr(getattr(engine, "object_manager", None), "spawned_objects", {}) or {}),
            "block_ids": block_ids,
            "blocks": block_ids[1:],
            "map_seed": int(cmap.config["seed"]),
            "lane_num": int(cmap.config["lane_num"]),
            "lane_width": float(cmap.config["lane_width"]),
            "scenario_seed": int(self._scenario_seed),
            "route_heading_change_deg": self.route_heading_change(),
            "route_length_m": float(agent.navigation.total_length),
            "engine_builds": self._builds,
            "engine_reconfigures": self._reconfigures,
            "horizon": self._horizon,
            "spawn_lane": int(agent.lane_index[2]) if agent.lane_index is not None else None,
            "map_cache": self.runtime_stats(),
            "assets_patched": offline.is_patched(),
        }


_MD_CLASSES: dict[str, Any] = {}


def _md_class(observation: str = "topdown") -> Any:
    """The MetaDrive env class for an observation, registering the obstacle manager always.

    ``TopDownMetaDrive`` (``topdown``) or ``MetaDriveEnv`` (``state``: lidar/state vector), each
    with an obstacle manager even at ``accident_prob=0``, so obstacles can be switched on later.
    """
    if observation not in _MD_CLASSES:
        from metadrive.envs.metadrive_env import MetaDriveEnv as MDEnv
        from metadrive.envs.top_down_env import TopDownMetaDrive
        from metadrive.manager.object_manager import TrafficObjectManager

        base = TopDownMetaDrive if observation == "topdown" else MDEnv

        class AdaptdriveMetaDrive(base):  # type: ignore[misc, valid-type]
            """MetaDrive env whose obstacle manager exists even at ``accident_prob=0``."""

            def setup_engine(self) -> None:
                super().setup_engine()
                if not hasattr(self.engine, "object_manager"):
                    self.engine.register_manager("object_manager", TrafficObjectManager())

        _MD_CLASSES[observation] = AdaptdriveMetaDrive
    return _MD_CLASSES[observation]


def _freeze_gc_once(enabled: bool) -> None:
    """``gc.freeze()`` once per process (see :attr:`MetaDriveEnv.FREEZE_GC`)."""
    global _GC_FROZEN
    if enabled and not _GC_FROZEN:
        gc.collect()
        gc.freeze()
        _GC_FROZEN = True


def _refuse_second_engine() -> None:
    """Raise when a MetaDrive env or engine already lives in this process."""
    if _LIVE is not None:
        raise RuntimeError("a MetaDriveEnv already lives in this process; MetaDrive allows one engine per process: "
                           "close() it first, or run each MetaDriveEnv in its own worker process")
    utils = sys.modules.get("metadrive.engine.engine_utils")
    if utils is not None and utils.engine_initialized():
        raise RuntimeError("a MetaDrive engine is already running in this process; MetaDrive allows one engine "
                           "per process: run each MetaDriveEnv in its own worker process")
