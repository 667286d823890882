"""Does the CNN learn as well on adaptdrive's raster as on MetaDrive's? Pre-RL on both, side by side.

Issue 15 makes adaptdrive's top-down raster (``env.raster: adaptdrive``, numpy + OpenCV) the
default once it is faster (``benchmarks/env_speed.py``: about 2x) *and learns at least as well*.
This runs the learning benchmark's CNN method (``pre-cnn``: Pre-RL on the 64 px top-down view, the
overrides of :data:`learning.OVERRIDES`) twice, once per renderer, with the same seed, tasks,
reward and env-step budget, at the same time (so that both see the same machine), and evaluates
both the same way (one mean-action episode per seen task every ``--eval-every`` env steps).

    python benchmarks/raster_learning.py                    # 102,400 env steps each (~70 min on 2 cores)
    python benchmarks/raster_learning.py --seed 1           # another seed (its own runs and JSON)
    python benchmarks/raster_learning.py --report-only      # JSON from the runs so far

The runs live in ``--root`` (default ``runs/raster-learning``) and resume where they stopped.
When both runs are done, each final policy is also evaluated on the other renderer's view
(``--cross-eval``). Writes ``benchmarks/results/raster_learning.json`` (``_seed{N}`` for other
seeds). One seed per renderer and invocation: a difference of one or two of the 8 episodes of an
evaluation is within what one seed shows from one evaluation to the next (the JSON gives every
evaluation).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_result  # noqa: E402
from learning import CONFIG, OVERRIDES, ROOT, _steps_per_iteration, curves  # noqa: E402

RASTERS = ("adaptdrive", "metadrive")
#: Fixed before the runs: one seed each, so "at least as well" is read within what one evaluation
#: of 8 episodes resolves (one episode = 0.125).
RULE = ("adaptdrive's raster learns at least as well when its mean mean-action success over the evaluations is at "
        "least MetaDrive's minus 1/8 (one episode of an evaluation) and its mean route completion at least "
        "MetaDrive's minus 0.05")


def run_name(raster: str, seed: int) -> str:
    """The run directory's name of one renderer and seed."""
    return f"pre-cnn-{raster}" + (f"-seed{seed}" if seed else "")


def finished(run_dir: Path, seed: int) -> bool:
    """Whether the run's pretraining stage is done (its progress file says so)."""
    prog = run_dir / "progress.json"
    return prog.exists() and f"pretrain/seed{seed}" in json.loads(prog.read_text())


def command(raster: str, root: Path, budget: int, eval_every: int, seed: int) -> list[str]:
    """``adaptdrive pretrain`` for one renderer (a resume when its run exists)."""
    name = run_name(raster, seed)
    run_dir = root / name
    if (run_dir / "run.json").exists():
        return [sys.executable, "-m", "adaptdrive.cli", "pretrain", "--resume", str(run_dir)]
    per_iter = _steps_per_iteration("pre-cnn", "pretrain")
    sets = [*OVERRIDES["pre-cnn"], f"env.raster={raster}", f"pretrain.env_step_budget={budget}",
            f"run.eval_every={max(1, eval_every // per_iter)}", f"run.root={root}", f"run.name={name}", f"seed={seed}"]
    return [sys.executable, "-m", "adaptdrive.cli", "pretrain", "--config", str(CONFIG)] + \
        [x for s in sets for x in ("--set", s)]


def cross_eval(root: Path, seed: int, episodes: int) -> dict[str, dict[str, Any]]:
    """Each run's final policy evaluated on both renderers' views (mean action, the seen tasks).

    If the policy trained on one renderer drives as well on the other's frames, the two views are
    the same to the CNN, and a gap between the learning curves is the run-to-run spread of one seed
    (the two runs see slightly different pixels from the first step on, so their trajectories part).
    """
    from adaptdrive.config import load_config
    from adaptdrive.experiment import checkpoint_config, evaluate, load_init, open_experiment

    out: dict[str, dict[str, Any]] = {}
    for trained in RASTERS:
        run_dir = root / run_name(trained, seed)
        ckpt = run_dir / "checkpoints" / f"pretrain-seed{seed}.pt"
        for shown in RASTERS:
            cfg = load_config(str(run_dir / "config.yaml"),
                              [f"env.raster={shown}", f"run.root={root / 'cross-eval'}",
                               f"run.name={run_name(trained, seed)}-on-{shown}"])
            cfg, state = checkpoint_config(str(ckpt), cfg)
            exp = open_experiment(cfg, "evaluate", quiet=True)
            try:
                theta, phi, _ = load_init(state, exp.networks(cfg.seed), cfg.seed)
                rows = evaluate(exp, theta, phi, [("seen", t) for t in exp.taskset.group("seen")], episodes, cfg.seed)
            finally:
                exp.close()
            n = sum(r["episodes"] for r in rows)
            cell = {"episodes": n, **{k: round(sum(r[k] * r["episodes"] for r in rows) / n, 4)
                                      for k in ("success_rate", "route_completion", "reward", "off_road_rate",
                                                "collision_rate")}, "tasks": rows}
            out[f"trained_{trained}_shown_{shown}"] = cell
            print(f"trained on {trained:10s} shown {shown:10s}: success {cell['success_rate']:.3f}"
                  f" route {cell['route_completion']:.3f}", flush=True)
    return out


