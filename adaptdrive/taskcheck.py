"""Feasibility of a task set: the reference driver on every task (``adaptdrive tasks check``).

A task is only a fair test of adaptation if it can be driven within its horizon. The reference
driver is MetaDrive's scripted IDM policy (lane keeping, car following, no learning;
:meth:`adaptdrive.envs.metadrive.MetaDriveEnv.expert_action`); :func:`check_tasks` drives it for
a few episodes on every task and :func:`summarise` reports, per task, the success rate, the mean
route completion, how the episodes ended (``arrived``, ``collision``, ``off_road``, ``truncated``
at the horizon) and the episode lengths against the horizon.

MetaDrive allows one engine per process: the episodes run in ``workers`` child processes
(``spawn``), each building one env and taking ``(task, episode)`` jobs from a shared queue in
task order. Episode ``i`` of every task resets with seed ``seed + i`` (the seed drives the expert
and the view effects; map and traffic follow from the task), so the results do not depend on
which worker ran an episode, nor on how many workers there are.

**Families.** A group given as a family (hundreds of conditions, each drawing its map per
episode from the group's pool) is checked as one population: ``draws`` episodes, the i-th on
condition ``i mod count`` with reset seed ``seed + i`` (so every draw has its own map), and one row
for the family: the feasible fraction (the share of draws the IDM driver finishes within the
episode's horizon), how the others ended, and the drawn maps. The policy for a training draw the
IDM driver cannot finish is *kept* (docs/tasks.md, "Feasibility"): each shipped family is at least
:data:`FEASIBLE_SUCCESS` feasible, and held-out draws are never filtered, by the reference driver
or by a learner.

Only the ``metadrive`` backend has a reference driver; other task sets are refused.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
import time
import traceback
from pathlib import Path
from typing import Any, Sequence

from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import ConfigError, WorkerError
from adaptdrive.tasks import DrivingTask, TaskSet

#: How an episode can end, in the order a row lists them.
END_KINDS = ("arrived", "collision", "off_road", "truncated")
#: A task is feasible when the reference driver succeeds in at least this share of its episodes.
FEASIBLE_SUCCESS = 0.9
#: Seconds without any finished episode after which the check gives up on its workers.
STALL_TIMEOUT_S = 600.0

_START_METHOD = "spawn"


# ------------------------------------------------------------------------------------ inputs
def require_reference_driver(taskset: TaskSet, argument: str) -> None:
    """Refuse task sets whose backend has no reference driver.

    Args:
        taskset: the task set to check.
        argument: how the user named it (for the message).

    Raises:
        ConfigError: the backend is not ``metadrive``.
    """
    if taskset.backend != "metadrive":
        raise ConfigError("suite", argument,
                          f"the reference driver needs the metadrive backend; this task set's backend is "
                          f"{taskset.backend!r} (it has no scripted expert)")


def select_tasks(taskset: TaskSet, names: Sequence[str] | None = None) -> list[tuple[str, DrivingTask]]:
    """``(group, task)`` of every task (seen, unseen, validation), or of the named ones in the suite's order.

    Raises:
        ConfigError: a name that is not a task of the set (the message lists the allowed names).
    """
    everything = taskset.all_tasks()
    if not names:
        return everything
    known = {t.name for _, t in everything}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError("--tasks", unknown[0], "must be task names of the set: " + ", ".join(sorted(known)))
    wanted = set(names)
    return [(g, t) for g, t in everything if t.name in wanted]


def validate_plans(tasks: Sequence[tuple[str, DrivingTask]], env_cfg: EnvConfig) -> None:
    """Refuse, before any simulator starts, a task the metadrive backend cannot run."""
    from adaptdrive.envs.metadrive import plan_task

    for _, task in tasks:
        try:
            plan_task(task, env_cfg)
        except ConfigError as err:
            raise ConfigError(f"task {task.name!r}: {err.path}", err.value, err.allowed, message=err.message) from None


# ------------------------------------------------------------------------------------ episodes
def episode_end(info: dict[str, Any], terminated: bool) -> str:
    """How an episode ended, one of :data:`END_KINDS`, from its last step's ``info``."""
    if not terminated:
        return "truncated"
    if info.get("success"):
        return "arrived"
    if info.get("collision"):
        return "collision"
    if info.get("off_road"):
        return "off_road"
    return "truncated"


