"""The collapse check of training runs (adaptdrive/health.py): flagged per seed, logged, recorded, reported."""

from __future__ import annotations

import json

from test_cli import tiny
from test_report import synth_rows, write_run

from adaptdrive.cli import main
from adaptdrive.health import CollapseRule, collapse_check
from adaptdrive.report import build_report
from adaptdrive.rundir import RunDir


def history(episodes: list[int], rewards: list[float]) -> list[dict]:
    return [{"kind": "iteration", "iteration": i, "rollout/episodes": float(e), "rollout/reward_per_step": r}
            for i, (e, r) in enumerate(zip(episodes, rewards, strict=True))]


def test_a_collapsed_history_is_flagged_and_a_healthy_one_is_not() -> None:
    # the benchmark's collapsed seed: ~2 episodes per 4,096-step iteration, reward flat
    collapsed = history([9, 6, 2, 1, 2, 0, 2], [0.30, 0.10, -0.070, -0.071, -0.069, -0.070, -0.072])
    check = collapse_check(collapsed)
    assert check["collapsed"] and check["episodes"] == [2, 1, 2, 0, 2]
    assert check["reward_range"] < 0.01 and "at most 2 episodes" in check["reason"]
    # earlier in the same run (iterations 0-4) it was not yet collapsed: 9 and 6 episodes ended
    assert not collapse_check(collapsed[:5])["collapsed"]
    healthy = history([14, 12, 15, 13, 16], [0.41, 0.43, 0.45, 0.44, 0.47])
    assert not collapse_check(healthy)["collapsed"]
    assert "episodes end" in collapse_check(healthy)["reason"]


def test_each_condition_alone_is_not_a_collapse() -> None:
    few_but_learning = history([1, 0, 2, 1, 0], [0.10, 0.15, 0.22, 0.30, 0.35])  # long episodes, reward rising
    flat_but_ending = history([20, 21, 19, 20, 22], [0.5, 0.5, 0.5, 0.5, 0.5])  # converged, still driving
    assert not collapse_check(few_but_learning)["collapsed"]
    assert not collapse_check(flat_but_ending)["collapsed"]


def test_short_histories_rows_without_the_signals_and_window_zero_are_undecided() -> None:
    flat = history([0] * 5, [0.0] * 5)
    assert collapse_check(flat)["collapsed"]
    assert not collapse_check(flat[:4])["collapsed"] and "4 of 5" in collapse_check(flat[:4])["reason"]
    assert not collapse_check(flat, CollapseRule(window=0))["collapsed"]
    old = [{k: v for k, v in r.items() if k != "rollout/reward_per_step"} for r in flat]
    assert not collapse_check(old)["collapsed"]
    nan = history([0] * 5, [0.0, 0.0, float("nan"), 0.0, 0.0])
    assert not collapse_check(nan)["collapsed"]
    assert collapse_check(history([3] * 5, [0.0] * 5), CollapseRule(max_episodes=3))["collapsed"]


def test_training_flags_a_collapsed_seed_in_metrics_run_json_and_a_warning(tmp_path, capsys) -> None:
    root = tmp_path / "runs"
    # thresholds that call any run collapsed: the plumbing, not the definition, is under test here
    flag = ["run.collapse_window=2", "run.collapse_episodes=100000", "run.collapse_reward_range=1000000.0"]
    assert main(["pretrain", *tiny(root, "run.name=bad", "pretrain.env_step_budget=240", *flag)]) == 0
    err = capsys.readouterr().err
    assert "WARNING: pretrain seed 0 collapsed at iteration 1" in err and "ended collapsed" in err
    rows = RunDir(root / "bad").rows()
    its = [r for r in rows if r["kind"] == "iteration"]
    assert [r["health/collapsed"] for r in its][:2] == [0.0, 1.0]
    assert all("rollout/reward_per_step" in r for r in its)
    assert [r["iteration"] for r in rows if r["kind"] == "collapse"] == [1]
    info = json.loads((root / "bad" / "run.json").read_text())
    assert info["collapsed"]["pretrain/seed0"]["collapsed"] is True
    # a flat reward needs equal rewards with range 0: these runs' rewards move, so the seed is healthy
    ok = ["run.collapse_window=2", "run.collapse_episodes=100000", "run.collapse_reward_range=0"]
    assert main(["pretrain", *tiny(root, "run.name=good", "pretrain.env_step_budget=240", *ok)]) == 0
    assert "WARNING" not in capsys.readouterr().err
    info = json.loads((root / "good" / "run.json").read_text())
    assert info["collapsed"]["pretrain/seed0"]["collapsed"] is False
    assert not [r for r in RunDir(root / "good").rows() if r["kind"] == "collapse"]


def test_report_lists_a_collapsed_seed_per_seed_with_a_warning(tmp_path) -> None:
    rows = [r for r in synth_rows(seeds=(0, 1), tasks=2) if r["kind"] != "iteration"]
    for seed, (eps, rew) in {0: ([12, 14, 13, 15, 16], [0.2, 0.25, 0.3, 0.32, 0.35]),
                             1: ([2, 1, 0, 2, 1], [-0.07] * 5)}.items():
        for i, r in enumerate(history(eps, rew)):
            rows.append({**r, "phase": "meta-train", "seed": seed, "env_steps": 4096 * (i + 1), "wall_s": i + 1.0,
                         "critic/loss": 400.0 + i})
    run = write_run(tmp_path / "r", rows, {"command": "adaptdrive compare", "adapt_steps": 10_000,
                                           "steps_per_update": 20})
    text = build_report(run).read_text()
    assert "**Warning: collapsed training seed(s): meta-train seed 1**" in text
    assert "## Training per seed" in text
    table = text.split("## Training per seed")[1].split("##")[0]
    lines = [ln for ln in table.splitlines() if ln.startswith("| meta-train")]
    assert len(lines) == 2 and lines[0].endswith("| no |") and "**collapsed**" in lines[1]
    assert "402.000" in lines[0]  # critic/loss over the window, beside Pre-RL's when it trained
    results = json.loads((run / "report" / "results.json").read_text())
    assert results["training"]["meta-train"]["1"]["health"]["collapsed"] is True
    assert results["training"]["meta-train"]["0"]["health"]["collapsed"] is False


def test_training_figure_draws_critic_loss_per_seed_and_marks_a_collapsed_one() -> None:
    from adaptdrive.report.figures import _critic_panel, new_figure

    seeds = {s: [{"env_steps": 4096 * (i + 1), "critic/loss": 20.0 + 400 * s, "health/collapsed": float(s and i == 4)}
                 for i in range(5)] for s in (0, 1)}
    _, axes = new_figure(1)
    _critic_panel(axes[0, 0], "meta-train", seeds)
    labels = [ln.get_label() for ln in axes[0, 0].get_lines()]
    assert labels == ["seed 0", "seed 1 (collapsed)"] and axes[0, 0].get_yscale() == "log"
