"""Reptile's outer update (``meta.variant: reptile``, Nichol, Achiam & Schulman 2018; issue 23, item 3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_meta_gradient import INNER, TASKS, SyntheticSampler, synthetic_segment, tiny_nets

from adaptdrive.config import AdaptConfig, MetaConfig, load_config
from adaptdrive.errors import ConfigError
from adaptdrive.learn.inner import actor_critic_losses, critic_loss, segment_tensors, td_errors
from adaptdrive.learn.meta import MetaLearner, adapt_task, meta_gradient, reptile_direction
from adaptdrive.learn.policy import values

pytestmark = pytest.mark.usefixtures("one_thread")

#: 3 fresh 8-step inner segments per task, no inner clipping (the hand computation below adds raw gradients)
K3 = dataclasses.replace(INNER, segment_steps=8, steps=3, fresh_data=True, max_grad_norm=0.0)


def _copy(params) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in params.items()}


def _spy(ml: MetaLearner) -> dict:
    """Record what the learner's Reptile step gets and the gradient Adam steps on."""
    seen: dict = {}
    real_step, real_opt = ml._reptile_step, ml.opt_theta.step

    def reptile_step(results, step_batches, inner_info):
        seen["results"], seen["batches"] = results, step_batches
        return real_step(results, step_batches, inner_info)

    def opt_step(*a, **kw):
        seen["grad"] = {k: p.grad.detach().clone() for k, p in ml.theta.items()}
        seen["phi_grad"] = {k: p.grad.detach().clone() for k, p in ml.phi.items()}
        return real_opt(*a, **kw)

    ml._reptile_step, ml.opt_theta.step = reptile_step, opt_step
    return seen


# ------------------------------------------------------------------ 1. the hand computation
def test_one_task_k_sgd_steps_then_a_plain_step_is_theta_plus_beta_times_the_inner_move() -> None:
    # data-given: theta'_K by hand (K raw policy-gradient ascent steps at alpha, critic steps at omega)
    nets = tiny_nets()
    theta, phi = nets.init_params(0)
    rng = np.random.default_rng(0)
    batches = [segment_tensors(synthetic_segment(TASKS[0], rng, T=8), nets) for _ in range(3)]
    th, ph = theta, phi
    for b in batches:
        losses = actor_critic_losses(nets, th, ph, b, K3)
        g_ph = torch.autograd.grad(losses.critic, list(ph.values()))
        g_th = torch.autograd.grad(losses.objective, list(th.values()))
        ph = {k: (v - K3.omega * g).detach().requires_grad_(True) for (k, v), g in zip(ph.items(), g_ph, strict=True)}
        th = {k: (v + K3.alpha * g).detach().requires_grad_(True) for (k, v), g in zip(th.items(), g_th, strict=True)}
    spec = MetaLearner(nets, K3, MetaConfig(variant="reptile")).spec
    res, _ = adapt_task(nets, theta, phi, batches, K3, spec, None, None, False)
    for k in theta:
        torch.testing.assert_close(res.theta[k], th[k], rtol=0, atol=1e-12)
    d_theta, d_phi = reptile_direction(theta, phi, [res])
    beta = 0.3
    leaves = _copy(theta)
    params = [v.requires_grad_(True) for v in leaves.values()]
    for p, k in zip(params, leaves, strict=True):
        p.grad = d_theta[k]
    torch.optim.SGD(params, lr=beta).step()
    moved = 0.0
    for k in theta:  # Nichol et al.'s Alg. 2 with one task: theta + beta (theta' - theta)
        want = theta[k].detach() + beta * (th[k].detach() - theta[k].detach())
        torch.testing.assert_close(leaves[k].detach(), want, rtol=0, atol=1e-12)
        moved += float((want - theta[k].detach()).abs().sum())
    for k in phi:
        torch.testing.assert_close(d_phi[k], phi[k].detach() - ph[k].detach(), rtol=0, atol=1e-12)
    assert moved > 0


