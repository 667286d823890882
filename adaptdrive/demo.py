"""``adaptdrive demo``: a shipped agent on a driving condition it never trained on, before and after adaptation.

What it does (settings in ``adaptdrive/configs/demo.yaml``, each a config key, e.g.
``--set demo.task=unseen-heavy-night``):

1. loads the zoo agents ``demo.meta_agent`` and ``demo.pre_agent``; one the zoo does not have is
   reported as missing, never replaced by something else;
2. records one mean-action episode of the shown agent (the first of ``demo.show`` that has one)
   on ``demo.task``: ``before.gif``;
3. adapts every agent, and a random initialisation (Rand-RL), on ``demo.task`` with the config's
   test-time rule (``adapt.*``, ``inner.*``; as shipped, the rule the selection on the validation
   tasks chose, :data:`SELECTION`), one stream per method and seed, with mean-action evaluations at
   ``adapt.eval_steps`` env steps (or after ``adapt.eval_at`` updates) in separate envs;
4. records the shown agent's adapted policy (the first seed's stream) on the same episode seed:
   ``after.gif``, and both side by side: ``before_after.gif``;
5. writes the run's report (``report.md``, figures) and ``demo.md``: the GIFs, zero-shot against
   adapted success, the adaptation curves, and how each shipped agent was trained (its recorded
   command and measured time) and is reproduced.

The agents' observation, networks and env settings (reward, episode end) come from their
checkpoints; the condition, the test-time rule and the seeds come from the demo's config.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from adaptdrive import zoo
from adaptdrive.config import ExperimentConfig
from adaptdrive.errors import ConfigError, UserError
from adaptdrive.report.load import label
from adaptdrive.tasks import DrivingTask

METHOD_ORDER = ("meta", "pre", "rand")
#: Where the shipped demo.yaml's test-time rule comes from (its comment says the same): the selection run on
#: the urban suite's validation tasks only, its record in the repository and the command that made it.
SELECTION = {"label": "ppo2k-1e-4", "record": "benchmarks/results/adaptation_selection.json",
             "command": "python benchmarks/adaptation.py --pre zoo:pre-urban --steps 10000 --episodes 4 "
                        "--root runs/adaptation", "date": "2026-12-20"}
#: How each agent config key names its method.
AGENT_KEYS = (("meta", "demo.meta_agent"), ("pre", "demo.pre_agent"))


@dataclass
class Agent:
    """A checkpoint the demo adapts: its method, where it came from, its card (zoo agents) and state."""

    method: str
    spec: str
    state: dict[str, Any]
    card: dict[str, Any] | None


def load_agents(cfg: ExperimentConfig) -> tuple[dict[str, Agent], list[str]]:
    """The demo's agents by method, and a line for each one asked for that the zoo does not have.

    Raises:
        ConfigError: a checkpoint of the wrong phase for its key, or none of the agents available.
    """
    from adaptdrive.rundir import load_checkpoint_file

    agents: dict[str, Agent] = {}
    missing = []
    for method, key in AGENT_KEYS:
        spec = getattr(cfg.demo, key.split(".")[1])
        if not spec:
            continue
        name = spec[len(zoo.PREFIX):] if zoo.is_zoo_spec(spec) else None
        if name is not None and name not in zoo.agent_names():
            missing.append(f"No {label(method)} agent in the zoo yet ({key} = {spec!r} is not in "
                           f"`adaptdrive zoo list`): this demo adapts the others only. Add one with "
                           f"`python benchmarks/zoo.py add {name} --run RUN_DIR`.")
            continue
        state = load_checkpoint_file(spec)
        if zoo.METHOD_OF_PHASE.get(state.get("phase", "")) != method:
            raise ConfigError(key, spec, f"must be a {label(method)} checkpoint; this one is from phase "
                                         f"{state.get('phase')!r}")
        agents[method] = Agent(method, spec, state, zoo.load_card(name) if name else None)
    if not agents:
        raise UserError("the demo has no agent to adapt: " + (" ".join(missing) or
                                                              "set demo.pre_agent or demo.meta_agent"))
    return agents, missing


def agent_config(cfg: ExperimentConfig, agents: Mapping[str, Agent]) -> ExperimentConfig:
    """``cfg`` with the agents' networks and env settings (every agent must share them).

    Raises:
        ConfigError: two agents with different observations or networks.
    """
    from adaptdrive.schema import from_dict

    saved = {m: from_dict(ExperimentConfig, a.state["config"]) for m, a in agents.items()}
    first = next(iter(saved))
    for m, s in saved.items():
        if (s.model, s.env.observation, s.env.obs_shape) != (saved[first].model, saved[first].env.observation,
                                                             saved[first].env.obs_shape):
            key = dict(AGENT_KEYS)[m]
            raise ConfigError(key, agents[m].spec, f"must have the observation and networks of "
                                                   f"{agents[first].spec} (the demo adapts them side by side)")
    return dataclasses.replace(cfg, model=saved[first].model, env=saved[first].env)


def demo_task(exp: Any, name: str) -> tuple[str, DrivingTask]:
    """(group, task) of the demo's condition; a seen task is refused (the demo is about new conditions)."""
    try:
        task, group = exp.taskset.get(name)
    except ConfigError as err:
        raise ConfigError("demo.task", name, err.allowed) from None
    if group == "seen":
        raise ConfigError("demo.task", name, "must be a task outside the seen group (the agents trained on it); "
                                             "e.g. one of " + ", ".join(t.name for t in exp.taskset.unseen))
    return group, task


