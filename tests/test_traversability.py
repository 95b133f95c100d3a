"""mapping.terrain.traversability: slope, step and roughness scores, objects, and the parking lot."""

import numpy as np
import pytest
import shapely
from pydantic import ValidationError

from mapping.sim import ParkingLot
from mapping.terrain.dem import DEMConfig, build_dem
from mapping.terrain.traversability import TraversabilityConfig, terrain_measures, traversability


def _plane(shape, resolution, slope_deg, azimuth_deg=0.0):
    """z of a plane rising at slope_deg towards azimuth_deg (0 = east, 90 = north); row 0 is north."""
    rows, cols = np.indices(shape)
    x, y = cols * resolution, -rows * resolution
    a = np.radians(azimuth_deg)
    return np.tan(np.radians(slope_deg)) * (x * np.cos(a) + y * np.sin(a))


def test_flat_ground_scores_one_everywhere():
    assert (traversability(np.full((6, 7), 12.5), 0.5) == 1.0).all()


def test_a_tilted_plane_scores_by_the_weighted_formula():
    # Slope 15° of 30: 0.5. Step over a 3-cell window: 2 · 0.1 · tan 15° = 0.0536 m of 0.3: 0.821. Rough: 1.
    z = _plane((9, 9), 0.1, 15.0)
    expected = 0.5 * 0.5 + 0.25 * (1 - 0.2 * np.tan(np.radians(15)) / 0.3) + 0.25 * 1.0
    np.testing.assert_allclose(traversability(z, 0.1)[1:-1, 1:-1], expected, rtol=1e-7)


@pytest.mark.parametrize("azimuth_deg", [0.0, 90.0, 135.0])
def test_slope_comes_from_the_fitted_plane_in_any_direction(azimuth_deg):
    slope, _, roughness = terrain_measures(_plane((8, 8), 0.5, 20.0, azimuth_deg), 0.5, 5)
    np.testing.assert_allclose(slope, 20.0, rtol=1e-7)  # edge windows too: fewer cells, same plane
    np.testing.assert_allclose(roughness, 0.0, atol=1e-6)


def test_a_slope_steeper_than_critical_scores_zero():
    z = _plane((8, 8), 1.0, 35.0)
    config = TraversabilityConfig(max_step_m=10.0)  # only the slope is critical here
    assert (traversability(z, 1.0, config) == 0.0).all()


def test_a_step_higher_than_critical_blocks_the_cells_beside_it():
    z = np.zeros((10, 10))
    z[:, 5:] = 0.5  # a 0.5 m wall face, against a 0.3 m critical step
    score = traversability(z, 0.5)
    assert (score[:, 4:6] == 0).all()
    assert (score[:, :3] == 1).all() and (score[:, 7:] == 1).all()


def test_a_low_kerb_only_lowers_the_score():
    z = np.zeros((10, 10))
    z[:, 5:] = 0.15
    score = traversability(z, 0.5)
    assert (0 < score[:, 4:6]).all() and (score[:, 4:6] < 1).all()


def test_rough_ground_scores_zero_and_its_roughness_is_the_residual_to_the_plane():
    z = np.where(np.indices((9, 9)).sum(axis=0) % 2 == 0, 0.15, -0.15)  # a checkerboard of ±0.15 m
    _, _, roughness = terrain_measures(z, 1.0)
    assert roughness[1:-1, 1:-1] == pytest.approx(np.sqrt(0.15**2 - (0.15 / 9) ** 2), rel=1e-9)
    assert (traversability(z, 1.0, TraversabilityConfig(max_step_m=1.0))[1:-1, 1:-1] == 0).all()


def test_known_measurement_noise_is_not_counted_as_roughness():
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 0.05, (60, 60))
    _, _, raw = terrain_measures(z, 1.0)
    _, _, corrected = terrain_measures(z, 1.0, variance=np.full(z.shape, 0.05**2))
    assert np.median(raw) > 0.03 and np.median(corrected) < 0.3 * np.median(raw)


def test_scores_are_in_the_unit_interval_and_nan_where_unknown():
    rng = np.random.default_rng(1)
    z = np.cumsum(rng.normal(0, 0.1, (40, 40)), axis=1)
    z[10:14, 10:14] = np.nan
    score = traversability(z, 0.5)
    known = np.isfinite(score)
    assert ((score[known] >= 0) & (score[known] <= 1)).all()
    assert np.isnan(score[10:14, 10:14]).all() and known.sum() == 40 * 40 - 16


def test_a_window_too_sparse_for_a_plane_is_unknown():
    z = np.full((5, 5), np.nan)
    z[2, 1:4] = 0.0  # three cells in a row: no plane
    assert np.isnan(traversability(z, 1.0)).all()


def test_object_cells_score_zero_even_where_the_ground_is_unknown():
    z = np.zeros((5, 5))
    z[0, 0] = np.nan
    objects = np.zeros((5, 5), dtype=bool)
    objects[2, 2] = objects[0, 0] = True
    score = traversability(z, 1.0, object_mask=objects)
    assert score[2, 2] == 0 and score[0, 0] == 0 and score[4, 4] == 1


def test_the_config_refuses_impossible_windows_and_weights():
    with pytest.raises(ValidationError, match="odd"):
        TraversabilityConfig(window_cells=4)
    with pytest.raises(ValidationError, match="weight"):
        TraversabilityConfig(slope_weight=0, step_weight=0, roughness_weight=0)
    with pytest.raises(ValueError, match="object_mask"):
        traversability(np.zeros((3, 3)), 1.0, object_mask=np.zeros((2, 2), dtype=bool))


