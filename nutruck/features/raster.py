"""CaRL's bird's-eye-view raster observation, batched over scenarios (``docs/learning.md``, "The raster observation").

One raster is ``(9, 256, 256)`` uint8 at 2 px/m over 128 m x 128 m around the ego: :data:`FRONT_M` ahead of the
ego's box centre, :data:`BACK_M` behind it, :data:`SIDE_M` to either side.  The ego looks **up** (towards row 0)
and its left is the image's left (column 0): pixel ``(r, c)`` is the square whose centre lies

    ``x = FRONT_M - (r + 0.5) / PIXELS_PER_METER``   metres ahead of the ego's box centre,
    ``y = SIDE_M - (c + 0.5) / PIXELS_PER_METER``    metres to its left,

so the ego's box centre is the corner shared by pixels ``(155, 127)`` and ``(156, 128)`` (50 m = 100 rows above the
bottom edge, 64 m = 128 columns from either side).  The channels (:data:`CHANNELS`) and their values:

====  ===================  ==========================================================================================
index name                 value (CaRL numbers the channels from 1)
====  ===================  ==========================================================================================
 0    drivable area        255 inside a lane / connector polygon, a drivable-area polygon or an intersection
 1    route                255 inside the lanes and connectors of the route's roadblocks (``route_roadblocks``)
 2    lane boundaries      255 on the left and right boundaries of the lanes (not the connectors), about 1 px wide
 3    traffic lights       80 green, 170 yellow, 255 red on the centreline of every lane the log gives a light
 4    stop lines           255 inside the map's stop polygons (``ScenarioBatch.stop_polygons``), else 0
 5    speed limit          :func:`speed_value` of the lane's limit (30 m/s max) on its centreline, 255 where the map
                           has no limit (the connectors' lines drawn over the lanes', as CaRL does)
 6    vehicles             filled boxes of vehicles and bicycles, :func:`speed_value` of their speed (30 m/s max)
 7    pedestrians, static  pedestrians :func:`speed_value` (4 m/s max); cones, barriers, signs, generic objects 127
 8    ego                  the ego's box, :func:`speed_value` of its speed (30 m/s max)
====  ===================  ==========================================================================================

:func:`speed_value` is CaRL's ``int(127.5 + 127.5 * min(v / v_max, 1))``: 127 standing, 255 at ``v_max`` or above,
so a standing object is as visible as a moving one.  Where boxes (or light lines) overlap a pixel keeps the
largest value.  A box covers the pixels whose centre lies inside it, and always the pixel under its centre (a
0.6 m pedestrian is never lost between pixel centres).

Two stages:

- :meth:`BEVRenderer.prepare` (once per pool of scenarios): the static layers (drivable area, route, lane boundaries,
  speed limits) rasterised into one world-aligned raster per scenario at :data:`MAP_RESOLUTION` over the scenario's
  map extent, one int16 word a pixel, stored back to back (ragged, no padding to the largest map); and the points along
  the centrelines of the lanes that have a light, for the lights channel;
- :meth:`BEVRenderer.render` (every step): every output pixel's world raster pixel (nearest) from one affine map
  per row, two layers read with one gather and unpacked into channels 0, 1, 2 and 5; the light points moved into the
  ego frame and coloured by the step's light states; the boxes filled row by row (the column span of each box on
  each pixel row, then its pixels) with one scatter-max.  No per-scenario Python loop.  On the CPU the sampling and
  the box filling are C kernels (``nutruck/features/raster_kernel.c``, pixel for pixel this torch code) where they are
  built; the torch sampling runs in chunks of :data:`CHUNK_ROWS` rows on the CPU (its intermediates stay in cache) and
  of :data:`DEVICE_CHUNK_ROWS` on CUDA.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from .. import _kernels
from ..datatypes.interfaces import Observation
from ..scenario.batch import ScenarioBatch, of_types
from ..scenario.schema import STATIC_TYPES, ObjectType, TrafficLightState
from ._raster_kernel import fill_boxes, sample_static

RASTER_SIZE = 256
"""Pixels per side of the raster."""
PIXELS_PER_METER = 2.0
"""Raster resolution (0.5 m per pixel)."""
FRONT_M = 78.0
"""Metres shown ahead of the ego's box centre."""
BACK_M = 50.0
"""Metres shown behind it."""
SIDE_M = 64.0
"""Metres shown to either side."""
CHANNELS = ("drivable_area", "route", "lane_boundaries", "traffic_lights", "stop_lines", "speed_limit", "vehicles",
            "pedestrians_static", "ego")
"""The raster's channels, in CaRL's order."""
DRIVABLE, ROUTE, BOUNDARY, LIGHT, STOP, SPEED, VEHICLE, PEDESTRIAN, EGO = range(len(CHANNELS))

