"""The paper runs v4, v5 and v6 (issue 24): their configs, the selection stage of ``compare``, the report's claims.

* the v4 config validates, holds the learning regime (Pre-RL) and the parity regime (Meta-RL), and
  its --quick overrides validate too; bad ``adapt.select`` values give one-line errors;
* the v5 config is v4's protocol in the regime the generalization benchmark chose (the ego history,
  gamma 0.999, the lane charge, the ends at 50) with ``none`` in its selection grid;
* v6 is v5 with 20k adaptation env steps, taking over the committed v5 run's training and selection,
  whose saved config trains and selects exactly as v6's;
* the selection stage touches validation tasks only, writes ``<run>/select/selection.json``, is not
  rerun when finished and resumes a killed one from its finished streams;
* the claims' text is generated from the numbers: synthetic runs for each outcome (shown; not shown,
  the interval reaching 0; not shown for want of units) give that text on each unseen group;
* a ``compare`` of v4's shape on the point backend produces every table and figure of the report.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import pytest
from test_report import episode

from adaptdrive.config import load_config
from adaptdrive.errors import ConfigError
from adaptdrive.report import render_markdown, summarize
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.selection import DEFAULT_GRID
from adaptdrive.tasks import load_taskset

ROOT = Path(__file__).resolve().parent.parent
V4 = ROOT / "configs" / "paper-embedded-v4.yaml"
V5 = ROOT / "configs" / "paper-embedded-v5.yaml"
V6 = ROOT / "configs" / "paper-embedded.yaml"

#: A point-backend suite with every group the v4 run uses, each drawing its map from a pool of its own.
POINT_SUITE = """\
name: point-v4
backend: point
defaults: {horizon: 40, route: {length: 12}}
seen:
  family: {count: 4, seed: 1, ranges: {vehicle.engine_force: [700, 900]}, pool: {seeds: [0, 499]}}
unseen:
  - {name: u-slippery, vehicle: {tyre_friction: 0.5}, map: {pool: {seeds: [2000, 2999]}}}
  - {name: u-weak, vehicle: {engine_force: 500}, map: {pool: {seeds: [2000, 2999]}}}
validation:
  family: {count: 3, seed: 3, ranges: {vehicle.engine_force: [700, 900]}, pool: {seeds: [3000, 3999]}}
sampled:
  family: {count: 2, seed: 4, ranges: {vehicle.tyre_friction: [0.4, 0.6]}, pool: {seeds: [4000, 4999]}}
heldout:
  family: {count: 2, seed: 2, ranges: {vehicle.engine_force: [700, 900]}, pool: {seeds: [1000, 1999]}}
