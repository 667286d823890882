"""Adaptation that adapts? Test-time rules chosen on validation tasks, then frozen, from fixed checkpoints.

From fixed checkpoints of Meta-RL and Pre-RL (``--meta``, ``--pre``) and a fixed random
initialisation (Rand-RL, ``--rand-seed``), in four resumable phases, each its own run directory
under ``--root`` (kill the script and start the same command again: it continues):

1. ``zero-shot``: every method's mean-action success on each task of the validation, unseen and
   seen groups used below, ``--episodes`` episodes per task (each its own env and reset seed);
   the success at 0 adaptation steps of every curve (the initialisation is the same for every
   rule and seed, so it is measured once).
2. ``select`` (:meth:`adaptdrive.experiment.Experiment.select_rules`): every method runs every
   rule of the grid (``--grid``, default :data:`adaptdrive.selection.DEFAULT_GRID`) for
   ``--select-steps`` env steps on ``--val-tasks`` validation tasks x ``--select-seeds`` seeds,
   with mean-action evaluations after ``EVAL_POINTS`` up to ``--select-steps``; per method the rule of highest success
   AUC wins and is written to ``select/selection.json``. No unseen or seen task takes part. The
   grid always holds ``none`` (no update, the initialisation driven unchanged; ``--without-none``
   leaves it out), so a learning rule is chosen only where it beats not adapting.
3. ``unseen``: the chosen rules, read from that file unchanged (``adapt.selection``), adapt for
   ``--steps`` env steps on ``--unseen-tasks`` unseen tasks x ``--seeds``, evaluated after
   0, 1k, 2k, 5k, 10k, 20k and 50k env steps.
4. ``seen`` (do no harm): the chosen rules for ``--seen-steps`` on ``--seen-tasks`` seen tasks.

Then the statistics (mean over (task, seed) pairs, 95 % t intervals): success per point, the gain
(adapted - zero-shot, paired per (task, seed)), the targets (best unseen gain >= +0.2 within 10k
steps with its interval above 0; no method's seen success down by more than 0.05 after 10k), and
a figure of the curves (success vs env steps, one panel per group, interval bands). Writes
``benchmarks/results/adaptation.json`` and ``adaptation.png`` (``adaptation_quick.*``).

    python benchmarks/adaptation.py --pre runs/zoo/pre-urban/checkpoints/pretrain-seed0.pt \\
        --meta runs/zoo/meta-urban/checkpoints/meta-train-seed0.pt          # the full run
    python benchmarks/adaptation.py --quick --pre PRE.pt --meta META.pt     # every part, minutes
    python benchmarks/adaptation.py --report-only --root runs/adaptation    # statistics + figure only

``--tasks`` takes another suite (e.g. the drawn-scenario suite) whose groups have the same names.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from _common import write_result  # noqa: E402

from adaptdrive import selection as sel  # noqa: E402
from adaptdrive.report.load import load_rows  # noqa: E402
from adaptdrive.report.stats import mean_ci  # noqa: E402

#: evaluation points of every phase, up to its budget (a 50k selection is scored on its 20k and 50k too)
EVAL_POINTS = [1000, 2000, 5000, 10000, 20000, 50000]
TARGET_STEPS = 10000
GAIN_TARGET, HARM_LIMIT = 0.2, 0.05
METHOD_ORDER = ("meta", "pre", "rand")
LABELS = {"meta": "Meta-RL", "pre": "Pre-RL", "rand": "Rand-RL"}
COLORS = {"meta": "#d62728", "pre": "#1f77b4", "rand": "#2ca02c"}
PHASES = ("zero-shot", "select", "unseen", "seen")
#: the do-not-adapt entry every grid gets (--without-none: not); 2,000-step batches share the grids' divisor of 250
NONE_LABEL, NONE_RULE = "none", {"rule": "none", "steps_per_update": 2000}
QUICK_GRID = {"nn-sgd250": sel.DEFAULT_GRID["nn-sgd250"],
              "ppo500": {**sel.DEFAULT_GRID["ppo2k-1e-4"], "steps_per_update": 500, "minibatches": 8}}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pre", default=None, help="Pre-RL checkpoint (pretrain-seed*.pt)")
    ap.add_argument("--meta", default=None, help="Meta-RL checkpoint (meta-train-seed*.pt)")
    ap.add_argument("--methods", nargs="+", default=None, choices=METHOD_ORDER,
                    help="methods (default: those with a checkpoint, and rand)")
    ap.add_argument("--rand-seed", type=int, default=0, help="seed of Rand-RL's fixed random init (default 0)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "learning.yaml"),
                    help="base config: env, sampler and the TD settings every rule uses (inner.*); the networks "
                         "come from the checkpoints (default configs/learning.yaml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override (repeatable)")
    ap.add_argument("--tasks", default=None, help="task suite or file (default: the config's, urban)")
    ap.add_argument("--grid", default=None, help="YAML {label: {rule keys}} (default: adaptdrive.selection.DEFAULT_GRID)")
    ap.add_argument("--without-none", action="store_true",
                    help=f"leave out the grid's do-not-adapt entry ({NONE_LABEL!r}: rule none, added to every grid "
                         "that has none, so a learning rule is chosen only where it beats not adapting)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="adaptation seeds (default 0 1 2)")
    ap.add_argument("--select-seeds", type=int, nargs="+", default=[0, 1], help="selection seeds (default 0 1)")
    ap.add_argument("--val-tasks", type=int, default=2, help="validation tasks in the selection (default 2)")
    ap.add_argument("--unseen-tasks", type=int, default=4, help="unseen tasks (default 4)")
    ap.add_argument("--seen-tasks", type=int, default=2, help="seen tasks of the do-no-harm check (default 2)")
    ap.add_argument("--select-steps", type=int, default=10000, help="adaptation env steps per selection stream")
    ap.add_argument("--steps", type=int, default=50000, help="adaptation env steps per unseen stream")
    ap.add_argument("--seen-steps", type=int, default=10000, help="adaptation env steps per seen stream")
    ap.add_argument("--episodes", type=int, default=20, help="mean-action episodes per evaluation point (>= 20)")
    ap.add_argument("--select-episodes", type=int, default=0,
                    help="mean-action episodes per selection point (default: --episodes)")
    ap.add_argument("--zero-shot-episodes", type=int, default=0,
                    help="mean-action episodes per task at 0 steps (default: --episodes; measured once per task, so "
                         "on a drawn suite episodes x seeds keeps point 0 as large as the later points)")
    ap.add_argument("--eval-scenarios", choices=["fixed", "fresh"], default="fixed",
                    help="fixed (default): each stream drives the same evaluation episodes at every point, 0 "
                         "included, on maps drawn once per (seed, task) and shared by every rule; fresh: new "
                         "episodes at every point and point 0 from the zero-shot phase (the runs until 2026-12-21)")
    ap.add_argument("--root", default=str(ROOT / "runs" / "adaptation"), help="run directories (default runs/adaptation)")
    ap.add_argument("--out", default=None, help="results JSON (default benchmarks/results/adaptation[_quick].json)")
    ap.add_argument("--quick", action="store_true", help="every part at toy scale (a few minutes)")
    ap.add_argument("--report-only", action="store_true", help="no running: statistics and figure from --root")
    ap.add_argument("--phases", nargs="+", default=list(PHASES), choices=PHASES,
                    help="phases to run (default all; each needs the ones before it done)")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.select_seeds = [0], [0]
        args.val_tasks = args.unseen_tasks = args.seen_tasks = 1
        args.select_steps = args.steps = args.seen_steps = 1000
        args.episodes = min(args.episodes, 2)
        args.select_episodes = min(args.select_episodes, 2)
        args.zero_shot_episodes = min(args.zero_shot_episodes, 2)
        if args.root == str(ROOT / "runs" / "adaptation"):
            args.root = str(ROOT / "runs" / "adaptation-quick")
    return args


def points(upto: int, quick: bool) -> list[int]:
    """Evaluation points in env steps up to ``upto`` (0 is added by :func:`phase_config` where it belongs)."""
    if quick:
        return [500, 1000]
    return [p for p in EVAL_POINTS if p <= upto]


# ---------------------------------------------------------------------------- setup
def base_config(args: argparse.Namespace) -> Any:
    """The config every phase starts from: --config, --set, --tasks; networks and observation from the checkpoints."""
    from adaptdrive.config import load_config
    from adaptdrive.errors import UserError
    from adaptdrive.experiment import checkpoint_config, override_keys

    # the workers act themselves (sampler.inference: worker): no pipe round trip per step
    over = ["sampler.inference=worker", *args.overrides] + ([f"tasks={args.tasks}"] if args.tasks else [])
    cfg = load_config(args.config, over)
    ckpts = [c for c in (args.pre, args.meta) if c]
    if not ckpts:
        raise UserError("give at least one checkpoint (--pre and/or --meta)")
    # the discount follows the checkpoint (its critic's), unless --set inner.gamma=... names one for all
    explicit = override_keys(args.overrides)
    cfg, _ = checkpoint_config(ckpts[0], cfg, explicit)
    for other in ckpts[1:]:
        c2, _ = checkpoint_config(other, cfg, explicit)
        if c2.inner.gamma != cfg.inner.gamma:
            raise UserError(f"inner.gamma: checkpoints {ckpts[0]} and {other} were trained at gamma {cfg.inner.gamma} "
                            f"and {c2.inner.gamma}; the benchmark adapts every method at one discount: choose it "
                            "with --set inner.gamma=VALUE")
        arch = ("channels", "hidden", "mlp_hidden", "shared_encoder", "min_log_std")
        if any(getattr(c2.model, k) != getattr(cfg.model, k) for k in arch) or c2.env.obs_shape != cfg.env.obs_shape:
            raise UserError(f"checkpoints {ckpts[0]} and {other} have different networks or observations; the "
                            "benchmark adapts every method with the same networks")
    return cfg


def initialisations(args: argparse.Namespace, cfg: Any) -> tuple[dict[str, tuple[dict, dict]], dict[str, tuple]]:
    """(theta, phi) per method and the checkpoints' Adam states (for ``optimizer_state: checkpoint`` rules)."""
    from adaptdrive.experiment import checkpoint_opt_state, load_init
    from adaptdrive.learn.baselines import random_init
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.rundir import load_checkpoint_file

    nets = build_networks(cfg.env.obs_shape, cfg.model, seed=0)
    inits, opts = {}, {}
    for m in methods_of(args):
        if m == "rand":
            inits[m] = random_init(nets, args.rand_seed)
            continue
        state = load_checkpoint_file(args.meta if m == "meta" else args.pre)
        theta, phi, _ = load_init(state, nets, 0)
        inits[m] = (theta, phi)
        opts[m] = checkpoint_opt_state(state)
    return inits, opts


