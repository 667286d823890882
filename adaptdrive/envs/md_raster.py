"""adaptdrive's own top-down raster for MetaDrive (``EnvConfig.raster = "adaptdrive"``), numpy + OpenCV.

MetaDrive 0.4.3's ``TopDownMultiChannel`` draws every step with pygame: it blits and rotozooms
windows of 2000 x 2000 canvases and smooth-scales the road channel, about half of a MetaDrive
step. This module makes the same (H, W, C) view without pygame on the step path:

* **once per map and route** (:func:`draw_map`): the road channel's canvas in MetaDrive's exact
  world-to-canvas mapping (:class:`CanvasFrame`: 2000 px across the road network's bounding box
  plus 20 m): the route's drivable area (gray 64), then every lane line over it (gray 35,
  MetaDrive's stripe pattern and line widths), with ``cv2.fillConvexPoly``;
* **per step** (:class:`TopDownRaster`): the road is one ``cv2.warpAffine`` of that canvas with
  MetaDrive's window transform (:class:`Rotozoom`) at twice the view size, halved as pygame's
  ``smoothscale`` does; each traffic frame samples the other vehicles' boxes exactly as pygame
  does (its polygon fill, :class:`PolygonRows`, and its fixed-point bilinear rotozoom, only
  around each box); then the past ego positions and the stacked traffic frames.

Measured against MetaDrive's renderer on the urban tasks (``tests/test_md_raster.py``,
``benchmarks/raster_parity.py``): past positions identical; traffic frames light the same pixels
(identical values in 93-100 % of frames, else a pixel or two off by under one gray level); the
road's drawn pixels agree to IoU 0.98-1.0 per frame, its blended pixels differing by 1-2 gray
levels (OpenCV's bilinear rounds where pygame's floors). Cost per step, same process, SCX map,
traffic 0.1, 64 px, loaded 2-core machine: 0.5-0.8 ms here (plus 0.1 ms to list the vehicles)
against 2.7-3.8 ms for MetaDrive's ``observe``.

Channels, as MetaDrive makes them (uint8 with ``norm_pixel=False``: the road's gray cast to uint8
and *then* doubled, route 126, lane lines 70; float32 in [0, 1] with ``norm_pixel=True``: gray /
255 doubled and clipped, route 0.502): 0 road with the route drawn in, 1 past ego positions
(``post_stack`` points ``frame_skip`` steps apart, 255), 2.. the traffic frames (``frame_stack``
of them, ``frame_skip`` steps apart, newest first; vehicles gray 176.37, MetaDrive's blue).

**MetaDrive's geometry, kept for parity.** The view is about ``2 * distance`` metres across
(MetaDrive's ``distance`` is a radius; 59.3 m for 30 m at 64 px). Road and traffic are rotated by ``heading + 90 deg`` on a y-up canvas,
so the view is ego-aligned only at heading 0: at heading ``h`` the picture is turned a further
``2 h`` (after a 90 deg left turn the ego drives down the picture); the past positions are drawn
ego-aligned but mirrored left-right and at twice the map's scale (``resolution / distance`` px per
metre). ``TopDownRaster(aligned=True)`` (``RasterObservation.aligned``) draws the view truly heading-up instead (road and traffic
turned by ``90 deg - heading``, past positions unmirrored at the map's scale); it is not
MetaDrive's picture, so it is not the default.

**Left out on purpose**: MetaDrive's first view of an episode also shows the previous episode's
past positions (its stack is cleared after that draw); here it shows only the current one.
Static obstacles (cones, warning triangles, barriers) are not drawn, as in MetaDrive (only
vehicles and traffic participants are); ``RasterObservation.draw_obstacles = True`` adds them.
"""

from __future__ import annotations

import itertools
import math
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Iterable, Iterator

import cv2
import numpy as np

