"""Top-down raster helpers (pure numpy) for backends that draw their own bird's-eye view.

Coordinates are simulator world metres ``(x, y)`` with a heading ``yaw`` in radians measured from
+x toward +y (CARLA/Unreal: x forward, y right, z up, yaw clockwise seen from above). The view is
ego-centred: the ego sits in the middle of the image, its heading points up and its right-hand
side to the right, so a right turn bends the road to the right in the picture in either
handedness.

Static layers (road, lane markings, route) are rasterised once into a world-aligned bitmap
(:class:`WorldLayer`) at the view's resolution and then sampled per step with the rotated pixel
grid of the view (:func:`view_grid`, :meth:`WorldLayer.sample`); moving things (vehicles,
pedestrians, past positions) are drawn straight into the view (:func:`draw_boxes`,
:func:`draw_points`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LaneSamples:
    """Lane centre samples: one oriented rectangle of ``length`` x ``width`` metres each."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray  # radians
    width: np.ndarray
    length: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @classmethod
    def empty(cls) -> "LaneSamples":
        z = np.zeros(0)
        return cls(z, z, z, z, z)


@dataclass
class WorldLayer:
    """A world-aligned uint8 bitmap: ``data[ix, iy]`` covers ``origin + (ix, iy) * res`` metres."""

    data: np.ndarray
    origin: tuple[float, float]
    res: float

    def sample(self, wx: np.ndarray, wy: np.ndarray) -> np.ndarray:
        """Nearest-pixel values at world points (0 outside the bitmap)."""
        ix = np.floor((wx - self.origin[0]) / self.res).astype(np.int64)
        iy = np.floor((wy - self.origin[1]) / self.res).astype(np.int64)
        inside = (ix >= 0) & (iy >= 0) & (ix < self.data.shape[0]) & (iy < self.data.shape[1])
        out = np.zeros(wx.shape, np.uint8)
        out[inside] = self.data[ix[inside], iy[inside]]
        return out


def empty_layer(bounds: tuple[float, float, float, float], res: float) -> WorldLayer:
    """A zero bitmap covering ``bounds = (xmin, ymin, xmax, ymax)`` at ``res`` metres per pixel."""
    xmin, ymin, xmax, ymax = bounds
    nx = max(1, int(np.ceil((xmax - xmin) / res)) + 1)
    ny = max(1, int(np.ceil((ymax - ymin) / res)) + 1)
    return WorldLayer(np.zeros((nx, ny), np.uint8), (float(xmin), float(ymin)), float(res))


def bounds_of(samples: LaneSamples, margin: float) -> tuple[float, float, float, float]:
    """Bounding box of the samples grown by ``margin`` metres."""
    if len(samples) == 0:
        return (-margin, -margin, margin, margin)
    return (float(samples.x.min() - margin), float(samples.y.min() - margin),
            float(samples.x.max() + margin), float(samples.y.max() + margin))


def _stamp(layer: WorldLayer, px: np.ndarray, py: np.ndarray, value: int) -> None:
    ix = np.floor((px - layer.origin[0]) / layer.res).astype(np.int64).ravel()
    iy = np.floor((py - layer.origin[1]) / layer.res).astype(np.int64).ravel()
    ok = (ix >= 0) & (iy >= 0) & (ix < layer.data.shape[0]) & (iy < layer.data.shape[1])
    layer.data[ix[ok], iy[ok]] = np.maximum(layer.data[ix[ok], iy[ok]], value)


def fill_rects(layer: WorldLayer, s: LaneSamples, value: int = 255) -> None:
    """Fill each sample's oriented rectangle into ``layer`` (point-sampled at half a pixel)."""
    if len(s) == 0:
        return
    step = layer.res * 0.5
    nu = int(np.ceil(float(s.length.max()) / step)) + 1
    nv = int(np.ceil(float(s.width.max()) / step)) + 1
    tu = np.linspace(-0.5, 0.5, nu)
    tv = np.linspace(-0.5, 0.5, nv)
    u = s.length[:, None, None] * tu[None, :, None]  # (N, nu, 1) along the lane
    v = s.width[:, None, None] * tv[None, None, :]  # (N, 1, nv) across the lane
    c, sn = np.cos(s.yaw)[:, None, None], np.sin(s.yaw)[:, None, None]
    px = s.x[:, None, None] + u * c - v * sn
    py = s.y[:, None, None] + u * sn + v * c
    _stamp(layer, px, py, value)


