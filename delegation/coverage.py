"""Coverage path planning for one UAV over one part: a boustrophedon sweep that flies around no-fly zones.

The method is the boustrophedon ("ox-turning") sweep of Choset & Pignon (1997, Field and
Service Robotics) with the sweep direction of Huang (2001, ICRA, "Optimal line-sweep-based
decompositions"): the number of lanes, and so of turns, is the part's width across the
lanes divided by the lane spacing, and the best direction minimises it. The steps:

1. sweep direction: the fewest lanes over polygon-edge directions and an angle grid,
   ties broken by an estimate of the path length;
2. lanes: parallel lines one spacing apart, clipped to the part grown by half a spacing
   (so every point of the part is within half a spacing of a lane) minus the no-fly
   zones, and for a fixed-wing minus the stretch short of a zone where its turn would
   not fit; plus contour passes round the zones (s/4 out, or as close as a fixed-wing's
   turns allow, and on out to that clearance) that see what the lanes' ends cannot;
3. order: greedy nearest end from the entry point, which gives the back-and-forth
   sweep on convex parts and visits the cells of concave parts one after another;
4. connections: straight lines for platforms that turn on the spot, Dubins paths
   (`delegation.dubins`) for fixed-wings, routed around no-fly zones on a visibility
   graph when the direct connection would cross one; a fixed-wing that still cannot
   make a turn shortens the lanes either side, or comes back to the pass later;
5. measures: length, turns, the tightest turn flown and the covered fraction of the
   part, computed from the waypoints rather than trusted from the construction;
6. transit and homing: the legs from ``start_xy`` to the entry and from the last waypoint
   to ``home_xy``, routed as the connections are (a fixed-wing's heading is free where it
   takes off and where it comes home, and fixed where it joins the first lane or leaves
   the last); a start or home within the margin is left, or reached, straight first.

Every path keeps ``keep_out_m`` from the no-fly zones (`delegation.keep_out`): the planner
works round the zones grown by that margin, and a fixed-wing's turns, checked as waypoints
every ``arc_step_deg``, keep clear by the arcs' bulge beyond their chords as well.

Geometry is planar, in metres (the caller projects, e.g. to a UTM zone).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from pydantic import BaseModel, ConfigDict, Field
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from delegation.dubins import dubins_words
from delegation.keep_out import keep_out_zone
from delegation.visibility import VisibilityGraph


class CoverageError(ValueError):
    """The part cannot be covered as asked: bad input, or no flyable path."""


# --- sensor footprint ---------------------------------------------------------------

RADAR_CONE_DEG = 25.0  # the radar terrain paper's beam: a 25° half-angle cone about nadir


def swath_width(sensor_type: str, fov_deg: float, range_m: float, altitude_m: float) -> float:
    """Cross-track width of ground a nadir-looking sensor sees from ``altitude_m``, in metres.

    camera: 2·h·tan(fov/2), the footprint of the cross-track field of view.
    lidar:  2·h·tan(fov/2) with the half-width capped at sqrt(range² − h²), where the
            beam reaches the ground; a FoV of 180° or more is limited by range alone.
    radar:  2·h·tan(min(25°, fov/2)), the 25° cone, capped by range as for the lidar.
    A sensor whose range does not reach the ground (h >= range) sees nothing.
    """
    kind = str(sensor_type).strip().lower()
    h, fov, rng = float(altitude_m), float(fov_deg), float(range_m)
    if kind not in ("camera", "lidar", "radar"):
        raise CoverageError(f"unknown sensor type {sensor_type!r}: expected camera, lidar or radar")
    if not (math.isfinite(h) and h > 0.0):
        raise CoverageError(f"{kind} at altitude {altitude_m} m sees no ground: altitude must be > 0")
    if not (math.isfinite(fov) and fov > 0.0):
        raise CoverageError(f"{kind} with field of view {fov_deg}° sees no ground: FoV must be > 0")
    if not (h < rng):  # also rejects NaN
        raise CoverageError(f"{kind} with range {range_m} m at altitude {altitude_m} m sees no ground")
    reach = math.sqrt(rng * rng - h * h)  # ground half-width within range
    if kind == "camera":
        if fov >= 180.0:
            raise CoverageError(f"camera with field of view {fov_deg}° has an unbounded footprint")
        return 2.0 * h * math.tan(math.radians(fov) / 2.0)
    half_angle = fov / 2.0 if kind == "lidar" else min(RADAR_CONE_DEG, fov / 2.0)
    half = reach if half_angle >= 90.0 else min(h * math.tan(math.radians(half_angle)), reach)
    return 2.0 * half


# --- configuration and result -------------------------------------------------------


class CoverageConfig(BaseModel):
    """Options of `plan_coverage`; the defaults suit survey swaths of metres to hundreds of metres."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    overlap: float = Field(0.2, ge=0.0, lt=1.0, description="lane spacing = swath × (1 − overlap)")
    angle_step_deg: float = Field(
        2.0, gt=0.0, le=180.0, description="grid of candidate sweep directions, besides the polygon's edge directions"
    )
    arc_step_deg: float = Field(
        10.0, gt=0.0, le=90.0, description="turn arcs become waypoints at most this many degrees apart"
    )


@dataclass(frozen=True)
class CoveragePath:
    """A planned coverage flight and its quality figures, in the caller's planar frame."""

    waypoints: np.ndarray  # (m, 2) metres, in flight order; the first is the entry into the part
    lanes: list  # the sweep lanes flown, as LineStrings in flight order and direction
    sweep_angle_deg: float  # lane direction, degrees counter-clockwise from +x (east), in [0, 180)
    swath: float
    spacing: float
    length_m: float  # along the waypoints
    turns: int  # transitions between consecutive passes (lanes and contour passes)
    min_turn_radius_m: float  # tightest turn flown, from waypoint triples; inf when straight
    coverage_fraction: float  # area(part ∩ buffer(path, swath/2)) / area(part)
    contours: list = field(default_factory=list)  # contour passes around no-fly zones, as LineStrings
    dubins_legs: list = field(default_factory=list)  # a fixed-wing's turns as flown (DubinsPath), to sample finely
    keep_out_m: float = 0.0  # the margin kept from the no-fly zones
    transit: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # start_xy → waypoints[0], both included
    transit_m: float = 0.0  # its length
    transit_legs: list = field(default_factory=list)  # its Dubins words, for a fixed-wing
    homing: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # waypoints[-1] → home_xy, both included
    homing_m: float = 0.0
    homing_legs: list = field(default_factory=list)

    @property
    def flown(self) -> np.ndarray:
        """The waypoints a mission flies after taking off at ``start_xy``: the transit's bends, then the path."""
        return np.vstack([self.transit[1:-1], self.waypoints])


