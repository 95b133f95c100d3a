"""agents.sim.world: a georeferenced, ray-castable world that knows its true surface."""

from pathlib import Path

import numpy as np
import pytest

from agents.sim.world import (
    BARN,
    GROUND,
    HOUSE,
    LAMPPOST,
    MISS,
    CornerReflector,
    Hill,
    Lamppost,
    Mount,
    Reflectivity,
    World,
    WorldError,
)
from mapping.cloud import crs_units
from mapping.geo import LonLatAlt, geodetic2enu, utm_crs_for_bounds
from mapping.io import read_cloud
from mapping.sim.site import House

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
AUTZEN = DATA / "lidar" / "autzen_trim.laz"
needs_autzen = pytest.mark.skipif(not AUTZEN.exists(), reason="../shared/data/lidar/autzen_trim.laz is missing")

# One house, 10 m × 8 m, ridge 6 m, along x, centred at (40, 30), on flat ground at z = 2 m.
HOUSE_AT = House(centre=(40.0, 30.0), heading_rad=0.0, length=10.0, width=8.0, eave_height=3.0, ridge_height=6.0)


@pytest.fixture(scope="module")
def flat():
    return World.build(
        (80.0, 60.0),
        ground_height_m=2.0,
        houses=(HOUSE_AT,),
        lampposts=(Lamppost((15.0, 15.0)),),
        reflectors=(CornerReflector((60.0, 45.0, None)),),
    )


@pytest.fixture(scope="module")
def generated():
    return World.generate(seed=0)


def test_the_origin_is_the_utm_zone_of_its_lon_lat_and_maps_to_origin_utm(generated):
    assert generated.crs.equals(utm_crs_for_bounds(15.0, 58.5, 15.0, 58.5)) and generated.crs.to_epsg() == 32633
    assert generated.origin_lonlat_alt == (15.0, 58.5, 120.0)
    assert np.allclose(generated.local_to_utm(np.zeros(3)), generated.origin_utm)
    assert np.allclose(generated.local_to_lonlatalt(np.zeros(3)), [[15.0, 58.5, 120.0]], atol=1e-9)
    assert generated.origin_utm[0] == pytest.approx(500_000.0, abs=1e-6)  # 15°E is zone 33's central meridian


def test_local_utm_and_lon_lat_round_trip_to_a_millimetre(generated):
    rng = np.random.default_rng(0)
    local = rng.uniform([-50, -50, -10], [300, 200, 150], (200, 3))
    assert np.allclose(generated.utm_to_local(generated.local_to_utm(local)), local, atol=1e-9)
    assert np.allclose(generated.local_to_utm(local) - local, generated.origin_utm)  # world = local + origin_utm
    assert np.allclose(generated.lonlatalt_to_local(generated.local_to_lonlatalt(local)), local, atol=1e-3)


def test_the_local_frame_is_within_the_utm_scale_of_true_enu_on_the_central_meridian(generated):
    # The local frame is the UTM grid moved to the origin: on the central meridian it differs from the
    # topocentric ENU frame by the point scale k0 = 0.9996 (4 cm per 100 m), not by a rotation.
    local = np.array([[200.0, 0.0, 0.0], [0.0, 150.0, 0.0], [150.0, 120.0, 30.0]])
    lla = generated.local_to_lonlatalt(local)
    enu = np.column_stack(geodetic2enu(lla[:, 0], lla[:, 1], lla[:, 2], LonLatAlt(15.0, 58.5, 120.0)))
    horizontal = np.linalg.norm(local[:, :2], axis=1)
    assert np.all(np.linalg.norm(enu[:, :2] - local[:, :2], axis=1) <= 0.0006 * horizontal + 0.01)
    assert np.allclose(enu[:, 2], local[:, 2], atol=0.01)


