"""The simulated world the agents fly over: a georeferenced, ray-castable scene that knows its true surface.

The scene is `mapping.sim.site.Site` (the collaborative reconstruction
paper's flight field: houses with gable roofs, a barn, trees, cars), grown by
what issue 6 asks for and Site lacks. Site's terrain, meshes and Open3D
RaycastingScene are reused as they are: `_WorldSite` subclasses it and
overrides only `height` (the terrain) and `objects` (the things standing on
it), the two places Site's scene is built from.

- **Terrain.** Site's gentle tilt and swell, plus hills (Gaussian bumps a few
  metres high, slopes below about 15 %), or a height grid taken from a real
  LAS file's ground points (`World.from_las`).
- **A lamppost** (a pole with an arm and a lamp head), and optional corner
  reflectors: point scatterers for the radar, too small to mesh.
- **Per-surface reflectivity** at the LiDAR's 905 nm (`Reflectivity`): ground,
  walls, roofs, the barn's dark roof, trees, cars, the lamppost.
- **Georeferencing.** The local frame is the UTM grid of the origin's zone
  moved to the origin: x = easting − E0, y = northing − N0, z = height − h0,
  so `world (UTM) = local + origin_utm` holds exactly. x is grid east and y
  grid north: they differ from a topocentric ENU frame at the origin by the
  grid convergence (Δλ·sin φ; zero on the central meridian, as at the
  default 15°E) and the UTM point scale (0.9996 near the central meridian),
  i.e. by a few centimetres per hundred metres. Use `local_to_lonlatalt` /
  `lonlatalt_to_local` to move between this frame and WGS84 exactly.
- **Truth.** `raycast`, `surface_height` (the top surface: the roof over a
  house) and `distance_to_surface` (unsigned distance to the mesh, for
  scoring a cloud) all query the same triangles the sensors see.

Sensors (`agents.sim.lidar`, `.camera`, `.radar`) share `Mount` (the
body-from-sensor extrinsic) and return `SensorReturns` in the body frame
(FLU: x forward, y left, z up), defined here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyproj
from pydantic import BaseModel, ConfigDict, Field, model_validator

from mapping.pose import Pose, matrix_to_quat
from mapping.sim.site import BARN, CAR, GROUND, HOUSE, TREE, Site, _merge, _place
from mapping.sim.site import KIND_NAMES as SITE_KIND_NAMES

LAMPPOST = 5
KIND_NAMES = (*SITE_KIND_NAMES, "lamppost")  # RayHits.kind codes; 255 is a miss
MISS = 255

_MODEL = ConfigDict(extra="forbid", frozen=True)
GROUND_MESH_STEP_M = 1.0  # the terrain mesh's vertex spacing: what the sensors see of `height`


class WorldError(ValueError):
    """A world that cannot be built or queried as asked (bad size, origin, file or query shape)."""


# --------------------------------------------------------------------------- what stands in the world


@dataclass(frozen=True)
class Hill:
    """A Gaussian bump on the terrain: height_m · exp(−r² / (2·sigma_m²))."""

    centre: tuple[float, float]
    height_m: float
    sigma_m: float

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r2 = (x - self.centre[0]) ** 2 + (y - self.centre[1]) ** 2
        return self.height_m * np.exp(-r2 / (2.0 * self.sigma_m**2))


@dataclass(frozen=True)
class HeightGrid:
    """A terrain sampled on a regular grid (a DEM), interpolated bilinearly and held constant past its edges.

    z[r, c] is the height at x = x0 + c·step, y = y0 + r·step (row 0 is the SOUTH edge here).
    """

    x0: float
    y0: float
    step: float
    z: np.ndarray

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ny, nx = self.z.shape
        fc = np.clip((x - self.x0) / self.step, 0.0, nx - 1.0)
        fr = np.clip((y - self.y0) / self.step, 0.0, ny - 1.0)
        c0 = np.minimum(np.floor(fc).astype(np.int64), nx - 2) if nx > 1 else np.zeros_like(fc, dtype=np.int64)
        r0 = np.minimum(np.floor(fr).astype(np.int64), ny - 2) if ny > 1 else np.zeros_like(fr, dtype=np.int64)
        c1, r1 = np.minimum(c0 + 1, nx - 1), np.minimum(r0 + 1, ny - 1)
        u, v = fc - c0, fr - r0
        z = self.z
        return (1 - u) * (1 - v) * z[r0, c0] + u * (1 - v) * z[r0, c1] + (1 - u) * v * z[r1, c0] + u * v * z[r1, c1]


@dataclass(frozen=True)
class Lamppost:
    """A street light: a pole, an arm at the top towards `heading_rad`, and a lamp head at its end."""

    centre: tuple[float, float]
    height_m: float = 6.0
    pole_radius_m: float = 0.08
    arm_m: float = 1.2
    heading_rad: float = 0.0

    @property
    def radius(self) -> float:
        """A circle around the footprint, the arm included (what Site uses to seat and space objects)."""
        return self.arm_m + 0.3

    def head(self, base_z: float) -> np.ndarray:
        """The lamp head's centre (x, y, z): the radar's strong point scatterer on this post."""
        c, s = np.cos(self.heading_rad), np.sin(self.heading_rad)
        return np.array(
            [self.centre[0] + self.arm_m * c, self.centre[1] + self.arm_m * s, base_z + self.height_m - 0.15]
        )

    def mesh(self, base_z: float) -> tuple[np.ndarray, np.ndarray]:
        import open3d as o3d  # heavy; only the meshes need it

        pole_h = self.height_m + 0.2  # the seat sinks 0.2 m into the ground (Site._base_z)
        pole = o3d.geometry.TriangleMesh.create_cylinder(self.pole_radius_m, pole_h, resolution=10)
        parts = [(np.asarray(pole.vertices) + [0.0, 0.0, base_z + pole_h / 2], np.asarray(pole.triangles))]
        arm = o3d.geometry.TriangleMesh.create_box(self.arm_m, 0.08, 0.08)
        parts.append(
            (np.asarray(arm.vertices) + [0.0, -0.04, base_z + self.height_m - 0.08], np.asarray(arm.triangles))
        )
        lamp = o3d.geometry.TriangleMesh.create_box(0.6, 0.3, 0.15)
        parts.append(
            (
                np.asarray(lamp.vertices) + [self.arm_m - 0.4, -0.15, base_z + self.height_m - 0.22],
                np.asarray(lamp.triangles),
            )
        )
        vertices, triangles = _merge(parts)
        return _place(vertices, self.centre, self.heading_rad), triangles


@dataclass(frozen=True)
class CornerReflector:
    """A trihedral corner reflector: a point scatterer for the radar (too small for the LiDAR mesh).

    `position` is local (x, y, z); z None puts it 0.3 m above the ground there.
    """

    position: tuple[float, float, float | None]
    rcs_m2: float = 10.0


class Reflectivity(BaseModel):
    """Diffuse reflectivity (albedo, 0–1) of each surface at the LiDAR's 905 nm.

    Typical figures: grass and soil 0.2–0.4, painted walls 0.5–0.7, roof tiles
    0.15–0.3, dark metal roofing 0.05 (the paper's figure 11: the barn's roof
    returned little), foliage 0.4–0.5 (near-IR), car paint 0.3, a galvanised pole 0.4.
    A roof is a house or barn face whose normal is within about 73° of vertical.
    """

    model_config = _MODEL

    ground: float = Field(0.30, ge=0, le=1, description="grass and soil")
    wall: float = Field(0.55, ge=0, le=1, description="house and barn walls")
    roof: float = Field(0.20, ge=0, le=1, description="house roofs")
    barn_roof: float = Field(0.05, ge=0, le=1, description="the barn's dark metal roof")
    tree: float = Field(0.45, ge=0, le=1, description="foliage and trunks")
    car: float = Field(0.30, ge=0, le=1, description="car bodies")
    lamppost: float = Field(0.40, ge=0, le=1, description="the lamppost")

    def of(self, kind: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Reflectivity per hit from its kind and unit normal; NaN on a miss."""
        by_kind = np.full(256, np.nan)
        by_kind[[GROUND, HOUSE, BARN, TREE, CAR, LAMPPOST]] = [
            self.ground,
            self.wall,
            self.wall,
            self.tree,
            self.car,
            self.lamppost,
        ]
        out = by_kind[kind]
        roof = np.abs(normal[:, 2]) > 0.3
        out = np.where(roof & (kind == HOUSE), self.roof, out)
        return np.where(roof & (kind == BARN), self.barn_roof, out)