MAX_VEHICLE_SPEED = 30.0
"""m/s: the speed (and speed limit) coded 255 for vehicles, the ego and the speed-limit lines."""
MAX_PEDESTRIAN_SPEED = 4.0
"""m/s: the speed coded 255 for pedestrians."""
STATIC_OBJECT_VALUE = 127
"""Value of static objects (traffic cones, barriers, construction-zone signs, generic objects): a standing speed."""
NO_LIMIT_VALUE = 255
"""Speed-limit value of a lane whose map gives no limit (``lane_speed_limit_is_default``; CaRL codes nuPlan's
missing limit as the maximum)."""
LIGHT_VALUES = {TrafficLightState.GREEN: 80, TrafficLightState.YELLOW: 170, TrafficLightState.RED: 255, TrafficLightState.UNKNOWN: 0}
"""Traffic-light channel values by :class:`~nutruck.scenario.schema.TrafficLightState` (unknown: not drawn)."""

VEHICLE_TYPES = (ObjectType.VEHICLE, ObjectType.BICYCLE)
"""Drawn in the vehicles channel (as CaRL does with nuPlan's VEHICLE and BICYCLE)."""

MAP_RESOLUTION = 0.5
"""m per pixel of the world-aligned static rasters (the output's own resolution; 0.25 halves the aliasing of edges
under rotation for four times the memory)."""
LINE_STEP = 0.25
"""Polylines are rasterised into the world rasters as points every ``LINE_STEP`` world pixels along each segment
(every pixel a segment crosses, but for corners it only grazes)."""
LIGHT_POINT_SPACING = 0.25
"""m between the points of the light lines (half an output pixel: a 1-px line without gaps)."""
CHUNK_ROWS = 8
"""Output rows processed together on the CPU by the static sampling (8 x 256 x 256 pixels: the int32 / float32
intermediates stay in the L2 cache)."""
DEVICE_CHUNK_ROWS = 256
"""Output rows processed together off the CPU (e.g. CUDA), and on the CPU with ``chunk_rows=None``: about 0.5 GB of
intermediates."""
PREPARE_CHUNK_PIXELS = 1 << 25
"""World pixels rasterised together in :meth:`BEVRenderer.prepare` (its int32 winding canvas: 128 MB)."""

_FLAG_BITS = ((DRIVABLE, 0), (ROUTE, 1), (BOUNDARY, 2), (STOP, 3))
"""Channel and bit of the world rasters' flag byte."""


def speed_value(speed: torch.Tensor, max_speed: float) -> torch.Tensor:
    """CaRL's speed coding: ``floor(127.5 + 127.5 * clamp(speed / max_speed, 0, 1))`` as uint8 (127 standing, 255 at
    ``max_speed`` or faster); ``speed`` any shape, m/s."""
    return (127.5 + 127.5 * (speed / max_speed).clamp(0.0, 1.0)).floor().to(torch.uint8)


@dataclass
class MapRasters:
    """The static layers of a pool of P scenarios (:meth:`BEVRenderer.prepare`).

    Scenario p's world raster is ``height[p]`` rows by ``width[p]`` columns of ``resolution`` metres, stored row by row
    at ``layers[offset[p]:]``; pixel ``(i, j)`` covers ``x in origin_x + [j, j + 1) * resolution`` and
    ``y in origin_y + [i, i + 1) * resolution`` in the batch's local frame.  Its first and last rows and columns are
    zero, so a lookup clamped into the raster reads "nothing" off the map.
    """

    resolution: float
    origin: torch.Tensor
    """``(P, 2)`` the corner of pixel (0, 0), m."""
    height: torch.Tensor
    """``(P,)`` long."""
    width: torch.Tensor
    """``(P,)`` long."""
    offset: torch.Tensor
    """``(P,)`` long: index of the scenario's pixel (0, 0) in ``layers``."""
    layers: torch.Tensor
    """``(N,)`` int16, one word per world pixel: bit 0 drivable, bit 1 route, bit 2 lane boundary, bit 3 stop line, bits 8-15 the
    speed-limit value."""
    light_xy: torch.Tensor
    """``(P, M, 2)`` points along the centrelines of the lanes that have a light somewhere in the log, m."""
    light_lane: torch.Tensor
    """``(P, M)`` long: the lane of each point (its index in the batch's lanes, and in ``Observation.traffic_light``)."""
    light_valid: torch.Tensor
    """``(P, M)`` bool."""

    @property
    def num_scenarios(self) -> int:
        return self.origin.shape[0]

    @property
    def max_pixels(self) -> int:
        """Pixels of the largest world raster."""
        return int((self.height * self.width).max()) if self.num_scenarios else 0

    @property
    def nbytes(self) -> int:
        """Memory held, bytes."""
        return sum(getattr(self, f.name).numel() * getattr(self, f.name).element_size()
                   for f in fields(self) if isinstance(getattr(self, f.name), torch.Tensor))

    def to(self, device: torch.device | str) -> "MapRasters":
        kw = {f.name: (getattr(self, f.name).to(device) if isinstance(getattr(self, f.name), torch.Tensor) else getattr(self, f.name))
              for f in fields(self)}
        return MapRasters(**kw)


