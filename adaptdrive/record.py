"""``adaptdrive record``: one episode as an animated GIF/MP4 of the top-down view.

The episode runs in a fresh child process (MetaDrive allows one engine per process); frames are
the observation channels composited to colour (road grey, past positions blue, traffic and ego
frames red/yellow), upscaled, with the step's reward terms written on them. With the ``state``
observation there is no picture to composite: the frames are the backend's own top-down drawing
(``env.render_frame()``; MetaDrive's top-down renderer, for the recording only).
"""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path
from typing import Any

import numpy as np

from adaptdrive.errors import UserError
from adaptdrive.tasks import DrivingTask


def _run_episode(env_cfg: Any, model_cfg: Any, theta: dict, task: DrivingTask, max_steps: int,
                 seed: int) -> list[tuple[np.ndarray, dict[str, float], float]]:
    """In the child: drive one episode with the mean action of pi_theta; frames and reward terms."""
    import torch

    from adaptdrive.envs.base import make_env
    from adaptdrive.learn.policy import build_networks, make_act_fn

    torch.set_num_threads(1)
    env = make_env(env_cfg, 0)
    try:
        env.set_task(task)
        obs, _ = env.reset(seed=seed)
        nets = build_networks(env_cfg.obs_shape, model_cfg, device="cpu", seed=seed)
        act = make_act_fn(nets, [theta], deterministic=True)
        picture = _picture_fn(env, env_cfg)
        frames = []
        for _ in range(max_steps):
            a, _ = act(obs[None], np.zeros(1, dtype=np.int64))
            pic = picture(obs)
            obs, r, term, trunc, info = env.step(np.clip(a[0], -1, 1))
            terms = {k.split("/", 1)[1]: float(v) for k, v in info.items() if k.startswith("reward/")}
            frames.append((pic, terms, float(r)))
            if term or trunc:
                frames.append((picture(obs), {"success": float(info["success"]), "collision": float(info["collision"]),
                                              "off_road": float(info["off_road"])}, float(info["episode_reward"])))
                break
        return frames
    finally:
        env.close()


def _picture_fn(env: Any, env_cfg: Any) -> Any:
    """Obs -> (H, W, 3) uint8 picture: the composited view, or the backend's drawing for state vectors."""
    if env_cfg.observation == "topdown":
        return colourise
    if not hasattr(env, "render_frame"):
        raise UserError(f"recording the state observation needs a backend that draws itself; {env_cfg.backend} "
                        "does not: record with env.observation: topdown")
    return lambda _obs: env.render_frame()


def _child(conn: Any, args: tuple) -> None:
    try:
        conn.send(("ok", _run_episode(*args)))
    except BaseException as err:  # noqa: BLE001 - reported to the parent
        conn.send(("error", err))
    finally:
        conn.close()


def _episode_in_child(args: tuple, timeout: float) -> list:
    """Run :func:`_run_episode` in a fresh spawned process (one engine per process)."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, args), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout):
            raise UserError(f"recording did not finish within {timeout:.0f} s")
        status, payload = parent.recv()
    except EOFError:
        raise UserError(f"the recording process died (exit code {proc.exitcode})") from None
    finally:
        proc.join(5)
        if proc.is_alive():
            proc.kill()
    if status == "error":
        raise payload
    return payload


def colourise(obs: np.ndarray, scale: int = 4) -> np.ndarray:
    """(C, H, W) uint8 observation -> (H*scale, W*scale, 3) uint8 picture."""
    c = obs.astype(np.float32) / 255.0
    img = np.zeros(obs.shape[1:] + (3,), np.float32)
    img += 0.45 * c[0][..., None]
    img[..., 2] += 0.5 * c[1]
    for k in range(2, obs.shape[0]):
        w = 1.0 if k == 2 else 0.5
        img[..., 0] += w * c[k]
        img[..., 1] += 0.6 * w * c[k]
    img = np.clip(img, 0, 1)
    img = np.kron(img, np.ones((scale, scale, 1)))
    return (img * 255).astype(np.uint8)


def _overlay(img: np.ndarray, lines: list[str]) -> np.ndarray:
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    if lines:
        draw.rectangle((0, 0, 6 + 7 * max(len(ln) for ln in lines), 6 + 11 * len(lines)), fill=(0, 0, 0))
    for i, line in enumerate(lines):
        draw.text((4, 4 + 11 * i), line, fill=(255, 255, 255))
    return np.asarray(pil)


def record_episode(cfg: Any, model_cfg: Any, theta: dict, task: DrivingTask, out: Path, *, max_steps: int = 300,
                   seed: int = 0) -> Path:
    """Drive one episode of ``task`` in a child process and write it to ``out`` (.gif or .mp4)."""
    return record_with_outcome(cfg, model_cfg, theta, task, out, max_steps=max_steps, seed=seed)[0]


def record_with_outcome(cfg: Any, model_cfg: Any, theta: dict, task: DrivingTask, out: Path, *,
                        max_steps: int = 300, seed: int = 0) -> tuple[Path, dict[str, Any]]:
    """:func:`record_episode`, and how the recorded episode went.

    Returns:
        The file written and ``{"steps", "reward", "ended", "success", "collision", "off_road"}``;
        ``ended`` is ``arrived``, ``collision``, ``off_road``, ``truncated`` (the task's horizon) or
        ``max_steps`` (the recording stopped first).
    """
    import imageio.v2 as imageio

    if out.suffix.lower() not in (".gif", ".mp4"):
        raise UserError(f"--out {out}: must end in .gif or .mp4")
    if max_steps < 1:
        raise UserError(f"--max-steps = {max_steps}: must be >= 1")
    theta_cpu = {k: v.detach().cpu() for k, v in theta.items()}
    frames = _episode_in_child((cfg.env, model_cfg, theta_cpu, task, max_steps, seed), timeout=60 + max_steps)
    pictures = []
    total = 0.0
    for t, (pic, terms, r) in enumerate(frames):
        total += r if t < len(frames) - 1 else 0.0
        lines = [f"{task.name}  t={t}", f"reward {r:+.2f}  total {total:+.1f}"]
        lines += [f"{k:9s}{v:+.3f}" for k, v in terms.items() if abs(v) > 1e-6 and k != "progress"]
        pictures.append(_overlay(pic, lines))
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        imageio.mimsave(out, pictures, duration=0.1, loop=0)
    else:
        try:
            imageio.mimsave(out, pictures, fps=10)
        except Exception as err:  # noqa: BLE001 - imageio raises various errors without an mp4 writer
            raise UserError(f"cannot write MP4 here ({err}); use --out episode.gif") from None
    return out, _outcome(frames, max_steps)


_END_FLAGS = ("success", "collision", "off_road")


def _outcome(frames: list[tuple[np.ndarray, dict[str, float], float]], max_steps: int) -> dict[str, Any]:
    """How a recorded episode ended, from its frames (the last one carries the end flags when it ended)."""
    last = frames[-1][1] if frames else {}
    ended = set(last) == set(_END_FLAGS)  # a step's reward terms have more keys than the end frame's flags
    steps = len(frames) - 1 if ended else len(frames)
    reward = frames[-1][2] if ended else float(sum(r for _, _, r in frames))
    flags = {k: bool(last.get(k, 0.0)) if ended else False for k in _END_FLAGS}
    if not ended:
        how = "max_steps" if steps >= max_steps else "truncated"
    else:
        how = "arrived" if flags["success"] else "collision" if flags["collision"] else \
            "off_road" if flags["off_road"] else "truncated"
    return {"steps": steps, "reward": float(reward), "ended": how, **flags}
