"""Inner loop, per task (eq. 5-8): n-step TD policy evaluation and policy improvement.

One inner step on a segment of task T_i (all of it differentiable, functional):

1. Policy evaluation (eq. 5-6): one value pass gives V_phi(s_t) and the bootstrap values; the
   n-step TD errors delta_t (eq. 6, :func:`adaptdrive.learn.td.n_step_td`) define the critic loss
   L_V = mean_t delta_t^2 / 2 (semi-gradient: the targets are detached) and
   phi'_i = phi - omega * grad_phi L_V, i.e. V(s_t) moves by omega * delta_t (eq. 5).
2. Policy improvement (eq. 7-8): with the *same* delta_t, detached (and standardised when
   ``InnerConfig.normalize_delta``), J = mean_t log pi_theta(a_t|s_t) delta_t + c * entropy and
   theta'_i = theta + alpha * grad_theta J (eq. 8; the paper's sum over t is a mean here so that
   alpha does not scale with the segment length H x envs). Both gradients (policy and critic)
   are clipped to ``InnerConfig.max_grad_norm`` (0: no clip), each by its own global norm; the
   clip is differentiable. Without the critic clip, hundreds of test-time SGD steps with the
   semi-gradient TD loss let V_phi diverge (values of 1e37 after ~1,000 steps at omega 0.05 on
   20-step segments, then NaN: measured on the urban suite).

Both steps use delta_t of the pre-step critic phi, as in one-step actor-critic (A2C): the paper's
evaluate-then-improve order holds across inner steps (step j+1 uses phi'_j).

``create_graph=True`` keeps the graph of the inner gradients (second-order meta-gradients);
``keys``/``value_keys`` restrict which parameters are adapted (head-only/ANIL); ``lrs`` give
per-parameter step sizes (Meta-SGD). :func:`inner_step` is what meta-training, Pre-RL's update
rule and test-time adaptation share.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from adaptdrive.config import InnerConfig
from adaptdrive.learn.policy import Networks, Params, policy_dist, values
from adaptdrive.learn.td import bootstrap_from_values, gae, n_step_td
from adaptdrive.sampling.base import Segment


@dataclass
class SegmentTensors:
    """A :class:`~adaptdrive.sampling.base.Segment` as tensors on the learner's device.

    ``obs`` is flat ``(T*E, C, H, W)`` (row ``t * E + e``) and scaled to [0, 1]; ``boot_obs``
    holds ``last_obs`` (E rows) then the F ``final_obs``, whose flat step indices are
    ``final_index``.
    """

    obs: Tensor
    actions: Tensor
    rewards: Tensor
    terminated: Tensor
    truncated: Tensor
    boot_obs: Tensor
    final_index: Tensor
    T: int
    E: int

    @property
    def steps(self) -> int:
        """Env steps T x E."""
        return self.T * self.E

    def segment_return(self) -> float:
        """Sum of rewards per env (a return estimate that needs no finished episode)."""
        return float(self.rewards.sum().item()) / self.E


def segment_tensors(seg: Segment, nets: Networks) -> SegmentTensors:
    """Convert a segment once (reused by every inner step and the outer loss)."""
    T, E = seg.rewards.shape
    keys = sorted(seg.final_obs)
    finals = [seg.final_obs[k] for k in keys]
    boot = np.concatenate([seg.last_obs] + ([np.stack(finals)] if finals else []), 0)
    dev = nets.device
    return SegmentTensors(
        obs=nets.to_input(seg.obs.reshape((T * E,) + seg.obs.shape[2:])),
        actions=torch.as_tensor(seg.actions.reshape(T * E, -1), device=dev).to(nets.dtype),
        rewards=torch.as_tensor(seg.rewards, device=dev).to(nets.dtype),
        terminated=torch.as_tensor(seg.terminated, device=dev),
        truncated=torch.as_tensor(seg.truncated, device=dev),
        boot_obs=nets.to_input(boot),
        final_index=torch.as_tensor([t * E + e for t, e in keys], dtype=torch.long, device=dev),
        T=T, E=E)


def td_errors(nets: Networks, phi: Params, batch: SegmentTensors, inner: InnerConfig,
              theta: Params | None = None) -> tuple[Tensor, Tensor]:
    """Value targets (detached) and errors delta_t = target_t - V_phi(s_t) of ``batch``, both ``(T, E)``.

    The targets are the n-step TD targets of eq. 6 (:func:`~adaptdrive.learn.td.n_step_td`,
    ``inner.advantage = 'nstep'``, the paper) or GAE(lambda)'s lambda-returns
    (:func:`~adaptdrive.learn.td.gae`, ``'gae'``); either way delta is what the critic regresses
    and what the policy step weighs. One value forward over the segment's observations plus its
    bootstrap observations.
    """
    v_all = values(nets, phi, torch.cat([batch.obs, batch.boot_obs], 0), theta)
    n = batch.steps
    v = v_all[:n].reshape(batch.T, batch.E)
    boot = bootstrap_from_values(v.detach(), v_all[n:n + batch.E].detach(), v_all[n + batch.E:].detach(),
                                 batch.final_index)
    if inner.advantage == "gae":
        targets, _ = gae(batch.rewards, v.detach(), boot, batch.terminated, batch.truncated, inner.gamma,
                         inner.gae_lambda)
    else:
        targets, _ = n_step_td(batch.rewards, v.detach(), boot, batch.terminated, batch.truncated,
                               inner.gamma, inner.n_step)
    return targets, targets - v


def critic_loss(deltas: Tensor) -> Tensor:
    """Policy evaluation loss L_V = mean_t delta_t^2 / 2 (eq. 5-6).

    With the targets detached (semi-gradient), - grad_phi L_V = mean_t delta_t grad V_phi(s_t):
    a step of omega along it moves V(s_t) by omega * delta_t, the paper's critic rule (eq. 5).
    """
    return 0.5 * (deltas * deltas).mean()


def standardise(x: Tensor, eps: float = 1e-8) -> Tensor:
    """(x - mean) / std over all entries (returns x - mean when there is one entry)."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + eps)


