"""Meta-gradients (eq. 9) of every variant, checked against finite differences and each other (float64)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import pytest
import torch

from adaptdrive.config import InnerConfig, MetaConfig, ModelConfig
from adaptdrive.errors import NonFiniteError
from adaptdrive.learn.inner import inner_step, segment_tensors
from adaptdrive.learn.meta import MetaLearner, adapt_step, meta_gradient, task_outer_losses, variant_spec
from adaptdrive.learn.policy import Networks, build_networks, make_act_fn, policy_dist, policy_mean_log_std, values
from adaptdrive.sampling.base import ActFn, Segment
from adaptdrive.tasks import DrivingTask

OBS = (2, 8, 8)
TASKS = [DrivingTask(name=f"t{i}", horizon=10) for i in range(3)]


def tiny_nets(dtype: torch.dtype = torch.float64, shared: bool = False) -> Networks:
    return build_networks(OBS, ModelConfig(channels=[3], hidden=8, shared_encoder=shared), seed=0, dtype=dtype)


def synthetic_segment(task: DrivingTask, rng: np.random.Generator, T: int = 12, E: int = 2,
                      act: ActFn | None = None, index: int = 0, nan_reward: bool = False) -> Segment:
    obs = rng.integers(0, 256, size=(T, E) + OBS, dtype=np.uint8)
    if act is None:
        actions = rng.normal(size=(T, E, 2)).astype(np.float32)
    else:
        actions = np.stack([act(obs[t], np.full(E, index))[0] for t in range(T)])
    goal = np.array([np.cos(index), np.sin(index)])
    rewards = (np.clip(actions, -1, 1) @ goal).astype(np.float32) + rng.normal(0, 0.1, (T, E)).astype(np.float32)
    if nan_reward:
        rewards[0, 0] = np.nan
    ends = rng.random((T, E)) < 0.2
    term = ends & (rng.random((T, E)) < 0.5)
    trunc = ends & ~term
    finals = {(int(t), int(e)): rng.integers(0, 256, size=OBS, dtype=np.uint8) for t, e in zip(*np.nonzero(ends), strict=False)}
    return Segment(task=task, obs=obs, actions=actions, rewards=rewards, terminated=term, truncated=trunc,
                   last_obs=rng.integers(0, 256, size=(E,) + OBS, dtype=np.uint8), final_obs=finals)


class SyntheticSampler:
    """Random observations, the policy's actions, reward = progress of the action toward a per-task goal."""

    num_envs = 8

    def __init__(self, nan_reward: bool = False) -> None:
        self.nan_reward = nan_reward

    def collect(self, act: ActFn, tasks: Sequence[DrivingTask], steps: int, envs_per_task: int = 1,
                reset: bool = True, seed: int | None = None) -> list[Segment]:
        rng = np.random.default_rng(seed)
        return [synthetic_segment(t, rng, steps, envs_per_task, act, i, self.nan_reward) for i, t in enumerate(tasks)]