def test_a_ray_straight_down_over_flat_ground_hits_at_its_height(flat):
    hits = flat.raycast([[70.0, 10.0, 50.0], [5.0, 50.0, 12.5]], [[0.0, 0.0, -1.0], [0.0, 0.0, -3.0]])
    assert np.allclose(hits.distance, [48.0, 10.5], atol=1e-4)
    assert list(hits.kind) == [GROUND, GROUND]
    assert np.allclose(hits.point[:, 2], 2.0, atol=1e-4)
    assert np.allclose(hits.normal, [0.0, 0.0, 1.0], atol=1e-6) and np.allclose(hits.incidence_cos, 1.0)
    assert np.allclose(hits.reflectivity, Reflectivity().ground)


def test_a_ray_into_a_house_wall_hits_the_wall(flat):
    # The house's west wall is at x = 35; a horizontal ray from x = 20 at 3.5 m above the ground meets it at 15 m.
    hits = flat.raycast([[20.0, 30.0, 3.5]], [[1.0, 0.0, 0.0]])
    assert hits.distance[0] == pytest.approx(15.0, abs=1e-4) and hits.kind[0] == HOUSE
    assert np.allclose(hits.normal[0], [-1.0, 0.0, 0.0], atol=1e-6)  # facing the ray
    assert hits.reflectivity[0] == pytest.approx(Reflectivity().wall)


def test_rays_that_reach_nothing_or_stop_short_of_max_range_are_misses(flat):
    hits = flat.raycast([[40.0, 30.0, 50.0], [40.0, 30.0, 50.0]], [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], max_range_m=20.0)
    assert not hits.hit.any() and list(hits.kind) == [MISS, MISS] and np.isnan(hits.point).all()


def test_the_true_surface_under_a_house_is_its_roof(flat):
    x = np.array([40.0, 40.0, 40.0, 10.0])
    y = np.array([30.0, 32.0, 34.0, 50.0])  # the ridge, half-way down the roof, near the eave, open ground
    z = flat.surface_height(x, y)
    # Objects are seated 0.2 m into the ground (Site), so the ridge is at 1.8 + 6; the roof falls 3 m over the
    # 4 m half-width, and on over the 0.4 m overhang.
    ridge = 2.0 - 0.2 + 6.0
    assert z[0] == pytest.approx(ridge, abs=1e-3)
    assert z[1] == pytest.approx(ridge - 3.0 * 2.0 / 4.0, abs=1e-3)
    assert z[2] == pytest.approx(ridge - 3.0 * 4.0 / 4.0, abs=1e-3)
    assert z[3] == pytest.approx(2.0, abs=1e-4)
    assert flat.ground_height(x, y) == pytest.approx(np.full(4, 2.0))


def test_distance_to_surface_is_the_unsigned_distance_to_the_mesh(flat):
    points = np.array([[10.0, 10.0, 3.5], [10.0, 10.0, 1.0], [40.0, 30.0, 8.8], [34.5, 30.0, 3.0]])
    # 1.5 m above the ground, 1 m below it, 1 m over the ridge, 0.5 m west of the wall (x = 35).
    assert flat.distance_to_surface(points) == pytest.approx([1.5, 1.0, 1.0, 0.5], abs=1e-3)


def test_surfaces_have_their_own_reflectivity_and_the_barn_roof_is_dark():
    barn = House((30.0, 30.0), 0.0, 20.0, 12.0, 4.5, 8.0, kind=BARN)
    world = World.build((60.0, 60.0), houses=(barn,))
    hits = world.raycast([[30.0, 30.0, 30.0], [5.0, 5.0, 30.0]], [[0, 0, -1.0], [0, 0, -1.0]])
    assert list(hits.kind) == [BARN, GROUND]
    r = Reflectivity()
    assert hits.reflectivity[0] == pytest.approx(r.barn_roof) and hits.reflectivity[1] == pytest.approx(r.ground)
    assert r.barn_roof < r.roof < r.ground < r.wall


