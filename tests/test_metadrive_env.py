"""The MetaDrive backend: pure planning functions here, the simulator in fresh subprocesses.

MetaDrive allows one engine per process, so every simulator check runs in a subprocess; the
subprocesses start together (module fixture ``sim``) and each runs several checks, printing JSON.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from adaptdrive.envs import offline
from adaptdrive.envs.base import EnvConfig
from adaptdrive.envs.metadrive import NOMINAL_DYNAMICS, plan_task, route_matches
from adaptdrive.envs.reward import TERMS
from adaptdrive.errors import ConfigError
from adaptdrive.tasks import DrivingTask

REPO_ROOT = Path(__file__).resolve().parents[1]


def _task(**data: object) -> DrivingTask:
    return DrivingTask.from_dict({"name": "t", **data})


# ------------------------------------------------------------------------------ pure, fast
def test_patch_decision_follows_asset_version_file(tmp_path: Path) -> None:
    assert offline.should_patch(None)
    assert offline.should_patch(tmp_path / "assets")  # missing folder
    (tmp_path / "assets").mkdir()
    assert offline.should_patch(tmp_path / "assets")  # folder without version.txt
    (tmp_path / "assets" / "version.txt").write_text("0.4.3\n")
    assert not offline.should_patch(tmp_path / "assets")


def test_ensure_offline_patches_nothing_where_assets_exist(tmp_path: Path) -> None:
    (tmp_path / "version.txt").write_text("0.4.3\n")
    if offline.is_patched():
        pytest.skip("this process already patched MetaDrive")
    assert offline.ensure_offline(tmp_path) is False
    assert not offline.is_patched()


def test_metadrive_asset_dir_is_in_site_packages() -> None:
    path = offline.metadrive_asset_dir()
    assert path is not None and path.name == "assets" and path.parent.name == "metadrive"


def test_importing_the_backend_does_not_import_metadrive() -> None:
    code = "import sys, adaptdrive.envs.metadrive; print('metadrive' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_plan_maps_vehicle_and_wetness_to_dynamics() -> None:
    plan = plan_task(_task(weather={"preset": "wet"}, vehicle={"tyre_friction": 1.0, "engine_force": 900}), EnvConfig())
    assert plan.dynamics["wheel_friction"] == pytest.approx(1.0 * (1 - 0.4 * 0.6))
    assert plan.dynamics["max_engine_force"] == 900
    assert plan.dynamics["max_brake_force"] == NOMINAL_DYNAMICS["brake_force"]
    assert plan.fields["weather.wetness"] == "approx" and plan.fields["vehicle.tyre_friction"] == "exact"


def test_plan_engine_spec_ignores_non_simulator_fields() -> None:
    a = plan_task(_task(map={"blocks": "SX", "seed": 3}, traffic={"vehicle_density": 0.1}), EnvConfig())
    b = plan_task(_task(map={"blocks": "SX", "seed": 3}, traffic={"vehicle_density": 0.1, "behaviour": "cautious"},
                        weather={"preset": "fog"}, vehicle={"mass": 1500}, route={"kind": "left"}, horizon=50),
                  EnvConfig())
    c = plan_task(_task(map={"blocks": "SX", "seed": 3}, traffic={"vehicle_density": 0.2}), EnvConfig())
    assert a.sim == b.sim  # no rebuild
    assert a.sim != c.sim  # traffic density needs a rebuild


def test_plan_records_refusals_and_approximations() -> None:
    plan = plan_task(_task(traffic={"pedestrians": 5, "behaviour": "aggressive"}, weather={"preset": "night"}),
                     EnvConfig(perception_effects=False))
    f = plan.fields
    assert f["traffic.pedestrians"] == "refused" and f["traffic.behaviour"] == "approx"
    assert f["weather.sun_altitude"] == "refused" and f["map"] == "approx"  # no blocks: MetaDrive's 3 random
    assert plan.view.is_identity
    on = plan_task(_task(weather={"preset": "night"}), EnvConfig())
    assert on.fields["weather.sun_altitude"] == "approx" and not on.view.is_identity


def test_plan_refuses_what_cannot_run() -> None:
    with pytest.raises(ConfigError, match="map.town"):
        plan_task(_task(map={"town": "Town01"}), EnvConfig())
    with pytest.raises(ConfigError, match="route.kind"):
        plan_task(_task(map={"blocks": "SS"}, route={"kind": "left"}), EnvConfig())


def test_route_matching() -> None:
    assert route_matches("straight", 5) and not route_matches("straight", 90)
    assert route_matches("left", 90) and not route_matches("left", -90)
    assert route_matches("right", -90) and not route_matches("right", 0)
    assert route_matches("any", 123)


# ------------------------------------------------------------------------------ simulator
_PRELUDE = """
import json, warnings
import numpy as np
warnings.filterwarnings("ignore")
from adaptdrive.envs.base import EnvConfig, INFO_KEYS, make_env
from adaptdrive.tasks import DrivingTask
import functools, os
if os.environ.get("ADAPTDRIVE_TEST_RASTER"):  # the sim fixture runs every check on each top-down renderer
    EnvConfig = functools.partial(EnvConfig, raster=os.environ["ADAPTDRIVE_TEST_RASTER"])
