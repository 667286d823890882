"""MetaDrive: the state observation's contract, the speed bar, and the three episode ends provoked.

Each simulator check runs in a fresh subprocess (one MetaDrive engine per process); the two
scripts run at once.
"""

from __future__ import annotations

import numpy as np
import pytest

from adaptdrive.envs.metadrive import view_to_uint8

STATE = r"""
import json, numpy as np
from adaptdrive.envs.base import EnvConfig
from adaptdrive.envs.metadrive import MetaDriveEnv
from adaptdrive.tasks import DrivingTask
env = MetaDriveEnv(EnvConfig(observation="state"))
out = {}
def episode(task, seed, steps=30):
    env.set_task(DrivingTask.from_dict(task))
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(np.array([0.0, 0.5]))
        trace.append(obs)
    return np.stack(trace)
clear = {"name": "c", "map": {"blocks": "SSS", "seed": 0}, "traffic": {"vehicle_density": 0.5}}
a, b = episode(clear, 5), episode(clear, 5)
out["shape"], out["dtype"] = list(a.shape[1:]), str(a.dtype)
out["in_space"] = bool(all(env.observation_space.contains(o) for o in a))
out["repeat_max_diff"] = float(np.abs(a - b).max())
fog = episode({**clear, "name": "f", "weather": {"preset": "fog"}}, 5)
out["lidar_clear_mean"], out["lidar_fog_mean"] = float(a[:, 19:].mean()), float(fog[:, 19:].mean())
out["ego_part_equal_in_fog"] = bool(np.abs(a[:, :19] - fog[:, :19]).max() < 1e-4)
env.close()
env = MetaDriveEnv(EnvConfig(observation="state", state_history=2))
h = episode(clear, 5, steps=10)
out["hist_shape"] = list(h.shape[1:])
out["hist_in_space"] = bool(all(env.observation_space.contains(o) for o in h))
out["hist_base_diff"] = float(np.abs(h[:, :259] - a[:11]).max())
out["hist_lag1_diff"] = float(np.abs(h[1:, 259:268] - h[:-1, :9]).max())
out["hist_lag2_diff"] = float(np.abs(h[2:, 268:277] - h[:-2, :9]).max())
out["hist_first_diff"] = float(np.abs(h[0, 259:] - np.tile(h[0, :9], 2)).max())
env.close()
print("@@RESULT " + json.dumps(out))
"""

ENDS = r"""
import json, numpy as np
from adaptdrive.envs.base import EnvConfig
from adaptdrive.envs.metadrive import MetaDriveEnv
from adaptdrive.envs.reward import RewardWeights
from adaptdrive.tasks import DrivingTask
env = MetaDriveEnv(EnvConfig(reward=RewardWeights(off_road=5.0, success=10.0)))
def run(task, policy, steps=400):
    env.set_task(DrivingTask.from_dict({"horizon": steps, **task}))
    obs, info = env.reset(seed=1)
    bars = []
    for t in range(steps):
        a = env.expert_action() if policy == "expert" else np.asarray(policy, np.float32)
        obs, r, term, trunc, info = env.step(a)
        bars.append(int((obs[1, -1] == 255).sum()))
        if term or trunc:
            break
    return {"t": t, "term": bool(term), "trunc": bool(trunc), "success": info["success"], "collision": info["collision"],
            "off_road": info["off_road"], "terms": info["episode_terms"], "max_bar": max(bars),
            "road_max": int(obs[0].max()), "dtype": str(obs.dtype)}
empty = {"name": "e", "map": {"blocks": "SS", "seed": 0}, "traffic": {"vehicle_density": 0.0}}
out = {"arrive": run(empty, "expert"), "off_road": run(empty, [1.0, 1.0]),
       "collision": run({"name": "c", "map": {"blocks": "SSS", "seed": 0}, "traffic": {"vehicle_density": 0.5}}, [0.0, 1.0])}
env.close()
env = MetaDriveEnv(EnvConfig(terminate_off_road=False))
out["off_road_continues"] = run(empty, [1.0, 1.0], steps=60)
env.close()
print("@@RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def sim(isolated):
    state, ends = isolated(STATE, ENDS, timeout=300)
    return {"state": state, "ends": ends}


def test_view_to_uint8_saturates_instead_of_wrapping() -> None:
    md = np.zeros((4, 4, 5), np.float32)
    md[0, 0, 0], md[1, 0, 0], md[2, 0, 0] = 0.2, 0.6, 1.0  # MetaDrive doubles the road channel, then clips at 1
    out = view_to_uint8(md)
    assert out.shape == (5, 4, 4) and out.dtype == np.uint8
    assert out[0, :3, 0].tolist() == [51, 153, 255]
    raw = np.full((4, 4, 5), 200, np.uint8)
    assert view_to_uint8(raw)[0, 0, 0] == 200  # uint8 input is taken as it is


@pytest.mark.metadrive
def test_state_observation_contract(sim) -> None:
    s = sim["state"]
    assert s["shape"] == [259] and s["dtype"] == "float32" and s["in_space"]
    assert s["repeat_max_diff"] < 1e-3  # same seed and actions: the same states (Bullet drifts ~1e-5)
    assert s["lidar_fog_mean"] > s["lidar_clear_mean"]  # fog hides what lies beyond the visibility radius
    assert s["ego_part_equal_in_fog"]  # fog degrades only the lidar rays


@pytest.mark.metadrive
def test_state_history_appends_the_previous_ego_entries(sim) -> None:
    s = sim["state"]
    assert s["hist_shape"] == [259 + 2 * 9] and s["hist_in_space"]
    assert s["hist_base_diff"] < 1e-3  # the state itself is the one without a history
    assert s["hist_lag1_diff"] == 0.0 and s["hist_lag2_diff"] == 0.0  # e_{t-1}, e_{t-2} exactly
    assert s["hist_first_diff"] == 0.0  # the first observation's own ego entries fill the history


@pytest.mark.metadrive
def test_arrival_ends_the_episode_with_success(sim) -> None:
    e = sim["ends"]["arrive"]
    assert e["success"] and e["term"] and not e["trunc"] and not e["collision"]
    assert e["terms"]["success"] == 10.0
    assert e["max_bar"] > 8  # the IDM driver's speed shows in the speed bar
    assert e["dtype"] == "uint8" and e["road_max"] <= 255


@pytest.mark.metadrive
def test_leaving_the_road_ends_the_episode_and_costs_the_off_road_penalty(sim) -> None:
    e = sim["ends"]["off_road"]
    assert e["off_road"] and e["term"] and not e["success"] and e["t"] < 100
    assert e["terms"]["off_road"] == -5.0 and e["terms"]["sidewalk"] < 0


@pytest.mark.metadrive
def test_off_road_goes_on_when_asked(sim) -> None:
    e = sim["ends"]["off_road_continues"]
    assert e["t"] > sim["ends"]["off_road"]["t"]  # the same drive goes on past the step that left the road


@pytest.mark.metadrive
def test_a_collision_ends_the_episode(sim) -> None:
    e = sim["ends"]["collision"]
    assert e["collision"] and e["term"] and not e["success"]
    assert e["terms"]["damage"] < 0
