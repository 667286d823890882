"""Statistics over (task, seed) pairs: t intervals, adaptation curves, AUC, paired differences, few-shot cells.

Every statistic is computed per (task, seed) pair first and then averaged over pairs, so a pair with
many short episodes weighs as much as one with few long ones. Confidence intervals are two-sided 95%
Student-t intervals over pairs (n = number of pairs; n = 1 gives no interval).
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from adaptdrive.errors import UserError
from adaptdrive.report.load import Key, Pair, adapt_episodes, episode_value, group_pairs

DEFAULT_STEPS_PER_UPDATE = 20
DEFAULT_FEW_SHOT: tuple[int, ...] = (0, 1, 2, 5, 10, 50, 500)
AUC_STEPS = 10_000
FINAL_FRACTION = 0.1  # "final" success: episodes ending in the last 10% of the adaptation window
RATE_METRICS = frozenset({"success", "collision", "off_road", "route_completion"})  # CIs clipped to [0, 1]
# Two-sided 95% critical values of Student's t for df = 1..30, then 40, 60, 120 and infinity.
_T95_SMALL = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
              2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
              2.052, 2.048, 2.045, 2.042)
_T95_LARGE = ((30, 2.042), (40, 2.021), (60, 2.000), (120, 1.980), (math.inf, 1.960))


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


def rate_bounds(metric: str) -> tuple[float, float] | None:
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
    vals = np.array([episode_value(e, metric) for e in eps])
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


def aggregate_curves(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], metric: str, grid: np.ndarray,
               grid_step: int) -> dict[str, Any]:
    return _over_pairs({p: pair_curve(eps, metric, grid, grid_step) for p, eps in sorted(pairs.items())},
                       metric, grid)


def _over_pairs(curves: Mapping[Pair, np.ndarray], metric: str, grid: np.ndarray) -> dict[str, Any]:
    """Mean curve over pairs with its 95% band (pairs with no finite value are left out)."""
    curves = {p: c for p, c in curves.items() if np.isfinite(c).any()}
    matrix = np.vstack(list(curves.values())) if curves else np.empty((0, len(grid)))
    mean, lo, hi, n = _columns_ci(matrix, rate_bounds(metric))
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
    eps, grid = _episodes_and_grid(rows, grid_step, max_steps)
    return {k: aggregate_curves(pairs, metric, grid, grid_step) for k, pairs in group_pairs(eps, seeds).items()}


def _episodes_and_grid(rows: Iterable[Mapping[str, Any]], grid_step: int,
                       max_steps: int | None) -> tuple[list[dict[str, Any]], np.ndarray]:
    """The adaptation episodes and the curves' grid (up to ``max_steps``, default the largest env_steps)."""
    eps = adapt_episodes(rows)
    if max_steps is None:
        max_steps = int(max((e["env_steps"] for e in eps), default=1))
    return eps, make_grid(grid_step, max_steps)


def _pair_auc(eps: Sequence[Mapping[str, Any]], max_steps: int, grid_step: int,
              metric: str = "reward") -> tuple[float, float]:
    """(normalised area, covered fraction) of one pair's ``metric`` curve over (0, max_steps]."""
    grid = make_grid(grid_step, max_steps)
    curve = pair_curve(eps, metric, grid, grid_step)[1:]
    covered = np.isfinite(curve)
    if not covered.any():
        return math.nan, 0.0
    return float(curve[covered].mean()), float(covered.mean())


