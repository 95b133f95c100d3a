"""The whole terrain pipeline on the radar paper's parking lot, scored against the simulator's truth.

The scene (mapping.sim.parking_lot) has a known heightfield, two parked cars,
a lamppost and a car that drove through during the flight. The pipeline gets
only the points and their CRS, never the labels.
"""

from __future__ import annotations

import numpy as np
import pyproj
import pytest
import shapely

from mapping.cloud import PointCloud
from mapping.sim.parking_lot import ParkingLot
from mapping.terrain.pipeline import TerrainConfig, build_terrain

UTM33 = pyproj.CRS.from_epsg(32633)
ORIGIN = np.array([500_000.0, 6_480_000.0, 90.0])  # a real UTM position: the pipeline must cope with its size


def terrain_of(noise_sigma_m: float, outlier_fraction: float, density_per_m2: float, resolution_m: float, **config):
    scan = ParkingLot().simulate(noise_sigma_m, outlier_fraction, density_per_m2, seed=3)
    variance = np.full(len(scan.xyz_m), noise_sigma_m**2)  # what a sensor model attaches to its points
    cloud = PointCloud(scan.xyz_m + ORIGIN, UTM33, attributes={"variance": variance})
    result = build_terrain(cloud, TerrainConfig(resolution_m=resolution_m, **config))
    return scan, result


def cell_centres_local(result):
    """Cell centres in the scene's own metres (the pipeline's frame starts at the cloud's minimum corner)."""
    x, y = np.meshgrid(*result.dem.grid.centres())
    shift = result.frame.origin - ORIGIN
    return x + shift[0], y + shift[1], result.frame.origin[2] - ORIGIN[2]


def ground_rmse(scan, result) -> float:
    """DEM error on ground cells: every cell with its centre a cell's width away from any object."""
    x, y, z_shift = cell_centres_local(result)
    objects = shapely.union_all(list(scan.footprints.values())).buffer(result.dem.grid.resolution)
    ground_cells = ~shapely.contains_xy(objects, x, y) & np.isfinite(result.dem.elevation)
    error = result.dem.elevation[ground_cells] + z_shift - scan.height(x[ground_cells], y[ground_cells])
    assert ground_cells.mean() > 0.8
    return float(np.sqrt(np.mean(error**2)))


def assert_objects_blocked_and_lot_open(scan, result, trail_fraction: float, open_fraction: float) -> None:
    x, y, _ = cell_centres_local(result)
    res = result.dem.grid.resolution
    score = result.traversability
    for name, footprint in scan.footprints.items():
        inner = shapely.contains_xy(footprint.buffer(-res / np.sqrt(2)), x, y)  # cells wholly on the object
        if not inner.any():  # narrower than two cells: the cell nearest its centre
            distance = np.hypot(x - footprint.centroid.x, y - footprint.centroid.y)
            inner = distance == distance.min()
        blocked = float((score[inner] == 0).mean())
        assert blocked >= (trail_fraction if name == "moving_car" else 1.0), (name, blocked)
    open_lot = ~shapely.contains_xy(shapely.union_all(list(scan.footprints.values())).buffer(res), x, y)
    assert (score[open_lot] >= 0.5).mean() >= open_fraction


def objects_left_in_ground(scan, result, above_m: float) -> float:
    """Of the points on cars and the post (labelled 1) more than `above_m` up, the share called ground."""
    x, y, z = scan.xyz_m.T
    on_objects = (scan.classification == 1) & (z - scan.height(x, y) > above_m)
    return float(result.ground[on_objects].mean())


@pytest.fixture(scope="module")
def lidar():
    return terrain_of(noise_sigma_m=0.03, outlier_fraction=0.0, density_per_m2=20, resolution_m=0.5)


@pytest.fixture(scope="module")
def radar():
    return terrain_of(noise_sigma_m=0.3, outlier_fraction=0.05, density_per_m2=10, resolution_m=1.0)


def test_a_lidar_scan_gives_a_dem_within_15_cm_on_the_ground(lidar):
    scan, result = lidar
    assert result.noise_sigma_m == pytest.approx(0.03)
    assert ground_rmse(scan, result) <= 0.15


def test_a_radar_scan_with_ghosts_gives_a_dem_within_half_a_metre_on_the_ground(radar):
    scan, result = radar
    assert result.noise_sigma_m == pytest.approx(0.3)
    assert ground_rmse(scan, result) <= 0.5


def test_cars_and_the_lamppost_are_removed_from_the_ground_in_a_lidar_scan(lidar):
    scan, result = lidar
    assert objects_left_in_ground(scan, result, above_m=0.5) < 0.01


