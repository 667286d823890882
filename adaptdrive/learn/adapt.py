"""Test-time adaptation: ONE procedure for the Meta-RL, Pre-RL and Rand-RL initialisations.

:func:`adapt_on_task` keeps adapting on one task, as the paper's Figure 1: a single continuing
stream of experience (one env; consecutive ``sampler.collect(..., reset=False)`` calls) and one
update of the stream's *rule* (:mod:`adaptdrive.learn.rules`: ``nn-controller``, the paper's
eq. 5-8 step, or ``ppo``, Pre-RL's own update) per batch of ``AdaptConfig.steps_per_update`` env
steps -- by default the paper's NN controller (the inner-loop rule itself,
:func:`adaptdrive.learn.inner.inner_step`) on 20 env steps per update, so 10,000 steps = 500
updates. Test time may run hundreds of updates on small batches where meta-training ran one step
on ``inner.segment_steps x envs_per_task`` transitions: scaling alpha and omega by the batch ratio
(linear scaling) keeps the per-transition step of the meta-trained rule; ``AdaptConfig.max_kl``
bounds each update's policy step in KL (:func:`~adaptdrive.learn.rules.trust_region_step`). Every
finished episode is recorded against the adaptation env steps and the number of updates done.

Mean-action evaluation episodes (:func:`~adaptdrive.learn.evaluate.evaluate_policy`) run in the
envs of a separate ``eval_sampler``, so the stream's own env and its continuing episode are not
touched: with ``AdaptConfig.eval_steps`` (e.g. ``[0, 1000, 2000, 5000, 10000]``) when a stream's
adaptation env steps reach each listed point (the unit that compares rules of different batch
sizes), or with ``AdaptConfig.eval_at`` (e.g. ``[0, 1, 10, 50, 100, 500]``) when its count of
accepted updates does. Each point runs ``AdaptConfig.eval_episodes`` episodes, each in its own env
with its own reset seed (a task that draws its scenario per episode gives distinct scenarios). With
``AdaptConfig.eval_scenarios: fixed`` (the default) every point of a stream drives the *same*
episodes: the scenarios are drawn once (:func:`~adaptdrive.tasks.distinct_draws`, distinct maps,
from ``eval_seed`` and the task's name, so they do not depend on the rule or on which streams share
the call) and each episode's reset seed follows from the same two and its repeat index alone
(``_Evaluator.run_seeds``: it seeds the perception noise of weather and light), so every point of a
stream, and every rule's stream on that task and seed, drives the same episodes; the gain between
two points is then paired episode by episode. ``fresh`` draws new reset seeds (and so new maps) at every point. A
stream that ends below the last point is evaluated once more at the end (rows marked ``final``).
With ``AdaptConfig.eval_stop: episode`` the evaluation envs run in rounds that stop when their
episodes have ended (:func:`~adaptdrive.learn.evaluate.evaluate_episodes`) instead of for the
tasks' whole horizon.

:func:`few_shot_returns` is the MAML test protocol (return after 0, 1, ..., k inner steps).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch

from adaptdrive.config import AdaptConfig, InnerConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn.common import UpdateGuard, derive_seeds, leaf_copies, side_seeds
from adaptdrive.learn.inner import inner_step, segment_tensors
from adaptdrive.learn.policy import Networks, Params, make_act_fn
from adaptdrive.learn.rules import UpdateRule, make_rule
from adaptdrive.learn.rules import trust_region_step as trust_region_step  # its home before learn/rules.py
from adaptdrive.sampling.base import CollectSeed, Sampler, Segment, join_in_time, reset_seed
from adaptdrive.tasks import DrivingTask, distinct_draws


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
                  rules: Sequence[AdaptConfig] | None = None,
                  opt_states: Sequence[tuple[dict, dict] | None] | None = None,
                  eval_seed: int | None = None) -> list[AdaptResult]:
    """:func:`adapt_on_task` for several independent streams at once (one env each, in lockstep).

    Stream ``i`` adapts ``inits[i]`` on ``tasks[i]`` exactly as :func:`adapt_on_task` would with
    the same collection length (below); the streams only share the sampler calls, so every worker is busy (e.g. Meta-RL, Pre-RL and Rand-RL
    on the same task, or one method on several tasks). There must be no more streams than the
    sampler has envs, or a stream could not continue its episode between segments.

    ``rules`` gives stream ``i`` its own update rule (``AdaptConfig`` rule keys: rule, batch size
    ``steps_per_update``, step sizes, trust region, ...; default ``adapt`` for all); ``adapt``
    gives the stream layout (``steps``, evaluation points). The streams collect segments of the
    greatest common divisor of their batch sizes (and of the ``eval_steps`` points) and each updates when it has a whole batch (the
    segments joined in time, :func:`~adaptdrive.sampling.base.join_in_time`) and once more with what is left at the end. ``opt_states[i]`` is the
    checkpoint's Adam state for a rule with ``optimizer_state: checkpoint``.

    With ``adapt.eval_at`` (updates) or ``adapt.eval_steps`` (env steps), ``eval_sampler`` runs the
    mean-action evaluation episodes (module docstring); ``on_eval`` gets each row (task, stream,
    updates, env_steps, with ``eval_steps`` also ``at_steps``, success, ...). ``eval_seed`` (default
    ``seed``) picks the fixed evaluation scenarios (``adapt.eval_scenarios: fixed``): give it per
    adaptation seed, not per call, so that every rule and chunk layout is measured on the same maps.

    Raises:
        ConfigError: a device mismatch, streams that do not fit the sampler, evaluation points
            without an ``eval_sampler``, or a rule that cannot be built (:func:`~adaptdrive.learn.rules.make_rule`).
    """
    if torch.device(device) != nets.device:
        raise ConfigError("device", str(device), f"must be the networks' device {nets.device}")
    if (adapt.eval_at or adapt.eval_steps) and eval_sampler is None:
        key = "adapt.eval_at" if adapt.eval_at else "adapt.eval_steps"
        raise ConfigError(key, adapt.eval_at or adapt.eval_steps, "needs an evaluation sampler (separate envs) to run on")
    if len(inits) != len(tasks) or not tasks:
        raise ConfigError("adapt streams", len(tasks), "need one (theta, phi) per task and at least one task")
    if len(tasks) > getattr(sampler, "num_envs", len(tasks)):
        raise ConfigError("adapt streams", len(tasks), f"must be at most the sampler's {sampler.num_envs} envs")
    for name, per in (("adapt rules", rules), ("optimizer states", opt_states)):
        if per is not None and len(per) != len(inits):
            raise ConfigError(name, len(per), f"need one per stream ({len(inits)})")
    cfgs = list(rules) if rules is not None else [adapt] * len(inits)
    # a collection never jumps over an env-step evaluation point: each is evaluated where it is
    chunk = math.gcd(*[c.steps_per_update for c in cfgs], *[p for p in adapt.eval_steps if p > 0])
    n_seg = -(-adapt.steps // chunk)
    seeds = derive_seeds(seed, n_seg)
    # action sampling, evaluation draws, the PPO rules' minibatch splits: independent of the budget, so a
    # stream run to 20k repeats its own run to 10k over the first 10k
    side = side_seeds(seed, len(tasks) + 2)
    rule_seeds = side[2:]
    upds = [make_rule(nets, th, ph, inner, cfg, seed=rs, opt_state=os)
            for (th, ph), cfg, rs, os in zip(inits, cfgs, rule_seeds, opt_states or [None] * len(inits), strict=True)]
    guards = [UpdateGuard(max_rejections) for _ in tasks]
    gen = torch.Generator(device=nets.device)
    gen.manual_seed(side[0])
    results = [AdaptResult(task=t.name) for t in tasks]
    pending: list[list[Segment]] = [[] for _ in tasks]
    ep_start = [0 for _ in tasks]
    evaluator = _Evaluator(nets, eval_sampler, tasks, adapt, side[1], on_eval,
                           scenario_seed=seed if eval_seed is None else eval_seed)
    evaluator.at(results, upds)
    for u in range(n_seg):
        steps = min(chunk, adapt.steps - results[0].env_steps)
        act = make_act_fn(nets, [up.theta for up in upds], generator=gen)
        segs = sampler.collect(act, list(tasks), steps, envs_per_task=1, reset=(u == 0), seed=seeds[u])
        for i, (seg, res) in enumerate(zip(segs, results, strict=True)):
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
            pending[i].append(seg)
            if sum(p.steps for p in pending[i]) >= cfgs[i].steps_per_update or u == n_seg - 1:
                row = _update(nets, upds[i], guards[i], res, join_in_time(pending[i]))
                pending[i] = []
                if on_update is not None:
                    on_update(i, row)
        evaluator.at(results, upds)
    evaluator.at(results, upds, final=True)
    for res, upd in zip(results, upds, strict=True):
        res.theta = {k: v.detach().clone() for k, v in upd.theta.items()}
        res.phi = {k: v.detach().clone() for k, v in upd.phi.items()}
    return results


def _update(nets: Networks, upd: UpdateRule, guard: UpdateGuard, res: AdaptResult, batch: Segment) -> dict[str, Any]:
    """One update of a stream's rule on its batch, with the bookkeeping of rejected and no-step updates."""
    info = upd.update(segment_tensors(batch, nets), scale=guard.backoff)
    rejected = info is None
    no_step = not rejected and info.get("step_scale") == 0.0  # the trust region kept the old policy
    if rejected:
        res.rejected += 1
        guard.reject("the test-time update")
        info = {}
    elif no_step:
        res.rejected += 1
        res.no_step += 1
        guard.accept()
    else:
        guard.accept()
        res.updates += 1
    row = {"task": res.task, "env_steps": res.env_steps, "updates": res.updates,
           "segment_reward": float(batch.rewards.sum()), "rejected": float(rejected or no_step),
           "no_step": float(no_step), **info}
    res.updates_log.append(row)
    return row


