"""Reports from a run directory: figures, tables, ``results.json`` and ``report.md``.

The input is ``run_dir/metrics.jsonl`` (one JSON object per line) and, when present,
``run_dir/run.json``. Two kinds of rows are used:

* adaptation episodes (``kind == "episode"``, ``phase == "adapt"``): one row per finished episode of
  test-time adaptation of one initialisation (``method``: meta, pre, rand) on one task of a group
  (seen, unseen) for one seed;
* training iterations (``kind == "iteration"``): meta-training and pretraining progress, used for the
  training figure and the compute table.

Every statistic is computed per (task, seed) pair first and then averaged over pairs, so a pair with
many short episodes weighs as much as one with few long ones. Confidence intervals are two-sided 95%
Student-t intervals over pairs (n = number of pairs; n = 1 gives no interval).

Typical use::

    from adaptdrive.report import build_report
    out = build_report("runs/urban__all__0__2024-01-01")   # -> runs/.../report/report.md
"""

from __future__ import annotations

import json
import math
import re
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from adaptdrive.errors import UserError

METHODS: tuple[str, ...] = ("meta", "pre", "rand")
LABELS: dict[str, str] = {"meta": "Meta-RL", "pre": "Pre-RL", "rand": "Rand-RL"}
COLORS: dict[str, str] = {"meta": "#d62728", "pre": "#1f77b4", "rand": "#2ca02c"}
GROUPS: tuple[str, ...] = ("unseen", "seen")
GROUP_STYLES: dict[str, str] = {"seen": "-", "unseen": "--"}
DEFAULT_STEPS_PER_UPDATE = 20
DEFAULT_FEW_SHOT: tuple[int, ...] = (0, 1, 2, 5, 10, 50, 500)
SUCCESS_AFTER: tuple[int, ...] = (0, 1, 10, 100, 500)
AUC_STEPS = 10_000
FINAL_FRACTION = 0.1  # "final" success: episodes ending in the last 10% of the adaptation window
ZOOM_FRACTION = 0.1  # Figure 1 zoom panel: the first 10% of the adaptation window
MAX_CURVE_POINTS = 2000  # figure curves
MAX_JSON_POINTS = 200  # curves stored in results.json
RATE_METRICS = frozenset({"success", "collision", "off_road", "route_completion"})  # CIs clipped to [0, 1]

Pair = tuple[str, int]  # (task, seed)
Key = tuple[str, str]  # (method, group)

# Two-sided 95% critical values of Student's t for df = 1..30, then 40, 60, 120 and infinity.
_T95_SMALL = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
              2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
              2.052, 2.048, 2.045, 2.042)
_T95_LARGE = ((30, 2.042), (40, 2.021), (60, 2.000), (120, 1.980), (math.inf, 1.960))


# ---------------------------------------------------------------------------------------- statistics
def t_critical(df: int) -> float:
    """Two-sided 95% critical value of Student's t.

    Args:
        df: Degrees of freedom (>= 1).

    Returns:
        The table value for df <= 30, linear interpolation in 1/df between 30, 40, 60, 120 and
        infinity above (error < 0.002).
    """
    if df < 1:
        return math.nan
    if df <= 30:
        return _T95_SMALL[df - 1]
    for (d0, t0), (d1, t1) in zip(_T95_LARGE, _T95_LARGE[1:], strict=False):
        if df <= d1:
            x0, x1, x = 1 / d0, (0.0 if math.isinf(d1) else 1 / d1), 1 / df
            return t0 + (t1 - t0) * (x0 - x) / (x0 - x1)
    return 1.960


def mean_ci(values: Iterable[float], bounds: tuple[float, float] | None = None) -> dict[str, float | int]:
    """Mean and 95% t confidence interval of finite values.

    Args:
        values: Samples (NaN and None are ignored).
        bounds: Clip the interval to these (e.g. (0, 1) for rates).

    Returns:
        ``{"mean", "lo", "hi", "n"}``; lo/hi are NaN for n < 2, everything NaN for n = 0.
    """
    x = np.array([v for v in values if v is not None], dtype=float)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "n": 0}
    mean = float(x.mean())
    if n == 1:
        return {"mean": mean, "lo": math.nan, "hi": math.nan, "n": 1}
    half = t_critical(n - 1) * float(x.std(ddof=1)) / math.sqrt(n)
    lo, hi = mean - half, mean + half
    if bounds is not None:
        lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
    return {"mean": mean, "lo": lo, "hi": hi, "n": n}