#: Side of MetaDrive's map canvases in pixels (``TopDownMultiChannel.MAP_RESOLUTION``).
MAP_PIXELS = 2000
#: Metres added to the road network's larger bounding-box side before scaling it to the canvas.
MAP_MARGIN_M = 20.0
#: Gray of the route's drivable area and of lane lines on the road canvas (before the gray cast).
ROUTE_GRAY = 64
LINE_GRAY = 35
#: MetaDrive's colour for other vehicles (``ObjectGraphics.BLUE``).
VEHICLE_RGB = (100, 200, 255)
#: Value of a past ego position.
PAST_POS_VALUE = 255
#: Lane-line stripes (MetaDrive's ``LaneGraphics``): spacing, length, width (m), shortest drawn piece.
STRIPE_SPACING = 5.0
STRIPE_LENGTH = 3.0
LANE_LINE_WIDTH = 0.15
MIN_STRIPE = 0.5 * STRIPE_LENGTH
#: Length of one drivable-area polygon along a lane (``PGDrivableAreaProperty.LANE_SEGMENT_LENGTH``).
LANE_SEGMENT_LENGTH = 4.0
#: Map canvases (4 MB each) kept per observation, most recently used first: a task switch back redraws nothing.
MAP_CACHE = 4
#: Headings smaller than this (rad) are drawn as 0, as MetaDrive does.
HEADING_SNAP = 2 * math.pi / 180
_EPS_DEG = 1e-6  # pygame's Vector2.rotate special-cases multiples of 90 degrees within this


def gray(r: Any, g: Any, b: Any) -> Any:
    """MetaDrive's gray conversion (before its uint8 cast): ``0.299 r + 0.587 g + 0.114 b``."""
    return r * 0.299 + g * 0.587 + b * 0.114


_LEVELS = np.arange(256, dtype=np.float64)
#: Road channel per canvas gray, ``norm_pixel=False``: the gray cast to uint8, then doubled (64 -> 126).
ROAD_LUT = (gray(_LEVELS, _LEVELS, _LEVELS).astype(np.uint8) * np.uint8(2)).astype(np.uint8)
#: Road channel per canvas gray, ``norm_pixel=True``: gray / 255, doubled, clipped to 1 (64 -> 0.50196).
ROAD_NORM_LUT = np.clip(gray(_LEVELS, _LEVELS, _LEVELS).astype(np.float32) / 255 * 2, 0.0, 1.0).astype(np.float32)
#: A vehicle pixel's gray (176.37; uint8 176 with ``norm_pixel=False``) and in [0, 1] (``norm_pixel=True``).
VEHICLE_GRAY_F = np.float32(gray(*np.asarray(VEHICLE_RGB, np.float64)))
VEHICLE_NORM = VEHICLE_GRAY_F / np.float32(255)


# ------------------------------------------------------------------------------ map canvas
@dataclass(frozen=True)
class CanvasFrame:
    """MetaDrive's world-to-canvas mapping of one map (``WorldSurface`` after ``draw_map``).

    Canvas pixel ``(col, row)`` of world ``(x, y)``: ``col = ceil((x - ox) s)``,
    ``row = size - ceil((y - oy) s)`` (y up on the canvas).
    """

    scaling: float  # canvas pixels per metre
    origin: tuple[float, float]  # world point of canvas column 0 / row ``size``
    size: int = MAP_PIXELS

    @classmethod
    def around(cls, bbox: Iterable[float], size: int = MAP_PIXELS) -> "CanvasFrame":
        """The frame MetaDrive fits to a road network's bounding box ``(xmin, xmax, ymin, ymax)``."""
        xmin, xmax, ymin, ymax = (float(v) for v in bbox)
        scaling = size / (max(xmax - xmin, ymax - ymin) + MAP_MARGIN_M) - 0.1
        if scaling <= 0:
            raise ValueError(f"road network too large for a {size} px canvas: bounding box {bbox}")
        half = 0.5 * size / scaling
        return cls(scaling, ((xmin + xmax) / 2 - half, (ymin + ymax) / 2 - half), size)

    def pix(self, length: float) -> int:
        """A length in metres as whole canvas pixels (rounded up)."""
        return math.ceil(length * self.scaling)

    def to_pixels(self, xy: Any) -> np.ndarray:
        """World points ``(..., 2)`` as integer canvas ``(col, row)``, MetaDrive's ``pos2pix``."""
        p = np.asarray(xy, np.float64)
        col = np.ceil((p[..., 0] - self.origin[0]) * self.scaling)
        row = self.size - np.ceil((p[..., 1] - self.origin[1]) * self.scaling)
        return np.stack([col, row], axis=-1).astype(np.int32)


def route_lanes(road_network: Any, checkpoints: list[Any]) -> Iterator[Any]:
    """Every lane of every road between consecutive route checkpoints."""
    for start, end in itertools.pairwise(checkpoints):
        yield from road_network.graph[start][end]


def network_lanes(road_network: Any) -> Iterator[tuple[Any, bool]]:
    """``(lane, two_side)`` for every lane; both lines only on a road's last lane and the start decoration."""
    from metadrive.constants import Decoration

    for start, ends in road_network.graph.items():
        for lanes in ends.values():
            for lane in lanes:
                yield lane, lane is lanes[-1] or start == Decoration.start


