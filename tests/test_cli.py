"""End-to-end smoke runs of every CLI command on the seconds-fast ``point`` backend, plus user errors,
resume after a real ``kill -9``, and checkpoint atomicity."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from adaptdrive.cli import main
from adaptdrive.rundir import RunDir, atomic_write_bytes, load_checkpoint_file


def tiny(root: Path, *extra: str) -> list[str]:
    sets = ["tasks=point", "env.backend=point", "sampler.kind=inline", "sampler.num_workers=2",
            "inner.segment_steps=30", "meta.meta_batch=2", "meta.iterations=2", "adapt.steps=120",
            "adapt.steps_per_update=20", "adapt.tasks_per_group=1", f"run.root={root}", "model.channels=[4,8]",
            "model.hidden=16", "pretrain.tasks_per_iteration=2", "run.tensorboard=false", *extra]
    out = ["--quiet"]
    for s in sets:
        out += ["--set", s]
    return out


def only_dir(root: Path) -> Path:
    dirs = [d for d in root.iterdir() if d.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


def test_tasks_commands(tmp_path, capsys):
    assert main(["tasks", "list"]) == 0
    out = capsys.readouterr().out
    assert "urban" in out and "carla-corl" in out
    assert main(["tasks", "show", "point"]) == 0
    assert "p-left-0" in capsys.readouterr().out
    spec = tmp_path / "spec.yaml"
    spec.write_text("name: gen\nseed: 1\nseen: {count: 5, ranges: {map.seed: [0, 99]}}\n"
                    "unseen: {count: 2, ranges: {map.seed: [100, 199]}}\n")
    out_file = tmp_path / "gen.yaml"
    assert main(["tasks", "sample", str(spec), "--seen", "100", "--unseen", "20", "-o", str(out_file)]) == 0
    assert main(["tasks", "validate", str(out_file)]) == 0
    assert "100 seen, 20 unseen" in capsys.readouterr().out


def test_config_errors_exit_2_without_traceback(tmp_path, capsys):
    assert main(["meta-train", *tiny(tmp_path, "meta.betta=1")]) == 2
    err = capsys.readouterr().err
    assert "meta.betta" in err and "allowed keys" in err and "Traceback" not in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("inner: {gamma: 3}\n")
    assert main(["compare", "--config", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err
    assert main(["adapt", *tiny(tmp_path), "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert main(["meta-train", "--resume", str(tmp_path)]) == 2
    assert "not an adaptdrive run directory" in capsys.readouterr().err


def test_help_lists_options_with_defaults(capsys):
    for cmd in ("meta-train", "pretrain", "adapt", "compare", "evaluate", "record", "demo"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        out = capsys.readouterr().out
        assert "--set" in out and "default" in out and "config keys" in out


def test_meta_train_adapt_evaluate_record_report(tmp_path, capsys):
    root = tmp_path / "runs"
    assert main(["meta-train", *tiny(root, "run.name=mt")]) == 0
    ckpt = root / "mt" / "checkpoints" / "meta-train-seed0.pt"
    assert ckpt.exists()
    rows = RunDir(root / "mt").rows()
    assert [r["iteration"] for r in rows if r["kind"] == "iteration"] == [0, 1]
    assert (root / "mt" / "config.yaml").exists()
    info = json.loads((root / "mt" / "run.json").read_text())
    assert info["versions"]["torch"] and info["machine"]["cpu_count"]

    assert main(["adapt", *tiny(root, "run.name=ad", "adapt.groups=[unseen]"), "--checkpoint", str(ckpt)]) == 0
    eps = [r for r in RunDir(root / "ad").rows() if r.get("phase") == "adapt"]
    assert eps and {r["method"] for r in eps} == {"meta"} and {r["group"] for r in eps} == {"unseen"}
    assert max(r["env_steps"] for r in eps) <= 120
    assert (root / "ad" / "report" / "report.md").exists()

    capsys.readouterr()
    assert main(["evaluate", *tiny(root, "run.name=ev"), "--checkpoint", str(ckpt), "--episodes", "1",
                 "--group", "unseen"]) == 0
    assert "p-left-u" in capsys.readouterr().out

    gif = tmp_path / "ep.gif"
    assert main(["record", *tiny(root, "run.name=rec"), "--checkpoint", str(ckpt), "--out", str(gif),
                 "--max-steps", "20"]) == 0
    assert gif.exists() and gif.stat().st_size > 1000

    assert main(["report", str(root / "ad"), "--out", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "report.md").exists()


def test_pretrain_needs_budget_and_runs(tmp_path, capsys):
    root = tmp_path / "runs"
    assert main(["pretrain", *tiny(root, "run.name=p0")]) == 2
    assert "env_step_budget" in capsys.readouterr().err
    assert main(["pretrain", *tiny(root, "run.name=p1", "pretrain.env_step_budget=120")]) == 0
    rows = [r for r in RunDir(root / "p1").rows() if r["kind"] == "iteration"]
    assert rows[-1]["env_steps"] >= 120


def test_compare_writes_both_figures(tmp_path, capsys):
    root = tmp_path / "runs"
    assert main(["compare", *tiny(root, "run.name=cmp", "adapt.eval_at=[0,2,100]")]) == 0
    out = capsys.readouterr().out
    rep = root / "cmp" / "report"
    for name in ("report.md", "fig1_reward.png", "fig1_success.png", "fig2_seen_unseen.png", "results.json"):
        assert (rep / name).exists(), name
    assert "report" in out and "wall time" in out
    eps = [r for r in RunDir(root / "cmp").rows() if r.get("phase") == "adapt"]
    assert {r["method"] for r in eps} == {"meta", "pre", "rand"}
    assert {r["group"] for r in eps} == {"seen", "unseen"}
    streams = [r for r in eps if r["kind"] == "adapt-stream"]  # one summary per (method, task) stream
    assert {r["method"] for r in streams} == {"meta", "pre", "rand"}
    assert all(r["updates"] + r["rejected"] >= 1 and r["env_steps"] > 0 for r in streams)
    # mean-action evaluations after 0 and 2 updates, and a final one (6 updates < 100), per stream
    evals = [r for r in eps if r["kind"] == "adapt-eval"]
    assert len(evals) == 3 * len(streams) and {r["updates"] for r in evals} >= {0, 2}
    assert "## Mean-action success after k updates" in (rep / "report.md").read_text()
    assert "k=final" in (rep / "report.md").read_text()
    # pretrain used the same env-step budget as meta-training
    info = json.loads((root / "cmp" / "run.json").read_text())
    assert info["compute"]["pretrain"]["env_steps"] >= info["compute"]["meta-train"]["env_steps"]
    assert main(["compare", "--resume", str(root / "cmp")]) == 2
    assert "already finished" in capsys.readouterr().err


def _state_vector(path: Path) -> torch.Tensor:
    state = load_checkpoint_file(path)["learner"]
    flat = []

    def walk(x):
        if isinstance(x, torch.Tensor):
            flat.append(x.detach().double().flatten())
        elif isinstance(x, dict):
            for k in sorted(x, key=str):
                walk(x[k])
        elif isinstance(x, (list, tuple)):
            for v in x:
                walk(v)

    walk(state)
    return torch.cat(flat)


def test_kill_9_then_resume_equals_uninterrupted(tmp_path):
    """A real SIGKILL mid-run, then --resume: same parameters as an uninterrupted run, no duplicated rows."""
    root = tmp_path / "runs"
    args = tiny(root, "meta.iterations=6", "inner.segment_steps=40")
    assert main(["meta-train", *args, "--set", "run.name=full"]) == 0
    cmd = [sys.executable, "-m", "adaptdrive.cli", "meta-train", *args, "--set", "run.name=killed"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = root / "killed" / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        if metrics.exists() and '"iteration": 2' in metrics.read_text():
            break
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    info = json.loads((root / "killed" / "run.json").read_text())
    assert not info["finished"], "the run finished before the kill; make it longer"
    assert main(["meta-train", "--quiet", "--resume", str(root / "killed")]) == 0
    a = _state_vector(root / "full" / "checkpoints" / "meta-train-seed0.pt")
    b = _state_vector(root / "killed" / "checkpoints" / "meta-train-seed0.pt")
    assert torch.equal(a, b)
    its = [r["iteration"] for r in RunDir(root / "killed").rows() if r["kind"] == "iteration"]
    assert its == list(range(6))


def test_atomic_checkpoint_survives_a_full_disk(tmp_path, monkeypatch):
    path = tmp_path / "ck.pt"
    atomic_write_bytes(path, b"old")

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError):
        atomic_write_bytes(path, b"new" * 1000)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]


def test_checkpoint_error_is_clear_and_previous_intact(tmp_path, monkeypatch):
    from adaptdrive.errors import UserError

    run = RunDir.create(tmp_path / "r", config_yaml="{}", command="meta-train", seeds=[0])
    run.save_checkpoint("meta-train", 0, {"x": 1})
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    with pytest.raises(UserError, match="previous checkpoint is intact"):
        run.save_checkpoint("meta-train", 0, {"x": 2})
    monkeypatch.undo()
    assert load_checkpoint_file(run.checkpoint_path("meta-train", 0))["x"] == 1


def test_unwritable_run_dir_fails_at_start(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["meta-train", *tiny(blocker / "runs")]) == 2
    assert "not writable" in capsys.readouterr().err


def test_run_dir_from_another_version(tmp_path, capsys):
    run = RunDir.create(tmp_path / "old", config_yaml="{}", command="meta-train", seeds=[0])
    run.update_info(format_version=0)
    assert main(["meta-train", "--resume", str(tmp_path / "old")]) == 2
    assert "format" in capsys.readouterr().err


def test_training_evaluations_log_mean_action_rows(tmp_path):
    root = tmp_path / "runs"
    assert main(["meta-train", *tiny(root, "run.name=mt", "run.eval_every=1", "run.eval_tasks=2")]) == 0
    rows = RunDir(root / "mt").rows()
    summaries = [r for r in rows if r["kind"] == "eval-summary"]
    # after each of the 2 iterations: Meta-RL's policy before and after one inner step
    assert sorted((r["iteration"], r["adapted"]) for r in summaries) == [(1, False), (1, True), (2, False), (2, True)]
    assert all(0.0 <= r["success_rate"] <= 1.0 and r["episodes"] == 2 for r in summaries)
    per_task = [r for r in rows if r["kind"] == "eval-train"]
    assert len(per_task) == 8 and {r["group"] for r in per_task} == {"seen"}
    assert main(["pretrain", *tiny(root, "run.name=pre", "pretrain.env_step_budget=120", "run.eval_every=1",
                                   "run.eval_tasks=1")]) == 0
    pre = [r for r in RunDir(root / "pre").rows() if r["kind"] == "eval-summary"]
    assert pre and all(r["adapted"] is False for r in pre)


def test_compare_with_pre_adam_and_a_sampled_group(tmp_path, capsys):
    spec = tmp_path / "spec.yaml"
    spec.write_text("extends: point\nseed: 4\nbase: {horizon: 60, route: {length: 15, kind: left}}\n"
                    "sampled: {count: 1, ranges: {map.seed: [500, 599]}}\n")
    tasks = tmp_path / "point-sampled.yaml"
    assert main(["tasks", "sample", str(spec), "-o", str(tasks)]) == 0
    assert "1 sampled" in capsys.readouterr().out
    root = tmp_path / "runs"
    argv = tiny(root, "run.name=cmp4", f"tasks={tasks}", "adapt.groups=[unseen,sampled,seen]",
                "adapt.methods=[meta,pre,pre-adam,rand]", "adapt.finetune_lr=0.01")
    assert main(["compare", *argv]) == 0
    rows = RunDir(root / "cmp4").rows()
    streams = {(r["method"], r["group"]): r for r in rows if r.get("kind") == "adapt-stream"}
    assert {m for m, _ in streams} == {"meta", "pre", "pre-adam", "rand"}
    assert {g for _, g in streams} == {"unseen", "sampled", "seen"}
    # the same Pre-RL policy, another update rule: the streams part ways
    pre = [r["reward"] for r in rows if r.get("kind") == "episode" and r.get("method") == "pre"]
    ada = [r["reward"] for r in rows if r.get("kind") == "episode" and r.get("method") == "pre-adam"]
    assert pre != ada
    results = json.loads((root / "cmp4" / "report" / "results.json").read_text())
    assert {"claim1", "claim2", "claim1_sampled", "claim2_sampled"} <= set(results["claims"])
    assert "pre-adam" in results["claims"]["claim1"]["compared_with"]
    assert results["claims"]["claim1_sampled"]["group"] == "sampled"
    report = (root / "cmp4" / "report" / "report.md").read_text()
    assert "on the sampled unseen tasks" in report and "Pre-RL + Adam" in report


def test_adapt_rule_of_pre_adam_is_adam_at_pretrain_step_sizes():
    from adaptdrive.config import load_config
    from adaptdrive.experiment import Experiment

    cfg = load_config(None, ["tasks=point", "env.backend=point", "pretrain.lr=0.002", "pretrain.critic_lr=0.004",
                             "adapt.lr=0.05", "adapt.max_kl=0.01"])
    exp = Experiment.__new__(Experiment)  # the rule needs only the config
    exp.cfg = cfg
    assert exp.adapt_rule("pre") is cfg.adapt
    rule = exp.adapt_rule("pre-adam")
    assert (rule.optimizer, rule.lr, rule.critic_lr, rule.max_kl) == ("adam", 0.002, 0.004, 0.01)
    cfg.adapt.finetune_lr = 0.0005
    assert exp.adapt_rule("pre-adam").lr == 0.0005


POINT_FAMILY = """\
name: point-drawn
backend: point
defaults: {horizon: 60, route: {length: 15}}
seen:
  family: {count: 6, seed: 1, ranges: {vehicle.engine_force: [700, 900]}, pool: {seeds: [0, 499]}}
