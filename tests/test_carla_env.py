"""CARLA backend against a recording stand-in of the ``carla`` module (tests/fake_carla.py).

Only the connection-failure test uses the real ``carla`` client (against a closed local port).
"""

from __future__ import annotations

import importlib.util
import socket
import sys
import time

import fake_carla
import numpy as np
import pytest

from adaptdrive.envs.base import CarlaServer, EnvConfig, make_env
from adaptdrive.errors import BackendUnavailable, ConfigError
from adaptdrive.tasks import DrivingTask, load_taskset


@pytest.fixture
def server(monkeypatch: pytest.MonkeyPatch) -> fake_carla.Server:
    srv = fake_carla.reset_server()
    monkeypatch.setitem(sys.modules, "carla", fake_carla)
    return srv


def task(**kw) -> DrivingTask:
    data = {"name": "t", "map": {"town": "Town01"}, "route": {"kind": "straight"}, "weather": {"preset": "ClearNoon"},
            "horizon": 50}
    for k, v in kw.items():
        data[k] = v
    return DrivingTask.from_dict(data)


def env_for(t: DrivingTask | None = None, **cfg_kw):
    env = make_env(EnvConfig(backend="carla", **cfg_kw))
    env.set_task(t or task())
    return env


def alive_types(srv: fake_carla.Server) -> list[str]:
    return sorted(a.type_id for a in srv.alive.values())


# --------------------------------------------------------------------------- connection and clock
def test_missing_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)
    with pytest.raises(BackendUnavailable, match=r"pip install 'adaptdrive\[carla\]'"):
        make_env(EnvConfig(backend="carla"))


def test_synchronous_mode_set_and_restored(server):
    env = env_for()
    assert server.settings.synchronous_mode is True
    assert server.settings.fixed_delta_seconds == pytest.approx(0.1)
    assert server.tm_sync is True
    assert ("tm_seed", 8000, 0) in server.calls
    env.reset(seed=3)
    env.step(np.zeros(2))
    assert all(sync for name, *rest in server.calls if name == "tick" for sync in rest)
    assert not [c for c in server.calls if c[0] == "apply_batch_sync" and c[2]], "only world.tick() may tick"
    env.close()
    assert server.settings.synchronous_mode is False and server.settings.fixed_delta_seconds is None
    assert server.tm_sync is False
    env.close()  # idempotent


def test_worker_picks_server_and_tm_port_and_seed(server):
    cfg = EnvConfig(backend="carla", carla_servers=[CarlaServer("h0", 2000), CarlaServer("h1", 2002)])
    env = make_env(cfg, worker_index=3)
    assert ("client", "h1", 2002) in server.calls
    env.set_task(task())
    env.reset(seed=11)
    assert ("tm_seed", 8001, 11) in server.calls
    assert ("set_pedestrians_seed", 11) in server.calls
    env.close()


# --------------------------------------------------------------------------------------- actors
def test_actors_destroyed_on_reset_and_close(server):
    env = env_for(task(traffic={"vehicles": 3, "pedestrians": 4}))
    env.reset(seed=0)
    first = set(server.alive)
    kinds = alive_types(server)
    assert kinds.count("controller.ai.walker") == 4 and sum(k.startswith("walker.") for k in kinds) == 4
    assert sum(k.startswith("vehicle.") for k in kinds) == 1 + 3 and "sensor.other.collision" in kinds
    npcs = [a for a in server.alive.values() if a.type_id.startswith("vehicle") and a.autopilot]
    assert len(npcs) == 3 and all(a.autopilot == (True, 8000) for a in npcs)
    ctrl = [a for a in server.alive.values() if a.type_id == "controller.ai.walker"]
    assert [c[0] for c in ctrl[0].controller_calls] == ["start", "go_to_location", "set_max_speed"]
    env.step(np.array([0.0, 0.5]))
    env.reset(seed=1)
    assert not first & set(server.alive), "actors of the last episode survived a reset"
    assert len(server.alive) == len(first)
    env.close()
    assert server.alive == {}


def test_actors_destroyed_after_exception_mid_episode(server):
    env = env_for(task(traffic={"vehicles": 2, "pedestrians": 2}))
    env.reset(seed=0)
    server.fail_tick = True
    with pytest.raises(BackendUnavailable, match="stopped answering"):
        env.step(np.zeros(2))
    assert server.alive == {}
    with pytest.raises(BackendUnavailable, match="reset"):
        env.step(np.zeros(2))
    server.fail_tick = False
    env.reset(seed=1)
    assert server.alive
    env.close()
    assert server.alive == {}


def test_actors_destroyed_after_exception_during_reset(server, monkeypatch):
    env = env_for(task(traffic={"vehicles": 2, "pedestrians": 3}))

    def broken(self):
        raise RuntimeError("navigation mesh missing")

    monkeypatch.setattr(fake_carla.World, "get_random_location_from_navigation", broken)
    with pytest.raises(RuntimeError, match="navigation"):
        env.reset(seed=0)
    assert server.alive == {}
    env.close()


