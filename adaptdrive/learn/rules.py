"""Update rules: every way adaptdrive changes (theta, phi) from a batch of experience, in one place.

Vocabulary. A *batch* is the env steps one update learns from (a
:class:`~adaptdrive.learn.inner.SegmentTensors`; at test time the stream's last
``AdaptConfig.steps_per_update`` env steps). An *update* is one call of a rule's
:meth:`UpdateRule.update`: batch in, parameters out (the rule's ``theta`` and ``phi``), stats
returned (a dict of floats; ``None`` when the loss or a gradient was not finite and nothing moved).
An *optimiser step* is one step of SGD or Adam inside an update (the PPO rule takes many).

The menu, the same for every initialisation (Meta-RL, Pre-RL, Rand-RL; ``adapt.rule``):

* ``nn-controller`` (:class:`NNControllerRule`): the paper's NN controller, the n-step TD
  actor-critic step of eq. 5-8 (Jaafra et al.): the critic moves by omega * delta (eq. 5, the TD
  error of eq. 6), the policy by alpha * grad log pi * delta (eq. 7-8). Options: the batch size
  (``adapt.steps_per_update``, the paper's 20 env steps), the two step sizes (``adapt.lr``,
  ``adapt.critic_lr``), SGD (the paper's; the functional :func:`~adaptdrive.learn.inner.inner_step`)
  or Adam (:func:`actor_critic_backward` then an Adam step).
* ``ppo`` (:class:`PPORule`): fine-tuning with Pre-RL's own update (PPO, Schulman et al. 2017,
  "Proximal Policy Optimization Algorithms"): advantages and value targets of the K-step batch
  computed once, then ``adapt.epochs`` passes of ``adapt.minibatches`` Adam steps on the clipped
  ratio objective (``adapt.clip_ratio``) and the critic loss (:func:`ppo_epochs`), stopped early
  when a minibatch's approximate KL to the batch's policy exceeds 1.5 x ``adapt.target_kl`` (as
  Stable-Baselines3's PPO does; 0: off); the Adam state fresh or the checkpoint's
  (``adapt.optimizer_state``) at a chosen step size. It is the fine-tuning baseline of Mandi et al.
  (NeurIPS 2022, "On the Effectiveness of Fine-tuning Versus Meta-reinforcement Learning"):
  multi-task pretraining, then the pretraining algorithm itself run on the new task.
* ``none`` (:class:`NoUpdateRule`): drives and learns nothing; the parameters stay the
  initialisation's, bit for bit. It is the grid's "do not adapt" entry: a selection that holds it
  chooses a learning rule only where one beats not adapting on the validation tasks (do no harm).
* For every rule: a step-size schedule (``adapt.lr_schedule``: constant, or linear, each
  update's step sizes times 1 - (env steps before its batch) / ``adapt.steps``, the linear decay
  Pre-RL's own pretraining runs), a critic warm-up (``adapt.critic_warmup_steps``: the first N adaptation env
  steps update only the critic, so the first policy step weighs advantages of a critic fitted to
  the new task rather than to the seen ones), and a trust region (``adapt.max_kl``,
  :func:`trust_region_step`: each update's policy step shrunk until the mean KL(pi_old || pi_new)
  on the batch is at most the chosen bound, after TRPO, Schulman et al. 2015; 0: off, there is no
  default bound), and which parameters move (``adapt.params``: all, or head -- the output layers
  of both networks and log_std, the encoders kept: the inner-loop set of ANIL, Raghu et al. 2020,
  "Rapid Learning or Feature Reuse?", who found MAML's fast adaptation to be mostly the head's;
  here a choice for every initialisation, Pre-RL's fine-tuning included; or bias -- the policy's
  action offsets ``mu.bias`` only, the critic whole: CAVIA's and BitFit's smallest set, see
  :func:`adapted_keys`). A frozen parameter gets
  no gradient (``.grad`` None, so Adam skips it and its state, the checkpoint's included; the SGD
  step takes only the adapted keys, as the head-only inner loop does): it stays bit-identical, and
  gradient clipping sees only the adapted parameters in every rule.

Who uses what, so that each rule exists once:

* pretraining (Pre-RL, :mod:`adaptdrive.learn.baselines`): :func:`actor_critic_backward` (its
  default single step, eq. 5-8 with Adam) or :func:`ppo_epochs` (``pretrain.epochs`` x
  ``pretrain.minibatches``), stepping its own Adam under its step-size schedule;
* the inner loop of meta-training (:mod:`adaptdrive.learn.meta`): the NN controller's functional
  SGD step :func:`~adaptdrive.learn.inner.inner_step` (differentiable, for the meta-gradient); its
  outer loop's pre-update term and regressed critic (``meta.pre_update_weight``,
  ``meta.critic: regress``) fix advantages and targets with :func:`flatten_for_epochs`, as Pre-RL;
* test-time adaptation (:mod:`adaptdrive.learn.adapt`): one :func:`make_rule` per stream.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from adaptdrive.config import AdaptConfig, InnerConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn.common import global_norm, leaf_copies, lr_scale, params_finite, set_lr
from adaptdrive.learn.inner import (
    SegmentTensors,
    actor_critic_losses,
    advantages,
    critic_loss,
    inner_step,
    policy_objective,
    td_errors,
)
from adaptdrive.learn.policy import Networks, Params, gaussian_kl_of, policy_dist, policy_mean_log_std, values

#: Names of the rules, as ``adapt.rule`` takes them.
RULE_NAMES: tuple[str, ...] = ("nn-controller", "ppo", "none")

#: ``step(policy_loss, critic_loss) -> stats``: take (or refuse) one optimiser step on the gradients in place.
StepFn = Callable[[float, float], dict[str, float]]


# ---------------------------------------------------------------------------- functional cores
def actor_critic_backward(nets: Networks, theta: Params, phi: Params, batches: Sequence[SegmentTensors],
                          inner: InnerConfig) -> tuple[float, float]:
    """Backpropagate the NN controller's loss (eq. 5-8), averaged over segments, into ``.grad``.

    The loss of a segment is L_V - J: the critic loss mean delta^2 / 2 (eq. 5-6) minus the policy
    objective mean log pi * delta (eq. 7-8), both from
    :func:`~adaptdrive.learn.inner.actor_critic_losses`; a descent step on it is the paper's step
    for both networks. Pre-RL's default update and the NN controller's Adam option call this.

    Returns:
        (policy loss -J, critic loss L_V), each the mean over the segments.
    """
    pl_sum, cl_sum = 0.0, 0.0
    for b in batches:
        loss = actor_critic_losses(nets, theta, phi, b, inner)
        ((loss.critic - loss.objective) / len(batches)).backward()
        pl_sum += float(-loss.objective.detach())
        cl_sum += float(loss.critic.detach())
    return pl_sum / len(batches), cl_sum / len(batches)


@dataclass
class FlatBatch:
    """The segments of one batch as rows, with what PPO's epochs keep fixed."""

    obs: torch.Tensor
    actions: torch.Tensor
    adv: torch.Tensor
    targets: torch.Tensor
    old_logp: torch.Tensor

    @property
    def rows(self) -> int:
        return int(self.adv.shape[0])


