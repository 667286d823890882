"""The zoo: trained agents shipped with adaptdrive, each with a model card.

One folder per agent under this package (or under ``$ADAPTDRIVE_ZOO`` when set)::

    adaptdrive/zoo/<name>/
      agent.pt     the checkpoint (an ordinary adaptdrive checkpoint, its Adam moments dropped)
      card.json    the model card: config, commit, env steps, wall time, measured success per group
      README.md    the card for people (:func:`card_markdown` of card.json)

Wherever a command takes ``--checkpoint``, ``zoo:NAME`` names a shipped agent
(:func:`resolve_checkpoint`, called by :func:`adaptdrive.rundir.load_checkpoint_file`, the one
place every checkpoint is read). ``adaptdrive zoo list`` and ``adaptdrive zoo show NAME`` print
the cards; ``python benchmarks/zoo.py add NAME --run RUN_DIR`` makes an agent from a finished
training run and measures its card, ``measure NAME`` re-measures it, ``reproduce NAME`` prints
(or runs) the training command that made it.

At module level this imports nothing of adaptdrive but ``errors``, so the run directory code can
resolve ``zoo:`` names without an import cycle; the functions that read or write checkpoints import
``rundir`` (and torch) when called.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Mapping

from adaptdrive.errors import ConfigError, UserError

PREFIX = "zoo:"
CARD = "card.json"
CHECKPOINT = "agent.pt"
CARD_VERSION = 1
METHOD_OF_PHASE = {"meta-train": "meta", "pretrain": "pre"}
LABELS = {"meta": "Meta-RL", "pre": "Pre-RL"}


def zoo_dir() -> Path:
    """The folder holding the agents: ``$ADAPTDRIVE_ZOO`` when set, else this package's folder."""
    env = os.environ.get("ADAPTDRIVE_ZOO")
    return Path(env) if env else Path(__file__).resolve().parent


def agent_names() -> list[str]:
    """Names of the agents in the zoo (folders with a card.json), sorted."""
    root = zoo_dir()
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / CARD).is_file())


def _agent_dir(name: str) -> Path:
    if name not in agent_names():
        names = ", ".join(PREFIX + n for n in agent_names()) or "none"
        raise ConfigError("--checkpoint", PREFIX + name,
                          f"no such agent in the zoo ({zoo_dir()}); agents: {names} (adaptdrive zoo list)")
    return zoo_dir() / name


def load_card(name: str) -> dict[str, Any]:
    """The model card of agent ``name`` (card.json as a dict).

    Raises:
        ConfigError: no agent of that name.
        UserError: its card.json cannot be read.
    """
    path = _agent_dir(name) / CARD
    try:
        card = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"zoo card {path} cannot be read: {err}") from None
    if not isinstance(card, dict):
        raise UserError(f"zoo card {path} is not a JSON object")
    return card


def agent_checkpoint(name: str) -> Path:
    """Path of agent ``name``'s checkpoint (raises :class:`ConfigError` for an unknown name)."""
    return _agent_dir(name) / CHECKPOINT


def is_zoo_spec(spec: str | os.PathLike[str]) -> bool:
    """Whether a ``--checkpoint`` value names a zoo agent (``zoo:NAME``)."""
    return isinstance(spec, str) and spec.startswith(PREFIX)


