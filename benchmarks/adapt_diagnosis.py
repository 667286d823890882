"""Why test-time adaptation hurt trained initialisations (issue 8's v1 run): one task, several update rules.

Loads the Meta-RL and Pre-RL checkpoints of one seed of a paper run and adapts both (two streams,
one env each) on one **seen** task for ``--steps`` env steps under each condition below, the rest
of the protocol as in the run's config (20 steps per update). Seen tasks only: the conditions
chose the v2 test-time rule, and choosing on unseen tasks would be tuning on the test set.

Conditions (policy step ``lr``, critic step ``critic_lr``):

* ``frozen``: no learning (step sizes 1e-12): what the initialisations do as they are;
* ``v1``: the v1 rule, alpha 0.1 / omega 0.05 (critic gradient clipped, as the code now does; the
  v1 code without that clip diverged to NaN);
* ``scaled``: alpha and omega scaled by the batch ratio 20 / 100 (0.02 / 0.01);
* ``grad``, ``flipped``, ``random``: the critic frozen, a policy step of 0.002 along the policy
  gradient, against it, or along a random direction of the same norm: does the gradient
  *direction* do the damage, or any perturbation?
* ``v2``: ``scaled`` with the KL trust region of 0.01 per update (the v2 rule).

Each condition reports the mean episode reward over the run, over its second half, the number of
episodes and the median policy-gradient norm.

    python benchmarks/adapt_diagnosis.py --run runs/paper-embedded-v1 --seed 0 --steps 1500
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Iterator

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import write_result  # noqa: E402

CONDITIONS: dict[str, dict[str, Any]] = {
    "frozen": {"lr": 1e-12, "critic_lr": 1e-12},
    "v1": {"lr": 0.1, "critic_lr": 0.05},
    "scaled": {"lr": 0.02, "critic_lr": 0.01},
    "grad": {"lr": 0.002, "critic_lr": 1e-12, "direction": "grad"},
    "flipped": {"lr": 0.002, "critic_lr": 1e-12, "direction": "flipped"},
    "random": {"lr": 0.002, "critic_lr": 1e-12, "direction": "random"},
    "v2": {"lr": 0.02, "critic_lr": 0.01, "max_kl": 0.01},
}


@contextlib.contextmanager
def step_direction(mode: str) -> Iterator[None]:
    """Replace the test-time policy step by its negative or by a random step of the same norm."""
    import torch

    import adaptdrive.learn.adapt as adapt_mod

    original = adapt_mod.inner_step
    gen = torch.Generator().manual_seed(0)

    def patched(nets: Any, theta: Any, phi: Any, batch: Any, inner: Any, **kw: Any) -> Any:
        res = original(nets, theta, phi, batch, inner, **kw)
        d = {k: (res.theta[k] - theta[k]).detach() for k in theta}
        if mode == "flipped":
            res.theta = {k: theta[k] - d[k] for k in theta}
        elif mode == "random":
            norm = torch.sqrt(sum((v * v).sum() for v in d.values()))
            r = {k: torch.randn(v.shape, generator=gen, dtype=v.dtype) for k, v in d.items()}
            rn = torch.sqrt(sum((v * v).sum() for v in r.values()))
            res.theta = {k: theta[k] + r[k] * norm / rn for k in theta}
        return res

    if mode != "grad":
        adapt_mod.inner_step = patched
    try:
        yield
    finally:
        adapt_mod.inner_step = original


def run(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from adaptdrive.config import load_config
    from adaptdrive.experiment import load_init
    from adaptdrive.learn.adapt import adapt_streams
    from adaptdrive.learn.policy import build_networks
    from adaptdrive.rundir import load_checkpoint_file
    from adaptdrive.sampling.factory import make_sampler
    from adaptdrive.tasks import load_taskset

    run_dir = Path(args.run)
    cfg = load_config(run_dir / "config.yaml")
    task = load_taskset(cfg.tasks).seen[args.task]
    nets = build_networks(cfg.env.obs_shape, cfg.model, device="cpu", seed=args.seed)
    inits = {}
    for phase in ("meta-train", "pretrain"):
        state = load_checkpoint_file(run_dir / "checkpoints" / f"{phase}-seed{args.seed}.pt")
        theta, phi, method = load_init(state, nets, args.seed)
        inits[method] = (theta, phi)
    names = args.conditions.split(",") if args.conditions else list(CONDITIONS)
    out: dict[str, Any] = {}
    sampler = make_sampler(cfg.env, cfg.sampler, args.seed)
    try:
        for name in names:
            spec = dict(CONDITIONS[name])
            direction = spec.pop("direction", "grad")
            adapt = dataclasses.replace(cfg.adapt, **{"steps": args.steps, "max_kl": 0.0, **spec})
            t0 = time.time()
            with step_direction(direction):
                res = adapt_streams(nets, [inits["meta"], inits["pre"]], sampler, [task, task], cfg.inner, adapt,
                                    seed=args.seed + 7)
            out[name] = {"settings": {**spec, "direction": direction}, "wall_s": round(time.time() - t0, 1)}
            for method, r in zip(("Meta-RL", "Pre-RL"), res, strict=True):
                rewards = [float(e["reward"]) for e in r.episodes]
                norms = [u["grad_norm"] for u in r.updates_log if "grad_norm" in u]
                out[name][method] = {
                    "episodes": len(rewards),
                    "mean_reward": float(np.mean(rewards)) if rewards else None,
                    "mean_reward_second_half": float(np.mean(rewards[len(rewards) // 2:])) if rewards else None,
                    "median_grad_norm": statistics.median(norms) if norms else None,
                    "rejected_updates": r.rejected}
            print(name, {m: out[name][m]["mean_reward"] for m in ("Meta-RL", "Pre-RL")}, flush=True)
    finally:
        sampler.close()
    return {"settings": {"run": str(run_dir), "seed": args.seed, "task": task.name, "steps": args.steps,
                         "steps_per_update": cfg.adapt.steps_per_update}, "conditions": out}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", default="runs/paper-embedded-v1", help="paper run directory with checkpoints")
    p.add_argument("--seed", type=int, default=0, help="seed whose checkpoints to load")
    p.add_argument("--task", type=int, default=0, help="index of the seen task")
    p.add_argument("--steps", type=int, default=1500, help="adaptation env steps per condition")
    p.add_argument("--conditions", default="", help=f"comma-separated subset of {','.join(CONDITIONS)}")
    p.add_argument("--out", default=None, help="result JSON (default benchmarks/results/adapt_diagnosis.json)")
    args = p.parse_args(argv)
    bad = set(filter(None, args.conditions.split(","))) - set(CONDITIONS)
    if bad:
        p.error(f"--conditions: unknown {sorted(bad)}; choose from {', '.join(CONDITIONS)}")
    path = write_result("adapt_diagnosis", run(args), args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