def flatten_for_epochs(nets: Networks, theta: Params, phi: Params, batches: Sequence[SegmentTensors],
                       inner: InnerConfig) -> FlatBatch:
    """Advantages, value targets (eq. 6 or GAE) and behaviour log-probs, computed once before the epochs."""
    with torch.no_grad():
        parts = []
        for b in batches:
            targets, deltas = td_errors(nets, phi, b, inner, theta)
            parts.append((b.obs, b.actions, advantages(deltas, inner), targets.reshape(-1),
                          policy_dist(nets, theta, b.obs).log_prob(b.actions)))
    return FlatBatch(*(torch.cat([p[i] for p in parts], 0) for i in range(5)))


def ppo_epochs(nets: Networks, theta: Params, phi: Params, flat: FlatBatch, inner: InnerConfig, *,
               epochs: int, minibatches: int, clip: float, generator: torch.Generator,
               zero_grad: Callable[[], None], step: StepFn, target_kl: float = 0.0,
               policy: bool = True) -> dict[str, float]:
    """PPO's reuse of one batch (Schulman et al. 2017): ``epochs`` x ``minibatches`` optimiser steps.

    Each minibatch (a random split of the rows, drawn from ``generator``) backpropagates the
    critic loss against the fixed targets (eq. 5-6) minus the clipped-ratio objective
    (:func:`~adaptdrive.learn.inner.policy_objective`, eq. 7-8 at its first step) and calls
    ``step``, which takes the optimiser step (or refuses a non-finite one). With ``target_kl > 0``
    the epochs stop before the first minibatch whose approximate KL to the batch's policy exceeds
    1.5 x ``target_kl`` (that minibatch takes no step). With ``policy=False`` only the critic
    loss is backpropagated (a critic warm-up; ``step`` should then step only the critic).

    Returns:
        The last step's stats plus ``train/approx_kl`` and ``train/clip_fraction`` (means over
        the minibatches) and, with ``target_kl``, ``train/kl_stopped`` (1: stopped early).
    """
    out: dict[str, float] = {}
    kls: list[float] = []
    clipped: list[float] = []
    stopped = False
    for _ in range(epochs):
        perm = torch.randperm(flat.rows, generator=generator, device=flat.adv.device)
        for idx in torch.chunk(perm, minibatches):
            zero_grad()
            v = values(nets, phi, flat.obs[idx], theta)
            cl = critic_loss(flat.targets[idx] - v)
            obj, logp = policy_objective(nets, theta, flat.obs[idx], flat.actions[idx], flat.adv[idx],
                                         inner.entropy_coef, flat.old_logp[idx], clip)
            with torch.no_grad():
                log_ratio = logp.detach() - flat.old_logp[idx]
                kl = float(((log_ratio.exp() - 1) - log_ratio).mean())
            if target_kl > 0 and kl > 1.5 * target_kl:
                stopped = True
                break
            (cl - obj if policy else cl).backward()
            kls.append(kl)
            clipped.append(float(((log_ratio.exp() - 1).abs() > clip).float().mean()))
            out = step(float(-obj.detach()), float(cl.detach()))
        if stopped:
            break
    out["train/approx_kl"] = float(np.mean(kls)) if kls else 0.0
    out["train/clip_fraction"] = float(np.mean(clipped)) if clipped else 0.0
    if target_kl > 0:
        out["train/kl_stopped"] = float(stopped)
    return out


