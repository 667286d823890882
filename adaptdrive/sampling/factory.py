"""Build the sampler a :class:`~adaptdrive.config.SamplerConfig` asks for.

``inline`` runs the envs in this process (tests, debugging, the ``point`` backend), ``process``
runs one worker process per env on this machine (:mod:`adaptdrive.sampling.workers`), ``ray``
runs Ray actors (:mod:`adaptdrive.sampling.ray_sampler`, imported only when asked for, so Ray
stays an optional dependency).
"""

from __future__ import annotations

from typing import Any, Sequence

from adaptdrive.config import SamplerConfig
from adaptdrive.envs.base import EnvConfig
from adaptdrive.errors import BackendUnavailable, ConfigError
from adaptdrive.sampling.base import ActFn, CollectSeed, Sampler, Segment
from adaptdrive.tasks import DrivingTask


def make_sampler(env_cfg: EnvConfig, sampler_cfg: SamplerConfig, seed: int) -> Sampler:
    """The sampler named by ``sampler_cfg.kind``, with its envs (or workers) started.

    Args:
        env_cfg: how envs are built.
        sampler_cfg: which sampler and its settings. ``num_workers`` 0 means the CPU cores for
            ``process`` and ``ray``, and ``envs_per_task`` envs for ``inline``.
        seed: the sampler's seed (base of its unseeded reset-seed counters).

    Returns:
        A started :class:`~adaptdrive.sampling.base.Sampler`; the caller closes it.

    Raises:
        ConfigError: an unknown kind, or ``ray`` without the ray package installed.
    """
    kind = sampler_cfg.kind
    if kind == "inline":
        from adaptdrive.sampling.inline import InlineSampler

        return InlineSampler(env_cfg, num_envs=sampler_cfg.num_workers or sampler_cfg.envs_per_task, seed=seed)
    if kind == "process":
        from adaptdrive.sampling.workers import ProcessSampler

        return ProcessSampler(env_cfg, num_workers=sampler_cfg.num_workers, seed=seed,
                              step_timeout=sampler_cfg.step_timeout, max_restarts=sampler_cfg.max_restarts,
                              lockstep=sampler_cfg.lockstep, inference=sampler_cfg.inference)
    if kind == "ray":
        return _ray_sampler(env_cfg, sampler_cfg, seed)
    raise ConfigError("sampler.kind", kind, "must be one of inline, process, ray")


def _ray_sampler(env_cfg: EnvConfig, sampler_cfg: SamplerConfig, seed: int) -> Sampler:
    hint = "sampler.kind = 'ray' needs the ray package: pip install 'adaptdrive[ray]' (or use sampler.kind: process)"
    try:
        import ray  # noqa: F401 - only to tell a missing package from other import errors

        from adaptdrive.sampling.ray_sampler import RaySampler
    except ModuleNotFoundError as err:
        if err.name == "ray" or (err.name or "").startswith("ray."):
            raise ConfigError("sampler.kind", "ray", hint) from None
        raise
    try:
        return RaySampler(env_cfg, num_workers=sampler_cfg.num_workers, seed=seed, address=sampler_cfg.ray_address,
                          step_timeout=sampler_cfg.step_timeout, max_restarts=sampler_cfg.max_restarts)
    except BackendUnavailable as err:
        if "needs the ray package" in str(err):
            raise ConfigError("sampler.kind", "ray", hint) from None
        raise


class PhaseThreads:
    """A sampler whose collections run with ``collect_threads`` torch threads, the rest with ``learn_threads``.

    While a collection runs, every worker keeps a core busy stepping its simulator, so the
    learner's batched ``act`` should use only the cores left over
    (:func:`~adaptdrive.sampling.workers.learner_threads`). Between collections the workers sit
    idle on their pipes and the inner/outer updates may use every core. Everything but
    ``collect`` is the wrapped sampler's.
    """

    def __init__(self, sampler: Sampler, collect_threads: int, learn_threads: int) -> None:
        self.sampler = sampler
        self.collect_threads = int(collect_threads)
        self.learn_threads = int(learn_threads)
        _set_threads(self.learn_threads)

    def collect(self, act: ActFn, tasks: Sequence[DrivingTask], steps: int, envs_per_task: int = 1,
                reset: bool = True, seed: CollectSeed = None) -> list[Segment]:
        """:meth:`Sampler.collect` with ``collect_threads`` torch threads, restored afterwards."""
        _set_threads(self.collect_threads)
        try:
            return self.sampler.collect(act, tasks, steps, envs_per_task=envs_per_task, reset=reset, seed=seed)
        finally:
            _set_threads(self.learn_threads)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sampler, name)


def _set_threads(n: int) -> None:
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
