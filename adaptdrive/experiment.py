"""Experiments: meta-train, pretrain (Pre-RL), test-time adaptation, compare, evaluate.

One trainer drives every loop and does all the logging; learners only return stats
(``learn/``), samplers only return segments (``sampling/``). Vocabulary:

* *iteration*: one meta-update (meta-train) or one multi-task update (pretrain);
* *update*: one test-time adaptation step, every ``adapt.steps_per_update`` env steps;
* *stage*: a unit of work of a multi-stage command (``meta-train/seed0``,
  ``adapt/meta/seed0/unseen/<task>``), recorded in ``progress.json`` so ``--resume`` skips it.

Reproducibility: every random choice derives from ``(seed, iteration)`` or ``(seed, task)``, and
the learners keep their own generators in their checkpoints, so a killed and resumed run gives the
same parameters as an uninterrupted one on CPU.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from adaptdrive.config import AdaptConfig, ExperimentConfig, dump_config, parse_override
from adaptdrive.errors import ConfigError, UserError, WorkerError
from adaptdrive.health import CollapseRule, collapse_check
from adaptdrive.rundir import RunDir, command_line, load_checkpoint_file
from adaptdrive.tasks import GROUPS, DrivingTask, TaskSet, distinct_draws, load_taskset

TRAIN_PHASES = ("meta-train", "pretrain")
#: the adapted methods that start from the Pre-RL checkpoint (compare trains one pretrain stage for all of them).
PRE_METHODS = ("pre", "pre-adam", "pre-ft")


def derive_seed(*parts: int) -> int:
    """A 31-bit seed from integers (stable across processes and runs)."""
    h = 1469598103934665603
    for p in parts:
        h = ((h ^ (int(p) & 0xFFFFFFFFFFFF)) * 1099511628211) % (1 << 64)
    return int(h % (2**31 - 1))


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("device: cuda was asked for but torch sees no CUDA device; use device: cpu or auto")
    return name


@dataclass
class Experiment:
    """A config, its task set, its run directory and (lazily) networks and a sampler."""

    cfg: ExperimentConfig
    run: RunDir
    quiet: bool = False
    taskset: TaskSet = field(init=False)
    _sampler: Any = field(default=None, init=False)
    _eval_sampler: Any = field(default=None, init=False)
    _selection: dict[str, dict[str, Any]] | None = field(default=None, init=False)
    #: selection.json of this run's own selection stage (``adapt.select``), once it exists.
    selection_path: str | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.taskset = load_taskset(self.cfg.tasks)
        if self.taskset.backend != self.cfg.env.backend and not (self.taskset.backend == "metadrive"
                                                                 and self.cfg.env.backend == "point"):
            raise UserError(f"tasks: suite {self.taskset.name!r} is for backend {self.taskset.backend!r} but "
                            f"env.backend is {self.cfg.env.backend!r}; set --set env.backend={self.taskset.backend}")
        self.device = resolve_device(self.cfg.device)

    # ------------------------------------------------------------------ resources
    @property
    def sampler(self) -> Any:
        if self._sampler is None:
            from adaptdrive.sampling.factory import PhaseThreads, make_sampler
            from adaptdrive.sampling.workers import available_cpus, learner_threads

            sampler = make_sampler(self.cfg.env, self.cfg.sampler, self.cfg.seed)
            busy = 0 if self.cfg.sampler.kind == "inline" else getattr(sampler, "num_envs", 1)
            self._sampler = PhaseThreads(sampler, learner_threads(busy, self.cfg.sampler.torch_threads),
                                         self.cfg.sampler.learn_threads or available_cpus())
        return self._sampler

    @property
    def eval_sampler(self) -> Any:
        """Separate envs for the mean-action evaluations during adaptation (``adapt.eval_at``), built on first use."""
        if self._eval_sampler is None:
            from adaptdrive.sampling.factory import make_sampler

            self._eval_sampler = make_sampler(self.cfg.env, self.cfg.sampler, self.cfg.seed + 7919)
        return self._eval_sampler

    def networks(self, seed: int) -> Any:
        from adaptdrive.learn.policy import build_networks

        return build_networks(self.cfg.env.obs_shape, self.cfg.model, device=self.device, seed=seed)

    def close(self) -> None:
        for name in ("_sampler", "_eval_sampler"):
            if getattr(self, name) is not None:
                getattr(self, name).close()
                setattr(self, name, None)
        self.run.close()

    # ------------------------------------------------------------------ helpers
    def progress(self, total: int, desc: str) -> Any:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="step", dynamic_ncols=True, leave=False,
                    disable=self.quiet or not sys.stderr.isatty())

    def say(self, text: str) -> None:
        if not self.quiet:
            print(text, flush=True)

    def meta_batch(self, seed: int, iteration: int, k: int) -> list[DrivingTask]:
        """The seen tasks of one iteration: a deterministic draw from (seed, iteration)."""
        rng = random.Random(derive_seed(seed, iteration, 17))
        seen = self.taskset.seen
        if k <= len(seen):
            return rng.sample(seen, k)
        return [rng.choice(seen) for _ in range(k)]

    # ------------------------------------------------------------------ training phases
    def train(self, phase: str, seed: int, budget_steps: int = 0) -> tuple[dict, dict, int]:
        """Meta-train or pretrain with ``seed``; returns the final (theta, phi) and env steps used.

        Resumes from this phase's checkpoint when there is one; a finished phase is loaded as is.
        """
        stage = f"{phase}/seed{seed}"
        if phase == "meta-train" and not budget_steps:
            budget_steps = self.cfg.meta.env_step_budget
        learner = self._learner(phase, seed)
        ckpt = self.run.load_checkpoint(phase, seed)
        it, env_steps, wall = 0, 0, 0.0
        if ckpt is not None:
            learner.load_state_dict(ckpt["learner"])
            it, env_steps, wall = ckpt["iteration"], ckpt["env_steps"], ckpt["wall_s"]
        if stage in self.run.done_stages():
            theta, phi = learner.params()
            return theta, phi, env_steps
        self.run.truncate_metrics(lambda r: not (r.get("phase") == phase and r.get("seed") == seed
                                                 and r.get("iteration", -1) >= it))
        rule = CollapseRule.from_config(self.cfg.run)
        history = [r for r in self.run.rows() if r.get("kind") == "iteration" and r.get("phase") == phase
                   and r.get("seed") == seed]
        history.sort(key=lambda r: r.get("iteration", 0))
        collapsed = collapse_check(history, rule)["collapsed"]
        max_iters, batch = self._phase_limits(phase, budget_steps)
        total = budget_steps or max_iters
        bar = self.progress(total, f"{phase} seed {seed}")
        bar.update(env_steps if budget_steps else it)
        try:
            while it < max_iters and not (budget_steps and env_steps >= budget_steps):
                t0 = time.perf_counter()
                tasks = self.meta_batch(seed, it, batch)
                if budget_steps:
                    learner.set_progress(env_steps / budget_steps)
                stats = learner.iteration(self.sampler, tasks, seed=derive_seed(seed, it, 1 if phase == "pretrain" else 0))
                dt = time.perf_counter() - t0
                env_steps += stats.env_steps
                wall += dt
                history.append(stats.as_dict())
                check = collapse_check(history, rule)
                self._log_iteration(phase, seed, it, env_steps, wall, stats,
                                    {"health/collapsed": float(check["collapsed"])})
                if check["collapsed"] != collapsed:
                    collapsed = check["collapsed"]
                    self._log_collapse(phase, seed, it, env_steps, check)
                it += 1
                bar.update(stats.env_steps if budget_steps else 1)
                bar.set_postfix_str(_postfix(stats))
                if it % self.cfg.run.checkpoint_every == 0 or it >= max_iters:
                    self._checkpoint(phase, seed, learner, it, env_steps, wall)
                self.run.add_compute(phase, dt, stats.env_steps)
                if self.cfg.run.eval_every and it % self.cfg.run.eval_every == 0:
                    self.evaluate_training(phase, seed, learner, it, env_steps)
                    self._keep_selected(phase, seed, learner, it, env_steps, wall)
        except WorkerError as err:
            raise UserError(f"{phase} stopped at iteration {it}: {err}. The last checkpoint is "
                            f"{self.run.checkpoint_path(phase, seed)}; continue with --resume") from None
        finally:
            bar.close()
        if self.cfg.run.eval_every and it % self.cfg.run.eval_every != 0:
            self.evaluate_training(phase, seed, learner, it, env_steps)
            self._keep_selected(phase, seed, learner, it, env_steps, wall)
        self._checkpoint(phase, seed, learner, it, env_steps, wall)
        final = collapse_check(history, rule)
        self.run.update_info(collapsed={**self.run.info().get("collapsed", {}), f"{phase}/seed{seed}": final})
        if final["collapsed"]:
            self._warn(f"{phase} seed {seed} ended collapsed: {final['reason']} (run.json 'collapsed'; the report "
                       "lists it per seed)")
        self.run.mark_done(stage)
        self.say(f"{phase} seed {seed}: {it} iterations, {env_steps} env steps, {wall:.0f} s")
        theta, phi = learner.params()
        return theta, phi, env_steps

    def evaluate_training(self, phase: str, seed: int, learner: Any, it: int, env_steps: int) -> dict[str, float]:
        """Mean-action episodes on the seen tasks (Meta-RL: also after one inner step); logs ``eval-train`` rows.

        Returns the summary of the learner's own policy (Meta-RL: of the adapted policies).
        """
        from adaptdrive.learn.evaluate import evaluate_adapted, evaluate_policy, summarise

        t0 = time.perf_counter()
        tasks = self.taskset.seen[: self.cfg.run.eval_tasks or None]
        theta, phi = learner.params()
        eval_seed = derive_seed(seed, it, 23)
        n = self.cfg.run.eval_episodes
        rows = [dict(r, adapted=False) for r in evaluate_policy(learner.nets, [theta] * len(tasks), self.sampler,
                                                               tasks, seed=eval_seed, episodes=n)]
        if phase == "meta-train":
            # the learner's own inner loop (meta.inner_procedure: testtime: the test-time updates)
            rows += evaluate_adapted(learner.nets, theta, phi, self.sampler, tasks, learner.inner,
                                     seed=eval_seed + 1, episodes=n)
        for r in rows:
            self.run.log({"kind": "eval-train", "phase": phase, "seed": seed, "iteration": it,
                          "env_steps": env_steps, "group": "seen", **r})
        adapted = phase == "meta-train"
        summary = summarise([r for r in rows if r["adapted"] == adapted])
        if adapted:  # Meta-RL's policy before the inner step too (its pre-update initialisation)
            self.run.log({"kind": "eval-summary", "phase": phase, "seed": seed, "iteration": it,
                          "env_steps": env_steps, "adapted": False, **summarise([r for r in rows if not r["adapted"]])})
        self.run.log({"kind": "eval-summary", "phase": phase, "seed": seed, "iteration": it, "env_steps": env_steps,
                      "adapted": adapted, "eval_s": round(time.perf_counter() - t0, 2), **summary})
        self.say(f"{phase} seed {seed} @ {env_steps} steps: mean-action success {summary['success_rate']:.2f}, "
                 f"route {summary['route_completion']:.2f}{' (after one inner step)' if adapted else ''}")
        for group in self.cfg.run.eval_groups:
            self.evaluate_group(phase, seed, learner, it, env_steps, group)
        if self.cfg.run.eval_groups:
            self._log_env_stats(phase, seed, it, env_steps)
        return summary

    def _log_env_stats(self, phase: str, seed: int, it: int, env_steps: int) -> None:
        """An ``env-stats`` row: the workers' map-cache hits, misses and reset times so far (where the sampler has them)."""
        from adaptdrive.sampling.base import combine_env_stats

        stats = getattr(self.sampler, "env_stats", None)
        if callable(stats):
            self.run.log({"kind": "env-stats", "phase": phase, "seed": seed, "iteration": it, "env_steps": env_steps,
                          **combine_env_stats(stats())})

    def evaluate_group(self, phase: str, seed: int, learner: Any, it: int, env_steps: int, group: str) -> dict[str, Any]:
        """``run.eval_group_episodes`` mean-action episodes of ``group`` on distinct maps; logs ``eval-group`` rows.

        The scenarios and reset seeds (:func:`group_scenarios`) depend on the group and the
        episode count only, so every evaluation point, seed and method drives the same episodes;
        Meta-RL's policy drives each scenario after its inner step(s) on that scenario
        (:func:`~adaptdrive.learn.evaluate.adapted_params`). Returns the group's summary row.
        """
        from adaptdrive.learn.evaluate import adapted_params, evaluate_episodes, group_summary
        from adaptdrive.learn.policy import make_act_fn

        t0 = time.perf_counter()
        scenarios, reset = group_scenarios(self.taskset, group, self.cfg.run.eval_group_episodes)
        theta, phi = learner.params()
        adapted = phase == "meta-train"
        thetas = (adapted_params(learner.nets, theta, phi, self.sampler, scenarios, learner.inner,
                                 seed=derive_seed(seed, it, 31, GROUPS.index(group))) if adapted
                  else [theta] * len(scenarios))
        rows = evaluate_episodes(lambda ix: make_act_fn(learner.nets, [thetas[i] for i in ix], deterministic=True),
                                 self.sampler, scenarios, seed=reset)
        base = {"phase": phase, "seed": seed, "iteration": it, "env_steps": env_steps, "group": group, "adapted": adapted}
        for r in rows:
            self.run.log({"kind": "eval-group", **base, **r})
        summary = {"kind": "eval-group-summary", **base, **group_summary(rows), "eval_s": round(time.perf_counter() - t0, 2)}
        self.run.log(summary)
        self.say(f"{phase} seed {seed} @ {env_steps} steps, {group}: mean-action success {summary['success_rate']:.2f} "
                 f"[{summary['success_interval'][0]:.2f}, {summary['success_interval'][1]:.2f}] on {summary['maps']} maps")
        return summary

    def _learner(self, phase: str, seed: int) -> Any:
        nets = self.networks(seed)
        if phase == "meta-train":
            from adaptdrive.learn.meta import MetaLearner

            return MetaLearner(nets, self.cfg.inner, self.cfg.meta, device=self.device, seed=seed,
                               envs_per_task=self.cfg.sampler.envs_per_task, adapt=self.adapt_rule("meta"))
        from adaptdrive.learn.baselines import PretrainLearner

        return PretrainLearner(nets, self.cfg.inner, self.cfg.pretrain, device=self.device, seed=seed,
                               envs_per_task=self.cfg.sampler.envs_per_task, seen=self.taskset.seen)

    def _phase_limits(self, phase: str, budget_steps: int) -> tuple[int, int]:
        if phase == "meta-train":
            return self.cfg.meta.iterations, self.cfg.meta.meta_batch
        if not budget_steps:
            raise UserError("pretrain needs an env-step budget: set pretrain.env_step_budget or run compare")
        return 10**9, self.cfg.pretrain.tasks_per_iteration

    def _log_collapse(self, phase: str, seed: int, it: int, env_steps: int, check: dict[str, Any]) -> None:
        """A ``collapse`` row when a run becomes collapsed (or recovers), and a warning line (:mod:`adaptdrive.health`)."""
        self.run.log({"kind": "collapse", "phase": phase, "seed": seed, "iteration": it, "env_steps": env_steps,
                      **check})
        if check["collapsed"]:
            self._warn(f"{phase} seed {seed} collapsed at iteration {it} ({env_steps} env steps): {check['reason']}")
        else:
            self._warn(f"{phase} seed {seed} recovered from a collapse at iteration {it}: {check['reason']}")

    @staticmethod
    def _warn(text: str) -> None:
        """A warning line on stderr (shown even when quiet: a collapsed seed must not pass unseen)."""
        print(f"WARNING: {text}", file=sys.stderr, flush=True)

    def _log_iteration(self, phase: str, seed: int, it: int, env_steps: int, wall: float, stats: Any,
                       extra: dict[str, float] | None = None) -> None:
        row = {"kind": "iteration", "phase": phase, "seed": seed, "iteration": it, "env_steps": env_steps,
               "wall_s": round(wall, 3), **stats.as_dict(), **(extra or {})}
        self.run.log(row)
        for ep in stats.episodes:
            self.run.log({"kind": "episode", "phase": phase, "seed": seed, "iteration": it, "group": "seen",
                          **_episode_fields(ep)})

    def _keep_selected(self, phase: str, seed: int, learner: Any, it: int, env_steps: int, wall: float) -> None:
        """Early stopping on ``run.select_on``: the checkpoint of the best evaluation point so far, kept beside the last.

        The point at ``it`` is kept (``checkpoints/{phase}-seed{seed}-selected.pt``) when its success on the
        group beats every earlier point of this phase and seed (a tie keeps the earlier one). The earlier
        points are read from the metrics, which a resume truncates at its checkpoint, so a resumed run
        chooses among the points it still has, as an unbroken one would.
        """
        group = self.cfg.run.select_on
        if group == "none":
            return
        points = [r for r in self.run.rows() if r.get("kind") == "eval-group-summary" and r.get("phase") == phase
                  and r.get("seed") == seed and r.get("group") == group]
        now = [r for r in points if r.get("iteration") == it]
        if not now:
            return
        score = now[-1]["success_rate"]
        if any(r["success_rate"] >= score for r in points if r.get("iteration", -1) < it):
            return
        self._checkpoint(phase, seed, learner, it, env_steps, wall, tag="selected",
                         selected={"on": group, "success_rate": score})
        self.run.update_info(selected={**self.run.info().get("selected", {}),
                                       f"{phase}/seed{seed}": {"on": group, "iteration": it, "env_steps": env_steps,
                                                               "success_rate": score}})
        self.say(f"{phase} seed {seed} @ {env_steps} steps: kept as the checkpoint chosen on {group} "
                 f"(success {score:.2f})")

    def _checkpoint(self, phase: str, seed: int, learner: Any, it: int, env_steps: int, wall: float, tag: str = "",
                    **extra: Any) -> None:
        """The learner's checkpoint (``tag``: one kept beside the last, e.g. ``selected``; ``extra``: more entries)."""
        self.run.save_checkpoint(phase, seed, {"phase": phase, "seed": seed, "iteration": it, "env_steps": env_steps,
                                               "wall_s": wall, "learner": learner.state_dict(),
                                               "obs_shape": list(self.cfg.env.obs_shape),
                                               "config": self.cfg.to_dict(), **extra}, tag=tag)

    # ------------------------------------------------------------------ adaptation
    def adapt_tasks(self) -> Iterator[tuple[str, DrivingTask]]:
        """``(group, task)`` of every adaptation unit: ``adapt.groups`` in order, each cut to its task count.

        Raises:
            UserError: ``adapt.groups`` lists ``validation`` and the task set has no validation tasks.
        """
        for group in self.cfg.adapt.groups:
            n = self.cfg.adapt.tasks_per_group
            if group == "seen" and self.cfg.adapt.seen_tasks:
                n = self.cfg.adapt.seen_tasks
            tasks = self.taskset.group(group)
            if not tasks:
                raise UserError(f"adapt.groups lists {group!r} but task set {self.taskset.name!r} has no {group} "
                                f"tasks; add a '{group}:' list to the task file or drop it from adapt.groups")
            for task in tasks[: n or len(tasks)]:
                yield group, task

    def adapt(self, inits: dict[str, tuple[dict, dict]], seed: int, rules: dict[str, AdaptConfig] | None = None,
              opt_states: dict[str, tuple[dict, dict]] | None = None,
              tasks: Sequence[tuple[str, DrivingTask]] | None = None) -> dict[tuple[str, str, str], Any]:
        """Test-time adaptation of each initialisation on every (group, task); logs episode rows.

        Units (method, group, task) run as parallel streams, as many at once as the sampler has
        envs (:func:`adaptdrive.learn.adapt.adapt_streams`); a chunk of units is one stage for
        ``--resume`` (chunks are laid out from the full unit list, so a resumed run replays them).
        ``rules`` gives a method (any label of ``inits``) its rule (default :meth:`adapt_rule`);
        ``opt_states`` a checkpoint's Adam states, for rules with ``optimizer_state: checkpoint``;
        ``tasks`` (default: :meth:`adapt_tasks`) are the (group, task) pairs to adapt on.

        Returns:
            The :class:`~adaptdrive.learn.adapt.AdaptResult` of each unit this call ran, by
            (method, group, task name); units a resumed run had done are not in it.
        """
        from adaptdrive.learn.adapt import adapt_streams
        from adaptdrive.learn.rules import describe_rule

        nets = self.networks(seed)
        rule_of = {m: (rules or {}).get(m) or self.adapt_rule(m) for m in inits}
        units = [(m, g, t) for g, t in (self.adapt_tasks() if tasks is None else tasks) for m in inits]
        done: dict[tuple[str, str, str], Any] = {}
        width = max(1, min(len(units), int(getattr(self.sampler, "num_envs", 1))))
        for ci in range(0, len(units), width):
            chunk = units[ci: ci + width]
            stages = [f"adapt/{m}/seed{seed}/{g}/{t.name}" for m, g, t in chunk]
            if set(stages) <= self.run.done_stages():
                continue
            self.run.truncate_metrics(lambda r, ss=set(stages): _adapt_stage(r) not in ss)
            names = ", ".join(f"{m}:{t.name}" for m, _, t in chunk)
            bar = self.progress(self.cfg.adapt.steps, f"adapt {names}"[:60])
            t0 = time.perf_counter()

            def on_episode(i: int, rec: dict, chunk: list = chunk, bar: Any = bar) -> None:
                m, g, _ = chunk[i]
                self.run.log({"kind": "episode", "phase": "adapt", "method": m, "seed": seed, "group": g,
                              **_episode_fields(rec)})
                bar.set_postfix_str(f"{m} R {rec.get('reward', 0):.1f} ok {int(bool(rec.get('success')))}")

            def on_update(i: int, row: dict, bar: Any = bar) -> None:
                if i == 0:
                    bar.update(row["env_steps"] - bar.n)

            def on_eval(i: int, row: dict, chunk: list = chunk) -> None:
                m, g, _ = chunk[i]
                self.run.log({"kind": "adapt-eval", "phase": "adapt", "method": m, "seed": seed, "group": g, **row})

            evals = bool(self.cfg.adapt.eval_at or self.cfg.adapt.eval_steps)
            try:
                results = adapt_streams(nets, [inits[m] for m, _, _ in chunk], self.sampler, [t for _, _, t in chunk],
                                        self.cfg.inner, self.cfg.adapt, seed=derive_seed(seed, ci, 99),
                                        on_episode=on_episode, on_update=on_update, device=self.device,
                                        eval_sampler=self.eval_sampler if evals else None,
                                        on_eval=on_eval, rules=[rule_of[m] for m, _, _ in chunk],
                                        opt_states=[(opt_states or {}).get(m) for m, _, _ in chunk],
                                        eval_seed=derive_seed(seed, 53))  # the same maps for every rule and chunk
            except WorkerError as err:
                raise UserError(f"adaptation stopped ({names}): {err}; continue with --resume") from None
            finally:
                bar.close()
            for (m, g, task), res in zip(chunk, results, strict=True):
                self.run.log({"kind": "adapt-stream", "phase": "adapt", "method": m, "seed": seed, "group": g,
                              "task": task.name, "rule": describe_rule(rule_of[m], self.cfg.inner),
                              **_stream_summary(res)})
                done[(m, g, task.name)] = res
            self.run.add_compute("adapt", time.perf_counter() - t0, sum(r.env_steps for r in results))
            self.run.mark_done(*stages)
        return done

    def adapt_rule(self, method: str) -> AdaptConfig:
        """The test-time update rule of ``method``.

        ``adapt`` as configured, then for ``pre-ft`` the ``ppo`` rule, then
        ``adapt.method_rules[method]``, then the rule ``adapt.selection`` chose for it, unchanged
        (:meth:`~adaptdrive.config.AdaptConfig.for_method`). ``pre-adam`` (the v3 baseline) is
        the NN controller with Adam at Pre-RL's own step sizes (``adapt.finetune_lr`` /
        ``finetune_critic_lr`` where set).
        """
        a = self.cfg.adapt
        if method == "pre-adam":
            a = dataclasses.replace(a, optimizer="adam", lr=a.finetune_lr or self.cfg.pretrain.lr,
                                    critic_lr=a.finetune_critic_lr or self.cfg.pretrain.critic_lr)
        rule = a.for_method(method)
        chosen = self.selection().get(method)
        return rule if chosen is None else rule.with_rule(chosen, f"adapt.selection[{method}]")

    def selection(self) -> dict[str, dict[str, Any]]:
        """The rules ``adapt.selection`` (or this run's own selection stage) chose per method ({} without one); read once."""
        if self._selection is None:
            from adaptdrive.selection import read_selection

            path = self.cfg.adapt.selection or self.selection_path
            self._selection = read_selection(path) if path else {}
        return self._selection

    def select_rules(self, inits: dict[str, tuple[dict, dict]], grid: dict[str, dict[str, Any]],
                     seeds: Sequence[int], zero_shot: dict[tuple[str, str], float] | None = None,
                     opt_states: dict[str, tuple[dict, dict]] | None = None) -> dict[str, Any]:
        """Run every (method, grid rule) on the validation tasks, choose per method by success AUC, write the choice.

        The streams are labelled ``method@rule`` (:func:`adaptdrive.selection.cell`); every method
        gets the same grid, budget (``adapt.steps``), evaluation points (``adapt.eval_steps``) and
        seeds. Resumable like :meth:`adapt`. The choice goes to ``selection.json`` in the run
        directory (:func:`adaptdrive.selection.write_selection`).

        Args:
            inits: (theta, phi) per method.
            grid: rule keys per grid label.
            seeds: adaptation seeds.
            zero_shot: success at 0 env steps per (method, task), where ``adapt.eval_steps`` leaves 0 out.
            opt_states: a checkpoint's Adam states per method.

        Returns:
            The selection as written.

        Raises:
            UserError: ``adapt.groups`` is not ``[validation]`` or ``adapt.eval_steps`` is empty.
        """
        from adaptdrive import selection as sel
        from adaptdrive.report.load import load_rows

        if list(self.cfg.adapt.groups) != ["validation"]:
            raise UserError(f"a selection runs on the validation tasks only: adapt.groups is "
                            f"{self.cfg.adapt.groups}, set it to [validation]")
        if not self.cfg.adapt.eval_steps:
            raise UserError("a selection scores mean-action evaluations: set adapt.eval_steps (e.g. [1000, 2000, "
                            "5000, 10000])")
        labels = {sel.cell(m, r): (m, r) for r in grid for m in inits}
        rules = {lab: self.cfg.adapt.with_rule(grid[r], f"grid.{r}") for lab, (_, r) in labels.items()}
        for seed in seeds:
            self.adapt({lab: inits[m] for lab, (m, _) in labels.items()}, seed, rules=rules,
                       opt_states={lab: (opt_states or {})[m] for lab, (m, _) in labels.items()
                                   if m in (opt_states or {})})
        rows = load_rows(self.run.path)
        curves = sel.eval_curves(rows, upto=self.cfg.adapt.steps)
        route = sel.eval_curves(rows, upto=self.cfg.adapt.steps, metric="route_completion")
        scores = sel.score_grid(curves, list(inits), list(grid), zero_shot, route=route)
        chosen = sel.choose(scores, list(grid))
        tasks = [t.name for _, t in self.adapt_tasks()]
        budget = {"steps": self.cfg.adapt.steps, "eval_steps": list(self.cfg.adapt.eval_steps),
                  "eval_episodes": self.cfg.adapt.eval_episodes}
        full = {r: self.cfg.adapt.with_rule(grid[r]).rule_dict() for r in grid}
        path = sel.write_selection(self.run.path / "selection.json", grid=grid, rules=full, chosen=chosen, scores=scores,
                                   tasks=tasks, seeds=seeds, budget=budget,
                                   extra={"zero_shot": {f"{m}/{t}": v for (m, t), v in (zero_shot or {}).items()}})
        self.run.update_info(selection=str(path))
        return json.loads(path.read_text())

    # ------------------------------------------------------------------ the selection stage of compare
    def check_select(self) -> None:
        """``adapt.select`` against the task set, before any simulator starts.

        Raises:
            UserError: the task set has fewer validation tasks than ``adapt.select.tasks``.
        """
        sel = self.cfg.adapt.select
        if sel is None:
            return
        have = len(self.taskset.validation)
        if have < sel.tasks:
            raise UserError(f"adapt.select.tasks = {sel.tasks}: task set {self.taskset.name!r} has {have} validation "
                            f"task(s); the selection runs on validation tasks only (set adapt.select.tasks <= {have} "
                            "or add a 'validation:' group)")

    def selection_config(self) -> ExperimentConfig:
        """The config of the selection stage: validation tasks only, the ``adapt.select`` budget, no rule fixed."""
        sel = self.cfg.adapt.select
        assert sel is not None
        run = dataclasses.replace(self.cfg.run, root=str(self.run.path), name="select", tensorboard=False)
        return dataclasses.replace(self.cfg, adapt=selection_adapt(self.cfg.adapt), seeds=list(sel.seeds), run=run)

    def run_selection(self, inits: dict[str, tuple[dict, dict]], seed: int) -> Path:
        """Choose each method's rule on the validation tasks (``adapt.select``), in the child run ``<run>/select/``.

        Runs :meth:`select_rules` from ``inits`` (the first seed's trained checkpoints: one
        selection for every seed, cheaper than one per seed) with this run's samplers, in a run
        directory of its own, so its rows never mix with the evaluation rows the report reads.
        Resumable: a finished selection is read back, not rerun; a killed one continues its
        streams (:meth:`adapt`'s stages, in the child's progress.json). Records the path of
        ``selection.json`` in this run's run.json (``selection``); every later :meth:`adapt_rule`
        reads it unchanged.

        Returns:
            The path of ``selection.json``.
        """
        path = self.run.path / "select" / "selection.json"
        if "select" not in self.run.done_stages() or not path.is_file():
            sel = self.cfg.adapt.select
            assert sel is not None
            cfg = self.selection_config()
            folder = self.run.path / "select"
            if (folder / "run.json").is_file():
                run = RunDir.open(folder, tensorboard=False)
            else:
                if folder.exists():  # killed between creating it and writing its run.json: nothing to keep
                    import shutil

                    shutil.rmtree(folder)
                run = RunDir.create(folder, config_yaml=dump_config(cfg), command=f"select (child of {self.run.path})",
                                    seeds=list(sel.seeds), tensorboard=False)
            child = Experiment(cfg, run, quiet=self.quiet)
            child._sampler, child._eval_sampler = self.sampler, self.eval_sampler
            self.say(f"selection on {sel.tasks} validation task(s) x {len(sel.seeds)} seed(s), {len(sel.grid)} rules, "
                     f"from seed {seed}'s checkpoints: {run.path}")
            try:
                out = child.select_rules(inits, sel.grid, sel.seeds, opt_states=self._checkpoint_states(inits, seed))
                child.run.update_info(finished=True, trained_seed=seed)
                comp = (child.run.info().get("compute") or {}).get("adapt") or {}
            finally:
                child._sampler = child._eval_sampler = None
                child.close()
            info = self.run.info()
            info.setdefault("compute", {})["select"] = {"wall_s": comp.get("wall_s", 0.0),
                                                        "env_steps": comp.get("env_steps", 0)}
            self.run.update_info(compute=info["compute"])
            self.say("selection: " + ", ".join(f"{m} -> {c['label']}" for m, c in out["chosen"].items()))
            self.run.mark_done("select")
        self.run.update_info(selection=str(path), selection_trained_seed=seed)
        self.selection_path, self._selection = str(path), None
        return path

    def _checkpoint_states(self, inits: dict[str, tuple[dict, dict]], seed: int) -> dict[str, tuple[dict, dict]]:
        """The trained checkpoints' Adam states of ``inits``' methods, where a grid rule asks for them."""
        sel = self.cfg.adapt.select
        wanted = sel is not None and any(r.get("optimizer_state") == "checkpoint" for r in sel.grid.values())
        return self._opt_states(list(inits), seed, asks=lambda m: wanted)

    # ------------------------------------------------------------------ commands
    def compare(self) -> Path:
        """Meta-train, pretrain on the same env-step budget, random init; adapt each of ``adapt.methods``; report.

        With ``adapt.select``, the first seed's trained initialisations choose each method's rule on
        the validation tasks (:meth:`run_selection`) before any adaptation, and every seed adapts
        with those rules, frozen.
        """
        from adaptdrive.learn.baselines import random_init

        methods = self.cfg.adapt.methods
        self.check_select()
        if self.cfg.run.train_from:
            from adaptdrive.train_from import import_training

            import_training(self, self.cfg.run.train_from)
        for i, seed in enumerate(self.cfg.seeds):
            inits: dict[str, tuple[dict, dict]] = {}
            if "meta" in methods:
                theta_m, phi_m, steps = self.train("meta-train", seed)
                inits["meta"] = (theta_m, phi_m)
            else:
                steps = 0
            if set(PRE_METHODS) & set(methods):
                budget = self.cfg.pretrain.env_step_budget or steps
                if not budget:
                    raise UserError("adapt.methods has Pre-RL without Meta-RL: set pretrain.env_step_budget")
                theta_p, phi_p, _ = self.train("pretrain", seed, budget_steps=budget)
                inits.update({m: (theta_p, phi_p) for m in PRE_METHODS if m in methods})
            if "rand" in methods:
                inits["rand"] = random_init(self.networks(seed), seed)
            if self.cfg.adapt.select is not None and i == 0:
                self.run_selection({m: inits[m] for m in methods}, seed)
            self.adapt({m: inits[m] for m in methods}, seed, opt_states=self._opt_states(methods, seed))
        return self.finish()

    def _opt_states(self, methods: Sequence[str], seed: int,
                    asks: Callable[[str], bool] | None = None) -> dict[str, tuple[dict, dict]]:
        """The trained checkpoints' Adam states of the methods that ask for them (default: whose rule's ``optimizer_state`` is ``checkpoint``)."""
        if asks is None:
            asks = lambda m: self.adapt_rule(m).optimizer_state == "checkpoint"  # noqa: E731
        out = {}
        for m in methods:
            if m != "rand" and asks(m):
                state = checkpoint_opt_state(self.run.load_checkpoint("meta-train" if m == "meta" else "pretrain", seed))
                if state is not None:
                    out[m] = state
        return out

    def finish(self, methods: Sequence[str] | None = None) -> Path:
        """Write the report and mark the run finished; run.json records the rule of each adapted method (``methods``, default ``adapt.methods``)."""
        from adaptdrive.learn.rules import describe_rule
        from adaptdrive.report import build_report

        rules = {m: self.adapt_rule(m) for m in (self.cfg.adapt.methods if methods is None else methods)}
        try:
            described = {m: describe_rule(r, self.cfg.inner) for m, r in rules.items()}
        except ConfigError:  # a method this command did not adapt, whose rule is incomplete (a ppo rule's step sizes)
            described = {}
        # the finest batch of the methods' rules: the resolution of the report's curves
        sps = math.gcd(*[r.steps_per_update for r in rules.values()]) if rules else self.cfg.adapt.steps_per_update
        self.run.update_info(finished=True, adapt_steps=self.cfg.adapt.steps, steps_per_update=sps,
                             few_shot_updates=self.cfg.adapt.few_shot_updates, rules=described)
        return build_report(self.run.path)


