"""``report.md``: the claims, result tables, generalisation gap, few-shot table, compute and figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from adaptdrive.report.load import GROUPS, METHODS, label, ordered
from adaptdrive.report.stats import FINAL_FRACTION
from adaptdrive.report.summary import SUCCESS_AFTER


def _fmt(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return f"{int(x):,}"
    return f"{float(x):,.{digits}f}"


def _fmt_ci(stats: Mapping[str, Any] | None, scale: float = 1.0, digits: int = 2, unit: str = "") -> str:
    """'mean ± half-width' (just the mean when there is no interval)."""
    if not stats or stats.get("mean") is None or not math.isfinite(stats["mean"]):
        return "–"
    text = f"{stats['mean'] * scale:,.{digits}f}{unit}"
    lo, hi, mean = stats.get("lo"), stats.get("hi"), stats["mean"]
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return text
    if math.isclose(hi - mean, mean - lo, rel_tol=1e-6, abs_tol=1e-12):
        return text + f" ± {(hi - lo) / 2 * scale:,.{digits}f}{unit}"
    return text + f" [{lo * scale:,.{digits}f}, {hi * scale:,.{digits}f}]"  # clipped to the range


def _fmt_band(band: Sequence[float]) -> str:
    lo, mean, hi = band
    if math.isfinite(lo) and math.isfinite(hi):
        return f"{mean:,.2f} [{lo:,.2f}, {hi:,.2f}]"
    return f"{mean:,.2f} (no CI)"


def _table(header: Sequence[str], body: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(r) + " |" for r in body]


def _md_header(summary: Mapping[str, Any], run_dir: Path, notes: Sequence[str]) -> list[str]:
    run, cfg = summary["run"], summary["settings"]
    lines = [f"# adaptdrive report: {run_dir.name}", ""]
    if run.get("command"):
        lines.append(f"- Command: `{run['command']}`")
    if run.get("date"):
        lines.append(f"- Date: {run['date']}")
    if run.get("machine"):
        m = run["machine"]
        lines.append("- Machine: " + (", ".join(f"{k}={v}" for k, v in m.items()) if isinstance(m, Mapping) else str(m)))
    if run.get("git_commit"):
        lines.append(f"- Git commit: `{run['git_commit']}`")
    lines.append(f"- Adaptation: {cfg['adapt_steps']:,} env steps per task, {cfg['steps_per_update']} env steps "
                 f"per update ({cfg['adapt_steps'] // cfg['steps_per_update']:,} updates); largest env_steps logged "
                 f"{cfg['max_env_steps_seen']:,}")
    lines.append(f"- Methods: {', '.join(label(m) for m in summary['methods'])}; groups: "
                 f"{', '.join(summary['groups'])}")
    lines += [f"- Note: {n}" for n in notes]
    lines.append("- Statistics are per (task, seed) pair, then mean over pairs; ± is the 95% Student-t "
                 "confidence half-width over pairs (none with a single pair).")
    return lines + [""]


def _claims_md(summary: Mapping[str, Any]) -> list[str]:
    claims, window = summary["claims"], summary["settings"]["auc_window"]
    lines = ["## Claims", ""]
    c1 = claims.get("claim1")
    if c1 is None:
        lacking = [label(m) for m in METHODS if "unseen" not in summary["adaptation"].get(m, {})]
        lines.append("- Claim 1 (Meta-RL adapts faster on unseen tasks): not checkable, no unseen-task adaptation "
                     f"of {' / '.join(lacking)} in this run (needs Meta-RL and at least one baseline).")
    else:
        verdict = {True: "HOLDS", False: "DOES NOT HOLD", None: "UNDECIDED"}[c1["holds"]]
        parts = [f"{label(m)} {_fmt_band(c1['meta_auc_unseen' if m == 'meta' else m])}"
                 for m in ["meta", *c1["compared_with"]]]
        text = (f"- Claim 1 (Meta-RL adapts faster on unseen tasks) **{verdict}**: mean reward over the "
                f"{window} (AUC, mean [95% CI]): " + "; ".join(parts) + ".")
        if c1["holds"] is None:
            text += f" Cannot decide: {c1['reason']}."
        else:
            text += (f" Meta-RL's lower bound is {abs(c1['margin']):,.2f} {'above' if c1['margin'] > 0 else 'below'}"
                     " the best baseline's upper bound.")
        if c1["missing"]:
            text += f" Not run: {', '.join(label(m) for m in c1['missing'])}."
        lines.append(text)
    c2 = claims.get("claim2")
    if c2 is None:
        have = [f"{label(m)} on {', '.join(g)}" for m, g in summary["adaptation"].items() if m in ("meta", "pre")]
        lines.append("- Claim 2 (Meta-RL generalises better than Pre-RL): not checkable, it needs Meta-RL and "
                     f"Pre-RL on both seen and unseen tasks (this run has {'; '.join(have) or 'neither'}).")
    else:
        verdict = "HOLDS" if c2["holds"] else "DOES NOT HOLD"
        lines.append(f"- Claim 2 (Meta-RL generalises better than Pre-RL) **{verdict}**: AUC gap seen − unseen "
                     f"Meta-RL {c2['meta_gap']:,.2f} vs Pre-RL {c2['pre_gap']:,.2f} (smaller is better; "
                     f"per-seed gap Meta-RL {_fmt_ci(c2['meta_gap_per_seed'])}, Pre-RL "
                     f"{_fmt_ci(c2['pre_gap_per_seed'])}); final success-rate gap Meta-RL "
                     f"{_fmt(c2['meta_final_success_gap'] * 100, 1)} pts vs Pre-RL "
                     f"{_fmt(c2['pre_final_success_gap'] * 100, 1)} pts.")
    return lines + [""]


def _results_md(summary: Mapping[str, Any]) -> list[str]:
    window = summary["settings"]["auc_window"]
    header = ["Method", "Group", "Pairs", "Episodes", "Reward", "Success rate", "Collision rate",
              "Route completion", "Final success", "AUC"]
    body = []
    for m, groups in summary["adaptation"].items():
        for g, st in groups.items():
            s, o = st["pooled"], st["pooled"]["overall"]
            body.append([label(m), g, str(s["n_pairs"]), f"{s['n_episodes']:,}", _fmt_ci(o["reward"]),
                         _fmt_ci(o["success_rate"], 100, 1, "%"), _fmt_ci(o["collision_rate"], 100, 1, "%"),
                         _fmt_ci(o["route_completion"], 100, 1, "%"), _fmt_ci(s["final_success"], 100, 1, "%"),
                         _fmt_ci(s["auc"])])
    lines = ["## Adaptation results", "", "Reward and rates are over all adaptation episodes; final success is over "
             f"episodes ending in the last {FINAL_FRACTION:.0%} of the adaptation run; AUC is the mean reward curve "
             f"over the {window}.", ""]
    lines += _table(header, body) + [""]
    partial = sum(st["pooled"]["auc"]["partial_pairs"] for gs in summary["adaptation"].values() for st in gs.values())
    if partial:
        lines += [f"Note: {partial} pair(s) stopped before the AUC window ended; their AUC covers what they ran.", ""]
    lines += ["Success rate after k updates (first episode starting at or after k updates):", ""]
    lines += _table(["Method", "Group", *[f"k={k}" for k in SUCCESS_AFTER]],
                    [[label(m), g, *[_fmt_ci(st["pooled"]["success_after_updates"][k], 100, 0, "%")
                                     for k in SUCCESS_AFTER]]
                     for m, gs in summary["adaptation"].items() for g, st in gs.items()]) + [""]
    lines += ["Per seed:", ""]
    lines += _table(["Method", "Group", "Seed", "Tasks", "AUC", "Success rate", "Final success"],
                    [[label(m), g, str(seed), str(ss["n_pairs"]), _fmt_ci(ss["auc"]),
                      _fmt_ci(ss["overall"]["success_rate"], 100, 1, "%"), _fmt_ci(ss["final_success"], 100, 1, "%")]
                     for m, gs in summary["adaptation"].items() for g, st in gs.items()
                     for seed, ss in st["per_seed"].items()]) + [""]
    return lines


def _gap_md(summary: Mapping[str, Any]) -> list[str]:
    gaps = summary["generalization_gap"]
    if not gaps:
        return ["## Generalisation gap", "", "Not available: no method was adapted on both seen and unseen tasks.", ""]
    body = []
    for m, gap in gaps.items():
        s, u = summary["adaptation"][m]["seen"]["pooled"], summary["adaptation"][m]["unseen"]["pooled"]
        body.append([label(m), _fmt_ci(s["auc"]), _fmt_ci(u["auc"]), _fmt(gap["auc"]),
                     _fmt_ci(s["final_success"], 100, 1, "%"), _fmt_ci(u["final_success"], 100, 1, "%"),
                     _fmt(gap["final_success"] * 100, 1) + " pts"])
    return ["## Generalisation gap (seen − unseen)", ""] + _table(
        ["Method", "AUC seen", "AUC unseen", "AUC gap", "Final success seen", "Final success unseen", "Gap"],
        body) + [""]


def _few_shot_md(summary: Mapping[str, Any]) -> list[str]:
    ks = summary["settings"]["few_shot_updates"]
    body = []
    for m in ordered(summary["few_shot"], METHODS):
        for g in ordered(summary["few_shot"][m], GROUPS):
            cells = summary["few_shot"][m][g]
            body.append([label(m), g, *["–" if cells.get(k) is None else
                                        f"{_fmt(cells[k]['reward'])} / {_fmt(cells[k]['success'] * 100, 0)}%"
                                        for k in ks]])
    return (["## Few-shot adaptation", "", "Reward / success rate of the first episode starting at or after k "
             "updates, mean over (task, seed) pairs; – means no episode started at or after k updates (the run "
             "stopped earlier, or k is the run's last update: "
             f"{summary['settings']['adapt_steps'] // summary['settings']['steps_per_update']:,} here).", ""]
            + _table(["Method", "Group", *[f"k={k}" for k in ks]], body) + [""])


def _fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    if seconds < 120:
        return f"{seconds:,.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:,.1f} min"
    return f"{seconds / 3600:,.2f} h"


def _compute_md(summary: Mapping[str, Any]) -> list[str]:
    comp = summary["compute"]
    if not comp:
        return ["## Compute", "", "No compute record (no run.json compute, no iteration rows).", ""]
    body = [[phase, _fmt_duration(c["wall_s"]),
             _fmt(None if c["env_steps"] is None else int(c["env_steps"])), c["source"]]
            for phase, c in comp.items()]
    return ["## Compute", ""] + _table(["Phase", "Wall time", "Env steps", "Source"], body) + [""]


def _figures_md(figures: Mapping[str, str], summary: Mapping[str, Any]) -> list[str]:
    lines = ["## Figures", ""]
    for name, caption in figures.items():
        lines += [f"![{caption}]({name})", "", f"*{caption}.*", ""]
    if "fig2_seen_unseen.png" not in figures:
        lines += ["Figure 2 (seen vs unseen) not drawn: the run adapted on one group only.", ""]
    if "training.png" not in figures:
        lines += ["No training figure: the metrics hold no training iterations.", ""]
    return lines


def render_markdown(summary: Mapping[str, Any], figures: Mapping[str, str], run_dir: Path,
                    notes: Sequence[str] = ()) -> str:
    """report.md text from a :func:`summarize` result and the figures written."""
    parts = [_md_header(summary, run_dir, notes), _claims_md(summary), _results_md(summary), _gap_md(summary),
             _few_shot_md(summary), _compute_md(summary), _figures_md(figures, summary)]
    return "\n".join(line for part in parts for line in part)
