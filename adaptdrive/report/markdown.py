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
    rules = summary.get("rules") or {}
    batches = {int(r.get("steps_per_update") or 0) for r in rules.values()}
    if len(batches) > 1:  # the methods' rules differ: an update is not one amount of experience
        lines.append(f"- Adaptation: {cfg['adapt_steps']:,} env steps per task, each method with its own rule "
                     "(below); largest env_steps logged " f"{cfg['max_env_steps_seen']:,}")
    else:
        lines.append(f"- Adaptation: {cfg['adapt_steps']:,} env steps per task, {cfg['steps_per_update']} env steps "
                     f"per update ({cfg['adapt_steps'] // cfg['steps_per_update']:,} updates); largest env_steps "
                     f"logged {cfg['max_env_steps_seen']:,}")
    if rules:
        lines.append("- Rules: " + "; ".join(f"{label(m)} {_rule_text(r)}" for m, r in rules.items()
                                             if m in summary["methods"]))
    bad = summary.get("collapsed") or []
    lines.append("- Collapsed training seeds (adaptdrive/health.py; run.json `collapsed` and the iteration rows): "
                 + ("; ".join(f"**{c['phase']} seed {c['seed']}** ({c['reason']}; {c['source']})" for c in bad)
                    if bad else "none"))
    lines.append(f"- Methods: {', '.join(label(m) for m in summary['methods'])}; groups: "
                 f"{', '.join(summary['groups'])}")
    lines += [f"- Note: {n}" for n in notes]
    lines.append("- Statistics are per (task, seed) pair, then mean over pairs; ± is the 95% Student-t "
                 "confidence half-width over pairs (none with a single pair).")
    return lines + [""]


def _rule_text(r: Mapping[str, Any]) -> str:
    """'ppo, 2,000 steps per update, lr 0.0001 / 0.0003' of a run.json rule record."""
    text = f"{r.get('rule')}, {int(r.get('steps_per_update') or 0):,} steps per update"
    if r.get("lr") is not None and r.get("critic_lr") is not None:
        text += f", lr {float(r['lr']):g} / {float(r['critic_lr']):g}"
    extra = [f"{k} {r[k]:g}" for k in ("max_kl", "anchor_kl") if isinstance(r.get(k), (int, float)) and r[k]]
    if r.get("critic_warmup_steps"):
        extra.append(f"critic warm-up {int(r['critic_warmup_steps']):,}")
    if r.get("lr_schedule", "constant") != "constant":
        extra.append(f"{r['lr_schedule']} step-size decay")
    if r.get("params", "all") != "all":
        extra.append(f"{r['params']} only")
    return text + (f" ({', '.join(extra)})" if extra else "")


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
        text += _success_at_sentence(c1.get("success_at") or {}, _unit_word(summary))
        bands = [f"{label(m)} {_fmt_band(c1['meta_auc_unseen' if m == 'meta' else m])}"
                 for m in ["meta", *c1["compared_with"]]]
        text += f" {group.capitalize()} reward AUC per method, mean [95% CI]: " + "; ".join(bands) + "."
        if c1["missing"]:
            text += f" Not run: {', '.join(label(m) for m in c1['missing'])}."
    return text


def _unit_word(summary: Mapping[str, Any]) -> str:
    return "env steps" if summary.get("evaluation_unit") == "env_steps" else "updates"


def _on(group: str) -> str:
    """The title suffix of a claim decided on the second unseen distribution, or reported beside the unseen groups."""
    if group == "heldout":
        return " — beside them, on held-out maps with seen-range conditions (map generalisation, not an unseen group)"
    return " — on the sampled unseen tasks" if group == "sampled" else ""


def _ks(ks: Sequence[str], unit: str) -> str:
    return ", ".join(f"{int(k):,}" for k in ks) + f" {unit}"