# --- the planner --------------------------------------------------------------------


def plan_coverage(
    part: Polygon,
    swath: float,
    *,
    start_xy=None,
    home_xy=None,
    min_turn_radius: float = 0.0,
    no_fly=None,
    keep_out_m: float = 0.0,
    config: CoverageConfig | None = None,
) -> CoveragePath:
    """Plan a boustrophedon coverage path over ``part`` that keeps ``keep_out_m`` from ``no_fly``.

    ``min_turn_radius == 0`` is a platform that turns on the spot (lane ends joined by
    straight lines); ``> 0`` is a fixed-wing, whose every turn is flown at that radius or
    wider (Dubins connections). ``start_xy`` picks the entry: the lane end nearest to it;
    the transit from it, and the homing to ``home_xy``, are routed clear of the zones too.
    Raises `CoverageError` on bad input or when no flyable path exists.
    """
    cfg = config or CoverageConfig()
    part, no_fly, swath, radius, keep_out = _checked_inputs(part, swath, min_turn_radius, no_fly, keep_out_m)
    origin = np.asarray(part.centroid.coords[0])  # work near (0, 0): UTM coordinates lose digits
    part, no_fly = _shift(part, -origin), _shift(no_fly, -origin)  # no_fly: now the zones grown by the margin
    spacing = swath * (1.0 - cfg.overlap)

    site = _Site(part, no_fly, spacing, radius, origin, _arc_bulge(radius, cfg.arc_step_deg))
    angle = _best_sweep_angle(part, site.sweep_region, spacing, cfg.angle_step_deg)
    lanes = _sweep_lanes(part, site.lane_region(angle), angle, spacing)
    contours = _contour_passes(site)
    start = None if start_xy is None else np.asarray(start_xy, dtype=float)[:2] - origin
    order = _order_passes(lanes + contours, start)
    waypoints, flown, legs = _fly(order, site, cfg.arc_step_deg)
    path = _measured(waypoints, flown, legs, part, origin, angle, swath, spacing, keep_out)
    home = None if home_xy is None else np.asarray(home_xy, dtype=float)[:2] - origin
    return _with_transits(path, waypoints, site, start, home, cfg.arc_step_deg)


# --- inputs -------------------------------------------------------------------------


def _checked_inputs(part, swath, min_turn_radius, no_fly, keep_out_m):
    if not isinstance(part, (Polygon, MultiPolygon)) or part.is_empty or not part.area > 0.0:
        raise CoverageError(f"part must be a non-empty polygon, got {getattr(part, 'geom_type', type(part).__name__)}")
    if not part.is_valid:
        raise CoverageError(f"part is not a valid polygon: {shapely.is_valid_reason(part)}")
    swath = float(swath)
    if not (math.isfinite(swath) and swath > 0.0):
        raise CoverageError(f"swath must be a positive number of metres, got {swath}")
    radius = float(min_turn_radius)
    if not (math.isfinite(radius) and radius >= 0.0):
        raise CoverageError(f"min_turn_radius must be >= 0 m, got {min_turn_radius}")
    keep_out = float(keep_out_m)
    if not (math.isfinite(keep_out) and keep_out >= 0.0):
        raise CoverageError(f"keep_out_m must be >= 0 m, got {keep_out_m}")
    if no_fly is not None:
        if not isinstance(no_fly, BaseGeometry):
            no_fly = shapely.union_all(list(no_fly))
        polys = [g for g in shapely.get_parts(no_fly) if isinstance(g, (Polygon, MultiPolygon))]
        if not polys:
            if not no_fly.is_empty:
                raise CoverageError(f"no_fly must be polygonal, got {no_fly.geom_type}")
            no_fly = None
        else:
            no_fly = shapely.union_all(polys)
            if not no_fly.is_valid:
                raise CoverageError(f"no_fly is not a valid polygon: {shapely.is_valid_reason(no_fly)}")
            no_fly = keep_out_zone(no_fly, keep_out)
            if part.difference(no_fly).area <= 1e-9 * part.area:
                margin = f" and their {keep_out:g} m keep-out margin" if keep_out > 0.0 else ""
                raise CoverageError(f"the part lies entirely within the no-fly zones{margin}")
    return part, no_fly, swath, radius, keep_out


def _shift(geom, offset):
    if geom is None:
        return None
    return shapely.transform(geom, lambda xy: xy + offset)


# --- the site: where lanes go and where the UAV may fly -----------------------------


_MARGIN = 1e-6  # numerical clearance around the (grown) no-fly zones, relative to the spacing
_MIN_STEP = 1e-6  # shorter lanes and waypoint steps are dropped, relative to the spacing
_ROUND = 1.05  # fixed-wing clearances and smoothing radii, relative to the turn radius
_QUAD = 16  # arc segments per quarter circle on contour passes


def _arc_bulge(radius, arc_step_deg) -> float:
    """How far a turn arc strays outside the chords of its waypoints: R·(1 − cos(step/2))."""
    return radius * (1.0 - math.cos(math.radians(arc_step_deg) / 2.0))


def _lane_clearance(spacing, radius) -> float:
    """How far short of a no-fly zone a lane must stop for the turn at its end to fit.

    Zero for a platform that turns on the spot. A fixed-wing's U-turn to a lane 2R or
    more away reaches R ahead; the loop turn (RLR, LRL) to a closer lane reaches
    R + sqrt(4R² − (s/2 + R)²) ahead, up to (1 + √3)·R. Both with the 5% margin.
    """
    if radius == 0.0:
        return 0.0
    return _ROUND * radius * (1.0 + math.sqrt(max(4.0 - (0.5 * spacing / radius + 1.0) ** 2, 0.0)))


