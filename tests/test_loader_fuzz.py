"""Property-based: generated configs and task files either load or raise ConfigError, never anything else."""

from __future__ import annotations

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adaptdrive.config import load_config
from adaptdrive.errors import ConfigError
from adaptdrive.tasks import TaskSet, sample_taskset

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=8), st.sampled_from(["clear", "fog", "Town01", "SC", "metadrive", "second_order",
                                                          "unseen", "seen", 64, 84, 0.5]))
keys = st.sampled_from(["name", "seen", "unseen", "map", "route", "traffic", "weather", "vehicle", "horizon",
                        "blocks", "seed", "kind", "preset", "vehicle_density", "tyre_friction", "env", "meta",
                        "inner", "beta", "obs_size", "backend", "groups", "steps", "defaults", "count", "ranges",
                        "base", "choice", "x"])
trees = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(keys, inner, max_size=5)), max_leaves=20)

SETTINGS = settings(max_examples=300, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def _load_yaml_text(tmp_path, data, loader):
    p = tmp_path / "gen.yaml"
    p.write_text(yaml.safe_dump(data))
    try:
        loader(p)
    except ConfigError:
        pass


@SETTINGS
@given(trees)
def test_task_loader_never_crashes(tmp_path_factory, data):
    _load_yaml_text(tmp_path_factory.mktemp("t"), data, TaskSet.from_yaml)


@SETTINGS
@given(trees)
def test_config_loader_never_crashes(tmp_path_factory, data):
    _load_yaml_text(tmp_path_factory.mktemp("c"), data, load_config)


@SETTINGS
@given(trees)
def test_sampler_spec_never_crashes(data):
    try:
        sample_taskset(data)
    except ConfigError:
        pass


@SETTINGS
@given(st.dictionaries(keys, trees, max_size=3), st.lists(st.text(max_size=20), max_size=3))
def test_overrides_never_crash(base, overrides):
    try:
        load_config(None, overrides, base=base)
    except ConfigError:
        pass