def trust_region_step(nets: Networks, old: Params, new: Params, obs: torch.Tensor, max_kl: float,
                      tries: int = 10) -> tuple[Params, float, float]:
    """Shrink the policy step old -> new until mean KL(pi_old || pi_new) on ``obs`` is <= ``max_kl``.

    A parameter-space step size says little about how far a trained policy moves: along the
    policy gradient (the directions of largest change of log pi) steps of norm ~0.006 per update
    cut a pretrained MetaDrive policy's mean episode reward from 23.2 to 2.7 within 1,500 steps,
    while random steps of the same norm left it at 23.3 (benchmarks/adapt_diagnosis.py). Bounding
    the KL per update, as TRPO (Schulman et al. 2015) and PPO do, makes the step a statement about
    behaviour, the same for every initialisation. The first shrink factor is sqrt(max_kl / KL)
    (KL is quadratic in a small step), then halving.

    Returns:
        (parameters, KL of the accepted step, scale applied to the step); after ``tries`` shrinks
        that all miss the bound, the old parameters with scale 0.
    """
    with torch.no_grad():
        x = nets.to_input(obs)
        before = policy_mean_log_std(nets, old, x)  # the old policy's outputs, once for every try

        def kl_to(params: Params) -> float:
            return float(gaussian_kl_of(*before, *policy_mean_log_std(nets, params, x)))

        delta = {k: new[k] - old[k] for k in old}
        kl = kl_to(new)
        scale, tried = 1.0, 0
        while np.isfinite(kl) and kl > max_kl:
            if tried == tries:
                return dict(old), 0.0, 0.0  # no step meets the bound: keep the policy
            scale *= 0.95 * float(np.sqrt(max_kl / kl)) if tried == 0 else 0.5
            tried += 1
            kl = kl_to({k: old[k] + scale * delta[k] for k in old})
        out = new if scale == 1.0 else {k: old[k] + scale * delta[k] for k in old}
    return out, kl, scale


