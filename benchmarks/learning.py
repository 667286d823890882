"""Learning benchmark: do the agents drive? Success (mean action) against env steps, side by side.

Methods, each on the `urban` suite's seen tasks with the same env, reward and env-step budget:

* ``pre``: adaptdrive's Pre-RL on the state observation (``configs/learning.yaml``);
* ``meta``: adaptdrive's Meta-RL (MAML, eq. 9) on the same observation, evaluated after one inner
  step on each task (MAML's post-adaptation test) and before it;
* ``sb3``: Stable-Baselines3 PPO (what a user would pick instead) on ``adaptdrive.make_gym_env``,
  a task drawn per episode, 2 ``SubprocVecEnv`` workers, MLP 256x256;
* ``pre-cnn``: Pre-RL on the 64 px top-down view with the CNN (the paper's observation), drawn by
  adaptdrive's raster (``env.raster: adaptdrive``: the same frames as MetaDrive's, 2x the env steps/s).

The other methods (``pre-v1``, ``pre-std061``, ``pre-std037``, ``pre-std037-g995``, ``meta-v1``,
``meta-outer10``, ``sb3-paper-reward``) are the measured steps that led to the regime, each with
its overrides in :data:`OVERRIDES`; they train only when named in ``--methods``. ``meta-parity``
is Meta-RL at parity with Pre-RL's training (issue 23, docs/meta.md), on request too.

Every method is evaluated by the same procedure (:func:`adaptdrive.learn.evaluate.evaluate_act`):
one mean-action episode per seen task every ``--eval-every`` env steps. Each method's run lives
in ``--root`` and is resumed where it stopped (kill it, start the same command again).

    python benchmarks/learning.py                        # the four methods, the default budget
    python benchmarks/learning.py --methods pre sb3      # some of them
    python benchmarks/learning.py --report-only          # rebuild JSON + figure from the runs so far
    python benchmarks/learning.py --methods pre meta-parity --budget 307200 --root runs/learning-parity \
        --out learning_parity                            # the base-skill parity check, its own JSON
    python benchmarks/learning.py --quick                # every part at toy scale (~3 min)

Writes ``benchmarks/results/learning.json`` and ``learning.png`` (``learning_quick.*``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_result  # noqa: E402

METHODS = ("pre", "meta", "sb3", "pre-cnn", "pre-v1", "meta-v1", "pre-std061", "pre-std037", "pre-std037-g995",
           "meta-outer10", "sb3-paper-reward", "meta-parity", "meta-parity-a001")
#: The methods compared; the others are the measured steps that led to the regime (trained on request).
MAIN = ("pre", "meta", "sb3", "pre-cnn")
CONFIG = ROOT / "configs" / "learning.yaml"
#: Per-method overrides of configs/learning.yaml.
OVERRIDES: dict[str, list[str]] = {
    "pre": [],
    # what led there: the initial noise of the global default, sigma = exp(-0.5) = 0.61, gamma 0.99
    "pre-std061": ["model.init_log_std=-0.5", "inner.gamma=0.99"],
    # sigma = exp(-1) = 0.37, gamma 0.99
    "pre-std037": ["model.init_log_std=-1.0", "inner.gamma=0.99"],
    # sigma 0.37, gamma 0.995
    "pre-std037-g995": ["model.init_log_std=-1.0"],
    # the first Pre-RL regime: 2 of the 8 seen tasks per 1,024-step update, constant step sizes
    "pre-v1": ["pretrain.tasks_per_iteration=2", "pretrain.lr_schedule=constant", "model.init_log_std=-0.5",
               "inner.gamma=0.99"],
    # MAML on all 8 seen tasks per iteration (8 x 256 pre-update + 8 x 256 validation steps) with
    # 10 passes x 4 minibatches of 2 tasks = 40 outer Adam steps on each iteration's data
    # (ProMP-style clipped surrogate), with the workers acting themselves (sampler.inference);
    # it ran with sigma 0.37 and gamma 0.99, before the Pre-RL variants showed 0.22 / 0.995
    "meta": ["meta.iterations=100000", "meta.meta_batch=8", "inner.segment_steps=256", "inner.alpha=0.1",
             "inner.omega=0.05", "meta.beta=0.001", "meta.outer_steps=10", "meta.outer_minibatches=4",
             "sampler.inference=worker", "model.init_log_std=-1.0", "inner.gamma=0.99"],
    # Meta-RL at parity with Pre-RL (issue 23, docs/meta.md): 8 tasks x 256 + 256 steps (4,096 per
    # iteration, as Pre-RL's 8 x 512), 10 passes x 16 row minibatches = Pre-RL's 160 Adam steps per
    # iteration, every task in each; first-order with the inner update held per pass (outer steps
    # per iteration, benchmarks/outer_steps.py: 5.7 s for this outer loop, 42.6 s second-order at
    # 10 x 16, 2.5-2.6 s for meta's 40; docs/meta.md); Pre-RL's
    # step sizes and linear decay; the pre-update data in the outer loss (weight 1); the critic
    # regressed like Pre-RL's; sigma0 0.22 and gamma 0.995 as Pre-RL (configs/learning.yaml)
    "meta-parity": ["meta.iterations=100000", "meta.meta_batch=8", "inner.segment_steps=256", "inner.alpha=0.1",
                    "inner.omega=0.05", "meta.beta=0.0003", "meta.critic_lr=0.001", "meta.lr_schedule=linear",
                    "meta.outer_steps=10", "meta.outer_minibatches=16", "meta.outer_minibatch_by=rows",
                    "meta.variant=first_order", "meta.outer_readapt=pass", "meta.pre_update_weight=1.0",
                    "meta.critic=regress",
                    "sampler.inference=worker"],
    # the same with one full-batch step per pass (10 outer steps per iteration instead of 40)
    "meta-outer10": ["meta.iterations=100000", "meta.meta_batch=8", "inner.segment_steps=256", "inner.alpha=0.1",
                     "inner.omega=0.05", "meta.beta=0.001", "meta.outer_steps=10", "sampler.inference=worker",
                     "model.init_log_std=-1.0", "inner.gamma=0.99"],
    # the first Meta-RL regime: 2 tasks per iteration, one outer step (MAML as in the paper)
    "meta-v1": ["meta.iterations=100000", "meta.meta_batch=2", "inner.segment_steps=256", "inner.alpha=0.1",
                "inner.omega=0.05", "meta.beta=0.0003", "model.init_log_std=-0.5", "inner.gamma=0.99"],
    "pre-cnn": ["env.observation=topdown", "env.raster=adaptdrive", "pretrain.tasks_per_iteration=2",
                "pretrain.lr_schedule=constant", "model.init_log_std=-0.5", "inner.gamma=0.99"],
}
# meta-parity with a 10x smaller inner step (alpha 0.01, omega 0.005): at alpha 0.1 the inner step
# threw the policy off the road on every task (after it: route 0.02, segment return -51 against +188
# before, at 307k env steps; benchmarks/results/learning_parity.json); the initial noise here is
# sigma 0.22, not the 0.37 that alpha 0.1 was set for, and a log-prob gradient scales with 1/sigma^2
OVERRIDES["meta-parity-a001"] = [*(o for o in OVERRIDES["meta-parity"] if not o.startswith(("inner.alpha=", "inner.omega="))),
                                 "inner.alpha=0.01", "inner.omega=0.005"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=list(MAIN), choices=METHODS,
                    help="methods to train (default: the four compared; the variants on request)")
    ap.add_argument("--budget", type=int, default=1_000_000, help="env steps per method")
    ap.add_argument("--eval-every", type=int, default=25_600, help="env steps between evaluations")
    ap.add_argument("--root", default=str(ROOT / "runs" / "learning"))
    ap.add_argument("--out", default=None, help="results name under benchmarks/results (default learning, "
                                                "learning_quick); another name keeps learning.json as it is")
    ap.add_argument("--quick", action="store_true", help="toy budget (4,096 steps), 2 tasks evaluated")
    ap.add_argument("--report-only", action="store_true", help="no training: collect the runs' evaluations")
    args = ap.parse_args()
    if args.quick:
        args.budget, args.eval_every, args.root = 4096, 2048, str(ROOT / "runs" / "learning-quick")
    root = Path(args.root)
    walls = train_all(root, args, lambda m, root, args: (run_sb3 if m.startswith("sb3") else run_adaptdrive)(m, root, args))
    return publish(root, args, walls)


def train_all(root: Path, args: argparse.Namespace, train: Any) -> dict[str, float]:
    """``train(method, root, args)`` for each of ``args.methods`` (none with ``--report-only``); wall seconds each."""
    root.mkdir(parents=True, exist_ok=True)
    walls: dict[str, float] = {}
    if not args.report_only:
        for m in args.methods:
            t0 = time.time()
            train(m, root, args)
            walls[m] = round(time.time() - t0, 1)
    return walls


# ---------------------------------------------------------------------------------------- adaptdrive
def run_adaptdrive(method: str, root: Path, args: argparse.Namespace, overrides: list[str] | None = None,
                   budget: int | None = None) -> None:
    """``adaptdrive pretrain`` / ``meta-train`` with evaluations, resumed when its run exists.

    ``overrides`` (default: :data:`OVERRIDES` of the method) and ``budget`` (default
    ``args.budget``) let another benchmark run its own methods the same way
    (``benchmarks/generalization.py``).
    """
    phase = "meta-train" if method.startswith("meta") else "pretrain"
    run_dir = root / method
    overrides = OVERRIDES[method] if overrides is None else overrides
    budget = args.budget if budget is None else budget
    per_iter = _steps_per_iteration(method, phase, overrides)
    sets = [f"pretrain.env_step_budget={budget}", f"meta.env_step_budget={budget}",
            f"run.eval_every={max(1, args.eval_every // per_iter)}", f"run.root={root}", f"run.name={method}",
            *overrides]
    if args.quick:
        sets += ["run.eval_tasks=2"]
    info = run_dir / "run.json"
    if info.exists():
        if _stage_done(run_dir, phase):
            print(f"{method}: already finished in {run_dir}")
            return
        cmd = [sys.executable, "-m", "adaptdrive.cli", phase, "--resume", str(run_dir)]
    else:
        cmd = [sys.executable, "-m", "adaptdrive.cli", phase, "--config", str(CONFIG)] + [x for s in sets for x in ("--set", s)]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def _steps_per_iteration(method: str, phase: str, overrides: list[str] | None = None) -> int:
    """Env steps one iteration of ``method`` collects (to turn ``--eval-every`` into iterations)."""
    from adaptdrive.config import load_config

    # a budget, so that a linear schedule validates (the run itself gets --budget)
    c = load_config(CONFIG, ["meta.env_step_budget=1", *(OVERRIDES[method] if overrides is None else overrides)])
    if phase == "pretrain":
        return c.pretrain.tasks_per_iteration * (c.pretrain.segment_steps or c.inner.segment_steps)
    collections = 1 + (c.inner.steps if c.inner.fresh_data else 1)
    return c.meta.meta_batch * c.inner.segment_steps * collections


def _stage_done(run_dir: Path, phase: str) -> bool:
    """Whether the run's training stage (of whichever seed it trains) is done."""
    prog = run_dir / "progress.json"
    return prog.exists() and any(str(k).startswith(f"{phase}/seed") for k in json.loads(prog.read_text()))


