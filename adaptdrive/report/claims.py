"""The paper's two claims, decided from the per-(method, group) statistics of a summary.

* Claim 1, Meta-RL adapts faster on unseen tasks: the lower end of Meta-RL's 95% interval of the
  unseen-task AUC lies above the upper end of every baseline's (undecided without intervals).
* Claim 2, Meta-RL generalises better than Pre-RL: its seen - unseen AUC gap is smaller.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from adaptdrive.report.stats import mean_ci


def claim1(table: Mapping[str, Mapping[str, Any]]) -> dict[str, Any] | None:
    """Meta-RL adapts faster on unseen tasks: its AUC CI lies above the others' CIs."""
    if "unseen" not in table.get("meta", {}):
        return None
    others = [m for m in ("pre", "rand") if "unseen" in table.get(m, {})]
    if not others:
        return None
    band = {m: table[m]["unseen"]["pooled"]["auc"] for m in ["meta", *others]}
    out: dict[str, Any] = {f"{m}_auc_unseen" if m == "meta" else m: [band[m]["lo"], band[m]["mean"], band[m]["hi"]]
                           for m in band}
    out["compared_with"] = others
    out["missing"] = [m for m in ("pre", "rand") if m not in others]
    bounds = [band["meta"]["lo"]] + [band[m]["hi"] for m in others]
    if not all(math.isfinite(b) for b in bounds):
        out.update(holds=None, margin=None, reason="no confidence interval (fewer than 2 task-seed pairs)")
        return out
    margin = band["meta"]["lo"] - max(band[m]["hi"] for m in others)
    out.update(holds=bool(margin > 0), margin=margin)
    return out


def claim2(table: Mapping[str, Mapping[str, Any]], gaps: Mapping[str, Any]) -> dict[str, Any] | None:
    """Meta-RL generalises better: its seen - unseen AUC gap is smaller than Pre-RL's."""
    if "meta" not in gaps or "pre" not in gaps:
        return None
    meta_gap, pre_gap = gaps["meta"]["auc"], gaps["pre"]["auc"]
    return {"meta_gap": meta_gap, "pre_gap": pre_gap, "holds": bool(meta_gap < pre_gap),
            "meta_gap_per_seed": gaps["meta"]["auc_per_seed"], "pre_gap_per_seed": gaps["pre"]["auc_per_seed"],
            "meta_final_success_gap": gaps["meta"]["final_success"],
            "pre_final_success_gap": gaps["pre"]["final_success"]}


def generalization_gaps(table: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Seen - unseen differences of AUC and final success, pooled and per seed (CI over seeds)."""
    out = {}
    for method, groups in table.items():
        if "seen" not in groups or "unseen" not in groups:
            continue
        s, u = groups["seen"], groups["unseen"]
        seeds = sorted(set(s["per_seed"]) & set(u["per_seed"]))
        per_seed = [s["per_seed"][k]["auc"]["mean"] - u["per_seed"][k]["auc"]["mean"] for k in seeds]
        out[method] = {"auc": s["pooled"]["auc"]["mean"] - u["pooled"]["auc"]["mean"],
                       "auc_per_seed": mean_ci(per_seed),
                       "final_success": s["pooled"]["final_success"]["mean"] - u["pooled"]["final_success"]["mean"]}
    return out
