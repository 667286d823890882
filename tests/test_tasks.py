"""Task files: round trip, sampling reproducibility, and every kind of bad input."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from adaptdrive.errors import ConfigError
from adaptdrive.tasks import DrivingTask, TaskSet, builtin_suites, load_taskset, sample_tasks, sample_taskset


def test_builtin_suites_load_and_split():
    assert {"urban", "carla-corl", "point"} <= set(builtin_suites())
    urban = load_taskset("urban")
    assert urban.backend == "metadrive"
    assert urban.train_tasks is urban.seen and urban.test_tasks is urban.unseen
    assert len(urban.seen) >= 4 and len(urban.unseen) >= 2
    corl = load_taskset("carla-corl")
    assert {t.map.town for t in corl.seen} == {"Town01"} and {t.map.town for t in corl.unseen} == {"Town02"}
    assert {t.weather.preset for t in corl.seen} == {"ClearNoon", "WetNoon", "HardRainNoon", "ClearSunset"}
    assert {t.weather.preset for t in corl.unseen} == {"WetCloudyNoon", "SoftRainSunset"}


def test_urban_unseen_differs_in_hidden_dynamics():
    urban = load_taskset("urban")
    seen_friction = {t.vehicle.tyre_friction for t in urban.seen}
    unseen_friction = {t.vehicle.tyre_friction for t in urban.unseen}
    assert min(f for f in unseen_friction if f) < min(f for f in seen_friction if f)
    assert max(t.traffic.vehicle_density for t in urban.unseen) > max(t.traffic.vehicle_density for t in urban.seen)


@pytest.mark.parametrize("suite", ["urban", "carla-corl", "point", "drawn"])
def test_round_trip(tmp_path, suite):
    ts = load_taskset(suite)
    path = tmp_path / "t.yaml"
    ts.to_yaml(path)
    again = TaskSet.from_yaml(path)
    assert again.to_dict() == ts.to_dict()


def test_get_and_group():
    ts = load_taskset("urban")
    task, grp = ts.get(ts.unseen[0].name)
    assert grp == "unseen" and task is ts.unseen[0]
    with pytest.raises(ConfigError, match="must be one of"):
        ts.get("nope")
    with pytest.raises(ConfigError, match="group"):
        ts.group("train")


SPEC = {"name": "gen", "seed": 3,
        "base": {"horizon": 200, "map": {"num_blocks": 2}},
        "seen": {"count": 100, "ranges": {"map.seed": [0, 999], "traffic.vehicle_density": [0.0, 0.2],
                                          "weather.preset": {"choice": ["clear", "cloudy", "wet"]}}},
        "unseen": {"count": 20, "ranges": {"map.seed": [1000, 1999], "vehicle.tyre_friction": [0.4, 0.7],
                                           "weather.preset": {"choice": ["fog", "night"]}}}}


def test_sampling_is_reproducible_and_in_range():
    a, b = sample_taskset(SPEC), sample_taskset(SPEC)
    assert a.to_dict() == b.to_dict()
    assert len(a.seen) == 100 and len(a.unseen) == 20
    assert all(0 <= t.map.seed <= 999 and 0 <= t.traffic.vehicle_density <= 0.2 for t in a.seen)
    assert all(0.4 <= t.vehicle.tyre_friction <= 0.7 for t in a.unseen)
    other = sample_taskset({**SPEC, "seed": 4})
    assert other.to_dict() != a.to_dict()


def test_sample_tasks_types():
    tasks = sample_tasks({}, {"map.seed": [0, 5], "traffic.vehicle_density": [0.0, 1.0]}, 10, 0, "x")
    assert all(isinstance(t.map.seed, int) and isinstance(t.traffic.vehicle_density, float) for t in tasks)
    with pytest.raises(ConfigError, match="lo <= hi"):
        sample_tasks({}, {"map.seed": [5, 0]}, 1, 0, "x")
    with pytest.raises(ConfigError, match="range"):
        sample_tasks({}, {"map.seed": "zero"}, 1, 0, "x")


def _write(tmp_path, data):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


GOOD = {"name": "x", "seen": [{"name": "a"}], "unseen": [{"name": "b", "traffic": {"vehicle_density": 0.3}}]}


@pytest.mark.parametrize("mutate, fragment", [
    (lambda d: d["seen"][0].update(wether={}), "seen[0].wether"),
    (lambda d: d["seen"][0].update(weather={"preset": "snowy"}), "seen[0].weather.preset = 'snowy'"),
    (lambda d: d["seen"][0].update(horizon=-1), "seen[0].horizon = -1: must be >= 10"),
    (lambda d: d["seen"][0].update(horizon="long"), "seen[0].horizon = 'long': must be an integer"),
    (lambda d: d["seen"][0].update(traffic={"vehicle_density": 2}), "vehicle_density = 2.0: must be >= 0.0 and <= 1.0"),
    (lambda d: d["seen"][0].update(route={"kind": "zigzag"}), "route.kind = 'zigzag': must be one of"),
    (lambda d: d["seen"][0].update(map={"town": "Gotham"}), "map.town = 'Gotham'"),
    (lambda d: d["seen"][0].update(map={"blocks": "SQ"}), "map.blocks = 'SQ'"),
    (lambda d: d.update(seen=[]), "seen = []: must be a non-empty list"),
    (lambda d: d.update(unseen=[{"name": "a"}]), "duplicate task name"),
    (lambda d: d.update(unseen=[{"name": "c"}]), "same condition as seen task 'a'"),
    (lambda d: d.update(backend="gazebo"), "backend = 'gazebo'"),
    (lambda d: d.update(tasks=[]), "tasks = []: unknown key"),
    (lambda d: d["seen"][0].update(vehicle={"tyre_friction": 0}), "vehicle.tyre_friction = 0.0: must be > 0"),
    (lambda d: d["seen"][0].update(name=""), "seen[0].name"),
    (lambda d: d["seen"][0].pop("name"), "seen[0].name: required key is missing"),
])
def test_bad_task_files_name_file_field_value(tmp_path, mutate, fragment):
    path, msg = _load_error(tmp_path, GOOD, mutate)
    assert str(path) in msg
    assert fragment in msg


def _load_error(tmp_path, data, mutate):
    """The file written from ``data`` after ``mutate``, and the one-line error loading it raises."""
    import copy

    data = copy.deepcopy(data)
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        TaskSet.from_yaml(path)
    return path, str(info.value)


def test_not_yaml_and_missing_file(tmp_path):
    p = _write(tmp_path, "seen: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        TaskSet.from_yaml(p)
    with pytest.raises(ConfigError, match="no such file"):
        TaskSet.from_yaml(tmp_path / "missing.yaml")


def test_weather_resolution():
    t = DrivingTask.from_dict({"name": "a", "weather": {"preset": "rain", "fog_density": 5}})
    w = t.weather.resolved()
    assert w["fog_density"] == 5.0 and w["precipitation"] == 60


# ------------------------------------------------------------------------------------ validation group
def test_urban_validation_group():
    urban = load_taskset("urban")
    val = urban.group("validation")
    assert val is urban.validation and len(val) == 4
    assert all(t.name.startswith("validation-") for t in val)
    other_seeds = {t.map.seed for t in urban.seen + urban.unseen}
    assert not {t.map.seed for t in val} & other_seeds and len({t.map.seed for t in val}) == 4
    kinds = {t.map.blocks or f"random{t.map.num_blocks}" for t in val}
    assert any("C" in k for k in kinds) and any(set(k) & {"X", "T"} for k in kinds)
    assert kinds & {"random2", "random3"} and "SS" in kinds
    assert all(0 < t.traffic.vehicle_density <= 0.15 for t in val)
    assert sum(t.weather.preset in ("rain", "fog", "night", "heavy_rain", "night_rain") for t in val) == 1
    assert sum(any(v is not None for v in t.vehicle.__dict__.values()) for t in val) == 1
    task, grp = urban.get(val[0].name)
    assert task is val[0] and grp == "validation"
    assert [g for g, _ in urban.all_tasks()] == ["seen"] * 8 + ["unseen"] * 4 + ["validation"] * 4 + ["sampled"] * 4
    assert "validation" in urban.to_dict()


# ------------------------------------------------------------------------------------ sampled group
URBAN_SPEC = Path(__file__).resolve().parent.parent / "configs" / "urban-sampled.spec.yaml"


def test_urban_sampled_group_is_the_specs_draw_outside_the_seen_ranges():
    urban = load_taskset("urban")
    sampled = urban.group("sampled")
    assert len(sampled) == 4 and "sampled" in urban.to_dict()
    drawn = {t.name: t for t in sample_taskset(yaml.safe_load(URBAN_SPEC.read_text())).sampled}
    for t in sampled:  # each one is the spec's draw of that name, unchanged
        assert t == drawn[t.name]
    seen_blocks = {t.map.blocks for t in urban.seen}
    for t in sampled:
        assert t.map.blocks not in seen_blocks and len(t.map.blocks) == 3
        assert 0.55 <= t.vehicle.tyre_friction <= 0.75 < min(s.vehicle.tyre_friction or 0.9 for s in urban.seen)
        assert t.traffic.vehicle_density > max(s.traffic.vehicle_density for s in urban.seen)
        assert t.vehicle.mass >= 1400 and t.vehicle.max_steering is not None


def test_a_spec_that_extends_a_suite_keeps_its_groups_and_draws_the_listed_ones():
    spec = {"extends": "point", "seed": 3, "sampled": {"count": 2, "ranges": {"map.seed": [500, 600]}}}
    ts = sample_taskset(spec)
    point = load_taskset("point")
    assert ts.name == point.name and ts.seen == point.seen and ts.unseen == point.unseen
    assert [t.name for t in ts.sampled] == ["sampled-000", "sampled-001"]
    assert all(500 <= t.map.seed <= 600 for t in ts.sampled)
    assert sample_taskset(spec).sampled == ts.sampled  # same spec, same draw
    with pytest.raises(ConfigError, match="extends"):
        sample_taskset({**spec, "extends": 3})
    with pytest.raises(ConfigError, match="tasks"):
        sample_taskset({**spec, "extends": "no-such-suite"})


def test_task_file_without_validation_loads_with_an_empty_group(tmp_path):
    ts = TaskSet.from_yaml(_write(tmp_path, GOOD))
    assert ts.validation == [] and ts.group("validation") == []
    assert "validation" not in ts.to_dict()  # written back as it was read
    assert TaskSet.from_yaml(_write(tmp_path, {**GOOD, "validation": []})).validation == []
    for suite in ("carla-corl", "point"):
        assert load_taskset(suite).group("validation") == []


def test_validation_round_trip_and_sampling(tmp_path):
    data = {**GOOD, "defaults": {"horizon": 200}, "validation": [{"name": "v", "traffic": {"vehicle_density": 0.1}}]}
    ts = TaskSet.from_yaml(_write(tmp_path, data))
    assert ts.validation[0].horizon == 200  # defaults apply to validation tasks too
    again = TaskSet.from_yaml(_write(tmp_path, ts.to_yaml()))
    assert again.to_dict() == ts.to_dict()
    spec = {**SPEC, "validation": {"count": 5, "ranges": {"map.seed": [2000, 2999]}}}
    sampled = sample_taskset(spec)
    assert len(sampled.validation) == 5 and all(2000 <= t.map.seed <= 2999 for t in sampled.validation)
    assert sampled.seen == sample_taskset(SPEC).seen  # adding a validation group leaves the others alone
    assert sample_taskset(SPEC).validation == []


@pytest.mark.parametrize("validation, fragment", [
    ([{"name": "a"}], "duplicate task name (already in seen)"),
    ([{"name": "v"}], "validation[0] = 'v': is the same condition as seen task 'a'"),
    ([{"name": "v", "traffic": {"vehicle_density": 0.3}}], "same condition as unseen task 'b'"),
    ("many", "validation = 'many': must be a list of tasks"),
    ([{"name": "v", "horizon": 1}], "validation[0].horizon = 1: must be >= 10"),
])
def test_bad_validation_groups(tmp_path, validation, fragment):
    with pytest.raises(ConfigError) as info:
        TaskSet.from_yaml(_write(tmp_path, {**GOOD, "validation": validation}))
    assert fragment in str(info.value)


def test_adapt_groups_may_list_validation():
    from types import SimpleNamespace

    from adaptdrive.config import load_config
    from adaptdrive.errors import UserError
    from adaptdrive.experiment import Experiment

    cfg = load_config(overrides=["adapt.groups=[validation, unseen]", "adapt.tasks_per_group=2"])
    urban = load_taskset("urban")
    units = list(Experiment.adapt_tasks(SimpleNamespace(cfg=cfg, taskset=urban)))
    assert units == [("validation", urban.validation[0]), ("validation", urban.validation[1]),
                     ("unseen", urban.unseen[0]), ("unseen", urban.unseen[1])]
    with pytest.raises(UserError, match="no validation tasks"):
        list(Experiment.adapt_tasks(SimpleNamespace(cfg=cfg, taskset=load_taskset("point"))))
    with pytest.raises(ConfigError, match="adapt.groups"):
        load_config(overrides=["adapt.groups=[train]"])


def test_taskcheck_selects_validation_tasks():
    from adaptdrive.taskcheck import select_tasks

    urban = load_taskset("urban")
    assert [g for g, _ in select_tasks(urban)][-8:] == ["validation"] * 4 + ["sampled"] * 4
    assert select_tasks(urban, [urban.validation[1].name]) == [("validation", urban.validation[1])]


# ------------------------------------------------------------------------------------ pools, draws, families
FAMILY_FILE = {
    "name": "fam", "defaults": {"horizon": 900, "horizon_per_m": 2.0, "horizon_min": 150},
    "seen": {"family": {"count": 40, "seed": 1,
                        "ranges": {"traffic.vehicle_density": [0.05, 0.1], "weather.preset": {"choice": ["clear", "dusk"]}},
                        "pool": {"seeds": [0, 999], "num_blocks": [1, 3]}}},
    "unseen": [{"name": "u", "map": {"num_blocks": 2, "seed": 5000}, "vehicle": {"tyre_friction": 0.4}}],
    "heldout": {"family": {"count": 5, "ranges": {"traffic.vehicle_density": [0.05, 0.1]},
                           "pool": {"seeds": [1000, 1999], "blocks": ["SC", "XT", "rO"]}}},
}


def test_the_draw_is_reproducible_from_the_seed_and_differs_between_episodes():
    from adaptdrive.tasks import draw_scenario

    task = TaskSet.from_dict(FAMILY_FILE).seen[0]
    draws = [draw_scenario(task, s) for s in range(200)]
    assert draws == [draw_scenario(task, s) for s in range(200)]  # pure: same seed, same scenario
    assert all(d.map.pool is None and d.name == task.name and d.traffic == task.traffic for d in draws)
    assert len({d.map.seed for d in draws}) > 150 and {d.map.num_blocks for d in draws} == {1, 2, 3}
    assert all(0 <= d.map.seed <= 999 for d in draws)
    held = TaskSet.from_dict(FAMILY_FILE).heldout[0]
    assert {draw_scenario(held, s).map.blocks for s in range(60)} == {"SC", "XT", "rO"}
    lanes = {draw_scenario(DrivingTask.from_dict({"name": "l", "map": {"pool": {"seeds": [3, 3], "spawn_lanes": [0, 1]}}}),
                           s).map.spawn_lane for s in range(40)}
    assert lanes == {0, 1}
    fixed = load_taskset("urban").seen[0]
    assert draw_scenario(fixed, 7) is fixed  # no pool: the task itself, as before pools existed
    one = DrivingTask.from_dict({"name": "o", "map": {"blocks": "SX", "pool": {"seeds": [5, 5]}}})  # a pool of one seed
    fixed_one = DrivingTask.from_dict({"name": "o", "map": {"blocks": "SX", "seed": 5}})
    assert all(draw_scenario(one, s) == fixed_one for s in range(5))


def test_episode_horizon_follows_the_route():
    from adaptdrive.tasks import episode_horizon

    t = DrivingTask.from_dict({"name": "h", "horizon": 900, "horizon_per_m": 2.0, "horizon_min": 150})
    assert episode_horizon(t, 300.0) == 600 and episode_horizon(t, 10.0) == 150 and episode_horizon(t, 5000) == 900
    assert episode_horizon(DrivingTask.from_dict({"name": "f", "horizon": 300}), 5000) == 300


def test_a_family_expands_deterministically_and_round_trips(tmp_path):
    ts = TaskSet.from_dict(FAMILY_FILE)
    assert [t.name for t in ts.seen][:2] == ["seen-000", "seen-001"] and len(ts.seen) == 40 and len(ts.heldout) == 5
    assert all(t.map.pool.seeds == [0, 999] and t.horizon == 900 and t.horizon_per_m == 2.0 for t in ts.seen)
    assert len({t.condition_key() for t in ts.seen}) >= 35  # conditions drawn from the ranges (4 decimals)
    assert TaskSet.from_dict(FAMILY_FILE).seen == ts.seen
    written = ts.to_dict()
    assert set(written["seen"]) == {"family"} and written["seen"]["family"]["pool"] == {"seeds": [0, 999],
                                                                                       "num_blocks": [1, 3]}
    path = tmp_path / "fam.yaml"
    ts.to_yaml(path)
    again = TaskSet.from_yaml(path)
    assert again.seen == ts.seen and again.heldout == ts.heldout and again.unseen == ts.unseen
    assert again.to_dict() == written
    assert [g for g, _ in again.all_tasks()][-5:] == ["heldout"] * 5


@pytest.mark.parametrize("mutate, fragment", [
    (lambda d: d["seen"]["family"].update(size=3), "seen.family.size = 3: unknown key"),
    (lambda d: d["seen"]["family"].update(count=0), "seen.family.count = 0: must be an integer >= 1"),
    (lambda d: d["seen"]["family"]["ranges"].update({"traffic.vehicle_density": [0.2, 0.1]}),
     "seen.family.ranges.traffic.vehicle_density = [0.2, 0.1]: a range [lo, hi] needs lo <= hi"),
    (lambda d: d["seen"]["family"]["pool"].update(seeds=[999, 0]), "seen.family.pool.seeds = [999, 0]: is a reversed range"),
    (lambda d: d["seen"]["family"]["pool"].update(seeds=[]), "seen.family.pool.seeds = []: an empty pool"),
    (lambda d: d["heldout"]["family"]["pool"].update(blocks=[]), "heldout.family.pool.blocks = []: an empty pool"),
    (lambda d: d["seen"]["family"]["pool"].update(colour="red"), "seen.family.pool.colour = 'red': unknown key"),
    (lambda d: d["seen"]["family"]["pool"].update(num_blocks=[3, 1]), "pool.num_blocks = [3, 1]: is a reversed range"),
    (lambda d: d["heldout"]["family"]["pool"].update(seeds=[900, 1999]),
     "heldout.family.pool.seeds = [900, 1999]: overlaps the seen pool [0, 999]"),
    (lambda d: d["unseen"][0]["map"].update(seed=500), "seen.family.pool.seeds = [0, 999]: overlaps unseen map seed 500"),
    (lambda d: d["seen"]["family"]["ranges"].update({"traffic.density": [0.1, 0.2]}), "traffic.density"),
    (lambda d: d["seen"]["family"]["ranges"].update({"map.pool.seeds": [0, 3]}), "seen.family.ranges.map.pool.seeds"),
    (lambda d: d["seen"]["family"].update(base={"route": {"kind": "left"}}), "route.kind = 'left': a map pool draws"),
    (lambda d: d["seen"]["family"].update(base={"map": {"blocks": "SX"}}), "map.blocks = 'SX': the pool draws the layout"),
    (lambda d: d.update(seen={"family": {"count": 2}, "tasks": []}), "seen.tasks = []: unknown key"),
    (lambda d: d.update(validation="x"), "validation = 'x': must be a list of tasks (it may be empty) or a family"),
    (lambda d: d["defaults"].update(horizon_min=1000), "horizon_min = 1000: must be <= horizon (900)"),
])
def test_bad_family_files_name_the_key(tmp_path, mutate, fragment):
    path, msg = _load_error(tmp_path, FAMILY_FILE, mutate)
    assert str(path) in msg and fragment in msg and "\n" not in msg


def test_pools_of_different_groups_are_disjoint_within_a_group_they_may_overlap():
    import copy

    data = copy.deepcopy(FAMILY_FILE)
    data["seen"] = [{"name": "a", "map": {"pool": {"seeds": [0, 10]}}}, {"name": "b", "map": {"pool": {"seeds": [5, 20]}}}]
    ts = TaskSet.from_dict(data)
    assert [t.map.seed_range() for t in ts.seen] == [(0, 10), (5, 20)]
    data["validation"] = [{"name": "v", "map": {"pool": {"seeds": [20, 30]}}}]
    with pytest.raises(ConfigError, match=r"validation\[0\].map.pool.seeds = \[20, 30\]: overlaps the seen pool \[5, 20\]"):
        TaskSet.from_dict(data)


def test_bad_family_file_exits_2_at_the_cli(tmp_path, capsys):
    import copy

    from adaptdrive.cli import main

    data = copy.deepcopy(FAMILY_FILE)
    data["heldout"]["family"]["pool"]["seeds"] = [500, 1500]
    assert main(["tasks", "validate", str(_write(tmp_path, data))]) == 2
    err = capsys.readouterr().err
    assert "heldout.family.pool.seeds = [500, 1500]: overlaps the seen pool" in err and "Traceback" not in err
    assert main(["tasks", "validate", str(_write(tmp_path, FAMILY_FILE))]) == 0
    out = capsys.readouterr().out
    assert "40 seen, 1 unseen tasks, 5 heldout; families seen: 40 conditions on map seeds [0, 999]" in out


def test_the_drawn_suite_has_its_groups_on_disjoint_pools():
    ts = load_taskset("drawn")
    assert (len(ts.seen), len(ts.heldout), len(ts.validation)) == (200, 100, 7) and len(ts.unseen) >= 8
    assert set(ts.families) == {"seen", "heldout", "sampled"} and len(ts.sampled) >= 8
    pools = {g: {t.map.seed_range() for t in ts.group(g)} for g in ("seen", "heldout", "validation", "unseen", "sampled")}
    assert pools["seen"] == {(0, 999)} and all(len(p) == 1 for p in pools.values())
    assert all(t.map.pool.num_blocks == [1, 3] for _, t in ts.all_tasks())
    # unseen conditions lie outside the seen ranges
    seen_friction = min(t.vehicle.tyre_friction for t in ts.seen)
    assert ts.get("unseen-ice")[0].vehicle.tyre_friction < seen_friction
    assert ts.get("unseen-dense")[0].traffic.vehicle_density > max(t.traffic.vehicle_density for t in ts.seen)
    assert max(t.weather.fog_density for t in ts.seen) < ts.get("unseen-fog")[0].weather.fog_density


def test_the_drawn_validation_conditions_are_shifts_beyond_the_seen_ranges_and_none_is_evaluated():
    """What the test-time rules are chosen on: each condition outside the seen box, none an unseen or sampled one."""
    ts = load_taskset("drawn")

    def fields(t):
        w = t.weather.resolved()
        return {"friction": t.vehicle.tyre_friction, "mass": t.vehicle.mass, "engine": t.vehicle.engine_force,
                "brake": t.vehicle.brake_force, "steering": t.vehicle.max_steering, "fog": w["fog_density"],
                "rain": w["precipitation"], "sun": w["sun_altitude"], "traffic": t.traffic.vehicle_density}

    def box(tasks):
        vals = [fields(t) for t in tasks]
        return {k: (min(v[k] for v in vals), max(v[k] for v in vals)) for k in vals[0] if
                all(v[k] is not None for v in vals)}

    seen, sampled = box(ts.seen), box(ts.sampled)
    evaluated = [fields(t) for t in ts.unseen]  # the maps differ by construction; the conditions must too
    for t in ts.validation:
        f = fields(t)
        outside_seen = [k for k, (lo, hi) in seen.items() if f.get(k) is not None and not lo <= f[k] <= hi]
        assert outside_seen, t.name
        assert any(f.get(k) is not None and not lo <= f[k] <= hi for k, (lo, hi) in sampled.items()), t.name
        assert f not in evaluated, t.name


def test_the_digest_follows_the_definition_not_the_description(tmp_path):
    ts = load_taskset("drawn")
    assert ts.digest() == load_taskset("drawn").digest() and len(ts.digest()) == 64
    data = ts.to_dict()
    same = TaskSet.from_dict({**data, "description": "reworded"})
    assert same.digest() == ts.digest()
    data["unseen"][0]["vehicle"]["tyre_friction"] = 0.3
    assert TaskSet.from_dict(data).digest() != ts.digest()
    assert load_taskset("urban").digest() != ts.digest()
