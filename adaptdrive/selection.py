"""Choosing each method's test-time rule on the validation tasks, then freezing the choice.

The protocol (issue 23): every method (Meta-RL, Pre-RL, Rand-RL) runs every rule of the same
small grid with the same budget on the *validation* tasks only; each (method, rule) is scored by
its mean-action success AUC over the adaptation env steps (:func:`success_auc`, the trapezoid
under success vs env steps, divided by the last point, so 1.0 = success at every point), averaged
over (task, seed) pairs; the highest score wins per method (equal scores: the higher route-completion
AUC, then the earlier grid entry). The
choice is written as ``selection.json`` (:func:`write_selection`) and an evaluation on the unseen
(or seen) tasks reads it unchanged (``adapt.selection``, :func:`read_selection`).

Everything here is pure (rows in, a choice out); the runs themselves are
:meth:`adaptdrive.experiment.Experiment.select_rules`.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from adaptdrive.errors import UserError

FORMAT = "adaptdrive-selection/1"

#: The default grid: rule keys (``adapt.method_rules`` form) per label, the same for every method.
#: ``nn-sgd250``: the NN controller with the step meta-training's inner loop takes (SGD, alpha 0.1 and
#: omega 0.05 on ~256 transitions: configs/paper-embedded-v3.yaml), 250 env steps per update; PPO
#: fine-tuning (Pre-RL's own update) at 1e-4 on 2,000-step batches, at Pre-RL's peak step size (3e-4)
#: after a critic warm-up of one batch, at 3e-5 without a KL stop, held near its start
#: (``ppo2k-1e-4-anchor``: within a mean KL of 0.02 of the initialisation, ``adapt.anchor_kl``), and
#: on the output layers only (``ppo2k-head-3e-4-nokl``: ``adapt.params: head``, ANIL's inner-loop set).
#: Chosen by pilots and measured selections on validation tasks only (docs/adaptation.md, "The default
#: grid"); the batch sizes share a divisor of 250 so that streams of different rules still collect 250
#: steps per call. Until 2026-12-23 it held ``ppo1k-3e-4`` and ``ppo2k-3e-5`` (target KL 0.02) where the
#: last two stand: the KL stop cut most of those updates short (69 % of a 1e-4 rule's on the drawn
#: validation conditions, adaptation_nokl.json), and the head-only rule won the drawn suite's 10k validation
#: selection (adaptation_head.json).
DEFAULT_GRID: dict[str, dict[str, Any]] = {
    "nn-sgd250": {"rule": "nn-controller", "steps_per_update": 250, "optimizer": "sgd", "lr": 0.1,
                  "critic_lr": 0.05},
    "ppo2k-1e-4": {"rule": "ppo", "steps_per_update": 2000, "lr": 1.0e-4, "critic_lr": 3.0e-4, "epochs": 10,
                   "minibatches": 16, "target_kl": 0.02},
    "ppo2k-3e-4-warm": {"rule": "ppo", "steps_per_update": 2000, "lr": 3.0e-4, "critic_lr": 1.0e-3, "epochs": 10,
                        "minibatches": 16, "target_kl": 0.02, "critic_warmup_steps": 2000},
    "ppo2k-1e-4-anchor": {"rule": "ppo", "steps_per_update": 2000, "lr": 1.0e-4, "critic_lr": 3.0e-4, "epochs": 10,
                          "minibatches": 16, "target_kl": 0.02, "anchor_kl": 0.02},
    "ppo2k-3e-5-nokl": {"rule": "ppo", "steps_per_update": 2000, "lr": 3.0e-5, "critic_lr": 1.0e-4, "epochs": 10,
                        "minibatches": 16, "target_kl": 0.0},
    "ppo2k-head-3e-4-nokl": {"rule": "ppo", "steps_per_update": 2000, "lr": 3.0e-4, "critic_lr": 1.0e-3,
                             "epochs": 10, "minibatches": 16, "target_kl": 0.0, "params": "head"},
}

#: A stream label ``method@rule`` names one grid cell (``pre@ppo1k``).
SEP = "@"


def cell(method: str, rule: str) -> str:
    """The stream label of (method, grid rule)."""
    return f"{method}{SEP}{rule}"


def split_cell(label: str) -> tuple[str, str | None]:
    """(method, rule) of a stream label; rule None for a plain method name."""
    method, _, rule = label.partition(SEP)
    return method, (rule or None)


def success_auc(curve: Mapping[int, float]) -> float:
    """Trapezoid area under success vs env steps divided by the last point (a success rate in [0, 1]).

    ``curve`` maps env-step points to a success rate; a curve of one point is that point's value.
    """
    pts = sorted(curve)
    if not pts:
        return math.nan
    if len(pts) == 1 or pts[-1] == pts[0]:
        return float(curve[pts[0]])
    area = sum((b - a) * (curve[a] + curve[b]) / 2 for a, b in zip(pts, pts[1:], strict=False))
    return float(area / (pts[-1] - pts[0]))


def eval_curves(rows: Iterable[Mapping[str, Any]], upto: int | None = None, metric: str = "success"
                ) -> dict[tuple[str, str, str, int], dict[int, float]]:
    """Mean ``metric`` per env-step point of every (stream label, group, task, seed) from ``adapt-eval`` rows.

    Only rows with ``at_steps`` (``adapt.eval_steps``) count; with ``upto``, points above it are left out.
    """
    acc: dict[tuple[str, str, str, int], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r.get("kind") != "adapt-eval" or r.get("at_steps") is None:
            continue
        p = int(r["at_steps"])
        if upto is not None and p > upto:
            continue
        value = float(bool(r.get("success"))) if metric == "success" else float(r.get(metric) or 0.0)
        acc[(str(r["method"]), str(r["group"]), str(r["task"]), int(r["seed"]))][p].append(value)
    return {k: {p: sum(v) / len(v) for p, v in c.items()} for k, c in acc.items()}


def score_grid(curves: Mapping[tuple[str, str, str, int], Mapping[int, float]], methods: Sequence[str],
               rules: Sequence[str], zero_shot: Mapping[tuple[str, str], float] | None = None,
               group: str = "validation",
               route: Mapping[tuple[str, str, str, int], Mapping[int, float]] | None = None
               ) -> dict[str, dict[str, dict[str, Any]]]:
    """Success AUC of every (method, rule) over its (task, seed) pairs of ``group`` (and route completion's).

    ``zero_shot[(method, task)]`` is the success at 0 env steps where the streams were not evaluated
    there (one evaluation shared by every rule and seed: the initialisation is the same, so it adds
    the same to every rule of a method). ``route`` (:func:`eval_curves` of ``route_completion``)
    gives ``route_auc``, the tie-break where success does not tell the rules apart (e.g. no rule
    finishes a route yet); over the evaluated points only.

    Returns:
        ``{method: {rule: {"auc", "route_auc", "n": pairs, "pairs": {"task/seed": auc}}}}``.
    """
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for m in methods:
        for r in rules:
            per: dict[str, float] = {}
            per_route: list[float] = []
            for key, curve in curves.items():
                label, g, task, seed = key
                if label != cell(m, r) or g != group:
                    continue
                c = dict(curve)
                if zero_shot is not None and 0 not in c and (m, task) in zero_shot:
                    c[0] = float(zero_shot[(m, task)])
                per[f"{task}/{seed}"] = success_auc(c)
                if route is not None and key in route:
                    per_route.append(success_auc(route[key]))
            out.setdefault(m, {})[r] = {"auc": _mean(per.values()), "route_auc": _mean(per_route),
                                        "n": sum(math.isfinite(v) for v in per.values()), "pairs": per}
    return out


def _mean(values: Iterable[float]) -> float:
    vals = [v for v in values if math.isfinite(v)]
    return sum(vals) / len(vals) if vals else math.nan


def choose(scores: Mapping[str, Mapping[str, Mapping[str, Any]]], rules: Sequence[str]) -> dict[str, str]:
    """The rule of highest success AUC per method; equal AUCs: the higher route-completion AUC, then the earlier rule.

    Raises:
        UserError: a method with no scored rule (no evaluation rows for it).
    """
    chosen: dict[str, str] = {}
    for m, by_rule in scores.items():
        best, best_key = None, (-math.inf, -math.inf)
        for r in rules:
            auc = by_rule.get(r, {}).get("auc", math.nan)
            route = by_rule.get(r, {}).get("route_auc", math.nan)
            key = (auc, route if isinstance(route, float) and math.isfinite(route) else -math.inf)
            if isinstance(auc, float) and math.isfinite(auc) and key > best_key:
                best, best_key = r, key
        if best is None:
            raise UserError(f"selection: method {m!r} has no validation evaluations to choose from; were the "
                            "streams run with adapt.eval_steps?")
        chosen[m] = best
    return chosen


def write_selection(path: str | Path, *, grid: Mapping[str, Mapping[str, Any]], rules: Mapping[str, Mapping[str, Any]],
                    chosen: Mapping[str, str], scores: Mapping[str, Any], tasks: Sequence[str], seeds: Sequence[int],
                    budget: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``selection.json``: the grid, the scores, and per method the chosen rule, every rule key of it.

    Args:
        path: the file.
        grid: the grid as given (rule keys per label).
        rules: every rule key of each label's rule as it ran (``AdaptConfig.rule_dict``), so the
            evaluation that reads the choice runs exactly that rule whatever its own defaults.
        chosen: the label chosen per method.
        scores: :func:`score_grid`'s table.
        tasks: the validation tasks the selection ran on.
        seeds: its adaptation seeds.
        budget: its env steps, evaluation points and episodes.
        extra: more fields to record.

    Returns:
        The path written.
    """
    data = {"format": FORMAT, "group": "validation", "tasks": list(tasks), "seeds": list(seeds),
            "budget": dict(budget), "grid": {k: dict(v) for k, v in grid.items()},
            "scores": scores, "chosen": {m: {"label": r, "rule": dict(rules[r])} for m, r in chosen.items()},
            **dict(extra or {})}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_plain) + "\n")
    tmp.replace(p)
    return p


def read_selection(path: str | Path) -> dict[str, dict[str, Any]]:
    """Per method the rule keys a selection chose (``{method: {rule keys}}``), exactly as written.

    Raises:
        UserError: a missing or unreadable file, or one that is not a selection.
    """
    p = Path(path)
    if not p.is_file():
        raise UserError(f"adapt.selection = {str(path)!r}: no such file (a selection run writes selection.json)")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise UserError(f"adapt.selection = {str(path)!r}: not valid JSON ({err})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("chosen"), dict):
        raise UserError(f"adapt.selection = {str(path)!r}: not a selection file (format {FORMAT!r} with 'chosen')")
    return {m: dict(c["rule"]) for m, c in data["chosen"].items()}


def _plain(obj: Any) -> Any:
    if hasattr(obj, "item"):
        return obj.item()
    return str(obj)
