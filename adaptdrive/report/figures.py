"""The report's figures (matplotlib, Agg canvas, no pyplot state).

Every figure is titled with what it shows and the n behind it:

* ``claim1_success.png`` (claim 1, the report's first figure): mean-action success against
  adaptation env steps (or updates) per method, the mean over (task, seed) pairs with its 95 %
  band, one panel per unseen group (and heldout beside them);
* ``claim2_drop.png`` (claim 2): the seen - unseen drop per method, each unseen group a bar, with
  95 % intervals over seeds: of the reward AUC and of mean-action success at the last point;
* ``fig1_success.png``, ``fig1_reward.png``: adaptation curves, success rate and episode reward
  against adaptation env steps, each stream's rolling mean over its last W episodes
  (:func:`~adaptdrive.report.stats.rolling_curves`), the mean over (task, seed) pairs with a light
  95 % band, one panel per task group;
* ``fig2_seen_unseen.png``: seen vs unseen (and sampled) as bars with 95 % intervals per method:
  success AUC, reward AUC and, where the run evaluated it, mean-action success after the last k;
* ``fewshot.png``: the few-shot table as heat maps (success of the first episode after k updates;
  mean-action success after k updates where evaluated);
* ``training.png``: training curves per seed (return, mean-action success on the seen tasks, and
  ``critic/loss`` on one log scale across the phases, so Meta-RL's and Pre-RL's read side by side).

The bar and heat-map figures read only the summary (:func:`~adaptdrive.report.summary.summarize`,
or a ``results.json`` loaded back), the curves read the rows.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from adaptdrive.report.load import GROUPS, METHODS, Key, label, ordered
from adaptdrive.report.stats import rolling_curves

COLORS: dict[str, str] = {"meta": "#d62728", "pre": "#1f77b4", "pre-ft": "#17becf", "pre-adam": "#9467bd", "rand": "#2ca02c"}
GROUP_COLORS: dict[str, str] = {"seen": "#4c72b0", "unseen": "#dd8452", "sampled": "#8172b3", "validation": "#55a868",
                               "heldout": "#c44e52"}
SEED_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
BAND_ALPHA = 0.12
TRAIN_SMOOTH = 5  # iterations in the training figure's rolling mean
#: Pre-RL's critic loss and Meta-RL's outer critic loss are logged under the same key.
CRITIC_KEY = "critic/loss"


def color(method: str) -> str:
    """Fixed colour of a method (grey for unknown ones)."""
    return COLORS.get(method, "#7f7f7f")


def new_figure(ncols: int, nrows: int = 1, width: float = 4.8, height: float = 3.6,
                sharey: bool | str = False) -> tuple[Any, Any]:
    """A pyplot-free Agg figure (safe alongside other code using pyplot) and its axes array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height * nrows + 0.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharey=sharey)
    return fig, axes


def _suptitle(fig: Any, text: str) -> None:
    """A figure title wrapped to the figure's width (about 13 characters per inch at this size)."""
    import textwrap

    fig.suptitle(textwrap.fill(text, max(40, int(fig.get_figwidth() * 13))), fontsize=10)


def _num(x: Any) -> float:
    """A float from a summary value (None and non-numbers -> NaN; results.json writes NaN as null)."""
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


# ---------------------------------------------------------------------------- adaptation curves
def _window_text(curves: Mapping[Key, Mapping[str, Any]]) -> str:
    ws = sorted({int(c["window"]) for c in curves.values()})
    return str(ws[0]) if len(ws) == 1 else f"{ws[0]}-{ws[-1]}"


