"""Experiment configuration: one dataclass tree, validated strictly, one doc line per field.

Load with :func:`load_config` (a YAML file and ``--set key.sub=value`` overrides); the CLI's
``--help`` and ``adaptdrive config`` list every key with its doc and default (from
:func:`adaptdrive.schema.describe`). Unknown keys, wrong types and out-of-range numbers raise
:class:`~adaptdrive.errors.ConfigError` naming the file and key path.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import yaml

from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import ConfigError
from adaptdrive.schema import convert, field, from_dict, set_path, to_dict

MetaVariant = Literal["second_order", "first_order", "head_only", "meta_sgd", "reptile"]


@dataclass
class SamplerConfig:
    """How rollouts are collected."""

    kind: Literal["inline", "process", "ray"] = field("process", doc="inline (this process; tests), process (one worker process per env) or ray")
    num_workers: int = field(0, doc="worker processes / Ray actors (0: the number of CPU cores)", ge=0, le=1024)
    envs_per_task: int = field(1, doc="parallel envs per task when collecting a segment", ge=1, le=64)
    step_timeout: float = field(60.0, doc="seconds a worker may take for one step or reset before it counts as hung", gt=0, le=3600)
    max_restarts: int = field(5, doc="worker crashes/hangs tolerated per run before the run stops", ge=0, le=1000)
    ray_address: str | None = field(None, doc="Ray cluster address ('auto' or HOST:PORT); None starts a local Ray instance")
    lockstep: bool = field(True, doc="process sampler: one policy call per step for all workers (reproducible); "
                                     "false: act as soon as any worker waits (faster, batch order timing-dependent)")
    inference: Literal["learner", "worker"] = field(
        "learner", doc="process sampler: where the policy acts -- learner (one batched forward per step for all "
                       "workers) or worker (each worker runs it itself, no round trip per step; noise drawn there)")
    torch_threads: int = field(0, doc="torch threads of the learner while collecting (0: cores minus busy workers, at least 1)", ge=0, le=256)
    learn_threads: int = field(0, doc="torch threads of the learner between collections, for the updates (0: all cores)", ge=0, le=256)


@dataclass
class ModelConfig:
    """Policy pi_theta and value V_phi (the paper's 'NN controller'): CNNs on the top-down view, MLPs on the state."""

    channels: list[int] = field(doc="conv channels per layer (kernel 5/3, stride 2)", factory=lambda: [16, 32, 32])
    hidden: int = field(128, doc="width of the fully connected layer", ge=8, le=4096)
    mlp_hidden: list[int] = field(doc="state observation: widths of the MLP encoder's layers (tanh)",
                                  factory=lambda: [256, 256])
    shared_encoder: bool = field(False, doc="share the conv encoder between policy and value (paper: separate)")
    init_log_std: float = field(-0.5, doc="initial log standard deviation of the Gaussian policy", ge=-5, le=2)
    min_log_std: float = field(-3.0, doc="lower clamp of the log standard deviation", ge=-10, le=0)


@dataclass
class InnerConfig:
    """Inner loop, per task (eq. 5-8): n-step TD policy evaluation and improvement."""

    alpha: float = field(0.1, doc="policy step size alpha of the inner update (eq. 8)", ge=0, le=100)
    omega: float = field(0.05, doc="critic step size omega (eq. 5)", ge=0, le=100)
    gamma: float = field(0.99, doc="discount factor", ge=0, le=1)
    n_step: int = field(10, doc="steps n of the multi-step TD error (eq. 6)", ge=1, le=10000)
    advantage: Literal["nstep", "gae"] = field("nstep", doc="value targets and policy weights: nstep (eq. 6, the "
                                                            "paper) or gae (GAE(lambda) lambda-returns)")
    gae_lambda: float = field(0.95, doc="lambda of GAE (with advantage: gae)", ge=0, le=1)
    segment_steps: int = field(100, doc="env steps H per env collected for one inner update", ge=1, le=100000)
    steps: int = field(1, doc="inner gradient steps k", ge=1, le=50)
    fresh_data: bool = field(True, doc="each inner step on freshly collected data (True) or all on the same segment")
    entropy_coef: float = field(0.0, doc="entropy bonus weight in the inner loss", ge=0, le=10)
    normalize_delta: bool = field(True, doc="standardise the TD errors of a segment before the policy step")
    max_grad_norm: float = field(10.0, doc="clip of the inner gradient norm (0: none)", ge=0)


@dataclass
class MetaConfig:
    """Outer loop (eq. 9): MAML over a meta-batch of seen tasks."""

    beta: float = field(3e-4, doc="outer (meta) step size beta, Adam", gt=0, le=1)
    critic_lr: float = field(1e-3, doc="outer step size of the critic initialisation phi, Adam", gt=0, le=1)
    meta_batch: int = field(4, doc="tasks per meta-iteration", ge=1, le=1024)
    variant: MetaVariant = field("second_order", doc="meta-gradient: second_order, first_order, head_only (ANIL), "
                                                     "meta_sgd, or reptile (Nichol et al. 2018: Adam steps along "
                                                     "mean_i (theta - theta'_i) from the inner loop alone, no "
                                                     "validation rollout, no outer loss; docs/meta.md)")
    dice: bool = field(False, doc="add the DiCE term for the pre-update sampling distribution")
    iterations: int = field(20, doc="meta-iterations (stops earlier at env_step_budget)", ge=0, le=10**7)
    env_step_budget: int = field(0, doc="stop after this many env steps (0: no budget, iterations only)", ge=0)
    max_grad_norm: float = field(1.0, doc="clip of the meta-gradient norm (0: none)", ge=0)
    outer_steps: int = field(1, doc="outer passes per meta-iteration over its data (each meta.outer_minibatches Adam "
                                    "steps), every step after the first re-running the inner step from the current "
                                    "theta (ProMP-style; 1 and 1: MAML's single step)", ge=1, le=100)
    outer_clip: float = field(0.2, doc="PPO ratio clip of the outer surrogate from the second outer step on", ge=0, le=10)
    outer_minibatches: int = field(1, doc="outer steps per epoch of meta.outer_steps, each on a disjoint part of the "
                                          "iteration's data (meta.outer_minibatch_by; 1: all of it per step)",
                                   ge=1, le=1024)
    outer_minibatch_by: Literal["tasks", "rows"] = field(
        "tasks", doc="how meta.outer_minibatches splits the data: tasks (disjoint sets of the meta-batch's tasks, at "
                     "most one minibatch per task) or rows (every task in every step, each with a disjoint random "
                     "part of its validation rows and, with meta.pre_update_weight, of its pre-update rows; "
                     "any count, e.g. 16 with 8 tasks for Pre-RL's 10 x 16 Adam steps; docs/meta.md)")
    inner_procedure: Literal["maml", "testtime"] = field(
        "maml", doc="the inner loop: maml (inner.steps steps on inner.segment_steps-step segments) or testtime (the "
                    "test-time procedure of Meta-RL's rule, adapt.for_method('meta'): meta.testtime_updates NN-"
                    "controller SGD updates at its step sizes, each on a fresh adapt.steps_per_update-step batch "
                    "continuing the episodes; the validation segment stays inner.segment_steps; docs/meta.md)")
    testtime_updates: int = field(10, doc="meta.inner_procedure: testtime: test-time updates in the inner loop",
                                  ge=1, le=1000)
    outer_readapt: Literal["step", "pass"] = field(
        "step", doc="when a later outer step re-runs the inner step from the moved theta: step (every outer step, "
                    "exact for every variant) or pass (once per pass of meta.outer_steps, the inner update then held "
                    "fixed for the pass's minibatches: theta'_i = theta + Delta_i; first_order only, no DiCE; "
                    "docs/meta.md)")
    lr_schedule: Literal["constant", "linear"] = field(
        "constant", doc="beta and meta.critic_lr over meta.env_step_budget: constant, or linear (decayed to 0 at the "
                        "budget, as pretrain.lr_schedule; needs meta.env_step_budget > 0)")
    pre_update_weight: float = field(
        0.0, doc="weight of the pre-update data's own actor-critic (PPO-clipped after the first outer step) loss at "
                 "theta, phi added to the outer loss (0: MAML's objective, which scores only the adapted policy on "
                 "the validation data; the pre-update data enter through the inner step; docs/meta.md)", ge=0, le=100)
    critic: Literal["meta", "regress"] = field(
        "meta", doc="outer update of phi: meta (the adapted critic's validation TD error through the inner step; "
                    "with variant reptile the step along mean_i (phi - phi'_i)) "
                    "or regress (like Pre-RL's critic: regression of V_phi to value targets of phi computed once per "
                    "iteration on all its data, pre-update and validation, or with variant reptile every inner batch; "
                    "docs/meta.md)")

    def validate(self, path: str = "meta") -> None:
        """Cross-field checks: a linear schedule needs a budget; outer_readapt: pass is first-order; reptile has no outer loss.

        Raises:
            ConfigError: naming the offending key.
        """
        path = path or "meta"
        if self.variant == "reptile":
            for key, bad, allowed in (("outer_steps", self.outer_steps != 1, "1"),
                                      ("outer_minibatches", self.outer_minibatches != 1, "1"),
                                      ("outer_readapt", self.outer_readapt != "step", "step"),
                                      ("dice", self.dice, "false"),
                                      ("pre_update_weight", self.pre_update_weight != 0, "0")):
                if bad:
                    raise ConfigError(f"{path}.{key}", getattr(self, key),
                                      f"meta.variant: reptile takes one step per iteration along mean_i (theta - "
                                      f"theta'_i), with no outer loss to re-adapt, correct or add to; allowed: "
                                      f"{allowed} (or another meta.variant)")
        if self.outer_readapt == "pass" and (self.variant != "first_order" or self.dice):
            raise ConfigError(f"{path}.outer_readapt", self.outer_readapt,
                              "pass holds each inner update fixed, a constant only for meta.variant: first_order "
                              f"without DiCE (here variant {self.variant}, dice {self.dice}); use outer_readapt: step")
        if self.lr_schedule == "linear" and self.env_step_budget <= 0:
            raise ConfigError(f"{path}.lr_schedule", self.lr_schedule,
                              "linear decays to 0 at meta.env_step_budget: set meta.env_step_budget > 0 or use "
                              "lr_schedule: constant")


@dataclass
class PretrainConfig:
    """Pre-RL baseline: the same actor-critic trained across the seen tasks."""

    lr: float = field(3e-4, doc="policy step size (Adam)", gt=0, le=1)
    critic_lr: float = field(1e-3, doc="critic step size (Adam)", gt=0, le=1)
    tasks_per_iteration: int = field(4, doc="seen tasks drawn per update (tasks change between episodes)", ge=1)
    env_step_budget: int = field(0, doc="env steps to train for (0: the same as meta-training used)", ge=0)
    segment_steps: int = field(0, doc="env steps per env collected per iteration (0: inner.segment_steps)", ge=0, le=100000)
    epochs: int = field(1, doc="passes over each iteration's batch (1: the paper's single actor-critic step)", ge=1, le=100)
    minibatches: int = field(1, doc="minibatches per pass (each one Adam step)", ge=1, le=1024)
    clip_ratio: float = field(0.2, doc="PPO ratio clip when epochs or minibatches > 1 (0: unclipped)", ge=0, le=10)
    lr_schedule: Literal["constant", "linear"] = field(
        "constant", doc="step sizes over the env-step budget: constant, or linear (decayed to 0 at the budget)")
    replay_fraction: float = field(0.0, doc="share of each iteration's segments that replay a seen scenario (a condition "
                                            "on one map) it failed, prioritized level replay (adaptdrive.learn.replay; "
                                            "0: off, every segment a fresh draw)", ge=0, le=1)
    replay_temperature: float = field(0.3, doc="replay: beta of the rank prioritisation (smaller: the worst failures "
                                               "more often)", gt=0, le=10)
    replay_staleness: float = field(0.3, doc="replay: weight of the staleness term (scenarios not scored for long)",
                                    ge=0, le=1)
    replay_capacity: int = field(2000, doc="replay: scored scenarios kept (the stalest dropped first)", ge=1,
                                 le=10_000_000)


def _default_grid() -> dict[str, dict[str, Any]]:
    import copy

    from adaptdrive.selection import DEFAULT_GRID

    return copy.deepcopy(DEFAULT_GRID)


@dataclass
class SelectConfig:
    """compare: each method's test-time rule chosen on the validation tasks after the first seed's training, then frozen.

    The selection (:meth:`adaptdrive.experiment.Experiment.select_rules`) runs every (method, grid
    rule) on the first ``tasks`` validation conditions from the first seed's checkpoints, in the
    child run directory ``<run>/select/``; its ``selection.json`` then gives every seed's
    adaptation its rules, unchanged (as ``adapt.selection`` would).
    """

    grid: dict[str, dict[str, Any]] = field(
        doc="the rules to choose from, {label: {rule keys}} (default: adaptdrive.selection.DEFAULT_GRID, 6 rules: "
            "the NN controller and PPO fine-tuning)", factory=_default_grid)
    tasks: int = field(4, doc="validation conditions the selection adapts on (the first N of the validation group)",
                       ge=1, le=10000)
    seeds: list[int] = field(doc="adaptation seeds of the selection's streams", factory=lambda: [0])
    steps: int = field(10000, doc="adaptation env steps per selection stream", ge=1)
    eval_steps: list[int] = field(doc="env-step points of the selection's mean-action evaluations (the success AUC "
                                      "is over these points)", factory=lambda: [1000, 2000, 5000, 10000])
    eval_episodes: int = field(2, doc="mean-action episodes per selection stream and point", ge=1, le=100)

    def validate(self, path: str = "adapt.select") -> None:
        """A non-empty grid of labelled rules, seeds, and evaluation points inside the streams.

        Raises:
            ConfigError: naming the offending key (the rule keys themselves are checked by
                :meth:`AdaptConfig.validate`).
        """
        path = path or "adapt.select"
        if not self.grid:
            raise ConfigError(f"{path}.grid", self.grid, "must list at least one rule, {label: {rule keys}}")
        for label in self.grid:
            if not label or "@" in label:
                raise ConfigError(f"{path}.grid.{label}", label, "a label is a non-empty name without '@' "
                                                                "(streams are labelled method@rule)")
        if not self.seeds or any(s < 0 for s in self.seeds) or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"{path}.seeds", self.seeds, "must be a non-empty list of distinct integers >= 0")
        if not self.eval_steps:
            raise ConfigError(f"{path}.eval_steps", self.eval_steps, "must list at least one point (the selection "
                                                                    "scores mean-action evaluations)")
        bad = [p for p in self.eval_steps if not 0 <= p <= self.steps]
        if bad or len(set(self.eval_steps)) != len(self.eval_steps):
            raise ConfigError(f"{path}.eval_steps", self.eval_steps,
                              f"must be distinct points in [0, adapt.select.steps = {self.steps}]")


