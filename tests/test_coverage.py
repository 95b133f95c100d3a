"""Coverage planning: what a plan must guarantee, on small parts drawn here in metres."""

import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.affinity import rotate
from shapely.geometry import LineString, Point, Polygon, box

from delegation.coverage import (
    CoverageConfig,
    CoverageError,
    plan_coverage,
    swath_width,
    tightest_turn_radius,
)
from delegation.dubins import dubins_shortest, dubins_words

# A concave part with a hole: a U of 200 m × 150 m (a 60 m wide notch from the top)
# with a 30 m × 20 m pond in its base.
U_PART = Polygon(
    [(0, 0), (200, 0), (200, 150), (130, 150), (130, 60), (70, 60), (70, 150), (0, 150)],
    [[(20, 20), (50, 20), (50, 40), (20, 40)]],
)
# A field with a 30 m square no-fly zone carved out of it.
NO_FLY = box(140, 80, 170, 110)
CARVED_PART = box(0, 0, 220, 160).difference(NO_FLY)
SWATH = 24.0


def unseen_points(cp, part, swath, step=2.0, no_fly=None):
    """Points of a grid every ``step`` m in the part (outside no-fly) farther than swath/2 from the path."""
    x0, y0, x1, y1 = part.bounds
    gx, gy = (g.ravel() for g in np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step)))
    inside = shapely.contains_xy(part, gx, gy)
    if no_fly is not None:
        inside &= ~shapely.contains_xy(no_fly, gx, gy)
    points = shapely.points(gx[inside], gy[inside])
    far = shapely.distance(points, LineString(cp.waypoints)) > swath / 2 + 1e-6
    assert inside.sum() > 1000  # the grid is fine enough to mean something
    return np.column_stack([gx[inside][far], gy[inside][far]])


def flown_inside(cp, no_fly) -> float:
    return LineString(cp.waypoints).intersection(no_fly).length


# --- swath width -----------------------------------------------------------------


def test_camera_swath_is_the_field_of_view_footprint():
    assert swath_width("camera", 70.0, 1000.0, 100.0) == pytest.approx(2 * 100 * math.tan(math.radians(35)))


def test_lidar_swath_is_capped_where_the_beam_reaches_the_ground():
    # SICK LMS511 at 48 m: a 190° fan is range-limited, half-width sqrt(80² − 48²) = 64 m
    assert swath_width("lidar", 190.0, 80.0, 48.0) == pytest.approx(128.0)
    # a narrow fan is limited by its angle: 2·20·tan(30°)
    assert swath_width("lidar", 60.0, 80.0, 20.0) == pytest.approx(40 * math.tan(math.radians(30)))


def test_radar_swath_is_the_25_degree_cone_capped_by_range():
    assert swath_width("radar", 120.0, 25.0, 10.0) == pytest.approx(2 * 10 * math.tan(math.radians(25)))
    assert swath_width("radar", 30.0, 25.0, 10.0) == pytest.approx(2 * 10 * math.tan(math.radians(15)))
    # at 20 m a 21 m range reaches only sqrt(21² − 20²) = 6.4 m out, short of the cone's 9.3 m
    assert swath_width("radar", 120.0, 21.0, 20.0) == pytest.approx(2 * math.sqrt(21**2 - 20**2))


def test_the_planned_lidar_swath_is_the_ground_the_simulated_lms511_sees():
    # The fleet's LMS511 reaches 80 m on bright targets but 40 m at 10 % remission: on 30 % ground seen from
    # 48 m its returns stop at ρ·cos i / r² = 0.1 / 40², about 38 m off the track, not sqrt(80² − 48²) = 64 m.
    from agents.sim.lidar import LidarConfig, LineScanLidar
    from agents.sim.world import World
    from delegation.profiles import Fleet
    from mapping.integrate import integrate_points
    from mapping.pose import Pose, Trajectory
    from services.inputs import read_model

    fleet = read_model(Path(__file__).parent.parent / "examples" / "motala" / "fleet.yaml", Fleet)
    sensor = next(s for agent in fleet.agents for s in agent.sensors if s.type == "lidar")
    planned = swath_width(sensor.type, sensor.fov_deg, sensor.ground_range_m(48.0), 48.0)
    config = LidarConfig(
        max_range_m=sensor.range_m,
        reference_range_m=sensor.reference_range_m,
        reference_reflectivity=sensor.reference_remission,
        dropout=0.0,
    )
    world = World.build((60.0, 200.0))  # flat ground, remission 0.30
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    trajectory = Trajectory(
        t,
        np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1)),
        np.column_stack([10.0 + 6.0 * t, np.full(len(t), 100.0), np.full(len(t), 48.0)]),
    )
    returns = LineScanLidar(config).capture(world, trajectory, 0.0, 2.0, rng=0)
    xyz = integrate_points(returns.points_body, returns.times, Pose.identity(), trajectory)
    seen = np.abs(xyz[:, 1] - 100.0).max()
    assert seen == pytest.approx(planned / 2, rel=0.03)
    assert planned < 0.7 * swath_width("lidar", sensor.fov_deg, sensor.range_m, 48.0)