def auc_of_pairs(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], max_steps: int,
                 grid_step: int, metric: str = "reward") -> dict[str, Any]:
    """AUC of ``metric`` per (task, seed) pair and its mean and 95% interval over pairs.

    Args:
        pairs: Episodes by (task, seed), each list sorted by env_steps.
        max_steps: Window length in env steps.
        grid_step: Resolution of the curve.
        metric: Episode field ("reward"; "success" gives the mean success rate over the window).

    Returns:
        ``{"mean", "lo", "hi", "n", "metric", "max_steps", "per_pair": [{"task", "seed", "auc",
        "covered"}], "partial_pairs"}`` (rates have their interval clipped to [0, 1]).
    """
    per_pair = []
    for (task, seed), eps in sorted(pairs.items()):
        auc, cov = _pair_auc(eps, max_steps, grid_step, metric)
        if math.isfinite(auc):
            per_pair.append({"task": task, "seed": seed, "auc": auc, "covered": cov})
    stats = mean_ci((p["auc"] for p in per_pair), rate_bounds(metric))
    return {**stats, "metric": metric, "max_steps": max_steps, "per_pair": per_pair,
            "partial_pairs": sum(1 for p in per_pair if p["covered"] < 1.0)}


def area_under_curve(rows: Iterable[Mapping[str, Any]], method: str, group: str, max_steps: int = AUC_STEPS,
                     *, grid_step: int = DEFAULT_STEPS_PER_UPDATE, metric: str = "reward",
                     seeds: Iterable[int] | None = None) -> dict[str, Any]:
    """Normalised area under the reward (or another metric's) curve over the first ``max_steps`` env steps.

    Per (task, seed) pair: the mean of its step-function curve (see :func:`pair_curve`) at the
    grid points in (0, max_steps], i.e. the average episodic reward (or, with ``metric="success"``,
    the success rate) over the window. A pair that stopped before the window ends is averaged over
    the part it covers (``covered`` < 1).

    Args:
        rows: Rows from :func:`load_rows`.
        method: "meta", "pre" or "rand".
        group: "seen", "unseen" or "validation".
        max_steps: Window length in env steps.
        grid_step: Resolution of the curve (the env steps between updates is natural).
        metric: Episode field ("reward" or "success", ...).
        seeds: Only these seeds (default: all).

    Returns:
        ``{"mean", "lo", "hi", "n", "metric", "max_steps", "per_pair": [{"task", "seed", "auc",
        "covered"}], "partial_pairs"}``; mean is NaN when the method/group has no episodes.
    """
    pairs = group_pairs(adapt_episodes(rows), seeds).get((method, group), {})
    return auc_of_pairs(pairs, max_steps, grid_step, metric)


def paired_difference(a: Mapping[Any, float], b: Mapping[Any, float]) -> dict[str, Any]:
    """Mean and 95% t interval of ``a[k] - b[k]`` over the keys both have with finite values.

    The unit of pairing is the key: a (task, seed) pair for AUCs of two methods, a seed for two
    methods' seen - unseen gaps. Pairing removes what both share (the task's difficulty, the
    seed's luck), so the interval of the difference is what decides whether one is above the other.

    Args:
        a: Value per key of the first quantity.
        b: Value per key of the second.

    Returns:
        ``{"mean", "lo", "hi", "n", "keys"}``: lo/hi NaN for n < 2; ``keys`` lists the keys used, sorted.
    """
    keys = sorted(k for k in set(a) & set(b)
                  if a[k] is not None and b[k] is not None and math.isfinite(a[k]) and math.isfinite(b[k]))
    return {**mean_ci(float(a[k]) - float(b[k]) for k in keys), "keys": keys}


def few_shot_cell(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], k: int) -> dict[str, Any] | None:
    """Reward/success of each pair's first episode starting at or after k updates, over pairs."""
    firsts = []
    for eps in pairs.values():
        ep = next((e for e in eps if e.get("updates_at_start") is not None and e["updates_at_start"] >= k), None)
        if ep is not None:
            firsts.append(ep)
    if not firsts:
        return None
    reward = mean_ci(episode_value(e, "reward") for e in firsts)
    success = mean_ci((episode_value(e, "success") for e in firsts), (0.0, 1.0))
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
    for (method, group), pairs in group_pairs(adapt_episodes(rows), seeds).items():
        table[method][group] = {int(k): few_shot_cell(pairs, int(k)) for k in updates}
    return dict(table)