def _bounds(metric: str) -> tuple[float, float] | None:
    return (0.0, 1.0) if metric in RATE_METRICS else None


def _columns_ci(matrix: np.ndarray, bounds: tuple[float, float] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Column-wise mean, 95% CI bounds (optionally clipped) and count of a (pairs x grid) matrix.

    NaN entries (a pair absent at that grid point) are left out of each column.
    """
    n = np.sum(np.isfinite(matrix), axis=0)
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(matrix, axis=0) if matrix.size else np.full(matrix.shape[1], np.nan)
        sd = np.nanstd(matrix, axis=0, ddof=1) if matrix.size else np.full(matrix.shape[1], np.nan)
    t = np.array([t_critical(int(k) - 1) if k >= 2 else math.nan for k in n])
    half = t * sd / np.sqrt(np.maximum(n, 1))
    lo, hi = mean - half, mean + half
    if bounds is not None:
        lo, hi = np.maximum(lo, bounds[0]), np.minimum(hi, bounds[1])
    return mean, lo, hi, n


# ---------------------------------------------------------------------------------------- loading
def _read_jsonl(path: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Rows of a JSON-lines file and notes about the lines that could not be read."""
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            where = "truncated last line" if i == last else "unreadable line"
            notes.append(f"{path.name}:{i + 1}: {where} skipped")
            continue
        if isinstance(row, dict):
            rows.append(row)
        else:
            notes.append(f"{path.name}:{i + 1}: not a JSON object, skipped")
    return rows, notes


def _dedupe(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Keep the last of rows logged twice (an episode or iteration replayed after a resume)."""
    keyed: dict[tuple, dict[str, Any]] = {}
    order: list[tuple] = []
    for i, row in enumerate(rows):
        if row.get("kind") == "episode":
            key = ("e", row.get("phase"), row.get("method"), row.get("group"), row.get("task"),
                   row.get("seed"), row.get("env_steps"))
        elif row.get("kind") == "iteration":
            key = ("i", row.get("phase"), row.get("seed"), row.get("iteration"))
        else:
            key = ("o", i)
        if key not in keyed:
            order.append(key)
        keyed[key] = row
    return [keyed[k] for k in order]


def load_rows(run_dir: str | Path) -> list[dict[str, Any]]:
    """All rows of ``run_dir/metrics.jsonl``.

    A truncated last line (a run killed mid-write) and other unreadable lines are skipped with a
    warning; rows logged twice (same episode/iteration) keep the last copy.

    Args:
        run_dir: The run directory.

    Returns:
        The rows, in file order.

    Raises:
        UserError: The directory or its metrics.jsonl does not exist.
    """
    rows, notes = _load(Path(run_dir))
    for note in notes:
        warnings.warn(note, stacklevel=2)
    return rows


def _load(run_dir: Path) -> tuple[list[dict[str, Any]], list[str]]:
    if not run_dir.is_dir():
        raise UserError(f"run directory {run_dir} does not exist")
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise UserError(f"{run_dir} has no metrics.jsonl: not a run directory, or nothing was logged yet")
    rows, notes = _read_jsonl(path)
    return _dedupe(rows), notes


def load_run_info(run_dir: str | Path) -> tuple[dict[str, Any], list[str]]:
    """``run_dir/run.json`` as a dict ({} when missing or unreadable) and notes about problems."""
    path = Path(run_dir) / "run.json"
    if not path.is_file():
        return {}, []
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        return {}, [f"run.json unreadable ({err}); using defaults"]
    if not isinstance(info, dict):
        return {}, ["run.json is not a JSON object; using defaults"]
    return info, []


# ---------------------------------------------------------------------------------------- episodes
_REQUIRED = ("method", "group", "task", "seed", "env_steps")


def adapt_episodes(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The adaptation-episode rows having every field the report needs, in file order."""
    out = []
    for row in rows:
        if row.get("kind") != "episode" or row.get("phase") != "adapt":
            continue
        if any(row.get(k) is None for k in _REQUIRED):
            continue
        out.append(dict(row))
    return out


def _by_key_pair(episodes: Iterable[Mapping[str, Any]],
                 seeds: Iterable[int] | None = None) -> dict[Key, dict[Pair, list[Mapping[str, Any]]]]:
    """Episodes grouped by (method, group) then (task, seed), each list sorted by env_steps."""
    keep = None if seeds is None else set(seeds)
    out: dict[Key, dict[Pair, list]] = defaultdict(lambda: defaultdict(list))
    for ep in episodes:
        if keep is not None and ep["seed"] not in keep:
            continue
        out[(ep["method"], ep["group"])][(str(ep["task"]), int(ep["seed"]))].append(ep)
    for pairs in out.values():
        for eps in pairs.values():
            eps.sort(key=lambda e: e["env_steps"])
    return {k: dict(v) for k, v in out.items()}


def _value(ep: Mapping[str, Any], metric: str) -> float:
    v = ep.get(metric)
    return math.nan if v is None else float(v)


def ordered(items: Iterable[str], canonical: Sequence[str]) -> list[str]:
    """Canonical names first, in canonical order, then the others sorted."""
    items = set(items)
    return [c for c in canonical if c in items] + sorted(items - set(canonical))


def label(method: str) -> str:
    """Display label of a method ("Meta-RL", ...; unknown methods keep their name)."""
    return LABELS.get(method, method)


def color(method: str) -> str:
    """Fixed colour of a method (grey for unknown ones)."""
    return COLORS.get(method, "#7f7f7f")


# ---------------------------------------------------------------------------------------- curves
def make_grid(grid_step: int, max_steps: int) -> np.ndarray:
    """Grid 0, g, 2g, ... up to max_steps (max_steps itself appended when not a multiple of g)."""
    if grid_step < 1 or max_steps < 1:
        raise UserError(f"curve grid needs grid_step >= 1 and max_steps >= 1 (got {grid_step}, {max_steps})")
    grid = np.arange(0, max_steps + 1, grid_step, dtype=float)
    if grid[-1] != max_steps:
        grid = np.append(grid, float(max_steps))
    return grid


def _pair_horizon(eps: Sequence[Mapping[str, Any]]) -> float:
    """Last step a pair's curve may be forward-filled to.

    That is its last episode end plus its longest episode (or gap between episode ends); beyond it
    the pair had stopped, e.g. in a killed run, and its curve is NaN.
    """
    ends = np.array([float(e["env_steps"]) for e in eps])
    lengths = [float(e["length"]) for e in eps if e.get("length") is not None]
    gaps = np.diff(np.concatenate([[0.0], ends]))
    slack = max(max(lengths, default=0.0), float(gaps.max()) if gaps.size else 0.0)
    return float(ends[-1] + slack)


def pair_curve(eps: Sequence[Mapping[str, Any]], metric: str, grid: np.ndarray,
               grid_step: int) -> np.ndarray:
    """Step-function curve of one (task, seed) pair on the grid.

    Value at grid point s = mean metric of the episodes ending in (s - grid_step, s], forward-filled
    with the last value, backfilled before the first episode with the first value, and NaN beyond
    the pair's horizon (see :func:`_pair_horizon`).

    Args:
        eps: The pair's episodes sorted by env_steps.
        metric: Row field, e.g. "reward" or "success".
        grid: Grid from :func:`make_grid`.
        grid_step: Its step.

    Returns:
        Array of len(grid); all NaN when no episode with the metric ends inside the grid.
    """
    ends = np.array([float(e["env_steps"]) for e in eps])
    vals = np.array([_value(e, metric) for e in eps])
    keep = np.isfinite(vals) & (ends >= 0) & (ends <= grid[-1])
    idx = np.minimum(np.ceil(ends[keep] / grid_step).astype(int), len(grid) - 1)
    sums = np.bincount(idx, weights=vals[keep], minlength=len(grid))
    counts = np.bincount(idx, minlength=len(grid))
    curve = np.full(len(grid), np.nan)
    if not counts.any():
        return curve
    hit = counts > 0
    curve[hit] = sums[hit] / counts[hit]
    last_hit = np.maximum.accumulate(np.where(hit, np.arange(len(grid)), -1))
    first = int(np.argmax(hit))
    last_hit[:first] = first
    curve = curve[last_hit]
    curve[grid > _pair_horizon(eps)] = np.nan
    return curve


def _aggregate(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], metric: str, grid: np.ndarray,
               grid_step: int) -> dict[str, Any]:
    curves = {p: pair_curve(eps, metric, grid, grid_step) for p, eps in sorted(pairs.items())}
    curves = {p: c for p, c in curves.items() if np.isfinite(c).any()}
    matrix = np.vstack(list(curves.values())) if curves else np.empty((0, len(grid)))
    mean, lo, hi, n = _columns_ci(matrix, _bounds(metric))
    return {"grid": grid, "mean": mean, "lo": lo, "hi": hi, "n": n, "pairs": curves, "n_pairs": len(curves)}


def adaptation_curves(rows: Iterable[Mapping[str, Any]], *, metric: str = "reward", grid_step: int = 100,
                      max_steps: int | None = None,
                      seeds: Iterable[int] | None = None) -> dict[Key, dict[str, Any]]:
    """Mean adaptation curve with a 95% band for each (method, group).

    Args:
        rows: Rows from :func:`load_rows` (other kinds are ignored).
        metric: Episode field to plot ("reward", "success", "route_completion", ...).
        grid_step: Grid spacing in env steps.
        max_steps: Last grid point (default: the largest env_steps seen).
        seeds: Only these seeds (default: all).

    Returns:
        ``{(method, group): {"grid", "mean", "lo", "hi", "n", "pairs", "n_pairs"}}`` where ``pairs``
        maps (task, seed) to that pair's curve and ``n`` counts the pairs present at each grid point.
        lo/hi are NaN where fewer than two pairs are present.
    """
    eps = adapt_episodes(rows)
    if not eps:
        return {}
    if max_steps is None:
        max_steps = int(max(e["env_steps"] for e in eps))
    grid = make_grid(grid_step, max_steps)
    return {k: _aggregate(pairs, metric, grid, grid_step) for k, pairs in _by_key_pair(eps, seeds).items()}


# ---------------------------------------------------------------------------------------- AUC
def _pair_auc(eps: Sequence[Mapping[str, Any]], max_steps: int, grid_step: int) -> tuple[float, float]:
    """(normalised area, covered fraction) of one pair's reward curve over (0, max_steps]."""
    grid = make_grid(grid_step, max_steps)
    curve = pair_curve(eps, "reward", grid, grid_step)[1:]
    covered = np.isfinite(curve)
    if not covered.any():
        return math.nan, 0.0
    return float(curve[covered].mean()), float(covered.mean())


def _auc_of_pairs(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], max_steps: int,
                  grid_step: int) -> dict[str, Any]:
    per_pair = []
    for (task, seed), eps in sorted(pairs.items()):
        auc, cov = _pair_auc(eps, max_steps, grid_step)
        if math.isfinite(auc):
            per_pair.append({"task": task, "seed": seed, "auc": auc, "covered": cov})
    stats = mean_ci(p["auc"] for p in per_pair)
    return {**stats, "max_steps": max_steps, "per_pair": per_pair,
            "partial_pairs": sum(1 for p in per_pair if p["covered"] < 1.0)}