def methods_of(args: argparse.Namespace) -> list[str]:
    if args.methods:
        return [m for m in METHOD_ORDER if m in args.methods]
    return [m for m in METHOD_ORDER if m == "rand" or getattr(args, m)]


class Pool:
    """One pair of samplers (the streams' envs, the evaluations' envs) shared by every phase: workers start once.

    Every collection of a phase is seeded, so sharing the envs changes no result.
    """

    def __init__(self) -> None:
        self.sampler: Any = None
        self.eval_sampler: Any = None

    def open(self, root: Path, name: str, cfg: Any) -> Any:
        """The run directory of one phase: created, or opened to continue (its own saved config then wins)."""
        from adaptdrive.experiment import open_experiment

        path = root / name
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, root=str(root), name=name, tensorboard=False))
        resume = str(path) if (path / "run.json").exists() else None
        exp = open_experiment(cfg, f"adaptation-{name}", resume=resume, quiet=True)
        if self.sampler is None:
            self.sampler, self.eval_sampler = exp.sampler, exp.eval_sampler
        exp._sampler, exp._eval_sampler = self.sampler, self.eval_sampler
        return exp

    @staticmethod
    def release(exp: Any) -> None:
        """Close a phase's run directory, not the shared samplers."""
        exp._sampler = exp._eval_sampler = None
        exp.close()

    def close(self) -> None:
        for s in (self.sampler, self.eval_sampler):
            if s is not None:
                s.close()
        self.sampler = self.eval_sampler = None