#: The AdaptConfig keys that make up a test-time update rule (``adapt.method_rules`` and selections set only these).
RULE_KEYS: tuple[str, ...] = ("rule", "steps_per_update", "optimizer", "lr", "critic_lr", "max_kl", "anchor_kl",
                              "lr_schedule", "params", "epochs", "minibatches", "clip_ratio", "target_kl", "critic_warmup_steps",
                              "optimizer_state")
AdaptMethod = Literal["meta", "pre", "pre-ft", "pre-adam", "rand"]
#: The methods ``adapt.select`` chooses rules for (the fixed-rule baselines pre-ft and pre-adam are not).
SELECT_METHODS: tuple[str, ...] = ("meta", "pre", "rand")


@dataclass
class AdaptConfig:
    """Test-time adaptation: the same procedure and the same menu of update rules for every initialisation."""

    steps: int = field(10000, doc="env steps of adaptation per task (paper: 10,000)", ge=1)
    rule: Literal["nn-controller", "ppo", "none"] = field(
        "nn-controller", doc="test-time update rule (learn/rules.py): nn-controller (the paper's n-step TD "
                             "actor-critic step, eq. 5-8), ppo (Pre-RL's own PPO-style update on each batch) or "
                             "none (no update: the do-not-adapt entry of a selection grid)")
    steps_per_update: int = field(20, doc="batch size: env steps per update (paper: 20, so 10,000 steps = 500 "
                                          "updates; ppo: e.g. 1,000-2,000)", ge=1)
    lr: float = field(0.0, doc="policy step size at test time (0: inner.alpha for nn-controller; ppo needs one > 0)",
                      ge=0)
    critic_lr: float = field(0.0, doc="critic step size at test time (0: inner.omega for nn-controller; ppo needs "
                                      "one > 0)", ge=0)
    max_kl: float = field(0.0, doc="trust region of any rule: largest mean KL(pi_old || pi_new) on the batch per "
                                   "update, the policy step is shrunk to meet it (0: off; no default bound)", ge=0)
    anchor_kl: float = field(0.0, doc="any rule: largest mean KL(pi_init || pi) on each batch between the "
                                      "initialisation and the adapted policy; after every update the whole "
                                      "displacement from the initialisation is shrunk to meet it, so adaptation "
                                      "cannot drift far from what drove before (0: off)", ge=0)
    lr_schedule: Literal["constant", "linear"] = field(
        "constant", doc="any rule: the step sizes over the adaptation: constant, or linear (x (1 - env steps so far / "
                        "adapt.steps) at each update, as Pre-RL's own schedule decays, so the first batches move the "
                        "policy most and the last ones barely)")
    params: Literal["all", "head", "bias"] = field(
        "all", doc="any rule: which parameters adaptation moves: all, or head (the policy's output layer and "
                   "log_std and the value network's output layer, Networks.head_keys / value_head_keys: ANIL's "
                   "inner-loop set, the encoders kept as trained, so a noisy small-batch gradient moves ~0.5 k "
                   "instead of ~0.1 M parameters), or bias (the policy's action offsets only, mu.bias: one number "
                   "per action entry, e.g. how much more or less throttle than trained; the critic moves whole)")
    optimizer: Literal["sgd", "adam"] = field("sgd", doc="nn-controller's optimizer (sgd: the inner-loop rule "
                                                         "itself); ppo always runs Adam")
    epochs: int = field(10, doc="ppo: passes over each batch", ge=1, le=100)
    minibatches: int = field(16, doc="ppo: minibatches per pass (each one Adam step)", ge=1, le=1024)
    clip_ratio: float = field(0.2, doc="ppo: ratio clip of the surrogate objective", ge=0, le=10)
    target_kl: float = field(0.0, doc="ppo: stop a batch's epochs at a minibatch whose approximate KL to the "
                                      "batch's policy exceeds 1.5 x this (0: no early stop)", ge=0)
    critic_warmup_steps: int = field(0, doc="any rule: the first N adaptation env steps update only the critic "
                                            "(0: none)", ge=0)
    optimizer_state: Literal["fresh", "checkpoint"] = field(
        "fresh", doc="Adam rules: a fresh Adam, or the checkpoint's Adam state (Meta-RL's outer, Pre-RL's own), "
                     "both at adapt.lr / adapt.critic_lr")
    groups: list[Literal["unseen", "seen", "validation", "sampled", "heldout"]] = field(
        doc="task groups to adapt on (validation: the task set's validation tasks, for choosing hyperparameters "
            "on tasks of neither evaluated group; sampled: its second unseen group, drawn by 'tasks sample'; "
            "heldout: seen-range conditions on held-out maps)",
        factory=lambda: ["unseen", "seen"])
    tasks_per_group: int = field(0, doc="tasks per group to adapt on (0: all)", ge=0)
    seen_tasks: int = field(0, doc="tasks of the seen group to adapt on (0: as tasks_per_group)", ge=0)
    few_shot_updates: list[int] = field(doc="updates at which the few-shot table reads reward/success",
                                        factory=lambda: [0, 1, 2, 5, 10, 50, 500])
    eval_at: list[int] = field(doc="updates after which each stream's policy drives mean-action evaluation episodes "
                                   "on its task, in separate envs so the stream goes on undisturbed (e.g. "
                                   "[0, 1, 10, 50, 100, 500]; empty: none)", factory=list)
    eval_steps: list[int] = field(doc="adaptation env steps after which each stream's policy drives mean-action "
                                      "evaluation episodes (e.g. [0, 1000, 2000, 5000, 10000]; instead of eval_at, "
                                      "comparable across rules of different batch sizes; empty: none)", factory=list)
    eval_episodes: int = field(1, doc="mean-action evaluation episodes per stream at each evaluation point (each "
                                      "its own env and reset seed; >= 20 for the adaptation benchmark)", ge=1, le=100)
    eval_scenarios: Literal["fixed", "fresh"] = field(
        "fixed", doc="which episodes a stream's evaluation points drive: fixed (the same ones at every point: maps "
                     "drawn once per (adaptation seed, task, episode), the same reset seeds, so the change between "
                     "points is the policy's and not the maps'; the maps do not depend on the rule, so rules are "
                     "compared on the same maps too) or fresh (new reset seeds at every point, so a task that draws "
                     "its map per episode drives new maps: the benchmarks' behaviour until 2026-12-21)")
    eval_stop: Literal["horizon", "episode"] = field(
        "horizon", doc="how long an evaluation env runs: horizon (the longest horizon of the tasks evaluated "
                       "together, resetting a car that ended early; its first episode counts) or episode (each "
                       "round of envs stops when all its episodes have ended, learn/evaluate.py: "
                       "evaluate_episodes; the same kind of episodes at a fraction of the cost where episodes "
                       "end well before the horizon, e.g. the drawn suite's 1,600-step cap)")
    methods: list[AdaptMethod] = field(
        doc="initialisations compare adapts: meta, pre, rand; pre-ft (the Pre-RL policy with a fine-tuning rule: "
            "ppo unless adapt.method_rules['pre-ft'] says otherwise); pre-adam (the paper run's v3 baseline: "
            "nn-controller with Adam at adapt.finetune_lr / finetune_critic_lr)",
        factory=lambda: ["meta", "pre", "rand"])
    finetune_lr: float = field(0.0, doc="pre-adam: policy step size of its Adam (0: pretrain.lr)", ge=0)
    finetune_critic_lr: float = field(0.0, doc="pre-adam: critic step size of its Adam (0: pretrain.critic_lr)", ge=0)
    method_rules: dict[str, dict[str, Any]] = field(
        doc="per-method rule settings over the ones above, e.g. {pre-ft: {rule: ppo, steps_per_update: 2000, "
            "lr: 3.0e-5, critic_lr: 1.0e-4}} (keys: meta, pre, pre-ft, pre-adam, rand; values: rule keys)",
        factory=dict)
    selection: str | None = field(None, doc="selection.json of a selection run on the validation tasks: its "
                                            "per-method rules replace the ones above, unchanged (None: none)")
    select: SelectConfig | None = field(
        None, doc="compare: choose each method's rule on the validation tasks after the first seed's training "
                  "(in <run>/select/) and adapt every seed with it, frozen (None: off; {} : on with the defaults "
                  "below)")

    def validate(self, path: str = "adapt") -> None:
        """Cross-field checks: one kind of evaluation point, per-method rules that name methods and rule keys.

        Raises:
            ConfigError: naming the offending key.
        """
        path = path or "adapt"
        if self.eval_at and self.eval_steps:
            raise ConfigError(f"{path}.eval_steps", self.eval_steps, "cannot be combined with adapt.eval_at "
                                                                     "(updates); set one of them")
        for method, overrides in self.method_rules.items():
            if method not in get_args(AdaptMethod):
                raise ConfigError(f"{path}.method_rules.{method}", overrides,
                                  "unknown method; allowed: " + ", ".join(get_args(AdaptMethod)))
            self.with_rule(overrides, f"{path}.method_rules.{method}")
        if self.select is not None:
            self._validate_select(path)

    def _validate_select(self, path: str) -> None:
        """``adapt.select``: every grid rule a runnable rule, and nothing that the selection would silently override."""
        where = f"{path}.select"
        if self.selection:
            raise ConfigError(f"{path}.selection", self.selection, "cannot be combined with adapt.select (which "
                                                                   "writes its own selection.json); set one of them")
        if self.method_rules:
            raise ConfigError(f"{path}.method_rules", self.method_rules, "with adapt.select the selection sets every "
                                                                         "rule key of every method; leave it empty")
        fixed = [m for m in self.methods if m not in SELECT_METHODS]
        if fixed:
            raise ConfigError(f"{path}.methods", self.methods,
                              f"with adapt.select every method takes its rule from the grid, so {', '.join(fixed)} "
                              "(a fixed-rule baseline) has no place: Pre-RL with its selected PPO rule is the tuned "
                              "fine-tuning baseline; allowed: " + ", ".join(SELECT_METHODS))
        if "validation" in self.groups:
            raise ConfigError(f"{path}.groups", self.groups, "with adapt.select the validation tasks choose the rules "
                                                             "and are not evaluated; allowed: unseen, sampled, "
                                                             "heldout, seen")
        for label, keys in self.select.grid.items():
            rule = self.with_rule(keys, f"{where}.grid.{label}")
            if rule.rule == "ppo":
                for key in ("lr", "critic_lr"):
                    if getattr(rule, key) <= 0:
                        raise ConfigError(f"{where}.grid.{label}.{key}", getattr(rule, key),
                                          "a ppo rule needs a chosen step size > 0 (e.g. 1.0e-4 and 3.0e-4)")
            if rule.optimizer_state == "checkpoint" and "rand" in self.methods:
                raise ConfigError(f"{where}.grid.{label}.optimizer_state", "checkpoint",
                                  "Rand-RL has no checkpoint optimiser state; allowed with rand: fresh")

    def with_rule(self, overrides: dict[str, Any], path: str = "adapt") -> "AdaptConfig":
        """This config with some rule keys (:data:`RULE_KEYS`) replaced, each type- and range-checked.

        Raises:
            ConfigError: a key that is not a rule key, or a value of the wrong type or range.
        """
        if not isinstance(overrides, dict):
            raise ConfigError(path, overrides, "must be a mapping of rule keys (" + ", ".join(RULE_KEYS) + ")")
        hints = typing.get_type_hints(AdaptConfig)
        meta = {f.name: f.metadata for f in dataclasses.fields(AdaptConfig)}
        values = {}
        for key, value in overrides.items():
            if key not in RULE_KEYS:
                raise ConfigError(f"{path}.{key}", value, "not a rule key; allowed: " + ", ".join(RULE_KEYS))
            values[key] = convert(hints[key], value, f"{path}.{key}", meta[key])
        return dataclasses.replace(self, **values)

    def for_method(self, method: str) -> "AdaptConfig":
        """The rule settings of ``method``: these, ``ppo`` for ``pre-ft``, then ``method_rules[method]``."""
        cfg = self.with_rule({"rule": "ppo"}) if method == "pre-ft" else self
        if method in self.method_rules:
            cfg = cfg.with_rule(self.method_rules[method], f"adapt.method_rules.{method}")
        return cfg

    def rule_dict(self) -> dict[str, Any]:
        """The rule keys of this config as plain data (what a selection records)."""
        return {k: getattr(self, k) for k in RULE_KEYS}


