"""Driving tasks: the distribution p(T) of driving conditions, in groups (seen, unseen, validation, ...).

A :class:`DrivingTask` is backend-neutral: it describes a map/town, a route, traffic, weather and
lighting, vehicle characteristics and a horizon. A backend realises each field exactly,
approximately or refuses it (and records which in ``info``; see ``envs/base.py``).

**A task is a condition; its scenario may be drawn.** With ``map.pool`` (:class:`MapPool`) a task
is a driving condition whose map (map seed, layout, spawn lane; on MetaDrive the route and traffic
follow from the map seed) is drawn per episode from the episode's reset seed by the pure
:func:`draw_scenario`; the backend builds what it is handed. Without a pool the task is one fixed
scenario, exactly as before pools existed. :func:`episode_horizon` is the step limit of an episode
whose route length is known (``horizon_per_m``). See docs/tasks.md.

A :class:`TaskSet` holds named tasks in two evaluated groups, ``seen`` (meta-training; Meta-World's
``train_tasks``) and ``unseen`` (test-time adaptation; ``test_tasks``), and optional ones:
``validation`` (tasks of neither evaluated group, for choosing hyperparameters without looking at
the tasks the claims are measured on), ``sampled`` (a second unseen distribution, drawn by
``adaptdrive tasks sample`` from ranges outside the seen ones) and ``heldout`` (seen-range
conditions on maps outside the other groups' pools: map generalisation alone). A group is a list
of tasks or a *family* (``{family: {count, seed, base, ranges, pool}}``, :func:`expand_family`),
expanded at load into named conditions sharing one map pool and written back as its spec. The map
pools of different groups are disjoint (checked at load). Task sets load from and write back to
YAML, and :func:`sample_tasks` draws random tasks from ranges under a seed.

Vocabulary: a *task* is one driving condition; an *episode* is one drive from start to target,
collision or horizon under one task (on one drawn scenario); conditions may change between
episodes (``env.set_task``).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import random
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Sequence

import yaml

from adaptdrive.errors import ConfigError
from adaptdrive.schema import field, from_dict, set_path, to_dict

RouteKind = Literal["straight", "left", "right", "any", "navigation"]

#: MetaDrive block letters (``metadrive.component.pgblock``): S straight, C curve, r/R ramps,
#: X intersection, T T-junction, O roundabout, y/Y merge/split, P parking, $ split-merge...
METADRIVE_BLOCKS = set("SCrRXTOyYP$")

#: Named weather/lighting presets, backend-neutral parameters (CARLA's scale: 0-100, degrees).
#: The CARLA backend maps CamelCase names to ``carla.WeatherParameters`` presets of the same name.
WEATHER_PRESETS: dict[str, dict[str, float]] = {
    "clear": dict(precipitation=0, wetness=0, fog_density=0, sun_altitude=60, cloudiness=10),
    "cloudy": dict(precipitation=0, wetness=0, fog_density=0, sun_altitude=60, cloudiness=80),
    "wet": dict(precipitation=0, wetness=60, fog_density=0, sun_altitude=60, cloudiness=30),
    "rain": dict(precipitation=60, wetness=80, fog_density=10, sun_altitude=45, cloudiness=90),
    "heavy_rain": dict(precipitation=100, wetness=100, fog_density=20, sun_altitude=45, cloudiness=100),
    "fog": dict(precipitation=0, wetness=20, fog_density=70, sun_altitude=30, cloudiness=60),
    "dusk": dict(precipitation=0, wetness=0, fog_density=5, sun_altitude=5, cloudiness=30),
    "night": dict(precipitation=0, wetness=0, fog_density=0, sun_altitude=-60, cloudiness=20),
    "night_rain": dict(precipitation=60, wetness=80, fog_density=10, sun_altitude=-60, cloudiness=90),
    # CARLA 0.9 presets (the CoRL2017 weather indices: 1 ClearNoon, 3 WetNoon, 4 WetCloudyNoon,
    # 6 HardRainNoon, 8 ClearSunset, 14 SoftRainSunset). Parameters approximate CARLA's.
    "ClearNoon": dict(precipitation=0, wetness=0, fog_density=2, sun_altitude=75, cloudiness=5),
    "CloudyNoon": dict(precipitation=0, wetness=0, fog_density=3, sun_altitude=75, cloudiness=60),
    "WetNoon": dict(precipitation=0, wetness=50, fog_density=3, sun_altitude=75, cloudiness=5),
    "WetCloudyNoon": dict(precipitation=0, wetness=50, fog_density=3, sun_altitude=75, cloudiness=60),
    "MidRainyNoon": dict(precipitation=60, wetness=60, fog_density=3, sun_altitude=75, cloudiness=60),
    "HardRainNoon": dict(precipitation=100, wetness=90, fog_density=7, sun_altitude=75, cloudiness=100),
    "SoftRainNoon": dict(precipitation=30, wetness=50, fog_density=3, sun_altitude=75, cloudiness=20),
    "ClearSunset": dict(precipitation=0, wetness=0, fog_density=2, sun_altitude=15, cloudiness=5),
    "CloudySunset": dict(precipitation=0, wetness=0, fog_density=3, sun_altitude=15, cloudiness=60),
    "WetSunset": dict(precipitation=0, wetness=50, fog_density=2, sun_altitude=15, cloudiness=5),
    "WetCloudySunset": dict(precipitation=0, wetness=50, fog_density=2, sun_altitude=15, cloudiness=60),
    "MidRainSunset": dict(precipitation=60, wetness=60, fog_density=2, sun_altitude=15, cloudiness=80),
    "HardRainSunset": dict(precipitation=100, wetness=90, fog_density=7, sun_altitude=15, cloudiness=100),
    "SoftRainSunset": dict(precipitation=30, wetness=50, fog_density=2, sun_altitude=15, cloudiness=20),
    "ClearNight": dict(precipitation=0, wetness=0, fog_density=60, sun_altitude=-90, cloudiness=5),
    "CloudyNight": dict(precipitation=0, wetness=0, fog_density=60, sun_altitude=-90, cloudiness=60),
    "WetNight": dict(precipitation=0, wetness=50, fog_density=60, sun_altitude=-90, cloudiness=5),
    "HardRainNight": dict(precipitation=100, wetness=90, fog_density=100, sun_altitude=-90, cloudiness=100),
    "DustStorm": dict(precipitation=0, wetness=0, fog_density=2, sun_altitude=45, cloudiness=100),
}

#: CoRL2017 weather index -> CARLA preset name.
CORL_WEATHERS = {1: "ClearNoon", 3: "WetNoon", 4: "WetCloudyNoon", 6: "HardRainNoon",
                 8: "ClearSunset", 14: "SoftRainSunset"}

#: Largest map seed a task may name.
MAX_MAP_SEED = 10**7
#: Mixed into a map seed to draw its layout from a pool (:meth:`MapPool.layout`).
_LAYOUT_SALT = 0x1A7047

CARLA_TOWNS = ("Town01", "Town02", "Town03", "Town04", "Town05", "Town06", "Town07",
               "Town10HD", "Town11", "Town12", "Town13", "Town15")


def _check_range(path: str, value: list[int] | None, lo: int, hi: int) -> None:
    """A ``[lo, hi]`` integer range inside ``[lo, hi]`` bounds, or a one-line error naming ``path``."""
    if value is None:
        return
    if len(value) != 2:
        raise ConfigError(path, value, f"must be a range [lo, hi] of two integers in [{lo}, {hi}]")
    if value[0] > value[1]:
        raise ConfigError(path, value, "is a reversed range: [lo, hi] needs lo <= hi")
    if value[0] < lo or value[1] > hi:
        raise ConfigError(path, value, f"must lie in [{lo}, {hi}]")


@dataclass
class MapPool:
    """Where each episode's map comes from: drawn per episode from the reset seed (:func:`draw_scenario`).

    The map seed is drawn uniformly from ``seeds``; the layout of that seed from ``blocks`` (a
    block string each) or ``num_blocks`` (a block count; MetaDrive then draws the blocks from its
    default distribution, C S r R X T O, under the map seed), else the task's own ``map.blocks`` /
    ``map.num_blocks``. The layout is a function of the map seed alone, so a pool of N seeds is N
    maps. The spawn lane is drawn per episode from ``spawn_lanes`` (else MetaDrive draws it from
    the map seed). On MetaDrive the map seed also fixes the route, the destination and the
    traffic. A pool of one seed (``seeds: [s, s]``) is the fixed scenario of map seed ``s``.
    """

    seeds: list[int] = field(doc="[lo, hi]: map seeds drawn uniformly, both ends included ([s, s]: one map)",
                             factory=list)
    num_blocks: list[int] | None = field(None, doc="[lo, hi]: block count drawn uniformly (MetaDrive's default "
                                                   "block distribution picks the blocks)")
    blocks: list[str] | None = field(None, doc="block strings, one drawn uniformly per episode (instead of num_blocks)")
    spawn_lanes: list[int] | None = field(None, doc="[lo, hi]: spawn lane index on the first block, drawn uniformly "
                                                    "(None: MetaDrive draws it from the map seed)")

    def validate(self, path: str) -> None:
        if not self.seeds:
            raise ConfigError(f"{path}.seeds", self.seeds, "an empty pool: give seeds: [lo, hi]")
        _check_range(f"{path}.seeds", self.seeds, 0, MAX_MAP_SEED)
        _check_range(f"{path}.num_blocks", self.num_blocks, 1, 20)
        _check_range(f"{path}.spawn_lanes", self.spawn_lanes, 0, 3)
        if self.blocks is not None:
            if not self.blocks:
                raise ConfigError(f"{path}.blocks", self.blocks, "an empty pool: list at least one block string")
            for i, b in enumerate(self.blocks):
                bad = sorted(set(b) - METADRIVE_BLOCKS)
                if not b or bad:
                    raise ConfigError(f"{path}.blocks[{i}]", b, "must be a non-empty string of MetaDrive block "
                                      f"letters {''.join(sorted(METADRIVE_BLOCKS))}")
            if self.num_blocks is not None:
                raise ConfigError(f"{path}.num_blocks", self.num_blocks, "give either blocks or num_blocks, not both")

    @property
    def size(self) -> int:
        """Number of map seeds in the pool."""
        return self.seeds[1] - self.seeds[0] + 1

    def layout(self, seed: int) -> dict[str, Any]:
        """The ``map.blocks`` / ``map.num_blocks`` of map seed ``seed`` (a function of the seed alone; {} to keep the task's)."""
        if self.blocks is None and self.num_blocks is None:
            return {}
        rng = random.Random((int(seed) * 2654435761 + _LAYOUT_SALT) % (2**61 - 1))
        if self.blocks is not None:
            return {"blocks": rng.choice(self.blocks), "num_blocks": None}
        return {"blocks": None, "num_blocks": rng.randint(self.num_blocks[0], self.num_blocks[1])}


@dataclass
class MapSpec:
    """Where the task drives: a MetaDrive block string or block count with a seed, or a CARLA town."""

    blocks: str | None = field(None, doc="MetaDrive block sequence, e.g. 'SCX' (S straight, C curve, X intersection, T, O, r, R)")
    num_blocks: int | None = field(None, doc="MetaDrive: number of random blocks (used when blocks is unset)", ge=1, le=20)
    seed: int = field(0, doc="map seed (MetaDrive scenario seed; picks block layout and spawn)", ge=0, le=MAX_MAP_SEED)
    lane_num: int = field(2, doc="lanes per direction (MetaDrive)", ge=1, le=4)
    lane_width: float = field(3.5, doc="lane width in metres (MetaDrive)", ge=2.5, le=5.0)
    town: str | None = field(None, doc="CARLA town name, e.g. Town01")
    spawn_lane: int | None = field(None, doc="MetaDrive: spawn lane index on the first block (None: MetaDrive draws "
                                             "it from the map seed)", ge=0, le=3)
    pool: MapPool | None = field(None, doc="draw the map per episode from this pool (None: the fixed map above)")

    def validate(self, path: str) -> None:
        self._validate_pool(path)
        if self.blocks is not None:
            bad = sorted(set(self.blocks) - METADRIVE_BLOCKS)
            if not self.blocks or bad:
                raise ConfigError(f"{path}.blocks", self.blocks,
                                  f"must be a non-empty string of MetaDrive block letters {''.join(sorted(METADRIVE_BLOCKS))}")
            if self.num_blocks is not None:
                raise ConfigError(f"{path}.num_blocks", self.num_blocks, "give either blocks or num_blocks, not both")
        if self.town is not None and self.town not in CARLA_TOWNS:
            raise ConfigError(f"{path}.town", self.town, "must be one of " + ", ".join(CARLA_TOWNS))
        if self.spawn_lane is not None and self.spawn_lane >= self.lane_num:
            raise ConfigError(f"{path}.spawn_lane", self.spawn_lane, f"must be below lane_num ({self.lane_num})")

    def _validate_pool(self, path: str) -> None:
        pool = self.pool
        if pool is None:
            return
        if self.town is not None:
            raise ConfigError(f"{path}.pool", to_dict(pool), "a map pool draws MetaDrive maps; a CARLA town has none")
        if (pool.blocks is not None or pool.num_blocks is not None) and (self.blocks or self.num_blocks):
            key = "blocks" if self.blocks else "num_blocks"
            raise ConfigError(f"{path}.{key}", getattr(self, key), "the pool draws the layout (pool.blocks or "
                              "pool.num_blocks); leave map.blocks and map.num_blocks unset")
        if pool.spawn_lanes is not None and pool.spawn_lanes[1] >= self.lane_num:
            raise ConfigError(f"{path}.pool.spawn_lanes", pool.spawn_lanes,
                              f"must be below lane_num ({self.lane_num})")

    def seed_range(self) -> tuple[int, int]:
        """The map seeds this map may use: the pool's ``[lo, hi]``, or ``(seed, seed)``."""
        return (self.pool.seeds[0], self.pool.seeds[1]) if self.pool is not None else (self.seed, self.seed)


@dataclass
class RouteSpec:
    """Which way the route goes, and optionally its start and end."""

    kind: RouteKind = field("any", doc="route shape: straight, left, right (one turn), navigation or any")
    start: int | None = field(None, doc="start spawn-point index (CARLA); MetaDrive picks from the map seed", ge=0)
    end: int | None = field(None, doc="end spawn-point index (CARLA)", ge=0)
    length: float | None = field(None, doc="target distance along the route in metres (None: the map's end)", gt=0)


@dataclass
class TrafficSpec:
    """Other road users."""

    vehicle_density: float = field(0.0, doc="vehicles per lane-metre scale (MetaDrive traffic_density)", ge=0.0, le=1.0)
    vehicles: int | None = field(None, doc="number of NPC vehicles (CARLA; MetaDrive uses vehicle_density)", ge=0, le=500)
    pedestrians: int = field(0, doc="number of pedestrians", ge=0, le=500)
    obstacles: float = field(0.0, doc="probability of a static obstacle/accident per block", ge=0.0, le=1.0)
    behaviour: Literal["normal", "aggressive", "cautious"] = field(
        "normal", doc="NPC driving style (speed and gap of traffic)")


@dataclass
class WeatherSpec:
    """Weather and lighting: a preset, optionally with parameters overridden."""

    preset: str | None = field("clear", doc="weather preset name (see adaptdrive.tasks.WEATHER_PRESETS)")
    precipitation: float | None = field(None, doc="rain intensity 0-100", ge=0, le=100)
    wetness: float | None = field(None, doc="road wetness 0-100 (lowers tyre friction)", ge=0, le=100)
    fog_density: float | None = field(None, doc="fog density 0-100 (limits visibility)", ge=0, le=100)
    sun_altitude: float | None = field(None, doc="sun altitude in degrees; below 0 is night", ge=-90, le=90)
    cloudiness: float | None = field(None, doc="cloud cover 0-100", ge=0, le=100)

    def validate(self, path: str) -> None:
        if self.preset is not None and self.preset not in WEATHER_PRESETS:
            raise ConfigError(f"{path}.preset", self.preset, "must be one of " + ", ".join(WEATHER_PRESETS))

    def resolved(self) -> dict[str, float]:
        """Effective parameters: the preset's, overridden by every field set explicitly."""
        params = dict(WEATHER_PRESETS.get(self.preset or "clear", WEATHER_PRESETS["clear"]))
        for key in ("precipitation", "wetness", "fog_density", "sun_altitude", "cloudiness"):
            val = getattr(self, key)
            if val is not None:
                params[key] = float(val)
        return params


@dataclass
class VehicleSpec:
    """Ego-vehicle characteristics (None: the backend's default)."""

    engine_force: float | None = field(None, doc="max engine force (MetaDrive default ~800)", gt=0, le=5000)
    brake_force: float | None = field(None, doc="max brake force (MetaDrive default ~130)", gt=0, le=2000)
    max_steering: float | None = field(None, doc="max steering angle in degrees (MetaDrive default 40)", gt=0, le=90)
    tyre_friction: float | None = field(None, doc="tyre friction coefficient (MetaDrive default 0.9); multiplied by the weather's wetness factor", gt=0, le=3)
    mass: float | None = field(None, doc="vehicle mass in kg (MetaDrive default 1100)", gt=100, le=10000)


@dataclass
class DrivingTask:
    """One driving condition T_i of the task distribution p(T)."""

    name: str = field(doc="unique task name")
    map: MapSpec = field(doc="map or town", factory=MapSpec)
    route: RouteSpec = field(doc="route shape", factory=RouteSpec)
    traffic: TrafficSpec = field(doc="traffic", factory=TrafficSpec)
    weather: WeatherSpec = field(doc="weather and lighting", factory=WeatherSpec)
    vehicle: VehicleSpec = field(doc="vehicle characteristics", factory=VehicleSpec)
    horizon: int = field(500, doc="episode step limit (truncation, not termination); with horizon_per_m its upper "
                                  "bound", ge=10, le=100000)
    horizon_per_m: float | None = field(None, doc="steps per metre of the episode's route: the step limit is then "
                                                  "max(horizon_min, ceil(horizon_per_m x route length)), at most "
                                                  "horizon (None: horizon, fixed)", gt=0, le=100)
    horizon_min: int = field(10, doc="with horizon_per_m: the step limit of the shortest routes", ge=10, le=100000)

    def validate(self, path: str) -> None:
        if not self.name or not self.name.replace("-", "").replace("_", "").replace(".", "").isalnum():
            raise ConfigError(f"{path}.name", self.name, "must be a non-empty name of letters, digits, '-', '_' or '.'")
        if self.horizon_min > self.horizon:
            raise ConfigError(f"{path}.horizon_min", self.horizon_min, f"must be <= horizon ({self.horizon})")
        if self.map.pool is not None and self.route.kind in ("straight", "left", "right"):
            raise ConfigError(f"{path}.route.kind", self.route.kind, "a map pool draws the route with the map; use "
                              "route.kind 'any' or 'navigation' (or a fixed map for a straight, left or right route)")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (YAML)."""
        return to_dict(self)

    def condition_key(self) -> tuple:
        """Everything but the name: two tasks with the same key are the same condition."""
        d = self.to_dict()
        d.pop("name")
        return tuple(sorted((k, repr(v)) for k, v in d.items()))

    @classmethod
    def from_dict(cls, data: Any, path: str = "task") -> "DrivingTask":
        """Strictly validated construction (unknown keys refused)."""
        return from_dict(cls, data, path)


#: Mixed into the episode seed of a scenario draw, so the draw's generator is not the reset seed's own.
_SCENARIO_SALT = 0x5CE9A21


def draw_scenario(task: DrivingTask, episode_seed: int) -> DrivingTask:
    """The concrete single-scenario task of one episode of ``task``, drawn from its map pool.

    Pure: the same task and seed give the same scenario in any process. The episode seed picks
    the map seed (uniform in ``pool.seeds``) and then the spawn lane (``pool.spawn_lanes``, else
    the task's); the map seed alone picks the layout (a string of ``pool.blocks`` or a count in
    ``pool.num_blocks``, else the task's own), so each seed of a pool is one map. Every other
    field is the condition's. A task without a pool is returned as it is (the same object), so
    such tasks behave exactly as before pools existed.

    Args:
        task: a condition, possibly with ``map.pool``.
        episode_seed: the episode's reset seed (the samplers derive it from the collection's seed).

    Returns:
        ``task`` itself, or a copy with a fixed map (``map.pool`` None) and the same name.
    """
    pool = task.map.pool
    if pool is None:
        return task
    rng = random.Random((int(episode_seed) * 2654435761 + _SCENARIO_SALT) % (2**61 - 1))
    seed = rng.randint(pool.seeds[0], pool.seeds[1])
    changes: dict[str, Any] = {"seed": seed, "pool": None, **pool.layout(seed)}
    if pool.spawn_lanes is not None:
        changes["spawn_lane"] = rng.randint(pool.spawn_lanes[0], pool.spawn_lanes[1])
    return dataclasses.replace(task, map=dataclasses.replace(task.map, **changes))


def distinct_draws(tasks: Sequence[DrivingTask], n: int, seed: int, tries: int = 50) -> list[DrivingTask]:
    """``n`` concrete scenarios of a group, on distinct maps where the pools allow: for evaluations.

    Scenario ``i`` is a draw (:func:`draw_scenario`) of condition ``tasks[i mod len(tasks)]``; a
    draw whose map seed an earlier scenario has is drawn again with the next seed, up to
    ``tries`` times (then it is kept: a group of fixed maps, or a pool smaller than ``n``, has
    fewer distinct maps than scenarios). Pure: the same arguments give the same scenarios. Which
    maps are chosen depends on nothing but the seeds, never on any driver's results.

    Raises:
        ConfigError: ``tasks`` is empty or ``n`` < 1.
    """
    if not tasks:
        raise ConfigError("tasks", [], "distinct_draws needs at least one task")
    if n < 1:
        raise ConfigError("episodes", n, "must be >= 1")
    used: set[int] = set()
    out = []
    for i in range(n):
        cond = tasks[i % len(tasks)]
        for j in range(tries):
            scenario = draw_scenario(cond, (int(seed) * 1_000_003 + i) * 101 + j)
            if scenario.map.seed not in used or cond.map.pool is None:
                break
        used.add(scenario.map.seed)
        out.append(scenario)
    return out


def episode_horizon(task: DrivingTask, route_length_m: float) -> int:
    """The step limit of an episode whose route is ``route_length_m`` long (see ``DrivingTask.horizon_per_m``).

    ``task.horizon`` when ``horizon_per_m`` is unset; else ``ceil(horizon_per_m x length)``, at
    least ``horizon_min`` and at most ``horizon``.
    """
    if task.horizon_per_m is None:
        return int(task.horizon)
    steps = math.ceil(float(task.horizon_per_m) * max(0.0, float(route_length_m)))
    return int(min(task.horizon, max(task.horizon_min, steps)))


Group = Literal["seen", "unseen", "validation", "sampled", "heldout"]
#: The task groups of a task set, in file order; ``validation``, ``sampled`` and ``heldout`` may be empty.
GROUPS: tuple[str, ...] = ("seen", "unseen", "validation", "sampled", "heldout")
_REQUIRED_GROUPS = ("seen", "unseen")
#: Keys of a family spec (``{family: {...}}`` in place of a group's task list).
FAMILY_KEYS = ("count", "seed", "base", "ranges", "pool", "prefix")


@dataclass
class TaskSet:
    """Named tasks in groups: ``seen``, ``unseen`` and the optional ``validation``, ``sampled`` and ``heldout``.

    ``seen`` tasks are for meta-training, ``unseen`` ones for test-time adaptation,
    ``validation`` ones (default: none) for choosing hyperparameters on tasks of neither group,
    ``sampled`` ones (default: none) a second unseen group drawn from ranges (``tasks sample``),
    and ``heldout`` ones (default: none) seen-range conditions on maps outside every other
    group's pool (map generalisation alone). A group given as a family (``families[group]``, the
    spec it was expanded from) is written back as that spec.
    """

    name: str
    seen: list[DrivingTask]
    unseen: list[DrivingTask]
    description: str = ""
    backend: str = "metadrive"
    validation: list[DrivingTask] = dataclasses.field(default_factory=list)
    sampled: list[DrivingTask] = dataclasses.field(default_factory=list)
    heldout: list[DrivingTask] = dataclasses.field(default_factory=list)
    families: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)

    @property
    def train_tasks(self) -> list[DrivingTask]:
        """Meta-World's name for the seen tasks."""
        return self.seen

    @property
    def test_tasks(self) -> list[DrivingTask]:
        """Meta-World's name for the unseen tasks."""
        return self.unseen

    def group(self, group: str) -> list[DrivingTask]:
        """The tasks of ``group`` (one of :data:`GROUPS`; all but seen and unseen may be empty)."""
        if group not in GROUPS:
            raise ConfigError("group", group, "must be one of " + ", ".join(repr(g) for g in GROUPS))
        return getattr(self, group)

    def all_tasks(self) -> list[tuple[str, DrivingTask]]:
        """``(group, task)`` of every task: seen, unseen, validation, sampled, then heldout, each in file order."""
        return [(grp, t) for grp in GROUPS for t in self.group(grp)]

    def get(self, name: str) -> tuple[DrivingTask, str]:
        """Task and group by name."""
        for grp, t in self.all_tasks():
            if t.name == name:
                return t, grp
        raise ConfigError("task", name, "must be one of " + ", ".join(t.name for _, t in self.all_tasks()))

    def validate(self, file: str | None = None) -> None:
        """Non-empty seen and unseen groups, unique names, every group's conditions distinct from the others'.

        An unseen task may not be a seen condition; a validation task may be neither a seen nor an
        unseen condition (choosing hyperparameters on it must not be choosing them on either); a
        sampled task may be none of those, nor a heldout one. The map pools of different groups are
        disjoint in map seeds, also against the fixed map seeds of other groups (see
        :meth:`_check_disjoint_maps`).
        """
        for grp in _REQUIRED_GROUPS:
            if not self.group(grp):
                raise ConfigError(grp, [], "must list at least one task", file=file)
        names: dict[str, str] = {}
        for grp in GROUPS:
            for i, t in enumerate(self.group(grp)):
                if t.name in names:
                    raise ConfigError(f"{grp}[{i}].name", t.name,
                                      f"duplicate task name (already in {names[t.name]})", file=file)
                names[t.name] = grp
        earlier: dict[tuple, tuple[str, str]] = {}
        for grp in GROUPS:
            for i, t in enumerate(self.group(grp)):
                other = earlier.get(t.condition_key())
                if other is not None and other[0] != grp:
                    raise ConfigError(f"{grp}[{i}]", t.name,
                                      f"is the same condition as {other[0]} task {other[1]!r}; {grp} tasks must "
                                      f"differ from {' and '.join(GROUPS[:GROUPS.index(grp)])} ones", file=file)
            earlier.update({t.condition_key(): (grp, t.name) for t in self.group(grp)})
        self._check_disjoint_maps(file)

    def _map_seeds(self, grp: str) -> tuple[dict[tuple[int, int], str], dict[int, str]]:
        """A group's map pools (seed range -> key path) and fixed MetaDrive map seeds (seed -> key path)."""
        pools: dict[tuple[int, int], str] = {}
        fixed: dict[int, str] = {}
        for i, t in enumerate(self.group(grp)):
            if t.map.town is not None:
                continue
            if t.map.pool is not None:
                where = f"{grp}.family.pool.seeds" if grp in self.families else f"{grp}[{i}].map.pool.seeds"
                pools.setdefault(t.map.seed_range(), where)
            else:
                fixed.setdefault(t.map.seed, f"{grp}[{i}].map.seed")
        return pools, fixed

    def _check_disjoint_maps(self, file: str | None) -> None:
        """Map pools of different groups share no map seed, nor does a pool hold another group's fixed seed.

        Fixed seeds of different groups are not compared with each other (two fixed tasks on
        one map seed are two conditions of one map, as in the CARLA suites' towns).
        """
        seeds = {grp: self._map_seeds(grp) for grp in GROUPS}
        for i, g1 in enumerate(GROUPS):
            for g2 in GROUPS[i + 1:]:
                for (later, other) in ((g2, g1), (g1, g2)):
                    pools, _ = seeds[later]
                    other_pools, other_fixed = seeds[other]
                    for (lo, hi), where in pools.items():
                        clash = next((f"the {other} pool [{a}, {b}] ({w})" for (a, b), w in other_pools.items()
                                      if a <= hi and lo <= b), None)
                        clash = clash or next((f"{other} map seed {s} ({w})" for s, w in other_fixed.items()
                                               if lo <= s <= hi), None)
                        if clash:
                            raise ConfigError(where, [lo, hi], f"overlaps {clash}; the map pools of different "
                                              "groups must be disjoint", file=file)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form; the optional groups only when the set has such tasks; families as their specs."""
        out: dict[str, Any] = {"name": self.name, "description": self.description, "backend": self.backend}
        for grp in GROUPS:
            if grp in self.families:
                out[grp] = {"family": copy.deepcopy(self.families[grp])}
            elif grp in _REQUIRED_GROUPS or self.group(grp):
                out[grp] = [t.to_dict() for t in self.group(grp)]
        return out

    def digest(self) -> str:
        """SHA-256 of the set's definition (every group, task and family; not its description).

        Recorded in a run's run.json at creation (``suite_digest``) so that ``run.train_from`` can tell a
        suite edited under the same name from the one a source run trained on.
        """
        data = {k: v for k, v in self.to_dict().items() if k != "description"}
        return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()

    def to_yaml(self, path: str | Path | None = None) -> str:
        """YAML text of this task set; written to ``path`` when given."""
        text = yaml.safe_dump(self.to_dict(), sort_keys=False)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_dict(cls, data: Any, file: str | None = None) -> "TaskSet":
        """Build and validate a task set; ``defaults`` are merged into every task (and every family's base)."""
        try:
            if not isinstance(data, dict):
                raise ConfigError("<root>", data, "a task file must be a mapping with keys name, seen, unseen "
                                  "(and optionally validation, sampled, heldout)")
            allowed = {"name", "description", "backend", "defaults", *GROUPS}
            for key in data:
                if key not in allowed:
                    raise ConfigError(str(key), data[key], "unknown key; allowed keys: " + ", ".join(sorted(allowed)))
            defaults = data.get("defaults") or {}
            if not isinstance(defaults, dict):
                raise ConfigError("defaults", defaults, "must be a mapping of task fields")
            groups: dict[str, list[DrivingTask]] = {}
            families: dict[str, dict[str, Any]] = {}
            for grp in GROUPS:
                groups[grp], family = _load_group(grp, data.get(grp), defaults)
                if family is not None:
                    families[grp] = family
            name = data.get("name", Path(file).stem if file else "tasks")
            backend = data.get("backend", "metadrive")
            if not isinstance(name, str):
                raise ConfigError("name", name, "must be a string")
            if backend not in ("metadrive", "carla", "point"):
                raise ConfigError("backend", backend, "must be one of 'metadrive', 'carla', 'point'")
            ts = cls(name=name, description=str(data.get("description", "")), backend=backend, families=families,
                     **groups)
            ts.validate()
        except ConfigError as err:
            raise (err.with_file(file) if file and not err.file else err) from None
        return ts

    @classmethod
    def from_yaml(cls, path: str | Path) -> "TaskSet":
        """Load a task file (a path, or the name of a built-in suite)."""
        p = Path(path)
        if not p.exists() and str(path) in builtin_suites():
            p = _suite_path(str(path))
        if not p.exists():
            raise ConfigError("tasks", str(path), "no such file and no built-in suite of that name; built-in: "
                              + ", ".join(builtin_suites()))
        try:
            data = yaml.safe_load(p.read_text())
        except yaml.YAMLError as err:
            raise ConfigError("<yaml>", None, "", file=str(p), message=f"not valid YAML: {err}") from None
        return cls.from_dict(data, file=str(p))


def _load_group(grp: str, items: Any, defaults: dict[str, Any]) -> tuple[list[DrivingTask], dict[str, Any] | None]:
    """A group's tasks from its YAML value: a list of tasks, or ``{family: spec}`` (and then the spec)."""
    required = grp in _REQUIRED_GROUPS
    if isinstance(items, dict) and "family" in items:
        extra = sorted(set(items) - {"family"})
        if extra:
            raise ConfigError(f"{grp}.{extra[0]}", items[extra[0]], "unknown key; a family group is {family: {...}}")
        return expand_family(grp, items["family"], defaults)
    if items is None and not required:
        items = []
    if not isinstance(items, list) or (required and not items):
        raise ConfigError(grp, items, "must be a non-empty list of tasks or {family: {count, seed, base, ranges, "
                          "pool}}" if required else "must be a list of tasks (it may be empty) or a family")
    return [DrivingTask.from_dict(_merge(defaults, item, f"{grp}[{i}]"), f"{grp}[{i}]")
            for i, item in enumerate(items)], None


def _check_family_keys(where: str, spec: Any) -> None:
    """A family spec's keys and their types, or a one-line error naming ``{where}.<key>``."""
    if not isinstance(spec, dict):
        raise ConfigError(where, spec, "a family is a mapping with keys " + ", ".join(FAMILY_KEYS))
    for key in spec:
        if key not in FAMILY_KEYS:
            raise ConfigError(f"{where}.{key}", spec[key], "unknown key; allowed keys: " + ", ".join(FAMILY_KEYS))
    count, seed, prefix = spec.get("count"), spec.get("seed", 0), spec.get("prefix", "x")
    if not isinstance(count, int) or isinstance(count, bool) or count < 1:
        raise ConfigError(f"{where}.count", count, "must be an integer >= 1")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigError(f"{where}.seed", seed, "must be an integer")
    if not isinstance(prefix, str) or not prefix:
        raise ConfigError(f"{where}.prefix", prefix, "must be a non-empty string")
    for key in ("base", "ranges", "pool"):
        if spec.get(key) is not None and not isinstance(spec[key], dict):
            raise ConfigError(f"{where}.{key}", spec[key], "must be a mapping")


def expand_family(grp: str, spec: Any, defaults: dict[str, Any] | None = None) -> tuple[list[DrivingTask], dict[str, Any]]:
    """The ``count`` condition tasks of a family spec, and the spec as it is written back.

    A family is ``{count, seed, base, ranges, pool, prefix}``: ``count`` tasks named
    ``{prefix}-000``, ... (prefix: the group's name), each ``base`` (merged over the file's
    ``defaults``) with every dotted key of ``ranges`` drawn under ``seed`` by :func:`sample_tasks`,
    all sharing the map pool ``pool`` (``map.pool``). The same spec gives the same tasks.

    Raises:
        ConfigError: an unknown key, a bad count, seed, range or pool, naming ``{grp}.family.<key>``.
    """
    where = f"{grp}.family"
    _check_family_keys(where, spec)
    count, seed, prefix = spec.get("count"), spec.get("seed", 0), spec.get("prefix", grp)
    ranges = copy.deepcopy(spec.get("ranges") or {})
    for key in ranges:
        if key == "name" or key.startswith("map.pool"):
            raise ConfigError(f"{where}.ranges.{key}", ranges[key], "is set by the family (prefix, pool); not a range")
    base = _merge(defaults or {}, spec.get("base") or {}, f"{where}.base")
    written = {"count": count, "seed": seed, "base": copy.deepcopy(base), "ranges": ranges}
    if spec.get("pool") is not None:
        if isinstance(base.get("map"), dict) and base["map"].get("pool") is not None:
            raise ConfigError(f"{where}.base.map.pool", base["map"]["pool"], "give the pool once, as family.pool")
        from_dict(MapPool, spec["pool"], f"{where}.pool")
        written["pool"] = copy.deepcopy(spec["pool"])
        base = _merge(base, {"map": {"pool": copy.deepcopy(spec["pool"])}}, where)
    if prefix != grp:
        written["prefix"] = prefix
    try:
        tasks = sample_tasks(base, ranges, count, seed, prefix)
    except ConfigError as err:
        if err.path.startswith("ranges"):
            raise ConfigError(f"{where}.{err.path}", err.value, err.allowed, message=err.message) from None
        raise
    return tasks, written


def _merge(base: dict, over: Any, path: str) -> Any:
    if not isinstance(over, dict):
        return over  # the strict loader reports the type error with the path
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v, f"{path}.{k}")
        else:
            out[k] = v
    return out


