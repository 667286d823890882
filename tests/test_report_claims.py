"""The report's one rule for both claims, success AUC, test-time update counts and compute per phase.

Runs are synthetic: every (task, seed) pair's episodes have one constant reward, so its AUC is
that reward exactly and the paired differences are known in advance.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Mapping

import pytest
from test_report import episode, write_run

from adaptdrive.experiment import _stream_summary
from adaptdrive.report import (
    area_under_curve,
    build_report,
    decide,
    paired_difference,
    render_markdown,
    summarize,
    t_critical,
    update_counts,
)
from adaptdrive.report.summary import stream_counts

STEPS = 1000


def flat(method: str, group: str, task: str, seed: int, reward: float, success: bool = False,
         steps: int = STEPS, length: int = 100) -> list[dict[str, Any]]:
    """Episodes of one pair with a constant reward (the pair's AUC is ``reward``)."""
    return [episode(method, group, task, seed, end, length, reward, success) for end in range(length, steps + 1, length)]


def unseen_rows(values: Mapping[str, list[float]], success: Mapping[str, bool] | None = None
                ) -> list[dict[str, Any]]:
    """One unseen pair per list entry (task u<i>, seed 0) for each method."""
    success = success or {}
    return [ep for m, vals in values.items() for i, v in enumerate(vals)
            for ep in flat(m, "unseen", f"u{i}", 0, v, success.get(m, False))]


def gap_rows(gaps: Mapping[str, list[float]], base: float = 20.0) -> list[dict[str, Any]]:
    """Per method and seed one seen and one unseen pair whose AUCs differ by that seed's gap."""
    rows = []
    for m, per_seed in gaps.items():
        for seed, gap in enumerate(per_seed):
            rows += flat(m, "unseen", "u", seed, base + seed)
            rows += flat(m, "seen", "s", seed, base + seed + gap)
    return rows


# ------------------------------------------------------------------------------------ the rule
def test_paired_difference_and_decide() -> None:
    d = paired_difference({"a": 3.0, "b": 5.0, "c": math.nan, "x": 1.0}, {"a": 1.0, "b": 2.0, "c": 0.0})
    assert d["keys"] == ["a", "b"] and d["n"] == 2 and d["mean"] == pytest.approx(2.5)
    half = t_critical(1) * math.sqrt(0.5) / math.sqrt(2)  # differences 2 and 3: sd sqrt(0.5)
    assert d["lo"] == pytest.approx(2.5 - half) and d["hi"] == pytest.approx(2.5 + half)
    assert decide(d) is False  # 2.5 - 6.35 < 0
    assert decide({"lo": 0.1}) is True and decide({"lo": math.nan}) is None and decide({"lo": 0.0}) is False
    assert paired_difference({}, {})["n"] == 0


def test_claim1_shown_when_the_paired_interval_excludes_0_though_the_bands_overlap() -> None:
    # Tasks differ a lot in difficulty (10 .. 70); Meta-RL is about 2 above Pre-RL on every pair.
    base = [10.0, 30.0, 50.0, 70.0]
    rows = unseen_rows({"meta": [b + d for b, d in zip(base, (2.0, 2.2, 1.8, 2.0), strict=True)], "pre": base})
    res = summarize(rows, {})
    c1 = res["claims"]["claim1"]
    assert c1["meta_auc_unseen"][0] < c1["pre"][2]  # the old rule (separated intervals) would not decide it
    diff = c1["reward"]["vs"]["pre"]
    assert diff["n"] == 4 and diff["mean"] == pytest.approx(2.0) and diff["lo"] > 0
    assert c1["holds"] is True and c1["verdict"] == "shown" and c1["missing"] == ["rand"]
    text = render_markdown(res, {}, Path("run"))
    assert "Claim 1 (Meta-RL adapts faster on unseen tasks) **shown**" in text
    assert "Meta-RL − Pre-RL +2.00 [" in text and "n = 4 task-seed pairs (shown)" in text


def test_claim1_point_estimate_for_meta_but_interval_includes_0_is_not_shown() -> None:
    base = [10.0, 30.0, 50.0, 70.0]
    rows = unseen_rows({"meta": [b + d for b, d in zip(base, (6.0, -4.0, 5.0, -3.0), strict=True)], "pre": base})
    res = summarize(rows, {})
    c1 = res["claims"]["claim1"]
    diff = c1["reward"]["vs"]["pre"]
    assert diff["mean"] == pytest.approx(1.0) and diff["lo"] < 0 < diff["hi"]
    assert c1["holds"] is False and c1["verdict"] == "not shown"
    text = render_markdown(res, {}, Path("run"))
    assert "**not shown**" in text and "+1.00 [" in text and "not shown; the interval includes 0" in text
    assert "HOLDS" not in text


def test_claim1_needs_every_baseline() -> None:
    base = [10.0, 30.0, 50.0, 70.0]
    rows = unseen_rows({"meta": [b + 2 for b in base], "pre": base, "rand": [b + 5 + 0.1 * i for i, b in enumerate(base)]})
    c1 = summarize(rows, {})["claims"]["claim1"]
    assert c1["reward"]["vs"]["pre"]["holds"] is True
    rand = c1["reward"]["vs"]["rand"]
    assert rand["holds"] is False and rand["hi"] < 0
    assert c1["holds"] is False and c1["compared_with"] == ["pre", "rand"]
    text = render_markdown(summarize(rows, {}), {}, Path("run"))
    assert "not shown; the interval lies below 0" in text


def test_claim1_single_shared_pair_has_no_interval() -> None:
    rows = unseen_rows({"meta": [5.0], "pre": [1.0]})
    c1 = summarize(rows, {})["claims"]["claim1"]
    assert c1["holds"] is None and c1["verdict"] == "not shown" and "fewer than 2" in c1["reason"]
    assert "not shown: no interval" in render_markdown(summarize(rows, {}), {}, Path("run"))


def test_claim2_shown_on_the_per_seed_difference_of_gaps() -> None:
    res = summarize(gap_rows({"meta": [1.0, 1.2, 0.9], "pre": [5.0, 5.5, 4.8]}), {})
    c2 = res["claims"]["claim2"]
    diff = c2["reward"]["difference"]
    assert diff["n"] == 3 and diff["keys"] == [0, 1, 2] and diff["mean"] == pytest.approx(4.0667, abs=1e-3)
    assert diff["lo"] > 0 and c2["holds"] is True and c2["verdict"] == "shown"
    assert c2["meta_gap"] == pytest.approx(31 / 30) and c2["pre_gap"] == pytest.approx(15.3 / 3)
    assert "Claim 2 (Meta-RL generalises better than Pre-RL) **shown**" in render_markdown(res, {}, Path("run"))


def test_claim2_point_estimate_for_meta_but_interval_includes_0_is_not_shown() -> None:
    # Meta-RL's mean gap (3.57) is below Pre-RL's (5.57), as in the v2 paper run, but per seed it is noise.
    res = summarize(gap_rows({"meta": [8.0, -3.0, 5.71], "pre": [15.0, -4.0, 5.71]}), {})
    c2 = res["claims"]["claim2"]
    assert c2["meta_gap"] < c2["pre_gap"]  # the old rule said HOLDS here
    diff = c2["reward"]["difference"]
    assert diff["mean"] == pytest.approx(2.0) and diff["lo"] < 0 < diff["hi"]
    assert c2["holds"] is False and c2["verdict"] == "not shown"
    text = render_markdown(res, {}, Path("run"))
    assert "Claim 2 (Meta-RL generalises better than Pre-RL) **not shown**" in text
    assert "+2.00 [" in text and "n = 3 seeds (not shown; the interval includes 0)" in text


def test_claim2_needs_two_seeds() -> None:
    c2 = summarize(gap_rows({"meta": [1.0], "pre": [5.0]}), {})["claims"]["claim2"]
    assert c2["holds"] is None and c2["verdict"] == "not shown" and "fewer than 2 seeds" in c2["reason"]


# ------------------------------------------------------------------------------------ success AUC
def test_success_auc_hand_checked() -> None:
    # Episodes end at 100 (fail), 200 (success), 300 (success), 400 (fail): curve 0, 1, 1, 0 -> 0.5.
    rows = [episode("meta", "unseen", "a", 0, end, 100, 1.0, ok)
            for end, ok in ((100, False), (200, True), (300, True), (400, False))]
    auc = area_under_curve(rows, "meta", "unseen", max_steps=400, grid_step=100, metric="success")
    assert auc["mean"] == pytest.approx(0.5) and auc["metric"] == "success"
    fine = area_under_curve(rows, "meta", "unseen", max_steps=400, grid_step=20, metric="success")
    assert fine["mean"] == pytest.approx(0.5)  # the same on the update grid
    assert area_under_curve(rows, "meta", "unseen", max_steps=400, grid_step=100)["mean"] == 1.0  # reward


def test_success_auc_beside_reward_auc_and_claims_reported_on_it(tmp_path: Path) -> None:
    base = [10.0, 30.0, 50.0, 70.0]
    rows = unseen_rows({"meta": [b + 2 for b in base], "pre": base}, success={"meta": True, "pre": False})
    rows += [ep for i in range(4) for ep in flat("meta", "validation", f"v{i}", 0, 1.0)]  # a validation group
    run = write_run(tmp_path / "succ", rows)
    res = json.loads((build_report(run).parent / "results.json").read_text())
    pooled = res["adaptation"]["meta"]["unseen"]["pooled"]
    assert pooled["success_auc"]["mean"] == 1.0 and pooled["auc"]["mean"] == pytest.approx(42.0)
    assert res["adaptation"]["pre"]["unseen"]["pooled"]["success_auc"]["mean"] == 0.0
    assert res["adaptation"]["meta"]["unseen"]["per_seed"]["0"]["success_auc"]["mean"] == 1.0
    succ = res["claims"]["claim1"]["success"]["vs"]["pre"]
    assert succ["mean"] == 1.0 and succ["holds"] is True  # every pair: 1 - 0, no spread
    assert res["groups"] == ["unseen", "validation"] and res["claims"]["claim1"]["compared_with"] == ["pre"]
    text = (run / "report" / "report.md").read_text()
    assert "Reported on the success AUC" in text and "+100.00 pts" in text and "| Success AUC |" in text


# ------------------------------------------------------------------------------------ update counts
def stream_row(method: str, task: str, **fields: float) -> dict[str, Any]:
    return {"kind": "adapt-stream", "phase": "adapt", "method": method, "seed": 0, "group": "unseen",
            "task": task, "env_steps": 2000.0, **fields}


def test_stream_summary_fractions() -> None:
    res = SimpleNamespace(env_steps=2000, updates=90, rejected=10, no_step=4,
                          updates_log=[{"step_scale": 1.0, "kl": 0.01}, {"step_scale": 0.5, "kl": 0.01},
                                       {"step_scale": 0.0, "kl": 0.0}, {"rejected": 1.0}])
    out = _stream_summary(res)
    assert out["rejected_fraction"] == pytest.approx(0.1) and out["no_step_fraction"] == pytest.approx(0.04)
    assert out["shrunk_fraction"] == pytest.approx(2 / 3)
    assert stream_counts(out)["no_step_fraction"] == pytest.approx(0.04)
    ppo = _stream_summary(SimpleNamespace(env_steps=4000, updates=2, rejected=0, no_step=0, updates_log=[
        {"train/approx_kl": 0.01, "train/kl_stopped": 1.0}, {"train/approx_kl": 0.03, "train/kl_stopped": 0.0}]))
    assert ppo["mean_approx_kl"] == pytest.approx(0.02) and ppo["kl_stopped_fraction"] == pytest.approx(0.5)


def test_update_counts_per_method_and_group(tmp_path: Path) -> None:
    streams = [stream_row("meta", "a", updates=1.0, rejected=0.0),  # replaced below (a resumed stream)
               stream_row("meta", "a", updates=90.0, rejected=10.0, no_step=4.0, rejected_fraction=0.1,
                          no_step_fraction=0.04, shrunk_fraction=0.5),
               stream_row("meta", "b", updates=100.0, rejected=0.0, no_step=0.0, rejected_fraction=0.0,
                          shrunk_fraction=0.3),  # no no_step_fraction: derived
               stream_row("pre", "a", updates=50.0, rejected=50.0)]  # an older row: counts only, no trust region
    direct = update_counts(streams[1:])
    meta = direct["meta"]["unseen"]
    assert meta["streams"] == 2 and meta["updates"] == pytest.approx(95.0)
    assert meta["rejected_fraction"] == pytest.approx(0.05) and meta["no_step_fraction"] == pytest.approx(0.02)
    assert meta["shrunk_fraction"] == pytest.approx(0.4) and meta["trust_region_streams"] == 2
    pre = direct["pre"]["unseen"]
    assert pre["rejected_fraction"] == pytest.approx(0.5) and pre["no_step_fraction"] is None
    assert pre["shrunk_fraction"] is None and pre["trust_region_streams"] == 0

    rows = unseen_rows({"meta": [1.0, 2.0], "pre": [1.0, 2.0]}) + streams
    run = write_run(tmp_path / "streams", rows, {"rules": {"meta": {"rule": "none", "steps_per_update": 20}}})
    res = json.loads((build_report(run).parent / "results.json").read_text())
    assert res["updates"]["meta"]["unseen"] == pytest.approx(meta)  # the duplicate stream kept its last row
    text = (run / "report" / "report.md").read_text()
    assert "| Method | Group | Rule | Streams | Updates | Rejected | No step | Shrunk |" in text
    # the rule sits beside the counts (a `none` stream counts batches that moved nothing); – where not recorded
    assert "| Meta-RL | unseen | `none` | 2 | 95.0 | 5.0% | 2.0% | 40.0% |" in text
    assert "| Pre-RL | unseen | – | 1 | 50.0 | 50.0% | – | – |" in text


def test_no_stream_rows_says_so() -> None:
    res = summarize(unseen_rows({"meta": [1.0]}), {})
    assert res["updates"] == {}
    assert "No `adapt-stream` rows" in render_markdown(res, {}, Path("run"))


# ------------------------------------------------------------------------------------ compute
def test_compute_table_per_phase() -> None:
    info = {"compute": {"meta-train": {"wall_s": 100.0, "env_steps": 50_000},
                        "pretrain": {"wall_s": 7200.0, "env_steps": 3_600_000},
                        "adapt": {"wall_s": 0.0, "env_steps": 10}}}
    res = summarize(unseen_rows({"meta": [1.0, 2.0]}), info)
    comp = res["compute"]
    assert comp["meta-train"] == {"wall_s": 100.0, "env_steps": 50_000, "source": "run.json", "steps_per_s": 500.0}
    assert comp["pretrain"]["steps_per_s"] == 500.0 and comp["adapt"]["steps_per_s"] is None
    text = render_markdown(res, {}, Path("run"))
    assert "| Phase | Wall time | Env steps | Steps/s | Source |" in text
    assert "| meta-train | 100.0 s | 50,000 | 500.0 | run.json |" in text
    assert "| pretrain | 2.00 h | 3,600,000 | 500.0 | run.json |" in text
    assert "| adapt | 0.0 s | 10 | – | run.json |" in text