def finished(root: Path, name: str) -> bool:
    p = root / name / "run.json"
    return p.exists() and bool(json.loads(p.read_text()).get("finished"))


def phase_config(cfg: Any, group: str, n_tasks: int, steps: int, pts: list[int], episodes: int,
                 selection: str | None = None, scenarios: str = "fixed") -> Any:
    """A phase's config: its group, budget, points and evaluation scenarios.

    With fixed evaluation scenarios (``--eval-scenarios fixed``) every stream is also evaluated at 0 on
    its own scenarios, so each point's gain is paired episode by episode with the same maps at 0;
    with fresh ones point 0 comes from the zero-shot phase (once per task, other maps).
    """
    pts = [0, *pts] if scenarios == "fixed" else pts
    a = dataclasses.replace(cfg.adapt, groups=[group], tasks_per_group=n_tasks, seen_tasks=0, steps=steps,
                            eval_steps=pts, eval_at=[], eval_episodes=episodes, selection=selection, method_rules={},
                            eval_scenarios=scenarios)
    return dataclasses.replace(cfg, adapt=a)


# ---------------------------------------------------------------------------- phases
def zero_shot(args: argparse.Namespace, cfg: Any, inits: dict, groups: dict[str, int],
              pool: Pool) -> dict[tuple[str, str], float]:
    """Phase 1: mean-action success per (method, task), ``--episodes`` episodes, cached in zero-shot/zero_shot.jsonl."""
    from adaptdrive.experiment import derive_seed, evaluate

    root = Path(args.root)
    cache = root / "zero-shot" / "zero_shot.jsonl"
    done = {(r["method"], r["task"]): r for r in _read_jsonl(cache)}
    exp = None
    try:
        for g, n in groups.items():
            for ti, task in enumerate(_group_tasks(cfg, g, n)):
                for m, (theta, phi) in inits.items():
                    if (m, task.name) in done:
                        continue
                    if exp is None:
                        exp = pool.open(root, "zero-shot", cfg)
                    t0 = time.perf_counter()
                    row = evaluate(exp, theta, phi, [(g, task)], args.zero_shot_episodes or args.episodes,
                                   derive_seed(ti, 5, 0))[0]
                    row.update(method=m, wall_s=round(time.perf_counter() - t0, 1))
                    with cache.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                    done[(m, task.name)] = row
                    print(f"zero-shot {m} {g} {task.name}: success {row['success_rate']:.2f} ({row['wall_s']} s)",
                          flush=True)
    finally:
        if exp is not None:
            pool.release(exp)
    return {k: float(v["success_rate"]) for k, v in done.items()}