def data(nets: Networks, n_tasks: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    pre = [segment_tensors(synthetic_segment(t, rng), nets) for t in TASKS[:n_tasks]]
    val = [segment_tensors(synthetic_segment(t, rng), nets) for t in TASKS[:n_tasks]]
    return pre, val


pytestmark = pytest.mark.usefixtures("one_thread")


INNER = InnerConfig(alpha=0.3, omega=0.2, n_step=3, gamma=0.9, max_grad_norm=0.0, entropy_coef=0.01)


def grads(nets, theta, phi, pre, val, inner, meta, lrs=None, vlrs=None):
    for p in list(theta.values()) + list(phi.values()) + list((lrs or {}).values()) + list((vlrs or {}).values()):
        p.grad = None
    meta_gradient(nets, theta, phi, pre, val, inner, meta, lrs, vlrs)
    return ({k: v.grad.clone() for k, v in theta.items()}, {k: v.grad.clone() for k, v in phi.items()})


def losses(nets, theta, phi, pre, val, inner, variant, lrs=None, vlrs=None) -> tuple[float, float]:
    """Outer policy and critic losses, recomputed from the building blocks (for finite differences)."""
    spec = variant_spec(nets, variant)
    pl, cl = 0.0, 0.0
    for b, v in zip(pre, val, strict=False):
        res = adapt_step(nets, theta, phi, b, inner, spec, lrs, vlrs)
        p, c, _ = task_outer_losses(nets, res, v, inner)
        pl, cl = pl + float(p.detach()) / len(pre), cl + float(c.detach()) / len(pre)
    return pl, cl


def leaves(params):
    return {k: v.detach().clone().requires_grad_(True) for k, v in params.items()}


def shifted(params, direction, eps):
    return {k: (v.detach() + eps * direction[k]).requires_grad_(True) for k, v in params.items()}


def directional_fd(fn, params, direction, eps=1e-6) -> float:
    return (fn(shifted(params, direction, eps)) - fn(shifted(params, direction, -eps))) / (2 * eps)


def random_direction(params, seed):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(v.shape, generator=g, dtype=v.dtype) for k, v in params.items()}


@pytest.mark.parametrize("variant", ["second_order", "head_only"])
def test_second_order_meta_gradient_matches_finite_differences(variant: str) -> None:
    nets = tiny_nets()
    theta, phi = nets.init_params(1)
    with torch.no_grad():
        theta["mu.weight"].mul_(100.0)  # a non-trivial policy head so second-order terms matter
    pre, val = data(nets)
    meta = MetaConfig(variant=variant)
    g_th, _ = grads(nets, theta, phi, pre, val, INNER, meta)
    for s in range(2):
        d = random_direction(theta, s)
        fd = directional_fd(lambda th: losses(nets, th, phi, pre, val, INNER, variant)[0], theta, d)
        an = sum(float((g_th[k] * d[k]).sum()) for k in theta)
        assert an == pytest.approx(fd, rel=1e-5, abs=1e-9), (s, an, fd)
    # The critic's TD targets are semi-gradient (detached), so only with gamma = 0 (targets = rewards)
    # is the analytic critic meta-gradient the derivative of the loss value.
    inner0 = dataclasses.replace(INNER, gamma=0.0)
    _, g_ph = grads(nets, theta, phi, pre, val, inner0, meta)
    for s in range(2):
        d = random_direction(phi, 10 + s)
        fd = directional_fd(lambda ph: losses(nets, theta, ph, pre, val, inner0, variant)[1], phi, d)
        an = sum(float((g_ph[k] * d[k]).sum()) for k in phi)
        assert an == pytest.approx(fd, rel=1e-5, abs=1e-9), (s, an, fd)


