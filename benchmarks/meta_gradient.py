"""Cost of one meta-gradient (eq. 9): adaptdrive against a plain reference loop, same network and data.

Setup: a meta-batch of 8 tasks x 200 transitions (T=50 steps x E=4 envs), synthetic observations
of shape (5, 64, 64), the default :class:`~adaptdrive.config.ModelConfig` CNNs, one inner step.
The *reference* is written here the way learn2learn computes MAML: per task,
``functional_call`` + ``autograd.grad(create_graph=True)`` for the critic and the policy step,
theta' = theta + alpha g, the validation loss, and one backward per task. Its n-step TD targets are
a plain Python loop. adaptdrive's :func:`adaptdrive.learn.meta.meta_gradient` must give the same
gradients (max abs difference reported; 1e-5 relative required) in no more time. First-order and
head-only (ANIL) times are reported too (target: head-only >= 3x faster than full second order).

Usage::

    python benchmarks/meta_gradient.py [--quick] [--repeats N] [--threads N] [--out PATH]

``--quick`` (one timed repeat) runs in well under a minute. The machine may be shared: the JSON
records the load average.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import write_result  # noqa: E402
from torch.func import functional_call  # noqa: E402

from adaptdrive.config import InnerConfig, MetaConfig, ModelConfig  # noqa: E402
from adaptdrive.learn.inner import SegmentTensors, segment_tensors  # noqa: E402
from adaptdrive.learn.meta import meta_gradient  # noqa: E402
from adaptdrive.learn.policy import Networks, Params, build_networks  # noqa: E402
from adaptdrive.sampling.base import Segment  # noqa: E402
from adaptdrive.tasks import DrivingTask  # noqa: E402

OBS = (5, 64, 64)
TASKS, T, E = 8, 50, 4
INNER = InnerConfig(alpha=0.1, omega=0.05, gamma=0.99, n_step=10, max_grad_norm=0.0, entropy_coef=0.01)


def synthetic(rng: np.random.Generator, nets: Networks) -> SegmentTensors:
    """One task's segment: random rasters, actions, rewards, a few terminations (no truncation)."""
    term = rng.random((T, E)) < 0.02
    seg = Segment(task=DrivingTask(name="bench"), obs=rng.integers(0, 256, (T, E) + OBS, dtype=np.uint8),
                  actions=rng.normal(size=(T, E, 2)).astype(np.float32),
                  rewards=rng.normal(size=(T, E)).astype(np.float32), terminated=term,
                  truncated=np.zeros((T, E), bool), last_obs=rng.integers(0, 256, (E,) + OBS, dtype=np.uint8))
    return segment_tensors(seg, nets)


# ------------------------------------------------------------------------------------ reference
def ref_targets(r: np.ndarray, v: np.ndarray, last: np.ndarray, term: np.ndarray, gamma: float, n: int) -> np.ndarray:
    """Plain loop of eq. 6 (terminations cut, bootstrap inside the segment and at its end)."""
    boot = np.concatenate([v[1:], last[None]], 0)
    out = np.zeros_like(r)
    for e in range(r.shape[1]):
        for t in range(r.shape[0]):
            g, j = 0.0, t
            while True:
                g += gamma ** (j - t) * r[j, e]
                if term[j, e]:
                    break
                if j == r.shape[0] - 1 or j - t + 1 == n:
                    g += gamma ** (j - t + 1) * boot[j, e]
                    break
                j += 1
            out[t, e] = g
    return out


def ref_critic(nets: Networks, phi: Params, b: SegmentTensors) -> torch.Tensor:
    v_all = functional_call(nets.value, phi, (torch.cat([b.obs, b.boot_obs], 0),))
    v = v_all[: T * E].reshape(T, E)
    g = ref_targets(b.rewards.numpy(), v.detach().numpy(), v_all[T * E:].detach().numpy(), b.terminated.numpy(),
                    INNER.gamma, INNER.n_step)
    return torch.as_tensor(g, dtype=v.dtype) - v


