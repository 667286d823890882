"""Memory stays flat: peak RSS of the sampler (learner + worker processes) after 10 vs 1,000 episodes.

A :class:`~adaptdrive.sampling.workers.ProcessSampler` collects short segments with random actions
on two tasks at a time, switching tasks at every collection and drawing a new map seed for each
task (so any per-map or per-task cache would grow). After each collection the resident set size of
this process and of every child (workers, forkserver, resource tracker) is read with psutil; the
peak is reported at the first collection that completes 10 episodes and at the end.

Usage::

    python benchmarks/memory.py                 # point backend, 1,000 episodes
    python benchmarks/memory.py --quick         # 200 episodes
    python benchmarks/memory.py --backend metadrive --episodes 60
    python benchmarks/memory.py --backend metadrive --raster adaptdrive --episodes 1000 --horizon 20
    python benchmarks/memory.py --backend metadrive --pool 1000 --map-cache 0 32 --episodes 300 --horizon 20

With ``--pool N`` every episode draws its map from a pool of N map seeds (1-3 blocks; one condition,
the first urban seen task's), once per ``--map-cache`` size (``env.map_cache``), each in fresh
workers: the peak RSS of the largest cache minus that of the smallest, per worker and cached map,
is the memory one cached map costs (``per_cached_map_mb``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import write_result  # noqa: E402

from adaptdrive.envs.base import EnvConfig  # noqa: E402
from adaptdrive.tasks import DrivingTask, load_taskset  # noqa: E402

MB = 2**20


def rss_mb() -> tuple[float, float]:
    """(learner RSS, sum of all children's RSS) in MB."""
    me = psutil.Process()
    kids = 0
    for child in me.children(recursive=True):
        try:
            kids += child.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return me.memory_info().rss / MB, kids / MB


def pool_stream(backend: str, horizon: int, pool: int) -> Any:
    """The same condition forever, drawing every episode's map from ``pool`` map seeds (1-3 blocks)."""
    from adaptdrive.tasks import MapPool

    t = load_taskset("point" if backend == "point" else "urban").train_tasks[0]
    drawn = dataclasses.replace(t, name="pooled", horizon=horizon, route=dataclasses.replace(t.route, kind="any"),
                                map=dataclasses.replace(t.map, blocks=None, num_blocks=None,
                                                        pool=MapPool(seeds=[1000, 1000 + pool - 1], num_blocks=[1, 3])))
    while True:
        yield drawn


def task_stream(backend: str, horizon: int, maps: int = 0) -> Any:
    """Endless tasks of the backend's suite: a fresh map seed for each (``maps`` 0), or cycling
    through ``maps`` map seeds (tells a per-map cache apart from a leak per task switch)."""
    base = load_taskset("point" if backend == "point" else "urban").train_tasks
    i = 0
    while True:
        t = base[i % len(base)]
        m = i if maps == 0 else i % maps
        yield dataclasses.replace(t, name=f"{t.name}-m{m}", horizon=horizon,
                                  map=dataclasses.replace(t.map, seed=1000 + m))
        i += 1


def run(args: argparse.Namespace, map_cache: int | None = None) -> dict[str, Any]:
    from adaptdrive.sampling.base import combine_env_stats
    from adaptdrive.sampling.workers import ProcessSampler

    rng = np.random.default_rng(0)

    def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return rng.uniform(-1, 1, (len(obs), 2)).astype(np.float32), {}

    tasks = pool_stream(args.backend, args.horizon, args.pool) if args.pool else task_stream(args.backend, args.horizon,
                                                                                               args.maps)
    episodes, collects, peak, samples = 0, 0, (0.0, 0.0, 0.0), []
    at_10: dict[str, float] | None = None
    t0 = time.perf_counter()
    cfg = EnvConfig(backend=args.backend, raster=args.raster, **({} if map_cache is None else {"map_cache": map_cache}))
    with ProcessSampler(cfg, num_workers=args.workers, seed=0, step_timeout=120) as s:
        while episodes < args.episodes:
            batch: list[DrivingTask] = [next(tasks) for _ in range(args.workers)]
            segs = s.collect(act, batch, args.horizon, envs_per_task=1, seed=collects)
            episodes += sum(len(seg.episodes) for seg in segs)
            del segs  # the learner drops its data each iteration, as a training loop does
            collects += 1
            learner, kids = rss_mb()
            if learner + kids > peak[0]:
                peak = (learner + kids, learner, kids)
            samples.append((episodes, round(learner, 1), round(kids, 1)))
            if at_10 is None and episodes >= 10:
                at_10 = {"episodes": episodes, "peak_total_mb": peak[0], "learner_mb": peak[1], "children_mb": peak[2]}
        recycled = s.recycled
        cache = combine_env_stats(s.env_stats())
    end = {"episodes": episodes, "peak_total_mb": peak[0], "learner_mb": peak[1], "children_mb": peak[2]}
    if at_10 is None:
        raise RuntimeError("fewer than 10 episodes collected; raise --episodes")
    return {"settings": {"backend": args.backend, "raster": args.raster, "workers": args.workers, "horizon": args.horizon,
                         "episodes": args.episodes, "task_switch": "every collection",
                         "distinct_maps": "new map seed per task" if args.maps == 0 else args.maps},
            "after_10": at_10, "after_all": end, "growth_mb": end["peak_total_mb"] - at_10["peak_total_mb"],
            "collections": collects, "workers_recycled_for_memory": recycled, "seconds": round(time.perf_counter() - t0, 1),
            "map_cache": cfg.map_cache, "pool": args.pool, "map_cache_stats": cache,
            "samples_episodes_learner_children_mb": samples[:: max(1, len(samples) // 50)]}


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--backend", choices=("point", "metadrive"), default="point", help="env backend")
    p.add_argument("--raster", choices=("metadrive", "adaptdrive"), default="metadrive",
                   help="MetaDrive top-down renderer (env.raster)")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--episodes", type=int, default=None, help="episodes in all (default point 1000, metadrive 100)")
    p.add_argument("--horizon", type=int, default=None, help="episode horizon = steps per collection (point 20, metadrive 60)")
    p.add_argument("--maps", type=int, default=0, help="cycle through this many map seeds (0: a new one per task)")
    p.add_argument("--pool", type=int, default=0, help="draw every episode's map from this many map seeds (0: off)")
    p.add_argument("--map-cache", type=int, nargs="+", default=None, help="with --pool: env.map_cache sizes to run "
                                                                         "(each in fresh workers)")
    p.add_argument("--quick", action="store_true", help="fewer episodes (point 200, metadrive 20)")
    p.add_argument("--out", default=None, help="result JSON (default benchmarks/results/memory.json)")
    args = p.parse_args(argv)
    md = args.backend == "metadrive"
    if args.episodes is None:
        args.episodes = (20 if md else 200) if args.quick else (100 if md else 1000)
    if args.horizon is None:
        args.horizon = 60 if md else 20
    return args


def pool_main(args: argparse.Namespace) -> int:
    """One run per map-cache size; the memory of a cached map from the largest against the smallest."""
    sizes = sorted(args.map_cache or [EnvConfig().map_cache])
    runs = {str(c): run(args, c) for c in sizes}
    lo, hi = runs[str(sizes[0])], runs[str(sizes[-1])]
    per_map = ((hi["after_all"]["children_mb"] - lo["after_all"]["children_mb"]) / (args.workers * (sizes[-1] - sizes[0]))
               if sizes[-1] > sizes[0] else None)
    res = {"pool": args.pool, "map_cache_sizes": sizes, "runs": runs, "per_cached_map_mb": per_map}
    name = f"memory_{args.backend}_pool{args.pool}" if not args.quick else f"memory_{args.backend}_pool_quick"
    path = write_result(name, res, args.out)
    for c, r in runs.items():
        st = r["map_cache_stats"] or {}
        print(f"map_cache {c}: peak {r['after_all']['peak_total_mb']:.1f} MB (children {r['after_all']['children_mb']:.1f}) "
              f"after {r['after_all']['episodes']} episodes, growth {r['growth_mb']:+.1f} MB; hit rate {st.get('hit_rate')}")
    print(f"per cached map: {per_map if per_map is None else round(per_map, 2)} MB; wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.pool:
        return pool_main(args)
    res = run(args)
    name = "memory" if args.backend == "point" else f"memory_{args.backend}"
    path = write_result(name if args.raster == "metadrive" else f"{name}_raster_{args.raster}", res, args.out)
    a, b = res["after_10"], res["after_all"]
    print(f"peak RSS after {a['episodes']} episodes: {a['peak_total_mb']:.1f} MB "
          f"(learner {a['learner_mb']:.1f}, children {a['children_mb']:.1f}); after {b['episodes']}: "
          f"{b['peak_total_mb']:.1f} MB (learner {b['learner_mb']:.1f}, children {b['children_mb']:.1f}); "
          f"growth {res['growth_mb']:+.1f} MB")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
