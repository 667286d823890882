"""Local worker-process sampler: one simulator engine per process, batched inference in the learner.

Vocabulary (see :mod:`adaptdrive.sampling.base`): a *pair* is one (task index, env index) of a
collection, i.e. one env's share of a task's :class:`~adaptdrive.sampling.base.Segment`; a
*worker* is a child process holding one env (one simulator engine; MetaDrive allows one per
process); a *slot* is a worker's place in the sampler (index ``w``), which outlives the worker
process that currently fills it, so reset-seed counters survive a worker being replaced.

How a collection runs (:meth:`ProcessSampler.collect`):

* The pairs of the meta-batch are handed to workers in order; a worker that has finished its
  pair's ``steps`` takes the next pending pair, so all workers stay busy (with equal ``steps``
  and no faults this is exactly the waves of :class:`~adaptdrive.sampling.inline.InlineSampler`).
* Each step, ``act`` is called once in the learner process with the observations of all workers
  that wait for an action (rows in worker order; ``task_ids`` say which task each row belongs to).
* With ``inference="worker"`` and an ``act`` made by :func:`~adaptdrive.learn.policy.make_act_fn`
  (which carries a picklable :class:`~adaptdrive.learn.policy.WorkerPolicy`), each worker acts
  itself instead: it gets the policy once per collection and steps ``rollout_chunk`` steps per
  message, so no pipe round trip and no learner-side forward pass sits between two simulator
  steps. In a seeded collection that resets every pair (``reset=True``; every training
  collection) a free worker takes the next pending pair, one of the task its env holds first: the
  data do not depend on which worker runs a pair, and no worker idles while another has a queue.
  Otherwise pair j goes to worker j mod N (the worker the lockstep waves give it), whatever the
  timing, except that a seeded ``reset=False`` collection of distinct tasks keeps each task on the
  worker whose env holds it (:func:`_own_queues`). The action noise is drawn in the worker from a generator seeded by the collection's
  ``seed`` and the (task, env) pair, so seeded collections are reproducible, but sampled ones
  differ from the learner-side ones (mean-action ones equal them to float rounding). Any other
  ``act`` runs in the learner as below.
* Observations travel through shared memory (two slots per worker, of the observation's dtype: the current observation
  and the true final observation of an episode that just ended); actions and scalars go through
  pipes; per-episode metrics only at episode ends.
* Reset seeds follow :class:`~adaptdrive.sampling.inline.EnvSlot` exactly, so for the same
  arguments the segments equal the inline sampler's (for an ``act`` that is a function of its
  rows; a stochastic ``act`` drawing from one RNG gives equal results while batches are formed
  alike, which ``lockstep=True`` without faults guarantees).

Faults: a worker that dies, raises, or does not answer within ``step_timeout`` seconds is killed
and replaced by a fresh process (a new env), and its pair is collected again from its first step
with the same reset seeds: a seeded collection with faults returns what a fault-free one returns.
An env continued with ``reset=False`` cannot be continued after its worker died: that pair starts a
new episode. After ``max_restarts`` replacements in the sampler's lifetime the next fault raises
:class:`~adaptdrive.errors.WorkerError` (and closes the sampler).

Threads: the workers are single-threaded simulators; the learner's torch threads should use the
cores the workers leave free. :func:`learner_threads` computes that number; the caller applies it
with ``torch.set_num_threads`` (this module does not import torch, so workers start fast).

Example::

    sampler = ProcessSampler(EnvConfig(backend="point"), num_workers=2, seed=0)
    try:
        segments = sampler.collect(act, tasks, steps=100, envs_per_task=2, seed=7)
    finally:
        sampler.close()
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing as mp
import os
import signal
import time
import traceback
import weakref
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any, Sequence

import numpy as np

from adaptdrive.envs.base import EnvConfig, make_env
from adaptdrive.errors import ConfigError, UserError, WorkerError
from adaptdrive.sampling.base import (
    ActFn,
    CollectSeed,
    Segment,
    assemble,
    episode_record,
    merge_envs,
    pair_seeding,
    reset_seed,
)
from adaptdrive.tasks import DrivingTask

log = logging.getLogger(__name__)

START_METHODS = ("forkserver", "spawn")
INFERENCE = ("learner", "worker")


def available_cpus() -> int:
    """CPU cores this process may run on (its affinity mask; ``os.cpu_count()`` as a fallback)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def learner_threads(num_workers: int, requested: int = 0) -> int:
    """Torch threads for the learner process, next to ``num_workers`` busy simulator workers.

    Each worker keeps one core busy while it steps its simulator; torch threads beyond the cores
    left over only contend with them (and slow sampling down more than they speed inference up).

    Args:
        num_workers: worker processes stepping simulators at the same time.
        requested: an explicit thread count (``SamplerConfig.torch_threads``); 0 chooses.

    Returns:
        ``requested`` if it is positive, else the available cores minus ``num_workers``, at least 1.

    Raises:
        ConfigError: on a negative ``requested`` or ``num_workers``.
    """
    if requested < 0:
        raise ConfigError("sampler.torch_threads", requested, "must be >= 0 (0: cores minus busy workers)")
    if num_workers < 0:
        raise ConfigError("sampler.num_workers", num_workers, "must be >= 0")
    if requested > 0:
        return requested
    return max(1, available_cpus() - num_workers)


