"""``sampler.inference: worker``: each worker process runs the policy itself (point backend, state obs)."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import torch
from helpers import assert_same_segments

from adaptdrive.config import ModelConfig, SamplerConfig
from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn.policy import build_networks, make_act_fn, policy_mean_log_std
from adaptdrive.sampling.factory import make_sampler
from adaptdrive.sampling.workers import ProcessSampler
from adaptdrive.tasks import DrivingTask, load_taskset

pytestmark = pytest.mark.usefixtures("one_thread")

STATE = EnvConfig(backend="point", observation="state")


def _tasks(n: int = 3, horizon: int = 25) -> list[DrivingTask]:
    return [dataclasses.replace(t, horizon=horizon) for t in load_taskset("point").train_tasks[:n]]


def _nets():
    nets = build_networks(STATE.obs_shape, ModelConfig(mlp_hidden=[16]), seed=0)
    theta, _ = nets.init_params(0)
    with torch.no_grad():  # a policy whose mean moves the car, so episodes differ by observation
        theta["mu.weight"].normal_(0.0, 0.5, generator=torch.Generator().manual_seed(1))
    return nets, theta


def _close(a, b) -> None:
    """The same data up to float rounding of a one-row vs a batched forward pass."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.task == y.task and x.steps == y.steps
        for name in ("obs", "actions", "rewards", "last_obs"):
            np.testing.assert_allclose(getattr(x, name), getattr(y, name), atol=1e-4, err_msg=name)
        for name in ("terminated", "truncated"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
        assert x.final_obs.keys() == y.final_obs.keys()
        for key in ("logp", "mean"):
            np.testing.assert_allclose(x.extras[key], y.extras[key], atol=1e-4, err_msg=key)
        assert [e["task"] for e in x.episodes] == [e["task"] for e in y.episodes]


def test_mean_action_collections_equal_the_learner_side_ones() -> None:
    nets, theta = _nets()
    act = make_act_fn(nets, [theta] * 3, deterministic=True)
    with ProcessSampler(STATE, num_workers=2, seed=3) as learner_side, \
            ProcessSampler(STATE, num_workers=2, seed=3, inference="worker", rollout_chunk=7) as worker_side:
        # 6 pairs on 2 workers: each worker takes the pairs the lockstep waves give it, so seeded and
        # unseeded (the workers' own reset counters) collections and reset=False streams all agree
        for kwargs in (dict(seed=11), dict(seed=None), dict(seed=None, reset=False), dict(seed=4, reset=False),
                       dict(seed=[5, 6, 7])):  # one seed per task (the adaptation evaluator's fixed scenarios)
            want = learner_side.collect(act, _tasks(3, 200), 40, envs_per_task=2, **kwargs)
            got = worker_side.collect(act, _tasks(3, 200), 40, envs_per_task=2, **kwargs)
            _close(got, want)
        got = worker_side.collect(act, _tasks(3), 40, envs_per_task=2, seed=1)
        _close(got, learner_side.collect(act, _tasks(3), 40, envs_per_task=2, seed=1))
        assert sum(len(s.episodes) for s in got) >= 6  # episodes ended and restarted inside chunks
        assert worker_side.stats["act_s"] == 0.0 and worker_side.stats["env_steps"] == 240


def test_sampled_collections_are_reproducible_and_log_their_own_density() -> None:
    nets, theta = _nets()
    theta2 = {k: v.detach().clone() for k, v in theta.items()}
    with torch.no_grad():
        theta2["mu.bias"].fill_(0.5)
    act = make_act_fn(nets, [theta, theta2], generator=torch.Generator().manual_seed(0))
    with ProcessSampler(STATE, num_workers=2, seed=0, inference="worker", rollout_chunk=16) as s:
        a = s.collect(act, _tasks(2), 30, envs_per_task=2, seed=5)
        b = s.collect(act, _tasks(2), 30, envs_per_task=2, seed=5)
        c = s.collect(act, _tasks(2), 30, envs_per_task=2, seed=6)
    assert_same_segments(a, b)
    assert not np.array_equal(a[0].actions, c[0].actions)
    for seg, th in zip(a, (theta, theta2), strict=True):  # each task acted with its own theta
        obs = torch.as_tensor(seg.obs.reshape(-1, *STATE.obs_shape))
        mu, log_std = policy_mean_log_std(nets, th, obs)
        acts = torch.as_tensor(seg.actions.reshape(-1, 2))
        want = torch.distributions.Normal(mu, log_std.exp()).log_prob(acts).sum(-1)
        np.testing.assert_allclose(seg.extras["logp"].reshape(-1), want.detach().numpy(), atol=1e-4)
        np.testing.assert_allclose(seg.extras["mean"].reshape(-1, 2), mu.detach().numpy(), atol=1e-5)


def test_a_worker_fault_mid_rollout_gives_the_clean_data() -> None:
    nets, theta = _nets()
    act = make_act_fn(nets, [theta] * 2, generator=torch.Generator().manual_seed(0))
    with ProcessSampler(STATE, num_workers=2, seed=0, inference="worker", rollout_chunk=8) as s:
        clean = s.collect(act, _tasks(2), 30, seed=4)
        s._debug(1, "raise", after_steps=13)  # inside the worker's second chunk
        assert_same_segments(s.collect(act, _tasks(2), 30, seed=4), clean)
        assert s.restarts == 1


def test_other_act_functions_run_in_the_learner_and_bad_settings_are_refused() -> None:
    def plain(obs: np.ndarray, task_ids: np.ndarray):
        return np.zeros((len(obs), 2), np.float32), {}

    with ProcessSampler(STATE, num_workers=1, seed=0, inference="worker") as s:
        assert s.collect(plain, _tasks(1), 5)[0].steps == 5  # no worker_policy: learner-side
    pickle.loads(pickle.dumps(make_act_fn(*(_n := _nets())[:1], [_n[1]]).worker_policy))
    with pytest.raises(ConfigError, match="sampler.inference"):
        ProcessSampler(STATE, num_workers=1, inference="gpu")
    with pytest.raises(ConfigError, match="sampler.inference"):
        make_sampler(STATE, SamplerConfig(kind="process", num_workers=1, inference="gpu"), 0)


def test_which_worker_runs_which_pair() -> None:
    from adaptdrive.sampling.workers import _own_queues, _Pair, _take

    a, b, c, d = _tasks(4)
    pairs = [_Pair(ti, 0) for ti in range(4)]
    layout = lambda qs: [[(p.ti, p.k) for p in q] for q in qs]  # noqa: E731
    default = [[(0, 0), (2, 0)], [(1, 0), (3, 0)]]
    # unseeded, or a reset=False stream layout with a task twice: pair j on slot j mod N
    assert layout(_own_queues(pairs, [a, b, c, d], [d, c], reset=False, seeded=False)) == default
    twice = [_Pair(0, 0), _Pair(1, 0), _Pair(2, 0)]
    assert layout(_own_queues(twice, [a, a, b], [b, a], reset=False, seeded=True)) == [[(0, 0), (2, 0)], [(1, 0)]]
    # a seeded reset=False collection of distinct tasks: each slot first continues the task its env holds
    got = layout(_own_queues(pairs, [a, b, c, d], [d, c], reset=False, seeded=True))
    assert got == [[(3, 0), (0, 0)], [(2, 0), (1, 0)]]
    assert [len(q) for q in got] == [len(q) for q in default]  # loads as j mod N
    # the shared queue of a seeded reset=True collection: a free worker takes its env's task first
    from collections import deque

    queue = deque(pairs)
    assert _take(queue, [a, b, c, d], c).ti == 2 and _take(queue, [a, b, c, d], None).ti == 0
    assert [p.ti for p in queue] == [1, 3]


def test_a_seeded_collection_does_not_depend_on_which_worker_took_a_pair() -> None:
    nets, theta = _nets()
    act = make_act_fn(nets, [theta] * 3, generator=torch.Generator().manual_seed(0))
    tasks = _tasks(3)
    with ProcessSampler(STATE, num_workers=2, seed=0, inference="worker", rollout_chunk=8) as s:
        first = s.collect(act, tasks, 30, seed=9)
        s.collect(act, tasks[::-1], 30, seed=1)  # the workers' envs now hold other tasks
        again = s.collect(act, tasks, 30, seed=9)
        assert s.stats["task_switches"] <= 1  # a free worker took a pair of the task its env holds
    assert_same_segments(first, again)


def test_held_out_evaluation_rounds_continue_their_episodes_in_the_acting_workers() -> None:
    from adaptdrive.learn.evaluate import evaluate_episodes
    from adaptdrive.tasks import distinct_draws, expand_family

    nets, theta = _nets()
    tasks, _ = expand_family("heldout", {"count": 2, "base": {"horizon": 80, "route": {"length": 15}},
                                          "pool": {"seeds": [0, 99]}})
    scenarios = distinct_draws(tasks, 5, seed=2)
    make = lambda ix: make_act_fn(nets, [theta] * len(ix), deterministic=True)  # noqa: E731
    with ProcessSampler(STATE, num_workers=2, seed=3) as learner_side, \
            ProcessSampler(STATE, num_workers=2, seed=3, inference="worker", rollout_chunk=5) as worker_side:
        want = evaluate_episodes(make, learner_side, scenarios, seed=1, chunk=9)
        got = evaluate_episodes(make, worker_side, scenarios, seed=1, chunk=9)
    assert [(r["episode"], r["map_seed"], r["length"], r["success"]) for r in got] == \
        [(r["episode"], r["map_seed"], r["length"], r["success"]) for r in want]
    assert all(r["length"] for r in got)
