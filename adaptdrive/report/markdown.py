"""``report.md``: the claims, result tables, generalisation gap, few-shot table, update counts, compute, figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from adaptdrive.report.load import GROUPS, METHODS, label, ordered
from adaptdrive.report.stats import FINAL_FRACTION
from adaptdrive.report.summary import SUCCESS_AFTER, eval_point_key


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


def _fmt_diff(diff: Mapping[str, Any], unit_name: str, scale: float = 1.0, unit: str = "") -> str:
    """'+mean [lo, hi], n = N units' of a paired difference."""
    n = diff.get("n", 0)
    if not n:
        return f"no {unit_name} to pair"
    text = f"{diff['mean'] * scale:+,.2f}{unit}"
    lo, hi = diff.get("lo"), diff.get("hi")
    if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
        text += f" [{lo * scale:+,.2f}, {hi * scale:+,.2f}]"
    else:
        text += " (no interval)"
    return text + f", n = {n} {unit_name}"


def _diff_verdict(diff: Mapping[str, Any], holds: bool | None) -> str:
    """'shown' or 'not shown' with where the interval lies."""
    if holds is True:
        return "shown"
    if holds is None:
        return "not shown: no interval"
    hi = diff.get("hi")
    if hi is not None and math.isfinite(hi) and hi < 0:
        return "not shown; the interval lies below 0"
    return "not shown; the interval includes 0"


# (metric name in a claim, what the report calls it, scale, unit)
_CLAIM_METRICS = (("reward", "reward AUC", 1.0, ""), ("success", "success AUC", 100.0, " pts"))


def _claim_md(title: str, claim: Mapping[str, Any] | None, unchecked: str,
              per_metric: Callable[[str, str, float, str], str]) -> str:
    """One claim's line: its verdict, then ``per_metric`` of each metric it was measured on."""
    if claim is None:
        return f"- {title}: not checkable, {unchecked}"
    text = f"- {title} **{claim['verdict']}**."
    for name, what, scale, unit in _CLAIM_METRICS:
        if name in claim:
            text += per_metric(name, what, scale, unit)
    return text


def _claim1_md(summary: Mapping[str, Any], c1: Mapping[str, Any] | None, group: str = "unseen") -> str:
    lacking = [label(m) for m in ("meta", "pre", "rand") if group not in summary["adaptation"].get(m, {})]

    def per_metric(name: str, what: str, scale: float, unit: str) -> str:
        parts = [f"Meta-RL − {label(m)} {_fmt_diff(d, 'task-seed pairs', scale, unit)} "
                 f"({_diff_verdict(d, d['holds'])})" for m, d in c1[name]["vs"].items()]
        lead = (f" Decided on the reward AUC over the {summary['settings']['auc_window']}, paired by (task, seed): "
                if name == "reward" else f" Reported on the {what} (success rate over the window, same rule): ")
        return lead + "; ".join(parts) + "."

    text = _claim_md(f"Claim 1 (Meta-RL adapts faster on unseen tasks){_on(group)}", c1,
                     f"no {group}-task adaptation of {' / '.join(lacking)} in this run (needs Meta-RL and at least "
                     "one baseline).", per_metric)
    if c1 is not None:
        bands = [f"{label(m)} {_fmt_band(c1['meta_auc_unseen' if m == 'meta' else m])}"
                 for m in ["meta", *c1["compared_with"]]]
        text += f" {group.capitalize()} reward AUC per method, mean [95% CI]: " + "; ".join(bands) + "."
        if c1["missing"]:
            text += f" Not run: {', '.join(label(m) for m in c1['missing'])}."
    return text


def _on(group: str) -> str:
    """The title suffix of a claim decided on the second unseen distribution."""
    return " — on the sampled unseen tasks" if group == "sampled" else ""


def _claim2_md(summary: Mapping[str, Any], c2: Mapping[str, Any] | None, group: str = "unseen") -> str:
    have = [f"{label(m)} on {', '.join(g)}" for m, g in summary["adaptation"].items() if m in ("meta", "pre")]

    def per_metric(name: str, what: str, scale: float, unit: str) -> str:
        c = c2[name]
        lead = (f" Decided on Pre-RL's seen − {group} {what} gap minus Meta-RL's, paired by seed: " if name == "reward"
                else f" Reported on the {what} gap (same rule): ")
        return (lead + f"{_fmt_diff(c['difference'], 'seeds', scale, unit)} "
                f"({_diff_verdict(c['difference'], c['holds'])}); gap per seed Meta-RL "
                f"{_fmt_ci(c['meta_gap'], scale, 2, unit)}, Pre-RL {_fmt_ci(c['pre_gap'], scale, 2, unit)}.")

    text = _claim_md(f"Claim 2 (Meta-RL generalises better than Pre-RL){_on(group)}", c2,
                     f"it needs Meta-RL and Pre-RL on both seen and {group} tasks (this run has "
                     f"{'; '.join(have) or 'neither'}).", per_metric)
    if c2 is not None:
        text += (f" Final success-rate gap Meta-RL {_fmt(c2['meta_final_success_gap'] * 100, 1)} pts vs Pre-RL "
                 f"{_fmt(c2['pre_final_success_gap'] * 100, 1)} pts.")
    return text


