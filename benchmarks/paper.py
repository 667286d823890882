"""Evidence for the paper's two claims on the embedded default (MetaDrive, urban suite).

Runs ``adaptdrive compare --config configs/paper-embedded.yaml`` (meta-train, Pre-RL on the same
env-step budget, Rand-RL; test-time adaptation of those and of Pre-RL fine-tuned with Adam on unseen,
sampled-unseen and seen tasks, 3 seeds, 10,000 adaptation steps per task) and copies the report,
figures and results.json to
``benchmarks/results/paper-embedded/`` (``paper-embedded-quick/`` with ``--quick``), stamped with
the command, machine and date.

    python benchmarks/paper.py            # the full run (hours on 2 cores; resumable)
    python benchmarks/paper.py --quick    # every part of the pipeline at toy scale (minutes)
    python benchmarks/paper.py --resume runs/paper-embedded   # continue an interrupted run
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine_info  # noqa: E402

from adaptdrive.report.load import LABELS, METHODS  # noqa: E402

QUICK = ["seeds=[0]", "meta.iterations=2", "meta.env_step_budget=0", "meta.meta_batch=2", "inner.segment_steps=64",
         "pretrain.tasks_per_iteration=2", "pretrain.segment_steps=64", "pretrain.minibatches=2", "adapt.steps=700",
         "adapt.tasks_per_group=1", "adapt.eval_at=[0,1,5]", "run.eval_every=1"]

DESIGN = """
## Task distribution design

The `urban` suite (adaptdrive/suites/urban.yaml) is built so that adaptation matters: the unseen
tasks differ from the seen ones not only in what the observation shows (other maps, denser
traffic; with the top-down view also fog, night and rain) but in what the first observations do
not reveal — tyre friction (0.45 and 0.6 against 0.8-0.9 seen), vehicle dynamics (engine force 500
with mass 1800 kg, or 60° steering with brake force 80, against stock vehicles) and traffic
behaviour (aggressive NPCs). A fixed policy cannot read friction or engine force off its input; it
has to learn them from the reward stream. The `sampled` group is a second unseen distribution,
drawn by `adaptdrive tasks sample configs/urban-sampled.spec.yaml` from ranges outside the seen
ones (3-block maps no other task uses, friction 0.55-0.75, traffic 0.15-0.3, a heavier car with
another engine and steering); the first 4 draws that the IDM reference driver finishes (7 of 12
were feasible).
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="toy scale: 1 seed, 2 meta-iterations, 700 adaptation steps")
    ap.add_argument("--resume", default=None, help="continue this run directory")
    ap.add_argument("--root", default=str(ROOT / "runs"), help="where the run directory goes (default: runs/)")
    ap.add_argument("--report-only", default=None, metavar="RUN_DIR",
                    help="no running: rebuild the report of RUN_DIR (e.g. an interrupted run) and copy it")
    args = ap.parse_args()
    if args.report_only:
        from adaptdrive.report import build_report

        run_dir = Path(args.report_only)
        build_report(run_dir)
        return publish(run_dir, run_dir.name, "python benchmarks/paper.py --report-only " + args.report_only,
                       ["adaptdrive", "report", str(run_dir)], 0.0)

    from adaptdrive.cli import main as cli

    name = "paper-embedded-quick" if args.quick else "paper-embedded"
    argv = ["compare"]
    if args.resume:
        argv += ["--resume", args.resume]
        run_dir = Path(args.resume)
    else:
        argv += ["--config", str(ROOT / "configs" / "paper-embedded.yaml"), "--set", f"run.root={args.root}",
                 "--set", f"run.name={name}"]
        for s in QUICK if args.quick else []:
            argv += ["--set", s]
        run_dir = Path(args.root) / name
    t0 = time.time()
    rc = cli(argv)
    if rc != 0:
        return rc
    wall = time.time() - t0
    command = "python benchmarks/paper.py" + (" --quick" if args.quick else "")
    return publish(run_dir, name, command, ["adaptdrive", *argv], wall)


