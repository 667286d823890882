"""Sampling throughput: the simulator's own limit against the sampler with a CNN policy in the loop.

Two measurements with the same N, observation size, traffic and task, interleaved in one run
(raw, sampler, raw, sampler, ...) so that drifting load from other users hits both alike:

* **raw**: N plain ``multiprocessing`` children, each builds its env with ``make_env`` and steps it
  with uniform random actions, no adaptdrive sampler (what the simulator can do on this machine);
* **sampler**: :class:`~adaptdrive.sampling.workers.ProcessSampler` (``--sampler local``, in
  ``lockstep`` and/or ``async`` mode) or :class:`~adaptdrive.sampling.ray_sampler.RaySampler`
  (``--sampler ray``) with the CNN policy of :mod:`adaptdrive.learn.policy` batched in this
  process (one env per worker, one task, segments continued with ``reset=False``); mode
  ``worker`` runs the same policy inside each worker instead (``sampler.inference: worker``).

The ratio sampler / raw (medians over rounds) is the sampler's efficiency; the target is >= 0.9.

CPU accounting (``cpu_ms_per_env_step``): CPU time (user + system, from /proc via psutil) of the
workers and of this learner process per env step, per mode. Wall-clock ratios move with the load
of a shared machine; CPU per step says where the extra time goes (inference and sampler
bookkeeping in the learner, or slower steps in the workers).

Usage::

    python benchmarks/throughput.py --quick                       # MetaDrive, 2 workers, < 1 min
    python benchmarks/throughput.py --backend point --workers 2 --rounds 5
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import write_result  # noqa: E402

from adaptdrive.config import ModelConfig  # noqa: E402
from adaptdrive.envs.base import EnvConfig, make_env  # noqa: E402
from adaptdrive.tasks import DrivingTask, MapSpec, TrafficSpec  # noqa: E402


def bench_task(backend: str, traffic: float) -> DrivingTask:
    """One fixed task: a 3-block MetaDrive map with ``traffic`` density (point: its default arena)."""
    if backend == "point":
        return DrivingTask(name="bench-point", horizon=1000)
    return DrivingTask(name="bench", map=MapSpec(blocks="SCS", seed=0),
                       traffic=TrafficSpec(vehicle_density=traffic), horizon=1000)


# ------------------------------------------------------------------------------------------ raw


def _cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds used so far by the processes ``pids``."""
    import psutil

    total = 0.0
    for pid in pids:
        t = psutil.Process(pid).cpu_times()
        total += t.user + t.system
    return total


def _raw_worker(index: int, env_cfg: EnvConfig, task: DrivingTask, conn: Any, actions: str = "uniform") -> None:
    """A plain child: build the env, then on ``steps`` step it with random actions and time it.

    ``actions``: ``uniform`` in [-1, 1], or ``gaussian``: N(0, exp(init_log_std)) clipped, what the
    untrained CNN policy samples around its near-zero mean (it drives differently, and the
    simulator's cost per step depends on how the car drives).
    """
    env = make_env(env_cfg, index)
    env.set_task(task)
    env.reset(seed=index)
    rng = np.random.default_rng(index)
    std = float(np.exp(ModelConfig().init_log_std))  # the untrained policy's action noise
    conn.send("ready")
    episode = 0
    while True:
        msg = conn.recv()
        if msg is None:
            break
        t0 = time.perf_counter()
        for _ in range(msg):
            a = rng.uniform(-1, 1, 2) if actions == "uniform" else np.clip(rng.normal(0.0, std, 2), -1, 1)
            _, _, term, trunc, _ = env.step(a.astype(np.float32))
            if term or trunc:
                episode += 1
                env.reset(seed=index * 100_000 + episode)
        conn.send(time.perf_counter() - t0)
    env.close()


