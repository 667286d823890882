"""The learner's options beside the paper's rule: GAE(lambda), PPO-style epochs, the state MLP, evaluation.

Also the public pieces a user calls: ``adaptdrive.learn``'s exports and ``make_gym_env``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from test_td import flags as _flags  # noqa: E402

from adaptdrive import make_gym_env
from adaptdrive.config import InnerConfig, ModelConfig, PretrainConfig
from adaptdrive.envs.base import EnvConfig, draw_speed_bar
from adaptdrive.errors import ConfigError
from adaptdrive.learn import PretrainLearner, build_networks, evaluate_policy, summarise
from adaptdrive.learn.inner import policy_objective
from adaptdrive.learn.policy import policy_dist
from adaptdrive.learn.td import gae, n_step_td
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.tasks import load_taskset

pytestmark = pytest.mark.usefixtures("one_thread")


def _gae_reference(r, v, boot, term, trunc, gamma, lam):
    """Plain backward loop of GAE(lambda) (independent of the vectorised implementation)."""
    T = len(r)
    adv, nxt = np.zeros(T), 0.0
    for t in reversed(range(T)):
        b = 0.0 if term[t] else boot[t]
        delta = r[t] + gamma * b - v[t]
        nxt = delta + (0.0 if (term[t] or trunc[t]) else gamma * lam * nxt)
        adv[t] = nxt
    return adv


def test_gae_matches_a_plain_loop_across_termination_and_truncation() -> None:
    g = torch.Generator().manual_seed(0)
    T = 9
    r, v, boot = (torch.randn(T, 1, generator=g, dtype=torch.float64) for _ in range(3))
    boot[2] = float("nan")  # at a terminated step the bootstrap is garbage and must be ignored
    term, trunc = _flags(T, 2), _flags(T, 5)
    targets, adv = gae(r, v, boot, term, trunc, 0.9, 0.8)
    ref = _gae_reference(r[:, 0].numpy(), v[:, 0].numpy(), boot[:, 0].numpy(), term[:, 0].numpy(),
                         trunc[:, 0].numpy(), 0.9, 0.8)
    assert adv[:, 0].numpy() == pytest.approx(ref)
    assert (targets - v)[:, 0].numpy() == pytest.approx(ref)
    assert torch.isfinite(targets).all()


@pytest.mark.parametrize("lam, n", [(0.0, 1), (1.0, 50)])
def test_gae_limits_are_the_one_step_and_full_segment_td_errors(lam: float, n: int) -> None:
    g = torch.Generator().manual_seed(1)
    T = 7
    r, v, boot = (torch.randn(T, 2, generator=g, dtype=torch.float64) for _ in range(3))
    term = torch.zeros(T, 2, dtype=torch.bool)
    term[3, 0] = True
    trunc = torch.zeros(T, 2, dtype=torch.bool)
    trunc[4, 1] = True
    # as the learner builds it: the value of the next step's state, except at episode ends and the last step
    keep = ~(term | trunc)
    keep[-1] = False
    boot[:-1] = torch.where(keep[:-1], v[1:], boot[:-1])
    tg_gae, _ = gae(r, v, boot, term, trunc, 0.95, lam)
    tg_n, _ = n_step_td(r, v, boot, term, trunc, 0.95, n)
    assert torch.allclose(tg_gae, tg_n)


def test_gae_refuses_bad_shapes_and_lambda() -> None:
    x = torch.zeros(3, 1)
    with pytest.raises(ValueError, match="values"):
        gae(x, torch.zeros(4, 1), x, x.bool(), x.bool(), 0.9, 0.9)
    with pytest.raises(ValueError, match="lam"):
        gae(x, x, x, x.bool(), x.bool(), 0.9, 1.5)


def test_clipped_objective_has_the_paper_gradient_at_the_behaviour_policy() -> None:
    nets = build_networks((6,), ModelConfig(mlp_hidden=[8]), seed=0)
    theta, _ = nets.init_params(0)
    g = torch.Generator().manual_seed(2)
    obs, act, adv = torch.rand(16, 6, generator=g), torch.randn(16, 2, generator=g), torch.randn(16, generator=g)
    old = policy_dist(nets, theta, obs).log_prob(act).detach()
    plain, _ = policy_objective(nets, theta, obs, act, adv, 0.0)
    clipped, _ = policy_objective(nets, theta, obs, act, adv, 0.0, old_logp=old, clip=0.2)
    g1 = torch.autograd.grad(plain, list(theta.values()))
    g2 = torch.autograd.grad(clipped, list(theta.values()))
    for a, b in zip(g1, g2, strict=True):
        assert torch.allclose(a, b, atol=1e-7)


def test_clipped_objective_stops_pushing_past_the_clip() -> None:
    nets = build_networks((6,), ModelConfig(mlp_hidden=[8]), seed=0)
    theta, _ = nets.init_params(0)
    obs, act = torch.rand(4, 6), torch.randn(4, 2)
    logp = policy_dist(nets, theta, obs).log_prob(act).detach()
    adv = torch.ones(4)
    obj, _ = policy_objective(nets, theta, obs, act, adv, 0.0, old_logp=logp - 1.0, clip=0.2)  # ratio e > 1.2
    grads = torch.autograd.grad(obj, list(theta.values()), allow_unused=True)
    assert all(gr is None or torch.count_nonzero(gr) == 0 for gr in grads)
    assert float(obj.detach()) == pytest.approx(1.2)


def test_mlp_networks_for_state_vectors() -> None:
    nets = build_networks((5,), ModelConfig(mlp_hidden=[16, 8]), seed=0)
    theta, phi = nets.init_params(0)
    assert theta["encoder.net.0.weight"].shape == (16, 5) and theta["mu.weight"].shape == (2, 8)
    assert phi["v.weight"].shape == (1, 8)
    with pytest.raises(ConfigError, match="mlp_hidden"):
        build_networks((5,), ModelConfig(mlp_hidden=[]))
    with pytest.raises(ConfigError, match="obs_shape"):
        build_networks((5, 5), ModelConfig())


@pytest.mark.parametrize("shared", [False, True])
def test_mlp_forward_without_functional_call_equals_the_modules_bit_for_bit(shared: bool) -> None:
    from torch.func import functional_call

    from adaptdrive.learn.policy import _features, values

    nets = build_networks((7,), ModelConfig(mlp_hidden=[16, 8], shared_encoder=shared), dtype=torch.float64)
    theta, phi = nets.init_params(3)
    obs = torch.randn(5, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    mu, log_std = functional_call(nets.policy, theta, (obs,))
    dist = policy_dist(nets, theta, obs)
    assert torch.equal(dist.mean, mu)
    x = _features(nets, theta, obs).detach() if shared else obs
    v_ref, v = functional_call(nets.value, phi, (x,)), values(nets, phi, obs, theta)
    assert torch.equal(v, v_ref)
    # the gradients too (second order included: the inner step differentiates them again)
    a = torch.randn(5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    ref = torch.autograd.grad(torch.distributions.Normal(mu, log_std.exp()).log_prob(a).sum() + v_ref.sum(),
                              [*theta.values(), *phi.values()], create_graph=True)
    got = torch.autograd.grad(dist.log_prob(a).sum() + v.sum(), [*theta.values(), *phi.values()], create_graph=True)
    for g_ref, g in zip(ref, got, strict=True):
        assert torch.equal(g, g_ref)


def test_state_observation_on_point_and_its_refusal_on_carla() -> None:
    env = make_gym_env("point", env={"observation": "state"})
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (5,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert info["task"] in {t.name for t in load_taskset("point").seen}
    with pytest.raises(ConfigError, match="env.observation"):
        _ = EnvConfig(backend="carla", observation="state").obs_shape


def test_make_gym_env_draws_tasks_per_episode_and_refuses_bad_input() -> None:
    env = make_gym_env("point", schedule="cycle")
    names = [env.reset(seed=i)[1]["task"] for i in range(3)]
    seen = [t.name for t in load_taskset("point").seen]
    assert names == [seen[i % len(seen)] for i in range(3)]
    with pytest.raises(ConfigError, match="group"):
        make_gym_env("point", group="training")
    with pytest.raises(ConfigError, match="schedule"):
        make_gym_env("point", schedule="sometimes")


def test_speed_bar_encodes_speed_without_wrapping() -> None:
    obs = np.full((5, 64, 64), 7, np.uint8)
    draw_speed_bar(obs, 40.0)
    assert obs[1, -2:, :32].min() == 255 and obs[1, -2:, 32:].max() == 0
    assert obs[1, :-2].max() == 7 and obs[0].max() == 7  # nothing else is touched
    draw_speed_bar(obs, 500.0)
    assert obs[1, -1].min() == 255  # saturates at full width, never wraps
    draw_speed_bar(obs, -3.0)
    assert obs[1, -1].max() == 0


def _point_state_setup():
    """Point backend with the state vector: its seen tasks, an inline sampler, a tiny MLP, GAE settings."""
    cfg = EnvConfig(backend="point", observation="state")
    nets = build_networks(cfg.obs_shape, ModelConfig(mlp_hidden=[16]), seed=0)
    return load_taskset("point"), InlineSampler(cfg, 2, seed=0), nets, InnerConfig(advantage="gae", segment_steps=16)


def test_pretrain_epochs_learn_and_log_ppo_diagnostics() -> None:
    ts, sampler, nets, inner = _point_state_setup()
    pl = PretrainLearner(nets, inner, PretrainConfig(tasks_per_iteration=2, epochs=3, minibatches=4), seed=0)
    before = {k: v.detach().clone() for k, v in pl.theta.items()}
    d = pl.iteration(sampler, ts.seen[:2], seed=0).as_dict()
    assert d["train/rejected"] == 0.0 and 0.0 <= d["train/clip_fraction"] <= 1.0 and d["train/approx_kl"] >= 0.0
    assert "meta/rejected" not in d
    assert d["critic/loss"] > 0  # the key Meta-RL's outer critic loss is logged under too (test_meta_parity)
    assert any(not torch.equal(before[k], v) for k, v in pl.theta.items())
    assert pl.opt_theta.state_dict()["state"][0]["step"] == 12  # 3 epochs x 4 minibatches
    sampler.close()


def test_linear_lr_schedule_decays_both_step_sizes_with_the_budget() -> None:
    ts, sampler, nets, inner = _point_state_setup()
    for schedule, want in (("constant", 1.0), ("linear", 0.25)):
        pl = PretrainLearner(nets, inner, PretrainConfig(tasks_per_iteration=2, epochs=2, minibatches=2,
                                                         lr_schedule=schedule), seed=0)
        pl.set_progress(0.75)
        d = pl.iteration(sampler, ts.seen[:2], seed=0).as_dict()
        assert d["train/lr_scale"] == pytest.approx(want)
        assert pl.opt_theta.param_groups[0]["lr"] == pytest.approx(3e-4 * want)
        assert pl.opt_phi.param_groups[0]["lr"] == pytest.approx(1e-3 * want)
    pl.set_progress(1.5)
    assert pl.lr_scale() == 0.0
    sampler.close()


def test_evaluate_policy_runs_one_mean_action_episode_per_task() -> None:
    cfg = EnvConfig(backend="point")
    tasks = load_taskset("point").seen[:2]
    sampler = InlineSampler(cfg, 2, seed=0)
    nets = build_networks(cfg.obs_shape, ModelConfig(channels=[4], hidden=8), seed=0)
    theta, _ = nets.init_params(0)
    rows = evaluate_policy(nets, [theta] * 2, sampler, tasks, seed=3, episodes=2)
    again = evaluate_policy(nets, [theta] * 2, sampler, tasks, seed=3, episodes=2)
    assert [r["task"] for r in rows] == [tasks[0].name] * 2 + [tasks[1].name] * 2
    assert rows == again  # the mean action and seeded resets: the same episodes
    assert all(r["length"] and r["length"] <= t.horizon for r, t in zip(rows, [tasks[0]] * 2 + [tasks[1]] * 2,
                                                                            strict=True))
    s = summarise(rows)
    assert s["episodes"] == 4 and 0.0 <= s["success_rate"] <= 1.0
    sampler.close()


def test_trust_region_steps_shrunk_to_nothing_count_as_rejected(monkeypatch) -> None:
    from adaptdrive.config import AdaptConfig
    from adaptdrive.learn import adapt_on_task, rules

    # the trust region's last resort: no shrunk step met the bound, the old policy is kept
    monkeypatch.setattr(rules, "trust_region_step", lambda nets, old, new, obs, max_kl: (dict(old), 0.0, 0.0))

    cfg = EnvConfig(backend="point", observation="state")
    sampler = InlineSampler(cfg, 1, seed=0)
    nets = build_networks(cfg.obs_shape, ModelConfig(mlp_hidden=[16]), seed=0)
    theta, phi = nets.init_params(0)
    task = load_taskset("point").unseen[0]
    res = adapt_on_task(nets, theta, phi, sampler, task, InnerConfig(),
                        AdaptConfig(steps=60, steps_per_update=20, max_kl=0.01), seed=0)
    assert res.updates == 0 and res.rejected == 3 and res.no_step == 3
    assert all(torch.equal(res.theta[k], theta[k].detach()) for k in theta)  # the policy never moved
    sampler.close()


def test_open_fraction_counts_the_steps_after_each_envs_last_episode_end() -> None:
    from adaptdrive.learn.common import IterationStats
    from adaptdrive.sampling.base import Segment

    t, e = 6, 3
    term = np.zeros((t, e), bool)
    trunc = np.zeros((t, e), bool)
    term[1, 0] = True  # env 0 ends at step 1: 4 open steps after it
    trunc[5, 1] = True  # env 1 ends on the last step: none open
    # env 2 never ends: all 6 steps open
    seg = Segment(task=None, obs=np.zeros((t, e, 1)), actions=np.zeros((t, e, 2)), rewards=np.ones((t, e)),
                  terminated=term, truncated=trunc, last_obs=np.zeros((e, 1)))
    stats = IterationStats()
    stats.add_segment(seg)
    stats.add_segment(seg)
    out = stats.as_dict()
    assert out["rollout/open_fraction"] == pytest.approx(2 * (4 + 0 + 6) / (2 * t * e))