def summary(curve: dict[str, list]) -> dict[str, Any]:
    """Means over the evaluations of one run (every evaluation weighs the same)."""
    out: dict[str, Any] = {"evaluations": len(curve["env_steps"])}
    for k in ("success_rate", "route_completion", "reward", "off_road_rate", "collision_rate"):
        vals = [v for v in curve[k] if v is not None]
        out[f"mean_{k}"] = round(sum(vals) / len(vals), 4) if vals else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=int, default=102_400, help="env steps per renderer (fixed when a run starts)")
    ap.add_argument("--eval-every", type=int, default=12_800, help="env steps between evaluations")
    ap.add_argument("--seed", type=int, default=0, help="seed of both runs (its own run directories and JSON)")
    ap.add_argument("--root", default=str(ROOT / "runs" / "raster-learning"))
    ap.add_argument("--report-only", action="store_true", help="no training: the JSON from the runs so far")
    ap.add_argument("--cross-eval", type=int, default=1, metavar="EPISODES",
                    help="when both runs are done, evaluate each final policy on both renderers, EPISODES per "
                         "seen task (0: skip)")
    args = ap.parse_args()
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    wall = None
    if not args.report_only:
        t0 = time.time()
        todo = [r for r in RASTERS if not finished(root / run_name(r, args.seed), args.seed)]
        procs = [subprocess.Popen(command(r, root, args.budget, args.eval_every, args.seed), cwd=ROOT) for r in todo]
        codes = [p.wait() for p in procs]
        wall = round(time.time() - t0, 1)
        if any(codes):
            print(f"a run failed (exit codes {codes}); start the same command again to resume", file=sys.stderr)
            return 1
    runs = {r: curves(root, run_name(r, args.seed)) for r in RASTERS}
    data: dict[str, Any] = {
        "budget_env_steps": args.budget, "eval_every_env_steps": args.eval_every,
        "config": str(CONFIG.relative_to(ROOT)), "overrides": OVERRIDES["pre-cnn"], "root": str(root),
        "this_invocation_wall_s": wall, "seed": args.seed, "concurrent": True,
        "runs": {r: {**c, **({"summary": summary(c["curve"])} if c.get("curve") else {})} for r, c in runs.items()}}
    done = {r: c["summary"] for r, c in data["runs"].items() if c.get("summary")}
    if len(done) == 2:
        a, m = done["adaptdrive"], done["metadrive"]
        data["comparison"] = {
            "rule": RULE,
            "success_difference": round(a["mean_success_rate"] - m["mean_success_rate"], 4),
            "route_completion_difference": round(a["mean_route_completion"] - m["mean_route_completion"], 4),
            "reward_difference": round(a["mean_reward"] - m["mean_reward"], 2),
            "adaptdrive_learns_at_least_as_well": bool(a["mean_success_rate"] >= m["mean_success_rate"] - 1 / 8
                                                       and a["mean_route_completion"] >= m["mean_route_completion"] - 0.05),
        }
    if len(done) == 2 and args.cross_eval:
        data["cross_eval"] = cross_eval(root, args.seed, args.cross_eval)
    path = write_result("raster_learning" + (f"_seed{args.seed}" if args.seed else ""), data)
    for r, c in data["runs"].items():
        if c.get("curve"):
            print(f"{r:10s}: success {c['curve']['success_rate']} at {c['curve']['env_steps']}; {c['summary']}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