def test_learner_hands_adam_the_mean_of_theta_minus_adapted_over_tasks() -> None:
    nets = tiny_nets()
    beta = 1e-2
    ml = MetaLearner(nets, K3, MetaConfig(variant="reptile", beta=beta, max_grad_norm=0.0), seed=0)
    theta0, phi0 = _copy(ml.theta), _copy(ml.phi)
    seen = _spy(ml)
    d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
    assert d["meta/rejected"] == 0.0 and d["meta/outer_updates"] == 1.0
    results, batches = seen["results"], seen["batches"]
    assert len(results) == len(TASKS) and len(batches) == K3.steps
    for i, r in enumerate(results):  # each theta'_i is the k inner steps from theta on its own segments
        th, ph = _copy(theta0), _copy(phi0)
        th = {k: v.requires_grad_(True) for k, v in th.items()}
        ph = {k: v.requires_grad_(True) for k, v in ph.items()}
        again, _ = adapt_task(nets, th, ph, [b[i] for b in batches], K3, ml.spec, None, None, False)
        for k in th:
            torch.testing.assert_close(r.theta[k].detach(), again.theta[k].detach(), rtol=0, atol=0)
    steps = []
    for k in theta0:
        want = torch.stack([theta0[k] - r.theta[k].detach() for r in results]).mean(0)
        torch.testing.assert_close(seen["grad"][k], want, rtol=0, atol=1e-15)
        assert want.abs().max() > 0, k
        # Adam's first step on g: theta - beta * g / (|g| + eps) (bias-corrected moments g and g^2)
        steps.append(beta * want / (want.abs() + 1e-8))
        torch.testing.assert_close(ml.theta[k].detach(), theta0[k] - steps[-1], rtol=1e-9, atol=1e-12)
    for k in phi0:  # critic: meta: the same treatment of phi
        want = torch.stack([phi0[k] - r.phi[k].detach() for r in results]).mean(0)
        torch.testing.assert_close(seen["phi_grad"][k], want, rtol=0, atol=1e-15)
    # no validation segment: 3 inner segments of 8 steps per task is every env step of the iteration
    assert d["rollout/env_steps"] == 3 * 3 * 8
    assert "meta/post_adapt_return" not in d
    for key in ("meta/pre_adapt_return", "meta/last_inner_return", "meta/loss", "meta/grad_norm", "critic/loss",
                "critic/adapted_loss", "meta/reptile_step_norm", "meta/reptile_task_step_norm",
                "critic/reptile_step_norm", "meta/lr_scale"):
        assert np.isfinite(d[key]), key
    # the direction's norm is at most the tasks' mean move; the step is Adam's
    assert 0 < d["meta/grad_norm"] <= d["meta/reptile_task_step_norm"] + 1e-12
    assert d["meta/reptile_step_norm"] == pytest.approx(float(torch.sqrt(sum((x * x).sum() for x in steps))))
    assert d["critic/loss"] == pytest.approx(d["critic/inner_loss"])
    assert d["meta/loss"] == pytest.approx(-d["meta/inner_objective"])


def test_regressed_critic_steps_along_the_regression_on_every_inner_row() -> None:
    nets = tiny_nets()
    ml = MetaLearner(nets, K3, MetaConfig(variant="reptile", critic="regress", max_grad_norm=0.0), seed=0)
    theta_start, phi0 = _copy(ml.theta), _copy(ml.phi)
    seen = _spy(ml)
    d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
    phi = {k: v.clone().requires_grad_(True) for k, v in phi0.items()}
    total = 0.0
    for i in range(len(TASKS)):  # targets of phi at the iteration's start, fixed; every inner batch's rows
        bs = [b[i] for b in seen["batches"]]
        targets = torch.cat([td_errors(nets, phi0, b, K3, theta_start)[0].reshape(-1) for b in bs])
        obs = torch.cat([b.obs for b in bs])
        total = total + critic_loss(targets - values(nets, phi, obs, theta_start)) / len(TASKS)
    total.backward()
    for k in phi0:
        torch.testing.assert_close(seen["phi_grad"][k], phi[k].grad, rtol=1e-10, atol=1e-12)
    assert d["critic/loss"] == pytest.approx(float(total.detach())) and "critic/reptile_step_norm" not in d


# ------------------------------------------------------------------ 2. nothing to move toward: nothing moves
@pytest.mark.parametrize("case", ["zero-inner-steps", "schedule-at-zero"])
def test_parameters_stay_bit_identical_without_an_inner_move_or_an_outer_step(case: str) -> None:
    nets = tiny_nets(torch.float32)
    if case == "zero-inner-steps":
        inner = dataclasses.replace(K3, alpha=0.0, omega=0.0)
        meta = MetaConfig(variant="reptile", beta=0.5, critic_lr=0.5)
    else:  # beta scaled to 0 by the linear schedule at the budget
        inner, meta = K3, MetaConfig(variant="reptile", lr_schedule="linear", env_step_budget=100)
    ml = MetaLearner(nets, inner, meta, seed=0)
    if case == "schedule-at-zero":
        ml.set_progress(1.0)
    theta0, phi0 = _copy(ml.theta), _copy(ml.phi)
    for it in range(2):
        d = ml.iteration(SyntheticSampler(), TASKS, seed=it).as_dict()
        assert d["meta/rejected"] == 0.0 and d["meta/reptile_step_norm"] == 0.0
    for k in theta0:
        assert torch.equal(ml.theta[k], theta0[k]), k
    for k in phi0:
        assert torch.equal(ml.phi[k], phi0[k]), k
    if case == "zero-inner-steps":
        assert d["meta/grad_norm"] == 0.0 and d["meta/reptile_task_step_norm"] == 0.0