def draw_edges(layer: WorldLayer, s: LaneSamples, value: int = 255) -> None:
    """Draw both lane edges (centre +- width/2) of each sample as thin lines."""
    if len(s) == 0:
        return
    n = int(np.ceil(float(s.length.max()) / (layer.res * 0.5))) + 1
    u = s.length[:, None] * np.linspace(-0.5, 0.5, n)[None, :]
    c, sn = np.cos(s.yaw)[:, None], np.sin(s.yaw)[:, None]
    for side in (-0.5, 0.5):
        v = s.width[:, None] * side
        _stamp(layer, s.x[:, None] + u * c - v * sn, s.y[:, None] + u * sn + v * c, value)


def view_grid(x: float, y: float, yaw: float, size: int, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """World coordinates ``(wx, wy)``, each ``(size, size)``, of the ego-centred view's pixel centres.

    The view is ``distance`` metres on a side; row 0 is ahead of the ego, column 0 to its left.
    """
    res = distance / size
    idx = (np.arange(size) + 0.5) - size / 2.0
    fwd = -idx[:, None] * res  # rows: up = ahead
    right = idx[None, :] * res  # columns: right = the ego's right
    c, s = np.cos(yaw), np.sin(yaw)
    # forward unit (c, s); right unit (-s, c) (yaw + 90 degrees)
    wx = x + fwd * c - right * s
    wy = y + fwd * s + right * c
    return wx, wy


def draw_boxes(
    wx: np.ndarray, wy: np.ndarray, boxes: np.ndarray, values: np.ndarray, min_extent: float = 0.0,
) -> np.ndarray:
    """Rasterise oriented boxes onto a view grid.

    Args:
        wx: World x of the view's pixel centres, ``(H, W)``.
        wy: World y of the view's pixel centres, ``(H, W)``.
        boxes: ``(N, 5)`` rows of ``x, y, yaw (rad), half-length, half-width`` in metres.
        values: ``(N,)`` uint8 value drawn for each box (the maximum wins where they overlap).
        min_extent: Half-extents are grown to at least this (so small walkers stay visible).

    Returns:
        A ``(H, W)`` uint8 image.
    """
    out = np.zeros(wx.shape, np.uint8)
    if len(boxes) == 0:
        return out
    b = np.asarray(boxes, np.float64)
    dx = wx[None] - b[:, 0, None, None]
    dy = wy[None] - b[:, 1, None, None]
    c, s = np.cos(b[:, 2])[:, None, None], np.sin(b[:, 2])[:, None, None]
    u = dx * c + dy * s
    v = -dx * s + dy * c
    ex = np.maximum(b[:, 3], min_extent)[:, None, None]
    ey = np.maximum(b[:, 4], min_extent)[:, None, None]
    inside = (np.abs(u) <= ex) & (np.abs(v) <= ey)
    vals = np.where(inside, np.asarray(values, np.uint8)[:, None, None], 0)
    return vals.max(axis=0).astype(np.uint8)


def draw_points(
    x: float, y: float, yaw: float, size: int, distance: float, points: np.ndarray, value: int = 255,
) -> np.ndarray:
    """Mark world ``points`` ``(N, 2)`` as single pixels in the ego-centred view."""
    out = np.zeros((size, size), np.uint8)
    if len(points) == 0:
        return out
    res = distance / size
    d = np.asarray(points, np.float64) - np.array([x, y])
    c, s = np.cos(yaw), np.sin(yaw)
    fwd = d[:, 0] * c + d[:, 1] * s
    right = -d[:, 0] * s + d[:, 1] * c
    row = np.floor(size / 2.0 - fwd / res).astype(np.int64)
    col = np.floor(size / 2.0 + right / res).astype(np.int64)
    ok = (row >= 0) & (col >= 0) & (row < size) & (col < size)
    out[row[ok], col[ok]] = value
    return out