@dataclass
class RunConfig:
    """Where and how runs are written."""

    root: str = field("runs", doc="folder holding run directories")
    name: str | None = field(None, doc="run directory name (default {tasks}__{command}__{seed}__{time})")
    checkpoint_every: int = field(1, doc="iterations between checkpoints", ge=1)
    eval_every: int = field(0, doc="iterations between mean-action evaluation episodes on the seen tasks during "
                                   "meta-train/pretrain (0: none; always once at the end when set)", ge=0)
    eval_episodes: int = field(1, doc="mean-action evaluation episodes per seen task", ge=1, le=100)
    eval_tasks: int = field(0, doc="seen tasks evaluated (0: all)", ge=0)
    eval_groups: list[Literal["seen", "unseen", "validation", "sampled", "heldout"]] = field(
        doc="task groups also evaluated at each run.eval_every point: run.eval_group_episodes mean-action episodes "
            "per group, each on its own map where the pools allow (tasks.distinct_draws; Meta-RL after its inner "
            "step); empty: none", factory=list)
    eval_group_episodes: int = field(100, doc="episodes per group of run.eval_groups", ge=1, le=10000)
    select_on: Literal["none", "validation", "seen"] = field(
        "none", doc="keep the checkpoint of the run.eval_groups point with the highest mean-action success on this "
                    "group as checkpoints/{phase}-seed{seed}-selected.pt (early stopping; the earliest of a tie); "
                    "the group must be in run.eval_groups; the held-out groups cannot choose")
    tensorboard: bool = field(True, doc="write TensorBoard event files")
    train_from: str = field("", doc="compare: a run directory (finished or not) whose finished training stages "
                                    "(meta-train/pretrain per seed: checkpoints, metrics rows, compute) and "
                                    "finished selection this run takes over instead of recomputing them, when "
                                    "its config trained them exactly as this one would (checked per key; "
                                    "adaptdrive.train_from); empty: train here")
    collapse_window: int = field(5, doc="collapse check of meta-train/pretrain per seed (adaptdrive/health.py): a "
                                        "run is collapsed when in each of its last N iterations at most "
                                        "run.collapse_episodes episodes ended and its reward per env step spanned "
                                        "at most run.collapse_reward_range (0: no check)", ge=0, le=10000)
    collapse_episodes: int = field(2, doc="collapse check: episodes ended per iteration that still count as none",
                                   ge=0, le=100000)
    collapse_reward_range: float = field(0.02, doc="collapse check: largest max - min of the reward per env step "
                                                   "over the window that counts as flat", ge=0)

    def validate(self, path: str = "run") -> None:
        if self.select_on != "none" and self.select_on not in self.eval_groups:
            raise ConfigError(f"{path}.select_on", self.select_on,
                              f"needs {self.select_on!r} in {path}.eval_groups (the checkpoint is chosen at its "
                              "evaluation points); add it there or use none")


