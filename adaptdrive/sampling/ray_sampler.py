"""Rollouts on Ray actors: the :class:`~adaptdrive.sampling.base.Sampler` contract on a cluster.

Each rollout worker is a Ray actor that owns one simulator engine (``make_env`` runs inside the
actor; actor ``i`` gets ``worker_index=i``, so the CARLA backend connects actor ``i`` to
``env.carla_servers[i]``). The (task, env) pairs of a collection are run in waves of
``num_workers`` exactly as :class:`~adaptdrive.sampling.inline.InlineSampler` runs them: pair
``j`` of a wave goes to actor ``j``, and each actor keeps an
:class:`~adaptdrive.sampling.inline.EnvSlot` with the same seed (``seed * 1000 + i``), so a
``RaySampler`` returns the same segments as an ``InlineSampler`` with ``num_envs == num_workers``.

Two modes:

* ``lockstep`` (default): the policy runs in the learner process. Every step, ``act`` is called
  once on the stacked observations of all busy actors, and the actions go out as one round of
  ``step`` calls (one Ray RPC per actor per step; see ``benchmarks/ray_throughput.py`` for what
  that costs).
* ``segment``: ``act`` is pickled and shipped to the actors once per collection, and each actor
  collects a whole segment locally (one RPC per segment, but the policy runs in the actors with a
  batch of one; ``act`` must be picklable and must not depend on state of the learner process).

Fault tolerance: an actor that dies (:class:`ray.exceptions.RayActorError`), raises an
unexpected error, or hangs (a step or reset longer than ``step_timeout``) is killed and replaced
by a new actor with the same ``worker_index``, and its (task, env) pair is collected again from
scratch with the same reset seeds; the other pairs keep their data. After ``max_restarts``
replacements in the lifetime of the sampler the next fault raises
:class:`~adaptdrive.errors.WorkerError`. Errors of the user's own making (an
:class:`~adaptdrive.errors.AdaptdriveError` raised in the actor, e.g. a bad config) are raised
at once, never retried.

Ray is imported lazily: nothing else in adaptdrive needs it (``pip install adaptdrive[ray]``).

Example::

    sampler = RaySampler(EnvConfig(backend="point"), num_workers=2, seed=0)   # local Ray
    segments = sampler.collect(act, tasks, steps=100, seed=7)
    sampler.close()
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any, Literal, Sequence

import numpy as np

from adaptdrive.envs.base import EnvConfig, make_env
from adaptdrive.errors import AdaptdriveError, BackendUnavailable, ConfigError, WorkerError
from adaptdrive.sampling.base import ActFn, CollectSeed, Segment, assemble, episode_record, merge_envs, pair_seeding
from adaptdrive.sampling.inline import EnvSlot
from adaptdrive.tasks import DrivingTask

log = logging.getLogger(__name__)

Mode = Literal["lockstep", "segment"]
#: One env step as an actor returns it: (obs, reward, terminated, truncated, finished episode's
#: record or None, true final obs or None, the slot's episode counter after the step).
StepResult = tuple[np.ndarray, float, bool, bool, "dict[str, Any] | None", "np.ndarray | None", int]


def _import_ray() -> Any:
    """Import ray, or explain how to get it."""
    try:
        import ray
    except ImportError:
        raise BackendUnavailable("sampler.kind = 'ray' needs the ray package: pip install 'adaptdrive[ray]' "
                                 "(or use sampler.kind: process)") from None
    return ray


class RemoteActError(AdaptdriveError):
    """The policy function shipped to an actor (segment mode) raised; it is not retried."""


class PairBuffer:
    """The steps of one (task, env) pair as they arrive; becomes a one-env :class:`Segment`."""

    def __init__(self, task: DrivingTask, task_index: int) -> None:
        self.task = task
        self.task_index = task_index
        self.cur: np.ndarray | None = None
        self.t = 0
        self.rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "term", "trunc", "extra")}
        self.finals: dict[tuple[int, int], np.ndarray] = {}
        self.episodes: list[dict[str, Any]] = []

    def record(self, action: np.ndarray, extra: dict[str, np.ndarray]) -> None:
        """The policy's output for the current observation (``action`` (1, A), extras (1, ...))."""
        self.rows["obs"].append(self.cur[None])
        self.rows["act"].append(action)
        self.rows["extra"].append(extra)

    def push(self, res: StepResult) -> None:
        """The env's answer to the last recorded action."""
        obs, r, term, trunc, rec, final, _ = res
        self.rows["rew"].append([r])
        self.rows["term"].append([term])
        self.rows["trunc"].append([trunc])
        if final is not None:
            self.finals[(self.t, 0)] = final
            if rec is not None:
                self.episodes.append(rec)
        self.cur = obs
        self.t += 1

    def segment(self) -> Segment:
        """The finished pair as a (T, 1, ...) segment."""
        r = self.rows
        return assemble(self.task, r["obs"], r["act"], r["rew"], r["term"], r["trunc"], r["extra"],
                        self.cur[None], self.finals, self.episodes)


