"""Baselines: Pre-RL (conventional multi-task actor-critic) and Rand-RL (a fresh random init).

Pre-RL uses the same networks and the same n-step TD actor-critic update as the inner loop
(eq. 5-8: critic loss mean delta^2 / 2, policy objective mean log pi(a|s) delta with delta
detached and standardised, the same entropy bonus and gradient clip), but steps theta and phi with
Adam at ``PretrainConfig.lr`` / ``PretrainConfig.critic_lr`` instead of the inner SGD rule, and
keeps the parameters it learns: conventional training across the seen tasks. Each iteration draws
``PretrainConfig.tasks_per_iteration`` seen tasks and collects one segment on each with
``reset=False`` (an env whose task did not change keeps its episode going; tasks change between
segments, hence between episodes), then does one update on all of them.
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
import torch

from adaptdrive.config import InnerConfig, PretrainConfig
from adaptdrive.errors import ConfigError
from adaptdrive.learn.inner import (
    IterationStats,
    advantages,
    clip_by_norm,
    policy_objective,
    segment_tensors,
    td_errors,
)
from adaptdrive.learn.meta import LearnerState, OuterState, _segment_summary, derive_seeds
from adaptdrive.learn.policy import Networks, Params, make_act_fn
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
    """

    def __init__(self, nets: Networks, inner: InnerConfig, pretrain: PretrainConfig, *,
                 device: str | torch.device = "cpu", seed: int = 0, envs_per_task: int = 1,
                 max_rejections: int = 5) -> None:
        if torch.device(device) != nets.device:
            raise ConfigError("device", str(device), f"must be the networks' device {nets.device}")
        self.nets, self.inner, self.pretrain = nets, inner, pretrain
        self.envs_per_task = int(envs_per_task)
        self.theta, self.phi = nets.init_params(seed)
        self.opt_theta = torch.optim.Adam(list(self.theta.values()), lr=pretrain.lr)
        self.opt_phi = torch.optim.Adam(list(self.phi.values()), lr=pretrain.critic_lr)
        self.generator = torch.Generator(device=nets.device)
        self.generator.manual_seed(seed)
        self.outer = OuterState(max_rejections)
        self.iterations = 0

    def state_dict(self) -> dict[str, Any]:
        """theta, phi, both Adam states, the generator, backoff and the iteration count."""
        return self._base_state()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`."""
        self._load_base(state)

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
        chosen = [tasks[int(i)] for i in rng.choice(len(tasks), size=n, replace=False)]
        stats = PretrainStats()
        t0 = time.perf_counter()
        act = make_act_fn(self.nets, [self.theta] * n, self.nets.device, generator=self.generator)
        segs = sampler.collect(act, chosen, self.inner.segment_steps, envs_per_task=self.envs_per_task,
                               reset=False, seed=seed_collect)
        stats.time_sample = time.perf_counter() - t0
        for s in segs:
            stats.env_steps += s.steps
            for e in s.episodes:
                rec = dict(e)
                rec.setdefault("task", s.task.name)
                stats.episodes.append(rec)
        t0 = time.perf_counter()
        self.opt_theta.zero_grad(set_to_none=True)
        self.opt_phi.zero_grad(set_to_none=True)
        pl_sum, cl_sum = 0.0, 0.0
        for s in segs:
            b = segment_tensors(s, self.nets)
            _, deltas = td_errors(self.nets, self.phi, b, self.inner, self.theta)
            cl = 0.5 * (deltas * deltas).mean()
            obj, _ = policy_objective(self.nets, self.theta, b, advantages(deltas, self.inner),
                                      self.inner.entropy_coef)
            ((cl - obj) / n).backward()
            pl_sum += float(-obj.detach())
            cl_sum += float(cl.detach())
        v = self._step(pl_sum / n, cl_sum / n)
        stats.time_inner = time.perf_counter() - t0
        ret, succ = _segment_summary(segs)
        v["train/segment_return"] = ret
        if succ is not None:
            v["train/success_rate"] = succ
        stats.values = v
        self.iterations += 1
        return stats

    def _step(self, policy_loss: float, critic_loss: float) -> dict[str, float]:
        pol, val = list(self.theta.values()), list(self.phi.values())
        grads_p = [p.grad if p.grad is not None else torch.zeros_like(p) for p in pol]
        grads_v = [p.grad if p.grad is not None else torch.zeros_like(p) for p in val]
        _, gn = clip_by_norm(grads_p, 0.0)
        _, cgn = clip_by_norm(grads_v, 0.0)
        out = {"train/policy_loss": policy_loss, "critic/loss": critic_loss, "train/grad_norm": float(gn),
               "critic/grad_norm": float(cgn)}
        if not all(np.isfinite(x) for x in (policy_loss, critic_loss, float(gn), float(cgn))):
            self.opt_theta.zero_grad(set_to_none=True)
            self.opt_phi.zero_grad(set_to_none=True)
            out["train/rejected"] = 1.0
            out["meta/rejected"] = 1.0
            self.outer.reject("the Pre-RL loss or gradient")
            out["train/lr_backoff"] = self.outer.backoff
            return out
        self._apply_step(pol, val, self.inner.max_grad_norm, self.pretrain.lr, self.pretrain.critic_lr)
        out["train/rejected"] = 0.0
        out["meta/rejected"] = 0.0
        out["train/lr_backoff"] = self.outer.backoff
        return out