def run_selection(args: argparse.Namespace, cfg: Any, inits: dict, opts: dict, grid: dict,
                  zero: dict, pool: Pool) -> dict[str, Any]:
    """Phase 2: the grid on the validation tasks; returns selection.json's content."""
    root = Path(args.root)
    path = root / "select" / "selection.json"
    if finished(root, "select") and path.exists():
        return json.loads(path.read_text())
    pcfg = phase_config(cfg, "validation", args.val_tasks, args.select_steps,
                        points(args.select_steps, args.quick), args.select_episodes or args.episodes,
                        scenarios=args.eval_scenarios)
    exp = pool.open(root, "select", pcfg)
    try:
        t0 = time.perf_counter()
        out = exp.select_rules(inits, grid, args.select_seeds, zero_shot=zero,
                               opt_states={m: s for m, s in opts.items() if s is not None})
        exp.run.update_info(finished=True)
        print(f"selection ({time.perf_counter() - t0:.0f} s): "
              + ", ".join(f"{m} -> {c['label']}" for m, c in out["chosen"].items()), flush=True)
    finally:
        pool.release(exp)
    return out


def run_evaluation(args: argparse.Namespace, cfg: Any, inits: dict, opts: dict, name: str, group: str,
                   n_tasks: int, steps: int, pool: Pool) -> None:
    """Phases 3-4: the chosen rules (read from selection.json unchanged) on ``group``."""
    root = Path(args.root)
    if finished(root, name):
        return
    pcfg = phase_config(cfg, group, n_tasks, steps, points(steps, args.quick), args.episodes,
                        selection=str(root / "select" / "selection.json"), scenarios=args.eval_scenarios)
    exp = pool.open(root, name, pcfg)
    try:
        t0 = time.perf_counter()
        for seed in args.seeds:
            exp.adapt(inits, seed, opt_states={m: s for m, s in opts.items() if s is not None})
        exp.run.update_info(finished=True)
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        pool.release(exp)


