"""Evidence for the paper's two claims: v6 (default) and v5 on drawn scenarios, v4 (``--v4``), v3 on urban (``--v3``).

v5 (``--v5``) runs ``adaptdrive compare --config configs/paper-embedded-v5.yaml`` on the ``drawn`` suite in the
regime the generalization benchmark chose (the ego history, gamma 0.999, the lane charge, the ends at 50): per
seed Meta-RL (the parity regime), Pre-RL on the same env-step budget and Rand-RL; after the first seed's
training the validation selection chooses each method's test-time rule (``adapt.select``, in
``<run>/select/``); every seed then adapts each method with its rule, frozen, on unseen, sampled,
heldout and seen conditions, with mean-action evaluations in env steps, up to 10,000. The selection grid
holds ``none`` (no update), so choosing not to adapt is an outcome the validation can reach.

v6 (the default, ``configs/paper-embedded.yaml``) is v5 carried on to 20,000 adaptation env steps: it takes
over v5's finished training and selection (``run.train_from`` = benchmarks/runs/paper-embedded-v5, checked to be
configured identically; adaptdrive/train_from.py) and runs only the adaptation. Its ``--quick`` trains its own
toy agents (there is no quick v5 to take over from).

Each copies the report, figures, results.json and the selection to ``benchmarks/results/paper-embedded-vN/``
(``-vN-quick/`` with ``--quick``), stamped with the command, machine and date. The configs' headers hold the
budget arithmetic (<= 8 h on the 2-core machine).

v4 (``--v4``: ``configs/paper-embedded-v4.yaml``, the same protocol in the regime of 2026-12-23, no
history, gamma 0.995) writes ``benchmarks/results/paper-embedded-v4/``; its run stays resumable.

v3 (``--v3``: ``configs/paper-embedded-v3.yaml``, the urban suite, the paper's 20-step rule, Pre-RL
fine-tuned with Adam) writes ``benchmarks/results/paper-embedded/`` (``paper-embedded-quick/``).

    python benchmarks/paper.py            # v6: v5's agents adapted to 20k (~2.7 h estimated on 2 cores; resumable)
    python benchmarks/paper.py --quick    # v6, every part of the pipeline at toy scale (minutes)
    python benchmarks/paper.py --resume runs/paper-embedded-v6   # continue an interrupted run (any version)
    python benchmarks/paper.py --v5       # v5 (the full run, ~3.2 h measured)
    python benchmarks/paper.py --v4       # v4 (drawn, the regime of 2026-12-23)
    python benchmarks/paper.py --v3       # v3 (urban)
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

#: v3's toy scale (configs/paper-embedded-v3.yaml).
QUICK = ["seeds=[0]", "meta.iterations=2", "meta.env_step_budget=0", "meta.meta_batch=2", "inner.segment_steps=64",
         "pretrain.tasks_per_iteration=2", "pretrain.segment_steps=64", "pretrain.minibatches=2", "adapt.steps=700",
         "adapt.tasks_per_group=1", "adapt.eval_at=[0,1,5]", "run.eval_every=1"]
#: The selection grid of v4's --quick: 2 rules on 500-step batches (the NN controller, PPO).
QUICK_GRID = {"nn-sgd250": {"rule": "nn-controller", "steps_per_update": 250, "optimizer": "sgd", "lr": 0.1,
                            "critic_lr": 0.05},
              "ppo500": {"rule": "ppo", "steps_per_update": 500, "lr": 1.0e-4, "critic_lr": 3.0e-4, "epochs": 10,
                         "minibatches": 8, "target_kl": 0.02}}
#: v4's toy scale: every part (training of 2 seeds so claim 2 has an interval-capable path, the selection
#: with 2 rules on 1 validation task, 1 task per group, evaluations at 0, 500, 1,000 env steps).
QUICK_V4 = ["seeds=[0,1]", "meta.env_step_budget=1024", "meta.meta_batch=2", "inner.segment_steps=64",
            "meta.outer_minibatches=2", "pretrain.tasks_per_iteration=2", "pretrain.segment_steps=64",
            "pretrain.minibatches=2", "run.eval_every=100", "run.eval_tasks=1", "env.map_cache=16",
            "adapt.steps=1000", "adapt.tasks_per_group=1", "adapt.eval_steps=[0,500,1000]", "adapt.eval_episodes=1",
            "adapt.select.tasks=1", "adapt.select.steps=1000", "adapt.select.eval_steps=[500,1000]",
            "adapt.select.eval_episodes=1", "adapt.select.grid=" + json.dumps(QUICK_GRID)]
#: v5's toy scale: v4's, with the selection grid's ``none`` entry beside its 2 rules.
QUICK_V5 = [*(s for s in QUICK_V4 if not s.startswith("adapt.select.grid=")),
            "adapt.select.grid=" + json.dumps({"none": {"rule": "none", "steps_per_update": 500}, **QUICK_GRID})]
#: v6's toy scale: v5's, trained there (no run.train_from: the quick run has no quick v5 to take over from), with
#: a point past v5's last, as v6's 20k is past v5's 10k.
QUICK_V6 = [*(s for s in QUICK_V5 if not s.startswith(("adapt.steps=", "adapt.eval_steps="))), "run.train_from=",
            "adapt.steps=1500", "adapt.eval_steps=[0,500,1000,1500]"]
#: v5's run, whose training and selection v6 takes over (configs/paper-embedded.yaml: run.train_from).
V5_RUN = ROOT / "benchmarks" / "runs" / "paper-embedded-v5"
#: (config, results name, quick overrides) per version.
VERSIONS = {"v6": ("paper-embedded.yaml", "paper-embedded-v6", QUICK_V6),
            "v5": ("paper-embedded-v5.yaml", "paper-embedded-v5", QUICK_V5),
            "v4": ("paper-embedded-v4.yaml", "paper-embedded-v4", QUICK_V4),
            "v3": ("paper-embedded-v3.yaml", "paper-embedded", QUICK)}

DESIGN_V4 = """
## Task distribution design (v4, v5)