def _success_at_sentence(at: Mapping[str, Mapping[str, Any]], unit: str, what: str = "mean-action success") -> str:
    """The claim's decisions on mean-action success after k env steps (or updates), one per k, in words."""
    if not at:
        return ""
    shown = [k for k, c in at.items() if c["holds"] is True]
    reach = [k for k, c in at.items() if c["holds"] is False]
    none = [k for k, c in at.items() if c["holds"] is None]
    parts = []
    if shown:
        parts.append(f"**shown** after {_ks(shown, unit)}")
    if reach:
        parts.append(f"not shown after {_ks(reach, unit)} (the interval reaches 0)")
    if none:
        parts.append(f"not shown after {_ks(none, unit)} (no interval: fewer than 2 units to pair)")
    return (f" On {what} after k adaptation {unit} (same rule, one decision per k; 0 is before "
            "adaptation; each difference in the table *Claims by metric*): " + "; ".join(parts) + ".")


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
        text += _success_at_sentence(c2.get("success_at") or {}, _unit_word(summary),
                                     f"Pre-RL's seen − {group} drop of mean-action success minus Meta-RL's")
        text += (f" Final success-rate gap Meta-RL {_fmt(c2['meta_final_success_gap'] * 100, 1)} pts vs Pre-RL "
                 f"{_fmt(c2['pre_final_success_gap'] * 100, 1)} pts.")
    return text


#: The claims of each group, in report order: (results key suffix, group).
_CLAIM_GROUPS = (("", "unseen"), ("_sampled", "sampled"), ("_heldout", "heldout"))


def _claims_md(summary: Mapping[str, Any]) -> list[str]:
    claims = summary["claims"]
    lines = ["## Claims", "",
             "One rule for both claims: a claim is **shown** only when the 95% Student-t interval of the paired "
             "difference it rests on excludes 0 in the claimed direction (above 0), otherwise it is **not shown**; "
             "a point estimate never decides. Each claim is decided on the reward AUC and reported, by the same "
             "rule, on the success AUC and on the mean-action success after k adaptation "
             f"{_unit_word(summary)}. It is decided on every unseen group the run adapted on (unseen, sampled); "
             "held-out maps with seen-range conditions are reported beside them.", ""]
    for suffix, group in _CLAIM_GROUPS:
        if group == "unseen" or group in summary["groups"]:
            lines += [_claim1_md(summary, claims.get(f"claim1{suffix}"), group),
                      _claim2_md(summary, claims.get(f"claim2{suffix}"), group)]
    return lines + [""] + _claims_table_md(summary)


def _verdict_cell(holds: bool | None) -> str:
    if holds is True:
        return "**shown**"
    return "not shown: no interval" if holds is None else "not shown: the interval reaches 0"


def _claims_table_md(summary: Mapping[str, Any]) -> list[str]:
    """Every decision of both claims: one row per (claim, group, metric), each difference with its n."""
    claims = summary["claims"]
    unit = _unit_word(summary)
    body = []
    for suffix, group in _CLAIM_GROUPS:
        c1, c2 = claims.get(f"claim1{suffix}"), claims.get(f"claim2{suffix}")
        metrics: list[tuple[str, str, float, str]] = [("reward", "reward AUC", 1.0, ""),
                                                      ("success", "success AUC", 100.0, " pts")]
        if c1 is not None:
            rows = [(what, c1[name], scale, u) for name, what, scale, u in metrics if name in c1]
            rows += [(f"success after {int(k):,} {unit}", c, 100.0, " pts")
                     for k, c in (c1.get("success_at") or {}).items()]
            for what, c, scale, u in rows:
                cell = "; ".join(f"vs {label(m)} {_fmt_diff(d, 'pairs', scale, u)}" for m, d in c["vs"].items())
                body.append(["1 (Meta-RL − baseline)", group, what, cell, _verdict_cell(c["holds"])])
        if c2 is not None:
            rows = [(what, c2[name], scale, u) for name, what, scale, u in metrics if name in c2]
            rows += [(f"success after {int(k):,} {unit}", c, 100.0, " pts")
                     for k, c in (c2.get("success_at") or {}).items()]
            for what, c, scale, u in rows:
                body.append(["2 (Pre-RL's drop − Meta-RL's)", group, f"seen − {group} {what}",
                             _fmt_diff(c["difference"], "seeds", scale, u), _verdict_cell(c["holds"])])
    if not body:
        return []
    return (["### Claims by metric", "",
             "Claim 1: Meta-RL minus each baseline, paired by (task, seed); claim 2: Pre-RL's seen − group drop "
             "minus Meta-RL's, paired by seed; mean [95% interval], n units. Success differences in percentage "
             "points.", ""]
            + _table(["Claim", "Group", "Metric", "Difference", "Verdict"], body) + [""])


