"""Is every region of a goal within reach of the fleet? Checked before delegation.

A region hundreds of kilometres from every agent is almost always a typing
slip, most often a position written [lat, lon] where GeoJSON (RFC 7946 §3.1.1)
wants [lon, lat]. Delegation would only report an impossible schedule; this
check names the distance and, when swapping the two numbers of every position
puts the region within reach, suggests the swap.
"""

from __future__ import annotations

import numpy as np
import pyproj
import shapely

from delegation.profiles import Fleet
from tst.model import Node

MAX_REACH_M = 100_000.0  # no agent in the profiles flies this far to a job
_SEGMENT_DEG = 0.01  # boundary sampling for the distance: ~1 km, fine against a 100 km threshold
_GEOD = pyproj.Geod(ellps="WGS84")


def nearest_agent(region_lonlat: shapely.Geometry, fleet: Fleet) -> tuple[float, str]:
    """(geodesic distance in metres, agent id) from the region to the agent that starts nearest it; 0 inside."""
    lon = np.array([a.start.lon for a in fleet.agents])
    lat = np.array([a.start.lat for a in fleet.agents])
    inside = shapely.contains_xy(region_lonlat, lon, lat)
    boundary = shapely.get_coordinates(shapely.segmentize(region_lonlat.boundary, _SEGMENT_DEG))
    agent, vertex = (i.ravel() for i in np.meshgrid(np.arange(len(lon)), np.arange(len(boundary)), indexing="ij"))
    _, _, metres = _GEOD.inv(lon[agent], lat[agent], boundary[vertex, 0], boundary[vertex, 1])
    distance = np.where(inside, 0.0, np.asarray(metres).reshape(len(lon), len(boundary)).min(axis=1))
    best = int(np.argmin(distance))
    return float(distance[best]), fleet.agents[best].id


def swapped_lonlat(geom: shapely.Geometry) -> shapely.Geometry | None:
    """The geometry with each position read the other way round, or None if that puts a latitude past ±90°."""
    coords = shapely.get_coordinates(geom)
    if np.abs(coords[:, 0]).max() > 90.0:
        return None
    return shapely.transform(geom, lambda xy: xy[:, ::-1])


def reach_problem(goal: Node, fleet: Fleet, max_reach_m: float = MAX_REACH_M) -> str | None:
    """Why a region of `goal` is out of the fleet's reach, and the swap to try if it fits; None if all are in reach."""
    for _, node in goal.walk():
        region = getattr(node.params, "region", None)
        if region is None:
            continue
        region = region.to_shapely()
        distance, agent = nearest_agent(region, fleet)
        if distance <= max_reach_m:
            continue
        message = (
            f"the region of {node.label!r} lies {distance / 1000:,.0f} km from the nearest agent, {agent}; "
            f"agents take jobs within {max_reach_m / 1000:,.0f} km of their start"
        )
        swapped = swapped_lonlat(region)
        if swapped is not None:
            swapped_distance, swapped_agent = nearest_agent(swapped, fleet)
            if swapped_distance <= max_reach_m:
                message += (
                    f". Are longitude and latitude swapped? With each position's two numbers exchanged, the "
                    f"region lies {swapped_distance / 1000:,.1f} km from {swapped_agent} "
                    "(GeoJSON positions are [lon, lat])"
                )
        return message
    return None
