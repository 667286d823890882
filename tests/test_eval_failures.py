"""benchmarks/eval_failures.py: learners' evaluation episodes joined map by map with the reference driver's."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import eval_failures as ef  # noqa: E402


def _ep(map_seed: int, success: bool, **kw: object) -> dict:
    return {"kind": "eval-group", "group": "heldout", "env_steps": kw.pop("steps", 100), "map_seed": map_seed,
            "success": success, "route_completion": 0.95 if success else 0.3, **kw}


def test_join_counts_shared_failures_and_block_rates(tmp_path: Path) -> None:
    check = {"eval_draws": 3, "suite": "s", "tasks": [{"group": "heldout", "per_episode": [
        {"map_seed": 1, "end": "arrived", "blocks": "CX", "success": True, "route_completion": 0.95},
        {"map_seed": 2, "end": "arrived", "blocks": "C", "success": True, "route_completion": 0.95},
        {"map_seed": 3, "end": "off_road", "blocks": "O", "success": False, "route_completion": 0.4}]}]}
    ref = ef.reference_episodes(check)
    a = {1: _ep(1, False, off_road=True), 2: _ep(2, True), 3: _ep(3, True)}
    b = {1: _ep(1, False, collision=True), 2: _ep(2, False), 3: _ep(3, False)}
    s = ef.join(ref["heldout"], [a, b])
    assert s["maps"] == 3 and s["reference_success"] == pytest.approx(2 / 3)
    assert s["run_success"] == [pytest.approx(2 / 3), 0.0]
    assert s["failed_by_every_run_reference_arrived"] == 1 and s["failed_by_some_run_reference_arrived"] == 2
    assert s["reference_failed"] == 1 and s["reference_failed_runs_arrived"] == [1, 0]
    assert s["per_map"][0]["runs"] == ["off_road", "collision"] and s["per_map"][1]["runs"] == ["arrived", "other"]
    # C: maps 1 (2 failures) and 2 (1) of 2 runs each -> 3 / 4; X: map 1 only -> 2 / 2; O: map 3 -> 1 / 2
    assert s["block_failure_rate"] == {"C": {"maps": 2, "failure_rate": 0.75}, "O": {"maps": 1, "failure_rate": 0.5},
                                       "X": {"maps": 1, "failure_rate": 1.0}}


def test_run_episodes_takes_the_last_point_or_the_nearest(tmp_path: Path) -> None:
    m = tmp_path / "metrics.jsonl"
    recs = [_ep(1, False, steps=100), _ep(1, True, steps=200), _ep(1, True, steps=200, adapted=True),
            {"kind": "iteration", "env_steps": 300}]
    m.write_text("".join(json.dumps(r) + "\n" for r in recs))
    at, eps = ef.run_episodes(m)
    assert at == 200 and eps["heldout"][1]["success"]
    at, eps = ef.run_episodes(m, steps=120)
    assert at == 100 and not eps["heldout"][1]["success"]


def test_a_fresh_draw_check_is_refused() -> None:
    with pytest.raises(SystemExit, match="--eval-draws"):
        ef.reference_episodes({"tasks": []})
