"""The paper's two claims, decided by one rule from the per-(method, group) statistics of a summary.

The rule, for both claims: a claim is **shown** only when the two-sided 95% Student-t interval of
the *paired difference* it rests on excludes 0 in the claimed direction; otherwise it is **not
shown** (an interval that lies wholly on the other side of 0 is still just "not shown" here; the
report says where the interval lies). Point estimates never decide.

* Claim 1, Meta-RL adapts faster on unseen tasks: Meta-RL's unseen-task AUC minus each baseline's
  (Pre-RL, Rand-RL, and Pre-RL fine-tuned with Adam where it ran), paired by (task, seed) pair;
  shown only when shown against every baseline run.
* Claim 2, Meta-RL generalises better than Pre-RL: Pre-RL's seen - unseen AUC gap minus Meta-RL's,
  paired by seed; shown when its interval lies above 0.

Both claims are decided on each unseen group a run adapted on: ``unseen`` (the task file's list)
and ``sampled`` (a second unseen distribution, drawn); ``heldout`` (seen-range conditions on
held-out maps) is reported beside them by the same rule, as map generalisation alone.

Each claim is decided on the AUC of reward and reported, by the same rule, on the AUC of success
(the success rate over the same window) and, where the run evaluated the streams' mean action
(``adapt-eval`` rows), on the **success after k adaptation env steps** (or updates), one decision
per point k (``success_at``). ``holds`` is True (shown), False (not shown: the interval reaches 0)
or None (not shown: no interval, fewer than two units to pair); ``verdict`` is "shown" or "not
shown".
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

from adaptdrive.report.stats import mean_ci, paired_difference

RULE = ("shown only when the 95% t interval of the paired difference excludes 0 in the claimed direction; "
        "otherwise not shown")
#: (name, statistic of a group's summary): the first decides a claim, the others are reported with it.
CLAIM_METRICS: tuple[tuple[str, str], ...] = (("reward", "auc"), ("success", "success_auc"))
#: The baselines claim 1 compares Meta-RL with, in report order.
BASELINES: tuple[str, ...] = ("pre", "rand", "pre-ft", "pre-adam")
#: The groups both claims are decided on (the unseen ones), then the one reported beside them.
UNSEEN_GROUPS: tuple[str, ...] = ("unseen", "sampled")
CLAIM_GROUPS: tuple[str, ...] = (*UNSEEN_GROUPS, "heldout")
#: {method: {group: {k: {(task, seed): value}}}}: each pair's mean-action success at point k.
PairValues = Mapping[str, Mapping[str, Mapping[str, Mapping[tuple[str, int], float]]]]


def point_key(k: str) -> int:
    """Sort key of an evaluation point written as a string."""
    return int(k)


def seed_means(values: Mapping[tuple[str, int], float]) -> dict[int, float]:
    """Per seed, the mean over its tasks of (task, seed) values."""
    by: dict[int, list[float]] = {}
    for (_, seed), v in values.items():
        if v is not None and math.isfinite(v):
            by.setdefault(int(seed), []).append(float(v))
    return {s: sum(v) / len(v) for s, v in by.items()}


def decide(diff: Mapping[str, Any]) -> bool | None:
    """The rule on one difference (claimed direction: above 0).

    Args:
        diff: ``{"lo", ...}`` from :func:`adaptdrive.report.stats.paired_difference`.

    Returns:
        True when the interval's lower end is above 0, False when the interval reaches 0 or
        below, None when there is no interval (fewer than two units).
    """
    lo = diff.get("lo")
    if lo is None or not math.isfinite(lo):
        return None
    return bool(lo > 0)


def combine(decisions: Sequence[bool | None]) -> bool | None:
    """All of several decisions: True only if every one is True; False if any is False; else None."""
    if decisions and all(d is True for d in decisions):
        return True
    if any(d is False for d in decisions):
        return False
    return None


def verdict(holds: bool | None) -> str:
    """"shown" or "not shown"."""
    return "shown" if holds is True else "not shown"


def _per_pair(auc: Mapping[str, Any] | None) -> dict[tuple[str, int], float]:
    return {(p["task"], p["seed"]): p["auc"] for p in (auc or {}).get("per_pair", [])}


def _band(stats: Mapping[str, Any]) -> list[float]:
    return [stats["lo"], stats["mean"], stats["hi"]]


def claim1(table: Mapping[str, Mapping[str, Any]], group: str = "unseen",
           evals: PairValues | None = None) -> dict[str, Any] | None:
    """Meta-RL adapts faster on unseen tasks: Meta-RL - baseline AUC, paired by (task, seed), above 0.

    Args:
        table: ``{method: {group: {"pooled": stats, ...}}}`` as built by :func:`summarize`.
        group: the unseen group it is decided on (``unseen`` or ``sampled``; ``heldout`` beside them).
        evals: each pair's mean-action success per point k (:func:`~adaptdrive.report.summary.eval_pair_values`):
            adds ``"success_at": {k: {"vs": {baseline: difference + "holds"}, "holds"}}``, one decision
            per point that Meta-RL and a baseline share.

    Returns:
        None without Meta-RL or any baseline on unseen tasks; else ``{"rule", "unit", "decided_on",
        "compared_with", "missing", "meta_auc_unseen" and one [lo, mean, hi] band per baseline,
        metric name ("reward", "success"): {"vs": {baseline: difference + "holds"}, "holds"},
        "holds", "verdict"}`` and ``"reason"`` when ``holds`` is None.
    """
    if group not in table.get("meta", {}):
        return None
    others = [m for m in BASELINES if group in table.get(m, {})]
    if not others:
        return None
    unseen = {m: table[m][group]["pooled"] for m in ["meta", *others]}
    out: dict[str, Any] = {"rule": RULE, "unit": "(task, seed) pair", "decided_on": "reward", "group": group,
                           "compared_with": others, "missing": [m for m in ("pre", "rand") if m not in others],
                           "meta_auc_unseen": _band(unseen["meta"]["auc"])}
    out.update({m: _band(unseen[m]["auc"]) for m in others})
    for name, key in CLAIM_METRICS:
        per = {m: _per_pair(unseen[m].get(key)) for m in unseen}
        vs = {}
        for m in others:
            diff = paired_difference(per["meta"], per[m])
            vs[m] = {**diff, "holds": decide(diff)}
        out[name] = {"vs": vs, "holds": combine([v["holds"] for v in vs.values()])}
    at = _success_at_vs(evals or {}, group, others)
    if at:
        out["success_at"] = at
    out["holds"] = out["reward"]["holds"]
    out["verdict"] = verdict(out["holds"])
    if out["holds"] is None:
        out["reason"] = ("no confidence interval of the difference (fewer than 2 task-seed pairs that Meta-RL "
                         "shares with a baseline)")
    return out


def _success_at_vs(evals: PairValues, group: str, others: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per point k: Meta-RL's mean-action success minus each baseline's, paired by (task, seed), and the rule on it."""
    meta = (evals.get("meta") or {}).get(group) or {}
    out: dict[str, dict[str, Any]] = {}
    for k in sorted(meta, key=point_key):
        vs = {}
        for m in others:
            base = ((evals.get(m) or {}).get(group) or {}).get(k)
            if base is not None:
                diff = paired_difference(meta[k], base)
                vs[m] = {**diff, "holds": decide(diff)}
        if vs:
            out[k] = {"vs": vs, "holds": combine([v["holds"] for v in vs.values()])}
    return out


