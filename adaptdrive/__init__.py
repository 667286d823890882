"""adaptdrive: meta-reinforcement learning for adaptive autonomous driving.

The library's learners live in :mod:`adaptdrive.learn`; :func:`make_gym_env` gives the driving
env as a plain gymnasium env for other RL libraries.
"""

__version__ = "0.1.0"


def make_gym_env(*args, **kwargs):  # noqa: ANN002, ANN003, ANN201 - see adaptdrive.envs.gym_env.make_gym_env
    """:func:`adaptdrive.envs.gym_env.make_gym_env` (imported lazily: ``import adaptdrive`` stays light)."""
    from adaptdrive.envs.gym_env import make_gym_env as _make

    return _make(*args, **kwargs)
