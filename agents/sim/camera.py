"""A nadir camera whose product is a photogrammetric sparse cloud: the stand-in for Pix4D or OpenDroneMap output.

The collaborative reconstruction paper (section 3.2) builds its vision cloud
from a fixed-wing UAV's images by structure from motion; what matters for
fusion is the cloud's density, noise and gaps, which this model reproduces
from the flight geometry, as `mapping.sim.site.vision_cloud` does for a
fixed track (the same noise shape: depth along the viewing ray, a narrower
lateral spread, a heavy tail, gross mismatches, poorly matched vegetation).

Density (ground sample distance). A pinhole camera of focal length f pixels
at range r sees one pixel as GSD = r / f metres. A dense-matching tool keeps
about one 3-D point per k × k pixel block (Pix4D's "image scale" and point
density settings, ODM's pc-quality do the same), so a surface seen head-on
gets 1 / (k · GSD)² points per m², falling with the square of the altitude.
Here each exposure casts one ray through every k-th pixel (a grid with a
random offset), and a surface point is kept only from the exposure whose
centre is horizontally nearest (a Voronoi split of the ground among the
exposures): a tool merges the many views of one tie point into one point,
and this keeps that one, seen from closest to nadir.

Noise (stereo triangulation). Depth along the viewing ray has
σ_depth = σ_px · r² / (B · f), with B the baseline between consecutive
exposures (ground speed × interval, from the trajectory; floored at
`min_baseline_m`, so a hover triangulates badly rather than not at all) and
σ_px the matching error in pixels; across the ray σ_lat = σ_px · r / f. A
fraction of points has 4× the sigma (poor matches), a few are gross
mismatches 1–6 m along the ray, and trees keep only some points with twice
the sigma (leaves move between images). Each point carries the expected 1σ
vertical error of its geometry (`CameraConfig.vertical_sigma_m`, extra "sigma"):
the part of the noise a tool knows; its tails are the part it does not.

Triggering. A survey camera does not expose while the aircraft banks: its
trigger holds off above a tilt (ArduPilot's CAM_MAX_ROLL), since a banked
image is seen obliquely and georeferenced through a fast-changing attitude.
With `max_tilt_deg` set, exposures whose body axis is tilted further from
the vertical are skipped, and their ground goes to the level neighbours.

Gaps. A surface seen at a steep angle (|cos| between ray and normal below
`min_incidence_cos`: walls from a nadir camera) is not reconstructed.

Frames. The camera frame is OpenCV's (x right, y down, z along the optical
axis); the default mount looks straight down with the image's top towards
the nose. `capture` returns SensorReturns in the body frame, each point
stamped with its exposure's time. `ingest` reads a real tool's output
instead: that is already georeferenced (a world-frame PointCloud with its
CRS), not body-frame returns.
"""

from __future__ import annotations

import os

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from agents.sim.world import (
    TREE,
    Mount,
    SensorReturns,
    World,
    sensor_rays,
    world_to_body,
)
from mapping.pose import Trajectory

# Columns: the camera's x (image right), y (image down), z (optical axis) in the body frame (FLU).
_NADIR = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


class CameraError(ValueError):
    """A camera configuration, capture request or ingested file that cannot be used."""


def _nadir_mount() -> Mount:
    return Mount.from_matrix(_NADIR)