# ------------------------------------------------------------------ 3. what makes no sense with Reptile
@pytest.mark.parametrize(("override", "key"), [("meta.outer_steps=2", "meta.outer_steps"),
                                               ("meta.outer_minibatches=2", "meta.outer_minibatches"),
                                               ("meta.outer_readapt=pass", "meta.outer_readapt"),
                                               ("meta.dice=true", "meta.dice"),
                                               ("meta.pre_update_weight=0.5", "meta.pre_update_weight")])
def test_reptile_refuses_the_outer_loss_options_naming_the_field(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key) as err:
        load_config(overrides=["meta.variant=reptile", override])
    msg = str(err.value)
    assert "\n" not in msg and "allowed:" in msg and "reptile" in msg
    load_config(overrides=[override] if key != "meta.outer_readapt" else [override, "meta.variant=first_order"])


def test_reptile_is_a_variant_and_has_no_meta_gradient_of_an_outer_loss() -> None:
    cfg = load_config(overrides=["meta.variant=reptile", "meta.critic=regress", "meta.inner_procedure=testtime",
                                 "meta.lr_schedule=linear", "meta.env_step_budget=1000"])
    assert cfg.meta.variant == "reptile"
    with pytest.raises(ConfigError, match="meta.variant"):
        load_config(overrides=["meta.variant=reptiles"])
    nets = tiny_nets()
    theta, phi = nets.init_params(0)
    with pytest.raises(ConfigError, match="meta.variant"):
        meta_gradient(nets, theta, phi, [], [], INNER, MetaConfig(variant="reptile"))


# ------------------------------------------------------------------ the test-time procedure, end to end
def test_reptile_over_the_testtime_inner_loop_collects_only_the_test_time_batches() -> None:
    nets = tiny_nets(torch.float32)
    adapt = AdaptConfig(steps_per_update=6, lr=0.2, critic_lr=0.1)
    meta = MetaConfig(variant="reptile", inner_procedure="testtime", testtime_updates=3)
    ml = MetaLearner(nets, dataclasses.replace(INNER, segment_steps=8), meta, seed=0, adapt=adapt)
    before = _copy(ml.theta)
    d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
    assert d["rollout/env_steps"] == 3 * 3 * 6 and d["meta/rejected"] == 0.0  # no 8-step validation segment
    assert any(not torch.equal(before[k], ml.theta[k]) for k in before)
    back = MetaLearner(nets, dataclasses.replace(INNER, segment_steps=8), meta, seed=5, adapt=adapt)
    back.load_state_dict(ml.state_dict())
    a = ml.iteration(SyntheticSampler(), TASKS, seed=1).as_dict()
    b = back.iteration(SyntheticSampler(), TASKS, seed=1).as_dict()
    assert a["meta/grad_norm"] == b["meta/grad_norm"]
    for k in ml.theta:
        assert torch.equal(ml.theta[k], back.theta[k]), k
    with pytest.raises(ConfigError, match="meta.variant"):  # a checkpoint resumes only under its variant
        MetaLearner(nets, INNER, MetaConfig(variant="first_order"), adapt=adapt).load_state_dict(ml.state_dict())


def test_meta_train_runs_reptile_with_the_testtime_inner_loop(tmp_path) -> None:
    from test_cli import tiny

    from adaptdrive.cli import main
    from adaptdrive.config import ExperimentConfig
    from adaptdrive.experiment import load_init
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.rundir import RunDir, load_checkpoint_file
    from adaptdrive.schema import from_dict

    root = tmp_path / "runs"
    sets = ["run.name=rp", "meta.inner_procedure=testtime", "meta.variant=reptile", "meta.testtime_updates=2",
            "meta.critic=regress", "meta.lr_schedule=linear", "meta.env_step_budget=160", "run.eval_every=2",
            "run.eval_tasks=1"]
    assert main(["meta-train", *tiny(root, *sets)]) == 0
    rows = RunDir(root / "rp").rows()
    its = [r for r in rows if r["kind"] == "iteration"]
    # 2 tasks x 2 test-time batches of adapt.steps_per_update 20, no validation segment
    assert [r["rollout/env_steps"] for r in its] == [80.0, 80.0]
    assert its[1]["meta/lr_scale"] == pytest.approx(0.5)
    for r in its:
        assert r["meta/outer_updates"] == 1.0 and r["meta/reptile_step_norm"] > 0
        assert "meta/post_adapt_return" not in r and "meta/last_inner_return" in r and r["critic/loss"] > 0
    assert any(r["kind"] == "eval-train" and r["adapted"] for r in rows)
    state = load_checkpoint_file(RunDir(root / "rp").checkpoint_path("meta-train", 0))
    cfg = from_dict(ExperimentConfig, state["config"])
    assert cfg.meta.variant == "reptile"
    theta, _, method = load_init(state, build_networks(cfg.env.obs_shape, cfg.model), 0)
    assert method == "meta" and theta