# ----------------------------------------------------------------------------------------- child


def _describe(exc: BaseException) -> tuple[str, str, str]:
    """(class path, message, traceback) of an exception, picklable whatever the exception is."""
    cls = type(exc)
    return f"{cls.__module__}:{cls.__qualname__}", str(exc), traceback.format_exc()


class _Fault:
    """A fault armed by :meth:`ProcessSampler._debug`: fires at the worker's n-th step command."""

    def __init__(self, kind: str, after_steps: int, seconds: float) -> None:
        self.kind, self.left, self.seconds = kind, after_steps, seconds

    def tick(self) -> None:
        self.left -= 1
        if self.left > 0:
            return
        if self.kind == "exit":
            os._exit(3)
        elif self.kind == "sleep":
            time.sleep(self.seconds)
        elif self.kind == "raise":
            raise RuntimeError("injected fault (ProcessSampler._debug)")


def _worker_main(index: int, env_cfg: EnvConfig, conn: Connection, buf: Any) -> None:
    """Child process: build one env, then serve ``reset`` / ``step`` / ``debug`` / ``close``.

    Replies are ``("ok", payload)``, ``("error", description)`` (then the child exits) or, once at
    start, ``("ready", pid)`` / ``("fatal", description)`` when the env cannot be built.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the learner's to handle
    try:
        env = make_env(env_cfg, index)
    except BaseException as exc:  # noqa: BLE001 - reported to the learner, which raises
        conn.send(("fatal", _describe(exc)))
        return
    view = np.frombuffer(buf, env_cfg.obs_dtype).reshape((2, *env_cfg.obs_shape))
    task: DrivingTask | None = None
    fault: _Fault | None = None
    acting = _Acting()
    conn.send(("ready", os.getpid()))
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            cmd = msg[0]
            if cmd == "step":
                conn.send(("ok", _step(env, task, view, fault, msg)))
            elif cmd == "rollout":
                conn.send(("ok", acting.rollout(env, task, view, fault, *msg[1:])))
            elif cmd == "reset":
                if msg[1] is not None:
                    task = msg[1]
                    env.set_task(task)
                obs, _ = env.reset(seed=msg[2])
                view[0] = obs
                conn.send(("ok", None))
            elif cmd == "debug":
                fault = _Fault(*msg[1:])
                conn.send(("ok", None))
            elif cmd == "stats":
                conn.send(("ok", _env_stats(env)))
            elif cmd == "close":
                break
    except BaseException as exc:  # noqa: BLE001 - reported; the learner replaces this worker
        try:
            conn.send(("error", _describe(exc)))
        except OSError:
            pass
    finally:
        try:
            env.close()
        except Exception:  # noqa: BLE001 - closing a broken env must not mask the real error
            pass


def _step(env: Any, task: DrivingTask | None, view: np.ndarray, fault: _Fault | None, msg: tuple) -> tuple:
    """One ``step`` command: step with the action sent, reset at an episode end; the reply's payload."""
    if fault is not None:
        fault.tick()
    t0 = time.perf_counter()
    action = np.frombuffer(msg[1], msg[2])  # raw bytes: pickling an array costs ~20 us
    obs, r, term, trunc, info = env.step(np.clip(action, -1.0, 1.0))
    record = None
    if term or trunc:
        view[1] = obs
        record = episode_record(info, task) if task is not None else dict(info)
        obs, _ = env.reset(seed=msg[3])
    view[0] = obs
    return float(r), bool(term), bool(trunc), record, time.perf_counter() - t0


def _env_stats(env: Any) -> dict[str, Any]:
    """The env's ``runtime_stats()``, or ``{}`` for a backend without them."""
    stats = getattr(env, "runtime_stats", None)
    return dict(stats()) if callable(stats) else {}