def _fig_adaptation(curves: Mapping[Key, Mapping[str, Any]], ylabel: str, scale: float, title: str,
                    path: Path) -> None:
    """One panel per group; per method the mean rolling curve over pairs and its light 95 % band."""
    groups = ordered({g for _, g in curves}, GROUPS)
    fig, axes = new_figure(len(groups), sharey=True)
    for ax, group in zip(axes[0], groups, strict=True):
        for method in ordered({m for m, g in curves if g == group}, METHODS):
            c = curves[(method, group)]
            ax.plot(c["grid"], c["mean"] * scale, color=color(method), linewidth=1.8,
                    label=f"{label(method)} (n={c['n_pairs']})")
            if np.isfinite(c["lo"]).any():
                ax.fill_between(c["grid"], c["lo"] * scale, c["hi"] * scale, color=color(method), alpha=BAND_ALPHA,
                                linewidth=0)
        ax.set_title(f"{group} tasks")
        ax.set_xlabel("adaptation env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, title="method (n = task-seed pairs)", title_fontsize=7)
    axes[0, 0].set_ylabel(ylabel)
    if scale == 100.0:
        axes[0, 0].set_ylim(-2, 102)
    _suptitle(fig, title)
    fig.savefig(path, dpi=110)


# ---------------------------------------------------------------------------- the two claims' figures
#: The groups of the claims' figures: the unseen ones, then heldout beside them.
CLAIM_GROUPS = ("unseen", "sampled", "heldout")


def _points(cells: Mapping[str, Any]) -> list[str]:
    return sorted((k for k in cells if k != "final"), key=int)


def fig_claim1(summary: Mapping[str, Any], path: Path) -> bool:
    """Claim 1: mean-action success vs adaptation env steps per method, one panel per unseen group; False without evaluations."""
    evals = summary.get("evaluations") or {}
    groups = [g for g in CLAIM_GROUPS if any(g in gs for gs in evals.values())]
    if not groups:
        return False
    unit = "adaptation env steps" if summary.get("evaluation_unit") == "env_steps" else "test-time updates"
    fig, axes = new_figure(len(groups), sharey=True)
    for ax, group in zip(axes[0], groups, strict=True):
        ns = set()
        xs_all: list[float] = []
        for method in ordered({m for m, gs in evals.items() if group in gs}, METHODS):
            cells = evals[method][group]
            ks = _points(cells)
            xs = np.array([float(k) for k in ks])
            mean = np.array([_num(cells[k]["success"].get("mean")) for k in ks]) * 100
            lo = np.array([_num(cells[k]["success"].get("lo")) for k in ks]) * 100
            hi = np.array([_num(cells[k]["success"].get("hi")) for k in ks]) * 100
            n = max((int(cells[k]["success"].get("n") or 0) for k in ks), default=0)
            ns.add(n)
            xs_all += list(xs)
            ax.plot(xs, mean, "o-", color=color(method), linewidth=1.8, markersize=4, label=f"{label(method)} (n={n})")
            ok = np.isfinite(lo) & np.isfinite(hi)
            if ok.any():
                ax.fill_between(xs[ok], lo[ok], hi[ok], color=color(method), alpha=0.15, linewidth=0)
        positive = [x for x in xs_all if x > 0]
        if positive:
            ax.set_xscale("symlog", linthresh=min(positive))
        where = " (beside: held-out maps, seen-range conditions)" if group == "heldout" else ""
        ax.set_title(f"{group} tasks{where}", fontsize=9)
        ax.set_xlabel(unit)
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, title="method (n = task-seed pairs)", title_fontsize=7)
    axes[0, 0].set_ylabel("mean-action success (%)")
    _suptitle(fig, f"Claim 1 (Meta-RL adapts faster): mean-action success after k {unit}, mean over (task, seed) "
                   "pairs with 95 % intervals, per unseen group")
    fig.savefig(path, dpi=110)
    return True


