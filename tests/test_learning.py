"""Learning checks in seconds: meta-training makes one inner step adapt; test-time adaptation on ``point``.

The tiny task family is MAML's 2D navigation: goals on a circle (hidden from the observation, which
only shows the agent's position), reward = 10 x metres of progress toward the goal per step. A
pretrained policy averages the goals (mean direction ~0), so only adaptation solves a task.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from adaptdrive.config import AdaptConfig, InnerConfig, MetaConfig, ModelConfig, PretrainConfig
from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn import MetaLearner, PretrainLearner, adapt_on_task, build_networks, few_shot_returns, random_init
from adaptdrive.learn.adapt import adapt_streams
from adaptdrive.sampling.inline import EnvSlot, InlineSampler
from adaptdrive.tasks import DrivingTask, MapSpec, load_taskset

N_GOALS = 8


pytestmark = pytest.mark.usefixtures("one_thread")


class CircleNav(gym.Env):
    """Point agent at the origin; goal on the unit circle at angle 2 pi seed / 16; 8x8 position raster."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (1, 8, 8), np.uint8)
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        self.task: DrivingTask | None = None
        self.goal = np.zeros(2)
        self.pos = np.zeros(2)
        self.t, self.ret = 0, 0.0

    def set_task(self, task: DrivingTask) -> None:
        self.task = task
        a = 2 * math.pi * task.map.seed / (2 * N_GOALS)
        self.goal = np.array([math.cos(a), math.sin(a)])

    def _obs(self) -> np.ndarray:
        o = np.zeros((1, 8, 8), np.uint8)
        i, j = np.clip(((self.pos + 1.5) / 3.0 * 8).astype(int), 0, 7)
        o[0, j, i] = 255
        return o

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = self.np_random.normal(0, 0.05, 2)
        self.t, self.ret = 0, 0.0
        return self._obs(), {}

    def step(self, action):
        d0 = np.linalg.norm(self.goal - self.pos)
        self.pos = self.pos + 0.1 * np.clip(action, -1, 1)
        r = 10.0 * float(d0 - np.linalg.norm(self.goal - self.pos))
        self.t += 1
        self.ret += r
        info = {"episode_reward": self.ret, "episode_length": self.t, "success": False}
        return self._obs(), r, False, self.t >= self.task.horizon, info


class CircleSampler(InlineSampler):
    """The in-process sampler over :class:`CircleNav` envs."""

    def __init__(self, num_envs: int) -> None:
        self.num_envs = num_envs
        self.slots = [EnvSlot(CircleNav(), i) for i in range(num_envs)]


def circle_tasks(held_out: bool) -> list[DrivingTask]:
    """Seen goals at even multiples of 22.5 degrees, held-out ones halfway between them."""
    return [DrivingTask(name=f"goal-{2 * k + held_out}", map=MapSpec(seed=2 * k + int(held_out)), horizon=10)
            for k in range(N_GOALS)]


def test_meta_init_adapts_in_one_step_better_than_pretrained_and_random() -> None:
    envs = 4
    sampler = CircleSampler(N_GOALS * 8)
    nets = build_networks((1, 8, 8), ModelConfig(channels=[4], hidden=16), seed=0)
    inner = InnerConfig(alpha=0.3, omega=0.1, gamma=0.9, n_step=5, segment_steps=10, max_grad_norm=0.0)
    seen, held = circle_tasks(False), circle_tasks(True)
    meta = MetaLearner(nets, inner, MetaConfig(variant="second_order", beta=1e-2, critic_lr=1e-2, max_grad_norm=0),
                       seed=0, envs_per_task=envs)
    steps = 0
    for it in range(20):
        steps += meta.iteration(sampler, seen, seed=it).env_steps
    pre = PretrainLearner(nets, inner, PretrainConfig(lr=3e-3, critic_lr=1e-2, tasks_per_iteration=N_GOALS),
                          seed=0, envs_per_task=envs)
    pre_steps = 0
    it = 0
    while pre_steps < steps:  # the same env-step budget
        pre_steps += pre.iteration(sampler, seen, seed=it).env_steps
        it += 1
    res = {name: few_shot_returns(nets, th, ph, sampler, held, inner, 1, seed=123, envs_per_task=8, eval_segments=2)
           for name, (th, ph) in [("meta", meta.params()), ("pre", pre.params()), ("rand", random_init(nets, 1))]}
    print("returns after 0 and 1 inner steps on held-out goals:", res)
    # measured (seed 0, 1 thread): meta 5.87, pretrained 2.54, random 2.51 after one step (max ~10)
    assert res["meta"][1] > res["pre"][1] + 1.0
    assert res["meta"][1] > res["rand"][1] + 1.0
    assert res["meta"][1] > res["meta"][0] + 2.0  # the gain comes from the adaptation step


