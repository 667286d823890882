"""ProcessSampler: equal to InlineSampler, task-level parallelism, real worker faults, cleanup."""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import time

import numpy as np
import psutil
import pytest
from helpers import assert_same_segments

from adaptdrive.config import SamplerConfig
from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import ConfigError, WorkerError
from adaptdrive.sampling.factory import make_sampler
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.sampling.workers import ProcessSampler, learner_threads
from adaptdrive.tasks import DrivingTask, load_taskset

POINT = EnvConfig(backend="point")


def _tasks(n: int = 3, horizon: int = 25) -> list[DrivingTask]:
    return [dataclasses.replace(t, horizon=horizon) for t in load_taskset("point").train_tasks[:n]]


def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Deterministic in each row (so any batching gives the same actions)."""
    m = obs.reshape(len(obs), -1).astype(np.float64).mean(1)
    a = np.stack([np.sin(m + task_ids), 1.5 * np.cos(0.1 * m)], 1).astype(np.float32)
    return a, {"logp": (m / 255).astype(np.float32)}


assert_same = assert_same_segments


def _alive(pids: list[int]) -> list[int]:
    out = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                out.append(pid)
        except psutil.NoSuchProcess:
            pass
    return out


@pytest.fixture
def sampler():
    s = ProcessSampler(POINT, num_workers=2, seed=3)
    yield s
    s.close()


def test_equals_inline_seeded_and_unseeded(sampler: ProcessSampler) -> None:
    inline = InlineSampler(POINT, num_envs=2, seed=3)
    tasks = _tasks(3)
    # 3 tasks x 2 envs = 6 pairs on 2 workers; then unseeded (the slots' own counters); then a task switch
    for kwargs in (dict(seed=11), dict(seed=None), dict(seed=None, tasks=tasks[::-1][:2])):
        ts = kwargs.pop("tasks", tasks)
        got = sampler.collect(act, ts, 60, envs_per_task=2, **kwargs)
        want = inline.collect(act, ts, 60, envs_per_task=2, **kwargs)
        assert_same(got, want)
        assert [s.obs.shape for s in got] == [(60, 2, *POINT.obs_shape)] * len(ts)
        assert sum(len(s.episodes) for s in got) >= 2 * len(ts) * 2  # episodes ended and restarted
        assert all(s.dones.any() for s in got)
    assert sampler.restarts == 0


def test_per_task_seeds_give_a_task_the_same_episodes_wherever_it_stands(sampler: ProcessSampler) -> None:
    """``collect(seed=[...])``: one seed per task; the task's data do not depend on its place in the call."""
    def same_act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return act(obs, np.zeros_like(task_ids))  # the actions must not read the task's place either

    inline = InlineSampler(POINT, num_envs=2, seed=3)
    tasks = _tasks(3)
    got = sampler.collect(same_act, tasks, 60, envs_per_task=2, seed=[11, 12, 13])
    assert_same(got, inline.collect(same_act, tasks, 60, envs_per_task=2, seed=[11, 12, 13]))
    assert_same(sampler.collect(same_act, tasks[::-1], 60, envs_per_task=2, seed=[13, 12, 11])[::-1], got)
    shared = sampler.collect(same_act, tasks, 60, envs_per_task=2, seed=11)  # one seed: the place matters
    assert not np.array_equal(shared[1].obs, got[1].obs)
    with pytest.raises(ValueError, match="per-task seeds"):
        inline.collect(same_act, tasks, 10, seed=[1, 2])


def test_reset_false_continues_a_stream(sampler: ProcessSampler) -> None:
    inline = InlineSampler(POINT, num_envs=2, seed=3)
    task = _tasks(1, horizon=200)
    first = sampler.collect(act, task, 15, envs_per_task=2, seed=1)
    second = sampler.collect(act, task, 15, envs_per_task=2, reset=False, seed=1)
    np.testing.assert_array_equal(second[0].obs[0], first[0].last_obs)  # the same episodes go on
    assert_same(first, inline.collect(act, task, 15, envs_per_task=2, seed=1))
    assert_same(second, inline.collect(act, task, 15, envs_per_task=2, reset=False, seed=1))


def test_lockstep_false_gives_the_same_data() -> None:
    with ProcessSampler(POINT, num_workers=2, seed=0, lockstep=False) as s:
        got = s.collect(act, _tasks(3), 40, envs_per_task=1, seed=5)
    assert_same(got, InlineSampler(POINT, num_envs=2, seed=0).collect(act, _tasks(3), 40, seed=5))


