"""Assertions shared by the sampler tests."""

from __future__ import annotations

import numpy as np

from adaptdrive.sampling.base import Segment


def assert_same_segments(a: list[Segment], b: list[Segment]) -> None:
    """Two collections are identical: tasks, every array, final observations, extras, episodes."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.task == y.task
        assert x.steps == y.steps
        for name in ("obs", "actions", "rewards", "terminated", "truncated", "last_obs"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
        assert x.final_obs.keys() == y.final_obs.keys()
        for key in x.final_obs:
            np.testing.assert_array_equal(x.final_obs[key], y.final_obs[key])
        assert x.extras.keys() == y.extras.keys()
        for key in x.extras:
            np.testing.assert_array_equal(x.extras[key], y.extras[key])
        assert x.episodes == y.episodes
