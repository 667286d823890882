"""Are a stream's fixed evaluation episodes the same whichever streams are evaluated beside it? (issue 23)

The selection compares rules whose streams are batched differently, so at point 0 (no update yet)
every rule's stream on a task must drive the same episodes. This drives the point-0 evaluation of
one frozen policy (``--agent``, default ``zoo:pre-drawn``) on the drawn suite's
``validation-showers`` and ``validation-twilight`` (rain and low sun: conditions whose perception
noise follows from the reset seed) in three layouts -- both tasks, both reversed, one alone -- with
the same adaptation seed and eval seed, 2 episodes each, and reports whether each task's episodes
(reward, length, success) are identical across the layouts. Before 2026-12-23 they were not (an
episode's reset seed followed from its place in the batched evaluation call).

    python benchmarks/eval_pairing.py [--agent zoo:pre-drawn] [--out PATH]

Writes ``benchmarks/results/eval_pairing.json``. A few minutes on the 2-core VM (4 MetaDrive workers).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_result  # noqa: E402

TASKS = ["validation-showers", "validation-twilight"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", default="zoo:pre-drawn", help="checkpoint or zoo:NAME of the frozen policy")
    ap.add_argument("--out", default=None, help="JSON path (default benchmarks/results/eval_pairing.json)")
    args = ap.parse_args()

    from adaptdrive.config import AdaptConfig, load_config
    from adaptdrive.experiment import checkpoint_config, load_init
    from adaptdrive.learn.adapt import adapt_streams
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.rundir import load_checkpoint_file
    from adaptdrive.sampling.factory import make_sampler
    from adaptdrive.tasks import load_taskset
    from adaptdrive.zoo import resolve_checkpoint

    ckpt = str(resolve_checkpoint(args.agent))
    cfg = load_config(ROOT / "configs" / "learning.yaml", ["tasks=drawn", "sampler.inference=worker", "env.map_cache=16"])
    cfg, _ = checkpoint_config(ckpt, cfg)
    nets = build_networks(cfg.env.obs_shape, cfg.model, seed=0)
    theta, phi, _ = load_init(load_checkpoint_file(ckpt), nets, 0)
    tasks = {t.name: t for t in load_taskset("drawn").validation}
    # one 250-step batch with a 1e-12 step: only point 0 (before any update) is read
    adapt = AdaptConfig(steps=250, steps_per_update=250, eval_steps=[0], eval_episodes=2, eval_stop="episode",
                        rule="ppo", lr=1e-12, critic_lr=1e-12)
    layouts = [TASKS, TASKS[::-1], TASKS[:1]]
    episodes: dict[str, list] = {}
    stream, evals = make_sampler(cfg.env, cfg.sampler, 0), make_sampler(cfg.env, cfg.sampler, 7919)
    try:
        for layout in layouts:
            res = adapt_streams(nets, [(theta, phi)] * len(layout), stream, [tasks[n] for n in layout], cfg.inner,
                                adapt, seed=3, eval_sampler=evals, eval_seed=5)
            for name, r in zip(layout, res, strict=True):
                episodes.setdefault(name, []).append(
                    [{"reward": e["reward"], "length": e["length"], "success": e["success"]}
                     for e in r.evaluations if e["at_steps"] == 0])
    finally:
        stream.close()
        evals.close()
    identical = {name: all(v == runs[0] for v in runs) for name, runs in episodes.items()}
    for name in TASKS:
        print(f"{name}: identical across {len(episodes[name])} layouts: {identical[name]}")
    path = write_result("eval_pairing", {"agent": args.agent, "layouts": layouts, "episodes": episodes,
                                         "identical": identical}, args.out)
    print(f"wrote {path}")
    return 0 if all(identical.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