def test_a_strip_no_sensor_saw_is_unknown_not_flat_ground():
    # The parking lot's true ground with a 12 m strip cut out: before the fill distance, the TIN bridged it
    # with a plane and the strip scored as free ground.
    scan = ParkingLot().simulate(noise_sigma_m=0.03, density_per_m2=20, seed=1)
    x = scan.xyz_m[:, 0]
    middle = 0.5 * (x.min() + x.max())
    kept = scan.is_ground & (np.abs(x - middle) > 6)
    dem = build_dem(scan.xyz_m[kept], 0.5, np.full(kept.sum(), 0.03**2))
    score = traversability(dem.elevation, 0.5, variance=dem.variance)
    centres, _ = dem.grid.centres()
    strip = np.abs(centres - middle) < 6 - 2.0  # more than 3 cells from any cell that holds data
    assert np.isnan(score[:, strip]).all() and not dem.filled[:, strip].any()
    sides = np.abs(centres - middle) > 6.5
    assert np.isfinite(score[2:-2][:, sides]).all()  # the holes under the cars and between points: filled


# --- the simulated parking lot -------------------------------------------------------------------


def _object_cells(dem, xyz_m, height_m=0.3):
    """Cells where one of `xyz_m` stands more than height_m above the DEM: the object mask."""
    rows, cols, inside = dem.grid.cell_of(xyz_m[:, 0], xyz_m[:, 1])
    rows, cols, z = rows[inside], cols[inside], xyz_m[inside, 2]
    above = z - dem.elevation[rows, cols] > height_m
    mask = np.zeros(dem.grid.shape, dtype=bool)
    mask[rows[above], cols[above]] = True
    return mask


def _score_lot(scan, ground, resolution_m, config=DEMConfig(), sigma=0.03):
    dem = build_dem(scan.xyz_m[ground], resolution_m, np.full(ground.sum(), sigma**2), config)
    objects = _object_cells(dem, scan.xyz_m[~ground])
    return dem, traversability(dem.elevation, resolution_m, variance=dem.variance, object_mask=objects)


def _check_objects_block_and_the_lot_is_open(dem, score, scan, trail_fraction=0.75):
    """Parked cars and the lamppost: every cell wholly on them, and the one at their centre, scores 0.

    The moving car is seen in one pass in four, so a cell of its trail may
    catch no return from it: there, `trail_fraction` of the cells must score 0.
    The open lot (a cell away from every object) scores ≥ 0.5 almost everywhere.
    """
    x, y = np.meshgrid(*dem.grid.centres())
    res = dem.grid.resolution
    for name, footprint in scan.footprints.items():
        inner = shapely.contains_xy(footprint.buffer(-res / np.sqrt(2)), x, y)  # cells wholly on the object
        blocked = (score[inner] == 0).mean() if inner.any() else 1.0
        if name == "moving_car":
            assert blocked >= trail_fraction, (name, blocked)
            continue
        row, col, _ = dem.grid.cell_of(np.array([footprint.centroid.x]), np.array([footprint.centroid.y]))
        assert score[row[0], col[0]] == 0, name
        assert blocked == 1.0, (name, blocked)
    objects = shapely.union_all(list(scan.footprints.values()))
    open_ground = ~shapely.contains_xy(objects.buffer(res), x, y)
    assert (score[open_ground] >= 0.5).mean() >= 0.99  # the gentle lot; the kerb lowers its row a little
    return open_ground


def test_objects_from_true_ground_are_non_traversable_in_a_lidar_scan():
    scan = ParkingLot().simulate(noise_sigma_m=0.03, density_per_m2=20, seed=1)
    dem, score = _score_lot(scan, scan.is_ground, 0.5)
    open_ground = _check_objects_block_and_the_lot_is_open(dem, score, scan)
    assert np.nanmean(score[open_ground]) > 0.85  # measured 0.91
    x, y = np.meshgrid(*dem.grid.centres())
    between_cars = shapely.contains_xy(shapely.box(16.0, 19.0, 17.0, 21.0), x, y)  # the 1.2 m gap
    assert (score[between_cars] > 0.5).all()


def test_objects_from_true_ground_are_non_traversable_in_a_radar_scan():
    scan = ParkingLot().simulate(noise_sigma_m=0.3, outlier_fraction=0.05, density_per_m2=10, seed=1)
    kept = scan.classification != 1  # objects removed with the truth, ghosts kept
    config = DEMConfig(outlier_gate_sigmas=3.0, smoothing_sigma_cells=1.0)
    dem, score = _score_lot(scan, kept, 1.0, config, sigma=0.3)
    objects = _object_cells(dem, scan.xyz_m[scan.classification == 1])
    score = np.where(objects, 0.0, score)  # the object mask from the objects alone: ghosts are no obstacle
    _check_objects_block_and_the_lot_is_open(dem, score, scan, trail_fraction=1.0)


def test_objects_from_smrf_ground_are_non_traversable_in_a_lidar_scan():
    from mapping.terrain.ground import smrf_ground

    scan = ParkingLot().simulate(noise_sigma_m=0.03, density_per_m2=20, seed=1)
    dem, score = _score_lot(scan, smrf_ground(scan.xyz_m), 0.5)
    _check_objects_block_and_the_lot_is_open(dem, score, scan)


# Radar through the whole pipeline (filters, noise-adapted SMRF, DEM): tests/test_terrain_pipeline.py.
