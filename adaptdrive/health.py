"""Training health: the collapse check of a meta-training or pretraining run, per seed (issue 23).

A *collapsed* run is one whose policy no longer ends episodes and whose reward has stopped
moving: a car parked or creeping along the road collects the same reward every iteration and
its episodes run into the horizon, if they end at all. One of the learning benchmark's Meta-RL
seeds did this (2 episodes per 4,096 env steps, reward AUC near -0.7 everywhere); averaged with
the healthy seeds it would hide both.

Definition (:func:`collapse_check`, settings ``run.collapse_window`` N, ``run.collapse_episodes``
E and ``run.collapse_reward_range`` R): a run is collapsed at an iteration when it has at least N
iterations and, over its last N,

* every iteration ended at most E episodes (``rollout/episodes``: episodes that ended, by
  termination or truncation, in the env steps the iteration collected), and
* the reward per env step (``rollout/reward_per_step``: all rewards the iteration collected over
  its env steps) spans at most R: max - min <= R.

Both must hold: a healthy policy that drives long episodes ends few of them but its reward moves,
and a policy whose reward is flat because it has converged still ends episodes. N = 0 turns the
check off. E and R are absolute, per iteration and per env step; their defaults (2 and 0.02) are
definitions, not measured thresholds. The trainer evaluates the check after every iteration,
logs a ``collapse`` row and a warning when a run becomes collapsed and writes the final state per
phase and seed into ``run.json`` (``collapsed``); the report recomputes it from the iteration
rows (:func:`collapse_check`) for its per-seed training table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

EPISODES_KEY = "rollout/episodes"
REWARD_KEY = "rollout/reward_per_step"


@dataclass(frozen=True)
class CollapseRule:
    """The check's settings (``run.collapse_window``, ``run.collapse_episodes``, ``run.collapse_reward_range``)."""

    window: int = 5
    max_episodes: int = 2
    reward_range: float = 0.02

    @classmethod
    def from_config(cls, run: Any) -> "CollapseRule":
        """From a :class:`~adaptdrive.config.RunConfig`."""
        return cls(int(run.collapse_window), int(run.collapse_episodes), float(run.collapse_reward_range))

    @classmethod
    def from_record(cls, record: Mapping[str, Any] | None) -> "CollapseRule":
        """The settings a recorded check ran with (its ``rule``; None or missing: the defaults)."""
        r = (record or {}).get("rule") or {}
        return cls(int(r.get("window", cls.window)), int(r.get("max_episodes", cls.max_episodes)),
                   float(r.get("reward_range", cls.reward_range)))


def collapse_check(history: Sequence[Mapping[str, Any]], rule: CollapseRule = CollapseRule()) -> dict[str, Any]:
    """Whether a run's iteration rows (in order) end collapsed; see the module docstring.

    Args:
        history: the run's iteration rows (``rollout/episodes`` and ``rollout/reward_per_step``;
            rows without them, from before the reward was logged, make the check undecided).
        rule: the settings.

    Returns:
        ``{"collapsed": bool, "window": N, "episodes": [the last N counts], "reward_range":
        max - min over them (None: undecided), "rule": the settings, "reason": text}``.
    """
    out: dict[str, Any] = {"collapsed": False, "window": rule.window, "episodes": [], "reward_range": None,
                           "rule": {"window": rule.window, "max_episodes": rule.max_episodes,
                                    "reward_range": rule.reward_range}}
    if rule.window <= 0:
        return {**out, "reason": "check off (run.collapse_window: 0)"}
    last = list(history)[-rule.window:]
    if len(last) < rule.window:
        return {**out, "reason": f"{len(last)} of {rule.window} iterations"}
    eps = [row.get(EPISODES_KEY) for row in last]
    rew = [row.get(REWARD_KEY) for row in last]
    if any(e is None for e in eps) or any(r is None or not math.isfinite(float(r)) for r in rew):
        return {**out, "reason": "iterations without episode counts or a finite reward per step"}
    spread = float(max(rew) - min(rew))
    few = all(float(e) <= rule.max_episodes for e in eps)
    flat = spread <= rule.reward_range
    out.update(episodes=[int(e) for e in eps], reward_range=spread, collapsed=few and flat)
    if few and flat:
        out["reason"] = (f"at most {rule.max_episodes} episodes ended in each of the last {rule.window} iterations "
                         f"({', '.join(str(int(e)) for e in eps)}) and the reward per step spans {spread:.4g} "
                         f"<= {rule.reward_range:g}")
    else:
        out["reason"] = ("episodes end" if not few else "") + (" and " if not few and not flat else "") + \
            ("the reward moves" if not flat else "")
    return out
