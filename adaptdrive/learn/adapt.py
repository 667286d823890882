"""Test-time adaptation: ONE procedure for the Meta-RL, Pre-RL and Rand-RL initialisations.

:func:`adapt_on_task` keeps adapting with the NN controller on one task, as the paper's Figure 1:
a single continuing stream of experience (one env; consecutive ``sampler.collect(..., reset=False)``
calls of ``AdaptConfig.steps_per_update`` steps each) and one update per segment -- by default
20 env steps per update, so 10,000 steps = 500 updates. The update is the inner-loop rule itself
(:func:`adaptdrive.learn.inner.inner_step`: critic SGD with omega on delta^2, policy SGD with alpha
on log pi * delta, eq. 5-8; ``AdaptConfig.lr > 0`` replaces alpha, ``AdaptConfig.critic_lr > 0``
replaces omega), or Adam with ``AdaptConfig.optimizer = 'adam'`` (the same two step sizes). Test
time runs hundreds of updates on small segments where meta-training ran one step on
``inner.segment_steps x envs_per_task`` transitions: scaling alpha and omega by the batch ratio
(linear scaling) keeps the per-transition step of the meta-trained rule; ``AdaptConfig.max_kl``
bounds each policy step in KL (:func:`trust_region_step`). Every finished episode is recorded
against the adaptation env steps and the number of updates done.

With ``AdaptConfig.eval_at`` (e.g. ``[0, 1, 10, 50, 100, 500]``) the policy of each stream drives
mean-action episodes (:func:`~adaptdrive.learn.evaluate.evaluate_policy`) on its task when its
count of accepted updates reaches each listed k, in the envs of a separate ``eval_sampler``: the
stream's own env and its continuing episode are not touched. A stream that ends below some k (its
rejected updates do not count) is evaluated once more at the end with the updates it has.

:func:`few_shot_returns` is the MAML test protocol (return after 0, 1, ..., k inner steps).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch

from adaptdrive.config import AdaptConfig, InnerConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn.common import UpdateGuard, derive_seeds, global_norm, leaf_copies, params_finite, set_lr
from adaptdrive.learn.inner import actor_critic_losses, inner_step, segment_tensors
from adaptdrive.learn.policy import Networks, Params, gaussian_kl_of, make_act_fn, policy_mean_log_std
from adaptdrive.sampling.base import Sampler, Segment
from adaptdrive.tasks import DrivingTask


@dataclass
class AdaptResult:
    """What an adaptation run on one task produced."""

    task: str
    episodes: list[dict[str, Any]] = field(default_factory=list)
    updates_log: list[dict[str, Any]] = field(default_factory=list)
    env_steps: int = 0
    updates: int = 0
    rejected: int = 0  # non-finite updates plus trust-region steps shrunk to nothing (``no_step``)
    no_step: int = 0
    evaluations: list[dict[str, Any]] = field(default_factory=list)  # mean-action rows at adapt.eval_at
    theta: Params = field(default_factory=dict)
    phi: Params = field(default_factory=dict)


class _Updater:
    """One test-time update per segment: the inner SGD rule, or Adam."""

    def __init__(self, nets: Networks, theta: Params, phi: Params, inner: InnerConfig, adapt: AdaptConfig) -> None:
        self.nets, self.inner, self.adapt = nets, inner, adapt
        self.theta, self.phi = leaf_copies(theta), leaf_copies(phi)
        self.lr = adapt.lr if adapt.lr > 0 else inner.alpha
        self.critic_lr = adapt.critic_lr if adapt.critic_lr > 0 else inner.omega
        self.rule = dataclasses.replace(inner, alpha=self.lr, omega=self.critic_lr)
        self.opts: tuple[torch.optim.Optimizer, torch.optim.Optimizer] | None = None
        if adapt.optimizer == "adam":
            self.opts = (torch.optim.Adam(list(self.theta.values()), lr=self.lr),
                         torch.optim.Adam(list(self.phi.values()), lr=self.critic_lr))
        elif adapt.optimizer != "sgd":
            raise ConfigError("adapt.optimizer", adapt.optimizer, "must be 'sgd' or 'adam'")

    def update(self, seg: Segment, scale: float = 1.0) -> dict[str, float] | None:
        """Update from one segment; None when the result was non-finite (parameters untouched).

        ``scale`` multiplies the step sizes: the backoff after rejected (non-finite) updates.
        """
        b = segment_tensors(seg, self.nets)
        if self.opts is None:
            rule = self.rule if scale == 1.0 else dataclasses.replace(
                self.rule, alpha=self.rule.alpha * scale, omega=self.rule.omega * scale)
            res = inner_step(self.nets, self.theta, self.phi, b, rule)
            new_t, new_p = {k: v.detach() for k, v in res.theta.items()}, {k: v.detach() for k, v in res.phi.items()}
            if not (params_finite(new_t) and params_finite(new_p)):
                return None
            info = {"critic_loss": res.critic_loss, "objective": res.objective, "grad_norm": res.grad_norm}
            if self.adapt.max_kl > 0:
                new_t, info["kl"], info["step_scale"] = trust_region_step(
                    self.nets, {k: v.detach() for k, v in self.theta.items()}, new_t, b.obs, self.adapt.max_kl)
            self.theta, self.phi = leaf_copies(new_t), leaf_copies(new_p)
            return info
        opt_t, opt_p = self.opts
        set_lr(opt_t, self.lr * scale)
        set_lr(opt_p, self.critic_lr * scale)
        opt_t.zero_grad(set_to_none=True)
        opt_p.zero_grad(set_to_none=True)
        loss = actor_critic_losses(self.nets, self.theta, self.phi, b, self.inner)
        cl, obj = loss.critic, loss.objective
        (cl - obj).backward()
        pol, val = list(self.theta.values()), list(self.phi.values())
        grads = [p.grad for p in pol + val if p.grad is not None]
        if not (np.isfinite(float(cl.detach())) and np.isfinite(float(obj.detach()))
                and all(bool(torch.isfinite(g).all()) for g in grads)):
            return None
        gn = global_norm([p.grad for p in pol])
        if self.inner.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(pol, self.inner.max_grad_norm)
            torch.nn.utils.clip_grad_norm_(val, self.inner.max_grad_norm)
        before = {k: v.detach().clone() for k, v in self.theta.items()}
        opt_t.step()
        opt_p.step()
        info = {"critic_loss": float(cl.detach()), "objective": float(obj.detach()), "grad_norm": gn}
        if self.adapt.max_kl > 0:
            new_t, info["kl"], info["step_scale"] = trust_region_step(
                self.nets, before, {k: v.detach() for k, v in self.theta.items()}, b.obs, self.adapt.max_kl)
            with torch.no_grad():
                for k, v in self.theta.items():
                    v.copy_(new_t[k])
        return info


def trust_region_step(nets: Networks, old: Params, new: Params, obs: torch.Tensor, max_kl: float,
                      tries: int = 10) -> tuple[Params, float, float]:
    """Shrink the policy step old -> new until mean KL(pi_old || pi_new) on ``obs`` is <= ``max_kl``.

    A parameter-space step size says little about how far a trained policy moves: along the
    policy gradient (the directions of largest change of log pi) steps of norm ~0.006 per update
    cut a pretrained MetaDrive policy's mean episode reward from 23.2 to 2.7 within 1,500 steps,
    while random steps of the same norm left it at 23.3 (benchmarks/adapt_diagnosis.py). Bounding the KL per update, as
    TRPO/PPO do, makes the step a statement about behaviour, the same for every initialisation.
    The first shrink factor is sqrt(max_kl / KL) (KL is quadratic in a small step), then halving.

    Returns:
        (parameters, KL of the accepted step, scale applied to the step).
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