def advantages(deltas: Tensor, inner: InnerConfig) -> Tensor:
    """Detached TD errors used as advantages (standardised per ``InnerConfig.normalize_delta``)."""
    adv = deltas.detach().reshape(-1)
    return standardise(adv) if inner.normalize_delta else adv


def surrogate_objective(logp: Tensor, adv: Tensor, old_logp: Tensor | None = None, clip: float = 0.0) -> Tensor:
    """The surrogate mean log pi(a|s) adv, or with ``old_logp`` and ``clip > 0`` PPO's clipped ratio (:func:`policy_objective`).

    Any shape: the mean runs over every entry (for m tasks of equal row counts, the mean of their means).
    """
    if old_logp is not None and clip > 0:
        ratio = torch.exp(logp - old_logp)
        return torch.min(ratio * adv, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * adv).mean()
    return (logp * adv).mean()


def policy_objective(nets: Networks, theta: Params, obs: Tensor, actions: Tensor, adv: Tensor,
                     entropy_coef: float, old_logp: Tensor | None = None,
                     clip: float = 0.0) -> tuple[Tensor, Tensor]:
    """Policy improvement objective (eq. 7-8) and the log-probs log pi_theta(a_t|s_t).

    J(theta) = mean_t log pi_theta(a_t|s_t) adv_t + c * mean entropy: its gradient is the paper's
    policy step with the TD error in place of the return (theta' = theta + alpha grad J, eq. 8;
    the sum over t is a mean so that alpha does not scale with the batch).

    With ``old_logp`` (the behaviour policy's log-probs) and ``clip > 0`` the surrogate is PPO's
    clipped ratio, mean_t min(rho_t adv_t, clip(rho_t, 1 - clip, 1 + clip) adv_t) with
    rho_t = pi_theta / pi_old, for several epochs over one batch. At theta = theta_old its
    gradient equals eq. 7's, so one epoch of it is the paper's step.
    """
    dist = policy_dist(nets, theta, obs)
    logp = dist.log_prob(actions)
    obj = surrogate_objective(logp, adv, old_logp, clip)
    if entropy_coef:
        obj = obj + entropy_coef * dist.entropy().mean()
    return obj, logp


@dataclass
class ActorCriticLoss:
    """The critic loss (eq. 5-6) and the policy objective (eq. 7-8) of one segment, in the graph."""

    critic: Tensor
    objective: Tensor
    logp: Tensor
    deltas: Tensor


def actor_critic_losses(nets: Networks, theta: Params, phi: Params, batch: SegmentTensors, inner: InnerConfig,
                        entropy_coef: float | None = None, old_logp: Tensor | None = None,
                        clip: float = 0.0) -> ActorCriticLoss:
    """Both losses of the n-step TD actor-critic on a segment, as every learner uses them.

    The inner step, Pre-RL, test-time adaptation and the outer loss all call this: delta_t from
    :func:`td_errors` (eq. 6), :func:`critic_loss` (eq. 5-6) and :func:`policy_objective` with the
    detached (standardised) delta as advantage (eq. 7-8).

    Args:
        nets: the networks.
        theta: policy parameters.
        phi: value parameters.
        batch: the segment.
        inner: gamma, n (or GAE lambda), normalisation, entropy.
        entropy_coef: entropy weight (default ``inner.entropy_coef``; the outer loss uses 0).
        old_logp: the behaviour policy's log-probs, for a second or later step on the same
            segment (:func:`policy_objective`; None: eq. 7's plain objective).
        clip: PPO's ratio clip with ``old_logp`` (0: unclipped).
    """
    _, deltas = td_errors(nets, phi, batch, inner, theta)
    coef = inner.entropy_coef if entropy_coef is None else entropy_coef
    obj, logp = policy_objective(nets, theta, batch.obs, batch.actions, advantages(deltas, inner), coef,
                                 old_logp, clip)
    return ActorCriticLoss(critic=critic_loss(deltas), objective=obj, logp=logp, deltas=deltas)