def test_meta_iteration_and_adaptation_on_the_point_backend() -> None:
    ts = load_taskset("point")
    cfg = EnvConfig(backend="point")
    sampler = InlineSampler(cfg, num_envs=4, seed=0)
    nets = build_networks(cfg.obs_shape, ModelConfig(channels=[4, 8], hidden=16), seed=0)
    inner = InnerConfig(segment_steps=15, n_step=5)
    for variant in ("second_order", "first_order", "head_only", "meta_sgd"):
        ml = MetaLearner(nets, inner, MetaConfig(variant=variant, dice=variant == "second_order"), seed=0)
        stats = ml.iteration(sampler, ts.seen[:2], seed=0)
        d = stats.as_dict()
        assert stats.env_steps == 2 * 2 * 15 and d["meta/rejected"] == 0.0
        assert np.isfinite(d["meta/loss"]) and np.isfinite(d["meta/grad_norm"])
    theta, phi = ml.params()
    episodes, updates = [], []
    adapt = AdaptConfig(steps=130, steps_per_update=20)
    r = adapt_on_task(nets, theta, phi, sampler, ts.unseen[0], inner, adapt, seed=0,
                      on_episode=episodes.append, on_update=updates.append)
    assert r.env_steps == 130 and r.updates == 7 and len(updates) == 7  # ceil(130 / 20) updates
    assert len(episodes) == 2  # horizon 60: episodes end at steps 60 and 120
    assert [e["env_steps"] for e in episodes] == [60, 120]
    assert [e["updates"] for e in episodes] == [2, 5] and [e["updates_at_start"] for e in episodes] == [0, 2]
    for key in ("task", "env_steps", "updates", "updates_at_start", "reward", "success", "collision", "off_road",
                "route_completion", "length", "mean_speed_kmh"):
        assert key in episodes[0], key
    assert any(not torch.equal(r.theta[k], theta[k]) for k in theta)
    r2 = adapt_on_task(nets, theta, phi, sampler, ts.unseen[0], inner, adapt, seed=0)
    assert [e["reward"] for e in r2.episodes] == [e["reward"] for e in episodes]  # reproducible from the seed
    r3 = adapt_on_task(nets, theta, phi, sampler, ts.unseen[0], inner,
                       AdaptConfig(steps=40, steps_per_update=20, optimizer="adam", lr=1e-3), seed=0)
    assert r3.updates == 2


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_test_time_trust_region_bounds_every_update_and_critic_lr_is_used(optimizer: str) -> None:
    ts = load_taskset("point")
    cfg = EnvConfig(backend="point")
    sampler = InlineSampler(cfg, num_envs=1, seed=0)
    nets = build_networks(cfg.obs_shape, ModelConfig(channels=[4, 8], hidden=16), seed=0)
    theta, phi = random_init(nets, 0)
    inner = InnerConfig(segment_steps=15, n_step=5, alpha=5.0)  # a step far too large on purpose
    big = AdaptConfig(steps=100, steps_per_update=20, optimizer=optimizer, lr=5.0)
    rows: list[dict] = []
    adapt_on_task(nets, theta, phi, sampler, ts.unseen[0], inner, dataclasses.replace(big, max_kl=1e-3), seed=0,
                  on_update=rows.append)
    assert len(rows) == 5
    assert all(r["kl"] <= 1e-3 for r in rows) and any(r["step_scale"] < 1.0 for r in rows)
    free: list[dict] = []
    adapt_on_task(nets, theta, phi, sampler, ts.unseen[0], inner, big, seed=0, on_update=free.append)
    assert "kl" not in free[0]
    # critic_lr replaces omega: with it 0-like the critic stays where it was
    r = adapt_on_task(nets, theta, phi, sampler, ts.unseen[0], inner,
                      dataclasses.replace(big, critic_lr=1e-12), seed=0)
    assert all(torch.allclose(r.phi[k], phi[k], atol=1e-9) for k in phi)


def test_mean_action_evaluations_at_update_counts_leave_the_stream_untouched() -> None:
    ts = load_taskset("point")
    cfg = EnvConfig(backend="point")
    nets = build_networks(cfg.obs_shape, ModelConfig(channels=[4, 8], hidden=16), seed=0)
    theta, phi = random_init(nets, 0)
    inner = InnerConfig(segment_steps=15, n_step=5)
    tasks = [dataclasses.replace(t, horizon=30) for t in ts.unseen[:2]]
    plain_cfg = AdaptConfig(steps=100, steps_per_update=20)
    plain = adapt_streams(nets, [(theta, phi)] * 2, InlineSampler(cfg, num_envs=2, seed=0), tasks, inner, plain_cfg,
                          seed=3)
    seen: list[tuple[int, dict]] = []
    with_eval = adapt_streams(nets, [(theta, phi)] * 2, InlineSampler(cfg, num_envs=2, seed=0), tasks, inner,
                              dataclasses.replace(plain_cfg, eval_at=[0, 1, 3, 50], eval_episodes=2), seed=3,
                              eval_sampler=InlineSampler(cfg, num_envs=2, seed=9),
                              on_eval=lambda i, row: seen.append((i, row)))
    for a, b in zip(plain, with_eval, strict=True):  # the streams are exactly the runs without evaluations
        assert a.episodes == b.episodes and a.updates == b.updates
        assert all(torch.equal(a.theta[k], b.theta[k]) for k in a.theta)
    for i, res in enumerate(with_eval):
        # 0, 1, 3 as listed; 50 is never reached in 5 updates: one final evaluation at 5 instead
        assert [r["updates"] for r in res.evaluations] == [0, 0, 1, 1, 3, 3, 5, 5]
        assert [r["final"] for r in res.evaluations][-2:] == [True, True]
        assert {r["task"] for r in res.evaluations} == {tasks[i].name}
        assert all(r["stream"] == i and "success" in r for r in res.evaluations)
    assert len(seen) == 16
    with pytest.raises(ConfigError, match="adapt.eval_at"):
        adapt_streams(nets, [(theta, phi)], InlineSampler(cfg, num_envs=1, seed=0), tasks[:1], inner,
                      dataclasses.replace(plain_cfg, eval_at=[0]), seed=0)