def scenario_key(seed: int, task_name: str) -> int:
    """The seed of a task's fixed evaluation scenarios under an adaptation seed (stable across processes)."""
    return (int(seed) * 1_000_003 + zlib.crc32(task_name.encode())) % (2**31 - 1)


class _Evaluator:
    """Mean-action episodes of each stream's policy at the ``adapt.eval_at`` updates or ``adapt.eval_steps`` env steps."""

    def __init__(self, nets: Networks, sampler: Sampler | None, tasks: Sequence[DrivingTask], adapt: AdaptConfig,
                 seed: int, on_eval: Callable[[int, dict], None] | None, *, scenario_seed: int = 0) -> None:
        self.nets, self.sampler, self.tasks, self.on_eval = nets, sampler, list(tasks), on_eval
        self.by_steps = bool(adapt.eval_steps)
        self.points = sorted(set(int(k) for k in (adapt.eval_steps or adapt.eval_at)))
        self.episodes = adapt.eval_episodes
        self.until_episode_end = adapt.eval_stop == "episode"
        self.fixed = adapt.eval_scenarios == "fixed"
        # one evaluation call per (point, stream) at most, plus the final ones
        self.seeds = derive_seeds(seed, (len(self.points) + 1) * max(1, len(self.tasks)))
        #: per stream, the scenarios its evaluation episodes drive (fixed: drawn once, for every point)
        self.scenarios = [distinct_draws([t], self.episodes, scenario_key(scenario_seed, t.name)) if self.fixed
                          else [t] * self.episodes for t in self.tasks]
        #: per stream (fixed), the reset seed of each of its evaluation episodes, from the task and scenario seed alone
        self.run_seeds = [[reset_seed(scenario_key(scenario_seed, t.name), r, 0, 11) for r in range(self.episodes)]
                          for t in self.tasks]
        self.evaluated: list[set[int]] = [set() for _ in tasks]  # counts (updates or env steps) evaluated
        self.passed: list[set[int]] = [set() for _ in tasks]  # env-step points evaluated
        self.calls = 0

    def _due(self, i: int, count: int, final: bool) -> tuple[int, bool] | None:
        """(point, final) when stream ``i`` is due for an evaluation at ``count`` updates / env steps."""
        if count in self.evaluated[i]:
            return None
        if self.by_steps:
            reached = [p for p in self.points if p <= count and p not in self.passed[i]]
            if reached:  # a segment longer than the spacing may pass several: the latest one is evaluated
                self.passed[i].update(reached)
                return max(reached), False
        elif count in self.points:
            return count, False
        if final and count < self.points[-1]:
            return count, True
        return None

    def at(self, results: Sequence[AdaptResult], upds: Sequence[UpdateRule], final: bool = False) -> None:
        """Evaluate the streams that are due (at the end: any stream short of the last point)."""
        if not self.points or self.sampler is None:
            return
        counts = [r.env_steps if self.by_steps else r.updates for r in results]
        labels = {i: lab for i, c in enumerate(counts) if (lab := self._due(i, c, final)) is not None}
        if not labels:
            return
        from adaptdrive.learn.evaluate import evaluate_episodes, evaluate_policy

        due = list(labels)
        # fixed: each episode's reset seed is its stream's own (run_seeds), so a stream drives the same
        # episodes whichever streams are due with it -- every rule's stream on a task, not only every
        # point of one stream, starts from the same episodes (the perception noise of weather and light
        # follows from the reset seed). fresh: one seed per call.
        seed: CollectSeed = ([s for i in due for s in self.run_seeds[i]] if self.fixed
                             else self.seeds[self.calls])
        if self.until_episode_end:  # adapt.eval_stop: episode -- each round of envs stops when its episodes end
            runs = [i for i in due for _ in range(self.episodes)]
            rows = evaluate_episodes(
                lambda ix: make_act_fn(self.nets, [upds[runs[j]].theta for j in ix], deterministic=True),
                self.sampler, [self.scenarios[i][r] for i in due for r in range(self.episodes)], seed=seed)
            for n, row in enumerate(rows):
                row["repeat"] = n % self.episodes
                del row["episode"]
        else:  # one env per stream drives its episodes in turn: a fixed seed repeats the same maps
            rows = evaluate_policy(self.nets, [upds[i].theta for i in due], self.sampler,
                                   [self.tasks[i] for i in due], seed=seed, episodes=self.episodes)
        self.calls += 1
        # rows come task-major, ``episodes`` per due stream, in the order of ``due``
        for n, row in enumerate(rows):
            i = due[n // self.episodes]
            point, is_final = labels[i]
            row.update(stream=i, updates=int(results[i].updates), env_steps=results[i].env_steps, final=is_final)
            if self.by_steps:
                row["at_steps"] = point
            results[i].evaluations.append(row)
            if self.on_eval is not None:
                self.on_eval(i, row)
        for i in due:
            self.evaluated[i].add(counts[i])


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
    seeds = derive_seeds(seed, (steps + 1) * (eval_segments + 1))
    gen = torch.Generator(device=nets.device)
    gen.manual_seed(side_seeds(seed, 1)[0])  # independent of ``steps``: a longer test repeats a shorter one's start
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