def claim2(table: Mapping[str, Mapping[str, Any]], gaps: Mapping[str, Any], group: str = "unseen") -> dict[str, Any] | None:
    """Meta-RL generalises better: Pre-RL's seen - unseen gap minus Meta-RL's, paired by seed, above 0.

    Args:
        table: The per-(method, group) statistics (unused beyond what ``gaps`` holds; kept for callers).
        gaps: :func:`generalization_gaps` of the table (for ``group``).
        group: the unseen group the gaps were taken to (``unseen`` or ``sampled``; a label here).

    Returns:
        None unless both Meta-RL and Pre-RL ran on seen and unseen tasks; else ``{"rule", "unit",
        "decided_on", "meta_gap", "pre_gap", "meta_gap_per_seed", "pre_gap_per_seed",
        "meta_final_success_gap", "pre_final_success_gap", metric name: {"difference", "meta_gap",
        "pre_gap", "holds"}, "holds", "verdict"}`` and ``"reason"`` when ``holds`` is None.
    """
    del table
    if "meta" not in gaps or "pre" not in gaps:
        return None
    meta, pre = gaps["meta"], gaps["pre"]
    out: dict[str, Any] = {"rule": RULE, "unit": "seed", "decided_on": "reward", "group": group,
                           "meta_gap": meta["auc"], "pre_gap": pre["auc"],
                           "meta_gap_per_seed": meta["auc_per_seed"], "pre_gap_per_seed": pre["auc_per_seed"],
                           "meta_final_success_gap": meta["final_success"],
                           "pre_final_success_gap": pre["final_success"]}
    for name, key in CLAIM_METRICS:
        diff = paired_difference(pre.get(f"{key}_by_seed", {}), meta.get(f"{key}_by_seed", {}))
        out[name] = {"difference": diff, "meta_gap": meta.get(f"{key}_per_seed"),
                     "pre_gap": pre.get(f"{key}_per_seed"), "holds": decide(diff)}
    at = {}
    for k in sorted(set(meta.get("success_at") or {}) & set(pre.get("success_at") or {}), key=point_key):
        m_at, p_at = meta["success_at"][k], pre["success_at"][k]
        diff = paired_difference(p_at["by_seed"], m_at["by_seed"])
        at[k] = {"difference": diff, "meta_gap": m_at["per_seed"], "pre_gap": p_at["per_seed"], "holds": decide(diff)}
    if at:
        out["success_at"] = at
    out["holds"] = out["reward"]["holds"]
    out["verdict"] = verdict(out["holds"])
    if out["holds"] is None:
        out["reason"] = "no confidence interval of the difference (fewer than 2 seeds with both gaps)"
    return out