def _selection_md(summary: Mapping[str, Any]) -> list[str]:
    """The rules each method adapted with, as the validation selection chose them, and the grid's scores."""
    sel = summary.get("selection")
    if not sel:
        return []
    budget = sel.get("budget") or {}
    chosen = sel.get("chosen") or {}
    scores = sel.get("scores") or {}
    pts = ", ".join(f"{int(p):,}" for p in budget.get("eval_steps") or [])
    trained = sel.get("trained_seed")
    lines = ["## Test-time rules, chosen on the validation tasks", "",
             f"Each method adapts with the rule the selection chose for it on the validation tasks only "
             f"({len(sel.get('tasks') or [])}: {', '.join(sel.get('tasks') or [])}; seeds "
             f"{', '.join(str(x) for x in sel.get('seeds') or [])}; {int(budget.get('steps') or 0):,} env steps per "
             f"stream, mean-action success at {pts} env steps, {budget.get('eval_episodes', '?')} episode(s) per "
             "point)" + (f", from seed {trained}'s trained checkpoints (one selection for every seed)"
                         if trained is not None else "")
             + ", then frozen for every seed and group; the choice is the highest success AUC, ties broken by the "
             f"route-completion AUC, then grid order (`{sel.get('path', 'selection.json')}`). Pre-RL with its "
             "selected rule is the tuned fine-tuning baseline: the grid's PPO rules fine-tune the Pre-RL policy "
             "with its own update at several step sizes and batch sizes.", ""]
    body = []
    for m in ordered(chosen, METHODS):
        c = chosen[m]
        r = c.get("rule") or {}
        sc = (scores.get(m) or {}).get(c.get("label")) or {}
        keys = (f"{r.get('rule')}, {int(r.get('steps_per_update') or 0):,} steps per update, lr {r.get('lr'):g} / "
                f"{r.get('critic_lr'):g}" if r.get("lr") is not None and r.get("critic_lr") is not None else str(r))
        body.append([label(m), f"`{c.get('label')}`", keys, _fmt(sc.get("auc"), 3), _fmt(sc.get("route_auc"), 3)])
    lines += _table(["Method", "Chosen rule", "Rule", "Success AUC (validation)", "Route AUC (validation)"], body) + [""]
    rules = list(sel.get("grid") or {})
    if rules and scores:
        lines += ["Every grid rule's validation success AUC / route-completion AUC:", ""]
        lines += _table(["Method", *[f"`{r}`" for r in rules]],
                        [[label(m), *[f"{_fmt((scores[m].get(r) or {}).get('auc'), 3)} / "
                                      f"{_fmt((scores[m].get(r) or {}).get('route_auc'), 3)}" for r in rules]]
                         for m in ordered(scores, METHODS)]) + [""]
    return lines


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
    if _by_steps(summary):
        lines += ["(No table of success after k updates: the run evaluated in env steps, and the methods' rules "
                  "may update on batches of different sizes, so k updates is not one amount of experience; the "
                  "few-shot table below is in env steps.)", ""]
    else:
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


def _by_steps(summary: Mapping[str, Any]) -> bool:
    """Whether the run evaluated the streams' mean action at env-step points (``adapt.eval_steps``)."""
    return summary.get("evaluation_unit") == "env_steps" and bool(summary.get("evaluations"))


def _few_shot_steps_md(summary: Mapping[str, Any]) -> list[str]:
    """The few-shot table in adaptation env steps (mean-action evaluations), pooled and per seed."""
    evals = summary["evaluations"]
    ks = sorted({k for gs in evals.values() for cells in gs.values() for k in cells}, key=eval_point_key)
    body = []
    for m, groups in evals.items():
        for g, cells in groups.items():
            body.append([label(m), g, *[(f"{_fmt_ci(cells[k]['success'], 100, 0, '%')} / "
                                         f"{_fmt((cells[k].get('reward') or {}).get('mean'), 1)} "
                                         f"(n={(cells[k]['success'] or {}).get('n', 0)})") if k in cells else "–"
                                        for k in ks]])
    head = [f"{int(k):,}" if k != "final" else "final" for k in ks]
    lines = ["## Few-shot adaptation in env steps", "",
             "Mean-action success [95% interval] / mean episode reward of the evaluation episodes (separate envs; "
             "the stream goes on undisturbed) after k env steps of adaptation, over (task, seed) pairs (n = pairs; "
             "each pair's value is the mean of its episodes at that point); 0 is before adaptation; 'final' is a "
             "stream's last policy when it ended short of the largest k.", ""]
    lines += _table(["Method", "Group", *head], body) + [""]
    per_seed = summary.get("evaluations_per_seed") or {}
    if per_seed:
        pks = sorted({k for gs in per_seed.values() for ss in gs.values() for cells in ss.values() for k in cells},
                     key=eval_point_key)
        rows = [[label(m), g, seed, *[_fmt_ci(cells.get(k), 100, 0, "%") if k in cells else "–" for k in pks]]
                for m, gs in per_seed.items() for g, ss in gs.items() for seed, cells in ss.items()]
        lines += ["Per seed (mean over the seed's tasks, 95% interval over them):", ""]
        lines += _table(["Method", "Group", "Seed", *[f"{int(k):,}" for k in pks]], rows) + [""]
    return lines