@dataclass
class DemoConfig:
    """``adaptdrive demo``: a shipped agent on a condition it never trained on, before and after adaptation."""

    task: str = field("unseen-heavy-night", doc="the condition: a task of `tasks` outside its seen group")
    meta_agent: str = field("zoo:meta-urban", doc="Meta-RL agent (zoo:NAME or a checkpoint; empty: none); a "
                                                  "zoo name the zoo lacks is reported as missing, not replaced")
    pre_agent: str = field("zoo:pre-urban", doc="Pre-RL agent (zoo:NAME or a checkpoint; empty: none)")
    show: list[Literal["meta", "pre", "rand"]] = field(
        doc="the first of these with an agent is recorded before and after adaptation",
        factory=lambda: ["meta", "pre"])


@dataclass
class ExperimentConfig:
    """Everything a run needs. See ``adaptdrive config`` for every key with its default."""

    tasks: str = field("urban", doc="task suite name (adaptdrive tasks list) or path to a task YAML")
    seed: int = field(0, doc="seed of a single run", ge=0)
    seeds: list[int] = field(doc="seeds of a compare run", factory=lambda: [0])
    device: Literal["cpu", "cuda", "auto"] = field("cpu", doc="torch device (auto: cuda when present)")
    env: EnvConfig = field(doc="environments", factory=EnvConfig)
    sampler: SamplerConfig = field(doc="rollout collection", factory=SamplerConfig)
    model: ModelConfig = field(doc="networks", factory=ModelConfig)
    inner: InnerConfig = field(doc="inner loop", factory=InnerConfig)
    meta: MetaConfig = field(doc="outer loop", factory=MetaConfig)
    pretrain: PretrainConfig = field(doc="Pre-RL baseline", factory=PretrainConfig)
    adapt: AdaptConfig = field(doc="test-time adaptation", factory=AdaptConfig)
    run: RunConfig = field(doc="run directory", factory=RunConfig)
    demo: DemoConfig = field(doc="adaptdrive demo", factory=DemoConfig)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


