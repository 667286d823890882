"""The report's figures (matplotlib, Agg canvas, no pyplot state).

Figure 1 (``fig1_reward.png``, ``fig1_success.png``): adaptation curves on unseen tasks, full run and
zoom. Figure 2 (``fig2_seen_unseen.png``): seen vs unseen per method. Also the few-shot figure and
the training curves.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from adaptdrive.report.load import GROUPS, METHODS, Key, label, ordered
from adaptdrive.report.stats import adaptation_curves

COLORS: dict[str, str] = {"meta": "#d62728", "pre": "#1f77b4", "pre-adam": "#9467bd", "rand": "#2ca02c"}
GROUP_STYLES: dict[str, str] = {"seen": "-", "unseen": "--", "sampled": ":", "heldout": "-."}
ZOOM_FRACTION = 0.1  # Figure 1 zoom panel: the first 10% of the adaptation window


def color(method: str) -> str:
    """Fixed colour of a method (grey for unknown ones)."""
    return COLORS.get(method, "#7f7f7f")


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
            for group in ordered({g for m, g in curves if m == method}, ("seen", "heldout", "unseen", "sampled")):
                c = curves[(method, group)]
                c = {**c, **{k: c[k] * scale for k in ("mean", "lo", "hi")}}
                _plot_band(ax, c, color=color(method), linestyle=GROUP_STYLES.get(group, ":"),
                           band_alpha=0.25 if group == "seen" else 0.1,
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


def make_figures(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], out: Path) -> dict[str, str]:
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