# ---------------------------------------------------------------------------- the rules
def step_sizes(adapt: AdaptConfig, inner: InnerConfig) -> tuple[float, float]:
    """The (policy, critic) step sizes a rule runs at, from ``adapt.lr`` / ``adapt.critic_lr``.

    0 means the inner loop's alpha / omega for the NN controller (the paper's rule at test time);
    the PPO rule has no such default: its step sizes must be chosen.

    Raises:
        ConfigError: the PPO rule with a step size left at 0.
    """
    if adapt.rule == "none":
        return 0.0, 0.0
    if adapt.rule == "ppo":
        for key, val in (("adapt.lr", adapt.lr), ("adapt.critic_lr", adapt.critic_lr)):
            if val <= 0:
                raise ConfigError(key, val, "the ppo rule needs a chosen step size > 0 (e.g. 3e-5 and 1e-4)")
        return adapt.lr, adapt.critic_lr
    return (adapt.lr if adapt.lr > 0 else inner.alpha), (adapt.critic_lr if adapt.critic_lr > 0 else inner.omega)


def describe_rule(adapt: AdaptConfig, inner: InnerConfig) -> dict[str, Any]:
    """The rule as it runs: its name and every setting that matters to it, step sizes resolved (for run records)."""
    lr, critic_lr = step_sizes(adapt, inner)
    out: dict[str, Any] = {"rule": adapt.rule, "steps_per_update": adapt.steps_per_update, "lr": lr,
                           "critic_lr": critic_lr, "lr_schedule": adapt.lr_schedule, "params": adapt.params,
                           "max_kl": adapt.max_kl, "anchor_kl": adapt.anchor_kl,
                           "critic_warmup_steps": adapt.critic_warmup_steps}
    if adapt.rule == "ppo":
        out.update(optimizer="adam", epochs=adapt.epochs, minibatches=adapt.minibatches, clip_ratio=adapt.clip_ratio,
                   target_kl=adapt.target_kl, optimizer_state=adapt.optimizer_state)
    else:
        out["optimizer"] = adapt.optimizer
    return out