def _episode_rows(seg: Segment) -> list[int]:
    """Step index (within the segment, env 0) at which each finished episode ended."""
    return [int(t) for t in np.nonzero(seg.dones[:, 0])[0]]


def adapt_on_task(nets: Networks, theta: Params, phi: Params, sampler: Sampler, task: DrivingTask,
                  inner: InnerConfig, adapt: AdaptConfig, *, seed: int,
                  on_episode: Callable[[dict], None] | None = None,
                  on_update: Callable[[dict], None] | None = None,
                  device: str | torch.device = "cpu", max_rejections: int = 5) -> AdaptResult:
    """Adapt (theta, phi) on ``task`` for ``adapt.steps`` env steps of one continuing stream.

    Args:
        nets: the networks.
        theta: initial policy parameters (Meta-RL, Pre-RL or Rand-RL; not modified).
        phi: initial value parameters (not modified).
        sampler: any sampler; one env is used.
        task: the task to adapt on.
        inner: the update rule's settings (alpha, omega, gamma, n, clipping, ...).
        adapt: steps, steps_per_update, lr, optimizer.
        seed: seeds every collection (derived per segment) and the action noise.
        on_episode: called with each finished episode's record: task, env_steps, updates,
            updates_at_start, reward, success, collision, off_road, route_completion, length,
            mean_speed_kmh (and the sampler's raw record fields).
        on_update: called after each update with task, env_steps, updates, critic_loss, objective,
            grad_norm, segment_reward, rejected.
        device: the networks' device.
        max_rejections: consecutive non-finite updates tolerated before ``NonFiniteError``.

    Returns:
        :class:`AdaptResult` (records, env steps, updates, final theta and phi).
    """
    return adapt_streams(nets, [(theta, phi)], sampler, [task], inner, adapt, seed=seed,
                         on_episode=None if on_episode is None else (lambda i, rec: on_episode(rec)),
                         on_update=None if on_update is None else (lambda i, row: on_update(row)),
                         device=device, max_rejections=max_rejections)[0]