The `drawn` suite (adaptdrive/suites/drawn.yaml, docs/tasks.md): a task is a driving condition
(weather and light, vehicle dynamics, traffic) and every episode draws its map from the condition's
pool, so an adaptation stream meets a new map at each reset and adapts to the condition, not to one
road. Seen: 200 conditions on 1,000 maps; heldout: seen-range conditions on 1,000 other maps (map
generalisation alone); unseen: 11 listed conditions outside the seen ranges (ice, heavy or weak
cars, dense or aggressive traffic, night, fog, heavy rain, twitchy steering, a light fast car, night
rain on a slippery road) on held-out maps, each changing one or two things; sampled: 12 conditions
drawn from ranges outside the seen ones, five changes at once (denser traffic, lower friction, a
heavier car with more engine force and steering) under rain, fog, dusk or night, on maps of their
own; validation: 50 seen-range conditions on their own maps, used only by the selection. What a
fixed policy cannot read from its lidar/state input -- friction, mass, engine and brake force, how
traffic behaves -- it has to learn from the reward stream.
"""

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
    ap.add_argument("--quick", action="store_true", help="toy scale: every part of the pipeline in minutes")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--v5", action="store_true", help="run v5 (configs/paper-embedded-v5.yaml: 10k adaptation "
                                                         "steps, its own training and selection) instead of v6")
    which.add_argument("--v4", action="store_true", help="run v4 (configs/paper-embedded-v4.yaml, drawn suite, the "
                                                         "regime of 2026-12-23) instead of v6")
    which.add_argument("--v3", action="store_true", help="run v3 (configs/paper-embedded-v3.yaml, urban suite) "
                                                         "instead of v6")
    ap.add_argument("--resume", default=None, help="continue this run directory")
    ap.add_argument("--root", default=str(ROOT / "runs"), help="where the run directory goes (default: runs/)")
    ap.add_argument("--report-only", default=None, metavar="RUN_DIR",
                    help="no running: rebuild the report of RUN_DIR (e.g. an interrupted run) and copy it")
    args = ap.parse_args()
    version = "v3" if args.v3 else "v4" if args.v4 else "v5" if args.v5 else "v6"
    config, name, quick = VERSIONS[version]
    if args.quick:
        name += "-quick"
    if args.report_only:
        from adaptdrive.report import build_report

        run_dir = Path(args.report_only)
        build_report(run_dir)
        return publish(run_dir, run_dir.name, "python benchmarks/paper.py --report-only " + args.report_only,
                       ["adaptdrive", "report", str(run_dir)], 0.0, _version_of(run_dir))

    from adaptdrive.cli import main as cli

    argv = ["compare"]
    if args.resume:
        argv += ["--resume", args.resume]
        run_dir = Path(args.resume)
        name = run_dir.name
        version = _version_of(run_dir)
    else:
        argv += ["--config", str(ROOT / "configs" / config), "--set", f"run.root={args.root}",
                 "--set", f"run.name={name}"]
        if version == "v6" and not args.quick:  # the config's relative path, made independent of the working directory
            argv += ["--set", f"run.train_from={V5_RUN}"]
        for s in quick if args.quick else []:
            argv += ["--set", s]
        run_dir = Path(args.root) / name
    t0 = time.time()
    rc = cli(argv)
    if rc != 0:
        return rc
    wall = time.time() - t0
    command = ("python benchmarks/paper.py" + (" --v3" if args.v3 else "") + (" --v4" if args.v4 else "")
               + (" --v5" if args.v5 else "")
               + (" --quick" if args.quick else ""))
    return publish(run_dir, name, command, ["adaptdrive", *argv], wall, version)


def _version_of(run_dir: Path) -> str:
    """What the run's saved config says: v3 on the urban suite, v6 taking over a run's training, v5 with the ego history, else v4."""
    import yaml

    try:
        saved = yaml.safe_load((run_dir / "config.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError):
        saved = {}
    if saved.get("tasks") == "urban":
        return "v3"
    if (saved.get("run") or {}).get("train_from"):
        return "v6"
    return "v5" if (saved.get("env") or {}).get("state_history") else "v4"


def publish(run_dir: Path, name: str, command: str, cli_argv: list[str], wall: float, version: str = "v5") -> int:
    """Copy the report of ``run_dir`` (and its selection.json) to benchmarks/results/<name>/ with its provenance."""
    out = ROOT / "benchmarks" / "results" / name
    out.mkdir(parents=True, exist_ok=True)
    for f in (run_dir / "report").iterdir():
        shutil.copy2(f, out / f.name)
    shutil.copy2(run_dir / "config.yaml", out / "config.yaml")
    if (run_dir / "select" / "selection.json").is_file():
        shutil.copy2(run_dir / "select" / "selection.json", out / "selection.json")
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
    tail = early_md(early) + (diagnosis_md() + DESIGN if version == "v3" else DESIGN_V4)
    report.write_text(f"Produced by `{stamp['command']}` on {stamp['date']} ({stamp['machine']}){rebuilt}.\n\n"
                      + report.read_text() + tail)
    print(f"results: {out}")
    return 0


EARLY_WINDOWS = (1000, 2500)


def early_windows(run_dir: Path) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """Mean reward over the first 1,000 and 2,500 adaptation steps, per group and method (95% CI)."""
    from adaptdrive.report import area_under_curve, load_rows

    rows = load_rows(run_dir)
    out: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for group in ("unseen", "sampled", "heldout", "seen"):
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
             "Mean episodic reward over the first 1,000 and 2,500 adaptation env steps, "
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
