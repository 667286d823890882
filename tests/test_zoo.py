"""The zoo: every shipped agent loads, matches its card and acts; zoo:NAME works wherever a checkpoint is taken.

The shipped agents are MetaDrive agents: their cards are checked here without a simulator, and one
seen task of each is driven again in a subprocess (MetaDrive: one engine per process) and compared
with what its card says. The CLI paths run on a tiny agent of the point backend in a temporary zoo.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import torch

from adaptdrive import zoo
from adaptdrive.cli import main
from adaptdrive.errors import ConfigError

SHIPPED = zoo.agent_names()


def test_the_zoo_ships_agents() -> None:
    assert "pre-urban" in SHIPPED, "the Pre-RL agent of the urban suite is part of the package"
    total = sum((zoo.zoo_dir() / n / zoo.CHECKPOINT).stat().st_size for n in SHIPPED)
    assert total < 8 * 2**20, f"the zoo should stay a few MB, it is {total / 2**20:.1f} MiB"


@pytest.mark.parametrize("name", SHIPPED)
def test_card_matches_checkpoint_and_config(name: str) -> None:
    assert zoo.check_card(name) == []
    card = zoo.load_card(name)
    tr, ev = card["training"], card["evaluation"]
    assert tr["env_steps"] > 0 and tr["wall_s"] > 0 and tr["command"] and len(tr["git_commit"]) == 40
    for group, cell in ev["groups"].items():
        tasks = [t for t in ev["tasks"] if t["group"] == group]
        assert cell["tasks"] == len(tasks) and cell["n"] == sum(t["episodes"] for t in tasks)
        assert cell["successes"] == round(sum(t["success_rate"] * t["episodes"] for t in tasks))
        assert 0 <= cell["lo"] <= cell["success"] <= cell["hi"] <= 1
    readme = (zoo.zoo_dir() / name / "README.md").read_text()
    assert readme == zoo.card_markdown(card), "README.md is generated from card.json: rewrite it with zoo.write_card"


@pytest.mark.parametrize("name", SHIPPED)
def test_agent_acts(name: str) -> None:
    from adaptdrive.config import ExperimentConfig
    from adaptdrive.experiment import load_init
    from adaptdrive.learn.policy import build_networks, make_act_fn
    from adaptdrive.rundir import load_checkpoint_file
    from adaptdrive.schema import from_dict

    state = load_checkpoint_file(f"zoo:{name}")
    cfg = from_dict(ExperimentConfig, state["config"])
    nets = build_networks(cfg.env.obs_shape, cfg.model, seed=0)
    theta, _, method = load_init(state, nets, 0)
    assert method == zoo.load_card(name)["method"]
    obs = torch.Generator().manual_seed(0)
    batch = torch.rand((3, *cfg.env.obs_shape), generator=obs).numpy().astype("float32")
    act, _ = make_act_fn(nets, [theta], deterministic=True)(batch, torch.zeros(3, dtype=torch.long).numpy())
    assert act.shape == (3, 2) and bool(torch.isfinite(torch.as_tensor(act)).all())
    assert len({tuple(a) for a in act.round(6).tolist()}) == 3, "different observations, different actions"


@pytest.mark.metadrive
@pytest.mark.parametrize("name", SHIPPED)
def test_agent_drives_as_its_card_says(name: str, isolated) -> None:
    """The card's first task, driven again the way the card measured it (mean action, the same seed)."""
    card = zoo.load_card(name)
    row = card["evaluation"]["tasks"][0]
    code = f"""
import dataclasses, json, tempfile
from adaptdrive.config import ExperimentConfig
from adaptdrive.experiment import evaluate, load_init, open_experiment
from adaptdrive.rundir import load_checkpoint_file
from adaptdrive.schema import from_dict
state = load_checkpoint_file("zoo:{name}")
cfg = from_dict(ExperimentConfig, state["config"])
cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, root=tempfile.mkdtemp(), name="t", tensorboard=False))
exp = open_experiment(cfg, "evaluate", quiet=True)
theta, phi, _ = load_init(state, exp.networks(cfg.seed), cfg.seed)
task, group = exp.taskset.get({row['task']!r})
rows = evaluate(exp, theta, phi, [(group, task)], {row['episodes']}, cfg.seed)
exp.close()
print("@@RESULT " + json.dumps(rows[0]))
"""
    got = isolated(code, timeout=240)[0]
    assert got["success_rate"] == row["success_rate"]
    assert math.isclose(got["route_completion"], row["route_completion"], abs_tol=0.05)


# ---------------------------------------------------------------------------- a temporary zoo
def tiny(root: Path, *extra: str) -> list[str]:
    sets = ["tasks=point", "env.backend=point", "sampler.kind=inline", "sampler.num_workers=2",
            "inner.segment_steps=30", "adapt.steps=100", "adapt.steps_per_update=20", f"run.root={root}",
            "model.channels=[4,8]", "model.hidden=16", "pretrain.tasks_per_iteration=2", "run.tensorboard=false",
            *extra]
    return ["--quiet", *[a for s in sets for a in ("--set", s)]]