class _Site:
    """The part's flight geometry: lane regions, contour rings, the keep-out and its routers."""

    def __init__(self, part, no_fly, spacing, radius, origin, bulge=0.0):
        self.part, self.no_fly, self.spacing, self.radius = part, no_fly, spacing, radius
        self.origin = origin  # of the local frame, to name places in the caller's frame
        self.eps = _MARGIN * spacing
        # part ⊕ s/2, with its arcs' chords pushed out to enclose the true disc (8 per quarter)
        grown = part.buffer(0.5 * spacing / math.cos(math.pi / 32.0))
        self.forbid = None  # waypoint chords must not touch this: the zones, half eps and the arcs' bulge
        self.near = None  # the zones close enough to the part to shadow its lanes
        self.rings = []  # contour passes, closed rings of vertices
        self.densify = 0.5 * spacing if radius == 0.0 else max(spacing, 2.0 * _ROUND * radius)
        self.contour_region = part.buffer(0.5 * spacing / math.cos(math.pi / 32.0) + self.densify)
        self._routers = {}
        self.clearance = 0.0  # how far short of a zone, along the lane, a lane stops
        if no_fly is None:
            self.sweep_region = grown
            return
        self.forbid = no_fly.buffer(0.5 * self.eps + bulge, join_style="mitre")
        shapely.prepare(self.forbid)
        self.sweep_region = grown.difference(no_fly.buffer(self.eps, join_style="mitre"))
        smooth = _ROUND * radius
        clear = _lane_clearance(spacing, radius)
        reach = 0.5 * spacing + self.densify + max(clear, 0.25 * spacing) + 2.0 * smooth + spacing
        zones = shapely.get_parts(no_fly)
        zones = zones[shapely.distance(zones, part) <= reach]
        if len(zones):
            self.near = shapely.union_all(zones)
            self.rings = self._contour_rings(clear, smooth)
            self.clearance = clear

    def lane_region(self, angle):
        """Where lanes along ``angle`` may run: the grown part less the zones, and for a
        fixed-wing less the stretch of each lane line within the clearance short of a zone
        (the zones smeared along the lanes; a lane may still pass beside a zone)."""
        if self.clearance == 0.0:
            return self.sweep_region
        u = self.clearance * np.array([math.cos(angle), math.sin(angle)])
        return self.sweep_region.difference(_smeared(self.near.buffer(self.eps, join_style="mitre"), u))

    def _contour_rings(self, clear, smooth):
        """Rings at offsets from the zones that cover what the lanes' ends leave unseen.

        A multicopter's lanes reach the zones: one ring s/4 out. A fixed-wing's stop
        ``clear`` short: rings from as close as its turns allow out to ``clear``, at most
        one spacing apart, found for each cluster of zones on its own (a sharp corner on
        one zone should not push the rings off another). A ring a fixed-wing could not
        fly is left out; the coverage figure then shows what it would have seen.
        """
        s = self.spacing
        if self.radius == 0.0:
            return _rings_of(_grown(self.near, 0.25 * s, 0.0))
        if clear <= 0.5 * s:  # one ring where the lanes end sees the zone's edge too
            return self._flyable_rings(self.near, clear, smooth) or []
        rings = []
        zones = shapely.get_parts(self.near)
        for cluster in shapely.get_parts(self.near.buffer(clear + 2.0 * smooth + s, quad_segs=2)):
            group = shapely.union_all(zones[shapely.intersects(zones, cluster)])
            inner = smooth
            for offset in np.linspace(min(0.25 * s, smooth), smooth, 4):  # as close as the turns allow
                found = self._flyable_rings(group, offset, smooth)
                if found is not None:
                    inner, rings = offset, rings + found
                    break
            for offset in np.linspace(inner, clear, 1 + math.ceil((clear - inner) / s - 1e-9))[1:]:
                rings += self._flyable_rings(group, offset, smooth) or []
        return rings

    def _flyable_rings(self, zones, offset, smooth):
        """The rings of ``zones`` grown by ``offset``, or None unless a fixed-wing can fly them clear.

        Checked, not assumed: the rings enclose the zones with a margin and, thinned to
        vertices R/4 apart, turn no tighter than 1.01 R.
        """
        zone = _grown(zones, offset, smooth)
        if zone.is_empty or not zones.buffer(0.05 * self.radius).within(zone):
            return None
        rings = [_decimated(r, 0.25 * self.radius) for r in _rings_of(zone)]
        rings = [r for r in rings if len(r) >= 3]
        if any(tightest_turn_radius(np.vstack([r, r[:2]])) < 1.01 * self.radius for r in rings):
            return None
        return rings

    def where(self, xy) -> str:
        """A local point in the caller's frame, for messages."""
        x, y = np.asarray(xy, dtype=float) + self.origin
        return f"({x:.1f}, {y:.1f})"

    def clear(self, xy) -> bool:
        """True when the polyline ``xy`` keeps out of every no-fly zone."""
        if self.forbid is None:
            return True
        return not shapely.intersects(LineString(xy), self.forbid)

    def router(self, kind):
        """Visibility graph around the zones: 'hug' for straight flight, 'wide' (⊕ R) for via points."""
        if kind not in self._routers:
            if kind == "hug":
                obstacle = self.forbid
                nodes = self.no_fly.buffer(2.0 * self.eps, join_style="mitre")
            else:
                # coarse polygons keep the graph small; the nodes stay > 1.15 R out
                obstacle = self.no_fly.buffer(self.radius, quad_segs=4)
                nodes = self.no_fly.buffer(1.25 * self.radius, quad_segs=4).simplify(0.1 * self.radius)
            self._routers[kind] = VisibilityGraph(obstacle, nodes)
        return self._routers[kind]


def _grown(zones, offset, smooth):
    """``zones`` grown by ``offset``; with ``smooth`` > 0, every corner rounded to radius >= smooth.

    Opening (shrink, then grow, by ``smooth``) rounds convex corners; closing (grow, then
    shrink) rounds concave ones and fills gaps too narrow to turn in. Below ``smooth`` the
    zones are grown with mitred corners and opened first, so the boundary still hugs
    straight edges at ``offset``; a final opening removes the cusps a closing leaves where
    two zones' growths only just meet. From ``smooth`` up the growth is round and the
    result contains the zones grown by ``offset`` (the growth is a union of discs that
    the opening keeps).
    """
    if smooth == 0.0:
        return zones.buffer(offset, quad_segs=_QUAD)
    if offset < smooth:
        zone = zones.buffer(offset, join_style="mitre", mitre_limit=10.0)
        zone = zone.buffer(-smooth, join_style="mitre").buffer(smooth, quad_segs=_QUAD)
    else:
        zone = zones.buffer(offset, quad_segs=_QUAD)
    zone = zone.buffer(smooth, quad_segs=_QUAD).buffer(-smooth, quad_segs=_QUAD)
    return zone.buffer(-smooth, quad_segs=_QUAD).buffer(smooth, quad_segs=_QUAD)


