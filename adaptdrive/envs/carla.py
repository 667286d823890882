"""``carla``: the CARLA 0.9.x backend, driving a real CARLA server through the ``carla`` client.

One :class:`CarlaEnv` talks to one server (worker ``i`` uses ``EnvConfig.carla_servers[i % n]``)
and owns that server's world while it lives:

* **Clock.** Synchronous mode with ``fixed_delta_seconds = 0.1`` (one env step = one
  ``world.tick()``, the only thing that advances the clock). The Traffic Manager on port
  ``carla_tm_port + i % n`` is synchronous too and seeded (``set_random_device_seed``). The world's
  original settings are restored on :meth:`CarlaEnv.close`.
* **Tasks.** :meth:`CarlaEnv.set_task` validates a :class:`~adaptdrive.tasks.DrivingTask` at once
  (an unsupported field raises :class:`~adaptdrive.errors.ConfigError` naming it); the next
  ``reset`` loads the town (only when it changes), sets the weather, plans a route of the requested
  kind from the map's spawn points and lane graph, spawns the ego with the requested physics, NPC
  vehicles on Traffic-Manager autopilot and AI-controlled walkers. ``info['task_fields']`` says how
  each field was realised (``exact`` / ``approx`` / ``refused``).
* **Observation.** The shared top-down contract ``(2 + frame_stack, obs_size, obs_size)`` uint8,
  rasterised with numpy from the map's waypoints and the actors' transforms, ego-centred, heading
  up, ``top_down_distance`` metres on a side:

  ========  =======================================================================
  channel   content
  ========  =======================================================================
  0         drivable lanes 128, the planned route's lanes 255
  1         lane edges (markings) 128, the ego's past positions 255
  2 ...     one frame per stacked step, newest first: other vehicles and walkers
            255, the ego 128 (all drawn in the current ego frame)
  ========  =======================================================================

  With ``perception_effects`` the raster is degraded by the task's weather as in MetaDrive
  (:mod:`adaptdrive.envs.perception`; CARLA's own weather only shows in camera images).
  With ``carla_camera`` a front RGB camera (88 x 200, the CoRL2017/CIL image size) is returned as
  ``info['rgb']`` (H, W, 3) uint8.
* **Reward events.** Progress = metres along the planned route toward its end; speed from the
  ego's velocity; damage = cumulative norm of the collision sensor's normal impulses; sidewalk and
  opposite-lane overlaps = fractions of 9 points of the car's footprint whose lane (map waypoint,
  no projection) is a ``Sidewalk``, or a driving lane of the ego's route road whose ``lane_id``
  sign differs from the route lane's. Termination: arrival (route completion reaches
  ``success_on_route_completion``), any collision, or the whole footprint off every lane;
  truncation at ``task.horizon``.
* **Actors.** Everything the env spawns (ego, sensors, NPCs, walkers, walker controllers) is
  destroyed at every reset, at close and when a reset or step raises.
"""

from __future__ import annotations

import importlib
import math
import queue
import threading
import warnings
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from adaptdrive.envs import perception, raster
from adaptdrive.envs.base import EnvConfig, EpisodeTracker, StepEvents, action_space, draw_speed_bar, observation_space
from adaptdrive.errors import BackendUnavailable, ConfigError
from adaptdrive.tasks import CARLA_TOWNS, DrivingTask

#: Seconds per step (synchronous mode, fixed delta).
FIXED_DELTA = 0.1
#: Client timeout while a town loads (loading takes longer than an ordinary call).
LOAD_TIMEOUT = 120.0
#: Route planning: metres between waypoints.
ROUTE_STEP = 2.0
#: Default route lengths in metres when ``route.length`` is unset.
DEFAULT_LENGTH = {"straight": 100.0, "left": 0.0, "right": 0.0, "navigation": 250.0, "any": 150.0}
#: Metres a one-turn route continues after the junction.
AFTER_TURN = 30.0
#: Longest walk when planning a route, metres.
MAX_WALK = 3000.0
#: Forward RGB camera (CoRL2017 / conditional-imitation-learning size), rows x columns.
CAMERA_SHAPE = (88, 200)
EGO_BLUEPRINT = "vehicle.lincoln.mkz_2020"
#: MetaDrive defaults the task's vehicle fields are relative to (see ``VehicleSpec``).
REF_ENGINE_FORCE, REF_BRAKE_FORCE, REF_FRICTION = 800.0, 130.0, 0.9
#: Traffic Manager settings per ``traffic.behaviour``: (% below speed limit, gap in metres).
BEHAVIOUR = {"normal": (30.0, 2.5), "aggressive": (0.0, 1.0), "cautious": (50.0, 5.0)}
_WEATHER_FIELDS = {"precipitation": "precipitation", "wetness": "wetness", "fog_density": "fog_density",
                   "sun_altitude": "sun_altitude_angle", "cloudiness": "cloudiness"}
_WEATHER_COPY = ("cloudiness", "precipitation", "precipitation_deposits", "wind_intensity",
                 "sun_azimuth_angle", "sun_altitude_angle", "fog_density", "fog_distance", "wetness",
                 "fog_falloff", "scattering_intensity", "mie_scattering_scale", "rayleigh_scattering_scale",
                 "dust_storm")

