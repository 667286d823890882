"""``env.time_feature`` and ``env.time_limit``: the step limit in the state and as a terminal (Pardo et al. 2018)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from adaptdrive.config import load_config
from adaptdrive.envs.base import EnvConfig, StateHistory, make_env, time_limit_ends
from adaptdrive.errors import ConfigError


def test_the_time_feature_is_the_fraction_of_the_limit_left_and_follows_the_history() -> None:
    h = StateHistory(EnvConfig(backend="point", observation="state", state_history=1, time_feature=True))
    s = np.full(5, 0.5, np.float32)
    o = [h.reset(s, horizon=4)] + [h.step(s) for _ in range(5)]
    assert all(x.shape == (5 + 5 + 1,) and x.dtype == np.float32 for x in o)
    np.testing.assert_allclose([x[-1] for x in o], [1.0, 0.75, 0.5, 0.25, 0.0, 0.0])
    np.testing.assert_array_equal(o[2][5:10], s)  # the history sits before it, unchanged
    assert h.reset(s, horizon=2)[-1] == 1.0  # a new episode starts full, with its own limit
    plain = StateHistory(EnvConfig(backend="point", observation="state", time_feature=True))
    assert plain.reset(s, horizon=10).shape == (6,) and plain.step(s)[-1] == pytest.approx(0.9)


@pytest.mark.parametrize("limit", ["bootstrap", "terminal"])
def test_at_the_limit_the_episode_is_truncated_or_terminated(limit: str) -> None:
    cfg = EnvConfig(backend="point", observation="state", time_feature=True, time_limit=limit)
    assert cfg.obs_shape == (5 + 1,)
    env = make_env(cfg)
    obs, info = env.reset(seed=1)
    horizon, t, done = int(info["horizon"]), 0, False
    assert obs[-1] == 1.0 and env.observation_space.contains(obs)
    while not done:  # stand still: only the limit ends the episode
        obs, _, terminated, truncated, _ = env.step(np.array([0.0, -1.0], np.float32))
        t += 1
        assert obs[-1] == pytest.approx(max(0.0, 1 - t / horizon)) and env.observation_space.contains(obs)
        done = terminated or truncated
    assert t == horizon and (terminated, truncated) == ((True, False) if limit == "terminal" else (False, True))
    env.close()


def test_an_end_before_the_limit_is_the_same_under_both_and_the_default_bootstraps() -> None:
    boot, term = EnvConfig(), EnvConfig(observation="state", time_feature=True, time_limit="terminal")
    assert boot.time_limit == "bootstrap" and not boot.time_feature
    for cfg in (boot, term):
        assert time_limit_ends(cfg, True, 3, 10) == (True, False)  # collided or arrived
        assert time_limit_ends(cfg, False, 3, 10) == (False, False)
    assert time_limit_ends(boot, False, 10, 10) == (False, True)
    assert time_limit_ends(term, False, 10, 10) == (True, False)
    assert time_limit_ends(term, True, 10, 10) == (True, False)


def test_bad_combinations_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"env\.time_feature.*needs env\.observation: state"):
        load_config(overrides=["env.time_feature=true"])
    with pytest.raises(ConfigError, match=r"env\.time_limit.*needs env\.time_feature: true"):
        load_config(overrides=["env.observation=state", "env.time_limit=terminal"])
    with pytest.raises(ConfigError, match=r"env\.time_limit.*bootstrap.*terminal"):
        load_config(overrides=["env.time_limit=never"])
    cfg = load_config(overrides=["env.observation=state", "env.time_feature=true", "env.time_limit=terminal",
                                 "env.state_history=4"])
    assert cfg.env.obs_shape == (259 + 36 + 1,)


def test_adaptation_from_a_checkpoint_takes_its_time_feature_and_limit(tmp_path: Path) -> None:
    from adaptdrive.cli import main
    from adaptdrive.experiment import checkpoint_config, override_keys

    assert main(["pretrain", "--quiet", "--set", "tasks=point", "--set", "env.backend=point", "--set",
                 "env.observation=state", "--set", "env.time_feature=true", "--set", "env.time_limit=terminal",
                 "--set", "sampler.kind=inline", "--set", "sampler.num_workers=1", "--set", "model.mlp_hidden=[8]",
                 "--set", f"run.root={tmp_path}", "--set", "run.name=pre", "--set", "inner.segment_steps=20",
                 "--set", "pretrain.env_step_budget=40", "--set", "pretrain.tasks_per_iteration=2"]) == 0
    ckpt = str(tmp_path / "pre" / "checkpoints" / "pretrain-seed0.pt")
    base = load_config(None, ["tasks=point", "env.backend=point", "env.observation=state"])
    cfg = checkpoint_config(ckpt, base)[0]
    assert cfg.env.time_feature and cfg.env.time_limit == "terminal" and cfg.env.obs_shape == (6,)
    # the limit's meaning can be set on the command line (the feature cannot: it is the networks' input)
    explicit = override_keys(["env.time_limit=bootstrap"])
    assert checkpoint_config(ckpt, base, explicit)[0].env.time_limit == "bootstrap"