def test_the_generated_world_has_hills_houses_a_barn_trees_cars_and_a_lamppost(generated):
    site = generated.site
    assert len(site.hills) == 3 and len(site.lampposts) == 1
    assert any(h.kind == BARN for h in site.houses) and len(site.trees) >= 20 and len(site.cars) >= 5
    x, y = np.meshgrid(np.linspace(0, 240, 121), np.linspace(0, 160, 81))
    relief = generated.ground_height(x, y)
    assert relief.max() - relief.min() > 4.0  # hills, not Site's ±0.8 m swell alone
    post = site.lampposts[0]
    hits = generated.raycast(
        [[post.centre[0] - 5.0, post.centre[1], generated.ground_height(*post.centre) + 3.0]], [[1.0, 0.0, 0.0]]
    )
    assert hits.kind[0] == LAMPPOST and hits.distance[0] == pytest.approx(5.0 - post.pole_radius_m, abs=0.02)


def test_point_scatterers_are_the_reflectors_and_lamp_heads(flat):
    positions, rcs = flat.point_scatterers()
    assert len(positions) == 2 and rcs[0] == 10.0
    assert positions[0] == pytest.approx([60.0, 45.0, 2.3])  # z None: 0.3 m above the ground
    assert positions[1][2] == pytest.approx(2.0 - 0.2 + 6.0 - 0.15, abs=1e-6)  # the lamp head


def test_bad_queries_and_sizes_are_refused_with_the_reason(flat):
    with pytest.raises(WorldError, match="N×3"):
        flat.raycast(np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(WorldError, match="zero vector"):
        flat.raycast([[0.0, 0.0, 10.0]], [[0.0, 0.0, 0.0]])
    with pytest.raises(WorldError, match="80 × 60"):
        World.generate(size_m=(50.0, 50.0))
    with pytest.raises(WorldError, match="latitude"):
        World.build(origin_lonlat_alt=(15.0, 88.0, 0.0))


def test_a_mount_is_body_from_sensor_from_rpy_or_quaternion_but_not_both():
    down = Mount(rpy_deg=(0.0, 90.0, 0.0)).pose()  # the line scanner's: sensor +x looks down, +z forward
    assert np.allclose(down.rotation_matrix @ [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], atol=1e-12)
    assert np.allclose(down.rotation_matrix @ [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], atol=1e-12)
    same = Mount(quaternion_wxyz=tuple(down.rotation_wxyz), xyz_m=(0.1, 0.0, -0.2)).pose()
    assert np.allclose(same.rotation_matrix, down.rotation_matrix) and np.allclose(same.translation, [0.1, 0, -0.2])
    with pytest.raises(ValueError, match="not both"):
        Mount(rpy_deg=(0, 0, 0), quaternion_wxyz=(1, 0, 0, 0))


def test_hills_raise_the_ground_and_objects_stand_on_it():
    world = World.build(
        (100.0, 100.0), hills=(Hill((50.0, 50.0), 5.0, 20.0),), houses=(House((50.0, 50.0), 0.0, 8.0, 6.0, 3.0, 5.0),)
    )
    assert world.ground_height(50.0, 50.0) == pytest.approx(5.0)
    assert world.ground_height(50.0, 70.0) == pytest.approx(5.0 * np.exp(-0.5))
    # The house stands on the lowest ground under its footprint, sunk 0.2 m: its ridge is 5 m above that.
    ridge = world.surface_height(50.0, 50.0)
    assert 5.0 + 5.0 - 1.0 < ridge < 5.0 + 5.0


@needs_autzen
def test_a_world_from_autzen_has_its_ground_in_metres_in_utm_zone_10():
    world = World.from_las(AUTZEN, resolution_m=3.0)
    cloud = read_cloud(AUTZEN)
    ground = cloud.world_xyz[cloud.attributes["classification"] == 2]
    feet = crs_units(cloud.crs).vertical_m
    assert feet == pytest.approx(0.3048)  # international feet
    assert world.crs.to_epsg() == 32610  # Eugene, Oregon
    # Horizontal distances are the file's feet in metres (LCC and UTM scales agree to 0.1 % here;
    # the two grids are rotated by their convergence, so compare distances, not extents).
    from mapping.geo import reproject_xyz

    sample = ground[::400]
    local = world.utm_to_local(reproject_xyz(sample, cloud.crs, world.crs))
    d_ft = np.linalg.norm(sample[1:, :2] - sample[0, :2], axis=1)
    d_m = np.linalg.norm(local[1:, :2] - local[0, :2], axis=1)
    assert d_m == pytest.approx(d_ft * feet, rel=1e-3)
    assert 330 < world.size_m[0] < 380 and 150 < world.size_m[1] < 200  # ~1177 × 563 ft, rotated by ~1.8°
    # The terrain's relief is the ground's, feet turned into metres.
    x, y = np.meshgrid(np.linspace(5, world.size_m[0] - 5, 40), np.linspace(5, world.size_m[1] - 5, 20))
    z = world.ground_height(x, y) + world.origin_lonlat_alt[2]
    lo, hi = np.percentile(ground[:, 2] * feet, [1, 99])
    assert lo - 1.0 < np.median(z) < hi + 1.0 and z.min() > ground[:, 2].min() * feet - 1.0
    assert z.max() < ground[:, 2].max() * feet + 1.0
    # The file's ground points, taken into the world's local frame, lie on the world's surface.
    inside = (
        (local[:, 0] > 5)
        & (local[:, 1] > 5)
        & (local[:, 0] < world.size_m[0] - 5)
        & (local[:, 1] < world.size_m[1] - 5)
    )
    error = world.surface_height(local[inside, 0], local[inside, 1]) - local[inside, 2]
    assert np.median(np.abs(error)) < 0.1 and np.percentile(np.abs(error), 90) < 0.3


def test_a_world_from_las_bridges_a_wide_gap_in_its_ground_with_the_tin(tmp_path):
    # Terrain leaves cells beyond 3 cells of data unknown; a world needs ground there, and the TIN's plane
    # is closer to the truth than the nearest cell's height, which steps 3 m at the gap's middle.
    from mapping.cloud import PointCloud
    from mapping.io import write_cloud

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (20_000, 2))
    xy = xy[(xy[:, 0] < 35) | (xy[:, 0] > 65)]
    east, north = 500_000.0, 6_480_000.0
    cloud = PointCloud(np.c_[xy + [east, north], 50 + 0.1 * xy[:, 0]], 32633)
    write_cloud(cloud, tmp_path / "gap.laz")
    world = World.from_las(tmp_path / "gap.laz", resolution_m=2.0)
    across = np.array([40.0, 45.0, 55.0, 60.0])  # x in the gap, metres east of the cloud's corner
    local = world.utm_to_local(np.c_[east + across, np.full(4, north + 50.0), np.zeros(4)])
    height = world.ground_height(local[:, 0], local[:, 1]) + world.origin_lonlat_alt[2]
    np.testing.assert_allclose(height, 50 + 0.1 * across, atol=0.1)  # nearest-cell heights: 0.4 m off


