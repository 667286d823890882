"""Scenario replay (prioritized level replay over seen scenarios): scores, probabilities, Pre-RL's use of it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from adaptdrive.config import InnerConfig, ModelConfig, PretrainConfig
from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn import PretrainLearner, build_networks
from adaptdrive.learn.replay import ScenarioReplay, failure_score, on_map
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.schema import from_dict
from adaptdrive.tasks import MapPool, load_taskset


def _pooled(n: int = 3):
    ts = load_taskset("point")
    return [dataclasses.replace(t, map=dataclasses.replace(t.map, pool=MapPool(seeds=[100, 199])),
                                route=dataclasses.replace(t.route, kind="any"), horizon=20) for t in ts.seen[:n]]


def test_failure_score_is_zero_on_arrival_and_the_route_left_otherwise() -> None:
    assert failure_score({"success": True, "route_completion": 0.3}) == 0.0
    assert failure_score({"success": False, "route_completion": 0.25}) == pytest.approx(0.75)
    assert failure_score({"success": False, "route_completion": 1.4}) == 0.0
    assert failure_score({"success": False}) == 1.0


def test_probabilities_follow_plr_rank_and_staleness_by_hand() -> None:
    r = ScenarioReplay(temperature=0.5, staleness=0.25)
    r.update([{"task": "a", "map_seed": 1, "route_completion": 0.9}], iteration=0)  # score 0.1, age 4
    r.update([{"task": "b", "map_seed": 2, "route_completion": 0.2}], iteration=2)  # score 0.8, age 2
    r.update([{"task": "c", "map_seed": 3, "success": True}], iteration=4)  # score 0, age 0
    p = r.probabilities(iteration=4)
    ranks = np.array([2.0, 1.0, 3.0])  # a, b, c (keys sorted)
    p_s = (1 / ranks) ** 2 / ((1 / ranks) ** 2).sum()
    p_c = np.array([4.0, 2.0, 0.0]) / 6.0
    assert p == pytest.approx(0.75 * p_s + 0.25 * p_c)
    assert p.sum() == pytest.approx(1.0)


def test_capacity_drops_the_stalest_and_the_state_round_trips() -> None:
    r = ScenarioReplay(capacity=2)
    for i, seed in enumerate((5, 6, 7)):
        r.update([{"task": "a", "map_seed": seed, "route_completion": 0.5}], iteration=i)
    assert r.keys() == [("a", 6), ("a", 7)]
    r2 = ScenarioReplay(capacity=2)
    r2.load_state_dict(r.state_dict())
    assert r2.scores == r.scores and r2.last == r.last


def test_draw_waits_for_four_scored_scenarios_per_replayed_segment() -> None:
    r = ScenarioReplay()
    r.update([{"task": "a", "map_seed": s, "route_completion": 0.0} for s in range(7)], iteration=0)
    assert r.draw(np.random.default_rng(0), 2, iteration=1) == []
    r.update([{"task": "a", "map_seed": 7, "route_completion": 0.0}], iteration=1)
    keys = r.draw(np.random.default_rng(0), 2, iteration=1)
    assert len(set(keys)) == 2


def test_on_map_cuts_the_pool_to_one_seed_and_refuses_seeds_outside_it() -> None:
    task = _pooled(1)[0]
    one = on_map(task, 150)
    assert one.map.pool.seeds == [150, 150] and one.name == task.name and task.map.pool.seeds == [100, 199]
    with pytest.raises(ConfigError, match="150|99"):
        on_map(task, 99)
    with pytest.raises(ConfigError, match="map pool"):
        on_map(load_taskset("point").seen[0], 0)


class _Recording(InlineSampler):
    def collect(self, act, tasks, steps, **kw):  # noqa: ANN001, ANN003, ANN201
        self.seen_tasks = list(tasks)
        return super().collect(act, tasks, steps, **kw)


def test_pretrain_replays_scored_seen_scenarios_on_their_maps_and_checkpoints_the_scores() -> None:
    tasks = _pooled(3)
    cfg = EnvConfig(backend="point", observation="state")
    nets = build_networks(cfg.obs_shape, ModelConfig(mlp_hidden=[16]), seed=0)
    pl = PretrainLearner(nets, InnerConfig(advantage="gae", segment_steps=40),
                         PretrainConfig(tasks_per_iteration=3, replay_fraction=0.34), seed=0, seen=tasks)
    sampler = _Recording(cfg, 2, seed=0)
    replays = []
    for i in range(6):
        scored = set(pl.replay.scores)
        # as the trainer does: each iteration gets a batch of the seen tasks, a replay draws from all of them
        d = pl.iteration(sampler, [tasks[i % 3]] * 3, seed=i).as_dict()
        one_map = [t for t in sampler.seen_tasks if t.map.pool.seeds[0] == t.map.pool.seeds[1]]
        assert d["replay/segments"] == len(one_map) and len(sampler.seen_tasks) == 3
        replays += [(t.name, t.map.pool.seeds[0], tasks[i % 3].name) for t in one_map]
        assert d["replay/segments"] == (1 if len(scored) >= 4 else 0)
        assert all((t.name, t.map.pool.seeds[0]) in scored for t in one_map)  # only what training scored
    sampler.close()
    assert any(name != batch for name, _, batch in replays)  # a replay may be any seen condition, not the batch's
    state = pl.state_dict()
    pl2 = PretrainLearner(nets, InnerConfig(advantage="gae", segment_steps=40),
                          PretrainConfig(tasks_per_iteration=3, replay_fraction=0.34), seed=1)
    pl2.load_state_dict(state)
    assert pl2.replay.scores == pl.replay.scores


def test_replay_off_keeps_no_state_and_refuses_pool_less_seen_tasks_when_on() -> None:
    cfg = EnvConfig(backend="point", observation="state")
    nets = build_networks(cfg.obs_shape, ModelConfig(mlp_hidden=[16]), seed=0)
    off = PretrainLearner(nets, InnerConfig(segment_steps=8), PretrainConfig(tasks_per_iteration=2), seed=0)
    assert off.replay is None and "replay" not in off.state_dict()
    on = PretrainLearner(nets, InnerConfig(segment_steps=8), PretrainConfig(tasks_per_iteration=2, replay_fraction=0.5))
    sampler = InlineSampler(cfg, 1, seed=0)
    with pytest.raises(ConfigError, match="pretrain.replay_fraction"):
        on.iteration(sampler, load_taskset("point").seen[:2], seed=0)
    sampler.close()
    with pytest.raises(ConfigError, match="replay_fraction"):
        from_dict(PretrainConfig, {"replay_fraction": 1.5}, "pretrain")
