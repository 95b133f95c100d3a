"""mapping.terrain.dem: inverse-variance fusion, TIN hole filling, Gaussian smoothing, and the parking-lot accuracy."""

import numpy as np
import pytest
import shapely
from pydantic import ValidationError
from scipy.interpolate import griddata

from mapping.sim import ParkingLot
from mapping.terrain.dem import DEMConfig, Grid, GridSizeError, build_dem, fill_holes, gaussian_kernel, within_cells

NO_FILL = DEMConfig(fill_holes=False)
# The whole TIN, for the tests of the interpolant itself; the default stops 3 cells from data.
FILL_ALL = DEMConfig(max_fill_distance_cells=None)


def _cells(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """x and y of every cell centre, as (ny, nx) arrays."""
    x, y = grid.centres()
    return np.meshgrid(x, y)


def _one_point_per_cell(grid: Grid, z_of, keep: np.ndarray | None = None) -> np.ndarray:
    """Points at the cell centres (where `keep`), z = z_of(x, y)."""
    x, y = _cells(grid)
    keep = np.ones(grid.shape, dtype=bool) if keep is None else keep
    return np.column_stack([x[keep], y[keep], z_of(x[keep], y[keep])])


# --- the grid ------------------------------------------------------------------------------------


def test_row_zero_is_the_north_edge_and_column_zero_the_west_edge():
    grid = Grid(x0=10.0, y0=50.0, resolution=2.0, nx=3, ny=4)
    rows, cols, inside = grid.cell_of(np.array([10.5, 15.9, 13.0, 9.0]), np.array([49.5, 42.1, 46.0, 45.0]))
    assert rows[:3].tolist() == [0, 3, 2] and cols[:3].tolist() == [0, 2, 1]
    assert inside.tolist() == [True, True, True, False] and rows[3] == cols[3] == -1
    x, y = grid.centres()
    assert x.tolist() == [11.0, 13.0, 15.0] and y.tolist() == [49.0, 47.0, 45.0, 43.0]


def test_the_grid_covers_every_point_on_multiples_of_the_resolution():
    xyz = np.array([[0.3, 0.2, 0.0], [9.7, 4.0, 0.0], [5.0, 0.0, 0.0]])
    dem = build_dem(xyz, 0.5, config=NO_FILL)
    assert (dem.grid.x0, dem.grid.y0, dem.grid.nx, dem.grid.ny) == (0.0, 4.0, 20, 9)
    assert dem.count.sum() == 3 and dem.count[0, 19] == 1  # (9.7, 4.0): the north-east cell


# --- fusion ---------------------------------------------------------------------------------------


def test_two_points_fuse_by_inverse_variance():
    # The Kalman update of a static height: z = (1/1 + 2/4) / (1/1 + 1/4) = 1.2, variance 1 / 1.25 = 0.8.
    xyz = np.array([[0.2, 0.2, 1.0], [0.3, 0.4, 2.0]])
    dem = build_dem(xyz, 1.0, variance_m2=np.array([1.0, 4.0]), config=NO_FILL)
    assert dem.elevation.shape == (1, 1)
    assert dem.elevation[0, 0] == pytest.approx(1.2)
    assert dem.variance[0, 0] == pytest.approx(0.8)
    assert dem.count[0, 0] == 2 and not dem.filled[0, 0]


def test_equal_variances_give_the_papers_grid_average_and_missing_ones_the_default():
    xyz = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, 2.0], [0.5, 0.5, 6.0]])
    dem = build_dem(xyz, 1.0, config=DEMConfig(default_variance_m2=0.09, fill_holes=False))
    assert dem.elevation[0, 0] == pytest.approx(3.0)
    assert dem.variance[0, 0] == pytest.approx(0.09 / 3)
    nan_variance = build_dem(xyz, 1.0, np.array([np.nan, np.nan, np.nan]), DEMConfig(default_variance_m2=0.09))
    assert nan_variance.variance[0, 0] == pytest.approx(0.03)


def test_empty_cells_are_nan_with_zero_count_when_not_filled():
    xyz = np.array([[0.5, 0.5, 1.0], [2.5, 0.5, 3.0]])
    dem = build_dem(xyz, 1.0, config=NO_FILL)
    assert np.isnan(dem.elevation[0, 1]) and np.isnan(dem.variance[0, 1])
    assert dem.count.tolist() == [[1, 0, 1]] and not dem.filled.any()