def run_demo(cfg: ExperimentConfig, *, quiet: bool = False) -> Path:
    """Run the demo (module docstring); returns the path of ``demo.md``."""
    from adaptdrive.experiment import open_experiment

    t0 = time.perf_counter()
    agents, missing = load_agents(cfg)
    cfg = agent_config(cfg, agents)
    exp = open_experiment(cfg, "demo", quiet=quiet)
    timings: dict[str, float] = {}
    try:
        group, task = demo_task(exp, cfg.demo.task)
        shown = next((m for m in cfg.demo.show if m in agents or m == "rand"), next(iter(agents)))
        for line in missing:
            exp.say(line)
        out = exp.run.path / "report"
        before, after, results = _adapt_and_record(exp, agents, group, task, shown, out, timings)
        rules = {m: exp.adapt_rule(m) for m in METHOD_ORDER if m in agents or m == "rand"}
        t = time.perf_counter()
        exp.finish()
        timings["report"] = time.perf_counter() - t
        gif = side_by_side(out / "before.gif", out / "after.gif", out / "before_after.gif",
                           ("before adaptation", f"after {_after(cfg, results.env_steps, results.updates)}"))
    finally:
        exp.close()
    timings["total"] = time.perf_counter() - t0
    results_json = json.loads((out / "results.json").read_text())
    text = demo_markdown(cfg, task, group, agents, missing, shown, before, after, results_json, timings,
                         gif_name=gif.name, updates=results.updates, rules=rules)
    path = out / "demo.md"
    path.write_text(text)
    exp.run.update_info(demo={"task": task.name, "group": group, "shown": shown, "before": before, "after": after,
                              "timings_s": {k: round(v, 1) for k, v in timings.items()}})
    return path


def _adapt_and_record(exp: Any, agents: Mapping[str, Agent], group: str, task: DrivingTask, shown: str, out: Path,
                      timings: dict[str, float]) -> tuple[dict, dict, Any]:
    """Record before, adapt every method per seed, record after; returns both outcomes and the shown stream."""
    from adaptdrive.experiment import load_init
    from adaptdrive.learn.baselines import random_init
    from adaptdrive.record import record_with_outcome

    cfg = exp.cfg
    seeds = list(cfg.seeds)

    def inits(seed: int) -> dict[str, tuple[dict, dict]]:
        got = {m: load_init(agents[m].state, exp.networks(seed), seed)[:2] for m in METHOD_ORDER if m in agents}
        got["rand"] = random_init(exp.networks(seed), seed)
        return got

    t = time.perf_counter()
    exp.say(f"demo: recording {label(shown)} on {task.name} before adaptation")
    _, before = record_with_outcome(cfg, cfg.model, inits(seeds[0])[shown][0], task, out / "before.gif",
                                    max_steps=task.horizon, seed=cfg.seed)
    timings["record_before"] = time.perf_counter() - t
    t = time.perf_counter()
    first: Any = None
    for seed in seeds:
        start = inits(seed)
        exp.say(f"demo: adapting {', '.join(label(m) for m in start)} on {task.name}, seed {seed}")
        res = exp.adapt(start, seed, tasks=[(group, task)])
        first = first or res[(shown, group, task.name)]
    timings["adapt"] = time.perf_counter() - t
    t = time.perf_counter()
    exp.say(f"demo: recording {label(shown)} on {task.name} after {_after(cfg, first.env_steps, first.updates)}")
    _, after = record_with_outcome(cfg, cfg.model, first.theta, task, out / "after.gif", max_steps=task.horizon,
                                   seed=cfg.seed)
    timings["record_after"] = time.perf_counter() - t
    return before, after, first