def adapt_streams(nets: Networks, inits: Sequence[tuple[Params, Params]], sampler: Sampler,
                  tasks: Sequence[DrivingTask], inner: InnerConfig, adapt: AdaptConfig, *, seed: int,
                  on_episode: Callable[[int, dict], None] | None = None,
                  on_update: Callable[[int, dict], None] | None = None,
                  device: str | torch.device = "cpu", max_rejections: int = 5,
                  eval_sampler: Sampler | None = None,
                  on_eval: Callable[[int, dict], None] | None = None,
                  rules: Sequence[AdaptConfig] | None = None) -> list[AdaptResult]:
    """:func:`adapt_on_task` for several independent streams at once (one env each, in lockstep).

    Stream ``i`` adapts ``inits[i]`` on ``tasks[i]`` exactly as :func:`adapt_on_task` would; the
    streams only share the sampler calls, so every worker is busy (e.g. Meta-RL, Pre-RL and Rand-RL
    on the same task, or one method on several tasks). There must be no more streams than the
    sampler has envs, or a stream could not continue its episode between segments.

    With ``adapt.eval_at``, ``eval_sampler`` runs the mean-action evaluation episodes (module
    docstring); ``on_eval`` gets each row (task, stream, updates, env_steps, success, ...).
    ``rules`` gives stream ``i`` its own update rule (optimizer, step sizes, trust region; e.g.
    Pre-RL fine-tuned with Adam beside the inner rule); the stream layout (steps, steps per update,
    evaluation points) is ``adapt``'s for all.

    Raises:
        ConfigError: a device mismatch, streams that do not fit the sampler, or ``adapt.eval_at``
            without an ``eval_sampler``.
    """
    if torch.device(device) != nets.device:
        raise ConfigError("device", str(device), f"must be the networks' device {nets.device}")
    if adapt.eval_at and eval_sampler is None:
        raise ConfigError("adapt.eval_at", adapt.eval_at, "needs an evaluation sampler (separate envs) to run on")
    if len(inits) != len(tasks) or not tasks:
        raise ConfigError("adapt streams", len(tasks), "need one (theta, phi) per task and at least one task")
    if len(tasks) > getattr(sampler, "num_envs", len(tasks)):
        raise ConfigError("adapt streams", len(tasks), f"must be at most the sampler's {sampler.num_envs} envs")
    if rules is not None and len(rules) != len(inits):
        raise ConfigError("adapt rules", len(rules), f"need one per stream ({len(inits)})")
    upds = [_Updater(nets, th, ph, inner, rule) for (th, ph), rule in zip(inits, rules or [adapt] * len(inits),
                                                                          strict=True)]
    guards = [UpdateGuard(max_rejections) for _ in tasks]
    n_seg = -(-adapt.steps // adapt.steps_per_update)
    seeds = derive_seeds(seed, n_seg + 1)
    gen = torch.Generator(device=nets.device)
    gen.manual_seed(seeds[-1])
    results = [AdaptResult(task=t.name) for t in tasks]
    ep_start = [0 for _ in tasks]
    evaluator = _Evaluator(nets, eval_sampler, tasks, adapt, seeds[-1], on_eval)
    evaluator.at([0 for _ in tasks], upds, results)
    for u in range(n_seg):
        steps = min(adapt.steps_per_update, adapt.steps - results[0].env_steps)
        act = make_act_fn(nets, [up.theta for up in upds], generator=gen)
        segs = sampler.collect(act, list(tasks), steps, envs_per_task=1, reset=(u == 0), seed=seeds[u])
        for i, (seg, res, upd) in enumerate(zip(segs, results, upds, strict=True)):
            for t, ep in zip(_episode_rows(seg), seg.episodes, strict=False):
                rec = dict(ep)
                rec.update(task=tasks[i].name, env_steps=res.env_steps + t + 1, updates=res.updates,
                           updates_at_start=ep_start[i], reward=ep.get("episode_reward"),
                           length=ep.get("episode_length"))
                ep_start[i] = res.updates
                res.episodes.append(rec)
                if on_episode is not None:
                    on_episode(i, rec)
            res.env_steps += seg.steps
            info = upd.update(seg, scale=guards[i].backoff)
            rejected = info is None
            no_step = not rejected and info.get("step_scale") == 0.0  # the trust region kept the old policy
            if rejected:
                res.rejected += 1
                guards[i].reject("the test-time update")
                info = {}
            elif no_step:
                res.rejected += 1
                res.no_step += 1
                guards[i].accept()
            else:
                guards[i].accept()
                res.updates += 1
            row = {"task": tasks[i].name, "env_steps": res.env_steps, "updates": res.updates,
                   "segment_reward": float(seg.rewards.sum()), "rejected": float(rejected or no_step),
                   "no_step": float(no_step), **info}
            res.updates_log.append(row)
            if on_update is not None:
                on_update(i, row)
        evaluator.at([r.updates for r in results], upds, results)
    evaluator.at([r.updates for r in results], upds, results, final=True)
    for res, upd in zip(results, upds, strict=True):
        res.theta = {k: v.detach().clone() for k, v in upd.theta.items()}
        res.phi = {k: v.detach().clone() for k, v in upd.phi.items()}
    return results


class _Evaluator:
    """Mean-action episodes of each stream's policy when its update count reaches an ``adapt.eval_at`` point."""

    def __init__(self, nets: Networks, sampler: Sampler | None, tasks: Sequence[DrivingTask], adapt: AdaptConfig,
                 seed: int, on_eval: Callable[[int, dict], None] | None) -> None:
        self.nets, self.sampler, self.tasks, self.on_eval = nets, sampler, list(tasks), on_eval
        self.points = sorted(set(int(k) for k in adapt.eval_at))
        self.episodes = adapt.eval_episodes
        # one evaluation call per (point, stream) at most, plus the final ones
        self.seeds = derive_seeds(seed, (len(self.points) + 1) * max(1, len(self.tasks)))
        self.done: list[set[int]] = [set() for _ in tasks]  # update counts evaluated per stream
        self.calls = 0

    def at(self, updates: Sequence[int], upds: Sequence[_Updater], results: Sequence[AdaptResult],
           final: bool = False) -> None:
        """Evaluate the streams whose update count is a due point (at the end: any stream short of the last point)."""
        if not self.points or self.sampler is None:
            return
        due = [i for i, k in enumerate(updates) if k not in self.done[i]
               and (k in self.points or (final and k < self.points[-1]))]
        if not due:
            return
        from adaptdrive.learn.evaluate import evaluate_policy

        rows = evaluate_policy(self.nets, [upds[i].theta for i in due], self.sampler, [self.tasks[i] for i in due],
                               seed=self.seeds[self.calls], episodes=self.episodes)
        self.calls += 1
        # rows come task-major, ``episodes`` per due stream, in the order of ``due``
        for n, row in enumerate(rows):
            i = due[n // self.episodes]
            row.update(stream=i, updates=int(updates[i]), env_steps=results[i].env_steps,
                       final=bool(final and updates[i] not in self.points))
            results[i].evaluations.append(row)
            if self.on_eval is not None:
                self.on_eval(i, row)
        for i in due:
            self.done[i].add(int(updates[i]))


def few_shot_returns(nets: Networks, theta: Params, phi: Params, sampler: Sampler, tasks: Sequence[DrivingTask],
                     inner: InnerConfig, steps: int, *, seed: int, envs_per_task: int = 1,
                     eval_segments: int = 1) -> list[float]:
    """MAML's test protocol: mean segment return per env after 0, 1, ..., ``steps`` inner steps.

    Each inner step (the inner-loop rule, eq. 5-8) uses one fresh segment of
    ``inner.segment_steps`` steps per task collected with the current adapted policy; the return
    after j steps is that of ``eval_segments`` further segments. All collections are seeded from
    ``seed``.

    Returns:
        ``steps + 1`` returns averaged over tasks.
    """
    seeds = derive_seeds(seed, (steps + 1) * (eval_segments + 1) + 1)
    gen = torch.Generator(device=nets.device)
    gen.manual_seed(seeds[-1])
    cur = [(leaf_copies(theta), leaf_copies(phi)) for _ in tasks]
    out: list[float] = []
    c = 0
    for j in range(steps + 1):
        rets = []
        for _ in range(eval_segments):
            act = make_act_fn(nets, [th for th, _ in cur], generator=gen)
            segs = sampler.collect(act, tasks, inner.segment_steps, envs_per_task=envs_per_task, seed=seeds[c])
            c += 1
            rets.append(np.mean([s.rewards.sum() / s.rewards.shape[1] for s in segs]))
        out.append(float(np.mean(rets)))
        if j == steps:
            break
        act = make_act_fn(nets, [th for th, _ in cur], generator=gen)
        segs = sampler.collect(act, tasks, inner.segment_steps, envs_per_task=envs_per_task, seed=seeds[c])
        c += 1
        nxt = []
        for (th, ph), s in zip(cur, segs, strict=False):
            res = inner_step(nets, th, ph, segment_tensors(s, nets), inner)
            nxt.append((leaf_copies(res.theta), leaf_copies(res.phi)))
        cur = nxt
    return out