def test_points_outside_a_given_grid_are_ignored():
    grid = Grid(0.0, 2.0, 1.0, 2, 2)
    xyz = np.array([[0.5, 1.5, 1.0], [5.0, 5.0, 100.0]])
    dem = build_dem(xyz, 1.0, config=NO_FILL, grid=grid)
    assert dem.count.sum() == 1 and dem.elevation[0, 0] == 1.0


# --- hole filling ----------------------------------------------------------------------------------


def _plane(x, y):
    return 3.0 + 0.2 * x - 0.1 * y


def _holey_grid(n: int = 80, seed: int = 1) -> tuple[Grid, np.ndarray]:
    """Random single-cell holes, a block, a long strip, a gap along the north border, an empty west edge."""
    rng = np.random.default_rng(seed)
    keep = rng.random((n, n)) > 0.15
    keep[20:35, 30:55] = False
    keep[60, 5:70] = False
    keep[0, 40:47] = False
    keep[:, :3] = False
    return Grid(0.0, float(n), 1.0, n, n), keep


def test_tin_fill_is_exact_on_a_plane():
    grid, keep = _holey_grid()
    dem = build_dem(_one_point_per_cell(grid, _plane, keep), 1.0, config=FILL_ALL, grid=grid)
    x, y = _cells(grid)
    assert dem.filled.sum() > 1000
    np.testing.assert_allclose(dem.elevation[dem.filled], _plane(x, y)[dem.filled], atol=1e-9)
    assert (dem.filled == (~keep & np.isfinite(dem.elevation))).all()
    assert (dem.count[dem.filled] == 0).all()


def test_tin_fill_covers_the_same_cells_as_scipy_griddata():
    grid, keep = _holey_grid(seed=2)
    xyz = _one_point_per_cell(grid, _plane, keep)
    dem = build_dem(xyz, 1.0, config=FILL_ALL, grid=grid)
    x, y = _cells(grid)
    reference = griddata(xyz[:, :2], xyz[:, 2], (x, y), method="linear")
    assert (np.isfinite(dem.elevation) == np.isfinite(reference)).all()
    np.testing.assert_allclose(dem.elevation, reference, atol=1e-9)


def test_cells_outside_the_convex_hull_of_the_data_stay_nan():
    grid, keep = _holey_grid()
    dem = build_dem(_one_point_per_cell(grid, _plane, keep), 1.0, config=FILL_ALL, grid=grid)
    assert np.isnan(dem.elevation[:, :3]).all() and not dem.filled[:, :3].any()
    assert dem.filled[0, 40:47].all()  # the border gap lies on the hull's edge: inside


def test_max_fill_distance_leaves_far_cells_unfilled():
    grid, keep = _holey_grid()
    xyz = _one_point_per_cell(grid, _plane, keep)
    dem = build_dem(xyz, 1.0, config=DEMConfig(max_fill_distance_m=2.0), grid=grid)
    assert np.isnan(dem.elevation[27, 42])  # the middle of the 15 × 25 block is 7 cells from data
    assert dem.filled[21, 31] and dem.filled[60, 30]  # a block corner, and the one-cell strip


def _gap_grid(resolution: float) -> tuple[Grid, np.ndarray, np.ndarray, np.ndarray]:
    """A 60 × 60 cell field of data with scattered one-cell holes and an empty band of columns 20–39.

    Returns the grid, the observed mask, the band, and each cell's distance in cells from the band's edge
    (columns 19 and 40 are whole, so that distance is the distance to the nearest data).
    """
    n = 60
    keep = np.random.default_rng(3).random((n, n)) > 0.1
    keep[:, [0, 19, 40, -1]] = keep[[0, -1], :] = True  # whole edges: every hole lies inside the data's hull
    band = np.zeros((n, n), dtype=bool)
    band[:, 20:40] = True
    keep &= ~band
    cols = np.arange(n)[None, :].repeat(n, axis=0)
    distance = np.where(band, np.minimum(cols - 19, 40 - cols), 0)
    return Grid(0.0, n * resolution, resolution, n, n), keep, band, distance


@pytest.mark.parametrize("resolution_m", [1.0, 0.25])
def test_by_default_a_wide_gap_stays_unknown_beyond_three_cells_and_small_holes_are_filled(resolution_m):
    grid, keep, band, distance = _gap_grid(resolution_m)
    dem = build_dem(_one_point_per_cell(grid, _plane, keep), resolution_m, grid=grid)
    far, near = band & (distance > 3), band & (distance <= 3)
    assert far.sum() == 60 * 14
    assert np.isnan(dem.elevation[far]).all() and np.isnan(dem.variance[far]).all() and not dem.filled[far].any()
    assert dem.filled[near].all()  # the band's edges: within 3 cells of data, whatever the cell size
    holes = ~keep & ~band
    assert holes.sum() > 100 and dem.filled[holes].all()
    x, y = _cells(grid)
    np.testing.assert_allclose(dem.elevation[holes], _plane(x, y)[holes], atol=1e-9)


