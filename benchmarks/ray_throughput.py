"""Env steps per second of the Ray sampler (lockstep and segment modes) next to the local samplers.

Each sampler runs one wave: ``workers`` tasks, one env each, ``steps`` steps per env, so every
worker is busy the whole time. The policy is a cheap numpy function of the observation, so the
numbers are the sampler's cost (env + transport), not a network's. Startup (actors, processes) is
timed apart from collection; one untimed warm-up collection comes first.

    python benchmarks/ray_throughput.py                    # point backend, 1 and 2 workers
    python benchmarks/ray_throughput.py --backend metadrive --steps 100
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

from adaptdrive.envs.base import EnvConfig  # noqa: E402
from adaptdrive.tasks import load_taskset  # noqa: E402


def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A deterministic, nearly free policy (so the sampler's own cost is what is measured)."""
    m = obs.reshape(len(obs), -1).mean(1)
    return np.stack([np.sin(m + task_ids), np.cos(0.3 * m)], 1).astype(np.float32), {}


def _samplers(backend: str, workers: int) -> dict[str, Callable[[EnvConfig], Any]]:
    """Sampler builders to measure: name -> factory(env_cfg)."""
    out: dict[str, Callable[[EnvConfig], Any]] = {}
    if backend == "point" or workers == 1:
        from adaptdrive.sampling.inline import InlineSampler

        out["inline"] = lambda cfg: InlineSampler(cfg, num_envs=workers, seed=0)
    try:
        from adaptdrive.sampling.workers import ProcessSampler

        out["process"] = lambda cfg: ProcessSampler(cfg, num_workers=workers, seed=0)
    except ImportError:
        pass
    from adaptdrive.sampling.ray_sampler import RaySampler

    out["ray_lockstep"] = lambda cfg: RaySampler(cfg, num_workers=workers, seed=0, mode="lockstep")
    out["ray_segment"] = lambda cfg: RaySampler(cfg, num_workers=workers, seed=0, mode="segment")
    return out


def _measure(make: Callable[[EnvConfig], Any], cfg: EnvConfig, tasks: list, steps: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    sampler = make(cfg)
    startup = time.perf_counter() - t0
    try:
        sampler.collect(act, tasks, min(steps, 20), seed=0)  # warm-up
        times = []
        for r in range(repeats):
            t0 = time.perf_counter()
            segs = sampler.collect(act, tasks, steps, seed=r + 1)
            times.append(time.perf_counter() - t0)
        n = sum(s.steps for s in segs)
    finally:
        sampler.close()
    best = min(times)
    return {"steps_per_s": round(n / best, 1), "steps_per_s_median": round(n / float(np.median(times)), 1),
            "ms_per_round": round(1000 * best / steps, 3), "env_steps": n, "startup_s": round(startup, 2),
            "seconds": [round(t, 3) for t in times]}


def rpc_round_ms(workers: int, rounds: int = 300) -> float:
    """Wall time of one round of no-op calls to ``workers`` Ray actors (``ray.get`` of the list): pure RPC cost."""
    import ray

    @ray.remote(num_cpus=1)
    class Echo:
        def step(self, a: np.ndarray) -> np.ndarray:
            return np.zeros((5, 64, 64), np.uint8)  # an observation's size back, as a real step

    actors = [Echo.remote() for _ in range(workers)]
    a = np.zeros(2, np.float32)
    ray.get([x.step.remote(a) for x in actors])
    t0 = time.perf_counter()
    for _ in range(rounds):
        ray.get([x.step.remote(a) for x in actors])
    ms = 1000 * (time.perf_counter() - t0) / rounds
    for x in actors:
        ray.kill(x)
    return round(ms, 3)


def ray_throughput(backend: str = "point", workers: int = 2, steps: int = 500, repeats: int = 3) -> dict:
    """Steps/s of each sampler with ``workers`` envs on ``backend`` (Ray must be initialised or startable).

    Args:
        backend: env backend (``point`` or ``metadrive``).
        workers: envs / worker processes / Ray actors.
        steps: steps per env in the timed collection.
        repeats: timed collections (the best and the median are reported).

    Returns:
        ``{sampler name: {steps_per_s, steps_per_s_median, ms_per_round, env_steps, startup_s, seconds}}``;
        ``ms_per_round`` is the wall time of one lockstep round (one ``act`` call + one step of every env).
    """
    cfg = EnvConfig(backend=backend)
    suite = "point" if backend == "point" else "urban"
    tasks = load_taskset(suite).train_tasks[:workers]
    if len(tasks) < workers:
        raise ValueError(f"suite {suite} has only {len(tasks)} seen tasks")
    return {name: _measure(make, cfg, tasks, steps, repeats) for name, make in _samplers(backend, workers).items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", default="point")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    import ray

    ray.init(num_cpus=max(args.workers), include_dashboard=False, log_to_driver=False)
    try:
        results = {f"workers={w}": ray_throughput(args.backend, w, args.steps, args.repeats) for w in args.workers}
        rpc = {f"workers={w}": rpc_round_ms(w) for w in args.workers}
    finally:
        ray.shutdown()
    for key, rows in results.items():
        for name, r in rows.items():
            print(f"{args.backend:9s} {key:10s} {name:13s} {r['steps_per_s']:9.1f} steps/s  "
                  f"{r['ms_per_round']:7.3f} ms/round  startup {r['startup_s']:.2f} s")
    print("no-op RPC round (ms):", rpc)
    name = "ray_throughput" if args.backend == "point" else f"ray_throughput_{args.backend}"
    path = write_result(name, {"backend": args.backend, "steps_per_env": args.steps, "repeats": args.repeats,
                               "policy": "numpy mean of obs (no network)", "ray_num_cpus": max(args.workers),
                               "pid": os.getpid(), "results": results,
                               "ray_noop_rpc_round_ms": rpc}, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