def drive_episode(env: Any, seed: int, speeds: Sequence[float | None] = (None,)) -> dict[str, Any]:
    """One episode of the env's current task driven by the IDM expert, again slower where it fails.

    Args:
        env: a MetaDrive env on its task.
        seed: the reset seed (the same scenario at every try).
        speeds: the expert's target speeds in km/h, tried in order until one finishes (None:
            MetaDrive's default, 30 km/h).

    Returns:
        ``end`` (one of :data:`END_KINDS`), ``success``, ``route_completion``, ``length`` and
        ``seed`` of the last try, ``idm_speed`` (its target speed) and ``first_end`` (how the
        first try ended); and where the env reports them, the drawn ``map_seed`` and ``blocks``,
        the ``route_length_m`` and the episode's ``horizon``.
    """
    first_end = None
    for speed in speeds:
        env.expert_speed_kmh = speed
        ep = _drive_once(env, seed)
        first_end = first_end or ep["end"]
        if ep["success"]:
            break
    env.expert_speed_kmh = None
    return {**ep, "idm_speed": speed, "first_end": first_end}


def _drive_once(env: Any, seed: int) -> dict[str, Any]:
    """One episode of the IDM expert at the env's ``expert_speed_kmh``."""
    _, first = env.reset(seed=seed)
    drawn = {k: first[k] for k in ("map_seed", "route_length_m", "horizon") if k in first}
    state = getattr(env, "sim_state", None)
    if callable(state):
        drawn["blocks"] = state().get("blocks")
    while True:
        _, _, terminated, truncated, info = env.step(env.expert_action())
        if terminated or truncated:
            return {"end": episode_end(info, terminated), "success": bool(info["success"]),
                    "route_completion": float(info["route_completion"]), "length": int(info["episode_length"]),
                    "seed": int(seed), **drawn}


