"""Reports from a run directory: figures, tables, ``results.json`` and ``report.md``.

The input is ``run_dir/metrics.jsonl`` (one JSON object per line) and, when present,
``run_dir/run.json``. Two kinds of rows are used:

* adaptation episodes (``kind == "episode"``, ``phase == "adapt"``): one row per finished episode of
  test-time adaptation of one initialisation (``method``: meta, pre, rand) on one task of a group
  (seen, unseen, validation) for one seed;
* adaptation streams (``kind == "adapt-stream"``): one row per (method, group, task, seed) when its
  adaptation ends, with its update counts (the test-time updates table);
* training iterations (``kind == "iteration"``): meta-training and pretraining progress, used for the
  training figure and the compute table (run.json's ``compute`` record wins where present).

Every statistic is computed per (task, seed) pair first and then averaged over pairs, so a pair with
many short episodes weighs as much as one with few long ones. Confidence intervals are two-sided 95%
Student-t intervals over pairs (n = number of pairs; n = 1 gives no interval).

The package, in the order the data flows:

* ``load.py``: reading ``metrics.jsonl`` / ``run.json``, grouping adaptation episodes by pair;
* ``stats.py``: t intervals, adaptation curves, AUC (of reward and of success), paired differences,
  few-shot cells, final success;
* ``claims.py``: the paper's two claims, decided by one rule (the 95% interval of a paired difference
  must exclude 0), and the seen - unseen gaps claim 2 rests on;
* ``summary.py``: everything the report shows as one dict, and its ``results.json`` text;
* ``figures.py``: Figure 1, Figure 2, few-shot and training figures (matplotlib);
* ``markdown.py``: ``report.md``;
* this file: :func:`build_report`, which runs them in that order, and the public names.

Typical use::

    from adaptdrive.report import build_report
    out = build_report("runs/urban__all__0__2024-01-01")   # -> runs/.../report/report.md
"""

from __future__ import annotations

from pathlib import Path

from adaptdrive.errors import UserError
from adaptdrive.report.claims import claim1, claim2, decide, generalization_gaps
from adaptdrive.report.figures import color, figures_from_results, make_figures
from adaptdrive.report.load import (
    GROUPS,
    LABELS,
    METHODS,
    adapt_episodes,
    label,
    load_rows,
    load_run_info,
    load_selection,
    ordered,
    read_run,
)
from adaptdrive.report.markdown import render_markdown
from adaptdrive.report.stats import (
    AUC_STEPS,
    DEFAULT_FEW_SHOT,
    DEFAULT_STEPS_PER_UPDATE,
    adaptation_curves,
    area_under_curve,
    few_shot,
    make_grid,
    mean_ci,
    pair_curve,
    paired_difference,
    t_critical,
)
from adaptdrive.report.summary import dumps_results, json_safe, run_settings, summarize, update_counts

__all__ = [
    "AUC_STEPS", "DEFAULT_FEW_SHOT", "DEFAULT_STEPS_PER_UPDATE", "GROUPS", "LABELS", "METHODS",
    "adapt_episodes", "adaptation_curves", "area_under_curve", "build_report", "claim1", "claim2", "color",
    "decide", "dumps_results", "few_shot", "generalization_gaps", "json_safe", "label", "load_rows",
    "load_run_info", "make_figures", "make_grid", "mean_ci", "ordered", "pair_curve", "paired_difference",
    "render_markdown", "run_settings", "summarize", "t_critical", "update_counts",
]

def build_report(run_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write figures, results.json and report.md for a run directory.

    Args:
        run_dir: The run directory (holding metrics.jsonl, optionally run.json).
        out_dir: Where to write (default ``run_dir/report``).

    Returns:
        Path of the report.md written.

    Raises:
        UserError: The directory has no metrics.jsonl or no adaptation episodes.

    A directory with a results.json but no metrics.jsonl (a published result whose run directory is
    gone) gets the figures the summary allows and a ``figures.md`` listing them (its path is returned).
    """
    run_dir = Path(run_dir)
    if not (run_dir / "metrics.jsonl").is_file() and (run_dir / "results.json").is_file():
        return _report_from_results(run_dir, Path(out_dir) if out_dir is not None else run_dir / "report")
    rows, notes = read_run(run_dir)
    if not adapt_episodes(rows):
        raise UserError(f"{run_dir}: metrics.jsonl has no adaptation episodes (rows with kind='episode', "
                        "phase='adapt'); run the adaptation stage before asking for a report")
    run_info, info_notes = load_run_info(run_dir)
    notes = [*notes, *info_notes]
    summary = summarize(rows, run_info)
    summary["selection"] = load_selection(run_dir, run_info)
    summary["notes"] = notes
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"cannot create report directory {out}: {err.strerror or err}") from None
    figures = make_figures(rows, summary, out)
    summary["figures"] = figures
    (out / "results.json").write_text(dumps_results(summary))
    report = out / "report.md"
    report.write_text(render_markdown(summary, figures, run_dir, notes))
    return report


def _report_from_results(run_dir: Path, out: Path) -> Path:
    """Figures from ``run_dir/results.json`` alone, and figures.md listing them."""
    import json

    try:
        summary = json.loads((run_dir / "results.json").read_text())
        out.mkdir(parents=True, exist_ok=True)
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"{run_dir / 'results.json'} cannot be read, or {out} written: {err}") from None
    made = figures_from_results(summary, out)
    lines = [f"# Figures of {run_dir} (from its results.json)", "",
             "The run directory's metrics.jsonl is not here, so only the figures the summary allows are drawn "
             "(no rolling-window curves, no training curves) and the tables stay in its own report.md.", ""]
    for name, caption in made.items():
        lines += [f"![{caption}]({name})", "", f"*{caption}.*", ""]
    path = out / "figures.md"
    path.write_text("\n".join(lines))
    return path