@pytest.mark.parametrize("radius_cells", [0.5, 1.0, 2.5, 3.0, 16.0, 17.5])
def test_the_fill_distance_is_the_euclidean_distance_between_cell_centres(radius_cells):
    from scipy import ndimage

    observed = np.random.default_rng(7).random((120, 90)) > 0.7
    observed[20:80, 10:70] = False
    expected = ndimage.distance_transform_edt(~observed) <= radius_cells
    assert np.array_equal(within_cells(observed, radius_cells), expected)


def test_max_fill_distance_m_overrides_the_cell_count():
    grid, keep, band, distance = _gap_grid(0.5)
    xyz = _one_point_per_cell(grid, _plane, keep)
    metres = build_dem(xyz, 0.5, config=DEMConfig(max_fill_distance_m=4.0), grid=grid)  # 8 cells
    assert metres.filled[band & (distance <= 8)].all() and np.isnan(metres.elevation[band & (distance > 8)]).all()
    unlimited = build_dem(xyz, 0.5, config=FILL_ALL, grid=grid)
    assert unlimited.filled[band].all()


def test_a_hole_between_two_cells_takes_their_mean_and_half_their_variance():
    elevation = np.array([[1.0, np.nan, 3.0]])
    variance = np.array([[0.2, np.nan, 0.2]])
    filled = fill_holes(elevation, variance, np.isfinite(elevation))
    assert filled.tolist() == [[False, True, False]]
    assert elevation[0, 1] == pytest.approx(2.0)
    assert variance[0, 1] == pytest.approx(0.1)  # Σ bᵢ² σᵢ² with b = ½, ½


# --- smoothing --------------------------------------------------------------------------------------


def test_gaussian_smoothing_reduces_noise_and_its_variance_as_predicted():
    rng = np.random.default_rng(0)
    grid = Grid(0.0, 60.0, 1.0, 60, 60)
    xyz = _one_point_per_cell(grid, _plane)
    xyz[:, 2] += rng.normal(0, 0.1, len(xyz))
    variance = np.full(len(xyz), 0.01)
    raw = build_dem(xyz, 1.0, variance, grid=grid)
    smooth = build_dem(xyz, 1.0, variance, DEMConfig(smoothing_sigma_cells=1.5), grid=grid)
    x, y = _cells(grid)
    inner = np.s_[8:-8, 8:-8]
    error_raw = np.sqrt(np.mean((raw.elevation - _plane(x, y))[inner] ** 2))
    error_smooth = np.sqrt(np.mean((smooth.elevation - _plane(x, y))[inner] ** 2))
    assert error_smooth < error_raw / 3
    predicted = 0.01 * (gaussian_kernel(1.5) ** 2).sum() ** 2  # Σg²w / (Σgw)² on a uniform field
    np.testing.assert_allclose(smooth.variance[inner], predicted, rtol=1e-9)
    assert error_smooth == pytest.approx(np.sqrt(predicted), rel=0.25)


def test_smoothing_is_a_normalised_convolution_so_empty_cells_do_not_spread():
    xyz = np.array([[0.5, 0.5, 1.0], [1.5, 0.5, 1.0], [3.5, 0.5, 1.0]])
    dem = build_dem(xyz, 1.0, config=DEMConfig(smoothing_sigma_cells=2.0, fill_holes=False))
    np.testing.assert_allclose(dem.elevation[0, [0, 1, 3]], 1.0)  # a constant stays constant beside a hole
    assert np.isnan(dem.elevation[0, 2])


def test_smoothing_weights_cells_by_their_information():
    xyz = np.array([[0.5, 0.5, 0.0], [1.5, 0.5, 1.0]])
    dem = build_dem(xyz, 1.0, np.array([1.0, 1e-6]), DEMConfig(smoothing_sigma_cells=1.0, fill_holes=False))
    assert dem.elevation[0, 0] > 0.99  # the precise neighbour outweighs the vague cell


# --- the robust gate ---------------------------------------------------------------------------------


