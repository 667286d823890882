"""How much could a one-number adaptation win? The throttle offset's headroom per condition (issue 23).

Gradient fine-tuning of every weight (PPO at 3e-5 to 3e-4, head-only, 10k to 50k env steps) left
the unseen conditions of the drawn suite flat (docs/results.md, the adaptation benchmark). Before
building a rule that adapts a few numbers only, this measures what the simplest such number could
buy at best: the policy's pre-``tanh`` throttle mean shifted by a constant ``b`` (``mu.bias`` of
the throttle/brake output; ``b < 0`` drives slower and brakes earlier, the cautious driver an icy
road or dense traffic asks for), no learning, every other weight as trained.

For each condition of ``--groups`` and each offset of ``--offsets``: ``--episodes`` mean-action
episodes on distinct maps (the same maps for every offset: :func:`adaptdrive.tasks.distinct_draws`
keyed by the condition's name, as the adaptation benchmark's fixed evaluation scenarios; separate
reset seeds from that benchmark's). It reports per condition the success at every offset, the
**oracle** offset (the best per condition, chosen on the very episodes it is scored on: an upper
bound of what adapting this number could give, never a result), and the best single offset of the
validation group applied everywhere (a non-adaptive "drive more cautiously", chosen on validation).
Each offset's mean episode reward is recorded beside its success, and its mean *discounted* return
from the episode's start at the config's ``inner.gamma`` (the objective a learner climbs): a rule
that adapts by the reward can find only an offset that objective prefers.

    python benchmarks/adapt_headroom.py --checkpoint zoo:pre-drawn --episodes 16

Writes ``benchmarks/results/adapt_headroom.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_result  # noqa: E402

#: The action entry the offset moves: MetaDrive's action is (steering, throttle/brake).
THROTTLE = 1


def offset_theta(theta: dict, b: float) -> dict:
    """``theta`` with ``b`` added to the throttle entry of ``mu.bias`` (a copy; ``theta`` untouched)."""
    out = dict(theta)
    bias = theta["mu.bias"].detach().clone()
    bias[THROTTLE] += b
    out["mu.bias"] = bias
    return out


class DiscountingSampler:
    """A sampler proxy for :func:`~adaptdrive.learn.evaluate.evaluate_episodes` that also sums each episode's discounted reward.

    ``evaluate_episodes`` drives a round of envs in chunks that continue the same episodes (one env per
    scenario); this proxy keeps, per env of the round, sum_t gamma^t r_t over the steps up to and
    including its first episode end (``returns``, in scenario order), the objective a learner with
    discount ``gamma`` climbs from the episode's start.
    """

    def __init__(self, sampler: Any, gamma: float) -> None:
        self.sampler, self.gamma = sampler, float(gamma)
        self.num_envs = getattr(sampler, "num_envs", 1)
        self.returns: list[float] = []
        self._round: list[list[float]] = []  # per env of the round: [discounted sum, steps so far, ended]

    def collect(self, act: Any, tasks: Any, steps: int, **kw: Any) -> Any:
        if kw.get("reset"):
            self.returns += [r for r, _, _ in self._round]
            self._round = [[0.0, 0, 0] for _ in tasks]
        segs = self.sampler.collect(act, tasks, steps, **kw)
        for acc, seg in zip(self._round, segs, strict=True):
            rewards, dones = seg.rewards[:, 0], seg.dones[:, 0]
            for r, d in zip(rewards, dones, strict=True):
                if acc[2]:
                    break
                acc[0] += self.gamma ** acc[1] * float(r)
                acc[1] += 1
                acc[2] = int(bool(d))
        return segs

    def finish(self) -> list[float]:
        """The discounted returns of every episode since the last call, in order."""
        out, self.returns, self._round = self.returns + [r for r, _, _ in self._round], [], []
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="zoo:pre-drawn")
    ap.add_argument("--config", default="configs/learning.yaml")
    ap.add_argument("--tasks", default="drawn")
    ap.add_argument("--groups", nargs="+", default=["validation", "unseen"])
    ap.add_argument("--offsets", nargs="+", type=float, default=[-0.6, -0.3, 0.0, 0.3])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root", default="runs/adapt_headroom")
    ap.add_argument("--out", default=None, help="output path (default: benchmarks/results/adapt_headroom.json)")
    args = ap.parse_args()
    if 0.0 not in args.offsets:
        raise SystemExit("--offsets must include 0 (the policy as trained)")

    from adaptdrive.config import load_config
    from adaptdrive.experiment import checkpoint_config, derive_seed, load_init, open_experiment
    from adaptdrive.learn.adapt import scenario_key
    from adaptdrive.learn.evaluate import evaluate_episodes, group_summary
    from adaptdrive.learn.policy import make_act_fn
    from adaptdrive.tasks import distinct_draws

    cfg = load_config(args.config, [f"tasks={args.tasks}", f"run.root={args.root}", "run.tensorboard=false"])
    cfg, state = checkpoint_config(args.checkpoint, cfg)
    exp = open_experiment(cfg, "evaluate", quiet=True)
    t0 = time.time()
    cells: dict[str, dict[str, Any]] = {}
    try:
        nets = exp.networks(cfg.seed)
        theta, _phi, method = load_init(state, nets, cfg.seed)
        for group in args.groups:
            for task in exp.taskset.group(group):
                # distinct maps, the same for every offset; reset seeds apart from the adaptation benchmark's
                scenarios = distinct_draws([task], args.episodes, scenario_key(1000 + args.seed, task.name))
                reset = derive_seed(41, args.seed)
                row: dict[str, Any] = {"group": group, "offsets": {}}
                for b in args.offsets:
                    th = offset_theta(theta, b)
                    disc = DiscountingSampler(exp.sampler, cfg.inner.gamma)
                    rows = evaluate_episodes(lambda ix, th=th: make_act_fn(nets, [th] * len(ix), deterministic=True),
                                             disc, scenarios, seed=reset)
                    s = {**group_summary(rows), "discounted_return": float(sum(disc.finish()) / len(rows))}
                    row["offsets"][str(b)] = {k: s[k] for k in ("success_rate", "reward", "discounted_return", "collision_rate",
                                                                "off_road_rate", "route_completion",
                                                                "mean_speed_kmh")}
                    row["offsets"][str(b)]["successes"] = [bool(r["success"]) for r in rows]
                    print(f"{task.name:28s} b={b:+.2f}: success {s['success_rate']:.2f} reward {s['reward']:.1f} "
                          f"discounted {s['discounted_return']:.1f} collision "
                          f"{s['collision_rate']:.2f} off road {s['off_road_rate']:.2f} "
                          f"{s['mean_speed_kmh']:.1f} km/h", flush=True)
                cells[task.name] = row
    finally:
        exp.close()
    summary = summarise(cells, args.offsets, args.groups)
    write_result("adapt_headroom", {"checkpoint": args.checkpoint, "method": method, "episodes": args.episodes,
                            "offsets": args.offsets, "summary": summary, "conditions": cells,
                            "wall_s": round(time.time() - t0, 1)},
                 out=args.out)
    for g, s in summary.items():
        print(f"{g}: as trained {s['as_trained']:.2f}, oracle per condition {s['oracle']:.2f} "
              f"(+{s['oracle'] - s['as_trained']:.2f}), validation's offset {s['validation_offset']:+.2f}: "
              f"{s['at_validation_offset']:.2f}")
    return 0


def summarise(cells: dict[str, dict[str, Any]], offsets: list[float], groups: list[str]) -> dict[str, Any]:
    """Per group: success as trained, with the per-condition oracle offset, and at validation's best single offset."""
    def mean_at(group: str, key: str) -> float:
        rows = [c for c in cells.values() if c["group"] == group]
        return sum(c["offsets"][key]["success_rate"] for c in rows) / max(len(rows), 1)

    ref = "validation" if "validation" in groups else groups[0]
    best_single = max(offsets, key=lambda b: (mean_at(ref, str(b)), -abs(b)))
    out: dict[str, Any] = {}
    for g in groups:
        rows = [c for c in cells.values() if c["group"] == g]
        oracle = [max(c["offsets"][str(b)]["success_rate"] for b in offsets) for c in rows]
        out[g] = {"conditions": len(rows), "as_trained": mean_at(g, "0.0"),
                  "oracle": sum(oracle) / max(len(oracle), 1),
                  "oracle_offsets": {n: max(offsets, key=lambda b, c=c: (c["offsets"][str(b)]["success_rate"], -abs(b)))
                                     for n, c in cells.items() if c["group"] == g},
                  "validation_offset": best_single, "at_validation_offset": mean_at(g, str(best_single)),
                  "per_offset": {str(b): mean_at(g, str(b)) for b in offsets}}
    return out


if __name__ == "__main__":
    raise SystemExit(main())