def _claims_md(summary: Mapping[str, Any]) -> list[str]:
    claims = summary["claims"]
    return ["## Claims", "",
            "One rule for both claims: a claim is **shown** only when the 95% Student-t interval of the paired "
            "difference it rests on excludes 0 in the claimed direction (above 0), otherwise it is **not shown**; "
            "a point estimate never decides. Each claim is decided on the reward AUC and reported on the "
            "success AUC by the same rule.", "",
            _claim1_md(summary, claims.get("claim1")), _claim2_md(summary, claims.get("claim2")),
            *([_claim1_md(summary, claims.get("claim1_sampled"), "sampled"),
               _claim2_md(summary, claims.get("claim2_sampled"), "sampled")]
              if "sampled" in summary["groups"] else []), ""]


def _results_md(summary: Mapping[str, Any]) -> list[str]:
    window = summary["settings"]["auc_window"]
    header = ["Method", "Group", "Pairs", "Episodes", "Reward", "Success rate", "Collision rate",
              "Route completion", "Final success", "Reward AUC", "Success AUC"]
    body = []
    for m, groups in summary["adaptation"].items():
        for g, st in groups.items():
            s, o = st["pooled"], st["pooled"]["overall"]
            body.append([label(m), g, str(s["n_pairs"]), f"{s['n_episodes']:,}", _fmt_ci(o["reward"]),
                         _fmt_ci(o["success_rate"], 100, 1, "%"), _fmt_ci(o["collision_rate"], 100, 1, "%"),
                         _fmt_ci(o["route_completion"], 100, 1, "%"), _fmt_ci(s["final_success"], 100, 1, "%"),
                         _fmt_ci(s["auc"]), _fmt_ci(s.get("success_auc"), 100, 1, "%")])
    lines = ["## Adaptation results", "", "Reward and rates are over all adaptation episodes; final success is over "
             f"episodes ending in the last {FINAL_FRACTION:.0%} of the adaptation run; reward AUC is the mean reward "
             f"curve and success AUC the mean success-rate curve over the {window}.", ""]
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
    lines += _table(["Method", "Group", "Seed", "Tasks", "Reward AUC", "Success AUC", "Success rate",
                     "Final success"],
                    [[label(m), g, str(seed), str(ss["n_pairs"]), _fmt_ci(ss["auc"]),
                      _fmt_ci(ss.get("success_auc"), 100, 1, "%"),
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
        success_gap = gap.get("success_auc")
        body.append([label(m), _fmt_ci(s["auc"]), _fmt_ci(u["auc"]), _fmt(gap["auc"]),
                     _fmt_ci(gap.get("auc_per_seed")),
                     _fmt(None if success_gap is None else success_gap * 100, 1) + " pts",
                     _fmt_ci(s["final_success"], 100, 1, "%"), _fmt_ci(u["final_success"], 100, 1, "%"),
                     _fmt(gap["final_success"] * 100, 1) + " pts"])
    return ["## Generalisation gap (seen − unseen)", "", "Gap per seed: mean and 95% interval over seeds of each "
            "seed's seen − unseen reward AUC.", ""] + _table(
        ["Method", "Reward AUC seen", "Reward AUC unseen", "Reward AUC gap", "Gap per seed", "Success AUC gap",
         "Final success seen", "Final success unseen", "Final success gap"], body) + [""]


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


def _evaluations_md(summary: Mapping[str, Any]) -> list[str]:
    evals = summary.get("evaluations") or {}
    if summary.get("evaluation_unit") == "env_steps":
        return _evaluations_steps_md(evals)
    lines = ["## Mean-action success after k updates", ""]
    if not evals:
        return lines + ["No `adapt-eval` rows (set `adapt.eval_at`, e.g. [0, 1, 10, 50, 100, 500], to evaluate "
                        "each stream's policy with its mean action after k updates).", ""]
    ks = sorted({k for groups in evals.values() for cells in groups.values() for k in cells}, key=eval_point_key)
    body = []
    for m, groups in evals.items():
        for g, cells in groups.items():
            body.append([label(m), g, *[_fmt_ci(cells[k]["success"], 100, 0, "%") if k in cells else "–" for k in ks]])
    return (lines + ["Success rate of mean-action evaluation episodes (separate envs; the stream goes on "
                     "undisturbed) after k accepted updates, mean over (task, seed) pairs with its 95% interval; "
                     "'final' is a stream's last policy when it ended short of the largest k (rejected updates "
                     "do not count).", ""]
            + _table(["Method", "Group", *[f"k={k}" for k in ks]], body) + [""])


def _evaluations_steps_md(evals: Mapping[str, Any]) -> list[str]:
    """The table of :func:`_evaluations_md` for points in adaptation env steps (``adapt.eval_steps``)."""
    ks = sorted({k for groups in evals.values() for cells in groups.values() for k in cells}, key=eval_point_key)
    body = [[label(m), g, *[_fmt_ci(cells[k]["success"], 100, 0, "%") if k in cells else "–" for k in ks]]
            for m, groups in evals.items() for g, cells in groups.items()]
    return (["## Mean-action success after k adaptation env steps", "",
             "Success rate of mean-action evaluation episodes (separate envs; the stream goes on undisturbed) "
             "after k env steps of adaptation, mean over (task, seed) pairs with its 95% interval; 'final' is a "
             "stream's last policy when it ended short of the largest k.", ""]
            + _table(["Method", "Group", *[f"{k} steps" if k != "final" else k for k in ks]], body) + [""])


def _fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    if seconds < 120:
        return f"{seconds:,.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:,.1f} min"
    return f"{seconds / 3600:,.2f} h"


def collapsed_seeds(summary: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(phase, seed) of every training run the collapse check flagged (:mod:`adaptdrive.health`)."""
    return [(phase, seed) for phase, seeds in (summary.get("training") or {}).items()
            for seed, t in seeds.items() if (t.get("health") or {}).get("collapsed")]


def _collapse_warning(summary: Mapping[str, Any]) -> list[str]:
    bad = collapsed_seeds(summary)
    if not bad:
        return []
    return [f"**Warning: collapsed training seed(s): {', '.join(f'{p} seed {s}' for p, s in bad)}** (no episode "
            "ends, reward flat; section *Training per seed*). The pooled numbers below include their adaptation "
            "runs; read the per-seed rows.", ""]


def _training_md(summary: Mapping[str, Any]) -> list[str]:
    training = summary.get("training") or {}
    if not training:
        return []
    body = []
    for phase, seeds in training.items():
        for seed, t in seeds.items():
            h = t.get("health") or {}
            body.append([phase, str(seed), str(t["iterations"]), _fmt(t.get("env_steps")),
                         _fmt(h.get("episodes_per_iteration"), 1), _fmt(h.get("reward_per_step"), 4),
                         _fmt(h.get("critic_loss"), 3),
                         ("**collapsed**: " + str(h.get("reason", ""))) if h.get("collapsed") else "no"])
    window = next((t.get("health", {}).get("window") for ss in training.values() for t in ss.values()), None)
    return (["## Training per seed", "",
             f"Over each run's last {window} iterations: episodes ended per iteration, reward per env step and "
             "`critic/loss` (Pre-RL: its critic's loss; Meta-RL: the loss its outer critic step minimised), and the "
             "collapse check (`adaptdrive/health.py`).", ""]
            + _table(["Phase", "Seed", "Iterations", "Env steps", "Episodes / it.", "Reward / step", "Critic loss",
                      "Collapsed"], body) + [""])


def _compute_md(summary: Mapping[str, Any]) -> list[str]:
    comp = summary["compute"]
    if not comp:
        return ["## Compute", "", "No compute record (no run.json compute, no iteration rows).", ""]
    body = [[phase, _fmt_duration(c["wall_s"]),
             _fmt(None if c["env_steps"] is None else int(c["env_steps"])), _fmt(c.get("steps_per_s"), 1),
             c["source"]]
            for phase, c in comp.items()]
    return ["## Compute", ""] + _table(["Phase", "Wall time", "Env steps", "Steps/s", "Source"], body) + [""]


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{x * 100:,.1f}%"


def _updates_md(summary: Mapping[str, Any]) -> list[str]:
    counts = summary.get("updates") or {}
    lines = ["## Test-time updates", ""]
    if not counts:
        return lines + ["No `adapt-stream` rows in metrics.jsonl (the run ended no adaptation stream, or predates "
                        "them): no update counts.", ""]
    lines += ["Mean over adaptation streams (one per task and seed): updates accepted; of all update attempts, the "
              "fraction rejected (non-finite, or shrunk to nothing by the trust region) and the fraction shrunk to "
              "nothing (no step); of the trust-region updates, the fraction whose step was shrunk at all (no-step "
              "ones included; – without `adapt.max_kl`).", ""]
    body = [[label(m), g, str(c["streams"]), _fmt(c["updates"], 1), _pct(c["rejected_fraction"]),
             _pct(c["no_step_fraction"]), _pct(c["shrunk_fraction"])]
            for m, groups in counts.items() for g, c in groups.items()]
    return lines + _table(["Method", "Group", "Streams", "Updates", "Rejected", "No step", "Shrunk"], body) + [""]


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
    parts = [_md_header(summary, run_dir, notes), _collapse_warning(summary), _claims_md(summary),
             _results_md(summary), _gap_md(summary), _few_shot_md(summary), _evaluations_md(summary),
             _updates_md(summary), _training_md(summary), _compute_md(summary), _figures_md(figures, summary)]
    return "\n".join(line for part in parts for line in part)