class RolloutWorker:
    """The body of one Ray actor: one env (one simulator engine) in an :class:`EnvSlot`."""

    def __init__(self, env_cfg: EnvConfig, worker_index: int, slot_seed: int) -> None:
        self.worker_index = worker_index
        self._fault: tuple[str, int] | None = None
        self._error: AdaptdriveError | None = None
        try:
            self.slot = EnvSlot(make_env(env_cfg, worker_index), slot_seed)
        except AdaptdriveError as err:  # a user error: kept for ready(), which raises it as it is
            self._error = err

    def ready(self) -> int:
        """Process id, once the env is built; raises the user error that kept it from being built."""
        if self._error is not None:
            raise self._error
        return os.getpid()

    def begin(self, task: DrivingTask, seeding: tuple[int, int, int] | None, reset: bool,
              episodes: int) -> tuple[np.ndarray, int]:
        """Start a pair: set the slot's episode counter, seeding and task; returns (obs, counter)."""
        self.slot.episodes = episodes
        self.slot.begin(seeding)
        obs = self.slot.ensure(task, reset)
        return obs, self.slot.episodes

    def step(self, action: np.ndarray) -> StepResult:
        """One env step (with reset at an episode end, see :meth:`EnvSlot.step`)."""
        self._maybe_fail()
        obs, r, term, trunc, info, final = self.slot.step(action)
        rec = episode_record(info, self.slot.task) if final is not None else None
        return obs, r, term, trunc, rec, final, self.slot.episodes

    def run_segment(self, act: ActFn, task: DrivingTask, task_index: int, steps: int, reset: bool,
                    seeding: tuple[int, int, int] | None, episodes: int) -> tuple[Segment, int]:
        """Collect a whole one-env segment here, with ``act`` run in this actor on batches of one."""
        buf = PairBuffer(task, task_index)
        buf.cur, _ = self.begin(task, seeding, reset, episodes)
        ids = np.array([task_index])
        for _ in range(steps):
            try:
                actions, extra = act(buf.cur[None], ids)
            except Exception as err:  # the policy's own bug: the learner raises it, never retries it
                raise RemoteActError(f"act raised in Ray actor {self.worker_index}: {type(err).__name__}: {err}") from err
            buf.record(actions[0:1], {k: v[0:1] for k, v in extra.items()})
            buf.push(self.step(actions[0]))
        return buf.segment(), self.slot.episodes

    def debug_fault(self, kind: Literal["crash", "hang", "raise"], after_steps: int = 0) -> None:
        """Test hook: after ``after_steps`` more steps, exit the process, hang, or raise."""
        self._fault = (kind, after_steps)

    def _maybe_fail(self) -> None:
        if self._fault is None:
            return
        kind, left = self._fault
        if left > 0:
            self._fault = (kind, left - 1)
            return
        if kind == "crash":
            os._exit(1)
        if kind == "hang":
            time.sleep(10**6)
        raise RuntimeError("injected fault (debug_fault)")

    def close(self) -> None:
        """Close the env (its engine)."""
        if self._error is None:
            self.slot.env.close()


