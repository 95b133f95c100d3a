"""mapping.filters: the radar paper's gates and the clean-up filters, each returning a keep mask."""

import inspect
from pathlib import Path

import numpy as np
import pytest

from mapping import filters as F
from mapping.cloud import PointCloud

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
LIDAR = DATA / "lidar"
needs_data = pytest.mark.skipif(not LIDAR.is_dir(), reason=f"real-data tests need {LIDAR} (not downloaded by tests)")


def _at_angle(range_m: float, degrees: float, towards: str = "z") -> np.ndarray:
    """A point `range_m` from the sensor, `degrees` off the boresight (+y), tilted towards +x or +z."""
    a = np.radians(degrees)
    side = np.array([1.0, 0, 0]) if towards == "x" else np.array([0, 0, 1.0])
    return range_m * (np.cos(a) * np.array([0, 1.0, 0]) + np.sin(a) * side)


def _mask_from_indices(indices, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[np.asarray(indices, dtype=np.int64)] = True
    return mask


def _o3d_cloud(xyz: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))


# --------------------------------------------------------------------------- sensor gates


def test_minimum_range_gate_drops_returns_closer_than_half_a_metre():
    points = np.array([[0, 0.3, 0], [0, 0.49, 0], [0, 0.5, 0], [0, 0.7, 0], [0, 5.0, 0]])
    assert F.sensor_gates(points, altitude_agl_m=10.0).tolist() == [False, False, True, True, True]


def test_maximum_range_gate_is_one_and_a_half_times_the_altitude():
    points = np.array([[0, 14.9, 0], [0, 15.0, 0], [0, 15.1, 0]])
    assert F.sensor_gates(points, 10.0).tolist() == [True, True, False]
    # One altitude per point: the points come from frames flown at 10 m, 20 m and 5 m.
    assert F.sensor_gates(points, np.array([10.0, 20.0, 5.0])).tolist() == [True, True, False]
    # Altitude unknown: the maximum-range gate is skipped, the others still apply.
    assert F.sensor_gates(np.array([[0, 500.0, 0], [0, 0.2, 0]]), None).tolist() == [True, False]


@pytest.mark.parametrize("towards", ["x", "z"])
def test_cone_gate_keeps_points_within_25_degrees_of_the_boresight(towards):
    angles = [0, 20, 24.9, 25.1, 30, 90, 180]
    points = np.array([_at_angle(5.0, a, towards) for a in angles])
    assert F.sensor_gates(points, 10.0).tolist() == [True, True, True, False, False, False, False]


def test_cone_gate_follows_a_configured_principal_axis():
    down = F.SensorGateConfig(principal_axis=(0, 0, -2), cone_half_angle_deg=10)  # not unit length: normalised
    points = np.array([[0, 0, -5.0], [0, 0, 5.0], [0, 5.0, 0], [0.5, 0, -5.0], [1.5, 0, -5.0]])
    assert F.sensor_gates(points, 10.0, down).tolist() == [True, False, False, True, False]