@dataclass(frozen=True)
class _WorldSite(Site):
    """Site with the terrain and objects issue 6 adds; Site builds the meshes and the RaycastingScene from them."""

    swell: bool = True  # Site's gentle tilt and swell
    base_height_m: float = 0.0
    hills: tuple[Hill, ...] = ()
    grid: HeightGrid | None = None
    lampposts: tuple[Lamppost, ...] = ()

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        z = Site.height(self, x, y) if self.swell else np.zeros(np.broadcast(x, y).shape)
        z = z + self.base_height_m
        for hill in self.hills:
            z = z + hill.height(x, y)
        if self.grid is not None:
            z = z + self.grid.height(x, y)
        return z

    def objects(self):
        return Site.objects(self) + [(LAMPPOST, post) for post in self.lampposts]

    def _ground_mesh(self, step: float = GROUND_MESH_STEP_M, margin: float = 60.0):
        # Site's 2 m facets, every one split on the same diagonal, flatten the terrain's diagonal swell
        # (0.2 m over 37 m along x + y) by 3 %: a diagonal banding of ±1 cm in every DEM of this world. At
        # 1 m the mesh is within 1 mm (rms) of `height`, below any sensor's noise.
        return Site._ground_mesh(self, step, margin)


# --------------------------------------------------------------------------- ray casting results


