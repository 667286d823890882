"""The summary of a run (everything the report shows) and its ``results.json`` text."""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from adaptdrive.errors import UserError
from adaptdrive.health import EPISODES_KEY, REWARD_KEY, CollapseRule, collapse_check
from adaptdrive.report.claims import CLAIM_GROUPS, claim1, claim2, generalization_gaps
from adaptdrive.report.load import GROUPS, METHODS, Pair, adapt_episodes, group_pairs, ordered
from adaptdrive.report.stats import (
    AUC_STEPS,
    DEFAULT_FEW_SHOT,
    DEFAULT_STEPS_PER_UPDATE,
    aggregate_curves,
    auc_of_pairs,
    few_shot,
    few_shot_cell,
    final_success_rate,
    make_grid,
    mean_ci,
    pair_means,
)

SUCCESS_AFTER: tuple[int, ...] = (0, 1, 10, 100, 500)
MAX_CURVE_POINTS = 2000  # figure curves
MAX_JSON_POINTS = 200  # curves stored in results.json
#: Fields of an ``adapt-stream`` row the update-count table averages over streams.
STREAM_FIELDS = ("updates", "rejected", "no_step", "rejected_fraction", "no_step_fraction", "shrunk_fraction")


def _curve_json(curve: Mapping[str, Any], fields: Sequence[str] = ("grid", "mean", "lo", "hi", "n")
                ) -> dict[str, list]:
    """A curve thinned to at most MAX_JSON_POINTS points, as lists."""
    grid = curve["grid"]
    stride = max(1, math.ceil(len(grid) / MAX_JSON_POINTS))
    idx = np.unique(np.append(np.arange(0, len(grid), stride), len(grid) - 1))
    return {k: [float(x) for x in np.asarray(curve[k])[idx]] for k in fields}


def _group_stats(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], cfg: Mapping[str, Any],
                 curve_fields: Sequence[str] = ("grid", "mean", "lo", "hi", "n")) -> dict[str, Any]:
    """Every statistic of one (method, group), optionally restricted to one seed."""
    grid_step = cfg["json_grid_step"]
    grid = make_grid(grid_step, cfg["adapt_steps"])
    return {
        "n_pairs": len(pairs),
        "n_episodes": sum(len(eps) for eps in pairs.values()),
        "tasks": sorted({t for t, _ in pairs}),
        "seeds": sorted({s for _, s in pairs}),
        "curve": _curve_json(aggregate_curves(pairs, "reward", grid, grid_step), curve_fields),
        "success_curve": _curve_json(aggregate_curves(pairs, "success", grid, grid_step), curve_fields),
        "auc": auc_of_pairs(pairs, cfg["auc_steps"], cfg["steps_per_update"]),
        "success_auc": auc_of_pairs(pairs, cfg["auc_steps"], cfg["steps_per_update"], "success"),
        "success_after_updates": {k: (None if c is None else {"mean": c["success"], "lo": c["success_lo"],
                                                              "hi": c["success_hi"], "n": c["n"]})
                                  for k in SUCCESS_AFTER for c in [few_shot_cell(pairs, k)]},
        "final_success": final_success_rate(pairs, cfg["adapt_steps"]),
        "overall": {name: pair_means(pairs, metric) for name, metric in
                    (("reward", "reward"), ("success_rate", "success"), ("collision_rate", "collision"),
                     ("off_road_rate", "off_road"), ("route_completion", "route_completion"),
                     ("mean_speed_kmh", "mean_speed_kmh"), ("length", "length"))},
    }


