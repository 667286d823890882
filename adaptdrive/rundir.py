"""Run directories: resolved config, provenance, metrics log, TensorBoard, atomic checkpoints.

Layout of one run::

    run_dir/
      config.yaml        the resolved config (every default filled in)
      run.json           command, seeds, versions, git commit, machine, date, compute spent
      metrics.jsonl      one JSON row per iteration and per finished episode
      progress.json      finished stages (for --resume of multi-stage commands)
      tb/                TensorBoard event files
      checkpoints/       <phase>-seed<k>.pt, written atomically (tmp file, fsync, rename)
      report/            figures, results.json and report.md

A kill at any point loses at most the iteration in flight: checkpoints are replaced atomically and
:meth:`RunDir.truncate_metrics` drops the rows logged after the checkpoint being resumed from.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

from adaptdrive import __version__
from adaptdrive.errors import UserError

FORMAT_VERSION = 1


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def package_versions() -> dict[str, str]:
    """Versions of the packages a result depends on."""
    out = {"adaptdrive": __version__, "python": platform.python_version()}
    for name in ("torch", "numpy", "gymnasium", "metadrive-simulator", "ray", "carla"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def machine_info() -> dict[str, Any]:
    """What machine produced a result."""
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": platform.python_version()}


def now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old or the new file, never half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class RunDir:
    """One run directory (see module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.metrics_path = self.path / "metrics.jsonl"
        self.ckpt_dir = self.path / "checkpoints"
        self._tb: Any = None
        self._tb_enabled = True

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(cls, path: str | Path, *, config_yaml: str, command: str, seeds: list[int],
               tensorboard: bool = True) -> "RunDir":
        """A new run directory; refuses an existing non-empty one (use --resume)."""
        p = Path(path)
        if p.exists() and any(p.iterdir()):
            raise UserError(f"run directory {p} already exists and is not empty; "
                            "use --resume to continue it or choose another --name")
        run = cls(p)
        run.check_writable()
        (p / "config.yaml").write_text(config_yaml)
        info = {"format_version": FORMAT_VERSION, "command": command, "seeds": seeds, "versions": package_versions(),
                "git_commit": _git_commit(), "machine": machine_info(), "date": now(), "compute": {},
                "finished": False}
        atomic_write_bytes(p / "run.json", json.dumps(info, indent=2).encode())
        run._tb_enabled = tensorboard
        return run

    @classmethod
    def open(cls, path: str | Path, *, tensorboard: bool = True) -> "RunDir":
        """An existing run directory (for --resume and report); checks its format version."""
        p = Path(path)
        if not (p / "run.json").exists():
            raise UserError(f"{p} is not an adaptdrive run directory (no run.json)")
        run = cls(p)
        info = run.info()
        version = info.get("format_version")
        if version != FORMAT_VERSION:
            raise UserError(f"{p} was written by a run-directory format {version!r}; this adaptdrive "
                            f"({__version__}) reads format {FORMAT_VERSION}. Start a new run.")
        run.check_writable()
        run._tb_enabled = tensorboard
        return run

    def check_writable(self) -> None:
        """Fail early with a clear error when the run directory cannot be written."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self.ckpt_dir.mkdir(exist_ok=True)
            probe = self.path / ".write-probe"
            probe.write_bytes(b"0" * 4096)
            probe.unlink()
        except OSError as err:
            raise UserError(f"run directory {self.path} is not writable: {err.strerror or err}") from None

    # ------------------------------------------------------------------ run.json
    def info(self) -> dict[str, Any]:
        return json.loads((self.path / "run.json").read_text())

    def update_info(self, **changes: Any) -> None:
        info = self.info()
        info.update(changes)
        atomic_write_bytes(self.path / "run.json", json.dumps(info, indent=2).encode())

    def add_compute(self, phase: str, wall_s: float, env_steps: int) -> None:
        info = self.info()
        comp = info.setdefault("compute", {}).setdefault(phase, {"wall_s": 0.0, "env_steps": 0})
        comp["wall_s"] = round(comp["wall_s"] + wall_s, 3)
        comp["env_steps"] = int(comp["env_steps"] + env_steps)
        atomic_write_bytes(self.path / "run.json", json.dumps(info, indent=2).encode())

    # ------------------------------------------------------------------ progress of stages
    def done_stages(self) -> set[str]:
        p = self.path / "progress.json"
        return set(json.loads(p.read_text())) if p.exists() else set()

    def mark_done(self, *stage: str) -> None:
        """Record finished stages (all of them in one atomic write)."""
        stages = self.done_stages() | set(stage)
        atomic_write_bytes(self.path / "progress.json", json.dumps(sorted(stages)).encode())

    # ------------------------------------------------------------------ metrics
    def log(self, row: dict[str, Any]) -> None:
        """Append one metrics row (flushed, so a kill keeps every row written before it)."""
        self.append_rows([row])
        step = row.get("env_steps")
        if self._tb_enabled and row.get("kind") == "iteration" and step is not None:
            tb = self._writer()
            if tb is not None:
                prefix = f"{row.get('phase')}/seed{row.get('seed')}/"
                for k, v in row.items():
                    if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ("seed", "env_steps"):
                        tb.add_scalar(prefix + k, v, step)

    def append_rows(self, rows: list[dict[str, Any]]) -> None:
        """Append metrics rows as they are, without TensorBoard events (rows copied from another run)."""
        with open(self.metrics_path, "a") as f:
            f.writelines(json.dumps(r, default=_json_default) + "\n" for r in rows)
            f.flush()

    def rows(self) -> list[dict[str, Any]]:
        """All complete rows (a half-written last line after a kill is skipped)."""
        if not self.metrics_path.exists():
            return []
        out = []
        for line in self.metrics_path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def truncate_metrics(self, keep: Any) -> None:
        """Keep only rows for which ``keep(row)`` is true (resume: drop rows past the checkpoint)."""
        rows = [r for r in self.rows() if keep(r)]
        data = "".join(json.dumps(r, default=_json_default) + "\n" for r in rows).encode()
        atomic_write_bytes(self.metrics_path, data)

    def _writer(self) -> Any:
        if self._tb is None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # pragma: no cover - tensorboard is a dependency
                self._tb_enabled = False
                return None
            self._tb = SummaryWriter(str(self.path / "tb"))
        return self._tb

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_path(self, phase: str, seed: int, tag: str = "") -> Path:
        """``checkpoints/{phase}-seed{seed}.pt``, the last one; with ``tag``, ``...-{tag}.pt`` (e.g. ``selected``)."""
        return self.ckpt_dir / f"{phase}-seed{seed}{'-' + tag if tag else ''}.pt"

    def save_checkpoint(self, phase: str, seed: int, state: dict[str, Any], tag: str = "") -> Path:
        """Atomically replace the checkpoint of ``phase``/``seed`` (``tag``: a kept one beside it, e.g. ``selected``).

        The previous one survives any failure.
        """
        import io

        import torch

        buf = io.BytesIO()
        torch.save({"format_version": FORMAT_VERSION, "adaptdrive": __version__, **state}, buf)
        path = self.checkpoint_path(phase, seed, tag)
        try:
            atomic_write_bytes(path, buf.getvalue())
        except OSError as err:
            raise UserError(f"could not write checkpoint {path}: {err.strerror or err}; "
                            "the previous checkpoint is intact") from None
        return path

    def load_checkpoint(self, phase: str, seed: int) -> dict[str, Any] | None:
        path = self.checkpoint_path(phase, seed)
        return load_checkpoint_file(path) if path.exists() else None


def load_checkpoint_file(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint written by :meth:`RunDir.save_checkpoint`, with clear errors.

    ``path`` may name a shipped agent, ``zoo:NAME`` (:func:`adaptdrive.zoo.resolve_checkpoint`):
    every checkpoint is read here, so every ``--checkpoint`` takes zoo names.
    """
    import torch

    from adaptdrive.zoo import resolve_checkpoint

    p = resolve_checkpoint(path)
    if not p.exists():
        raise UserError(f"checkpoint {p} does not exist")
    try:
        state = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is a user-facing bad file
        raise UserError(f"checkpoint {p} cannot be read ({type(err).__name__}: {err})") from None
    if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
        raise UserError(f"checkpoint {p} is not an adaptdrive checkpoint of format {FORMAT_VERSION}")
    return state


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def command_line() -> str:
    return " ".join(["adaptdrive", *sys.argv[1:]]) if sys.argv and sys.argv[0].endswith("adaptdrive") else " ".join(sys.argv)