def test_cars_and_the_lamppost_are_removed_from_the_ground_in_a_radar_scan(radar):
    scan, result = radar
    # A car's bonnet stands 0.9 m up, 3σ of radar noise: a few of its points pass as ground (measured 2 %).
    assert objects_left_in_ground(scan, result, above_m=0.5) < 0.04
    assert objects_left_in_ground(scan, result, above_m=1.2) == 0.0  # cabins, the lamppost


# The moving car is in one pass of four, so a cell of its trail may hold no return from it
# (LiDAR: 85 % of the trail blocked, measured). Radar ghosts that survive the filters in pairs
# block a few open cells (97 % of the open lot stays free, measured).
@pytest.mark.parametrize(("case", "trail_fraction", "open_fraction"), [("lidar", 0.75, 0.98), ("radar", 0.9, 0.95)])
def test_objects_are_non_traversable_and_the_open_lot_is_free(case, trail_fraction, open_fraction, request):
    scan, result = request.getfixturevalue(case)
    assert_objects_blocked_and_lot_open(scan, result, trail_fraction, open_fraction)


def test_noisy_clouds_widen_the_thresholds_and_lidar_keeps_the_published_ones(lidar, radar):
    from mapping.terrain.pipeline import noise_adapted

    default = TerrainConfig()
    assert noise_adapted(default, 0.03).smrf == default.smrf
    noisy = noise_adapted(default, 0.3)
    assert noisy.smrf.threshold_m == pytest.approx(0.9) and noisy.object_height_m == pytest.approx(0.9)
    assert noisy.dem.outlier_gate_sigmas == 3.0 and noisy.outliers.statistical and noisy.object_min_points == 2
    camera = noise_adapted(default, 0.15)  # wider bands, but tree crowns' sparse points are kept and marked
    assert camera.smrf.threshold_m == pytest.approx(0.5) and camera.object_height_m == pytest.approx(0.45)
    assert not camera.outliers.statistical and camera.object_min_points == 1


def test_the_papers_dbscan_ground_separates_roofs_from_the_lot_at_the_sensed_level():
    from mapping.terrain.ground import ground_errors
    from mapping.terrain.pipeline import DBSCANGroundConfig

    # Nadir returns only (no sides): the radar paper's setting. With side returns a car joins
    # the ground cluster through its flanks; that is why SMRF is the default.
    lot = ParkingLot(side_fraction=0.0)
    scan = lot.simulate(noise_sigma_m=0.03, density_per_m2=20, seed=3)
    sensed = float(np.mean(lot.height(scan.xyz_m[:, 0], scan.xyz_m[:, 1]))) + ORIGIN[2]  # the drone's ground level
    cloud = PointCloud(scan.xyz_m + ORIGIN, UTM33, attributes={"variance": np.full(len(scan.xyz_m), 0.03**2)})
    config = TerrainConfig(ground="dbscan", dbscan=DBSCANGroundConfig(sensed_ground_z_m=sensed))
    result = build_terrain(cloud, config)
    errors = ground_errors(result.ground, scan.is_ground)
    assert errors.type_i < 0.01 and errors.type_ii < 0.05, str(errors)
    assert ground_rmse(scan, result) <= 0.15


def test_dbscan_ground_far_from_the_sensed_level_is_a_clear_error():
    from mapping.cloud import CloudError
    from mapping.terrain.pipeline import DBSCANGroundConfig

    scan = ParkingLot().simulate(noise_sigma_m=0.03, density_per_m2=5, seed=3)
    cloud = PointCloud(scan.xyz_m + ORIGIN, UTM33)
    config = TerrainConfig(ground="dbscan", dbscan=DBSCANGroundConfig(sensed_ground_z_m=ORIGIN[2] + 40))
    with pytest.raises(CloudError, match="sensed ground level"):
        build_terrain(cloud, config)


# --- object cells: what an object claims of the cells that saw no ground ---------------------------


def _flat_dem(observed: np.ndarray, resolution_m: float = 1.0):
    """A DEM at z = 0 on a grid of `observed`'s shape (row 0 north); count 0 where no ground was seen."""
    from mapping.terrain.dem import DEM, Grid

    ny, nx = observed.shape
    grid = Grid(0.0, ny * resolution_m, resolution_m, nx, ny)
    count = observed.astype(np.int64) * 5
    return DEM(np.zeros(observed.shape), np.full(observed.shape, 0.01), count, ~observed, grid)


