"""adaptdrive's MetaDrive raster: pure geometry here, parity with MetaDrive's renderer in subprocesses."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from adaptdrive.envs import md_raster as R
from adaptdrive.envs.base import EnvConfig
from adaptdrive.envs.md_raster_parity import agreement, centroid_gap, iou

FRAME = R.CanvasFrame.around((0.0, 180.0, -100.0, 20.0))


def _raster(**kw: Any) -> R.TopDownRaster:
    raster = R.TopDownRaster(64, 30.0, **kw)
    raster.set_map(np.zeros((R.MAP_PIXELS, R.MAP_PIXELS), np.uint8), FRAME)
    raster.reset()
    return raster


def _ahead(x: float, y: float, heading: float, metres: float) -> np.ndarray:
    """A car ``metres`` ahead of (x, y) along ``heading``, parallel to it."""
    return np.array([[x + metres * math.cos(heading), y + metres * math.sin(heading), heading, 4.6, 1.85]])


def _centre_of(view: np.ndarray) -> np.ndarray:
    return np.argwhere(view[..., 2] > 0).mean(axis=0)  # (row, col)


# ------------------------------------------------------------------------------ pure
def test_canvas_frame_is_metadrives_pos2pix() -> None:
    f = R.CanvasFrame.around((0.0, 100.0, -20.0, 20.0))
    assert f.scaling == pytest.approx(2000 / 120 - 0.1)
    centre = f.to_pixels((50.0, 0.0))
    assert abs(centre[0] - 1000) <= 1 and abs(centre[1] - 1000) <= 1
    up = f.to_pixels((50.0, 10.0))
    assert up[1] < centre[1] and up[0] == centre[0]  # y points up on the canvas


def test_rotozoom_matrix_agrees_with_its_fixed_point_samples() -> None:
    rz = R.Rotozoom.make(760, 64, 123.4)
    rows, cols = np.mgrid[0:64, 0:64]
    ix, iy, ex, ey = rz.sample(rows, cols)
    m = rz.matrix((rz.field // 2, rz.field // 2))  # ego at the window's centre: canvas == window pixels
    wx, wy = m[0, 0] * cols + m[0, 1] * rows + m[0, 2], m[1, 0] * cols + m[1, 1] * rows + m[1, 2]
    assert np.abs(wx - (ix + ex / 65536)).max() < 1e-3 and np.abs(wy - (iy + ey / 65536)).max() < 1e-3
    centre = m @ np.array([32, 32, 1.0])
    assert np.allclose(centre, rz.field // 2, atol=1.5)  # the view's centre is the ego


def test_polygon_rows_fill_an_axis_aligned_rectangle_inclusively() -> None:
    poly = R.PolygonRows.fill(np.array([[2.7, 3.2], [2.7, 6.9], [9.5, 6.9], [9.5, 3.2]]))
    cols, rows = np.meshgrid(np.arange(12), np.arange(10))
    filled = poly.contains(cols, rows)
    assert set(np.unique(np.nonzero(filled)[0])) == {3, 4, 5, 6}
    assert set(np.unique(np.nonzero(filled)[1])) == set(range(2, 10))


def test_halve_floors_like_smoothscale() -> None:
    img = np.array([[1, 2, 0, 0], [2, 2, 255, 255]], np.uint8)
    assert R.halve(img).tolist() == [[1, 127]]


def test_stack_indices_and_rotation_helpers() -> None:
    assert R.stack_indices(11, 5) == [10, 5, 0] and R.stack_indices(1, 5) == [0]
    assert R._rotate_deg(1.0, 2.0, 90.0) == (-2.0, 1.0)  # exact, as pygame's Vector2
    assert R.snap_heading(0.01) == 0.0 and R.snap_heading(0.1) == 0.1


def test_values_follow_metadrives_conventions() -> None:
    assert R.ROAD_LUT[R.ROUTE_GRAY] == 126 and R.ROAD_LUT[R.LINE_GRAY] == 70  # gray cast, then doubled
    assert R.ROAD_NORM_LUT[R.ROUTE_GRAY] * 255 == pytest.approx(128, abs=0.01)
    car = _ahead(90.0, 0.0, 0.0, 8.0)
    as_uint8 = _raster().render((90.0, 0.0), 0.0, car)
    as_float = _raster(norm_pixel=True).render((90.0, 0.0), 0.0, car)
    assert as_uint8.dtype == np.uint8 and as_float.dtype == np.float32
    assert as_uint8[..., 2].max() == 176 and as_float[..., 2].max() == pytest.approx(176.37 / 255, abs=1e-4)
    assert as_uint8[32, 32, 1] == 255  # the ego's own position


def test_metadrive_rotation_is_heading_up_only_at_heading_zero() -> None:
    x, y = 90.0, 0.0
    ahead = _centre_of(_raster().render((x, y), 0.0, _ahead(x, y, 0.0, 8.0)))
    assert ahead[0] < 28 and abs(ahead[1] - 32) < 2  # straight up
    turned = _centre_of(_raster().render((x, y), math.pi / 2, _ahead(x, y, math.pi / 2, 8.0)))
    assert turned[0] > 36 and abs(turned[1] - 32) < 2  # MetaDrive turns the picture by 2 x heading: down


@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi / 2, -2.5])
def test_aligned_view_keeps_the_heading_up(heading: float) -> None:
    x, y = 90.0, 0.0
    ahead = _centre_of(_raster(aligned=True).render((x, y), heading, _ahead(x, y, heading, 8.0)))
    assert ahead[0] < 28 and abs(ahead[1] - 32) < 2.5


def test_past_positions_trail_behind_and_cap_at_post_stack() -> None:
    raster = _raster()
    for t in range(40):
        view = raster.render((80.0 + 0.5 * t, 0.0), 0.0, np.zeros((0, 5)))
    rows, cols = np.nonzero(view[..., 1])
    assert len(rows) == 5 and set(cols) == {32} and rows.min() == 32  # newest at the ego, older below


def test_env_class_switches_only_for_the_adaptdrive_top_down_raster() -> None:
    class Base:
        config: dict = {}

    assert R.env_class(Base, EnvConfig()) is Base
    assert R.env_class(Base, EnvConfig(raster="adaptdrive", observation="state")) is Base
    sub = R.env_class(Base, EnvConfig(raster="adaptdrive"))
    assert issubclass(sub, Base) and sub is R.env_class(Base, EnvConfig(raster="adaptdrive"))


def test_agreement_scores() -> None:
    a = np.zeros((8, 8, 5), np.uint8)
    a[2:4, 2:4, 0] = 128
    a[5, 5, 2:] = 176
    b = a.copy()
    assert agreement(a, b)["road_iou"] == 1.0 and agreement(a, b)["traffic_equal"] == 1.0
    b[5, 5, 2] = 0
    b[5, 6, 2] = 176
    assert agreement(a, b)["traffic_iou"] == 0.0 and agreement(a, b)["traffic_centroid_px"] == 1.0
    assert iou(np.zeros(3, bool), np.zeros(3, bool)) == 1.0 and centroid_gap(a[..., 0] > 0, a[..., 0] > 0) == 0.0


# ------------------------------------------------------------------------------ simulator
_PARITY = """
import json, warnings
warnings.filterwarnings("ignore")
from adaptdrive.envs.md_raster_parity import run_parity
from adaptdrive.tasks import DrivingTask, load_taskset
def T(name, blocks, seed, density):
    return DrivingTask.from_dict({"name": name, "map": {"blocks": blocks, "seed": seed},
                                  "traffic": {"vehicle_density": density, "obstacles": 0.3}, "horizon": 400})
