"""Reading a run directory: the rows of ``metrics.jsonl``, ``run.json``, and the adaptation episodes.

Rows are dicts, one per line of ``metrics.jsonl``. Adaptation episodes (``kind == "episode"``,
``phase == "adapt"``) are grouped by (method, group) and then by (task, seed) pair, the unit every
statistic in :mod:`adaptdrive.report.stats` is computed over.
"""

from __future__ import annotations

import json
import math
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from adaptdrive.errors import UserError

# The names rows use for initialisations and task groups, in the order tables and figures list them.
METHODS: tuple[str, ...] = ("meta", "pre", "pre-ft", "pre-adam", "rand")
LABELS: dict[str, str] = {"meta": "Meta-RL", "pre": "Pre-RL", "pre-ft": "Pre-RL + fine-tuning", "pre-adam": "Pre-RL + Adam",
                         "rand": "Rand-RL"}
GROUPS: tuple[str, ...] = ("unseen", "sampled", "heldout", "seen", "validation")
Pair = tuple[str, int]  # (task, seed)
Key = tuple[str, str]  # (method, group)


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
    """Keep the last of rows logged twice (an episode, iteration or stream replayed after a resume)."""
    keyed: dict[tuple, dict[str, Any]] = {}
    order: list[tuple] = []
    for i, row in enumerate(rows):
        if row.get("kind") == "episode":
            key = ("e", row.get("phase"), row.get("method"), row.get("group"), row.get("task"),
                   row.get("seed"), row.get("env_steps"))
        elif row.get("kind") == "iteration":
            key = ("i", row.get("phase"), row.get("seed"), row.get("iteration"))
        elif row.get("kind") == "adapt-stream":
            key = ("s", row.get("method"), row.get("group"), row.get("task"), row.get("seed"))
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
    rows, notes = read_run(Path(run_dir))
    for note in notes:
        warnings.warn(note, stacklevel=2)
    return rows


def read_run(run_dir: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """The deduplicated rows of ``run_dir/metrics.jsonl`` and notes about skipped lines (no warnings)."""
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


def group_pairs(episodes: Iterable[Mapping[str, Any]],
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


def episode_value(ep: Mapping[str, Any], metric: str) -> float:
    v = ep.get(metric)
    return math.nan if v is None else float(v)


def ordered(items: Iterable[str], canonical: Sequence[str]) -> list[str]:
    """Canonical names first, in canonical order, then the others sorted."""
    items = set(items)
    return [c for c in canonical if c in items] + sorted(items - set(canonical))


def label(method: str) -> str:
    """Display label of a method ("Meta-RL", ...; unknown methods keep their name)."""
    return LABELS.get(method, method)


def load_selection(run_dir: str | Path, run_info: Mapping[str, Any]) -> dict[str, Any] | None:
    """The selection a compare run chose its rules by (``<run>/select/selection.json``, else run.json's ``selection``).

    Returns:
        ``{"path", "chosen", "scores", "grid", "tasks", "seeds", "budget", "trained_seed"}``, or
        None when the run has no selection (or its file is gone or unreadable).
    """
    candidates = [Path(run_dir) / "select" / "selection.json"]
    if run_info.get("selection"):
        candidates.append(Path(str(run_info["selection"])))
    for path in candidates:
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(data, dict) and isinstance(data.get("chosen"), dict):
            rel = path.relative_to(run_dir) if path.is_relative_to(run_dir) else path
            return {"path": str(rel), **{k: data.get(k) for k in ("chosen", "scores", "grid", "tasks", "seeds",
                                                                   "budget")},
                    "trained_seed": run_info.get("selection_trained_seed")}
    return None
