"""What every learner shares: parameter state, the accepted-update step, the non-finite guard, seeds.

Meta-RL (:mod:`adaptdrive.learn.meta`), Pre-RL (:mod:`adaptdrive.learn.baselines`) and test-time
adaptation (:mod:`adaptdrive.learn.adapt`) all import from here; none imports another's module
for its machinery. Vocabulary: an *update* is one optimiser step of theta and phi; a *rejected*
update is one whose loss or gradient was not finite (the parameters stay as they were and the
step sizes are halved, :class:`UpdateGuard`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from adaptdrive.errors import ConfigError, NonFiniteError
from adaptdrive.learn.policy import Params
from adaptdrive.sampling.base import Segment


def derive_seeds(seed: int, count: int) -> list[int]:
    """``count`` distinct 31-bit seeds derived from one iteration seed."""
    return [int(s) % (2**31 - 1) for s in np.random.SeedSequence(int(seed)).generate_state(count)]


def side_seeds(seed: int, count: int) -> list[int]:
    """``count`` seeds of a second stream keyed by ``seed``, apart from :func:`derive_seeds`'s.

    For what a run draws beside its per-collection seeds (action sampling, minibatch splits): taken
    from ``derive_seeds(seed, n)[-1]`` they would change with ``n``, the budget, so a stream run to 20k
    would not repeat its own first 10k run to 10k.
    """
    return [int(s) % (2**31 - 1) for s in np.random.SeedSequence([int(seed), 1]).generate_state(count)]


def segment_summary(segs: Sequence[Segment]) -> tuple[float, float | None]:
    """Mean segment return per env, and the success rate of the episodes that ended (None: none ended)."""
    ret = float(np.mean([s.rewards.sum() / s.rewards.shape[1] for s in segs]))
    eps = [e for s in segs for e in s.episodes]
    return ret, (float(np.mean([bool(e.get("success")) for e in eps])) if eps else None)


def lr_scale(schedule: str, progress: float) -> float:
    """The step-size multiplier of a schedule at ``progress`` (fraction of the env-step budget done).

    ``constant``: 1; ``linear``: 1 - progress (0 at the budget). Pre-RL (``pretrain.lr_schedule``)
    and Meta-RL (``meta.lr_schedule``: beta and the outer critic step size) both use it.

    Raises:
        ConfigError: an unknown schedule.
    """
    if schedule == "constant":
        return 1.0
    if schedule == "linear":
        return 1.0 - min(1.0, max(0.0, float(progress)))
    raise ConfigError("lr_schedule", schedule, "must be 'constant' or 'linear'")


def global_norm(tensors: Sequence[Tensor | None]) -> float:
    """L2 norm of a list of tensors taken together (``None`` entries skipped; 0 for none)."""
    ts = [t.detach() for t in tensors if t is not None]
    if not ts:
        return 0.0
    return float(torch.sqrt(sum((t * t).sum() for t in ts)))


def params_finite(params: Params) -> bool:
    """Whether every tensor of a parameter dict is finite."""
    return all(bool(torch.isfinite(v).all()) for v in params.values())


def leaf_copies(params: Params) -> Params:
    """Detached copies of a parameter dict as new autograd leaves (the start of an adaptation)."""
    return {k: v.detach().clone().requires_grad_(True) for k, v in params.items()}


def set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    """Set the learning rate of every parameter group."""
    for g in opt.param_groups:
        g["lr"] = lr


def load_params(dst: Params, src: dict[str, Tensor]) -> None:
    """Copy ``src`` into the existing tensors of ``dst`` in place (optimizers keep their references)."""
    with torch.no_grad():
        for k, v in dst.items():
            v.copy_(src[k].to(v.device, v.dtype))


class UpdateGuard:
    """Backoff bookkeeping for non-finite updates, shared by every learner and adaptation stream."""

    def __init__(self, max_rejections: int) -> None:
        self.backoff = 1.0
        self.consecutive = 0
        self.rejected = 0
        self.max_rejections = max_rejections

    def reject(self, what: str) -> None:
        """Record a rejected update and halve the step size; raise after too many in a row.

        Raises:
            NonFiniteError: ``max_rejections`` consecutive rejections.
        """
        self.backoff *= 0.5
        self.consecutive += 1
        self.rejected += 1
        if self.consecutive >= self.max_rejections:
            raise NonFiniteError(f"{what} was NaN/inf in {self.consecutive} consecutive iterations "
                                 f"(step sizes already scaled by {self.backoff:g}); lower the step sizes "
                                 "(meta.beta, inner.alpha, inner.omega, pretrain.lr) or check the rewards")

    def accept(self) -> None:
        self.consecutive = 0

    def state_dict(self) -> dict[str, Any]:
        return {"backoff": self.backoff, "consecutive": self.consecutive, "rejected": self.rejected}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.backoff = float(state["backoff"])
        self.consecutive = int(state["consecutive"])
        self.rejected = int(state["rejected"])


#: The name this class had before it moved here (kept for checkpoints' readers and old imports).
OuterState = UpdateGuard


class LearnerState:
    """What Meta-RL and Pre-RL learners share.

    theta, phi, their Adam optimisers, the action-noise generator, the non-finite guard and the
    iteration count, with ``params``, the common part of ``state_dict`` and the accepted-update step.
    """

    theta: Params
    phi: Params
    opt_theta: torch.optim.Optimizer
    opt_phi: torch.optim.Optimizer
    generator: torch.Generator
    outer: UpdateGuard
    iterations: int
    progress: float = 0.0  # fraction of the env-step budget done, as the trainer last reported it

    def set_progress(self, fraction: float) -> None:
        """The fraction of the env-step budget done (0..1), reported by the trainer before each iteration.

        Pre-RL scales its step sizes by it under ``pretrain.lr_schedule: linear``, Meta-RL under
        ``meta.lr_schedule: linear`` (:func:`lr_scale`). It is part of the checkpoint.
        """
        self.progress = min(1.0, max(0.0, float(fraction)))

    def params(self) -> tuple[Params, Params]:
        """Detached copies of the current parameters (theta, phi)."""
        return ({k: v.detach().clone() for k, v in self.theta.items()},
                {k: v.detach().clone() for k, v in self.phi.items()})

    def _base_state(self) -> dict[str, Any]:
        return {"theta": {k: v.detach().clone() for k, v in self.theta.items()},
                "phi": {k: v.detach().clone() for k, v in self.phi.items()},
                "opt_theta": copy.deepcopy(self.opt_theta.state_dict()),
                "opt_phi": copy.deepcopy(self.opt_phi.state_dict()),
                "generator": self.generator.get_state(), "outer": self.outer.state_dict(),
                "iterations": self.iterations, "progress": self.progress}

    def _apply_step(self, pol: Sequence[Tensor], val: Sequence[Tensor], max_norm: float, lr: float,
                    critic_lr: float) -> None:
        """Accept the update: clip both gradients, scale the step sizes by the backoff, step Adam."""
        self.outer.accept()
        if max_norm > 0:
            torch.nn.utils.clip_grad_norm_(pol, max_norm)
            torch.nn.utils.clip_grad_norm_(val, max_norm)
        set_lr(self.opt_theta, lr * self.outer.backoff)
        set_lr(self.opt_phi, critic_lr * self.outer.backoff)
        self.opt_theta.step()
        self.opt_phi.step()

    def _load_base(self, state: dict[str, Any]) -> None:
        load_params(self.theta, state["theta"])
        load_params(self.phi, state["phi"])
        self.opt_theta.load_state_dict(copy.deepcopy(state["opt_theta"]))
        self.opt_phi.load_state_dict(copy.deepcopy(state["opt_phi"]))
        self.generator.set_state(state["generator"])
        self.outer.load_state_dict(state["outer"])
        self.iterations = int(state["iterations"])
        self.progress = float(state.get("progress", 0.0))  # checkpoints before the schedules were saved: 0


@dataclass
class IterationStats:
    """What one learner iteration (meta or Pre-RL) did; the trainer logs :meth:`as_dict`.

    Vocabulary: an *iteration* is one update of the initialisation; ``env_steps`` counts every
    env step it collected (inner and validation segments).
    """

    env_steps: int = 0
    episodes: list[dict[str, Any]] = field(default_factory=list)
    time_sample: float = 0.0
    time_inner: float = 0.0
    time_outer: float = 0.0
    values: dict[str, float] = field(default_factory=dict)
    reward_sum: float = 0.0  # sum of every reward collected (all envs, all segments)
    open_steps: int = 0  # steps after each env's last episode end in its segment (see add_segment)

    def add_segment(self, seg: Segment) -> None:
        """Count a collected segment's env steps, rewards and open steps.

        Open steps (``rollout/open_fraction``): per env, the steps after its last episode end in
        the segment, i.e. of an episode still running when the segment stopped. Where the next
        collection switches that env to another task the episode is cut there, never finished.
        """
        self.env_steps += seg.steps
        self.reward_sum += float(seg.rewards.sum())
        dones = seg.dones
        if dones.size:
            ended = dones.any(axis=0)
            last = dones.shape[0] - 1 - np.argmax(dones[::-1], axis=0)  # index of each env's last end
            self.open_steps += int(np.where(ended, dones.shape[0] - 1 - last, dones.shape[0]).sum())

    def as_dict(self) -> dict[str, float]:
        """Namespaced scalars: ``meta/...``, ``critic/...``, ``rollout/...``, ``time/...``."""
        out = dict(self.values)
        out["rollout/env_steps"] = float(self.env_steps)
        out["rollout/episodes"] = float(len(self.episodes))
        if self.env_steps:
            out["rollout/reward_per_step"] = self.reward_sum / self.env_steps
            out["rollout/open_fraction"] = self.open_steps / self.env_steps
        if self.episodes:
            out["rollout/episode_reward"] = float(np.mean([float(e.get("episode_reward") or 0.0)
                                                           for e in self.episodes]))
            out["rollout/success_rate"] = float(np.mean([bool(e.get("success")) for e in self.episodes]))
        out["time/sample_s"] = self.time_sample
        out["time/inner_s"] = self.time_inner
        out["time/outer_s"] = self.time_outer
        total = self.time_sample + self.time_inner + self.time_outer
        out["time/sps"] = self.env_steps / total if total > 0 else 0.0
        return out