class _Acting:
    """A worker's own policy (``inference="worker"``): the last policy sent, its actors, the noise RNG."""

    def __init__(self) -> None:
        self.policy: Any = None
        self.actors: dict[int, Any] = {}
        self.generator: Any = None

    def rollout(self, env: Any, task: DrivingTask | None, view: np.ndarray, fault: _Fault | None, n: int,
                policy: Any, group: int, noise_seed: int | None, seeds: tuple[int, int, int, int]) -> tuple:
        """Step the env ``n`` times with the worker's policy; the reply of a ``rollout`` command.

        ``policy`` is a :class:`~adaptdrive.learn.policy.WorkerPolicy` (None: the one sent before),
        ``noise_seed`` reseeds the action noise (None: go on with the generator), and the j-th
        episode that ends here resets with ``reset_seed(*seeds[:3], seeds[3] + j)`` -- the seeds
        the learner-side loop would have sent along with those steps.
        """
        import torch  # only workers that act import torch

        if policy is not None:
            torch.set_num_threads(1)  # this process is one simulator core
            self.policy, self.actors = policy, {}
        if group not in self.actors:
            self.actors[group] = self.policy.actor(group)
        actor = self.actors[group]
        if noise_seed is not None:
            self.generator = torch.Generator()
            self.generator.manual_seed(int(noise_seed))
        obs_rows, act_rows, mean_rows = [], [], []
        eps, logp = actor.noise(n, self.generator)
        rews = np.zeros(n, np.float32)
        terms, truncs = np.zeros(n, bool), np.zeros(n, bool)
        finals: dict[int, np.ndarray] = {}
        records: list[tuple[int, dict]] = []
        ends, busy = 0, 0.0
        obs = view[0].copy()
        for j in range(n):
            if fault is not None:
                fault.tick()
            mu = actor.mean(obs)
            a = mu + actor.std * eps[j]
            obs_rows.append(obs)
            act_rows.append(a)
            mean_rows.append(mu)
            t0 = time.perf_counter()
            nxt, r, term, trunc, info = env.step(np.clip(a, -1.0, 1.0))
            rews[j], terms[j], truncs[j] = r, term, trunc
            if term or trunc:
                finals[j] = np.array(nxt, dtype=view.dtype)
                records.append((j, episode_record(info, task) if task is not None else dict(info)))
                nxt, _ = env.reset(seed=reset_seed(*seeds[:3], seeds[3] + ends))
                ends += 1
            busy += time.perf_counter() - t0
            obs = np.array(nxt, dtype=view.dtype)
        view[0] = obs
        return (np.stack(obs_rows), np.stack(act_rows).astype(np.float32),
                {"logp": logp, "mean": np.stack(mean_rows).astype(np.float32)},
                rews, terms, truncs, finals, records, ends, busy)


# ---------------------------------------------------------------------------------------- parent


@dataclass
class _Pair:
    """What one (task, env) pair has collected so far (all lists are per step, rows (1, ...))."""

    ti: int
    k: int
    t: int = 0
    obs: list[np.ndarray] = field(default_factory=list)
    acts: list[np.ndarray] = field(default_factory=list)
    rews: list[list[float]] = field(default_factory=list)
    terms: list[list[bool]] = field(default_factory=list)
    truncs: list[list[bool]] = field(default_factory=list)
    extras: list[dict[str, np.ndarray]] = field(default_factory=list)
    finals: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    episodes: list[dict[str, Any]] = field(default_factory=list)
    segment: Segment | None = None

    def restart(self) -> None:
        """Drop everything collected (the worker failed); collect again from the first step."""
        fresh = _Pair(self.ti, self.k)
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(fresh, name))


def _own_queues(pairs: list[_Pair], tasks: Sequence[DrivingTask], held: list[DrivingTask | None],
                reset: bool, seeded: bool) -> list[deque]:
    """Which slot runs which pairs with ``inference="worker"``, when that must not depend on timing.

    By default pair j goes to slot j mod N, the slot the lockstep waves give it. A *seeded*
    ``reset=False`` collection of distinct tasks (Pre-RL's continuing streams, the task list in a
    new order each update) first hands each slot a pair of the task its env already holds, in slot
    order, and the rest round robin, each slot keeping its j-mod-N load: a stream continues in the
    env that holds its task. Seeded collections do not depend on the slot (reset seeds and noise
    follow from the (task, env) pair). Unseeded ones (the slots' own reset counters) and
    ``reset=False`` collections whose pairs share a task (several envs per task, the same task
    twice) keep j mod N, so every stream returns to its env and a resumed run replays them.
    (Seeded ``reset=True`` collections do not come here: any free worker takes their next pair.)
    """
    n = len(held)
    loads = [len(pairs[w::n]) for w in range(n)]
    repeats = len({p.ti for p in pairs}) < len(pairs) or any(t == u for i, t in enumerate(tasks) for u in tasks[:i])
    if not seeded or (not reset and repeats):
        return [deque(pairs[w::n]) for w in range(n)]
    queues: list[list[_Pair]] = [[] for _ in range(n)]
    left = list(pairs)
    for w, task in enumerate(held):
        match = next((p for p in left if tasks[p.ti] == task), None) if task is not None and loads[w] else None
        if match is not None:
            queues[w].append(match)
            left.remove(match)
    w = 0
    for p in left:  # the rest in pair order, round robin over the slots with room left
        while len(queues[w % n]) >= loads[w % n]:
            w += 1
        queues[w % n].append(p)
        w += 1
    return [deque(q) for q in queues]


def _take(queue: deque, tasks: Sequence[DrivingTask], held: DrivingTask | None) -> _Pair:
    """The first pending pair of the task ``held`` (the env keeps its map), else the first one."""
    if held is not None:
        for i, p in enumerate(queue):
            if tasks[p.ti] == held:
                del queue[i]
                return p
    return queue.popleft()