def selection_adapt(adapt: AdaptConfig) -> AdaptConfig:
    """The adaptation settings of the selection stage of ``adapt.select``: validation tasks only, its budget, no rule fixed."""
    sel = adapt.select
    assert sel is not None
    return dataclasses.replace(adapt, groups=["validation"], tasks_per_group=sel.tasks, seen_tasks=0, steps=sel.steps,
                               eval_steps=list(sel.eval_steps), eval_at=[], eval_episodes=sel.eval_episodes,
                               selection=None, select=None, method_rules={})


def group_scenarios(taskset: TaskSet, group: str, episodes: int) -> tuple[list[DrivingTask], int]:
    """The evaluation episodes of a group: ``episodes`` scenarios on distinct maps, and their reset seed.

    A function of the group and the count only (:func:`adaptdrive.tasks.distinct_draws`), so every
    method, seed and evaluation point (and any other library's policy, benchmarks/generalization.py)
    is measured on the same episodes.
    """
    gi = GROUPS.index(group)
    return distinct_draws(taskset.group(group), episodes, derive_seed(29, gi)), derive_seed(37, gi)


def _postfix(stats: Any) -> str:
    d = stats.as_dict()
    keys = [k for k in ("meta/post_adapt_return", "train/return", "meta/pre_adapt_return") if k in d]
    parts = [f"{k.split('/')[-1]} {d[k]:.1f}" for k in keys[:2]]
    succ = [bool(e.get("success")) for e in stats.episodes]
    if succ:
        parts.append(f"success {np.mean(succ):.2f}")
    return " ".join(parts)