def test_gates_refuse_bad_altitudes_and_axes():
    points = np.array([[0, 1.0, 0], [0, 2.0, 0]])
    with pytest.raises(ValueError, match="one value per point"):
        F.sensor_gates(points, np.array([1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="negative"):
        F.sensor_gates(points, -1.0)
    with pytest.raises(ValueError, match="principal_axis"):
        F.SensorGateConfig(principal_axis=(0, 0, 0))
    with pytest.raises(ValueError, match="N×3"):
        F.sensor_gates(np.zeros((4, 2)), 1.0)


# --------------------------------------------------------------------------- DBSCAN


def test_dbscan_separates_two_clusters_and_drops_isolated_noise():
    grid = np.stack(np.meshgrid(np.arange(6), np.arange(6), indexing="ij"), -1).reshape(-1, 2) * 0.1
    left = np.c_[grid, np.zeros(len(grid))]
    right = left + [5.0, 0, 0]
    isolated = np.array([[2.5, 0, 0], [0, 3.0, 0], [10, 10, 10]])
    labels = F.dbscan_labels(np.r_[left, right, isolated], eps=0.15, min_points=4)
    assert len(set(labels[:36])) == 1 and len(set(labels[36:72])) == 1
    assert labels[0] >= 0 and labels[36] >= 0 and labels[0] != labels[36]
    assert labels[72:].tolist() == [-1, -1, -1]
    keep = F.dbscan_noise_mask(np.r_[left, right, isolated], eps=0.15, min_points=4)
    assert keep.tolist() == [True] * 72 + [False] * 3


# --------------------------------------------------------------------------- statistical outliers


def _plane_with_clump_and_stray():
    """A 20 × 20 grid at 1 m (2 cm noise), a duplicated return clumped within 1 mm, one point 6 m up."""
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    plane = np.c_[grid, rng.normal(0, 0.02, len(grid))]
    clump = np.array([10.5, 10.5, 0]) + rng.normal(0, 0.001, (9, 3))
    stray = np.array([[10, 10, 6.0]])
    return np.r_[plane, clump, stray]


def test_two_sided_form_also_drops_a_tight_clump_which_the_one_sided_keeps():
    xyz = _plane_with_clump_and_stray()
    clump, stray = np.arange(400, 409), 409
    one_sided = F.statistical_outliers(xyz, k=8, std_ratio=2.0)
    two_sided = F.statistical_outliers_two_sided(xyz, k=8, a=2.0)
    assert np.flatnonzero(~one_sided).tolist() == [stray]
    assert np.flatnonzero(~two_sided).tolist() == [*clump, stray]


def test_one_sided_form_keeps_the_set_open3d_keeps_with_nb_neighbors_k_plus_one():
    # Open3D counts the point itself among its nb_neighbors; PDAL and this module do not.
    rng = np.random.default_rng(1)
    xyz = np.r_[rng.normal(0, 1, (3000, 3)), rng.uniform(-10, 10, (60, 3))]
    cloud = _o3d_cloud(xyz)
    for k, ratio in [(1, 1.0), (4, 2.0), (8, 2.0), (20, 0.5)]:
        _, kept = cloud.remove_statistical_outlier(nb_neighbors=k + 1, std_ratio=ratio)
        mine = F.statistical_outliers(xyz, k, ratio)
        assert np.array_equal(mine, _mask_from_indices(kept, len(xyz))), (k, ratio)
        assert 0 < (~mine).sum() < len(xyz) // 2


def test_open3d_drops_points_whose_neighbours_all_coincide_with_them_and_the_one_sided_form_keeps_them():
    rng = np.random.default_rng(2)
    xyz = np.r_[rng.normal(0, 1, (200, 3)), np.repeat([[0.0, 0.0, 0.0]], 4, axis=0)]  # one return, four times
    _, kept = _o3d_cloud(xyz).remove_statistical_outlier(nb_neighbors=4, std_ratio=2.0)
    o3d_mask = _mask_from_indices(kept, len(xyz))
    mine = F.statistical_outliers(xyz, k=3, std_ratio=2.0)
    assert not o3d_mask[200:].any() and mine[200:].all()
    # Open3D counts those zeros in μ's denominator but leaves their (d − μ)² out of σ, so its
    # threshold moves a little too and the rest of the kept set may differ by a point or two.
    assert (mine[:200] != o3d_mask[:200]).sum() <= 2


def test_a_perfectly_regular_grid_survives_the_statistical_filters():
    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 3)
    # With k = 1 every d_i is the grid step, so σ = 0 and μ + aσ = d_i: a strict "<" would drop every point.
    assert F.statistical_outliers(grid, k=1).all()
    assert F.statistical_outliers_two_sided(grid, k=1).all()


# --------------------------------------------------------------------------- radius outliers


def test_radius_outliers_count_other_points_within_the_radius():
    xyz = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [10, 0, 0], [10.5, 0, 0], [20, 0, 0]], dtype=float)
    assert F.radius_outliers(xyz, radius=0.6, min_neighbours=1).tolist() == [True] * 5 + [False]
    assert F.radius_outliers(xyz, radius=0.6, min_neighbours=2).tolist() == [True] + [False] * 5
    assert F.radius_outliers(xyz, radius=0.8, min_neighbours=2).tolist() == [True] * 3 + [False] * 3


def test_radius_outliers_keep_the_set_open3d_keeps():
    rng = np.random.default_rng(4)
    xyz = np.r_[rng.normal(0, 1, (3000, 3)), rng.uniform(-10, 10, (60, 3))]
    cloud = _o3d_cloud(xyz)
    for radius, minimum in [(0.2, 1), (0.5, 2), (1.0, 5), (1.0, 20)]:
        _, kept = cloud.remove_radius_outlier(nb_points=minimum, radius=radius)
        mine = F.radius_outliers(xyz, radius, minimum)
        assert np.array_equal(mine, _mask_from_indices(kept, len(xyz))), (radius, minimum)


