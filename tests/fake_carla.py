"""A stand-in for the ``carla`` client module: records calls and plays back a tiny road network.

Two 'towns' share one hand-made layout (Town02 is shifted by 1000 m in x) in CARLA's frame
(x forward, y right, yaw clockwise from above; right-hand traffic):

* road 1: a two-way straight road along +x from x=0 to x=200: lane -1 (y=+1.75, heading 0),
  lane +1 (y=-1.75, heading 180, the opposite lane), sidewalks -2 (y=+4.5) and +2 (y=-4.5);
* a junction at x=200: straight on (road 2, x=214..400), a right turn onto road 3 (heading +90,
  x=205.25, y=7..150) and a left turn onto road 4 (heading -90, x=208.75, y=-7..-150).

Install with ``monkeypatch.setitem(sys.modules, "carla", fake_carla)``; :data:`SERVER` holds the
server state (``calls``, ``alive`` actors, settings) and :func:`reset_server` clears it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Callable

# ----------------------------------------------------------------------------------------- geometry


class Vector3D:
    def __init__(self, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> None:
        self.x, self.y, self.z = float(x), float(y), float(z)

    def length(self) -> float:
        return math.sqrt(self.x ** 2 + self.y ** 2 + self.z ** 2)

    def distance(self, o: "Vector3D") -> float:
        return math.sqrt((self.x - o.x) ** 2 + (self.y - o.y) ** 2 + (self.z - o.z) ** 2)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.x:.2f}, {self.y:.2f}, {self.z:.2f})"


class Location(Vector3D):
    pass


class Vector2D:
    def __init__(self, x: float = 0.0, y: float = 0.0) -> None:
        self.x, self.y = float(x), float(y)


class Rotation:
    def __init__(self, pitch: float = 0.0, yaw: float = 0.0, roll: float = 0.0) -> None:
        self.pitch, self.yaw, self.roll = float(pitch), float(yaw), float(roll)


class Transform:
    def __init__(self, location: Location | None = None, rotation: Rotation | None = None) -> None:
        self.location = location or Location()
        self.rotation = rotation or Rotation()


class BoundingBox:
    def __init__(self, extent: Vector3D) -> None:
        self.extent = extent


class LaneType(enum.IntFlag):
    NONE = 0
    Driving = 2
    Sidewalk = 1 << 15
    Shoulder = 1 << 3
    Any = -2


class WorldSettings:
    def __init__(self, synchronous_mode: bool = False, fixed_delta_seconds: float | None = None,
                 no_rendering_mode: bool = False) -> None:
        self.synchronous_mode = synchronous_mode
        self.fixed_delta_seconds = fixed_delta_seconds
        self.no_rendering_mode = no_rendering_mode

    def copy(self) -> "WorldSettings":
        return WorldSettings(self.synchronous_mode, self.fixed_delta_seconds, self.no_rendering_mode)


class WeatherParameters:
    FIELDS = ("cloudiness", "precipitation", "precipitation_deposits", "wind_intensity", "sun_azimuth_angle",
              "sun_altitude_angle", "fog_density", "fog_distance", "wetness")

    def __init__(self, **kw: float) -> None:
        for f in self.FIELDS:
            setattr(self, f, float(kw.get(f, 0.0)))


WeatherParameters.ClearNoon = WeatherParameters(cloudiness=5, sun_altitude_angle=45)
WeatherParameters.WetNoon = WeatherParameters(cloudiness=5, wetness=50, precipitation_deposits=50, sun_altitude_angle=45)
WeatherParameters.HardRainNoon = WeatherParameters(cloudiness=100, precipitation=100, wetness=90, sun_altitude_angle=45)
WeatherParameters.ClearSunset = WeatherParameters(cloudiness=5, sun_altitude_angle=15)
WeatherParameters.WetCloudyNoon = WeatherParameters(cloudiness=60, wetness=50, sun_altitude_angle=45)
WeatherParameters.SoftRainSunset = WeatherParameters(cloudiness=20, precipitation=30, wetness=50, sun_altitude_angle=15)


class VehicleControl:
    def __init__(self, throttle: float = 0.0, steer: float = 0.0, brake: float = 0.0, **kw: Any) -> None:
        self.throttle, self.steer, self.brake = throttle, steer, brake


@dataclass
class WheelPhysicsControl:
    tire_friction: float = 3.5
    max_brake_torque: float = 700.0
    max_steer_angle: float = 70.0


@dataclass
class VehiclePhysicsControl:
    mass: float = 1845.0
    max_rpm: float = 5800.0
    torque_curve: list = field(default_factory=lambda: [Vector2D(0, 400), Vector2D(5800, 500)])
    wheels: list = field(default_factory=lambda: [WheelPhysicsControl() for _ in range(4)])


# ------------------------------------------------------------------------------------------ roads
@dataclass
class Lane:
    road_id: int
    lane_id: int
    pts: list[tuple[float, float]]  # polyline in travel direction
    lane_type: LaneType = LaneType.Driving
    width: float = 3.5
    junction: bool = False
    successors: list["Lane"] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.cum = [0.0]
        for (x0, y0), (x1, y1) in zip(self.pts, self.pts[1:], strict=False):
            self.cum.append(self.cum[-1] + math.hypot(x1 - x0, y1 - y0))

    @property
    def length(self) -> float:
        return self.cum[-1]

    def at(self, s: float) -> tuple[float, float, float]:
        s = min(max(s, 0.0), self.length)
        for i in range(len(self.pts) - 1):
            if s <= self.cum[i + 1] or i == len(self.pts) - 2:
                (x0, y0), (x1, y1) = self.pts[i], self.pts[i + 1]
                seg = max(self.cum[i + 1] - self.cum[i], 1e-9)
                t = (s - self.cum[i]) / seg
                return x0 + t * (x1 - x0), y0 + t * (y1 - y0), math.degrees(math.atan2(y1 - y0, x1 - x0))
        raise AssertionError

    def project(self, x: float, y: float) -> tuple[float, float]:
        """(lateral distance, s) of the nearest point."""
        best = (1e18, 0.0)
        for i in range(len(self.pts) - 1):
            (x0, y0), (x1, y1) = self.pts[i], self.pts[i + 1]
            dx, dy = x1 - x0, y1 - y0
            L2 = dx * dx + dy * dy
            t = min(1.0, max(0.0, ((x - x0) * dx + (y - y0) * dy) / L2))
            d = math.hypot(x0 + t * dx - x, y0 + t * dy - y)
            if d < best[0]:
                best = (d, self.cum[i] + t * math.sqrt(L2))
        return best


class Waypoint:
    def __init__(self, lane: Lane, s: float) -> None:
        self.lane, self.s = lane, s
        x, y, yaw = lane.at(s)
        self.transform = Transform(Location(x, y, 0.0), Rotation(0, yaw, 0))
        self.road_id, self.section_id, self.lane_id = lane.road_id, 0, lane.lane_id
        self.lane_type, self.lane_width, self.is_junction = lane.lane_type, lane.width, lane.junction
        self.id = hash((lane.road_id, lane.lane_id, round(s, 2)))

    def next(self, d: float) -> list["Waypoint"]:
        return self._next(self.lane, self.s + d)

    @staticmethod
    def _next(lane: Lane, s: float) -> list["Waypoint"]:
        if s <= lane.length + 1e-9:
            return [Waypoint(lane, s)]
        out: list[Waypoint] = []
        for nxt in lane.successors:
            out.extend(Waypoint._next(nxt, s - lane.length))
        return out


def _arc(cx: float, cy: float, r: float, a0: float, a1: float, n: int = 12) -> list[tuple[float, float]]:
    return [(cx + r * math.cos(math.radians(a0 + (a1 - a0) * k / n)),
             cy + r * math.sin(math.radians(a0 + (a1 - a0) * k / n))) for k in range(n + 1)]


def build_lanes(ox: float = 0.0) -> list[Lane]:
    """The recorded network (see the module docstring), shifted by ``ox`` metres in x."""
    def P(pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
        return [(x + ox, y) for x, y in pts]
    r1_fwd = Lane(1, -1, P([(0, 1.75), (200, 1.75)]))
    r1_back = Lane(1, 1, P([(200, -1.75), (0, -1.75)]))
    side_r = Lane(1, -2, P([(0, 4.5), (200, 4.5)]), LaneType.Sidewalk, 2.0)
    side_l = Lane(1, 2, P([(200, -4.5), (0, -4.5)]), LaneType.Sidewalk, 2.0)
    r2 = Lane(2, -1, P([(214, 1.75), (400, 1.75)]))
    r3 = Lane(3, -1, P([(205.25, 7), (205.25, 150)]))
    r4 = Lane(4, -1, P([(208.75, -7), (208.75, -150)]))
    j_straight = Lane(10, -1, P([(200, 1.75), (214, 1.75)]), junction=True)
    j_right = Lane(11, -1, P(_arc(200, 7, 5.25, -90, 0)), junction=True)  # heading 0 -> +90
    j_left = Lane(12, -1, P(_arc(200, -7, 8.75, 90, 0)), junction=True)  # heading 0 -> -90
    r1_fwd.successors = [j_straight, j_right, j_left]
    j_straight.successors, j_right.successors, j_left.successors = [r2], [r3], [r4]
    return [r1_fwd, r1_back, side_r, side_l, r2, r3, r4, j_straight, j_right, j_left]


class Map:
    def __init__(self, name: str, ox: float) -> None:
        self.name = f"Carla/Maps/{name}"
        self.lanes = build_lanes(ox)
        self.ox = ox

    def get_spawn_points(self) -> list[Transform]:
        pts = [(10, 1.75, 0), (40, 1.75, 0), (70, 1.75, 0), (150, -1.75, 180), (250, 1.75, 0), (205.25, 50, 90)]
        return [Transform(Location(x + self.ox, y, 0.3), Rotation(0, yaw, 0)) for x, y, yaw in pts]

    def get_topology(self) -> list[tuple[Waypoint, Waypoint]]:
        return [(Waypoint(ln, 0.0), Waypoint(ln, ln.length)) for ln in self.lanes if ln.lane_type == LaneType.Driving]

    def generate_waypoints(self, d: float) -> list[Waypoint]:
        out = []
        for ln in self.lanes:
            if ln.lane_type != LaneType.Driving:
                continue
            s = 0.0
            while s <= ln.length:
                out.append(Waypoint(ln, s))
                s += d
        return out

    def get_waypoint(self, location: Location, project_to_road: bool = True,
                     lane_type: LaneType = LaneType.Driving) -> Waypoint | None:
        SERVER.calls.append(("get_waypoint", round(location.x, 2), round(location.y, 2), project_to_road))
        best = None
        for ln in self.lanes:
            if lane_type != LaneType.Any and not (ln.lane_type & lane_type):
                continue
            d, s = ln.project(location.x, location.y)
            if not project_to_road and d > ln.width / 2:
                continue
            if best is None or d < best[0] or (d == best[0] and not ln.junction):
                best = (d, ln, s)
        return None if best is None else Waypoint(best[1], best[2])


# ------------------------------------------------------------------------------------------ actors
class Blueprint:
    def __init__(self, id: str) -> None:
        self.id = id
        self.attributes: dict[str, str] = {"role_name": ""}
        if id.startswith("vehicle"):
            self.attributes["number_of_wheels"] = "4"
        if id.startswith("walker"):
            self.attributes["is_invincible"] = "true"

    def has_attribute(self, k: str) -> bool:
        return k in self.attributes

    def get_attribute(self, k: str) -> str:
        return self.attributes[k]

    def set_attribute(self, k: str, v: str) -> None:
        self.attributes[k] = v


class BlueprintLibrary:
    IDS = ["vehicle.lincoln.mkz_2020", "vehicle.audi.tt", "walker.pedestrian.0001", "walker.pedestrian.0002",
           "controller.ai.walker", "sensor.other.collision", "sensor.camera.rgb", "sensor.other.lane_invasion"]

    def filter(self, pattern: str) -> list[Blueprint]:
        import fnmatch
        return [Blueprint(i) for i in self.IDS if fnmatch.fnmatch(i, pattern)]

    def find(self, id: str) -> Blueprint:
        return Blueprint(id)


class Actor:
    def __init__(self, world: "World", bp: Blueprint, tf: Transform, parent: "Actor | None" = None) -> None:
        SERVER.next_id += 1
        self.id, self.type_id, self.world, self.parent = SERVER.next_id, bp.id, world, parent
        self.attributes = dict(bp.attributes)
        self._tf = Transform(Location(tf.location.x, tf.location.y, tf.location.z), Rotation(0, tf.rotation.yaw, 0))
        self.speed = 0.0
        self.control = VehicleControl()
        ext = Vector3D(2.4, 1.0, 0.8) if bp.id.startswith("vehicle") else Vector3D(0.2, 0.2, 0.9)
        self.bounding_box = BoundingBox(ext)
        self.physics = VehiclePhysicsControl()
        self.autopilot: tuple | None = None
        self.callback: Callable | None = None
        self.controller_calls: list[tuple] = []
        SERVER.alive[self.id] = self

    @property
    def is_alive(self) -> bool:
        return self.id in SERVER.alive

    def get_transform(self) -> Transform:
        return self._tf

    def set_transform(self, tf: Transform) -> None:
        self._tf = tf

    def get_velocity(self) -> Vector3D:
        yaw = math.radians(self._tf.rotation.yaw)
        return Vector3D(self.speed * math.cos(yaw), self.speed * math.sin(yaw), 0.0)

    def apply_control(self, c: VehicleControl) -> None:
        self.control = c

    def get_physics_control(self) -> VehiclePhysicsControl:
        import copy
        return copy.deepcopy(self.physics)

    def apply_physics_control(self, pc: VehiclePhysicsControl) -> None:
        SERVER.calls.append(("apply_physics_control", self.id))
        self.physics = pc

    def set_autopilot(self, on: bool, port: int = 8000) -> None:
        self.autopilot = (on, port)

    # sensors
    def listen(self, cb: Callable) -> None:
        self.callback = cb

    def stop(self) -> None:
        self.callback = None
        self.controller_calls.append(("stop",))

    @property
    def is_listening(self) -> bool:
        return self.callback is not None

    # walker controllers
    def start(self) -> None:
        self.controller_calls.append(("start",))

    def go_to_location(self, loc: Location) -> None:
        self.controller_calls.append(("go_to_location", loc))

    def set_max_speed(self, v: float) -> None:
        self.controller_calls.append(("set_max_speed", v))

    def destroy(self) -> bool:
        return SERVER.alive.pop(self.id, None) is not None

    def physics_step(self, dt: float) -> None:
        c = self.control
        self.speed = max(0.0, self.speed + dt * (4.0 * c.throttle - 8.0 * c.brake))
        self._tf.rotation.yaw += dt * self.speed * 8.0 * c.steer
        yaw = math.radians(self._tf.rotation.yaw)
        self._tf.location.x += dt * self.speed * math.cos(yaw)
        self._tf.location.y += dt * self.speed * math.sin(yaw)


@dataclass
class CollisionEvent:
    actor: Actor
    other_actor: Actor | None
    normal_impulse: Vector3D
    frame: int = 0


class Image:
    def __init__(self, frame: int, w: int, h: int) -> None:
        self.frame, self.width, self.height = frame, w, h
        self.raw_data = bytes([10, 20, 30, 255]) * (w * h)


class World:
    def __init__(self, town: str) -> None:
        self.map = Map(town, 0.0 if town == "Town01" else 1000.0)
        self.weather = WeatherParameters()
        self.frame = 0

    def get_settings(self) -> WorldSettings:
        return SERVER.settings.copy()

    def apply_settings(self, s: WorldSettings) -> int:
        SERVER.calls.append(("apply_settings", s.synchronous_mode, s.fixed_delta_seconds))
        SERVER.settings = s.copy()
        return self.frame

    def tick(self, seconds: float = 10.0) -> int:
        SERVER.calls.append(("tick", SERVER.settings.synchronous_mode))
        if SERVER.fail_tick:
            raise RuntimeError("time-out of 10000ms while waiting for the simulator")
        dt = SERVER.settings.fixed_delta_seconds or 0.05
        self.frame += 1
        for a in list(SERVER.alive.values()):
            if a.type_id.startswith("vehicle") and a.autopilot is None:
                a.physics_step(dt)
            if a.type_id == "sensor.camera.rgb" and a.callback is not None:
                a.callback(Image(self.frame, int(a.attributes["image_size_x"]), int(a.attributes["image_size_y"])))
        return self.frame

    def get_map(self) -> Map:
        return self.map

    def set_weather(self, w: WeatherParameters) -> None:
        SERVER.calls.append(("set_weather", dict(vars(w))))
        self.weather = w

    def get_weather(self) -> WeatherParameters:
        return self.weather

    def get_blueprint_library(self) -> BlueprintLibrary:
        return BlueprintLibrary()

    def spawn_actor(self, bp: Blueprint, tf: Transform, attach_to: Actor | None = None) -> Actor:
        SERVER.calls.append(("spawn_actor", bp.id))
        if attach_to is not None:
            return Actor(self, bp, attach_to.get_transform(), attach_to)
        return Actor(self, bp, tf)

    def try_spawn_actor(self, bp: Blueprint, tf: Transform, attach_to: Actor | None = None) -> Actor:
        return self.spawn_actor(bp, tf, attach_to)

    def get_actors(self, ids: list[int] | None = None) -> list[Actor]:
        if ids is None:
            return list(SERVER.alive.values())
        return [SERVER.alive[i] for i in ids if i in SERVER.alive]

    def get_random_location_from_navigation(self) -> Location:
        SERVER.nav_draws += 1
        return Location(self.map.ox + 5.0 + 7.0 * (SERVER.nav_draws % 20), 4.5, 0.9)

    def set_pedestrians_seed(self, seed: int) -> None:
        SERVER.calls.append(("set_pedestrians_seed", seed))


class TrafficManager:
    def __init__(self, port: int) -> None:
        self.port = port

    def get_port(self) -> int:
        return self.port

    def set_synchronous_mode(self, on: bool) -> None:
        SERVER.calls.append(("tm_sync", self.port, on))
        SERVER.tm_sync = on

    def set_random_device_seed(self, seed: int) -> None:
        SERVER.calls.append(("tm_seed", self.port, seed))

    def global_percentage_speed_difference(self, p: float) -> None:
        SERVER.calls.append(("tm_speed", p))

    def set_global_distance_to_leading_vehicle(self, d: float) -> None:
        SERVER.calls.append(("tm_gap", d))


# ----------------------------------------------------------------------------------------- commands
class _Future:
    pass


class command:  # noqa: N801 - mirrors carla.command
    FutureActor = _Future()

    class SpawnActor:
        def __init__(self, bp: Blueprint, tf: Transform, parent: int | None = None) -> None:
            self.bp, self.tf, self.parent, self.chain = bp, tf, parent, []

        def then(self, c: Any) -> "command.SpawnActor":
            self.chain.append(c)
            return self

    class SetAutopilot:
        def __init__(self, actor: Any, on: bool, port: int = 8000) -> None:
            self.actor, self.on, self.port = actor, on, port

    class DestroyActor:
        def __init__(self, actor_id: int) -> None:
            self.actor_id = actor_id


@dataclass
class Response:
    actor_id: int = 0
    error: str = ""


class Client:
    def __init__(self, host: str, port: int, worker_threads: int = 0) -> None:
        SERVER.calls.append(("client", host, port))
        self.host, self.port, self.timeout = host, port, 5.0

    def set_timeout(self, t: float) -> None:
        self.timeout = t

    def get_server_version(self) -> str:
        return "0.9.16"

    def get_client_version(self) -> str:
        return "0.9.16"

    def get_world(self) -> World:
        return SERVER.world

    def get_available_maps(self) -> list[str]:
        return ["/Game/Carla/Maps/Town01", "/Game/Carla/Maps/Town02"]

    def load_world(self, name: str, reset_settings: bool = True) -> World:
        SERVER.calls.append(("load_world", name))
        for a in list(SERVER.alive.values()):
            SERVER.alive.pop(a.id)
        SERVER.world = World(name)
        if reset_settings:
            SERVER.settings = WorldSettings()
        return SERVER.world

    def get_trafficmanager(self, port: int = 8000) -> TrafficManager:
        return TrafficManager(port)

    def apply_batch_sync(self, cmds: list[Any], do_tick: bool = False) -> list[Response]:
        SERVER.calls.append(("apply_batch_sync", len(cmds), do_tick))
        return [self._run(c) for c in cmds]

    def apply_batch(self, cmds: list[Any], do_tick: bool = False) -> None:
        for c in cmds:
            self._run(c)

    def _run(self, c: Any) -> Response:
        w = SERVER.world
        if isinstance(c, command.DestroyActor):
            ok = SERVER.alive.pop(c.actor_id, None) is not None
            SERVER.destroyed.append(c.actor_id)
            return Response(c.actor_id, "" if ok else "not found")
        if isinstance(c, command.SpawnActor):
            parent = SERVER.alive.get(c.parent) if c.parent is not None else None
            a = w.spawn_actor(c.bp, c.tf, attach_to=parent)
            for sub in c.chain:
                if isinstance(sub, command.SetAutopilot):
                    a.set_autopilot(sub.on, sub.port)
            return Response(a.id)
        raise TypeError(c)


# --------------------------------------------------------------------------------------- the server
class Server:
    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.alive: dict[int, Actor] = {}
        self.destroyed: list[int] = []
        self.settings = WorldSettings(False, None)
        self.next_id = 100
        self.tm_sync = False
        self.fail_tick = False
        self.nav_draws = 0
        self.world = World("Town01")

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


SERVER = Server()


def reset_server() -> Server:
    """A fresh server state (Town01 loaded, asynchronous mode)."""
    global SERVER
    SERVER = Server()
    return SERVER


def fire_collision(sensor: Actor, impulse: tuple[float, float, float], other_type: str = "vehicle.audi.tt") -> None:
    """Deliver a collision event to ``sensor``'s callback, as the server's sensor thread would."""
    other = Actor.__new__(Actor)
    other.type_id = other_type
    sensor.callback(CollisionEvent(sensor.parent, other, Vector3D(*impulse)))