def _suite_path(name: str) -> Path:
    return Path(str(resources.files("adaptdrive.suites").joinpath(f"{name}.yaml")))


def builtin_suites() -> list[str]:
    """Names of the task suites shipped with adaptdrive."""
    folder = Path(str(resources.files("adaptdrive.suites")))
    return sorted(p.stem for p in folder.glob("*.yaml"))


def load_taskset(name_or_path: str | Path) -> TaskSet:
    """A built-in suite by name, or a task file by path."""
    return TaskSet.from_yaml(name_or_path)


# ---------------------------------------------------------------------------------------- sampling
def _draw(spec: Any, rng: random.Random, path: str) -> Any:
    """One value from a range spec: ``[lo, hi]`` (uniform; integers if both are), ``{choice: [...]}``."""
    if isinstance(spec, dict):
        if set(spec) != {"choice"} or not isinstance(spec["choice"], list) or not spec["choice"]:
            raise ConfigError(path, spec, "a range is [lo, hi] or {choice: [a, b, ...]}")
        return copy.deepcopy(rng.choice(spec["choice"]))
    if isinstance(spec, list) and len(spec) == 2 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in spec
    ):
        lo, hi = spec
        if lo > hi:
            raise ConfigError(path, spec, "a range [lo, hi] needs lo <= hi")
        if isinstance(lo, int) and isinstance(hi, int):
            return rng.randint(lo, hi)
        return round(rng.uniform(float(lo), float(hi)), 4)
    raise ConfigError(path, spec, "a range is [lo, hi] or {choice: [a, b, ...]}")