def clip_by_norm(grads: Sequence[Tensor], max_norm: float) -> tuple[list[Tensor], Tensor]:
    """Scale ``grads`` so their global L2 norm is at most ``max_norm`` (0: unchanged); differentiable."""
    norm = torch.sqrt(sum((g * g).sum() for g in grads))
    if max_norm and max_norm > 0:
        scale = torch.clamp(max_norm / (norm + 1e-12), max=1.0)
        return [g * scale for g in grads], norm
    return list(grads), norm


@dataclass
class InnerResult:
    """Adapted parameters of one inner step and what it measured."""

    theta: Params
    phi: Params
    logp: Tensor  # log pi_theta(a_t|s_t) of the pre-step segment, in theta's graph (for DiCE)
    critic_loss: float
    objective: float
    grad_norm: float
    info: dict[str, Any] = field(default_factory=dict)


def inner_step(nets: Networks, theta: Params, phi: Params, batch: SegmentTensors, inner: InnerConfig, *,
               create_graph: bool = False, keys: Sequence[str] | None = None,
               value_keys: Sequence[str] | None = None, lrs: Params | None = None,
               value_lrs: Params | None = None, retain_graph: bool = False) -> InnerResult:
    """One policy-evaluation and policy-improvement step (eq. 5-8); see the module docstring.

    Args:
        nets: the networks.
        theta: policy parameters (leaves or already adapted tensors).
        phi: value parameters.
        batch: the segment collected with pi_theta on this task.
        inner: step sizes alpha and omega, gamma, n, entropy, normalisation, clipping.
        create_graph: keep the graph of the inner gradients (second-order meta-gradient). Without
            it theta' = theta + alpha * g with g a constant (first-order: d theta'/d theta = I).
        keys: policy parameters to adapt (default all); the others are passed through unchanged.
        value_keys: value parameters to adapt (default all).
        lrs: per-parameter policy step sizes (Meta-SGD), replacing alpha.
        value_lrs: per-parameter value step sizes (Meta-SGD), replacing omega.
        retain_graph: keep the forward graph of ``logp`` alive (needed for the DiCE term).

    Returns:
        :class:`InnerResult` with theta'_i, phi'_i.
    """
    keys = list(nets.policy_keys if keys is None else keys)
    value_keys = list(nets.value_keys if value_keys is None else value_keys)
    losses = actor_critic_losses(nets, theta, phi, batch, inner)
    # policy evaluation (eq. 5-6)
    new_phi = dict(phi)
    if value_keys and (inner.omega > 0 or value_lrs is not None):
        g_phi = torch.autograd.grad(losses.critic, [phi[k] for k in value_keys], create_graph=create_graph,
                                    allow_unused=True)
        if inner.max_grad_norm > 0:
            used = [g for g in g_phi if g is not None]
            clipped = iter(clip_by_norm(used, inner.max_grad_norm)[0])
            g_phi = tuple(None if g is None else next(clipped) for g in g_phi)
        for k, g in zip(value_keys, g_phi, strict=False):
            if g is None:
                continue
            step = value_lrs[k] if value_lrs is not None else inner.omega
            new_phi[k] = phi[k] - step * g
    # policy improvement (eq. 7-8)
    g_theta = torch.autograd.grad(losses.objective, [theta[k] for k in keys], create_graph=create_graph,
                                  retain_graph=create_graph or retain_graph, allow_unused=True)
    g_theta = [torch.zeros_like(theta[k]) if g is None else g for k, g in zip(keys, g_theta, strict=False)]
    g_theta, norm = clip_by_norm(g_theta, inner.max_grad_norm)
    new_theta = dict(theta)
    for k, g in zip(keys, g_theta, strict=False):
        step = lrs[k] if lrs is not None else inner.alpha
        new_theta[k] = theta[k] + step * g
    return InnerResult(theta=new_theta, phi=new_phi, logp=losses.logp, critic_loss=float(losses.critic.detach()),
                       objective=float(losses.objective.detach()), grad_norm=float(norm.detach()))