def fig_claim2(summary: Mapping[str, Any], path: Path) -> bool:
    """Claim 2: the seen - unseen drop per method (bars per unseen group, 95 % intervals over seeds); False without it."""
    gaps = summary.get("gaps_by_group") or {}
    groups = [g for g in CLAIM_GROUPS if gaps.get(g)]
    if not groups:
        return False
    methods = ordered({m for g in groups for m in gaps[g]}, METHODS)
    common = None
    for g in groups:
        for m in gaps[g]:
            ks = set(gaps[g][m].get("success_at") or {})
            common = ks if common is None else common & ks
    k_last = max(common, key=int) if common else None
    unit = "env steps" if summary.get("evaluation_unit") == "env_steps" else "updates"
    panels = [("reward AUC: seen − group", lambda gap: gap.get("auc_per_seed"), 1.0, "drop (reward)")]
    if k_last is not None:
        panels.append((f"mean-action success after {int(k_last):,} {unit}: seen − group",
                       lambda gap: (gap.get("success_at") or {}).get(k_last, {}).get("per_seed"), 100.0,
                       "drop (success, pts)"))
    fig, axes = new_figure(len(panels), width=max(4.2, 1.3 * len(methods) + 1.5))
    width = 0.8 / len(groups)
    for ax, (title, get, scale, ylabel) in zip(axes[0], panels, strict=True):
        for j, group in enumerate(groups):
            x = np.arange(len(methods)) + (j - (len(groups) - 1) / 2) * width
            vals = [get(gaps[group][m]) or {} if m in gaps[group] else {} for m in methods]
            mean = np.array([_num(v.get("mean")) for v in vals]) * scale
            lo = np.array([_num(v.get("lo")) for v in vals]) * scale
            hi = np.array([_num(v.get("hi")) for v in vals]) * scale
            err = np.nan_to_num(np.abs(np.vstack([mean - lo, hi - mean])), nan=0.0)
            ax.bar(x, np.nan_to_num(mean), width * 0.95, color=GROUP_COLORS.get(group, "#999999"),
                   label=f"seen − {group}", yerr=err, capsize=3, error_kw={"linewidth": 1, "ecolor": "#333333"})
            for xi, v, top in zip(x, vals, np.nan_to_num(np.fmax(hi, mean)), strict=True):
                if v.get("n"):
                    ax.annotate(f"n={v['n']}", (xi, top), ha="center", va="bottom", fontsize=6,
                                xytext=(0, 2), textcoords="offset points")
        ax.axhline(0, color="#333333", linewidth=0.8)
        ax.set_xticks(np.arange(len(methods)), [label(m) for m in methods], fontsize=8)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    _suptitle(fig, "Claim 2 (Meta-RL loses less from seen to unseen): the seen − unseen drop per method, mean over "
                   "seeds of each seed's drop, 95 % intervals over seeds (n = seeds)")
    fig.savefig(path, dpi=110)
    return True


# ---------------------------------------------------------------------------- seen vs unseen bars
def _bar_panels(summary: Mapping[str, Any]) -> list[tuple[str, str, float, dict[Key, Mapping[str, Any]]]]:
    """(title, y label, scale, {(method, group): {mean, lo, hi, n}}) of each bar panel the summary allows."""
    adaptation = summary.get("adaptation") or {}
    window = (summary.get("settings") or {}).get("auc_window", "the adaptation window")
    panels = [(f"success rate over the {window}\n(sampled actions: success AUC)", "success (%)", 100.0, "success_auc"),
              (f"mean episode reward over the {window}\n(reward AUC)", "reward", 1.0, "auc")]
    out = []
    for title, ylabel, scale, key in panels:
        cells = {(m, g): st["pooled"][key] for m, gs in adaptation.items() for g, st in gs.items()
                 if (st.get("pooled") or {}).get(key)}
        if cells:
            out.append((title, ylabel, scale, cells))
    evals = summary.get("evaluations") or {}
    ks = sorted({int(k) for gs in evals.values() for cells in gs.values() for k in cells if k != "final"})
    if ks:
        k = str(ks[-1])
        cells = {(m, g): c[k]["success"] for m, gs in evals.items() for g, c in gs.items() if k in c}
        unit = "env steps" if summary.get("evaluation_unit") == "env_steps" else "updates"
        out.append((f"mean-action success after {int(k):,} {unit}\n(separate evaluation envs)", "success (%)", 100.0,
                    cells))
    return out


