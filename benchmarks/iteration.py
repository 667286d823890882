"""One full meta-iteration (sampling + inner + outer), broken down by phase, per meta-gradient variant.

Meta-batch of 8 seen tasks, ``--steps`` env steps per task for the pre-update and for the
validation segment, on the process sampler (one engine per worker), the CNN policy of the default
config. Reports per variant the median over ``--iterations`` of sampling, inner and outer time and
the env steps per second of wall time overall.

    python benchmarks/iteration.py                  # MetaDrive, 2 workers, 8 tasks x 100 steps
    python benchmarks/iteration.py --quick          # < 1 min (point backend)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_result  # noqa: E402

VARIANTS = ("second_order", "first_order", "head_only", "meta_sgd")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", choices=["metadrive", "point"], default="metadrive")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tasks", type=int, default=8, help="meta-batch size (default 8)")
    ap.add_argument("--steps", type=int, default=100, help="env steps per task per segment (default 100)")
    ap.add_argument("--iterations", type=int, default=2, help="timed iterations per variant (default 2)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--learn-threads", type=int, default=0,
                    help="torch threads for the updates between collections (default 0: all cores, as adaptdrive does)")
    ap.add_argument("--quick", action="store_true", help="point backend, 1 iteration, 50 steps")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.quick:
        args.backend, args.iterations, args.steps = "point", 1, 50

    import numpy as np

    from adaptdrive.config import InnerConfig, MetaConfig, ModelConfig
    from adaptdrive.envs.base import EnvConfig
    from adaptdrive.learn.meta import MetaLearner
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.sampling.factory import PhaseThreads
    from adaptdrive.sampling.workers import ProcessSampler, available_cpus, learner_threads
    from adaptdrive.tasks import load_taskset

    suite = load_taskset("urban" if args.backend == "metadrive" else "point")
    tasks = [suite.seen[i % len(suite.seen)] for i in range(args.tasks)]
    env_cfg = EnvConfig(backend=args.backend)
    inner = InnerConfig(segment_steps=args.steps)
    threads = learner_threads(args.workers)
    learn_threads = args.learn_threads or available_cpus()
    results = {}
    with ProcessSampler(env_cfg, num_workers=args.workers, seed=0) as workers:
        sampler = PhaseThreads(workers, threads, learn_threads)  # as adaptdrive's Experiment runs it
        sampler.collect(lambda o, t: (np.zeros((len(o), 2), np.float32), {}), tasks[: args.workers], 5)  # warm-up
        for variant in args.variants:
            nets = build_networks(env_cfg.obs_shape, ModelConfig(), seed=0)
            learner = MetaLearner(nets, inner, MetaConfig(meta_batch=args.tasks, variant=variant), seed=0)
            rows = []
            for it in range(args.iterations + 1):
                t0 = time.perf_counter()
                stats = learner.iteration(sampler, tasks, seed=it)
                wall = time.perf_counter() - t0
                if it == 0 and args.iterations > 1:
                    continue  # the first iteration also pays set_task/map generation on every worker
                rows.append({"wall_s": wall, "sample_s": stats.time_sample, "inner_s": stats.time_inner,
                             "outer_s": stats.time_outer, "env_steps": stats.env_steps})
            med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
            med["learn_s"] = med["inner_s"] + med["outer_s"]
            med["env_steps_per_s"] = med["env_steps"] / med["wall_s"]
            results[variant] = {k: round(v, 3) for k, v in med.items()}
            print(f"{variant:13s} wall {med['wall_s']:6.2f} s  sample {med['sample_s']:6.2f}  inner {med['inner_s']:5.2f}"
                  f"  outer {med['outer_s']:5.2f}  {med['env_steps_per_s']:6.1f} env steps/s", flush=True)
    data = {"backend": args.backend, "workers": args.workers, "meta_batch": args.tasks, "steps_per_segment": args.steps,
            "iterations": args.iterations, "torch_threads": threads, "learn_threads": learn_threads,
            "variants": results}
    name = "iteration_quick" if args.quick else f"iteration_{args.backend}"
    path = write_result(name, data, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