class RaySampler:
    """The sampler contract on Ray actors, one simulator engine per actor (see module docstring).

    Args:
        env_cfg: how each actor builds its env (``worker_index`` = actor index).
        num_workers: number of actors (0: the CPUs of the local machine or of the cluster).
        seed: sampler seed; actor ``i``'s own reset counter starts from ``seed * 1000 + i``.
        address: ``None`` starts a local Ray instance; ``"auto"`` or ``"HOST:PORT"`` joins a
            running cluster (``ray start --head``). If Ray is already initialised in this process
            it is used as it is.
        step_timeout: seconds one step or reset may take before the actor counts as hung.
        max_restarts: actor replacements allowed over the sampler's lifetime; one more fault
            raises :class:`WorkerError`.
        mode: ``lockstep`` (policy in the learner, one RPC per actor per step) or ``segment``
            (``act`` shipped to the actors, one RPC per segment).
        worker_cpus: CPUs Ray reserves for each actor.
        start_timeout: seconds an actor may take to start (schedule, build the env).
        runtime_env: passed to ``ray.init`` when this sampler starts or joins Ray.
    """

    def __init__(self, env_cfg: EnvConfig, num_workers: int = 0, seed: int = 0, address: str | None = None,
                 step_timeout: float = 60, max_restarts: int = 5, *, mode: Mode = "lockstep",
                 worker_cpus: float = 1.0, start_timeout: float = 300.0,
                 runtime_env: dict[str, Any] | None = None) -> None:
        _check_args(num_workers, step_timeout, max_restarts, mode, worker_cpus)
        self._ray = ray = _import_ray()
        self.env_cfg = env_cfg
        self.seed = seed
        self.step_timeout = float(step_timeout)
        self.start_timeout = float(start_timeout)
        self.max_restarts = max_restarts
        self.mode: Mode = mode
        self.restarts = 0
        self._owns_ray = False
        if not ray.is_initialized():
            self._init_ray(address, num_workers, runtime_env)
        elif address is not None:
            log.info("Ray is already initialised in this process: using it, not address=%r", address)
        self.num_envs = num_workers or max(1, int(ray.cluster_resources().get("CPU", 1) // worker_cpus))
        self._cls = ray.remote(num_cpus=worker_cpus, max_restarts=0, max_task_retries=0)(RolloutWorker)
        self._episodes = [0] * self.num_envs  # each slot's episode counter at the start of its current pair
        self.actors: list[Any] = []
        try:
            _check_servers(env_cfg, self.num_envs)
            self.actors = [self._spawn(i) for i in range(self.num_envs)]
            self._wait_ready(list(range(self.num_envs)))
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ setup
    def _init_ray(self, address: str | None, num_workers: int, runtime_env: dict[str, Any] | None) -> None:
        kw: dict[str, Any] = {"include_dashboard": False, "runtime_env": runtime_env}
        if address is None:
            kw["num_cpus"] = max(num_workers, os.cpu_count() or 1)
        try:
            self._ray.init(address=address, **kw)
        except ConnectionError as err:
            raise BackendUnavailable(f"sampler.ray_address = {address!r}: cannot join the Ray cluster ({err}); "
                                     "start one with `ray start --head` or leave ray_address unset for a "
                                     "local instance") from None
        self._owns_ray = True

    def _spawn(self, i: int) -> Any:
        return self._cls.remote(self.env_cfg, i, self.seed * 1000 + i)

    def _wait_ready(self, idx: list[int]) -> None:
        """Wait for actors to start; a failure here is not retried (it is a setup problem)."""
        ray = self._ray
        refs = [self.actors[i].ready.remote() for i in idx]
        ready, pending = ray.wait(refs, num_returns=len(refs), timeout=self.start_timeout)
        if pending:
            bad = [i for i, r in zip(idx, refs, strict=True) if r in pending]
            raise WorkerError(f"Ray actors {bad} did not start within {self.start_timeout:.0f} s: the cluster may "
                              f"lack free CPUs for {self.num_envs} workers (see `ray status`); lower "
                              "sampler.num_workers or add nodes")
        for i, r in zip(idx, refs, strict=True):
            try:
                ray.get(r)
            except AdaptdriveError as err:
                raise _user_error(err) from None
            except Exception as err:
                raise WorkerError(f"Ray actor {i} failed to start its env ({self.env_cfg.backend}): {err}") from err

    # ------------------------------------------------------------------ faults
    def _replace(self, i: int, reason: str) -> None:
        """Kill actor ``i`` and start a new one with the same worker index (counts as a restart)."""
        ray = self._ray
        while True:
            self.restarts += 1
            if self.restarts > self.max_restarts:
                raise WorkerError(f"Ray rollout actor {i} {reason}; {self.max_restarts} restarts allowed "
                                  f"(sampler.max_restarts) are used up. Raise sampler.max_restarts or "
                                  f"sampler.step_timeout (now {self.step_timeout:g} s), or read the actor's "
                                  "log (`ray logs`, /tmp/ray/session_latest/logs)")
            log.warning("Ray rollout actor %d %s: replacing it (restart %d of %d)", i, reason, self.restarts,
                        self.max_restarts)
            try:
                ray.kill(self.actors[i], no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
            self.actors[i] = self._spawn(i)
            ref = self.actors[i].ready.remote()
            ready, _ = ray.wait([ref], timeout=self.start_timeout)
            if not ready:
                reason = f"was not ready within start_timeout={self.start_timeout:g} s"
                continue
            try:
                ray.get(ref)
                return
            except AdaptdriveError as err:
                raise _user_error(err) from None
            except Exception as err:  # noqa: BLE001
                reason = f"failed to start: {err}"

    def _gather(self, calls: dict[int, Any], timeout: float) -> tuple[dict[int, Any], dict[int, str]]:
        """Results of one call per actor; failed or timed-out actors map to a reason instead."""
        ray = self._ray
        keys, refs = list(calls), list(calls.values())
        deadline = time.monotonic() + timeout
        try:
            return dict(zip(keys, ray.get(refs, timeout=timeout), strict=True)), {}
        except AdaptdriveError as err:
            raise _user_error(err) from None
        except Exception:  # noqa: BLE001 - sorted out per actor below
            pass
        _, pending = ray.wait(refs, num_returns=len(refs), timeout=max(0.0, deadline - time.monotonic()))
        results: dict[int, Any] = {}
        failed: dict[int, str] = {}
        for i, ref in zip(keys, refs, strict=True):
            if ref in pending:
                failed[i] = f"hung (no answer within step_timeout={timeout:g} s)"
                continue
            try:
                results[i] = ray.get(ref)
            except AdaptdriveError as err:
                raise _user_error(err) from None
            except ray.exceptions.RayActorError as err:
                failed[i] = f"died ({type(err).__name__})"
            except ray.exceptions.RayTaskError as err:
                if isinstance(err.cause, ray.exceptions.RaySystemError):  # e.g. arguments it cannot unpickle
                    raise WorkerError(f"Ray actor {i} could not run its call: {err.cause}. In segment mode `act` "
                                      "must unpickle on the workers: define it in a module installed there "
                                      "(or ray.cloudpickle.register_pickle_by_value(module))") from None
                failed[i] = f"raised {_first_line(err.cause)}"
            except Exception as err:  # noqa: BLE001 - anything else Ray reports about this call
                failed[i] = f"failed: {_first_line(err)}"
        return results, failed

    # ------------------------------------------------------------------ collection
    def collect(self, act: ActFn, tasks: Sequence[DrivingTask], steps: int,
                envs_per_task: int = 1, reset: bool = True, seed: CollectSeed = None) -> list[Segment]:
        """See :meth:`adaptdrive.sampling.base.Sampler.collect`; pairs run in waves of ``num_workers``.

        A replaced actor has lost its env state, so with ``reset=False`` its pair restarts with a
        reset instead of continuing the episode.

        Raises:
            ConfigError: on ``steps`` or ``envs_per_task`` below 1, or an empty task list.
            WorkerError: after more than ``max_restarts`` actor faults in the sampler's lifetime
                (the sampler is closed then), or when it was closed before.
        """
        if not self.actors:
            raise WorkerError("RaySampler.collect: the sampler is closed; build a new one")
        if steps < 1 or envs_per_task < 1 or not tasks:
            raise ConfigError("collect", {"steps": steps, "envs_per_task": envs_per_task, "tasks": len(tasks)},
                              "steps and envs_per_task must be >= 1 and tasks not empty")
        pairs = [(ti, k) for ti in range(len(tasks)) for k in range(envs_per_task)]
        per_task: dict[int, list[Segment]] = {ti: [] for ti in range(len(tasks))}
        waves = [pairs[s:s + self.num_envs] for s in range(0, len(pairs), self.num_envs)]
        try:
            if self.mode == "segment":
                done = self._collect_segments(act, tasks, waves, steps, reset, seed)
            else:
                done = [seg for wave in waves for seg in self._run_wave(act, tasks, wave, steps, reset, seed)]
        except WorkerError:
            self.close()  # out of restarts, or a setup problem: like ProcessSampler, stop the workers
            raise
        for ti, seg in done:
            per_task[ti].append(seg)
        return [merge_envs(per_task[ti]) for ti in range(len(tasks))]

    def _begin_all(self, tasks: Sequence[DrivingTask], wave: list[tuple[int, int]], idx: list[int],
                   bufs: dict[int, PairBuffer], counters: dict[int, int], reset: bool, seed: CollectSeed) -> None:
        """(Re)start the pairs of ``idx`` on their actors, replacing actors that fail."""
        while idx:
            calls = {}
            for j in idx:
                ti, k = wave[j]
                bufs[j] = PairBuffer(tasks[ti], ti)
                calls[j] = self.actors[j].begin.remote(tasks[ti], pair_seeding(seed, ti, k), reset,
                                                       self._episodes[j])
            results, failed = self._gather(calls, self.step_timeout)
            for j, (obs, n) in results.items():
                bufs[j].cur, counters[j] = obs, n
            for j, reason in failed.items():
                self._replace(j, reason)
            idx = sorted(failed)

    def _run_wave(self, act: ActFn, tasks: Sequence[DrivingTask], wave: list[tuple[int, int]], steps: int,
                  reset: bool, seed: CollectSeed) -> list[tuple[int, Segment]]:
        """Lockstep: one ``act`` call per step on all busy actors, then one ``step`` call each."""
        bufs: dict[int, PairBuffer] = {}
        counters: dict[int, int] = {}
        self._begin_all(tasks, wave, list(range(len(wave))), bufs, counters, reset, seed)
        while True:
            busy = [j for j in range(len(wave)) if bufs[j].t < steps]
            if not busy:
                break
            actions, extra = act(np.stack([bufs[j].cur for j in busy]), np.array([wave[j][0] for j in busy]))
            calls = {}
            for r, j in enumerate(busy):
                bufs[j].record(actions[r: r + 1], {key: v[r: r + 1] for key, v in extra.items()})
                calls[j] = self.actors[j].step.remote(actions[r])
            results, failed = self._gather(calls, self.step_timeout)
            for j, res in results.items():
                bufs[j].push(res)
                counters[j] = res[6]
            for j, reason in failed.items():
                self._replace(j, reason)
            if failed:  # collect those pairs again from scratch, with the same seeds and counters
                self._begin_all(tasks, wave, sorted(failed), bufs, counters, reset, seed)
        for j, n in counters.items():
            self._episodes[j] = n
        return [(bufs[j].task_index, bufs[j].segment()) for j in range(len(wave))]

    def _collect_segments(self, act: ActFn, tasks: Sequence[DrivingTask], waves: list[list[tuple[int, int]]],
                          steps: int, reset: bool, seed: CollectSeed) -> list[tuple[int, Segment]]:
        """Segment mode: actor ``j`` runs pair ``j`` of every wave locally, one call per pair."""
        ray = self._ray
        act_ref = ray.put(act)
        queues = {j: [w[j] for w in waves if j < len(w)] for j in range(self.num_envs)}
        out: dict[tuple[int, int], Segment] = {}
        running: dict[Any, tuple[int, float]] = {}  # ref -> (actor, deadline)
        timeout = self.step_timeout * (steps + 1)

        def submit(j: int) -> None:
            if queues[j]:
                ti, k = queues[j][0]
                ref = self.actors[j].run_segment.remote(act_ref, tasks[ti], ti, steps, reset,
                                                        pair_seeding(seed, ti, k), self._episodes[j])
                running[ref] = (j, time.monotonic() + timeout)

        for j in range(self.num_envs):
            submit(j)
        while running:
            first = min(d for _, d in running.values())
            ready, _ = ray.wait(list(running), num_returns=1, timeout=max(0.0, first - time.monotonic()))
            expired = [r for r, (_, d) in running.items() if r not in ready and d <= time.monotonic()]
            for ref in ready + expired:
                j, _ = running.pop(ref)
                if ref in expired:
                    results, failed = {}, {j: f"hung (segment not done within step_timeout x (steps + 1) = {timeout:g} s)"}
                else:
                    results, failed = self._gather({j: ref}, timeout)
                if j in failed:
                    self._replace(j, failed[j])
                else:
                    seg, self._episodes[j] = results[j]
                    out[queues[j].pop(0)] = seg
                submit(j)
        return [(ti, out[(ti, k)]) for wave in waves for ti, k in wave]

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Close the envs, kill the actors and stop Ray if this sampler started it; idempotent."""
        ray = getattr(self, "_ray", None)
        if ray is None:
            return
        actors, self.actors = self.actors, []
        if actors and ray.is_initialized():
            refs = [a.close.remote() for a in actors]
            ray.wait(refs, num_returns=len(refs), timeout=min(10.0, self.step_timeout))
            for a in actors:
                try:
                    ray.kill(a, no_restart=True)
                except Exception:  # noqa: BLE001 - already gone
                    pass
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._owns_ray = False

    def __enter__(self) -> "RaySampler":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[0] if text else ''}"


def _user_error(err: AdaptdriveError) -> AdaptdriveError:
    """The user's own error raised in an actor, without Ray's wrapper (which repeats the traceback)."""
    cause = getattr(err, "cause", None)
    return cause if isinstance(cause, AdaptdriveError) else err


def _check_servers(env_cfg: EnvConfig, num_workers: int) -> None:
    """CARLA: actor ``i`` drives ``env.carla_servers[i]``, so there must be a server per actor."""
    n = len(env_cfg.carla_servers)
    if env_cfg.backend == "carla" and num_workers > n:
        raise ConfigError("env.carla_servers", f"{n} server(s)",
                          f"the Ray sampler runs {num_workers} actors and actor i drives env.carla_servers[i]: "
                          f"list one server per actor or set sampler.num_workers: {n}")


def _check_args(num_workers: int, step_timeout: float, max_restarts: int, mode: str, worker_cpus: float) -> None:
    if num_workers < 0:
        raise ConfigError("sampler.num_workers", num_workers, "must be >= 0 (0: one actor per CPU)")
    if not step_timeout > 0:
        raise ConfigError("sampler.step_timeout", step_timeout, "must be > 0 seconds")
    if max_restarts < 0:
        raise ConfigError("sampler.max_restarts", max_restarts, "must be >= 0")
    if mode not in ("lockstep", "segment"):
        raise ConfigError("mode", mode, "must be one of lockstep, segment")
    if not worker_cpus > 0:
        raise ConfigError("worker_cpus", worker_cpus, "must be > 0")