def _killing_act(sampler: ProcessSampler, at_calls: set[int], sig: int = signal.SIGKILL, worker: int = 1):
    calls = {"n": 0}

    def killer(obs: np.ndarray, task_ids: np.ndarray):
        calls["n"] += 1
        if calls["n"] in at_calls:
            os.kill(sampler.worker_pids()[worker], sig)
        return act(obs, task_ids)

    return killer


def test_sigkill_mid_collection_is_replaced_and_data_complete(sampler: ProcessSampler) -> None:
    tasks = _tasks(3)
    clean = sampler.collect(act, tasks, 40, envs_per_task=1, seed=7)
    before = sampler.worker_pids()
    got = sampler.collect(_killing_act(sampler, {10}), tasks, 40, envs_per_task=1, seed=7)
    assert sampler.restarts == 1
    after = sampler.worker_pids()
    assert after[0] == before[0] and after[1] != before[1]
    assert not _alive([before[1]])  # killed and reaped, no zombie
    assert_same(got, clean)
    assert_same(sampler.collect(act, tasks, 40, seed=7), clean)  # and the sampler goes on


def test_hang_is_detected_and_replaced() -> None:
    tasks = _tasks(2)
    with ProcessSampler(POINT, num_workers=2, seed=0, step_timeout=0.5) as s:
        clean = s.collect(act, tasks, 30, seed=2)
        s._debug(0, "sleep", after_steps=5, seconds=30)
        t0 = time.monotonic()
        got = s.collect(act, tasks, 30, seed=2)
        assert time.monotonic() - t0 < 10
        assert s.restarts == 1
        assert_same(got, clean)
        # a really stopped process (SIGSTOP) is a hang too
        got = s.collect(_killing_act(s, {3}, signal.SIGSTOP, worker=0), tasks, 30, seed=2)
        assert s.restarts == 2
        assert_same(got, clean)


def test_worker_exception_is_a_fault() -> None:
    with ProcessSampler(POINT, num_workers=2, seed=0) as s:
        clean = s.collect(act, _tasks(2), 20, seed=4)
        s._debug(1, "raise", after_steps=3)
        assert_same(s.collect(act, _tasks(2), 20, seed=4), clean)
        assert s.restarts == 1


def test_max_restarts_exceeded_raises_worker_error() -> None:
    s = ProcessSampler(POINT, num_workers=2, seed=0, max_restarts=1)
    pids = s.worker_pids()
    with pytest.raises(WorkerError, match="max_restarts=1"):
        s.collect(_killing_act(s, {5, 25}), _tasks(2), 40, seed=0)
    assert not _alive(pids + s.worker_pids())  # the sampler closed itself
    with pytest.raises(WorkerError, match="closed"):
        s.collect(act, _tasks(2), 5)
    s.close()


def test_worker_dead_between_collections_is_replaced(sampler: ProcessSampler) -> None:
    clean = sampler.collect(act, _tasks(2), 20, seed=9)
    victim = sampler.worker_pids()[0]
    os.kill(victim, signal.SIGKILL)
    psutil.Process(victim).wait(5) if psutil.pid_exists(victim) else None
    assert_same(sampler.collect(act, _tasks(2), 20, seed=9), clean)
    assert sampler.restarts == 1


def test_close_is_idempotent_and_leaves_nothing() -> None:
    shm_before = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    s = ProcessSampler(POINT, num_workers=2, seed=0)
    pids = s.worker_pids()
    assert len(pids) == 2 and len(_alive(pids)) == 2
    s.collect(act, _tasks(1), 5)
    s.close()
    s.close()
    assert not _alive(pids)
    assert not [c for c in psutil.Process().children() if c.pid in pids]
    if shm_before or os.path.isdir("/dev/shm"):
        assert set(os.listdir("/dev/shm")) - shm_before == set()


def test_bad_settings_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="step_timeout"):
        ProcessSampler(POINT, num_workers=1, step_timeout=0)
    with pytest.raises(ConfigError, match="start_method"):
        ProcessSampler(POINT, num_workers=1, start_method="fork")
    with pytest.raises(ConfigError, match="num_workers"):
        ProcessSampler(POINT, num_workers=-1)