# --------------------------------------------------------------------------- voxel average


def test_voxel_average_keeps_positions_and_attribute_means_at_utm_magnitudes():
    corner = np.array([500_000.0, 6_500_000.0, 100.0])
    xyz = corner + np.array(
        [[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [0.2, 0.4, 0.1], [1.6, 0.2, 0.3], [1.8, 0.4, 0.1]]  # voxels A, A, A, B, B
    )
    cloud = PointCloud(
        xyz,
        32633,
        attributes={
            "intensity": [10, 20, 60, 5, 7],
            "time": [1e9, 1e9 + 2, 1e9 + 4, 5.0, 7.0],
            "classification": [2, 1, 2, 1, 6],
        },
    )
    # Voxels are anchored at the cloud's minimum corner: A's points share one 1 m voxel, B's the next.
    averaged = F.voxel_average(cloud, voxel_m=1.0)
    assert len(averaged) == 2 and averaged.crs.to_epsg() == 32633 and averaged.origin is None
    assert np.allclose(averaged.xyz - corner, [[0.2, 0.7 / 3, 0.2], [1.7, 0.3, 0.2]], atol=1e-9)
    assert averaged.attributes["intensity"].tolist() == [30.0, 6.0]
    assert averaged.attributes["time"].tolist() == [1e9 + 2, 6.0]
    assert averaged.attributes["classification"].tolist() == [2, 1]  # the majority; a tie goes to the smaller code


def test_voxel_average_of_a_local_cloud_stays_local_and_measures_voxels_in_metres():
    # EPSG:2994 (Oregon Lambert, feet, autzen_trim's CRS): a 1 m voxel is 3.28 ft on a side.
    rng = np.random.default_rng(5)
    origin = [4_000_000.0, 800_000.0, 400.0]
    cloud = PointCloud(rng.uniform(0, 30, (2000, 3)), 2994, origin=origin, attributes={"snr": rng.uniform(0, 1, 2000)})
    averaged = F.voxel_average(cloud, voxel_m=1.0)
    assert averaged.xyz.dtype == np.float32 and np.array_equal(averaged.origin, origin)
    world = cloud.world_xyz
    cells = np.floor((world - world.min(axis=0)) * 0.3048).astype(int)
    _, count = np.unique(cells, axis=0, return_counts=True)
    assert len(averaged) == len(count)
    # Per-voxel means, weighted by their point counts, give back the cloud's means.
    assert np.isclose((averaged.attributes["snr"] * count).sum() / 2000, cloud.attributes["snr"].mean())
    assert np.allclose((averaged.world_xyz * count[:, None]).sum(axis=0) / 2000, world.mean(axis=0), atol=1e-4)


# --------------------------------------------------------------------------- ELM


def test_elm_removes_points_well_below_the_ground_and_keeps_a_real_step():
    grid = np.stack(np.meshgrid(np.arange(0, 20, 0.5), np.arange(0, 20, 0.5)), -1).reshape(-1, 2)
    ground_z = np.where(grid[:, 0] < 5.3, 0.0, 3.0)  # a 3 m step inside the first 10 m cell
    ground = np.c_[grid, ground_z]
    low = np.array([[2.0, 2.0, -8.0], [12.0, 2.0, -5.0], [12.0, 12.0, -20.0], [12.2, 12.2, -12.0]])
    keep = F.elm_low_noise(np.r_[ground, low], cell_m=10.0, threshold_m=1.0)
    assert keep[: len(ground)].all()
    assert not keep[len(ground) :].any()  # -20 below -12 below the ground: removed one after the other


def test_elm_keeps_low_points_within_the_threshold_of_each_other_as_pdal_does():
    ground = np.c_[np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2), np.zeros(100)]
    pair = np.array([[3, 3, -9.0], [4, 4, -8.5]])  # 0.5 m apart: each vouches for the other
    single = np.array([[55.0, 55.0, -30.0]])  # alone in its cell: the top of its cell, never noise
    keep = F.elm_low_noise(np.r_[ground, pair, single])
    assert keep.all()


