"""Cost of one meta-iteration's outer steps: Meta-RL's 10 x 4 against Pre-RL's 10 x 16 Adam steps (issue 23).

Synthetic data in the learning regime's shapes (``configs/learning.yaml`` + ``benchmarks/learning.py``):
state observation (259-d), MLP 256 x 256, 8 tasks x 256 pre-update + 256 validation transitions
(one env per task), GAE(0.95), gamma 0.995. Each configuration runs whole
:meth:`~adaptdrive.learn.meta.MetaLearner.iteration` calls on a sampler that returns random
segments (the policy's actions on random state vectors), and reports ``time/outer_s`` (the outer steps only: the re-adaptations from the
moved theta and the outer backward passes) and ``time/inner_s``; the first iteration is not
timed. One torch thread (the learning benchmark's ``sampler.learn_threads: 1``).

Configurations: ``tasks-10x4`` (the ``meta`` regime: 10 passes x 4 minibatches of 2 tasks),
``rows-10x16`` (``meta.outer_minibatch_by: rows``, every task in each of 160 steps, 16 rows of
each task's validation segment per step) second-order and first-order, first-order with the inner
step re-run once per pass instead of once per step (``meta.outer_readapt: pass``), and ``parity``
(the ``meta-parity`` regime's outer loop: rows 10 x 16, first-order, ``outer_readapt: pass``,
``pre_update_weight`` 1, ``critic: regress``). Configurations with ``outer_readapt: pass`` run each
outer step's tasks as one batched pass (``MetaLearner(batched_outer=True)``, the default, from
2026-12-23 on; entries dated before ran them one by one); ``parity-per-task`` is ``parity`` on the
per-task path (``batched_outer=False``), the same gradients summed in another order.

    python benchmarks/outer_steps.py [--iterations N] [--configs NAME ...]

Writes ``benchmarks/results/outer_steps.json`` (the configurations run replace their entries; each
entry records its date, the load average and the configurations timed in the same run).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import write_result  # noqa: E402

from adaptdrive.config import InnerConfig, MetaConfig, ModelConfig  # noqa: E402
from adaptdrive.learn.meta import MetaLearner  # noqa: E402
from adaptdrive.learn.policy import build_networks  # noqa: E402
from adaptdrive.sampling.base import Segment  # noqa: E402
from adaptdrive.tasks import DrivingTask  # noqa: E402

OBS = (259,)
TASKS = [DrivingTask(name=f"t{i}", horizon=1000) for i in range(8)]
INNER = InnerConfig(alpha=0.1, omega=0.05, gamma=0.995, advantage="gae", gae_lambda=0.95, segment_steps=256)
BASE = {"meta_batch": 8, "beta": 1e-3, "outer_steps": 10}
CONFIGS = {
    "tasks-10x4": dict(BASE, outer_minibatches=4),
    "rows-10x16": dict(BASE, outer_minibatches=16, outer_minibatch_by="rows"),
    "rows-10x16-first-order": dict(BASE, outer_minibatches=16, outer_minibatch_by="rows", variant="first_order"),
    "rows-10x16-first-order-pass": dict(BASE, outer_minibatches=16, outer_minibatch_by="rows", variant="first_order",
                                        outer_readapt="pass"),
    "parity": dict(BASE, outer_minibatches=16, outer_minibatch_by="rows", variant="first_order", outer_readapt="pass",
                   pre_update_weight=1.0, critic="regress"),
}
CONFIGS["parity-per-task"] = CONFIGS["parity"]
#: configurations run with ``batched_outer=False``
PER_TASK = {"parity-per-task"}


class RandomSampler:
    """Random state vectors, the policy's actions (so behaviour log-probs are the policy's), a few episode ends."""

    num_envs = 8

    def collect(self, act, tasks: Sequence[DrivingTask], steps: int, envs_per_task: int = 1, reset: bool = True,
                seed: int | None = None) -> list[Segment]:
        rng = np.random.default_rng(seed)
        out = []
        for i, t in enumerate(tasks):
            T, E = steps, envs_per_task
            term = rng.random((T, E)) < 0.004
            finals = {(int(a), int(b)): rng.normal(size=OBS).astype(np.float32)
                      for a, b in zip(*np.nonzero(term), strict=True)}
            obs = rng.normal(size=(T, E) + OBS).astype(np.float32)
            actions = np.stack([act(obs[s], np.full(E, i))[0] for s in range(T)]).astype(np.float32)
            out.append(Segment(task=t, obs=obs, actions=actions,
                               rewards=rng.normal(0.1, 0.5, (T, E)).astype(np.float32), terminated=term,
                               truncated=np.zeros((T, E), bool), last_obs=rng.normal(size=(E,) + OBS).astype(np.float32),
                               final_obs=finals))
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=3, help="timed iterations per configuration")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    args = ap.parse_args()
    torch.set_num_threads(1)
    nets = build_networks(OBS, ModelConfig(mlp_hidden=[256, 256], init_log_std=-1.5), seed=0)
    sampler = RandomSampler()
    results = {}
    for name in args.configs:
        ml = MetaLearner(nets, INNER, MetaConfig(**CONFIGS[name]), seed=0, batched_outer=name not in PER_TASK)
        outer, inner, steps = [], [], 0.0
        for it in range(args.iterations + 1):
            d = ml.iteration(sampler, TASKS, seed=it).as_dict()
            if it:
                outer.append(d["time/outer_s"])
                inner.append(d["time/inner_s"])
                steps = d.get("meta/outer_updates", 0.0)
        results[name] = {"config": CONFIGS[name], "batched_outer": name not in PER_TASK, "outer_updates": steps, "outer_s": [round(x, 3) for x in outer],
                         "outer_s_median": round(statistics.median(outer), 3),
                         "inner_s_median": round(statistics.median(inner), 3)}
        print(f"{name}: {steps:.0f} outer Adam steps, outer {statistics.median(outer):.2f} s per iteration "
              f"(median of {len(outer)}), inner {statistics.median(inner):.2f} s", flush=True)
    import json
    import os

    from _common import RESULTS

    # configurations not run now keep their last measurement (each entry carries its date and load)
    old = RESULTS / "outer_steps.json"
    kept = json.loads(old.read_text()).get("results", {}) if old.exists() else {}
    stamp = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "loadavg": list(os.getloadavg()),
             "configs_run_together": list(args.configs)}
    merged = {**kept, **{k: {**v, **stamp} for k, v in results.items()}}
    path = write_result("outer_steps", {"threads": 1, "iterations": args.iterations, "results": merged})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