def resolve_checkpoint(spec: str | os.PathLike[str]) -> Path:
    """A ``--checkpoint`` value as a file path: ``zoo:NAME`` -> the agent's checkpoint, anything else as given.

    Raises:
        ConfigError: ``zoo:NAME`` with a name the zoo does not have (the message lists the agents).
    """
    if is_zoo_spec(spec):
        return agent_checkpoint(str(spec)[len(PREFIX):])
    return Path(spec)


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def slim_state(state: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint without its optimizers' moments: what acting and adapting need, a third of the size.

    The Adam states keep their parameter groups and lose their per-parameter moments, so
    :func:`adaptdrive.experiment.load_init` loads the file as it loads any checkpoint (an Adam
    state without moments is a fresh Adam). Resuming the training from it would restart Adam's
    moments; the zoo's agents are for acting and adapting, which never read them.
    """
    out = copy.copy(dict(state))
    learner = dict(out["learner"])
    for key in ("opt_theta", "opt_phi"):
        if key in learner:
            learner[key] = {"state": {}, "param_groups": copy.deepcopy(learner[key]["param_groups"])}
    out["learner"] = learner
    return out


def check_card(name: str) -> list[str]:
    """What in agent ``name``'s card disagrees with its checkpoint (empty: the card matches).

    Checked: the checkpoint's SHA-256 and size, its phase and method, its env steps and
    iterations, and that the card's config is the checkpoint's config key for key.
    """
    from adaptdrive.rundir import load_checkpoint_file

    card = load_card(name)
    path = agent_checkpoint(name)
    problems = []
    ck = card.get("checkpoint") or {}
    if not path.is_file():
        return [f"{path} is missing"]
    if ck.get("sha256") != file_sha256(path):
        problems.append(f"checkpoint sha256 {file_sha256(path)} != card's {ck.get('sha256')}")
    if ck.get("bytes") != path.stat().st_size:
        problems.append(f"checkpoint size {path.stat().st_size} != card's {ck.get('bytes')}")
    state = load_checkpoint_file(path)
    training = card.get("training") or {}
    expected = {"phase": state.get("phase"), "method": METHOD_OF_PHASE.get(state.get("phase", "")),
                "env_steps": state.get("env_steps"), "iterations": state.get("iteration")}
    got = {"phase": card.get("phase"), "method": card.get("method"), "env_steps": training.get("env_steps"),
           "iterations": training.get("iterations")}
    problems += [f"{k}: card says {got[k]!r}, checkpoint has {v!r}" for k, v in expected.items() if got[k] != v]
    if card.get("config") != state.get("config"):
        keys = sorted(k for k in set(card.get("config") or {}) | set(state.get("config") or {})
                      if (card.get("config") or {}).get(k) != (state.get("config") or {}).get(k))
        problems.append(f"config differs from the checkpoint's in: {', '.join(keys)}")
    return problems


def _fmt_share(cell: Mapping[str, Any]) -> str:
    """'0.88 [0.53, 0.98] (7/8)' of a group's measured success."""
    return (f"{cell['success']:.2f} [{cell['lo']:.2f}, {cell['hi']:.2f}] "
            f"({cell['successes']}/{cell['n']})")


def _minutes(seconds: float | None) -> str:
    return "–" if seconds is None else f"{seconds / 60:.0f} min"


def format_list() -> str:
    """The ``adaptdrive zoo list`` table: one agent per line with its measured success per group."""
    names = agent_names()
    if not names:
        return f"no agents in the zoo ({zoo_dir()})"
    lines = [f"{'name':16s} {'method':8s} {'tasks':8s} {'obs':7s} {'env steps':>10s} {'train':>7s}  "
             "mean-action success per group, 95 % interval (successes/episodes)"]
    for name in names:
        card = load_card(name)
        cfg = card.get("config") or {}
        tr = card.get("training") or {}
        groups = (card.get("evaluation") or {}).get("groups") or {}
        succ = "; ".join(f"{g} {_fmt_share(c)}" for g, c in groups.items()) or "not measured"
        lines.append(f"{name:16s} {LABELS.get(card.get('method', ''), '?'):8s} {str(cfg.get('tasks')):8s} "
                     f"{str((cfg.get('env') or {}).get('observation')):7s} {tr.get('env_steps', 0):>10,d} "
                     f"{_minutes(tr.get('wall_s')):>7s}  {succ}")
    lines.append("use one with --checkpoint zoo:NAME; its card: adaptdrive zoo show NAME")
    return "\n".join(lines)


def card_markdown(card: Mapping[str, Any]) -> str:
    """The model card as markdown (each agent's README.md)."""
    name = card["name"]
    cfg = card.get("config") or {}
    tr = card.get("training") or {}
    ev = card.get("evaluation") or {}
    ck = card.get("checkpoint") or {}
    env = cfg.get("env") or {}
    lines = [f"# zoo:{name}", "", card.get("summary", ""), "",
             f"- Method: {LABELS.get(card.get('method', ''), card.get('method'))} (phase `{card.get('phase')}`), "
             f"tasks `{cfg.get('tasks')}`, observation `{env.get('observation')}`, {_model_text(cfg)}; "
             f"seed {tr.get('seed')}; the whole resolved config is in card.json",
             f"- Trained by: `{tr.get('command')}`",
             f"- Code: commit `{tr.get('git_commit')}`, {tr.get('date')}; machine {tr.get('machine_summary')}",
             f"- Env steps: {tr.get('env_steps', 0):,} in {tr.get('iterations')} iterations; wall time "
             f"{_minutes(tr.get('wall_s'))} of training iterations plus {_minutes(tr.get('eval_s'))} of "
             f"evaluations during training ({tr.get('wall_note', '')})",
             f"- Checkpoint: `{ck.get('file')}` ({ck.get('bytes', 0) / 2**20:.2f} MiB, sha256 "
             f"`{str(ck.get('sha256'))[:16]}…`); {ck.get('note', '')}", ""]
    last = tr.get("final_eval")
    if last:
        lines += [f"Last evaluation during training ({last.get('env_steps'):,} env steps, mean action, "
                  f"{last.get('episodes'):.0f} episodes on the seen tasks): success {last.get('success_rate'):.2f}, "
                  f"route completion {last.get('route_completion'):.2f}.", ""]
    if ev.get("groups"):
        lines += ["## Measured success (mean action, no adaptation)", "",
                  f"`{ev.get('command')}` on {ev.get('date')} ({ev.get('wall_s', 0):.0f} s, commit "
                  f"`{str(ev.get('git_commit'))[:10]}`): {ev.get('how', '')}", "",
                  "| group | success [95 % interval] | successes / episodes | tasks | route completion | "
                  "collision | off road |", "| --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {g} | {c['success']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}] | {c['successes']} / {c['n']} | "
                  f"{c['tasks']} | {c['route_completion']:.2f} | {c['collision_rate']:.2f} | {c['off_road_rate']:.2f} |"
                  for g, c in ev["groups"].items()]
        lines += ["", "Per task:", "", "| task | group | success | route completion | reward | ended |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {t['task']} | {t['group']} | {t['success_rate']:.2f} | {t['route_completion']:.2f} | "
                  f"{t['reward']:.1f} | {t.get('ended', '')} |" for t in ev.get("tasks", [])]
        lines.append("")
    lines += ["## Use and reproduce", "", "```bash",
              f"adaptdrive evaluate --checkpoint zoo:{name} --episodes 1",
              f"adaptdrive record   --checkpoint zoo:{name} --task {_first_unseen(card)} --out ep.gif",
              f"adaptdrive adapt    --checkpoint zoo:{name} --set adapt.groups=[unseen]",
              f"python benchmarks/zoo.py measure {name}      # re-measure this card's numbers",
              f"python benchmarks/zoo.py reproduce {name}    # print the training command (--run: run it)",
              "```", ""]
    return "\n".join(lines)


def _model_text(cfg: Mapping[str, Any]) -> str:
    """'MLP 256x256 (tanh), initial action noise exp(-1.5)' or the CNN's layers."""
    model = cfg.get("model") or {}
    if (cfg.get("env") or {}).get("observation") == "state":
        net = f"MLP {'x'.join(str(w) for w in model.get('mlp_hidden', []))} (tanh)"
    else:
        net = f"CNN channels {model.get('channels')}, hidden {model.get('hidden')}"
    return f"{net}, initial log std {model.get('init_log_std')}"


def _first_unseen(card: Mapping[str, Any]) -> str:
    tasks = [t["task"] for t in (card.get("evaluation") or {}).get("tasks", []) if t.get("group") == "unseen"]
    return tasks[0] if tasks else "TASK"


# ---------------------------------------------------------------------------- making agents
def _recorded_command(command: str | None) -> str | None:
    """The command line inside run.json's ``"PHASE (adaptdrive ...)"`` (the text as is otherwise)."""
    if command and command.endswith(")") and " (" in command:
        return command.split(" (", 1)[1][:-1]
    return command


def card_from_run(run_dir: str | Path, phase: str, seed: int, name: str, *, summary: str = "",
                  wall_note: str = "machine load not recorded") -> tuple[dict[str, Any], dict[str, Any]]:
    """A card (without its measured ``evaluation``) and the slimmed checkpoint of a finished training run.

    Read from the run directory: the checkpoint ``checkpoints/<phase>-seed<seed>.pt`` (config, env
    steps, iterations, wall time of the training iterations), ``run.json`` (command, commit, date,
    machine, versions) and ``metrics.jsonl`` (the evaluations during training: their time and the
    last one's result).

    Raises:
        UserError: no such checkpoint, or the run has not finished (its last checkpoint is not final).
    """
    import datetime as dt

    from adaptdrive.rundir import RunDir, load_checkpoint_file

    run = RunDir.open(run_dir, tensorboard=False) if Path(run_dir, "run.json").exists() else None
    if run is None:
        raise UserError(f"{run_dir} is not an adaptdrive run directory (no run.json)")
    info = run.info()
    if not info.get("finished"):
        raise UserError(f"run {run_dir} has not finished: its checkpoint may not be the final one")
    path = run.checkpoint_path(phase, seed)
    state = load_checkpoint_file(path)
    if state.get("phase") != phase:
        raise UserError(f"{path} is a {state.get('phase')!r} checkpoint, not {phase!r}")
    evals = [r for r in run.rows() if r.get("kind") == "eval-summary" and r.get("phase") == phase
             and r.get("seed") == seed and r.get("iteration", 0) <= state["iteration"]]
    own = [r for r in evals if bool(r.get("adapted")) == (phase == "meta-train")]
    start = dt.datetime.strptime(info["date"], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=dt.timezone.utc)
    elapsed = path.stat().st_mtime - start.timestamp()
    machine = info.get("machine") or {}
    training = {
        "command": _recorded_command(info.get("command")), "git_commit": info.get("git_commit"),
        "date": info.get("date"), "seed": seed, "versions": info.get("versions"), "machine": machine,
        "machine_summary": f"{machine.get('cpu_count')} cores, {machine.get('platform')}",
        "env_steps": state["env_steps"], "iterations": state["iteration"], "wall_s": round(float(state["wall_s"]), 1),
        "eval_s": round(sum(float(r.get("eval_s") or 0.0) for r in evals), 1),
        "elapsed_s": round(elapsed, 1), "wall_note": wall_note,
        "final_eval": ({k: own[-1].get(k) for k in ("iteration", "env_steps", "success_rate", "route_completion",
                                                    "episodes")} if own else None),
        "run_dir": str(Path(state["config"]["run"]["root"]) / Path(run_dir).name)}
    card = {"card_version": CARD_VERSION, "name": name, "method": METHOD_OF_PHASE[phase], "phase": phase,
            "summary": summary, "config": state["config"], "training": training}
    return card, slim_state(state)


def write_agent(name: str, card: dict[str, Any], state: Mapping[str, Any]) -> Path:
    """Write agent ``name`` (checkpoint, card.json with the checkpoint's hash and size, README.md) into the zoo.

    Returns:
        The agent's folder.
    """
    import io

    import torch

    from adaptdrive.rundir import atomic_write_bytes

    folder = zoo_dir() / name
    buf = io.BytesIO()
    torch.save(dict(state), buf)
    atomic_write_bytes(folder / CHECKPOINT, buf.getvalue())
    card["checkpoint"] = {"file": CHECKPOINT, "bytes": (folder / CHECKPOINT).stat().st_size,
                          "sha256": file_sha256(folder / CHECKPOINT),
                          "note": "an ordinary adaptdrive checkpoint whose Adam moments were dropped "
                                  "(acting and adapting never read them; resuming training would restart them)"}
    write_card(name, card)
    return folder


def write_card(name: str, card: Mapping[str, Any]) -> None:
    """Write card.json and README.md of agent ``name``."""
    from adaptdrive.rundir import atomic_write_bytes

    folder = zoo_dir() / name
    atomic_write_bytes(folder / CARD, (json.dumps(card, indent=1) + "\n").encode())
    atomic_write_bytes(folder / "README.md", card_markdown(card).encode())