def _few_shot_md(summary: Mapping[str, Any]) -> list[str]:
    if _by_steps(summary):
        return _few_shot_steps_md(summary)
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
    if _by_steps(summary):
        return []  # the few-shot table in env steps is this table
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


def _fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    if seconds < 120:
        return f"{seconds:,.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:,.1f} min"
    return f"{seconds / 3600:,.2f} h"


def collapsed_seeds(summary: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(phase, seed) of every training run the collapse check flagged (:mod:`adaptdrive.health`; run.json's record too)."""
    if "collapsed" in summary:
        return [(c["phase"], str(c["seed"])) for c in summary["collapsed"]]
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


def _rule_cell(rule: Mapping[str, Any] | None) -> str:
    """A method's test-time rule in a table cell (``–`` where the run did not record it)."""
    return f"`{rule['rule']}`" if rule and rule.get("rule") else "–"


def _updates_md(summary: Mapping[str, Any]) -> list[str]:
    counts = summary.get("updates") or {}
    lines = ["## Test-time updates", ""]
    if not counts:
        return lines + ["No `adapt-stream` rows in metrics.jsonl (the run ended no adaptation stream, or predates "
                        "them): no update counts.", ""]
    rules = summary.get("rules") or {}
    lines += ["Mean over adaptation streams (one per task and seed): updates accepted; of all update attempts, the "
              "fraction rejected (non-finite, or shrunk to nothing by the trust region) and the fraction shrunk to "
              "nothing (no step); of the trust-region updates, the fraction whose step was shrunk at all (no-step "
              "ones included; – without `adapt.max_kl`). The rule `none` takes its batches as updates that move "
              "nothing, so its streams count updates and never change a parameter.", ""]
    body = [[label(m), g, _rule_cell(rules.get(m)), str(c["streams"]), _fmt(c["updates"], 1),
             _pct(c["rejected_fraction"]), _pct(c["no_step_fraction"]), _pct(c["shrunk_fraction"])]
            for m, groups in counts.items() for g, c in groups.items()]
    return lines + _table(["Method", "Group", "Rule", "Streams", "Updates", "Rejected", "No step", "Shrunk"],
                          body) + [""]


#: The figures the report leads with, one per claim.
CLAIM_FIGURES = ("claim1_success.png", "claim2_drop.png")


def _claim_figures_md(figures: Mapping[str, str]) -> list[str]:
    shown = [n for n in CLAIM_FIGURES if n in figures]
    if not shown:
        return []
    lines = ["## The two claims in two figures", ""]
    for name in shown:
        lines += [f"![{figures[name]}]({name})", "", f"*{figures[name]}.*", ""]
    return lines


def _figures_md(figures: Mapping[str, str], summary: Mapping[str, Any]) -> list[str]:
    lines = ["## Figures", ""]
    for name, caption in figures.items():
        if name not in CLAIM_FIGURES:
            lines += [f"![{caption}]({name})", "", f"*{caption}.*", ""]
    if "fig2_seen_unseen.png" not in figures:
        lines += ["Figure 2 (seen vs unseen) not drawn: the run adapted on one group only.", ""]
    if "training.png" not in figures:
        lines += ["No training figure: the metrics hold no training iterations.", ""]
    return lines


def render_markdown(summary: Mapping[str, Any], figures: Mapping[str, str], run_dir: Path,
                    notes: Sequence[str] = ()) -> str:
    """report.md text from a :func:`summarize` result and the figures written."""
    parts = [_md_header(summary, run_dir, notes), _collapse_warning(summary), _claim_figures_md(figures),
             _claims_md(summary), _selection_md(summary), _results_md(summary), _gap_md(summary),
             _few_shot_md(summary), _evaluations_md(summary), _updates_md(summary), _training_md(summary),
             _compute_md(summary), _figures_md(figures, summary)]
    return "\n".join(line for part in parts for line in part)