def test_critic_inner_step_is_clipped_and_its_meta_gradient_still_matches_finite_differences() -> None:
    nets = tiny_nets()
    theta, phi = nets.init_params(1)
    pre, val = data(nets)
    free = dataclasses.replace(INNER, gamma=0.0)
    unclipped = inner_step(nets, theta, phi, pre[0], free)
    free_norm = torch.sqrt(sum(((unclipped.phi[k] - phi[k]) ** 2).sum() for k in phi)) / free.omega
    cap = float(free_norm.detach()) / 4  # the critic gradient is 4x above the clip
    clipped_cfg = dataclasses.replace(free, max_grad_norm=cap)
    res = inner_step(nets, theta, phi, pre[0], clipped_cfg)
    step = torch.sqrt(sum(((res.phi[k] - phi[k]).detach() ** 2).sum() for k in phi))
    assert float(step) == pytest.approx(free.omega * cap, rel=1e-9)
    # same direction as the unclipped step, a quarter of its length
    for k in phi:
        assert torch.allclose(res.phi[k] - phi[k], (unclipped.phi[k] - phi[k]) / 4, rtol=1e-9, atol=1e-12)
    meta = MetaConfig(variant="second_order")
    _, g_ph = grads(nets, theta, phi, pre, val, clipped_cfg, meta)
    d = random_direction(phi, 3)
    fd = directional_fd(lambda ph: losses(nets, theta, ph, pre, val, clipped_cfg, "second_order")[1], phi, d)
    an = sum(float((g_ph[k] * d[k]).sum()) for k in phi)
    assert an == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_first_order_differs_from_second_order_and_equals_it_at_alpha_zero() -> None:
    nets = tiny_nets()
    theta, phi = nets.init_params(2)
    with torch.no_grad():
        theta["mu.weight"].mul_(100.0)
    pre, val = data(nets)
    so = grads(nets, theta, phi, pre, val, INNER, MetaConfig(variant="second_order"))
    fo = grads(nets, theta, phi, pre, val, INNER, MetaConfig(variant="first_order"))
    diff = max(float((so[0][k] - fo[0][k]).abs().max()) for k in theta)
    scale = max(float(so[0][k].abs().max()) for k in theta)
    assert diff > 1e-3 * scale  # the Hessian term is there
    cdiff = max(float((so[1][k] - fo[1][k]).abs().max()) for k in phi)
    assert cdiff > 1e-6  # the critic's second-order term too
    zero = dataclasses.replace(INNER, alpha=0.0, omega=0.0)
    so0 = grads(nets, theta, phi, pre, val, zero, MetaConfig(variant="second_order"))
    fo0 = grads(nets, theta, phi, pre, val, zero, MetaConfig(variant="first_order"))
    for a, b in zip(so0, fo0, strict=False):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-12, atol=1e-14)


def test_head_only_adapts_only_the_heads() -> None:
    nets = tiny_nets()
    theta, phi = nets.init_params(0)
    pre, _ = data(nets, 1)
    res = adapt_step(nets, theta, phi, pre[0], INNER, variant_spec(nets, "head_only"))
    for k in nets.policy_keys:
        if k in nets.head_keys:
            assert not torch.equal(res.theta[k], theta[k]), k
        else:
            assert res.theta[k] is theta[k], k
    for k in nets.value_keys:
        if k in nets.value_head_keys:
            assert not torch.equal(res.phi[k], phi[k]), k
        else:
            assert res.phi[k] is phi[k], k
    assert set(nets.head_keys) == {"mu.weight", "mu.bias", "log_std"}


def test_meta_sgd_step_sizes_get_gradients_that_match_finite_differences() -> None:
    nets = tiny_nets()
    theta, phi = nets.init_params(3)
    pre, val = data(nets)
    lrs = {k: torch.full_like(v.detach(), INNER.alpha).requires_grad_(True) for k, v in theta.items()}
    vlrs = {k: torch.full_like(v.detach(), INNER.omega).requires_grad_(True) for k, v in phi.items()}
    grads(nets, theta, phi, pre, val, INNER, MetaConfig(variant="meta_sgd"), lrs, vlrs)
    g = {k: v.grad.clone() for k, v in lrs.items()}
    assert all(torch.isfinite(x).all() for x in g.values())
    assert sum(float(x.abs().sum()) for x in g.values()) > 0
    assert all(float(v.grad.abs().sum()) > 0 for v in vlrs.values())
    d = random_direction(lrs, 5)
    fd = directional_fd(lambda lr: losses(nets, theta, phi, pre, val, INNER, "meta_sgd", lr, vlrs)[0], lrs, d)
    an = sum(float((g[k] * d[k]).sum()) for k in lrs)
    assert an == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_meta_sgd_iteration_moves_the_step_sizes() -> None:
    nets = tiny_nets(torch.float32)
    ml = MetaLearner(nets, dataclasses.replace(INNER, segment_steps=8), MetaConfig(variant="meta_sgd", beta=1e-2))
    before = {k: v.detach().clone() for k, v in ml.lrs.items()}
    ml.iteration(SyntheticSampler(), TASKS, seed=0)
    assert any(not torch.equal(before[k], ml.lrs[k]) for k in before)


