"""Run MetaDrive offline (physics only) where its asset pack is not installed.

At the first engine start MetaDrive 0.4.3 calls ``BaseEngine.try_pull_asset()``, which downloads
``assets.zip`` from GitHub when ``site-packages/metadrive/assets`` is missing, and fails offline.
Physics-only runs with the top-down observation (what :mod:`adaptdrive.envs.metadrive` builds)
load no asset at all, so where the assets are missing we replace ``try_pull_asset`` with a no-op
*in this process only*. Nothing is ever written into site-packages, and where a user has the real
assets nothing is patched (MetaDrive's own version check and update keep working).

The replacement must happen in the process that builds the env (with ``spawn``/``forkserver``
workers: in the child); :class:`adaptdrive.envs.metadrive.MetaDriveEnv` calls
:func:`ensure_offline` itself before it builds a MetaDrive env.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

#: Environment variables that keep pygame (the top-down renderer) and SDL audio headless.
HEADLESS_ENV = {"SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}

_patched = False


def metadrive_asset_dir() -> Path | None:
    """Where MetaDrive keeps its assets (``<site-packages>/metadrive/assets``), without importing it.

    Returns:
        The path (which may not exist), or None when MetaDrive is not installed.
    """
    spec = importlib.util.find_spec("metadrive")
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0]) / "assets"


def assets_present(asset_dir: Path | None) -> bool:
    """Whether the real asset pack is installed in ``asset_dir``.

    MetaDrive's own check reads ``assets/version.txt``; a folder without it counts as missing.

    Args:
        asset_dir: MetaDrive's asset folder (see :func:`metadrive_asset_dir`).

    Returns:
        True when ``asset_dir/version.txt`` is a file.
    """
    return asset_dir is not None and (asset_dir / "version.txt").is_file()


def should_patch(asset_dir: Path | None) -> bool:
    """The patch decision: replace ``try_pull_asset`` only when the real assets are missing.

    Args:
        asset_dir: MetaDrive's asset folder.

    Returns:
        True when the download must be disabled for physics-only runs.
    """
    return not assets_present(asset_dir)


def set_headless_env() -> None:
    """Set SDL's video and audio drivers to ``dummy`` unless the user chose others."""
    for key, value in HEADLESS_ENV.items():
        os.environ.setdefault(key, value)


def _no_asset_pull() -> None:
    """Stand-in for ``BaseEngine.try_pull_asset``: physics-only runs need no asset."""


def ensure_offline(asset_dir: Path | None = None) -> bool:
    """Make this process able to start a physics-only MetaDrive engine without a download.

    Idempotent. Sets the headless SDL drivers and, only when the real assets are missing, replaces
    ``metadrive.engine.base_engine.BaseEngine.try_pull_asset`` with a no-op in this process.

    Args:
        asset_dir: MetaDrive's asset folder (default: the installed package's).

    Returns:
        True when the download is disabled in this process (now or by an earlier call), False
        when the real assets are present and nothing was patched.
    """
    global _patched
    set_headless_env()
    if _patched:
        return True
    if asset_dir is None:
        asset_dir = metadrive_asset_dir()
    if not should_patch(asset_dir):
        return False
    from metadrive.engine.base_engine import BaseEngine

    BaseEngine.try_pull_asset = staticmethod(_no_asset_pull)
    _patched = True
    return True


def is_patched() -> bool:
    """Whether :func:`ensure_offline` disabled the asset download in this process."""
    return _patched