class UpdateRule:
    """A stateful update rule: it owns its (theta, phi) and optimiser state; ``update`` learns from one batch.

    Subclasses set ``name`` and implement :meth:`update`. ``env_steps`` counts the env steps of
    the batches seen so far (the critic warm-up counts against it).
    """

    name = ""

    def __init__(self, nets: Networks, theta: Params, phi: Params, inner: InnerConfig, adapt: AdaptConfig, *,
                 lr: float, critic_lr: float) -> None:
        self.nets, self.inner, self.adapt = nets, inner, adapt
        self.theta, self.phi = leaf_copies(theta), leaf_copies(phi)
        self.lr, self.critic_lr = float(lr), float(critic_lr)
        self.env_steps = 0
        #: the initialisation, the centre of ``adapt.anchor_kl``
        self.theta0 = {k: v.detach().clone() for k, v in theta.items()} if adapt.anchor_kl > 0 else None
        #: the (theta, phi) keys adaptation moves (``adapt.params``; None: all), as inner_step takes them
        self.keys, self.value_keys = adapted_keys(nets, adapt.params)

    def update(self, batch: SegmentTensors, scale: float = 1.0) -> dict[str, float] | None:
        """Learn from one batch; None when it was not finite (parameters untouched).

        ``scale`` multiplies the step sizes: the backoff after rejected (non-finite) updates.
        """
        raise NotImplementedError

    def _decay(self) -> float:
        """The schedule's factor on the step sizes for the next batch (``adapt.lr_schedule``; call before :meth:`_policy_on`).

        linear: 1 - (env steps already learnt from) / ``adapt.steps``, never below 0, so a stream
        of ``adapt.steps`` env steps in batches of K runs its updates at 1, 1 - K/steps, ...
        (:func:`~adaptdrive.learn.common.lr_scale`, the schedule Pre-RL and Meta-RL run).
        """
        return lr_scale(self.adapt.lr_schedule, self.env_steps / self.adapt.steps)

    def _policy_on(self, batch: SegmentTensors) -> bool:
        """Whether this batch may move the policy (the critic warm-up is over); counts its env steps."""
        on = self.env_steps >= self.adapt.critic_warmup_steps
        self.env_steps += batch.steps
        return on

    def _drop_frozen_grads(self) -> None:
        """Forget the gradients of the frozen parameters (``adapt.params``): no optimiser step moves them."""
        for params, keys in ((self.theta, self.keys), (self.phi, self.value_keys)):
            if keys is not None:
                for k in params.keys() - set(keys):
                    params[k].grad = None

    def _bound(self, before: Params, batch: SegmentTensors, info: dict[str, float]) -> None:
        """Apply the trust region (``adapt.max_kl``) to the step before -> self.theta, in place."""
        if self.adapt.max_kl <= 0:
            return
        new_t, info["kl"], info["step_scale"] = trust_region_step(
            self.nets, before, {k: v.detach() for k, v in self.theta.items()}, batch.obs, self.adapt.max_kl)
        with torch.no_grad():
            for k, v in self.theta.items():
                v.copy_(new_t[k])


    def _anchor(self, batch: SegmentTensors, info: dict[str, float] | None) -> dict[str, float] | None:
        """Apply ``adapt.anchor_kl``: shrink theta - theta0 until mean KL(pi_theta0 || pi_theta) on the batch meets it.

        The same shrink as the per-update trust region (:func:`trust_region_step`) with the
        initialisation as the old policy: a bound on how far adaptation has taken the policy in
        all, not on one step. Adds ``anchor_kl`` (the KL after the shrink) and ``anchor_scale`` to
        ``info``; a None info (a rejected update) passes through.
        """
        if info is None or self.theta0 is None:
            return info
        new_t, info["anchor_kl"], info["anchor_scale"] = trust_region_step(
            self.nets, self.theta0, {k: v.detach() for k, v in self.theta.items()}, batch.obs, self.adapt.anchor_kl)
        with torch.no_grad():
            for k, v in self.theta.items():
                v.copy_(new_t[k])
        return info


def adapted_keys(nets: Networks, params: str) -> tuple[tuple[str, ...] | None, tuple[str, ...] | None]:
    """The (theta, phi) keys that ``adapt.params`` lets move: None (all) for all, the heads for head.

    In :func:`~adaptdrive.learn.inner.inner_step`'s ``keys`` / ``value_keys`` form; head is ANIL's
    set, the one ``meta.variant: head_only`` adapts. bias is the policy's action offsets only
    (:attr:`Networks.bias_keys`, ``mu.bias``: the pre-``tanh`` mean of each action entry shifted by
    one number, the same in every state) with the whole critic: a policy gradient on two numbers
    is far less noisy than one on ~0.1 M, and the offset is the knob a new condition most plainly
    asks for (a slower, earlier-braking driver on ice or in dense traffic:
    ``benchmarks/adapt_headroom.py`` measures what it can buy). The smallest of the context
    sets of CAVIA (Zintgraf et al., ICML 2019) and of bias-only fine-tuning (BitFit, Ben Zaken et
    al., ACL 2022), here the action bias of a trained policy, with no meta-training of the set.
    Measured on the drawn suite (docs/adaptation.md, "The action offsets only"): the selected bias
    rule left the unseen success flat and the car's speed unchanged in 10k env steps.

    Raises:
        ConfigError: an unknown choice.
    """
    if params == "all":
        return None, None
    if params == "head":
        return tuple(nets.head_keys), tuple(nets.value_head_keys)
    if params == "bias":
        return tuple(nets.bias_keys), None
    raise ConfigError("adapt.params", params, "must be 'all', 'head' or 'bias'")