def test_learner_threads() -> None:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert learner_threads(1, 0) == max(1, cores - 1)
    assert learner_threads(cores + 5, 0) == 1
    assert learner_threads(2, 3) == 3
    with pytest.raises(ConfigError):
        learner_threads(2, -1)


def test_factory_kinds(monkeypatch: pytest.MonkeyPatch) -> None:
    inline = make_sampler(POINT, SamplerConfig(kind="inline", num_workers=2), seed=0)
    assert isinstance(inline, InlineSampler) and inline.num_envs == 2
    inline.close()
    proc = make_sampler(POINT, SamplerConfig(kind="process", num_workers=1, step_timeout=5, max_restarts=2), seed=0)
    try:
        assert isinstance(proc, ProcessSampler)
        assert (proc.num_envs, proc.step_timeout, proc.max_restarts) == (1, 5.0, 2)
    finally:
        proc.close()
    with pytest.raises(ConfigError, match="kind"):
        make_sampler(POINT, SamplerConfig(kind="bogus"), seed=0)  # type: ignore[arg-type]
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    with pytest.raises(ConfigError, match="pip install"):
        make_sampler(POINT, SamplerConfig(kind="ray", num_workers=1), seed=0)


@pytest.fixture(scope="module")
def metadrive_collections() -> dict[str, tuple[list, list]]:
    """Per actor function, two seeded collections of MetaDrive in the same two worker processes.

    Each worker process holds one MetaDrive engine; the test process builds none.
    """
    task = dataclasses.replace(load_taskset("urban").train_tasks[0], horizon=50)
    out = {}
    with ProcessSampler(EnvConfig(backend="metadrive"), num_workers=2, seed=0, step_timeout=120) as s:
        out["act"] = (s.collect(act, [task, task], 20, seed=0), s.collect(act, [task, task], 20, seed=0))
        assert s.restarts == 0
    return out


@pytest.mark.metadrive
def test_metadrive_two_workers_collect(metadrive_collections: dict[str, tuple[list, list]]) -> None:
    segs, _ = metadrive_collections["act"]
    shape = EnvConfig(backend="metadrive").obs_shape
    assert [seg.obs.shape for seg in segs] == [(20, 1, *shape)] * 2
    assert all(seg.obs.dtype == np.uint8 and seg.obs.any() for seg in segs)
    assert all(np.isfinite(seg.rewards).all() for seg in segs)


@pytest.mark.metadrive
def test_metadrive_collection_replays_in_the_same_workers(metadrive_collections: dict[str, tuple[list, list]]) -> None:
    first, again = metadrive_collections["act"]
    assert_same(again, first)


def test_act_error_propagates_and_sampler_goes_on(sampler: ProcessSampler) -> None:
    def bad(obs: np.ndarray, task_ids: np.ndarray):
        raise ValueError("policy blew up")

    tasks = _tasks(2)
    clean = sampler.collect(act, tasks, 20, seed=3)
    with pytest.raises(ValueError, match="blew up"):
        sampler.collect(bad, tasks, 20, seed=3)
    assert_same(sampler.collect(act, tasks, 20, seed=3), clean)
    assert sampler.restarts == 0


def test_recycle_on_memory_keeps_data_equal() -> None:
    tasks = _tasks(3)
    with ProcessSampler(POINT, num_workers=2, seed=1, recycle_rss_mb=1) as s:  # every re-task recycles
        got = s.collect(act, tasks, 30, envs_per_task=1, seed=6)
        assert s.recycled >= 1 and s.restarts == 0
        assert_same(got, InlineSampler(POINT, num_envs=2, seed=1).collect(act, tasks, 30, seed=6))


def test_phase_threads_collect_with_the_collection_threads_and_learn_with_the_rest() -> None:
    import torch

    from adaptdrive.sampling.factory import PhaseThreads

    before = torch.get_num_threads()
    seen: list[int] = []

    def act(obs: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, dict]:
        seen.append(torch.get_num_threads())
        return np.zeros((len(obs), 2), np.float32), {}

    try:
        s = PhaseThreads(InlineSampler(EnvConfig(backend="point"), num_envs=1, seed=0), collect_threads=1,
                         learn_threads=2)
        assert torch.get_num_threads() == 2
        s.collect(act, [load_taskset("point").seen[0]], 5, seed=0)
        assert seen == [1] * 5 and torch.get_num_threads() == 2
        assert s.num_envs == 1  # everything else is the wrapped sampler's
        s.close()
    finally:
        torch.set_num_threads(before)