def run_settings(rows: Sequence[Mapping[str, Any]], run_info: Mapping[str, Any]) -> dict[str, Any]:
    """Adaptation length, env steps per update, few-shot k values and AUC window of a run.

    run.json values win (top level, then config.adapt); defaults otherwise: adapt_steps = the
    largest adaptation env_steps seen, steps_per_update = 20, few-shot k = 0, 1, 2, 5, 10, 50, 500.
    """
    adapt_cfg = (run_info.get("config") or {}).get("adapt") or {}
    seen_max = max((int(e["env_steps"]) for e in adapt_episodes(rows)), default=0)
    adapt_steps = int(run_info.get("adapt_steps") or adapt_cfg.get("steps") or seen_max or AUC_STEPS)
    sps = int(run_info.get("steps_per_update") or adapt_cfg.get("steps_per_update") or DEFAULT_STEPS_PER_UPDATE)
    few = run_info.get("few_shot_updates") or adapt_cfg.get("few_shot_updates") or list(DEFAULT_FEW_SHOT)
    auc_steps = min(AUC_STEPS, adapt_steps)
    note = (f"first {AUC_STEPS:,} env steps" if auc_steps == AUC_STEPS
            else f"first {auc_steps:,} env steps (the whole adaptation run, shorter than {AUC_STEPS:,})")
    json_step = max(sps, sps * math.ceil(adapt_steps / MAX_JSON_POINTS / sps))
    plot_step = max(sps, sps * math.ceil(adapt_steps / MAX_CURVE_POINTS / sps))
    return {"adapt_steps": adapt_steps, "steps_per_update": sps, "few_shot_updates": [int(k) for k in few],
            "auc_steps": auc_steps, "auc_window": note, "json_grid_step": json_step, "plot_grid_step": plot_step,
            "max_env_steps_seen": seen_max}


def _training(rows: Sequence[Mapping[str, Any]],
              recorded: Mapping[str, Any] | None = None) -> dict[str, dict[str, dict[str, Any]]]:
    """Per training phase and seed: iterations, final env steps / wall time, last stats and health.

    ``health``: the collapse check over the seed's iteration rows (:func:`adaptdrive.health.collapse_check`)
    and, over its last ``rule.window`` iterations (all when the check is off), the mean episodes
    ended per iteration, reward per env step and ``critic/loss`` (Pre-RL's critic loss and
    Meta-RL's outer critic loss share that key), so seeds are read one by one, never only averaged.
    The check runs with the settings the trainer recorded for that phase and seed in run.json
    (``collapsed``; ``recorded``), else the defaults.
    """
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    by: dict[tuple[str, Any], list] = defaultdict(list)
    for row in rows:
        if row.get("kind") == "iteration" and row.get("phase"):
            by[(row["phase"], row.get("seed", 0))].append(row)
    for (phase, seed), its in sorted(by.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))):
        its.sort(key=lambda r: (r.get("iteration", 0), r.get("env_steps", 0)))
        last = its[-1]
        stats = {k: v for k, v in last.items() if "/" in k and isinstance(v, (int, float))}
        rule = CollapseRule.from_record((recorded or {}).get(f"{phase}/seed{seed}"))
        tail = its[-rule.window:] if rule.window > 0 else its
        out[phase][str(seed)] = {"iterations": len(its), "env_steps": last.get("env_steps"),
                                 "wall_s": last.get("wall_s"), "last": stats,
                                 "health": {**collapse_check(its, rule),
                                            **{name: _mean_of(tail, key) for name, key in (
                                                ("episodes_per_iteration", EPISODES_KEY),
                                                ("reward_per_step", REWARD_KEY), ("critic_loss", "critic/loss"))}}}
    return dict(out)


def _mean_of(rows: Sequence[Mapping[str, Any]], key: str) -> float | None:
    vals = [float(r[key]) for r in rows if isinstance(r.get(key), (int, float))]
    return sum(vals) / len(vals) if vals else None