@pytest.fixture(scope="module")
def tiny_zoo(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("zoo")
    old = os.environ.get("ADAPTDRIVE_ZOO")
    os.environ["ADAPTDRIVE_ZOO"] = str(root / "zoo")
    try:
        assert main(["pretrain", *tiny(root / "runs", "run.name=p", "pretrain.env_step_budget=120",
                                       "run.eval_every=1")]) == 0
        card, state = zoo.card_from_run(root / "runs" / "p", "pretrain", 0, "tiny", summary="a test agent")
        zoo.write_agent("tiny", card, state)
        yield root
    finally:
        if old is None:
            os.environ.pop("ADAPTDRIVE_ZOO", None)
        else:
            os.environ["ADAPTDRIVE_ZOO"] = old


def test_slim_checkpoint_acts_like_the_full_one(tiny_zoo: Path) -> None:
    from adaptdrive.experiment import load_init
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.rundir import load_checkpoint_file

    full = load_checkpoint_file(tiny_zoo / "runs" / "p" / "checkpoints" / "pretrain-seed0.pt")
    slim = load_checkpoint_file("zoo:tiny")
    assert slim["learner"]["opt_theta"]["state"] == {} and full["learner"]["opt_theta"]["state"]
    from adaptdrive.config import ExperimentConfig
    from adaptdrive.schema import from_dict

    cfg = from_dict(ExperimentConfig, full["config"])
    nets = build_networks(cfg.env.obs_shape, cfg.model, seed=0)
    for a, b in zip(load_init(full, nets, 0)[:2], load_init(slim, nets, 0)[:2], strict=True):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (zoo.zoo_dir() / "tiny" / zoo.CHECKPOINT).stat().st_size < (
        tiny_zoo / "runs" / "p" / "checkpoints" / "pretrain-seed0.pt").stat().st_size


def test_card_check_catches_a_wrong_card(tiny_zoo: Path) -> None:
    assert zoo.check_card("tiny") == []
    card = zoo.load_card("tiny")
    bad = json.loads(json.dumps(card))
    bad["config"]["model"]["hidden"] = 32
    bad["training"]["env_steps"] += 1
    zoo.write_card("tiny", bad)
    try:
        problems = zoo.check_card("tiny")
        assert any("model" in p for p in problems) and any("env_steps" in p for p in problems)
    finally:
        zoo.write_card("tiny", card)


def test_zoo_checkpoint_wherever_a_checkpoint_is_taken(tiny_zoo: Path, capsys) -> None:
    runs = tiny_zoo / "runs"
    assert main(["zoo", "list"]) == 0
    out = capsys.readouterr().out
    assert "tiny" in out and "Pre-RL" in out
    assert main(["zoo", "show", "tiny"]) == 0
    assert "# zoo:tiny" in capsys.readouterr().out
    assert main(["evaluate", *tiny(runs, "run.name=ev"), "--checkpoint", "zoo:tiny", "--episodes", "1",
                 "--group", "unseen"]) == 0
    assert "p-left-u" in capsys.readouterr().out
    assert main(["adapt", *tiny(runs, "run.name=ad", "adapt.groups=[unseen]", "adapt.tasks_per_group=1"),
                 "--checkpoint", "zoo:tiny"]) == 0
    eps = [json.loads(ln) for ln in (runs / "ad" / "metrics.jsonl").read_text().splitlines()]
    assert {r["method"] for r in eps if r.get("phase") == "adapt"} == {"pre"}
    gif = tiny_zoo / "ep.gif"
    assert main(["record", *tiny(runs, "run.name=rec"), "--checkpoint", "zoo:tiny", "--out", str(gif),
                 "--max-steps", "5"]) == 0
    assert gif.stat().st_size > 0
    assert main(["evaluate", *tiny(runs, "run.name=ev2"), "--checkpoint", "zoo:nope"]) == 2
    err = capsys.readouterr().err
    assert "zoo:nope" in err and "zoo:tiny" in err and "Traceback" not in err
    assert main(["evaluate", *tiny(runs, "run.name=ev3"), "--group", "validation"]) == 2
    assert "no validation tasks" in capsys.readouterr().err


def test_unknown_zoo_name_is_a_config_error(tiny_zoo: Path) -> None:
    with pytest.raises(ConfigError, match="agents: zoo:tiny"):
        zoo.resolve_checkpoint("zoo:missing")
    assert zoo.resolve_checkpoint("some/file.pt") == Path("some/file.pt")


def test_demo_shows_before_and_after_and_says_what_is_missing(tiny_zoo: Path, capsys) -> None:
    runs = tiny_zoo / "runs"
    argv = tiny(runs, "run.name=demo", "demo.task=p-left-u", "demo.meta_agent=zoo:no-meta", "demo.pre_agent=zoo:tiny",
                "seeds=[0,1]", "adapt.eval_steps=[]", "adapt.eval_at=[0,2]")
    assert main(["demo", *argv]) == 0
    rep = runs / "demo" / "report"
    for name in ("before.gif", "after.gif", "before_after.gif", "demo.md", "report.md", "fig1_success.png"):
        assert (rep / name).stat().st_size > 0, name
    text = (rep / "demo.md").read_text()
    assert "No Meta-RL agent in the zoo yet" in text and "zoo:no-meta" in text
    assert "| Pre-RL | " in text and "| Rand-RL | " in text and "| Meta-RL | " not in text
    assert "python benchmarks/zoo.py reproduce tiny" in text and "## Wall time" in text
    rows = [json.loads(ln) for ln in (runs / "demo" / "metrics.jsonl").read_text().splitlines()]
    streams = {(r["method"], r["seed"]) for r in rows if r.get("kind") == "adapt-stream"}
    assert streams == {("pre", 0), ("pre", 1), ("rand", 0), ("rand", 1)}
    assert {r["task"] for r in rows if r.get("kind") == "adapt-stream"} == {"p-left-u"}
    info = json.loads((runs / "demo" / "run.json").read_text())
    assert info["demo"]["shown"] == "pre" and info["demo"]["before"]["ended"] in ("truncated", "off_road", "arrived",
                                                                                     "collision")
    capsys.readouterr()
    assert main(["demo", *tiny(runs, "run.name=demo2", "demo.task=p-left-0", "demo.pre_agent=zoo:tiny")]) == 2
    assert "demo.task" in capsys.readouterr().err