def _fig_seen_unseen(summary: Mapping[str, Any], path: Path) -> bool:
    """Bars per method, one per group, with 95 % intervals; False when the run has one group only."""
    panels = _bar_panels(summary)
    groups = ordered({g for *_, cells in panels for _, g in cells}, GROUPS)
    if len(groups) < 2 or not panels:
        return False
    methods = ordered({m for *_, cells in panels for m, _ in cells}, METHODS)
    fig, axes = new_figure(len(panels), width=max(4.2, 1.3 * len(methods) + 1.5))
    width = 0.8 / len(groups)
    for ax, (title, ylabel, scale, cells) in zip(axes[0], panels, strict=True):
        for j, group in enumerate(groups):
            x = np.arange(len(methods)) + (j - (len(groups) - 1) / 2) * width
            vals = [cells.get((m, group)) or {} for m in methods]
            mean = np.array([_num(v.get("mean")) for v in vals]) * scale
            lo = np.array([_num(v.get("lo")) for v in vals]) * scale
            hi = np.array([_num(v.get("hi")) for v in vals]) * scale
            err = np.nan_to_num(np.vstack([mean - lo, hi - mean]), nan=0.0)
            ax.bar(x, np.nan_to_num(mean), width * 0.95, color=GROUP_COLORS.get(group, "#999999"), label=group,
                   yerr=err, capsize=3, error_kw={"linewidth": 1, "ecolor": "#333333"})
            for xi, v, top in zip(x, vals, np.nan_to_num(np.fmax(hi, mean)), strict=True):
                if v.get("n"):
                    ax.annotate(f"n={v['n']}", (xi, top), ha="center", va="bottom", fontsize=6,
                                xytext=(0, 2), textcoords="offset points")
        ax.set_xticks(np.arange(len(methods)), [label(m) for m in methods], fontsize=8)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7, title="group", title_fontsize=7)
    _suptitle(fig, "Seen vs unseen tasks, per method: mean over (task, seed) pairs with 95 % intervals "
                   "(n = pairs per bar)")
    fig.savefig(path, dpi=110)
    return True


# ---------------------------------------------------------------------------- few-shot heat map
def _heat_rows(table: Mapping[str, Mapping[str, Mapping[Any, Any]]], value: Any
               ) -> tuple[list[str], list[int], np.ndarray, np.ndarray]:
    """Row labels, k values, values (%) and n of a {method: {group: {k: cell}}} table."""
    series = [(m, g) for m in ordered(table, METHODS) for g in ordered(table[m], GROUPS)]
    ks = sorted({int(k) for m, g in series for k in table[m][g] if str(k) != "final"})
    vals = np.full((len(series), len(ks)), np.nan)
    ns = np.zeros((len(series), len(ks)), int)
    for i, (m, g) in enumerate(series):
        cells = {str(k): c for k, c in table[m][g].items()}
        for j, k in enumerate(ks):
            v, n = value(cells.get(str(k)))
            vals[i, j], ns[i, j] = v, n
    return [f"{label(m)} · {g}" for m, g in series], ks, vals, ns


def _fig_few_shot(summary: Mapping[str, Any], path: Path) -> bool:
    """Success after k updates as heat maps (rows method x group, columns k); False when there is no table."""
    def first_episode(c: Any) -> tuple[float, int]:
        return (_num(c.get("success")) * 100, int(c.get("n") or 0)) if c else (math.nan, 0)

    def mean_action(c: Any) -> tuple[float, int]:
        s = (c or {}).get("success") or {}
        return _num(s.get("mean")) * 100, int(s.get("n") or 0)

    unit = "adaptation env steps" if summary.get("evaluation_unit") == "env_steps" else "updates"
    maps = [("first episode starting at or after k updates\n(sampled actions)", summary.get("few_shot") or {},
             first_episode, "test-time updates k"),
            (f"mean-action evaluation after k {unit}\n(separate envs)", summary.get("evaluations") or {}, mean_action,
             "test-time updates k" if unit == "updates" else "adaptation env steps k")]
    maps = [(t, tab, f, x) for t, tab, f, x in maps if any(tab.get(m) for m in tab)]
    if not maps:
        return False
    rows0 = len(_heat_rows(maps[0][1], maps[0][2])[0])
    fig, axes = new_figure(len(maps), width=5.2, height=0.45 * rows0 + 1.6)
    image = None
    for ax, (title, table, value, xlabel) in zip(axes[0], maps, strict=True):
        rows, ks, vals, ns = _heat_rows(table, value)
        image = ax.imshow(np.ma.masked_invalid(vals), cmap="viridis", vmin=0, vmax=100, aspect="auto")
        for i in range(vals.shape[0]):
            for j in range(vals.shape[1]):
                text = "–" if not np.isfinite(vals[i, j]) else f"{vals[i, j]:.0f}\nn={ns[i, j]}"
                ax.text(j, i, text, ha="center", va="center", fontsize=6,
                        color="white" if np.isfinite(vals[i, j]) and vals[i, j] < 60 else "black")
        ax.set_xticks(range(len(ks)), [str(k) for k in ks], fontsize=8)
        ax.set_yticks(range(len(rows)), rows, fontsize=7)
        ax.set_xlabel(xlabel)
        ax.set_title(title, fontsize=9)
    fig.colorbar(image, ax=axes[0].tolist(), label="success (%)", shrink=0.9)
    k_is = "test-time updates" if unit == "updates" else "(updates or env steps, as each panel says)"
    _suptitle(fig, f"Success after k {k_is}, mean over (task, seed) pairs (n per cell; – : no pair got there)")
    fig.savefig(path, dpi=110)
    return True


