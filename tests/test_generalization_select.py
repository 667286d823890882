"""The generalization benchmark's point chosen on validation (benchmarks/generalization.py: selected_point).

The held-out groups are read at the point the validation family chose, never used to choose it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
try:
    import generalization as gen
finally:
    sys.path.remove(str(ROOT / "benchmarks"))


def _curve(steps: list[int], success: list[float]) -> dict[str, Any]:
    return {"env_steps": steps, "success_rate": success, "success_interval": [[s - 0.1, s + 0.1] for s in success],
            "clean_success_rate": [s - 0.05 for s in success]}


def test_the_best_validation_point_is_chosen_and_the_held_out_read_there() -> None:
    steps = [100, 200, 300]
    curves = {"validation": _curve(steps, [0.5, 0.8, 0.6]), "heldout": _curve(steps, [0.9, 0.4, 0.95]),
              "unseen": _curve(steps, [0.1, 0.2, 0.3])}
    sel = gen.selected_point(curves)
    assert sel is not None
    assert (sel["on"], sel["env_steps"], sel["points"]) == ("validation", 200, 3)
    # held-out's own best (0.95 at 300) plays no part: the choice is validation's
    assert sel["heldout"]["success_rate"] == 0.4
    assert sel["unseen"]["success_rate"] == 0.2
    assert sel["heldout"]["success_interval"] == pytest.approx([0.3, 0.5])


def test_a_tie_takes_the_earliest_point() -> None:
    steps = [100, 200, 300]
    sel = gen.selected_point({"validation": _curve(steps, [0.7, 0.7, 0.6]), "heldout": _curve(steps, [0.1, 0.9, 0.5])})
    assert sel is not None and sel["env_steps"] == 100 and sel["heldout"]["success_rate"] == 0.1


def test_no_validation_curve_chooses_nothing() -> None:
    assert gen.selected_point({"heldout": _curve([100], [0.9])}) is None
    assert gen.selected_point({}) is None


def test_a_group_without_the_chosen_point_is_left_out() -> None:
    sel = gen.selected_point({"validation": _curve([100, 200], [0.2, 0.9]), "heldout": _curve([100], [0.5])})
    assert sel is not None and sel["env_steps"] == 200 and "heldout" not in sel


def test_the_selected_table_lists_each_chosen_run() -> None:
    steps = [100, 200]
    c = {"curves": {"validation": _curve(steps, [0.3, 0.6]), "heldout": _curve(steps, [0.5, 0.7])},
         "final": {"heldout": {"success_rate": 0.7}}}
    c["selected"] = gen.selected_point(c["curves"])
    text = gen.selected_table({"methods": {"run-a": c, "run-b": {"curves": {}}}})
    lines = text.splitlines()
    assert len(lines) == 3 and lines[2].startswith("| run-a | 200 | 2 | 0.70 [0.60, 0.80] |")


def test_the_pool_sweep_takes_its_whole_pool_point_from_the_regime_screen() -> None:
    final = {"heldout": {"env_steps": 500, "success_rate": 0.5, "success_interval": [0.4, 0.6], "route": 0.9}}
    data = {"methods": {"pre-pool8": {"final": final}, gen.SWEEP_FULL[0]: {"final": final},
                        "pre-pool100": {"final": None}, "pre-hist4-500k": {"final": final},
                        "pre-pool8-s1": {"final": final}}}
    out = gen.sweep(data)
    # an unfinished size and a run outside the sweep are left out; another seed of a size keeps its own entry
    assert set(out) == {"8", "8-s1", str(gen.SWEEP_FULL[1])}
    assert out["8"] == {"method": "pre-pool8", "heldout": {"env_steps": 500, "success_rate": 0.5,
                                                            "success_interval": [0.4, 0.6]}}
    assert out["1000"]["method"] == gen.SWEEP_FULL[0]
    assert gen.METHODS["pre-pool8"]["overrides"] == gen.METHODS[gen.SWEEP_FULL[0]]["overrides"]  # one regime
