"""How closely adaptdrive's MetaDrive raster (:mod:`adaptdrive.envs.md_raster`) matches MetaDrive's own.

:func:`run_parity` drives a :class:`~adaptdrive.envs.metadrive.MetaDriveEnv` that renders with
MetaDrive's ``TopDownMultiChannel`` (``raster="metadrive"``, no perception effects, no speed bar)
and renders adaptdrive's raster from the same live engine after every reset and step, as a
shadow observation; :func:`agreement` scores each pair of frames. Used by the parity test and by
``benchmarks/raster_parity.py``. Run it in a process of its own (one MetaDrive engine per process).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from adaptdrive.tasks import DrivingTask

#: Road-channel value from which a pixel counts as the route's drivable area (route 128, lines 70;
#: a lane line inside the route blends to 98-100, so the midpoint would split on rounding).
ROUTE_LEVEL = 110


def to_uint8(view: np.ndarray) -> np.ndarray:
    """A MetaDrive (H, W, C) view as uint8: floats in [0, 1] rounded to 0..255, uint8 as it is."""
    arr = np.asarray(view)
    return arr if arr.dtype == np.uint8 else np.rint(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two masks (1 when both are empty)."""
    union = int((a | b).sum())
    return float((a & b).sum() / union) if union else 1.0


def centroid_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Pixels between the centroids of two masks (0 when both are empty, inf when only one is)."""
    if not a.any() and not b.any():
        return 0.0
    if not a.any() or not b.any():
        return float("inf")
    return float(np.hypot(*(np.argwhere(a).mean(axis=0) - np.argwhere(b).mean(axis=0))))


def agreement(ref: np.ndarray, mine: np.ndarray) -> dict[str, float]:
    """Scores of one frame pair, both (H, W, C) uint8 (MetaDrive's layout).

    Returns:
        ``road_iou`` (drawn road pixels, > 0), ``route_iou`` (route area), ``road_mean_abs``
        (gray levels), ``past_equal`` (past-positions channel identical), ``traffic_iou`` (the
        worst stacked traffic frame's vehicle pixels), ``traffic_centroid_px`` (the worst centroid
        gap) and ``traffic_equal`` (every traffic frame identical).
    """
    traffic = range(2, ref.shape[2])
    return {
        "road_iou": iou(ref[..., 0] > 0, mine[..., 0] > 0),
        "route_iou": iou(ref[..., 0] >= ROUTE_LEVEL, mine[..., 0] >= ROUTE_LEVEL),
        "road_mean_abs": float(np.abs(ref[..., 0].astype(np.int16) - mine[..., 0]).mean()),
        "past_equal": float(np.array_equal(ref[..., 1], mine[..., 1])),
        "traffic_iou": min(iou(ref[..., k] > 0, mine[..., k] > 0) for k in traffic),
        "traffic_centroid_px": max(centroid_gap(ref[..., k] > 0, mine[..., k] > 0) for k in traffic),
        "traffic_equal": float(all(np.array_equal(ref[..., k], mine[..., k]) for k in traffic)),
        "traffic_pixels": float((ref[..., 2] > 0).sum()),
    }


def summarize(scores: list[dict[str, float]]) -> dict[str, float]:
    """Mean and worst of each score over frames (worst: min, or max for gaps and differences)."""
    out: dict[str, float] = {"frames": float(len(scores))}
    for key in scores[0]:
        values = np.array([s[key] for s in scores])
        out[f"{key}_mean"] = round(float(values.mean()), 4)
        worst = values.max() if key in ("road_mean_abs", "traffic_centroid_px") else values.min()
        out[f"{key}_worst"] = round(float(worst), 4)
    return out


class Shadow:
    """adaptdrive's raster of a live MetaDrive top-down env, reset and observed alongside MetaDrive's own."""

    def __init__(self, md_env: Any) -> None:
        from adaptdrive.envs.md_raster import observation_class

        self.md = md_env
        self.obs = observation_class()(md_env.config)

    def reset(self) -> np.ndarray:
        """Start the episode MetaDrive just reset; the first view."""
        self.obs.reset(self.md, self.md.agent)
        return to_uint8(self.obs.observe(self.md.agent))

    def observe(self) -> np.ndarray:
        """The view of the current step."""
        return to_uint8(self.obs.observe(self.md.agent))


def drive(env: Any, task: DrivingTask, steps: int, seed: int = 0) -> list[dict[str, float]]:
    """Scores of the reset frame and of ``steps`` IDM-expert steps of ``task`` (fewer if the episode ends)."""
    env.set_task(task)
    env.reset(seed=seed)
    md = env._md
    shadow = Shadow(md)
    ref = _reference(md)  # MetaDrive's own first view, redrawn from the same state
    scores = [agreement(ref, shadow.reset())]
    for _ in range(steps):
        md_obs, _, term, trunc, _ = md.step(np.clip(env.expert_action(), -1.0, 1.0))
        scores.append(agreement(to_uint8(md_obs), shadow.observe()))
        if term or trunc:
            break
    return scores


def _reference(md: Any) -> np.ndarray:
    """MetaDrive's first view of the episode, re-observed after a fresh observation reset."""
    obs = md.engine.agent_manager.observations[md.agent.name]
    obs.reset(md, md.agent)
    obs.stack_past_pos.clear()  # MetaDrive's first view also shows the last episode's positions
    return to_uint8(obs.observe(md.agent))


def run_parity(tasks: list[DrivingTask], steps: int, obs_size: int = 64) -> dict[str, dict[str, float]]:
    """Per task, the summarized scores of adaptdrive's raster against MetaDrive's (see :func:`drive`).

    Args:
        tasks: tasks to drive, one episode each.
        steps: IDM-expert steps per task after the reset.
        obs_size: view side in pixels.

    Returns:
        ``{task name: summarize(scores)}``.
    """
    from adaptdrive.envs.base import EnvConfig, make_env

    env = make_env(EnvConfig(backend="metadrive", raster="metadrive", obs_size=obs_size,  # type: ignore[arg-type]
                             perception_effects=False, speed_bar=False))
    try:
        return {task.name: summarize(drive(env, task, steps)) for task in tasks}
    finally:
        env.close()