def _smeared(zones, u):
    """Minkowski sum of polygons with the segment from −u to +u: the zones and every
    edge's parallelogram swept along it."""
    edges = []
    for ring in shapely.get_rings(shapely.get_parts(zones)):
        xy = np.asarray(ring.coords)
        a, b = xy[:-1], xy[1:]
        edges.append(np.stack([a - u, b - u, b + u, a + u, a - u], axis=1))
    sweeps = shapely.polygons(np.concatenate(edges))
    return shapely.union_all(np.r_[sweeps[shapely.area(sweeps) > 0.0], zones])


def _rings_of(zone) -> list[np.ndarray]:
    """The boundary rings of a polygonal zone, each as its vertices listed once."""
    rings = shapely.get_rings(shapely.get_parts(shapely.orient_polygons(zone)))
    return [np.asarray(r.coords)[:-1] for r in rings if len(r.coords) > 3]


def _decimated(ring: np.ndarray, spacing: float) -> np.ndarray:
    """Ring vertices at least ``spacing`` apart.

    Buffer arithmetic leaves clusters of vertices a few millimetres off the curve; a
    circumradius through them would report turns far tighter than the curve's own.
    """
    keep = [0]
    for i in range(1, len(ring)):
        if _dist(ring[i], ring[keep[-1]]) >= spacing:
            keep.append(i)
    if len(keep) > 1 and _dist(ring[keep[-1]], ring[0]) < spacing:
        keep.pop()
    return ring[keep]


# --- step 1: sweep direction ----------------------------------------------------------


def _best_sweep_angle(part, region, spacing, step_deg) -> float:
    """Lane direction (radians in [0, π)) with the fewest lanes; ties go to the shortest estimated path.

    The width across the lanes depends only on the convex hull, so the hull is rotated
    to every candidate at once. Estimates within 1% of the best count as equal and then
    a polygon edge's direction wins: its lanes end square on that side.
    """
    edges = np.vstack([np.diff(np.asarray(g.exterior.coords), axis=0) for g in shapely.get_parts(part)])
    edge_angles = np.unique(np.round(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), math.pi), 12))
    grid = np.radians(np.arange(0.0, 180.0, step_deg))
    candidates = np.unique(np.concatenate([edge_angles, np.round(grid, 12)]))
    candidates = candidates[candidates < math.pi - 1e-12]
    hull = np.asarray(part.convex_hull.exterior.coords)
    across = hull @ np.vstack([-np.sin(candidates), np.cos(candidates)])  # (vertices, angles)
    counts = _lane_count(np.ptp(across, axis=0), spacing)
    tied = candidates[counts == counts.min()]
    if len(tied) == 1:
        return float(tied[0])
    edge = np.isin(tied, edge_angles)
    if len(tied) > 24:  # the estimate clips lanes: the edge directions and an even sample of the rest
        sample = np.zeros(len(tied), dtype=bool)
        sample[np.linspace(0, len(tied) - 1, 24).round().astype(int)] = True
        tied, edge = tied[sample | edge][:48], edge[sample | edge][:48]
    estimate = np.array([_length_estimate(part, region, a, spacing) for a in tied])
    near = estimate <= 1.01 * estimate.min()
    return float(
        tied[np.argmin(np.where(near & edge, estimate, np.inf))] if (near & edge).any() else tied[np.argmin(estimate)]
    )


def _lane_count(width, spacing):
    return np.maximum(1, np.ceil(width / spacing - 1e-9)).astype(int)


def _length_estimate(part, region, angle, spacing) -> float:
    """Boustrophedon length: each lane's extent plus the hop to the next lane's near end."""
    lines, u, _ = _lane_lines(part, region, angle, spacing)
    clipped = shapely.intersection(lines, region)
    xy, idx = shapely.get_coordinates(clipped, return_index=True)
    if len(xy) == 0:
        return math.inf
    along = xy @ u
    lo = np.full(len(lines), np.inf)
    hi = np.full(len(lines), -np.inf)
    np.minimum.at(lo, idx, along)
    np.maximum.at(hi, idx, along)
    used = np.isfinite(lo)
    lo, hi = lo[used], hi[used]
    forward = np.arange(len(lo) - 1) % 2 == 0  # lanes alternate; each hop stays on one side
    hops = np.hypot(spacing, np.where(forward, hi[:-1] - hi[1:], lo[:-1] - lo[1:]))
    return float(np.sum(hi - lo) + np.sum(hops))


# --- step 2: lanes and contour passes -----------------------------------------------


@dataclass
class _Pass:
    xy: np.ndarray  # (k, 2); a closed ring lists each vertex once
    lane: int  # index across the part; -1 for a contour pass
    closed: bool = False
    span: tuple[float, float] = (0.0, 0.0)  # a lane's extent along the sweep direction


def _lane_lines(part, region, angle, spacing):
    """Lines across ``region`` along ``angle``, spaced ``spacing`` apart and centred on the part's width."""
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-math.sin(angle), math.cos(angle)])
    across = np.asarray(part.convex_hull.exterior.coords) @ n
    lo, hi = across.min(), across.max()
    count = int(_lane_count(hi - lo, spacing))
    # centred: both outer lanes are within s/2 of the extent, and inside it
    offsets = lo + 0.5 * ((hi - lo) - (count - 1) * spacing) + spacing * np.arange(count)
    along = np.asarray(part.convex_hull.exterior.coords) @ u  # the region lies within s/2 of the part
    a0, a1 = along.min() - spacing, along.max() + spacing
    starts = offsets[:, None] * n + a0 * u
    ends = offsets[:, None] * n + a1 * u
    return shapely.linestrings(np.stack([starts, ends], axis=1)), u, offsets


