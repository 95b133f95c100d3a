"""Per-point noise for terrain: measured from the cloud where the sensor did not record it, and used by the DEM."""

import numpy as np
import pyproj
import pytest

from mapping.cloud import PointCloud
from mapping.io import read_cloud, write_cloud
from mapping.terrain.noise import estimate_point_sigma
from mapping.terrain.pipeline import TerrainConfig, build_terrain


def camera_like(n=200_000, seed=0):
    """Sloped, swelling ground 200 m × 100 m whose noise grows with the square of the distance from y = 0, as a
    camera's depth error grows with range across its swath: σ from 3 cm to 0.4 m (median 0.12 m)."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 200, n), rng.uniform(0, 100, n)
    ground = 0.05 * x + 0.5 * np.sin(x / 15.0)
    sigma = 0.03 + 0.37 * (y / 100.0) ** 2
    return np.column_stack([x, y, ground + rng.normal(0.0, sigma)]), sigma, ground


def test_the_noise_estimate_follows_noise_that_grows_across_the_swath():
    xyz, sigma, _ = camera_like()
    estimate = estimate_point_sigma(xyz)
    for lo, hi in ((0, 20), (40, 60), (80, 100)):
        band = (xyz[:, 1] >= lo) & (xyz[:, 1] < hi)
        assert np.median(estimate[band]) == pytest.approx(np.median(sigma[band]), rel=0.2), (lo, hi)


def test_terrain_without_sigma_uses_the_measured_noise_per_point():
    xyz, sigma, _ = camera_like(seed=1)
    cloud = PointCloud(xyz + [500_000.0, 6_480_000.0, 100.0], pyproj.CRS.from_epsg(32633))
    result = build_terrain(cloud, TerrainConfig(resolution_m=1.0))
    assert result.noise_sigma_m == pytest.approx(np.median(sigma), rel=0.25)  # not LiDAR's 3 cm
    assert result.ground.mean() > 0.97  # bare, noisy earth stays ground where its noise is large


def test_the_dem_weights_each_point_by_its_sigma(tmp_path):
    # Two passes over flat ground at z = 0: a precise one, and a noisy one 0.3 m high. The DEM follows the precise.
    rng = np.random.default_rng(2)
    n = 40_000
    xy = rng.uniform(0, 60, (2 * n, 2))
    z = np.concatenate([rng.normal(0.0, 0.02, n), 0.3 + rng.normal(0.0, 0.3, n)])
    sigma = np.concatenate([np.full(n, 0.02), np.full(n, 0.3)])
    cloud = PointCloud(
        np.column_stack([xy, z]) + [500_000.0, 6_480_000.0, 100.0],
        pyproj.CRS.from_epsg(32633),
        attributes={"sigma": sigma},
    )
    path = tmp_path / "two-passes.laz"
    write_cloud(cloud, path)
    back = read_cloud(path)
    assert back.attributes["sigma"] == pytest.approx(sigma, abs=1e-6)  # the extra LAS dimension round-trips
    result = build_terrain(back, TerrainConfig(resolution_m=1.0))
    observed = result.dem.count > 5
    elevation = result.dem.elevation[observed] - (100.0 - result.frame.origin[2])
    assert abs(np.median(elevation)) < 0.03  # an unweighted mean would sit ~0.15 m up
