"""The zoo's agents: make one from a finished training run, re-measure its card, reproduce its training.

    python benchmarks/zoo.py add NAME --run RUN_DIR [--phase pretrain] [--summary TEXT] [--episodes 1]
    python benchmarks/zoo.py measure NAME [--episodes 1] [--write]
    python benchmarks/zoo.py reproduce NAME [--run] [--root runs/zoo-reproduce]
    python benchmarks/zoo.py check

``add`` copies the run's final checkpoint (Adam moments dropped) into ``adaptdrive/zoo/NAME/``,
builds its card from the run directory (config, commit, env steps, wall time: run.json,
metrics.jsonl, the checkpoint) and measures it: mean-action episodes per task of every group the
task set has, as ``adaptdrive evaluate --checkpoint zoo:NAME --episodes E`` runs them (with the
agent's own env settings), success per group with a 95 % Wilson interval over the episodes and
the n behind it. ``measure`` runs the same measurement again and compares it with the card
(``--write`` replaces the card's). Each measurement also goes to benchmarks/results/zoo_NAME.json.
``reproduce`` writes the card's resolved config to a file and prints the training command that
makes the agent again from scratch (``--run`` runs it).

On the urban suite a task is one fixed scenario, so a policy's mean-action episodes on a task
repeat one drive: one episode per task (the default) is the measurement, and n = tasks.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _common import write_result  # noqa: E402

from adaptdrive import zoo  # noqa: E402
from adaptdrive.report.stats import wilson_interval  # noqa: E402


def _ended(row: dict[str, Any]) -> str:
    if row["episodes"] != 1:
        return ""
    if row["success_rate"] >= 1:
        return "arrived"
    return "collision" if row["collision_rate"] else "off road" if row["off_road_rate"] else "truncated"


def group_cells(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Success per group: mean over its episodes, Wilson 95 % interval, successes / n, tasks, other rates."""
    out: dict[str, dict[str, Any]] = {}
    for group in dict.fromkeys(r["group"] for r in rows):
        rs = [r for r in rows if r["group"] == group]
        n = sum(r["episodes"] for r in rs)
        wins = int(round(sum(r["success_rate"] * r["episodes"] for r in rs)))
        lo, hi = wilson_interval(wins, n)

        def mean(key: str, rs: list = rs, n: int = n) -> float:
            return sum(r[key] * r["episodes"] for r in rs) / n

        out[group] = {"success": wins / n, "lo": lo, "hi": hi, "successes": wins, "n": n, "tasks": len(rs),
                      "route_completion": mean("route_completion"), "collision_rate": mean("collision_rate"),
                      "off_road_rate": mean("off_road_rate"), "reward": mean("reward")}
    return out


def measure(name: str, episodes: int, groups: list[str] | None = None) -> dict[str, Any]:
    """Mean-action episodes of agent ``name`` on every task of ``groups`` (default: all its task set has)."""
    from adaptdrive.config import ExperimentConfig
    from adaptdrive.experiment import evaluate, load_init, open_experiment
    from adaptdrive.rundir import _git_commit, load_checkpoint_file, now
    from adaptdrive.schema import from_dict

    state = load_checkpoint_file(zoo.PREFIX + name)
    cfg = from_dict(ExperimentConfig, state["config"])
    stamp = time.strftime("%Y%m%d-%H%M%S")
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, root="runs/zoo-measure", name=f"{name}__{stamp}",
                                                           tensorboard=False))
    t0 = time.perf_counter()
    exp = open_experiment(cfg, "evaluate", quiet=True)
    try:
        theta, phi, _ = load_init(state, exp.networks(cfg.seed), cfg.seed)
        picked = f" --groups {' '.join(groups)}" if groups else ""
        groups = groups or [g for g in ("seen", "heldout", "unseen", "validation", "sampled") if exp.taskset.group(g)]
        tasks = [(g, t) for g in groups for t in exp.taskset.group(g)]
        rows = evaluate(exp, theta, phi, tasks, episodes, cfg.seed)
        exp.run.update_info(finished=True)
    finally:
        exp.close()
    wall = time.perf_counter() - t0
    for r in rows:
        r["ended"] = _ended(r)
    return {"command": f"python benchmarks/zoo.py measure {name} --episodes {episodes}{picked}",
            "how": (f"{episodes} mean-action episode(s) per task of each group, seed {cfg.seed}, as `adaptdrive "
                    f"evaluate --checkpoint zoo:{name} --episodes {episodes}` runs them, with the agent's own env "
                    "settings (its training reward); interval: 95 % Wilson score interval over the group's episodes"
                    + (" (on the urban suite a task's mean-action episodes repeat one drive, so n = tasks)"
                       if episodes == 1 else "")),
            "episodes_per_task": episodes, "seed": cfg.seed, "date": now(), "git_commit": _git_commit(),
            "wall_s": round(wall, 1), "run_dir": str(exp.run.path), "groups": group_cells(rows), "tasks": rows}