class RawPool:
    """N persistent raw children (started once, excluded from the timing)."""

    def __init__(self, env_cfg: EnvConfig, task: DrivingTask, n: int, actions: str = "uniform") -> None:
        ctx = mp.get_context("forkserver")
        self.conns, self.procs = [], []
        for i in range(n):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_raw_worker, args=(i, env_cfg, task, child, actions), daemon=True)
            p.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(p)
        for c in self.conns:
            if c.recv() != "ready":
                raise RuntimeError("raw worker failed to start")

    def run(self, steps: int) -> tuple[float, float]:
        """(steps/s of all children together, mean seconds per step inside a child), ``steps`` each."""
        t0 = time.perf_counter()
        for c in self.conns:
            c.send(steps)
        busy = sum(c.recv() for c in self.conns)
        return steps * len(self.conns) / (time.perf_counter() - t0), busy / (steps * len(self.conns))

    def close(self) -> None:
        for c in self.conns:
            c.send(None)
        for p in self.procs:
            p.join(10)
            if p.is_alive():
                p.kill()
                p.join()


# ------------------------------------------------------------------------------------------ policy


def make_policy(obs_shape: tuple[int, int, int], num_workers: int, kind: str = "cnn",
                threads: int = 0) -> tuple[Any, dict[str, float]]:
    """The project's policy as an ActFn (CNN for the view, MLP for the state; a stand-in CNN if absent), timed.

    ``kind="random"`` gives uniform random actions instead (no inference cost): the ratio then
    measures the sampler's own machinery (IPC, lockstep waits) alone.
    """
    import torch

    from adaptdrive.sampling.workers import learner_threads

    torch.set_num_threads(learner_threads(num_workers, threads))
    rng = np.random.default_rng(0)
    if kind == "random":
        inner: Any = lambda obs, ids: (rng.uniform(-1, 1, (len(obs), 2)).astype(np.float32), {})  # noqa: E731
        source = "uniform random actions in the learner (no inference)"
    else:
        inner, source = _cnn_policy(obs_shape)
    timing = {"act_s": 0.0, "act_calls": 0.0}

    def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        t0 = time.perf_counter()
        out = inner(obs, np.zeros_like(task_ids))  # one theta for every row (one batched forward)
        timing["act_s"] += time.perf_counter() - t0
        timing["act_calls"] += 1
        return out

    # the same policy for workers that act themselves (mode "worker"); their forward passes are not in act_s
    act.worker_policy = getattr(inner, "worker_policy", None)  # type: ignore[attr-defined]
    timing["source"] = source  # type: ignore[assignment]
    return act, timing


def _cnn_policy(obs_shape: tuple[int, int, int]) -> tuple[Any, str]:
    import torch

    try:
        from adaptdrive.config import ModelConfig
        from adaptdrive.learn.policy import build_networks, make_act_fn

        nets = build_networks(obs_shape, ModelConfig(), 2)
        theta, _ = nets.init_params()
        inner = make_act_fn(nets, [theta], generator=torch.Generator().manual_seed(0))
        source = "adaptdrive.learn.policy"
    except ImportError:
        inner, source = _standin_policy(obs_shape), "stand-in CNN (16/32/32 conv, k5/3, s2, fc 128)"
    return inner, source