def _episode_fields(rec: dict) -> dict:
    out = dict(rec)
    if "episode_reward" in out and "reward" not in out:
        out["reward"] = out.pop("episode_reward")
    if "episode_length" in out and "length" not in out:
        out["length"] = out.pop("episode_length")
    return out


def _adapt_stage(row: dict) -> str | None:
    if row.get("phase") != "adapt":
        return None
    return f"adapt/{row.get('method')}/seed{row.get('seed')}/{row.get('group')}/{row.get('task')}"


# ---------------------------------------------------------------------------- run creation
def run_name(cfg: ExperimentConfig, command: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    tasks = Path(cfg.tasks).stem
    return cfg.run.name or f"{tasks}__{command}__{cfg.seed}__{stamp}"


def open_experiment(cfg: ExperimentConfig, command: str, *, resume: str | None = None,
                    quiet: bool = False) -> Experiment:
    """A new run directory for ``command``, or the one given to ``--resume``."""
    if cfg.run.train_from and command != "compare":
        raise ConfigError("run.train_from", cfg.run.train_from, f"only compare takes over another run's training and "
                          f"selection; {command} trains or adapts on its own (unset run.train_from)")
    if resume:
        run = RunDir.open(resume, tensorboard=cfg.run.tensorboard)
        info = run.info()
        if info.get("finished"):
            raise UserError(f"run {resume} has already finished; nothing to resume (its report is in "
                            f"{Path(resume) / 'report'})")
        if info.get("command", "").split(" ")[0] != command:
            raise UserError(f"run {resume} was started by {info.get('command')!r}, not {command!r}; "
                            f"resume it with the same command")
        from adaptdrive.config import load_config

        cfg = load_config(Path(resume) / "config.yaml")
    else:
        path = Path(cfg.run.root) / run_name(cfg, command)
        run = RunDir.create(path, config_yaml=dump_config(cfg), command=f"{command} ({command_line()})",
                            seeds=list(cfg.seeds), tensorboard=cfg.run.tensorboard)
    exp = Experiment(cfg, run, quiet=quiet)
    if not resume:  # what the suite was when this run began (run.train_from checks it)
        run.update_info(suite_digest=exp.taskset.digest())
    return exp


def checkpoint_config(checkpoint: str, cfg: ExperimentConfig,
                      explicit: tuple[str, ...] | list[str] = ()) -> tuple[ExperimentConfig, dict[str, Any]]:
    """``cfg`` with the network and observation settings, the discount and the time limit of ``checkpoint``.

    The networks and the observation (its history and time feature included) must match the
    checkpoint's, so they are always taken from it. The discount ``inner.gamma`` and the step limit's
    meaning ``env.time_limit`` are what the checkpoint's critic estimates (V at that gamma, zero or not
    after the limit), so a test-time rule that bootstraps from that critic uses them too, unless they
    are among the ``explicit`` keys (the ``--set`` overrides of the command line), which win.
    """
    import dataclasses

    from adaptdrive.schema import from_dict

    state = load_checkpoint_file(checkpoint)
    if state.get("phase") not in TRAIN_PHASES:
        raise UserError(f"checkpoint {checkpoint} has unknown phase {state.get('phase')!r}")
    saved = from_dict(ExperimentConfig, state["config"])
    env = dataclasses.replace(cfg.env, obs_size=saved.env.obs_size, frame_stack=saved.env.frame_stack,
                              observation=saved.env.observation, state_history=saved.env.state_history,
                              state_stack=saved.env.state_stack, time_feature=saved.env.time_feature)
    if "env.time_limit" not in explicit:  # what the critic's values mean at the limit, as the discount
        env = dataclasses.replace(env, time_limit=saved.env.time_limit)
    inner = cfg.inner
    if "inner.gamma" not in explicit:
        inner = dataclasses.replace(inner, gamma=saved.inner.gamma)
    return dataclasses.replace(cfg, model=saved.model, env=env, inner=inner), state


def override_keys(overrides: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """The dotted keys of ``KEY=VALUE`` overrides (``--set``), for :func:`checkpoint_config`'s ``explicit``."""
    return tuple(parse_override(item)[0] for item in overrides)


def _stream_summary(res: Any) -> dict[str, float]:
    """Updates, rejected updates and (with ``adapt.max_kl``) the trust region's work in one stream.

    ``rejected_fraction`` and ``no_step_fraction`` are over the update attempts (accepted +
    rejected); ``shrunk_fraction`` is over the trust-region updates (step scale < 1, no-step ones
    included). The report's test-time updates table averages them over streams. For the PPO rule,
    how far its updates moved the policy: ``mean_approx_kl`` (PPO's approximate KL to the batch's
    policy, mean over the minibatch steps, then over updates) and ``kl_stopped_fraction`` (updates
    whose epochs the KL early stop cut short).
    """
    attempts = max(1.0, float(res.updates + res.rejected))
    out = {"env_steps": float(res.env_steps), "updates": float(res.updates), "rejected": float(res.rejected),
           "no_step": float(res.no_step), "rejected_fraction": float(res.rejected) / attempts,
           "no_step_fraction": float(res.no_step) / attempts}
    for key, name in (("kl", "mean_kl"), ("step_scale", "mean_step_scale"), ("grad_norm", "mean_grad_norm"),
                      ("train/approx_kl", "mean_approx_kl"), ("train/kl_stopped", "kl_stopped_fraction")):
        vals = np.array([u[key] for u in res.updates_log if key in u], dtype=float)
        if vals.size:
            out[name] = float(vals.mean())
            if key == "step_scale":
                out["shrunk_fraction"] = float((vals < 1.0).mean())
    return out


def load_init(state: dict[str, Any] | None, nets: Any, seed: int) -> tuple[dict, dict, str]:
    """Initial (theta, phi) from a loaded checkpoint, or a random init (``state`` None); and the method."""
    from adaptdrive.schema import from_dict

    if state is None:
        from adaptdrive.learn.baselines import random_init

        theta, phi = random_init(nets, seed)
        return theta, phi, "rand"
    saved = from_dict(ExperimentConfig, state["config"])
    if state["phase"] == "meta-train":
        from adaptdrive.learn.meta import MetaLearner

        learner: Any = MetaLearner(nets, saved.inner, saved.meta, device="cpu", seed=seed,
                                   adapt=saved.adapt.for_method("meta"))
    else:
        from adaptdrive.learn.baselines import PretrainLearner

        learner = PretrainLearner(nets, saved.inner, saved.pretrain, device="cpu", seed=seed)
    learner.load_state_dict(state["learner"])
    theta, phi = learner.params()
    return theta, phi, "meta" if state["phase"] == "meta-train" else "pre"


def checkpoint_opt_state(state: dict[str, Any] | None) -> tuple[dict, dict] | None:
    """The (theta, phi) Adam states of a loaded checkpoint's learner (None without a checkpoint)."""
    if state is None:
        return None
    return state["learner"]["opt_theta"], state["learner"]["opt_phi"]


def evaluate(exp: Experiment, theta: dict, phi: dict, tasks: Sequence[tuple[str, DrivingTask]], episodes: int,
             seed: int, deterministic: bool = True) -> list[dict[str, Any]]:
    """No learning: success rate, reward and infractions of (theta) per task, ``episodes`` episodes each.

    The episodes of a task run side by side, one env each (:func:`adaptdrive.learn.evaluate.evaluate_act`),
    with the mean action or (``deterministic=False``) actions sampled from a generator seeded by ``seed``.
    """
    import torch

    from adaptdrive.learn.evaluate import evaluate_act, summarise
    from adaptdrive.learn.policy import make_act_fn

    nets = exp.networks(seed)
    rows = []
    for ti, (group, task) in enumerate(tasks):
        act = make_act_fn(nets, [theta] * episodes, deterministic=deterministic,
                          generator=torch.Generator().manual_seed(derive_seed(seed, ti, 1)))
        s = summarise(evaluate_act(act, exp.sampler, [task], seed=derive_seed(seed, ti, 0), episodes=episodes))
        rows.append({"task": task.name, "group": group, "episodes": int(s["episodes"]),
                     **{k: s[k] for k in ("success_rate", "reward", "collision_rate", "off_road_rate",
                                          "route_completion")}})
        exp.run.log({"kind": "eval", "seed": seed, **rows[-1]})
    return rows