def _sweep_lanes(part, region, angle, spacing) -> list[_Pass]:
    """The lane segments: lines at ``spacing`` clipped to the lane region, each pointing along +angle."""
    lines, u, _ = _lane_lines(part, region, angle, spacing)
    pieces, lane = shapely.get_parts(shapely.intersection(lines, region), return_index=True)
    keep = (shapely.get_type_id(pieces) == 1) & (shapely.length(pieces) > _MIN_STEP * spacing)
    passes = []
    for piece, k in zip(pieces[keep], lane[keep]):
        xy = np.asarray(piece.coords)
        t = xy @ u
        passes.append(_Pass(np.array([xy[np.argmin(t)], xy[np.argmax(t)]]), int(k), span=(t.min(), t.max())))
    return passes


def _contour_passes(site) -> list[_Pass]:
    """Passes along the boundaries of the grown no-fly zones, clipped to near the part.

    Lanes stop at a zone (or short of it, for a fixed-wing), so the ground a lane would
    have seen beyond the zone is seen from these passes instead. Only whole vertices
    are kept when clipping: a cut inside a turn's chord would fake a tight turn.
    """
    passes = []
    for ring in site.rings:
        xy = np.vstack([ring, ring[:1]])
        xy = np.asarray(shapely.segmentize(LineString(xy), site.densify).coords)[:-1]
        inside = shapely.contains_xy(site.contour_region, xy[:, 0], xy[:, 1])
        if inside.all():
            passes.append(_Pass(xy, -1, closed=True))
            continue
        first_out = int(np.argmin(inside))
        xy, inside = np.roll(xy, -first_out, axis=0), np.roll(inside, -first_out)
        edges = np.flatnonzero(np.diff(np.r_[0, inside.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a >= 2:
                passes.append(_Pass(xy[a:b], -1))
    return passes


# --- step 3: order ------------------------------------------------------------------


def _order_passes(passes: list[_Pass], start) -> list[tuple[_Pass, int]]:
    """Greedy nearest end: each pass with the vertex it is entered at (0, or the last for reversed lanes).

    From the entry (the lane end nearest ``start_xy``, else the first lane's start) the
    UAV flies to the nearest end among the passes it may sweep on to: the segments of
    the neighbouring lanes that overlap the last lane flown (the same cell of a concave
    part), or a contour pass nearer than those; when the cell is done, the nearest pass
    left anywhere. On a convex part that is the back-and-forth sweep.
    """
    if not passes:
        raise CoverageError("nothing to fly: the part lies entirely within the no-fly zones")
    n = len(passes)
    open_ = np.array([not p.closed for p in passes])
    heads = np.array([p.xy[0] for p in passes])
    tails = np.array([p.xy[-1] for p in passes])
    lane = np.array([p.lane for p in passes])
    lo, hi = np.array([p.span for p in passes]).T
    lanes = [i for i, p in enumerate(passes) if p.lane >= 0] or list(range(n))
    if start is None:
        first = min(lanes, key=lambda i: (passes[i].lane, i))
        entry = 0
    else:
        first, entry = min(
            ((i, e) for i in lanes for e in _ends(passes[i])), key=lambda ie: _dist(passes[ie[0]].xy[ie[1]], start)
        )
    order = [(passes[first], entry)]
    todo = np.ones(n, dtype=bool)
    todo[first] = False
    here, last = _exit(passes[first], entry), first
    for _ in range(n - 1):
        d_head = np.linalg.norm(heads - here, axis=1)
        d_tail = np.where(open_, np.linalg.norm(tails - here, axis=1), np.inf)
        d_ring = np.full(n, np.inf)
        for i in np.flatnonzero(todo & ~open_):
            d_ring[i] = np.linalg.norm(passes[i].xy - here, axis=1).min()
        best = np.where(todo, np.minimum(np.minimum(d_head, d_tail), d_ring), np.inf)
        cell = (lane >= 0) & (np.abs(lane - lane[last]) == 1) & (lo < hi[last]) & (lo[last] < hi)
        pool = todo & (cell | (lane < 0)) if (todo & cell).any() else todo
        i = int(np.argmin(np.where(pool, best, np.inf)))
        p = passes[i]
        if p.closed:
            entry = int(np.argmin(np.linalg.norm(p.xy - here, axis=1)))
        else:
            entry = 0 if d_head[i] <= d_tail[i] else len(p.xy) - 1
        order.append((p, entry))
        todo[i] = False
        here = _exit(p, entry)
        last = i if p.lane >= 0 else last
    return order


def _ends(p: _Pass):
    return range(len(p.xy)) if p.closed else (0, len(p.xy) - 1)


def _exit(p: _Pass, entry: int):
    if p.closed:
        return p.xy[entry]
    return p.xy[-1] if entry == 0 else p.xy[0]


def _dist(a, b) -> float:
    return float(math.hypot(a[0] - b[0], a[1] - b[1]))


# --- step 4: connections ------------------------------------------------------------


def _fly(order, site, arc_step_deg):
    """Waypoints of the whole flight, each pass as flown (lane or contour, in order), and the Dubins words."""
    steps = _fly_straight(order, site) if site.radius == 0.0 else _fly_dubins(order, site, arc_step_deg)
    waypoints = np.vstack([c for _, leg, xy, _ in steps for c in (leg[1:-1], xy)])
    keep = np.r_[True, np.linalg.norm(np.diff(waypoints, axis=0), axis=1) > _MIN_STEP * site.spacing]
    return waypoints[keep], [(p, xy) for p, _, xy, _ in steps], [w for *_, words in steps for w in words]


def _fly_straight(order, site):
    """(pass, leg into it, pass as flown, no Dubins words) for a platform that turns on the spot."""
    steps = []
    for p, entry in order:
        if not steps:
            steps.append((p, np.zeros((0, 2)), _oriented(p, entry, 1), []))
            continue
        here = steps[-1][2][-1]
        # a ring is entered at its point nearest to here, not just at a vertex
        xy = _ring_from(p.xy, here) if p.closed else _oriented(p, entry, 1)
        steps.append((p, _straight_leg(here, xy[0], site), xy, []))
    return steps


def _fly_dubins(order, site, arc_step_deg):
    """(pass, leg into it, pass as flown, the leg's Dubins words) for a fixed-wing, in the greedy order where it can.

    A pass it cannot reach from where it is waits and is tried again, from either end,
    after each later pass. When nothing left is reachable, the waiting slivers (shorter
    than two turn diameters: pieces in nooks between zones) are dropped; if longer passes
    still wait, the last pass flown was a dead end and is dropped instead, if it is a
    sliver. Otherwise the plan fails with the reason. The coverage figure counts what
    the dropped slivers would have seen.
    """
    sliver = 4.0 * site.radius
    steps, untrimmed, waiting = [], [], []  # untrimmed: each step's previous pass before the join cut it
    queue = list(order)
    while queue or waiting:
        if not queue:
            waiting = [(q, e) for q, e in waiting if _polyline_length(q.xy) >= sliver]
            if not waiting:
                break
            p = steps.pop()[0]
            if _polyline_length(p.xy) >= sliver or not steps:
                raise waiting[0][1]
            prev, prev_leg, _, prev_words = steps[-1]
            steps[-1] = (prev, prev_leg, untrimmed.pop(), prev_words)
            queue, waiting = [(q, -1) for q, _ in waiting], []
            continue
        p, entry = queue.pop(0)
        if not steps:
            steps.append((p, np.zeros((0, 2)), _oriented(p, entry, 1), []))
            untrimmed.append(None)
            continue
        prev, prev_leg, prev_xy, prev_words = steps[-1]
        try:
            before, leg, words, xy = _join(prev_xy, prev, p, entry, site, arc_step_deg, either_end=entry < 0)
        except CoverageError as error:
            waiting.append((p, error))
            continue
        if p.closed and queue:
            xy = _ring_exit(xy, *queue[0], site, arc_step_deg)
        steps[-1] = (prev, prev_leg, before, prev_words)
        steps.append((p, leg, xy, words))
        untrimmed.append(prev_xy)
        queue, waiting = [(q, -1) for q, _ in waiting] + queue, []
    return steps


def _ring_exit(xy, nxt: _Pass, nxt_entry: int, site, arc_step_deg) -> np.ndarray:
    """A closed ring flown by a fixed-wing, continued to where it can leave for the next pass.

    Leaving where it entered can mean crossing the zone the ring goes round, or a lane
    that starts tangent to the ring right there; so the ring is flown on to the nearest
    vertex (to the next pass) from which a Dubins connection keeps clear.
    """
    ring = xy[:-1]
    nxt_entry = max(nxt_entry, 0)
    target = nxt.xy[nxt_entry]
    goal_heading = None if nxt.closed else _heading(*_oriented(nxt, nxt_entry, 1)[:2])
    for j in np.argsort(np.linalg.norm(ring - target, axis=1))[:12]:
        flown = np.vstack([xy, ring[1 : j + 1]])
        if goal_heading is None:
            return flown
        pose = (flown[-1][0], flown[-1][1], _heading(flown[-2], flown[-1]))
        if _clear_dubins(pose, (target[0], target[1], goal_heading), site, arc_step_deg) is not None:
            return flown
    return np.vstack([xy, ring[1 : int(np.argmin(np.linalg.norm(ring - target, axis=1))) + 1]])


def _oriented(p: _Pass, entry: int, direction: int) -> np.ndarray:
    """The pass's vertices in flight order from ``entry``; rings go round once and return."""
    if not p.closed:
        return p.xy if entry == 0 else p.xy[::-1]
    ring = np.roll(p.xy, -entry, axis=0)
    if direction < 0:
        ring = np.roll(ring[::-1], 1, axis=0)
    return np.vstack([ring, ring[:1]])


def _ring_from(ring_xy, point) -> np.ndarray:
    """A closed ring flown once round from its point nearest to ``point``."""
    a = ring_xy
    b = np.roll(ring_xy, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0.0, 1.0)
    foot = a + t[:, None] * ab
    k = int(np.argmin(np.linalg.norm(foot - point, axis=1)))
    ring = np.roll(ring_xy, -(k + 1), axis=0)  # starts at the vertex after the foot
    return np.vstack([foot[k], ring, foot[k]])


def _straight_leg(a, b, site) -> np.ndarray:
    """A straight hop, bent round no-fly zones along the shortest visibility-graph path."""
    leg = np.array([a, b])
    if site.clear(leg):
        return leg
    route = site.router("hug").shortest(a, b)
    if route is None:
        raise CoverageError(
            f"no path from {site.where(a)} to {site.where(b)} around the no-fly zones: "
            "is one of them enclosed by the zones?"
        )
    return route


def _join(before, prev: _Pass, p: _Pass, entry: int, site, arc_step_deg, either_end=False):
    """A fixed-wing's way from the pass just flown (``before``, its vertices) into pass ``p``.

    Returns the previous pass as now flown, the connecting leg, its Dubins words and ``p`` as flown. When no
    turn fits (a lane ending in a nook of a no-fly zone), the lane before gives up its
    end, the lane after its start, or both, R/2 at a time, until one does; the contour
    passes see most of the ground given up and the coverage figure counts the rest.
    ``either_end`` lets an open pass be entered from its far end too.
    """
    error = None
    entries = [0, len(p.xy) - 1] if either_end and not p.closed else [max(entry, 0)]
    for cut_before, cut_after in [(0, 0)] + [c for k in range(1, 7) for c in ((0, k), (k, 0), (k, k))]:
        shorter = _cut(before, prev, cut_before * 0.5 * site.radius, at_start=False)
        if shorter is None:
            continue
        pose = (shorter[-1], _heading(shorter[-2], shorter[-1]))
        for e in entries:
            nxt = _cut(_oriented(p, e, 1), p, cut_after * 0.5 * site.radius, at_start=True)
            if nxt is None:
                continue
            target = p if cut_after == 0 else _Pass(nxt, p.lane, span=p.span)
            try:
                leg, words, xy = _turn_into(pose, target, e if cut_after == 0 else 0, site, arc_step_deg)
            except CoverageError as err:
                error = error or err
                continue
            return shorter, leg, words, xy
    raise error


def _cut(xy, p: _Pass, length: float, at_start: bool):
    """``xy`` (a pass in flight order) shortened by ``length`` at one end; None if it cannot be.

    Lanes are cut anywhere but keep over half their length; contour passes lose whole
    vertices (a cut inside a chord would fake a tight turn); rings are not cut.
    """
    if length == 0.0:
        return xy
    if p.closed:
        return None
    ends = xy if at_start else xy[::-1]
    if p.lane >= 0:
        span = _dist(ends[0], ends[-1])
        if length > 0.45 * span:
            return None
        ends = np.array([ends[0] + (ends[-1] - ends[0]) * (length / span), ends[-1]])
    else:
        drop = int(np.searchsorted(np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ends, axis=0), axis=1))], length))
        if len(ends) - drop < 2:
            return None
        ends = ends[drop:]
    return ends if at_start else ends[::-1]


