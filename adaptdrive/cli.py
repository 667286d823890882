"""The ``adaptdrive`` command.

Every command takes ``--config FILE.yaml`` and ``--set key.sub=value`` (repeatable); ``adaptdrive
config`` lists every key with its doc and default. User errors print one clear message and exit
with code 2; an interrupted run is continued with ``--resume RUN_DIR``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable

from adaptdrive.errors import UserError

#: Config key prefixes shown in each command's --help.
HELP_KEYS = {
    "meta-train": ("tasks", "seed", "device", "env.", "sampler.", "model.", "inner.", "meta.", "run."),
    "pretrain": ("tasks", "seed", "device", "env.", "sampler.", "model.", "inner.", "pretrain.", "run."),
    "adapt": ("tasks", "seed", "device", "env.", "sampler.", "inner.", "adapt.", "run."),
    "compare": ("tasks", "seeds", "device", "env.", "sampler.", "model.", "inner.", "meta.", "pretrain.", "adapt.", "run."),
    "evaluate": ("tasks", "seed", "env.", "sampler."),
    "record": ("tasks", "seed", "env."),
    "demo": ("tasks", "seeds", "demo.", "adapt.", "inner."),
}


def _config_epilog(command: str) -> str:
    from adaptdrive.config import ExperimentConfig
    from adaptdrive.schema import describe

    prefixes = HELP_KEYS.get(command, ())
    rows = [r for r in describe(ExperimentConfig) if r[0].startswith(prefixes)]
    lines = ["config keys (set with --set KEY=VALUE or in --config FILE):"]
    for key, doc, default in rows:
        lines.append(f"  {key} = {default!r}\n      {doc}")
    return "\n".join(lines)


def _add_common(p: argparse.ArgumentParser, resume: bool = False) -> None:
    p.add_argument("--config", metavar="FILE.yaml", default=None, help="experiment config file (default: none, built-in defaults)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override one config key, e.g. --set meta.beta=1e-3 (repeatable; default: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or messages (default: off; bars are off when not on a terminal)")
    p.add_argument("--sampler", choices=["inline", "process", "ray"], default=None,
                   help="rollout sampler, same as --set sampler.kind=... (default: the config's, process)")
    p.add_argument("--ray-address", default=None, metavar="auto|HOST:PORT",
                   help="join this Ray cluster (implies --sampler ray; default: none, a local Ray instance "
                        "when --sampler ray)")
    if resume:
        p.add_argument("--resume", metavar="RUN_DIR", default=None,
                       help="continue an interrupted run from its last checkpoint (default: start a new run)")


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(prog="adaptdrive", description="Meta-RL for adaptive autonomous driving.",
                                     formatter_class=fmt)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def cmd(name: str, help_text: str, resume: bool = False) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=fmt,
                           epilog=_config_epilog(name) if name in HELP_KEYS else None)
        _add_common(p, resume)
        return p

    cmd("meta-train", "MAML meta-training (eq. 5-9) on the seen tasks; writes a checkpoint.", resume=True)
    cmd("pretrain", "Pre-RL: the same actor-critic trained across the seen tasks (needs pretrain.env_step_budget).", resume=True)
    p = cmd("adapt", "Test-time adaptation of a checkpoint (or of a random init) on a task group; adaptation curves.")
    p.add_argument("--checkpoint", default=None, help="meta-train or pretrain checkpoint, or zoo:NAME for a shipped agent "
                                                      "(adaptdrive zoo list; default: random init = Rand-RL); its "
                                                      "networks, observation and discount (inner.gamma, unless --set) are used")
    cmd("compare", "Meta-train + pretrain + random on the same budget, adapt all three on unseen and seen tasks, report.", resume=True)
    p = cmd("evaluate", "No learning: success rate, reward and infractions of a checkpoint per task.")
    p.add_argument("--checkpoint", default=None, help="checkpoint to evaluate, or zoo:NAME (default: random init)")
    p.add_argument("--episodes", type=int, default=3, help="episodes per task (default: 3)")
    p.add_argument("--group", choices=["seen", "unseen", "validation", "sampled", "heldout", "all"], default="all",
                   help="task group (default: all = seen and unseen)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean (default: mean)")
    p = cmd("record", "Record an episode as an animated GIF (or MP4) of the top-down view with reward terms overlaid.")
    p.add_argument("--checkpoint", default=None, help="checkpoint to drive with, or zoo:NAME (default: random init)")
    p.add_argument("--task", default=None, help="task name (default: the first unseen task)")
    p.add_argument("--out", default="episode.gif", help="output file, .gif or .mp4 (default: episode.gif)")
    p.add_argument("--max-steps", type=int, default=300, help="stop after this many steps (default: 300)")
    p = sub.add_parser("report", help="Rebuild figures, tables and report.md from a run directory.",
                       description="Rebuild figures, tables and report.md from a run directory.")
    p.add_argument("run_dir", help="run directory")
    p.add_argument("--out", default=None, help="output folder (default: RUN_DIR/report)")
    cmd("demo", "A shipped agent on a condition it never trained on: GIF before, test-time adaptation of Meta-RL, "
                "Pre-RL and Rand-RL, GIF after, report (adaptdrive/configs/demo.yaml).")
    _add_zoo_parser(sub)

    t = sub.add_parser("tasks", help="Task suites: list, show, validate, sample, check.")
    tsub = t.add_subparsers(dest="tasks_command", metavar="ACTION", required=True)
    tsub.add_parser("list", help="built-in suites with their task counts")
    s = tsub.add_parser("show", help="print a suite or task file as YAML")
    s.add_argument("suite", help="suite name or task file")
    s = tsub.add_parser("validate", help="check a task file; exit 2 with the error if it is invalid")
    s.add_argument("file", help="task file")
    s = tsub.add_parser("sample", help="draw a task set from ranges under a seed (a sampling spec YAML)")
    s.add_argument("spec", help="sampling spec: {name, seed, base, seen: {count, ranges}, unseen: {count, ranges}}")
    s.add_argument("--seen", type=int, default=None, help="override seen.count (default: the spec's)")
    s.add_argument("--unseen", type=int, default=None, help="override unseen.count (default: the spec's)")
    s.add_argument("--seed", type=int, default=None, help="override the spec's seed (default: the spec's)")
    s.add_argument("-o", "--out", default=None, help="write the task set here (default: print it)")
    _add_check_parser(tsub)
    sub.add_parser("config", help="list every config key with its doc and default")
    return parser


def _add_zoo_parser(sub: Any) -> None:
    z = sub.add_parser("zoo", help="Trained agents shipped with adaptdrive: list, show (use with --checkpoint zoo:NAME).")
    zsub = z.add_subparsers(dest="zoo_command", metavar="ACTION", required=True)
    zsub.add_parser("list", help="the agents with their measured success per group")
    s = zsub.add_parser("show", help="an agent's model card")
    s.add_argument("name", help="agent name (from adaptdrive zoo list)")


def _add_check_parser(tsub: Any) -> None:
    s = tsub.add_parser(
        "check", help="drive the IDM reference driver on every task: is each task feasible within its horizon?",
        description="Drive MetaDrive's scripted IDM driver on every task of a suite (one engine per worker "
                    "process) and print per task: success rate, route completion, how episodes ended "
                    "(arrived / collision / off_road / truncated) and episode length against the horizon.")
    s.add_argument("suite", help="suite name or task file (metadrive backend)")
    s.add_argument("--episodes", type=int, default=5, help="episodes per task (default: 5)")
    s.add_argument("--workers", type=int, default=0, help="worker processes (default: 0 = one per core)")
    s.add_argument("--tasks", nargs="+", default=None, metavar="NAME", help="only these tasks (default: all)")
    s.add_argument("--groups", nargs="+", default=None, choices=["seen", "unseen", "validation", "sampled", "heldout"],
                   help="only these groups (default: all)")
    s.add_argument("--observation", choices=["topdown", "state"], default="topdown",
                   help="the workers' observation; the IDM driver does not read it, state simulates faster "
                        "(default: topdown)")
    s.add_argument("--retry-speed", type=float, default=None, metavar="KMH",
                   help="drive an episode the IDM driver did not finish again at this target speed (its default "
                        "is 30 km/h); a retried success counts as feasible (default: no retry)")
    s.add_argument("--draws", type=int, default=100,
                   help="episodes per family group, each on its own drawn map (default: 100)")
    s.add_argument("--eval-draws", type=int, default=None, metavar="N",
                   help="instead of fresh draws, drive each selected group's N evaluation scenarios: the maps and "
                        "conditions every learner is evaluated on (run.eval_group_episodes N; "
                        "experiment.group_scenarios), once each, so a learner's failures can be set against the "
                        "reference driver's on the same maps (default: off)")
    s.add_argument("--seed", type=int, default=0, help="reset seed of each task's first episode (default: 0)")
    s.add_argument("--json", default=None, metavar="PATH", help="also write the per-task table here (default: none)")


# ---------------------------------------------------------------------------- commands
def _load_cfg(args: argparse.Namespace, base: dict | None = None) -> Any:
    from adaptdrive.config import load_config

    overrides = list(args.overrides)
    if getattr(args, "ray_address", None):
        overrides += ["sampler.kind=ray", f"sampler.ray_address={args.ray_address}"]
    if getattr(args, "sampler", None):
        overrides.append(f"sampler.kind={args.sampler}")
    return load_config(args.config, overrides, base=base)


def _open(args: argparse.Namespace, command: str, base: dict | None = None) -> Any:
    from adaptdrive.experiment import open_experiment

    cfg = _load_cfg(args, base)
    return open_experiment(cfg, command, resume=getattr(args, "resume", None), quiet=args.quiet)


def cmd_train(args: argparse.Namespace) -> int:
    exp = _open(args, args.command)
    try:
        phase = args.command
        budget = exp.cfg.pretrain.env_step_budget if phase == "pretrain" else 0
        exp.train(phase, exp.cfg.seed, budget_steps=budget)
        exp.run.update_info(finished=True)
        print(f"checkpoint: {exp.run.checkpoint_path(phase, exp.cfg.seed)}")
    finally:
        exp.close()
    return 0


def cmd_compare(args: argparse.Namespace, base: dict | None = None, command: str = "compare") -> int:
    _run_compare(args, base, command)
    return 0


def _run_compare(args: argparse.Namespace, base: dict | None, command: str) -> Path:
    """Run the compare protocol, print where its outputs are; returns the run directory."""
    import time

    t0 = time.perf_counter()
    exp = _open(args, command, base)
    try:
        report = exp.compare()
    finally:
        exp.close()
    folder = report.parent
    print(f"run directory: {exp.run.path}")
    print(f"report:        {report}")
    for png in sorted(folder.glob("*.png")):
        print(f"figure:        {png}")
    print(f"wall time:     {time.perf_counter() - t0:.0f} s")
    return exp.run.path


def cmd_demo(args: argparse.Namespace) -> int:
    import time

    import yaml

    from adaptdrive.demo import run_demo

    demo = Path(__file__).parent / "configs" / "demo.yaml"
    t0 = time.perf_counter()
    path = run_demo(_load_cfg(args, yaml.safe_load(demo.read_text())), quiet=args.quiet)
    folder = path.parent
    print(f"run directory: {folder.parent}")
    print(f"demo report:   {path}")
    print(f"full report:   {folder / 'report.md'}")
    print(f"before/after:  {folder / 'before_after.gif'}")
    print(f"total:         {time.perf_counter() - t0:.0f} s")
    return 0


def cmd_zoo(args: argparse.Namespace) -> int:
    from adaptdrive import zoo

    if args.zoo_command == "list":
        print(zoo.format_list())
    else:
        print(zoo.card_markdown(zoo.load_card(args.name)), end="")
    return 0


def _init_from_args(args: argparse.Namespace, command: str) -> tuple[Any, dict, dict, str]:
    from adaptdrive.experiment import checkpoint_config, load_init, open_experiment, override_keys

    cfg = _load_cfg(args)
    if command == "adapt" and cfg.adapt.select is not None:
        from adaptdrive.errors import ConfigError

        raise ConfigError("adapt.select", "{...}", "the selection stage runs inside compare; adaptdrive adapt reads a "
                          "finished one with adapt.selection=PATH (set adapt.select=null)")
    state = None
    if args.checkpoint:
        cfg, state = checkpoint_config(args.checkpoint, cfg, override_keys(args.overrides))
    exp = open_experiment(cfg, command, quiet=args.quiet)
    theta, phi, method = load_init(state, exp.networks(cfg.seed), cfg.seed)
    return exp, theta, phi, method


def cmd_adapt(args: argparse.Namespace) -> int:
    exp, theta, phi, method = _init_from_args(args, "adapt")
    try:
        opt = None
        if args.checkpoint and exp.adapt_rule(method).optimizer_state == "checkpoint":
            from adaptdrive.experiment import checkpoint_opt_state
            from adaptdrive.rundir import load_checkpoint_file

            opt = {method: checkpoint_opt_state(load_checkpoint_file(args.checkpoint))}
        exp.adapt({method: (theta, phi)}, exp.cfg.seed, opt_states=opt)
        report = exp.finish([method])
    finally:
        exp.close()
    print(f"run directory: {exp.run.path}\nreport:        {report}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from adaptdrive.experiment import evaluate

    if args.episodes < 1:
        raise UserError(f"--episodes = {args.episodes}: must be >= 1")
    exp, theta, phi, _ = _init_from_args(args, "evaluate")
    try:
        groups = ["seen", "unseen"] if args.group == "all" else [args.group]
        if not exp.taskset.group(groups[0]):
            raise UserError(f"--group {args.group}: task set {exp.taskset.name!r} has no {args.group} tasks")
        tasks = [(g, t) for g in groups for t in exp.taskset.group(g)]
        rows = evaluate(exp, theta, phi, tasks, args.episodes, exp.cfg.seed, deterministic=not args.stochastic)
        exp.run.update_info(finished=True)
    finally:
        exp.close()
    print(f"{'task':28s} {'group':7s} {'success':>8s} {'reward':>8s} {'collide':>8s} {'offroad':>8s} {'route':>6s}")
    for r in rows:
        print(f"{r['task']:28s} {r['group']:7s} {r['success_rate']:8.2f} {r['reward']:8.1f} "
              f"{r['collision_rate']:8.2f} {r['off_road_rate']:8.2f} {r['route_completion']:6.2f}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from adaptdrive.record import record_episode

    exp, theta, phi, _ = _init_from_args(args, "record")
    try:
        if args.task:
            task, _ = exp.taskset.get(args.task)
        else:
            task = exp.taskset.unseen[0]
        out = record_episode(exp.cfg, exp.cfg.model, theta, task, Path(args.out), max_steps=args.max_steps,
                             seed=exp.cfg.seed)
        exp.run.update_info(finished=True)
    finally:
        exp.close()
    print(f"recorded {out}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from adaptdrive.report import build_report

    if not Path(args.run_dir).is_dir():
        raise UserError(f"run directory {args.run_dir} does not exist")
    path = build_report(Path(args.run_dir), Path(args.out) if args.out else None)
    print(f"report: {path}")
    return 0


def cmd_tasks(args: argparse.Namespace) -> int:
    import yaml

    from adaptdrive.tasks import TaskSet, builtin_suites, load_taskset, sample_taskset

    if args.tasks_command == "list":
        print(f"{'suite':12s} {'backend':10s} {'seen':>5s} {'unseen':>6s}  description")
        for name in builtin_suites():
            ts = load_taskset(name)
            print(f"{name:12s} {ts.backend:10s} {len(ts.seen):5d} {len(ts.unseen):6d}  {ts.description[:70]}")
    elif args.tasks_command == "show":
        print(load_taskset(args.suite).to_yaml(), end="")
    elif args.tasks_command == "validate":
        ts = TaskSet.from_yaml(args.file)
        print(f"{args.file}: valid ({len(ts.seen)} seen, {len(ts.unseen)} unseen tasks{_extra_groups(ts)})")
    elif args.tasks_command == "check":
        return _tasks_check(args)
    elif args.tasks_command == "sample":
        p = Path(args.spec)
        if not p.exists():
            raise UserError(f"sampling spec {p} does not exist")
        spec = yaml.safe_load(p.read_text())
        if isinstance(spec, dict):
            for grp in ("seen", "unseen"):
                count = getattr(args, grp)
                if count is not None and isinstance(spec.get(grp), dict):
                    spec[grp]["count"] = count
            if args.seed is not None:
                spec["seed"] = args.seed
        ts = sample_taskset(spec, file=str(p))
        text = ts.to_yaml(args.out)
        if args.out:
            print(f"wrote {args.out}: {len(ts.seen)} seen, {len(ts.unseen)} unseen tasks{_extra_groups(ts)}")
        else:
            print(text, end="")
    return 0


def _extra_groups(ts: Any) -> str:
    """", 4 validation, 4 sampled": the optional groups a task set has (and its families), for the one-line summaries."""
    text = "".join(f", {len(ts.group(g))} {g}" for g in ("validation", "sampled", "heldout") if ts.group(g))
    families = [f"{g}: {fam['count']} conditions" + (f" on map seeds {fam['pool']['seeds']}" if fam.get("pool") else "")
                for g, fam in ts.families.items()]
    return text + (f"; families {'; '.join(families)}" if families else "")


def _tasks_check(args: argparse.Namespace) -> int:
    import time

    from adaptdrive import taskcheck
    from adaptdrive.errors import ConfigError
    from adaptdrive.sampling.workers import available_cpus
    from adaptdrive.tasks import load_taskset

    if args.episodes < 1:
        raise UserError(f"--episodes = {args.episodes}: must be >= 1")
    if args.workers < 0:
        raise UserError(f"--workers = {args.workers}: must be >= 0 (0: one per core)")
    try:
        ts = load_taskset(args.suite)
    except ConfigError as err:
        if err.path != "tasks":
            raise
        raise ConfigError("suite", args.suite, err.allowed) from None
    if args.draws < 1:
        raise UserError(f"--draws = {args.draws}: must be >= 1")
    if args.eval_draws is not None and args.eval_draws < 1:
        raise UserError(f"--eval-draws = {args.eval_draws}: must be >= 1")
    if args.eval_draws is not None and args.tasks:
        raise UserError("--eval-draws checks whole groups (their evaluation scenarios); give --groups, not --tasks")
    if args.retry_speed is not None and not 0 < args.retry_speed <= 120:
        raise UserError(f"--retry-speed = {args.retry_speed}: must be a target speed in (0, 120] km/h")
    taskcheck.require_reference_driver(ts, args.suite)
    tasks, families = _check_selection(ts, args, taskcheck)
    draws = args.eval_draws or args.draws
    jobs = len(tasks) * args.episodes + len(families) * draws
    workers = min(args.workers or available_cpus(), jobs)

    def progress(done: int, total: int, task: Any, ep: dict) -> None:
        where = f" map {ep['map_seed']} {ep.get('blocks') or ''}" if "map_seed" in ep else ""
        print(f"  [{done}/{total}] {task.name}{where}: {ep['end']} (route {ep['route_completion']:.2f}, "
              f"{ep['length']} steps)", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    from adaptdrive.envs.base import EnvConfig

    rows = taskcheck.check_suite(tasks, families, episodes=args.episodes, draws=draws, workers=workers,
                                 env_cfg=EnvConfig(backend="metadrive", observation=args.observation),
                                 seed=args.seed, progress=progress,
                                 speeds=(None, args.retry_speed) if args.retry_speed else (None,))
    wall = time.perf_counter() - t0
    print(taskcheck.format_table(rows))
    what = (f"{draws} evaluation scenario(s) per group" if args.eval_draws
            else f"{args.episodes} episode(s) per task, {draws} draw(s) per family")
    print(f"{what}, {workers} worker(s), {wall:.0f} s")
    if args.json:
        import datetime

        meta = {"command": " ".join(["adaptdrive", *sys.argv[1:]]),
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "episodes": args.episodes, "draws": draws, "eval_draws": args.eval_draws, "seed": args.seed,
                "workers": workers,
                "observation": args.observation, "retry_speed_kmh": args.retry_speed, "wall_s": round(wall, 1)}
        taskcheck.write_json(args.json, ts.name, rows, meta)
        print(f"wrote {args.json}")
    return 0


def _check_selection(ts: Any, args: argparse.Namespace, taskcheck: Any) -> tuple[list, dict]:
    """What ``tasks check`` drives: ``(group, task)`` pairs checked one by one, and the family groups.

    Named tasks (``--tasks``) are checked one by one, even those of a family; otherwise a family
    group is checked as one population of ``--draws`` episodes. With ``--eval-draws N`` every
    selected group is checked as the population of its N evaluation scenarios
    (:func:`adaptdrive.experiment.group_scenarios`: distinct maps, the same for every learner),
    one episode each.
    """
    from adaptdrive.tasks import GROUPS

    groups = args.groups or GROUPS
    if args.eval_draws:
        from adaptdrive.experiment import group_scenarios

        return [], {g: group_scenarios(ts, g, args.eval_draws)[0] for g in GROUPS if g in groups and ts.group(g)}
    if args.tasks:
        return [(g, t) for g, t in taskcheck.select_tasks(ts, args.tasks) if g in groups], {}
    tasks = [(g, t) for g, t in ts.all_tasks() if g in groups and g not in ts.families]
    return tasks, {g: ts.group(g) for g in ts.families if g in groups}


def cmd_config(args: argparse.Namespace) -> int:
    print(_config_epilog("compare").replace("config keys", "all config keys", 1))
    return 0


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "meta-train": cmd_train, "pretrain": cmd_train, "adapt": cmd_adapt, "compare": cmd_compare,
    "evaluate": cmd_evaluate, "record": cmd_record, "report": cmd_report, "demo": cmd_demo,
    "tasks": cmd_tasks, "config": cmd_config, "zoo": cmd_zoo,
}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``adaptdrive`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except UserError as err:
        print(f"adaptdrive: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("adaptdrive: interrupted; continue the run with --resume RUN_DIR", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