def _compute(run_info: Mapping[str, Any], training: Mapping[str, Any],
             episodes: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Compute per phase: run.json's record when present, else summed from the logged rows.

    Returns:
        ``{phase: {"wall_s", "env_steps", "steps_per_s", "source"}}`` (None where unknown).
    """
    recorded = run_info.get("compute") or {}
    out = {}
    for phase, seeds in training.items():
        out[phase] = {"wall_s": _sum_or_none(s.get("wall_s") for s in seeds.values()),
                      "env_steps": _sum_or_none(s.get("env_steps") for s in seeds.values()), "source": "metrics.jsonl"}
    if episodes:
        last: dict[tuple, float] = {}
        for e in episodes:
            key = (e["method"], e["group"], e["task"], e["seed"])
            last[key] = max(last.get(key, 0), float(e["env_steps"]))
        out["adapt"] = {"wall_s": None, "env_steps": sum(last.values()), "source": "metrics.jsonl (episode ends)"}
    took = run_info.get("train_from") or {}
    taken = {st.split("/")[0] for st in took.get("stages", [])}
    source = Path(str(took.get("source", ""))).name
    for phase, rec in recorded.items():
        if isinstance(rec, Mapping):
            out[phase] = {"wall_s": rec.get("wall_s"), "env_steps": rec.get("env_steps"), "source": "run.json"}
            if phase in taken:  # spent by the run this one took the phase over from (run.train_from)
                out[phase]["source"] = f"run.json: taken over from {source} (run.train_from)"
    for phase in out.values():
        phase["steps_per_s"] = _steps_per_s(phase)
    return out


def _steps_per_s(phase: Mapping[str, Any]) -> float | None:
    wall, steps = phase.get("wall_s"), phase.get("env_steps")
    if not isinstance(wall, (int, float)) or not isinstance(steps, (int, float)) or wall <= 0:
        return None
    return float(steps) / float(wall)


def _number(row: Mapping[str, Any], key: str) -> float | None:
    v = row.get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def stream_counts(row: Mapping[str, Any]) -> dict[str, float | None]:
    """Update counts of one ``adapt-stream`` row, fractions derived where an older row lacks them.

    Fractions of the update attempts (accepted + rejected): ``rejected_fraction`` (non-finite
    updates plus trust-region steps shrunk to nothing) and ``no_step_fraction`` (those shrunk to
    nothing); ``shrunk_fraction`` is the share of trust-region updates whose step was shrunk at all
    (step scale < 1, the no-step ones included; None without ``adapt.max_kl``).
    """
    out = {k: _number(row, k) for k in STREAM_FIELDS}
    upd, rej = out["updates"], out["rejected"]
    attempts = upd + rej if upd is not None and rej is not None else None
    for frac, count in (("rejected_fraction", "rejected"), ("no_step_fraction", "no_step")):
        if out[frac] is None and attempts is not None and out[count] is not None:
            out[frac] = out[count] / max(1.0, attempts)
    return out


def update_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Test-time update counts per method and group: the mean over streams of :func:`stream_counts`.

    Args:
        rows: Rows from :func:`load_rows`; the ``adapt-stream`` rows (one per method, group, task
            and seed, logged when a stream ends) are used.

    Returns:
        ``{method: {group: {"streams", "updates", "rejected", "no_step", "rejected_fraction",
        "no_step_fraction", "shrunk_fraction", "trust_region_streams"}}}``: each field the mean over
        the streams that have it (None when none has), ``trust_region_streams`` the number of streams
        with a ``shrunk_fraction``.
    """
    by: dict[tuple[str, str], list[dict[str, float | None]]] = defaultdict(list)
    for row in rows:
        if row.get("kind") == "adapt-stream" and row.get("method") is not None and row.get("group") is not None:
            by[(str(row["method"]), str(row["group"]))].append(stream_counts(row))
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for m in ordered({m for m, _ in by}, METHODS):
        for g in ordered({g for mm, g in by if mm == m}, GROUPS):
            streams = by[(m, g)]
            cell: dict[str, Any] = {"streams": len(streams)}
            for key in STREAM_FIELDS:
                vals = [s[key] for s in streams if s[key] is not None]
                cell[key] = float(np.mean(vals)) if vals else None
            cell["trust_region_streams"] = sum(1 for s in streams if s["shrunk_fraction"] is not None)
            out.setdefault(m, {})[g] = cell
    return out


def eval_point_key(k: str) -> tuple[bool, int]:
    """Sort key of ``adapt-eval`` points: the update counts in order, then ``final``."""
    return (k == "final", int(k) if k != "final" else 0)


#: Metrics of the mean-action evaluations (``adapt-eval`` rows) and the bounds of their intervals.
EVAL_METRICS: tuple[tuple[str, tuple[float, float] | None], ...] = (
    ("success", (0.0, 1.0)), ("route_completion", (0.0, 1.0)), ("reward", None))


def _eval_rows(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str, str], dict[tuple[str, int], list[Mapping[str, Any]]]]:
    """``adapt-eval`` rows by (method, group, k) then (task, seed); k the point as a string, ``final`` kept apart."""
    by: dict[tuple[str, str, str], dict[tuple[str, int], list[Mapping[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        if row.get("kind") != "adapt-eval" or row.get("method") is None or row.get("group") is None:
            continue
        at = row.get("at_steps")  # adapt.eval_steps: the point in env steps (comparable across batch sizes)
        k = "final" if row.get("final") else str(int(row.get("updates", 0) if at is None else at))
        by[(str(row["method"]), str(row["group"]), k)][(str(row.get("task")), int(row.get("seed") or 0))].append(row)
    return by


def _pair_value(rs: Sequence[Mapping[str, Any]], metric: str) -> float:
    return float(np.mean([float(r.get(metric) or 0.0) for r in rs]))


def evaluations_after_updates(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Mean-action success after k test-time updates (``adapt.eval_at``) or env steps (``adapt.eval_steps``), per method, group and k.

    Args:
        rows: Rows from :func:`load_rows`; the ``adapt-eval`` rows (one per evaluation episode of a
            stream, with ``updates`` = k; a stream's ``final`` row, short of the last point, is
            kept apart under ``"final"``).

    Returns:
        ``{method: {group: {k: {"success": mean_ci over (task, seed) pairs of each pair's mean
        success, "route_completion", "reward": likewise, "episodes": evaluation episodes}}}}``
        (k as a string for JSON).
    """
    by = _eval_rows(rows)
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for m in ordered({m for m, _, _ in by}, METHODS):
        for g in ordered({g for mm, g, _ in by if mm == m}, GROUPS):
            ks = sorted({k for mm, gg, k in by if mm == m and gg == g}, key=eval_point_key)
            for k in ks:
                pairs = by[(m, g, k)]
                cell: dict[str, Any] = {metric: mean_ci([_pair_value(rs, metric) for rs in pairs.values()], bounds)
                                        for metric, bounds in EVAL_METRICS}
                cell["episodes"] = sum(len(rs) for rs in pairs.values())
                out.setdefault(m, {}).setdefault(g, {})[k] = cell
    return out


def eval_pair_values(rows: Sequence[Mapping[str, Any]], metric: str = "success"
                     ) -> dict[str, dict[str, dict[str, dict[tuple[str, int], float]]]]:
    """Each (task, seed) pair's mean ``metric`` over its mean-action episodes at each point k (not ``final``).

    Returns:
        ``{method: {group: {k: {(task, seed): value}}}}``: the units the claims on success after
        k env steps pair (:func:`adaptdrive.report.claims.claim1`).
    """
    out: dict[str, dict[str, dict[str, dict[tuple[str, int], float]]]] = {}
    for (m, g, k), pairs in _eval_rows(rows).items():
        if k != "final":
            out.setdefault(m, {}).setdefault(g, {})[k] = {p: _pair_value(rs, metric) for p, rs in pairs.items()}
    return out


def evaluations_per_seed(values: Mapping[str, Mapping[str, Mapping[str, Mapping[tuple[str, int], float]]]]
                         ) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """Per method, group, seed and k: mean and 95 % interval over the seed's tasks of :func:`eval_pair_values`."""
    out: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    for m in ordered(values, METHODS):
        for g in ordered(values[m], GROUPS):
            for k in sorted(values[m][g], key=eval_point_key):
                for seed in sorted({s for _, s in values[m][g][k]}):
                    vals = [v for (_, s), v in values[m][g][k].items() if s == seed]
                    out.setdefault(m, {}).setdefault(g, {}).setdefault(str(seed), {})[k] = mean_ci(vals, (0.0, 1.0))
    return out


def collapsed_runs(training: Mapping[str, Any], run_info: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Every training run (phase, seed) a collapse check flagged: run.json's record (the trainer's) or the rows'.

    Returns:
        ``[{"phase", "seed", "reason", "source"}]`` sorted by phase and seed; ``source`` is
        ``run.json``, ``metrics`` or both.
    """
    found: dict[tuple[str, str], dict[str, Any]] = {}
    for key, rec in (run_info.get("collapsed") or {}).items():
        if isinstance(rec, Mapping) and rec.get("collapsed") and "/seed" in str(key):
            phase, seed = str(key).rsplit("/seed", 1)
            found[(phase, seed)] = {"phase": phase, "seed": seed, "reason": rec.get("reason", ""), "source": "run.json"}
    for phase, seeds in training.items():
        for seed, t in seeds.items():
            h = t.get("health") or {}
            if h.get("collapsed"):
                cur = found.get((phase, str(seed)))
                found[(phase, str(seed))] = ({**cur, "source": "run.json, metrics"} if cur else
                                             {"phase": phase, "seed": str(seed), "reason": h.get("reason", ""),
                                              "source": "metrics"})
    return [found[k] for k in sorted(found)]


def _sum_or_none(values: Iterable[Any]) -> float | None:
    vals = [float(v) for v in values if isinstance(v, (int, float))]
    return sum(vals) if vals else None


def summarize(rows: Sequence[Mapping[str, Any]], run_info: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Everything the report shows, as a dict (NaN where undefined; see :func:`json_safe`).

    Args:
        rows: Rows from :func:`load_rows`.
        run_info: Contents of run.json (optional, every field optional).

    Returns:
        ``{"run", "settings", "methods", "groups", "adaptation": {method: {group: {"pooled": stats,
        "per_seed": {seed: stats}}}}, "generalization_gap", "few_shot", "training", "compute",
        "claims"}``.

    Raises:
        UserError: There are no adaptation episodes.
    """
    run_info = dict(run_info or {})
    episodes = adapt_episodes(rows)
    if not episodes:
        raise UserError("no adaptation episodes (rows with kind='episode', phase='adapt') in the metrics")
    cfg = run_settings(rows, run_info)
    grouped = group_pairs(episodes)
    methods = ordered({m for m, _ in grouped}, METHODS)
    groups = ordered({g for _, g in grouped}, GROUPS)
    table: dict[str, dict[str, Any]] = {m: {} for m in methods}
    for (method, group), pairs in grouped.items():
        seeds = sorted({s for _, s in pairs})
        table[method][group] = {
            "pooled": _group_stats(pairs, cfg),
            "per_seed": {s: _group_stats({p: e for p, e in pairs.items() if p[1] == s}, cfg, ("grid", "mean"))
                         for s in seeds}}
    values = eval_pair_values(rows)
    gaps_by = {g: generalization_gaps(table, g, values) for g in CLAIM_GROUPS if g in groups}
    gaps = gaps_by.get("unseen") or generalization_gaps(table)
    training = _training(rows, run_info.get("collapsed") or {})
    decided = []
    for g in CLAIM_GROUPS:  # unseen, the second unseen distribution (sampled), and heldout beside them
        if g in groups:
            suffix = "" if g == "unseen" else f"_{g}"
            decided += [(f"claim1{suffix}", claim1(table, g, values)),
                        (f"claim2{suffix}", claim2(table, gaps_by[g], g))]
    claims = {k: v for k, v in decided if v is not None}
    return {"run": {k: run_info.get(k) for k in ("command", "date", "machine", "git_commit", "seeds", "config")},
            "settings": cfg, "methods": methods, "groups": groups,
            "adaptation": {m: {g: table[m][g] for g in groups if g in table[m]} for m in methods},
            "generalization_gap": gaps,
            "few_shot": few_shot(rows, cfg["few_shot_updates"]),
            "training": training, "compute": _compute(run_info, training, episodes),
            "updates": update_counts(rows), "evaluations": evaluations_after_updates(rows),
            "evaluations_per_seed": evaluations_per_seed(values),
            "evaluation_unit": "env_steps" if any(r.get("at_steps") is not None for r in rows
                                                  if r.get("kind") == "adapt-eval") else "updates",
            "gaps_by_group": gaps_by, "collapsed": collapsed_runs(training, run_info),
            "rules": run_info.get("rules") or {}, "claims": claims}


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN/inf -> None, numpy scalars/arrays -> Python, tuple and int keys -> strings."""
    if isinstance(obj, Mapping):
        return {("|".join(map(str, k)) if isinstance(k, tuple) else str(k)): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


_NUMBER_LIST = re.compile(r"\[\s*((?:-?[\d.eE+-]+|null)(?:,\s*(?:-?[\d.eE+-]+|null))*)\s*\]")


def dumps_results(summary: Mapping[str, Any]) -> str:
    """Strict JSON text of a summary: indented, with lists of numbers kept on one line."""
    text = json.dumps(json_safe(summary), indent=1, allow_nan=False)
    return _NUMBER_LIST.sub(lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text) + "\n"
