"""Outer loop (eq. 9): MAML over a meta-batch of tasks, with four meta-gradient variants and Reptile.

One meta-iteration on tasks T_1..T_M (:meth:`MetaLearner.iteration`):

1. Collect a segment on every task with pi_theta (one ``sampler.collect`` for all tasks) and run
   the inner step (eq. 5-8, :func:`adaptdrive.learn.inner.inner_step`) per task: theta'_i, phi'_i.
   With ``InnerConfig.steps = k > 1`` this repeats k times, each on a fresh segment collected with
   the current theta'_i (``fresh_data=True``) or all on the first segment (``fresh_data=False``).
2. Collect a validation segment on every task with pi_{theta'_i}.
3. Meta-objective (eq. 9): R_{T_i}(theta'_i) is estimated by the policy-gradient surrogate
   mean_t log pi_{theta'_i}(a_t|s_t) A_t on the validation segment, with A_t the n-step TD errors
   of the adapted critic phi'_i (detached, standardised like the inner step), differentiated
   through the inner update back to theta. The critic initialisation phi is meta-trained with its
   own outer loss: the validation TD error of the adapted critic, mean delta'^2 / 2, through
   phi'_i = phi - omega grad L_V (second-order for the second-order variants, first-order for
   ``first_order``). Both losses are averaged over tasks; Adam steps theta (beta) and phi
   (``MetaConfig.critic_lr``) after clipping each gradient to ``MetaConfig.max_grad_norm``.

Variants (``MetaConfig.variant``):

* ``second_order``: create_graph through the inner gradients (exact MAML meta-gradient of the
  surrogate).
* ``first_order``: FOMAML; the inner gradient is a constant, so d theta'/d theta = I.
* ``head_only``: ANIL; the inner loop adapts only the policy head (``Networks.head_keys``) and the
  value head; second-order through those, far cheaper than full second order.
* ``meta_sgd``: Meta-SGD; a learned step size per parameter entry (initialised at alpha / omega)
  replaces alpha and omega, meta-trained by the same outer losses (second-order).
* ``reptile``: Reptile (Nichol, Achiam & Schulman 2018), not a gradient of eq. 9: steps 2-3 are
  skipped (no validation segment, no outer loss) and the outer step treats
  g = mean_i (theta - theta'_i) (and mean_i (phi - phi'_i), or with ``meta.critic: regress`` the
  regression on the inner rows) as the gradient for the same Adam steps, clipping and schedule
  (:meth:`MetaLearner._reptile_step`). To first order it follows the inner losses' gradients
  summed over the k steps plus a term that aligns the gradients of successive inner batches
  (their sec. 5); it is not the gradient of R(theta'). With k = 1 it is joint training on the
  pre-update segments.

DiCE (``MetaConfig.dice``): the surrogate above ignores that theta also chose the pre-update
segment. The DiCE-corrected objective adds, per task, (MB(S_i) - 1) * (R_i - b) with the magic
box MB(x) = exp(x - stop_grad(x)) (value 1, gradient grad x), S_i = the per-step mean of
log pi_theta(a|s) over the task's pre-update segment(s), R_i the validation segment return per
env and b its mean over the meta-batch (a baseline; standardised by the meta-batch std when
``InnerConfig.normalize_delta``). Its value is 0; its gradient is the missing term
(R_i - b) grad S_i. With a meta-batch of one task the term is 0. Using the per-step mean (not the
sum) of log pi is a documented rescaling that keeps the term on the surrogate's scale.

Parity with Pre-RL (issue 23, docs/meta.md; :meth:`MetaLearner._outer_steps`):
``MetaConfig.outer_minibatch_by: rows`` splits each task's rows instead of the task set, so the
outer Adam steps per iteration can equal Pre-RL's; ``outer_readapt: pass`` holds each task's
(first-order) inner update for a pass; ``lr_schedule: linear`` decays beta and the critic step as
Pre-RL's schedule does; ``pre_update_weight`` adds the pre-update data's own actor-critic loss
(eq. 5-8 at theta, phi) to eq. 9's; ``critic: regress`` fits phi by regression to fixed value
targets (eq. 6 / GAE) on all the iteration's rows. ``inner_procedure: testtime`` makes the inner
loop the test-time rule's updates (:func:`testtime_inner`).

Non-finite meta-losses or meta-gradients are rejected (:class:`MetaLearner` docs).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from adaptdrive.config import AdaptConfig, InnerConfig, MetaConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn.common import (
    IterationStats,
    LearnerState,
    UpdateGuard,
    derive_seeds,
    global_norm,
    load_params,
    lr_scale,
    params_finite,
    segment_summary,
)
from adaptdrive.learn.inner import (
    InnerResult,
    SegmentTensors,
    actor_critic_losses,
    advantages,
    critic_loss,
    inner_step,
    policy_objective,
    segment_tensors,
    surrogate_objective,
    td_errors,
)
from adaptdrive.learn.policy import (
    Networks,
    Params,
    make_act_fn,
    policy_dist,
    shifted_log_prob,
    shifted_values,
    values,
)
from adaptdrive.learn.rules import FlatBatch, flatten_for_epochs, step_sizes
from adaptdrive.sampling.base import Sampler, Segment
from adaptdrive.tasks import DrivingTask

#: Stats of one meta-iteration (same fields as Pre-RL's).
MetaStats = IterationStats

VARIANTS = ("second_order", "first_order", "head_only", "meta_sgd", "reptile")


@dataclass
class VariantSpec:
    """How a meta-gradient variant runs the inner step."""

    create_graph: bool
    keys: tuple[str, ...] | None
    value_keys: tuple[str, ...] | None
    learned_lrs: bool


def variant_spec(nets: Networks, variant: str) -> VariantSpec:
    """Inner-step settings of ``variant`` (see the module docstring).

    Raises:
        ConfigError: unknown variant.
    """
    if variant == "second_order":
        return VariantSpec(True, None, None, False)
    if variant in ("first_order", "reptile"):  # reptile: first-order inner steps on every parameter
        return VariantSpec(False, None, None, False)
    if variant == "head_only":
        return VariantSpec(True, tuple(nets.head_keys), tuple(nets.value_head_keys), False)
    if variant == "meta_sgd":
        return VariantSpec(True, None, None, True)
    raise ConfigError("meta.variant", variant, "must be one of " + ", ".join(VARIANTS))


def magic_box(x: Tensor) -> Tensor:
    """DiCE's magic box: value 1, gradient ``grad x`` (exp(x - stop_grad(x)))."""
    return torch.exp(x - x.detach())