def sample_tasks(base: dict[str, Any], ranges: dict[str, Any], n: int, seed: int, prefix: str) -> list[DrivingTask]:
    """Draw ``n`` tasks: ``base`` task fields with each dotted key of ``ranges`` drawn under ``seed``.

    Example ranges: ``{"map.seed": [0, 999], "traffic.vehicle_density": [0.0, 0.2],
    "weather.preset": {"choice": ["clear", "rain"]}}``. The same arguments give the same tasks.
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ConfigError("count", n, "must be an integer >= 1")
    if not isinstance(ranges, dict):
        raise ConfigError("ranges", ranges, "must be a mapping of dotted task fields to ranges")
    rng = random.Random(seed)
    tasks = []
    for i in range(n):
        data = copy.deepcopy(base or {})
        data["name"] = f"{prefix}-{i:03d}"
        for key in sorted(ranges):
            set_path(data, key, _draw(ranges[key], rng, f"ranges.{key}"))
        tasks.append(DrivingTask.from_dict(data, f"{prefix}[{i}]"))
    return tasks


def sample_taskset(spec: dict[str, Any], file: str | None = None) -> TaskSet:
    """A task set from a sampling spec.

    ``spec`` keys: ``name``, ``seed``, ``base`` (task fields shared by all), ``seen`` and ``unseen``,
    each ``{count: N, ranges: {dotted.field: range}}``, and optionally ``validation`` and ``sampled``
    of the same form. With ``extends`` (a built-in suite or a task file) the groups of that task set
    are kept and only the groups the spec lists are drawn (e.g. a ``sampled`` group for ``urban``).
    """
    try:
        if not isinstance(spec, dict):
            raise ConfigError("<root>", spec, "a sampling spec is a mapping with keys name, seed, base, seen, unseen")
        allowed = {"name", "seed", "base", "description", "backend", "extends", *GROUPS}
        for key in spec:
            if key not in allowed:
                raise ConfigError(str(key), spec[key], "unknown key; allowed keys: " + ", ".join(sorted(allowed)))
        seed = spec.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ConfigError("seed", seed, "must be an integer")
        groups: dict[str, list[DrivingTask]] = {"validation": [], "sampled": [], "heldout": []}
        families: dict[str, dict[str, Any]] = {}
        parent = None
        if "extends" in spec:
            if not isinstance(spec["extends"], str):
                raise ConfigError("extends", spec["extends"], "must name a built-in suite or a task file")
            parent = load_taskset(spec["extends"])
            groups.update({grp: list(parent.group(grp)) for grp in GROUPS})
            families = {grp: fam for grp, fam in parent.families.items() if grp not in spec}
        for offset, grp in enumerate(GROUPS):
            if grp not in spec and (grp not in _REQUIRED_GROUPS or parent is not None):
                continue
            g = spec.get(grp)
            if not isinstance(g, dict) or set(g) - {"count", "ranges", "base"}:
                raise ConfigError(grp, g, "must be a mapping with keys count, ranges (and optionally base)")
            base = _merge(spec.get("base") or {}, g.get("base") or {}, grp)
            groups[grp] = sample_tasks(base, g.get("ranges") or {}, g.get("count", 1), seed * 1000 + offset, grp)
        default = (parent.name, parent.description, parent.backend) if parent else ("sampled", "", "metadrive")
        ts = TaskSet(name=str(spec.get("name", default[0])), description=str(spec.get("description", default[1])),
                     backend=str(spec.get("backend", default[2])), families=families, **groups)
        ts.validate()
    except ConfigError as err:
        raise (err.with_file(file) if file and not err.file else err) from None
    return ts


def replace(task: DrivingTask, **changes: Any) -> DrivingTask:
    """A copy of ``task`` with top-level fields replaced."""
    return dataclasses.replace(task, **changes)
