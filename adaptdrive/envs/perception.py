"""Documented approximations of weather and lighting on the top-down view, for backends with none.

MetaDrive's physics-only mode has no weather or lighting, and its observation is a top-down
semantic raster (road, past positions, traffic frames), not a camera image. Where a task asks for
fog, night or rain, this module degrades that raster the way a perception stack would degrade
under those conditions. Every effect is an *approximation* (backends record the weather fields as
``approx`` in ``info['task_fields']``):

* **fog** (``fog_density`` 0-100) -> a visibility radius around the ego vehicle (the view's
  centre): pixels fade linearly to black over a band beyond the radius. Radius, as a fraction of
  the view's half side: ``sqrt(2) - (sqrt(2) - 0.25) * fog / 100`` (no fog: the whole view up to
  its corners; fog 70: 0.6; fog 100: a quarter).
* **night** (``sun_altitude`` in degrees) -> darkness ``d = clip((10 - altitude) / 40, 0, 1)``
  (day 0, dusk at 5 deg 0.125, night at -30 deg and below 1): pixel values are scaled by
  ``1 - 0.6 d`` (lower contrast) and Gaussian sensor noise of standard deviation ``25 d`` is added.
* **precipitation** (0-100) -> pixel dropout: each pixel (all channels together) is zeroed with
  probability ``0.2 * precipitation / 100``.
* **wetness** (0-100) -> a tyre-friction factor ``1 - 0.4 * wetness / 100`` (dry 1.0, soaked
  0.6; wet asphalt keeps roughly 0.5-0.75 of the dry friction coefficient). Not a view effect: the
  MetaDrive backend multiplies the vehicle's tyre friction by it.

On the ``state`` observation (a vector whose lidar rays read distance / range, 1 = nothing hit),
:func:`apply_state` degrades the lidar the same way: fog cuts the range to the visibility radius
(``visibility / sqrt(2)`` of the lidar's range: no fog the full range, fog 100 about 18 %), night
adds Gaussian noise of standard deviation ``0.1 d`` to each ray, precipitation drops rays (read as
"nothing hit") with the dropout probability.

Everything is pure numpy on ``(C, H, W)`` uint8 arrays and deterministic under the
:class:`numpy.random.Generator` passed in (backends seed it from the reset seed). Cloudiness has
no effect here.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

#: Visible radius (fraction of the view's half side) without fog: the view's corners.
FULL_VISIBILITY = float(np.sqrt(2.0))
#: Fraction of the view's half side that stays visible at fog density 100.
MIN_VISIBILITY = 0.25
#: Width of the fade band beyond the visibility radius, as a fraction of the view's half side.
FADE_BAND = 0.25
#: Contrast lost at full darkness.
NIGHT_CONTRAST_LOSS = 0.6
#: Sensor-noise standard deviation (pixel values) at full darkness.
NIGHT_NOISE_STD = 25.0
#: Pixel dropout probability at precipitation 100.
MAX_DROPOUT = 0.2
#: Fraction of tyre friction lost on a fully wet road.
WET_FRICTION_LOSS = 0.4


@dataclass(frozen=True)
class PerceptionParams:
    """How the view is degraded (all neutral by default)."""

    visibility: float = FULL_VISIBILITY  # visible radius, fraction of the view's half side (>= sqrt 2: no fog)
    darkness: float = 0.0  # 0 day .. 1 night
    dropout: float = 0.0  # per-pixel dropout probability

    @property
    def is_identity(self) -> bool:
        """True when the view is left unchanged."""
        return self.visibility >= FULL_VISIBILITY and self.darkness <= 0.0 and self.dropout <= 0.0


def visibility_fraction(fog_density: float) -> float:
    """Visible radius (fraction of the view's half side) for a fog density in 0-100."""
    fog = float(np.clip(fog_density, 0.0, 100.0)) / 100.0
    return FULL_VISIBILITY - (FULL_VISIBILITY - MIN_VISIBILITY) * fog


def darkness(sun_altitude: float) -> float:
    """Darkness 0 (day) .. 1 (night) for a sun altitude in degrees."""
    return float(np.clip((10.0 - float(sun_altitude)) / 40.0, 0.0, 1.0))


def dropout_probability(precipitation: float) -> float:
    """Per-pixel dropout probability for a precipitation intensity in 0-100."""
    return MAX_DROPOUT * float(np.clip(precipitation, 0.0, 100.0)) / 100.0


def wetness_friction_factor(wetness: float) -> float:
    """Multiplier of tyre friction for a road wetness in 0-100 (1.0 dry, 0.6 soaked)."""
    return 1.0 - WET_FRICTION_LOSS * float(np.clip(wetness, 0.0, 100.0)) / 100.0


def params_from_weather(weather: dict[str, float]) -> PerceptionParams:
    """View degradation for resolved weather parameters (``WeatherSpec.resolved()``).

    Args:
        weather: mapping with ``fog_density``, ``sun_altitude`` and ``precipitation`` (missing
            keys count as clear daylight).

    Returns:
        The parameters for :func:`apply`.
    """
    return PerceptionParams(
        visibility=visibility_fraction(weather.get("fog_density", 0.0)),
        darkness=darkness(weather.get("sun_altitude", 60.0)),
        dropout=dropout_probability(weather.get("precipitation", 0.0)),
    )


@lru_cache(maxsize=16)
def _fog_mask(height: int, width: int, visibility: float) -> np.ndarray:
    """(H, W) float32 weights: 1 inside the visible radius, fading to 0 over the band beyond it."""
    half = min(height, width) / 2.0
    ys = np.arange(height, dtype=np.float32) + 0.5 - height / 2.0
    xs = np.arange(width, dtype=np.float32) + 0.5 - width / 2.0
    dist = np.sqrt(ys[:, None] ** 2 + xs[None, :] ** 2) / half
    mask = np.clip(1.0 - (dist - visibility) / FADE_BAND, 0.0, 1.0).astype(np.float32)
    mask.setflags(write=False)
    return mask


def apply(obs: np.ndarray, params: PerceptionParams, rng: np.random.Generator) -> np.ndarray:
    """Degrade a top-down view: fog, then night, then precipitation dropout.

    Args:
        obs: (C, H, W) uint8 view, ego vehicle at the centre.
        params: what to apply (see :func:`params_from_weather`).
        rng: the only source of randomness (noise and dropout draw from it).

    Returns:
        A new (C, H, W) uint8 array (``obs`` itself when ``params`` is the identity).

    Raises:
        ValueError: when ``obs`` is not a (C, H, W) uint8 array.
    """
    if obs.ndim != 3 or obs.dtype != np.uint8:
        raise ValueError(f"perception.apply expects a (C, H, W) uint8 array, got shape {obs.shape} dtype {obs.dtype}")
    if params.is_identity:
        return obs
    _, height, width = obs.shape
    img = obs.astype(np.float32)
    if params.visibility < FULL_VISIBILITY:
        img *= _fog_mask(height, width, round(float(params.visibility), 4))[None]
    if params.darkness > 0.0:
        img *= 1.0 - NIGHT_CONTRAST_LOSS * params.darkness
        img += rng.normal(0.0, NIGHT_NOISE_STD * params.darkness, size=img.shape).astype(np.float32)
    if params.dropout > 0.0:
        keep = rng.random((height, width)) >= params.dropout
        img *= keep[None]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


#: Lidar noise standard deviation (fraction of the range) at full darkness.
NIGHT_LIDAR_NOISE_STD = 0.1


def apply_state(vec: np.ndarray, params: PerceptionParams, rng: np.random.Generator, lidar: slice) -> np.ndarray:
    """Degrade the lidar part of a state vector: fog (range cut), night (noise), precipitation (dropout).

    Args:
        vec: (D,) float32 state, entries in [0, 1]; ``vec[lidar]`` are rays as distance / range.
        params: what to apply (see :func:`params_from_weather`).
        rng: the only source of randomness.
        lidar: which entries are lidar rays (the cut is relative to the lidar's range).

    Returns:
        A new (D,) float32 vector (``vec`` itself when ``params`` is the identity).
    """
    if params.is_identity:
        return vec
    out = vec.astype(np.float32, copy=True)
    rays = out[lidar]
    if params.visibility < FULL_VISIBILITY:
        cut = float(params.visibility) / FULL_VISIBILITY
        rays[rays > cut] = 1.0  # beyond the visible range nothing is seen
    if params.darkness > 0.0:
        rays += rng.normal(0.0, NIGHT_LIDAR_NOISE_STD * params.darkness, size=rays.shape).astype(np.float32)
    if params.dropout > 0.0:
        rays[rng.random(rays.shape) < params.dropout] = 1.0
    out[lidar] = np.clip(rays, 0.0, 1.0)
    return out