def drivable_area_quads(lane: Any) -> list[np.ndarray]:
    """World quads ``(4, 2)`` of a lane's drivable area, ``LANE_SEGMENT_LENGTH`` along it (and the rest)."""
    half = lane.width / 2
    n = int(lane.length / LANE_SEGMENT_LENGTH)
    cuts = [k * LANE_SEGMENT_LENGTH for k in range(n + 1)] + [lane.length]
    return [np.array([lane.position(a, -half), lane.position(a, half), lane.position(b, half), lane.position(b, -half)])
            for a, b in itertools.pairwise(cuts)]


def _stripe_spans(lane: Any, line_type: str, s0: float, count: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Unclipped (starts, ends) of one lane side's stripes, as MetaDrive's ``LaneGraphics.display``."""
    from metadrive.component.lane.straight_lane import StraightLane
    from metadrive.constants import PGLineType

    k = np.arange(count)
    if line_type == PGLineType.NONE:
        return None
    if line_type == PGLineType.BROKEN:
        return s0 + k * STRIPE_SPACING, s0 + k * STRIPE_SPACING + STRIPE_LENGTH
    if line_type not in (PGLineType.CONTINUOUS, PGLineType.SIDE, PGLineType.GUARDRAIL):
        raise ValueError(f"no drawing for lane line type {line_type!r}")
    if isinstance(lane, StraightLane):
        return np.array([s0]), np.array([s0 + count * STRIPE_SPACING + STRIPE_LENGTH])
    return s0 + k * STRIPE_SPACING, s0 + (k + 1) * STRIPE_SPACING  # curves: 5 m chords


def lane_line_segments(lane: Any, frame: CanvasFrame, two_side: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    """World (start, end) points of every stripe MetaDrive draws for a lane's side line(s)."""
    count = int(2 * (2 * frame.size) / (STRIPE_SPACING * frame.scaling))
    s_origin, _ = lane.local_coordinates(np.asarray(frame.origin))
    s0 = (int(s_origin) // STRIPE_SPACING - count // 2) * STRIPE_SPACING
    segments = []
    for side in range(2 if two_side else 1):
        spans = _stripe_spans(lane, lane.line_types[side], s0, count)
        if spans is None:
            continue
        lats = [(side - 0.5) * lane.width_at(s) for s in spans[0]]
        starts, ends = np.clip(spans[0], 0, lane.length), np.clip(spans[1], 0, lane.length)
        for a, b, lat in zip(starts, ends, lats, strict=True):
            if abs(a - b) > MIN_STRIPE:
                segments.append((np.asarray(lane.position(a, lat)), np.asarray(lane.position(b, lat))))
    return segments


def thick_line_quad(p1: np.ndarray, p2: np.ndarray, width: int) -> np.ndarray:
    """Pixel quad of pygame's ``draw.line`` of ``width``: thick across the line's minor axis."""
    lo, hi = width // 2 - (1 - width % 2), width // 2
    (x1, y1), (x2, y2) = p1, p2
    if abs(x1 - x2) <= abs(y1 - y2):  # mostly vertical: grows along x
        return np.array([[x1 - lo, y1], [x1 + hi, y1], [x2 + hi, y2], [x2 - lo, y2]], np.int32)
    return np.array([[x1, y1 - lo], [x1, y1 + hi], [x2, y2 + hi], [x2, y2 - lo]], np.int32)


def draw_map(road_network: Any, checkpoints: list[Any], frame: CanvasFrame | None = None) -> tuple[np.ndarray, CanvasFrame]:
    """The road channel's canvas of a map: the route's drivable area, then every lane line over it.

    Args:
        road_network: MetaDrive ``NodeRoadNetwork`` (``engine.current_map.road_network``).
        checkpoints: road nodes of the route (``agent.navigation.checkpoints``).
        frame: the canvas mapping (default: MetaDrive's, fitted to the network's bounding box).

    Returns:
        ``(canvas, frame)``: a ``(size, size)`` uint8 canvas indexed ``[row, col]`` and its mapping.
    """
    frame = frame or CanvasFrame.around(road_network.get_bounding_box())
    canvas = np.zeros((frame.size, frame.size), np.uint8)
    for lane in route_lanes(road_network, checkpoints):
        for quad in drivable_area_quads(lane):
            cv2.fillConvexPoly(canvas, frame.to_pixels(quad), ROUTE_GRAY)
    width = frame.pix(2 * LANE_LINE_WIDTH)
    for lane, two_side in network_lanes(road_network):
        for a, b in lane_line_segments(lane, frame, two_side):
            cv2.fillConvexPoly(canvas, thick_line_quad(frame.to_pixels(a), frame.to_pixels(b), width), LINE_GRAY)
    return canvas, frame


# ------------------------------------------------------------------------------ per-step view
@dataclass(frozen=True)
class Rotozoom:
    """pygame's ``rotozoom`` of a ``field`` px square and ``ObservationWindow``'s centre crop of ``out`` px.

    In SDL_gfx's 16.16 fixed point (``transformSurfaceRGBA``): :meth:`sample` gives pygame's own
    sample points, :meth:`matrix` the same map as floats for OpenCV.
    """

    field: int  # side of the window cut from the canvas around the ego
    out: int  # side of the cropped result
    icos: int
    isin: int
    dst_half: tuple[int, int]  # half the rotozoomed surface's width and height

    @classmethod
    def make(cls, field: int, out: int, angle_deg: float) -> "Rotozoom":
        """The rotozoom MetaDrive applies: zoom to ``int(out sqrt(2)) + 1`` px, turn ``angle_deg`` counter-clockwise."""
        zoom = (int(out * math.sqrt(2)) + 1) / field
        rad = angle_deg * (math.pi / 180.0)
        sz, cz = math.sin(rad) * zoom, math.cos(rad) * zoom
        cx = cy = cz * (field // 2)
        sx = sy = sz * (field // 2)
        dwh = max(int(math.ceil(max(abs(cx + sy), abs(cx - sy), abs(-cx + sy), abs(-cx - sy)))), 1)
        dhh = max(int(math.ceil(max(abs(sx + cy), abs(sx - cy), abs(-sx + cy), abs(-sx - cy)))), 1)
        zoom_inv = 65536.0 / (zoom * zoom)
        return cls(field, out, int(cz * zoom_inv), int(sz * zoom_inv), (dwh, dhh))

    def _fixed(self) -> tuple[int, int]:
        """Fixed-point source point of view pixel (0, 0), before the per-pixel steps."""
        (dwh, dhh), crop = self.dst_half, self.out // 2
        ox, oy = dwh - crop, dhh - crop  # view pixel -> rotozoomed-surface pixel
        xd, yd = (self.field - 2 * dwh) << 15, (self.field - 2 * dhh) << 15
        ax, ay = (dwh << 16) - self.icos * dwh, (dhh << 16) - self.isin * dwh
        x0 = ax + self.isin * (dhh - oy) + xd + self.icos * ox
        y0 = ay - self.icos * (dhh - oy) + yd + self.isin * ox
        return x0, y0

    def sample(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, ...]:
        """Source pixels ``(ix, iy)`` in the window and 16-bit fractions ``(ex, ey)`` of view pixels, as pygame's."""
        x0, y0 = self._fixed()
        sdx = x0 + self.icos * cols - self.isin * rows
        sdy = y0 + self.isin * cols + self.icos * rows
        return sdx >> 16, sdy >> 16, sdx & 0xFFFF, sdy & 0xFFFF

    def matrix(self, ego_px: Any) -> np.ndarray:
        """``(2, 3)`` affine map from view pixel ``(col, row)`` to canvas pixel (``cv2.WARP_INVERSE_MAP``)."""
        x0, y0 = self._fixed()
        corner = np.array([float(ego_px[0]), float(ego_px[1])]) - self.field // 2
        return np.array([[self.icos, -self.isin, x0], [self.isin, self.icos, y0]]) / 65536.0 + np.array(
            [[0, 0, corner[0]], [0, 0, corner[1]]])


def view_rotozoom(frame: CanvasFrame, heading: float, out: int, distance: float, aligned: bool = False) -> Rotozoom:
    """MetaDrive's ``ObservationWindow`` for a view of ``out`` px: window ``2 ceil(distance sqrt(2) s)`` px.

    Args:
        frame: the canvas mapping.
        heading: the ego's heading (rad, counter-clockwise from +x).
        out: pixels of the window made (the view, or twice it for the road channel).
        distance: MetaDrive's ``distance`` (half the view's width, m).
        aligned: turn by ``90 deg - heading`` (heading up) instead of MetaDrive's ``heading + 90 deg``.
    """
    angle = 90.0 - math.degrees(heading) if aligned else math.degrees(heading) + 90.0
    return Rotozoom.make(2 * frame.pix(distance * math.sqrt(2)), out, angle)


def _rotate_deg(x: float, y: float, angle: float) -> tuple[float, float]:
    """Rotate like pygame's ``Vector2.rotate``: exact at multiples of 90 degrees, else cos/sin."""
    angle = math.fmod(angle, 360.0)
    if angle < 0:
        angle += 360.0
    if math.fmod(angle + _EPS_DEG, 90.0) < 2 * _EPS_DEG:
        quarter = int((angle + _EPS_DEG) / 90) % 4
        return [(x, y), (-y, x), (-x, -y), (y, -x)][quarter]
    r = math.radians(angle)
    return math.cos(r) * x - math.sin(r) * y, math.sin(r) * x + math.cos(r) * y


def halve(image: np.ndarray) -> np.ndarray:
    """Half-size uint8 image, pygame's ``smoothscale`` by exactly 1/2: pairs averaged (floored) along x, then y."""
    a = image.astype(np.uint16)
    x = (a[:, 0::2] + a[:, 1::2]) >> 1
    return ((x[0::2] + x[1::2]) >> 1).astype(np.uint8)


@dataclass(frozen=True)
class PolygonRows:
    """The pixels pygame's ``draw.polygon`` fills: columns ``lo[k]..hi[k]`` of row ``top + k``."""

    top: int
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fill(cls, corners: np.ndarray) -> "PolygonRows":
        """Rows of pygame's ``draw_fillpoly`` of a convex polygon: vertices truncated to ints, x floored per row."""
        px, py = (np.asarray(corners, np.float64).astype(np.int64)[:, k] for k in (0, 1))
        top, bottom = int(py.min()), int(py.max())
        ys = np.arange(top, bottom + 1)
        lo, hi = np.full(ys.shape, 1 << 40), np.full(ys.shape, -(1 << 40))
        for i in range(len(px)):
            (x1, y1), (x2, y2) = (px[i - 1], py[i - 1]), (px[i], py[i])
            if y1 == y2:
                continue
            if y1 > y2:
                x1, y1, x2, y2 = x2, y2, x1, y1
            crosses = ((ys >= y1) & (ys < y2)) | ((ys == bottom) & (y2 == bottom))
            x = (ys - y1) * (x2 - x1) // (y2 - y1) + x1
            lo, hi = np.where(crosses, np.minimum(lo, x), lo), np.where(crosses, np.maximum(hi, x), hi)
        return cls(top, lo, hi)

    def contains(self, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Whether each pixel ``(cols, rows)`` is filled."""
        k = rows - self.top
        inside = (k >= 0) & (k < len(self.lo))
        k = np.clip(k, 0, len(self.lo) - 1)
        return inside & (cols >= self.lo[k]) & (cols <= self.hi[k])


def box_corners(frame: CanvasFrame, box: np.ndarray) -> np.ndarray:
    """A box's ``(4, 2)`` canvas corners as MetaDrive's ``ObjectGraphics.display`` makes them.

    Args:
        frame: the canvas mapping.
        box: centre x, y (m), heading (rad), length, width (m).
    """
    h, w = frame.pix(box[3]), frame.pix(box[4])
    centre = frame.to_pixels(box[:2])
    angle = -math.degrees(snap_heading(float(box[2])))
    return np.array([np.add(_rotate_deg(x, y, angle), centre)
                     for x, y in ((-h / 2, -w / 2), (-h / 2, w / 2), (h / 2, w / 2), (h / 2, -w / 2))])


def blend_gray(lit: np.ndarray, ex: np.ndarray, ey: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    """Gray of pygame's bilinear sample (16.16 fixed point, per channel) between lit and black pixels.

    Args:
        lit: ``(4, ...)`` bool: the sample's pixels (x, y), (x + 1, y), (x, y + 1), (x + 1, y + 1).
        ex: 16-bit x fraction of each sample.
        ey: 16-bit y fraction.
        rgb: colour of a lit pixel.

    Returns:
        float64 gray, MetaDrive's ``0.299 r + 0.587 g + 0.114 b`` of the blended colour.
    """
    channels = []
    for colour in rgb:
        c00, c01, c10, c11 = (lit[k].astype(np.int64) * colour for k in range(4))
        t1 = ((((c01 - c00) * ex) >> 16) + c00) & 0xFF
        t2 = ((((c11 - c10) * ex) >> 16) + c10) & 0xFF
        channels.append((((t2 - t1) * ey) >> 16) + t1)
    return gray(*channels)


def snap_heading(heading: float) -> float:
    """MetaDrive draws headings within 2 degrees of 0 as 0."""
    return heading if abs(heading) > HEADING_SNAP else 0.0


def stack_indices(length: int, skip: int) -> list[int]:
    """Indices of the frames MetaDrive stacks: the newest, then every ``skip``-th one back."""
    return [length - 1 - i * skip for i in range(int(math.ceil(length / skip)))]


class TopDownRaster:
    """Per-step views of one map canvas (pure numpy + OpenCV; see the module docstring).

    Args:
        size: view side in pixels (``resolution_size``).
        distance: MetaDrive's ``distance``: half the view's width in metres.
        frame_stack: traffic frames stacked.
        post_stack: past ego positions drawn.
        frame_skip: steps between stacked frames and between past positions.
        aligned: heading-up view instead of MetaDrive's rotation (see the module docstring).
        norm_pixel: float32 in [0, 1] as MetaDrive's ``norm_pixel=True`` (else its uint8 values).
    """

    def __init__(self, size: int, distance: float, frame_stack: int = 3, post_stack: int = 5, frame_skip: int = 5,
                 aligned: bool = False, norm_pixel: bool = False) -> None:
        self.size, self.distance, self.aligned = int(size), float(distance), bool(aligned)
        self.norm_pixel = bool(norm_pixel)
        self.frame_skip = int(frame_skip)
        self.past_scale = self.size / self.distance  # MetaDrive's px per metre of the past positions
        self._traffic: deque[np.ndarray] = deque(maxlen=(frame_stack - 1) * frame_skip + 1)
        self._past: deque[np.ndarray] = deque(maxlen=(post_stack - 1) * frame_skip + 1)
        self.canvas: np.ndarray | None = None
        self.frame: CanvasFrame | None = None
        self._fresh = True
        self._rows, self._cols = np.mgrid[0:self.size, 0:self.size].astype(np.int64)

    def set_map(self, canvas: np.ndarray, frame: CanvasFrame) -> None:
        """Use a road canvas from :func:`draw_map`."""
        self.canvas, self.frame = canvas, frame

    def reset(self) -> None:
        """Start an episode: the next view shows the current position only and fills the traffic stack."""
        self._past.clear()
        self._fresh = True

    def render(self, ego_xy: Any, heading: float, boxes: np.ndarray) -> np.ndarray:
        """The (H, W, C) view around the ego (MetaDrive's layout and values, before any transpose).

        Args:
            ego_xy: the ego's world position (m).
            heading: the ego's heading (rad).
            boxes: ``(N, 5)`` footprints of the other actors: centre x, y (m), heading (rad), length, width (m).

        Returns:
            ``(size, size, 2 + frame_stack)``: road, past positions, traffic frames; uint8, or
            float32 in [0, 1] with ``norm_pixel``.
        """
        if self.canvas is None or self.frame is None:
            raise RuntimeError("TopDownRaster.render() called before set_map()")
        ego = np.asarray(ego_xy, np.float64)[:2]
        ego_px = self.frame.to_pixels(ego)
        traffic = self.traffic_view(ego_px, heading, boxes)
        self._past.append(ego)
        past = self.past_view(ego, heading)
        if self._fresh:  # as MetaDrive: the first view's position is not kept, the stack starts full
            self._past.clear()
            self._traffic.clear()
            self._traffic.extend([traffic] * (self._traffic.maxlen or 1))
            self._fresh = False
        self._traffic.append(traffic)
        frames = [self._traffic[i] for i in stack_indices(len(self._traffic), self.frame_skip)]
        return self._values(self.road_view(ego_px, heading), past, frames)

    def _values(self, road: np.ndarray, past: np.ndarray, frames: list[np.ndarray]) -> np.ndarray:
        """Stack the road's canvas gray, the past positions and the traffic grays as MetaDrive's channel values."""
        if not self.norm_pixel:
            return np.stack([ROAD_LUT[road], past, *(f.astype(np.uint8) for f in frames)], axis=2)
        return np.stack([ROAD_NORM_LUT[road], past.astype(np.float32) / 255,
                         *(f.astype(np.float32) / 255 for f in frames)], axis=2)

    def road_view(self, ego_px: np.ndarray, heading: float) -> np.ndarray:
        """Canvas gray of the road channel: the window at twice the view size (bilinear), halved."""
        big = 2 * self.size
        m = view_rotozoom(self.frame, heading, big, self.distance, self.aligned).matrix(ego_px)
        window = cv2.warpAffine(self.canvas, m, (big, big), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return halve(window)

    def traffic_view(self, ego_px: np.ndarray, heading: float, boxes: np.ndarray) -> np.ndarray:
        """One traffic frame's gray (float64), as MetaDrive's rotozoom samples its vehicle canvas.

        Each view pixel samples the canvas at pygame's fixed-point point and blends the four pixels
        around it; a pixel is lit when pygame's polygon fill of a box covers it. Only the view
        pixels around each box are evaluated.
        """
        rz = view_rotozoom(self.frame, heading, self.size, self.distance, self.aligned)
        inv = cv2.invertAffineTransform(rz.matrix(ego_px))
        lit = np.zeros((4, self.size, self.size), bool)
        base = np.asarray(ego_px, np.int64) - rz.field // 2
        spans = []
        for box in np.asarray(boxes, np.float64).reshape(-1, 5):
            corners = box_corners(self.frame, box)
            window = self._window(corners @ inv[:, :2].T + inv[:, 2])
            if window is None:
                continue
            ix, iy, _, _ = rz.sample(self._rows[window], self._cols[window])
            poly = PolygonRows.fill(corners)
            for k, (dx, dy) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
                lit[k][window] |= poly.contains(base[0] + ix + dx, base[1] + iy + dy)
            spans.append((window[0].start, window[0].stop, window[1].start, window[1].stop))
        out = np.zeros((self.size, self.size), np.float64)
        if spans:  # blend only the rectangle around every box
            (r0, c0), (r1, c1) = np.min(spans, axis=0)[[0, 2]], np.max(spans, axis=0)[[1, 3]]
            area = (slice(r0, r1), slice(c0, c1))
            _, _, ex, ey = rz.sample(self._rows[area], self._cols[area])
            out[area] = blend_gray(lit[(slice(None), *area)], ex, ey, VEHICLE_RGB)
        return out

    def _window(self, corners: np.ndarray) -> tuple[slice, slice] | None:
        """The view rows and columns a polygon with these view-pixel corners can touch (None: off view)."""
        lo, hi = np.floor(corners.min(axis=0)) - 1, np.ceil(corners.max(axis=0)) + 2
        c0, r0 = (int(v) for v in np.clip(lo, 0, self.size))
        c1, r1 = (int(v) for v in np.clip(hi, 0, self.size))
        return (slice(r0, r1), slice(c0, c1)) if r0 < r1 and c0 < c1 else None

    def past_view(self, ego: np.ndarray, heading: float) -> np.ndarray:
        """Past ego positions, ``frame_skip`` steps apart, as single pixels."""
        out = np.zeros((self.size, self.size), np.uint8)
        h = snap_heading(heading)
        for i in stack_indices(len(self._past), self.frame_skip):
            col, row = self._past_pixel(self._past[i] - ego, h)
            if 0 <= col < self.size and 0 <= row < self.size:
                out[row, col] = PAST_POS_VALUE
        return out

    def _past_pixel(self, diff: np.ndarray, heading: float) -> tuple[int, int]:
        half = self.size / 2
        if self.aligned:
            c, s = math.cos(heading), math.sin(heading)
            f, left = diff[0] * c + diff[1] * s, -diff[0] * s + diff[1] * c
            scale = self.size / (2 * self.distance)
            return int(math.floor(half - left * scale)), int(math.floor(half - f * scale))
        dx, dy = diff[0] * self.past_scale, diff[1] * self.past_scale
        rx, ry = _rotate_deg(dy, dx, math.degrees(heading) + 90)
        lim = float(self.size)
        return int(min(max(ry + half, -lim), lim)), int(min(max(rx + half, -lim), lim))  # int(): pygame truncates


# ------------------------------------------------------------------------------ MetaDrive glue
def map_key(engine: Any, checkpoints: list[Any]) -> tuple[Any, ...]:
    """What fixes a map canvas: the map's config (blocks, seed, lanes) and the route."""
    config = engine.current_map.config
    items = tuple(sorted((str(k), repr(v)) for k, v in dict(config).items()))
    return (items, tuple(checkpoints))


def actor_boxes(engine: Any, ego: Any, obstacles: bool = False) -> np.ndarray:
    """Footprints of what MetaDrive's top-down view draws: every vehicle and traffic participant but the ego.

    Args:
        engine: the MetaDrive engine.
        ego: the ego vehicle (left out).
        obstacles: also static objects (cones, warning triangles, barriers), which MetaDrive leaves out.

    Returns:
        ``(N, 5)`` rows of centre x, y (m), heading (rad), length, width (m).
    """
    from metadrive.component.static_object.base_static_object import BaseStaticObject
    from metadrive.component.traffic_participants.base_traffic_participant import BaseTrafficParticipant
    from metadrive.component.vehicle.base_vehicle import BaseVehicle

    kinds: tuple[type, ...] = (BaseVehicle, BaseTrafficParticipant) + ((BaseStaticObject,) if obstacles else ())
    rows = [(*obj.position[:2], obj.heading_theta, obj.LENGTH, obj.WIDTH)
            for obj in engine.get_objects(lambda o: isinstance(o, kinds)).values() if obj is not ego]
    return np.asarray(rows, np.float64).reshape(-1, 5)


_OBSERVATION_CLASS: Any = None


def observation_class() -> Any:
    """The MetaDrive observation class that renders with :class:`TopDownRaster` (built on first use)."""
    global _OBSERVATION_CLASS
    if _OBSERVATION_CLASS is None:
        import gymnasium as gym
        from metadrive.obs.observation_base import BaseObservation

        class RasterObservation(BaseObservation):
            """MetaDrive observation drawing adaptdrive's raster (what ``TopDownMultiChannel`` returns).

            Reads ``resolution_size``, ``distance``, ``frame_stack``, ``post_stack``, ``frame_skip`` and
            ``norm_pixel`` from the env config; a map's canvas is drawn once per map and route
            (the last :data:`MAP_CACHE` are kept).
            """

            aligned = False
            draw_obstacles = False

            def __init__(self, config: Any) -> None:
                super().__init__(config)
                self.norm_pixel = bool(config["norm_pixel"])
                self.raster = TopDownRaster(config["resolution_size"], config["distance"], config["frame_stack"],
                                            config["post_stack"], config["frame_skip"], aligned=self.aligned,
                                            norm_pixel=self.norm_pixel)
                self.map_draws = 0
                self._maps: OrderedDict[tuple[Any, ...], tuple[np.ndarray, CanvasFrame]] = OrderedDict()

            @property
            def observation_space(self) -> gym.spaces.Box:
                shape = (self.raster.size, self.raster.size, 2 + int(self.config["frame_stack"]))
                if self.norm_pixel:
                    return gym.spaces.Box(0.0, 1.0, shape, np.float32)
                return gym.spaces.Box(0, 255, shape, np.uint8)

            def reset(self, env: Any, vehicle: Any = None) -> None:
                checkpoints = list(vehicle.navigation.checkpoints)
                key = map_key(self.engine, checkpoints)
                if key not in self._maps:
                    self._maps[key] = draw_map(env.current_map.road_network, checkpoints)
                    self.map_draws += 1
                    while len(self._maps) > MAP_CACHE:
                        self._maps.popitem(last=False)
                self._maps.move_to_end(key)
                self.raster.set_map(*self._maps[key])
                self.raster.reset()

            def observe(self, vehicle: Any) -> np.ndarray:
                boxes = actor_boxes(self.engine, vehicle, self.draw_obstacles)
                return self.raster.render(vehicle.position, float(vehicle.heading_theta), boxes)

            def destroy(self) -> None:
                self.raster.set_map(None, None)  # type: ignore[arg-type]
                self._maps.clear()
                super().destroy()

        _OBSERVATION_CLASS = RasterObservation
    return _OBSERVATION_CLASS


_ENV_CLASSES: dict[Any, Any] = {}


def env_class(base: Any, cfg: Any) -> Any:
    """``base`` (a MetaDrive top-down env class), observing with adaptdrive's raster when ``cfg`` asks for it.

    Args:
        base: the MetaDrive env class the backend would build.
        cfg: the :class:`~adaptdrive.envs.base.EnvConfig`; ``raster == "adaptdrive"`` with the top-down
            observation switches the renderer, anything else returns ``base`` unchanged.

    Returns:
        ``base`` or a subclass whose ``get_single_observation`` is a :func:`observation_class` instance
        (so MetaDrive builds no pygame canvas and renders nothing itself).
    """
    if getattr(cfg, "raster", "metadrive") != "adaptdrive" or getattr(cfg, "observation", "topdown") != "topdown":
        return base
    if base not in _ENV_CLASSES:
        class AdaptdriveRasterEnv(base):  # type: ignore[misc, valid-type]
            """MetaDrive top-down env observing with adaptdrive's raster instead of pygame."""

            def get_single_observation(self, _: Any = None) -> Any:
                return observation_class()(self.config)

        _ENV_CLASSES[base] = AdaptdriveRasterEnv
    return _ENV_CLASSES[base]