class _Slot:
    """The learner-side state of one worker slot: process, pipe, seeds, task, current obs, job.

    The seed bookkeeping mirrors :class:`~adaptdrive.sampling.inline.EnvSlot` exactly, except that
    the seed sent along with a step is only *peeked* (it is used by the worker only if the
    episode ends at that step) and committed when the episode did end.
    """

    def __init__(self, index: int, seed: int, buf: Any, obs_shape: tuple[int, ...], dtype: type = np.uint8) -> None:
        self.index = index
        self.seed = seed
        self.episodes = 0
        self.seeding: tuple[int, int, int] | None = None
        self.local_episodes = 0
        self.buf = buf
        self.view = np.frombuffer(buf, dtype).reshape((2, *obs_shape))
        self.proc: Any = None
        self.conn: Connection | None = None
        self.pid: int | None = None
        self.task: DrivingTask | None = None
        self.obs: np.ndarray | None = None
        self.job: _Pair | None = None
        self.cmd: str | None = None  # outstanding command: start, reset, step, debug
        self.deadline = 0.0
        self.sent_seed = 0
        self.policy_id = -1  # the collection whose WorkerPolicy this worker holds (-1: none)
        self.env_stats: dict[str, Any] = {}  # the env's runtime_stats() at the last ProcessSampler.env_stats()

    # seeds (EnvSlot.next_seed, split in peek + commit)
    def peek_seed(self) -> int:
        if self.seeding is not None:
            return reset_seed(*self.seeding, self.local_episodes)
        return reset_seed(self.seed, 0, 0, self.episodes)

    def commit_seed(self) -> None:
        self.local_episodes += 1
        if self.seeding is None:  # the slot's own counter counts the episodes of unseeded collections only,
            self.episodes += 1    # so which slot ran a seeded pair cannot change a later unseeded collection

    def begin(self, seeding: tuple[int, int, int] | None) -> None:
        self.seeding = seeding
        self.local_episodes = 0