def test_a_sensor_without_a_dark_target_figure_sees_the_ground_to_its_range():
    from delegation.profiles import Sensor

    plain = Sensor(type="lidar", fov_deg=190, range_m=80, rate_hz=25)
    assert plain.ground_range_m(48.0) == 80.0
    dark = Sensor(type="lidar", fov_deg=190, range_m=80, rate_hz=25, reference_range_m=40)
    assert dark.ground_range_m(48.0) == pytest.approx((0.3 * 48 * 40**2 / 0.1) ** (1 / 3))
    assert dark.ground_range_m(48.0, ground_remission=1.0) == 80.0  # bright ground: capped at the range
    with pytest.raises(ValueError, match="reference_range_m 90.0 is beyond range_m 80.0"):
        Sensor(type="lidar", fov_deg=190, range_m=80, rate_hz=25, reference_range_m=90)


@pytest.mark.parametrize(
    "sensor, fov, rng, h",
    [
        ("lidar", 190, 40, 48),
        ("radar", 120, 10, 10),
        ("camera", 0, 100, 50),
        ("sonar", 60, 100, 50),
        ("camera", 60, 100, 0),
        ("camera", 180, 1000, 50),
    ],
)
def test_swath_width_rejects_a_sensor_that_sees_no_ground(sensor, fov, rng, h):
    with pytest.raises(CoverageError):
        swath_width(sensor, fov, rng, h)


# --- coverage --------------------------------------------------------------------


@pytest.mark.parametrize("radius", [0.0, 8.0, 15.0])  # multicopter; fixed-wing with lanes > 2R and < 2R apart
def test_every_point_of_a_concave_part_with_a_hole_is_within_half_a_swath(radius):
    cp = plan_coverage(U_PART, SWATH, min_turn_radius=radius)
    assert len(unseen_points(cp, U_PART, SWATH)) == 0
    assert cp.coverage_fraction == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("radius", [0.0, 8.0, 15.0])
def test_a_part_with_a_no_fly_zone_carved_out_is_covered_without_entering_it(radius):
    cp = plan_coverage(CARVED_PART, SWATH, min_turn_radius=radius, no_fly=NO_FLY)
    assert len(unseen_points(cp, CARVED_PART, SWATH)) == 0
    assert flown_inside(cp, NO_FLY) < 1e-6
    assert cp.contours  # the zone's edge is seen from a pass round it


def test_the_path_never_enters_no_fly_zones_inside_or_astride_the_part():
    part = Polygon([(0, 0), (300, 40), (260, 220), (120, 160), (20, 200)])
    no_fly = Point(80, 80).buffer(20).union(Polygon([(200, 100), (340, 80), (330, 150)]))
    for radius in (0.0, 8.0, 20.0):
        cp = plan_coverage(part, 30.0, min_turn_radius=radius, no_fly=no_fly, start_xy=(300, 250))
        assert flown_inside(cp, no_fly) < 1e-6
        if radius:
            assert cp.min_turn_radius_m >= radius * (1 - 1e-3)


def test_coverage_fraction_counts_ground_no_pass_can_see():
    # the ring round the zone flies s/4 = 4.8 m out and sees 12 m: the zone's core stays unseen
    cp = plan_coverage(box(0, 0, 220, 160), SWATH, no_fly=Point(100, 80).buffer(30))
    assert 0.9 < cp.coverage_fraction < 0.99


# --- fixed-wing turns ------------------------------------------------------------


@pytest.mark.parametrize("swath, radius", [(60.0, 20.0), (25.0, 20.0)])  # spacing 48 m > 2R, 20 m < 2R
def test_fixed_wing_turns_are_never_tighter_than_its_radius(swath, radius):
    cp = plan_coverage(box(0, 0, 300, 200), swath, min_turn_radius=radius)
    assert cp.min_turn_radius_m >= radius * (1 - 1e-3)
    assert cp.min_turn_radius_m < radius * 1.01  # it does turn that tightly: the bound is real


def test_a_multicopter_joins_lane_ends_with_straight_hops():
    cp = plan_coverage(box(0, 0, 300, 200), 60.0)
    lane_ends = np.vstack([np.asarray(lane.coords) for lane in cp.lanes])
    np.testing.assert_allclose(cp.waypoints, lane_ends)
    assert cp.turns == len(cp.lanes) - 1


def test_tightest_turn_radius_of_a_sampled_circle_and_of_a_line():
    t = np.radians(np.arange(0, 180, 10))
    assert tightest_turn_radius(np.column_stack([7 * np.cos(t), 7 * np.sin(t)])) == pytest.approx(7.0)
    assert tightest_turn_radius([(0, 0), (1, 0), (5, 0)]) == math.inf
    assert tightest_turn_radius([(0, 0), (1, 0), (0, 0)]) == 0.0  # turning back on the spot


