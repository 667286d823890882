"""Meta-RL's batched outer step (MetaLearner._batched_outer_backward): the per-task path's gradients, in one pass."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_meta_gradient import INNER, TASKS, SyntheticSampler, tiny_nets

import adaptdrive.learn.meta as meta_mod
from adaptdrive.config import MetaConfig, ModelConfig
from adaptdrive.learn.meta import MetaLearner
from adaptdrive.learn.policy import build_networks, policy_dist, shifted_log_prob, shifted_values, values
from adaptdrive.sampling.base import Segment

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = dataclasses.replace(INNER, segment_steps=8)
#: the parity regime's outer loop (configs/paper-embedded.yaml) at toy scale
PARITY = dict(beta=1e-2, critic_lr=2e-2, outer_steps=2, outer_minibatches=4, outer_minibatch_by="rows",
              variant="first_order", outer_readapt="pass", pre_update_weight=1.0, critic="regress")


def _stacked(params: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([p[k] for p in params]) for k in params[0]}


@pytest.mark.parametrize("obs_shape, model", [((3, 16, 16), ModelConfig(channels=[3], hidden=8)),
                                              ((7,), ModelConfig(mlp_hidden=[8, 8])),
                                              ((7,), ModelConfig(mlp_hidden=[8], shared_encoder=True))])
def test_shifted_forwards_equal_the_per_task_ones(obs_shape, model) -> None:
    nets = build_networks(obs_shape, model, dtype=torch.float64)
    theta, phi = nets.init_params(0)
    sets = [nets.init_params(s) for s in (1, 2, 3)]  # theta + Delta_i = the i-th set
    d_th = _stacked([{k: th[k] - theta[k] for k in theta} for th, _ in sets])
    d_ph = _stacked([{k: ph[k] - phi[k] for k in phi} for _, ph in sets])
    gen = torch.Generator().manual_seed(0)
    obs = torch.rand((3, 5, *obs_shape), generator=gen, dtype=torch.float64)
    acts = torch.randn((3, 5, 2), generator=gen, dtype=torch.float64)
    logp = shifted_log_prob(nets, theta, d_th, obs, acts)
    v = shifted_values(nets, phi, d_ph, obs, theta, d_th)
    for i, (th, ph) in enumerate(sets):
        torch.testing.assert_close(logp[i], policy_dist(nets, th, obs[i]).log_prob(acts[i]), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(v[i], values(nets, ph, obs[i], th), rtol=1e-12, atol=1e-12)
    # the gradient reaches theta and phi as the sum of the per-task ones
    leaves = [*theta.values(), *phi.values()]
    for p in leaves:
        p.requires_grad_(True)
    got = torch.autograd.grad(shifted_log_prob(nets, theta, d_th, obs, acts).sum()
                              + shifted_values(nets, phi, d_ph, obs, theta, d_th).sum(), leaves, allow_unused=True)
    ref = [None] * len(leaves)
    for i in range(3):
        th = {k: theta[k] + d_th[k][i] for k in theta}
        ph = {k: phi[k] + d_ph[k][i] for k in phi}
        gi = torch.autograd.grad(policy_dist(nets, th, obs[i]).log_prob(acts[i]).sum()
                                 + values(nets, ph, obs[i], th).sum(), leaves, allow_unused=True)
        ref = [g if r is None else (r if g is None else r + g) for r, g in zip(ref, gi, strict=True)]
    for g, r in zip(got, ref, strict=True):
        assert (g is None) == (r is None)
        if g is not None:
            torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-12)


class StateSampler:
    """Random 7-d state vectors, the policy's actions, a few episode ends (the MLP's inputs)."""

    num_envs = 8

    def collect(self, act, tasks, steps, envs_per_task=1, reset=True, seed=None):
        rng = np.random.default_rng(seed)
        out = []
        for i, t in enumerate(tasks):
            obs = rng.normal(size=(steps, envs_per_task, 7))
            actions = np.stack([act(obs[s], np.full(envs_per_task, i))[0] for s in range(steps)])
            term = rng.random((steps, envs_per_task)) < 0.2
            finals = {(int(a), int(b)): rng.normal(size=7) for a, b in zip(*np.nonzero(term), strict=True)}
            out.append(Segment(task=t, obs=obs, actions=actions, rewards=rng.normal(size=(steps, envs_per_task)),
                               terminated=term, truncated=np.zeros_like(term), last_obs=rng.normal(size=(envs_per_task, 7)),
                               final_obs=finals))
        return out


def _run(meta: MetaConfig, batched: bool, monkeypatch: pytest.MonkeyPatch, iterations: int = 2, mlp: bool = False):
    calls = []
    real = meta_mod.outer_backward
    monkeypatch.setattr(meta_mod, "outer_backward", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    nets = (build_networks((7,), ModelConfig(mlp_hidden=[8, 8]), dtype=torch.float64) if mlp
            else tiny_nets(torch.float64))
    sampler = StateSampler() if mlp else SyntheticSampler()
    ml = MetaLearner(nets, SMALL, meta, seed=0, batched_outer=batched)
    stats = [ml.iteration(sampler, TASKS, seed=s).as_dict() for s in range(iterations)]
    return ml, stats, len(calls)


@pytest.mark.parametrize("changes", [{}, {"critic": "meta"}, {"critic": "meta", "pre_update_weight": 0.0},
                                     {"pre_update_weight": 0.0}, {"outer_minibatch_by": "tasks",
                                                                  "outer_minibatches": 1}])
@pytest.mark.parametrize("mlp", [False, True], ids=["cnn", "mlp"])
def test_batched_outer_steps_move_theta_and_phi_as_the_per_task_ones(changes, mlp, monkeypatch) -> None:
    meta = MetaConfig(**{**PARITY, **changes})
    per_task, s_ref, calls_ref = _run(meta, False, monkeypatch, mlp=mlp)
    batched, s_new, calls_new = _run(meta, True, monkeypatch, mlp=mlp)
    assert calls_ref == 2 * meta.outer_steps * meta.outer_minibatches and calls_new == 0
    for k in per_task.theta:
        torch.testing.assert_close(batched.theta[k], per_task.theta[k], rtol=1e-9, atol=1e-11)
    for k in per_task.phi:
        torch.testing.assert_close(batched.phi[k], per_task.phi[k], rtol=1e-9, atol=1e-11)
    for ref, new in zip(s_ref, s_new, strict=True):
        for key in ("meta/loss", "critic/loss", "critic/adapted_loss", "meta/grad_norm", "critic/grad_norm"):
            assert new[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12), key
        assert ("meta/pre_update_loss" in new) == ("meta/pre_update_loss" in ref)


def test_configurations_the_batched_pass_cannot_take_keep_the_per_task_path(monkeypatch) -> None:
    # the inner steps re-run from the moved theta at every step (first and second order): no held update
    for changes in ({"outer_readapt": "step"}, {"outer_readapt": "step", "variant": "second_order"}):
        _, _, calls = _run(MetaConfig(**{**PARITY, **changes}), True, monkeypatch, iterations=1)
        assert calls == PARITY["outer_steps"] * PARITY["outer_minibatches"], changes
