"""``adaptdrive tasks check``: the IDM reference driver on every task, in worker processes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from adaptdrive.cli import main
from adaptdrive.taskcheck import episode_end, format_table, summarise
from adaptdrive.tasks import DrivingTask

TINY = """\
name: tiny
backend: metadrive
defaults: {horizon: 150, map: {blocks: "SS"}, route: {kind: straight, length: 60}}
seen:
  - {name: plain-straight, map: {seed: 0}}
unseen:
  - {name: foggy-straight, map: {seed: 1}, traffic: {vehicle_density: 0.05}, weather: {preset: fog}}
"""


def test_episode_end_kinds() -> None:
    assert episode_end({"success": True, "collision": False}, terminated=True) == "arrived"
    assert episode_end({"success": False, "collision": True, "off_road": True}, terminated=True) == "collision"
    assert episode_end({"success": False, "collision": False, "off_road": True}, terminated=True) == "off_road"
    assert episode_end({"success": False}, terminated=False) == "truncated"


def test_summary_and_table_without_a_simulator() -> None:
    task = DrivingTask(name="t", horizon=100)
    eps = [{"end": "arrived", "success": True, "route_completion": 0.95, "length": 80, "seed": 0},
           {"end": "truncated", "success": False, "route_completion": 0.5, "length": 100, "seed": 1}]
    row = summarise(task, "seen", eps)
    assert row["success_rate"] == 0.5 and row["ends"] == {"arrived": 1, "collision": 0, "off_road": 0, "truncated": 1}
    assert row["mean_length"] == 90 and row["max_success_length"] == 80 and not row["feasible"]
    assert "0 of 1 tasks feasible" in format_table([row])


@pytest.mark.metadrive
def test_tasks_check_drives_the_idm_driver(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    tasks = tmp_path / "tiny.yaml"
    tasks.write_text(TINY)
    out_json = tmp_path / "check.json"
    assert main(["tasks", "check", str(tasks), "--episodes", "1", "--workers", "2", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln.split() for ln in out.splitlines() if ln.split()}
    for name in ("plain-straight", "foggy-straight"):
        cols = lines[name]  # task group success route arrived collide offroad trunc len maxok horizon feasible
        assert float(cols[2]) == 1.0 and 0.9 <= float(cols[3]) <= 1.0, out
        assert cols[4:8] == ["1", "0", "0", "0"] and 0 < float(cols[8]) < 150 and cols[-1] == "yes", out
    assert "2 of 2 tasks feasible" in out
    rows = json.loads(out_json.read_text())["tasks"]
    assert [r["task"] for r in rows] == ["plain-straight", "foggy-straight"]
    assert all(r["per_episode"][0]["end"] == "arrived" for r in rows)


def test_tasks_check_bad_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["tasks", "check", "no-such-suite"]) == 2
    err = capsys.readouterr().err
    assert "suite = 'no-such-suite'" in err and "urban" in err and "Traceback" not in err
    assert main(["tasks", "check", "point"]) == 2
    assert "needs the metadrive backend" in capsys.readouterr().err
    assert main(["tasks", "check", "urban", "--tasks", "nope"]) == 2
    err = capsys.readouterr().err
    assert "--tasks = 'nope'" in err and "seen-straight-clear" in err
    assert main(["tasks", "check", "urban", "--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err
    town = tmp_path / "town.yaml"  # valid task file, but not a metadrive task: refused before any simulator
    town.write_text(TINY.replace("map: {seed: 0}", "map: {town: Town01, blocks: null}"))
    assert main(["tasks", "check", str(town)]) == 2
    assert "plain-straight" in (err := capsys.readouterr().err) and "map.town" in err


class _FakeEnv:
    """Finishes an episode only at a target speed of 20 km/h or less (as the IDM driver in a tight roundabout)."""

    def __init__(self) -> None:
        self.expert_speed_kmh = None
        self.speeds: list = []

    def reset(self, seed: int):
        self.speeds.append(self.expert_speed_kmh)
        self.t = 0
        return None, {"map_seed": 40 + seed, "route_length_m": 100.0, "horizon": 200}

    def expert_action(self):
        return [0.0, 1.0]

    def step(self, action):
        self.t += 1
        slow = self.expert_speed_kmh is not None and self.expert_speed_kmh <= 20
        done = self.t >= (150 if slow else 40)
        return None, 0.0, done, False, {"success": done and slow, "collision": False, "off_road": done and not slow,
                                         "route_completion": 0.95 if slow else 0.4, "episode_length": self.t}


def test_a_failed_episode_is_driven_again_at_the_retry_speed() -> None:
    from adaptdrive.taskcheck import drive_episode

    env = _FakeEnv()
    once = drive_episode(env, 3)
    assert once["end"] == "off_road" and once["first_end"] == "off_road" and once["idm_speed"] is None
    again = drive_episode(env, 3, speeds=(None, 20.0))
    assert again["end"] == "arrived" and again["first_end"] == "off_road" and again["idm_speed"] == 20.0
    assert again["map_seed"] == 43 and again["length"] == 150 and env.speeds == [None, None, 20.0]
    assert env.expert_speed_kmh is None  # left as it was


def test_a_family_row_counts_its_draws_and_maps() -> None:
    from adaptdrive.taskcheck import family_draws, summarise_family

    tasks = [DrivingTask(name=f"c{i}", horizon=900) for i in range(3)]
    assert family_draws(tasks, 5, seed=10) == [(0, 10), (1, 11), (2, 12), (0, 13), (1, 14)]
    eps = [{"end": "arrived", "first_end": "arrived", "success": True, "route_completion": 0.95, "length": 200,
            "seed": s, "map_seed": s, "blocks": "SC", "route_length_m": 160.0, "horizon": 320} for s in range(9)]
    eps.append({"end": "arrived", "first_end": "off_road", "success": True, "route_completion": 0.95, "length": 300,
                "seed": 9, "map_seed": 9, "blocks": "O", "route_length_m": 150.0, "horizon": 300})
    row = summarise_family("heldout", tasks, eps)
    assert row["feasible"] and row["feasible_fraction"] == 1.0 and row["first_try_success_rate"] == 0.9
    assert row["draws"] == 10 and row["maps"] == 10 and row["conditions"] == 3 and row["idm_steps_per_m"] == 2.0
    text = format_table([row])
    assert "family heldout: 100.0% of 10 draws feasible; 90.0% at the first speed" in text and "tasks feasible" not in text


@pytest.mark.metadrive
def _family_suite(tmp_path: Path) -> Path:
    """TINY with its seen group a family of 2 conditions on map seeds 100-199."""
    tasks = tmp_path / "fam.yaml"
    tasks.write_text(TINY.replace("seen:\n  - {name: plain-straight, map: {seed: 0}}",
                                  "seen:\n  family: {count: 2, base: {route: {kind: any}}, "
                                  "pool: {seeds: [100, 199]}}"))
    return tasks


def test_tasks_check_on_a_family(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    tasks = _family_suite(tmp_path)
    out_json = tmp_path / "check.json"
    assert main(["tasks", "check", str(tasks), "--groups", "seen", "--draws", "3", "--workers", "2",
                 "--observation", "state", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "family seen: 100.0% of 3 draws feasible" in out, out
    (row,) = json.loads(out_json.read_text())["tasks"]
    assert row["family"] and row["draws"] == 3 and row["conditions"] == 2
    assert [e["task"] for e in row["per_episode"]] == ["seen-000", "seen-001", "seen-000"]
    assert len({e["map_seed"] for e in row["per_episode"]}) == 3 and all(100 <= e["map_seed"] <= 199
                                                                         for e in row["per_episode"])


def test_tasks_check_eval_draws_bad_input_exits_2(capsys: pytest.CaptureFixture) -> None:
    assert main(["tasks", "check", "drawn", "--eval-draws", "0"]) == 2
    assert "--eval-draws = 0" in capsys.readouterr().err
    assert main(["tasks", "check", "drawn", "--eval-draws", "3", "--tasks", "seen-000"]) == 2
    assert "--eval-draws" in capsys.readouterr().err


@pytest.mark.metadrive
def test_tasks_check_on_the_evaluation_scenarios(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from adaptdrive.experiment import group_scenarios
    from adaptdrive.tasks import load_taskset

    tasks = _family_suite(tmp_path)
    out_json = tmp_path / "check.json"
    assert main(["tasks", "check", str(tasks), "--groups", "seen", "--eval-draws", "3", "--workers", "2",
                 "--observation", "state", "--json", str(out_json)]) == 0
    assert "3 evaluation scenario(s) per group" in capsys.readouterr().out
    (row,) = json.loads(out_json.read_text())["tasks"]
    scenarios, _ = group_scenarios(load_taskset(str(tasks)), "seen", 3)
    assert row["draws"] == 3 and [e["map_seed"] for e in row["per_episode"]] == [t.map.seed for t in scenarios]
