"""Baselines: Pre-RL (conventional multi-task actor-critic) and Rand-RL (a fresh random init).

With ``PretrainConfig.epochs`` / ``minibatches`` above 1 (and ``clip_ratio``) each iteration's
batch is reused PPO-style: advantages and value targets are computed once, then every minibatch
takes one Adam step on the critic loss (eq. 5-6 against the fixed targets) and the clipped-ratio
policy objective (eq. 7-8 at its first step; :func:`~adaptdrive.learn.inner.policy_objective`).
With 1 and 1 (the default) it is the plain n-step TD actor-critic step below. Both updates are
written once, in :mod:`adaptdrive.learn.rules` (:func:`~adaptdrive.learn.rules.actor_critic_backward`,
:func:`~adaptdrive.learn.rules.ppo_epochs`), where test-time adaptation's ``nn-controller`` (Adam)
and ``ppo`` rules run them too; Pre-RL adds its task draw, its step-size schedule and its guard.

``PretrainConfig.lr_schedule: linear`` decays both Adam step sizes linearly to 0 over the
env-step budget (the trainer reports the fraction done with :meth:`PretrainLearner.set_progress`
before each iteration): measured in ``benchmarks/learning.py``, a constant step size left the
policy oscillating between checkpoints (success 0.62 at 768k steps, 0.31-0.38 around it).


Pre-RL uses the same networks and the same n-step TD actor-critic update as the inner loop
(eq. 5-8: critic loss mean delta^2 / 2, policy objective mean log pi(a|s) delta with delta
detached and standardised, the same entropy bonus and gradient clip), but steps theta and phi with
Adam at ``PretrainConfig.lr`` / ``PretrainConfig.critic_lr`` instead of the inner SGD rule, and
keeps the parameters it learns: conventional training across the seen tasks. Each iteration draws
``PretrainConfig.tasks_per_iteration`` seen tasks and collects one segment on each with
``reset=False`` (an env whose task did not change keeps its episode going; tasks change between
segments, hence between episodes), then does one update on all of them. With
``PretrainConfig.replay_fraction`` > 0 a share of those segments replays seen scenarios it failed
(prioritized level replay, :mod:`adaptdrive.learn.replay`).
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
import torch

from adaptdrive.config import InnerConfig, PretrainConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn.common import (
    IterationStats,
    LearnerState,
    UpdateGuard,
    derive_seeds,
    global_norm,
    lr_scale,
    segment_summary,
)
from adaptdrive.learn.inner import SegmentTensors, segment_tensors
from adaptdrive.learn.policy import Networks, Params, make_act_fn
from adaptdrive.learn.replay import ScenarioReplay, on_map
from adaptdrive.learn.rules import FlatBatch, actor_critic_backward, flatten_for_epochs, ppo_epochs
from adaptdrive.sampling.base import Sampler
from adaptdrive.tasks import DrivingTask

#: Stats of one Pre-RL iteration (the same fields as :class:`~adaptdrive.learn.meta.MetaStats`).
PretrainStats = IterationStats


def random_init(nets: Networks, seed: int) -> tuple[Params, Params]:
    """Rand-RL: a fresh random initialisation (theta, phi) from ``seed``."""
    return nets.init_params(seed)


class PretrainLearner(LearnerState):
    """Pre-RL: the inner loop's actor-critic trained conventionally across the seen tasks.

    Args:
        nets: the networks.
        inner: TD settings (gamma, n, H = segment_steps, normalisation, entropy, gradient clip).
        pretrain: Adam step sizes and tasks per iteration.
        device: torch device (the networks' device).
        seed: initialisation seed.
        envs_per_task: parallel envs per task in each collection.
        max_rejections: consecutive non-finite updates tolerated before ``NonFiniteError``.
        seen: every seen task, which a scenario replay may draw (None: each iteration's own tasks).
    """

    def __init__(self, nets: Networks, inner: InnerConfig, pretrain: PretrainConfig, *,
                 device: str | torch.device = "cpu", seed: int = 0, envs_per_task: int = 1,
                 max_rejections: int = 5, seen: Sequence[DrivingTask] | None = None) -> None:
        if torch.device(device) != nets.device:
            raise ConfigError("device", str(device), f"must be the networks' device {nets.device}")
        self.nets, self.inner, self.pretrain = nets, inner, pretrain
        self.envs_per_task = int(envs_per_task)
        self.theta, self.phi = nets.init_params(seed)
        self.opt_theta = torch.optim.Adam(list(self.theta.values()), lr=pretrain.lr)
        self.opt_phi = torch.optim.Adam(list(self.phi.values()), lr=pretrain.critic_lr)
        self.generator = torch.Generator(device=nets.device)
        self.generator.manual_seed(seed)
        self.outer = UpdateGuard(max_rejections)
        self.iterations = 0
        self.seen = list(seen) if seen is not None else None
        self.replay = (ScenarioReplay(pretrain.replay_temperature, pretrain.replay_staleness, pretrain.replay_capacity)
                       if pretrain.replay_fraction > 0 else None)

    def lr_scale(self) -> float:
        """The step-size multiplier of the schedule now: 1 (constant) or 1 - progress (linear)."""
        return lr_scale(self.pretrain.lr_schedule, self.progress)

    def state_dict(self) -> dict[str, Any]:
        """theta, phi, both Adam states, the generator, backoff, the iteration count (and the replay scores)."""
        state = self._base_state()
        if self.replay is not None:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`."""
        self._load_base(state)
        if self.replay is not None and "replay" in state:
            self.replay.load_state_dict(state["replay"])

    def iteration(self, sampler: Sampler, tasks: Sequence[DrivingTask], seed: int) -> PretrainStats:
        """Draw tasks (from ``seed``), collect one segment per task with pi_theta, one actor-critic update.

        Raises:
            ConfigError: empty task list.
            NonFiniteError: too many consecutive non-finite updates.
        """
        if not tasks:
            raise ConfigError("tasks", [], "Pre-RL needs at least one seen task")
        seed_collect, seed_draw, seed_gen = derive_seeds(seed, 3)
        self.generator.manual_seed(seed_gen)
        rng = np.random.default_rng(seed_draw)
        n = min(self.pretrain.tasks_per_iteration, len(tasks))
        replayed = self._replayed(rng, n, tasks)
        chosen = [tasks[int(i)] for i in rng.choice(len(tasks), size=n - len(replayed), replace=False)] + replayed
        stats = PretrainStats()
        t0 = time.perf_counter()
        act = make_act_fn(self.nets, [self.theta] * n, generator=self.generator)
        steps = self.pretrain.segment_steps or self.inner.segment_steps
        segs = sampler.collect(act, chosen, steps, envs_per_task=self.envs_per_task, reset=False, seed=seed_collect)
        stats.time_sample = time.perf_counter() - t0
        for s in segs:
            stats.add_segment(s)
            for e in s.episodes:
                rec = dict(e)
                rec.setdefault("task", s.task.name)
                stats.episodes.append(rec)
        t0 = time.perf_counter()
        batches = [segment_tensors(s, self.nets) for s in segs]
        if self.pretrain.epochs == 1 and self.pretrain.minibatches == 1:
            v = self._one_step(batches)
        else:
            v = self._epochs(flatten_for_epochs(self.nets, self.theta, self.phi, batches, self.inner))
        stats.time_inner = time.perf_counter() - t0
        ret, succ = segment_summary(segs)
        v["train/segment_return"] = ret
        if succ is not None:
            v["train/success_rate"] = succ
        if self.replay is not None:
            self.replay.update(stats.episodes, self.iterations)
            v["replay/segments"] = float(len(replayed))
            v["replay/scenarios"] = float(len(self.replay.scores))
        stats.values = v
        self.iterations += 1
        return stats

    def _replayed(self, rng: np.random.Generator, n: int, tasks: Sequence[DrivingTask]) -> list[DrivingTask]:
        """The iteration's replayed scenarios (none without replay, or before enough are scored)."""
        if self.replay is None:
            return []
        pool = self.seen if self.seen is not None else tasks
        if any(t.map.pool is None for t in pool):
            raise ConfigError("pretrain.replay_fraction", self.pretrain.replay_fraction,
                              "replays seen scenarios of map pools: every seen task needs map.pool (0: off)")
        by_name = {t.name: t for t in pool}
        keys = self.replay.draw(rng, int(round(self.pretrain.replay_fraction * n)), self.iterations)
        return [on_map(by_name[name], seed) for name, seed in keys if name in by_name]

    def _one_step(self, batches: Sequence[SegmentTensors]) -> dict[str, float]:
        """The n-step TD actor-critic step (eq. 5-8) on all segments, averaged over tasks, with Adam.

        The NN controller's loss (:func:`~adaptdrive.learn.rules.actor_critic_backward`), one Adam step.
        """
        self._zero_grad()
        return self._step(*actor_critic_backward(self.nets, self.theta, self.phi, batches, self.inner))

    def _epochs(self, flat: FlatBatch) -> dict[str, float]:
        """PPO-style reuse of one batch: epochs x minibatches Adam steps (:func:`~adaptdrive.learn.rules.ppo_epochs`)."""
        cfg = self.pretrain
        return ppo_epochs(self.nets, self.theta, self.phi, flat, self.inner, epochs=cfg.epochs,
                          minibatches=cfg.minibatches, clip=cfg.clip_ratio, generator=self.generator,
                          zero_grad=self._zero_grad, step=self._step)

    def _zero_grad(self) -> None:
        self.opt_theta.zero_grad(set_to_none=True)
        self.opt_phi.zero_grad(set_to_none=True)

    def _step(self, policy_loss: float, critic_loss: float) -> dict[str, float]:
        pol, val = list(self.theta.values()), list(self.phi.values())
        gn, cgn = global_norm([p.grad for p in pol]), global_norm([p.grad for p in val])
        out = {"train/policy_loss": policy_loss, "critic/loss": critic_loss, "train/grad_norm": gn,
               "critic/grad_norm": cgn}
        if not all(np.isfinite(x) for x in (policy_loss, critic_loss, gn, cgn)):
            self._zero_grad()
            out["train/rejected"] = 1.0
            self.outer.reject("the Pre-RL loss or gradient")
            out["train/lr_backoff"] = self.outer.backoff
            return out
        scale = self.lr_scale()
        self._apply_step(pol, val, self.inner.max_grad_norm, self.pretrain.lr * scale, self.pretrain.critic_lr * scale)
        out["train/rejected"] = 0.0
        out["train/lr_backoff"] = self.outer.backoff
        out["train/lr_scale"] = scale
        return out