class ProcessSampler:
    """Worker processes (one env each) stepped with one batched ``act`` call per step.

    Args:
        env_cfg: how each worker builds its env (with :func:`adaptdrive.envs.base.make_env`, in
            the child; no env is ever built in this process).
        num_workers: worker processes (0: the available CPU cores).
        seed: base of the unseeded reset-seed counters (worker ``w`` counts from
            ``seed * 1000 + w``, as the inline sampler's env ``w`` does).
        step_timeout: seconds a worker may take for one step or reset before it counts as hung.
        max_restarts: worker replacements tolerated in the sampler's lifetime; the fault after
            that raises :class:`~adaptdrive.errors.WorkerError`.
        start_method: ``forkserver`` (default; cheap restarts) or ``spawn``.
        start_timeout: seconds a new worker may take to build its env (at least ``step_timeout``).
        recycle_rss_mb: a worker whose resident memory exceeds this many MB when its env is about
            to be re-tasked is replaced by a fresh process first (0: never). MetaDrive keeps
            about 160 MB per env rebuild (a task switch that changes the map) in the process;
            this bounds a worker's memory at the cost of a process start every few switches.
        lockstep: ``True`` (default) waits for every busy worker before each ``act`` call, so
            batches are formed the same way every run; ``False`` calls ``act`` as soon as any
            worker waits (workers never idle behind a slow reset; batches depend on timing).
        inference: ``learner`` (default: one batched ``act`` call per step in this process) or
            ``worker`` (each worker runs the policy itself; see the module docstring).
        rollout_chunk: with ``inference="worker"``, steps per message; a chunk must finish within
            ``step_timeout``.

    Raises:
        ConfigError: on a bad setting, or when the env cannot be built (the child's error).
        WorkerError: when a worker cannot be started.
    """

    def __init__(self, env_cfg: EnvConfig, num_workers: int = 0, seed: int = 0, step_timeout: float = 60.0,
                 max_restarts: int = 5, start_method: str = "forkserver", *, start_timeout: float = 120.0,
                 lockstep: bool = True, recycle_rss_mb: float = 2048.0, inference: str = "learner",
                 rollout_chunk: int = 64) -> None:
        _check_settings(num_workers, step_timeout, max_restarts, start_method, start_timeout)
        if inference not in INFERENCE:
            raise ConfigError("sampler.inference", inference, f"must be one of {', '.join(INFERENCE)}")
        if rollout_chunk < 1:
            raise ConfigError("rollout_chunk", rollout_chunk, "must be >= 1")
        self.inference, self.rollout_chunk = inference, int(rollout_chunk)
        self._worker_policy: Any = None
        self._collections = 0
        self.env_cfg = env_cfg
        self.num_envs = num_workers or available_cpus()
        self.step_timeout = float(step_timeout)
        self.start_timeout = max(float(start_timeout), self.step_timeout)
        self.max_restarts = max_restarts
        self.lockstep = lockstep
        self.restarts = 0
        self.recycle_rss_mb = float(recycle_rss_mb)
        self.recycled = 0  # workers replaced for memory (not faults)
        #: timings of the last collection: wall_s, act_s (in ``act``), env_s (workers inside
        #: ``env.step`` incl. episode resets, summed over workers), env_steps; resets at the
        #: pairs' starts (not at episode ends) and task_switches (those that re-task the env)
        self.stats: dict[str, float] = {}
        self._closed = False
        self._ctx = mp.get_context(start_method)
        size = 2 * int(np.prod(env_cfg.obs_shape)) * np.dtype(env_cfg.obs_dtype).itemsize
        self._slots = [_Slot(w, seed * 1000 + w, self._ctx.RawArray("B", size), env_cfg.obs_shape,
                             env_cfg.obs_dtype)
                       for w in range(self.num_envs)]
        self._finalizer = weakref.finalize(self, _shutdown, self._slots)
        try:
            for slot in self._slots:
                self._spawn(slot)
            while any(s.cmd for s in self._slots):
                self._gather(wait_all=True, during_start=True)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------------------ public API
    def collect(self, act: ActFn, tasks: Sequence[DrivingTask], steps: int, envs_per_task: int = 1,
                reset: bool = True, seed: CollectSeed = None) -> list[Segment]:
        """See :meth:`adaptdrive.sampling.base.Sampler.collect`.

        Raises:
            ConfigError: on ``steps`` or ``envs_per_task`` below 1, or an empty task list.
            WorkerError: when more than ``max_restarts`` worker faults happened in this
                sampler's lifetime (the sampler is closed then), or it was closed before.

        An exception raised by ``act`` propagates; the sampler stays usable (its envs are where
        they were, so ``reset=False`` continues from the last completed step).
        """
        if self._closed:
            raise WorkerError("ProcessSampler.collect: the sampler is closed; build a new one")
        _check_collect(tasks, steps, envs_per_task)
        pairs = [_Pair(ti, k) for ti in range(len(tasks)) for k in range(envs_per_task)]
        self.stats = {"wall_s": 0.0, "act_s": 0.0, "env_s": 0.0, "env_steps": 0, "resets": 0, "task_switches": 0}
        self._collections += 1
        self._worker_policy = getattr(act, "worker_policy", None) if self.inference == "worker" else None
        start = time.perf_counter()
        try:
            self._replace_dead()
            self._run(act, tasks, pairs, steps, reset, seed)
        except WorkerError:
            self.close()
            raise
        except Exception:
            # an error in ``act`` (or the env could not be built): drop the pairs, take the replies
            # still in flight so that every pipe is in step again, and keep the workers
            for slot in self._slots:
                slot.job = None
            if not self._closed:
                try:
                    self._gather(wait_all=True)
                except WorkerError:
                    self.close()
            raise
        except BaseException:  # KeyboardInterrupt, SystemExit: stop everything now
            self.close()
            raise
        self.stats["wall_s"] = time.perf_counter() - start
        segs: dict[int, list[Segment]] = {ti: [] for ti in range(len(tasks))}
        for p in pairs:  # pairs are in (task, env) order
            segs[p.ti].append(p.segment)  # type: ignore[arg-type]
        return [merge_envs(segs[ti]) for ti in range(len(tasks))]

    def worker_pids(self) -> list[int]:
        """Process ids of the current workers, by slot (for tests, fault injection, monitoring)."""
        return [s.pid for s in self._slots if s.pid is not None]

    def close(self) -> None:
        """Stop all workers (politely, then by force) and free the shared memory; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._finalizer()

    def __enter__(self) -> "ProcessSampler":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------ test hook
    def _debug(self, worker: int, kind: str, after_steps: int = 1, seconds: float = 0.0) -> None:
        """Arm a fault in worker ``worker`` (tests only).

        At its ``after_steps``-th step command the worker exits (``exit``), sleeps ``seconds``
        (``sleep``) or raises (``raise``).
        """
        if kind not in ("exit", "sleep", "raise"):
            raise ConfigError("kind", kind, "must be exit, sleep or raise")
        slot = self._slots[worker]
        self._send(slot, "debug", ("debug", kind, after_steps, seconds))
        while slot.cmd is not None:
            self._gather(wait_all=True)

    # ------------------------------------------------------------------------------ the loop
    def _run(self, act: ActFn, tasks: Sequence[DrivingTask], pairs: list[_Pair], steps: int, reset: bool,
             seed: CollectSeed) -> None:
        self._tasks, self._steps, self._reset, self._seed = tasks, steps, reset, seed
        pending = deque(pairs)
        acting = self._worker_policy is not None
        # acting workers do not wait for each other, so which one frees up first depends on timing.
        # A seeded collection that resets every pair gives the same data on any slot (reset seeds
        # and noise follow from the pair): a free worker takes the next pending pair, one of the
        # task its env holds first. Otherwise each slot gets its own queue, fixed before the
        # collection starts (see _own_queues), so the data do not depend on timing.
        shared = acting and reset and seed is not None
        own = _own_queues(pairs, tasks, [s.task for s in self._slots], reset, seed is not None) \
            if acting and not shared else None
        while True:
            for slot in self._slots:  # in slot order, as the inline sampler fills its waves
                if slot.cmd is None and slot.job is not None and slot.job.t >= steps:
                    self._finish(slot)
                queue = own[slot.index] if own is not None else pending
                if slot.cmd is None and slot.job is None and queue:
                    self._assign(slot, _take(queue, tasks, slot.task) if shared else queue.popleft())
            ready = [s for s in self._slots if s.cmd is None and s.job is not None]
            if ready and self._worker_policy is not None:
                for slot in ready:
                    self._rollout(slot)
            elif ready:
                self._step(act, tasks, ready)
            elif not any(s.cmd for s in self._slots):
                return
            self._gather(wait_all=self.lockstep and self._worker_policy is None)

    def _assign(self, slot: _Slot, pair: _Pair) -> None:
        """Give ``pair`` to ``slot``: like ``EnvSlot.begin`` + ``EnvSlot.ensure``."""
        slot.job = pair
        slot.begin(pair_seeding(self._seed, pair.ti, pair.k))
        if self.recycle_rss_mb and slot.task is not None and slot.task != self._tasks[pair.ti] \
                and _rss_mb(slot.pid) > self.recycle_rss_mb:
            # the env is re-tasked (reset) anyway: a fresh process gives back what the old one
            # accumulated (MetaDrive keeps memory across env rebuilds); not counted as a fault
            log.info("worker %d (pid %s) above %.0f MB RSS at a task switch; recycling it", slot.index,
                     slot.pid, self.recycle_rss_mb)
            self.recycled += 1
            _stop(slot, polite=True)
            self._spawn(slot)  # its "ready" triggers _ensure
            return
        self._ensure(slot)

    def _ensure(self, slot: _Slot) -> None:
        task = self._tasks[slot.job.ti]  # type: ignore[union-attr]
        if self._reset or slot.obs is None or slot.task is None or slot.task != task:
            changed = slot.task is None or slot.task != task
            self.stats["resets"] += 1
            self.stats["task_switches"] += int(changed)
            s = slot.peek_seed()
            slot.commit_seed()
            slot.task = task
            slot.obs = None
            self._send(slot, "reset", ("reset", task if changed else None, s))

    def _step(self, act: ActFn, tasks: Sequence[DrivingTask], ready: list[_Slot]) -> None:
        obs = np.stack([s.obs for s in ready])
        task_ids = np.array([s.job.ti for s in ready])  # type: ignore[union-attr]
        t0 = time.perf_counter()
        actions, extra = act(obs, task_ids)
        self.stats["act_s"] += time.perf_counter() - t0
        for i, slot in enumerate(ready):
            pair = slot.job
            pair.obs.append(obs[i: i + 1])  # type: ignore[union-attr]
            pair.acts.append(actions[i: i + 1])  # type: ignore[union-attr]
            pair.extras.append({k: v[i: i + 1] for k, v in extra.items()})  # type: ignore[union-attr]
            slot.sent_seed = slot.peek_seed()
            row = np.ascontiguousarray(actions[i])
            self._send(slot, "step", ("step", row.tobytes(), row.dtype.str, slot.sent_seed))

    def _rollout(self, slot: _Slot) -> None:
        """``inference="worker"``: the worker steps its pair ``rollout_chunk`` steps with its own policy."""
        pair = slot.job
        assert pair is not None  # internal invariant, not user input
        policy = None
        if slot.policy_id != self._collections:
            policy, slot.policy_id = self._worker_policy, self._collections
        noise_seed = None
        if pair.t == 0:  # a fresh (or restarted) pair: its noise follows from the collection's arguments
            entropy = (list(pair_seeding(self._seed, pair.ti, pair.k)) if self._seed is not None
                       else [slot.seed, slot.episodes, self._collections, pair.ti, pair.k])
            noise_seed = int(np.random.SeedSequence(entropy).generate_state(1)[0])
        seeds = (*slot.seeding, slot.local_episodes) if slot.seeding is not None else (slot.seed, 0, 0, slot.episodes)
        n = min(self.rollout_chunk, self._steps - pair.t)
        self._send(slot, "rollout", ("rollout", n, policy, self._worker_policy.group(pair.ti), noise_seed, seeds))

    def _record_rollout(self, slot: _Slot, payload: tuple) -> None:
        obs, acts, extras, rews, terms, truncs, finals, records, ends, busy = payload
        n = len(rews)
        self.stats["env_s"] += busy
        self.stats["env_steps"] += n
        for _ in range(ends):
            slot.commit_seed()  # the worker reset with the seeds it was given
        slot.obs = slot.view[0].copy()
        pair = slot.job
        if pair is None:
            return
        for j in range(n):
            pair.obs.append(obs[j: j + 1])
            pair.acts.append(acts[j: j + 1])
            pair.extras.append({k: v[j: j + 1] for k, v in extras.items()})
            pair.rews.append([float(rews[j])])
            pair.terms.append([bool(terms[j])])
            pair.truncs.append([bool(truncs[j])])
        for j, o in finals.items():
            pair.finals[(pair.t + j, 0)] = o
        for _, rec in records:
            rec["task"] = self._tasks[pair.ti].name
            pair.episodes.append(rec)
        pair.t += n

    def _finish(self, slot: _Slot) -> None:
        p = slot.job
        assert p is not None  # internal invariant, not user input
        p.segment = assemble(self._tasks[p.ti], p.obs, p.acts, p.rews, p.terms, p.truncs, p.extras,
                             slot.obs[None].copy(), p.finals, p.episodes)  # type: ignore[index]
        slot.job = None

    def env_stats(self) -> list[dict[str, Any]]:
        """Each worker's env ``runtime_stats()`` (MetaDrive: map-cache hits, reset times; ``{}`` where none).

        Between collections only. A worker replaced after a fault starts its counts afresh.
        """
        if self._closed:
            raise WorkerError("ProcessSampler.env_stats: the sampler is closed")
        for slot in self._slots:
            slot.env_stats = {}
            self._send(slot, "stats", ("stats",))
        self._gather(wait_all=True)
        return [dict(slot.env_stats) for slot in self._slots]

    # ------------------------------------------------------------------------------ replies
    def _gather(self, wait_all: bool, during_start: bool = False) -> None:
        """Wait for replies of busy slots and apply them.

        Waits for all of them, or (``wait_all=False``) takes those that are in at the first moment
        any is. An expired deadline counts as a hang.
        """
        while True:
            busy = [s for s in self._slots if s.cmd is not None]
            if not busy:
                return
            timeout = max(0.0, min(s.deadline for s in busy) - time.monotonic())
            conns = wait([s.conn for s in busy], timeout)  # type: ignore[misc]
            if not conns:
                now = time.monotonic()
                for s in busy:
                    if now >= s.deadline:
                        self._fault(s, f"gave no answer to '{s.cmd}' within {self._timeout(s):.3g} s (hung)",
                                    during_start)
                continue
            for s in busy:
                if s.conn in conns:
                    self._receive(s, during_start)
            if not wait_all:
                return

    def _receive(self, slot: _Slot, during_start: bool) -> None:
        try:
            tag, payload = slot.conn.recv()  # type: ignore[union-attr]
        except (EOFError, OSError):
            code = slot.proc.exitcode if slot.proc is not None else None
            if code is None and slot.proc is not None:
                slot.proc.join(0.5)
                code = slot.proc.exitcode
            self._fault(slot, f"died during '{slot.cmd}' (exit code {code})", during_start)
            return
        if tag == "fatal":
            self._fatal(slot, payload)
        if tag == "error":
            self._fault(slot, f"raised during '{slot.cmd}': {payload[0]}: {payload[1]}\n{payload[2]}", during_start)
            return
        cmd, slot.cmd = slot.cmd, None
        if cmd == "start":
            slot.pid = payload
            if slot.job is not None:  # a replacement: collect its pair again from the start
                self._ensure(slot)
        elif cmd == "reset":
            slot.obs = slot.view[0].copy()
        elif cmd == "step":
            self._record_step(slot, payload)
        elif cmd == "rollout":
            self._record_rollout(slot, payload)
        elif cmd == "stats":
            slot.env_stats = payload

    def _record_step(self, slot: _Slot, payload: tuple[float, bool, bool, dict | None, float]) -> None:
        r, term, trunc, record, busy = payload
        self.stats["env_s"] += busy
        self.stats["env_steps"] += 1
        pair = slot.job
        if term or trunc:
            slot.commit_seed()  # the worker did reset with the seed sent along
        slot.obs = slot.view[0].copy()
        if pair is None:  # a reply after the collection was abandoned (``act`` raised)
            return
        if term or trunc:
            pair.finals[(pair.t, 0)] = slot.view[1].copy()
            if record is not None:
                record["task"] = self._tasks[pair.ti].name
                pair.episodes.append(record)
        pair.rews.append([r])
        pair.terms.append([term])
        pair.truncs.append([trunc])
        pair.t += 1

    # ------------------------------------------------------------------------------ faults
    def _fault(self, slot: _Slot, what: str, during_start: bool = False) -> None:
        """A worker failed: replace it and restart its pair, or raise when out of restarts."""
        self._kill(slot)
        msg = f"worker {slot.index} (pid {slot.pid}) {what}"
        if during_start:
            raise WorkerError(f"{msg}; could not start the sampler's workers (env backend "
                              f"{self.env_cfg.backend!r})")
        self.restarts += 1
        if self.restarts > self.max_restarts:
            raise WorkerError(f"{msg}; that is {self.restarts} worker faults, more than sampler.max_restarts="
                              f"{self.max_restarts}. Check the env backend for crashes, raise "
                              f"sampler.step_timeout (now {self.step_timeout:g} s) if steps are just slow, "
                              "or raise sampler.max_restarts.")
        log.warning("%s; replacing it (%d/%d restarts)%s", msg, self.restarts, self.max_restarts,
                    "" if slot.job is None else f"; collecting task {slot.job.ti} env {slot.job.k} again")
        if slot.job is not None:
            slot.job.restart()
            slot.begin(pair_seeding(self._seed, slot.job.ti, slot.job.k))
        self._spawn(slot)

    def _fatal(self, slot: _Slot, desc: tuple[str, str, str]) -> None:
        """The env could not be built in the child: no retry helps; raise the child's error."""
        self._kill(slot)
        cls_path, text, tb = desc
        module, _, qual = cls_path.partition(":")
        cls: Any = None
        try:
            cls = getattr(importlib.import_module(module), qual)
        except (ImportError, AttributeError):
            pass
        where = f"worker {slot.index} could not build its {self.env_cfg.backend!r} env"
        if isinstance(cls, type) and issubclass(cls, ConfigError):
            self.close()
            raise ConfigError("env", message=f"{where}: {text}")
        if isinstance(cls, type) and issubclass(cls, UserError):
            self.close()
            raise cls(f"{where}: {text}")
        self.close()
        raise WorkerError(f"{where}: {cls_path}: {text}\n{tb}")

    def _replace_dead(self) -> None:
        """Between collections: a worker that died while idle is replaced (counts as a fault)."""
        for slot in self._slots:
            if slot.proc is not None and not slot.proc.is_alive():
                self._fault(slot, f"died between collections (exit code {slot.proc.exitcode})")
        while any(s.cmd for s in self._slots):
            self._gather(wait_all=True)

    # ------------------------------------------------------------------------------ processes
    def _spawn(self, slot: _Slot) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(slot.index, self.env_cfg, child, slot.buf),
                                 name=f"adaptdrive-worker-{slot.index}", daemon=True)
        proc.start()
        child.close()
        slot.proc, slot.conn, slot.pid = proc, parent, None
        slot.task, slot.obs, slot.policy_id = None, None, -1
        slot.cmd, slot.deadline = "start", time.monotonic() + self.start_timeout

    def _send(self, slot: _Slot, cmd: str, msg: tuple) -> None:
        slot.cmd = cmd
        slot.deadline = time.monotonic() + self.step_timeout
        try:
            slot.conn.send(msg)  # type: ignore[union-attr]
        except (OSError, ValueError):
            pass  # the worker is gone; its EOF shows up in _gather and counts as a fault

    def _timeout(self, slot: _Slot) -> float:
        return self.start_timeout if slot.cmd == "start" else self.step_timeout

    @staticmethod
    def _kill(slot: _Slot) -> None:
        _stop(slot, polite=False)
        slot.cmd = None


