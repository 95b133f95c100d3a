"""Keep-out margins around no-fly zones: how wide, the zone they make, and the area they take.

GNSS alone is off by a few metres and a fixed-wing needs room to turn, so no path may
come closer to a no-fly zone than a margin, and no part the plan says it covers may
reach into it. The rule for the margin an agent flies with:

- a platform's own margin is its profile's ``keep_out_m``; by default 30 m, or its
  minimum turn radius when that is larger;
- a goal's ``keep_out_m`` (on the goal, scan-map or scan-map-single node) can only
  raise it: the effective margin is ``max(goal, platform)``;
- the delegator cuts the region for a team with the widest effective margin among its
  agents, so every part keeps clear of the zones whichever agent wins it.

The keep-out zone is the zones grown by the margin, with the buffer's arcs pushed out
so that its chords, not only its vertices, lie at least the margin from every zone.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

DEFAULT_KEEP_OUT_M = 30.0
_QUAD = 8  # buffer segments per quarter circle
_PAD = 1e-6  # m: rounding must not put a chord a hair inside the margin
_SLIVER = 0.01  # pieces the margin cuts off below this share of the largest are dropped as lost
_SAMPLE_STEP = 0.5  # grid cell, in margins, when sharing out the lost area
_MAX_CELLS = 4096  # grid cells per lost piece at most


class KeepOutError(ValueError):
    """The margin leaves nothing to cover, or cuts the region apart."""


def platform_keep_out(keep_out_m: float | None, min_turn_radius_m: float) -> float:
    """A platform's margin: its own setting, else 30 m or its turn radius if larger."""
    return float(keep_out_m) if keep_out_m is not None else max(DEFAULT_KEEP_OUT_M, float(min_turn_radius_m))


def effective_keep_out(platform_m: float, goal_m: float | None) -> float:
    """The margin an agent flies with: the goal's may raise the platform's, never lower it."""
    return max(float(platform_m), float(goal_m or 0.0))


def keep_out_zone(no_fly, margin_m: float):
    """The no-fly zones grown by ``margin_m``: every point within the margin of a zone is inside.

    Buffer vertices lie on the true circle and its chords inside it. GEOS rounds each
    corner's number of chords, so a chord spans up to 1.5 quanta of π / 2q; growing by
    margin / cos(1.5 · π / 4q) (and a micrometre) puts every chord outside the circle.
    """
    if no_fly is None or no_fly.is_empty or margin_m <= 0.0:
        return no_fly
    return no_fly.buffer((margin_m + _PAD) / math.cos(1.5 * math.pi / (4 * _QUAD)), quad_segs=_QUAD)


def clear_of_keep_out(region, no_fly, margin_m: float, what: str = "the region", largest: bool = False):
    """``region`` less the no-fly zones and their margin, and the ground the margin takes.

    Returns (clear polygon, lost geometry). Slivers the margin cuts off (under 1 % of the
    largest piece) are dropped and counted as lost; so are all but the largest piece with
    ``largest``. Otherwise a region cut into larger pieces, or one left empty, raises
    `KeepOutError` naming the pieces.
    """
    if no_fly is None or no_fly.is_empty:
        return region, shapely.Polygon()
    free = region.difference(no_fly)
    clear = free.difference(keep_out_zone(no_fly, margin_m)) if margin_m > 0.0 else free
    pieces = sorted((g for g in shapely.get_parts(clear) if g.area > 0.0), key=lambda g: -g.area)
    if not pieces:
        raise KeepOutError(f"the {margin_m:g} m keep-out margin around the no-fly zones leaves nothing of {what}")
    big = [g for g in pieces if g.area >= _SLIVER * pieces[0].area]
    if len(big) > 1 and not largest:
        sizes = ", ".join(f"{g.area / 1e4:.2f} ha" for g in big)
        raise KeepOutError(
            f"the no-fly zones and their {margin_m:g} m keep-out margin cut {what} into {len(big)} "
            f"disconnected pieces ({sizes}); give each piece its own goal, or lower keep_out_m"
        )
    return pieces[0], free.difference(pieces[0])


def margin_shares(parts, lost, margin_m: float) -> np.ndarray:
    """The area of ``lost`` (the ground the margin takes) shared among ``parts`` by nearness.

    Each piece of the lost ground is cut by a square grid about half a margin fine (at
    most 4096 cells a piece); each cell's share goes to the part nearest to it. The
    shares sum to the lost area.
    """
    n = len(parts)
    if n == 0 or lost is None or lost.is_empty or lost.area <= 0.0:
        return np.zeros(n)
    cells = [_gridded(piece, margin_m) for piece in shapely.get_parts(lost)]
    cells = np.concatenate(cells)
    nearest = shapely.STRtree(parts).query_nearest(shapely.point_on_surface(cells), all_matches=False)[1]
    return np.bincount(nearest, weights=shapely.area(cells), minlength=n)


def _gridded(piece, margin_m: float) -> np.ndarray:
    """``piece`` cut into the cells of a square grid over its bounds."""
    x0, y0, x1, y1 = piece.bounds
    step = max(_SAMPLE_STEP * margin_m, math.sqrt((x1 - x0) * (y1 - y0) / _MAX_CELLS), 1e-3)
    gx, gy = (g.ravel() for g in np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step)))
    boxes = shapely.box(gx, gy, gx + step, gy + step)
    shapely.prepare(piece)
    cells = shapely.intersection(boxes[shapely.intersects(piece, boxes)], piece)
    return cells[shapely.area(cells) > 0.0]