def area_under_curve(rows: Iterable[Mapping[str, Any]], method: str, group: str, max_steps: int = AUC_STEPS,
                     *, grid_step: int = DEFAULT_STEPS_PER_UPDATE,
                     seeds: Iterable[int] | None = None) -> dict[str, Any]:
    """Normalised area under the reward curve over the first ``max_steps`` env steps.

    Per (task, seed) pair: the mean of its step-function reward curve (see :func:`pair_curve`) at
    the grid points in (0, max_steps], i.e. the average episodic reward over the window. A pair
    that stopped before the window ends is averaged over the part it covers (``covered`` < 1).

    Args:
        rows: Rows from :func:`load_rows`.
        method: "meta", "pre" or "rand".
        group: "seen" or "unseen".
        max_steps: Window length in env steps.
        grid_step: Resolution of the curve (the env steps between updates is natural).
        seeds: Only these seeds (default: all).

    Returns:
        ``{"mean", "lo", "hi", "n", "max_steps", "per_pair": [{"task", "seed", "auc", "covered"}],
        "partial_pairs"}``; mean is NaN when the method/group has no episodes.
    """
    pairs = _by_key_pair(adapt_episodes(rows), seeds).get((method, group), {})
    return _auc_of_pairs(pairs, max_steps, grid_step)