START_HINT = (
    "Start a CARLA 0.9.16 server first, e.g.\n"
    "  docker run -d --rm --privileged --gpus all --net=host carlasim/carla:0.9.16 "
    "bash ./CarlaUE4.sh -RenderOffScreen -carla-rpc-port={port}\n"
    "or ./CarlaUE4.sh -RenderOffScreen -carla-rpc-port={port} from an extracted release, and make "
    "env.carla_servers name its host and port (one server per sampler worker)."
)


def import_carla() -> ModuleType:
    """The ``carla`` client module, imported on first use.

    Raises:
        BackendUnavailable: The package is not installed.
    """
    try:
        return importlib.import_module("carla")
    except (ImportError, OSError) as err:
        raise BackendUnavailable(
            f"the CARLA backend needs the CARLA client: pip install 'adaptdrive[carla]' "
            f"(carla==0.9.16, Python 3.11) — import failed: {err}") from None


def _wrap(deg: float) -> float:
    """An angle in degrees wrapped to (-180, 180]."""
    d = (deg + 180.0) % 360.0 - 180.0
    return 180.0 if d == -180.0 else d


def _town_name(name: str) -> str:
    """``'/Game/Carla/Maps/Town01'`` or ``'Carla/Maps/Town01'`` -> ``'Town01'``."""
    return name.rstrip("/").split("/")[-1]