def _turn_into(pose, p: _Pass, entry: int, site, arc_step_deg):
    """A fixed-wing's connection into pass ``p``: the leg, its Dubins words and the pass's vertices as flown.

    Closed rings may be joined at their nearest vertices in either direction: the
    shortest direct Dubins connection clear of the zones wins; only when there is none
    are via points around the zones tried.
    """
    if p.closed:
        d = np.linalg.norm(p.xy - pose[0], axis=1)
        options = [_oriented(p, int(k), s) for k in np.argsort(d)[:12] for s in (1, -1)]
    else:
        options = [_oriented(p, entry, 1)]
    start = (pose[0][0], pose[0][1], pose[1])
    goals = [(xy[0][0], xy[0][1], _heading(xy[0], xy[1])) for xy in options]  # along the first chord: no kink
    # best first over every option's words: the first one clear is the shortest clear one
    words = sorted(
        ((w.length, i, w) for i, g in enumerate(goals) for w in dubins_words(start, g, site.radius)),
        key=lambda t: t[:2],
    )
    for _, i, word in words:
        leg = _sampled(word, goals[i], arc_step_deg)
        if site.clear(leg):
            return leg, [word], options[i]
    for xy, goal in zip(options, goals):
        via = _via_dubins(start, goal, site, arc_step_deg)
        if via is not None:
            return *via, xy
    raise CoverageError(
        f"a fixed-wing with turn radius {site.radius:g} m cannot fly from {site.where(pose[0])} "
        f"to {site.where(p.xy[entry])} without crossing a no-fly zone"
    )


