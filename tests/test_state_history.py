"""``env.state_history``: the ego entries of the previous K steps appended to the state observation."""

from __future__ import annotations

import numpy as np
import pytest

from adaptdrive.config import ModelConfig, load_config
from adaptdrive.envs.base import STATE_EGO, EnvConfig, StateHistory, make_env
from adaptdrive.errors import ConfigError
from adaptdrive.learn.policy import build_networks, policy_dist


def test_history_shifts_one_step_per_call_and_starts_from_the_first_state() -> None:
    h = StateHistory(EnvConfig(backend="point", observation="state", state_history=3))
    s0, s1, s2 = (np.full(5, v, np.float32) for v in (0.1, 0.2, 0.3))
    o0 = h.reset(s0)
    assert o0.shape == (5 + 3 * 5,) and o0.dtype == np.float32
    np.testing.assert_array_equal(o0[5:], np.tile(s0, 3))
    o1 = h.step(s1)
    np.testing.assert_array_equal(o1[:5], s1)
    np.testing.assert_array_equal(o1[5:], np.concatenate([s0, s0, s0]))
    o2 = h.step(s2)
    np.testing.assert_array_equal(o2[5:], np.concatenate([s1, s0, s0]))
    o3 = h.step(s0)
    np.testing.assert_array_equal(o3[5:], np.concatenate([s2, s1, s0]))
    np.testing.assert_array_equal(h.reset(s2)[5:], np.tile(s2, 3))  # a new episode forgets the old one


def test_no_history_returns_the_observation_itself() -> None:
    obs = np.zeros(5, np.float32)
    h = StateHistory(EnvConfig(backend="point", observation="state"))
    assert h.reset(obs) is obs and h.step(obs) is obs


def test_point_env_with_history_keeps_its_observation_space() -> None:
    cfg = EnvConfig(backend="point", observation="state", state_history=2)
    assert cfg.obs_shape == (5 + 2 * STATE_EGO["point"],)
    env = make_env(cfg)
    plain = make_env(EnvConfig(backend="point", observation="state"))
    obs, _ = env.reset(seed=3)
    ref, _ = plain.reset(seed=3)
    trace, refs = [obs], [ref]
    for t in range(12):
        a = np.array([0.3 * np.sin(t), 1.0], np.float32)
        trace.append(env.step(a)[0])
        refs.append(plain.step(a)[0])
    h = np.stack(trace)
    assert all(env.observation_space.contains(o) for o in h)
    np.testing.assert_array_equal(h[:, :5], np.stack(refs))  # the state itself is unchanged
    np.testing.assert_array_equal(h[1:, 5:10], h[:-1, :5])
    np.testing.assert_array_equal(h[2:, 10:15], h[:-2, :5])


def test_networks_take_the_longer_state() -> None:
    cfg = EnvConfig(backend="point", observation="state", state_history=4)
    nets = build_networks(cfg.obs_shape, ModelConfig())
    theta, _ = nets.init_params(0)
    dist = policy_dist(nets, theta, np.zeros((3, *cfg.obs_shape), np.float32))
    assert tuple(dist.mean.shape) == (3, 2)


def test_history_needs_the_state_observation() -> None:
    with pytest.raises(ConfigError, match=r"env\.state_history.*needs env\.observation: state"):
        load_config(overrides=["env.state_history=2"])
    with pytest.raises(ConfigError, match=r"env\.state_history"):
        load_config(overrides=["env.observation=state", "env.state_history=17"])
    assert load_config(overrides=["env.observation=state", "env.state_history=4"]).env.obs_shape == (259 + 36,)


def test_state_stack_appends_whole_previous_states_after_the_ego_history() -> None:
    cfg = EnvConfig(backend="metadrive", observation="state", state_history=1, state_stack=2, time_feature=True)
    d, e = 259, STATE_EGO["metadrive"]
    assert cfg.obs_shape == (d * 3 + e + 1,)
    h = StateHistory(cfg)
    s0, s1, s2 = (np.arange(d, dtype=np.float32) + v for v in (0.0, 1000.0, 2000.0))
    o0 = h.reset(s0, horizon=4)
    assert o0.shape == cfg.obs_shape
    np.testing.assert_array_equal(o0[d + e: -1], np.concatenate([s0, s0]))  # the first state fills the stack
    h.step(s1)
    o2 = h.step(s2)
    np.testing.assert_array_equal(o2[:d], s2)
    np.testing.assert_array_equal(o2[d: d + e], s1[:e])  # the ego history as before
    np.testing.assert_array_equal(o2[d + e: -1], np.concatenate([s1, s0]))  # then s_{t-1}, s_{t-2}
    assert o2[-1] == pytest.approx(0.5)  # the time left stays last


def test_state_stack_needs_the_state_observation_and_is_bounded() -> None:
    with pytest.raises(ConfigError, match=r"env\.state_stack.*needs env\.observation: state"):
        load_config(overrides=["env.state_stack=1"])
    with pytest.raises(ConfigError, match=r"env\.state_stack"):
        load_config(overrides=["env.observation=state", "env.state_stack=5"])
    assert load_config(overrides=["env.observation=state", "env.state_stack=1"]).env.obs_shape == (2 * 259,)