# ---------------------------------------------------------------------------------------- few-shot
def _few_shot_cell(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], k: int) -> dict[str, Any] | None:
    """Reward/success of each pair's first episode starting at or after k updates, over pairs."""
    firsts = []
    for eps in pairs.values():
        ep = next((e for e in eps if e.get("updates_at_start") is not None and e["updates_at_start"] >= k), None)
        if ep is not None:
            firsts.append(ep)
    if not firsts:
        return None
    reward = mean_ci(_value(e, "reward") for e in firsts)
    success = mean_ci((_value(e, "success") for e in firsts), (0.0, 1.0))
    return {"reward": reward["mean"], "reward_lo": reward["lo"], "reward_hi": reward["hi"],
            "success": success["mean"], "success_lo": success["lo"], "success_hi": success["hi"],
            "n": len(firsts), "of": len(pairs)}


def few_shot(rows: Iterable[Mapping[str, Any]], updates: Sequence[int] = DEFAULT_FEW_SHOT,
             *, seeds: Iterable[int] | None = None) -> dict[str, dict[str, dict[int, dict[str, Any] | None]]]:
    """Few-shot table: performance after k adaptation updates.

    For each method, group and k: mean reward and success (with 95% CI) of the first episode that
    starts at or after k updates (``updates_at_start >= k``), over the (task, seed) pairs that got
    that far.

    Args:
        rows: Rows from :func:`load_rows`.
        updates: The k values.
        seeds: Only these seeds (default: all).

    Returns:
        ``{method: {group: {k: {"reward", "reward_lo", "reward_hi", "success", "success_lo",
        "success_hi", "n", "of"} or None}}}``; None when no pair reached k updates.
    """
    table: dict[str, dict[str, dict[int, Any]]] = defaultdict(dict)
    for (method, group), pairs in _by_key_pair(adapt_episodes(rows), seeds).items():
        table[method][group] = {int(k): _few_shot_cell(pairs, int(k)) for k in updates}
    return dict(table)