# ---------------------------------------------------------------------------------------- SB3 PPO
def ppo_model(venv: Any, seed: int = 0, gamma: float = 0.99) -> Any:
    """The SB3 PPO of the learning benchmark (MLP 256x256, 512 steps per env per update, 10 epochs of 64)."""
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", venv, n_steps=512, batch_size=64, n_epochs=10, learning_rate=3e-4, gamma=gamma,
               gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, seed=seed, device="cpu", verbose=0,
               policy_kwargs={"net_arch": {"pi": [256, 256], "vf": [256, 256]}})


def seen_evaluation(tasks: list[Any]) -> Any:
    """The learning benchmark's evaluation: one mean-action episode per seen task (``evaluate(act, sampler, steps)``)."""
    from adaptdrive.learn.evaluate import evaluate_act, summarise

    def evaluate(act: Any, sampler: Any, steps: int) -> dict[str, Any]:
        rows = evaluate_act(act, sampler, tasks, seed=steps)
        return {**summarise(rows), "tasks": rows}

    return evaluate


def run_sb3(method: str, root: Path, args: argparse.Namespace, *, make_model: Any = None, algorithm: str = "ppo",
            evaluation: Any = None, budget: int | None = None, config: Path = CONFIG, sets: tuple[str, ...] = ()) -> None:
    """Stable-Baselines3 on ``make_gym_env`` (state observation), evaluated like adaptdrive's learners.

    Resumed from ``model.zip`` (and an off-policy model's ``replay_buffer.pkl``, saved at each
    evaluation) when it exists. ``make_model(venv)`` (default: :func:`ppo_model`) of ``algorithm``,
    ``evaluation(act, sampler, env_steps) -> row`` (default: :func:`seen_evaluation` of the seen
    tasks), ``budget``, ``config`` and its ``sets`` let another benchmark run its own SB3 methods
    the same way (``benchmarks/generalization.py``).
    """
    import numpy as np
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from adaptdrive import make_gym_env
    from adaptdrive.config import load_config
    from adaptdrive.sampling.factory import make_sampler
    from adaptdrive.tasks import load_taskset

    torch.set_num_threads(1)
    cfg = load_config(config, list(sets))
    budget = args.budget if budget is None else budget
    run_dir = root / method
    run_dir.mkdir(parents=True, exist_ok=True)
    model_path, log_path = run_dir / "model.zip", run_dir / "evals.jsonl"
    # the whole env config of the regime: observation, reward weights (with the terminal terms), episode
    # ends; sb3-paper-reward is the first SB3 run, whose env got the observation only (the paper's
    # reward without MetaDrive's terminal +10 / -5 / -5), kept for the record
    env_data = {"observation": cfg.env.observation} if method == "sb3-paper-reward" else cfg.env
    evaluation = evaluation or seen_evaluation(load_taskset(cfg.tasks).seen[: 2 if args.quick else None])
    venv = SubprocVecEnv([lambda i=i: make_gym_env(cfg.tasks, env=env_data, seed=i, worker_index=i) for i in range(2)],
                         start_method="forkserver")
    eval_sampler = make_sampler(cfg.env, cfg.sampler, 0)
    try:
        if model_path.exists():
            model = _load_sb3(model_path, venv, algorithm)
        else:
            model = (make_model or ppo_model)(venv)

        def act(obs: np.ndarray, task_ids: np.ndarray) -> tuple[np.ndarray, dict]:
            a, _ = model.predict(obs, deterministic=True)
            return np.asarray(a, np.float32), {}

        done_at: list[int] = []

        def evaluate() -> None:
            if done_at and done_at[-1] == int(model.num_timesteps):
                return
            done_at.append(int(model.num_timesteps))
            t0 = time.time()
            row = {"kind": "eval-summary", "env_steps": int(model.num_timesteps),
                   **evaluation(act, eval_sampler, int(model.num_timesteps))}
            row["eval_s"] = round(time.time() - t0, 2)
            with log_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            model.save(model_path)
            if hasattr(model, "save_replay_buffer"):
                model.save_replay_buffer(model_path.with_name("replay_buffer.pkl"))
            print(f"{method} @ {model.num_timesteps}: mean-action success {row['success_rate']:.2f} "
                  f"route {row['route_completion']:.2f}", flush=True)

        class EvalEvery(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.next = (model.num_timesteps // args.eval_every + 1) * args.eval_every

            def _on_step(self) -> bool:
                if self.num_timesteps >= self.next:
                    evaluate()
                    self.next += args.eval_every
                return True

        if model.num_timesteps == 0 and not log_path.exists():
            evaluate()
        left = budget - int(model.num_timesteps)
        if left > 0:
            t0 = time.time()
            model.learn(total_timesteps=left, callback=EvalEvery(), reset_num_timesteps=False)
            _add_wall(run_dir, time.time() - t0)
            evaluate()
    finally:
        venv.close()
        eval_sampler.close()


def _load_sb3(path: Path, venv: Any, algorithm: str) -> Any:
    """A saved SB3 model (``ppo`` or ``sac``) on ``venv``; an off-policy one with its replay buffer when saved."""
    from stable_baselines3 import PPO, SAC

    model = {"ppo": PPO, "sac": SAC}[algorithm].load(path, env=venv, device="cpu")
    buffer = path.with_name("replay_buffer.pkl")
    if buffer.exists() and hasattr(model, "load_replay_buffer"):
        model.load_replay_buffer(buffer)
    return model


def _add_wall(run_dir: Path, seconds: float) -> None:
    p = run_dir / "wall.json"
    total = json.loads(p.read_text())["train_s"] if p.exists() else 0.0
    p.write_text(json.dumps({"train_s": total + seconds}))


# ---------------------------------------------------------------------------------------- results
def curves(root: Path, method: str) -> dict[str, Any]:
    """The evaluation curve of one method's run: env steps, success, route completion (and Meta-RL's pre-step)."""
    path = root / method / ("evals.jsonl" if method.startswith("sb3") else "metrics.jsonl")
    if not path.exists():
        return {}
    every = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    rows = [r for r in every if r.get("kind") == "eval-summary"]
    if method.startswith("meta") and not any(r.get("adapted") is False for r in rows):
        rows += _pre_step_summaries(every)  # runs from before the pre-step summary row was logged
    out: dict[str, Any] = {}
    meta = method.startswith("meta")
    for label, keep in (("curve", lambda r: r.get("adapted", meta) == meta),
                        ("curve_before_adaptation", lambda r: meta and not r.get("adapted"))):
        sel = sorted((r for r in rows if keep(r)), key=lambda r: r["env_steps"])
        if sel:
            out[label] = {k: [r.get(k) for r in sel] for k in ("env_steps", "success_rate", "route_completion",
                                                               "reward", "off_road_rate", "collision_rate",
                                                               "mean_speed_kmh")}
    wall = _wall(root, method)
    if wall is not None:
        out["train_wall_s"] = wall
    return out


def _pre_step_summaries(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Meta-RL's pre-step eval-summary rows rebuilt from its ``eval-train`` rows (``adapted: false``)."""
    from adaptdrive.learn.evaluate import summarise

    by: dict[int, list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("kind") == "eval-train" and r.get("adapted") is False:
            by.setdefault(int(r["env_steps"]), []).append(r)
    return [{"kind": "eval-summary", "env_steps": k, "adapted": False, **summarise(v)} for k, v in sorted(by.items())]


def _wall(root: Path, method: str) -> float | None:
    if method.startswith("sb3"):
        p = root / method / "wall.json"
        return json.loads(p.read_text())["train_s"] if p.exists() else None
    p = root / method / "run.json"
    if not p.exists():
        return None
    compute = json.loads(p.read_text()).get("compute", {})
    phase = compute.get("meta-train" if method.startswith("meta") else "pretrain", {})
    return phase.get("wall_s")


def publish(root: Path, args: argparse.Namespace, walls: dict[str, float]) -> int:
    data = {"budget_env_steps": args.budget, "eval_every_env_steps": args.eval_every, "config": str(CONFIG.relative_to(ROOT)),
            "overrides": OVERRIDES, "root": str(root), "this_invocation_wall_s": walls,
            "methods": {m: curves(root, m) for m in METHODS}}
    for c in data["methods"].values():
        if c.get("curve"):
            s = c["curve"]["success_rate"]
            c["best_success"] = max(s)
            c["final_success"] = s[-1]
            c["final_env_steps"] = c["curve"]["env_steps"][-1]
            c["mean_success_last_4_evals"] = sum(s[-4:]) / len(s[-4:])  # one episode per task: evals flicker
            c["success_at"] = success_at(c["curve"])
    name = getattr(args, "out", None) or ("learning_quick" if args.quick else "learning")
    path = write_result(name, data)
    plot(data, RESULTS / f"{name}.png")
    print(f"wrote {path}")
    return 0


def success_at(curve: dict[str, list], marks: tuple[int, ...] = (102_400, 204_800, 256_000, 512_000, 1_000_000)
               ) -> dict[str, float]:
    """Mean success of the evaluations up to each mark (within the last 4 of them), for equal-steps comparisons."""
    out = {}
    for m in marks:
        s = [v for x, v in zip(curve["env_steps"], curve["success_rate"], strict=True) if x <= m]
        if s and curve["env_steps"][-1] >= m:
            out[str(m)] = sum(s[-4:]) / len(s[-4:])
    return out


LABELS = {"pre": "Pre-RL (state, MLP)", "sb3": "SB3 PPO (state, MLP)", "meta": "Meta-RL after 1 inner step",
          "pre-cnn": "Pre-RL (top-down 64 px, CNN)", "pre-v1": "v1: 2 tasks per update, constant lr, sigma 0.61",
          "pre-std061": "sigma 0.61, gamma 0.99", "pre-std037": "sigma 0.37, gamma 0.99",
          "pre-std037-g995": "sigma 0.37, gamma 0.995",
          "meta-outer10": "10 full-batch outer steps", "sb3-paper-reward": "SB3 PPO, the paper's reward alone", "meta-v1": "v1: 2 tasks, 1 outer step",
          "meta-parity": "at parity with Pre-RL (160 outer steps, linear decay)",
          "meta-parity-a001": "at parity, inner step alpha 0.01"}
PANELS = (("the methods", ("pre", "sb3", "meta", "pre-cnn", "sb3-paper-reward")),
          ("Pre-RL variants", ("pre", "pre-v1", "pre-std061", "pre-std037", "pre-std037-g995")),
          ("Meta-RL variants (after 1 inner step)", ("meta", "meta-outer10", "meta-v1", "meta-parity", "meta-parity-a001")))


def plot(data: dict[str, Any], out: Path) -> None:
    """Mean-action success against env steps: the methods side by side, then the variants of each learner."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(16, 4.2), sharey=True)
    for ax, (title, methods) in zip(axes, PANELS, strict=True):
        for m in methods:
            cur = data["methods"].get(m, {}).get("curve")
            if cur:
                ax.plot(cur["env_steps"], cur["success_rate"], "-", marker=".", lw=2 if m in ("pre", "meta") else 1,
                        label=LABELS.get(m, m))
        ax.set_title(title, fontsize=10)
    finish_success_figure(fig, axes, "success rate (mean action, 8 seen tasks)", out)


def finish_success_figure(fig: Any, axes: Any, ylabel: str, out: Path, shared_legend: bool = False) -> None:
    """Success-rate panels against env steps: labels, a 0-1 axis, grid; saved and closed.

    A legend on each panel, or with ``shared_legend`` one legend below the panels for every curve they hold
    (for many methods, where a legend per panel would cover the curves).
    """
    import matplotlib.pyplot as plt

    for ax in axes:
        ax.set_xlabel("env steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        if not shared_legend:
            ax.legend(fontsize=7)
    axes[0].set_ylabel(ylabel)
    if shared_legend:
        handles = {}
        for ax in axes:
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                handles.setdefault(lab, h)
        fig.tight_layout(rect=(0, 0.06 + 0.035 * ((len(handles) + 2) // 3), 1, 1))
        fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=3, fontsize=8, frameon=False)
    else:
        fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