def T(**d):
    return DrivingTask.from_dict({"name": "t", **d})
def emit(obj):
    print("@@RESULT " + json.dumps(obj), flush=True)
"""

_CHECKS = _PRELUDE + """
from gymnasium.utils.env_checker import check_env
from adaptdrive.envs import offline
from adaptdrive.envs.metadrive import MetaDriveEnv
from adaptdrive.errors import ConfigError
R = {}
env = make_env(EnvConfig(backend="metadrive"))
try:
    MetaDriveEnv(EnvConfig())
    R["second_env"] = "built"
except RuntimeError as err:
    R["second_env"] = str(err)
env.set_task(T(map={"blocks": "SS", "seed": 0}, route={"kind": "straight"}, horizon=60))
try:
    check_env(env, skip_render_check=True, skip_close_check=True)
    R["check_env"] = "ok"
except Exception as err:
    R["check_env"] = repr(err)
R["offline_patched"] = offline.is_patched()
R["assets_present"] = offline.assets_present(offline.metadrive_asset_dir())

# IDM expert on an easy straight task; reward terms add up; info keys every step
env.set_task(T(map={"blocks": "SS", "seed": 0}, route={"kind": "straight"}, horizon=400))
obs, info = env.reset(seed=0)
missing = set(INFO_KEYS) - set(info)
worst = 0.0
for t in range(400):
    obs, r, term, trunc, info = env.step(env.expert_action())
    missing |= set(INFO_KEYS) - set(info)
    terms = [v for k, v in info.items() if k.startswith("reward/")]
    worst = max(worst, abs(r - sum(terms)))
    if term or trunc:
        break
R["idm"] = dict(steps=t + 1, terminated=term, truncated=trunc, success=info["success"],
                route_completion=info["route_completion"], episode_reward=info["episode_reward"],
                n_terms=len(terms), worst_term_gap=worst, missing_keys=sorted(missing),
                reset_fields=sorted(env.task_fields()))

# short horizon: truncated, not terminated
env.set_task(T(map={"blocks": "SS", "seed": 0}, horizon=10))
env.reset(seed=1)
flags = [env.step([0.0, 0.3])[2:4] for _ in range(10)]
R["horizon"] = dict(flags=flags)

# hard steering at speed leaves the road: terminated, off road
env.set_task(T(map={"blocks": "SS", "seed": 0}, horizon=300))
env.reset(seed=1)
for t in range(300):
    obs, r, term, trunc, info = env.step([1.0 if t > 20 else 0.0, 1.0])
    if term or trunc:
        break
R["off_road"] = dict(steps=t + 1, terminated=term, truncated=trunc, off_road=info["off_road"],
                     success=info["success"], sidewalk=info["reward/sidewalk"])

# set_task really changes the simulator
env.set_task(T(map={"blocks": "SS", "seed": 0}, vehicle={"tyre_friction": 0.9}))
env.reset(seed=0)
s0 = env.sim_state()
env.set_task(T(map={"blocks": "SX", "seed": 2, "lane_num": 3}, traffic={"vehicle_density": 0.15},
               vehicle={"tyre_friction": 0.5, "engine_force": 1200, "mass": 1500}))
env.reset(seed=0)
s1 = env.sim_state()
env.set_task(T(map={"blocks": "SX", "seed": 2, "lane_num": 3}, traffic={"vehicle_density": 0.15, "behaviour": "aggressive"},
               weather={"preset": "wet"}, vehicle={"tyre_friction": 1.2, "max_steering": 55}, route={"kind": "right"}))