# ---------------------------------------------------------------------------------------- summary
def _pair_means(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], metric: str) -> dict[str, float | int]:
    """Mean over pairs of each pair's mean metric over all its episodes."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return mean_ci((float(np.nanmean([_value(e, metric) for e in eps])) for eps in pairs.values()),
                       _bounds(metric))


def _final_success(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], window: int) -> dict[str, float | int]:
    """Success rate at the end of adaptation, per pair then over pairs.

    Per pair: over its episodes ending in the last FINAL_FRACTION of the window (its last episode in
    the window when none ends there).
    """
    start = window * (1 - FINAL_FRACTION)
    per_pair = []
    for eps in pairs.values():
        inside = [e for e in eps if e["env_steps"] <= window and e.get("success") is not None]
        late = [e for e in inside if e["env_steps"] > start] or inside[-1:]
        if late:
            per_pair.append(float(np.mean([float(e["success"]) for e in late])))
    return mean_ci(per_pair, (0.0, 1.0))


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
        "curve": _curve_json(_aggregate(pairs, "reward", grid, grid_step), curve_fields),
        "success_curve": _curve_json(_aggregate(pairs, "success", grid, grid_step), curve_fields),
        "auc": _auc_of_pairs(pairs, cfg["auc_steps"], cfg["steps_per_update"]),
        "success_after_updates": {k: (None if c is None else {"mean": c["success"], "lo": c["success_lo"],
                                                              "hi": c["success_hi"], "n": c["n"]})
                                  for k in SUCCESS_AFTER for c in [_few_shot_cell(pairs, k)]},
        "final_success": _final_success(pairs, cfg["adapt_steps"]),
        "overall": {name: _pair_means(pairs, metric) for name, metric in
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


def _claim1(table: Mapping[str, Mapping[str, Any]]) -> dict[str, Any] | None:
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


def _claim2(table: Mapping[str, Mapping[str, Any]], gaps: Mapping[str, Any]) -> dict[str, Any] | None:
    """Meta-RL generalises better: its seen - unseen AUC gap is smaller than Pre-RL's."""
    if "meta" not in gaps or "pre" not in gaps:
        return None
    meta_gap, pre_gap = gaps["meta"]["auc"], gaps["pre"]["auc"]
    return {"meta_gap": meta_gap, "pre_gap": pre_gap, "holds": bool(meta_gap < pre_gap),
            "meta_gap_per_seed": gaps["meta"]["auc_per_seed"], "pre_gap_per_seed": gaps["pre"]["auc_per_seed"],
            "meta_final_success_gap": gaps["meta"]["final_success"],
            "pre_final_success_gap": gaps["pre"]["final_success"]}