def pair_means(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], metric: str) -> dict[str, float | int]:
    """Mean over pairs of each pair's mean metric over all its episodes."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return mean_ci((float(np.nanmean([episode_value(e, metric) for e in eps])) for eps in pairs.values()),
                       rate_bounds(metric))


def final_success_rate(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], window: int) -> dict[str, float | int]:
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


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % with z = 1.96).

    Unlike the normal approximation it stays inside [0, 1] and does not collapse to a point at
    0 / n or n / n, where a t interval over 0/1 outcomes would claim certainty.

    Args:
        successes: Successful trials (0 <= successes <= n).
        n: Trials; n = 0 gives (NaN, NaN).
        z: Normal quantile of the confidence level.

    Returns:
        (lo, hi).
    """
    if n <= 0:
        return math.nan, math.nan
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def rolling_window(pairs: Mapping[Pair, Sequence[Mapping[str, Any]]], target: int = 20) -> int:
    """Episodes per rolling window: about a fifth of a pair's episodes (median pair), between 3 and ``target``."""
    counts = sorted(len(eps) for eps in pairs.values())
    if not counts:
        return 3
    return int(min(target, max(3, counts[len(counts) // 2] // 5)))


def rolling_pair_curve(eps: Sequence[Mapping[str, Any]], metric: str, grid: np.ndarray, window: int) -> np.ndarray:
    """One (task, seed) pair's rolling mean of ``metric`` over its last ``window`` episodes, on the grid.

    Value at grid point s = the mean over the (up to) ``window`` episodes that ended last at or
    before s; NaN before the pair's first episode ended and beyond its horizon
    (:func:`_pair_horizon`). Unlike :func:`pair_curve`, a 0/1 metric becomes a rate that moves in
    steps of 1 / window instead of a step function between 0 and 1.

    Args:
        eps: The pair's episodes sorted by env_steps.
        metric: Row field, e.g. "reward" or "success".
        grid: Grid from :func:`make_grid`.
        window: Episodes per window (>= 1).

    Returns:
        Array of len(grid).
    """
    ends = np.array([float(e["env_steps"]) for e in eps])
    vals = np.array([episode_value(e, metric) for e in eps])
    keep = np.isfinite(vals)
    ends, vals = ends[keep], vals[keep]
    curve = np.full(len(grid), np.nan)
    if not ends.size:
        return curve
    csum = np.concatenate([[0.0], np.cumsum(vals)])
    last = np.searchsorted(ends, grid, side="right")  # episodes ended at or before each grid point
    first = np.maximum(0, last - max(1, int(window)))
    has = last > 0
    curve[has] = (csum[last[has]] - csum[first[has]]) / (last[has] - first[has])
    curve[grid > _pair_horizon(eps)] = np.nan
    return curve


def rolling_curves(rows: Iterable[Mapping[str, Any]], *, metric: str = "reward", grid_step: int = 100,
                   max_steps: int | None = None, window: int | None = None) -> dict[Key, dict[str, Any]]:
    """Rolling-window adaptation curves: the mean over pairs of :func:`rolling_pair_curve`, with a 95 % band.

    Args:
        rows: Rows from :func:`load_rows` (other kinds are ignored).
        metric: Episode field to plot.
        grid_step: Grid spacing in env steps.
        max_steps: Last grid point (default: the largest env_steps seen).
        window: Episodes per window (default: :func:`rolling_window` of each (method, group)).

    Returns:
        ``{(method, group): {"grid", "mean", "lo", "hi", "n", "pairs", "n_pairs", "window"}}`` as
        :func:`adaptation_curves` (``n`` = pairs present at each grid point).
    """
    eps, grid = _episodes_and_grid(rows, grid_step, max_steps)
    out = {}
    for key, pairs in group_pairs(eps).items():
        w = window or rolling_window(pairs)
        curves = {p: rolling_pair_curve(e, metric, grid, w) for p, e in sorted(pairs.items())}
        out[key] = {**_over_pairs(curves, metric, grid), "window": w}
    return out