_, info2 = env.reset(seed=0)
s2 = env.sim_state()
R["sim"] = [s0, s1, s2]
R["fields2"] = info2["task_fields"]
env.set_task(T(map={"blocks": "SS"}, traffic={"pedestrians": 3}))
_, info3 = env.reset(seed=0)
R["fields_ped"] = info3["task_fields"]
R["sim_ped"] = env.sim_state()
env.set_task(T(map={"blocks": "SSS", "seed": 40}, traffic={"obstacles": 1.0}))
env.reset(seed=0)
R["sim_obstacles"] = env.sim_state()
# a seed revisited in the same process replays exactly (traffic, expert), other tasks in between
env.set_task(T(map={"blocks": "SX", "seed": 2}, traffic={"vehicle_density": 0.2}))
runs = []
for other in ("SS", "CT"):
    env.reset(seed=5)
    runs.append([env.step(env.expert_action())[1] for _ in range(60)])
    env.set_task(T(map={"blocks": other}))
    env.reset(seed=0)
    env.set_task(T(map={"blocks": "SX", "seed": 2}, traffic={"vehicle_density": 0.2}))
R["revisit_equal"] = runs[0] == runs[1]
env.reset(seed=5)  # generates the map (the task was switched back)
env.reset(seed=5)  # loads the map MetaDrive stored at the reset before
runs.append([env.step(env.expert_action())[1] for _ in range(60)])
R["stored_map_equal"] = runs[0] == runs[2]
R["stored_maps"] = sum(m is not None for m in env._md.engine.map_manager.maps.values())
env.close()
R["closed_then_new"] = type(MetaDriveEnv(EnvConfig())).__name__
emit(R)
"""

_DETERMINISM = _PRELUDE + """
import hashlib
env = make_env(EnvConfig(backend="metadrive", obs_size=84))
env.set_task(T(map={"blocks": "SX", "seed": 2}, traffic={"vehicle_density": 0.1}, weather={"preset": "night_rain"}))
obs, info = env.reset(seed=7)
h = hashlib.sha256(obs.tobytes())
rng = np.random.default_rng(0)
rewards = []
for _ in range(40):
    obs, r, term, trunc, info = env.step(rng.uniform(-0.3, 1.0, 2))
    h.update(obs.tobytes())
    rewards.append(r)
    if term or trunc:
        break
obs2, _ = env.reset(seed=8)
emit(dict(hash=h.hexdigest(), rewards=rewards, shape=list(obs.shape), other_seed_differs=bool((obs2 != obs).any())))
"""

_URBAN = _PRELUDE + """
import time
from adaptdrive.tasks import load_taskset
ts = load_taskset("urban")
env = make_env(EnvConfig(backend="metadrive"))
out = []
for group in ("seen", "unseen"):
    for task in ts.group(group):
        t0 = time.perf_counter()
        env.set_task(task)
        obs, info = env.reset(seed=0)
        dt = time.perf_counter() - t0
        for _ in range(5):
            obs, r, term, trunc, _ = env.step(env.expert_action())
        st = env.sim_state()
        out.append(dict(name=task.name, seconds=dt, blocks=st["blocks"], scenario_seed=st["scenario_seed"],
                        traffic_density=st["traffic_density"], friction=st["wheel_friction"][0],
                        not_exact=sorted(k for k, v in info["task_fields"].items() if v != "exact"),
                        builds=st["engine_builds"], obs_ok=bool(env.observation_space.contains(obs))))