def _group_tasks(cfg: Any, group: str, n: int) -> list[Any]:
    from adaptdrive.tasks import load_taskset

    tasks = load_taskset(cfg.tasks).group(group)
    return tasks[: n or len(tasks)]


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by a kill: that cell is evaluated again
    return out


# ---------------------------------------------------------------------------- statistics
def curves_of(rows: list[dict], group: str, zero: dict[tuple[str, str], dict[str, float]], methods: list[str],
              by_rule: bool = False) -> dict[str, dict[str, Any]]:
    """Per method (or ``method@rule``): success, route completion and gain per point over (task, seed) pairs, 95 % CIs.

    Point 0 is the streams' own evaluation at 0 where they have one (fixed scenarios: the gain is
    then paired on the same episodes); else ``zero[(method, task)]``, the zero-shot phase's
    ``success_rate`` and ``route_completion``.
    """
    curves = sel.eval_curves(rows)
    route = sel.eval_curves(rows, metric="route_completion")
    out: dict[str, dict[str, Any]] = {}
    labels = sorted({k[0] for k in curves}) if by_rule else methods
    for name in labels:
        m = sel.split_cell(name)[0]
        keys = [k for k in curves if k[1] == group and (k[0] == name if by_rule else sel.split_cell(k[0])[0] == m)]
        if not keys:
            continue
        pts = sorted({0} | {p for k in keys for p in curves[k]})
        z = {k: ({"success_rate": curves[k][0], "route_completion": route[k][0]} if 0 in curves[k]
                 else zero.get((m, k[2]), {})) for k in keys}
        succ = {p: [z[k].get("success_rate", math.nan) if p == 0 else curves[k].get(p, math.nan) for k in keys]
                for p in pts}
        rc = {p: [z[k].get("route_completion", math.nan) if p == 0 else route[k].get(p, math.nan) for k in keys]
              for p in pts}
        z0 = [z[k].get("success_rate", math.nan) for k in keys]
        out[name] = {"points": pts,
                     "success": {str(p): mean_ci(v, (0.0, 1.0)) for p, v in succ.items()},
                     "route_completion": {str(p): mean_ci(v, (0.0, 1.0)) for p, v in rc.items()},
                     "gain": {str(p): mean_ci([a - b for a, b in zip(v, z0, strict=True)]) for p, v in succ.items()},
                     "success_auc": mean_ci([sel.success_auc({p: succ[p][i] for p in pts}) for i in range(len(keys))]),
                     "pairs": sorted(f"{k[2]}/{k[3]}" for k in keys),
                     "per_task": per_task(keys, pts, succ)}
    return out


def per_task(keys: list[tuple], pts: list[int], succ: dict[int, list[float]]) -> dict[str, dict[str, float]]:
    """Per task (condition): its mean success over seeds at each point, to see which conditions adapt."""
    out: dict[str, dict[str, float]] = {}
    for task in sorted({k[2] for k in keys}):
        idx = [i for i, k in enumerate(keys) if k[2] == task]
        out[task] = {str(p): round(float(np.nanmean([succ[p][i] for i in idx])), 4) for p in pts}
    return out