# --------------------------------------------------------------------------------------------- routes
@dataclass
class Route:
    """A planned route: dense waypoints from start to end and the turns taken at junctions."""

    waypoints: list[Any]
    turns: list[float]  # heading change in degrees at each junction passed (+ right, - left)
    xy: np.ndarray = field(init=False)
    cum: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.xy = np.array([[w.transform.location.x, w.transform.location.y] for w in self.waypoints], np.float64)
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1) if len(self.xy) > 1 else np.zeros(0)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    @property
    def heading_change(self) -> float:
        """Heading at the end minus heading at the start, degrees (+ right in CARLA)."""
        return _wrap(self.waypoints[-1].transform.rotation.yaw - self.waypoints[0].transform.rotation.yaw)

    def project(self, x: float, y: float, hint: int) -> tuple[int, float]:
        """Nearest route segment to ``(x, y)`` near index ``hint``: (segment index, metres along the route)."""
        n = len(self.xy)
        if n < 2:
            return 0, 0.0
        lo, hi = max(0, hint - 10), min(n - 1, hint + 60)
        a, b = self.xy[lo:hi], self.xy[lo + 1:hi + 1]
        ab = b - a
        t = np.clip(((np.array([x, y]) - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-9), 0.0, 1.0)
        d = np.linalg.norm(a + ab * t[:, None] - np.array([x, y]), axis=1)
        k = int(np.argmin(d))
        i = lo + k
        return i, float(self.cum[i] + t[k] * (self.cum[i + 1] - self.cum[i]))


def _junction_turn(cand: Any, yaw_before: float, limit: float = 80.0) -> float:
    """Heading change through the junction that ``cand`` (a waypoint at or in it) enters."""
    wp, travelled = cand, 0.0
    while wp.is_junction and travelled < limit:
        nxt = wp.next(ROUTE_STEP)
        if not nxt:
            break
        wp, travelled = nxt[0], travelled + ROUTE_STEP
    return _wrap(wp.transform.rotation.yaw - yaw_before)


Chooser = Callable[[list[Any], list[float], int], int | None]


def _walk(start: Any, length: float, choose: Chooser, stop_after_turn: float | None = None) -> Route:
    """Follow lanes from ``start`` for ``length`` metres, asking ``choose`` at every branch.

    ``choose(candidates, turns, n_turns_so_far)`` returns the index to take or None to stop.
    With ``stop_after_turn`` the walk ends that many metres after the first turn's junction.
    """
    wps, turns = [start], []
    wp, travelled, pending, after = start, 0.0, False, None
    last_road_yaw = start.transform.rotation.yaw
    while travelled < MAX_WALK:
        if travelled >= length and (stop_after_turn is None or (after is not None and travelled - after >= stop_after_turn)):
            break
        nxt = wp.next(ROUTE_STEP)
        if not nxt:
            break
        if len(nxt) > 1:
            cand_turns = [_junction_turn(c, last_road_yaw) for c in nxt]
            k = choose(nxt, cand_turns, sum(abs(t) >= 45 for t in turns))
            if k is None:
                break
            nxt, pending = [nxt[k]], True
        elif nxt[0].is_junction and not wp.is_junction:
            pending = True
        wp = nxt[0]
        wps.append(wp)
        travelled += ROUTE_STEP
        if pending and not wp.is_junction:
            turns.append(_wrap(wp.transform.rotation.yaw - last_road_yaw))
            pending = False
            if after is None and abs(turns[-1]) >= 45:
                after = travelled
        if not wp.is_junction:
            last_road_yaw = wp.transform.rotation.yaw
    return Route(wps, turns)


def _straightest(turns: list[float]) -> int:
    return int(np.argmin([abs(t) for t in turns]))


def _chooser(kind: str, rng: np.random.Generator) -> Chooser:
    """The branch policy of a route kind."""
    def straight(c: list[Any], t: list[float], n: int) -> int | None:
        k = _straightest(t)
        return k if abs(t[k]) < 30 else None

    def turn(sign: float) -> Chooser:
        def pick(c: list[Any], t: list[float], n: int) -> int | None:
            if n == 0:
                ok = [i for i, a in enumerate(t) if 45 <= sign * a <= 135]
                if ok:
                    return int(rng.choice(ok))
            k = _straightest(t)
            return k if abs(t[k]) < 30 or n > 0 else None
        return pick

    def random_branch(c: list[Any], t: list[float], n: int) -> int | None:
        return int(rng.integers(len(c)))

    return {"straight": straight, "left": turn(-1.0), "right": turn(1.0)}.get(kind, random_branch)


def route_matches(route: Route, kind: str, length: float) -> bool:
    """Whether ``route`` is a route of ``kind`` (straight, left, right, navigation, any)."""
    big = [t for t in route.turns if abs(t) >= 45]
    if kind == "straight":
        return not big and abs(route.heading_change) < 30 and route.length >= 0.5 * length
    if kind in ("left", "right"):
        sign = -1.0 if kind == "left" else 1.0
        return len(big) == 1 and 45 <= sign * big[0] <= 135 and 45 <= sign * route.heading_change <= 135
    if kind == "navigation":
        return len(big) >= 1 and route.length >= 0.5 * length
    return route.length >= min(0.5 * length, 20.0)


def plan_route(carla_map: Any, kind: str, rng: np.random.Generator, start: int | None = None,
               end: int | None = None, length: float | None = None, tries: int = 60) -> Route:
    """A route of ``kind`` from the map's spawn points and lane graph.

    Args:
        carla_map: A ``carla.Map``.
        kind: straight (end ahead, heading change < 30 deg), left / right (one junction turn of
            -/+ 45..135 deg; CARLA's yaw grows clockwise, so right is +), navigation (longer, at
            least one turn) or any.
        rng: Draws the start spawn point and branch choices.
        start: Spawn-point index of the start (else drawn).
        end: Spawn-point index of the end: the route then follows the lane graph to it.
        length: Target length in metres (else :data:`DEFAULT_LENGTH`).
        tries: Start points tried before giving up.

    Raises:
        ConfigError: No such spawn point, or no route of ``kind`` found.
    """
    points = carla_map.get_spawn_points()
    for name, idx in (("route.start", start), ("route.end", end)):
        if idx is not None and not 0 <= idx < len(points):
            raise ConfigError(name, idx, f"must be a spawn-point index 0..{len(points) - 1} of this town")
    if end is not None:
        return _route_to(carla_map, points[start if start is not None else int(rng.integers(len(points)))],
                         points[end])
    target = float(length or DEFAULT_LENGTH.get(kind, 150.0))
    order = [start] if start is not None else list(rng.permutation(len(points))[:tries])
    for i in order:
        wp = carla_map.get_waypoint(points[i].location)
        if wp is None:
            continue
        for _ in range(3):
            after = AFTER_TURN if kind in ("left", "right") else None
            route = _walk(wp, target, _chooser(kind, rng), stop_after_turn=after)
            if route_matches(route, kind, target):
                return route
    where = f"from spawn point {start}" if start is not None else f"from {len(order)} spawn points"
    raise ConfigError("route.kind", kind, f"no such route found {where} of this town"
                      + (f" with length {target:g} m" if length else ""))


def _route_to(carla_map: Any, start_tf: Any, end_tf: Any, max_len: float = 3000.0) -> Route:
    """Breadth-first search over branch choices from ``start_tf`` to the lane at ``end_tf``."""
    start = carla_map.get_waypoint(start_tf.location)
    goal = end_tf.location
    frontier: list[tuple[Any, list[Any]]] = [(start, [start])]
    seen: set[tuple[int, int, int, int]] = set()
    while frontier:
        wp, path = frontier.pop(0)
        while True:
            if wp.transform.location.distance(goal) < ROUTE_STEP * 1.5:
                return _route_from_path(path)
            if len(path) * ROUTE_STEP > max_len:
                break
            nxt = wp.next(ROUTE_STEP)
            if len(nxt) != 1:
                for c in nxt:
                    key = (c.road_id, c.section_id, c.lane_id, int(c.s))
                    if key not in seen:
                        seen.add(key)
                        frontier.append((c, path + [c]))
                break
            wp = nxt[0]
            path.append(wp)
    raise ConfigError("route.end", None, "is not reachable from route.start along the lanes of this town")


def _route_from_path(path: list[Any]) -> Route:
    turns, before, inside = [], path[0].transform.rotation.yaw, False
    for wp in path[1:]:
        if wp.is_junction:
            inside = True
            continue
        if inside:
            turns.append(_wrap(wp.transform.rotation.yaw - before))
            inside = False
        before = wp.transform.rotation.yaw
    return Route(path, turns)


# ------------------------------------------------------------------------------------------- the env
@dataclass
class _TownCache:
    """Per-town static data: the road and marking layers and the spawn points."""

    road: raster.WorldLayer
    markings: raster.WorldLayer
    n_spawn_points: int


class CarlaEnv(gym.Env):
    """The CARLA backend (see the module docstring for the channel mapping and reward events).

    Args:
        cfg: Environment config (``carla_servers``, ``carla_timeout``, ``carla_tm_port``, ...).
        worker_index: Sampler worker number; selects the server ``cfg.carla_servers[i % n]``.

    Raises:
        BackendUnavailable: ``carla`` is not installed, or no server answers within
            ``cfg.carla_timeout`` seconds.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, cfg: EnvConfig, worker_index: int = 0) -> None:
        self.cfg = cfg
        self.observation_space = observation_space(cfg)
        self.action_space = action_space()
        self.tracker = EpisodeTracker(cfg.reward)
        self.task = DrivingTask(name="carla-default")
        self._task_fields: dict[str, str] = {}
        self.worker_index = worker_index
        self.carla = import_carla()
        n = len(cfg.carla_servers)
        if n == 0:
            raise ConfigError("env.carla_servers", [], "must list at least one CARLA server")
        self.server = cfg.carla_servers[worker_index % n]
        self.tm_port = cfg.carla_tm_port + worker_index % n
        self._lock = threading.Lock()
        self._images: queue.Queue = queue.Queue()
        self._actor_ids: list[int] = []
        self._sensors: list[Any] = []
        self._controllers: list[Any] = []
        self._others: list[Any] = []
        self.ego: Any = None
        self.route: Route | None = None
        self._towns: dict[str, _TownCache] = {}
        self._closed = False
        self._original_settings: Any = None
        self._seed = int(worker_index)
        self._connect()

    # ------------------------------------------------------------------ connection and clock
    def _connect(self) -> None:
        c, srv = self.carla, self.server
        self.client = c.Client(srv.host, int(srv.port))
        self.client.set_timeout(float(self.cfg.carla_timeout))
        try:
            server_version = self.client.get_server_version()
            self.world = self.client.get_world()
        except RuntimeError as err:
            raise BackendUnavailable(
                f"no CARLA server answered at {srv.host}:{srv.port} within {self.cfg.carla_timeout:g} s "
                f"(env.carla_timeout) — {err}.\n" + START_HINT.format(port=srv.port)) from None
        client_version = self.client.get_client_version()
        if server_version != client_version:
            warnings.warn(f"CARLA server {server_version} and client {client_version} differ; "
                          f"install carla=={server_version}", stacklevel=2)
        self._original_settings = self.world.get_settings()
        self.tm = self.client.get_trafficmanager(self.tm_port)
        self._apply_sync()
        self._seed_tm(self._seed)

    def _apply_sync(self) -> None:
        settings = self.world.get_settings()
        settings.synchronous_mode = True
        settings.fixed_delta_seconds = FIXED_DELTA
        self.world.apply_settings(settings)
        self.tm.set_synchronous_mode(True)

    def _seed_tm(self, seed: int) -> None:
        self.tm.set_random_device_seed(int(seed))
        if hasattr(self.world, "set_pedestrians_seed"):
            self.world.set_pedestrians_seed(int(seed))

    def _tick(self) -> int:
        try:
            return int(self.world.tick(float(self.cfg.carla_timeout)))
        except RuntimeError as err:
            raise BackendUnavailable(f"the CARLA server at {self.server.host}:{self.server.port} stopped "
                                     f"answering: {err}") from err

    # ------------------------------------------------------------------ tasks
    def set_task(self, task: DrivingTask) -> None:
        """Use ``task`` from the next reset on.

        Raises:
            ConfigError: A field this backend cannot honour (named by its path).
        """
        self._task_fields = self.check_task(task)
        self.task = task

    def get_task(self) -> DrivingTask:
        return self.task

    def check_task(self, task: DrivingTask) -> dict[str, str]:
        """How each field of ``task`` is realised here; raises :class:`ConfigError` for a refusal."""
        m, t, v = task.map, task.traffic, task.vehicle
        if m.pool is not None or m.spawn_lane is not None or task.horizon_per_m is not None:
            key = "map.pool" if m.pool is not None else ("map.spawn_lane" if m.spawn_lane is not None
                                                         else "horizon_per_m")
            raise ConfigError(key, "set", "drawn MetaDrive maps and route-length horizons do not exist in CARLA; "
                              "leave it unset")
        if m.blocks is not None or m.num_blocks is not None:
            key = "map.blocks" if m.blocks is not None else "map.num_blocks"
            raise ConfigError(key, m.blocks or m.num_blocks,
                              "MetaDrive block maps do not exist in CARLA; set map.town (" + ", ".join(CARLA_TOWNS) + ")")
        if (m.lane_num, m.lane_width) != (2, 3.5):
            key = "map.lane_num" if m.lane_num != 2 else "map.lane_width"
            raise ConfigError(key, getattr(m, key.split(".")[1]), "CARLA towns have fixed lanes; leave it at its default")
        if t.obstacles > 0:
            raise ConfigError("traffic.obstacles", t.obstacles, "the CARLA backend spawns no static obstacles; must be 0")
        fields = {"map.town": "exact" if m.town else "approx", "map.seed": "exact", "route.kind": "exact",
                  "horizon": "exact", "weather": "exact", "traffic.pedestrians": "exact",
                  "traffic.behaviour": "approx"}
        if task.route.start is not None or task.route.end is not None:
            fields["route.start/end"] = "exact"
        if task.route.length is not None:
            fields["route.length"] = "exact"
        if t.vehicles is not None:
            fields["traffic.vehicles"] = "exact"
            if t.vehicle_density > 0:
                fields["traffic.vehicle_density"] = "refused"  # traffic.vehicles wins
        elif t.vehicle_density > 0:
            fields["traffic.vehicle_density"] = "approx"  # density x number of spawn points
        if task.weather.resolved().get("wetness", 0.0) > 0:
            fields["weather.wetness->tyre_friction"] = "approx"
        if self.cfg.perception_effects and not perception.params_from_weather(task.weather.resolved()).is_identity:
            fields["weather->top_down_view"] = "approx"
        for name, how in (("engine_force", "approx"), ("brake_force", "approx"), ("max_steering", "exact"),
                          ("tyre_friction", "approx"), ("mass", "exact")):
            if getattr(v, name) is not None:
                fields[f"vehicle.{name}"] = how
        return fields

    def _weather(self) -> Any:
        """``carla.WeatherParameters`` for the task: a CARLA preset or adaptdrive's parameters."""
        c, w = self.carla, self.task.weather
        out = c.WeatherParameters()
        preset = getattr(c.WeatherParameters, w.preset, None) if w.preset and w.preset[0].isupper() else None
        if preset is not None:
            for name in _WEATHER_COPY:
                if hasattr(preset, name):
                    setattr(out, name, getattr(preset, name))
            params = {k: getattr(w, k) for k in _WEATHER_FIELDS if getattr(w, k) is not None}
        else:
            params = w.resolved()
            out.precipitation_deposits = float(params.get("wetness", 0.0))
        for key, value in params.items():
            setattr(out, _WEATHER_FIELDS[key], float(value))
        return out

    def _ensure_town(self) -> None:
        town = self.task.map.town
        current = _town_name(self.world.get_map().name)
        if town and town != current:
            available = [_town_name(n) for n in self.client.get_available_maps()]
            if town not in available:
                raise ConfigError("map.town", town, "is not installed on this server; available: " + ", ".join(sorted(available)))
            self.client.set_timeout(max(LOAD_TIMEOUT, float(self.cfg.carla_timeout)))
            try:
                self.world = self.client.load_world(town, reset_settings=False)
            finally:
                self.client.set_timeout(float(self.cfg.carla_timeout))
            self._apply_sync()
        self.map = self.world.get_map()
        name = _town_name(self.map.name)
        if name not in self._towns:
            self._towns[name] = self._build_town(self.map)
        self.town = self._towns[name]

    def _build_town(self, carla_map: Any) -> _TownCache:
        res = self.cfg.top_down_distance / self.cfg.obs_size
        wps = [w for w in carla_map.generate_waypoints(ROUTE_STEP) if w.lane_type == self.carla.LaneType.Driving]
        samples = self._samples(wps)
        bounds = raster.bounds_of(samples, self.cfg.top_down_distance)
        road = raster.empty_layer(bounds, res)
        raster.fill_rects(road, samples, 128)
        markings = raster.empty_layer(bounds, res)
        keep = np.array([not w.is_junction for w in wps], bool)
        raster.draw_edges(markings, raster.LaneSamples(samples.x[keep], samples.y[keep], samples.yaw[keep],
                                                       samples.width[keep], samples.length[keep]), 128)
        return _TownCache(road, markings, len(carla_map.get_spawn_points()))

    @staticmethod
    def _samples(wps: list[Any]) -> raster.LaneSamples:
        if not wps:
            return raster.LaneSamples.empty()
        arr = np.array([[w.transform.location.x, w.transform.location.y, math.radians(w.transform.rotation.yaw),
                         w.lane_width] for w in wps], np.float64)
        return raster.LaneSamples(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], np.full(len(wps), ROUTE_STEP * 1.25))

    # ------------------------------------------------------------------ actors
    def _spawn_ego(self, rng: np.random.Generator) -> None:
        c = self.carla
        lib = self.world.get_blueprint_library()
        found = lib.filter(EGO_BLUEPRINT) or lib.filter("vehicle.*")
        bp = found[0]
        if bp.has_attribute("role_name"):
            bp.set_attribute("role_name", "hero")
        start = self.route.waypoints[0].transform
        tf = c.Transform(c.Location(start.location.x, start.location.y, start.location.z + 0.5),
                         c.Rotation(0.0, start.rotation.yaw, 0.0))
        self.ego = self.world.spawn_actor(bp, tf)
        self._actor_ids.append(self.ego.id)
        self._apply_physics()
        col_bp = lib.find("sensor.other.collision")
        col = self.world.spawn_actor(col_bp, c.Transform(), attach_to=self.ego)
        self._sensors.append(col)
        self._actor_ids.append(col.id)
        col.listen(self._on_collision)
        self._images = queue.Queue()
        if self.cfg.carla_camera:
            cam_bp = lib.find("sensor.camera.rgb")
            cam_bp.set_attribute("image_size_x", str(CAMERA_SHAPE[1]))
            cam_bp.set_attribute("image_size_y", str(CAMERA_SHAPE[0]))
            cam = self.world.spawn_actor(cam_bp, c.Transform(c.Location(2.0, 0.0, 1.4), c.Rotation(-15.0, 0.0, 0.0)),
                                         attach_to=self.ego)
            self._sensors.append(cam)
            self._actor_ids.append(cam.id)
            cam.listen(self._on_image)

    def _apply_physics(self) -> None:
        v, wet = self.task.vehicle, self.task.weather.resolved().get("wetness", 0.0)
        if all(getattr(v, k) is None for k in ("engine_force", "brake_force", "max_steering", "tyre_friction", "mass")) \
                and wet <= 0:
            return
        pc = self.ego.get_physics_control()
        if v.engine_force is not None:
            k = v.engine_force / REF_ENGINE_FORCE
            pc.torque_curve = [self.carla.Vector2D(p.x, p.y * k) for p in pc.torque_curve]
        if v.mass is not None:
            pc.mass = float(v.mass)
        wheels = list(pc.wheels)
        friction = (v.tyre_friction or REF_FRICTION) / REF_FRICTION * perception.wetness_friction_factor(wet)
        for i, wheel in enumerate(wheels):
            wheel.tire_friction = float(wheel.tire_friction * friction)
            if v.brake_force is not None:
                wheel.max_brake_torque = float(wheel.max_brake_torque * v.brake_force / REF_BRAKE_FORCE)
            if v.max_steering is not None and i < 2:
                wheel.max_steer_angle = float(v.max_steering)
        pc.wheels = wheels
        self.ego.apply_physics_control(pc)

    def _n_vehicles(self) -> int:
        t = self.task.traffic
        if t.vehicles is not None:
            return int(t.vehicles)
        return int(round(t.vehicle_density * self.town.n_spawn_points))

    def _spawn_traffic(self, rng: np.random.Generator) -> None:
        cmd = self.carla.command
        lib = self.world.get_blueprint_library()
        n = self._n_vehicles()
        if n > 0:
            bps = [b for b in lib.filter("vehicle.*")
                   if not b.has_attribute("number_of_wheels") or int(b.get_attribute("number_of_wheels")) == 4]
            start = self.route.waypoints[0].transform.location
            free = [p for p in self.map.get_spawn_points() if p.location.distance(start) > 10.0]
            order = rng.permutation(len(free))[:n]
            batch = []
            for i in order:
                bp = bps[int(rng.integers(len(bps)))]
                if bp.has_attribute("role_name"):
                    bp.set_attribute("role_name", "autopilot")
                batch.append(cmd.SpawnActor(bp, free[int(i)]).then(cmd.SetAutopilot(cmd.FutureActor, True, self.tm_port)))
            self._track(self.client.apply_batch_sync(batch, False))
            gap_pct, gap = BEHAVIOUR[self.task.traffic.behaviour]
            self.tm.global_percentage_speed_difference(gap_pct)
            self.tm.set_global_distance_to_leading_vehicle(gap)
        if self.task.traffic.pedestrians > 0:
            self._spawn_walkers(self.task.traffic.pedestrians, rng)
        mine = {self.ego.id, *[s.id for s in self._sensors]}
        ids = [i for i in self._actor_ids if i not in mine]
        self._others = list(self.world.get_actors(ids)) if ids else []

    def _spawn_walkers(self, n: int, rng: np.random.Generator) -> None:
        c, cmd = self.carla, self.carla.command
        lib = self.world.get_blueprint_library()
        bps = list(lib.filter("walker.pedestrian.*"))
        batch, speeds = [], []
        for _ in range(n):
            loc = self.world.get_random_location_from_navigation()
            if loc is None:
                continue
            bp = bps[int(rng.integers(len(bps)))]
            if bp.has_attribute("is_invincible"):
                bp.set_attribute("is_invincible", "false")
            speeds.append(1.0 + 0.5 * float(rng.random()))
            batch.append(cmd.SpawnActor(bp, c.Transform(loc, c.Rotation())))
        walker_ids = self._track(self.client.apply_batch_sync(batch, False))
        ctrl_bp = lib.find("controller.ai.walker")
        ctrl_ids = self._track(self.client.apply_batch_sync(
            [cmd.SpawnActor(ctrl_bp, c.Transform(), w) for w in walker_ids], False))
        self._tick()  # the controllers exist on the client only after a tick
        self._controllers = list(self.world.get_actors(ctrl_ids)) if ctrl_ids else []
        for k, ctrl in enumerate(self._controllers):
            ctrl.start()
            goal = self.world.get_random_location_from_navigation()
            if goal is not None:
                ctrl.go_to_location(goal)
            ctrl.set_max_speed(speeds[k % len(speeds)] if speeds else 1.4)

    def _track(self, responses: list[Any]) -> list[int]:
        ids = [r.actor_id for r in responses if not r.error]
        self._actor_ids.extend(ids)
        return ids

    def _destroy_actors(self) -> None:
        """Destroy every actor this env spawned (sensors and controllers stopped first)."""
        try:
            for s in self._sensors:
                try:
                    s.stop()
                except RuntimeError:
                    pass
            for ctrl in self._controllers:
                try:
                    ctrl.stop()
                except RuntimeError:
                    pass
            if self._actor_ids:
                cmd = self.carla.command
                self.client.apply_batch_sync([cmd.DestroyActor(i) for i in reversed(self._actor_ids)], False)
        finally:
            self._actor_ids, self._sensors, self._controllers, self._others = [], [], [], []
            self.ego = None

    # ------------------------------------------------------------------ sensors
    def _on_collision(self, event: Any) -> None:
        imp = event.normal_impulse
        damage = math.sqrt(imp.x * imp.x + imp.y * imp.y + imp.z * imp.z)
        other = getattr(getattr(event, "other_actor", None), "type_id", "") or ""
        kind = "vehicles" if other.startswith("vehicle") else "pedestrians" if other.startswith("walker") else "other"
        with self._lock:
            self._damage += damage
            self._damage_by[kind] += damage
            self._collided = True

    def _on_image(self, image: Any) -> None:
        arr = np.frombuffer(bytes(image.raw_data), np.uint8).reshape(image.height, image.width, 4)
        self._images.put((int(image.frame), arr[:, :, 2::-1].copy()))

    def _wait_image(self, frame: int) -> np.ndarray:
        while True:
            try:
                got, img = self._images.get(timeout=float(self.cfg.carla_timeout))
            except queue.Empty:
                raise BackendUnavailable(f"no camera image for frame {frame} within {self.cfg.carla_timeout:g} s") from None
            if got >= frame:
                return img

    # ------------------------------------------------------------------ events and observation
    def _footprint(self) -> tuple[float, float, float, bool]:
        """Sidewalk fraction, opposite-lane fraction, off-lane fraction of 9 footprint points, and junction flag."""
        c = self.carla
        tf = self.ego.get_transform()
        ext = self.ego.bounding_box.extent
        yaw = math.radians(tf.rotation.yaw)
        f, r = (math.cos(yaw), math.sin(yaw)), (-math.sin(yaw), math.cos(yaw))
        ref = self.route.waypoints[min(self._ri, len(self.route.waypoints) - 1)]
        side = opp = off = 0
        pts = [(a * 0.8 * ext.x, b * 0.8 * ext.y) for a in (-1, 0, 1) for b in (-1, 0, 1)]
        for u, v in pts:
            loc = c.Location(tf.location.x + u * f[0] + v * r[0], tf.location.y + u * f[1] + v * r[1], tf.location.z)
            wp = self.map.get_waypoint(loc, project_to_road=False, lane_type=c.LaneType.Any)
            if wp is None:
                off += 1
            elif wp.lane_type == c.LaneType.Sidewalk:
                side += 1
            elif (wp.lane_type == c.LaneType.Driving and not wp.is_junction and not ref.is_junction
                  and wp.road_id == ref.road_id and (wp.lane_id > 0) != (ref.lane_id > 0)):
                opp += 1
        n = float(len(pts))
        return side / n, opp / n, off / n, bool(ref.is_junction)

    def _events(self) -> StepEvents:
        tf = self.ego.get_transform()
        self._ri, along = self.route.project(tf.location.x, tf.location.y, self._ri)
        remaining = max(0.0, self.route.length - along)
        completion = float(np.clip(along / max(self.route.length, 1e-6), 0.0, 1.0))
        vel = self.ego.get_velocity()
        speed = 3.6 * math.sqrt(vel.x * vel.x + vel.y * vel.y + vel.z * vel.z)
        side, opp, off, _ = self._footprint()
        self._off_fraction = off
        with self._lock:
            damage, collided = self._damage, self._collided
        return StepEvents(distance_to_target=remaining, speed_kmh=speed, collision_damage=damage,
                          sidewalk_overlap=side, opposite_overlap=opp,
                          arrived=completion >= self.cfg.success_on_route_completion,
                          collided=collided, off_road=off >= 1.0, route_completion=completion)

    def _snapshot(self) -> np.ndarray:
        """``(N, 6)`` boxes of every vehicle and walker: x, y, yaw, half-length, half-width, is_ego."""
        rows = []
        for actor, is_ego in [(self.ego, 1.0)] + [(a, 0.0) for a in self._others]:
            tid = getattr(actor, "type_id", "")
            if not is_ego and not (tid.startswith("vehicle") or tid.startswith("walker")):
                continue
            tf, ext = actor.get_transform(), actor.bounding_box.extent
            rows.append([tf.location.x, tf.location.y, math.radians(tf.rotation.yaw), ext.x, ext.y, is_ego])
        return np.array(rows, np.float64).reshape(-1, 6)

    def _obs(self) -> np.ndarray:
        cfg = self.cfg
        n, dist = cfg.obs_size, cfg.top_down_distance
        tf = self.ego.get_transform()
        x, y, yaw = tf.location.x, tf.location.y, math.radians(tf.rotation.yaw)
        wx, wy = raster.view_grid(x, y, yaw, n, dist)
        obs = np.zeros(cfg.obs_shape, np.uint8)
        obs[0] = np.maximum(self.town.road.sample(wx, wy), self._route_layer.sample(wx, wy))
        trail = raster.draw_points(x, y, yaw, n, dist, np.array(self._trail).reshape(-1, 2), 255)
        obs[1] = np.maximum(self.town.markings.sample(wx, wy), trail)
        near = dist * 0.75
        for k, boxes in enumerate(self._frames[::-1][: cfg.frame_stack]):
            keep = np.hypot(boxes[:, 0] - x, boxes[:, 1] - y) < near + 5.0
            b = boxes[keep]
            obs[2 + k] = raster.draw_boxes(wx, wy, b[:, :5], np.where(b[:, 5] > 0, 128, 255), min_extent=dist / n * 0.6)
        if cfg.speed_bar:
            draw_speed_bar(obs, self.tracker.prev.speed_kmh)
        if cfg.perception_effects:
            obs = perception.apply(obs, self._view_effects, self._view_rng)
        return obs

    def _record_frame(self) -> None:
        tf = self.ego.get_transform()
        self._trail.append((tf.location.x, tf.location.y))
        self._trail = self._trail[-100:]
        self._frames.append(self._snapshot())
        self._frames = self._frames[-self.cfg.frame_stack:]

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode of the current task (destroys the last episode's actors first).

        Returns:
            The observation and ``info`` (metrics, ``task``, ``task_fields``, ``route``).
        """
        if self._closed:
            raise BackendUnavailable("this CarlaEnv is closed; build a new one")
        super().reset(seed=seed)
        if seed is not None:
            self._seed_tm(seed)
        self._destroy_actors()
        try:
            return self._start_episode()
        except BaseException:
            self._destroy_actors()
            raise

    def _start_episode(self) -> tuple[np.ndarray, dict[str, Any]]:
        if not self._task_fields:
            self._task_fields = self.check_task(self.task)
        self._ensure_town()
        self.world.set_weather(self._weather())
        rng = np.random.default_rng([self.task.map.seed, int(self.np_random.integers(2**31))])
        r = self.task.route
        self.route = plan_route(self.map, r.kind, rng, r.start, r.end, r.length)
        self._view_effects = perception.params_from_weather(self.task.weather.resolved())
        self._view_rng = np.random.default_rng(int(rng.integers(2**31)))
        self._route_layer = raster.empty_layer(raster.bounds_of(self._samples(self.route.waypoints), 1.0),
                                               self.cfg.top_down_distance / self.cfg.obs_size)
        raster.fill_rects(self._route_layer, self._samples(self.route.waypoints), 255)
        with self._lock:
            self._damage, self._collided = 0.0, False
            self._damage_by = {"vehicles": 0.0, "pedestrians": 0.0, "other": 0.0}
        self._spawn_ego(rng)
        self._spawn_traffic(rng)
        frame = self._tick()
        with self._lock:  # contacts while everything settled into place do not count
            self._damage, self._collided = 0.0, False
            self._damage_by = {"vehicles": 0.0, "pedestrians": 0.0, "other": 0.0}
        self._ri, self.t = 0, 0
        self._trail, self._frames = [], []
        self._record_frame()
        self._frames = self._frames * self.cfg.frame_stack
        info = self.tracker.reset(self._events())
        info.update(task=self.task.name, task_fields=dict(self._task_fields),
                    route={"kind": r.kind, "length_m": self.route.length, "turns_deg": list(self.route.turns)})
        if self.cfg.carla_camera:
            info["rgb"] = self._wait_image(frame)
        return self._obs(), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply steering / throttle-brake for one 0.1 s tick.

        Returns:
            ``obs``; the reward of :mod:`adaptdrive.envs.reward`; ``terminated`` (arrived,
            collided or entirely off the lanes); ``truncated`` (``task.horizon`` steps, never
            together with ``terminated``); ``info`` (metrics, ``reward/<term>``, ``damage_by``,
            ``rgb`` with a camera).
        """
        if self.ego is None:
            raise BackendUnavailable("call reset() before step() (the last episode ended or failed)")
        try:
            a = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
            throttle, brake = max(0.0, float(a[1])), max(0.0, -float(a[1]))
            self.ego.apply_control(self.carla.VehicleControl(throttle=throttle, steer=float(a[0]), brake=brake))
            frame = self._tick()
            self.t += 1
            self._record_frame()
            ev = self._events()
            rew, info = self.tracker.step(ev)
            terminated = ev.ends_episode(self.cfg.terminate_off_road)
            truncated = bool(not terminated and self.t >= self.task.horizon)
            info.update(task=self.task.name, damage_by=dict(self._damage_by), off_lane_fraction=self._off_fraction)
            if self.cfg.carla_camera:
                info["rgb"] = self._wait_image(frame)
            return self._obs(), rew, terminated, truncated, info
        except BaseException:
            self._destroy_actors()
            raise

    def render(self) -> np.ndarray:
        """The top-down view as an (H, W, 3) image (road, markings/trail, newest traffic frame)."""
        obs = self._obs()
        return np.stack([obs[0], obs[1], obs[2]], -1)

    def close(self) -> None:
        """Destroy the env's actors and give the server back its original settings (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._destroy_actors()
        except RuntimeError as err:
            warnings.warn(f"CARLA: could not destroy actors at close: {err}", stacklevel=2)
        finally:
            try:
                self.tm.set_synchronous_mode(False)
                if self._original_settings is not None:
                    self.world.apply_settings(self._original_settings)
            except RuntimeError as err:
                warnings.warn(f"CARLA: could not restore the world settings at close: {err}", stacklevel=2)
