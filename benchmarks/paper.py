"""Evidence for the paper's two claims on the embedded default (MetaDrive, urban suite).

Runs ``adaptdrive compare --config configs/paper-embedded.yaml`` (meta-train, Pre-RL on the same
env-step budget, Rand-RL; test-time adaptation of all three on unseen and seen tasks, 3 seeds,
10,000 adaptation steps per task) and copies the report, figures and results.json to
``benchmarks/results/paper-embedded/`` (``paper-embedded-quick/`` with ``--quick``), stamped with
the command, machine and date.

    python benchmarks/paper.py            # the full run (about 1-2 h on 2 cores)
    python benchmarks/paper.py --quick    # the whole pipeline at toy scale (< 15 min)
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

QUICK = ["seeds=[0]", "meta.iterations=3", "meta.meta_batch=2", "adapt.steps=600", "adapt.tasks_per_group=1",
         "adapt.seen_tasks=1"]

DESIGN = """
## Task distribution design

The `urban` suite (adaptdrive/suites/urban.yaml) is built so that adaptation matters: the unseen
tasks differ from the seen ones not only in what the top-down view shows (other maps, denser
traffic) but in what the first observations do not reveal — tyre friction (0.45 and 0.6 against
0.8-0.9 seen), vehicle dynamics (engine force 500 with mass 1800 kg, or 60° steering with brake
force 80, against stock vehicles), traffic behaviour (aggressive NPCs) and visibility (fog and
night reduce what the view shows, rain drops pixels). A fixed policy cannot read friction or
engine force off the image; it has to learn them from the reward stream.
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="toy scale: 1 seed, 3 meta-iterations, 600 adaptation steps")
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
    stamp = {"command": command, "cli": " ".join(cli_argv), "machine": machine_info(), "finished": info.get("finished"),
             "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "wall_s_this_invocation": round(wall, 1),
             "compute": info.get("compute"), "git_commit": info.get("git_commit")}
    (out / "provenance.json").write_text(json.dumps(stamp, indent=2))
    report = out / "report.md"
    report.write_text(f"Produced by `{command}` on {stamp['date']} ({stamp['machine']}).\n\n"
                      + report.read_text() + DESIGN)
    print(f"results: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