unseen:
  - {name: u-slippery, vehicle: {tyre_friction: 0.5}, map: {pool: {seeds: [2000, 2999]}}}
heldout:
  family: {count: 3, seed: 2, ranges: {vehicle.engine_force: [700, 900]}, pool: {seeds: [1000, 1999]}}
"""


def test_training_evaluates_held_out_groups_on_distinct_maps(tmp_path):
    tasks = tmp_path / "point-drawn.yaml"
    tasks.write_text(POINT_FAMILY)
    root = tmp_path / "runs"
    for phase, name in (("pretrain", "pre"), ("meta-train", "mt")):
        assert main([phase, *tiny(root, f"tasks={tasks}", f"run.name={name}", "pretrain.env_step_budget=120",
                                  "run.eval_every=2", "run.eval_tasks=1", "run.eval_groups=[heldout, unseen]",
                                  "run.eval_group_episodes=5")]) == 0
        rows = RunDir(root / name).rows()
        summaries = [r for r in rows if r["kind"] == "eval-group-summary"]
        assert {r["group"] for r in summaries} == {"heldout", "unseen"}
        assert all(r["episodes"] == 5 and r["maps"] == 5 and r["adapted"] == (phase == "meta-train") for r in summaries)
        assert all(0 <= r["success_interval"][0] <= r["success_rate"] <= r["success_interval"][1] <= 1 for r in summaries)
        episodes = [r for r in rows if r["kind"] == "eval-group" and r["group"] == "heldout"]
        assert all(1000 <= r["map_seed"] <= 1999 for r in episodes) and all(r["length"] for r in episodes)
        assert {r["task"] for r in episodes} == {"heldout-000", "heldout-001", "heldout-002"}
        # the same scenarios at every evaluation point
        points = sorted({r["iteration"] for r in episodes})
        assert len(points) >= 1
        first = [r["map_seed"] for r in episodes if r["iteration"] == points[0]]
        assert all([r["map_seed"] for r in episodes if r["iteration"] == p] == first for p in points)


def test_select_on_keeps_the_best_evaluation_point_beside_the_last(tmp_path, capsys):
    tasks = tmp_path / "point-drawn.yaml"
    tasks.write_text(POINT_FAMILY)
    root = tmp_path / "runs"
    assert main(["pretrain", *tiny(root, f"tasks={tasks}", "run.name=sel", "pretrain.env_step_budget=300",
                                   "run.eval_every=1", "run.eval_tasks=1", "run.eval_groups=[seen]",
                                   "run.eval_group_episodes=4", "run.select_on=seen")]) == 0
    run = RunDir(root / "sel")
    points = sorted((r["iteration"], r["success_rate"]) for r in run.rows()
                    if r["kind"] == "eval-group-summary" and r["group"] == "seen")
    assert len(points) >= 4
    best = max(points, key=lambda p: (p[1], -p[0]))  # the highest success, the earliest of a tie
    kept = load_checkpoint_file(run.checkpoint_path("pretrain", 0, "selected"))
    last = load_checkpoint_file(run.checkpoint_path("pretrain", 0))
    assert kept["iteration"] == best[0] and kept["selected"] == {"on": "seen", "success_rate": best[1]}
    assert last["iteration"] == points[-1][0]
    assert run.info()["selected"]["pretrain/seed0"]["iteration"] == best[0]
    # a group the run does not evaluate cannot choose: one line naming the field, exit 2
    capsys.readouterr()
    assert main(["pretrain", *tiny(root, f"tasks={tasks}", "run.name=bad", "run.eval_groups=[heldout]",
                                   "run.select_on=validation")]) == 2
    err = capsys.readouterr().err
    assert "run.select_on" in err and "run.eval_groups" in err


def test_select_on_keeps_a_later_point_only_when_it_beats_every_earlier_one(tmp_path):
    from adaptdrive.config import load_config
    from adaptdrive.experiment import Experiment

    exp = Experiment.__new__(Experiment)  # the choice needs only the config, the run directory and a learner
    exp.cfg = load_config(None, ["tasks=point", "env.backend=point", "run.eval_groups=[validation, heldout]",
                                 "run.select_on=validation"])
    exp.run = RunDir.create(tmp_path / "r", config_yaml="", command="test", seeds=[0], tensorboard=False)
    exp.say = lambda text: None

    class Learner:
        def __init__(self) -> None:
            self.version = 0

        def state_dict(self) -> dict[str, int]:
            return {"version": self.version}

    learner = Learner()
    kept = []
    # validation 0.5, 0.7, 0.7 (a tie), 0.6, 0.9; held-out's own best (1.0 at 3) must play no part
    for it, (val, held) in enumerate([(0.5, 0.1), (0.7, 0.2), (0.7, 0.9), (0.6, 1.0), (0.9, 0.3)], start=1):
        learner.version = it
        for group, score in (("validation", val), ("heldout", held)):
            exp.run.log({"kind": "eval-group-summary", "phase": "pretrain", "seed": 0, "iteration": it,
                         "group": group, "success_rate": score})
        exp._keep_selected("pretrain", 0, learner, it, it * 100, float(it))
        kept.append(load_checkpoint_file(exp.run.checkpoint_path("pretrain", 0, "selected"))["learner"]["version"])
    assert kept == [1, 2, 2, 2, 5]
    assert exp.run.info()["selected"]["pretrain/seed0"] == {"on": "validation", "iteration": 5, "env_steps": 500,
                                                           "success_rate": 0.9}
    assert not exp.run.checkpoint_path("pretrain", 0).exists()  # the last checkpoint is the loop's, untouched