def generalization_gaps(table: Mapping[str, Mapping[str, Any]], group: str = "unseen",
                        evals: PairValues | None = None) -> dict[str, Any]:
    """Seen - ``group`` differences of reward AUC, success AUC and final success, pooled and per seed.

    With ``evals`` (each pair's mean-action success per point k) also the drop of mean-action
    success at every point both groups were evaluated at: per seed, the mean over the seed's seen
    tasks minus the mean over its ``group`` tasks.

    Returns:
        ``{method: {"auc", "auc_by_seed": {seed: gap}, "auc_per_seed": mean and CI over seeds,
        "success_auc", "success_auc_by_seed", "success_auc_per_seed", "final_success",
        "success_at": {k: {"by_seed", "per_seed"}}}}`` for every method run on both groups.
    """
    out = {}
    for method, groups in table.items():
        if "seen" not in groups or group not in groups:
            continue
        s, u = groups["seen"], groups[group]
        seeds = sorted(set(s["per_seed"]) & set(u["per_seed"]))
        gap: dict[str, Any] = {}
        for _, key in CLAIM_METRICS:
            if key not in s["pooled"] or key not in u["pooled"]:
                continue
            by_seed = {k: s["per_seed"][k][key]["mean"] - u["per_seed"][k][key]["mean"] for k in seeds}
            gap.update({key: s["pooled"][key]["mean"] - u["pooled"][key]["mean"], f"{key}_by_seed": by_seed,
                        f"{key}_per_seed": mean_ci(by_seed.values())})
        gap["final_success"] = s["pooled"]["final_success"]["mean"] - u["pooled"]["final_success"]["mean"]
        ev = (evals or {}).get(method) or {}
        at = {}
        for k in sorted(set(ev.get("seen") or {}) & set(ev.get(group) or {}), key=point_key):
            s_seed, u_seed = seed_means(ev["seen"][k]), seed_means(ev[group][k])
            by_seed = {sd: s_seed[sd] - u_seed[sd] for sd in sorted(set(s_seed) & set(u_seed))}
            at[k] = {"by_seed": by_seed, "per_seed": mean_ci(by_seed.values())}
        if at:
            gap["success_at"] = at
        out[method] = gap
    return out