@dataclass(frozen=True, eq=False)
class RayHits:
    """The first surface each ray meets, in the world's local frame. A miss has distance inf and NaN elsewhere."""

    distance: np.ndarray  # (N,) m along the unit ray; inf on a miss or beyond max_range_m
    point: np.ndarray  # (N, 3) local m
    normal: np.ndarray  # (N, 3) unit, facing the ray (n · d ≤ 0)
    kind: np.ndarray  # (N,) uint8: GROUND, HOUSE, BARN, TREE, CAR, LAMPPOST, or MISS (255)
    reflectivity: np.ndarray  # (N,) 0–1 at 905 nm (Reflectivity), NaN on a miss
    incidence_cos: np.ndarray  # (N,) |cos| of the ray-to-normal angle (1 head-on, 0 grazing), NaN on a miss

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.distance)


# --------------------------------------------------------------------------- the world


class World:
    """A georeferenced synthetic scene in local metres (the origin's UTM grid, moved to the origin).

    Build one with `World.generate` (the Motala-like flight field with hills and a
    lamppost), `World.from_las` (the ground of a real LAS file) or `World.build`
    (your own objects on a chosen terrain: test fixtures).
    """

    def __init__(
        self,
        site: _WorldSite,
        origin_lonlat_alt: tuple[float, float, float],
        reflectors: tuple[CornerReflector, ...] = (),
        reflectivity: Reflectivity | None = None,
        crs: pyproj.CRS | None = None,
    ):
        from mapping.geo import geodetic2utm, utm_crs_for_bounds

        lon, lat, alt = (float(v) for v in origin_lonlat_alt)
        if not (np.isfinite(lon) and np.isfinite(alt) and -80.0 <= lat <= 84.0 and -180.0 <= lon <= 180.0):
            raise WorldError(
                f"origin (lon {lon}, lat {lat}, alt {alt}) must be finite, with latitude in the UTM band 80°S–84°N"
            )
        self.site = site
        self.reflectivity = reflectivity or Reflectivity()
        self.origin_lonlat_alt = (lon, lat, alt)
        self.crs: pyproj.CRS = crs if crs is not None else utm_crs_for_bounds(lon, lat, lon, lat)
        e, n, h = geodetic2utm(lon, lat, alt, self.crs)
        self.origin_utm = np.array([float(e), float(n), float(h)])
        self.origin_utm.flags.writeable = False
        self.reflectors = tuple(
            r
            if r.position[2] is not None
            else replace(
                r,
                position=(
                    r.position[0],
                    r.position[1],
                    float(site.height(np.array([r.position[0]]), np.array([r.position[1]]))[0]) + 0.3,
                ),
            )
            for r in reflectors
        )

    # ---- construction -------------------------------------------------------------------------

    @classmethod
    def generate(
        cls,
        seed: int = 0,
        size_m: tuple[float, float] = (240.0, 160.0),
        origin_lonlat: tuple[float, float] = (15.0, 58.5),
        *,
        origin_alt_m: float = 120.0,
        hills: int = 3,
        lampposts: int = 1,
        reflectors: tuple[CornerReflector, ...] = (),
    ) -> World:
        """Site.generate(seed, size_m) on hilly ground, with `lampposts` street lights; origin = the SW corner.

        The default origin is near Motala (15.0°E, 58.5°N, on UTM 33N's central
        meridian); `origin_alt_m` is its ellipsoidal height.
        """
        try:
            base = _WorldSite.generate(seed, size_m)
        except ValueError as exc:
            raise WorldError(str(exc)) from None
        rng = np.random.default_rng([seed, 6])
        width, depth = size_m
        hill_list = tuple(
            Hill(
                (float(rng.uniform(0.1, 0.9) * width), float(rng.uniform(0.1, 0.9) * depth)),
                float(rng.uniform(2.5, 6.0)),
                float(rng.uniform(22.0, 38.0)),
            )
            for _ in range(hills)
        )
        taken = [(obj.centre, obj.radius) for _, obj in base.objects()]
        posts = []
        for _ in range(lampposts):
            for _ in range(500):
                centre = (float(rng.uniform(10, width - 10)), float(rng.uniform(10, depth - 10)))
                if all(np.hypot(centre[0] - c[0], centre[1] - c[1]) > r + 3.0 for c, r in taken):
                    post = Lamppost(centre, heading_rad=float(rng.uniform(0, 2 * np.pi)))
                    posts.append(post)
                    taken.append((centre, post.radius))
                    break
        site = replace(base, hills=hill_list, lampposts=tuple(posts))
        return cls(site, (*origin_lonlat, origin_alt_m), reflectors)

    @classmethod
    def build(
        cls,
        size_m: tuple[float, float] = (100.0, 80.0),
        *,
        origin_lonlat_alt=(15.0, 58.5, 120.0),
        ground_height_m: float = 0.0,
        swell: bool = False,
        hills: tuple[Hill, ...] = (),
        houses=(),
        trees=(),
        cars=(),
        lampposts: tuple[Lamppost, ...] = (),
        reflectors: tuple[CornerReflector, ...] = (),
        reflectivity: Reflectivity | None = None,
    ) -> World:
        """A world of exactly the objects given (mapping.sim.site House/Tree/Car, Lamppost) on a chosen terrain.

        By default the ground is flat at `ground_height_m`: a fixture whose answers are known.
        """
        if min(size_m) <= 0:
            raise WorldError(f"size_m must be positive, got {size_m}")
        site = _WorldSite(
            tuple(float(s) for s in size_m),
            tuple(houses),
            tuple(trees),
            tuple(cars),
            swell=swell,
            base_height_m=float(ground_height_m),
            hills=tuple(hills),
            lampposts=tuple(lampposts),
        )
        return cls(site, origin_lonlat_alt, reflectors, reflectivity)

    @classmethod
    def from_las(
        cls,
        path: os.PathLike | str,
        *,
        resolution_m: float = 2.0,
        crs=None,
        lampposts: tuple[Lamppost, ...] = (),
        reflectors: tuple[CornerReflector, ...] = (),
    ) -> World:
        """A world whose terrain is the DEM of a real LAS/LAZ file's ground points (class 2; all points if unclassified).

        The points are projected into the UTM zone of their centre (mapping.geo;
        a 2-D CRS's heights are in its horizontal unit, so autzen_trim's feet
        become metres, as `mapping.cloud.crs_units` gives them), gridded with
        `mapping.terrain.dem.build_dem` at `resolution_m` (holes filled from the
        TIN, cells outside the hull take the nearest value). The origin is the
        ground's south-west corner at its lowest height (rounded down to a
        metre), so local z is height above that, in the file's vertical datum.
        `crs` overrides or supplies the file's CRS.
        """
        from scipy import ndimage

        from mapping.cloud import GROUND_CLASS, CloudError, crs_units
        from mapping.geo import reproject_xyz, utm2geodetic, utm_crs_for_xyz
        from mapping.io import read_cloud
        from mapping.terrain.dem import DEMConfig, build_dem

        path = Path(path)
        cloud = read_cloud(path, crs=crs)  # CloudFileError (a ValueError) names the file
        if cloud.crs is None:
            raise WorldError(f"{path}: the file has no CRS; pass crs= to say what its coordinates are")
        try:
            crs_units(cloud.crs)  # a geographic CRS has no metric unit: refused with the reason
        except CloudError as exc:
            raise WorldError(f"{path}: {exc}") from None
        xyz = cloud.world_xyz
        classes = cloud.attributes.get("classification")
        if classes is not None and np.any(classes == GROUND_CLASS):
            xyz = xyz[classes == GROUND_CLASS]
        utm = utm_crs_for_xyz(xyz, cloud.crs)
        metres = reproject_xyz(xyz, cloud.crs, utm)
        e0, n0 = np.floor(metres[:, :2].min(axis=0))
        h0 = float(np.floor(metres[:, 2].min()))
        local = metres - [e0, n0, h0]
        # A world needs ground everywhere: the whole TIN, not terrain's unknown beyond 3 cells of data.
        dem = build_dem(local, resolution_m, config=DEMConfig(max_fill_distance_cells=None))
        elevation = dem.elevation[::-1]  # build_dem's row 0 is north; HeightGrid's is south
        missing = ~np.isfinite(elevation)
        if missing.all():
            raise WorldError(f"{path}: no ground heights to build a terrain from")
        if missing.any():
            nearest = ndimage.distance_transform_edt(missing, return_distances=False, return_indices=True)
            elevation = elevation[tuple(nearest)]
        x_c, y_c = dem.grid.centres()
        grid = HeightGrid(float(x_c[0]), float(y_c[-1]), dem.grid.resolution, np.ascontiguousarray(elevation))
        size = (float(local[:, 0].max()), float(local[:, 1].max()))
        site = _WorldSite(size, (), (), (), swell=False, grid=grid, lampposts=tuple(lampposts))
        lon, lat, h = utm2geodetic(e0, n0, h0, utm)
        return cls(site, (float(lon), float(lat), float(h)), reflectors, crs=utm)

    # ---- georeferencing -----------------------------------------------------------------------

    @property
    def size_m(self) -> tuple[float, float]:
        return self.site.size_m

    def local_to_utm(self, xyz_local: np.ndarray) -> np.ndarray:
        """Local points (N×3) as UTM easting, northing, height in `crs`: + origin_utm, exactly."""
        return _points(xyz_local, "xyz_local") + self.origin_utm

    def utm_to_local(self, xyz_utm: np.ndarray) -> np.ndarray:
        return _points(xyz_utm, "xyz_utm") - self.origin_utm

    def local_to_lonlatalt(self, xyz_local: np.ndarray) -> np.ndarray:
        """Local points (N×3) as WGS84 lon, lat (degrees) and height (m, the origin's altitude reference)."""
        from mapping.geo import utm2geodetic

        u = self.local_to_utm(xyz_local)
        return np.column_stack(utm2geodetic(u[:, 0], u[:, 1], u[:, 2], self.crs))

    def lonlatalt_to_local(self, lonlatalt: np.ndarray) -> np.ndarray:
        from mapping.geo import geodetic2utm

        p = _points(lonlatalt, "lonlatalt")
        return np.column_stack(geodetic2utm(p[:, 0], p[:, 1], p[:, 2], self.crs)) - self.origin_utm

    # ---- truth --------------------------------------------------------------------------------

    def raycast(self, origins_local: np.ndarray, directions_local: np.ndarray, max_range_m: float = np.inf) -> RayHits:
        """The first hit of each ray (origins and directions N×3; directions need not be unit) within `max_range_m`."""
        o = _points(origins_local, "origins_local")
        d = _points(directions_local, "directions_local")
        if len(o) != len(d):
            raise WorldError(f"{len(o)} ray origins but {len(d)} directions")
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        if np.any(norm < 1e-12):
            raise WorldError("a ray direction is the zero vector")
        d = d / norm
        if len(o) == 0:
            return RayHits(
                np.empty(0), np.empty((0, 3)), np.empty((0, 3)), np.empty(0, np.uint8), np.empty(0), np.empty(0)
            )
        distance, kind, normal = self.site.cast(o, d)
        beyond = distance > max_range_m
        distance = np.where(beyond, np.inf, distance)
        hit = np.isfinite(distance)
        kind = np.where(hit, kind, MISS).astype(np.uint8)
        facing = np.einsum("ij,ij->i", normal, d)
        normal = np.where((facing > 0)[:, None], -normal, normal)
        normal[~hit] = np.nan
        point = np.where(hit[:, None], o + np.where(hit, distance, 0.0)[:, None] * d, np.nan)
        reflectivity = np.where(hit, self.reflectivity.of(kind, np.nan_to_num(normal)), np.nan)
        return RayHits(distance, point, normal, kind, reflectivity, np.where(hit, np.abs(facing), np.nan))

    def surface_height(self, x_local, y_local) -> np.ndarray:
        """The true top surface z at (x, y): the roof over a house, a crown over a tree, else the ground."""
        x, y = np.broadcast_arrays(np.asarray(x_local, dtype=np.float64), np.asarray(y_local, dtype=np.float64))
        top = self._top_z() + 10.0
        o = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, top)])
        hits = self.raycast(o, np.tile([0.0, 0.0, -1.0], (x.size, 1)))
        return (top - hits.distance).reshape(x.shape)

    def ground_height(self, x_local, y_local) -> np.ndarray:
        """The terrain alone (what the ground mesh samples; objects stand on it)."""
        return self.site.height(np.asarray(x_local, dtype=np.float64), np.asarray(y_local, dtype=np.float64))

    def distance_to_surface(self, points_local: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) from each point (N×3, local) to the nearest triangle of the world: a cloud's error."""
        import open3d as o3d

        p = _points(points_local, "points_local")
        if len(p) == 0:
            return np.empty(0)
        scene, _ = self.site._raycasting_scene()  # Site's own scene: the triangles the sensors see
        # float32 queries: relative to local coordinates of a few hundred metres they keep ~10 µm.
        return scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy().astype(np.float64)

    def point_scatterers(self) -> tuple[np.ndarray, np.ndarray]:
        """(K×3 local positions, K radar cross-sections m²): corner reflectors and lamp heads (1 m² each)."""
        if "_scatterers" not in self.__dict__:  # asked once per radar frame: the lamp's seat costs a ground query
            self.__dict__["_scatterers"] = self._point_scatterers()
        return self.__dict__["_scatterers"]

    def _point_scatterers(self) -> tuple[np.ndarray, np.ndarray]:
        positions = [np.asarray(r.position, dtype=np.float64) for r in self.reflectors]
        rcs = [r.rcs_m2 for r in self.reflectors]
        for post in self.site.lampposts:
            positions.append(post.head(self.site._base_z(post)))
            rcs.append(1.0)
        if not positions:
            return np.empty((0, 3)), np.empty(0)
        return np.vstack(positions), np.asarray(rcs, dtype=np.float64)

    def _top_z(self) -> float:
        if "top_z" not in self.__dict__:
            w, d = self.size_m
            gx, gy = np.meshgrid(np.linspace(-60, w + 60, 60), np.linspace(-60, d + 60, 60))
            ground_top = float(self.site.height(gx, gy).max())
            tallest = max(
                [h.ridge_height for h in self.site.houses]
                + [t.height for t in self.site.trees]
                + [p.height_m for p in self.site.lampposts]
                + [0.0]
            )
            self.__dict__["top_z"] = ground_top + tallest + 5.0
        return self.__dict__["top_z"]

    def __repr__(self) -> str:
        lon, lat, alt = self.origin_lonlat_alt
        s = self.site
        return (
            f"World({s.size_m[0]:g}×{s.size_m[1]:g} m at lon {lon:.6f}, lat {lat:.6f}, alt {alt:g} m, "
            f"{self.crs.name}; {len(s.houses)} houses, {len(s.trees)} trees, {len(s.cars)} cars, "
            f"{len(s.lampposts)} lampposts, {len(s.hills)} hills, {len(self.reflectors)} reflectors)"
        )