def _via_dubins(a, b, site, arc_step_deg):
    """Dubins legs (waypoints, words) through the corners of the shortest path around the zones grown by R;
    None if blocked.

    Each corner is passed heading along the bisector of the path's turn there.
    """
    if site.no_fly is None:
        return None
    router = site.router("wide")
    ends = np.array([a[:2], b[:2]], dtype=float)
    route = router.shortest(ends[0], ends[1], near=site.forbid)
    if route is None:
        return None
    if len(route) == 2:  # in sight, yet no Dubins word clear: detour by a corner near either end
        d = np.minimum(*(np.linalg.norm(router.nodes - e, axis=1) for e in ends))
        for k in np.argsort(d)[:8]:
            leg = _dubins_through(a, b, np.array([ends[0], router.nodes[k], ends[1]]), site, arc_step_deg)
            if leg is not None:
                return leg
        return None
    return _dubins_through(a, b, route, site, arc_step_deg)


def _dubins_through(a, b, route, site, arc_step_deg):
    """Dubins legs (waypoints, words) from pose a to pose b through the inner points of ``route``; None if
    one is blocked."""
    poses = [a]
    for k in range(1, len(route) - 1):
        d1 = route[k] - route[k - 1]
        d2 = route[k + 1] - route[k]
        d = d1 / max(np.linalg.norm(d1), 1e-12) + d2 / max(np.linalg.norm(d2), 1e-12)
        poses.append((route[k][0], route[k][1], math.atan2(d[1], d[0])))
    poses.append(b)
    pieces, words = [], []
    for s, g in zip(poses[:-1], poses[1:]):
        found = _clear_dubins(s, g, site, arc_step_deg)
        if found is None:
            return None
        pieces.append(found[0] if not pieces else found[0][1:])
        words.append(found[1])
    return np.vstack(pieces), words


def _clear_dubins(a, b, site, arc_step_deg):
    """The shortest Dubins word from a to b that keeps out of the zones, as (waypoints, word); None if none does."""
    for word in dubins_words(a, b, site.radius):
        xy = _sampled(word, b, arc_step_deg)
        if site.clear(xy):
            return xy, word
    return None


def _sampled(word, goal, arc_step_deg):
    xy = word.sample(arc_step_deg)
    xy[-1] = goal[:2]  # exact join with the next pass
    return xy


def _heading(a, b) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _polyline_length(xy) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


# --- step 5: measures ---------------------------------------------------------------


def _measured(waypoints, flown, legs, part, origin, angle, swath, spacing, keep_out) -> CoveragePath:
    # buffered in pieces and merged: one buffer of a long, self-crossing path is far slower
    pieces = [LineString(waypoints[i : i + 33]) for i in range(0, max(len(waypoints) - 1, 1), 32)]
    seen = shapely.union_all(shapely.buffer(np.array(pieces, dtype=object), 0.5 * swath))
    covered = shapely.intersection(part, seen).area / part.area
    world = waypoints + origin
    lanes = [LineString(xy + origin) for p, xy in flown if p.lane >= 0]
    contours = [LineString(xy + origin) for p, xy in flown if p.lane < 0]
    legs = _in_world(legs, origin)
    return CoveragePath(
        waypoints=world,
        lanes=lanes,
        sweep_angle_deg=float(math.degrees(angle) % 180.0),
        swath=float(swath),
        spacing=float(spacing),
        length_m=_polyline_length(waypoints),
        turns=max(len(flown) - 1, 0),
        min_turn_radius_m=tightest_turn_radius(waypoints),
        coverage_fraction=float(min(covered, 1.0)),
        contours=contours,
        dubins_legs=legs,
        keep_out_m=keep_out,
    )