# --- sweep direction, order --------------------------------------------------------


def test_lanes_of_a_long_thin_rectangle_run_along_its_long_axis():
    strip = rotate(box(0, 0, 400, 40), 30.0, origin=(0, 0))
    cp = plan_coverage(strip, 25.0)  # spacing 20 m: two lanes along, twenty across
    assert abs((cp.sweep_angle_deg - 30.0 + 90.0) % 180.0 - 90.0) < 1e-6
    assert len(cp.lanes) == 2


def test_a_rectangle_is_swept_parallel_to_a_side_when_slanted_lanes_are_no_fewer():
    field = rotate(box(0, 0, 300, 200), 20.0, origin=(0, 0))
    cp = plan_coverage(field, 60.0)  # five lanes at any direction within ~8° of the long side
    assert abs((cp.sweep_angle_deg - 20.0 + 90.0) % 180.0 - 90.0) < 1e-6


def test_the_sweep_starts_at_the_lane_end_nearest_the_start():
    part = box(0, 0, 200, 150)
    for corner in [(0, 0), (200, 150), (0, 150), (200, 0)]:
        first = plan_coverage(part, 30.0, start_xy=corner).waypoints[0]
        assert np.hypot(*(first - corner)) < 20.0


def test_lanes_alternate_direction_on_a_rectangle():
    cp = plan_coverage(box(0, 0, 300, 200), 50.0)
    directions = [np.sign(lane.coords[-1][0] - lane.coords[0][0]) for lane in cp.lanes]
    assert directions == [(-1) ** k * directions[0] for k in range(len(directions))]


def test_planar_coordinates_far_from_the_origin_give_the_same_plan():
    utm = np.array([512_000.0, 6_489_000.0])
    here = plan_coverage(U_PART, SWATH, min_turn_radius=15.0)
    there = plan_coverage(shapely.transform(U_PART, lambda xy: xy + utm), SWATH, min_turn_radius=15.0)
    np.testing.assert_allclose(there.waypoints - utm, here.waypoints, atol=1e-6)


# --- inputs ----------------------------------------------------------------------


def test_a_part_inside_the_no_fly_zones_is_refused():
    with pytest.raises(CoverageError, match="no-fly"):
        plan_coverage(box(0, 0, 50, 50), 20.0, no_fly=box(-10, -10, 60, 60))


def test_an_island_enclosed_by_no_fly_zones_is_refused():
    moat = box(100, 100, 200, 200).difference(box(130, 130, 170, 170))
    with pytest.raises(CoverageError, match="no-fly"):
        plan_coverage(box(0, 0, 300, 300), 20.0, no_fly=moat)


@pytest.mark.parametrize("kwargs", [{"overlap": 1.0}, {"overlap": -0.1}, {"arc_step_deg": 0}, {"angle_step_deg": 0}])
def test_config_rejects_values_that_cannot_work(kwargs):
    with pytest.raises(ValueError):
        CoverageConfig(**kwargs)


def test_overlap_sets_the_lane_spacing():
    cp = plan_coverage(box(0, 0, 1000, 1000), 100.0, config=CoverageConfig(overlap=0.0))
    assert cp.spacing == 100.0 and len(cp.lanes) == 10 and cp.coverage_fraction == pytest.approx(1.0)


# --- Dubins ----------------------------------------------------------------------


def test_dubins_between_poses_on_one_line_is_the_straight_line():
    path = dubins_shortest((0, 0, 0), (100, 0, 0), 10.0)
    assert path.word in ("LSL", "RSR") and path.length == pytest.approx(100.0)


def test_dubins_u_turn_to_a_lane_2r_away_is_a_half_circle():
    path = dubins_shortest((0, 0, 0), (0, 20, math.pi), 10.0)
    assert path.length == pytest.approx(math.pi * 10.0)
    xy = path.sample(10.0)
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1] - 10.0), 10.0, atol=1e-9)  # on the turn circle


def test_dubins_u_turn_to_a_closer_lane_loops_round_at_the_radius():
    path = dubins_shortest((0, 0, 0), (0, 5, math.pi), 10.0)
    assert path.word in ("RLR", "LRL")
    assert tightest_turn_radius(path.sample(5.0)) == pytest.approx(10.0)


@pytest.mark.parametrize("seed", range(5))
def test_every_dubins_word_reaches_the_goal_pose(seed):
    rng = np.random.default_rng(seed)
    start = (*rng.uniform(-50, 50, 2), rng.uniform(-math.pi, math.pi))
    goal = (*rng.uniform(-50, 50, 2), rng.uniform(-math.pi, math.pi))
    paths = dubins_words(start, goal, 12.0)
    assert [p.length for p in paths] == sorted(p.length for p in paths)
    for p in paths:
        x, y, th = p.end()
        assert (x, y) == pytest.approx(goal[:2], abs=1e-6)
        assert math.cos(th - goal[2]) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(p.sample(10.0)[-1], goal[:2], atol=1e-6)