# ------------------------------------------------------------------------------- task application
def test_weather_and_town_from_task(server):
    env = env_for(task(weather={"preset": "WetNoon", "precipitation": 20}))
    env.reset(seed=0)
    assert "load_world" not in server.names()
    w = [c[1] for c in server.calls if c[0] == "set_weather"][-1]
    assert w["wetness"] == 50 and w["precipitation"] == 20 and w["sun_altitude_angle"] == 45
    env.set_task(task(map={"town": "Town02"}, weather={"preset": "fog"}))
    env.reset(seed=0)
    env.reset(seed=1)
    assert [c for c in server.calls if c[0] == "load_world"] == [("load_world", "Town02")]
    assert server.settings.synchronous_mode is True, "sync mode re-applied after load_world"
    w = [c[1] for c in server.calls if c[0] == "set_weather"][-1]
    assert w["fog_density"] == 70 and w["sun_altitude_angle"] == 30 and w["precipitation"] == 0
    assert env.ego.get_transform().location.x > 900  # spawned in Town02's network
    env.close()


@pytest.mark.parametrize("kind,check", [
    ("straight", lambda r: not [t for t in r["turns_deg"] if abs(t) >= 45]),
    ("left", lambda r: [round(t) for t in r["turns_deg"] if abs(t) >= 45] == [-90]),
    ("right", lambda r: [round(t) for t in r["turns_deg"] if abs(t) >= 45] == [90]),
    ("navigation", lambda r: any(abs(t) >= 45 for t in r["turns_deg"]) and r["length_m"] >= 125),
])
def test_route_kinds(server, kind, check):
    env = env_for(task(route={"kind": kind}))
    for seed in range(3):
        _, info = env.reset(seed=seed)
        assert check(info["route"]), info["route"]
    env.close()


def test_route_start_end_indices(server):
    env = env_for(task(route={"kind": "any", "start": 0, "end": 4}))
    _, info = env.reset(seed=0)
    end = env.map.get_spawn_points()[4].location
    assert env.route.waypoints[-1].transform.location.distance(end) < 3.0
    assert info["distance_to_target"] == pytest.approx(240, abs=4)
    env.set_task(task(route={"kind": "left", "start": 3}))  # a dead-end lane with no left turn
    with pytest.raises(ConfigError, match="route.kind"):
        env.reset(seed=0)
    env.set_task(task(route={"kind": "any", "start": 99}))
    with pytest.raises(ConfigError, match="route.start"):
        env.reset(seed=0)
    env.close()
    assert server.alive == {}


def test_vehicle_physics_and_task_fields(server):
    env = env_for(task(vehicle={"mass": 1500, "max_steering": 30, "tyre_friction": 1.8, "engine_force": 1600,
                                "brake_force": 260}))
    _, info = env.reset(seed=0)
    pc = env.ego.physics
    assert pc.mass == 1500 and [w.max_steer_angle for w in pc.wheels] == [30, 30, 70, 70]
    assert pc.wheels[0].tire_friction == pytest.approx(7.0) and pc.wheels[0].max_brake_torque == pytest.approx(1400)
    assert [p.y for p in pc.torque_curve] == [800, 1000]
    tf = info["task_fields"]
    assert tf["vehicle.mass"] == "exact" and tf["vehicle.engine_force"] == "approx" and tf["horizon"] == "exact"
    env.close()


def test_unsupported_fields_refused(server):
    env = make_env(EnvConfig(backend="carla"))
    with pytest.raises(ConfigError, match="map.blocks"):
        env.set_task(DrivingTask.from_dict({"name": "x", "map": {"blocks": "SCX"}}))
    with pytest.raises(ConfigError, match="traffic.obstacles"):
        env.set_task(task(traffic={"obstacles": 0.3}))
    env.close()


def test_corl_suite_tasks_all_settable(server):
    ts = load_taskset("carla-corl")
    env = make_env(EnvConfig(backend="carla"))
    for t in ts.seen + ts.unseen:
        env.set_task(t)
        obs, info = env.reset(seed=0)
        assert obs.shape == env.observation_space.shape and info["task"] == t.name
        env.step(np.zeros(2))
    env.close()
    assert server.alive == {}


# ---------------------------------------------------------------------------------- reward events
def test_collision_callback_gives_damage_and_terminates(server):
    env = env_for()
    env.reset(seed=0)
    sensor = next(a for a in server.alive.values() if a.type_id == "sensor.other.collision")
    fake_carla.fire_collision(sensor, (300.0, 400.0, 0.0))
    fake_carla.fire_collision(sensor, (0.0, 0.0, 100.0), other_type="walker.pedestrian.0001")
    _, r, term, trunc, info = env.step(np.zeros(2))
    assert info["collision"] and term and not trunc and not info["success"]
    assert info["reward/damage"] == pytest.approx(-0.00002 * 600)
    assert info["damage_by"] == {"vehicles": 500.0, "pedestrians": 100.0, "other": 0.0}
    env.close()