"""
TINY_GRID = {"sgd": {"rule": "nn-controller", "steps_per_update": 20, "lr": 0.01, "critic_lr": 0.01},
             "ppo": {"rule": "ppo", "steps_per_update": 40, "lr": 1.0e-3, "critic_lr": 1.0e-3, "epochs": 2,
                     "minibatches": 2}}


def _benchmark(name: str) -> Any:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        return __import__(name)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


# ------------------------------------------------------------------------------------ the config
def test_the_v4_config_validates_with_the_learning_and_parity_regimes() -> None:
    cfg = load_config(V4)
    a = cfg.adapt
    assert cfg.tasks == "drawn" and len(cfg.seeds) >= 3 and a.methods == ["meta", "pre", "rand"]
    assert a.groups == ["unseen", "sampled", "heldout", "seen"] and a.tasks_per_group >= 8
    assert {0, 1000, 2000, 5000, 10000} <= set(a.eval_steps) and a.eval_episodes * 8 * len(cfg.seeds) >= 20
    assert a.select is not None and a.selection is None and a.eval_stop == "episode"
    assert all(a.select.grid[k] == v for k, v in DEFAULT_GRID.items())  # the default grid, and Meta-RL's own step
    assert a.select.grid["nn-sgd250-a001"]["lr"] == cfg.inner.alpha
    ts = load_taskset(cfg.tasks)
    assert all(len(ts.group(g)) >= 8 for g in a.groups) and len(ts.validation) >= a.select.tasks
    # Meta-RL: the learning benchmark's parity regime (meta-parity-a001), Pre-RL: configs/learning.yaml
    learning = _benchmark("learning")
    parity = load_config(ROOT / "configs" / "learning.yaml", [*learning.OVERRIDES["meta-parity-a001"],
                                                               f"meta.env_step_budget={cfg.meta.env_step_budget}"])
    assert cfg.meta == parity.meta
    assert cfg.inner == parity.inner and cfg.model == parity.model
    assert cfg.pretrain == dataclasses.replace(parity.pretrain, env_step_budget=0) and cfg.pretrain.env_step_budget == 0
    assert cfg.meta.env_step_budget >= 500_000 and cfg.sampler.inference == "worker"
    # the --quick overrides validate on it; v3 stays loadable, on the urban suite
    paper = _benchmark("paper")
    quick = load_config(V4, paper.QUICK_V4)
    assert len(quick.seeds) == 2 and len(quick.adapt.select.grid) == 2 and quick.adapt.tasks_per_group == 1
    v3 = load_config(ROOT / "configs" / "paper-embedded-v3.yaml", paper.QUICK)
    assert v3.tasks == "urban" and v3.adapt.select is None


def test_the_v5_config_is_v4s_protocol_in_the_chosen_regime_with_none_in_the_grid(tmp_path: Path) -> None:
    v4, v5 = load_config(V4), load_config(V5)
    generalization, learning = _benchmark("generalization"), _benchmark("learning")
    # the regime of generalization.py's pre-hist4-g999-lane2-ends50(-500k): Pre-RL's env, discount and update
    budget = f"pretrain.env_step_budget={v5.meta.env_step_budget}"
    chosen = load_config(ROOT / "configs" / "learning.yaml", [
        *generalization.METHODS["pre-hist4-g999-lane2-ends50-500k"]["overrides"], budget])
    assert v5.env.state_history == chosen.env.state_history == 4 and v5.env.reward == chosen.env.reward
    meta_inner = {k: getattr(v5.inner, k) for k in ("alpha", "omega", "segment_steps")}  # Meta-RL's inner step
    assert v5.inner == dataclasses.replace(chosen.inner, **meta_inner)
    assert v5.pretrain == dataclasses.replace(chosen.pretrain, env_step_budget=0) and v5.inner.gamma == 0.999
    # Meta-RL: the parity regime, as in v4, with the same inner step
    parity = load_config(ROOT / "configs" / "learning.yaml", [*learning.OVERRIDES["meta-parity-a001"],
                                                               f"meta.env_step_budget={v5.meta.env_step_budget}"])
    assert v5.meta == parity.meta == v4.meta
    assert meta_inner == {k: getattr(parity.inner, k) for k in meta_inner}
    # v4's protocol unchanged: seeds, groups, methods, evaluation points, the selection's tasks and budget
    assert (v5.seeds, v5.tasks, v5.sampler, v5.model, v5.run) == (v4.seeds, v4.tasks, v4.sampler, v4.model, v4.run)
    assert dataclasses.replace(v5.adapt, select=None) == dataclasses.replace(v4.adapt, select=None)
    assert dataclasses.replace(v5.adapt.select, grid={}) == dataclasses.replace(v4.adapt.select, grid={})
    grid = v5.adapt.select.grid
    assert grid["none"]["rule"] == "none" and grid["nn-sgd250-a001"]["lr"] == v5.inner.alpha and len(grid) == 7
    paper = _benchmark("paper")
    quick = load_config(V5, paper.QUICK_V5)
    assert set(quick.adapt.select.grid) == {"none", *paper.QUICK_GRID} and quick.env.state_history == 4
    assert paper.VERSIONS["v5"][0] == V5.name and paper.VERSIONS["v4"][0] == V4.name
    # a resumed run is told apart by its saved config
    for name, text in (("a", "tasks: urban\n"), ("b", "tasks: drawn\nenv: {state_history: 0}\n"),
                       ("c", "tasks: drawn\nenv: {state_history: 4}\n"),
                       ("d", "tasks: drawn\nenv: {state_history: 4}\nrun: {train_from: runs/x}\n")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(text)
    assert [paper._version_of(tmp_path / n) for n in "abcd"] == ["v3", "v4", "v5", "v6"]


def test_the_v6_config_is_v5_at_20k_taking_over_the_v5_runs_training_and_selection() -> None:
    from adaptdrive.train_from import _selection_difference, first_difference, training_view

    v5, v6 = load_config(V5), load_config(V6)
    assert v6.adapt.steps == 20000 and v6.adapt.eval_steps == [*v5.adapt.eval_steps, 20000]
    assert dataclasses.replace(v6.adapt, steps=v5.adapt.steps, eval_steps=v5.adapt.eval_steps) == v5.adapt
    assert dataclasses.replace(v6, adapt=v5.adapt, run=v5.run) == v5
    assert dataclasses.replace(v6.run, train_from="") == v5.run
    paper = _benchmark("paper")
    source = ROOT / v6.run.train_from
    assert source == paper.V5_RUN and paper.VERSIONS["v6"][0] == V6.name
    saved = load_config(source / "config.yaml")  # the committed run: trained and selected as v6 would
    assert first_difference(training_view(saved), training_view(v6)) is None
    assert _selection_difference(saved, v6) == ""
    quick = load_config(V6, paper.QUICK_V6)
    assert quick.run.train_from == "" and quick.adapt.eval_steps[-1] == quick.adapt.steps > 1000


def test_the_drawn_suite_has_a_sampled_unseen_family_outside_the_seen_ranges() -> None:
    ts = load_taskset("drawn")
    assert len(ts.sampled) >= 8 and "sampled" in ts.families
    seen = ts.seen
    for t in ts.sampled:
        assert t.traffic.vehicle_density > max(s.traffic.vehicle_density for s in seen)
        assert t.vehicle.tyre_friction < min(s.vehicle.tyre_friction for s in seen)
        assert t.vehicle.mass > max(s.vehicle.mass for s in seen)
        assert t.vehicle.engine_force > max(s.vehicle.engine_force for s in seen)
        assert t.vehicle.max_steering > max(s.vehicle.max_steering for s in seen)
    assert not {t.condition_key() for t in ts.sampled} & {t.condition_key() for t in ts.unseen}
    lo, hi = ts.sampled[0].map.seed_range()
    for g in ("seen", "heldout", "validation", "unseen"):
        assert all(b < lo or a > hi for a, b in (t.map.seed_range() for t in ts.group(g)))


@pytest.mark.parametrize("override, fragment", [
    ("adapt.select.foo=1", "adapt.select.foo = 1: unknown key; allowed keys: grid, tasks, seeds"),
    ("adapt.select.grid={x: {rule: sgd}}", "adapt.select.grid.x.rule = 'sgd': must be one of 'nn-controller', 'ppo'"),
    ("adapt.select.grid={x: {lr2: 1}}", "adapt.select.grid.x.lr2 = 1: not a rule key; allowed: rule, steps_per_update"),
    ("adapt.select.grid={x: {rule: ppo}}", "adapt.select.grid.x.lr = 0.0: a ppo rule needs a chosen step size > 0"),
    ("adapt.select.grid={}", "adapt.select.grid = {}: must list at least one rule"),
    ("adapt.select.grid={a@b: {rule: ppo, lr: 0.1, critic_lr: 0.1}}", "adapt.select.grid.a@b = 'a@b': a label is a"),
    ("adapt.select.eval_steps=[20000]", "adapt.select.eval_steps = [20000]: must be distinct points in [0, "
                                        "adapt.select.steps = 10000]"),
    ("adapt.select.seeds=[]", "adapt.select.seeds = []: must be a non-empty list of distinct integers >= 0"),
    ("adapt.select.tasks=0", "adapt.select.tasks = 0: must be >= 1"),
    ("adapt.methods=[meta,pre-adam]", "adapt.methods = ['meta', 'pre-adam']: with adapt.select every method takes "
                                      "its rule from the grid"),
    ("adapt.groups=[unseen,validation]", "adapt.groups = ['unseen', 'validation']: with adapt.select the validation "
                                         "tasks choose the rules"),
    ("adapt.selection=x.json", "adapt.selection = 'x.json': cannot be combined with adapt.select"),
    ("adapt.method_rules={pre: {lr: 0.1}}", "adapt.method_rules = {'pre': {'lr': 0.1}}: with adapt.select"),
    ("adapt.eval_stop=never", "adapt.eval_stop = 'never': must be one of 'horizon', 'episode'"),
])
def test_bad_select_values_give_a_one_line_error_naming_the_field(override: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(V4, [override])
    text = str(err.value)
    assert fragment in text and "\n" not in text and str(V4) in text


def test_adapt_refuses_a_select_block_it_would_ignore(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from adaptdrive.cli import main

    argv = ["adapt", "--quiet"]
    for s in _point_overrides(tmp_path, "ad"):
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "adapt.select" in err and "runs inside compare" in err and "Traceback" not in err
    assert not (tmp_path / "ad").exists()


def test_eval_stop_episode_ends_each_evaluation_round_with_its_episodes() -> None:
    from adaptdrive.config import AdaptConfig, InnerConfig, ModelConfig
    from adaptdrive.envs.base import EnvConfig
    from adaptdrive.learn.adapt import adapt_streams
    from adaptdrive.learn.policy import build_networks

    env = EnvConfig(backend="point", observation="state")
    nets = build_networks(env.obs_shape, ModelConfig(mlp_hidden=[16]), seed=0)
    theta, phi = nets.init_params(0)
    tasks = [dataclasses.replace(t, horizon=400) for t in load_taskset("point").unseen[:2]]
    out = {}
    for stop in ("horizon", "episode"):
        ev = Recorder(InlineSampler(env, num_envs=2, seed=9))
        ev.steps = []
        inner_collect = ev.collect

        def collect(*a: Any, ev: Any = ev, inner_collect: Any = inner_collect, **k: Any) -> Any:
            ev.steps.append((a[2], len(a[1])))  # steps of the call, envs it steps
            return inner_collect(*a, **k)

        ev.collect = collect
        adapt = AdaptConfig(steps=40, steps_per_update=20, eval_steps=[0, 40], eval_episodes=2, eval_stop=stop)
        res = adapt_streams(nets, [(theta, phi)] * 2, InlineSampler(env, num_envs=2, seed=0), tasks,
                            InnerConfig(segment_steps=20, n_step=5), adapt, seed=1, eval_sampler=ev)
        out[stop] = (ev.steps, res)
    horizon_steps, res_h = out["horizon"]
    episode_steps, res_e = out["episode"]
    assert {n for n, _ in horizon_steps} == {400}  # every evaluation env runs the whole horizon
    assert max(n for n, _ in episode_steps) <= 64  # in chunks, each round stopping when its episodes have ended
    assert sum(n * e for n, e in episode_steps) < sum(n * e for n, e in horizon_steps)
    for r in res_e:
        assert [e["at_steps"] for e in r.evaluations] == [0, 0, 40, 40] and [e["repeat"] for e in r.evaluations] == [0, 1] * 2
        assert all(e["length"] for e in r.evaluations)


# ------------------------------------------------------------------------------------ the selection stage
class Recorder:
    """A sampler that records the tasks of every collection."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.num_envs, self.calls = inner, inner.num_envs, []

    def collect(self, act: Any, tasks: Any, steps: int, envs_per_task: int = 1, reset: bool = True,
                seed: int | None = None) -> Any:
        self.calls.append([t.name for t in tasks])
        return self.inner.collect(act, tasks, steps, envs_per_task=envs_per_task, reset=reset, seed=seed)

    def close(self) -> None:
        self.inner.close()