def publish(run_dir: Path, name: str, command: str, cli_argv: list[str], wall: float) -> int:
    """Copy the report of ``run_dir`` to benchmarks/results/<name>/ with its provenance."""
    out = ROOT / "benchmarks" / "results" / name
    out.mkdir(parents=True, exist_ok=True)
    for f in (run_dir / "report").iterdir():
        shutil.copy2(f, out / f.name)
    shutil.copy2(run_dir / "config.yaml", out / "config.yaml")
    info = json.loads((run_dir / "run.json").read_text())
    now = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    stamp = {"command": command, "cli": " ".join(cli_argv), "machine": machine_info(), "finished": info.get("finished"),
             "date": now, "wall_s_this_invocation": round(wall, 1),
             "compute": info.get("compute"), "git_commit": info.get("git_commit")}
    previous = out / "provenance.json"
    if "--report-only" in command and previous.exists():
        # a rebuilt report keeps the provenance of the run that produced the numbers
        old = json.loads(previous.read_text())
        if old.get("git_commit") == info.get("git_commit"):
            stamp = {**old, "report_rebuilt": {"command": command, "date": now}}
    (out / "provenance.json").write_text(json.dumps(stamp, indent=2))
    report = out / "report.md"
    early = early_windows(run_dir)
    (out / "early_auc.json").write_text(json.dumps(early, indent=2))
    rebuilt = f" (report rebuilt by `{command}` on {now})" if "report_rebuilt" in stamp else ""
    report.write_text(f"Produced by `{stamp['command']}` on {stamp['date']} ({stamp['machine']}){rebuilt}.\n\n"
                      + report.read_text() + early_md(early) + diagnosis_md() + DESIGN)
    print(f"results: {out}")
    return 0


EARLY_WINDOWS = (1000, 2500)


def early_windows(run_dir: Path) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """Mean reward over the first 1,000 and 2,500 adaptation steps, per group and method (95% CI)."""
    from adaptdrive.report import area_under_curve, load_rows

    rows = load_rows(run_dir)
    out: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for group in ("unseen", "sampled", "seen"):
        for method in METHODS:
            for w in EARLY_WINDOWS:
                a = area_under_curve(rows, method, group, max_steps=w)
                if a["n"]:
                    out.setdefault(group, {}).setdefault(method, {})[str(w)] = {
                        k: a[k] for k in ("mean", "lo", "hi", "n") if k in a}
    return out


def early_md(early: dict) -> str:
    """The early-window table (descriptive: the claims use the 10,000-step AUC)."""
    lines = ["", "## Early adaptation (descriptive)", "",
             "Mean episodic reward over the first 1,000 and 2,500 adaptation steps (50 and 125 updates), "
             "mean [95% CI] over (task, seed) pairs. The claims above use the 10,000-step window, as the "
             "issue defines them; this table only shows where the curves differ.", "",
             "| Group | Method | first 1,000 steps | first 2,500 steps |", "|---|---|---|---|"]
    for group, methods in early.items():
        for m, ws in methods.items():
            cells = [f"{ws[str(w)]['mean']:.2f} [{ws[str(w)].get('lo', float('nan')):.2f}, "
                     f"{ws[str(w)].get('hi', float('nan')):.2f}]" if str(w) in ws else "–" for w in EARLY_WINDOWS]
            lines.append(f"| {group} | {LABELS[m]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def diagnosis_md() -> str:
    """The seen-task diagnosis of the v1 test-time rule (benchmarks/results/adapt_diagnosis.json)."""
    path = ROOT / "benchmarks" / "results" / "adapt_diagnosis.json"
    if not path.exists():
        return ""
    d = json.loads(path.read_text())
    st = d["settings"]
    lines = ["", "## Why the test-time rule changed after v1", "",
             f"`{d['command']}` ({d['date'][:10]}): the v1 seed-{st['seed']} checkpoints adapted for "
             f"{st['steps']:,} steps on the seen task `{st['task']}` ({st['steps_per_update']} steps per update) "
             "under each rule; mean episode reward over the run (episodes).", "",
             "| Rule | policy step | critic step | Meta-RL | Pre-RL |", "|---|---|---|---|---|"]
    for name, c in d["conditions"].items():
        cfg = c["settings"]
        extra = f", max KL {cfg['max_kl']}" if cfg.get("max_kl") else ""
        cells = [f"{c[m]['mean_reward']:.2f} ({c[m]['episodes']})" if c[m]["mean_reward"] is not None else "–"
                 for m in ("Meta-RL", "Pre-RL")]
        lines.append(f"| {name}{extra} | {cfg['lr']:g} | {cfg['critic_lr']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
