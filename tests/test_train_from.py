"""``run.train_from``: a compare that takes over another run's finished training stages and selection.

* a second compare with a longer adaptation budget copies the source's checkpoints, training rows,
  compute and selection bit for bit, trains and selects nothing itself, and adapts to its own budget;
* a source configured to train otherwise is refused with the first differing key; a selection made
  under other settings is left out (the training is still taken); only compare takes the key.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from test_paper_v4 import _point_overrides

from adaptdrive.config import load_config
from adaptdrive.errors import UserError
from adaptdrive.experiment import Experiment, open_experiment
from adaptdrive.rundir import RunDir
from adaptdrive.train_from import first_difference, import_training


def _rows(run: Path) -> list[dict[str, Any]]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def _training(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if r.get("phase") in ("meta-train", "pretrain")]


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """A finished v4-shaped compare on the point backend, 2 seeds (the run to take over from)."""
    from adaptdrive.cli import main

    tmp = tmp_path_factory.mktemp("train_from")
    overrides = [*_point_overrides(tmp, "src"), "seeds=[0,1]"]
    argv = ["compare", "--quiet"]
    for s in overrides:
        argv += ["--set", s]
    assert main(argv) == 0
    return tmp / "src", overrides


def test_a_longer_compare_takes_over_training_and_selection(source: tuple[Path, list[str]], tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    from adaptdrive.cli import main

    src, overrides = source
    longer = [*(s for s in overrides if not s.startswith(("run.root=", "run.name=", "adapt.steps=", "adapt.eval_steps="))),
              f"run.root={tmp_path}", "run.name=long", "adapt.steps=120", "adapt.eval_steps=[0,40,80,120]",
              f"run.train_from={src}"]

    def refuse(*_: Any, **__: Any) -> None:
        raise AssertionError("a taken-over stage ran here")

    monkeypatch.setattr(Experiment, "_checkpoint", refuse)  # every training iteration ends in one
    monkeypatch.setattr(Experiment, "select_rules", refuse)
    argv = ["compare", "--quiet"]
    for s in longer:
        argv += ["--set", s]
    assert main(argv) == 0
    run = tmp_path / "long"
    for f in sorted((src / "checkpoints").iterdir()):
        assert (run / "checkpoints" / f.name).read_bytes() == f.read_bytes(), f.name
    assert (run / "select" / "selection.json").read_bytes() == (src / "select" / "selection.json").read_bytes()
    assert _training(_rows(run)) == _training(_rows(src))
    info, theirs = json.loads((run / "run.json").read_text()), json.loads((src / "run.json").read_text())
    assert info["train_from"]["source"] == str(src.resolve())
    assert info["train_from"]["stages"] == ["meta-train/seed0", "meta-train/seed1", "pretrain/seed0", "pretrain/seed1",
                                            "select"]
    assert info["compute"]["select"] == theirs["compute"]["select"]
    for phase in ("meta-train", "pretrain"):
        assert info["compute"][phase]["env_steps"] == theirs["compute"][phase]["env_steps"]
        assert info["compute"][phase]["wall_s"] == pytest.approx(theirs["compute"][phase]["wall_s"], abs=0.01)
    assert info["collapsed"] == theirs["collapsed"] and info["finished"]
    report = (run / "report" / "report.md").read_text()
    assert "| pretrain |" in report and "taken over from src (run.train_from)" in report
    text = (run / "metrics.jsonl").read_text()
    evals = {r["at_steps"] for r in _rows(run) if r.get("kind") == "adapt-eval"}
    assert evals == {0, 40, 80, 120}
    # resumed, nothing is taken twice
    exp = Experiment(load_config(run / "config.yaml"), RunDir.open(run, tensorboard=False), quiet=True)
    try:
        assert import_training(exp, src) == [] and (run / "metrics.jsonl").read_text() == text
        assert import_training(exp, tmp_path / "moved") == []  # nothing left to take: the source is not read
    finally:
        exp.close()


def test_a_source_trained_otherwise_is_refused_naming_the_key(source: tuple[Path, list[str]], tmp_path: Path) -> None:
    src, overrides = source
    base = [*(s for s in overrides if not s.startswith(("run.root=", "run.name="))), f"run.root={tmp_path}"]
    exp = open_experiment(load_config(overrides=[*base, "run.name=beta", "meta.beta=0.5"]), "compare", quiet=True)
    try:
        with pytest.raises(UserError, match=r"run.train_from: .* trained with meta.beta = 0.0003, this config has 0.5"):
            import_training(exp, src)
        with pytest.raises(UserError, match="is this run itself"):
            import_training(exp, exp.run.path)
        with pytest.raises(UserError, match="is not an adaptdrive run directory"):
            import_training(exp, tmp_path)
    finally:
        exp.close()
    # another selection budget: the training is taken, the selection runs here
    exp = open_experiment(load_config(overrides=[*base, "run.name=sel", "adapt.select.eval_steps=[40]"]), "compare", quiet=True)
    try:
        taken = import_training(exp, src)
        assert "select" not in taken and "pretrain/seed0" in taken
        assert "select" not in exp.run.done_stages() and not (exp.run.path / "select").exists()
    finally:
        exp.close()


def test_a_source_whose_suite_was_edited_since_is_refused(source: tuple[Path, list[str]], tmp_path: Path) -> None:
    src, overrides = source
    assert len(json.loads((src / "run.json").read_text())["suite_digest"]) == 64
    edited = tmp_path / "edited"  # the source as it would stand had its suite file changed after it ran
    shutil.copytree(src, edited)
    info = json.loads((edited / "run.json").read_text())
    (edited / "run.json").write_text(json.dumps({**info, "suite_digest": "0" * 64}))
    base = [*(s for s in overrides if not s.startswith(("run.root=", "run.name="))), f"run.root={tmp_path}"]
    exp = open_experiment(load_config(overrides=[*base, "run.name=again"]), "compare", quiet=True)
    try:
        with pytest.raises(UserError, match=r"its definition has changed since \(suite digest 000000000000 there"):
            import_training(exp, edited)
        assert "pretrain/seed0" in import_training(exp, src)  # the unedited source is taken
    finally:
        exp.close()


def test_only_compare_takes_train_from(source: tuple[Path, list[str]], tmp_path: Path,
                                       capsys: pytest.CaptureFixture) -> None:
    from adaptdrive.cli import main

    src, overrides = source
    argv = ["pretrain", "--quiet"]
    for s in [*_point_overrides(tmp_path, "pre"), "pretrain.env_step_budget=40", f"run.train_from={src}"]:
        argv += ["--set", s]
    assert main(argv) == 2
    assert "run.train_from" in capsys.readouterr().err


def test_first_difference_names_the_dotted_key() -> None:
    assert first_difference({"a": {"b": 1, "c": [1]}}, {"a": {"b": 1, "c": [1]}}) is None
    assert first_difference({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3}}) == ("a.c", 2, 3)
    assert first_difference({"a": 1}, {"a": 1, "z": 0}) == ("z", None, 0)