# ---------------------------------------------------------------------------- training curves
#: Return statistics of the training figure, in order of preference (the first tier a phase logs is drawn).
_TRAIN_KEYS = ((("meta/post_adapt_return", "-"), ("meta/last_inner_return", ":"), ("meta/pre_adapt_return", "--")),
               (("train/return", "-"),),
               (("rollout/episode_reward", "-"),))


def _smooth(y: np.ndarray, k: int = TRAIN_SMOOTH) -> np.ndarray:
    """Trailing rolling mean over up to k points."""
    c = np.concatenate([[0.0], np.cumsum(y)])
    idx = np.arange(1, len(y) + 1)
    lo = np.maximum(0, idx - k)
    return (c[idx] - c[lo]) / (idx - lo)


def _training_data(rows: Sequence[Mapping[str, Any]]) -> tuple[dict, dict]:
    """Iteration rows and ``eval-summary`` rows by phase then seed."""
    its: dict[str, dict[Any, list]] = defaultdict(lambda: defaultdict(list))
    evals: dict[str, dict[Any, list]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        if row.get("phase") and row.get("env_steps") is not None:
            if row.get("kind") == "iteration":
                its[row["phase"]][row.get("seed", 0)].append(row)
            elif row.get("kind") == "eval-summary":
                evals[row["phase"]][row.get("seed", 0)].append(row)
    return its, evals


def _fig_training(rows: Sequence[Mapping[str, Any]], path: Path) -> bool:
    """Per phase (columns): return per seed (top), mean-action success per seed (bottom); False when nothing to plot."""
    its, evals = _training_data(rows)
    if not its:
        return False
    phases = sorted(its)
    has_eval = any(evals.get(p) for p in phases)
    has_critic = any(isinstance(r.get(CRITIC_KEY), (int, float)) for p in phases for rs in its[p].values() for r in rs)
    nrows = 1 + has_eval + has_critic
    fig, axes = new_figure(len(phases), nrows)
    for col, phase in enumerate(phases):
        _return_panel(axes[0, col], phase, its[phase])
        if has_eval:
            _eval_panel(axes[1, col], phase, evals.get(phase) or {})
        if has_critic:
            _critic_panel(axes[nrows - 1, col], phase, its[phase])
    if has_critic and len(phases) > 1:  # one scale, so Meta-RL's and Pre-RL's critic losses read side by side
        lows, highs = zip(*(axes[nrows - 1, c].get_ylim() for c in range(len(phases))), strict=True)
        for c in range(len(phases)):
            axes[nrows - 1, c].set_ylim(min(lows), max(highs))
    _suptitle(fig, "Training curves per seed")
    fig.savefig(path, dpi=110)
    return True


def plot_training(ax_return: Any, ax_eval: Any, rows: Sequence[Mapping[str, Any]], phase: str) -> None:
    """The training figure's two panels of one phase on given axes (for figures of other scripts)."""
    its, evals = _training_data(rows)
    _return_panel(ax_return, phase, its.get(phase) or {})
    _eval_panel(ax_eval, phase, evals.get(phase) or {})


def _seed_order(by_seed: Mapping[Any, Any]) -> list[Any]:
    return sorted(by_seed, key=str)


def _return_panel(ax: Any, phase: str, seeds: Mapping[Any, Sequence[Mapping[str, Any]]]) -> None:
    logged = {k for rs in seeds.values() for r in rs for k in r}
    present = next(([(k, ls) for k, ls in tier if k in logged] for tier in _TRAIN_KEYS
                    if any(k in logged for k, _ in tier)), [])
    for i, seed in enumerate(_seed_order(seeds)):
        rs = sorted(seeds[seed], key=lambda r: r["env_steps"])
        for key, ls in present:
            pts = [(r["env_steps"], r[key]) for r in rs if isinstance(r.get(key), (int, float))]
            if pts:
                x, y = np.array(pts, float).T
                c = SEED_COLORS[i % len(SEED_COLORS)]
                ax.plot(x, y, color=c, alpha=0.2, linewidth=0.7)
                ax.plot(x, _smooth(y), color=c, linestyle=ls, linewidth=1.5,
                        label=f"seed {seed}: {key.split('/')[-1]}")
    ax.set_title(f"{phase}: training return per iteration (sampled actions), {len(seeds)} seed(s)\n"
                 f"(faint: raw; line: rolling mean of {TRAIN_SMOOTH} iterations)", fontsize=9)
    ax.set_xlabel("training env steps")
    ax.set_ylabel("return")
    ax.grid(alpha=0.3)
    if present:
        ax.legend(fontsize=7)


def _critic_panel(ax: Any, phase: str, seeds: Mapping[Any, Sequence[Mapping[str, Any]]]) -> None:
    """``critic/loss`` per seed (log scale); a seed the collapse check flagged says so in its label."""
    for i, seed in enumerate(_seed_order(seeds)):
        rs = sorted(seeds[seed], key=lambda r: r["env_steps"])
        pts = [(r["env_steps"], r[CRITIC_KEY]) for r in rs
               if isinstance(r.get(CRITIC_KEY), (int, float)) and math.isfinite(r[CRITIC_KEY]) and r[CRITIC_KEY] > 0]
        if pts:
            x, y = np.array(pts, float).T
            flag = " (collapsed)" if rs and rs[-1].get("health/collapsed") else ""
            ax.plot(x, _smooth(y), color=SEED_COLORS[i % len(SEED_COLORS)], linewidth=1.3,
                    label=f"seed {seed}{flag}")
    ax.set_yscale("log")
    ax.set_title(f"{phase}: critic loss per iteration ({CRITIC_KEY}), rolling mean of {TRAIN_SMOOTH}", fontsize=9)
    ax.set_xlabel("training env steps")
    ax.set_ylabel("critic loss")
    ax.grid(alpha=0.3)
    if ax.get_lines():
        ax.legend(fontsize=7)


def _eval_panel(ax: Any, phase: str, seeds: Mapping[Any, Sequence[Mapping[str, Any]]]) -> None:
    episodes = set()
    for i, seed in enumerate(_seed_order(seeds)):
        for adapted, ls in ((True, "-"), (False, "--" if phase == "meta-train" else "-")):
            rs = sorted((r for r in seeds[seed] if bool(r.get("adapted")) == adapted), key=lambda r: r["env_steps"])
            if rs:
                episodes |= {int(r.get("episodes") or 0) for r in rs}
                note = " (after one inner step)" if adapted else (" (before the inner step)" if phase == "meta-train"
                                                                   else "")
                ax.plot([r["env_steps"] for r in rs], [100 * _num(r.get("success_rate")) for r in rs],
                        color=SEED_COLORS[i % len(SEED_COLORS)], linestyle=ls, marker="o", markersize=2.5,
                        linewidth=1.3, label=f"seed {seed}{note}")
    n = "/".join(str(e) for e in sorted(episodes)) or "?"
    ax.set_title(f"{phase}: mean-action success on the seen tasks\n({n} episodes per evaluation, "
                 f"{len(seeds)} seed(s))", fontsize=9)
    ax.set_xlabel("training env steps")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    if seeds:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no mean-action evaluations in this phase (run.eval_every: 0)", ha="center",
                va="center", fontsize=8, transform=ax.transAxes)