def ref_logp_entropy(nets: Networks, theta: Params, b: SegmentTensors) -> tuple[torch.Tensor, torch.Tensor]:
    mu, log_std = functional_call(nets.policy, theta, (b.obs,))
    log_std = torch.clamp(log_std, min=nets.model.min_log_std).expand_as(mu)
    z = (b.actions - mu) / log_std.exp()
    logp = (-0.5 * z ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
    ent = (0.5 + 0.5 * np.log(2 * np.pi) + log_std).sum(-1)
    return logp, ent


def norm(x: torch.Tensor) -> torch.Tensor:
    x = x.detach().reshape(-1)
    return (x - x.mean()) / (x.std() + 1e-8)


def reference(nets: Networks, theta: Params, phi: Params, pre: list[SegmentTensors], val: list[SegmentTensors],
              second_order: bool = True) -> None:
    """learn2learn-style loop: adapt each task with autograd.grad(create_graph), backward per task."""
    for b, vb in zip(pre, val, strict=False):
        d = ref_critic(nets, phi, b)
        keys_v = list(phi)
        gv = torch.autograd.grad(0.5 * (d * d).mean(), [phi[k] for k in keys_v], create_graph=second_order)
        phi_i = {k: phi[k] - INNER.omega * g for k, g in zip(keys_v, gv, strict=False)}
        logp, ent = ref_logp_entropy(nets, theta, b)
        obj = (logp * norm(d)).mean() + INNER.entropy_coef * ent.mean()
        keys = list(theta)
        gp = torch.autograd.grad(obj, [theta[k] for k in keys], create_graph=second_order)
        theta_i = {k: theta[k] + INNER.alpha * g for k, g in zip(keys, gp, strict=False)}
        d_val = ref_critic(nets, phi_i, vb)
        logp_val, _ = ref_logp_entropy(nets, theta_i, vb)
        loss = -(logp_val * norm(d_val)).mean() + 0.5 * (d_val * d_val).mean()
        (loss / len(pre)).backward()


# ------------------------------------------------------------------------------------ timing
def timed_interleaved(fns: dict[str, object], params: list[torch.Tensor], repeats: int
                      ) -> tuple[dict[str, float], dict[str, list[torch.Tensor]]]:
    """Median seconds of each ``fn()`` after one warm-up round; candidates run interleaved in rotating
    order (so load from other users of a shared machine hits them alike); gradients of the last run."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    grads: dict[str, list[torch.Tensor]] = {}
    names = list(fns)
    for i in range(repeats + 1):
        order = names[i % len(names):] + names[:i % len(names)]
        for name in order:
            for p in params:
                p.grad = None
            t0 = time.perf_counter()
            fns[name]()
            if i:
                times[name].append(time.perf_counter() - t0)
            grads[name] = [p.grad.clone() for p in params]
    return {k: statistics.median(v) for k, v in times.items()}, grads


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one timed repeat (< 1 min)")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out", default=None, help="JSON output path (default benchmarks/results/meta_gradient.json)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    repeats = 1 if args.quick else args.repeats
    nets = build_networks(OBS, ModelConfig(), seed=0)
    theta, phi = nets.init_params(0)
    rng = np.random.default_rng(0)
    pre = [synthetic(rng, nets) for _ in range(TASKS)]
    val = [synthetic(rng, nets) for _ in range(TASKS)]
    params = list(theta.values()) + list(phi.values())
    fns = {
        "reference_second_order_s": lambda: reference(nets, theta, phi, pre, val),
        "adaptdrive_second_order_s": lambda: meta_gradient(nets, theta, phi, pre, val, INNER,
                                                           MetaConfig(variant="second_order")),
        "reference_first_order_s": lambda: reference(nets, theta, phi, pre, val, False),
        "adaptdrive_first_order_s": lambda: meta_gradient(nets, theta, phi, pre, val, INNER,
                                                          MetaConfig(variant="first_order")),
        "adaptdrive_head_only_s": lambda: meta_gradient(nets, theta, phi, pre, val, INNER,
                                                        MetaConfig(variant="head_only")),
    }
    res, g = timed_interleaved(fns, params, repeats)
    g_ref, g_ad = g["reference_second_order_s"], g["adaptdrive_second_order_s"]
    g_ref_fo, g_fo = g["reference_first_order_s"], g["adaptdrive_first_order_s"]
    diff = max(float((a - b).abs().max()) for a, b in zip(g_ref, g_ad, strict=False))
    scale = max(float(a.abs().max()) for a in g_ref)
    rel = max(float(((a - b).abs().max()) / (a.abs().max() + 1e-12)) for a, b in zip(g_ref, g_ad, strict=False))
    diff_fo = max(float((a - b).abs().max()) for a, b in zip(g_ref_fo, g_fo, strict=False))
    out = {
        "setup": {"tasks": TASKS, "transitions_per_task": T * E, "obs_shape": list(OBS),
                  "model": {"channels": nets.model.channels, "hidden": nets.model.hidden},
                  "inner_steps": 1, "torch_threads": torch.get_num_threads(), "repeats": repeats},
        "seconds": res,
        "max_abs_grad_diff_second_order": diff, "max_abs_grad": scale, "max_rel_grad_diff_per_tensor": rel,
        "max_abs_grad_diff_first_order": diff_fo,
        "adaptdrive_vs_reference_second_order": res["adaptdrive_second_order_s"] / res["reference_second_order_s"],
        "second_order_over_head_only": res["adaptdrive_second_order_s"] / res["adaptdrive_head_only_s"],
        "second_order_over_first_order": res["adaptdrive_second_order_s"] / res["adaptdrive_first_order_s"],
        "agree_1e-5_relative": bool(diff <= 1e-5 * scale),
        "note": "shared 2-core machine: other developers load the CPU (see machine.loadavg_1_5_15)",
    }
    path = write_result("meta_gradient", out, args.out)
    for k, v in res.items():
        print(f"{k:32s} {v:8.3f} s")
    print(f"max |grad diff| second order {diff:.3e} (max |grad| {scale:.3e}, worst per-tensor relative {rel:.2e})")
    print(f"max |grad diff| first order  {diff_fo:.3e}")
    print(f"adaptdrive / reference (2nd order) {out['adaptdrive_vs_reference_second_order']:.2f}; "
          f"2nd order / head-only {out['second_order_over_head_only']:.2f}; "
          f"2nd / 1st order {out['second_order_over_first_order']:.2f}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