def side_by_side(left: Path, right: Path, out: Path, titles: Sequence[str], every: int = 2) -> Path:
    """Two GIFs as one, side by side, every ``every``-th frame, the shorter one holding its last frame."""
    import imageio.v2 as imageio
    import numpy as np
    from PIL import Image, ImageDraw

    a, b = imageio.mimread(left, memtest=False), imageio.mimread(right, memtest=False)
    frames = []
    for i in range(0, max(len(a), len(b)), every):
        pair = [np.asarray(x[min(i, len(x) - 1)])[..., :3] for x in (a, b)]
        h = max(p.shape[0] for p in pair)
        pair = [np.pad(p, ((0, h - p.shape[0]), (0, 0), (0, 0))) for p in pair]
        img = Image.fromarray(np.concatenate([pair[0], np.full((h, 6, 3), 255, np.uint8), pair[1]], axis=1))
        draw = ImageDraw.Draw(img)
        for x0, title in zip((0, pair[0].shape[1] + 6), titles, strict=True):
            draw.rectangle((x0, h - 16, x0 + 7 * len(title) + 8, h), fill=(0, 0, 0))
            draw.text((x0 + 4, h - 14), title, fill=(255, 255, 0))
        frames.append(np.asarray(img))
    imageio.mimsave(out, frames, duration=0.1 * every, loop=0)
    return out


# ---------------------------------------------------------------------------- demo.md
def _by_steps(cfg: ExperimentConfig) -> bool:
    """True when the evaluation points are adaptation env steps (``adapt.eval_steps``), not updates."""
    return bool(cfg.adapt.eval_steps)


def _after(cfg: ExperimentConfig, env_steps: int, updates: int) -> str:
    """'6,000 env steps' or '300 updates', in the unit of the config's evaluation points."""
    return f"{env_steps:,} env steps" if _by_steps(cfg) else f"{updates} updates"


def shipped_rule() -> dict[str, Any]:
    """The rule keys of the package's demo.yaml (:data:`SELECTION`'s rule), as ``AdaptConfig.rule_dict``."""
    import yaml

    from adaptdrive.config import AdaptConfig
    from adaptdrive.schema import from_dict

    shipped = yaml.safe_load((Path(__file__).parent / "configs" / "demo.yaml").read_text())
    return from_dict(AdaptConfig, shipped.get("adapt") or {}).rule_dict()


def _rule_lines(cfg: ExperimentConfig, rules: Mapping[str, Any] | None) -> list[str]:
    """What the rule is (each setting, :func:`~adaptdrive.learn.rules.describe_rule`) and where it comes from."""
    from adaptdrive.learn.rules import describe_rule

    rules = dict(rules or {"rand": cfg.adapt})
    inner = json.dumps({k: getattr(cfg.inner, k) for k in ("advantage", "gamma", "gae_lambda")})
    shipped = shipped_rule()
    by_text: dict[str, list[str]] = {}
    for m, r in rules.items():
        by_text.setdefault(json.dumps(describe_rule(r, cfg.inner)), []).append(m)
    lines = []
    for text, methods in by_text.items():
        who = "every method" if len(by_text) == 1 else ", ".join(label(m) for m in methods)
        selected = all(rules[m].rule_dict() == shipped for m in methods)
        where = (f"the rule the selection on the urban suite's validation tasks only chose for Pre-RL and Rand-RL "
                 f"(`{SELECTION['label']}`, {SELECTION['date']}; record: `{SELECTION['record']}`, from "
                 f"`{SELECTION['command']}`), as adaptdrive/configs/demo.yaml ships it" if selected else
                 "not the validation-selected rule the demo ships (changed by --set or --config; the shipped one: "
                 f"`{SELECTION['label']}`, `{SELECTION['record']}`)")
        lines += [f"The rule ({who}): {text} with `inner` = {inner}: {where}. `--set adapt.KEY=VALUE` changes it.",
                  ""]
    return lines