def test_dice_keeps_the_loss_and_changes_the_gradient() -> None:
    nets = tiny_nets()
    theta, phi = nets.init_params(4)
    pre, val = data(nets)
    plain = grads(nets, theta, phi, pre, val, INNER, MetaConfig(variant="second_order"))
    dice = grads(nets, theta, phi, pre, val, INNER, MetaConfig(variant="second_order", dice=True))
    assert max(float((plain[0][k] - dice[0][k]).abs().max()) for k in theta) > 1e-6
    for k in phi:  # DiCE touches the policy objective only
        torch.testing.assert_close(plain[1][k], dice[1][k])
    out_plain = meta_gradient(nets, leaves(theta), leaves(phi), pre, val, INNER, MetaConfig())
    out_dice = meta_gradient(nets, leaves(theta), leaves(phi), pre, val, INNER, MetaConfig(dice=True))
    assert out_plain["loss"] == pytest.approx(out_dice["loss"], rel=1e-12)


def test_shared_encoder_runs_and_value_uses_policy_features() -> None:
    nets = tiny_nets(shared=True)
    theta, phi = nets.init_params(0)
    assert not any(k.startswith("encoder.") for k in phi)
    pre, val = data(nets, 2)
    g_th, g_ph = grads(nets, theta, phi, pre, val, INNER, MetaConfig())
    assert all(torch.isfinite(g).all() for g in list(g_th.values()) + list(g_ph.values()))
    obs = np.zeros((3,) + OBS, np.uint8)
    assert values(nets, phi, obs, theta).shape == (3,)


def test_act_fn_groups_rows_by_task_and_reports_logp() -> None:
    nets = tiny_nets(torch.float32)
    th0, _ = nets.init_params(0)
    th1 = {k: v.detach().clone() for k, v in th0.items()}
    th1["mu.bias"] = torch.tensor([3.0, -3.0])
    obs = np.random.default_rng(0).integers(0, 256, size=(4,) + OBS, dtype=np.uint8)
    act = make_act_fn(nets, [th0, th1], deterministic=True)
    a, ex = act(obs, np.array([0, 1, 0, 1]))
    assert a.shape == (4, 2) and a.dtype == np.float32
    assert np.all(a[[1, 3], 0] > 0.99) and np.all(np.abs(a[[0, 2]]) < 0.5)
    lp = policy_dist(nets, th1, obs[[1]]).log_prob(torch.as_tensor(a[[1]])).item()
    assert ex["logp"][1] == pytest.approx(lp, rel=1e-5)
    g = torch.Generator().manual_seed(0)
    a1, _ = make_act_fn(nets, [th0], generator=g)(obs, np.zeros(4, int))
    g.manual_seed(0)
    a2, _ = make_act_fn(nets, [th0], generator=g)(obs, np.zeros(4, int))
    np.testing.assert_array_equal(a1, a2)
    # the copied inference module acts like the functional policy (64 px CNN, float32, channels_last)
    big = build_networks((5, 64, 64), ModelConfig(), seed=0)
    th, _ = big.init_params(0)
    o = np.random.default_rng(1).integers(0, 256, size=(3, 5, 64, 64), dtype=np.uint8)
    mean, _ = make_act_fn(big, [th], deterministic=True)(o, np.zeros(3, int))
    mu, _ = policy_mean_log_std(big, th, o)
    np.testing.assert_allclose(mean, mu.detach().numpy(), rtol=1e-5, atol=1e-6)


