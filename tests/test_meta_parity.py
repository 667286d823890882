"""Meta-RL at parity with Pre-RL (issue 23): step-size schedule, row minibatches, the pre-update term, the critic."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_meta_gradient import INNER, TASKS, SyntheticSampler, data, tiny_nets

from adaptdrive.config import InnerConfig, MetaConfig, load_config
from adaptdrive.errors import ConfigError
from adaptdrive.learn.inner import critic_loss, td_errors
from adaptdrive.learn.meta import MetaLearner, adapt_task, outer_backward
from adaptdrive.learn.policy import values
from adaptdrive.learn.rules import flatten_for_epochs

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = dataclasses.replace(INNER, segment_steps=8)


def _leaves(ml: MetaLearner) -> list[torch.Tensor]:
    return [*ml.theta.values(), *ml.lrs.values(), *ml.phi.values(), *ml.value_lrs.values()]


def _grads(ml: MetaLearner, **kw) -> dict[str, torch.Tensor]:
    for p in _leaves(ml):
        p.grad = None
    outer_backward(ml.nets, _leaves(ml), **kw)
    out = {f"theta.{k}": v.grad for k, v in ml.theta.items()} | {f"phi.{k}": v.grad for k, v in ml.phi.items()}
    return {k: torch.zeros(0) if g is None else g.clone() for k, g in out.items()}


def _jobs(ml: MetaLearner, pre, inner: InnerConfig):
    return [(lambda tn, b=b: adapt_task(tn, ml.theta, ml.phi, [b] * inner.steps, inner, ml.spec, None, None, False))
            for b in pre]


# ------------------------------------------------------------------ 1. the step-size schedule
def test_linear_schedule_decays_beta_and_the_critic_step_and_is_saved() -> None:
    nets = tiny_nets(torch.float32)
    for schedule, want in (("constant", 1.0), ("linear", 0.25)):
        meta = MetaConfig(beta=1e-2, critic_lr=2e-2, lr_schedule=schedule, env_step_budget=1000)
        ml = MetaLearner(nets, SMALL, meta, seed=0)
        ml.set_progress(0.75)
        d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
        assert d["meta/lr_scale"] == pytest.approx(want)
        assert ml.opt_theta.param_groups[0]["lr"] == pytest.approx(1e-2 * want)
        assert ml.opt_phi.param_groups[0]["lr"] == pytest.approx(2e-2 * want)
    # the progress travels with the checkpoint: a resumed learner steps at the same size
    back = MetaLearner(nets, SMALL, meta, seed=3)
    back.load_state_dict(ml.state_dict())
    assert back.progress == pytest.approx(0.75)
    ml.set_progress(1.0)
    assert ml.iteration(SyntheticSampler(), TASKS, seed=1).as_dict()["meta/lr_scale"] == 0.0


def test_linear_schedule_without_a_budget_is_refused_naming_the_field() -> None:
    with pytest.raises(ConfigError, match="meta.lr_schedule"):
        load_config(overrides=["meta.lr_schedule=linear"])
    assert load_config(overrides=["meta.lr_schedule=linear", "meta.env_step_budget=4096"]).meta.lr_schedule == "linear"
    with pytest.raises(ConfigError, match="meta.env_step_budget"):
        MetaLearner(tiny_nets(torch.float32), SMALL, MetaConfig(lr_schedule="linear"))
    with pytest.raises(ConfigError, match="outer_minibatch_by"):
        load_config(overrides=["meta.outer_minibatch_by=steps"])


# ------------------------------------------------------------------ 2. row minibatches
def test_row_minibatches_take_every_task_and_as_many_steps_as_asked() -> None:
    nets = tiny_nets(torch.float32)
    meta = MetaConfig(beta=1e-2, outer_steps=2, outer_minibatches=5, outer_minibatch_by="rows")
    ml = MetaLearner(nets, SMALL, meta, seed=0)
    before = {k: v.detach().clone() for k, v in ml.theta.items()}
    d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
    # 5 minibatches with 3 tasks: impossible by tasks (at most 3), here 2 passes x 5
    assert ml.opt_theta.state_dict()["state"][0]["step"] == 10 and d["meta/outer_updates"] == 10
    assert d["meta/rejected"] == 0.0 and any(not torch.equal(before[k], ml.theta[k]) for k in before)
    with pytest.raises(ConfigError, match="meta.outer_minibatches"):  # 8-step segments cannot give 9 parts
        MetaLearner(nets, SMALL, MetaConfig(outer_minibatches=9, outer_minibatch_by="rows")).iteration(
            SyntheticSampler(), TASKS, seed=0)
    parts = ml._row_parts(37, 5)
    assert sorted(torch.cat(parts).tolist()) == list(range(37)) and len(parts) == 5


@pytest.mark.parametrize("variant", ["second_order", "first_order"])
def test_row_parts_average_to_the_whole_segment_meta_gradient(variant: str) -> None:
    # equal parts: the mean of the parts' losses is the whole segment's loss, so is the gradient
    nets = tiny_nets()
    pre, val = data(nets)
    ml = MetaLearner(nets, INNER, MetaConfig(variant=variant), seed=0)
    rows = val[0].steps
    assert rows % 4 == 0
    whole = _grads(ml, jobs=_jobs(ml, pre, INNER), val_batches=val, inner=INNER, dice=False)
    perm = torch.randperm(rows, generator=torch.Generator().manual_seed(0))
    acc = {k: torch.zeros_like(g) for k, g in whole.items()}
    for part in torch.tensor_split(perm, 4):
        g = _grads(ml, jobs=_jobs(ml, pre, INNER), val_batches=val, inner=INNER, dice=False,
                   val_rows=[part] * len(val))
        assert any(not torch.allclose(g[k], whole[k]) for k in whole)  # a part is not the whole segment
        for k in acc:
            acc[k] += g[k] / 4
    for k in whole:
        assert whole[k].numel(), k
        torch.testing.assert_close(acc[k], whole[k], rtol=1e-9, atol=1e-12)
    # advantages and targets held from the same adapted parameters (outer_readapt: pass) give the same part
    from adaptdrive.learn.inner import advantages

    fixed = []
    for b, v in zip(pre, val, strict=True):
        res, _ = adapt_task(nets, ml.theta, ml.phi, [b], INNER, ml.spec, None, None, False)
        with torch.no_grad():
            targets, deltas = td_errors(nets, {k: x.detach() for k, x in res.phi.items()}, v, INNER,
                                        {k: x.detach() for k, x in res.theta.items()})
        fixed.append((advantages(deltas, INNER), targets.reshape(-1)))
    held = _grads(ml, jobs=_jobs(ml, pre, INNER), val_batches=val, inner=INNER, dice=False,
                  val_rows=[part] * len(val), fixed=fixed)
    for k in held:
        torch.testing.assert_close(held[k], g[k], rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------ 3. the pre-update term
def test_pre_update_term_is_the_actor_critic_loss_at_theta() -> None:
    # with alpha = omega = 0 the adapted parameters are theta, phi; scoring the pre-update segment
    # as validation too, MAML's outer loss equals the pre-update term: weight 1 doubles the gradient
    nets = tiny_nets()
    pre, _ = data(nets)
    inner = dataclasses.replace(INNER, alpha=0.0, omega=0.0, entropy_coef=0.0)
    ml = MetaLearner(nets, inner, MetaConfig(pre_update_weight=1.0), seed=0)
    flats = [flatten_for_epochs(nets, ml.theta, ml.phi, [b], inner) for b in pre]
    extras = [ml._extra_loss(f, None, b, None, None) for f, b in zip(flats, pre, strict=True)]
    plain = _grads(ml, jobs=_jobs(ml, pre, inner), val_batches=pre, inner=inner, dice=False)
    both = _grads(ml, jobs=_jobs(ml, pre, inner), val_batches=pre, inner=inner, dice=False, extras=extras)
    for k in plain:
        assert plain[k].numel() and plain[k].abs().max() > 0, k
        torch.testing.assert_close(both[k], 2 * plain[k], rtol=1e-9, atol=1e-12)


def test_pre_update_weight_zero_is_maml_and_a_weight_changes_the_step() -> None:
    nets = tiny_nets(torch.float32)
    runs = {}
    for w in (0.0, 1.0):
        ml = MetaLearner(nets, SMALL, MetaConfig(beta=1e-2, outer_steps=2, pre_update_weight=w), seed=0)
        d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
        runs[w] = (d, {k: v.detach().clone() for k, v in ml.theta.items()})
    assert "meta/pre_update_loss" not in runs[0.0][0] and "meta/pre_update_loss" in runs[1.0][0]
    assert runs[0.0][0]["meta/loss"] == pytest.approx(runs[1.0][0]["meta/loss"], rel=0.5)
    assert any(not torch.equal(runs[0.0][1][k], runs[1.0][1][k]) for k in runs[0.0][1])


# ------------------------------------------------------------------ 4. the critic
def test_regressed_critic_gets_only_the_regression_gradient() -> None:
    nets = tiny_nets()
    pre, val = data(nets)
    ml = MetaLearner(nets, INNER, MetaConfig(critic="regress"), seed=0)
    flats = [flatten_for_epochs(nets, ml.theta, ml.phi, [b], INNER) for b in pre]
    with torch.no_grad():
        vt = [td_errors(nets, ml.phi, b, INNER, ml.theta)[0].reshape(-1) for b in val]
    extras = [ml._extra_loss(f, None, b, t, None) for f, b, t in zip(flats, val, vt, strict=True)]
    got = _grads(ml, jobs=_jobs(ml, pre, INNER), val_batches=val, inner=INNER, dice=False, extras=extras,
                 adapted_critic=False)
    maml = _grads(ml, jobs=_jobs(ml, pre, INNER), val_batches=val, inner=INNER, dice=False)
    for p in ml.phi.values():
        p.grad = None
    total = 0.0
    for f, b, t in zip(flats, val, vt, strict=True):
        obs, targets = torch.cat([f.obs, b.obs]), torch.cat([f.targets, t])
        total = total + critic_loss(targets - values(nets, ml.phi, obs, ml.theta)) / len(val)
    total.backward()
    for k in ml.theta:  # the policy's meta-gradient is MAML's (the critic losses do not reach theta)
        torch.testing.assert_close(got[f"theta.{k}"], maml[f"theta.{k}"], rtol=1e-9, atol=1e-12)
    for k, p in ml.phi.items():
        torch.testing.assert_close(got[f"phi.{k}"], p.grad, rtol=1e-9, atol=1e-12)
        assert not torch.allclose(got[f"phi.{k}"], maml[f"phi.{k}"]), k


def test_outer_critic_loss_is_logged_under_pre_rls_name() -> None:
    nets = tiny_nets(torch.float32)
    for critic in ("meta", "regress"):
        ml = MetaLearner(nets, SMALL, MetaConfig(critic=critic, outer_minibatches=2, outer_minibatch_by="rows"),
                         seed=0)
        d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
        assert d["meta/rejected"] == 0.0
        # critic/loss: the loss the outer critic step minimised (Pre-RL logs its critic's under the same key)
        assert d["critic/loss"] > 0 and d["critic/adapted_loss"] > 0
        if critic == "meta":
            assert d["critic/loss"] == d["critic/adapted_loss"]


# ------------------------------------------------------------------ the cheaper re-adaptation
def test_readapt_per_pass_equals_per_step_with_one_step_per_pass_and_adapts_once_per_pass(monkeypatch) -> None:
    import adaptdrive.learn.meta as meta_mod

    nets = tiny_nets(torch.float32)
    out = {}
    for readapt in ("step", "pass"):
        ml = MetaLearner(nets, SMALL, MetaConfig(beta=1e-2, outer_steps=3, variant="first_order",
                                                 outer_readapt=readapt), seed=0)
        ml.iteration(SyntheticSampler(), TASKS, seed=0)
        out[readapt] = {k: v.detach().clone() for k, v in ml.theta.items()}
    for k in out["step"]:  # one step per pass: the held update is the one the step would compute
        torch.testing.assert_close(out["pass"][k], out["step"][k], rtol=1e-5, atol=1e-6)
    calls = []
    real = meta_mod.adapt_task
    monkeypatch.setattr(meta_mod, "adapt_task", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    for readapt, want in (("step", 3 * (2 * 4 - 1)), ("pass", 3 * (2 - 1))):
        calls.clear()
        ml = MetaLearner(nets, SMALL, MetaConfig(beta=1e-2, outer_steps=2, outer_minibatches=4, variant="first_order",
                                                 outer_minibatch_by="rows", outer_readapt=readapt), seed=0)
        d = ml.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
        assert d["meta/outer_updates"] == 8 and len(calls) == want, readapt  # 3 tasks, 8 steps, 2 passes
    with pytest.raises(ConfigError, match="meta.outer_readapt"):
        MetaLearner(nets, SMALL, MetaConfig(outer_readapt="pass"))


# ------------------------------------------------------------------ the test-time procedure as the inner loop
def test_testtime_inner_loop_is_the_test_time_rule_update_for_update() -> None:
    import numpy as np
    from test_meta_gradient import synthetic_segment

    from adaptdrive.config import AdaptConfig
    from adaptdrive.learn.inner import segment_tensors
    from adaptdrive.learn.rules import make_rule

    nets = tiny_nets()
    adapt = AdaptConfig(steps_per_update=6, lr=0.2, critic_lr=0.1)
    meta = MetaConfig(variant="first_order", inner_procedure="testtime", testtime_updates=3)
    ml = MetaLearner(nets, SMALL, meta, seed=0, adapt=adapt)
    assert (ml.inner.steps, ml.inner.segment_steps, ml.inner.alpha, ml.inner.omega) == (3, 6, 0.2, 0.1)
    assert ml.inner.fresh_data and ml.val_steps == SMALL.segment_steps
    rng = np.random.default_rng(0)
    batches = [segment_tensors(synthetic_segment(TASKS[0], rng, T=6, E=1), nets) for _ in range(3)]
    res, _ = adapt_task(nets, ml.theta, ml.phi, batches, ml.inner, ml.spec, None, None, False)
    rule = make_rule(nets, ml.theta, ml.phi, SMALL, adapt)  # what `adaptdrive adapt` runs for Meta-RL
    for b in batches:
        assert rule.update(b) is not None
    for k in ml.theta:
        torch.testing.assert_close(res.theta[k], rule.theta[k], rtol=0, atol=1e-12)
    for k in ml.phi:
        torch.testing.assert_close(res.phi[k], rule.phi[k], rtol=0, atol=1e-12)
    # an iteration: 3 fresh 6-step batches per task, then the 8-step validation segment
    ml32 = MetaLearner(tiny_nets(torch.float32), SMALL, meta, seed=0, adapt=adapt)
    d = ml32.iteration(SyntheticSampler(), TASKS, seed=0).as_dict()
    assert d["rollout/env_steps"] == 3 * (3 * 6 + 8) and d["meta/rejected"] == 0.0


@pytest.mark.parametrize(("adapt_kw", "key"), [({"rule": "ppo", "lr": 1e-4, "critic_lr": 1e-4}, "adapt.rule"),
                                               ({"optimizer": "adam"}, "adapt.optimizer"),
                                               ({"max_kl": 0.01}, "adapt.max_kl"),
                                               ({"critic_warmup_steps": 100}, "adapt.critic_warmup_steps"),
                                               ({"lr_schedule": "linear"}, "adapt.lr_schedule"),
                                               ({"params": "head"}, "adapt.params")])
def test_testtime_inner_loop_refuses_rules_it_cannot_run(adapt_kw: dict, key: str) -> None:
    from adaptdrive.config import AdaptConfig

    meta = MetaConfig(variant="first_order", inner_procedure="testtime")
    with pytest.raises(ConfigError, match=key):
        MetaLearner(tiny_nets(torch.float32), SMALL, meta, adapt=AdaptConfig(**adapt_kw))
    with pytest.raises(ConfigError, match="meta.inner_procedure"):
        MetaLearner(tiny_nets(torch.float32), SMALL, meta)


def test_meta_train_runs_the_testtime_inner_loop_and_its_checkpoint_loads(tmp_path) -> None:
    from test_cli import tiny

    from adaptdrive.cli import main
    from adaptdrive.experiment import load_init
    from adaptdrive.rundir import RunDir, load_checkpoint_file

    root = tmp_path / "runs"
    sets = ["run.name=tt", "meta.inner_procedure=testtime", "meta.variant=first_order", "meta.testtime_updates=2",
            "meta.outer_minibatch_by=rows", "meta.outer_minibatches=3", "meta.pre_update_weight=1.0",
            "meta.critic=regress", "meta.lr_schedule=linear", "meta.env_step_budget=280", "run.eval_every=2",
            "run.eval_tasks=1"]
    assert main(["meta-train", *tiny(root, *sets)]) == 0
    its = [r for r in RunDir(root / "tt").rows() if r["kind"] == "iteration"]
    # 2 tasks x (2 test-time batches of adapt.steps_per_update 20 + the 30-step validation segment)
    assert [r["rollout/env_steps"] for r in its] == [140.0, 140.0]
    assert its[1]["meta/lr_scale"] == pytest.approx(0.5) and its[0]["meta/outer_updates"] == 3
    # the evaluation after the inner loop ran the learner's (test-time) inner loop
    assert any(r["kind"] == "eval-train" and r["adapted"] for r in RunDir(root / "tt").rows())
    state = load_checkpoint_file(RunDir(root / "tt").checkpoint_path("meta-train", 0))
    from adaptdrive.config import ExperimentConfig
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.schema import from_dict

    cfg = from_dict(ExperimentConfig, state["config"])
    theta, _, method = load_init(state, build_networks(cfg.env.obs_shape, cfg.model), 0)
    assert method == "meta" and theta