def _points_in(dem, cells, z: float) -> np.ndarray:
    """One point at height z at the centre of each (row, col) in `cells`."""
    x, y = dem.grid.centres()
    return np.array([[x[c], y[r], z] for r, c in cells])


def test_a_crown_claims_the_unseen_cells_under_it_but_not_the_ground_seen_beyond():
    from mapping.terrain.pipeline import object_cells

    observed = np.ones((9, 20), dtype=bool)
    observed[2:7, 5:10] = False  # under the crown and in its shadow: no ground seen
    dem = _flat_dem(observed)
    crown = _points_in(dem, [(4, 4)], 6.0)  # the matcher got one edge of the crown only
    objects = object_cells(dem, crown, 0.3, claim_m=4.0)
    assert objects[2:7, 5:9].all()  # 4 m on through the unseen cells
    assert not objects[observed & (np.arange(20) != 4)[None, :]].any()  # no seen-free ground is taken
    # the adjacent unseen cells only, as before, with no claim
    assert object_cells(dem, crown, 0.3, claim_m=0.0)[2:7, 5:10].sum() == 3


def test_a_dark_roof_between_its_seen_walls_is_the_building_and_a_gap_past_the_span_is_not():
    from mapping.terrain.pipeline import object_cells

    observed = np.ones((8, 40), dtype=bool)
    observed[2:6, 3:19] = False  # a roof 16 m across that returned nothing
    observed[2:6, 22:38] = False  # the same gap with a wall on one side only
    dem = _flat_dem(observed)
    walls = _points_in(dem, [(r, c) for r in range(2, 6) for c in (2, 19, 21)], 3.0)
    objects = object_cells(dem, walls, 0.3, claim_m=1.0, span_m=20.0)
    assert objects[2:6, 2:20].all()
    assert not objects[2:6, 24:38].any()  # one wall's 1 m claim (and 1 cell more) only
    assert not object_cells(dem, walls, 0.3, claim_m=1.0, span_m=10.0)[2:6, 6:16].any()  # wider than the span
    assert not object_cells(dem, walls, 0.3, claim_m=1.0)[2:6, 6:16].any()  # no span: the old rule


def test_packed_rows_is_the_selection_written_over_the_arrays_own_front():
    from mapping.terrain.pipeline import packed_rows

    rng = np.random.default_rng(4)
    for shape in ((1003, 3), (1003,)):
        array = rng.random(shape)
        mask = rng.random(1003) < 0.6
        expected = array[mask]
        buffer = array.__array_interface__["data"][0]
        packed = packed_rows(array, mask, chunk=97)  # chunks that straddle what is already written
        assert np.array_equal(packed, expected)
        assert packed.__array_interface__["data"][0] == buffer  # no second array


def test_a_cloud_with_low_noise_is_segmented_and_gridded_on_its_kept_points_alone():
    from mapping.frame import MetricFrame
    from mapping.terrain.dem import build_dem
    from mapping.terrain.pipeline import MIN_POINT_SIGMA_M, noise_adapted, remove_outliers, segment_ground

    scan = ParkingLot().simulate(0.03, 0.0, 20.0, seed=3)
    xyz = scan.xyz_m.copy()
    low = np.random.default_rng(1).choice(len(xyz), 30, replace=False)
    xyz[low, 2] -= 8.0  # pits no laser sees: ELM's low noise
    variance = np.random.default_rng(2).random(len(xyz)) * 1e-3 + 1e-4
    cloud = PointCloud(xyz + ORIGIN, UTM33, attributes={"variance": variance})
    config = TerrainConfig(resolution_m=1.0)
    result = build_terrain(cloud, config)
    assert 0 < (~result.kept).sum() and not result.kept.all()  # some pits are removed: the packed path runs

    frame = MetricFrame.for_cloud(cloud)
    xyz_m = frame.to_metric(cloud.world_xyz)
    adapted = noise_adapted(config, result.noise_sigma_m)
    kept = remove_outliers(xyz_m, adapted.outliers)
    ground = np.zeros(len(xyz_m), dtype=bool)
    ground[kept] = segment_ground(xyz_m[kept], adapted, frame)
    assert np.array_equal(result.kept, kept) and np.array_equal(result.ground, ground)
    stored = cloud.attributes["variance"].astype(np.float64)  # as the cloud holds it (float32)
    sigmas = np.maximum(np.sqrt(stored) * frame.units.vertical_m, MIN_POINT_SIGMA_M)  # point_sigmas' figure
    dem = build_dem(xyz_m[ground], 1.0, np.square(sigmas[ground]), adapted.dem)
    assert np.array_equal(result.dem.elevation, dem.elevation, equal_nan=True)
