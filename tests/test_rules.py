"""The update rules (learn/rules.py), per-batch streams, env-step evaluations and the selection on validation.

Hand computations use a tiny MLP whose forward pass is written out here (tanh layer, tanh-bounded
Gaussian mean, linear value) and the n-step TD errors of eq. 6 written out per step, independent
of the project's own functions.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from adaptdrive.config import AdaptConfig, InnerConfig, ModelConfig, PretrainConfig, load_config
from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import ConfigError, UserError
from adaptdrive.learn.adapt import adapt_streams
from adaptdrive.learn.baselines import PretrainLearner
from adaptdrive.learn.inner import segment_tensors
from adaptdrive.learn.policy import Networks, build_networks
from adaptdrive.learn.rules import NNControllerRule, PPORule, make_rule
from adaptdrive.sampling.base import Segment, join_in_time, reset_seed
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.tasks import load_taskset

GAMMA, N = 0.9, 2
INNER = InnerConfig(gamma=GAMMA, n_step=N, normalize_delta=False, max_grad_norm=0.0, entropy_coef=0.0)


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    yield


def tiny() -> tuple[Any, dict, dict, Segment]:
    """Networks with one hidden layer of 3, and a 4-step segment whose episode terminates at step 1."""
    cfg = EnvConfig(backend="point", observation="state")
    nets = build_networks(cfg.obs_shape, ModelConfig(mlp_hidden=[3], init_log_std=-0.7), seed=0)
    theta, phi = nets.init_params(3)
    rng = np.random.default_rng(0)
    T = 4
    seg = Segment(task=load_taskset("point").seen[0], obs=rng.uniform(0, 1, (T, 1, 5)).astype(np.float32),
                  actions=rng.normal(0, 0.5, (T, 1, 2)).astype(np.float32),
                  rewards=np.array([[1.0], [-0.5], [2.0], [0.25]], np.float32),
                  terminated=np.array([[False], [True], [False], [False]]),
                  truncated=np.zeros((T, 1), bool), last_obs=rng.uniform(0, 1, (1, 5)).astype(np.float32))
    return nets, theta, phi, seg


def hand_value(phi: dict, s: torch.Tensor) -> torch.Tensor:
    h = torch.tanh(s @ phi["encoder.net.0.weight"].T + phi["encoder.net.0.bias"])
    return (h @ phi["v.weight"].T + phi["v.bias"]).squeeze(-1)


def hand_log_prob(theta: dict, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    h = torch.tanh(s @ theta["encoder.net.0.weight"].T + theta["encoder.net.0.bias"])
    mu = torch.tanh(h @ theta["mu.weight"].T + theta["mu.bias"])
    log_std = torch.clamp(theta["log_std"], min=-3.0)
    return (-0.5 * ((a - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def hand_gradients(theta: dict, phi: dict, seg: Segment) -> tuple[dict, dict]:
    """grad_theta J (eq. 7-8) and grad_phi L_V (eq. 5-6) on the segment, with eq. 6 written out per step."""
    th = {k: v.detach().clone().requires_grad_(True) for k, v in theta.items()}
    ph = {k: v.detach().clone().requires_grad_(True) for k, v in phi.items()}
    s = torch.as_tensor(seg.obs[:, 0])
    v = hand_value(ph, s)
    vl = hand_value(ph, torch.as_tensor(seg.last_obs))[0].detach()
    r = [float(x) for x in seg.rewards[:, 0]]
    vd = v.detach()
    g = GAMMA
    targets = torch.stack([
        torch.tensor(r[0] + g * r[1]),  # terminated at step 1: no bootstrap
        torch.tensor(r[1]),
        r[2] + g * r[3] + g * g * vl,  # n = 2 steps, then V(last_obs) (the segment's end)
        r[3] + g * vl,  # the segment ends: a 1-step return
    ])
    delta = targets - v
    critic = 0.5 * (delta ** 2).mean()
    objective = (hand_log_prob(th, s, torch.as_tensor(seg.actions[:, 0])) * delta.detach()).mean()
    del vd
    g_phi = dict(zip(ph, torch.autograd.grad(critic, list(ph.values())), strict=True))
    g_theta = dict(zip(th, torch.autograd.grad(objective, list(th.values())), strict=True))
    return g_theta, g_phi


def test_nn_controller_sgd_step_is_eq_5_to_8_by_hand() -> None:
    nets, theta, phi, seg = tiny()
    alpha, omega = 0.3, 0.2
    rule = NNControllerRule(nets, theta, phi, INNER, AdaptConfig(), lr=alpha, critic_lr=omega)
    info = rule.update(segment_tensors(seg, nets))
    g_theta, g_phi = hand_gradients(theta, phi, seg)
    assert info is not None
    for k in theta:
        torch.testing.assert_close(rule.theta[k].detach(), theta[k] + alpha * g_theta[k], rtol=1e-5, atol=1e-6)
    for k in phi:
        torch.testing.assert_close(rule.phi[k].detach(), phi[k] - omega * g_phi[k], rtol=1e-5, atol=1e-6)
    assert any(float(g.abs().max()) > 1e-3 for g in g_theta.values())  # the step is not trivially zero


def _first_adam_step(p: torch.Tensor, g: torch.Tensor, lr: float) -> torch.Tensor:
    """Adam's first step from a fresh state on gradient g of a loss: p - lr * g / (|g| + eps)."""
    return p - lr * g / (g.abs() + 1e-8)