def targets(stats: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The issue's two targets, decided from the unseen and seen statistics."""
    out: dict[str, Any] = {}
    unseen = stats.get("unseen", {})
    best = None
    for m, s in unseen.items():
        g = _within(s["gain"], TARGET_STEPS)
        if g is not None and (best is None or g["mean"] > best[1]["mean"]):
            best = (m, g)
    if best is not None:
        m, g = best
        out["unseen_gain"] = {"method": m, "gain": g, "target": GAIN_TARGET,
                              "met": bool(g["mean"] >= GAIN_TARGET and math.isfinite(g["lo"]) and g["lo"] > 0)}
    seen = stats.get("seen", {})
    harm = {m: _within(s["gain"], TARGET_STEPS) for m, s in seen.items()}
    if harm:
        out["do_no_harm"] = {"gain_after_10k": harm, "limit": -HARM_LIMIT,
                             "met": all(g is not None and g["mean"] >= -HARM_LIMIT for g in harm.values())}
    return out


def _within(gain: dict[str, Any], upto: int) -> dict[str, Any] | None:
    """The gain at the largest point <= ``upto`` (the target is 'within 10k steps': the 10k point)."""
    keys = [int(k) for k in gain if 0 < int(k) <= upto]
    return gain[str(max(keys))] if keys else None


def figure(stats: dict[str, dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [g for g in ("validation", "unseen", "seen") if g in stats]
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 3.8), squeeze=False)
    for ax, g in zip(axes[0], groups, strict=True):
        for m, s in stats[g].items():
            xs = np.array(s["points"], dtype=float)
            ys = np.array([s["success"][str(p)]["mean"] for p in s["points"]])
            lo = np.array([s["success"][str(p)]["lo"] for p in s["points"]])
            hi = np.array([s["success"][str(p)]["hi"] for p in s["points"]])
            ax.plot(xs, ys, "o-", color=COLORS.get(m), label=f"{LABELS.get(m, m)} ({s.get('rule', '?')})")
            ok = np.isfinite(lo) & np.isfinite(hi)
            if ok.any():
                ax.fill_between(xs[ok], lo[ok], hi[ok], color=COLORS.get(m), alpha=0.18, linewidth=0)
        ax.set_title(f"{g} ({len(next(iter(stats[g].values()))['pairs'])} task-seed pairs)")
        ax.set_xlabel("adaptation env steps")
        ax.set_ylabel("mean-action success")
        ax.set_ylim(-0.03, 1.03)
        ax.set_xscale("symlog", linthresh=min(p for s in stats[g].values() for p in s["points"] if p > 0))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def grid_figure(grid_stats: dict[str, dict[str, Any]], path: Path) -> None:
    """The selection's grid on the validation tasks: success and route completion per rule, one column per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in METHOD_ORDER if any(sel.split_cell(k)[0] == m for k in grid_stats)]
    fig, axes = plt.subplots(2, len(methods), figsize=(5 * len(methods), 6.4), squeeze=False)
    for col, m in enumerate(methods):
        for row, metric in enumerate(("success", "route_completion")):
            ax = axes[row][col]
            for label, s in grid_stats.items():
                if sel.split_cell(label)[0] != m:
                    continue
                xs = np.array(s["points"], dtype=float)
                ax.plot(xs, [s[metric][str(p)]["mean"] for p in s["points"]], "o-", label=sel.split_cell(label)[1])
            ax.set_title(f"{LABELS.get(m, m)}: {metric.replace('_', ' ')}", fontsize=9)
            ax.set_xlabel("adaptation env steps")
            ax.set_ylim(-0.03, 1.03)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle("selection grid on the validation tasks (mean over task-seed pairs)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def summarise(args: argparse.Namespace, grid: dict, wall: dict[str, float]) -> dict[str, Any]:
    root = Path(args.root)
    zero = {(r["method"], r["task"]): r for r in _read_jsonl(root / "zero-shot" / "zero_shot.jsonl")}
    selection = json.loads((root / "select" / "selection.json").read_text()) \
        if (root / "select" / "selection.json").exists() else {}
    chosen = {m: c["label"] for m, c in selection.get("chosen", {}).items()}
    methods = [m for m in METHOD_ORDER if m in chosen or any(k[0] == m for k in zero)]
    stats: dict[str, dict[str, Any]] = {}
    grid_stats: dict[str, Any] = {}
    if (root / "select" / "metrics.jsonl").exists():
        all_rows = load_rows(root / "select")
        rows = [r for r in all_rows
                if sel.split_cell(str(r.get("method")))[1] == chosen.get(sel.split_cell(str(r.get("method")))[0])]
        stats["validation"] = curves_of(rows, "validation", zero, methods)
        grid_stats = curves_of(all_rows, "validation", zero, methods, by_rule=True)
    for name, group in (("unseen", "unseen"), ("seen", "seen")):
        if (root / name / "metrics.jsonl").exists():
            stats[group] = curves_of(load_rows(root / name), group, zero, methods)
    for g in stats.values():
        for m, s in g.items():
            s["rule"] = chosen.get(m)
    phases = {}
    for name in PHASES:
        info = root / name / "run.json"
        if info.exists():
            d = json.loads(info.read_text())
            phases[name] = {k: d.get(k) for k in ("command", "date", "git_commit", "compute", "finished")}
    return {"root": str(root), "quick": args.quick, "grid": grid, "selection": selection, "zero_shot":
            {f"{m}/{t}": v for (m, t), v in sorted(zero.items())}, "stats": stats, "grid_stats": grid_stats,
            "targets": targets(stats), "phases": phases,
            "wall_s": wall, "settings": {k: getattr(args, k) for k in (
                "seeds", "select_seeds", "val_tasks", "unseen_tasks", "seen_tasks", "select_steps", "steps",
                "seen_steps", "episodes", "select_episodes", "zero_shot_episodes", "pre", "meta", "rand_seed", "config", "tasks")}}


def run_phases(args: argparse.Namespace, cfg: Any, inits: dict, opts: dict, grid: dict, pool: Pool,
               wall: dict[str, float]) -> None:
    """The phases named in ``--phases``, in order; wall seconds of each into ``wall``."""
    t0 = time.perf_counter()
    groups = {g: n for g, n, phase in (("validation", args.val_tasks, "select"), ("unseen", args.unseen_tasks, "unseen"),
                                       ("seen", args.seen_tasks, "seen")) if phase in args.phases}
    zero = zero_shot(args, cfg, inits, groups, pool) if "zero-shot" in args.phases else {}
    wall["zero_shot"] = time.perf_counter() - t0
    if "select" in args.phases:
        t0 = time.perf_counter()
        run_selection(args, cfg, inits, opts, grid, zero, pool)
        wall["select"] = time.perf_counter() - t0
    for name, n, steps in (("unseen", args.unseen_tasks, args.steps), ("seen", args.seen_tasks, args.seen_steps)):
        if name in args.phases:
            t0 = time.perf_counter()
            run_evaluation(args, cfg, inits, opts, name, name, n, steps, pool)
            wall[name] = time.perf_counter() - t0


def with_none(grid: dict[str, Any], without: bool = False) -> dict[str, Any]:
    """``grid`` with the do-not-adapt entry last (:data:`NONE_LABEL`), unless it has a ``none`` rule or ``without``.

    Not adapting is the baseline every rule must beat on the validation tasks (do no harm): with it
    in the grid the selection can choose it, and the frozen evaluation then drives the initialisation
    unchanged, so its gain is 0 by construction and no harmful rule is shipped by default.
    """
    if without or any(dict(keys).get("rule") == "none" for keys in grid.values()):
        return dict(grid)
    return {**grid, NONE_LABEL: dict(NONE_RULE)}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    grid = yaml.safe_load(Path(args.grid).read_text()) if args.grid else (QUICK_GRID if args.quick else
                                                                         sel.DEFAULT_GRID)
    grid = with_none(grid, args.without_none)
    wall: dict[str, float] = {}
    if not args.report_only:
        import torch

        torch.set_num_threads(1)
        cfg = base_config(args)
        inits, opts = initialisations(args, cfg)
        pool = Pool()
        try:
            run_phases(args, cfg, inits, opts, grid, pool, wall)
        finally:
            pool.close()
    data = summarise(args, grid, wall)
    stem = "adaptation_quick" if args.quick else "adaptation"
    out = write_result(stem, data, args.out)
    fig = out.with_suffix(".png")
    if data["stats"]:
        figure(data["stats"], fig, f"test-time adaptation, chosen rules ({Path(args.root).name})")
    if data["grid_stats"]:
        grid_figure(data["grid_stats"], out.with_name(out.stem + "_grid.png"))
    print(f"wrote {out}" + (f" and {fig}" if data["stats"] else ""))
    for g, by in data["stats"].items():
        for m, s in by.items():
            last = str(s["points"][-1])
            print(f"  {g:10s} {m:5s} rule {s['rule']}: success {s['success']['0']['mean']:.2f} -> "
                  f"{s['success'][last]['mean']:.2f} at {last}; gain {s['gain'][last]['mean']:+.2f} "
                  f"[{s['gain'][last]['lo']:+.2f}, {s['gain'][last]['hi']:+.2f}]; route "
                  f"{s['route_completion']['0']['mean']:.2f} -> {s['route_completion'][last]['mean']:.2f}")
    print("targets:", json.dumps(data["targets"], default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