def _set_fields(d: Any) -> Any:
    """A task's dict without its unset (None) fields, for a one-line description."""
    if isinstance(d, dict):
        return {k: _set_fields(v) for k, v in d.items() if v is not None}
    return d


def _ci(cell: Mapping[str, Any] | None, scale: float = 100.0, unit: str = " %") -> str:
    if not cell or cell.get("mean") is None:
        return "–"
    text = f"{cell['mean'] * scale:.0f}{unit}"
    if cell.get("lo") is not None and cell.get("hi") is not None:
        text += f" [{cell['lo'] * scale:.0f}, {cell['hi'] * scale:.0f}]"
    return text + f" (n={cell.get('n', 0)})"


def _outcome_text(o: Mapping[str, Any], horizon: int) -> str:
    how = {"arrived": "arrived", "collision": "collided", "off_road": "left the road", "truncated":
           f"ran out of time (horizon {horizon})", "max_steps": "was stopped"}[o["ended"]]
    return f"{how} after {o['steps']} steps, episode reward {o['reward']:.1f}"


def _success_table(results: Mapping[str, Any], group: str) -> list[str]:
    """Zero-shot against adapted mean-action success per method, at the last evaluation point.

    ``results["evaluations"]`` is keyed by the point as a string: env steps when the run's
    ``evaluation_unit`` is ``env_steps`` (``adapt.eval_steps``), else accepted updates (``adapt.eval_at``).
    """
    evals = results.get("evaluations") or {}
    adaptation = results.get("adaptation") or {}
    unit = "env steps" if results.get("evaluation_unit") == "env_steps" else "updates"
    ks = sorted({int(k) for gs in evals.values() for k in (gs.get(group) or {}) if k != "final"})
    last = str(ks[-1]) if ks else None
    shown = f"{int(last):,}" if last else "?"
    rows = [f"| method | mean-action success, 0 {unit} (zero-shot) | after {shown} {unit} | "
            f"route completion, 0 → {shown} {unit} | success over the run (sampled actions) | "
            "reward over the run |", "| --- | --- | --- | --- | --- | --- |"]
    for m in [m for m in METHOD_ORDER if m in adaptation]:
        cells = (evals.get(m) or {}).get(group) or {}
        pooled = ((adaptation.get(m) or {}).get(group) or {}).get("pooled") or {}
        zero, end = cells.get("0") or {}, cells.get(last) or cells.get("final") or {}
        route = ("–" if not zero or not end else
                 f"{zero['route_completion']['mean']:.2f} → {end['route_completion']['mean']:.2f}")
        rows.append(f"| {label(m)} | {_ci(zero.get('success'))} | {_ci(end.get('success'))} | {route} | "
                    f"{_ci(pooled.get('success_auc'))} | {_ci(pooled.get('auc'), 1.0, '')} |")
    return rows