# ---------------------------------------------------------------------------- all of them
def make_figures(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], out: Path) -> dict[str, str]:
    """Write every figure the data allows; returns {file name: caption}."""
    cfg = summary["settings"]
    kw = {"grid_step": cfg["plot_grid_step"], "max_steps": cfg["adapt_steps"]}
    made = {}
    n_pairs = _pairs_text(summary)
    unit = "adaptation env steps" if summary.get("evaluation_unit") == "env_steps" else "test-time updates"
    if fig_claim1(summary, out / "claim1_success.png"):
        made["claim1_success.png"] = (f"Claim 1: mean-action success after k {unit} per method and unseen group, "
                                      "mean over (task, seed) pairs with 95 % intervals")
    if fig_claim2(summary, out / "claim2_drop.png"):
        made["claim2_drop.png"] = ("Claim 2: seen − unseen drop per method (reward AUC; mean-action success at the "
                                   "last point), 95 % intervals over seeds")
    for name, metric, ylabel, scale, what in (("fig1_success.png", "success", "success rate (%)", 100.0, "Success rate"),
                                              ("fig1_reward.png", "reward", "episode reward", 1.0, "Episode reward")):
        curves = rolling_curves(rows, metric=metric, **kw)
        _fig_adaptation(curves, ylabel, scale, f"{what} during test-time adaptation: each stream's rolling mean "
                        f"over its last {_window_text(curves)} episodes, mean over (task, seed) pairs, 95 % band",
                        out / name)
        groups = ", ".join(ordered({g for _, g in curves}, GROUPS))
        made[name] = (f"{what} against adaptation env steps, rolling mean of each stream's last "
                      f"{_window_text(curves)} episodes, one panel per group: {groups} ({n_pairs})")
    if _fig_seen_unseen(summary, out / "fig2_seen_unseen.png"):
        made["fig2_seen_unseen.png"] = f"Seen vs unseen tasks per method, bars with 95 % intervals ({n_pairs})"
    if _fig_few_shot(summary, out / "fewshot.png"):
        made["fewshot.png"] = f"Success after k test-time updates, heat map per method and group ({n_pairs})"
    if _fig_training(rows, out / "training.png"):
        seeds = len({(r.get("phase"), r.get("seed")) for r in rows if r.get("kind") == "iteration"})
        made["training.png"] = f"Training curves per seed (return; mean-action success on the seen tasks; {seeds} phase-seed runs)"
    return made