def _point_overrides(tmp: Path, name: str) -> list[str]:
    suite = tmp / "point-v4.yaml"
    suite.write_text(POINT_SUITE)
    return [f"tasks={suite}", "env.backend=point", "env.observation=state", "sampler.kind=inline",
            "sampler.num_workers=2", "model.mlp_hidden=[16]", "inner.segment_steps=20", "inner.n_step=5",
            "meta.meta_batch=2", "meta.iterations=2", "pretrain.tasks_per_iteration=2", f"run.root={tmp}",
            f"run.name={name}", "run.tensorboard=false", "adapt.tasks_per_group=1", "adapt.steps=80",
            "adapt.groups=[unseen,sampled,heldout,seen]", "adapt.eval_steps=[0,40,80]", "adapt.eval_stop=episode",
            "adapt.select.tasks=2", "adapt.select.steps=40", "adapt.select.eval_steps=[20,40]",
            "adapt.select.eval_episodes=1", "adapt.select.grid=" + json.dumps(TINY_GRID)]


def test_the_selection_stage_touches_only_validation_tasks_and_resumes(tmp_path: Path) -> None:
    from adaptdrive.experiment import open_experiment

    cfg = load_config(overrides=_point_overrides(tmp_path, "sel"))
    exp = open_experiment(cfg, "compare", quiet=True)
    exp._sampler = Recorder(InlineSampler(cfg.env, num_envs=2, seed=0))
    exp._eval_sampler = Recorder(InlineSampler(cfg.env, num_envs=2, seed=7))
    nets = exp.networks(0)
    inits = {"meta": nets.init_params(1), "pre": nets.init_params(2), "rand": nets.init_params(3)}
    samplers = (exp._sampler, exp._eval_sampler)
    try:
        exp.check_select()
        path = exp.run_selection(inits, 0)
        touched = {t for s in samplers for c in s.calls for t in c}
        assert touched == {"validation-000", "validation-001"}  # the first adapt.select.tasks validation tasks only
        assert path == tmp_path / "sel" / "select" / "selection.json"
        saved = json.loads(path.read_text())
        assert set(saved["chosen"]) == {"meta", "pre", "rand"} and saved["tasks"] == ["validation-000", "validation-001"]
        for m, c in saved["chosen"].items():  # every seed's adaptation reads the choice unchanged
            assert exp.adapt_rule(m).rule_dict() == c["rule"]
        info = json.loads((tmp_path / "sel" / "run.json").read_text())
        assert info["selection"] == str(path) and info["selection_trained_seed"] == 0
        assert info["compute"]["select"]["env_steps"] == 3 * 2 * 2 * 40  # methods x rules x tasks x steps
        assert not (tmp_path / "sel" / "metrics.jsonl").exists()  # the selection's rows are the child's own
        child = [json.loads(ln) for ln in (tmp_path / "sel" / "select" / "metrics.jsonl").read_text().splitlines()]
        assert {r["group"] for r in child if r.get("phase") == "adapt"} == {"validation"}
        # a finished selection is read back, not rerun
        calls = sum(len(s.calls) for s in samplers)
        assert exp.run_selection(inits, 0) == path and sum(len(s.calls) for s in samplers) == calls
        # a selection killed after its streams (selection.json not yet written) continues without rerunning them
        path.unlink()
        (tmp_path / "sel" / "progress.json").write_text("[]")
        exp.run_selection(inits, 0)
        assert sum(len(s.calls) for s in samplers) == calls and json.loads(path.read_text())["chosen"] == saved["chosen"]
    finally:
        exp.close()
    few = open_experiment(load_config(overrides=[*_point_overrides(tmp_path, "few"), "adapt.select.tasks=4"]),
                          "compare", quiet=True)
    try:
        with pytest.raises(Exception, match="adapt.select.tasks = 4: task set 'point-v4' has 3 validation task"):
            few.check_select()
    finally:
        few.close()