def test_the_robust_gate_drops_a_ghost_before_fusion():
    z = np.array([0.02, -0.01, 0.0, 0.03, -0.02, 0.01, 0.0, -0.03, 4.0])
    xyz = np.column_stack([np.full(9, 0.5), np.full(9, 0.5), z])
    plain = build_dem(xyz, 1.0, np.full(9, 0.0004))
    gated = build_dem(xyz, 1.0, np.full(9, 0.0004), DEMConfig(outlier_gate_sigmas=3.0))
    assert plain.elevation[0, 0] == pytest.approx(z.mean())
    assert gated.elevation[0, 0] == pytest.approx(z[:-1].mean()) and gated.count[0, 0] == 8


def test_the_robust_gate_keeps_a_cell_of_two_disagreeing_points():
    xyz = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 1.0]])
    gated = build_dem(xyz, 1.0, np.full(2, 0.0004), DEMConfig(outlier_gate_sigmas=3.0))
    assert gated.count[0, 0] == 2 and gated.elevation[0, 0] == pytest.approx(0.5)


# --- bad input ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("xyz", "kwargs", "message"),
    [
        (np.zeros((3, 2)), {}, "N×3"),
        (np.array([[0.0, 0.0, np.nan]]), {}, "NaN"),
        (np.zeros((2, 3)), {"resolution_m": 0.0}, "resolution_m"),
        (np.zeros((2, 3)), {"variance_m2": np.array([0.1, 0.0])}, "positive"),
        (np.zeros((2, 3)), {"variance_m2": np.array([0.1])}, "one value per point"),
        (np.zeros((2, 3)), {"grid": Grid(0, 1, 2.0, 1, 1)}, "disagrees"),
        (np.array([[0.0, 0.0, 0.0], [1e6, 1e6, 0.0]]), {"resolution_m": 0.01}, "more than the limit"),
    ],
)
def test_bad_input_is_refused_with_a_named_reason(xyz, kwargs, message):
    kwargs = {"resolution_m": 1.0, **kwargs}
    with pytest.raises(ValueError, match=message):
        build_dem(xyz, **kwargs)


def test_a_grid_too_large_names_its_cell_count_and_the_finest_resolution_that_fits():
    xyz = np.array([[0.0, 0.0, 0.0], [2000.0, 1500.0, 0.0]])
    with pytest.raises(GridSizeError) as refused:
        build_dem(xyz, 0.01)
    message = str(refused.value)
    assert "30,000,350,001 cells" in message and "100,000,000" in message  # (150,001 × 200,001) cells
    finest = float(message.rsplit("fits is ", 1)[1].removesuffix(" m"))
    assert finest == 0.18  # 92.6 M cells; at 0.17 m there would be 103.8 M
    assert Grid.covering(xyz[:, 0], xyz[:, 1], finest).shape == (8335, 11112)  # y = 0 lies on a row's top edge
    with pytest.raises(GridSizeError):
        Grid.covering(xyz[:, 0], xyz[:, 1], 0.17)
    with pytest.raises(GridSizeError, match="336 cells .* limit of 100 "):  # the limit is the config's
        build_dem(xyz, 100.0, config=DEMConfig(max_cells=100))


def test_the_config_refuses_impossible_values():
    with pytest.raises(ValidationError, match="smoothing_sigma_cells"):
        DEMConfig(smoothing_sigma_cells=-1)
    with pytest.raises(ValidationError, match="default_variance_m2"):
        DEMConfig(default_variance_m2=0)
    with pytest.raises(ValidationError, match="extra"):
        DEMConfig(smoothing=1)


# --- accuracy on the simulated parking lot (the targets) --------------------------------------


def _dem_errors(dem, scan) -> tuple[float, float, float]:
    """RMSE against the true ground on open cells (a cell away from every object) and under the objects,
    and the fraction of open cells the DEM covers."""
    x, y = _cells(dem.grid)
    objects = shapely.union_all(list(scan.footprints.values()))
    open_ground = ~shapely.contains_xy(objects.buffer(dem.grid.resolution), x, y)
    under = shapely.contains_xy(objects, x, y)
    error = dem.elevation - scan.height(x, y)
    coverage = float(np.isfinite(error[open_ground]).mean())
    return float(np.sqrt(np.nanmean(error[open_ground] ** 2))), float(np.sqrt(np.nanmean(error[under] ** 2))), coverage


def test_lidar_dem_from_true_ground_is_within_15_cm():
    scan = ParkingLot().simulate(noise_sigma_m=0.03, density_per_m2=20, seed=1)
    ground = scan.is_ground
    dem = build_dem(scan.xyz_m[ground], 0.5, np.full(ground.sum(), 0.03**2))
    rmse, under, coverage = _dem_errors(dem, scan)
    assert coverage == 1.0
    assert rmse <= 0.15, rmse  # measured 0.015
    assert under <= 0.15, under  # the objects are gone: the filled ground beneath them is the ground