def test_from_las_refuses_a_file_with_no_crs(tmp_path):
    from mapping.cloud import PointCloud
    from mapping.io import write_cloud

    path = tmp_path / "ground.ply"
    write_cloud(PointCloud(np.random.default_rng(0).uniform(0, 50, (100, 3))), path)
    with pytest.raises(WorldError, match="no CRS"):
        World.from_las(path)


def test_the_surface_the_sensors_see_has_no_diagonal_banding():
    # The striping seen in every DEM of a flight: DEM minus the true ground, regressed on the terrain's
    # diagonal swell 0.2 m · sin(2π(x + y) / 37 m + φ). Site's 2 m mesh flattened it by 3 % (±6 mm bands at
    # 26 m spacing, 4.5 mm rms); what the sensors see must follow `ground_height` within a millimetre.
    world = World.build((200.0, 200.0), swell=True)
    x, y = np.meshgrid(np.arange(20.0, 180.0, 0.25), np.arange(20.0, 180.0, 0.25))
    residual = (world.surface_height(x, y) - world.ground_height(x, y)).ravel()
    phase = world.site.terrain_phase[1]
    swell = np.sin(2 * np.pi * (x + y) / 37.0 + phase).ravel()
    banding = np.linalg.lstsq(np.column_stack([np.ones_like(swell), swell]), residual, rcond=None)[0][1]
    assert abs(banding) < 0.2 * 0.01  # under 1 % of the swell's 0.2 m
    assert np.sqrt(np.mean(residual**2)) < 0.0015