def _elm_reference(xyz: np.ndarray, cell_m: float, threshold_m: float) -> np.ndarray:
    """ELM as its docstring states it, cell by cell in plain Python: the test's independent reference."""
    lo = xyz[:, :2].min(axis=0)
    cells = {}
    for i, (x, y, _z) in enumerate(xyz):
        cells.setdefault((int(np.floor((x - lo[0]) / cell_m)), int(np.floor((y - lo[1]) / cell_m))), []).append(i)
    keep = np.ones(len(xyz), dtype=bool)
    for members in cells.values():
        members.sort(key=lambda i: xyz[i, 2])
        for lower, upper in zip(members, members[1:]):
            if xyz[upper, 2] - xyz[lower, 2] < threshold_m:
                break
            keep[lower] = False
    return keep


@pytest.mark.parametrize("seed", range(6))
def test_elm_matches_a_per_cell_reference_with_ties_chains_and_lone_points(seed):
    rng = np.random.default_rng(seed)
    n = 3000
    xyz = np.c_[rng.random((n, 2)) * 60, np.round(rng.normal(0, 0.4, n), 2)]  # cm steps: ties happen
    chains = rng.random(n) < 0.04
    xyz[chains, 2] -= np.round(rng.random(chains.sum()) * 12, 1)  # low points, some 1 m apart from each other
    xyz[:40, :2] = 200 + rng.random((40, 2)) * 100  # sparse cells, many holding one point
    xyz[40:60] = [30.0, 30.0, -5.0]  # a tie at the bottom of a cell: the tied points protect each other
    for cell_m, threshold_m in ((10.0, 1.0), (3.0, 0.5)):
        keep = F.elm_low_noise(xyz, cell_m, threshold_m)
        assert np.array_equal(keep, _elm_reference(xyz, cell_m, threshold_m))
    assert (~F.elm_low_noise(xyz, 10.0, 1.0)).sum() > 20  # the case holds noise to find


# --------------------------------------------------------------------------- arguments, empty input, configs


MASK_FILTERS = {
    "dbscan": lambda xyz: F.dbscan_noise_mask(xyz, 0.5, 5),
    "statistical": lambda xyz: F.statistical_outliers(xyz, 8, 2.0),
    "two_sided": lambda xyz: F.statistical_outliers_two_sided(xyz, 8, 2.0),
    "radius": lambda xyz: F.radius_outliers(xyz, 1.0, 2),
    "elm": lambda xyz: F.elm_low_noise(xyz, 10.0, 1.0),
    "gates": lambda xyz: F.sensor_gates(xyz, 10.0),
}


@pytest.mark.parametrize("name", MASK_FILTERS)
def test_every_filter_returns_an_empty_mask_for_an_empty_cloud_and_refuses_a_wrong_shape(name):
    mask = MASK_FILTERS[name](np.empty((0, 3)))
    assert mask.dtype == bool and mask.shape == (0,)
    with pytest.raises(ValueError, match="N×3"):
        MASK_FILTERS[name](np.zeros((5, 2)))
    with pytest.raises(ValueError, match="NaN"):
        MASK_FILTERS[name](np.array([[0, 0, np.nan]]))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda xyz: F.statistical_outliers(xyz, 0, 2.0), "k must be"),
        (lambda xyz: F.statistical_outliers_two_sided(xyz, 2.5, 2.0), "k must be"),
        (lambda xyz: F.statistical_outliers(xyz, 8, -1.0), "std_ratio must be positive"),
        (lambda xyz: F.statistical_outliers_two_sided(xyz, 8, 0.0), "a must be positive"),
        (lambda xyz: F.radius_outliers(xyz, -1.0, 2), "radius must be positive"),
        (lambda xyz: F.radius_outliers(xyz, 1.0, 0), "min_neighbours must be"),
        (lambda xyz: F.dbscan_labels(xyz, 0.0, 5), "eps must be positive"),
        (lambda xyz: F.dbscan_labels(xyz, 1.0, 0), "min_points must be"),
        (lambda xyz: F.elm_low_noise(xyz, -10.0, 1.0), "cell_m must be positive"),
        (lambda xyz: F.elm_low_noise(xyz, 10.0, 0.0), "threshold_m must be positive"),
    ],
)
def test_bad_arguments_are_refused_with_the_name_of_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call(np.zeros((10, 3)))