ts = load_taskset("urban")
out = run_parity(list(ts.group("seen")) + list(ts.group("unseen")), steps=20)
out.update(run_parity([T("dense-CT", "CT", 14, 0.3)], steps=50))  # vehicles in view from about step 30
out.update(run_parity([T("curve-SCX", "SCX", 0, 0.1)], steps=210))  # through a curve: headings to -0.6 rad
print("@@RESULT " + json.dumps(out), flush=True)
"""

_ADAPTDRIVE_ENV = """
import json, warnings
import numpy as np
warnings.filterwarnings("ignore")
from adaptdrive.envs.base import EnvConfig, make_env
from adaptdrive.tasks import DrivingTask
def T(blocks, seed):
    return DrivingTask.from_dict({"name": "t", "map": {"blocks": blocks, "seed": seed},
                                  "traffic": {"vehicle_density": 0.1}, "horizon": 50})
env = make_env(EnvConfig(backend="metadrive", raster="adaptdrive"))
draws = []
obs_ok = True
for blocks, seed in (("SX", 2), ("SX", 2), ("CT", 14), ("SX", 2)):
    env.set_task(T(blocks, seed))
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(env.expert_action())
        obs_ok &= bool(env.observation_space.contains(obs))
    o = env._md.engine.agent_manager.observations[env._md.agent.name]
    draws.append(o.map_draws)
import sys
print("@@RESULT " + json.dumps(dict(observation=type(o).__name__, draws=draws, obs_ok=obs_ok,
                                    pygame_surfaces=hasattr(o, "canvas_runtime"))), flush=True)
"""


@pytest.fixture(scope="module")
def parity(isolated: Any) -> dict:
    runs, env = isolated(_PARITY, _ADAPTDRIVE_ENV, timeout=240)
    return {"runs": runs, "env": env}


@pytest.mark.metadrive
def test_road_matches_metadrive_on_every_urban_task(parity: dict) -> None:
    runs = parity["runs"]
    assert len(runs) == 14
    for name, s in runs.items():
        assert s["road_iou_worst"] >= 0.9, (name, s)
        # gray levels: only blended pixels differ (OpenCV's bilinear rounds, pygame's floors), by 1-2
        assert s["road_mean_abs_worst"] < 1.0, (name, s)


@pytest.mark.metadrive
def test_past_positions_and_traffic_match_metadrive(parity: dict) -> None:
    runs = parity["runs"]
    assert runs["dense-CT"]["traffic_pixels_mean"] > 0  # vehicles were in view
    for name, s in runs.items():
        assert s["past_equal_worst"] == 1.0, (name, s)
        assert s["traffic_iou_worst"] >= 0.9 and s["traffic_centroid_px_worst"] <= 1.0, (name, s)


@pytest.mark.metadrive
def test_adaptdrive_raster_env_draws_each_map_once_and_no_pygame_canvas(parity: dict) -> None:
    env = parity["env"]
    assert env["observation"] == "RasterObservation" and not env["pygame_surfaces"]
    assert env["draws"] == [1, 1, 2, 2]  # each map drawn once (the last few are kept)
    assert env["obs_ok"]
