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