def test_voxel_average_refuses_a_non_positive_voxel_and_passes_an_empty_cloud_through():
    with pytest.raises(ValueError, match="voxel_m must be positive"):
        F.voxel_average(PointCloud(np.zeros((3, 3))), 0.0)
    empty = F.voxel_average(PointCloud(np.empty((0, 3)), 32633, attributes={"intensity": []}), 1.0)
    assert len(empty) == 0 and "intensity" in empty.attributes


def test_tiny_clouds_are_kept_whole_by_the_statistical_filters():
    two = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    assert F.statistical_outliers(two, 8).all() and F.statistical_outliers_two_sided(two, 8).all()


@pytest.mark.parametrize(
    "config, function, fields",
    [
        (F.DBSCANConfig(), F.dbscan_labels, {"eps": "eps_m", "min_points": "min_points"}),
        (F.StatisticalOutlierConfig(), F.statistical_outliers, {"k": "k", "std_ratio": "std_ratio"}),
        (F.StatisticalOutlierConfig(), F.statistical_outliers_two_sided, {"k": "k", "a": "std_ratio"}),
        (F.RadiusOutlierConfig(), F.radius_outliers, {"radius": "radius_m", "min_neighbours": "min_neighbours"}),
        (F.VoxelAverageConfig(), F.voxel_average, {"voxel_m": "voxel_m"}),
        (F.ELMConfig(), F.elm_low_noise, {"cell_m": "cell_m", "threshold_m": "threshold_m"}),
    ],
)
def test_function_defaults_are_the_config_defaults(config, function, fields):
    parameters = inspect.signature(function).parameters
    for argument, field in fields.items():
        assert parameters[argument].default == getattr(config, field), argument


def test_configs_run_their_filter_and_refuse_unknown_fields():
    xyz = _plane_with_clump_and_stray()
    assert np.array_equal(F.StatisticalOutlierConfig().keep(xyz), F.statistical_outliers_two_sided(xyz))
    one_sided = F.StatisticalOutlierConfig(form="one_sided")
    assert np.array_equal(one_sided.keep(xyz), F.statistical_outliers(xyz))
    assert np.array_equal(F.RadiusOutlierConfig(radius_m=1.5).keep(xyz), F.radius_outliers(xyz, 1.5))
    assert np.array_equal(F.ELMConfig().keep(xyz), F.elm_low_noise(xyz))
    with pytest.raises(ValueError, match="std_dev"):
        F.StatisticalOutlierConfig(std_dev=2.0)


# --------------------------------------------------------------------------- real data


def _read_las_xyz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import laspy

    las = laspy.read(path)
    return np.c_[las.X, las.Y, las.Z], np.c_[las.x, las.y, las.z]


@needs_data
def test_the_pdal_noise_files_differ_by_one_least_significant_bit_and_the_filters_do_not_react():
    # PDAL's noise-clean.las / noise-dirty.las hold the same 1,065 points (an Autzen subset, US feet, no CRS
    # in the header) in the same order with the same GPS times. The "injected" points, those in dirty but not
    # in clean, are 81 points moved by one count (0.01 ft) on one or more axes: jitter, not outliers. So
    # recall/precision against them means nothing; what holds is that no filter's decision changes.
    clean_counts, clean = _read_las_xyz(LIDAR / "noise-clean.las")
    dirty_counts, dirty = _read_las_xyz(LIDAR / "noise-dirty.las")
    moved = (clean_counts != dirty_counts).any(axis=1)
    assert len(clean) == len(dirty) == 1065 and moved.sum() == 81
    assert np.abs(clean_counts - dirty_counts).max() == 1
    foot = 0.3048006096012192  # US survey foot
    origin = clean.min(axis=0)
    clean_m, dirty_m = (clean - origin) * foot, (dirty - origin) * foot
    filters = {
        "one-sided": lambda xyz: F.statistical_outliers(xyz, 8, 2.0),
        "two-sided": lambda xyz: F.statistical_outliers_two_sided(xyz, 8, 2.0),
        "radius": lambda xyz: F.radius_outliers(xyz, 60.0, 2),  # sparse: the median mean-8-NN distance is ~40 m
        "elm": lambda xyz: F.elm_low_noise(xyz, 100.0, 1.0),
        "dbscan": lambda xyz: F.dbscan_noise_mask(xyz, 60.0, 3),
    }
    for name, keep in filters.items():
        on_clean, on_dirty = keep(clean_m), keep(dirty_m)
        assert np.array_equal(on_clean, on_dirty), name
        assert on_clean.mean() > 0.95, name  # they do remove a few sparse points, the same ones in both