def adapt_step(nets: Networks, theta: Params, phi: Params, batch: SegmentTensors, inner: InnerConfig,
               spec: VariantSpec, lrs: Params | None = None, value_lrs: Params | None = None,
               dice: bool = False) -> InnerResult:
    """One inner step of task i under a meta-gradient variant (eq. 5-8)."""
    return inner_step(nets, theta, phi, batch, inner, create_graph=spec.create_graph, keys=spec.keys,
                      value_keys=spec.value_keys, lrs=lrs if spec.learned_lrs else None,
                      value_lrs=value_lrs if spec.learned_lrs else None, retain_graph=dice)


def dice_weights(val_batches: Sequence[SegmentTensors], normalize: bool) -> list[float]:
    """(R_i - b) per task for the DiCE term: validation returns minus their meta-batch mean."""
    r = np.array([b.segment_return() for b in val_batches], np.float64)
    w = r - r.mean()
    if normalize and len(r) > 1:
        w = w / (r.std() + 1e-8)
    return [float(x) for x in w]


def task_outer_losses(nets: Networks, adapted: InnerResult, val: SegmentTensors, inner: InnerConfig,
                      pre_logp_mean: Tensor | None = None, dice_weight: float = 0.0,
                      old_logp: Tensor | None = None, clip: float = 0.0,
                      rows: Tensor | None = None,
                      fixed: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Outer losses of one task: (policy loss = -surrogate of R_{T_i}(theta'_i) [+ DiCE], critic loss).

    Args:
        nets: the networks.
        adapted: theta'_i, phi'_i from the inner loop.
        val: validation segment collected with pi_{theta'_i}.
        inner: gamma, n, normalisation, entropy (the entropy bonus is not part of the outer loss).
        pre_logp_mean: S_i for DiCE (sum over inner steps of the mean pre-update log-prob).
        dice_weight: (R_i - b) for DiCE (0: no DiCE term).
        old_logp: for a later outer step on the same validation segment, log pi of the policy
            that collected it (:func:`~adaptdrive.learn.inner.policy_objective`).
        clip: the ratio clip with ``old_logp``.
        rows: flat row indices of ``val`` that this outer step scores (``meta.outer_minibatch_by:
            rows``; ``old_logp`` is then the whole segment's). The TD errors and their
            standardisation are still those of the whole segment (n-step/GAE targets need it);
            only the means of both losses are taken over these rows. None: every row.
        fixed: (advantages, value targets) of ``val``'s flat rows held for this step
            (``meta.outer_readapt: pass``, computed at the pass's start): only the scored rows
            are then evaluated, the critic loss against the held targets.

    Returns:
        (policy loss, critic loss, log pi_{theta'_i}(a_t|s_t) on the scored rows).
    """
    if fixed is not None:
        r = slice(None) if rows is None else rows
        adv, targets = fixed
        surrogate, logp = policy_objective(nets, adapted.theta, val.obs[r], val.actions[r], adv[r], 0.0,
                                           None if old_logp is None else old_logp[r], clip)
        critic = critic_loss(targets[r] - values(nets, adapted.phi, val.obs[r], adapted.theta))
    elif rows is None:
        losses = actor_critic_losses(nets, adapted.theta, adapted.phi, val, inner, entropy_coef=0.0,
                                     old_logp=old_logp, clip=clip)
        surrogate, critic, logp = losses.objective, losses.critic, losses.logp
    else:
        _, deltas = td_errors(nets, adapted.phi, val, inner, adapted.theta)
        adv = advantages(deltas, inner)[rows]
        surrogate, logp = policy_objective(nets, adapted.theta, val.obs[rows], val.actions[rows], adv, 0.0,
                                           None if old_logp is None else old_logp[rows], clip)
        critic = critic_loss(deltas.reshape(-1)[rows])
    return _with_dice(surrogate, pre_logp_mean, dice_weight), critic, logp


def _with_dice(surrogate: Tensor, pre_logp_mean: Tensor | None, dice_weight: float) -> Tensor:
    """-(surrogate + the DiCE term) (the policy outer loss of one task)."""
    if pre_logp_mean is not None and dice_weight:
        surrogate = surrogate + (magic_box(pre_logp_mean) - 1.0) * dice_weight
    return -surrogate


def meta_gradient(nets: Networks, theta: Params, phi: Params, pre_batches: Sequence[SegmentTensors],
                  val_batches: Sequence[SegmentTensors], inner: InnerConfig, meta: MetaConfig,
                  lrs: Params | None = None, value_lrs: Params | None = None, threads: int = 1) -> dict[str, float]:
    """Accumulate the meta-gradient (eq. 9) into ``.grad`` of theta, phi (and the step sizes).

    All ``inner.steps`` inner steps run on ``pre_batches[i]`` (``fresh_data=False`` semantics):
    this is the data-given core that :class:`MetaLearner` runs with collection in between, exposed
    for gradient checks and the benchmark. Losses are averaged over tasks; ``threads`` tasks at a
    time (:func:`outer_backward`).

    Returns:
        ``{'loss': policy outer loss, 'critic_loss': ...}`` averaged over tasks.

    Raises:
        ConfigError: ``meta.variant: reptile``, which has no outer loss (:func:`reptile_direction`).
    """
    if meta.variant == "reptile":
        raise ConfigError("meta.variant", meta.variant, "has no meta-gradient of an outer loss; its direction is "
                                                        "reptile_direction's; allowed: " + ", ".join(VARIANTS[:-1]))
    spec = variant_spec(nets, meta.variant)
    jobs = [(lambda tn, b=b: adapt_task(tn, theta, phi, [b] * inner.steps, inner, spec, lrs, value_lrs, meta.dice))
            for b in pre_batches]
    leaves = [*theta.values(), *(lrs or {}).values(), *phi.values(), *(value_lrs or {}).values()]
    return outer_backward(nets, leaves, jobs, val_batches, inner, meta.dice, threads=threads)


def reptile_direction(theta: Params, phi: Params, adapted: Sequence[InnerResult]) -> tuple[Params, Params]:
    """Reptile's outer direction (the "Reptile gradient"): mean_i (theta - theta'_i), mean_i (phi - phi'_i).

    ``adapted`` holds each task's inner-loop result (theta'_i, phi'_i after its k inner steps from
    theta, phi). Detached; handed to the outer optimizer as the gradient, so a plain SGD step at
    beta would be theta + beta * mean_i (theta'_i - theta), the batched Reptile of Nichol et al.
    (2018, Alg. 2); the learner steps Adam on it instead (:meth:`MetaLearner._reptile_step`).
    """
    m = len(adapted)
    if not m:
        raise ConfigError("tasks", [], "a Reptile step needs at least one adapted task")
    d_theta = {k: sum(v.detach() - r.theta[k].detach() for r in adapted) / m for k, v in theta.items()}
    d_phi = {k: sum(v.detach() - r.phi[k].detach() for r in adapted) / m for k, v in phi.items()}
    return d_theta, d_phi


def adapt_task(nets: Networks, theta: Params, phi: Params, batches: Sequence[SegmentTensors], inner: InnerConfig,
               spec: VariantSpec, lrs: Params | None, value_lrs: Params | None,
               dice: bool) -> tuple[InnerResult, Tensor | None]:
    """One task's ``inner.steps`` inner steps from (theta, phi), step j on ``batches[j]``.

    Returns the last step's result (theta'_i, phi'_i) and S_i, the sum over the steps of the mean
    pre-update log-prob (for DiCE).
    """
    th, ph, s = theta, phi, None
    for step in range(inner.steps):
        res = adapt_step(nets, th, ph, batches[step], inner, spec, lrs, value_lrs, dice)
        th, ph = res.theta, res.phi
        s = res.logp.mean() if s is None else s + res.logp.mean()
    return res, s


#: One task's part of a meta-gradient: given the networks to run on, returns its adapted
#: parameters theta'_i, phi'_i (an :class:`~adaptdrive.learn.inner.InnerResult`) and S_i for DiCE,
#: in the graph of theta and phi.
TaskJob = Callable[[Networks], tuple[InnerResult, "Tensor | None"]]

#: One task's losses on theta and phi themselves, outside the inner step: given the networks to
#: run on, (policy loss or None, critic loss or None), in the graph of the learner's leaves.
ExtraLoss = Callable[[Networks], tuple["Tensor | None", "Tensor | None"]]

_POOLS: dict[int, ThreadPoolExecutor] = {}
_LOCAL = threading.local()


def _one_thread() -> None:
    torch.set_num_threads(1)  # per OS thread (OpenMP): each task's ops run on its own core


def thread_networks(nets: Networks) -> Networks:
    """``nets`` in the main thread; in a pool thread, that thread's replica of them (kept for reuse)."""
    if threading.current_thread() is threading.main_thread():
        return nets
    cache = getattr(_LOCAL, "nets", None)
    if cache is None or cache[0] is not nets:
        _LOCAL.nets = cache = (nets, nets.replica())
    return cache[1]


def task_pool(threads: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``threads`` threads whose torch ops are single-threaded."""
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="adaptdrive-task",
                                             initializer=_one_thread)
    return _POOLS[threads]


def outer_backward(nets: Networks, leaves: Sequence[Tensor], jobs: Sequence[TaskJob],
                   val_batches: Sequence[SegmentTensors], inner: InnerConfig, dice: bool,
                   old_logps: Sequence[Tensor] | None = None, clip: float = 0.0,
                   logps_out: list[Tensor] | None = None, threads: int = 1,
                   val_rows: Sequence[Tensor | None] | None = None, extras: Sequence[ExtraLoss] | None = None,
                   adapted_critic: bool = True,
                   fixed: Sequence[tuple[Tensor, Tensor] | None] | None = None) -> dict[str, float]:
    """Per-task outer losses and their gradients, accumulated into ``.grad`` of ``leaves`` in task order.

    Each task's job (its inner step(s) when they are still to run, then its outer losses and
    ``autograd.grad`` of them, which frees its graph) is independent of the others'. With
    ``threads > 1`` the jobs run on a pool of that many threads, each running its torch ops on one
    core: a task's small matrices (a few hundred rows) use two cores poorly, so the tasks of a
    minibatch run side by side instead. Measured on the learning regime's 40 outer steps of 2 tasks
    each (MLP 256 x 256, 256 + 256 transitions per task, 2-core VM): 1.65 s per iteration against
    1.81 s with two intra-op threads and 2.4 s with one (medians of 10 repeats; the Python parts
    hold the GIL, so two threads are not twice one). The gradients are summed in task order
    whatever the threads, so the result does not depend on ``threads``.

    ``old_logps`` / ``clip``: behaviour log-probs of the validation segments for a later outer
    step (clipped surrogate); ``logps_out`` receives this step's detached log-probs per task.
    ``val_rows``: per task, the validation rows this step scores, and ``fixed``, its held
    advantages and targets (:func:`task_outer_losses`).
    ``extras``: per task, more losses on theta and phi themselves (:data:`ExtraLoss`: the
    pre-update term of ``meta.pre_update_weight``, the regression of ``meta.critic: regress``).
    ``adapted_critic=False`` leaves the adapted critic's validation loss out of the gradient
    (``meta.critic: regress``; it is still computed and reported as ``adapted_critic_loss``).

    Returns:
        Means over the tasks: ``loss`` (the policy outer loss incl. DiCE), ``critic_loss`` (the
        critic loss this step minimises), ``adapted_critic_loss`` (phi'_i's on the validation
        rows) and, with extras, ``extra_policy_loss``.
    """
    m = len(jobs)
    weights = dice_weights(val_batches, inner.normalize_delta) if dice else [0.0] * m

    def run(i: int) -> tuple[tuple[Tensor | None, ...], float, float, Tensor, float, float]:
        tn = thread_networks(nets)
        res, s = jobs[i](tn)
        pl, acl, logp = task_outer_losses(tn, res, val_batches[i], inner, s if dice else None, weights[i],
                                          None if old_logps is None else old_logps[i], clip,
                                          None if val_rows is None else val_rows[i],
                                          None if fixed is None else fixed[i])
        cl = acl if adapted_critic else None
        epl = None
        if extras is not None:
            epl, ecl = extras[i](tn)
            cl = ecl if cl is None else (cl if ecl is None else cl + ecl)
        total = pl + (0.0 if epl is None else epl) + (0.0 if cl is None else cl)
        grads = torch.autograd.grad(total / m, list(leaves), allow_unused=True)
        return (grads, float(pl.detach()), float(acl.detach() if cl is None else cl.detach()), logp.detach(),
                float(acl.detach()), 0.0 if epl is None else float(epl.detach()))

    outs = list(task_pool(threads).map(run, range(m))) if threads > 1 and m > 1 else [run(i) for i in range(m)]
    for j, p in enumerate(leaves):
        for grads, *_ in outs:
            g = grads[j]
            if g is not None:
                p.grad = g if p.grad is None else p.grad + g
    if logps_out is not None:
        logps_out.extend(o[3] for o in outs)
    out = {"loss": sum(o[1] for o in outs) / m, "critic_loss": sum(o[2] for o in outs) / m,
           "adapted_critic_loss": sum(o[4] for o in outs) / m}
    if extras is not None:
        out["extra_policy_loss"] = sum(o[5] for o in outs) / m
    return out


def testtime_inner(inner: InnerConfig, meta: MetaConfig, adapt: AdaptConfig | None) -> InnerConfig:
    """The inner loop of ``meta.inner_procedure: testtime``: the test-time rule's own updates (eq. 5-8).

    Test time runs the NN controller (:class:`~adaptdrive.learn.rules.NNControllerRule`, SGD):
    each update one :func:`~adaptdrive.learn.inner.inner_step` at the rule's step sizes
    (:func:`~adaptdrive.learn.rules.step_sizes`) on the last ``adapt.steps_per_update`` env steps,
    collected by the policy of the update before. Meta-training with this inner config runs
    exactly that for ``meta.testtime_updates`` updates (``inner.steps``, ``fresh_data``), so the
    initialisation is meta-learned for the procedure test time runs; its meta-gradient is the
    variant's (``first_order`` is first-order MAML through all the updates; ``second_order``
    differentiates through every one of them).

    Raises:
        ConfigError: no test-time rule, or a rule the inner loop cannot run (``ppo``, Adam, a
            trust region, a critic warm-up), naming its key.
    """
    if adapt is None:
        raise ConfigError("meta.inner_procedure", "testtime", "needs the test-time rule of Meta-RL (adapt)")
    for key, bad, why in (("adapt.rule", adapt.rule != "nn-controller", "nn-controller"),
                          ("adapt.optimizer", adapt.optimizer != "sgd", "sgd"),
                          ("adapt.max_kl", adapt.max_kl > 0, "0 (no trust region)"),
                          ("adapt.anchor_kl", adapt.anchor_kl > 0, "0 (no anchor)"),
                          ("adapt.lr_schedule", adapt.lr_schedule != "constant", "constant"),
                          ("adapt.params", adapt.params != "all", "all (the head-only inner loop is meta.variant: "
                                                                  "head_only)"),
                          ("adapt.critic_warmup_steps", adapt.critic_warmup_steps > 0, "0 (no critic warm-up)")):
        if bad:
            raise ConfigError(key, getattr(adapt, key.split(".")[1]),
                              f"meta.inner_procedure: testtime runs the NN controller's SGD step as the inner loop; "
                              f"set Meta-RL's rule to {why} or use inner_procedure: maml")
    lr, critic_lr = step_sizes(adapt, inner)
    return dataclasses.replace(inner, alpha=lr, omega=critic_lr, steps=meta.testtime_updates,
                               segment_steps=adapt.steps_per_update, fresh_data=True)


class MetaLearner(LearnerState):
    """MAML meta-training of the policy and critic initialisations (eq. 9); see the module docstring.

    Args:
        nets: the networks (:func:`adaptdrive.learn.policy.build_networks`).
        inner: inner-loop settings (alpha, omega, n, H = segment_steps, k = steps, fresh_data).
        meta: outer-loop settings (beta, critic_lr, variant, dice, max_grad_norm).
        device: torch device (must be the networks' device).
        seed: initialisation seed of theta and phi.
        envs_per_task: parallel envs per task in each collection (``SamplerConfig.envs_per_task``).
        max_rejections: consecutive non-finite updates tolerated before :class:`NonFiniteError`.
        adapt: Meta-RL's test-time rule (``adapt.for_method('meta')``), needed by
            ``meta.inner_procedure: testtime`` (:func:`testtime_inner`; ``self.inner`` is then the
            derived inner loop and ``self.val_steps`` the validation segment's length).
        batched_outer: run an outer step's tasks as one batched pass where the configuration allows
            (:meth:`_batched_outer_backward`: the same gradient, summed in another order); False
            keeps the per-task passes everywhere (the tests compare the two).

    Example::

        nets = build_networks(env_cfg.obs_shape, ModelConfig())
        learner = MetaLearner(nets, InnerConfig(), MetaConfig(variant="head_only"))
        for it in range(10):
            stats = learner.iteration(sampler, taskset.seen[:4], seed=it)
            print(stats.as_dict()["meta/post_adapt_return"])
    """

    def __init__(self, nets: Networks, inner: InnerConfig, meta: MetaConfig, *, device: str | torch.device = "cpu",
                 seed: int = 0, envs_per_task: int = 1, max_rejections: int = 5,
                 adapt: AdaptConfig | None = None, batched_outer: bool = True) -> None:
        if torch.device(device) != nets.device:
            raise ConfigError("device", str(device), f"must be the networks' device {nets.device}")
        meta.validate("meta")
        self.val_steps = inner.segment_steps
        self.testtime = meta.inner_procedure == "testtime"
        if self.testtime:
            inner = testtime_inner(inner, meta, adapt)
        self.nets, self.inner, self.meta = nets, inner, meta
        self.spec = variant_spec(nets, meta.variant)
        self.reptile = meta.variant == "reptile"
        self.envs_per_task = int(envs_per_task)
        self.theta, self.phi = nets.init_params(seed)
        self.lrs: Params = {}
        self.value_lrs: Params = {}
        if self.spec.learned_lrs:
            self.lrs = {k: torch.full_like(v.detach(), inner.alpha).requires_grad_(True) for k, v in self.theta.items()}
            self.value_lrs = {k: torch.full_like(v.detach(), inner.omega).requires_grad_(True)
                              for k, v in self.phi.items()}
        self.opt_theta = torch.optim.Adam(list(self.theta.values()) + list(self.lrs.values()), lr=meta.beta)
        self.opt_phi = torch.optim.Adam(list(self.phi.values()) + list(self.value_lrs.values()), lr=meta.critic_lr)
        self.generator = torch.Generator(device=nets.device)
        self.generator.manual_seed(seed)
        self.outer = UpdateGuard(max_rejections)
        self.iterations = 0
        self.batched_outer = bool(batched_outer)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """theta, phi, Meta-SGD step sizes, both Adam states, the generator, backoff, iteration count."""
        return {**self._base_state(), "lrs": {k: v.detach().clone() for k, v in self.lrs.items()},
                "value_lrs": {k: v.detach().clone() for k, v in self.value_lrs.items()},
                "variant": self.meta.variant}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (same networks and variant).

        Raises:
            ConfigError: the state was saved with another meta-gradient variant.
        """
        if state.get("variant", self.meta.variant) != self.meta.variant:
            raise ConfigError("meta.variant", self.meta.variant,
                              f"the checkpoint was trained with {state['variant']!r}; use that variant to resume")
        self._load_base(state)
        load_params(self.lrs, state["lrs"])
        load_params(self.value_lrs, state["value_lrs"])

    # ------------------------------------------------------------------ iteration
    def _collect(self, sampler: Sampler, thetas: Sequence[Params], tasks: Sequence[DrivingTask],
                 seed: int, steps: int | None = None, reset: bool = True) -> list[Segment]:
        act = make_act_fn(self.nets, thetas, generator=self.generator)
        return sampler.collect(act, tasks, steps or self.inner.segment_steps, envs_per_task=self.envs_per_task,
                               reset=reset, seed=seed)

    def iteration(self, sampler: Sampler, tasks: Sequence[DrivingTask], seed: int) -> MetaStats:
        """One meta-iteration on ``tasks`` (the meta-batch); reproducible given ``seed`` and the state.

        Raises:
            ConfigError: empty task list.
            NonFiniteError: too many consecutive non-finite meta-updates.
        """
        if not tasks:
            raise ConfigError("tasks", [], "a meta-iteration needs at least one task")
        k = self.inner.steps
        seeds = derive_seeds(seed, k + 2)
        self.generator.manual_seed(seeds[-1])
        stats = MetaStats()
        m = len(tasks)
        current: list[tuple[Params, Params]] = [(self.theta, self.phi)] * m
        s_pre: list[Tensor | None] = [None] * m
        results: list[InnerResult] = []
        batches: list[SegmentTensors] = []
        inner_info: dict[str, list[float]] = {"critic": [], "obj": [], "norm": []}
        pre_summary = last_summary = (0.0, None)
        step_batches: list[list[SegmentTensors]] = []
        for step in range(k):
            if step == 0 or self.inner.fresh_data:
                t0 = time.perf_counter()
                # testtime: the batches after the first continue the episodes, as a test-time stream does
                segs = self._collect(sampler, [c[0] for c in current], tasks, seeds[step],
                                     reset=not (self.testtime and step > 0))
                stats.time_sample += time.perf_counter() - t0
                self._record(stats, segs, "pre", step)
                if step == 0:
                    pre_summary = segment_summary(segs)
                last_summary = segment_summary(segs)
                batches = [segment_tensors(s, self.nets) for s in segs]
            step_batches.append(batches)
            t0 = time.perf_counter()
            results = []
            for i in range(m):
                res = adapt_step(self.nets, current[i][0], current[i][1], batches[i], self.inner, self.spec,
                                 self.lrs, self.value_lrs, self.meta.dice)
                results.append(res)
                current[i] = (res.theta, res.phi)
                s_pre[i] = res.logp.mean() if s_pre[i] is None else s_pre[i] + res.logp.mean()
                inner_info["critic"].append(res.critic_loss)
                inner_info["obj"].append(res.objective)
                inner_info["norm"].append(res.grad_norm)
            stats.time_inner += time.perf_counter() - t0
        if not all(params_finite(th) and params_finite(ph) for th, ph in current):
            # theta'_i is NaN/inf: no validation rollout with it; reject the whole update
            stats.values = self._reject({"meta/loss": float("nan"), "critic/loss": float("nan")})
            self.iterations += 1
            return stats
        post_summary: tuple[float, float | None] | None = None
        if self.reptile:  # no validation segment: the outer step uses only the inner loop's result
            t0 = time.perf_counter()
            v = self._reptile_step(results, step_batches, inner_info)
            stats.time_outer += time.perf_counter() - t0
        else:
            t0 = time.perf_counter()
            val_segs = self._collect(sampler, [c[0] for c in current], tasks, seeds[k], self.val_steps,
                                     reset=not self.testtime)
            stats.time_sample += time.perf_counter() - t0
            self._record(stats, val_segs, "post", k)
            post_summary = segment_summary(val_segs)
            t0 = time.perf_counter()
            val_batches = [segment_tensors(s, self.nets) for s in val_segs]
            v = self._outer_steps(results, s_pre, step_batches, val_batches)
            stats.time_outer += time.perf_counter() - t0
        v.update({"meta/pre_adapt_return": pre_summary[0],
                  "meta/inner_objective": float(np.mean(inner_info["obj"])),
                  "meta/inner_grad_norm": float(np.mean(inner_info["norm"])),
                  "critic/inner_loss": float(np.mean(inner_info["critic"])),
                  "meta/tasks": float(m)})
        if pre_summary[1] is not None:
            v["meta/pre_adapt_success"] = pre_summary[1]
        if post_summary is not None:
            v["meta/post_adapt_return"] = post_summary[0]
            if post_summary[1] is not None:
                v["meta/post_adapt_success"] = post_summary[1]
        if k > 1 and self.inner.fresh_data:  # the last inner batch, collected by theta'_{k-1}
            v["meta/last_inner_return"] = last_summary[0]
        if self.lrs:
            v["meta/inner_lr_mean"] = float(torch.cat([x.detach().reshape(-1) for x in self.lrs.values()]).mean())
        stats.values = v
        self.iterations += 1
        return stats

    def _outer_steps(self, results: list[InnerResult], s_pre: list[Tensor | None],
                     step_batches: Sequence[Sequence[SegmentTensors]],
                     val_batches: Sequence[SegmentTensors]) -> dict[str, float]:
        """``meta.outer_steps`` epochs of ``meta.outer_minibatches`` outer Adam steps on this iteration's data.

        The first step uses the inner results already computed (MAML's step exactly when there is
        one minibatch); every later one adapts its tasks again from the moved theta (ProMP-style)
        and uses the clipped surrogate against the validation segments' behaviour log-probs.
        ``meta.outer_minibatch_by: tasks``: minibatches are disjoint sets of tasks, drawn anew each
        epoch. ``rows``: every step takes every task, each scored on a disjoint random part of
        its validation rows (and pre-update rows, for the terms below), drawn anew each epoch, so
        an epoch uses every row once whatever the number of minibatches. The tasks of a step run
        side by side on the learner's torch threads (:func:`outer_backward`).

        ``meta.pre_update_weight`` w > 0 adds, per task, w x the pre-update segment's own loss at
        (theta, phi): -J (eq. 7-8, PPO-clipped against the collecting policy, advantages and
        targets of phi fixed at the iteration's start, as Pre-RL's epochs) plus, with
        ``meta.critic: meta``, L_V of phi (eq. 5-6). ``meta.critic: regress`` steps phi on the
        regression of V_phi to those fixed targets on the pre-update and validation rows instead
        of the adapted critic's validation loss. ``meta.outer_readapt: pass`` re-runs the inner
        steps once per pass instead of once per step (:meth:`_held_updates`).
        """
        m = len(val_batches)
        meta = self.meta
        with torch.no_grad():  # behaviour log-probs of every task, from the policies that collected the data
            behaviour = [policy_dist(self.nets, r.theta, val.obs).log_prob(val.actions)
                         for r, val in zip(results, val_batches, strict=True)]
        regress = meta.critic == "regress"
        w = meta.pre_update_weight
        pre_flat = ([flatten_for_epochs(self.nets, self.theta, self.phi, [b], self.inner) for b in step_batches[0]]
                    if (w > 0 or regress) else None)
        val_targets = None
        if regress:
            with torch.no_grad():
                val_targets = [td_errors(self.nets, self.phi, b, self.inner, self.theta)[0].reshape(-1)
                               for b in val_batches]
        by_rows = meta.outer_minibatch_by == "rows"
        chunks_n = meta.outer_minibatches if by_rows else min(meta.outer_minibatches, m)
        if by_rows:
            fewest = min([b.steps for b in val_batches] + [f.rows for f in pre_flat or []])
            if fewest < chunks_n:
                raise ConfigError("meta.outer_minibatches", chunks_n,
                                  f"with outer_minibatch_by: rows each part needs a row, and a task's segment has "
                                  f"{fewest}; use at most {fewest} or longer segments")
        threads = torch.get_num_threads()
        leaves = [*self.theta.values(), *self.lrs.values(), *self.phi.values(), *self.value_lrs.values()]
        v: dict[str, float] = {}
        step = 0
        held: list[tuple[Params, Params, tuple[Tensor, Tensor]]] | None = None
        for epoch in range(meta.outer_steps):
            if meta.outer_readapt == "pass":
                held = self._held_updates(results, step_batches, val_batches, epoch == 0)
            stacks: dict[tuple[int, ...], tuple[Params, Params]] = {}
            if by_rows:
                val_parts = [self._row_parts(b.steps, chunks_n) for b in val_batches]
                pre_parts = ([self._row_parts(f.rows, chunks_n) for f in pre_flat] if pre_flat is not None
                             else None)
                minibatches = [(list(range(m)), c) for c in range(chunks_n)]
            else:
                pre_parts = None
                order = (torch.randperm(m, generator=self.generator).tolist() if chunks_n > 1 else list(range(m)))
                minibatches = [([int(i) for i in chunk], None) for chunk in np.array_split(np.array(order), chunks_n)]
            for idx, c in minibatches:
                if step == 0:
                    jobs = [(lambda _tn, r=results[i], s=s_pre[i]: (r, s)) for i in idx]
                elif held is not None:  # theta'_i = theta + Delta_i with this pass's Delta_i (first-order)
                    jobs = [(lambda _tn, d=held[i][:2], r=results[i]: (self._shifted(d, r), None)) for i in idx]
                else:
                    # the k inner steps again from the moved theta and phi, on the segments already
                    # collected (step_batches holds one entry per inner step)
                    jobs = [(lambda tn, i=i: adapt_task(tn, self.theta, self.phi, [b[i] for b in step_batches],
                                                        self.inner, self.spec, self.lrs, self.value_lrs,
                                                        meta.dice)) for i in idx]
                val_rows = None if c is None else [val_parts[i][c] for i in idx]
                extras = None
                if pre_flat is not None:
                    extras = [self._extra_loss(pre_flat[i], None if c is None else pre_parts[i][c],
                                               val_batches[i], None if val_targets is None else val_targets[i],
                                               None if val_rows is None else val_rows[k])
                              for k, i in enumerate(idx)]
                self.opt_theta.zero_grad(set_to_none=True)
                self.opt_phi.zero_grad(set_to_none=True)
                first = step == 0 and chunks_n == 1
                pre_rows = None if pre_parts is None or c is None else [pre_parts[i][c] for i in idx]
                if self._batchable(held, val_batches, idx, val_rows, pre_flat, pre_rows):
                    losses = self._batched_outer_backward(idx, held, val_batches, None if first else behaviour,
                                                          0.0 if first else meta.outer_clip, val_rows, pre_flat,
                                                          pre_rows, val_targets, stacks)
                else:
                    losses = outer_backward(self.nets, leaves, jobs, [val_batches[i] for i in idx], self.inner,
                                            meta.dice, old_logps=None if first else [behaviour[i] for i in idx],
                                            clip=0.0 if first else meta.outer_clip, threads=threads,
                                            val_rows=val_rows, extras=extras, adapted_critic=not regress,
                                            fixed=None if held is None or step == 0 else [held[i][2] for i in idx])
                v = self._step(losses)
                step += 1
                if v["meta/rejected"]:
                    return v
        v["meta/outer_updates"] = float(step)
        return v

    def _batchable(self, held: list | None, val_batches: Sequence[SegmentTensors], idx: Sequence[int],
                   val_rows: Sequence[Tensor] | None, pre_flat: Sequence[FlatBatch] | None,
                   pre_rows: Sequence[Tensor] | None) -> bool:
        """Whether an outer step can run as one batched pass (:meth:`_batched_outer_backward`).

        It needs every task's adapted parameters as theta + Delta_i with d theta'_i / d theta = I:
        ``outer_readapt: pass`` (held updates), which :meth:`MetaConfig.validate` allows only with the
        ``first_order`` variant and no DiCE (so step 0's inner results are of that form too, and no
        step sizes are learned); and as many scored rows in every task (so that the mean over all
        rows is the mean of the tasks' means).
        """
        if not self.batched_outer or held is None:
            return False
        sizes = {val_batches[i].steps if val_rows is None else int(val_rows[j].numel()) for j, i in enumerate(idx)}
        if pre_flat is not None:
            pre_sizes = {pre_flat[i].rows if pre_rows is None else int(pre_rows[j].numel())
                         for j, i in enumerate(idx)}
            if len(pre_sizes) != 1:
                return False
        return len(sizes) == 1

    def _batched_outer_backward(self, idx: Sequence[int], held: list[tuple[Params, Params, tuple[Tensor, Tensor]]],
                                val_batches: Sequence[SegmentTensors], behaviour: Sequence[Tensor] | None,
                                clip: float, val_rows: Sequence[Tensor] | None,
                                pre_flat: Sequence[FlatBatch] | None, pre_rows: Sequence[Tensor] | None,
                                val_targets: Sequence[Tensor] | None,
                                stacks: dict[tuple[int, ...], tuple[Params, Params]]) -> dict[str, float]:
        """One outer step on the tasks ``idx`` as one batched pass; returns what :func:`outer_backward` does.

        The same losses as the per-task path (:func:`task_outer_losses` at theta'_i = theta +
        Delta theta_i with the held advantages and targets, plus the :meth:`_extra_loss` terms at
        theta, phi), averaged over the tasks; but the m adapted policies and critics run as one
        :func:`~adaptdrive.learn.policy.shifted_log_prob` / ``shifted_values`` call, the terms at
        theta, phi run once on the tasks' rows concatenated (equal row counts: the mean over all
        rows is the mean of the tasks' means), and one ``autograd.grad`` replaces m. Measured:
        ``benchmarks/outer_steps.py`` (``parity`` against ``parity-per-task``). ``stacks``: the pass's
        held updates stacked per task set (filled here; a new dict for every pass).
        """
        meta, nets, m = self.meta, self.nets, len(idx)
        regress, w = meta.critic == "regress", meta.pre_update_weight
        rv = [slice(None) if val_rows is None else val_rows[j] for j in range(m)]

        def val(get: Callable[[int, slice | Tensor], Tensor]) -> Tensor:  # per task, its scored rows: (m, B, ...)
            return torch.stack([get(i, rv[j]) for j, i in enumerate(idx)])

        if tuple(idx) not in stacks:  # a pass's steps share its held updates: stacked once per pass
            stacks[tuple(idx)] = ({k: torch.stack([held[i][0][k] for i in idx]) for k in self.theta},
                                  {k: torch.stack([held[i][1][k] for i in idx]) for k in self.phi})
        d_th, d_ph = stacks[tuple(idx)]
        obs = val(lambda i, r: nets.to_input(val_batches[i].obs[r]))
        adv = val(lambda i, r: held[i][2][0][r])
        targets = val(lambda i, r: held[i][2][1][r])
        logp = shifted_log_prob(nets, self.theta, d_th, obs, val(lambda i, r: val_batches[i].actions[r]))
        pl = -surrogate_objective(logp, adv, None if behaviour is None else val(lambda i, r: behaviour[i][r]), clip)
        with torch.no_grad() if regress else torch.enable_grad():  # regress: reported, not minimised
            acl = critic_loss(targets - shifted_values(nets, self.phi, d_ph, obs, self.theta, d_th))
        cl = None if regress else acl
        epl = None
        if pre_flat is not None:
            rp = [slice(None) if pre_rows is None else pre_rows[j] for j in range(m)]
            pre = [pre_flat[i] for i in idx]

            def rows(name: str) -> Tensor:  # one FlatBatch field's scored pre-update rows of every task, concatenated
                return torch.cat([getattr(p, name)[r] for p, r in zip(pre, rp, strict=True)])

            if w > 0:
                obj, _ = policy_objective(nets, self.theta, rows("obs"), rows("actions"), rows("adv"), 0.0,
                                          rows("old_logp"), meta.outer_clip)
                epl = -w * obj
                if not regress:
                    cl = cl + w * critic_loss(rows("targets") - values(nets, self.phi, rows("obs"), self.theta))
            if regress:
                all_obs = torch.cat([rows("obs"), *(val_batches[i].obs[rv[j]] for j, i in enumerate(idx))])
                all_t = torch.cat([rows("targets"), *(val_targets[i][rv[j]] for j, i in enumerate(idx))])
                cl = critic_loss(all_t - values(nets, self.phi, all_obs, self.theta))
        loss = pl + (0.0 if epl is None else epl) + (0.0 if cl is None else cl)
        leaves = [*self.theta.values(), *self.phi.values()]
        for p, g in zip(leaves, torch.autograd.grad(loss, leaves, allow_unused=True), strict=True):
            p.grad = g
        out = {"loss": float(pl.detach()), "critic_loss": float((acl if cl is None else cl).detach()),
               "adapted_critic_loss": float(acl.detach())}
        if pre_flat is not None:
            out["extra_policy_loss"] = 0.0 if epl is None else float(epl.detach())
        return out

    def _reptile_step(self, results: Sequence[InnerResult], step_batches: Sequence[Sequence[SegmentTensors]],
                      inner_info: dict[str, list[float]]) -> dict[str, float]:
        """``meta.variant: reptile``: one Adam step of theta along mean_i (theta - theta'_i) (:func:`reptile_direction`).

        The direction goes into ``.grad`` and through :meth:`_step`: the same non-finite check,
        clipping to ``meta.max_grad_norm``, schedule, backoff and Adam (beta; ``meta.critic_lr``)
        as the gradient variants' outer steps. phi: ``meta.critic: meta`` steps along
        mean_i (phi - phi'_i); ``regress`` along the gradient of the regression of V_phi to value
        targets of phi (fixed, computed here) on every inner batch of every task (all the
        iteration's rows: there is no validation segment), averaged over tasks; with a shared
        encoder that regression does not reach theta's (Reptile's direction is theta's whole step).

        There is no outer loss: ``meta/loss`` is minus the mean inner objective and
        ``critic/loss`` the mean inner critic loss (``critic: meta``; the loss the direction
        descends to first order, Nichol et al. 2018 sec. 5) or the regression loss;
        ``critic/adapted_loss`` is the last inner step's critic loss (of phi'_{k-1} on its batch).
        Logged besides: ``meta/reptile_step_norm`` (the norm of the step theta moved),
        ``meta/reptile_task_step_norm`` (mean_i |theta'_i - theta|: ``meta/grad_norm``, the
        direction's norm, is at most this, equal when the tasks agree) and, with ``critic: meta``,
        ``critic/reptile_step_norm`` (|mean_i (phi - phi'_i)|).
        """
        m = len(results)
        d_theta, d_phi = reptile_direction(self.theta, self.phi, results)
        losses = {"loss": -float(np.mean(inner_info["obj"])), "critic_loss": float(np.mean(inner_info["critic"])),
                  "adapted_critic_loss": float(np.mean([r.critic_loss for r in results]))}
        self.opt_theta.zero_grad(set_to_none=True)
        self.opt_phi.zero_grad(set_to_none=True)
        for key, p in self.theta.items():
            p.grad = d_theta[key].clone()
        if self.meta.critic == "regress":
            theta = {key: v.detach() for key, v in self.theta.items()}
            batches = step_batches if self.inner.fresh_data else step_batches[:1]
            total = None
            for i in range(m):
                with torch.no_grad():
                    targets = torch.cat([td_errors(self.nets, self.phi, b[i], self.inner, theta)[0].reshape(-1)
                                         for b in batches])
                obs = torch.cat([b[i].obs for b in batches])
                loss = critic_loss(targets - values(self.nets, self.phi, obs, theta)) / m
                total = loss if total is None else total + loss
            grads = torch.autograd.grad(total, list(self.phi.values()), allow_unused=True)
            for p, g in zip(self.phi.values(), grads, strict=True):
                p.grad = torch.zeros_like(p) if g is None else g
            losses["critic_loss"] = float(total.detach())
        else:
            for key, p in self.phi.items():
                p.grad = d_phi[key].clone()
        before = {key: v.detach().clone() for key, v in self.theta.items()}
        v = self._step(losses)
        v["meta/reptile_task_step_norm"] = float(np.mean(
            [global_norm([r.theta[key].detach() - before[key] for key in before]) for r in results]))
        if self.meta.critic == "meta":
            v["critic/reptile_step_norm"] = global_norm(list(d_phi.values()))
        if not v["meta/rejected"]:
            v["meta/reptile_step_norm"] = global_norm([self.theta[key].detach() - before[key] for key in before])
            v["meta/outer_updates"] = 1.0
        return v

    def _held_updates(self, results: Sequence[InnerResult], step_batches: Sequence[Sequence[SegmentTensors]],
                      val_batches: Sequence[SegmentTensors],
                      first: bool) -> list[tuple[Params, Params, tuple[Tensor, Tensor]]]:
        """``meta.outer_readapt: pass``: per task (Delta theta_i, Delta phi_i, (advantages, targets)).

        The first pass takes the update from the inner results already computed; later passes run
        the ``inner.steps`` inner steps again from the moved theta (first-order, so the update is a
        constant) and hold it for the pass's minibatches, with the validation segment's
        advantages and value targets of the adapted critic at the pass's start (as PPO holds
        them for a batch's epochs).
        """
        out = []
        for i, r in enumerate(results):
            if first:
                th, ph = r.theta, r.phi
            else:
                th0 = {k: v.detach().requires_grad_(True) for k, v in self.theta.items()}
                ph0 = {k: v.detach().requires_grad_(True) for k, v in self.phi.items()}
                res, _ = adapt_task(self.nets, th0, ph0, [b[i] for b in step_batches], self.inner, self.spec,
                                    None, None, False)
                th, ph = res.theta, res.phi
            th = {k: v.detach() for k, v in th.items()}
            ph = {k: v.detach() for k, v in ph.items()}
            with torch.no_grad():
                targets, deltas = td_errors(self.nets, ph, val_batches[i], self.inner, th)
            out.append(({k: th[k] - self.theta[k].detach() for k in self.theta},
                        {k: ph[k] - self.phi[k].detach() for k in self.phi},
                        (advantages(deltas, self.inner), targets.reshape(-1))))
        return out

    def _shifted(self, delta: tuple[Params, Params], like: InnerResult) -> InnerResult:
        """The task's adapted parameters theta + Delta theta_i, phi + Delta phi_i in the graph of the learner's leaves (d theta'/d theta = I)."""
        th = {k: v + delta[0][k] for k, v in self.theta.items()}
        ph = {k: v + delta[1][k] for k, v in self.phi.items()}
        return InnerResult(theta=th, phi=ph, logp=like.logp, critic_loss=like.critic_loss, objective=like.objective,
                           grad_norm=like.grad_norm)

    def _row_parts(self, rows: int, parts: int) -> list[Tensor]:
        """A random split of ``rows`` flat row indices into ``parts`` disjoint parts (from the learner's generator)."""
        perm = torch.randperm(rows, generator=self.generator, device=self.nets.device)
        return list(torch.tensor_split(perm, parts))

    def _extra_loss(self, pre: FlatBatch, pre_rows: Tensor | None, val: SegmentTensors, val_targets: Tensor | None,
                    val_rows: Tensor | None) -> ExtraLoss:
        """One task's :data:`ExtraLoss`: the pre-update term and/or the critic regression (:meth:`_outer_steps`)."""
        w, clip, regress = self.meta.pre_update_weight, self.meta.outer_clip, self.meta.critic == "regress"
        rp = slice(None) if pre_rows is None else pre_rows
        rv = slice(None) if val_rows is None else val_rows

        def loss(tn: Networks) -> tuple[Tensor | None, Tensor | None]:
            pl = cl = None
            if w > 0:
                obj, _ = policy_objective(tn, self.theta, pre.obs[rp], pre.actions[rp], pre.adv[rp], 0.0,
                                          pre.old_logp[rp], clip)
                pl = -w * obj
                if not regress:
                    cl = w * critic_loss(pre.targets[rp] - values(tn, self.phi, pre.obs[rp], self.theta))
            if regress:
                obs = torch.cat([pre.obs[rp], val.obs[rv]], 0)
                targets = torch.cat([pre.targets[rp], val_targets[rv]], 0)
                cl = critic_loss(targets - values(tn, self.phi, obs, self.theta))
            return pl, cl

        return loss

    def _step(self, losses: dict[str, float]) -> dict[str, float]:
        pol = list(self.theta.values()) + list(self.lrs.values())
        val = list(self.phi.values()) + list(self.value_lrs.values())
        gn, cgn = global_norm([p.grad for p in pol]), global_norm([p.grad for p in val])
        out = {"meta/loss": losses["loss"], "critic/loss": losses["critic_loss"], "meta/grad_norm": gn,
               "critic/grad_norm": cgn, "critic/adapted_loss": losses.get("adapted_critic_loss", losses["critic_loss"])}
        if "extra_policy_loss" in losses:
            out["meta/pre_update_loss"] = losses["extra_policy_loss"]
        # a NaN or inf entry of any gradient makes its global norm NaN or inf
        finite = (np.isfinite(losses["loss"]) and np.isfinite(losses["critic_loss"]) and np.isfinite(gn)
                  and np.isfinite(cgn))
        if not finite:
            return self._reject(out)
        scale = lr_scale(self.meta.lr_schedule, self.progress)
        self._apply_step(pol, val, self.meta.max_grad_norm, self.meta.beta * scale, self.meta.critic_lr * scale)
        out["meta/rejected"] = 0.0
        out["meta/lr_backoff"] = self.outer.backoff
        out["meta/lr_scale"] = scale
        return out

    def _reject(self, out: dict[str, float]) -> dict[str, float]:
        """Drop the gradients (parameters untouched), halve the step sizes, maybe raise."""
        self.opt_theta.zero_grad(set_to_none=True)
        self.opt_phi.zero_grad(set_to_none=True)
        out["meta/rejected"] = 1.0
        self.outer.reject("the meta-loss or meta-gradient")
        out["meta/lr_backoff"] = self.outer.backoff
        return out

    @staticmethod
    def _record(stats: MetaStats, segs: Sequence[Segment], phase: str, step: int) -> None:
        for s in segs:
            stats.add_segment(s)
            for e in s.episodes:
                rec = dict(e)
                rec.setdefault("task", s.task.name)
                rec["phase"] = phase
                rec["inner_step"] = step
                stats.episodes.append(rec)