class CameraConfig(BaseModel):
    """A mapping camera and its reconstruction; defaults: 12 MP, f = 3000 px, 1 image/s, one point per 16×16 px."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mount: Mount = Field(default_factory=_nadir_mount, description="body-from-camera extrinsic (OpenCV camera axes)")
    image_width_px: int = Field(4000, ge=16, description="image width, pixels")
    image_height_px: int = Field(3000, ge=16, description="image height, pixels")
    focal_px: float = Field(3000.0, gt=0, description="focal length, pixels (67° × 53° field of view by default)")
    image_interval_s: float = Field(1.0, gt=0, description="time between exposures, s")
    max_tilt_deg: float | None = Field(
        None, gt=0, le=90, description="skip exposures tilted further from level (a fixed-wing's turns); None: none"
    )
    pixels_per_point: int = Field(16, ge=1, description="k: one reconstructed point per k × k pixels")
    matching_sigma_px: float = Field(0.5, gt=0, description="σ of image matching (disparity), pixels")
    min_baseline_m: float = Field(1.0, gt=0, description="floor on the stereo baseline, m")
    max_range_m: float = Field(400.0, gt=0, description="farther surfaces are not reconstructed, m")
    min_incidence_cos: float = Field(0.45, ge=0, lt=1, description="steeper-seen surfaces are missing (|cos i| below)")
    tail_fraction: float = Field(0.08, ge=0, le=1, description="points with 4× the sigma (poor matches)")
    outlier_fraction: float = Field(0.005, ge=0, le=1, description="gross mismatches, 1–6 m along the ray")
    tree_keep: float = Field(0.55, ge=0, le=1, description="fraction of tree points reconstructed")
    tree_sigma_factor: float = Field(2.0, ge=1, description="noise factor on tree points")

    def gsd_m(self, range_m: float | np.ndarray) -> float | np.ndarray:
        """Ground sample distance at `range_m`: r / f."""
        return np.asarray(range_m) / self.focal_px

    def expected_density_per_m2(self, range_m: float) -> float:
        """The model's density on a surface seen head-on at `range_m`: 1 / (k · GSD)²."""
        return float(1.0 / (self.pixels_per_point * self.gsd_m(range_m)) ** 2)

    def depth_sigma_m(self, range_m, baseline_m) -> np.ndarray:
        """σ_depth = σ_px · r² / (B · f) along the viewing ray (before tails and the tree factor)."""
        b = np.maximum(np.asarray(baseline_m, dtype=np.float64), self.min_baseline_m)
        return self.matching_sigma_px * np.asarray(range_m, dtype=np.float64) ** 2 / (b * self.focal_px)

    def vertical_sigma_m(self, range_m, ray_z, baseline_m) -> np.ndarray:
        """The expected 1σ vertical error of a point: σ_depth along the ray and σ_lat = σ_px · r / f across it,
        projected on the vertical (ray_z: the ray's vertical component). What a tool reports from its stereo
        geometry; the poor matches, mismatches and vegetation it cannot foresee are not in it."""
        r = np.asarray(range_m, dtype=np.float64)
        cos2 = np.asarray(ray_z, dtype=np.float64) ** 2
        lateral = self.matching_sigma_px * r / self.focal_px
        return np.sqrt(self.depth_sigma_m(r, baseline_m) ** 2 * cos2 + lateral**2 * (1.0 - cos2))