def _standin_policy(obs_shape: tuple[int, int, int]) -> Any:
    import torch
    from torch import nn

    c, h, _ = obs_shape
    net = nn.Sequential(nn.Conv2d(c, 16, 5, 2, 2), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(),
                        nn.Conv2d(32, 32, 3, 2, 1), nn.ReLU(), nn.Flatten(),
                        nn.Linear(32 * ((h + 7) // 8) ** 2, 128), nn.ReLU(), nn.Linear(128, 2))

    def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        with torch.no_grad():
            mu = torch.tanh(net(torch.as_tensor(obs).float() / 255.0))
            a = mu + 0.6 * torch.randn_like(mu)
        return a.numpy(), {"mean": mu.numpy()}

    return act


# ------------------------------------------------------------------------------------------ main


def build_samplers(args: argparse.Namespace, env_cfg: EnvConfig) -> dict[str, Any]:
    if args.sampler == "ray":
        from adaptdrive.sampling.ray_sampler import RaySampler

        return {"ray": RaySampler(env_cfg, num_workers=args.workers, seed=0, step_timeout=120)}
    from adaptdrive.sampling.workers import ProcessSampler

    return {m: ProcessSampler(env_cfg, num_workers=args.workers, seed=0, step_timeout=120, lockstep=(m == "lockstep"),
                              inference="worker" if m == "worker" else "learner")
            for m in args.modes.split(",")}


def run(args: argparse.Namespace) -> dict[str, Any]:
    env_cfg = EnvConfig(backend=args.backend, obs_size=args.obs_size, observation=args.observation, raster=args.raster)
    task = bench_task(args.backend, args.traffic)
    n, steps = args.workers, args.steps
    t0 = time.perf_counter()
    raw = RawPool(env_cfg, task, n, args.raw_actions)
    samplers = build_samplers(args, env_cfg)
    startup = time.perf_counter() - t0
    act, timing = make_policy(env_cfg.obs_shape, n, args.policy, args.act_threads)
    rates: dict[str, list[float]] = {"raw": [], **{m: [] for m in samplers}}
    act_s: dict[str, float] = {m: 0.0 for m in samplers}
    env_ms: dict[str, list[float]] = {"raw": [], **{m: [] for m in samplers}}
    cpu: dict[str, dict[str, list[float]]] = {k: {"workers": [], "learner": []} for k in rates}
    me = [os.getpid()]

    def account(key: str, pids: list[int], w0: float, l0: float) -> None:
        cpu[key]["workers"].append(1000 * (_cpu_s(pids) - w0) / (n * steps))
        cpu[key]["learner"].append(1000 * (_cpu_s(me) - l0) / (n * steps))
    try:
        raw.run(max(10, steps // 5))  # warm-up (not recorded)
        for s in samplers.values():
            s.collect(act, [task], max(10, steps // 5), envs_per_task=n, reset=True, seed=0)
        for r in range(args.rounds):
            pids = [p.pid for p in raw.procs]
            w0, l0 = _cpu_s(pids), _cpu_s(me)
            rate, per_step = raw.run(steps)
            account("raw", pids, w0, l0)
            rates["raw"].append(rate)
            env_ms["raw"].append(1000 * per_step)
            for m, s in samplers.items():
                pids = s.worker_pids() if hasattr(s, "worker_pids") else []
                w0, l0 = _cpu_s(pids), _cpu_s(me)
                a0, t1 = timing["act_s"], time.perf_counter()
                s.collect(act, [task], steps, envs_per_task=n, reset=False)
                rates[m].append(n * steps / (time.perf_counter() - t1))
                account(m, pids, w0, l0)
                act_s[m] += timing["act_s"] - a0
                stats = getattr(s, "stats", {})
                if stats.get("env_steps"):
                    env_ms[m].append(1000 * stats["env_s"] / stats["env_steps"])
            print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in rates.items()) + " steps/s", flush=True)
    finally:
        raw.close()
        for s in samplers.values():
            s.close()
    med = {k: statistics.median(v) for k, v in rates.items()}
    return {"settings": {"backend": args.backend, "workers": n, "obs_size": args.obs_size, "traffic": args.traffic,
                         "sampler": args.sampler, "steps_per_worker_per_round": steps, "rounds": args.rounds,
                         "policy": timing["source"], "torch_threads": _threads(), "modes": args.modes,
                         "raw_actions": args.raw_actions, "observation": args.observation, "raster": args.raster},
            "startup_s": round(startup, 2), "steps_per_s": rates, "median_steps_per_s": med,
            "ratio_to_raw": {m: med[m] / med["raw"] for m in samplers},
            # sampler / raw of the same round (neighbours in time share the load), median over rounds
            "paired_ratio_median": {m: statistics.median(a / b for a, b in zip(rates[m], rates["raw"], strict=True))
                                    for m in samplers},
            "act_ms_per_env_step": {m: 1000 * act_s[m] / (n * steps * args.rounds) for m in samplers},
            # time a worker spends inside env.step (incl. resets at episode ends): tells a slower
            # simulator (contention, other driving) apart from sampler overhead
            "env_ms_per_step_in_worker": {k: statistics.median(v) for k, v in env_ms.items() if v},
            # CPU (user + system) per env step, median over rounds: workers summed, and this
            # learner process (batched inference + sampler bookkeeping); Ray actors not counted
            "cpu_ms_per_env_step": {k: {who: statistics.median(v) for who, v in d.items() if v}
                                    for k, d in cpu.items()},
            "target_ratio": 0.9}


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backend", choices=("point", "metadrive"), default="metadrive", help="env backend")
    p.add_argument("--workers", type=int, default=2, help="worker processes N (raw children and sampler workers)")
    p.add_argument("--obs-size", type=int, choices=(64, 84), default=64, help="top-down observation side")
    p.add_argument("--observation", choices=("topdown", "state"), default="topdown",
                   help="topdown (CNN policy) or state (the 259-d vector, MLP policy)")
    p.add_argument("--raster", choices=("metadrive", "adaptdrive"), default="metadrive", help="top-down renderer")
    p.add_argument("--traffic", type=float, default=0.1, help="MetaDrive traffic density")
    p.add_argument("--sampler", choices=("local", "ray"), default="local", help="ProcessSampler or RaySampler")
    p.add_argument("--modes", default=None,
                   help="local sampler modes to measure, comma-separated: lockstep, async, worker (the policy "
                        "runs in each worker) (default lockstep,async; --quick: lockstep)")
    p.add_argument("--policy", choices=("cnn", "random"), default="cnn",
                   help="cnn: the project's CNN policy in the loop; random: no inference (sampler overhead only)")
    p.add_argument("--raw-actions", choices=("uniform", "gaussian"), default="uniform",
                   help="actions of the raw children: uniform in [-1, 1] (default) or N(0, 0.61) clipped, "
                        "like the untrained CNN policy")
    p.add_argument("--act-threads", type=int, default=0,
                   help="torch threads of the learner's act (default 0: cores minus workers, at least 1)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds of each measurement")
    p.add_argument("--steps", type=int, default=1000, help="env steps per worker per round")
    p.add_argument("--quick", action="store_true", help="2 rounds of 150 steps, lockstep only (< 1 min)")
    p.add_argument("--out", default=None, help="result JSON (default benchmarks/results/throughput.json)")
    args = p.parse_args(argv)
    if args.quick:
        args.rounds, args.steps = 2, 150
    if args.sampler == "ray":
        args.modes = "ray"
    elif args.modes is None:
        args.modes = "lockstep" if args.quick else "lockstep,async"
    bad = set(args.modes.split(",")) - {"lockstep", "async", "worker", "ray"}
    if bad:
        p.error(f"--modes: unknown {sorted(bad)}; use lockstep, async and/or worker")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    res = run(args)
    path = write_result("throughput", res, args.out)
    for m, ratio in res["ratio_to_raw"].items():
        print(f"{m}: {res['median_steps_per_s'][m]:.0f} steps/s vs raw {res['median_steps_per_s']['raw']:.0f}"
              f" -> ratio {ratio:.3f}, paired {res['paired_ratio_median'][m]:.3f} (target >= 0.9); act {res['act_ms_per_env_step'][m]:.3f} ms/env step")
    print("ms per step inside a worker: " + ", ".join(f"{k} {v:.2f}" for k, v in res["env_ms_per_step_in_worker"].items()))
    print("CPU ms per env step (workers + learner): " + ", ".join(
        f"{k} {d.get('workers', 0):.2f} + {d.get('learner', 0):.2f}" for k, d in res["cpu_ms_per_env_step"].items()))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