def _points(a, name: str) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim == 1 and p.shape == (3,):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise WorldError(f"{name} must be N×3, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise WorldError(f"{name} has non-finite values")
    return p


# --------------------------------------------------------------------------- what sensors share


class Mount(BaseModel):
    """Where a sensor sits on the body: the body-from-sensor extrinsic (body FLU: x forward, y left, z up).

    The rotation is either `rpy_deg` (roll about x, pitch about y, yaw about
    z, applied as R = Rz(yaw)·Ry(pitch)·Rx(roll)) or `quaternion_wxyz`
    (scalar-first, active), not both.
    """

    model_config = _MODEL

    xyz_m: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="sensor origin in the body frame, m")
    rpy_deg: tuple[float, float, float] | None = Field(None, description="roll, pitch, yaw of the sensor, degrees")
    quaternion_wxyz: tuple[float, float, float, float] | None = Field(
        None, description="body-from-sensor rotation, scalar-first (instead of rpy_deg)"
    )

    @model_validator(mode="after")
    def _one_rotation(self) -> Mount:
        if self.rpy_deg is not None and self.quaternion_wxyz is not None:
            raise ValueError("give the mount's rotation as rpy_deg or as quaternion_wxyz, not both")
        if self.quaternion_wxyz is not None and not np.linalg.norm(self.quaternion_wxyz) > 1e-9:
            raise ValueError("quaternion_wxyz must not be zero")
        return self

    @classmethod
    def from_matrix(cls, body_from_sensor: np.ndarray, xyz_m=(0.0, 0.0, 0.0)) -> Mount:
        """A mount from a 3×3 rotation whose columns are the sensor's axes in the body frame."""
        q = matrix_to_quat(np.asarray(body_from_sensor, dtype=np.float64))
        return cls(xyz_m=tuple(float(v) for v in xyz_m), quaternion_wxyz=tuple(float(v) for v in q))

    def pose(self) -> Pose:
        """body-from-sensor as a Pose (what mapping.integrate calls the extrinsic)."""
        if self.quaternion_wxyz is not None:
            return Pose(np.asarray(self.quaternion_wxyz), np.asarray(self.xyz_m))
        roll, pitch, yaw = np.radians(self.rpy_deg or (0.0, 0.0, 0.0))
        cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return Pose(matrix_to_quat(rz @ ry @ rx), np.asarray(self.xyz_m))