def _pairs_text(summary: Mapping[str, Any]) -> str:
    """'n = 12 (task, seed) pairs per method and group' (or the range when they differ)."""
    ns = sorted({int(st["pooled"]["n_pairs"]) for gs in (summary.get("adaptation") or {}).values()
                 for st in gs.values()})
    if not ns:
        return "no pairs"
    n = str(ns[0]) if len(ns) == 1 else f"{ns[0]}-{ns[-1]}"
    return f"n = {n} (task, seed) pairs per method and group"


def figures_from_results(summary: Mapping[str, Any], out: Path) -> dict[str, str]:
    """The figures a ``results.json`` alone allows (a run directory whose metrics.jsonl is gone).

    The bars and heat maps are the same as :func:`make_figures` draws; the adaptation curves are the
    binned means over pairs that results.json keeps (no episodes, so no rolling window), and there
    is no training figure (it needs the iteration rows).
    """
    made = {}
    n_pairs = _pairs_text(summary)
    if fig_claim1(summary, out / "claim1_success.png"):
        made["claim1_success.png"] = "Claim 1: mean-action success after k adaptation steps per method and unseen group"
    if fig_claim2(summary, out / "claim2_drop.png"):
        made["claim2_drop.png"] = "Claim 2: seen − unseen drop per method, 95 % intervals over seeds"
    for name, key, ylabel, scale, what in (("fig1_success.png", "success_curve", "success rate (%)", 100.0,
                                            "Success rate"),
                                           ("fig1_reward.png", "curve", "episode reward", 1.0, "Episode reward")):
        curves = {(m, g): {**{k: np.array([_num(v) for v in st["pooled"][key][k]]) for k in ("grid", "mean", "lo", "hi")},
                           "n_pairs": st["pooled"]["n_pairs"]}
                  for m, gs in (summary.get("adaptation") or {}).items() for g, st in gs.items()}
        if curves:
            _fig_adaptation(curves, ylabel, scale, f"{what} during test-time adaptation: mean over (task, seed) pairs "
                            "of each pair's binned episodes (from results.json: no rolling window), 95 % band",
                            out / name)
            made[name] = f"{what} against adaptation env steps, binned, one panel per group ({n_pairs})"
    if _fig_seen_unseen(summary, out / "fig2_seen_unseen.png"):
        made["fig2_seen_unseen.png"] = f"Seen vs unseen tasks per method, bars with 95 % intervals ({n_pairs})"
    if _fig_few_shot(summary, out / "fewshot.png"):
        made["fewshot.png"] = f"Success after k test-time updates, heat map per method and group ({n_pairs})"
    return made
