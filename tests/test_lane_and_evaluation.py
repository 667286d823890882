"""Lane discipline in the episode metrics, the per-step lane charge, and evaluation on distinct maps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from adaptdrive.envs.base import CLEAN_MAX_OVER_CENTRE, EnvConfig, EpisodeTracker, StepEvents
from adaptdrive.envs.reward import TERMS, RewardWeights, reward
from adaptdrive.learn.evaluate import evaluate_episodes, group_summary, proportion_interval, summarise
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.sampling.workers import ProcessSampler
from adaptdrive.tasks import distinct_draws, expand_family, load_taskset

POINT = EnvConfig(backend="point", observation="state")


def _drive(tracker: EpisodeTracker, overlaps: list[tuple[float, float]], arrive: bool) -> dict:
    tracker.reset(StepEvents(distance_to_target=100.0))
    info: dict = {}
    for i, (opp, side) in enumerate(overlaps):
        last = arrive and i == len(overlaps) - 1
        _, info = tracker.step(StepEvents(distance_to_target=99.0 - i, speed_kmh=20.0, opposite_overlap=opp,
                                          sidewalk_overlap=side, arrived=last, route_completion=1.0 if last else 0.5))
    return info


def test_lane_fractions_count_steps_in_the_opposite_lane_on_the_line_and_on_the_sidewalk() -> None:
    t = EpisodeTracker(RewardWeights())
    info = _drive(t, [(0.0, 0.0)] * 14 + [(0.5, 0.0)] * 3 + [(1.0, 0.5)] * 2 + [(0.0, 1.0)], arrive=True)
    assert info["opposite_lane_fraction"] == pytest.approx(2 / 20) and info["centre_line_fraction"] == pytest.approx(3 / 20)
    assert info["sidewalk_fraction"] == pytest.approx(3 / 20)
    assert info["success"] and not info["clean_success"]  # 25 % of the steps over the centre line
    clean = _drive(EpisodeTracker(RewardWeights()), [(0.0, 0.0)] * 19 + [(0.5, 0.0)], arrive=True)
    assert clean["centre_line_fraction"] == pytest.approx(CLEAN_MAX_OVER_CENTRE) and clean["clean_success"]
    assert not _drive(EpisodeTracker(RewardWeights()), [(0.0, 0.0)] * 20, arrive=False)["clean_success"]
    again = t.reset(StepEvents())  # a new episode starts from zero
    assert again["opposite_lane_fraction"] == 0.0 and again["clean_success"] is False


def test_the_per_step_lane_charge_is_off_by_default_and_charges_every_step_when_on() -> None:
    prev = StepEvents(distance_to_target=50.0, opposite_overlap=0.5, sidewalk_overlap=1.0)
    cur = StepEvents(distance_to_target=49.0, opposite_overlap=0.5, sidewalk_overlap=1.0)
    r, terms = reward(prev, cur, RewardWeights())
    assert set(terms) == set(TERMS) and terms["opposite_step"] == terms["sidewalk_step"] == 0.0
    paper = sum(terms[k] for k in TERMS if not k.endswith("_step"))
    assert r == paper  # bit for bit: the charge adds -0.0
    r2, terms2 = reward(prev, cur, RewardWeights(opposite_step=0.2, sidewalk_step=0.1))
    assert terms2["opposite_step"] == pytest.approx(-0.1) and terms2["sidewalk_step"] == pytest.approx(-0.1)
    assert terms2["opposite"] == 0.0  # the paper's term charges only an increase
    assert r2 == pytest.approx(r - 0.2)


def test_summaries_report_lane_discipline_and_intervals() -> None:
    rows = [{"success": True, "clean_success": True, "opposite_lane_fraction": 0.0, "centre_line_fraction": 0.01,
             "sidewalk_fraction": 0.0, "reward": 1.0, "map_seed": 3},
            {"success": True, "clean_success": False, "opposite_lane_fraction": 0.2, "centre_line_fraction": 0.1,
             "sidewalk_fraction": 0.05, "reward": 2.0, "map_seed": 4}]
    s = group_summary(rows)
    assert s["clean_success_rate"] == 0.5 and s["success_rate"] == 1.0 and s["maps"] == 2
    assert s["opposite_lane_fraction"] == pytest.approx(0.1) and s["success_interval"][1] == 1.0
    assert "clean_success_rate" not in summarise([{"success": True, "reward": 1.0}])  # rows from before lane metrics
    lo, hi = proportion_interval(90, 100)
    assert 0.82 < lo < 0.83 and 0.94 < hi < 0.95
    assert proportion_interval(0, 0) == (0.0, 1.0)


def _family(n: int = 3) -> list:
    tasks, _ = expand_family("heldout", {"count": n, "seed": 4, "base": {"horizon": 60, "route": {"length": 15}},
                                          "ranges": {"vehicle.engine_force": [600, 1000]}, "pool": {"seeds": [0, 99]}})
    return tasks


def test_distinct_draws_give_every_episode_its_own_map() -> None:
    tasks = _family()
    a = distinct_draws(tasks, 60, seed=3)
    assert a == distinct_draws(tasks, 60, seed=3) and a != distinct_draws(tasks, 60, seed=4)
    assert len({t.map.seed for t in a}) == 60 and all(t.map.pool is None for t in a)
    assert [t.name for t in a[:4]] == ["heldout-000", "heldout-001", "heldout-002", "heldout-000"]
    assert len({t.map.seed for t in distinct_draws(tasks, 120, seed=3)}) == 100  # the pool holds 100 maps
    fixed = load_taskset("point").seen[:2]
    assert distinct_draws(fixed, 4, seed=0) == [fixed[0], fixed[1], fixed[0], fixed[1]]


def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict]:
    """A deterministic actor that reaches some targets and misses others."""
    return np.stack([np.sin(obs[:, 0] * 7 + task_ids), np.full(len(obs), 0.8)], 1).astype(np.float32), {}


def test_evaluate_episodes_drives_each_scenario_once_whatever_the_sampler() -> None:
    scenarios = distinct_draws(_family(), 7, seed=1)
    want = evaluate_episodes(lambda ix: act, InlineSampler(POINT, num_envs=2, seed=0), scenarios, seed=5, chunk=16)
    assert [r["episode"] for r in want] == list(range(7)) and all(r["length"] and r["length"] <= 60 for r in want)
    assert [r["map_seed"] for r in want] == [t.map.seed for t in scenarios]
    with ProcessSampler(POINT, num_workers=2, seed=1) as s:  # the same width: the same rounds, the same seeds
        s.collect(act, scenarios[3:], 25, seed=9)  # its envs hold other scenarios
        assert evaluate_episodes(lambda ix: act, s, scenarios, seed=5, chunk=7) == want
    # each row is the first episode of its scenario driven without a break, whatever the chunks
    whole = evaluate_episodes(lambda ix: act, InlineSampler(POINT, num_envs=2, seed=0), scenarios, seed=5, chunk=1000)
    assert whole == want


def test_evaluate_episodes_costs_the_longest_episode_of_a_round_not_the_horizon() -> None:
    scenarios = [dataclasses.replace(t, horizon=5000) for t in distinct_draws(_family(), 4, seed=1)]
    steps: list[int] = []

    class Counting(InlineSampler):
        def collect(self, *a, **k):  # noqa: ANN002, ANN003, ANN202
            segs = super().collect(*a, **k)
            steps.append(segs[0].steps * len(segs))
            return segs

    rows = evaluate_episodes(lambda ix: act, Counting(POINT, num_envs=2, seed=0), scenarios, seed=5, chunk=32)
    longest = [max(rows[i]["length"], rows[i + 1]["length"]) for i in (0, 2)]
    assert sum(steps) <= 2 * sum(-(-n // 32) * 32 for n in longest) < 2 * 2 * 5000
