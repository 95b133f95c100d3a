"""Point filters: the radar paper's sensor-frame gates and the cloud clean-up filters.

Every filter takes an N×3 float64 array in metres and returns a boolean KEEP
mask, so a caller writes `cloud.select(mask)`. Georeferenced clouds go
through `MetricFrame.to_metric` first: thresholds are metres whatever the
CRS, and a kd-tree over UTM magnitudes loses precision. `voxel_average` is
the exception: it makes new points, so it takes and returns a PointCloud.

Each filter has a pydantic config holding its defaults (the paper's values
where the radar terrain paper gives them, PDAL's otherwise) and a `keep`
method, so a pipeline can run any of them from its configuration:

- `sensor_gates`: minimum range, maximum range from the altitude, and a
  cone about the principal axis (radar terrain paper, section 3.4).
- `dbscan_labels`, `dbscan_noise_mask`: DBSCAN (Ester et al. 1996), the
  paper's removal of "spontaneous noise" (section 3.4).
- `statistical_outliers_two_sided`: the paper's sparse outlier removal,
  μ ± aσ (section 4); `statistical_outliers`: the one-sided form of PDAL
  `filters.outlier` and Open3D `remove_statistical_outlier`.
- `radius_outliers`: PDAL `filters.outlier` (radius), Open3D `remove_radius_outlier`.
- `voxel_average`: the paper's grid average (section 4).
- `elm_low_noise`: PDAL `filters.elm`, Extended Local Minimum (Chen et al. 2012).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.spatial import cKDTree

from mapping.cloud import PointCloud
from mapping.frame import MetricFrame, checked_metric_xyz

# Attributes that name a category: a voxel takes the most common value, not the mean.
CATEGORICAL_ATTRIBUTES = frozenset({"classification", "sensor", "agent", "return_number", "number_of_returns"})


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


# --------------------------------------------------------------------------- sensor gates


class SensorGateConfig(BaseModel):
    """The radar terrain paper's sensor-frame gates (section 3.4), with its values.

    Points are in the TI mmWave sensor frame: x right, y boresight (out of the
    antenna face), z up. The paper mounts the radar looking down, so its
    "principal axis ... extends out of the radar downwards to the ground" is
    the boresight, +y, the default here. `cone_half_angle_deg` is measured from
    that axis: a point is kept when the angle between it and the axis is at
    most the half-angle.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_range_m: float = Field(0.5, ge=0, description="closer returns are antenna leakage or reflections")
    max_range_factor: float = Field(1.5, gt=0, description="maximum range as a multiple of the altitude above ground")
    cone_half_angle_deg: float = Field(25.0, gt=0, le=180, description="angle from the principal axis")
    principal_axis: tuple[float, float, float] = Field((0.0, 1.0, 0.0), description="in the sensor frame")

    @field_validator("principal_axis")
    @classmethod
    def _axis_has_a_direction(cls, axis: tuple[float, float, float]) -> tuple[float, float, float]:
        norm = float(np.linalg.norm(axis))
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError("principal_axis must be a finite, non-zero vector")
        return axis

    def keep(self, points_sensor: np.ndarray, altitude_agl_m: float | np.ndarray | None) -> np.ndarray:
        return sensor_gates(points_sensor, altitude_agl_m, self)


def sensor_gates(
    points_sensor: np.ndarray,
    altitude_agl_m: float | np.ndarray | None,
    config: SensorGateConfig | None = None,
) -> np.ndarray:
    """Keep mask of the paper's three gates, on points in the sensor frame (section 3.4).

    A point is kept when its range r = |p| satisfies min_range_m ≤ r ≤
    max_range_factor × altitude_agl_m, and its angle from the principal axis
    is at most cone_half_angle_deg. `altitude_agl_m` is the height above
    ground: a scalar for one frame, or one value per point when the points come
    from several frames. None means the altitude is unknown and skips the
    maximum-range gate. A point at the sensor's origin has no direction and
    fails the cone.
    """
    config = config or SensorGateConfig()
    points = checked_metric_xyz(points_sensor, "points_sensor")
    if altitude_agl_m is not None:
        altitude = np.asarray(altitude_agl_m, dtype=np.float64)
        _require(
            altitude.ndim == 0 or altitude.shape == (len(points),),
            f"altitude_agl_m must be a scalar or one value per point ({len(points)}), got shape {altitude.shape}",
        )
        _require(bool(np.all(np.isfinite(altitude))), "altitude_agl_m holds NaN or infinite values")
        _require(bool(np.all(altitude >= 0)), "altitude_agl_m must not be negative")

    axis = np.asarray(config.principal_axis, dtype=np.float64)
    axis /= np.linalg.norm(axis)
    distance = np.linalg.norm(points, axis=1)
    keep = distance >= config.min_range_m
    if altitude_agl_m is not None:
        keep &= distance <= config.max_range_factor * altitude
    # angle ≤ θ  ⇔  p·u ≥ |p| cos θ, which needs no arccos and no division by |p|.
    cos_limit = np.cos(np.radians(config.cone_half_angle_deg))
    keep &= (distance > 0) & (points @ axis >= distance * cos_limit)
    return keep