def _rss_mb(pid: int | None) -> float:
    """Resident set size of a process in MB (0 when it cannot be read)."""
    if pid is None:
        return 0.0
    try:
        import psutil

        return psutil.Process(pid).memory_info().rss / 2**20
    except Exception:  # noqa: BLE001 - psutil missing or the process gone: no recycling
        return 0.0


def _stop(slot: _Slot, polite: bool) -> None:
    """End a slot's process (ask, then SIGKILL) and reap it, so no zombie is left."""
    proc, conn = slot.proc, slot.conn
    if proc is not None:
        if polite and proc.is_alive() and conn is not None:
            try:
                conn.send(("close",))
            except (OSError, ValueError):
                pass
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
        proc.join(5.0)
        try:
            proc.close()
        except ValueError:
            pass
    if conn is not None:
        conn.close()
    slot.proc = slot.conn = None


def _shutdown(slots: list[_Slot]) -> None:
    """Finalizer of a :class:`ProcessSampler`: ask every worker to stop, then force and reap."""
    for slot in slots:
        if slot.proc is not None and slot.conn is not None and slot.proc.is_alive():
            try:
                slot.conn.send(("close",))
            except (OSError, ValueError):
                pass
    for slot in slots:
        _stop(slot, polite=True)
        slot.view = None  # type: ignore[assignment]
        slot.buf = None  # the shared buffer goes with its last reference (no file stays in /dev/shm)