class BEVRenderer:
    """CaRL's 9-channel raster, batched (module docstring).  ``map_resolution``: m per pixel of the static world
    rasters; ``chunk_rows``: output rows per chunk of the static sampling's torch code on the CPU (None:
    :data:`DEVICE_CHUNK_ROWS`, as on CUDA)."""

    def __init__(self, map_resolution: float = MAP_RESOLUTION, chunk_rows: int | None = CHUNK_ROWS):
        self.map_resolution = float(map_resolution)
        self.chunk_rows = chunk_rows
        S = RASTER_SIZE
        ppm = PIXELS_PER_METER
        self.shape = (len(CHANNELS), S, S)
        self._ahead = FRONT_M - (torch.arange(S, dtype=torch.float64) + 0.5) / ppm  # (S,) m ahead of each pixel row
        self._left = SIDE_M - (torch.arange(S, dtype=torch.float64) + 0.5) / ppm  # (S,) m left of each pixel column

    # ----- once per pool ----------------------------------------------------------------------------------------
    def prepare(self, batch: ScenarioBatch) -> MapRasters:
        """Rasterise the static layers of every scenario of ``batch`` (module docstring), on the batch's device."""
        res = self.map_resolution
        dev = batch.lane_centerline.device
        lane_ok = batch.lane_valid
        lane_pt = batch.lane_point_valid & lane_ok[..., None]
        lane_poly_ok = batch.lane_polygon_valid & lane_ok[..., None]
        rings = [(batch.lane_polygon, lane_poly_ok), (batch.drivable_polygons, batch.drivable_point_valid)]
        if batch.intersection_polygons is not None:
            rings.append((batch.intersection_polygons, batch.intersection_point_valid))

        lo, hi = _bounds([(batch.lane_left, lane_pt), (batch.lane_right, lane_pt), (batch.lane_centerline, lane_pt)] + rings)
        first = torch.floor(lo / res).long() - 2  # a zero margin of two pixels
        last = torch.ceil(hi / res).long() + 2
        origin = first.to(batch.lane_centerline.dtype) * res
        width = last[:, 0] - first[:, 0] + 1  # the last column closes every row's winding sum: always zero
        height = last[:, 1] - first[:, 1]
        size = height * width
        offset = torch.cumsum(size, 0) - size
        layers = torch.zeros(int(size.sum()), dtype=torch.int16, device=dev)

        on_route = _route_lanes(batch)
        speed_key = torch.where(batch.lane_speed_limit_is_default, torch.full_like(batch.lane_speed_limit, 255.0, dtype=torch.float32),
                                speed_value(batch.lane_speed_limit.float(), MAX_VEHICLE_SPEED).float()).long()
        speed_key = speed_key + 256 * batch.lane_is_connector.long()  # the connectors' lines over the lanes'
        boundary_ok = lane_pt & ~batch.lane_is_connector[..., None]

        for s, e in _chunks(size.tolist(), PREPARE_CHUNK_PIXELS):
            grid = _Grid(origin[s:e], height[s:e], width[s:e], offset[s:e] - offset[s], int(size[s:e].sum()), res)
            drivable = grid.fill([(r[s:e], v[s:e]) for r, v in rings])
            route = grid.fill([(batch.lane_polygon[s:e], lane_poly_ok[s:e] & on_route[s:e, :, None])])
            boundary = torch.zeros(grid.n, dtype=torch.bool, device=dev)
            for line in (batch.lane_left, batch.lane_right):
                boundary[grid.line_pixels(line[s:e], boundary_ok[s:e])[0]] = True
            speed = torch.zeros(grid.n, dtype=torch.int32, device=dev)
            pix, lane = grid.line_pixels(batch.lane_centerline[s:e], lane_pt[s:e])
            speed.scatter_reduce_(0, pix, speed_key[s:e].flatten()[lane].int(), "amax")
            out = layers[int(offset[s]) : int(offset[s]) + grid.n]
            stop = grid.fill([(batch.stop_polygons[s:e], batch.stop_point_valid[s:e])]) if batch.stop_polygons is not None \
                and batch.stop_polygons.shape[1] else torch.zeros(grid.n, dtype=torch.bool, device=dev)
            word = drivable.int() | (route.int() << 1) | (boundary.int() << 2) | (stop.int() << 3) | ((speed & 255) << 8)
            out.copy_(torch.where(word >= 1 << 15, word - (1 << 16), word))  # bits 8-15 as a signed int16

        lit = (batch.lane_traffic_light != TrafficLightState.UNKNOWN).any(1) & lane_ok  # (P, L)
        light_xy, light_lane, light_valid = _line_points(batch.lane_centerline, lane_pt & lit[..., None], LIGHT_POINT_SPACING)
        return MapRasters(resolution=res, origin=origin, height=height, width=width, offset=offset, layers=layers,
                          light_xy=light_xy, light_lane=light_lane, light_valid=light_valid)

    # ----- every step ----------------------------------------------------------------------------------------------
    def render(self, obs: Observation, maps: MapRasters, rows: torch.Tensor | None = None, out: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, 9, 256, 256)`` uint8 rasters of the B observation rows.

        ``rows`` ``(B,)`` long: the row of the prepared pool ``maps`` each observation row shows (an environment's slots
        point into one prepared pool; None: row i of the pool); ``obs.traffic_light`` indexes that pool row's lanes.
        Reads ``obs.ego_xy / ego_heading / ego_size / ego_vel`` and ``obs.agent_xy / agent_heading / agent_size /
        agent_vel / agent_type / agent_valid`` (all in the pool's local frames) and ``obs.traffic_light``.  ``out``: a
        contiguous ``(B, 9, 256, 256)`` uint8 tensor to write into (e.g. a slice of a rollout buffer) instead of a
        new one.
        """
        B = obs.ego_xy.shape[0]
        dev = obs.ego_xy.device
        rows = torch.arange(B, device=dev) if rows is None else rows.to(device=dev, dtype=torch.long)
        if out is None:
            out = torch.empty((B, *self.shape), dtype=torch.uint8, device=dev)
        elif out.shape != (B, *self.shape) or out.dtype != torch.uint8 or not out.is_contiguous():
            raise ValueError(f"out must be a contiguous uint8 tensor of shape {(B, *self.shape)}")
        out[:, LIGHT].zero_()  # the sparse channels; the static sampling writes all of 0-2, 4 and 5
        out[:, VEHICLE:].zero_()
        if B == 0:
            return out
        self._sample_static(obs, maps, rows, out)
        flat = out.view(-1)
        self._draw_lights(obs, maps, rows, flat)
        self._draw_boxes(obs, flat)
        return out

    def _sample_static(self, obs: Observation, maps: MapRasters, rows: torch.Tensor, out: torch.Tensor) -> None:
        """Channels 0, 1, 2 and 5: each output pixel reads the world raster pixel under its centre (nearest)."""
        B, S = out.shape[0], RASTER_SIZE
        dev = out.device
        res = maps.resolution
        # the output pixel (r, c) sits at world raster coordinates u = u_row[r] + u_col[c], v = v_row[r] + v_col[c]
        # (in world pixels); float64 for the per-row affine terms, float32 per pixel
        h = obs.ego_heading.double()
        cos, sin = torch.cos(h)[:, None], torch.sin(h)[:, None]
        rel = (obs.ego_xy.double() - maps.origin[rows].double()) / res  # (B, 2)
        ahead, left = self._ahead.to(dev)[None] / res, self._left.to(dev)[None] / res
        u_row, u_col = (rel[:, :1] + ahead * cos).float(), (-left * sin).float()
        v_row, v_col = (rel[:, 1:] + ahead * sin).float(), (left * cos).float()
        u_max = (maps.width[rows] - 1).float()[:, None, None]
        v_max = (maps.height[rows] - 1).float()[:, None, None]
        width = maps.width[rows][:, None, None]
        offset = maps.offset[rows][:, None, None]
        words = maps.layers  # one gather reads both layers of a world pixel
        if _kernels.takes("raster_sample", u_row, u_col, v_row, v_col, u_max, v_max, words, out, when=maps.max_pixels < 2**31):
            sample_static(u_row, u_col, v_row, v_col, u_max, v_max, width, offset, words, tuple(ch for ch, _ in _FLAG_BITS), SPEED, out)
            return

        C = min(B, self.chunk_rows if self.chunk_rows is not None and dev.type == "cpu" else DEVICE_CHUNK_ROWS)
        u = torch.empty(C, S, S, device=dev)
        v = torch.empty(C, S, S, device=dev)
        iu = torch.empty(C, S, S, dtype=torch.long, device=dev)
        iv = torch.empty(C, S, S, dtype=torch.long, device=dev)
        got = torch.empty(C, S, S, dtype=torch.int16, device=dev)
        tmp = torch.empty(C, S, S, dtype=torch.int16, device=dev)
        for s in range(0, B, C):
            e = min(s + C, B)
            n = e - s
            uu, vv, ju, jv, g, tt = u[:n], v[:n], iu[:n], iv[:n], got[:n], tmp[:n]
            torch.add(u_row[s:e, :, None], u_col[s:e, None, :], out=uu)
            torch.add(v_row[s:e, :, None], v_col[s:e, None, :], out=vv)
            torch.minimum(uu.clamp_min_(0.0), u_max[s:e], out=uu)  # off the map: the raster's zero border
            torch.minimum(vv.clamp_min_(0.0), v_max[s:e], out=vv)
            ju.copy_(uu)  # truncation = floor (non-negative)
            jv.copy_(vv)
            jv.mul_(width[s:e]).add_(offset[s:e]).add_(ju)  # offset + row * width + column
            torch.gather(words, 0, jv.view(-1), out=g.view(-1))
            # a flag bit to the sign bit, then an arithmetic shift: 0 / -1, which is 255 as uint8
            for ch, bit in _FLAG_BITS:
                torch.bitwise_left_shift(g, 15 - bit, out=tt)
                torch.bitwise_right_shift(tt, 15, out=out[s:e, ch])
            torch.bitwise_right_shift(g, 8, out=out[s:e, SPEED])  # the low byte of the shifted word

    def _ego_frame(self, obs: Observation, xy: torch.Tensor, heading: torch.Tensor | None = None):
        """Positions ``xy`` ``(B, ..., 2)`` (and headings ``(B, ...)``) in the ego frame: metres ahead, to the left
        (and the heading relative to the ego's)."""
        rel = xy - obs.ego_xy.view(-1, *([1] * (xy.dim() - 2)), 2)
        h = obs.ego_heading.view(-1, *([1] * (xy.dim() - 2)))
        cos, sin = torch.cos(h), torch.sin(h)
        ahead = rel[..., 0] * cos + rel[..., 1] * sin
        left = -rel[..., 0] * sin + rel[..., 1] * cos
        return ahead, left, (None if heading is None else heading - h)

    def _draw_lights(self, obs: Observation, maps: MapRasters, rows: torch.Tensor, flat: torch.Tensor) -> None:
        """Channel 3: the light points of each row's lanes, coloured by ``obs.traffic_light``."""
        if maps.light_xy.shape[1] == 0 or obs.traffic_light.shape[1] == 0:
            return
        S, ppm = RASTER_SIZE, PIXELS_PER_METER
        b, m = maps.light_valid[rows].nonzero(as_tuple=True)  # only the rows whose lanes have lights
        p = rows[b]
        rel = maps.light_xy[p, m].to(obs.ego_xy.dtype) - obs.ego_xy[b]
        cos, sin = torch.cos(obs.ego_heading[b]), torch.sin(obs.ego_heading[b])
        r = torch.floor((FRONT_M - (rel[:, 0] * cos + rel[:, 1] * sin)) * ppm).long()
        c = torch.floor((SIDE_M - (-rel[:, 0] * sin + rel[:, 1] * cos)) * ppm).long()
        lane = maps.light_lane[p, m]
        L = obs.traffic_light.shape[1]
        state = obs.traffic_light[b, lane.clamp(0, L - 1)].long()
        state = torch.where(lane < L, state, int(TrafficLightState.UNKNOWN))
        lut = torch.tensor([LIGHT_VALUES[TrafficLightState(i)] for i in range(len(LIGHT_VALUES))], dtype=torch.uint8, device=flat.device)
        value = lut[state.clamp(0, len(LIGHT_VALUES) - 1)]
        keep = (value > 0) & (r >= 0) & (r < S) & (c >= 0) & (c < S)
        index = ((b * len(CHANNELS) + LIGHT) * S + r) * S + c
        flat.scatter_reduce_(0, index[keep], value[keep], "amax")

    def _draw_boxes(self, obs: Observation, flat: torch.Tensor) -> None:
        """Channels 6, 7, 8: the agents' and the ego's boxes."""
        dev = flat.device
        B, A = obs.agent_type.shape
        kind = obs.agent_type
        is_vehicle = of_types(kind, VEHICLE_TYPES)
        is_ped = kind == ObjectType.PEDESTRIAN
        is_static = of_types(kind, STATIC_TYPES)
        speed = torch.linalg.norm(obs.agent_vel.float(), dim=-1)
        value = torch.where(is_vehicle, speed_value(speed, MAX_VEHICLE_SPEED),
                            torch.where(is_ped, speed_value(speed, MAX_PEDESTRIAN_SPEED), torch.full_like(kind, STATIC_OBJECT_VALUE, dtype=torch.uint8)))
        channel = torch.where(is_vehicle, VEHICLE, PEDESTRIAN)
        ahead, left, rel_heading = self._ego_frame(obs, obs.agent_xy, obs.agent_heading)
        size = obs.agent_size[..., :2]
        reach = 0.5 * torch.linalg.norm(size, dim=-1)  # the box's circumradius
        half_depth = 0.5 * (FRONT_M + BACK_M)
        in_view = ((ahead - (FRONT_M - half_depth)).abs() <= half_depth + reach) & (left.abs() <= SIDE_M + reach)
        keep = obs.agent_valid & (is_vehicle | is_ped | is_static) & in_view
        b, a = keep.nonzero(as_tuple=True)
        ego_speed = torch.linalg.norm(obs.ego_vel.float(), dim=-1)
        zeros = torch.zeros(B, dtype=ahead.dtype, device=dev)
        ego_size = obs.ego_size[:, :2].to(ahead.dtype).expand(B, 2)
        _fill_boxes(
            flat,
            batch=torch.cat([b, torch.arange(B, device=dev)]),
            channel=torch.cat([channel[b, a], torch.full((B,), EGO, device=dev, dtype=channel.dtype)]),
            ahead=torch.cat([ahead[b, a], zeros]), left=torch.cat([left[b, a], zeros]),
            heading=torch.cat([rel_heading[b, a], zeros]),
            length=torch.cat([size[b, a, 0].to(ahead.dtype), ego_size[:, 0]]), width=torch.cat([size[b, a, 1].to(ahead.dtype), ego_size[:, 1]]),
            value=torch.cat([value[b, a], speed_value(ego_speed, MAX_VEHICLE_SPEED)]),
        )


# ----- box filling ----------------------------------------------------------------------------------------------------
def _fill_boxes(flat: torch.Tensor, batch: torch.Tensor, channel: torch.Tensor, ahead: torch.Tensor, left: torch.Tensor, heading: torch.Tensor,
                length: torch.Tensor, width: torch.Tensor, value: torch.Tensor) -> None:
    """Scatter-max ``value`` ``(N,)`` uint8 over the pixels of N boxes into the flat ``(B * 9 * S * S,)`` rasters:
    the pixels whose centre lies inside the box (centre ``ahead, left`` m in the ego frame, ``heading`` relative to
    the ego's, ``length`` x ``width`` m), and the pixel under the centre.  Row by row: the box's pixel rows, the column
    span of the box on each row's centre line, then the pixels of the span (``rk_boxes`` in C where it takes the call,
    the same arithmetic)."""
    if batch.numel() == 0:
        return
    S, ppm, nc = RASTER_SIZE, PIXELS_PER_METER, len(CHANNELS)
    ahead, left, heading, length, width = (t.float() for t in (ahead, left, heading, length, width))
    row_c = (FRONT_M - ahead) * ppm  # continuous pixel coordinates of the centre
    col_c = (SIDE_M - left) * ppm
    cos, sin = torch.cos(heading), torch.sin(heading)
    hl, hw = 0.5 * length * ppm, 0.5 * width * ppm
    # in pixel coordinates (column, row) the box's forward axis is (-sin, -cos) and its left axis (-cos, sin)
    plane = batch * nc + channel  # (N,)
    if _kernels.takes("raster_boxes", row_c, col_c, cos, sin, hl, hw, flat):
        fill_boxes(plane, row_c, col_c, cos, sin, hl, hw, value, flat, S)
        return
    extent = hl * cos.abs() + hw * sin.abs()  # half height of the box in rows
    r0 = torch.ceil(row_c - extent - 0.5).clamp(0, S).long()
    r1 = torch.floor(row_c + extent - 0.5).clamp(-1, S - 1).long()
    k, row = _expand(r0, (r1 - r0 + 1).clamp_min(0))
    dy = row.float() + 0.5 - row_c[k]

    def span(a: torch.Tensor, bb: torch.Tensor, half: torch.Tensor):
        """The dx with |a dx + bb dy| <= half on each row (a ~ 0: all or nothing, through a tiny divisor)."""
        a = torch.where(a.abs() < 1e-6, torch.full_like(a, 1e-6), a)
        x0, x1 = (-half - bb * dy) / a, (half - bb * dy) / a
        return torch.minimum(x0, x1), torch.maximum(x0, x1)

    lo1, hi1 = span(-sin[k], -cos[k], hl[k])
    lo2, hi2 = span(-cos[k], sin[k], hw[k])
    lo = torch.maximum(lo1, lo2).clamp(-4.0 * S, 4.0 * S)
    hi = torch.minimum(hi1, hi2).clamp(-4.0 * S, 4.0 * S)
    c0 = torch.ceil(col_c[k] + lo - 0.5).clamp(0, S).long()
    c1 = torch.floor(col_c[k] + hi - 0.5).clamp(-1, S - 1).long()
    j, index = _expand((plane[k] * S + row) * S + c0, (c1 - c0 + 1).clamp_min(0))  # the span's pixels
    # the pixel under each centre
    rc, cc = torch.floor(row_c).long(), torch.floor(col_c).long()
    inside = (rc >= 0) & (rc < S) & (cc >= 0) & (cc < S)
    centre = (plane * S + rc) * S + cc
    flat.scatter_reduce_(0, torch.cat([index, centre[inside]]), torch.cat([value[k][j], value[inside]]), "amax")


def _expand(start: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(owner, start[owner] + i)`` for i in ``range(count[owner])`` of every owner, in order."""
    owner = torch.repeat_interleave(torch.arange(count.numel(), device=count.device), count)
    first = torch.cumsum(count, 0) - count
    step = torch.arange(owner.numel(), device=count.device) - first[owner]
    return owner, start[owner] + step




# ----- static rasterisation (prepare) --------------------------------------------------------------------------------
class _Grid:
    """The world rasters of a run of scenarios, back to back in one flat buffer of ``n`` pixels."""

    def __init__(self, origin: torch.Tensor, height: torch.Tensor, width: torch.Tensor, offset: torch.Tensor, n: int, res: float):
        self.origin, self.height, self.width, self.offset, self.n, self.res = origin, height, width, offset, n, res

    def fill(self, ring_sets: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """``(n,)`` bool: pixel centres inside any of the polygons of ``ring_sets`` (each ``(P, G, Q, 2)`` open rings with
        ``(P, G, Q)`` validity, the valid vertices first).  Non-zero winding over every polygon, each counted
        counter-clockwise: the signed crossings of the edges with each pixel row's centre line are added at the first
        pixel right of the crossing, and a running sum along the flat buffer gives each pixel's winding number (every
        row's crossings sum to zero, and the last column, right of every crossing, closes the row)."""
        acc = torch.zeros(self.n, dtype=torch.int32, device=self.origin.device)
        for rings, valid in ring_sets:
            index, weight = self._crossings(rings, valid)
            acc.index_add_(0, index, weight)
        return torch.cumsum(acc, 0, dtype=torch.int32) > 0

    def _crossings(self, rings: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        P, G, Q, _ = rings.shape
        dev = rings.device
        if P * G * Q == 0:
            return torch.zeros(0, dtype=torch.long, device=dev), torch.zeros(0, dtype=torch.int32, device=dev)
        n = valid.sum(-1)  # (P, G)
        q = torch.arange(Q, device=dev)
        nxt = torch.where(q + 1 < n[..., None], q + 1, torch.zeros_like(q))
        a = rings.double()
        b = torch.gather(a, 2, nxt[..., None].expand(P, G, Q, 2))
        ok = valid & (n[..., None] >= 3)
        area = torch.where(ok, a[..., 0] * b[..., 1] - b[..., 0] * a[..., 1], torch.zeros((), dtype=a.dtype, device=dev)).sum(-1)
        o = self.origin.double()[:, None, None, :]
        pa, pb = (a - o) / self.res, (b - o) / self.res
        weight = torch.sign(area)[..., None] * -torch.sign(pb[..., 1] - pa[..., 1])  # +1 inside a polygon, per crossing left of it
        sel = ok & (weight != 0)
        p = torch.arange(P, device=dev)[:, None, None].expand(P, G, Q)[sel]
        pa, pb, weight = pa[sel], pb[sel], weight[sel]
        H, W = self.height[p], self.width[p]
        va, vb = pa[:, 1], pb[:, 1]
        r0 = torch.minimum(torch.ceil(torch.minimum(va, vb) - 0.5).long().clamp_min(0), H)
        r1 = torch.minimum(torch.ceil(torch.maximum(va, vb) - 0.5).long().clamp_min(0), H)
        e, row = _expand(r0, (r1 - r0).clamp_min(0))  # rows whose centre line the edge crosses (half-open)
        t = (row.double() + 0.5 - va[e]) / (vb[e] - va[e])
        u = pa[e, 0] + t * (pb[e, 0] - pa[e, 0])
        col = torch.minimum(torch.ceil(u - 0.5).long().clamp_min(0), W[e] - 1)
        return self.offset[p[e]] + row * W[e] + col, weight[e].to(torch.int32)

    def line_pixels(self, lines: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pixels along the polylines ``lines`` ``(P, L, K, 2)`` (segments between consecutive valid points):
        ``(pixel index (M,), the line's flat index p * L + l (M,))``, a point every :data:`LINE_STEP` pixels."""
        P, L = lines.shape[:2]
        o = self.origin.double()[:, None, None, :]
        xy, line = _segment_points((lines.double() - o) / self.res, valid, LINE_STEP)
        p = torch.div(line, L, rounding_mode="floor")
        j = torch.floor(xy[:, 0]).long()
        i = torch.floor(xy[:, 1]).long()
        ok = (i >= 0) & (i < self.height[p]) & (j >= 0) & (j < self.width[p] - 1)
        return (self.offset[p] + i * self.width[p] + j)[ok], line[ok]


def _segment_points(lines: torch.Tensor, valid: torch.Tensor, step: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Points every ``step`` (or closer) along every segment of ``lines`` ``(P, L, K, 2)`` between consecutive valid
    points, both ends included: ``(xy (M, 2), the line's flat index p * L + l (M,))``, line by line in order."""
    P, L, K, _ = lines.shape
    if K < 2:
        return lines.new_zeros(0, 2), torch.zeros(0, dtype=torch.long, device=lines.device)
    a, b = lines[:, :, :-1], lines[:, :, 1:]
    ok = valid[:, :, :-1] & valid[:, :, 1:]
    n = torch.ceil(torch.linalg.norm(b - a, dim=-1) / step).long().clamp_min(1)  # pieces per segment
    n = torch.where(ok, n + 1, torch.zeros_like(n))  # points per segment
    seg, k = _expand(torch.zeros_like(n).flatten(), n.flatten())
    a, b = a.reshape(-1, 2)[seg], b.reshape(-1, 2)[seg]
    t = (k.to(a.dtype) / (n.flatten()[seg] - 1).to(a.dtype))[:, None]
    return a + t * (b - a), torch.div(seg, K - 1, rounding_mode="floor")


def _line_points(lines: torch.Tensor, valid: torch.Tensor, spacing: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points every ``spacing`` m along the polylines ``(P, L, K, 2)``, padded per scenario: ``(xy (P, M, 2), lane
    (P, M) long, valid (P, M) bool)``."""
    P, L = lines.shape[:2]
    dev = lines.device
    xy, line = _segment_points(lines, valid, spacing)
    p = torch.div(line, max(L, 1), rounding_mode="floor")
    count = torch.bincount(p, minlength=P)
    M = int(count.max()) if P and xy.shape[0] else 0
    first = torch.cumsum(count, 0) - count
    slot = torch.arange(p.numel(), device=dev) - first[p]
    out_xy = lines.new_zeros(P, M, 2)
    out_lane = torch.zeros(P, M, dtype=torch.long, device=dev)
    out_ok = torch.zeros(P, M, dtype=torch.bool, device=dev)
    out_xy[p, slot] = xy
    out_lane[p, slot] = line - p * L
    out_ok[p, slot] = True
    return out_xy, out_lane, out_ok


def _bounds(sets: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lo (P, 2), hi (P, 2))`` over the valid points of every ``(points (P, ..., 2), valid (P, ...))``; zeros for
    a scenario without any."""
    lo = hi = None
    for pts, ok in sets:
        P = pts.shape[0]
        if pts[0].numel() == 0:
            continue
        p = pts.reshape(P, -1, 2).double()
        m = ok.reshape(P, -1, 1)
        inf = torch.tensor(math.inf, dtype=p.dtype, device=p.device)
        l, h = torch.where(m, p, inf).amin(1), torch.where(m, p, -inf).amax(1)
        lo = l if lo is None else torch.minimum(lo, l)
        hi = h if hi is None else torch.maximum(hi, h)
    empty = ~torch.isfinite(lo).all(-1, keepdim=True)
    return torch.where(empty, 0.0, lo), torch.where(empty, 0.0, hi)


def _route_lanes(batch: ScenarioBatch) -> torch.Tensor:
    """``(P, L)`` bool: the lanes and connectors of the route's roadblocks (``route_roadblocks``, CaRL's route); the
    scenario's own route lanes (``lane_on_route``) where it has no roadblocks."""
    if batch.route_roadblocks is None or batch.lane_roadblock is None:
        return batch.lane_on_route & batch.lane_valid
    rb = batch.route_roadblocks  # (P, R), -1 padding
    hit = ((batch.lane_roadblock[:, :, None] == rb[:, None, :]) & (rb[:, None, :] >= 0)).any(-1)
    has = (rb >= 0).any(-1, keepdim=True)
    return torch.where(has, hit, batch.lane_on_route) & batch.lane_valid


def _chunks(sizes: list[int], budget: int) -> list[tuple[int, int]]:
    """Runs ``[s, e)`` of consecutive items whose sizes sum to at most ``budget`` (an item larger alone)."""
    out, s, total = [], 0, 0
    for i, n in enumerate(sizes):
        if i > s and total + n > budget:
            out.append((s, i))
            s, total = i, 0
        total += n
    if s < len(sizes):
        out.append((s, len(sizes)))
    return out