@pytest.mark.parametrize("resolution_m", [1.0, 0.5])
def test_radar_dem_with_five_percent_outliers_is_within_half_a_metre(resolution_m):
    # Objects removed with the truth, outliers kept: that is the DEM's robust step's job.
    scan = ParkingLot().simulate(noise_sigma_m=0.3, outlier_fraction=0.05, density_per_m2=10, seed=1)
    kept = scan.classification != 1
    config = DEMConfig(outlier_gate_sigmas=3.0, smoothing_sigma_cells=1.0 / resolution_m)
    dem = build_dem(scan.xyz_m[kept], resolution_m, np.full(kept.sum(), 0.3**2), config)
    rmse, _, coverage = _dem_errors(dem, scan)
    assert coverage == 1.0
    assert rmse <= 0.5, rmse  # measured 0.033 at 1 m, 0.048 at 0.5 m; the plain grid average: 0.23 and 0.49


def test_the_papers_gaussian_smoothing_beats_its_grid_average_on_radar():
    scan = ParkingLot().simulate(noise_sigma_m=0.3, outlier_fraction=0.05, density_per_m2=10, seed=1)
    kept = scan.classification != 1
    variance = np.full(kept.sum(), 0.3**2)
    average = build_dem(scan.xyz_m[kept], 0.5, variance)
    smoothed = build_dem(scan.xyz_m[kept], 0.5, variance, DEMConfig(smoothing_sigma_cells=2.0))
    assert _dem_errors(smoothed, scan)[0] < _dem_errors(average, scan)[0] / 4  # measured 0.064 against 0.49


def test_lidar_dem_from_smrf_ground_is_within_15_cm():
    from mapping.terrain.ground import smrf_ground

    scan = ParkingLot().simulate(noise_sigma_m=0.03, density_per_m2=20, seed=1)
    ground = smrf_ground(scan.xyz_m)
    dem = build_dem(scan.xyz_m[ground], 0.5, np.full(ground.sum(), 0.03**2))
    rmse, under, coverage = _dem_errors(dem, scan)
    assert coverage == 1.0
    assert rmse <= 0.15, rmse  # measured 0.015
    # SMRF's 0.5 m threshold keeps car-side returns up to 0.5 m as ground: 0.12 m RMSE beneath the objects.
    assert under <= 0.15, under


# Radar through the whole pipeline (filters, noise-adapted SMRF): tests/test_terrain_pipeline.py.


def test_chunked_fusion_and_cell_ids_are_the_whole_cloud_arithmetic_exactly(monkeypatch):
    import mapping.terrain.dem as dem_module

    monkeypatch.setattr(dem_module, "_CHUNK_POINTS", 777)  # many chunks, one ragged
    rng = np.random.default_rng(5)
    n = 10_000
    xyz = np.c_[rng.random(n) * 40 - 3, rng.random(n) * 30 + 2, rng.normal(100, 3, n)]
    grid = dem_module.Grid.covering(xyz[:, 0] + 5, xyz[:, 1], 0.5)  # some points fall outside
    rows, cols, inside = grid.cell_of(xyz[:, 0], xyz[:, 1])
    cell, flat_inside = grid.flat_cell_of(xyz[:, 0], xyz[:, 1])
    assert np.array_equal(flat_inside, inside) and not inside.all()
    assert np.array_equal(cell[inside], (rows * grid.nx + cols)[inside])
    cell, z, variance = cell[inside], xyz[inside, 2], rng.random(inside.sum()) * 0.01 + 1e-4
    elevation, fused, count = dem_module.fuse_cells(cell, z, variance, grid.nx * grid.ny)
    weight = 1.0 / variance
    information = np.bincount(cell, weights=weight, minlength=grid.nx * grid.ny)
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = np.bincount(cell, weights=weight * z, minlength=grid.nx * grid.ny) / information
        expected_variance = np.where(count > 0, 1.0 / information, np.nan)
    assert np.array_equal(elevation, expected, equal_nan=True)  # bit for bit, not approximately
    assert np.array_equal(fused, expected_variance, equal_nan=True)


def test_build_dem_leaves_the_callers_points_and_variances_alone():
    rng = np.random.default_rng(6)
    xyz = np.c_[rng.random((2000, 2)) * 20, rng.normal(50, 1, 2000)]
    variance = rng.random(2000) * 0.01 + 1e-4
    xyz_before, variance_before = xyz.copy(), variance.copy()
    build_dem(xyz, 1.0, variance)
    assert np.array_equal(xyz, xyz_before) and np.array_equal(variance, variance_before)