def _worker_main(index: int, env_cfg: EnvConfig, tasks: list[DrivingTask], jobs: Any, results: Any,
                 speeds: Sequence[float | None] = (None,)) -> None:
    """Child process: one env; drive each ``(task index, episode seed)`` job until ``None``."""
    import warnings

    warnings.filterwarnings("ignore")
    from adaptdrive.envs.base import make_env

    env = None
    try:
        env = make_env(env_cfg, index)
        current = None
        while (job := jobs.get()) is not None:
            ti, seed = job
            if ti != current:
                env.set_task(tasks[ti])
                current = ti
            results.put(("ok", ti, drive_episode(env, seed, speeds)))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises
        results.put(("error", index, f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        if env is not None:
            env.close()


def _collect(procs: list[Any], results: Any, expected: int, progress: Any) -> list[tuple[int, dict]]:
    """Gather ``expected`` episode results; raise when a worker fails, dies or stalls."""
    done: list[tuple[int, dict]] = []
    last = time.monotonic()
    while len(done) < expected:
        try:
            msg = results.get(timeout=5.0)
        except queue.Empty:
            dead = [p for p in procs if p.exitcode not in (None, 0)]
            if dead:
                raise WorkerError(f"a reference-driver worker died (exit code {dead[0].exitcode})") from None
            if time.monotonic() - last > STALL_TIMEOUT_S:
                raise WorkerError(f"no episode finished for {STALL_TIMEOUT_S:.0f} s; workers stalled") from None
            continue
        if msg[0] == "error":
            raise WorkerError(f"reference-driver worker {msg[1]} failed: {msg[2]}")
        done.append((msg[1], msg[2]))
        last = time.monotonic()
        if progress is not None:
            progress(len(done), expected, msg[1], msg[2])
    return done


def check_tasks(tasks: Sequence[tuple[str, DrivingTask]], episodes: int = 5, workers: int = 1,
                env_cfg: EnvConfig | None = None, seed: int = 0, progress: Any = None) -> list[dict[str, Any]]:
    """Drive the IDM expert ``episodes`` times on every task, in ``workers`` processes.

    Args:
        tasks: ``(group, task)`` pairs (see :func:`select_tasks`).
        episodes: episodes per task (reset seeds ``seed``, ``seed + 1``, ...).
        workers: child processes, each with one MetaDrive env (capped at the number of episodes).
        env_cfg: env config of the workers (default: the metadrive defaults).
        seed: reset seed of each task's first episode.
        progress: called as ``progress(done, total, task, episode)`` after each finished episode.

    Returns:
        One row per task, in the order given (see :func:`summarise`).

    Raises:
        ConfigError: a task the metadrive backend cannot run (before any simulator starts).
        WorkerError: a worker failed, died or stalled.
    """
    return check_suite(tasks, {}, episodes=episodes, workers=workers, env_cfg=env_cfg, seed=seed, progress=progress)


def family_draws(tasks: Sequence[DrivingTask], draws: int, seed: int = 0) -> list[tuple[int, int]]:
    """``(condition index, reset seed)`` of a family's ``draws`` checked episodes: condition ``i mod count``, seed ``seed + i``."""
    return [(i % len(tasks), seed + i) for i in range(draws)]


def check_suite(tasks: Sequence[tuple[str, DrivingTask]], families: dict[str, Sequence[DrivingTask]], *,
                episodes: int = 5, draws: int = 100, workers: int = 1, env_cfg: EnvConfig | None = None,
                seed: int = 0, progress: Any = None, speeds: Sequence[float | None] = (None,)) -> list[dict[str, Any]]:
    """:func:`check_tasks` on the fixed tasks and ``draws`` episodes of each family, in one pool of workers.

    Args:
        tasks: ``(group, task)`` pairs checked task by task (``episodes`` each).
        families: group -> its conditions, each family checked as one population (:func:`family_draws`).
        episodes: episodes per task of ``tasks``.
        draws: episodes per family.
        workers: child processes, each with one MetaDrive env.
        env_cfg: env config of the workers (default: the metadrive defaults).
        seed: reset seed of each task's first episode, and of each family's first draw.
        progress: called as ``progress(done, total, task, episode)`` after each finished episode.
        speeds: the IDM driver's target speeds, tried in order on each episode until one finishes
            (:func:`drive_episode`; the default is MetaDrive's 30 km/h alone).

    Returns:
        One row per task (:func:`summarise`), then one per family (:func:`summarise_family`).
    """
    env_cfg = env_cfg or EnvConfig(backend="metadrive")
    validate_plans(list(tasks) + [(g, fam[0]) for g, fam in families.items()], env_cfg)
    job_tasks = [t for _, t in tasks]
    jobs: list[tuple[int, int]] = [(ti, seed + k) for ti in range(len(tasks)) for k in range(episodes)]
    offsets = {}
    for group, fam in families.items():
        offsets[group] = len(job_tasks)
        job_tasks.extend(fam)
        jobs.extend((offsets[group] + ci, s) for ci, s in family_draws(fam, draws, seed))
    report = None if progress is None else (lambda d, n, ti, ep: progress(d, n, job_tasks[ti], ep))
    done = _run_jobs(jobs, job_tasks, workers, env_cfg, report, tuple(speeds))
    per_task: list[list[dict]] = [[] for _ in job_tasks]
    for ti, ep in done:
        per_task[ti].append(dict(ep, task=job_tasks[ti].name))
    rows = [summarise(task, group, sorted(per_task[ti], key=lambda e: e["seed"]))
            for ti, (group, task) in enumerate(tasks)]
    for group, fam in families.items():
        eps = [ep for ci in range(len(fam)) for ep in per_task[offsets[group] + ci]]
        rows.append(summarise_family(group, fam, sorted(eps, key=lambda e: e["seed"])))
    return rows


def _run_jobs(jobs: list[tuple[int, int]], tasks: list[DrivingTask], workers: int, env_cfg: EnvConfig,
              progress: Any, speeds: tuple[float | None, ...] = (None,)) -> list[tuple[int, dict]]:
    """Drive every ``(task index, reset seed)`` job in ``workers`` child processes; ``(task index, episode)`` each."""
    ctx = mp.get_context(_START_METHOD)
    queue_in, results = ctx.Queue(), ctx.Queue()
    count = max(1, min(workers, len(jobs)))
    for job in jobs:
        queue_in.put(job)
    for _ in range(count):
        queue_in.put(None)
    procs = [ctx.Process(target=_worker_main, args=(w, env_cfg, tasks, queue_in, results, speeds), daemon=True)
             for w in range(count)]
    for p in procs:
        p.start()
    try:
        return _collect(procs, results, len(jobs), progress)
    finally:
        _stop(procs)


def _stop(procs: list[Any]) -> None:
    """Wait briefly for the workers to exit, then kill what is left (by process handle)."""
    deadline = time.monotonic() + 20.0
    for p in procs:
        p.join(max(0.1, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(5.0)


# ------------------------------------------------------------------------------------ report
def summarise_family(group: str, tasks: Sequence[DrivingTask], eps: list[dict[str, Any]]) -> dict[str, Any]:
    """A family's row: :func:`summarise` over its draws, named after the group, with the drawn maps counted.

    ``feasible_fraction`` is the share of draws the reference driver finished; the family is
    feasible when that is at least :data:`FEASIBLE_SUCCESS`. ``idm_steps_per_m`` is the most steps
    per metre of route any finished draw took (what a route-length horizon must allow for).
    """
    row = summarise(tasks[0], group, eps)
    won = [e["length"] / e["route_length_m"] for e in eps if e["success"] and e.get("route_length_m")]
    row.update(task=f"{group}-family", family=True, conditions=len(tasks), draws=len(eps),
               feasible_fraction=row["success_rate"], maps=len({(e.get("map_seed"), e.get("blocks")) for e in eps}),
               mean_horizon=round(sum(e.get("horizon", 0) for e in eps) / max(1, len(eps)), 1),
               idm_steps_per_m=round(max(won), 3) if won else None)
    return row


def summarise(task: DrivingTask, group: str, eps: list[dict[str, Any]]) -> dict[str, Any]:
    """A task's row: success rate, mean route completion, ends, lengths against the horizon."""
    n = len(eps)
    ends = {kind: sum(e["end"] == kind for e in eps) for kind in END_KINDS}
    success = sum(e["success"] for e in eps) / n
    lengths = [e["length"] for e in eps]
    won = [e["length"] for e in eps if e["success"]]
    return {"task": task.name, "group": group, "episodes": n, "success_rate": round(success, 3),
            "route_completion": round(sum(e["route_completion"] for e in eps) / n, 3),
            "min_route_completion": round(min(e["route_completion"] for e in eps), 3),
            "ends": ends, "mean_length": round(sum(lengths) / n, 1), "max_success_length": max(won) if won else None,
            "horizon": task.horizon, "feasible": success >= FEASIBLE_SUCCESS,
            "first_try_success_rate": round(sum(e.get("first_end", e["end"]) == "arrived" for e in eps) / n, 3),
            "per_episode": eps}


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as a text table with a one-line verdict."""
    head = (f"{'task':24s} {'group':6s} {'success':>7s} {'route':>5s} {'arrived':>7s} {'collide':>7s} "
            f"{'offroad':>7s} {'trunc':>5s} {'len':>6s} {'maxok':>5s} {'horizon':>7s}  feasible")
    lines = [head]
    for r in rows:
        e = r["ends"]
        maxok = "-" if r["max_success_length"] is None else str(r["max_success_length"])
        horizon = f"{r['mean_horizon']:7.0f}" if r.get("family") else f"{r['horizon']:7d}"
        lines.append(f"{r['task']:24s} {r['group']:6s} {r['success_rate']:7.2f} {r['route_completion']:5.2f} "
                     f"{e['arrived']:7d} {e['collision']:7d} {e['off_road']:7d} {e['truncated']:5d} "
                     f"{r['mean_length']:6.1f} {maxok:>5s} {horizon}  {'yes' if r['feasible'] else 'NO'}")
    tasks = [r for r in rows if not r.get("family")]
    if tasks:
        ok = sum(r["feasible"] for r in tasks)
        lines.append(f"{ok} of {len(tasks)} tasks feasible for the IDM reference driver "
                     f"(success >= {FEASIBLE_SUCCESS:.0%} of episodes within the horizon)")
    for r in rows:
        if r.get("family"):
            retried = (f"; {r['first_try_success_rate']:.1%} at the first speed"
                       if r["first_try_success_rate"] != r["feasible_fraction"] else "")
            lines.append(f"family {r['group']}: {r['feasible_fraction']:.1%} of {r['draws']} draws feasible{retried} "
                         f"({r['conditions']} conditions, {r['maps']} distinct maps; mean horizon "
                         f"{r['mean_horizon']:.0f} steps): {'feasible' if r['feasible'] else 'NOT feasible'} "
                         f"(needs >= {FEASIBLE_SUCCESS:.0%})")
    return "\n".join(lines)


def write_json(path: str | Path, suite: str, rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    """Write the per-task table (with the per-episode results) as JSON."""
    out = {"suite": suite, "driver": "metadrive-idm", **meta, "tasks": rows}
    p = Path(path)
    if p.parent != Path():
        p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2) + "\n")
