"""How closely adaptdrive's MetaDrive raster matches MetaDrive's own renderer, per urban task.

Each task is driven by MetaDrive's IDM expert for ``--steps`` steps with MetaDrive's renderer,
and adaptdrive's raster is drawn from the same engine state after every reset and step
(:mod:`adaptdrive.envs.md_raster_parity`); per task, the mean and worst over frames of the road
IoU (drawn pixels), the route IoU, the road's mean gray-level difference, and whether the past
positions and traffic frames are identical. Two extra tasks put vehicles in view (``dense-CT``)
and the ego through a curve (``curve-SCX``). Runs in a fresh ``spawn`` process (one engine).

Usage::

    python benchmarks/raster_parity.py                       # 150 steps per task, 64 px
    python benchmarks/raster_parity.py --steps 300 --size 84 --out benchmarks/results/raster_parity_84.json
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import write_result  # noqa: E402

#: Extra tasks: vehicles in view, and a curve (headings down to about -0.6 rad).
EXTRA = [{"name": "dense-CT", "map": {"blocks": "CT", "seed": 14}, "traffic": {"vehicle_density": 0.3, "obstacles": 0.3}},
         {"name": "curve-SCX", "map": {"blocks": "SCX", "seed": 0}, "traffic": {"vehicle_density": 0.1}}]


def _parity(steps: int, size: int) -> dict[str, Any]:
    import warnings

    warnings.filterwarnings("ignore")
    from adaptdrive.envs.md_raster_parity import run_parity
    from adaptdrive.tasks import DrivingTask, load_taskset

    ts = load_taskset("urban")
    tasks = list(ts.group("seen")) + list(ts.group("unseen"))
    tasks += [DrivingTask.from_dict({**t, "horizon": max(400, steps + 1)}) for t in EXTRA]
    return run_parity(tasks, steps, obs_size=size)


def _run(queue: Any, steps: int, size: int) -> None:
    try:
        queue.put(_parity(steps, size))
    except BaseException as err:  # noqa: BLE001 - report any failure to the parent
        queue.put({"error": repr(err)})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=150, help="IDM-expert steps per task after the reset")
    p.add_argument("--size", type=int, default=64, choices=[64, 84], help="view side in pixels")
    p.add_argument("--timeout", type=float, default=1200.0, help="seconds the whole run may take")
    p.add_argument("--out", default=None, help="result JSON (default benchmarks/results/raster_parity.json)")
    args = p.parse_args(argv)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_run, args=(queue, args.steps, args.size))
    proc.start()
    try:
        tasks = queue.get(timeout=args.timeout)
    finally:
        proc.join(30)
    if "error" in tasks:
        print(tasks["error"], file=sys.stderr)
        return 1
    keys = ("road_iou_mean", "road_iou_worst", "route_iou_mean", "road_mean_abs_mean", "past_equal_mean",
            "traffic_equal_mean", "traffic_iou_worst", "traffic_pixels_mean")
    for name, s in tasks.items():
        print(f"{name:22s} frames {int(s['frames']):4d} " + " ".join(f"{k} {s[k]:.4f}" for k in keys))
    path = write_result("raster_parity", {"steps": args.steps, "obs_size": args.size, "tasks": tasks}, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