def test_iteration_is_reproducible_and_state_dict_round_trips() -> None:
    nets = tiny_nets(torch.float32)
    inner = dataclasses.replace(INNER, segment_steps=8, steps=2, fresh_data=True)
    a = MetaLearner(nets, inner, MetaConfig(), seed=0)
    a.iteration(SyntheticSampler(), TASKS, seed=0)
    b = MetaLearner(nets, inner, MetaConfig(), seed=7)
    b.load_state_dict(a.state_dict())
    sa = a.iteration(SyntheticSampler(), TASKS, seed=1).as_dict()
    sb = b.iteration(SyntheticSampler(), TASKS, seed=1).as_dict()
    for k in ("meta/loss", "critic/loss", "meta/post_adapt_return", "meta/grad_norm"):
        assert sa[k] == sb[k], k
    for k in a.theta:
        torch.testing.assert_close(a.theta[k], b.theta[k], rtol=0, atol=0)
    assert sa["rollout/env_steps"] == 3 * 8 * 1 * 3  # 2 fresh inner segments + validation, 3 tasks
    for key in ("meta/pre_adapt_return", "meta/post_adapt_return", "meta/loss", "meta/grad_norm",
                "critic/loss", "time/sample_s", "meta/rejected"):
        assert key in sa


def test_non_finite_update_is_rejected_then_raises() -> None:
    nets = tiny_nets(torch.float32)
    ml = MetaLearner(nets, dataclasses.replace(INNER, segment_steps=6), MetaConfig(), max_rejections=3)
    before = {k: v.detach().clone() for k, v in ml.theta.items()}
    bad = SyntheticSampler(nan_reward=True)
    s = ml.iteration(bad, TASKS[:2], seed=0).as_dict()
    assert s["meta/rejected"] == 1.0 and ml.outer.backoff == 0.5
    for k in before:
        torch.testing.assert_close(ml.theta[k], before[k], rtol=0, atol=0)
    assert ml.state_dict()["outer"]["backoff"] == 0.5
    ml.iteration(bad, TASKS[:2], seed=1)
    with pytest.raises(NonFiniteError, match="3 consecutive"):
        ml.iteration(bad, TASKS[:2], seed=2)


def test_pretrain_rejects_non_finite_too() -> None:
    from adaptdrive.config import PretrainConfig
    from adaptdrive.learn.baselines import PretrainLearner

    nets = tiny_nets(torch.float32)
    pl = PretrainLearner(nets, dataclasses.replace(INNER, segment_steps=6), PretrainConfig(), max_rejections=2)
    assert pl.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()["train/rejected"] == 0.0
    assert pl.iteration(SyntheticSampler(nan_reward=True), TASKS, seed=1).as_dict()["train/rejected"] == 1.0
    with pytest.raises(NonFiniteError):
        pl.iteration(SyntheticSampler(nan_reward=True), TASKS, seed=2)


def test_gaussian_kl_matches_torch_and_trust_region_bounds_the_step() -> None:
    from adaptdrive.learn.adapt import trust_region_step
    from adaptdrive.learn.policy import gaussian_kl

    nets = tiny_nets()
    theta, _ = nets.init_params(1)
    obs = torch.as_tensor(np.random.default_rng(0).integers(0, 256, (16, *OBS)), dtype=torch.uint8)
    old = {k: v.detach() for k, v in theta.items()}
    d = random_direction(old, 5)
    new = {k: old[k] + 0.5 * d[k] for k in old}
    ref = torch.distributions.kl_divergence(policy_dist(nets, old, obs), policy_dist(nets, new, obs)).mean()
    assert float(gaussian_kl(nets, old, new, obs)) == pytest.approx(float(ref), rel=1e-9)
    assert float(gaussian_kl(nets, old, old, obs)) == pytest.approx(0.0, abs=1e-12)
    full = float(ref)
    # a step above the bound is shrunk along its own direction until the KL meets the bound
    out, kl, scale = trust_region_step(nets, old, new, obs, max_kl=full / 20)
    assert 0 < scale < 1 and kl <= full / 20
    for k in old:
        assert torch.allclose(out[k] - old[k], scale * (new[k] - old[k]), atol=1e-12)
    assert float(gaussian_kl(nets, old, out, obs)) == pytest.approx(kl, rel=1e-9)
    # a step inside the bound is kept as it is
    out, kl, scale = trust_region_step(nets, old, new, obs, max_kl=2 * full)
    assert scale == 1.0 and all(torch.equal(out[k], new[k]) for k in old)