# --------------------------------------------------------------------------- DBSCAN


class DBSCANConfig(BaseModel):
    """DBSCAN parameters. The paper gives none; these are scikit-learn's defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    eps_m: float = Field(0.5, gt=0, description="neighbourhood radius")
    min_points: int = Field(5, ge=1, description="neighbours, the point itself included, that make a core point")

    def keep(self, xyz: np.ndarray) -> np.ndarray:
        return dbscan_noise_mask(xyz, self.eps_m, self.min_points)


def dbscan_labels(xyz: np.ndarray, eps: float = 0.5, min_points: int = 5) -> np.ndarray:
    """DBSCAN cluster label per point (Ester et al. 1996), -1 for noise.

    A core point has at least `min_points` points, itself included, within
    `eps` metres; clusters are the connected core points plus the border
    points within `eps` of one. A border point within reach of two clusters
    joins whichever reaches it first, so only its cluster, not its being
    kept, depends on point order.

    Open3D's `cluster_dbscan` does the work. Measured against a scipy version
    (cKDTree core counts, `query_pairs` between core points, connected
    components, nearest core for the border) on synthetic terrain, 2 cores,
    same labels: 500k points, eps 1.5 m, min_points 5: 1.1 s against 2.1 s;
    500k at 4.2M core pairs: 1.3 s against 3.0 s; 1M points: 2.9 s against 3.9 s.
    """
    points = checked_metric_xyz(xyz)
    _require(eps > 0, f"eps must be positive, got {eps}")
    _require(int(min_points) == min_points and min_points >= 1, f"min_points must be an integer ≥ 1, got {min_points}")
    if len(points) == 0:
        return np.empty(0, dtype=np.int64)
    import open3d as o3d  # heavy; only DBSCAN needs it

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = cloud.cluster_dbscan(eps=float(eps), min_points=int(min_points), print_progress=False)
    return np.asarray(labels, dtype=np.int64)


def dbscan_noise_mask(xyz: np.ndarray, eps: float = 0.5, min_points: int = 5) -> np.ndarray:
    """Keep mask: the points DBSCAN puts in a cluster (the paper's noise removal, section 3.4)."""
    return dbscan_labels(xyz, eps, min_points) >= 0


# --------------------------------------------------------------------------- statistical outliers


class StatisticalOutlierConfig(BaseModel):
    """Statistical outlier removal on mean neighbour distances.

    `form` picks the paper's two-sided test or PDAL/Open3D's one-sided one;
    k = 8 and a = 2 are PDAL's defaults (`mean_k`, `multiplier`): the paper
    gives no value.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    k: int = Field(8, ge=1, description="neighbours per point, the point itself not counted")
    std_ratio: float = Field(2.0, gt=0, description="a: how many standard deviations from the mean")
    form: Literal["two_sided", "one_sided"] = "two_sided"

    def keep(self, xyz: np.ndarray) -> np.ndarray:
        if self.form == "two_sided":
            return statistical_outliers_two_sided(xyz, self.k, self.std_ratio)
        return statistical_outliers(xyz, self.k, self.std_ratio)


def mean_neighbour_distance(xyz: np.ndarray, k: int = 8) -> np.ndarray:
    """d_i: the mean distance from each point to its k nearest other points.

    The point itself is not one of its neighbours (PDAL's convention). A cloud
    with k or fewer points uses all the others.
    """
    points = checked_metric_xyz(xyz)
    _require(int(k) == k and k >= 1, f"k must be an integer ≥ 1, got {k}")
    neighbours = min(int(k), len(points) - 1)
    if neighbours < 1:
        return np.zeros(len(points))
    tree = cKDTree(points)
    order = tree.indices  # querying in the tree's own order keeps the caches warm: 3× faster on shuffled clouds
    distances, _ = tree.query(points[order], k=neighbours + 1, workers=-1)
    mean = np.empty(len(points))
    # Column 0 is a zero: the point itself, or a duplicate of it, which is the same distance.
    mean[order] = distances[:, 1:].mean(axis=1)
    return mean


def _distance_statistics(xyz: np.ndarray, k: int) -> tuple[np.ndarray, float, float] | None:
    """d_i with their mean and sample standard deviation; None when there are too few points to judge."""
    distances = mean_neighbour_distance(xyz, k)
    if len(distances) < 3:
        return None
    return distances, float(distances.mean()), float(distances.std(ddof=1))


def statistical_outliers_two_sided(xyz: np.ndarray, k: int = 8, a: float = 2.0) -> np.ndarray:
    """Keep mask of the paper's sparse outlier removal: μ − aσ ≤ d_i ≤ μ + aσ (section 4).

    d_i is the mean distance to the k nearest neighbours, μ and σ their mean
    and sample standard deviation over the cloud. Unlike the one-sided
    `statistical_outliers`, this also drops points whose neighbours are
    unusually close: a tight clump such as a duplicated return or a radar
    multipath ghost repeated frame after frame. Fewer than three points are
    all kept.
    """
    _require(a > 0, f"a must be positive, got {a}")
    stats = _distance_statistics(xyz, k)
    if stats is None:
        return np.ones(len(checked_metric_xyz(xyz)), dtype=bool)
    distances, mean, std = stats
    return (distances >= mean - a * std) & (distances <= mean + a * std)


def statistical_outliers(xyz: np.ndarray, k: int = 8, std_ratio: float = 2.0) -> np.ndarray:
    """Keep mask of one-sided statistical outlier removal: d_i ≤ μ + aσ.

    The form of PDAL `filters.outlier` (method=statistical) and Open3D
    `remove_statistical_outlier`: only sparse points go; a dense clump stays,
    however tight (the two-sided form drops it). d_i, μ and σ as in
    `statistical_outliers_two_sided`, σ with Bessel's correction like both.

    Where they differ from this function:
    - Open3D's `nb_neighbors` counts the point itself, so its nb_neighbors =
      k + 1 is this k. Its d_i are then this d_i times k/(k+1), and μ + aσ
      scales the same way, so the kept set is the same; but Open3D also drops
      every point whose d_i is 0 (all its neighbours coincide with it), which
      this function keeps, and leaves those points' (d_i − μ)² out of σ.
    - Both keep d_i < μ + aσ strictly; this keeps equality, so a perfectly
      regular grid (σ = 0) survives instead of vanishing.
    Fewer than three points are all kept.
    """
    _require(std_ratio > 0, f"std_ratio must be positive, got {std_ratio}")
    stats = _distance_statistics(xyz, k)
    if stats is None:
        return np.ones(len(checked_metric_xyz(xyz)), dtype=bool)
    distances, mean, std = stats
    return distances <= mean + std_ratio * std


# --------------------------------------------------------------------------- radius outliers


class RadiusOutlierConfig(BaseModel):
    """Radius outlier removal; the defaults are PDAL's (`radius` = 1, `min_k` = 2)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    radius_m: float = Field(1.0, gt=0)
    min_neighbours: int = Field(2, ge=1, description="other points within the radius, the point itself not counted")

    def keep(self, xyz: np.ndarray) -> np.ndarray:
        return radius_outliers(xyz, self.radius_m, self.min_neighbours)


def radius_outliers(xyz: np.ndarray, radius: float = 1.0, min_neighbours: int = 2) -> np.ndarray:
    """Keep mask: points with at least `min_neighbours` other points within `radius` metres.

    The same rule as PDAL `filters.outlier` (method=radius, min_k) and Open3D
    `remove_radius_outlier` (nb_points): both count the point itself and keep
    it when the count exceeds the parameter. A neighbour at exactly `radius`
    counts here; Open3D's FLANN search leaves it out.
    """
    points = checked_metric_xyz(xyz)
    _require(radius > 0, f"radius must be positive, got {radius}")
    _require(
        int(min_neighbours) == min_neighbours and min_neighbours >= 1,
        f"min_neighbours must be an integer ≥ 1, got {min_neighbours}",
    )
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    tree = cKDTree(points)
    order = tree.indices  # tree order: see mean_neighbour_distance
    counts = np.empty(len(points), dtype=np.int64)
    counts[order] = tree.query_ball_point(points[order], r=float(radius), return_length=True, workers=-1)
    return counts - 1 >= min_neighbours  # the point itself is in its own ball


# --------------------------------------------------------------------------- voxel average


class VoxelAverageConfig(BaseModel):
    """Grid averaging (paper, section 4); the paper gives no cell size."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_m: float = Field(0.5, gt=0, description="voxel edge in metres")

    def apply(self, cloud: PointCloud) -> PointCloud:
        return voxel_average(cloud, self.voxel_m)


def voxel_average(cloud: PointCloud, voxel_m: float = 0.5) -> PointCloud:
    """One point per occupied voxel: the mean position and mean attributes of its points.

    Voxels are `voxel_m` metres on a side, in the cloud's CRS converted to
    metres (autzen_trim's feet included), anchored at the cloud's minimum
    corner; the means are taken there too, in float64, so UTM magnitudes lose
    nothing. Categorical attributes (classification, sensor) take the most
    common value in the voxel, the smaller code on a tie. The result keeps the
    cloud's CRS and its storage: float32 offsets from the same origin, or
    float64 world coordinates. Voxels come out in lexicographic (x, y, z) order.
    """
    _require(voxel_m > 0, f"voxel_m must be positive, got {voxel_m}")
    if len(cloud) == 0:
        return cloud.select(np.zeros(0, dtype=np.int64))
    frame = MetricFrame.for_cloud(cloud)
    metric = frame.to_metric(cloud.world_xyz)
    cells = np.floor(metric / voxel_m).astype(np.int64)  # ≥ 0: the frame is at the minimum corner
    voxel, count = voxel_ids(cells)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.bincount(voxel, weights=values, minlength=len(count)) / count

    centres = np.column_stack([mean(metric[:, axis]) for axis in range(3)])
    attributes = {}
    for name, values in cloud.attributes.items():
        if name in CATEGORICAL_ATTRIBUTES:
            attributes[name] = _most_common(voxel, values, len(count))
        else:
            attributes[name] = mean(values.astype(np.float64))
    world = frame.to_world(centres)
    if cloud.origin is None:
        return PointCloud(world, cloud.crs, None, attributes)
    return PointCloud(world - cloud.origin, cloud.crs, cloud.origin, attributes)


def voxel_ids(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Voxel index per point (0..V-1, lexicographic order of the cells) and the points per voxel.

    `cells` are non-negative integer voxel coordinates (N×3), e.g. floor((p − min) / size).
    """
    extent = cells.max(axis=0) + 1
    if float(np.prod(extent.astype(np.float64))) < 2**62:
        # One int64 key per cell: np.unique on a 1-D array is much faster than on rows.
        keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
        _, voxel, count = np.unique(keys, return_inverse=True, return_counts=True)
    else:
        _, voxel, count = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    return voxel.reshape(-1), count


def _most_common(voxel: np.ndarray, values: np.ndarray, voxels: int) -> np.ndarray:
    """Per voxel, the most frequent value (the smallest on a tie)."""
    pairs, count = np.unique(np.column_stack([voxel, values.astype(np.int64)]), axis=0, return_counts=True)
    # Within each voxel, the largest count first, then the smallest value; take the first row of each voxel.
    order = np.lexsort((pairs[:, 1], -count, pairs[:, 0]))
    pairs = pairs[order]
    first = np.ones(len(pairs), dtype=bool)
    first[1:] = pairs[1:, 0] != pairs[:-1, 0]
    result = np.empty(voxels, dtype=values.dtype)
    result[pairs[first, 0]] = pairs[first, 1]
    return result


# --------------------------------------------------------------------------- ELM low noise


class ELMConfig(BaseModel):
    """Extended Local Minimum; the defaults are PDAL `filters.elm`'s."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cell_m: float = Field(10.0, gt=0, description="grid cell edge")
    threshold_m: float = Field(1.0, gt=0, description="a gap this large below the next point marks low noise")

    def keep(self, xyz: np.ndarray) -> np.ndarray:
        return elm_low_noise(xyz, self.cell_m, self.threshold_m)


# Points per chunk where a filter works through a large cloud piecewise, to bound its temporaries.
_CHUNK_POINTS = 2_000_000


def elm_low_noise(xyz: np.ndarray, cell_m: float = 10.0, threshold_m: float = 1.0) -> np.ndarray:
    """Keep mask without the low noise found by the Extended Local Minimum (Chen et al. 2012; PDAL `filters.elm`).

    Per `cell_m` grid cell, the points are sorted by z. The lowest is low
    noise if the next one up is at least `threshold_m` above it; then the
    next is tested against the one above it, and so on, until a point is
    within the threshold of the next: that point and all above it are kept.
    The highest point of a cell is never noise. Two low points close to each
    other therefore protect each other, as in PDAL.

    Only cells whose lowest point has no other point within the threshold can
    hold noise; they are found without sorting (a per-cell minimum and a
    count), and only their points are sorted by (cell, z). On a LiDAR cloud
    that is a few cells of thousands: a whole-cloud sort of 30 M points cost
    ~10 s and 0.8 GB.
    """
    points = checked_metric_xyz(xyz)
    _require(cell_m > 0, f"cell_m must be positive, got {cell_m}")
    _require(threshold_m > 0, f"threshold_m must be positive, got {threshold_m}")
    keep = np.ones(len(points), dtype=bool)
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    # The cell ids chunk by chunk: no N-point int64 temporaries. floor is monotonic, so the largest row and
    # column are those of the largest coordinates.
    lo, hi = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    rows = int(np.floor((hi[1] - lo[1]) / cell_m)) + 1
    cells = int(np.floor((hi[0] - lo[0]) / cell_m)) * rows + rows
    cell = np.empty(len(points), dtype=np.int32 if cells < 2**31 else np.int64)
    chunks = [slice(start, start + _CHUNK_POINTS) for start in range(0, len(points), _CHUNK_POINTS)]
    for part in chunks:
        column = np.floor((points[part, 0] - lo[0]) / cell_m).astype(np.int64)
        column *= rows
        column += np.floor((points[part, 1] - lo[1]) / cell_m).astype(np.int64)
        cell[part] = column
    z = points[:, 2]
    lowest = np.full(cells, np.inf)
    np.minimum.at(lowest, cell, z)
    # Points within the threshold of their cell's lowest point, the lowest itself included. fl(z - z_min)
    # grows with z, so the smallest of the others is the sorted gap just above the lowest, as computed below.
    near = np.zeros(cells, dtype=np.int64)
    for part in chunks:
        near += np.bincount(cell[part][z[part] - lowest[cell[part]] < threshold_m], minlength=cells)
    suspect = np.flatnonzero((near == 1)[cell])  # a lone lowest point (or a cell of one): its cell may hold noise
    if len(suspect):
        keep[suspect] = ~_elm_noise_sorted(cell[suspect], z[suspect], threshold_m)
    return keep


def _elm_noise_sorted(cell: np.ndarray, z: np.ndarray, threshold_m: float) -> np.ndarray:
    """ELM's noise mask over whole cells: sorted by (cell, z), a point is noise when every gap from its
    cell's lowest point up to and including its own is large."""
    order = np.lexsort((z, cell))
    cell, z = cell[order], z[order]
    # gap_ok[j]: sorted point j is close enough to the next one up, or is the top of its cell.
    gap_ok = np.ones(len(z), dtype=bool)
    same_cell = cell[1:] == cell[:-1]
    gap_ok[:-1] = ~same_cell | (z[1:] - z[:-1] < threshold_m)
    # Noise ⇔ no gap_ok from the cell's first point up to this one: a per-cell running count.
    running = np.cumsum(gap_ok, dtype=np.int32 if len(z) < 2**31 else np.int64)
    starts = np.flatnonzero(np.r_[True, ~same_cell])
    before = running[starts] - gap_ok[starts]
    sizes = np.diff(np.r_[starts, len(z)])
    noise = np.zeros(len(z), dtype=bool)
    noise[order] = running - np.repeat(before, sizes) == 0
    return noise
