"""Regions far from every agent are named before delegation, with the lon/lat swap suggested when it fits."""

from __future__ import annotations

import pyproj
import pytest
import shapely

from delegation.profiles import Fleet
from services.goal_reach import nearest_agent, reach_problem, swapped_lonlat
from tst.model import node_from_dict


def fleet(*starts: tuple[float, float]) -> Fleet:
    return Fleet.model_validate(
        {
            "agents": [
                {
                    "id": f"a{i}",
                    "platform": "rotary-wing",
                    "cruise_speed_mps": 5,
                    "endurance_s": 1800,
                    "start": {"lon": lon, "lat": lat},
                }
                for i, (lon, lat) in enumerate(starts)
            ]
        }
    )


def goal(region: shapely.Polygon):
    return node_from_dict({"kind": "goal", "params": {"region": shapely.geometry.mapping(region)}})


SQUARE = shapely.box(15.0, 58.53, 15.02, 58.54)  # lon, lat


def test_an_agent_inside_the_region_is_at_distance_zero_and_the_nearest_is_named():
    distance, agent = nearest_agent(SQUARE, fleet((16.0, 59.0), (15.01, 58.535)))
    assert (distance, agent) == (0.0, "a1")


def test_the_distance_is_geodesic_to_the_nearest_edge():
    start = (15.01, 58.0)  # due south of the square's southern edge
    distance, _ = nearest_agent(SQUARE, fleet(start))
    _, _, expected = pyproj.Geod(ellps="WGS84").inv(15.01, 58.0, 15.01, 58.53)
    assert distance == pytest.approx(expected, rel=1e-6)


def test_a_region_within_reach_passes_and_a_far_one_is_named_with_its_distance():
    assert reach_problem(goal(SQUARE), fleet((15.0, 58.0))) is None  # 59 km
    problem = reach_problem(goal(SQUARE), fleet((15.0, 57.0)))  # 170 km
    assert problem.startswith("the region of 'goal:") and "lies 170 km from the nearest agent, a0" in problem
    assert "swapped" not in problem


def test_a_swapped_region_gets_the_swap_suggested():
    swapped = swapped_lonlat(SQUARE)
    assert swapped.bounds == pytest.approx((58.53, 15.0, 58.54, 15.02))
    problem = reach_problem(goal(swapped), fleet((15.01, 58.535)))
    assert "longitude and latitude swapped" in problem and "0.0 km from a0" in problem


def test_a_longitude_beyond_90_cannot_be_a_swapped_latitude():
    assert swapped_lonlat(shapely.box(120.0, 10.0, 121.0, 11.0)) is None
