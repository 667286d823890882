"""Experiment configs: defaults, overrides, and errors that name the file, key, value and allowed values."""

from __future__ import annotations

import pytest

from adaptdrive.config import ExperimentConfig, load_config, parse_override
from adaptdrive.errors import ConfigError
from adaptdrive.schema import describe


def test_defaults_and_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("meta: {beta: 0.01}\nenv: {obs_size: 84}\n")
    cfg = load_config(p, ["meta.meta_batch=3", "adapt.groups=[unseen]", "sampler.ray_address=auto"])
    assert cfg.meta.beta == 0.01 and cfg.env.obs_size == 84 and cfg.meta.meta_batch == 3
    assert cfg.adapt.groups == ["unseen"] and cfg.sampler.ray_address == "auto"
    assert cfg.env.obs_shape == (5, 84, 84)


@pytest.mark.parametrize("text, fragment", [
    ("meta: {betta: 1}", "meta.betta = 1: unknown key; allowed keys: beta"),
    ("env: {obs_size: 70}", "env.obs_size = 70: must be one of 64, 84"),
    ("inner: {gamma: 1.5}", "inner.gamma = 1.5: must be >= 0 and <= 1"),
    ("meta: {variant: third_order}", "meta.variant = 'third_order': must be one of 'second_order'"),
    ("env: {backend: gazebo}", "env.backend = 'gazebo'"),
    ("inner: {n_step: 2.5}", "inner.n_step = 2.5: must be an integer"),
    ("sampler: {envs_per_task: 0}", "sampler.envs_per_task = 0: must be >= 1"),
    ("adapt: {groups: [test]}", "adapt.groups[0] = 'test'"),
    ("model: {channels: [16, x]}", "model.channels[1] = 'x'"),
    ("[1, 2]", "<root>"),
    ("meta: {beta: .nan}", "meta.beta = nan: must be a finite number"),
])
def test_bad_config_files(tmp_path, text, fragment):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert str(p) in str(info.value)
    assert fragment in str(info.value)


def test_bad_override():
    with pytest.raises(ConfigError, match="key.sub=value"):
        parse_override("meta.beta")
    with pytest.raises(ConfigError, match="meta.beta = 'fast'"):
        load_config(None, ["meta.beta=fast"])
    with pytest.raises(ConfigError, match="not a mapping"):
        load_config(None, ["seed=1", "seed.x=1"])


def test_every_key_documented():
    rows = describe(ExperimentConfig)
    assert len(rows) > 40
    assert all(doc for _, doc, _ in rows), [k for k, d, _ in rows if not d]
