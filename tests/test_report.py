"""Tests of adaptdrive.report on synthetic run directories."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adaptdrive.errors import UserError
from adaptdrive.report import (
    adaptation_curves,
    area_under_curve,
    build_report,
    few_shot,
    json_safe,
    load_rows,
    mean_ci,
    summarize,
    t_critical,
)

RATES = {"meta": 1 / 800, "pre": 1 / 4000, "rand": 1 / 20000}  # 1 / env steps to learn
START = {"meta": 0.3, "pre": 0.2, "rand": 0.0}


def episode(method: str, group: str, task: str, seed: int, end: int, length: int, reward: float,
            success: bool, sps: int = 20) -> dict[str, Any]:
    return {"kind": "episode", "phase": "adapt", "method": method, "seed": seed, "task": task, "group": group,
            "env_steps": end, "updates": end // sps, "updates_at_start": (end - length) // sps, "reward": reward,
            "success": success, "collision": not success, "off_road": False, "route_completion": 0.5 + 0.5 * success,
            "length": length, "mean_speed_kmh": 20.0}


def synth_rows(methods=("meta", "pre", "rand"), groups=("unseen", "seen"), seeds=(0, 1, 2), tasks=3,
               steps=10_000, length=200) -> list[dict[str, Any]]:
    """Skill rises like 1 - exp(-rate * steps); Pre-RL loses 40% of its head start on unseen tasks."""
    rng = np.random.default_rng(0)
    rows = []
    for method in methods:
        for group in groups:
            for seed in seeds:
                for t in range(tasks):
                    start = START[method] * (0.6 if (method == "pre" and group == "unseen") else 1.0)
                    for end in range(length, steps + 1, length):
                        skill = start + (1 - start) * (1 - math.exp(-RATES[method] * end))
                        reward = 100 * skill + rng.normal(0, 3)
                        rows.append(episode(method, group, f"{group}-{t}", seed, end, length, reward,
                                            bool(rng.random() < skill)))
    for it in range(5):
        rows.append({"kind": "iteration", "phase": "meta-train", "seed": 0, "iteration": it,
                     "env_steps": 1000 * (it + 1), "wall_s": 2.0 * (it + 1), "meta/pre_adapt_return": it,
                     "meta/post_adapt_return": it + 1})
        rows.append({"kind": "iteration", "phase": "pretrain", "seed": 0, "iteration": it,
                     "env_steps": 1000 * (it + 1), "wall_s": 1.0 * (it + 1), "train/return": it * 2})
    rows.append({"kind": "eval", "whatever": 1})
    return rows


def write_run(path: Path, rows: list[dict[str, Any]], run_info: dict[str, Any] | None = None,
              tail: str = "") -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)
    if run_info is not None:
        (path / "run.json").write_text(json.dumps(run_info))
    return path


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    run = write_run(tmp_path_factory.mktemp("run") / "full", synth_rows(seeds=(0, 1), tasks=2),
                    {"command": "adaptdrive all --seeds 3", "date": "2024-01-01T00:00:00Z",
                     "machine": {"cpu_count": 2}, "adapt_steps": 10_000, "steps_per_update": 20,
                     "compute": {"meta-train": {"wall_s": 7200.0, "env_steps": 1_000_000}}})
    return run, build_report(run)


def test_report_files(full_run: tuple[Path, Path]) -> None:
    run, report = full_run
    out = run / "report"
    assert report == out / "report.md"
    for name in ("fig1_reward.png", "fig1_success.png", "fig2_seen_unseen.png", "fewshot.png", "training.png",
                 "results.json", "report.md"):
        assert (out / name).stat().st_size > 0, name
    text = report.read_text()
    assert "adaptdrive all --seeds 3" in text and "2024-01-01" in text
    assert "Claim 1 (Meta-RL adapts faster on unseen tasks) **shown**" in text and "](fig1_reward.png)" in text
    assert "HOLDS" not in text
    assert "Meta-RL" in text and "Pre-RL" in text and "Rand-RL" in text
    assert "Success AUC" in text and "## Test-time updates" in text and "Steps/s" in text
    res = json.loads((out / "results.json").read_text())  # strict JSON: no NaN
    assert res["claims"]["claim1"]["holds"] is True and res["claims"]["claim1"]["verdict"] == "shown"
    assert res["claims"]["claim1"]["reward"]["vs"]["pre"]["n"] == 4
    assert set(res["claims"]["claim1"]["success"]["vs"]) == {"pre", "rand"}
    assert res["claims"]["claim2"]["holds"] in (True, False)  # decided on an interval over 2 seeds
    assert res["claims"]["claim2"]["reward"]["difference"]["n"] == 2
    assert res["compute"]["meta-train"]["env_steps"] == 1_000_000
    assert res["compute"]["meta-train"]["steps_per_s"] == pytest.approx(1_000_000 / 7200)
    assert res["compute"]["pretrain"]["env_steps"] == 5000  # derived from iteration rows
    assert res["adaptation"]["meta"]["unseen"]["per_seed"]["0"]["n_pairs"] == 2
    assert 0.0 <= res["adaptation"]["meta"]["unseen"]["pooled"]["success_auc"]["mean"] <= 1.0
    assert res["updates"] == {}  # no adapt-stream rows in this synthetic run


def test_auc_ordering() -> None:
    rows = synth_rows(groups=("unseen",), seeds=(0, 1))
    auc = {m: area_under_curve(rows, m, "unseen") for m in ("meta", "pre", "rand")}
    assert auc["meta"]["mean"] > auc["pre"]["mean"] > auc["rand"]["mean"]
    assert auc["meta"]["n"] == 6 and len(auc["meta"]["per_pair"]) == 6
    assert auc["meta"]["lo"] > auc["pre"]["hi"]


def test_auc_and_ci_hand_checked() -> None:
    # Pair A: episodes end at 100 (r=1) and 200 (r=3); grid 100 over (0, 200] -> values 1, 3 -> AUC 2.
    # Pair B: one episode ending at 200 (r=5): backfilled -> 5, 5 -> AUC 5.
    rows = [episode("meta", "unseen", "a", 0, 100, 100, 1.0, False),
            episode("meta", "unseen", "a", 0, 200, 100, 3.0, True),
            episode("meta", "unseen", "b", 0, 200, 200, 5.0, True)]
    auc = area_under_curve(rows, "meta", "unseen", max_steps=200, grid_step=100)
    assert sorted(p["auc"] for p in auc["per_pair"]) == [2.0, 5.0]
    assert auc["mean"] == pytest.approx(3.5)
    half = 12.706 * np.std([2.0, 5.0], ddof=1) / math.sqrt(2)  # t(0.975, df=1) = 12.706
    assert auc["lo"] == pytest.approx(3.5 - half) and auc["hi"] == pytest.approx(3.5 + half)
    curves = adaptation_curves(rows, grid_step=100, max_steps=200)[("meta", "unseen")]
    np.testing.assert_allclose(curves["pairs"][("a", 0)], [1, 1, 3])
    np.testing.assert_allclose(curves["mean"], [3, 3, 4])
    # A single pair has no band.
    one = area_under_curve(rows[:2], "meta", "unseen", max_steps=200, grid_step=100)
    assert one["mean"] == 2.0 and math.isnan(one["lo"]) and math.isnan(one["hi"])


def test_t_table_and_mean_ci() -> None:
    assert t_critical(1) == 12.706 and t_critical(30) == 2.042 and t_critical(10**9) == pytest.approx(1.96, abs=1e-3)
    assert 2.000 < t_critical(50) < 2.021
    ci = mean_ci([1.0, 2.0, 3.0, None, float("nan")])
    assert ci["n"] == 3 and ci["mean"] == 2.0 and ci["hi"] - 2.0 == pytest.approx(4.303 / math.sqrt(3))


def test_curve_bins_and_forward_fill() -> None:
    # Two episodes in one bin are averaged; a gap is forward-filled; a stopped pair goes NaN.
    rows = [episode("rand", "seen", "x", 1, 30, 30, 2.0, False),
            episode("rand", "seen", "x", 1, 50, 20, 4.0, False),
            episode("rand", "seen", "x", 1, 150, 100, 10.0, True)]
    c = adaptation_curves(rows, grid_step=50, max_steps=400)[("rand", "seen")]
    # grid 0 50 100 150 200 250 300 350 400; horizon = 150 + 100
    np.testing.assert_allclose(c["pairs"][("x", 1)][:6], [3, 3, 3, 10, 10, 10])
    assert np.isnan(c["pairs"][("x", 1)][6:]).all()
    s = adaptation_curves(rows, metric="success", grid_step=50, max_steps=400)[("rand", "seen")]
    np.testing.assert_allclose(s["mean"][:4], [0, 0, 0, 1])


def test_few_shot_picks_first_episode_at_or_after_k() -> None:
    rows = [episode("pre", "unseen", "t", 0, 40, 40, 1.0, False),    # starts at 0 updates
            episode("pre", "unseen", "t", 0, 100, 60, 2.0, False),   # starts at 2
            episode("pre", "unseen", "t", 0, 200, 100, 3.0, True)]   # starts at 5
    table = few_shot(rows, updates=[0, 1, 2, 3, 5, 6])["pre"]["unseen"]
    assert [table[k]["reward"] for k in (0, 1, 2, 3, 5)] == [1.0, 2.0, 2.0, 3.0, 3.0]
    assert table[5]["success"] == 1.0 and table[0]["n"] == 1
    assert table[6] is None


def test_truncated_last_line(tmp_path: Path) -> None:
    rows = synth_rows(methods=("meta",), groups=("unseen",), seeds=(0,), tasks=2, steps=2000)
    run = write_run(tmp_path / "killed", rows, tail='{"kind": "episode", "phase": "ad')
    with pytest.warns(UserWarning, match="truncated"):
        loaded = load_rows(run)
    assert len(loaded) == len(rows)
    assert build_report(run).exists()


def test_missing_methods_and_groups(tmp_path: Path) -> None:
    rows = synth_rows(methods=("meta",), groups=("unseen",), seeds=(0,), tasks=2, steps=3000)
    run = write_run(tmp_path / "meta-only", [r for r in rows if r["kind"] == "episode"])
    report = build_report(run, tmp_path / "out")
    out = tmp_path / "out"
    assert (out / "fig1_reward.png").exists() and (out / "fewshot.png").exists()
    assert not (out / "fig2_seen_unseen.png").exists() and not (out / "training.png").exists()
    text = report.read_text()
    assert "not checkable" in text
    res = json.loads((out / "results.json").read_text())
    assert res["claims"] == {} and res["settings"]["auc_steps"] == 3000
    assert res["few_shot"]["meta"]["unseen"]["500"] is None  # the run stopped at 150 updates


def test_only_seen_group_and_bad_run_json(tmp_path: Path) -> None:
    rows = synth_rows(methods=("pre", "rand"), groups=("seen",), seeds=(0, 1), tasks=1, steps=2000)
    run = write_run(tmp_path / "seen-only", rows)
    (run / "run.json").write_text("{not json")
    text = build_report(run).read_text()
    assert "one panel per group: seen (" in text and "run.json unreadable" in text
    assert (run / "report" / "fig1_reward.png").exists() and not (run / "report" / "fig2_seen_unseen.png").exists()


def test_run_info_config_fallback_and_short_window() -> None:
    rows = synth_rows(methods=("meta", "pre"), groups=("unseen",), seeds=(0,), tasks=2, steps=4000)
    res = summarize(rows, {"config": {"adapt": {"steps": 4000, "steps_per_update": 40, "few_shot_updates": [0, 3]}}})
    assert res["settings"]["auc_steps"] == 4000 and "shorter than 10,000" in res["settings"]["auc_window"]
    assert res["settings"]["steps_per_update"] == 40
    assert set(res["few_shot"]["meta"]["unseen"]) == {0, 3}
    assert res["claims"]["claim1"]["missing"] == ["rand"] and "claim2" not in res["claims"]


def test_single_pair_claim_is_undecided() -> None:
    rows = synth_rows(groups=("unseen",), seeds=(0,), tasks=1, steps=1000)
    c1 = summarize(rows, {})["claims"]["claim1"]
    assert c1["holds"] is None and "fewer than 2" in c1["reason"] and c1["verdict"] == "not shown"


def test_rates_clipped_and_duplicates_dropped(tmp_path: Path) -> None:
    rows = [episode("meta", "unseen", t, 0, 100, 100, 1.0, s) for t, s in (("a", True), ("b", True), ("c", False))]
    ci = few_shot(rows, updates=[0])["meta"]["unseen"][0]
    assert ci["success"] == pytest.approx(2 / 3) and ci["success_lo"] >= 0.0 and ci["success_hi"] == 1.0
    run = write_run(tmp_path / "resumed", rows + rows[:1])  # an episode logged again after a resume
    assert len(load_rows(run)) == 3


def test_stopped_pair_leaves_the_mean() -> None:
    # Pair "a" ran 1000 steps, pair "b" was killed after 300: past its horizon only "a" counts.
    rows = [episode("rand", "unseen", "a", 0, e, 100, 1.0, False) for e in range(100, 1001, 100)]
    rows += [episode("rand", "unseen", "b", 0, e, 100, 3.0, False) for e in (100, 200, 300)]
    c = adaptation_curves(rows, grid_step=100, max_steps=1000)[("rand", "unseen")]
    np.testing.assert_allclose(c["mean"][:5], 2.0)
    np.testing.assert_allclose(c["mean"][5:], 1.0)
    assert list(c["n"]) == [2] * 5 + [1] * 6
    auc = area_under_curve(rows, "rand", "unseen", max_steps=1000, grid_step=100)
    assert auc["partial_pairs"] == 1 and sorted(p["auc"] for p in auc["per_pair"]) == [1.0, 3.0]


def test_no_adaptation_rows_raises(tmp_path: Path) -> None:
    run = write_run(tmp_path / "train-only", [r for r in synth_rows(tasks=1, steps=400) if r["kind"] != "episode"])
    with pytest.raises(UserError, match="train-only"):
        build_report(run)
    with pytest.raises(UserError, match="no metrics.jsonl"):
        build_report(tmp_path / "nothing-here" if (tmp_path / "nothing-here").mkdir() is None else tmp_path)
    with pytest.raises(UserError):
        summarize([], {})


def test_json_safe() -> None:
    out = json_safe({("a", 1): [np.float64("nan"), np.int64(3), np.array([1.0, np.inf])], 5: np.bool_(True)})
    assert out == {"a|1": [None, 3, [1.0, None]], "5": True}
    json.dumps(out, allow_nan=False)


def test_rolling_curve_hand_checked() -> None:
    from adaptdrive.report.stats import make_grid, rolling_pair_curve

    # Episodes end at 100, 200, 300, 400 with success 0, 1, 1, 0; window 2 -> rates 0, .5, 1, .5.
    eps = [episode("pre", "unseen", "a", 0, 100 * (i + 1), 100, 0.0, s) for i, s in enumerate((0, 1, 1, 0))]
    grid = make_grid(50, 500)
    curve = rolling_pair_curve(eps, "success", grid, window=2)
    assert np.isnan(curve[:2]).all()  # nothing ended before 100
    np.testing.assert_allclose(curve[2:10], [0, 0, 0.5, 0.5, 1, 1, 0.5, 0.5])
    assert curve[10] == 0.5  # 500 <= horizon 400 + 100
    assert np.isnan(rolling_pair_curve(eps, "success", make_grid(50, 600), window=2)[-1])  # beyond it


def test_rolling_curves_band_over_pairs_and_window() -> None:
    from adaptdrive.report.stats import rolling_curves

    rows = synth_rows(methods=("meta",), groups=("unseen",), seeds=(0, 1), tasks=2, steps=4000, length=100)
    c = rolling_curves(rows, metric="success", grid_step=100, max_steps=4000)[("meta", "unseen")]
    assert c["window"] == 8 and c["n_pairs"] == 4  # 40 episodes per pair -> 40 // 5
    assert (c["lo"][np.isfinite(c["lo"])] >= 0).all() and (c["hi"][np.isfinite(c["hi"])] <= 1).all()
    assert c["mean"][-1] > c["mean"][1]  # skill rises


def test_wilson_interval() -> None:
    from adaptdrive.report.stats import wilson_interval

    lo, hi = wilson_interval(0, 8)
    assert lo == 0.0 and 0.30 < hi < 0.33  # never [0, 0] at 0 / n
    lo, hi = wilson_interval(7, 8)
    assert 0.52 < lo < 0.53 and 0.97 < hi < 0.98
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def test_report_from_results_json_alone(full_run: tuple[Path, Path], tmp_path: Path) -> None:
    run, _ = full_run
    published = tmp_path / "published"
    published.mkdir()
    (published / "results.json").write_text((run / "report" / "results.json").read_text())
    path = build_report(published, tmp_path / "figs")
    assert path.name == "figures.md"
    for name in ("fig1_success.png", "fig1_reward.png", "fig2_seen_unseen.png", "fewshot.png"):
        assert (tmp_path / "figs" / name).stat().st_size > 0 and f"]({name})" in path.read_text()