# ------------------------------------------------------------------------------------ the claims' text
def _eval(method: str, group: str, task: str, seed: int, k: int, success: float) -> dict[str, Any]:
    return {"kind": "adapt-eval", "phase": "adapt", "method": method, "seed": seed, "group": group, "task": task,
            "at_steps": k, "updates": 0, "final": False, "success": bool(success), "route_completion": 0.5,
            "reward": 1.0}


def _pair(method: str, group: str, task: str, seed: int, reward: float, evals: dict[int, float]) -> list[dict]:
    eps = [episode(method, group, task, seed, end, 100, reward, False) for end in range(100, 1001, 100)]
    return eps + [_eval(method, group, task, seed, k, v) for k, v in evals.items()]


def outcome_rows(outcome: str) -> list[dict[str, Any]]:
    """A run whose claims come out ``outcome`` (shown, reach: an interval reaching 0, units: too few) on unseen and sampled.

    Per (task t, seed s): Pre-RL's unseen reward 10 t + s; Meta-RL's ``delta`` above it, Rand-RL 10
    below; the seen rewards add each method's seen - unseen gap; mean-action success at 0 and 1,000
    env steps as stated below.
    """
    pairs = [(0, 0)] if outcome == "units" else [(t, s) for s in range(3) for t in range(2)]
    rows: list[dict[str, Any]] = []
    for i, (t, s) in enumerate(pairs):
        delta = {"shown": 2 + 0.1 * (t + s), "reach": (6, -4, 5, -3, 4, -5)[i % 6], "units": 5}[outcome]
        # Meta-RL's mean-action success on the unseen groups: every pair (shown), 3 of 6 pairs spread unevenly
        # over seeds (reach: seed 0 both, seed 1 one, seed 2 none)
        meta_ok = 1.0 if outcome != "reach" else float((t, s) in {(0, 0), (1, 0), (0, 1)})
        pre_gap = {"shown": 5 + 0.3 * s, "reach": (5, 0, 4)[s], "units": 5}[outcome]
        meta_gap = {"shown": 1 + 0.1 * s, "reach": (2, 2, 1)[s], "units": 1}[outcome]
        for group in ("unseen", "sampled"):
            pre = 10.0 * t + s
            task = f"{group[0]}{t}"
            rows += _pair("pre", group, task, s, pre, {0: 0.0, 1000: 0.0})
            rows += _pair("meta", group, task, s, pre + delta, {0: meta_ok, 1000: meta_ok})
            rows += _pair("rand", group, task, s, pre - 10.0, {0: 0.0, 1000: 0.0})
        pre = 10.0 * t + s
        rows += _pair("pre", "seen", f"s{t}", s, pre + pre_gap, {0: 1.0, 1000: 1.0})
        rows += _pair("meta", "seen", f"s{t}", s, pre + delta + meta_gap, {0: 1.0, 1000: 1.0})
    return rows


