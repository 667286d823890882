"""The whole training loop against the simulator: env steps/s of meta-training and of Pre-RL, learning included.

In one run, on the same cores, interleaved so that drifting load hits every measurement alike:

* **raw**: N plain worker processes stepping their env with random actions (``throughput.RawPool``,
  the MetaDrive bench task, traffic 0.1): what the simulator can do on this machine;
* **meta-train** and **pretrain**: whole iterations of :class:`~adaptdrive.learn.meta.MetaLearner`
  and :class:`~adaptdrive.learn.baselines.PretrainLearner` on the seen tasks, in the learning
  benchmark's regime (``configs/learning.yaml`` plus ``benchmarks/learning.py``'s Meta-RL
  overrides), on the process sampler with the learner's threads as adaptdrive's Experiment sets
  them (:class:`~adaptdrive.sampling.factory.PhaseThreads`), for each ``--inference`` mode
  (``learner``: the policy batched in the learner process; ``worker``: each worker acts itself).

Per learner and mode: env steps per second of wall time, its ratio to raw (the run's totals
against the median raw rate, and per iteration against the mean of the raw runs just before and
after it, whose median is robust to the machine's drifting speed), and the share of the
wall time spent sampling, in the inner/actor-critic update and in the outer (MAML) step. The first
iteration of each (it also builds every task's map in every worker) is not timed.

    python benchmarks/iteration.py                           # state obs + MLP, 2 workers (~4 min)
    python benchmarks/iteration.py --observation topdown     # the 64 px view + CNN
    python benchmarks/iteration.py --quick                   # point backend, < 1 min

With ``--pool N`` it measures instead what drawing each episode's map costs (issue 22): Pre-RL
iterations of the same 8 seen conditions of ``--tasks`` (default ``drawn``), once on a fixed task set
(condition i on the fixed map seed i of the pool's layout rule, as a suite of fixed tasks is) and
once drawing every episode's map from a pool of N map seeds (1-3 blocks), interleaved, on two
samplers of their own; the ratio of their env steps/s (target >= 0.8) and each sampler's map-cache
hit rate and reset times (``ProcessSampler.env_stats``).

    python benchmarks/iteration.py --pool 1000 --iterations 6  # ~15 min on the 2-core machine
    python benchmarks/iteration.py --pool 1000 --quick         # point backend, < 1 min
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LEARNERS = ("meta-train", "pretrain")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "learning.yaml"))
    ap.add_argument("--observation", choices=["state", "topdown"], default="state")
    ap.add_argument("--raster", choices=["metadrive", "adaptdrive"], default="metadrive")
    ap.add_argument("--inference", nargs="+", choices=["learner", "worker"], default=["learner", "worker"])
    ap.add_argument("--iterations", type=int, default=3, help="timed iterations per learner and mode (default 3)")
    ap.add_argument("--sampler-workers", type=int, default=0,
                    help="worker processes of the learners' samplers (default: the config's, as raw); e.g. 8 = one "
                         "per seen task, so no collection rebuilds a map")
    ap.add_argument("--learn-threads", type=int, default=0,
                    help="torch threads of the updates (default: the config's sampler.learn_threads, else all cores)")
    ap.add_argument("--quick", action="store_true", help="point backend, 1 timed iteration, small segments")
    ap.add_argument("--pool", type=int, default=0, help="compare Pre-RL on a fixed task set with the same conditions "
                                                       "drawing their maps from a pool of this many seeds (0: off)")
    ap.add_argument("--tasks", default="drawn", help="with --pool: the suite whose first 8 seen conditions are used")
    ap.add_argument("--map-cache", type=int, default=None, help="with --pool: env.map_cache (default: the config's)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.pool:
        return pool_comparison(args)

    import numpy as np
    from learning import OVERRIDES
    from throughput import RawPool, bench_task

    from adaptdrive.config import load_config
    from adaptdrive.learn.baselines import PretrainLearner
    from adaptdrive.learn.meta import MetaLearner
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.sampling.factory import PhaseThreads
    from adaptdrive.sampling.workers import ProcessSampler, learner_threads
    from adaptdrive.tasks import load_taskset

    sets = [f"env.observation={args.observation}", f"env.raster={args.raster}"]
    if args.quick:
        args.iterations = 1
        sets = ["env.backend=point", "tasks=point", "env.observation=state", "pretrain.segment_steps=64",
                "pretrain.tasks_per_iteration=2"]
    cfg = {"pretrain": load_config(args.config, sets),
           "meta-train": load_config(args.config, sets + OVERRIDES["meta"] + (["inner.segment_steps=64"] if args.quick else []))}
    env_cfg = cfg["pretrain"].env
    workers = cfg["pretrain"].sampler.num_workers
    tasks = load_taskset(cfg["pretrain"].tasks).seen
    collect_threads = learner_threads(workers, cfg["pretrain"].sampler.torch_threads)
    learn_threads = args.learn_threads or cfg["pretrain"].sampler.learn_threads or collect_threads + workers

    raw = RawPool(env_cfg, bench_task(env_cfg.backend, 0.1), workers)
    sampler_workers = args.sampler_workers or workers
    samplers = {m: PhaseThreads(ProcessSampler(env_cfg, num_workers=sampler_workers, seed=0, inference=m),
                                collect_threads, learn_threads) for m in args.inference}
    rows: dict[str, dict[str, list[dict[str, float]]]] = {m: {ln: [] for ln in LEARNERS} for m in samplers}
    raw_rates: list[float] = []
    raw_steps = 300 if not args.quick else 200
    try:
        raw.run(50)  # warm-up
        learners = {}
        for m, sampler in samplers.items():
            for ln in LEARNERS:
                c = cfg[ln]
                nets = build_networks(env_cfg.obs_shape, c.model, seed=0)
                learners[m, ln] = (MetaLearner(nets, c.inner, c.meta, seed=0, adapt=c.adapt.for_method("meta")) if ln == "meta-train"
                                   else PretrainLearner(nets, c.inner, c.pretrain, seed=0))
                _iteration(learners[m, ln], ln, sampler, tasks, c, 0)  # untimed: builds the maps
        for it in range(1, args.iterations + 1):
            raw_rates.append(raw.run(raw_steps)[0])
            for m, sampler in samplers.items():
                for ln in LEARNERS:
                    rows[m][ln].append(_iteration(learners[m, ln], ln, sampler, tasks, cfg[ln], it))
                    r = rows[m][ln][-1]
                    print(f"{m:7s} {ln:10s} it {it}: {r['env_steps'] / r['wall_s']:6.0f} env steps/s "
                          f"(sample {r['sample_s']:.2f} s, inner {r['inner_s']:.2f}, outer {r['outer_s']:.2f})", flush=True)
        raw_rates.append(raw.run(raw_steps)[0])
    finally:
        raw.close()
        for s in samplers.values():
            s.sampler.close()
    raw_sps = statistics.median(raw_rates)
    results: dict[str, Any] = {}
    for m in samplers:
        for ln in LEARNERS:
            rs = rows[m][ln]
            tot = {k: float(np.sum([r[k] for r in rs])) for k in rs[0]}
            sps = tot["env_steps"] / tot["wall_s"]
            # the machine's speed drifts within a run (raw 680-1,030 steps/s in one run on the
            # 2-core VM): each iteration is also set against the raw runs just before and after it
            paired = [r["env_steps"] / r["wall_s"] / ((raw_rates[i] + raw_rates[i + 1]) / 2) for i, r in enumerate(rs)]
            results[f"{ln}/{m}"] = {
                "env_steps_per_s": round(sps, 1), "ratio_to_raw": round(sps / raw_sps, 3),
                "paired_ratios": [round(x, 3) for x in paired],
                "paired_ratio_median": round(statistics.median(paired), 3),
                "share": {k: round(tot[f"{k}_s"] / tot["wall_s"], 3) for k in ("sample", "inner", "outer")}
                | {"other": round(1 - sum(tot[f"{k}_s"] for k in ("sample", "inner", "outer")) / tot["wall_s"], 3)},
                "sampling_env_steps_per_s": round(tot["env_steps"] / tot["sample_s"], 1),
                "wall_s_per_iteration": round(tot["wall_s"] / len(rs), 2),
                "env_steps_per_iteration": int(tot["env_steps"] / len(rs))}
            print(f"{ln:10s} {m:7s}: {sps:6.0f} env steps/s = {sps / raw_sps:.2f} x raw {raw_sps:.0f} (paired per "
                  f"iteration: median {statistics.median(paired):.2f}); shares "
                  f"{results[f'{ln}/{m}']['share']}")
    data = {"config": _shown(args.config), "sets": sets,
            "meta_overrides": OVERRIDES["meta"], "backend": env_cfg.backend, "observation": env_cfg.observation,
            "raster": env_cfg.raster, "workers": workers, "sampler_workers": sampler_workers, "tasks": [t.name for t in tasks],
            "iterations_timed": args.iterations, "collect_threads": collect_threads, "learn_threads": learn_threads,
            "raw_task": "bench (SCS map, traffic 0.1), uniform random actions", "raw_steps_per_s": raw_rates,
            "raw_median_steps_per_s": round(raw_sps, 1), "results": results, "target_meta_ratio": 0.6}
    name = "iteration_quick" if args.quick else f"iteration_{env_cfg.backend}_{env_cfg.observation}"
    if sampler_workers != workers:
        name += f"_{sampler_workers}workers"
    path = write_result(name, data, args.out)
    print(f"wrote {path}")
    return 0


def pool_tasks(tasks: list, pool: int, fixed: bool) -> list:
    """The conditions ``tasks`` on fixed maps (condition i on map seed i) or drawing from ``pool`` map seeds (1-3 blocks)."""
    import dataclasses

    from adaptdrive.tasks import MapPool

    out = []
    for i, t in enumerate(tasks):
        seeds = [i, i] if fixed else [0, pool - 1]
        m = dataclasses.replace(t.map, blocks=None, num_blocks=None, pool=MapPool(seeds=seeds, num_blocks=[1, 3]))
        out.append(dataclasses.replace(t, map=m, route=dataclasses.replace(t.route, kind="any")))
    return out


def pool_comparison(args: argparse.Namespace) -> int:
    """Pre-RL iterations on a fixed task set and on the same conditions drawing from a map pool, interleaved."""
    import dataclasses

    from adaptdrive.config import load_config
    from adaptdrive.learn.baselines import PretrainLearner
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.sampling.base import combine_env_stats
    from adaptdrive.sampling.factory import PhaseThreads
    from adaptdrive.sampling.workers import ProcessSampler, learner_threads
    from adaptdrive.tasks import load_taskset

    sets = [f"env.observation={args.observation}", f"env.raster={args.raster}", f"tasks={args.tasks}"]
    if args.quick:
        args.iterations = 1
        sets = ["env.backend=point", "tasks=point", "env.observation=state", "pretrain.segment_steps=64",
                "pretrain.tasks_per_iteration=2"]
    if args.map_cache is not None:
        sets.append(f"env.map_cache={args.map_cache}")
    cfg = load_config(args.config, sets)
    env_cfg, workers = cfg.env, args.sampler_workers or cfg.sampler.num_workers
    conditions = load_taskset(cfg.tasks).seen[:8]
    task_sets = {"fixed": pool_tasks(conditions, args.pool, True), f"pool{args.pool}": pool_tasks(conditions, args.pool, False)}
    collect_threads = learner_threads(workers, cfg.sampler.torch_threads)
    learn_threads = args.learn_threads or cfg.sampler.learn_threads or collect_threads + workers
    mode = args.inference[-1]
    samplers = {k: PhaseThreads(ProcessSampler(env_cfg, num_workers=workers, seed=0, inference=mode),
                                collect_threads, learn_threads) for k in task_sets}
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in task_sets}
    stats: dict[str, Any] = {}
    try:
        learners = {k: PretrainLearner(build_networks(env_cfg.obs_shape, cfg.model, seed=0), cfg.inner, cfg.pretrain,
                                       seed=0) for k in task_sets}
        for k in task_sets:
            _iteration(learners[k], "pretrain", samplers[k], task_sets[k], cfg, 0)  # untimed: engine and first maps
        before = {k: combine_env_stats(samplers[k].env_stats()) for k in task_sets}
        for it in range(1, args.iterations + 1):
            for k in (task_sets if it % 2 else list(task_sets)[::-1]):  # alternate which runs first
                rows[k].append(_iteration(learners[k], "pretrain", samplers[k], task_sets[k], cfg, it))
                r = rows[k][-1]
                print(f"{k:9s} it {it}: {r['env_steps'] / r['wall_s']:6.0f} env steps/s (sample {r['sample_s']:.2f} s, "
                      f"update {r['inner_s']:.2f} s)", flush=True)
        for k in task_sets:
            stats[k] = _stats_since(before[k], combine_env_stats(samplers[k].env_stats()))
    finally:
        for smp in samplers.values():
            smp.sampler.close()
    results = {k: _rates(v) for k, v in rows.items()}
    fixed, pooled = results["fixed"], results[f"pool{args.pool}"]
    paired = [p["env_steps"] / p["wall_s"] / (f["env_steps"] / f["wall_s"])
              for f, p in zip(rows["fixed"], rows[f"pool{args.pool}"], strict=True)]
    ratio = pooled["env_steps_per_s"] / fixed["env_steps_per_s"]
    print(f"pool {args.pool} / fixed: {ratio:.3f} (paired median {statistics.median(paired):.3f}); map cache: "
          + "; ".join(f"{k} hit rate {st.get('hit_rate')}, miss reset {st.get('reset_s_miss_mean')} s, "
                      f"hit reset {st.get('reset_s_hit_mean')} s" for k, st in stats.items()))
    data = {"config": _shown(args.config), "sets": sets, "backend": env_cfg.backend, "observation": env_cfg.observation,
            "inference": mode, "workers": workers, "conditions": [t.name for t in conditions],
            "map_cache": env_cfg.map_cache, "pool": args.pool, "iterations_timed": args.iterations,
            "task_sets": {k: [dataclasses.asdict(t.map) for t in v] for k, v in task_sets.items()},
            "results": results, "map_cache_stats": stats, "ratio_pool_to_fixed": round(ratio, 3),
            "paired_ratios": [round(x, 3) for x in paired], "paired_ratio_median": round(statistics.median(paired), 3),
            "target_ratio": 0.8}
    name = "iteration_pool_quick" if args.quick else f"iteration_pool{args.pool}_{env_cfg.observation}"
    print(f"wrote {write_result(name, data, args.out)}")
    return 0


def _rates(rows: list[dict[str, float]]) -> dict[str, Any]:
    """Totals of timed iterations: env steps/s, seconds per iteration, sampling and update shares."""
    tot = {k: sum(r[k] for r in rows) for k in rows[0]}
    return {"env_steps_per_s": round(tot["env_steps"] / tot["wall_s"], 1),
            "wall_s_per_iteration": round(tot["wall_s"] / len(rows), 2),
            "sample_share": round(tot["sample_s"] / tot["wall_s"], 3), "update_share": round(tot["inner_s"] / tot["wall_s"], 3),
            "per_iteration_env_steps_per_s": [round(r["env_steps"] / r["wall_s"], 1) for r in rows]}


def _stats_since(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """Map-cache stats of the resets between two ``combine_env_stats`` readings."""
    if not after:
        return {}
    hits, misses = after["hits"] - before.get("hits", 0), after["misses"] - before.get("misses", 0)
    hit_s = (after["reset_s_hit_mean"] or 0) * after["hits"] - (before.get("reset_s_hit_mean") or 0) * before.get("hits", 0)
    miss_s = ((after["reset_s_miss_mean"] or 0) * after["misses"]
              - (before.get("reset_s_miss_mean") or 0) * before.get("misses", 0))
    n = hits + misses
    return {"resets": n, "hits": hits, "misses": misses, "hit_rate": round(hits / n, 3) if n else None,
            "reset_s_mean": round((hit_s + miss_s) / n, 4) if n else None,
            "reset_s_hit_mean": round(hit_s / hits, 4) if hits else None,
            "reset_s_miss_mean": round(miss_s / misses, 4) if misses else None,
            "cached_maps": after["cached_maps"], "map_cache": after["map_cache"]}


def _iteration(learner: Any, phase: str, sampler: Any, tasks: list, cfg: Any, it: int) -> dict[str, float]:
    """One timed learner iteration on a draw of seen tasks, as the Experiment draws them."""
    import random

    k = cfg.meta.meta_batch if phase == "meta-train" else cfg.pretrain.tasks_per_iteration
    batch = random.Random(it).sample(tasks, min(k, len(tasks)))
    t0 = time.perf_counter()
    stats = learner.iteration(sampler, batch, seed=it)
    return {"wall_s": time.perf_counter() - t0, "sample_s": stats.time_sample, "inner_s": stats.time_inner,
            "outer_s": stats.time_outer, "env_steps": float(stats.env_steps)}


def _shown(path: str) -> str:
    """A config path relative to the repository when it lies inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


if __name__ == "__main__":
    sys.exit(main())