class PhotogrammetryCamera:
    """`capture(world, trajectory, t0, t1, rng)`: the sparse cloud reconstructed from the exposures in [t0, t1]."""

    sensor = "camera"

    def __init__(self, config: CameraConfig | None = None):
        self.config = config or CameraConfig()

    def exposure_times(self, trajectory: Trajectory, t0: float, t1: float) -> np.ndarray:
        """The exposures in [t0, t1): whole multiples of the interval on the trajectory's clock, so that
        consecutive captures (an agent's chunks) neither repeat nor skip an image. A window on the trajectory
        shorter than the interval may hold none; one off the trajectory is an error."""
        if not t1 > t0:
            raise CameraError(f"capture needs t1 > t0, got t0 {t0}, t1 {t1}")
        times = self._exposure_grid(max(t0, trajectory.start), min(t1, trajectory.end), closed=t1 > trajectory.end)
        if len(times) == 0 and (t1 <= trajectory.start or t0 >= trajectory.end):
            raise CameraError(
                f"no exposure of [{t0}, {t1}) falls on the trajectory [{trajectory.start}, {trajectory.end}]"
            )
        return times

    def _level(self, trajectory: Trajectory, times: np.ndarray) -> np.ndarray:
        """Which of `times` the trigger fires at: all, or those with the body tilted at most `max_tilt_deg`."""
        if self.config.max_tilt_deg is None or not len(times):
            return np.ones(len(times), dtype=bool)
        rotations, _ = trajectory.at(times, clamp=True)
        cos_tilt = np.abs(rotations[:, 2, 2])  # the body's vertical axis against the world's
        return cos_tilt >= np.cos(np.radians(self.config.max_tilt_deg))

    def _exposure_grid(self, t0: float, t1: float, closed: bool = False) -> np.ndarray:
        step = self.config.image_interval_s
        k0, k1 = int(np.ceil(t0 / step - 1e-9)), int(np.floor(t1 / step + 1e-9))
        times = step * np.arange(k0, k1 + 1)
        return times[(times >= t0 - 1e-9) & ((times < t1 - 1e-9) | closed)]

    def capture(
        self, world: World, trajectory: Trajectory, t0: float, t1: float, rng: np.random.Generator | int | None = None
    ) -> SensorReturns:
        c = self.config
        rng = np.random.default_rng(rng)  # a Generator is returned as it is
        exposures = self.exposure_times(trajectory, t0, t1)
        if len(exposures) == 0:  # a window on the flight shorter than the interval (a leaf's last chunk): no image
            return SensorReturns(np.empty((0, 3)), np.empty(0), None, self.sensor, {"sigma": np.empty(0)})
        # Which exposure owns a ground point is decided among all the flight's exposures, not this capture's
        # alone: otherwise the first and last images of every chunk keep their whole footprint.
        flight = self._exposure_grid(trajectory.start, trajectory.end, closed=True)
        flight, exposures = flight[self._level(trajectory, flight)], exposures[self._level(trajectory, exposures)]
        if not len(exposures):  # banked throughout: the trigger held off
            return SensorReturns(np.empty((0, 3)), np.empty(0), None, self.sensor, {"sigma": np.empty(0)})
        _, flight_centres = trajectory.at(flight)
        index = np.searchsorted(flight, exposures - 1e-9)
        baselines = self._baselines(flight_centres)[index]
        owner_tree = cKDTree(flight_centres[:, :2])

        points, times, sigmas = [], [], []
        for i, t in enumerate(exposures):  # one image at a time: ~10⁵ rays each, vectorised inside
            d_cam = self._pixel_rays(rng)
            origins, directions, r_wb, t_wb = sensor_rays(trajectory, np.full(len(d_cam), t), c.mount, d_cam)
            hits = world.raycast(origins, directions, c.max_range_m)
            keep = hits.hit & (np.nan_to_num(hits.incidence_cos) >= c.min_incidence_cos)
            keep &= (hits.kind != TREE) | (rng.random(len(keep)) < c.tree_keep)
            idx = np.flatnonzero(keep)
            if len(idx):
                _, nearest = owner_tree.query(hits.point[idx, :2])
                idx = idx[nearest == index[i]]
            if not len(idx):
                continue
            xyz = self._noisy(hits.distance[idx], origins[idx], directions[idx], hits.kind[idx], baselines[i], rng)
            points.append(world_to_body(xyz, r_wb[idx], t_wb[idx]))
            times.append(np.full(len(idx), t))
            sigmas.append(c.vertical_sigma_m(hits.distance[idx], directions[idx, 2], baselines[i]))
        if not points:
            return SensorReturns(np.empty((0, 3)), np.empty(0), None, self.sensor, {"sigma": np.empty(0)})
        return SensorReturns(
            np.vstack(points), np.concatenate(times), None, self.sensor, {"sigma": np.concatenate(sigmas)}
        )

    def _pixel_rays(self, rng: np.random.Generator) -> np.ndarray:
        """Unit rays in the camera frame through every k-th pixel, the grid offset at random within a block."""
        c = self.config
        k = c.pixels_per_point
        u = rng.uniform(0, k) + np.arange(0, c.image_width_px - 1e-9, k)
        v = rng.uniform(0, k) + np.arange(0, c.image_height_px - 1e-9, k)
        u, v = u[u < c.image_width_px], v[v < c.image_height_px]
        uu, vv = np.meshgrid(u, v)
        d = np.column_stack(
            [
                (uu.ravel() - c.image_width_px / 2) / c.focal_px,
                (vv.ravel() - c.image_height_px / 2) / c.focal_px,
                np.ones(uu.size),
            ]
        )
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def _baselines(self, centres: np.ndarray) -> np.ndarray:
        """Per exposure, the distance to its neighbouring exposure (the mean of both sides inside the run)."""
        if len(centres) == 1:
            return np.array([self.config.min_baseline_m])
        step = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        out = np.empty(len(centres))
        out[0], out[-1] = step[0], step[-1]
        out[1:-1] = 0.5 * (step[:-1] + step[1:])
        return np.maximum(out, self.config.min_baseline_m)

    def _noisy(self, r, origins, directions, kind, baseline, rng) -> np.ndarray:
        c = self.config
        m = len(r)
        sigma = c.depth_sigma_m(r, baseline)
        sigma = sigma * np.where(kind == TREE, c.tree_sigma_factor, 1.0)
        sigma = sigma * np.where(rng.random(m) < c.tail_fraction, 4.0, 1.0)
        depth = rng.normal(0.0, sigma)
        gross = rng.random(m) < c.outlier_fraction
        depth[gross] = rng.choice([-1.0, 1.0], int(gross.sum())) * rng.uniform(1.0, 6.0, int(gross.sum()))
        lateral = rng.normal(0.0, 1.0, (m, 3)) * (c.matching_sigma_px * r / c.focal_px)[:, None]
        lateral -= np.einsum("ij,ij->i", lateral, directions)[:, None] * directions  # across the ray only
        return origins + (r + depth)[:, None] * directions + lateral


def ingest(path: os.PathLike | str, crs=None):
    """A photogrammetry tool's cloud (Pix4D/ODM LAS, LAZ or PLY) as this sensor's product.

    Returns a `mapping.cloud.PointCloud` in WORLD coordinates (float64, in the
    file's CRS, or `crs` when given: a PLY's CRS comes from its `.prj`
    sidecar), with attribute sensor = camera. It is not SensorReturns: a
    reconstruction has no body frame and no per-point capture time (a "time"
    attribute in the file is kept as it is). A file with no CRS is refused
    (DESIGN.md: never a cloud whose frame is unknown); pass `crs=`.
    """
    from mapping.cloud import SENSOR_CODES
    from mapping.io import read_cloud

    cloud = read_cloud(path, crs=crs)  # CloudFileError names the file and the problem
    if cloud.crs is None:
        raise CameraError(f"{path}: the cloud has no CRS (no LAS WKT, no .prj sidecar); pass crs= to say its frame")
    cloud.attributes["sensor"] = np.full(len(cloud), SENSOR_CODES.index("camera"), dtype=np.uint8)
    return cloud