def _gaps(table: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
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


def _training(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per training phase and seed: iterations, final env steps / wall time and last stats."""
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    by: dict[tuple[str, Any], list] = defaultdict(list)
    for row in rows:
        if row.get("kind") == "iteration" and row.get("phase"):
            by[(row["phase"], row.get("seed", 0))].append(row)
    for (phase, seed), its in sorted(by.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))):
        its.sort(key=lambda r: (r.get("iteration", 0), r.get("env_steps", 0)))
        last = its[-1]
        stats = {k: v for k, v in last.items() if "/" in k and isinstance(v, (int, float))}
        out[phase][str(seed)] = {"iterations": len(its), "env_steps": last.get("env_steps"),
                                 "wall_s": last.get("wall_s"), "last": stats}
    return dict(out)


def _compute(run_info: Mapping[str, Any], training: Mapping[str, Any],
             episodes: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Compute per phase: run.json's record when present, else summed from the logged rows."""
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
    for phase, rec in recorded.items():
        if isinstance(rec, Mapping):
            out[phase] = {"wall_s": rec.get("wall_s"), "env_steps": rec.get("env_steps"), "source": "run.json"}
    return out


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
    grouped = _by_key_pair(episodes)
    methods = ordered({m for m, _ in grouped}, METHODS)
    groups = ordered({g for _, g in grouped}, GROUPS)
    table: dict[str, dict[str, Any]] = {m: {} for m in methods}
    for (method, group), pairs in grouped.items():
        seeds = sorted({s for _, s in pairs})
        table[method][group] = {
            "pooled": _group_stats(pairs, cfg),
            "per_seed": {s: _group_stats({p: e for p, e in pairs.items() if p[1] == s}, cfg, ("grid", "mean"))
                         for s in seeds}}
    gaps = _gaps(table)
    training = _training(rows)
    claims = {k: v for k, v in (("claim1", _claim1(table)), ("claim2", _claim2(table, gaps))) if v is not None}
    return {"run": {k: run_info.get(k) for k in ("command", "date", "machine", "git_commit", "seeds", "config")},
            "settings": cfg, "methods": methods, "groups": groups,
            "adaptation": {m: {g: table[m][g] for g in groups if g in table[m]} for m in methods},
            "generalization_gap": gaps,
            "few_shot": few_shot(rows, cfg["few_shot_updates"]),
            "training": training, "compute": _compute(run_info, training, episodes), "claims": claims}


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


# ---------------------------------------------------------------------------------------- figures
def _new_figure(ncols: int, nrows: int = 1, width: float = 5.5, height: float = 3.8,
                sharey: bool | str = False) -> tuple[Any, Any]:
    """A pyplot-free Agg figure (safe alongside other code using pyplot) and its axes array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharey=sharey)
    return fig, axes


def _plot_band(ax: Any, curve: Mapping[str, Any], *, upto: float | None = None, band_alpha: float = 0.18,
               **style: Any) -> None:
    """Mean line and (where defined) the 95% band of a curve, optionally only up to a step."""
    grid = curve["grid"]
    sel = np.ones(len(grid), bool) if upto is None else grid <= upto
    # The value at grid point s holds for (s - grid_step, s]: a "pre" step drawing.
    ax.plot(grid[sel], curve["mean"][sel], drawstyle="steps-pre", **style)
    lo, hi = curve["lo"][sel], curve["hi"][sel]
    if np.isfinite(lo).any():
        ax.fill_between(grid[sel], lo, hi, step="pre", color=style.get("color"), alpha=band_alpha,
                        linewidth=0)


def _fig_adaptation(curves: Mapping[Key, Mapping[str, Any]], group: str, ylabel: str, path: Path,
                    adapt_steps: int, percent: bool = False) -> None:
    """Figure 1: mean curve per method on one group, full run and zoom on the first steps."""
    fig, axes = _new_figure(2)
    zoom = adapt_steps * ZOOM_FRACTION
    for method in ordered({m for m, g in curves if g == group}, METHODS):
        c = curves[(method, group)]
        c = {**c, **{k: c[k] * 100 for k in ("mean", "lo", "hi")}} if percent else c
        lab = f"{label(method)} (n={c['n_pairs']})"
        for ax, upto in ((axes[0, 0], None), (axes[0, 1], zoom)):
            _plot_band(ax, c, upto=upto, color=color(method), label=lab, linewidth=1.6)
    for ax, title in ((axes[0, 0], f"{group} tasks: test-time adaptation"),
                      (axes[0, 1], f"zoom: first {zoom:,.0f} env steps")):
        ax.set_xlabel("adaptation env steps")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def _fig_seen_unseen(reward: Mapping[Key, Any], success: Mapping[Key, Any], methods: Sequence[str],
                     path: Path) -> None:
    """Figure 2: per method (columns), seen vs unseen reward (top) and success rate (bottom)."""
    fig, axes = _new_figure(len(methods), 2, width=5.0, height=3.4, sharey="row")
    for col, method in enumerate(methods):
        for row, (curves, ylabel, scale) in enumerate(((reward, "mean episodic reward", 1.0),
                                                       (success, "success rate (%)", 100.0))):
            ax = axes[row, col]
            for group in ordered({g for m, g in curves if m == method}, ("seen", "unseen")):
                c = curves[(method, group)]
                c = {**c, **{k: c[k] * scale for k in ("mean", "lo", "hi")}}
                _plot_band(ax, c, color=color(method), linestyle=GROUP_STYLES.get(group, ":"),
                           band_alpha=0.1 if group == "unseen" else 0.25,
                           label=f"{group} (n={c['n_pairs']})", linewidth=1.6)
            ax.set_title(f"{label(method)}")
            ax.set_xlabel("adaptation env steps")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def _fig_few_shot(table: Mapping[str, Mapping[str, Mapping[int, Any]]], path: Path) -> None:
    """Reward and success of the first episode after k updates, vs k (symlog x)."""
    fig, axes = _new_figure(2)
    series = [(m, g) for m in ordered(table, METHODS) for g in ordered(table[m], GROUPS)]
    for j, (method, group) in enumerate(series):
        cells = [(k, c) for k, c in sorted(table[method][group].items()) if c is not None]
        if cells:
            shift = j - (len(series) - 1) / 2  # spread the error bars of the series apart
            ks = np.array([k * 10 ** (0.015 * shift) if k > 0 else 0.03 * shift for k, _ in cells], float)
            for ax, name, scale in ((axes[0, 0], "reward", 1.0), (axes[0, 1], "success", 100.0)):
                _few_shot_series(ax, ks, cells, name, scale, color=color(method),
                                 linestyle=GROUP_STYLES.get(group, ":"), label=f"{label(method)} {group}")
    for ax, ylabel in ((axes[0, 0], "reward of first episode after k updates"),
                       (axes[0, 1], "success rate after k updates (%)")):
        ax.set_xscale("symlog", linthresh=1)
        ax.set_xlabel("adaptation updates k")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def _few_shot_series(ax: Any, ks: np.ndarray, cells: Sequence[tuple[int, Mapping[str, Any]]], name: str,
                     scale: float, **style: Any) -> None:
    """One method/group line of the few-shot figure with its CI error bars."""
    y = np.array([c[name] for _, c in cells], float) * scale
    lo = np.array([c[f"{name}_lo"] for _, c in cells], float) * scale
    hi = np.array([c[f"{name}_hi"] for _, c in cells], float) * scale
    err = np.nan_to_num(np.vstack([y - lo, hi - y]), nan=0.0)
    ax.errorbar(ks, y, yerr=err, marker="o", markersize=4, capsize=3, linewidth=1.3, **style)


_TRAIN_KEYS = ("meta/pre_adapt_return", "meta/post_adapt_return", "train/return")


def _fig_training(rows: Sequence[Mapping[str, Any]], path: Path) -> bool:
    """Training returns vs env steps, one panel per phase; False when nothing to plot."""
    by: dict[str, dict[Any, list]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        if row.get("kind") == "iteration" and row.get("phase") and row.get("env_steps") is not None:
            by[row["phase"]][row.get("seed", 0)].append(row)
    if not by:
        return False
    phases = sorted(by)
    fig, axes = _new_figure(len(phases))
    for ax, phase in zip(axes[0], phases, strict=True):
        _training_panel(ax, phase, by[phase])
    fig.savefig(path, dpi=110)
    return True


def _training_panel(ax: Any, phase: str, seeds: Mapping[Any, Sequence[Mapping[str, Any]]]) -> None:
    """One phase of the training figure: each return statistic vs env steps, one line per seed."""
    palette = ("#d62728", "#ff7f0e", "#1f77b4", "#9467bd", "#8c564b")
    rows = [r for its in seeds.values() for r in its]
    keys = [k for k in _TRAIN_KEYS if any(k in r for r in rows)]
    keys = keys or sorted({k for r in rows for k in r if "return" in k and isinstance(r[k], (int, float))})[:4]
    for j, key in enumerate(keys):
        for i, its in enumerate(its for _, its in sorted(seeds.items(), key=lambda kv: str(kv[0]))):
            pts = sorted((r["env_steps"], r[key]) for r in its if isinstance(r.get(key), (int, float)))
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], color=palette[j % len(palette)], alpha=0.85,
                        linewidth=1.2, label=key if i == 0 else None)
    ax.set_title(f"{phase} ({len(seeds)} seed(s))")
    ax.set_xlabel("training env steps")
    ax.set_ylabel("return")
    ax.grid(alpha=0.3)
    if keys:
        ax.legend(fontsize=8)


def _make_figures(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], out: Path) -> dict[str, str]:
    """Write every figure the data allows; returns {file name: caption}."""
    cfg = summary["settings"]
    kw = {"grid_step": cfg["plot_grid_step"], "max_steps": cfg["adapt_steps"]}
    reward = adaptation_curves(rows, metric="reward", **kw)
    success = adaptation_curves(rows, metric="success", **kw)
    groups = summary["groups"]
    main = "unseen" if "unseen" in groups else groups[0]
    made = {}
    _fig_adaptation(reward, main, "mean episodic reward", out / "fig1_reward.png", cfg["adapt_steps"])
    made["fig1_reward.png"] = f"Mean episodic reward during test-time adaptation on {main} tasks (95% CI bands)"
    _fig_adaptation(success, main, "success rate (%)", out / "fig1_success.png", cfg["adapt_steps"], percent=True)
    made["fig1_success.png"] = f"Success rate during test-time adaptation on {main} tasks (95% CI bands)"
    two = [m for m in ("pre", "meta") if m in summary["methods"]] or summary["methods"][:2]
    if any((m, g) in reward for m in two for g in ("seen", "unseen")) and len(groups) > 1:
        _fig_seen_unseen(reward, success, two, out / "fig2_seen_unseen.png")
        made["fig2_seen_unseen.png"] = "Seen vs unseen tasks: reward (top) and success rate (bottom)"
    _fig_few_shot(summary["few_shot"], out / "fewshot.png")
    made["fewshot.png"] = "First episode after k adaptation updates: reward and success (95% CI)"
    if _fig_training(rows, out / "training.png"):
        made["training.png"] = "Training curves per phase"
    return made


# ---------------------------------------------------------------------------------------- markdown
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


# ---------------------------------------------------------------------------------------- entry point
def build_report(run_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write figures, results.json and report.md for a run directory.

    Args:
        run_dir: The run directory (holding metrics.jsonl, optionally run.json).
        out_dir: Where to write (default ``run_dir/report``).

    Returns:
        Path of the report.md written.

    Raises:
        UserError: The directory has no metrics.jsonl or no adaptation episodes.
    """
    run_dir = Path(run_dir)
    rows, notes = _load(run_dir)
    if not adapt_episodes(rows):
        raise UserError(f"{run_dir}: metrics.jsonl has no adaptation episodes (rows with kind='episode', "
                        "phase='adapt'); run the adaptation stage before asking for a report")
    run_info, info_notes = load_run_info(run_dir)
    notes = [*notes, *info_notes]
    summary = summarize(rows, run_info)
    summary["notes"] = notes
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"cannot create report directory {out}: {err.strerror or err}") from None
    figures = _make_figures(rows, summary, out)
    summary["figures"] = figures
    (out / "results.json").write_text(dumps_results(summary))
    report = out / "report.md"
    report.write_text(render_markdown(summary, figures, run_dir, notes))
    return report