@pytest.fixture(scope="module")
def hexbin_with_injected_outliers():
    """Real mountain terrain (PDAL hexbin-crop, UTM 42N, 38,367 points, ~1.3 m spacing) with 1.5 % injected noise (574 points).

    383 points uniform in the bounding box raised by 30 m (birds, multipath, dust), and 191 low points
    5–40 m below real ground points (the low noise ELM is for). The seed fixes them, so the thresholds
    below are measured, not hoped.
    """
    if not (LIDAR / "hexbin-crop.las").is_file():
        pytest.skip(f"real-data tests need {LIDAR / 'hexbin-crop.las'} (not downloaded by tests)")
    _, xyz = _read_las_xyz(LIDAR / "hexbin-crop.las")
    xyz = xyz - xyz.min(axis=0)  # EPSG:32642 is in metres: local metres are an offset away
    rng = np.random.default_rng(7)
    n, m = len(xyz), len(xyz) // 100
    air = rng.uniform(xyz.min(axis=0), xyz.max(axis=0) + [0, 0, 30], (m, 3))
    low = xyz[rng.choice(n, m // 2, replace=False)] - np.c_[np.zeros((m // 2, 2)), rng.uniform(5, 40, m // 2)]
    kind = np.r_[np.zeros(n, int), np.ones(m, int), np.full(m // 2, 2)]  # 0 real, 1 air, 2 low
    return np.r_[xyz, air, low], kind


def _recall_precision_clean_kept(keep: np.ndarray, injected: np.ndarray) -> tuple[float, float, float]:
    removed = ~keep
    hits = (removed & injected).sum()
    return hits / injected.sum(), hits / max(removed.sum(), 1), (keep & ~injected).sum() / (~injected).sum()


@needs_data
@pytest.mark.parametrize(
    "name, keep, min_recall, min_precision",
    [
        # measured: recall 0.929, precision 1.000, clean kept 1.0000
        ("one-sided SOR k=8 a=2", lambda xyz: F.statistical_outliers(xyz, 8, 2.0), 0.90, 0.99),
        # the same here: 574 outliers inflate σ until μ − 2σ < 0, so the lower bound never bites
        ("two-sided SOR k=8 a=2", lambda xyz: F.statistical_outliers_two_sided(xyz, 8, 2.0), 0.90, 0.99),
        # measured: recall 0.981, precision 1.000
        ("radius 3 m, 2 neighbours", lambda xyz: F.radius_outliers(xyz, 3.0, 2), 0.95, 0.99),
        # measured: recall 0.977, precision 1.000
        ("DBSCAN eps 3 m, 5 points", lambda xyz: F.dbscan_noise_mask(xyz, 3.0, 5), 0.95, 0.99),
    ],
)
def test_outlier_filters_remove_most_injected_points_from_real_terrain_and_keep_the_real_ones(
    hexbin_with_injected_outliers, name, keep, min_recall, min_precision
):
    xyz, kind = hexbin_with_injected_outliers
    recall, precision, clean_kept = _recall_precision_clean_kept(keep(xyz), kind > 0)
    assert recall >= min_recall, f"{name}: recall {recall:.3f}"
    assert precision >= min_precision, f"{name}: precision {precision:.3f}"
    assert clean_kept >= 0.999, f"{name}: kept {clean_kept:.4f} of the real points"


@needs_data
def test_elm_removes_most_injected_low_noise_from_real_terrain(hexbin_with_injected_outliers):
    xyz, kind = hexbin_with_injected_outliers
    keep = F.elm_low_noise(xyz)  # PDAL's defaults: 10 m cells, 1 m threshold
    low_recall = (~keep & (kind == 2)).sum() / (kind == 2).sum()
    assert low_recall >= 0.93, f"low-noise recall {low_recall:.3f}"  # measured 0.963: misses share a cell and a metre
    assert (keep & (kind == 0)).sum() / (kind == 0).sum() >= 0.999  # measured 0.99984: 6 of 38,367