def _agents_md(agents: Mapping[str, Agent], missing: Sequence[str]) -> list[str]:
    lines = ["## The agents, and how to reproduce them from scratch", ""]
    for m in METHOD_ORDER:
        a = agents.get(m)
        if a is None:
            continue
        if a.card is None:
            lines += [f"- **{label(m)}**: `{a.spec}` (a checkpoint outside the zoo; {a.state.get('env_steps', 0):,} "
                      "env steps).", ""]
            continue
        tr = a.card.get("training") or {}
        lines += [f"- **{label(m)}**: `zoo:{a.card['name']}`, {a.card.get('summary', '')}",
                  f"  - trained by `{tr.get('command')}` at commit `{str(tr.get('git_commit'))[:10]}`: "
                  f"{tr.get('env_steps', 0):,} env steps in {tr.get('wall_s', 0) / 60:.0f} min of training "
                  f"iterations plus {tr.get('eval_s', 0) / 60:.0f} min of evaluations ({tr.get('wall_note', '')})",
                  f"  - reproduce: `python benchmarks/zoo.py reproduce {a.card['name']} --run`; re-measure its card: "
                  f"`python benchmarks/zoo.py measure {a.card['name']}`", ""]
    lines += ["- **Rand-RL**: a random initialisation per seed (nothing to reproduce).", ""]
    if missing:
        lines += ["- Not in the zoo, so not in this demo: "
                  + ", ".join(label(m) for m, _ in AGENT_KEYS if m not in agents) + " (see the note at the top).", ""]
    return lines


def demo_markdown(cfg: ExperimentConfig, task: DrivingTask, group: str, agents: Mapping[str, Agent],
                  missing: Sequence[str], shown: str, before: Mapping[str, Any], after: Mapping[str, Any],
                  results: Mapping[str, Any], timings: Mapping[str, float], gif_name: str, updates: int,
                  rules: Mapping[str, Any] | None = None) -> str:
    """demo.md: the condition, the GIFs, zero-shot vs adapted success, the curves, the agents, the wall time.

    ``rules``: each method's test-time rule (an ``AdaptConfig``; default ``cfg.adapt`` for all).
    """
    a = cfg.adapt
    per_update = sorted({r.steps_per_update for r in (rules or {"rand": a}).values()})
    batches = " / ".join(f"{p:,} per update ({a.steps // p} updates)" for p in per_update)
    points = (f"at {', '.join(f'{p:,}' for p in a.eval_steps)} env steps" if _by_steps(cfg) else
              f"after {a.eval_at} updates")
    cond = json.dumps(_set_fields({k: v for k, v in task.to_dict().items() if k != "name"}))
    seeds = len(cfg.seeds)
    lines = [f"# adaptdrive demo: {label(shown)} on `{task.name}`, a condition it never trained on", "",
             f"The condition ({group} group of `{cfg.tasks}`): `{cond}`.", "",
             *[f"> {line}" for line in missing], *([""] if missing else []),
             "## Before and after adaptation", "",
             f"![before and after]({gif_name})", "",
             f"One mean-action episode of the {label(shown)} policy, same episode seed: before adaptation it "
             f"{_outcome_text(before, task.horizon)}; after {a.steps:,} env steps of adaptation "
             f"({updates} accepted updates, seed {cfg.seeds[0]}'s stream) it {_outcome_text(after, task.horizon)}. "
             "The two episodes alone: `before.gif` and `after.gif` beside this file.", "",
             "## Zero-shot against adapted success", "",
             f"Each method adapts on this one task in {seeds} stream(s) (one per seed: the agents are the same "
             f"checkpoint in each, Rand-RL a new random init), {a.steps:,} env steps each at {batches}; "
             f"mean-action evaluation episodes ({a.eval_episodes} per stream and point, separate envs) {points}. "
             "Mean over streams with 95 % intervals (n = streams).", "",
             *_success_table(results, group), "",
             *_rule_lines(cfg, rules),
             "**What these numbers mean at this scale.** One task, a few streams: on the urban suite a task is "
             "one fixed scenario (its map and traffic follow from the task), so a policy's mean-action episodes on "
             "it repeat one drive, and the streams differ only by their action noise and Rand-RL's init: the "
             "intervals are over adaptation runs, not over driving situations. Nothing here decides the paper's "
             "claims (docs/results.md does, on many tasks and seeds).", "",
             "## Adaptation curves", "",
             "![success](fig1_success.png)", "", "![reward](fig1_reward.png)", "",
             "The whole report of this run (every table): [report.md](report.md).", "",
             *_agents_md(agents, missing),
             "## Wall time", "",
             "| step | seconds |", "| --- | --- |",
             *[f"| {k.replace('_', ' ')} | {v:.0f} |" for k, v in timings.items()], ""]
    return "\n".join(lines)