def test_outer_steps_reuse_the_iteration_data_with_the_clipped_surrogate() -> None:
    nets = tiny_nets(torch.float32)
    inner = dataclasses.replace(INNER, segment_steps=8)
    one = MetaLearner(nets, inner, MetaConfig(beta=1e-2), seed=0)
    three = MetaLearner(nets, inner, MetaConfig(beta=1e-2, outer_steps=3), seed=0)
    for k in one.theta:
        torch.testing.assert_close(one.theta[k], three.theta[k])
    s1 = one.iteration(SyntheticSampler(), TASKS, seed=0)
    s3 = three.iteration(SyntheticSampler(), TASKS, seed=0)
    assert s1.env_steps == s3.env_steps  # no new data for the extra steps
    d3 = s3.as_dict()
    assert one.opt_theta.state_dict()["state"][0]["step"] == 1
    assert three.opt_theta.state_dict()["state"][0]["step"] == 3
    assert three.opt_phi.state_dict()["state"][0]["step"] == 3
    assert any(not torch.equal(one.theta[k], three.theta[k]) for k in one.theta)
    assert d3["meta/rejected"] == 0.0


def test_outer_minibatches_split_the_meta_batch_into_steps() -> None:
    nets = tiny_nets(torch.float32)
    inner = dataclasses.replace(INNER, segment_steps=8)
    ml = MetaLearner(nets, inner, MetaConfig(beta=1e-2, outer_steps=2, outer_minibatches=2), seed=0)
    before = {k: v.detach().clone() for k, v in ml.theta.items()}
    d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
    assert ml.opt_theta.state_dict()["state"][0]["step"] == 4  # 2 passes x 2 minibatches of tasks
    assert d["meta/rejected"] == 0.0 and any(not torch.equal(before[k], ml.theta[k]) for k in before)


@pytest.mark.parametrize("variant", ["second_order", "meta_sgd"])
def test_tasks_on_threads_give_the_same_meta_gradient_bit_for_bit(variant: str) -> None:
    # each task's ops run on one core either way and the gradients are summed in task order
    nets = tiny_nets()
    pre, val = data(nets)
    meta = MetaConfig(variant=variant, dice=True)
    ml = MetaLearner(nets, INNER, meta, seed=0)
    out = {}
    for threads in (1, 3):
        for p in [*ml.theta.values(), *ml.phi.values(), *ml.lrs.values(), *ml.value_lrs.values()]:
            p.grad = None
        losses = meta_gradient(nets, ml.theta, ml.phi, pre, val, INNER, meta, ml.lrs, ml.value_lrs, threads=threads)
        out[threads] = (losses, {k: v.grad.clone() for k, v in {**ml.theta, **ml.phi}.items()},
                        {k: v.grad.clone() for k, v in ml.lrs.items()})
    assert out[1][0] == out[3][0]
    for a, b in ((out[1][1], out[3][1]), (out[1][2], out[3][2])):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), k


def test_meta_iteration_with_the_tasks_on_threads_equals_one_thread() -> None:
    nets = tiny_nets(torch.float32)
    inner = dataclasses.replace(INNER, segment_steps=8)
    meta = MetaConfig(beta=1e-2, outer_steps=2, outer_minibatches=1)
    runs = []
    for threads in (1, 2):
        ml = MetaLearner(nets, inner, meta, seed=0)
        torch.set_num_threads(threads)  # the learner runs the tasks of an outer step on its torch threads
        try:
            d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
        finally:
            torch.set_num_threads(1)
        runs.append((d, {k: v.detach().clone() for k, v in ml.theta.items()}))
    assert runs[0][0]["meta/loss"] == pytest.approx(runs[1][0]["meta/loss"], rel=1e-6)
    for k in runs[0][1]:
        torch.testing.assert_close(runs[0][1][k], runs[1][1][k], rtol=1e-6, atol=1e-7)
