"""The planning frame: one UTM zone per scan, with its region and no-fly zones in metres, made once."""

from __future__ import annotations

from pathlib import Path

import pyproj
import pytest
import shapely

from delegation.plan import plan_mission
from delegation.planning_frame import PlanningFrame
from delegation.profiles import Fleet
from mapping.geo import LonLat
from services.inputs import read_model, read_tst
from tst.model import node_from_dict

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "motala"
GEOD = pyproj.Geod(ellps="WGS84")


@pytest.fixture(scope="module")
def goal():
    return read_tst(EXAMPLE / "goal.json")


def test_a_scan_frame_is_the_utm_zone_of_its_region_with_the_areas_in_metres(goal):
    frame = PlanningFrame.for_scan(goal.params.region, goal.params.no_fly)
    assert frame.crs.to_epsg() == 32633  # 15.0–15.024°E lies in zone 33 (12–18°E)
    region = goal.params.region.to_shapely()
    geodesic = sum(abs(GEOD.geometry_area_perimeter(shapely.Polygon(r))[0]) for r in region.interiors)
    geodesic = abs(GEOD.geometry_area_perimeter(shapely.Polygon(region.exterior))[0]) - geodesic
    assert frame.region.area == pytest.approx(geodesic, rel=1e-3)  # UTM's scale error near 15°E
    (zone,) = frame.no_fly_zones
    geodesic, _ = GEOD.geometry_area_perimeter(goal.params.no_fly[0].to_shapely())
    assert zone.area == pytest.approx(abs(geodesic), rel=1e-3)
    assert frame.no_fly.equals(zone) and frame.region.intersects(zone)


def test_a_scan_without_no_fly_zones_has_none(goal):
    frame = PlanningFrame.for_scan(goal.params.region)
    assert frame.no_fly_zones == () and frame.no_fly is None


def test_positions_and_geometries_go_into_the_frame_and_back(goal):
    frame = PlanningFrame.for_scan(goal.params.region)
    x, y = frame.xy(LonLat(lon=15.0, lat=58.53))  # the region's south-west corner
    assert (x, y) == pytest.approx(frame.region.bounds[:2], abs=1e-6)
    region = goal.params.region.to_shapely()
    back = frame.to_lonlat(frame.to_metric(region))
    assert shapely.get_coordinates(back) == pytest.approx(shapely.get_coordinates(region), abs=1e-9)


def test_a_frame_around_a_point_is_its_zone_north_or_south_of_the_equator_and_has_no_region():
    north, south = PlanningFrame.around(shapely.Point(3.0, 0.5)), PlanningFrame.around(shapely.Point(3.0, -0.5))
    assert north.crs.to_epsg() == 32631 and south.crs.to_epsg() == 32731
    assert north.region is None and north.no_fly is None


def test_the_plan_measures_in_the_frame_the_delegator_made_and_keeps_each_parts_metric_geometry(goal):
    fleet = read_model(EXAMPLE / "fleet.yaml", Fleet)
    result = plan_mission(goal, fleet)
    assert result.ok, result.reason
    expected = PlanningFrame.for_scan(goal.params.region, goal.params.no_fly)
    assert result.crs.equals(expected.crs) and result.frame.region.equals(expected.region)
    leaves = [n for _, n in result.plan.walk() if n.kind == "scan-map-single"]
    assert set(result.parts) == {leaf.id for leaf in leaves}
    for leaf in leaves:  # each part in metres is the leaf's lon/lat region
        back = result.frame.to_lonlat(result.parts[leaf.id])
        assert back.symmetric_difference(leaf.params.region.to_shapely()).area < 1e-12
    assert sum(row.area_m2 for row in result.agents) == pytest.approx(sum(p.area for p in result.parts.values()))


def test_a_plan_of_hand_written_leaves_gets_a_frame_around_them_without_a_region():
    fleet = read_model(EXAMPLE / "fleet.yaml", Fleet)
    small = {"type": "Polygon", "coordinates": [[[15.0, 58.53], [15.004, 58.53], [15.004, 58.532], [15.0, 58.53]]]}
    leaf = node_from_dict({"kind": "scan-map-single", "params": {"region": small}})
    result = plan_mission(leaf, fleet)
    assert result.ok, result.reason
    assert result.crs.to_epsg() == 32633 and result.frame.region is None
    ((leaf_id, part),) = result.parts.items()
    assert leaf_id == result.plan.id and part.area == pytest.approx(result.agents[0].area_m2)