def test_sidewalk_and_opposite_overlap_from_waypoints(server):
    env = env_for()
    env.reset(seed=0)
    x = env.ego.get_transform().location.x
    env.ego.set_transform(fake_carla.Transform(fake_carla.Location(x, 4.5, 0), fake_carla.Rotation(0, 0, 0)))
    _, _, term, _, info = env.step(np.zeros(2))
    assert info["reward/sidewalk"] == pytest.approx(-2.0) and info["reward/opposite"] == 0 and not term
    env.ego.set_transform(fake_carla.Transform(fake_carla.Location(x, -1.75, 0), fake_carla.Rotation(0, 0, 0)))
    _, _, term, _, info = env.step(np.zeros(2))
    assert info["reward/opposite"] == pytest.approx(-2.0) and info["reward/sidewalk"] == pytest.approx(2.0)
    env.ego.set_transform(fake_carla.Transform(fake_carla.Location(x, 40.0, 0), fake_carla.Rotation(0, 0, 0)))
    _, _, term, _, info = env.step(np.zeros(2))
    assert info["off_road"] and term
    env.close()


def test_progress_speed_and_arrival(server):
    env = env_for(task(route={"kind": "straight", "length": 20}, horizon=200))
    _, info = env.reset(seed=0)
    d0 = info["distance_to_target"]
    assert d0 == pytest.approx(20, abs=2.5)
    total, term, steps = 0.0, False, 0
    while not term:
        _, r, term, trunc, info = env.step(np.array([0.0, 1.0]))
        total += r
        steps += 1
        assert not trunc
        if steps == 5:
            assert info["reward/progress"] > 0 and info["speed_kmh"] > 0
    assert info["success"] and info["route_completion"] >= 0.95
    assert info["episode_reward"] == pytest.approx(total)
    env.close()


def test_truncation_at_horizon(server):
    env = env_for(task(horizon=10))
    env.reset(seed=0)
    for i in range(10):
        _, _, term, trunc, _ = env.step(np.zeros(2))
        assert not term and trunc == (i == 9)
    env.close()


# ---------------------------------------------------------------------------------- observation
def test_observation_contract_and_channels(server):
    env = env_for(task(traffic={"vehicles": 2}), frame_stack=3, obs_size=64)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (5, 64, 64) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    assert {0, 128, 255} <= set(np.unique(obs[0]))  # off-road, road, route
    assert obs[2, 30:34, 30:34].max() == 128  # the ego in the middle of the newest frame
    assert 128 in obs[1]  # lane markings
    for _ in range(5):
        obs, *_ = env.step(np.array([0.0, 1.0]))
    assert obs[1].max() == 255  # past positions
    assert not np.array_equal(obs[0], np.zeros_like(obs[0]))
    env.close()


def test_rgb_camera_in_info(server):
    env = env_for(carla_camera=True)
    _, info = env.reset(seed=0)
    assert info["rgb"].shape == (88, 200, 3) and info["rgb"].dtype == np.uint8
    assert tuple(info["rgb"][0, 0]) == (30, 20, 10)  # BGRA -> RGB
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["rgb"].shape == (88, 200, 3)
    env.close()
    assert server.alive == {}


def test_gymnasium_env_checker(server):
    from gymnasium.utils.env_checker import check_env

    env = env_for()
    check_env(env, skip_render_check=True)
    env.close()


# ------------------------------------------------------------------------- real client, dead port
def test_dead_port_fails_within_timeout_with_real_client(monkeypatch):
    if importlib.util.find_spec("carla") is None:
        pytest.skip("the carla client (pip install 'adaptdrive[carla]') is not installed")
    monkeypatch.delitem(sys.modules, "carla", raising=False)
    try:
        import carla  # noqa: F401
    except Exception as err:  # pragma: no cover - broken install
        pytest.skip(f"carla not importable: {err}")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = EnvConfig(backend="carla", carla_servers=[CarlaServer("127.0.0.1", port)], carla_timeout=2.0)
    t0 = time.monotonic()
    with pytest.raises(BackendUnavailable) as err:
        make_env(cfg)
    elapsed = time.monotonic() - t0
    assert elapsed < 2.0 + 3.0, elapsed
    msg = str(err.value)
    assert f"127.0.0.1:{port}" in msg and "CarlaUE4.sh -RenderOffScreen" in msg and "carla_timeout" in msg


def test_weather_degrades_top_down_view_only_with_perception_effects(server):
    views = {}
    for on in (False, True):
        env = env_for(task(weather={"preset": "fog"}), perception_effects=on)
        obs, info = env.reset(seed=0)
        views[on] = obs
        assert ("weather->top_down_view" in info["task_fields"]) == on
        env.close()
    assert views[True].shape == views[False].shape and views[True].dtype == np.uint8
    assert views[True][0].sum() < views[False][0].sum()
