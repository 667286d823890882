"""Weather and lighting approximations on the top-down view (pure numpy, no simulator)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adaptdrive.envs import perception as P
from adaptdrive.tasks import WEATHER_PRESETS, WeatherSpec


def _view(size: int = 64, value: int = 200) -> np.ndarray:
    return np.full((5, size, size), value, np.uint8)


def test_clear_daylight_is_the_identity() -> None:
    params = P.params_from_weather(WeatherSpec(preset="clear").resolved())
    assert params.is_identity
    obs = _view()
    assert P.apply(obs, params, np.random.default_rng(0)) is obs


def test_fog_fades_the_far_pixels_and_keeps_the_centre() -> None:
    params = P.PerceptionParams(visibility=P.visibility_fraction(70))
    out = P.apply(_view(), params, np.random.default_rng(0))
    assert out.dtype == np.uint8 and out.shape == (5, 64, 64)
    assert (out[:, 30:34, 30:34] == 200).all()  # ego at the centre stays visible
    assert (out[:, 0, 0] == 0).all() and (out[:, 0, 32] == 0).all()  # corners and edges fade out
    denser = P.apply(_view(), P.PerceptionParams(visibility=P.visibility_fraction(100)), np.random.default_rng(0))
    assert denser.sum() < out.sum()


def test_visibility_is_monotone_in_fog() -> None:
    vals = [P.visibility_fraction(f) for f in (0, 10, 50, 90, 100)]
    assert vals == sorted(vals, reverse=True)
    assert vals[0] == pytest.approx(P.FULL_VISIBILITY) and vals[-1] == pytest.approx(P.MIN_VISIBILITY)


def test_night_lowers_contrast_and_adds_noise() -> None:
    assert P.darkness(60) == 0.0 and P.darkness(-60) == 1.0 and 0 < P.darkness(5) < 0.2
    obs = np.zeros((5, 64, 64), np.uint8)
    obs[:, :, 32:] = 250
    out = P.apply(obs, P.PerceptionParams(darkness=1.0), np.random.default_rng(0)).astype(float)
    contrast_before = 250.0
    contrast_after = out[:, :, 32:].mean() - out[:, :, :32].mean()
    assert contrast_after < 0.5 * contrast_before
    assert out[:, :, 32:].std() > 10  # sensor noise


def test_rain_drops_pixels_at_the_documented_rate() -> None:
    p = P.dropout_probability(100)
    assert p == pytest.approx(P.MAX_DROPOUT)
    out = P.apply(_view(84), P.PerceptionParams(dropout=p), np.random.default_rng(1))
    dropped = (out[0] == 0).mean()
    assert abs(dropped - p) < 0.03
    assert ((out == 0).all(axis=0) == (out[0] == 0)).all()  # a pixel drops in all channels together


def test_deterministic_under_a_seeded_generator() -> None:
    params = P.params_from_weather(WeatherSpec(preset="night_rain").resolved())
    obs = np.random.default_rng(5).integers(0, 256, (5, 64, 64), dtype=np.uint8)
    a = P.apply(obs, params, np.random.default_rng(42))
    b = P.apply(obs, params, np.random.default_rng(42))
    c = P.apply(obs, params, np.random.default_rng(43))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_wetness_friction_factor() -> None:
    assert P.wetness_friction_factor(0) == 1.0
    assert P.wetness_friction_factor(100) == pytest.approx(0.6)
    assert P.wetness_friction_factor(60) == pytest.approx(0.76)
    assert P.wetness_friction_factor(500) == pytest.approx(0.6)  # clipped


def test_apply_refuses_wrong_layout() -> None:
    with pytest.raises(ValueError, match="uint8"):
        P.apply(np.zeros((64, 64, 5), np.float32), P.PerceptionParams(darkness=0.5), np.random.default_rng(0))


@pytest.mark.parametrize("preset", sorted(WEATHER_PRESETS))
def test_every_preset_keeps_shape_and_dtype(preset: str) -> None:
    params = P.params_from_weather(WeatherSpec(preset=preset).resolved())
    out = P.apply(_view(), params, np.random.default_rng(0))
    assert out.shape == (5, 64, 64) and out.dtype == np.uint8


@settings(max_examples=40, deadline=None)
@given(fog=st.floats(0, 100), sun=st.floats(-90, 90), rain=st.floats(0, 100), seed=st.integers(0, 2**32 - 1))
def test_never_brightens_beyond_noise(fog: float, sun: float, rain: float, seed: int) -> None:
    params = P.params_from_weather({"fog_density": fog, "sun_altitude": sun, "precipitation": rain})
    obs = np.random.default_rng(seed).integers(0, 256, (3, 32, 32), dtype=np.uint8)
    out = P.apply(obs, params, np.random.default_rng(seed))
    assert out.shape == obs.shape and out.dtype == np.uint8
    if params.darkness == 0.0:  # without noise, every effect only darkens
        assert (out <= obs).all()