@dataclass(frozen=True, eq=False)
class SensorReturns:
    """What every sensor model returns: points in the BODY frame (FLU), each with its capture time.

    The mount is already undone (body, not sensor, frame), so georeferencing is
    `mapping.integrate.integrate_points(points_body, times, Pose.identity(), trajectory)`
    with the trajectory (world-from-body) the points were taken on. `times`
    are seconds on the trajectory's clock.
    """

    points_body: np.ndarray  # (N, 3) float64 m
    times: np.ndarray  # (N,) float64 s
    intensity: np.ndarray | None  # (N,): LiDAR remission 0–1, camera None, radar SNR dB
    sensor: str  # "lidar" | "camera" | "radar"
    # Per-point extras, e.g. radar "velocity", "frame"; every sensor gives "sigma", its expected 1σ vertical error (m).
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = np.asarray(self.points_body, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(self.times, dtype=np.float64).reshape(-1)
        if len(t) != len(p):
            raise ValueError(f"{len(p)} points but {len(t)} timestamps")
        object.__setattr__(self, "points_body", p)
        object.__setattr__(self, "times", t)
        if self.intensity is not None:
            object.__setattr__(self, "intensity", np.asarray(self.intensity, dtype=np.float64).reshape(-1))

    def __len__(self) -> int:
        return len(self.points_body)

    def to_point_cloud(self):
        """A body-frame PointCloud (crs None: it is not yet in the world) with time, sensor and intensity/snr."""
        from mapping.cloud import SENSOR_CODES, PointCloud

        attributes = {"time": self.times, "sensor": np.full(len(self), SENSOR_CODES.index(self.sensor), np.uint8)}
        if self.intensity is not None:
            attributes["snr" if self.sensor == "radar" else "intensity"] = self.intensity
        for name in ("velocity", "frame", "sigma"):
            if name in self.extra:
                attributes[name] = self.extra[name]
        return PointCloud(self.points_body, None, None, attributes)


def sensor_rays(trajectory, times: np.ndarray, mount: Mount, directions_sensor: np.ndarray):
    """World origins and directions of sensor rays (one per time) on the trajectory, and the body poses used.

    Returns (origins N×3, directions N×3, R_wb N×3×3, t_wb N×3): the sensor pose is world_from_body(t) · mount.
    """
    r_wb, t_wb = trajectory.at(times)
    extrinsic = mount.pose()
    r_bs = extrinsic.rotation_matrix
    d_body = directions_sensor @ r_bs.T
    origins = np.einsum("nij,j->ni", r_wb, extrinsic.translation) + t_wb
    directions = np.einsum("nij,nj->ni", r_wb, d_body)
    return origins, directions, r_wb, t_wb


def world_to_body(points_world: np.ndarray, r_wb: np.ndarray, t_wb: np.ndarray) -> np.ndarray:
    """World points (N×3) into the body frame of their own poses: R_wbᵀ · (p − t)."""
    return np.einsum("nji,nj->ni", r_wb, points_world - t_wb)