def _check_settings(num_workers: int, step_timeout: float, max_restarts: int, start_method: str,
                    start_timeout: float) -> None:
    if num_workers < 0:
        raise ConfigError("sampler.num_workers", num_workers, "must be >= 0 (0: the number of CPU cores)")
    if not step_timeout > 0:
        raise ConfigError("sampler.step_timeout", step_timeout, "must be > 0 seconds")
    if not start_timeout > 0:
        raise ConfigError("start_timeout", start_timeout, "must be > 0 seconds")
    if max_restarts < 0:
        raise ConfigError("sampler.max_restarts", max_restarts, "must be >= 0")
    if start_method not in START_METHODS or start_method not in mp.get_all_start_methods():
        raise ConfigError("start_method", start_method, "must be one of " + ", ".join(
            m for m in START_METHODS if m in mp.get_all_start_methods()) + " (fork is unsafe with simulators)")


def _check_collect(tasks: Sequence[DrivingTask], steps: int, envs_per_task: int) -> None:
    if not tasks:
        raise ConfigError("tasks", list(tasks), "collect needs at least one task")
    if steps < 1:
        raise ConfigError("steps", steps, "must be >= 1")
    if envs_per_task < 1:
        raise ConfigError("sampler.envs_per_task", envs_per_task, "must be >= 1")


__all__ = ["ProcessSampler", "learner_threads", "available_cpus"]