@pytest.mark.parametrize("outcome, verdict, words", [
    ("shown", "**shown**", "**shown** after 0, 1,000 env steps"),
    ("reach", "**not shown**", "not shown after 0, 1,000 env steps (the interval reaches 0)"),
    ("units", "**not shown**", "not shown after 0, 1,000 env steps (no interval: fewer than 2 units to pair)"),
])
def test_claim_text_follows_the_numbers_on_each_unseen_group(outcome: str, verdict: str, words: str) -> None:
    res = summarize(outcome_rows(outcome), {})
    text = render_markdown(res, {}, Path("run"))
    expect = {"shown": True, "reach": False, "units": None}[outcome]
    for group, suffix, title in (("unseen", "", ""), ("sampled", "_sampled", " — on the sampled unseen tasks")):
        c1, c2 = res["claims"][f"claim1{suffix}"], res["claims"][f"claim2{suffix}"]
        assert c1["holds"] is expect and c2["holds"] is expect, (group, c1["reward"], c2["reward"])
        assert c1["success_at"]["1000"]["holds"] is expect and c2["success_at"]["1000"]["holds"] is expect
        line1 = next(ln for ln in text.splitlines() if ln.startswith(f"- Claim 1 (Meta-RL adapts faster on unseen "
                                                                    f"tasks){title} "))
        line2 = next(ln for ln in text.splitlines() if ln.startswith(f"- Claim 2 (Meta-RL generalises better than "
                                                                    f"Pre-RL){title} "))
        assert line1.split(". ", 1)[0].endswith(verdict) and line2.split(". ", 1)[0].endswith(verdict)
        assert words in line1 and words in line2
        cell = {"shown": "**shown**", "reach": "not shown: the interval reaches 0", "units": "not shown: no interval"}
        rows = [ln for ln in text.splitlines() if ln.startswith(f"| 1 (Meta-RL − baseline) | {group} | success after "
                                                                "1,000 env steps |")]
        assert len(rows) == 1 and rows[0].endswith(f"| {cell[outcome]} |")
        rows = [ln for ln in text.splitlines() if ln.startswith(f"| 2 (Pre-RL's drop − Meta-RL's) | {group} | seen − "
                                                                f"{group} reward AUC |")]
        assert len(rows) == 1 and rows[0].endswith(f"| {cell[outcome]} |")
    if outcome == "reach":
        assert "not shown; the interval includes 0" in text
    if outcome == "units":
        assert "not shown: no interval" in text and "n = 1 pairs" in text
    assert "## Few-shot adaptation in env steps" in text and "Per seed (mean over the seed's tasks" in text


