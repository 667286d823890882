"""Where do learners fail on the evaluation maps, and does the reference driver fail there too?

Joins, map by map, a check of the reference driver on exactly the evaluation scenarios of each group
(``adaptdrive tasks check SUITE --eval-draws N --json CHECK``: the same maps and conditions every
learner is evaluated on) with the evaluation episodes of one or more training runs (their
``eval-group`` records in ``metrics.jsonl``, at their last evaluation point or at ``--steps``).
Per group it reports the reference driver's success (the ceiling a learner is measured against),
the learners' success, the maps every run failed where the reference driver arrived (shared
failures: a property of the map for this way of driving, not of one seed), and the failure rate
per block kind (``blocks`` of the map: the layout MetaDrive generated).

    adaptdrive tasks check drawn --groups heldout unseen --eval-draws 100 --workers 1 \\
        --observation state --retry-speed 20 --json CHECK.json
    python benchmarks/eval_failures.py --check CHECK.json \\
        --runs benchmarks/runs/generalization/RUN_A benchmarks/runs/generalization/RUN_B

Writes ``benchmarks/results/eval_failures.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_result  # noqa: E402


def reference_episodes(check: dict[str, Any]) -> dict[str, dict[int, dict[str, Any]]]:
    """group -> map seed -> the reference driver's episode, from a ``tasks check --eval-draws`` JSON."""
    if not check.get("eval_draws"):
        raise SystemExit("--check: not a check of the evaluation scenarios (run tasks check with --eval-draws N)")
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for row in check["tasks"]:
        for ep in row["per_episode"]:
            out.setdefault(row["group"], {})[int(ep["map_seed"])] = ep
    return out


def run_episodes(metrics: Path, steps: int | None = None) -> tuple[int, dict[str, dict[int, dict[str, Any]]]]:
    """The run's evaluation point (the last, or ``steps``) and there group -> map seed -> its episode."""
    points: dict[int, dict[str, dict[int, dict[str, Any]]]] = {}
    with metrics.open() as fh:
        for line in fh:
            rec = json.loads(line)
            if rec.get("kind") == "eval-group" and not rec.get("adapted"):
                points.setdefault(int(rec["env_steps"]), {}).setdefault(rec["group"], {})[int(rec["map_seed"])] = rec
    if not points:
        raise SystemExit(f"{metrics}: no group evaluation in it")
    at = max(points) if steps is None else min(points, key=lambda s: abs(s - steps))
    return at, points[at]


def end_of(ep: dict[str, Any]) -> str:
    """arrived / collision / off_road / other (a learner's record or the reference driver's)."""
    if "end" in ep:
        return str(ep["end"])
    if ep["success"]:
        return "arrived"
    return "collision" if ep.get("collision") else "off_road" if ep.get("off_road") else "other"


def join(reference: dict[int, dict[str, Any]], runs: list[dict[int, dict[str, Any]]]) -> dict[str, Any]:
    """One group's per-map table and its summary (maps every run evaluated and the reference drove)."""
    maps = sorted(set(reference).intersection(*[set(r) for r in runs]))
    if not maps:
        raise SystemExit("no map both in the check and in every run's evaluation: a different suite or episode count?")
    rows, kinds, kind_fail = [], Counter(), Counter()
    for m in maps:
        ref = reference[m]
        ends = [end_of(r[m]) for r in runs]
        failed = sum(e != "arrived" for e in ends)
        for k in set(ref.get("blocks") or ""):
            kinds[k] += 1
            kind_fail[k] += failed
        rows.append({"map_seed": m, "task": ref.get("task"), "blocks": ref.get("blocks"), "reference": end_of(ref),
                     "runs": ends, "route_completion": [round(float(r[m]["route_completion"]), 3) for r in runs]})
    n, k = len(maps), len(runs)
    ref_ok = [r for r in rows if r["reference"] == "arrived"]
    return {"maps": n, "reference_success": sum(r["reference"] == "arrived" for r in rows) / n,
            "run_success": [sum(r["runs"][i] == "arrived" for r in rows) / n for i in range(k)],
            "failed_by_every_run_reference_arrived": sum(all(e != "arrived" for e in r["runs"]) for r in ref_ok),
            "failed_by_some_run_reference_arrived": sum(any(e != "arrived" for e in r["runs"]) for r in ref_ok),
            "reference_failed": n - len(ref_ok),
            "reference_failed_runs_arrived": [sum(r["reference"] != "arrived" and r["runs"][i] == "arrived"
                                                  for r in rows) for i in range(k)],
            "block_failure_rate": {b: {"maps": kinds[b], "failure_rate": round(kind_fail[b] / (k * kinds[b]), 3)}
                                   for b in sorted(kinds)},
            "per_map": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", required=True, help="JSON of `adaptdrive tasks check ... --eval-draws N --json`")
    ap.add_argument("--runs", nargs="+", required=True, help="run directories (with metrics.jsonl)")
    ap.add_argument("--steps", type=int, default=None, help="the evaluation point nearest this (default: the last)")
    ap.add_argument("--out", default=None, help="output JSON (default: benchmarks/results/eval_failures.json)")
    args = ap.parse_args(argv)
    check = json.loads(Path(args.check).read_text())
    reference = reference_episodes(check)  # refuses a check of fresh draws
    points, per_run = [], []
    for run in args.runs:
        at, eps = run_episodes(Path(run) / "metrics.jsonl", args.steps)
        points.append(at)
        per_run.append(eps)
    groups = {}
    for g, ref in reference.items():
        if all(g in r for r in per_run):
            groups[g] = join(ref, [r[g] for r in per_run])
    if not groups:
        raise SystemExit("no group both in the check and in every run's evaluation")
    for g, s in groups.items():
        runs = " / ".join(f"{x:.2f}" for x in s["run_success"])
        print(f"{g}: {s['maps']} maps; reference {s['reference_success']:.2f}, runs {runs}; failed by every run where "
              f"the reference arrived: {s['failed_by_every_run_reference_arrived']}, by some run: "
              f"{s['failed_by_some_run_reference_arrived']}; reference failed: {s['reference_failed']}")
        print("  failure rate by block kind: " + ", ".join(f"{b} {v['failure_rate']:.2f} ({v['maps']} maps)"
                                                            for b, v in s["block_failure_rate"].items()))
    data = {"benchmark": "eval_failures", "check": args.check,
            "reference": {k: check.get(k) for k in ("suite", "driver", "command", "eval_draws", "retry_speed_kmh")},
            "runs": [{"run": r, "env_steps": p} for r, p in zip(args.runs, points, strict=True)], "groups": groups}
    print(f"wrote {write_result('eval_failures', data, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