emit(out)
"""


@pytest.fixture(scope="module", params=["metadrive", "adaptdrive"], ids=["raster-metadrive", "raster-adaptdrive"])
def sim(isolated: Any, request: pytest.FixtureRequest) -> dict:
    checks, det_a, det_b, urban = isolated(_CHECKS, _DETERMINISM, _DETERMINISM, _URBAN, timeout=180,
                                           env={"ADAPTDRIVE_TEST_RASTER": request.param})
    return {"checks": checks, "det": (det_a, det_b), "urban": urban}


@pytest.mark.metadrive
def test_check_env_passes(sim: dict) -> None:
    assert sim["checks"]["check_env"] == "ok"


@pytest.mark.metadrive
def test_offline_path_runs_without_assets(sim: dict) -> None:
    c = sim["checks"]
    assert c["offline_patched"] == (not c["assets_present"])


@pytest.mark.metadrive
def test_one_engine_per_process(sim: dict) -> None:
    assert "one engine per process" in sim["checks"]["second_env"]
    assert sim["checks"]["closed_then_new"] == "MetaDriveEnv"


@pytest.mark.metadrive
def test_idm_expert_reaches_the_target_and_terms_add_up(sim: dict) -> None:
    idm = sim["checks"]["idm"]
    assert idm["success"] and idm["terminated"] and not idm["truncated"], idm
    assert idm["route_completion"] >= 0.95 and idm["episode_reward"] > 100
    assert idm["n_terms"] == len(TERMS) and idm["worst_term_gap"] < 1e-9
    assert idm["missing_keys"] == []


@pytest.mark.metadrive
def test_horizon_truncates_without_terminating(sim: dict) -> None:
    flags = sim["checks"]["horizon"]["flags"]
    assert flags[-1] == [False, True]
    assert all(f == [False, False] for f in flags[:-1])


@pytest.mark.metadrive
def test_leaving_the_road_terminates(sim: dict) -> None:
    o = sim["checks"]["off_road"]
    assert o["terminated"] and not o["truncated"] and o["off_road"] and not o["success"], o


@pytest.mark.metadrive
def test_set_task_changes_the_simulator(sim: dict) -> None:
    s0, s1, s2 = sim["checks"]["sim"]
    assert s0["blocks"] == "SS" and s0["traffic_density"] == 0.0 and s0["traffic_vehicles"] == 0
    assert s0["wheel_friction"] == pytest.approx([0.9] * 4)
    assert s1["blocks"] == "SX" and s1["lane_num"] == 3 and s1["traffic_density"] == pytest.approx(0.15)
    assert s1["traffic_vehicles"] > 0 and s1["engine_builds"] == s0["engine_builds"] == 1
    assert s1["engine_reconfigures"] == s0["engine_reconfigures"] + 1  # the live engine, not a rebuild
    assert s1["wheel_friction"] == pytest.approx([0.5] * 4)
    assert s1["max_engine_force"] == 1200 and s1["mass"] == pytest.approx(1500)
    # vehicle, weather and route changes on the same map: no rebuild, dynamics still change
    assert s2["engine_reconfigures"] == s1["engine_reconfigures"]
    assert s2["wheel_friction"] == pytest.approx([1.2 * (1 - 0.4 * 0.6)] * 4, rel=1e-5)
    assert s2["max_steering"] == 55 and s2["route_heading_change_deg"] <= -45
    assert s1["traffic_idm_speeds_kmh"] == [30.0] and s2["traffic_idm_speeds_kmh"] == [45.0]  # behaviour approx
    fields = sim["checks"]["fields2"]
    assert fields["route"] == "exact" and fields["weather.wetness"] == "approx"
    assert fields["traffic.behaviour"] == "approx"
    assert fields["map.seed"] == ("exact" if s2["scenario_seed"] == 2 else "approx")
    assert sim["checks"]["fields_ped"]["traffic.pedestrians"] == "refused"
    back = sim["checks"]["sim_ped"]  # back to the first map: same layout again
    assert back["blocks"] == "SS" and back["route_length_m"] == pytest.approx(s0["route_length_m"])
    assert back["traffic_vehicles"] == 0 and back["obstacles"] == 0
    obst = sim["checks"]["sim_obstacles"]
    assert obst["blocks"] == "SSS" and obst["map_seed"] == 40 and obst["obstacles"] > 0


@pytest.mark.metadrive
def test_reset_is_deterministic_across_fresh_processes(sim: dict) -> None:
    a, b = sim["det"]
    assert a["shape"] == [5, 84, 84]
    assert a["hash"] == b["hash"] and a["rewards"] == b["rewards"]
    assert a["other_seed_differs"]  # the reset seed drives the perception noise


@pytest.mark.metadrive
def test_a_seed_replays_exactly_in_the_same_process(sim: dict) -> None:
    assert sim["checks"]["revisit_equal"]
    # a reset on the map MetaDrive kept from the reset before replays like one on a fresh map
    assert sim["checks"]["stored_map_equal"]
    assert sim["checks"]["stored_maps"] == 1  # the maps of the tasks before were dropped at the switch


@pytest.mark.metadrive
def test_every_urban_task_sets_and_resets(sim: dict) -> None:
    urban = sim["urban"]
    assert len(urban) == 12
    for row in urban:
        assert row["obs_ok"], row
        assert "traffic.pedestrians" not in row["not_exact"]
    assert {r["name"]: r["blocks"] for r in urban}["unseen-dense-clear"] == "CT"


# ------------------------------------------------------------------------------ drawn scenarios
_DRAWN = _PRELUDE + """
from adaptdrive.tasks import draw_scenario, episode_horizon
R = {}
env = make_env(EnvConfig(backend="metadrive", observation="state", map_cache=2))
fixed = T(map={"blocks": "SX", "seed": 2}, traffic={"vehicle_density": 0.1}, horizon=200)
def drive(n=30):
    return [env.step(env.expert_action())[1] for _ in range(n)]
