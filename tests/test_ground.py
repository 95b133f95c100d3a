"""mapping.terrain.ground: SMRF on real and synthetic terrain, the radar paper's DBSCAN rule, ISPRS errors."""

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import Delaunay

from mapping.cloud import PointCloud
from mapping.frame import MetricFrame
from mapping.terrain.ground import (
    GroundErrors,
    SMRFConfig,
    dbscan_ground,
    disc_opening,
    ground_errors,
    inpaint,
    nearest_fill,
    smrf_ground,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found at {path} (the shared data folder is missing)")
    return path


def _las_in_metres(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Local metres (through the file's CRS units: autzen is in feet) and the LAS classes."""
    laspy = pytest.importorskip("laspy")
    las = laspy.read(_need(path))
    cloud = PointCloud(np.column_stack([las.x, las.y, las.z]), crs=las.header.parse_crs())
    return MetricFrame.for_cloud(cloud).to_metric(cloud.world_xyz), np.asarray(las.classification)


def _height_above_provider_ground(xyz_m: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """Each point's height above a TIN of the provider's class-2 points (NaN outside their hull)."""
    ground = xyz_m[classes == 2]
    tin = Delaunay(ground[:, :2])
    simplex = tin.find_simplex(xyz_m[:, :2])
    affine = tin.transform[simplex]  # per point: barycentric = T · (p − r)
    partial = np.einsum("nij,nj->ni", affine[:, :2], xyz_m[:, :2] - affine[:, 2])
    weights = np.column_stack([partial, 1 - partial.sum(axis=1)])
    surface = (weights * ground[tin.simplices[simplex], 2]).sum(axis=1)
    return np.where(simplex >= 0, xyz_m[:, 2] - surface, np.nan)


# --- ISPRS errors ---------------------------------------------------------------------------


def test_ground_errors_follow_the_isprs_definitions():
    truth = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], dtype=bool)  # 4 bare earth, 6 object
    predicted = np.array([1, 1, 1, 0, 1, 1, 0, 0, 0, 0], dtype=bool)  # 1 earth rejected, 2 objects accepted
    errors = ground_errors(predicted, truth)
    assert errors == GroundErrors(total=0.3, type_i=0.25, type_ii=2 / 6, n_ground=4, n_object=6)


def test_ground_errors_are_nan_where_a_class_is_absent_and_refuse_mismatched_masks():
    errors = ground_errors(np.array([True, False]), np.array([True, True]))
    assert errors.type_i == 0.5 and errors.total == 0.5 and np.isnan(errors.type_ii)
    with pytest.raises(ValueError, match="equal-length"):
        ground_errors(np.ones(3, bool), np.ones(4, bool))


# --- SMRF building blocks -------------------------------------------------------------------


@pytest.mark.parametrize("radius", [1, 3, 7])
def test_the_row_segment_disc_opening_equals_a_disc_footprint_opening(radius):
    surface = np.random.default_rng(radius).normal(size=(40, 50))
    y, x = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    reference = ndimage.grey_opening(surface, footprint=x**2 + y**2 <= radius**2)
    inner = (slice(2 * radius, -2 * radius),) * 2  # away from the edges, where border rules differ
    np.testing.assert_allclose(disc_opening(surface, radius)[inner], reference[inner])


def test_spring_inpainting_fills_interior_holes_of_a_plane_exactly():
    rows, cols = np.mgrid[0:30, 0:40]
    plane = 0.2 * cols - 0.1 * rows + 5.0
    holes = plane.copy()
    holes[5:15, 10:25] = np.nan
    holes[20, 30] = np.nan
    np.testing.assert_allclose(inpaint(holes), plane, atol=1e-9)


# --- SMRF on synthetic terrain --------------------------------------------------------------


def _sloped_town(rng: np.random.Generator):
    """120 m × 120 m at 4 points/m²: a 12 % slope with a ridge, two box buildings, one tree.

    Returns xyz and a label per point: 0 ground (including ground under the tree), 1 roof, 2 canopy.
    """
    n = 120 * 120 * 4
    x, y = rng.uniform(0, 120, n), rng.uniform(0, 120, n)
    terrain = 0.12 * x + 2.0 * np.sin(y / 15.0)
    z = terrain + rng.normal(0, 0.03, n)
    label = np.zeros(n, dtype=int)
    for x0, y0, w, d, h in [(20, 20, 25, 15, 8.0), (70, 60, 18, 30, 12.0)]:
        roof = (x >= x0) & (x < x0 + w) & (y >= y0) & (y < y0 + d)
        z[roof] = (0.12 * x0 + 2.0 * np.sin(y0 / 15.0)) + h  # a flat roof above the building's low corner
        label[roof] = 1
    in_crown = np.hypot(x - 40, y - 90) < 5
    canopy = in_crown & (rng.random(n) < 0.7)  # 30 % of the returns reach the ground through the crown
    z[canopy] = terrain[canopy] + rng.uniform(4.0, 9.0, canopy.sum())
    label[canopy] = 2
    return np.column_stack([x, y, z]), label


def test_smrf_keeps_sloped_ground_and_rejects_buildings_and_a_tree():
    xyz, label = _sloped_town(np.random.default_rng(7))
    ground = smrf_ground(xyz)
    assert ground[label == 0].mean() > 0.99  # the 12 % slope and the ridge stay ground
    assert ground[label == 1].mean() < 0.01  # roofs are objects
    assert ground[label == 2].mean() < 0.02  # so is the canopy


def test_smrf_rejects_low_outliers_without_losing_the_ground_around_them():
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 60, 10_000), rng.uniform(0, 60, 10_000)
    xyz = np.column_stack([x, y, 0.05 * x + rng.normal(0, 0.02, len(x))])
    pits = np.array([[15.2, 20.4, -12.0], [40.6, 33.1, -8.0], [30.3, 50.7, -25.0]])  # multipath echoes
    ground = smrf_ground(np.vstack([xyz, pits]))
    assert not ground[-3:].any()
    assert ground[:-3].mean() > 0.995


def _barn_seen_in_lanes(rng: np.random.Generator):
    """A low-flying radar's view of a gable barn: 1 m lanes every 8 m, no ground seen within 3 m of the walls.

    Returns xyz and a roof mask.
    """
    n = 100 * 100 * 8
    x, y = rng.uniform(0, 100, n), rng.uniform(0, 100, n)
    lane = (y % 8.0) < 1.0
    x, y = x[lane], y[lane]
    roof = (x > 30) & (x < 54) & (y > 20) & (y < 33)
    beside = (x > 27) & (x < 57) & (y > 17) & (y < 36) & ~roof  # the walls' shadow: nothing returns
    x, y, roof = x[~beside], y[~beside], roof[~beside]
    ridge = 5.0 + 3.0 * (1 - np.abs(y - 26.5) / 6.5)  # eaves at 5 m, the ridge at 8 m
    z = np.where(roof, ridge, 0.0) + rng.normal(0, 0.1, len(x))
    return np.column_stack([x, y, z]), roof


def test_smrf_rejects_a_roof_seen_only_in_lanes_with_its_surroundings_unseen():
    # Spring-inpainted empty cells ramp from the roof strips down to the ground lanes; the openings then
    # shave the ramp a little per radius and about a third of the roof stayed ground.
    xyz, roof = _barn_seen_in_lanes(np.random.default_rng(0))
    ground = smrf_ground(xyz, SMRFConfig(threshold_m=0.8))
    assert ground[roof].mean() < 0.02
    assert ground[~roof].mean() > 0.99


def test_nearest_fill_gives_each_empty_cell_its_nearest_cells_value():
    grid = np.array([[1.0, np.nan, np.nan, np.nan, 5.0]])
    filled = nearest_fill(grid)
    assert filled[0, 1] == 1.0 and filled[0, 3] == 5.0 and filled[0, 2] in (1.0, 5.0)
    assert np.isnan(nearest_fill(np.full((2, 2), np.nan))).all()


def test_smrf_refuses_a_non_n_by_3_array_and_returns_an_empty_mask_for_no_points():
    with pytest.raises(ValueError, match="N×3"):
        smrf_ground(np.zeros((5, 2)))
    assert smrf_ground(np.zeros((0, 3))).shape == (0,)


# --- SMRF on real LiDAR ---------------------------------------------------------------------


def test_smrf_defaults_meet_the_isprs_5_percent_bar_on_sample_12():
    table = np.loadtxt(_need(DATA / "ground" / "samp12.txt"))
    xyz, truth = table[:, :3] - table[:, :3].min(axis=0), table[:, 3] == 0
    errors = ground_errors(smrf_ground(xyz, SMRFConfig()), truth)
    print(f"\nISPRS sample 12, SMRF defaults: {errors}")
    assert len(xyz) == 52_119 and errors.n_ground + errors.n_object == len(xyz)
    assert errors.total <= 0.05
    # Both error kinds are small, and together they make up the total.
    assert 0 < errors.type_i < 0.05 and 0 < errors.type_ii < 0.08
    weighted = (errors.type_i * errors.n_ground + errors.type_ii * errors.n_object) / len(xyz)
    assert weighted == pytest.approx(errors.total)


def test_smrf_agrees_with_autzens_provider_classification_where_it_is_decisive():
    """Autzen's class 1 is 'unclassified', not 'object': ~70 % of those points lie on the ground.

    So the raw total error against class 2 (≈57 %) measures the provider's
    incomplete labelling, not the filter. The decisive checks: the provider's
    ground points stay ground, and class-1 points standing clearly (> 2 m)
    above the provider's ground surface are rejected.
    """
    xyz, classes = _las_in_metres(DATA / "lidar" / "autzen_trim.laz")
    assert 300 < np.ptp(xyz[:, 0]) < 400  # 1178 ft wide: the feet became metres
    ground = smrf_ground(xyz)
    raw = ground_errors(ground, classes == 2)
    height = _height_above_provider_ground(xyz, classes)
    raised = (classes == 1) & (height > 2.0)
    on_ground = (classes == 1) & (np.abs(height) < 0.5)
    print(
        f"\nautzen_trim vs class 2: {raw}; class-1 points > 2 m up accepted: {ground[raised].mean():.2%} "
        f"of {raised.sum()}; class-1 points within 0.5 m of class-2 TIN called ground: {ground[on_ground].mean():.2%}"
    )
    assert raw.type_i < 0.01
    assert ground[raised].mean() < 0.02


def test_smrf_holds_up_on_mountainous_terrain_hexbin():
    xyz, classes = _las_in_metres(DATA / "lidar" / "hexbin-crop.las")
    assert set(np.unique(classes)) == {1, 2} and np.ptp(xyz[:, 2]) > 90  # steep: ~100 m of relief
    ground = smrf_ground(xyz)
    raw = ground_errors(ground, classes == 2)
    height = _height_above_provider_ground(xyz, classes)
    raised, high = (classes == 1) & (height > 2.0), (classes == 1) & (height > 5.0)
    print(
        f"\nhexbin-crop vs class 2: {raw}; class-1 accepted: > 2 m up {ground[raised].mean():.2%} "
        f"of {raised.sum()}, > 5 m up {ground[high].mean():.2%} of {high.sum()}"
    )
    assert raw.type_i < 0.03 and raw.total < 0.08
    assert ground[raised].mean() < 0.15  # the slope-scaled threshold is lenient on steep slopes
    assert ground[high].mean() < 0.02


# --- the radar paper's DBSCAN rule ----------------------------------------------------------


def _plane(x0: float, y0: float, width: float, z: float, spacing: float = 0.2) -> np.ndarray:
    x, y = np.meshgrid(np.arange(x0, x0 + width, spacing), np.arange(y0, y0 + width, spacing))
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


def test_dbscan_ground_is_the_largest_cluster_near_the_sensed_level_not_the_largest_cluster():
    ground = _plane(0, 0, 20, 0.0)  # 10,000 points
    roof = _plane(30, 0, 30, 5.0)  # 22,500 points: bigger, but 5 m up
    car = _plane(5, 5, 2, 0.1)  # on the ground plane: merges into it
    lamp = _plane(40, 40, 1, 0.05)  # near the level, but small and on its own
    xyz = np.vstack([ground, roof, car, lamp])
    mask = dbscan_ground(xyz, sensed_ground_z_m=0.03)
    expected = np.zeros(len(xyz), dtype=bool)
    expected[: len(ground)] = True
    expected[len(ground) + len(roof) : len(ground) + len(roof) + len(car)] = True
    np.testing.assert_array_equal(mask, expected)


def test_dbscan_ground_says_which_level_it_wanted_and_which_centroid_was_nearest():
    xyz = np.vstack([_plane(0, 0, 10, 0.0), _plane(20, 0, 10, 5.0)])
    with pytest.raises(ValueError, match=r"sensed ground level 2\.000 m.*centroid at z = 0\.000 m"):
        dbscan_ground(xyz, sensed_ground_z_m=2.0)


@pytest.mark.parametrize("interpolation", ["nearest", "linear", "cubic"])
def test_smrf_classification_reads_the_provisional_dem_as_map_coordinates_does_bit_for_bit(monkeypatch, interpolation):
    # The spline coefficients are computed once and the chunks read on threads: the same values as
    # scipy's map_coordinates(mode="nearest") on every chunk, to the last bit, edges and beyond included.
    from scipy import ndimage

    from mapping.terrain import ground as smrf

    rng = np.random.default_rng(3)
    dem = rng.normal(0.0, 1.0, (37, 52)).cumsum(axis=0)
    grid = smrf._Grid(x0=100.0, y0=200.0, cell_m=0.5, rows=37, cols=52)
    xyz = np.column_stack([rng.uniform(99.0, 127.0, 5000), rng.uniform(199.0, 219.5, 5000), rng.normal(0, 2, 5000)])
    config = smrf.SMRFConfig(interpolation=interpolation)
    monkeypatch.setattr(smrf, "_CLASSIFY_CHUNK_POINTS", 700)
    got = smrf._classify(xyz, grid, dem, config, config.threshold_m)
    order = {"nearest": 0, "linear": 1, "cubic": 3}[interpolation]
    where = grid.fractional_index(xyz)
    slope = np.hypot(*smrf._gradient(dem, grid.cell_m))
    surface_z = ndimage.map_coordinates(dem, where, order=order, mode="nearest")
    point_slope = ndimage.map_coordinates(slope, where, order=min(order, 1), mode="nearest")
    expected = np.abs(xyz[:, 2] - surface_z) <= config.threshold_m + config.scalar * point_slope
    assert 0.05 < expected.mean() < 0.95 and np.array_equal(got, expected)
