"""RaySampler on a local Ray instance (point backend): same segments as InlineSampler, fault tolerance."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import BackendUnavailable, ConfigError, WorkerError
from adaptdrive.sampling.base import Segment
from adaptdrive.sampling.inline import InlineSampler
from adaptdrive.tasks import load_taskset


def test_missing_ray_is_backend_unavailable(monkeypatch):
    from adaptdrive.sampling import ray_sampler

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(BackendUnavailable, match=r"pip install 'adaptdrive\[ray\]'"):
        ray_sampler.RaySampler(EnvConfig(backend="point"), num_workers=1)


def test_bad_arguments_are_config_errors():
    from adaptdrive.sampling import ray_sampler

    with pytest.raises(ConfigError, match="step_timeout"):
        ray_sampler.RaySampler(EnvConfig(backend="point"), num_workers=1, step_timeout=0)
    with pytest.raises(ConfigError, match="mode"):
        ray_sampler.RaySampler(EnvConfig(backend="point"), num_workers=1, mode="async")


ray = pytest.importorskip("ray", reason="the Ray sampler needs ray (pip install 'adaptdrive[ray]')")
from helpers import assert_same_segments  # noqa: E402

from adaptdrive.sampling.ray_sampler import RaySampler  # noqa: E402

CFG = EnvConfig(backend="point")
TASKS = load_taskset("point").train_tasks[:3]
STEPS = 70  # > the point horizon (60): every segment has a truncation and a reset inside


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    # segment mode pickles `act`; this test module is not importable in the workers, so ship it by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A deterministic, row-wise policy (module level, so it pickles for the segment mode)."""
    m = obs.reshape(len(obs), -1).astype(np.float64).mean(1)
    a = np.stack([np.sin(m + task_ids), np.cos(0.3 * m)], 1) * 1.2
    return a.astype(np.float32), {"logp": m.astype(np.float32)}


assert_same = assert_same_segments


def inline_reference(calls: list[dict]) -> list[list[Segment]]:
    ref = InlineSampler(CFG, num_envs=2, seed=3)
    try:
        return [ref.collect(act, TASKS, STEPS, **kw) for kw in calls]
    finally:
        ref.close()


@pytest.mark.parametrize("mode", ["lockstep", "segment"])
def test_same_segments_as_inline(mode):
    # a sequence of calls: the actors' own reset counters and kept episodes must follow InlineSampler's
    calls = [dict(seed=5), dict(), dict(reset=False), dict(envs_per_task=2, seed=1)]
    expected = inline_reference(calls)
    with RaySampler(CFG, num_workers=2, seed=3, mode=mode) as sampler:
        assert sampler.num_envs == 2
        for kw, exp in zip(calls, expected, strict=True):
            got = sampler.collect(act, TASKS, STEPS, **kw)
            assert_same(got, exp)
            assert [s.obs.shape[1] for s in got] == [kw.get("envs_per_task", 1)] * len(TASKS)
        assert sampler.restarts == 0


def test_killed_actor_is_replaced_and_pair_recollected():
    expected = inline_reference([dict(seed=9), dict()])
    with RaySampler(CFG, num_workers=2, seed=3) as sampler:
        plan = {"n": 0, "at": 25, "victim": 1}

        def killing_act(obs, ids):
            plan["n"] += 1
            if plan["n"] == plan["at"]:
                ray.kill(sampler.actors[plan["victim"]], no_restart=True)
            return act(obs, ids)

        # call 1 (seeded): actor 1 dies in wave 0 while actor 0 keeps stepping
        assert_same(sampler.collect(killing_act, TASKS, STEPS, seed=9), expected[0])
        assert sampler.restarts == 1
        # call 2 (unseeded): actor 0 dies in wave 1; its reset counter is restored on the new actor
        plan.update(n=0, at=STEPS + 30, victim=0)
        assert_same(sampler.collect(killing_act, TASKS, STEPS), expected[1])
        assert sampler.restarts == 2


def test_hung_and_raising_actors_are_replaced():
    expected = inline_reference([dict(seed=2)])[0]
    with RaySampler(CFG, num_workers=2, seed=3, step_timeout=1.0) as sampler:
        ray.get(sampler.actors[0].debug_fault.remote("hang", after_steps=10))
        ray.get(sampler.actors[1].debug_fault.remote("raise", after_steps=30))
        assert_same(sampler.collect(act, TASKS, STEPS, seed=2), expected)
        assert sampler.restarts == 2


def test_segment_mode_recovers_from_a_crash():
    expected = inline_reference([dict(seed=4)])[0]
    with RaySampler(CFG, num_workers=2, seed=3, mode="segment") as sampler:
        ray.get(sampler.actors[1].debug_fault.remote("crash", after_steps=20))
        assert_same(sampler.collect(act, TASKS, STEPS, seed=4), expected)
        assert sampler.restarts == 1


def test_max_restarts_exceeded_raises_worker_error():
    with RaySampler(CFG, num_workers=2, seed=3, max_restarts=1) as sampler:

        def always_kill(obs, ids):
            ray.kill(sampler.actors[0], no_restart=True)
            return act(obs, ids)

        with pytest.raises(WorkerError, match="max_restarts"):
            sampler.collect(always_kill, TASKS, STEPS, seed=0)
        assert sampler.restarts == 2
        assert sampler.actors == []  # out of restarts: the sampler closed itself
        with pytest.raises(WorkerError, match="closed"):
            sampler.collect(act, TASKS, STEPS)


def test_user_error_in_actor_is_raised_not_retried():
    cfg = EnvConfig(backend="point")
    cfg.backend = "bogus"  # type: ignore[assignment]  # make_env refuses it inside the actor
    with pytest.raises(ConfigError, match="env.backend"):
        RaySampler(cfg, num_workers=1)


def test_segment_mode_act_error_is_raised_not_retried():
    from adaptdrive.sampling.ray_sampler import RemoteActError

    def broken(obs, ids):
        raise ValueError("boom")

    with RaySampler(CFG, num_workers=1, seed=3, mode="segment") as sampler:
        with pytest.raises(RemoteActError, match="boom"):
            sampler.collect(broken, TASKS[:1], 5)
        assert sampler.restarts == 0


def test_num_workers_zero_uses_the_cluster_cpus():
    with RaySampler(CFG, seed=3, start_timeout=30) as sampler:
        assert sampler.num_envs == int(ray.cluster_resources()["CPU"]) == 2


def test_carla_needs_one_server_per_actor():
    from adaptdrive.envs.base import CarlaServer

    cfg = EnvConfig(backend="carla", carla_servers=[CarlaServer(port=2000)])
    with pytest.raises(ConfigError, match="one server per actor"):
        RaySampler(cfg, num_workers=2)