def _adam_pair(theta: Params, phi: Params, lr: float, critic_lr: float,
               opt_state: tuple[dict, dict] | None = None) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
    """Adam for theta and for phi, optionally with a checkpoint's optimiser states (their step sizes replaced).

    Raises:
        ConfigError: a state that does not fit these parameters.
    """
    opts = (torch.optim.Adam(list(theta.values()), lr=lr), torch.optim.Adam(list(phi.values()), lr=critic_lr))
    if opt_state is not None:
        for opt, state, lr_ in zip(opts, opt_state, (lr, critic_lr), strict=True):
            try:
                opt.load_state_dict(copy.deepcopy(state))
            except (ValueError, KeyError) as err:
                raise ConfigError("adapt.optimizer_state", "checkpoint",
                                  f"needs a checkpoint whose Adam state fits the networks ({err})") from None
            set_lr(opt, lr_)
    return opts


class NNControllerRule(UpdateRule):
    """``nn-controller``: the paper's n-step TD actor-critic step (eq. 5-8), SGD or Adam, per batch."""

    name = "nn-controller"

    def __init__(self, nets: Networks, theta: Params, phi: Params, inner: InnerConfig, adapt: AdaptConfig, *,
                 lr: float, critic_lr: float, opt_state: tuple[dict, dict] | None = None) -> None:
        super().__init__(nets, theta, phi, inner, adapt, lr=lr, critic_lr=critic_lr)
        self.sgd = dataclasses.replace(inner, alpha=self.lr, omega=self.critic_lr)
        self.opts: tuple[torch.optim.Optimizer, torch.optim.Optimizer] | None = None
        if adapt.optimizer == "adam":
            self.opts = _adam_pair(self.theta, self.phi, self.lr, self.critic_lr, opt_state)
        elif adapt.optimizer != "sgd":
            raise ConfigError("adapt.optimizer", adapt.optimizer, "must be 'sgd' or 'adam'")

    def update(self, batch: SegmentTensors, scale: float = 1.0) -> dict[str, float] | None:
        """One step of eq. 5-8 on the batch (see :meth:`UpdateRule.update`)."""
        scale *= self._decay()
        policy = self._policy_on(batch)
        if self.opts is None:
            return self._anchor(batch, self._sgd(batch, scale, policy))
        return self._anchor(batch, self._adam(self.opts, batch, scale, policy))

    def _sgd(self, batch: SegmentTensors, scale: float, policy: bool) -> dict[str, float] | None:
        """The functional step (:func:`~adaptdrive.learn.inner.inner_step`, the inner loop's own)."""
        rule = self.sgd
        if scale != 1.0 or not policy:
            rule = dataclasses.replace(rule, alpha=rule.alpha * scale if policy else 0.0, omega=rule.omega * scale)
        res = inner_step(self.nets, self.theta, self.phi, batch, rule, keys=self.keys, value_keys=self.value_keys)
        new_t, new_p = {k: v.detach() for k, v in res.theta.items()}, {k: v.detach() for k, v in res.phi.items()}
        if not (params_finite(new_t) and params_finite(new_p)):
            return None
        info = {"critic_loss": res.critic_loss, "objective": res.objective, "grad_norm": res.grad_norm}
        if self.adapt.max_kl > 0:
            new_t, info["kl"], info["step_scale"] = trust_region_step(
                self.nets, {k: v.detach() for k, v in self.theta.items()}, new_t, batch.obs, self.adapt.max_kl)
        self.theta, self.phi = leaf_copies(new_t), leaf_copies(new_p)
        return info

    def _adam(self, opts: tuple[torch.optim.Optimizer, torch.optim.Optimizer], batch: SegmentTensors, scale: float,
              policy: bool) -> dict[str, float] | None:
        """:func:`actor_critic_backward`, both gradients clipped, one Adam step each (the policy's after the warm-up)."""
        opt_t, opt_p = opts
        set_lr(opt_t, self.lr * scale)
        set_lr(opt_p, self.critic_lr * scale)
        opt_t.zero_grad(set_to_none=True)
        opt_p.zero_grad(set_to_none=True)
        pl, cl = actor_critic_backward(self.nets, self.theta, self.phi, [batch], self.inner)
        self._drop_frozen_grads()
        pol, val = list(self.theta.values()), list(self.phi.values())
        grads = [p.grad for p in pol + val if p.grad is not None]
        if not (np.isfinite(cl) and np.isfinite(pl) and all(bool(torch.isfinite(g).all()) for g in grads)):
            return None
        gn = global_norm([p.grad for p in pol])
        if self.inner.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(pol, self.inner.max_grad_norm)
            torch.nn.utils.clip_grad_norm_(val, self.inner.max_grad_norm)
        before = {k: v.detach().clone() for k, v in self.theta.items()}
        if policy:
            opt_t.step()
        opt_p.step()
        info = {"critic_loss": cl, "objective": -pl, "grad_norm": gn}
        self._bound(before, batch, info)
        return info