@pytest.mark.parametrize("rule_name", ["nn-controller", "ppo"])
def test_adam_rules_first_step_by_hand(rule_name: str) -> None:
    """nn-controller with Adam, and ppo with 1 epoch of 1 minibatch (ratio 1: eq. 7's gradient), one Adam step."""
    nets, theta, phi, seg = tiny()
    lr, critic_lr = 1e-3, 3e-3
    cfg = AdaptConfig(rule=rule_name, optimizer="adam", lr=lr, critic_lr=critic_lr, epochs=1, minibatches=1)
    rule = make_rule(nets, theta, phi, INNER, cfg, seed=0)
    assert isinstance(rule, PPORule if rule_name == "ppo" else NNControllerRule)
    assert rule.update(segment_tensors(seg, nets)) is not None
    g_theta, g_phi = hand_gradients(theta, phi, seg)
    for k in theta:  # descent on L_V - J: the policy gradient of the loss is -grad J
        torch.testing.assert_close(rule.theta[k].detach(), _first_adam_step(theta[k], -g_theta[k], lr),
                                   rtol=1e-4, atol=1e-6)
    for k in phi:
        torch.testing.assert_close(rule.phi[k].detach(), _first_adam_step(phi[k], g_phi[k], critic_lr),
                                   rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("cfg", [
    AdaptConfig(),
    AdaptConfig(optimizer="adam"),
    AdaptConfig(max_kl=0.01),
    AdaptConfig(rule="ppo", lr=1.0, critic_lr=1.0, epochs=3, minibatches=2, max_kl=0.01),
    AdaptConfig(rule="ppo", lr=1.0, critic_lr=1.0, epochs=3, minibatches=2, anchor_kl=0.01),
], ids=["sgd", "adam", "sgd-kl", "ppo-kl", "ppo-anchor"])
def test_a_zero_step_size_leaves_the_parameters_bit_identical(cfg: AdaptConfig) -> None:
    nets, theta, phi, seg = tiny()
    cls = PPORule if cfg.rule == "ppo" else NNControllerRule
    rule = cls(nets, theta, phi, INNER, cfg, lr=0.0, critic_lr=0.0)
    for _ in range(3):
        assert rule.update(segment_tensors(seg, nets)) is not None
    assert all(torch.equal(rule.theta[k].detach(), theta[k]) for k in theta)
    assert all(torch.equal(rule.phi[k].detach(), phi[k]) for k in phi)


def test_the_none_rule_moves_nothing_counts_its_steps_and_is_a_grid_entry() -> None:
    nets, theta, phi, seg = tiny()
    rule = make_rule(nets, theta, phi, INNER, AdaptConfig(rule="none", lr=1.0, critic_lr=1.0))
    for _ in range(3):
        assert rule.update(segment_tensors(seg, nets)) == {"policy_step": 0.0}
    assert rule.env_steps == 3 * seg.obs.shape[0]
    assert all(torch.equal(rule.theta[k].detach(), theta[k]) for k in theta)
    assert all(torch.equal(rule.phi[k].detach(), phi[k]) for k in phi)
    cfg = load_config(None, ["adapt.select={grid: {none: {rule: none, steps_per_update: 2000}, "
                             "ppo: {rule: ppo, lr: 1.0e-4, critic_lr: 3.0e-4}}}"])
    assert cfg.adapt.with_rule(cfg.adapt.select.grid["none"]).rule == "none"
    with pytest.raises(ConfigError, match="adapt.rule"):
        load_config(None, ["adapt.rule=frozen"])


def test_ppo_kl_early_stop_trust_region_and_critic_warmup() -> None:
    nets, theta, phi, seg = tiny()
    b = segment_tensors(seg, nets)
    # a tiny target KL: the second epoch's first minibatch is past 1.5 x target, so only one step is taken
    one = PPORule(nets, theta, phi, INNER, AdaptConfig(rule="ppo", epochs=1, minibatches=1), lr=0.05, critic_lr=0.05)
    stop = PPORule(nets, theta, phi, INNER, AdaptConfig(rule="ppo", epochs=5, minibatches=1, target_kl=1e-9),
                   lr=0.05, critic_lr=0.05)
    one.update(b)
    info = stop.update(b)
    assert info is not None and info["train/kl_stopped"] == 1.0
    assert all(torch.equal(one.theta[k], stop.theta[k]) for k in theta)
    # the trust region bounds the batch's whole policy step
    big = PPORule(nets, theta, phi, INNER, AdaptConfig(rule="ppo", epochs=4, minibatches=2, max_kl=1e-4),
                  lr=0.3, critic_lr=0.05)
    info = big.update(b)
    assert info is not None and info["kl"] <= 1e-4 and info["step_scale"] < 1.0
    # the critic warm-up: the first 4 env steps (one batch) move only the critic
    for cls, extra in ((PPORule, {"rule": "ppo"}), (NNControllerRule, {})):
        warm = cls(nets, theta, phi, INNER, AdaptConfig(critic_warmup_steps=4, **extra), lr=0.05, critic_lr=0.05)
        warm.update(b)
        assert all(torch.equal(warm.theta[k].detach(), theta[k]) for k in theta)
        assert any(not torch.equal(warm.phi[k].detach(), phi[k]) for k in phi)
        warm.update(b)
        assert any(not torch.equal(warm.theta[k].detach(), theta[k]) for k in theta)


def test_rule_settings_are_refused_with_the_field_named() -> None:
    nets, theta, phi, _ = tiny()
    with pytest.raises(ConfigError, match="adapt.lr"):
        make_rule(nets, theta, phi, INNER, AdaptConfig(rule="ppo"))
    with pytest.raises(ConfigError, match="adapt.optimizer_state"):
        make_rule(nets, theta, phi, INNER, AdaptConfig(optimizer="adam", optimizer_state="checkpoint"))
    with pytest.raises(ConfigError, match="adapt.method_rules.pre.lrr"):
        load_config(overrides=["adapt.method_rules={pre: {lrr: 1}}"])
    with pytest.raises(ConfigError, match="adapt.method_rules.pre-x"):
        load_config(overrides=["adapt.method_rules={pre-x: {lr: 1}}"])
    with pytest.raises(ConfigError, match="adapt.eval_steps"):
        load_config(overrides=["adapt.eval_steps=[0]", "adapt.eval_at=[0]"])
    cfg = load_config(overrides=["adapt.method_rules={pre-ft: {lr: 1.0e-4, critic_lr: 3.0e-4}}"]).adapt
    assert cfg.for_method("pre-ft").rule == "ppo" and cfg.for_method("pre-ft").lr == 1e-4
    assert cfg.for_method("pre") is cfg


def test_adam_state_from_a_checkpoint_is_loaded_at_the_chosen_step_size() -> None:
    nets, theta, phi, seg = tiny()
    donor = PPORule(nets, theta, phi, INNER, AdaptConfig(rule="ppo", epochs=1, minibatches=1), lr=1e-3,
                    critic_lr=1e-3)
    donor.update(segment_tensors(seg, nets))
    state = (donor.opts[0].state_dict(), donor.opts[1].state_dict())
    cfg = AdaptConfig(rule="ppo", lr=2e-5, critic_lr=4e-5, optimizer_state="checkpoint")
    rule = make_rule(nets, theta, phi, INNER, cfg, opt_state=state)
    assert rule.opts[0].param_groups[0]["lr"] == 2e-5 and rule.opts[1].param_groups[0]["lr"] == 4e-5
    assert int(rule.opts[0].state_dict()["state"][0]["step"]) == 1  # the checkpoint's moments came along


# ---------------------------------------------------------------------------- Pre-RL before vs after
def _reference_one_step(self: PretrainLearner, batches: list) -> dict:
    """Pre-RL's single actor-critic step as it was before learn/rules.py (commit 34f6994)."""
    from adaptdrive.learn.inner import actor_critic_losses

    self._zero_grad()
    pl_sum, cl_sum = 0.0, 0.0
    for b in batches:
        loss = actor_critic_losses(self.nets, self.theta, self.phi, b, self.inner)
        ((loss.critic - loss.objective) / len(batches)).backward()
        pl_sum += float(-loss.objective.detach())
        cl_sum += float(loss.critic.detach())
    return self._step(pl_sum / len(batches), cl_sum / len(batches))


def _reference_epochs(self: PretrainLearner, flat: Any) -> dict:
    """Pre-RL's PPO-style epochs as they were before learn/rules.py (commit 34f6994)."""
    from adaptdrive.learn.inner import critic_loss, policy_objective
    from adaptdrive.learn.policy import values

    cfg = self.pretrain
    out: dict = {}
    kls, clipped = [], []
    for _ in range(cfg.epochs):
        perm = torch.randperm(flat.rows, generator=self.generator, device=flat.adv.device)
        for idx in torch.chunk(perm, cfg.minibatches):
            self._zero_grad()
            v = values(self.nets, self.phi, flat.obs[idx], self.theta)
            cl = critic_loss(flat.targets[idx] - v)
            obj, logp = policy_objective(self.nets, self.theta, flat.obs[idx], flat.actions[idx], flat.adv[idx],
                                         self.inner.entropy_coef, flat.old_logp[idx], cfg.clip_ratio)
            (cl - obj).backward()
            with torch.no_grad():
                log_ratio = logp.detach() - flat.old_logp[idx]
                kls.append(float(((log_ratio.exp() - 1) - log_ratio).mean()))
                clipped.append(float(((log_ratio.exp() - 1).abs() > cfg.clip_ratio).float().mean()))
            out = self._step(float(-obj.detach()), float(cl.detach()))
    out["train/approx_kl"] = float(np.mean(kls))
    out["train/clip_fraction"] = float(np.mean(clipped))
    return out


@pytest.mark.parametrize("pc", [PretrainConfig(tasks_per_iteration=2),
                                PretrainConfig(tasks_per_iteration=2, epochs=3, minibatches=4, lr_schedule="linear")],
                         ids=["one-step", "epochs"])
def test_pretraining_is_bit_identical_to_before_the_rules_module(pc: PretrainConfig, monkeypatch) -> None:
    cfg = EnvConfig(backend="point", observation="state")
    nets = build_networks(cfg.obs_shape, ModelConfig(mlp_hidden=[16, 16]), seed=0)
    inner = InnerConfig(segment_steps=15, n_step=5, advantage="gae", entropy_coef=0.01)
    seen = load_taskset("point").seen

    def train(reference: bool) -> tuple[dict, list]:
        pl = PretrainLearner(nets, inner, pc, seed=1)
        if reference:
            monkeypatch.setattr(pl, "_one_step", _reference_one_step.__get__(pl))
            monkeypatch.setattr(pl, "_epochs", _reference_epochs.__get__(pl))
        sampler = InlineSampler(cfg, num_envs=2, seed=0)
        vals = []
        for it in range(3):
            pl.set_progress(it / 5)
            d = pl.iteration(sampler, seen, seed=it).as_dict()
            vals.append({k: v for k, v in d.items() if not k.startswith("time/")})
        return pl.state_dict(), vals

    new, new_vals = train(False)
    ref, ref_vals = train(True)
    assert new_vals == ref_vals
    for part in ("theta", "phi"):
        assert all(torch.equal(new[part][k], ref[part][k]) for k in new[part])
    for opt in ("opt_theta", "opt_phi"):
        for i, st in new[opt]["state"].items():
            assert all(torch.equal(st[k], ref[opt]["state"][i][k]) for k in ("exp_avg", "exp_avg_sq"))
    assert any(not torch.equal(new["theta"][k], nets.init_params(1)[0][k]) for k in new["theta"])  # it learned


# ---------------------------------------------------------------------------- streams
def point_setup(n_envs: int = 2) -> tuple[Any, Any, dict, dict, list]:
    cfg = EnvConfig(backend="point", observation="state")
    nets = build_networks(cfg.obs_shape, ModelConfig(mlp_hidden=[16]), seed=0)
    theta, phi = nets.init_params(0)
    tasks = [dataclasses.replace(t, horizon=30) for t in load_taskset("point").unseen[:n_envs]]
    return cfg, nets, theta, phi, tasks


class Recorder:
    """A sampler that records the tasks and seeds of every collection it runs."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.num_envs, self.calls = inner, inner.num_envs, []

    def collect(self, act: Any, tasks: Any, steps: int, envs_per_task: int = 1, reset: bool = True,
                seed: Any = None) -> Any:
        self.calls.append({"tasks": [t.name for t in tasks], "steps": steps, "seed": seed})
        return self.inner.collect(act, tasks, steps, envs_per_task=envs_per_task, reset=reset, seed=seed)

    def close(self) -> None:
        self.inner.close()


def test_streams_update_per_batch_of_their_own_size_and_evaluate_in_env_steps() -> None:
    cfg, nets, theta, phi, tasks = point_setup()
    inner = InnerConfig(segment_steps=15, n_step=5)
    adapt = AdaptConfig(steps=120, eval_steps=[0, 40, 100], eval_episodes=3)
    rules = [dataclasses.replace(adapt, steps_per_update=20),
             dataclasses.replace(adapt, rule="ppo", steps_per_update=60, lr=1e-3, critic_lr=1e-3, epochs=2,
                                 minibatches=2)]
    ev = Recorder(InlineSampler(cfg, num_envs=2, seed=9))
    stream = Recorder(InlineSampler(cfg, num_envs=2, seed=0))
    res = adapt_streams(nets, [(theta, phi)] * 2, stream, tasks, inner, adapt, seed=1, rules=rules,
                        eval_sampler=ev)
    assert {c["steps"] for c in stream.calls} == {20}  # the gcd of the batch sizes
    assert [r["env_steps"] for r in res[0].updates_log] == [20, 40, 60, 80, 100, 120]
    assert [r["env_steps"] for r in res[1].updates_log] == [60, 120]
    assert res[1].updates == 2 and any(not torch.equal(res[1].theta[k], theta[k]) for k in theta)
    for r in res:
        assert [e["at_steps"] for e in r.evaluations] == [0] * 3 + [40] * 3 + [100] * 3
        assert [e["env_steps"] for e in r.evaluations][3::3] == [40, 100]
    # 3 episodes per stream and point, each in its own env with its own reset seed; the same ones at
    # every point (adapt.eval_scenarios: fixed, the default)
    assert [len(c["tasks"]) for c in ev.calls] == [6, 6, 6]
    assert len({tuple(c["seed"]) for c in ev.calls}) == 1  # one reset seed per episode, the same at every point
    seeds = {reset_seed(s, 0, 0, 0) for c in ev.calls for s in c["seed"]}
    assert len(seeds) == 6
    assert len({e["reward"] for e in res[0].evaluations[:3]}) == 3  # distinct starts: distinct episodes


@pytest.mark.parametrize("scenarios", ["fixed", "fresh"])
def test_a_stream_run_longer_repeats_the_shorter_run_over_its_steps(scenarios: str) -> None:
    """The budget decides where a stream stops, not what it does before: adapt.steps 120 repeats 60 over 0-60.

    Before, the action sampling, the evaluation draws and the PPO rules' minibatch splits were seeded from
    the last of the budget's collection seeds, so paper v6 (20k) did not repeat v5 (10k) after the first update.
    """
    cfg, nets, theta, phi, tasks = point_setup()
    ppo = AdaptConfig(rule="ppo", steps_per_update=20, lr=1e-3, critic_lr=1e-3, epochs=2, minibatches=2,
                      eval_episodes=2, eval_scenarios=scenarios)

    def run(steps: int) -> list[Any]:
        adapt = dataclasses.replace(ppo, steps=steps, eval_steps=[p for p in (0, 20, 60, 120) if p <= steps])
        return adapt_streams(nets, [(theta, phi)] * 2, InlineSampler(cfg, num_envs=2, seed=0), tasks,
                             InnerConfig(segment_steps=20, n_step=5), adapt, seed=1,
                             rules=[ppo, dataclasses.replace(ppo, rule="nn-controller", optimizer="sgd", lr=1e-2)],
                             eval_sampler=InlineSampler(cfg, num_envs=2, seed=9))

    short, long = run(60), run(120)
    for a, b in zip(short, long, strict=True):
        assert [e["reward"] for e in a.evaluations] == [e["reward"] for e in b.evaluations if e["at_steps"] <= 60]
        assert [u["env_steps"] for u in a.updates_log] == [u["env_steps"] for u in b.updates_log][:3]
        assert len({round(e["reward"], 6) for e in b.evaluations}) > 1  # it moved: the check is not vacuous


@pytest.mark.parametrize("scenarios", ["fixed", "fresh"])
def test_fixed_evaluation_scenarios_measure_an_unchanged_policy_the_same_at_every_point(scenarios: str) -> None:
    """A rule that does not move (a 1e-12 step) scores the same at every point with fixed scenarios, not with fresh."""
    cfg, nets, theta, phi, tasks = point_setup()
    adapt = AdaptConfig(steps=60, steps_per_update=20, eval_steps=[0, 20, 60], eval_episodes=3, lr=0.0,
                        critic_lr=0.0, optimizer="adam", eval_scenarios=scenarios)
    frozen = dataclasses.replace(adapt, rule="ppo", lr=1e-12, critic_lr=1e-12)  # ppo needs a step > 0
    res = adapt_streams(nets, [(theta, phi)] * 2, InlineSampler(cfg, num_envs=2, seed=0), tasks,
                        InnerConfig(segment_steps=20, n_step=5), adapt, seed=1, rules=[frozen, frozen],
                        eval_sampler=InlineSampler(cfg, num_envs=2, seed=9))
    for r in res:
        by_point = [[round(e["reward"], 3) for e in r.evaluations if e["at_steps"] == p] for p in (0, 20, 60)]
        assert (by_point[0] == by_point[1] == by_point[2]) == (scenarios == "fixed"), by_point


@pytest.mark.parametrize("eval_stop", ["horizon", "episode"])
def test_a_streams_evaluation_episodes_do_not_depend_on_the_streams_evaluated_beside_it(eval_stop: str) -> None:
    """Fixed scenarios: the same policy on the same task and eval seed drives the same episodes alone, first or second.

    Every rule's stream on a task then starts from the same point-0 episodes (the selection compares
    rules whose streams are batched differently); before, a reset seed followed from the episode's
    place in the evaluation call, so the perception noise of weather conditions differed.
    """
    cfg, nets, theta, phi, tasks = point_setup()
    adapt = AdaptConfig(steps=20, steps_per_update=20, eval_steps=[0, 20], eval_episodes=2, eval_stop=eval_stop)

    def rewards(order: list[int], at: int) -> list[float]:
        res = adapt_streams(nets, [(theta, phi)] * len(order), InlineSampler(cfg, num_envs=2, seed=0),
                            [tasks[i] for i in order], InnerConfig(segment_steps=20, n_step=5), adapt, seed=1,
                            eval_sampler=InlineSampler(cfg, num_envs=2, seed=9), eval_seed=5)
        return [round(e["reward"], 6) for e in res[at].evaluations if e["at_steps"] == 0]

    alone = rewards([0], 0)
    assert len(set(alone)) == 2  # two distinct episodes
    assert rewards([0, 1], 0) == alone == rewards([1, 0], 1)


def test_fixed_evaluation_scenarios_are_distinct_maps_chosen_by_the_eval_seed_and_the_task_alone() -> None:
    from adaptdrive.learn.adapt import _Evaluator

    task = load_taskset("drawn").validation[0]
    adapt = AdaptConfig(eval_steps=[0, 1000], eval_episodes=4)

    def maps(seed: int, eval_seed: int, tasks: list) -> list[int]:
        ev = _Evaluator(None, None, tasks, adapt, seed, None, scenario_seed=eval_seed)
        return [s.map.seed for s in ev.scenarios[tasks.index(task)]]

    a = maps(1, 7, [task])
    assert len(set(a)) == 4 and all(30000 <= m <= 30999 for m in a)
    other = load_taskset("drawn").validation[1]
    assert maps(2, 7, [other, task]) == a  # another call seed, another chunk layout: the same maps
    assert maps(1, 8, [task]) != a  # another adaptation seed: other maps
    assert _Evaluator(None, None, [task], dataclasses.replace(adapt, eval_scenarios="fresh"), 1, None,
                      scenario_seed=7).scenarios[0] == [task] * 4  # fresh: the task draws its maps at each reset


def test_joined_segments_bootstrap_like_one_long_segment() -> None:
    cfg, nets, theta, phi, tasks = point_setup(1)
    from adaptdrive.learn.policy import make_act_fn

    sampler = InlineSampler(cfg, num_envs=1, seed=0)
    act = make_act_fn(nets, [theta], deterministic=True)
    long = sampler.collect(act, tasks, 50, reset=True)[0]  # unseeded: the slots' own reset-seed counters
    sampler2 = InlineSampler(cfg, num_envs=1, seed=0)
    parts = [sampler2.collect(act, tasks, 25, reset=(i == 0))[0] for i in range(2)]
    joined = join_in_time(parts)
    for name in ("obs", "actions", "rewards", "terminated", "truncated", "last_obs"):
        np.testing.assert_allclose(getattr(joined, name), getattr(long, name), err_msg=name)
    assert joined.final_obs.keys() == long.final_obs.keys()
    assert len(joined.episodes) == len(long.episodes) >= 1 and long.dones.any()


# ---------------------------------------------------------------------------- selection
def _suite_with_validation(tmp: Path) -> Path:
    """The point suite with a validation group (two more hidden-target tasks)."""
    import yaml

    data = yaml.safe_load((Path(__file__).resolve().parent.parent / "adaptdrive/suites/point.yaml").read_text())
    data["validation"] = [{"name": "p-val-0", "map": {"seed": 20}, "route": {"kind": "left"}},
                          {"name": "p-val-1", "map": {"seed": 21}, "route": {"kind": "right"}}]
    path = tmp / "point-val.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _experiment(tmp: Path, name: str, extra: list[str]) -> Any:
    from adaptdrive.experiment import open_experiment

    cfg = load_config(overrides=[f"tasks={_suite_with_validation(tmp)}", "env.backend=point", "env.observation=state",
                                 "sampler.kind=inline", "sampler.num_workers=2", "model.mlp_hidden=[16]",
                                 "inner.segment_steps=15", "inner.n_step=5", f"run.root={tmp}", f"run.name={name}",
                                 "run.tensorboard=false", *extra])
    exp = open_experiment(cfg, name, quiet=True)
    exp._sampler = Recorder(InlineSampler(cfg.env, num_envs=2, seed=0))
    exp._eval_sampler = Recorder(InlineSampler(cfg.env, num_envs=2, seed=7))
    return exp


def test_the_selection_touches_only_validation_tasks_and_the_evaluation_reads_its_choice(tmp_path: Path) -> None:
    grid = {"sgd": {"rule": "nn-controller", "lr": 0.01, "critic_lr": 0.01},
            "ppo": {"rule": "ppo", "steps_per_update": 40, "lr": 1.0e-3, "critic_lr": 1.0e-3, "epochs": 2,
                    "minibatches": 2},
            "none": {"rule": "none", "steps_per_update": 40}}  # the do-not-adapt entry, scored like the others
    exp = _experiment(tmp_path, "select", ["adapt.groups=[validation]", "adapt.steps=80",
                                           "adapt.eval_steps=[40, 80]", "adapt.eval_episodes=2"])
    nets = exp.networks(0)
    inits = {"pre": nets.init_params(1), "rand": nets.init_params(2)}
    try:
        with pytest.raises(UserError, match="eval_steps"):
            dataclasses.replace(exp, cfg=dataclasses.replace(
                exp.cfg, adapt=dataclasses.replace(exp.cfg.adapt, eval_steps=[]))).select_rules(inits, grid, [0])
        out = exp.select_rules(inits, grid, [0, 1], zero_shot={("pre", "p-val-0"): 0.0})
        touched = {t for s in (exp._sampler, exp._eval_sampler) for c in s.calls for t in c["tasks"]}
    finally:
        exp.close()
    validation = {"p-val-0", "p-val-1"}
    assert touched == validation  # never an unseen or a seen task
    assert set(out["chosen"]) == {"pre", "rand"} and out["tasks"] == sorted(validation)
    assert set(out["scores"]["pre"]) == {"sgd", "ppo", "none"} and out["scores"]["pre"]["ppo"]["n"] == 4  # 2 x 2 seeds
    assert out["scores"]["pre"]["none"]["n"] == 4
    for m, c in out["chosen"].items():
        best = max(out["scores"][m], key=lambda r: out["scores"][m][r]["auc"])
        assert out["scores"][m][c["label"]]["auc"] == out["scores"][m][best]["auc"]
    saved = json.loads((tmp_path / "select" / "selection.json").read_text())
    assert saved["chosen"] == out["chosen"]
    # the evaluation reads the choice unchanged
    ev = _experiment(tmp_path, "unseen", ["adapt.groups=[unseen]", f"adapt.selection={tmp_path / 'select'}/selection.json"])
    try:
        for m, c in out["chosen"].items():
            assert ev.adapt_rule(m).rule_dict() == c["rule"]
    finally:
        ev.close()
    wrong = _experiment(tmp_path, "wrong", ["adapt.groups=[validation, unseen]", "adapt.eval_steps=[40]"])
    try:
        with pytest.raises(UserError, match="validation tasks only"):
            wrong.select_rules(inits, grid, [0])
        assert not wrong._sampler.calls
    finally:
        wrong.close()


def test_success_auc_and_choice() -> None:
    from adaptdrive.selection import choose, success_auc

    assert success_auc({0: 0.0, 1000: 1.0}) == 0.5
    assert success_auc({0: 0.0, 1000: 0.0, 2000: 1.0}) == 0.25
    scores = {"pre": {"a": {"auc": 0.3}, "b": {"auc": 0.3}, "c": {"auc": float("nan")}}}
    assert choose(scores, ["a", "b", "c"]) == {"pre": "a"}  # ties: the earlier rule
    with pytest.raises(UserError, match="no validation evaluations"):
        choose({"meta": {"a": {"auc": float("nan")}}}, ["a"])


def test_cli_adapt_with_the_ppo_rule_and_env_step_evaluations(tmp_path: Path) -> None:
    from adaptdrive.cli import main
    from adaptdrive.report.load import load_rows

    argv = ["adapt", "--quiet", "--set", "tasks=point", "--set", "env.backend=point", "--set", "env.observation=state",
            "--set", "sampler.kind=inline", "--set", "sampler.num_workers=1", "--set", "model.mlp_hidden=[16]",
            "--set", f"run.root={tmp_path}", "--set", "run.name=ppo", "--set", "adapt.groups=[unseen]",
            "--set", "adapt.tasks_per_group=1", "--set", "adapt.steps=120", "--set", "adapt.rule=ppo",
            "--set", "adapt.steps_per_update=60", "--set", "adapt.lr=0.001", "--set", "adapt.critic_lr=0.001",
            "--set", "adapt.eval_steps=[0,60,120]", "--set", "adapt.eval_episodes=2"]
    assert main(argv) == 0
    rows = load_rows(tmp_path / "ppo")
    stream = [r for r in rows if r.get("kind") == "adapt-stream"]
    assert stream[0]["rule"]["rule"] == "ppo" and stream[0]["updates"] == 2.0
    assert sorted({r["at_steps"] for r in rows if r.get("kind") == "adapt-eval"}) == [0, 60, 120]
    assert main(argv[:-4] + ["--set", "adapt.lr=0", "--set", "run.name=bad"]) == 2  # ppo needs a chosen step size


def test_cli_adapt_starts_from_the_checkpoints_adam_state_and_discount(tmp_path: Path) -> None:
    import yaml

    from adaptdrive.cli import main
    from adaptdrive.experiment import checkpoint_config, override_keys
    from adaptdrive.report.load import load_rows

    common = ["--quiet", "--set", "tasks=point", "--set", "env.backend=point", "--set", "env.observation=state",
              "--set", "sampler.kind=inline", "--set", "sampler.num_workers=1", "--set", "model.mlp_hidden=[16]",
              "--set", f"run.root={tmp_path}", "--set", "inner.segment_steps=20"]
    assert main(["pretrain", *common, "--set", "run.name=pre", "--set", "pretrain.env_step_budget=160",
                 "--set", "pretrain.tasks_per_iteration=2", "--set", "inner.gamma=0.9"]) == 0
    ckpt = tmp_path / "pre" / "checkpoints" / "pretrain-seed0.pt"
    argv = ["adapt", *common, "--checkpoint", str(ckpt), "--set", "run.name=ft", "--set", "adapt.groups=[unseen]",
            "--set", "adapt.tasks_per_group=1", "--set", "adapt.steps=80", "--set", "adapt.rule=ppo",
            "--set", "adapt.steps_per_update=40", "--set", "adapt.lr=0.0001", "--set", "adapt.critic_lr=0.0001",
            "--set", "adapt.optimizer_state=checkpoint", "--set", "adapt.epochs=1", "--set", "adapt.minibatches=1"]
    assert main(argv) == 0
    stream = [r for r in load_rows(tmp_path / "ft") if r.get("kind") == "adapt-stream"][0]
    assert stream["method"] == "pre" and stream["rule"]["optimizer_state"] == "checkpoint" and stream["updates"] == 2
    # the rule bootstraps from the checkpoint's critic at the discount it was trained at (0.9, not the default) ...
    assert yaml.safe_load((tmp_path / "ft" / "config.yaml").read_text())["inner"]["gamma"] == 0.9
    # ... unless the command line sets one
    base = load_config(None, ["tasks=point", "env.backend=point", "inner.gamma=0.95"])
    assert checkpoint_config(str(ckpt), base)[0].inner.gamma == 0.9
    assert checkpoint_config(str(ckpt), base, override_keys(["inner.gamma=0.95"]))[0].inner.gamma == 0.95


@pytest.mark.parametrize("extra", [{"rule": "ppo", "epochs": 2, "minibatches": 2}, {}, {"optimizer": "adam"}],
                         ids=["ppo", "sgd", "adam"])
def test_the_anchor_bounds_the_drift_from_the_initialisation_over_all_updates(extra: dict) -> None:
    from adaptdrive.learn.policy import gaussian_kl_of, policy_mean_log_std

    nets, theta, phi, seg = tiny()
    b = segment_tensors(seg, nets)
    free = make_rule(nets, theta, phi, INNER, AdaptConfig(**extra, lr=0.3, critic_lr=0.05))
    bound = 1e-4
    anchored = make_rule(nets, theta, phi, INNER, AdaptConfig(**extra, lr=0.3, critic_lr=0.05, anchor_kl=bound))

    def drift(params: dict) -> float:
        with torch.no_grad():
            x = nets.to_input(b.obs)
            return float(gaussian_kl_of(*policy_mean_log_std(nets, theta, x), *policy_mean_log_std(nets, params, x)))

    for _ in range(4):
        free.update(b)
        info = anchored.update(b)
        assert info is not None and info["anchor_kl"] <= bound + 1e-12
        assert drift({k: v.detach() for k, v in anchored.theta.items()}) <= bound * (1 + 1e-6)
    assert drift({k: v.detach() for k, v in free.theta.items()}) > 10 * bound  # without it the policy goes further
    assert info["anchor_scale"] < 1.0
    assert any(not torch.equal(anchored.theta[k].detach(), theta[k]) for k in theta)  # it still moves


@pytest.mark.parametrize("extra", [{"rule": "ppo", "epochs": 2, "minibatches": 2}, {}, {"optimizer": "adam"}],
                         ids=["ppo", "sgd", "adam"])
def test_the_linear_schedule_scales_each_update_by_the_share_of_steps_left(extra: dict) -> None:
    """adapt.lr_schedule: linear runs update k (after k batches of K env steps) at 1 - kK/steps of the step sizes.

    Checked against the same rule at constant step sizes fed by hand the factor of each update
    (the backoff ``scale``), and the update after the last share: a zero step, bit-identical parameters.
    """
    nets, theta, phi, seg = tiny()
    b = segment_tensors(seg, nets)
    steps = 4 * b.steps  # updates at 1, 0.75, 0.5, 0.25, then 0
    decayed = make_rule(nets, theta, phi, INNER, AdaptConfig(**extra, lr=0.3, critic_lr=0.05, steps=steps,
                                                             lr_schedule="linear"))
    by_hand = make_rule(nets, theta, phi, INNER, AdaptConfig(**extra, lr=0.3, critic_lr=0.05, steps=steps))
    for factor in (1.0, 0.75, 0.5, 0.25):
        assert decayed.update(b) is not None and by_hand.update(b, scale=factor) is not None
        for mine, ref in ((decayed.theta, by_hand.theta), (decayed.phi, by_hand.phi)):
            for k in mine:
                torch.testing.assert_close(mine[k].detach(), ref[k].detach(), rtol=0, atol=1e-6)
    assert any(not torch.equal(decayed.theta[k].detach(), theta[k]) for k in theta)
    before_t = {k: v.detach().clone() for k, v in decayed.theta.items()}
    before_p = {k: v.detach().clone() for k, v in decayed.phi.items()}
    assert decayed.update(b) is not None  # the budget is spent: factor 0
    assert all(torch.equal(decayed.theta[k].detach(), before_t[k]) for k in before_t)
    assert all(torch.equal(decayed.phi[k].detach(), before_p[k]) for k in before_p)


#: adapt.params -> (the theta keys, the phi keys) it moves (None: all of them)
MOVED = {"head": (Networks.head_keys, Networks.value_head_keys), "bias": (Networks.bias_keys, None)}


@pytest.mark.parametrize("params", sorted(MOVED))
@pytest.mark.parametrize("extra", [{}, {"optimizer": "adam"}, {"rule": "ppo", "epochs": 2, "minibatches": 2}],
                         ids=["sgd", "adam", "ppo"])
def test_partial_rules_move_their_parameters_and_leave_the_others_bit_identical(extra: dict, params: str) -> None:
    """adapt.params: head moves Networks.head_keys / value_head_keys (ANIL's set), bias moves mu.bias and the
    whole critic; every other parameter stays bit-identical; one SGD step moves the chosen ones as the full step does."""
    nets, theta, phi, seg = tiny()
    b = segment_tensors(seg, nets)
    moved_t, moved_p = MOVED[params]
    moved_p = tuple(phi) if moved_p is None else moved_p
    rule = make_rule(nets, theta, phi, INNER, AdaptConfig(**extra, lr=0.3, critic_lr=0.05, params=params), seed=0)
    for _ in range(2):
        assert rule.update(b) is not None
    frozen_t = [k for k in theta if k not in moved_t]
    assert frozen_t and (params != "head" or len(moved_p) < len(phi))
    assert all(torch.equal(rule.theta[k].detach(), theta[k]) for k in frozen_t)
    assert all(torch.equal(rule.phi[k].detach(), phi[k]) for k in phi if k not in moved_p)
    assert all(not torch.equal(rule.theta[k].detach(), theta[k]) for k in ("mu.weight", "mu.bias") if k in moved_t)
    assert all(not torch.equal(rule.phi[k].detach(), phi[k]) for k in moved_p)
    if not extra:  # one SGD step: the chosen parameters move exactly as in the full step (same gradient, same point)
        one = make_rule(nets, theta, phi, INNER, AdaptConfig(lr=0.3, critic_lr=0.05, params=params))
        full = make_rule(nets, theta, phi, INNER, AdaptConfig(lr=0.3, critic_lr=0.05))
        assert one.update(b) is not None and full.update(b) is not None
        for mine, ref, keys in ((one.theta, full.theta, moved_t), (one.phi, full.phi, moved_p)):
            for k in keys:
                torch.testing.assert_close(mine[k].detach(), ref[k].detach(), rtol=0, atol=0)


def test_head_only_with_the_checkpoints_adam_state_leaves_the_encoder_as_trained() -> None:
    """A frozen parameter gets no gradient, so the checkpoint's Adam momentum cannot move it either."""
    nets, theta, phi, seg = tiny()
    b = segment_tensors(seg, nets)
    warm = make_rule(nets, theta, phi, INNER, AdaptConfig(rule="ppo", lr=0.01, critic_lr=0.01, epochs=1,
                                                          minibatches=1))
    assert warm.update(b) is not None  # an Adam state with momentum on every parameter
    state = (warm.opts[0].state_dict(), warm.opts[1].state_dict())
    cfg = AdaptConfig(rule="ppo", lr=0.01, critic_lr=0.01, epochs=1, minibatches=1, params="head",
                      optimizer_state="checkpoint")
    head = make_rule(nets, theta, phi, INNER, cfg, opt_state=state)
    assert head.update(b) is not None
    assert all(torch.equal(head.theta[k].detach(), theta[k]) for k in theta if k not in nets.head_keys)


def test_the_head_only_choice_is_checked_by_name() -> None:
    nets, theta, phi, _ = tiny()
    with pytest.raises(ConfigError, match="adapt.params"):
        make_rule(nets, theta, phi, INNER, dataclasses.replace(AdaptConfig(), params="encoder"))