# ------------------------------------------------------------------------------------ end to end
def test_a_v4_shaped_compare_writes_every_table_and_figure(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from adaptdrive.cli import main

    argv = ["compare", "--quiet"]
    for s in [*_point_overrides(tmp_path, "v4"), "seeds=[0,1]"]:
        argv += ["--set", s]
    assert main(argv) == 0
    run = tmp_path / "v4"
    rep = run / "report"
    for name in ("claim1_success.png", "claim2_drop.png", "fig1_success.png", "fig1_reward.png", "fig2_seen_unseen.png",
                 "fewshot.png", "training.png", "report.md", "results.json"):
        assert (rep / name).is_file(), name
    text = (rep / "report.md").read_text()
    heads = ["## The two claims in two figures", "## Claims", "### Claims by metric",
             "## Test-time rules, chosen on the validation tasks", "## Adaptation results", "Per seed:",
             "## Generalisation gap", "## Few-shot adaptation in env steps", "Per seed (mean over the seed's tasks",
             "## Test-time updates", "## Training per seed", "## Compute", "## Figures"]
    at = [text.index(h) for h in heads]
    assert at == sorted(at)  # the claims' figures lead, then the claims, then the tables
    assert text.index("claim1_success.png") < text.index("claim2_drop.png") < text.index("## Claims")
    assert "— on the sampled unseen tasks" in text and "— beside them, on held-out maps" in text
    assert "Collapsed training seeds" in text and "Pre-RL with its selected rule is the tuned fine-tuning" in text
    results = json.loads((rep / "results.json").read_text())
    assert {"claim1", "claim2", "claim1_sampled", "claim2_sampled", "claim1_heldout"} <= set(results["claims"])
    assert set(results["selection"]["chosen"]) == {"meta", "pre", "rand"}
    info = json.loads((run / "run.json").read_text())
    assert info["finished"] and Path(info["selection"]) == run / "select" / "selection.json"
    assert set(info["rules"]) == {"meta", "pre", "rand"} and "select" in info["compute"]
    rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert {r["group"] for r in rows if r.get("phase") == "adapt"} == {"unseen", "sampled", "heldout", "seen"}
    chosen = json.loads((run / "select" / "selection.json").read_text())["chosen"]
    streams = [r for r in rows if r.get("kind") == "adapt-stream"]
    assert len(streams) == 3 * 4 * 2 and all(  # methods x groups x seeds, each with the rule chosen for it
        r["rule"]["steps_per_update"] == chosen[r["method"]]["rule"]["steps_per_update"] for r in streams)
    capsys.readouterr()
    assert main(["compare", "--resume", str(run)]) == 2
    assert "already finished" in capsys.readouterr().err