class NoUpdateRule(UpdateRule):
    """``none``: no update; the stream drives the initialisation unchanged (the "do not adapt" grid entry)."""

    name = "none"

    def update(self, batch: SegmentTensors, scale: float = 1.0) -> dict[str, float] | None:
        """Count the batch's env steps and move nothing (see :meth:`UpdateRule.update`)."""
        self.env_steps += batch.steps
        return {"policy_step": 0.0}


class PPORule(UpdateRule):
    """``ppo``: Pre-RL's own PPO-style update (:func:`ppo_epochs`) on each K-step batch, always with Adam.

    (``adapt.optimizer`` is the NN controller's choice; PPO runs Adam as Pre-RL does.) An update
    is all or nothing: a non-finite minibatch step restores the parameters and Adam states of
    the batch's start and the update returns None.
    """

    name = "ppo"

    def __init__(self, nets: Networks, theta: Params, phi: Params, inner: InnerConfig, adapt: AdaptConfig, *,
                 lr: float, critic_lr: float, seed: int = 0, opt_state: tuple[dict, dict] | None = None) -> None:
        super().__init__(nets, theta, phi, inner, adapt, lr=lr, critic_lr=critic_lr)
        self.opts = _adam_pair(self.theta, self.phi, self.lr, self.critic_lr, opt_state)
        self.generator = torch.Generator(device=nets.device)
        self.generator.manual_seed(int(seed))

    def update(self, batch: SegmentTensors, scale: float = 1.0) -> dict[str, float] | None:
        """Epochs x minibatches Adam steps on the batch (see :meth:`UpdateRule.update`); all or nothing."""
        scale *= self._decay()
        policy = self._policy_on(batch)
        opt_t, opt_p = self.opts
        saved = self._snapshot()
        set_lr(opt_t, self.lr * scale)
        set_lr(opt_p, self.critic_lr * scale)
        before = {k: v.detach().clone() for k, v in self.theta.items()}
        finite = [True]
        norms: list[float] = []

        def zero_grad() -> None:
            opt_t.zero_grad(set_to_none=True)
            opt_p.zero_grad(set_to_none=True)

        def step(policy_loss: float, critic_loss: float) -> dict[str, float]:
            self._drop_frozen_grads()
            pol, val = list(self.theta.values()), list(self.phi.values())
            gn, cgn = global_norm([p.grad for p in pol]), global_norm([p.grad for p in val])
            if not all(np.isfinite(x) for x in (policy_loss, critic_loss, gn, cgn)):
                finite[0] = False
                return {}
            norms.append(gn)
            if self.inner.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(pol, self.inner.max_grad_norm)
                torch.nn.utils.clip_grad_norm_(val, self.inner.max_grad_norm)
            if policy:
                opt_t.step()
            opt_p.step()
            return {"critic_loss": critic_loss, "objective": -policy_loss}

        flat = flatten_for_epochs(self.nets, self.theta, self.phi, [batch], self.inner)
        info = ppo_epochs(self.nets, self.theta, self.phi, flat, self.inner, epochs=self.adapt.epochs,
                          minibatches=self.adapt.minibatches, clip=self.adapt.clip_ratio, generator=self.generator,
                          zero_grad=zero_grad, step=step, target_kl=self.adapt.target_kl if policy else 0.0,
                          policy=policy)
        if not finite[0] or not (params_finite(self.theta) and params_finite(self.phi)):
            self._restore(saved)
            return None
        info["grad_norm"] = float(np.mean(norms)) if norms else 0.0
        info["policy_step"] = float(policy)
        self._bound(before, batch, info)
        return self._anchor(batch, info)

    def _snapshot(self) -> tuple[Params, Params, dict, dict]:
        return ({k: v.detach().clone() for k, v in self.theta.items()},
                {k: v.detach().clone() for k, v in self.phi.items()},
                copy.deepcopy(self.opts[0].state_dict()), copy.deepcopy(self.opts[1].state_dict()))

    def _restore(self, saved: tuple[Params, Params, dict, dict]) -> None:
        th, ph, st, sp = saved
        with torch.no_grad():
            for k, v in self.theta.items():
                v.copy_(th[k])
            for k, v in self.phi.items():
                v.copy_(ph[k])
        self.opts[0].load_state_dict(st)
        self.opts[1].load_state_dict(sp)


