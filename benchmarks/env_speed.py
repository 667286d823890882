"""Steps per second of one MetaDrive env in its own worker process.

Each configuration (observation size x traffic density x top-down renderer) runs in a fresh
``spawn`` worker process, one at a time, so the numbers are for a single env with the machine
otherwise as it is. Episodes use the task's horizon and are reset when they end; env step time
(``steps_per_s``), reset time and the time to compute actions (IDM expert or random) are reported
apart. With several ``--rasters`` the renderers alternate, ``--rounds`` times, so that a change in
the machine's load hits both; ``summary`` gives each one's median steps/s and the ratio to the first.

Usage::

    python benchmarks/env_speed.py                      # 64/84 px x density 0.05/0.1, IDM, 400 steps
    python benchmarks/env_speed.py --policy random --steps 300 --out benchmarks/results/env_speed.json
    python benchmarks/env_speed.py --sizes 64 --densities 0.1 --rasters metadrive adaptdrive --rounds 3 \\
        --out benchmarks/results/raster_speed.json      # adaptdrive's raster vs MetaDrive's, side by side
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_result  # noqa: E402


def _worker(obs_size: int, density: float, steps: int, horizon: int, policy: str, blocks: str, seed: int,
            raster: str = "metadrive") -> dict[str, Any]:
    import warnings

    import numpy as np

    warnings.filterwarnings("ignore")
    from adaptdrive.envs.base import EnvConfig, make_env
    from adaptdrive.tasks import DrivingTask

    t0 = time.perf_counter()
    env = make_env(EnvConfig(backend="metadrive", obs_size=obs_size, raster=raster))  # type: ignore[arg-type]
    env.set_task(DrivingTask.from_dict({"name": "bench", "map": {"blocks": blocks, "seed": seed},
                                        "traffic": {"vehicle_density": density}, "horizon": horizon}))
    env.reset(seed=0)
    startup = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    step_time = reset_time = policy_time = 0.0
    resets = episodes_success = 0
    ends: dict[str, int] = {}
    for _ in range(steps):
        t = time.perf_counter()
        action = env.expert_action() if policy == "idm" else rng.uniform(-1, 1, 2).astype(np.float32)
        t1 = time.perf_counter()
        _, _, term, trunc, info = env.step(action)
        step_time += time.perf_counter() - t1
        policy_time += t1 - t
        if term or trunc:
            episodes_success += int(info["success"])
            end = "success" if info["success"] else "collision" if info["collision"] else \
                "off_road" if info["off_road"] else "horizon"
            ends[end] = ends.get(end, 0) + 1
            t = time.perf_counter()
            env.reset(seed=resets + 1)
            reset_time += time.perf_counter() - t
            resets += 1
    env.close()
    return {"raster": raster, "obs_size": obs_size, "traffic_density": density, "policy": policy, "blocks": blocks, "horizon": horizon,
            "steps": steps, "step_seconds": round(step_time, 3), "steps_per_s": round(steps / step_time, 1),
            "steps_per_s_with_resets": round(steps / (step_time + reset_time), 1),
            "steps_per_s_with_policy_and_resets": round(steps / (step_time + reset_time + policy_time), 1),
            "policy_ms_per_step": round(1000 * policy_time / steps, 2), "resets": resets, "episode_ends": ends,
            "reset_s_mean": round(reset_time / resets, 3) if resets else None, "successes": episodes_success,
            "startup_s": round(startup, 2)}


def _run_in_process(queue: Any, *args: Any) -> None:
    try:
        queue.put(_worker(*args))
    except BaseException as err:  # noqa: BLE001 - report any failure to the parent
        queue.put({"error": repr(err), "args": list(args)})


def _spawned(args: tuple[Any, ...], timeout: float) -> dict[str, Any]:
    """Run :func:`_worker` in a fresh ``spawn`` process (a plain Process: MetaDrive can hang in a
    daemonic Pool worker) and return its result."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_run_in_process, args=(queue, *args))
    proc.start()
    try:
        return queue.get(timeout=timeout)
    finally:
        proc.join(30)
        if proc.is_alive():
            proc.kill()


def summarize(results: list[dict[str, Any]], rasters: list[str]) -> list[dict[str, Any]]:
    """Median steps/s per (size, density, raster) and each raster's ratio to the first one."""
    rows = []
    for key in sorted({(r["obs_size"], r["traffic_density"]) for r in results if "error" not in r}):
        runs = {ras: [r["steps_per_s"] for r in results if "error" not in r and (r["obs_size"], r["traffic_density"]) == key
                      and r["raster"] == ras] for ras in rasters}
        med = {ras: statistics.median(v) for ras, v in runs.items() if v}
        row: dict[str, Any] = {"obs_size": key[0], "traffic_density": key[1], "steps_per_s_runs": runs,
                               "steps_per_s_median": med}
        if rasters[0] in med:
            row[f"ratio_to_{rasters[0]}"] = {ras: round(v / med[rasters[0]], 3) for ras, v in med.items()}
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; print (and with ``--out`` write) the JSON result."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 84], help="observation sizes")
    p.add_argument("--densities", type=float, nargs="+", default=[0.05, 0.1], help="traffic densities")
    p.add_argument("--rasters", nargs="+", default=["metadrive"], choices=["metadrive", "adaptdrive"],
                   help="top-down renderers (env.raster), run alternately")
    p.add_argument("--rounds", type=int, default=1, help="runs of each renderer per configuration")
    p.add_argument("--steps", type=int, default=400, help="env steps per configuration")
    p.add_argument("--horizon", type=int, default=300, help="task horizon (episodes reset when they end)")
    p.add_argument("--policy", choices=["idm", "random"], default="idm", help="IDM expert or uniform random actions")
    p.add_argument("--blocks", default="SCX", help="MetaDrive block string of the map")
    p.add_argument("--seed", type=int, default=0, help="map seed")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds one configuration may take")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    load_start = [round(x, 2) for x in os.getloadavg()]
    results = []
    for size in args.sizes:
        for density in args.densities:
            for _ in range(args.rounds):
                for raster in args.rasters:
                    results.append(_spawned((size, density, args.steps, args.horizon, args.policy, args.blocks,
                                             args.seed, raster), timeout=args.timeout))
    out = {"backend": "metadrive", "summary": summarize(results, args.rasters), "results": results,
           "uname": " ".join(os.uname()), "nproc": os.cpu_count(), "loadavg_1_5_15_at_start": load_start,
           "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    print(json.dumps(out, indent=2))
    if args.out is not None:
        print(f"wrote {write_result('env_speed', out, str(args.out))}")
    return out


if __name__ == "__main__":
    main()