def parse_override(text: str) -> tuple[str, Any]:
    """``key.sub=value`` with ``value`` parsed as YAML (numbers, booleans, lists)."""
    if "=" not in text:
        raise ConfigError("--set", text, "must look like key.sub=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError("--set", text, "must look like key.sub=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key, value


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                base: dict[str, Any] | None = None) -> ExperimentConfig:
    """Config from defaults, then ``base``, then the YAML file, then ``--set`` overrides."""
    data: dict[str, Any] = dict(base or {})
    file = None
    if path is not None:
        file = str(path)
        p = Path(path)
        if not p.exists():
            raise ConfigError("--config", file, "no such file")
        try:
            loaded = yaml.safe_load(p.read_text())
        except yaml.YAMLError as err:
            raise ConfigError("<yaml>", None, "", file=file, message=f"not valid YAML: {err}") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError("<root>", loaded, "a config file must be a mapping", file=file)
        data = _deep_merge(data, loaded)
    for item in overrides:
        key, value = parse_override(item)
        set_path(data, key, value)
    try:
        return from_dict(ExperimentConfig, data)
    except ConfigError as err:
        raise (err.with_file(file) if file and not err.file else err) from None


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def dump_config(cfg: ExperimentConfig) -> str:
    """YAML of a resolved config (written into every run directory)."""
    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)