def make_rule(nets: Networks, theta: Params, phi: Params, inner: InnerConfig, adapt: AdaptConfig, *,
              seed: int = 0, opt_state: tuple[dict, dict] | None = None) -> UpdateRule:
    """The rule ``adapt.rule`` names, starting from (theta, phi) (copied; the inputs are not modified).

    Args:
        nets: the networks.
        theta: initial policy parameters.
        phi: initial value parameters.
        inner: the TD settings (gamma, n or GAE, normalisation, entropy, gradient clip) and, for
            the NN controller, the default step sizes alpha and omega.
        adapt: the rule's settings (``rule``, ``steps_per_update``, ``lr``, ``critic_lr``,
            ``optimizer``, ``lr_schedule``, ``params``, ``max_kl``, ``anchor_kl``, ``critic_warmup_steps``; for ``ppo`` also ``epochs``,
            ``minibatches``, ``clip_ratio``, ``target_kl``, ``optimizer_state``).
        seed: seeds the PPO rule's minibatch splits.
        opt_state: the checkpoint's (theta, phi) Adam states, used when ``adapt.optimizer_state``
            is ``checkpoint`` (Adam rules only).

    Raises:
        ConfigError: an unknown rule, a PPO rule without chosen step sizes, or
            ``optimizer_state: checkpoint`` without a state to load.
    """
    lr, critic_lr = step_sizes(adapt, inner)
    state = None
    if adapt.optimizer_state == "checkpoint":
        if opt_state is None:
            raise ConfigError("adapt.optimizer_state", "checkpoint", "needs an initialisation from a checkpoint "
                                                                     "with optimiser state (Meta-RL or Pre-RL)")
        state = opt_state
    if adapt.rule == "nn-controller":
        if state is not None and adapt.optimizer != "adam":
            raise ConfigError("adapt.optimizer_state", "checkpoint", "needs adapt.optimizer: adam with nn-controller")
        return NNControllerRule(nets, theta, phi, inner, adapt, lr=lr, critic_lr=critic_lr, opt_state=state)
    if adapt.rule == "ppo":
        return PPORule(nets, theta, phi, inner, adapt, lr=lr, critic_lr=critic_lr, seed=seed, opt_state=state)
    if adapt.rule == "none":
        return NoUpdateRule(nets, theta, phi, inner, adapt, lr=lr, critic_lr=critic_lr)
    raise ConfigError("adapt.rule", adapt.rule, "must be one of " + ", ".join(RULE_NAMES))