env.set_task(fixed); env.reset(seed=5); before = drive()
pooled = T(map={"pool": {"seeds": [100, 105], "num_blocks": [1, 3], "spawn_lanes": [1, 1]}}, horizon=1600,
           horizon_per_m=2.0, horizon_min=200, traffic={"vehicle_density": 0.05})
env.set_task(pooled)
rows = []
for s in range(8):
    _, info = env.reset(seed=s)
    st = env.sim_state()
    want = draw_scenario(pooled, s)
    rows.append(dict(map_seed=info["map_seed"], want_seed=want.map.seed, blocks=st["blocks"], want_blocks=want.map.num_blocks,
                     horizon=info["horizon"], want_horizon=episode_horizon(want, info["route_length_m"]),
                     lane=st["spawn_lane"], stored=info["map_stored"], cached=st["map_cache"]["cached_maps"]))
R["draws"] = rows
R["stats"] = env.runtime_stats()
env.set_task(fixed); env.reset(seed=5); R["fixed_replays"] = drive() == before  # MetaDrive's own spawn lane again
short = T(map={"pool": {"seeds": [100, 100]}}, horizon=1600, horizon_per_m=0.01, horizon_min=15)
env.set_task(short); env.reset(seed=0)
R["short"] = [env.step([0.0, 0.0])[2:4] for _ in range(15)]
emit(R)
"""


@pytest.fixture(scope="module")
def drawn(isolated: Any) -> dict:
    (out,) = isolated(_DRAWN, timeout=300)
    return out


@pytest.mark.metadrive
def test_each_reset_builds_the_scenario_drawn_from_its_seed(drawn: dict) -> None:
    rows = drawn["draws"]
    assert all(r["map_seed"] == r["want_seed"] and len(r["blocks"]) == r["want_blocks"] for r in rows), rows
    assert len({r["map_seed"] for r in rows}) >= 4  # the episodes drew different maps
    assert all(r["horizon"] == r["want_horizon"] and 200 <= r["horizon"] <= 1600 for r in rows)
    assert len({r["horizon"] for r in rows}) >= 3  # the horizon follows the drawn route
    assert all(r["lane"] == 1 for r in rows)  # the drawn spawn lane
    assert drawn["fixed_replays"]  # a fixed task afterwards runs as before (MetaDrive draws its lane again)


@pytest.mark.metadrive
def test_the_map_cache_is_a_bounded_lru_with_its_hits_counted(drawn: dict) -> None:
    rows = drawn["draws"]
    assert max(r["cached"] for r in rows) <= 2  # env.map_cache=2 maps besides the current one
    seen = [2]  # the fixed task's map came first
    for r in rows:  # a hit exactly when the map is one of the 3 most recent ones (the current one and 2 cached)
        recent = list(dict.fromkeys(reversed(seen)))[:3]
        assert r["stored"] == (r["map_seed"] in recent), (r, seen)
        seen.append(r["map_seed"])
    assert any(r["stored"] for r in rows) and not all(r["stored"] for r in rows)
    st = drawn["stats"]  # after the fixed task's reset and the 8 drawn ones
    assert st["resets"] == 9 and st["hits"] == sum(r["stored"] for r in rows) and st["misses"] == 9 - st["hits"]
    assert st["map_cache"] == 2 and st["reset_s_miss_mean"] > st["reset_s_hit_mean"] > 0


@pytest.mark.metadrive
def test_a_route_horizon_truncates_at_its_floor(drawn: dict) -> None:
    flags = drawn["short"]
    assert flags[-1] == [False, True] and all(f == [False, False] for f in flags[:-1])