def _print_groups(evaluation: dict[str, Any], against: dict[str, Any] | None = None) -> None:
    for g, c in evaluation["groups"].items():
        was = ""
        if against and g in (against.get("groups") or {}):
            a = against["groups"][g]
            was = f"   card: {a['success']:.2f} ({a['successes']}/{a['n']})"
        print(f"  {g:11s} success {c['success']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}] ({c['successes']}/{c['n']}), "
              f"route {c['route_completion']:.2f}{was}")


def figure(card: dict[str, Any], run_dir: str, out: Path) -> Path:
    """The agent's training curves (from its run) beside its measured success per group (from its card)."""
    import numpy as np

    from adaptdrive.report.figures import GROUP_COLORS, new_figure, plot_training
    from adaptdrive.report.load import read_run

    rows, _ = read_run(Path(run_dir))
    fig, axes = new_figure(3, width=4.6)
    plot_training(axes[0, 0], axes[0, 1], rows, card["phase"])
    ax = axes[0, 2]
    groups = card["evaluation"]["groups"]
    for i, (g, c) in enumerate(groups.items()):
        ax.bar(i, 100 * c["success"], 0.7, color=GROUP_COLORS.get(g, "#999999"),
               yerr=[[100 * (c["success"] - c["lo"])], [100 * (c["hi"] - c["success"])]], capsize=4)
        ax.annotate(f"{c['successes']}/{c['n']}", (i, 100 * c["hi"]), ha="center", va="bottom", fontsize=7,
                    xytext=(0, 2), textcoords="offset points")
    ax.set_xticks(np.arange(len(groups)), list(groups), fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_title(f"final policy, mean action, {card['evaluation']['episodes_per_task']} episode(s) per task\n"
                 "(95 % Wilson interval; successes / episodes)", fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"zoo:{card['name']}: training ({card['training']['env_steps']:,} env steps) and measured success "
                 "per task group", fontsize=10)
    fig.savefig(out, dpi=110)
    return out


def cmd_add(args: argparse.Namespace) -> int:
    card, state = zoo.card_from_run(args.run, args.phase, args.seed, args.name, summary=args.summary,
                                    wall_note=args.wall_note)
    zoo.write_agent(args.name, card, state)
    print(f"{args.name}: checkpoint {card['checkpoint']['bytes'] / 2**20:.2f} MiB; measuring ...", flush=True)
    card["evaluation"] = measure(args.name, args.episodes, args.groups)
    zoo.write_card(args.name, card)
    out = write_result(f"zoo_{args.name}", {"agent": args.name, "evaluation": card["evaluation"],
                                            "training": card["training"]})
    card["evaluation"]["result_json"] = str(out.relative_to(Path(__file__).resolve().parent.parent))
    png = figure(card, args.run, out.with_suffix(".png"))
    card["evaluation"]["figure"] = str(png.relative_to(Path(__file__).resolve().parent.parent))
    zoo.write_card(args.name, card)
    _print_groups(card["evaluation"])
    problems = zoo.check_card(args.name)
    print(f"card: {zoo.zoo_dir() / args.name / zoo.CARD}; {'matches its checkpoint' if not problems else problems}")
    return 1 if problems else 0


def cmd_measure(args: argparse.Namespace) -> int:
    card = zoo.load_card(args.name)
    evaluation = measure(args.name, args.episodes, args.groups)
    out = write_result(f"zoo_{args.name}", {"agent": args.name, "evaluation": evaluation, "card": card.get("evaluation")})
    print(f"{args.name}: measured in {evaluation['wall_s']:.0f} s ({out})")
    _print_groups(evaluation, card.get("evaluation"))
    if args.write:
        evaluation["result_json"] = str(out.relative_to(Path(__file__).resolve().parent.parent))
        card["evaluation"] = evaluation
        zoo.write_card(args.name, card)
        print(f"card updated: {zoo.zoo_dir() / args.name / zoo.CARD}")
    return 0


def reproduce_command(card: dict[str, Any], root: str) -> tuple[Path, list[str]]:
    """The card's config as a file, with the run root and name changed, and the command that trains from it."""
    import yaml

    cfg = dict(card["config"])
    cfg["run"] = {**cfg["run"], "root": root, "name": card["name"]}
    path = Path(root) / f"{card['name']}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path, ["adaptdrive", card["phase"], "--config", str(path)]


def cmd_reproduce(args: argparse.Namespace) -> int:
    card = zoo.load_card(args.name)
    tr = card["training"]
    path, cmd = reproduce_command(card, args.root)
    print(f"{args.name} was trained by:\n  {tr['command']}\n  at commit {tr['git_commit']} ({tr['date']}): "
          f"{tr['env_steps']:,} env steps, {tr['wall_s'] / 60:.0f} min of training iterations plus "
          f"{tr['eval_s'] / 60:.0f} min of evaluations, {tr['elapsed_s'] / 60:.0f} min from start to the last "
          f"checkpoint ({tr['wall_note']})")
    print(f"the same from its resolved config ({path}):\n  {' '.join(cmd)}")
    print(f"then: python benchmarks/zoo.py add {args.name}-new --run {Path(args.root) / card['name']} "
          f"--phase {card['phase']}")
    if args.run:
        return subprocess.call([sys.executable, "-m", "adaptdrive.cli", *cmd[1:]])
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    bad = 0
    for name in zoo.agent_names():
        problems = zoo.check_card(name)
        print(f"{name}: {'card matches its checkpoint' if not problems else '; '.join(problems)}")
        bad += bool(problems)
    return 1 if bad else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("add", help="make agent NAME from a finished training run and measure its card")
    a.add_argument("name")
    a.add_argument("--run", required=True, help="the training run directory")
    a.add_argument("--phase", choices=["pretrain", "meta-train"], default="pretrain")
    a.add_argument("--seed", type=int, default=0, help="which seed's checkpoint (default: 0)")
    a.add_argument("--summary", default="", help="one line saying what the agent is")
    a.add_argument("--wall-note", default="machine load not recorded",
                   help="what else ran on the machine during training (the card quotes it beside the wall time)")
    a.add_argument("--episodes", type=int, default=1, help="mean-action episodes per task (default: 1)")
    a.add_argument("--groups", nargs="+", default=None, help="task groups measured (default: every group the task "
                                                             "set has; a drawn suite's families hold hundreds)")
    m = sub.add_parser("measure", help="re-measure agent NAME's success per group")
    m.add_argument("name")
    m.add_argument("--episodes", type=int, default=1)
    m.add_argument("--groups", nargs="+", default=None, help="task groups measured (default: every group)")
    m.add_argument("--write", action="store_true", help="replace the card's measurement with this one")
    r = sub.add_parser("reproduce", help="print (or --run) the command that trains agent NAME from scratch")
    r.add_argument("name")
    r.add_argument("--run", action="store_true")
    r.add_argument("--root", default="runs/zoo-reproduce")
    sub.add_parser("check", help="check every card against its checkpoint")
    args = p.parse_args()
    return {"add": cmd_add, "measure": cmd_measure, "reproduce": cmd_reproduce, "check": cmd_check}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