def tightest_turn_radius(waypoints, tol: float = 1e-7) -> float:
    """Tightest turn along a polyline: the smallest circumradius of consecutive vertex triples.

    Straight triples (the middle vertex within ``tol`` metres of the chord through its
    neighbours) and repeated vertices are skipped; turning back along the way it came
    counts as radius 0. Returns inf for a straight path.
    """
    xy = np.asarray(waypoints, dtype=float)
    if len(xy) < 3:
        return math.inf
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    ab = np.linalg.norm(b - a, axis=1)
    bc = np.linalg.norm(c - b, axis=1)
    ca = np.linalg.norm(a - c, axis=1)
    cross = np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    flat = cross <= tol * ca  # the middle vertex within tol of the chord
    if (flat & (np.einsum("ij,ij->i", b - a, c - b) < 0.0)).any():
        return 0.0  # turning back on the spot
    turning = ~flat
    if not turning.any():
        return math.inf
    return float(np.min(ab[turning] * bc[turning] * ca[turning] / (2.0 * cross[turning])))


# --- step 6: transit and homing -----------------------------------------------------


_HEADINGS = 12  # free headings tried where a fixed-wing takes off or comes home, besides the bearing


def _with_transits(path: CoveragePath, local, site, start, home, arc_step_deg) -> CoveragePath:
    """``path`` with its transit from ``start`` and its homing to ``home``, where given (``local``: its
    waypoints in the local frame, as are the ends)."""
    update = {}
    if start is not None:
        joining = None if len(local) < 2 else _heading(local[0], local[1])
        xy, words = _routed(site, start, local[0], None, joining, arc_step_deg, ("the start", "the entry"))
        update.update(
            transit=xy + site.origin, transit_m=_polyline_length(xy), transit_legs=_in_world(words, site.origin)
        )
    if home is not None:
        leaving = None if len(local) < 2 else _heading(local[-2], local[-1])
        xy, words = _routed(site, local[-1], home, leaving, None, arc_step_deg, ("the last waypoint", "home"))
        update.update(homing=xy + site.origin, homing_m=_polyline_length(xy), homing_legs=_in_world(words, site.origin))
    return dataclasses.replace(path, **update)


def _routed(site, a, b, heading_a, heading_b, arc_step_deg, names):
    """Waypoints from a to b (both included) clear of the zones, and their Dubins words (fixed-wing).

    A heading of None is free. An end within the margin (a start beside a zone) is joined
    to the nearest point out of it by a straight hop, flown along that hop.
    """
    a_out, b_out = _out_of_margin(site, a), _out_of_margin(site, b)
    if a_out is not None:
        heading_a = _heading(a, a_out)
    if b_out is not None:
        heading_b = _heading(b_out, b)
    ends = (a if a_out is None else a_out, b if b_out is None else b_out)
    if site.radius == 0.0:
        mid, words = _straight_leg(*ends, site), []
    else:
        mid, words = _free_dubins(site, *ends, heading_a, heading_b, arc_step_deg)
        if mid is None:
            raise CoverageError(
                f"a fixed-wing with turn radius {site.radius:g} m finds no way from {names[0]} {site.where(a)} "
                f"to {names[1]} {site.where(b)} around the no-fly zones"
            )
    head = [a[None]] if a_out is not None else []
    tail = [b[None]] if b_out is not None else []
    xy = np.vstack(head + [mid] + tail)
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > _MIN_STEP * site.spacing]
    return xy[keep], words


def _out_of_margin(site, xy):
    """The nearest point just outside the zones and their margin, for a point within them; else None."""
    if site.forbid is None or not shapely.intersects_xy(site.forbid, *xy):
        return None
    out = np.asarray(shapely.shortest_line(site.forbid.boundary, shapely.Point(xy)).coords[0])
    away = out - xy
    return out + site.eps * away / max(np.linalg.norm(away), 1e-12)


def _free_dubins(site, a, b, heading_a, heading_b, arc_step_deg):
    """A fixed-wing's clear way from a to b, each end's heading given or free, as (waypoints, words):
    the shortest clear Dubins word over a fan of free headings, else Dubins legs through the corners
    of the way round; (None, []) when there is none."""
    fan = _heading(a, b) + np.r_[0.0, np.linspace(0.0, 2.0 * math.pi, _HEADINGS, endpoint=False)[1:]]
    free_a = _tangents(a, (b[0], b[1], heading_b), site.radius, 0.0) if heading_b is not None else []
    free_b = _tangents(b, (a[0], a[1], heading_a), site.radius, math.pi) if heading_a is not None else []
    starts = [(a[0], a[1], h) for h in ([heading_a] if heading_a is not None else [*free_a, *fan])]
    goals = [(b[0], b[1], h) for h in ([heading_b] if heading_b is not None else [*free_b, *fan])]
    words = sorted(
        (
            (w.length, i, j, w)
            for i, s in enumerate(starts)
            for j, g in enumerate(goals)
            for w in dubins_words(s, g, site.radius)
        ),
        key=lambda t: t[:3],
    )
    for _, _, j, word in words:
        leg = _sampled(word, goals[j], arc_step_deg)
        if site.clear(leg):
            return leg, [word]
    route = site.router("wide").shortest(a, b, near=site.forbid) if site.no_fly is not None else None
    if route is not None and len(route) > 2:  # along the way round: leave and arrive along its first and last hops
        s = starts[0] if heading_a is not None else (a[0], a[1], _heading(route[0], route[1]))
        g = goals[0] if heading_b is not None else (b[0], b[1], _heading(route[-2], route[-1]))
        if (found := _dubins_through(s, g, route, site, arc_step_deg)) is not None:
            return found
    for s in starts:
        for g in goals:
            if (found := _via_dubins(s, g, site, arc_step_deg)) is not None:
                return found
    return None, []


def _tangents(point, pose, radius, flip) -> list[float]:
    """Headings at ``point`` along the tangents from it to the turning circles of ``pose``.

    A free end flown along one of them needs no turn there: the way is a straight line and
    one arc (``flip`` = π for the headings of arriving at ``point`` from the circles).
    """
    x, y, th = pose
    headings = []
    for turn in (1.0, -1.0):
        cx, cy = x - turn * radius * math.sin(th), y + turn * radius * math.cos(th)
        d = math.hypot(cx - point[0], cy - point[1])
        if d > radius:
            base, off = math.atan2(cy - point[1], cx - point[0]), math.asin(radius / d)
            headings += [base + off + flip, base - off + flip]
    return headings


def _in_world(words, origin) -> list:
    """Dubins words moved from the local frame to the caller's."""
    ox, oy = origin
    return [dataclasses.replace(w, start=(w.start[0] + ox, w.start[1] + oy, w.start[2])) for w in words]