# ------------------------------------------------------------------------------------ drawn scenarios
def _family(n: int = 3, horizon: int = 25, backend_pool: dict | None = None) -> list[DrivingTask]:
    """Point conditions whose map (the hidden target) is drawn per episode from a pool of 1,000 seeds."""
    from adaptdrive.tasks import expand_family

    tasks, _ = expand_family("seen", {"count": n, "seed": 2, "base": {"horizon": horizon},
                                      "ranges": {"vehicle.engine_force": [600, 1000]},
                                      "pool": backend_pool or {"seeds": [0, 999]}})
    return tasks


def test_a_seeded_collection_on_a_family_gives_the_same_data_in_any_worker() -> None:
    tasks = _family(3)
    # the same pairs land on other workers: 1 in-process env, 2 and 3 worker processes, and 3 workers
    # after other collections (other envs hold other tasks, other reset counters)
    want = InlineSampler(POINT, num_envs=1, seed=0).collect(act, tasks, 60, envs_per_task=2, seed=11)
    maps = [ep["map_seed"] for seg in want for ep in seg.episodes]
    assert len(maps) >= 12 and len(set(maps)) >= len(maps) - 1  # each episode drew its own map
    with ProcessSampler(POINT, num_workers=2, seed=5) as two:
        assert_same(two.collect(act, tasks, 60, envs_per_task=2, seed=11), want)
    with ProcessSampler(POINT, num_workers=3, seed=1, lockstep=False) as three:
        three.collect(act, tasks[::-1], 40, envs_per_task=3, seed=2)
        assert_same(three.collect(act, tasks, 60, envs_per_task=2, seed=11), want)
    other = InlineSampler(POINT, num_envs=1, seed=0).collect(act, tasks, 60, envs_per_task=2, seed=12)
    assert [ep["map_seed"] for seg in other for ep in seg.episodes] != maps  # another seed, other draws


_FAMILY_MD = """
import hashlib, warnings
warnings.filterwarnings("ignore")
import numpy as np
from adaptdrive.envs.base import EnvConfig
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.tasks import expand_family
from test_workers import act
tasks, _ = expand_family("seen", {"count": 2, "seed": 0, "base": {"horizon": 40, "traffic": {"vehicle_density": 0.1}},
                                  "ranges": {"vehicle.mass": [1000, 1300]},
                                  "pool": {"seeds": [0, 999], "num_blocks": [1, 3]}})
segs = InlineSampler(EnvConfig(backend="metadrive", observation="state"), num_envs=1, seed=0).collect(
    act, tasks, 50, envs_per_task=2, seed=3)
digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for s in segs
                                 for a in (s.obs, s.rewards, s.terminated, s.truncated, s.last_obs))).hexdigest()
emit({"digest": digest, "maps": [e["map_seed"] for s in segs for e in s.episodes]})
"""


@pytest.mark.metadrive
def test_a_seeded_collection_on_a_metadrive_family_gives_the_same_data_in_any_worker(isolated) -> None:
    import hashlib

    from adaptdrive.tasks import expand_family

    prelude = ("import json, sys; sys.path.insert(0, 'tests')\n"
               "def emit(obj): print('@@RESULT ' + json.dumps(obj), flush=True)\n")
    (inline,) = isolated(prelude + _FAMILY_MD, timeout=300)  # all four pairs in one env, in order
    tasks, _ = expand_family("seen", {"count": 2, "seed": 0, "base": {"horizon": 40, "traffic": {"vehicle_density": 0.1}},
                                      "ranges": {"vehicle.mass": [1000, 1300]},
                                      "pool": {"seeds": [0, 999], "num_blocks": [1, 3]}})
    with ProcessSampler(EnvConfig(backend="metadrive", observation="state"), num_workers=2, seed=7,
                        step_timeout=120) as s:
        segs = s.collect(act, tasks, 50, envs_per_task=2, seed=3)  # two pairs per worker process
        stats = s.env_stats()
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for g in segs
                                     for a in (g.obs, g.rewards, g.terminated, g.truncated, g.last_obs))).hexdigest()
    assert digest == inline["digest"]
    assert [e["map_seed"] for g in segs for e in g.episodes] == inline["maps"] and len(set(inline["maps"])) >= 4
    assert sum(st["resets"] for st in stats) >= 8 and all(st["map_cache"] == 16 for st in stats)
