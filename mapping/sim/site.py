"""The collaborative reconstruction paper's test site, synthesised: houses, a barn, trees and cars on a flight field.

The paper (section 5, Experiments I and II) aligned a sparse vision cloud
from a fixed-wing UAV's camera to a dense laser cloud from an RMAX helicopter's
SICK LMS511 2D line scanner, over a flight field near Motala with several
houses and trees. In Experiment II the scene had changed between the flights:
the vegetation, where the cars stood, and a small house. This module builds
such a site as triangle meshes with a known geometry, and samples both clouds
from it by ray casting (Open3D's RaycastingScene), so that occlusion, strips
and shadows come out of the geometry rather than being drawn.

The site, in local metres (x east, y north, z up, ground near 0):

- **Ground.** Gentle terrain: a 0.8 % / 0.5 % tilt and a swell of about
  ±0.8 m over some 100 m. A dominant ground plane, as the paper notes.
- **Houses.** Boxes with gable roofs (ridge along the long side, eaves
  overhanging by 0.4 m); one or two of them small (a shed or cabin).
- **A barn.** A large gable-roofed box.
- **Trees.** A trunk and a crown: an ellipsoid with a second, offset blob
  (broadleaf) or a cone (conifer), in groves and scattered.
- **Cars.** Two stacked boxes: body to 0.9 m, cabin to 1.5 m.

`laser_scan` flies the helicopter's strips: lawnmower lines at 48 m
(figure 8), the scan plane perpendicular to the track, one line of returns
per scan. A return is the first surface a ray meets within 80 m; grazing
returns and some of the barn's roof are lost (the paper's figure 11 notes
missing roof and barn returns). The noise is peaky: 2 cm along the ray, and
returns from a crown lie a little inside it.

`vision_cloud` is photogrammetric-like: points spread evenly over what the
camera track at 100 m sees (roofs, ground, the walls facing a camera); noise
spread wider (along the viewing ray, growing with the squared range, with a
heavy tail and a few gross mismatches), and vegetation reconstructed poorly.
It covers a wider area around the laser's, off-centre (the camera maps the
surroundings, the helicopter an area of interest within them), so only part
of it overlaps the laser cloud.

`Site.changed` gives the scene at the time of the other flight: cars moved,
removed or added, trees removed, grown or shrunk, bushes added, and one small
house gone (Experiment II).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

# What each point hit; the codes of SiteScan.kind.
GROUND, HOUSE, BARN, TREE, CAR = 0, 1, 2, 3, 4
KIND_NAMES = ("ground", "house", "barn", "tree", "car")

# The paper's Exp. II cloud sizes: the laser cloud (its figure 18) and the vision cloud's house area (figure 19).
PAPER_LASER_POINTS = 568_839
PAPER_VISION_POINTS = 163_595

Area = tuple[float, float, float, float]  # x0, y0, x1, y1 in local metres


class SiteScan(NamedTuple):
    """One simulated cloud and what produced each point."""

    xyz_m: np.ndarray  # N×3 float64 local metres
    kind: np.ndarray  # uint8 per point: GROUND, HOUSE, BARN, TREE or CAR (what the ray hit, before noise)
    sensor_m: np.ndarray  # N×3: where the scanner or camera was when it saw the point
    area: Area  # the rectangle the cloud covers


@dataclass(frozen=True)
class House:
    """A box with a gable roof; the ridge runs along `length`. `kind` is HOUSE or BARN."""

    centre: tuple[float, float]
    heading_rad: float  # direction of the ridge, from east, anticlockwise
    length: float
    width: float
    eave_height: float
    ridge_height: float
    overhang: float = 0.4
    small: bool = False  # a shed or cabin: what Site.changed may remove
    kind: int = HOUSE

    @property
    def radius(self) -> float:
        """The radius of a circle around the footprint, eaves included."""
        return 0.5 * float(np.hypot(self.length, self.width)) + self.overhang

    def mesh(self, base_z: float) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, triangles) of the walls and the roof, standing on `base_z`."""
        walls_v, walls_t = _box_mesh(self.length, self.width, base_z, base_z + self.eave_height)
        hl, hw = self.length / 2 + self.overhang, self.width / 2 + self.overhang
        # The roof's slope is kept where the eaves reach out past the walls.
        eave_z = base_z + self.eave_height - self.overhang * (self.ridge_height - self.eave_height) / (self.width / 2)
        ridge_z = base_z + self.ridge_height
        roof_v = np.array(
            [
                [-hl, -hw, eave_z],
                [hl, -hw, eave_z],
                [hl, hw, eave_z],
                [-hl, hw, eave_z],
                [-hl, 0.0, ridge_z],
                [hl, 0.0, ridge_z],
            ]
        )
        roof_t = np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]])
        # Gable ends: the wall triangles between the eave line and the ridge, above the box.
        gl = self.length / 2
        gable_v = np.array(
            [
                [-gl, -self.width / 2, base_z + self.eave_height],
                [-gl, self.width / 2, base_z + self.eave_height],
                [-gl, 0.0, ridge_z],
                [gl, -self.width / 2, base_z + self.eave_height],
                [gl, self.width / 2, base_z + self.eave_height],
                [gl, 0.0, ridge_z],
            ]
        )
        gable_t = np.array([[0, 1, 2], [3, 4, 5]])
        vertices, triangles = _merge([(walls_v, walls_t), (roof_v, roof_t), (gable_v, gable_t)])
        return _place(vertices, self.centre, self.heading_rad), triangles


@dataclass(frozen=True)
class Tree:
    """A trunk and a crown: an ellipsoid with a side blob (broadleaf) or a cone (conifer)."""

    centre: tuple[float, float]
    height: float  # top of the crown above the ground
    crown_radius: float
    conifer: bool = False
    blob: tuple[float, float, float] = (0.0, 0.0, 0.7)  # the side blob's offset (x, y in crown radii) and size

    @property
    def radius(self) -> float:
        return self.crown_radius * (1.0 + abs(self.blob[0]) + abs(self.blob[1]))

    def mesh(self, base_z: float) -> tuple[np.ndarray, np.ndarray]:
        import open3d as o3d  # heavy; only the meshes need it

        trunk_r = 0.08 + 0.04 * self.crown_radius
        if self.conifer:
            crown_base = 0.25 * self.height
            cone = o3d.geometry.TriangleMesh.create_cone(self.crown_radius, self.height - crown_base, resolution=10)
            parts = [(np.asarray(cone.vertices) + [0, 0, base_z + crown_base], np.asarray(cone.triangles))]
            trunk_top = crown_base + 0.5
        else:
            crown_half = min(0.5 * self.height - 0.5, 1.1 * self.crown_radius)
            crown_z = base_z + self.height - crown_half
            sphere = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=8)
            unit, tris = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
            parts = [(unit * [self.crown_radius, self.crown_radius, crown_half] + [0, 0, crown_z], tris)]
            bx, by, size = self.blob
            r = size * self.crown_radius
            parts.append(
                (
                    unit * [r, r, 0.8 * r]
                    + [bx * self.crown_radius, by * self.crown_radius, crown_z - 0.3 * crown_half],
                    tris,
                )
            )
            trunk_top = self.height - crown_half
        trunk = o3d.geometry.TriangleMesh.create_cylinder(trunk_r, trunk_top + 0.5, resolution=8)
        trunk_z = base_z - 0.5 + (trunk_top + 0.5) / 2  # the cylinder is centred on its axis
        parts.append((np.asarray(trunk.vertices) + [0, 0, trunk_z], np.asarray(trunk.triangles)))
        vertices, triangles = _merge(parts)
        return vertices + [self.centre[0], self.centre[1], 0.0], triangles


@dataclass(frozen=True)
class Car:
    """A car as two stacked boxes: a body to 0.9 m and a cabin to 1.5 m over the middle 55 % of its length."""

    centre: tuple[float, float]
    heading_rad: float
    length: float = 4.5
    width: float = 1.8

    @property
    def radius(self) -> float:
        return 0.5 * float(np.hypot(self.length, self.width))

    def mesh(self, base_z: float) -> tuple[np.ndarray, np.ndarray]:
        body = _box_mesh(self.length, self.width, base_z, base_z + 0.9)
        cabin = _box_mesh(0.55 * self.length, self.width - 0.1, base_z + 0.9, base_z + 1.5)
        vertices, triangles = _merge([body, cabin])
        return _place(vertices, self.centre, self.heading_rad), triangles


@dataclass(frozen=True)
class Site:
    """The scene; build one with `Site.generate(seed)`. Lengths in metres."""

    size_m: tuple[float, float]
    houses: tuple[House, ...]  # the barn too (kind BARN)
    trees: tuple[Tree, ...]
    cars: tuple[Car, ...]
    terrain_phase: tuple[float, float] = (0.0, 0.0)
    # The ray-casting scene, built on first use.
    _scene: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    @classmethod
    def generate(cls, seed: int = 0, size_m: tuple[float, float] = (240.0, 160.0)) -> Site:
        """A site with a barn, six houses, two small ones, about forty trees and ten cars, laid out by `seed`."""
        width, depth = size_m
        if width < 80 or depth < 60:
            raise ValueError(f"size_m must be at least 80 × 60 m to hold the site's buildings, got {size_m}")
        rng = np.random.default_rng(seed)
        placed: list[tuple[float, float, float]] = []  # (x, y, radius) of what stands already
        road = rng.uniform(-0.3, 0.3)  # the houses share a street direction

        def spot(radius: float, clearance: float, near=None, spread=0.0, margin=12.0, tries=400):
            for _ in range(tries):
                if near is None:
                    x, y = rng.uniform(margin, width - margin), rng.uniform(margin, depth - margin)
                else:
                    x, y = rng.normal(near, spread)
                    if not (margin <= x <= width - margin and margin <= y <= depth - margin):
                        continue
                if all(np.hypot(x - px, y - py) > radius + pr + clearance for px, py, pr in placed):
                    placed.append((x, y, radius))
                    return float(x), float(y)
            return None

        houses = []
        barn = House(
            (0.0, 0.0),
            road + rng.normal(0, 0.05),
            rng.uniform(22, 28),
            rng.uniform(11, 14),
            rng.uniform(4.2, 5.0),
            rng.uniform(7.5, 8.8),
            kind=BARN,
        )
        houses.append(replace(barn, centre=spot(barn.radius, 8.0)))
        for k in range(8):
            small = k >= 6
            heading = road + rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.04)
            if small:
                house = House(
                    (0.0, 0.0),
                    heading,
                    rng.uniform(4.0, 5.5),
                    rng.uniform(3.0, 4.0),
                    rng.uniform(2.1, 2.5),
                    rng.uniform(3.1, 3.7),
                    overhang=0.25,
                    small=True,
                )
            else:
                house = House(
                    (0.0, 0.0),
                    heading,
                    rng.uniform(9, 14),
                    rng.uniform(7, 9.5),
                    rng.uniform(2.6, 3.4),
                    rng.uniform(5.2, 6.8),
                )
            centre = spot(house.radius, 5.0)
            if centre is not None:
                houses.append(replace(house, centre=centre))

        trees = []
        groves = [(rng.uniform(20, width - 20), rng.uniform(20, depth - 20)) for _ in range(4)]
        for k in range(42):
            tree = _random_tree(rng)
            near = groves[k % len(groves)] if k < 28 else None
            centre = spot(tree.radius, 0.5, near=near, spread=9.0, margin=4.0)
            if centre is not None:
                trees.append(replace(tree, centre=centre))

        cars = []
        for k in range(10):
            house = houses[1 + k % (len(houses) - 1)]
            heading = float(rng.uniform(0, 2 * np.pi))
            centre = spot(2.5, 0.8, near=house.centre, spread=house.radius + 4.0, margin=4.0)
            if centre is not None:
                cars.append(Car(centre, heading))
        return cls(
            size_m,
            tuple(houses),
            tuple(trees),
            tuple(cars),
            (float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))),
        )

    def changed(self, seed: int = 1) -> Site:
        """The site at another time (Exp. II): cars moved, gone or new; vegetation altered; a small house gone."""
        rng = np.random.default_rng(seed)
        width, depth = self.size_m
        houses = list(self.houses)
        small = [k for k, h in enumerate(houses) if h.small]
        if small:
            del houses[small[int(rng.integers(len(small)))]]
        standing = [(h.centre, h.radius) for h in houses]

        def free(centre, radius, others):
            x, y = centre
            inside = 4.0 <= x <= width - 4.0 and 4.0 <= y <= depth - 4.0
            return inside and all(np.hypot(x - c[0], y - c[1]) > radius + r + 0.8 for c, r in others)

        cars: list[Car] = []
        for car in self.cars:
            if rng.random() < 0.2:
                continue  # driven away
            for _ in range(100):
                step, direction = rng.uniform(3.0, 15.0), rng.uniform(0, 2 * np.pi)
                centre = (car.centre[0] + step * np.cos(direction), car.centre[1] + step * np.sin(direction))
                if free(centre, car.radius, standing + [(c.centre, c.radius) for c in cars]):
                    cars.append(replace(car, centre=centre, heading_rad=float(rng.uniform(0, 2 * np.pi))))
                    break
        for _ in range(2):  # visitors
            for _ in range(100):
                anchor = houses[int(rng.integers(len(houses)))]
                centre = tuple(rng.normal(anchor.centre, anchor.radius + 4.0))
                if free(centre, 2.5, standing + [(c.centre, c.radius) for c in cars]):
                    cars.append(Car(centre, float(rng.uniform(0, 2 * np.pi))))
                    break

        trees = []
        for tree in self.trees:
            if rng.random() < 0.15:
                continue  # felled
            grow = rng.uniform(0.8, 1.2)
            height = tree.height * rng.uniform(0.93, 1.07)
            trees.append(replace(tree, crown_radius=tree.crown_radius * grow, height=height))
        occupied = standing + [(c.centre, c.radius) for c in cars] + [(t.centre, t.radius) for t in trees]
        for _ in range(8):  # new bushes
            for _ in range(100):
                radius = rng.uniform(0.9, 1.6)
                centre = (rng.uniform(8, width - 8), rng.uniform(8, depth - 8))
                if free(centre, radius, occupied):
                    bush = Tree(centre, rng.uniform(1.6, 2.8), radius, blob=(0.5, 0.2, 0.6))
                    trees.append(bush)
                    occupied.append((centre, bush.radius))
                    break
        return Site(self.size_m, tuple(houses), tuple(trees), tuple(cars), self.terrain_phase)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The ground elevation at (x, y)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        px, py = self.terrain_phase
        swell = 0.6 * np.sin(2 * np.pi * x / 110.0 + px) * np.cos(2 * np.pi * y / 90.0 + py)
        swell += 0.2 * np.sin(2 * np.pi * (x + y) / 37.0 + py)
        return 0.008 * x + 0.005 * y + swell

    def objects(self) -> list[tuple[int, House | Tree | Car]]:
        """(kind, object) for everything standing on the ground."""
        return [(h.kind, h) for h in self.houses] + [(TREE, t) for t in self.trees] + [(CAR, c) for c in self.cars]

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, kind, unit surface normal) of the first hit of each ray; distance is inf on a miss.

        `directions` must be unit vectors; kind is 255 on a miss.
        """
        import open3d as o3d

        scene, kinds = self._raycasting_scene()
        rays = np.hstack([origins, directions]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        distance = hit["t_hit"].numpy().astype(np.float64)
        ids = hit["geometry_ids"].numpy().astype(np.int64)
        missed = ~np.isfinite(distance)
        kind = np.where(missed, 255, kinds[np.where(missed, 0, ids)]).astype(np.uint8)
        return distance, kind, hit["primitive_normals"].numpy().astype(np.float64)

    def _raycasting_scene(self):
        if "scene" not in self._scene:  # a frozen dataclass may still fill its own cache
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            kinds = [GROUND]
            scene.add_triangles(*_as_tensors(*self._ground_mesh()))
            for kind, obj in self.objects():
                base = self._base_z(obj)
                scene.add_triangles(*_as_tensors(*obj.mesh(base)))
                kinds.append(kind)
            self._scene["scene"], self._scene["kinds"] = scene, np.array(kinds, dtype=np.uint8)
        return self._scene["scene"], self._scene["kinds"]

    def _ground_mesh(self, step: float = 2.0, margin: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
        width, depth = self.size_m
        xs = np.arange(-margin, width + margin + step, step)
        ys = np.arange(-margin, depth + margin + step, step)
        gx, gy = np.meshgrid(xs, ys)
        vertices = np.column_stack([gx.ravel(), gy.ravel(), self.height(gx, gy).ravel()])
        nx = len(xs)
        i, j = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx - 1), indexing="ij")
        a = (i * nx + j).ravel()
        triangles = np.concatenate([np.column_stack([a, a + 1, a + nx + 1]), np.column_stack([a, a + nx + 1, a + nx])])
        return vertices, triangles

    def _base_z(self, obj) -> float:
        """Where an object stands: the lowest ground under its footprint, a little sunk so no gap shows."""
        angle = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        r = 0.7 * obj.radius
        x = obj.centre[0] + np.append(r * np.cos(angle), 0.0)
        y = obj.centre[1] + np.append(r * np.sin(angle), 0.0)
        return float(self.height(x, y).min()) - 0.2


@dataclass(frozen=True)
class LaserConfig:
    """The RMAX's SICK LMS511 on lawnmower strips (section 4.1, figure 8). Angles in degrees, lengths in metres."""

    area_fraction: Area = (0.12, 0.14, 0.68, 0.86)  # the strips' area, as fractions of the site's size
    altitude_m: float = 48.0
    strip_spacing_m: float = 40.0
    line_spacing_m: float = 0.8  # along the track, between scan lines (speed / scan rate)
    angle_step_deg: float = 0.25
    half_fov_deg: float = 60.0  # of the 190°, the part that reaches the ground within range is used
    max_range_m: float = 80.0
    range_sigma_m: float = 0.02
    attitude_wobble_deg: float = 1.0  # slow roll and pitch of the helicopter
    min_incidence_cos: float = 0.12  # grazing returns are lost
    dropout: float = 0.02
    barn_roof_dropout: float = 0.5  # a non-reflective roof (figure 11)
    crown_depth_m: float = 0.5  # mean depth of a return inside a crown


@dataclass(frozen=True)
class VisionConfig:
    """A fixed-wing camera track at 100 m and a photogrammetric reconstruction (section 3.2, figure 8)."""

    area_fraction: Area = (0.09, 0.05, 0.73, 0.93)  # around the laser's, off-centre: a partial overlap
    points_per_m2: float = 2.2
    altitude_m: float = 100.0
    track_spacing_m: float = 45.0
    along_track_m: float = 40.0  # how far fore or aft of a point the cameras that see it may be
    depth_sigma_m: float = 0.12  # along the viewing ray at 100 m; grows with the squared range
    lateral_fraction: float = 0.35  # across the ray, as a fraction of the depth sigma
    tail_fraction: float = 0.08  # points with four times the sigma (poor matches)
    outlier_fraction: float = 0.005  # gross mismatches, 1–6 m along the ray
    tree_keep: float = 0.55  # leaves move and match poorly
    tree_sigma_factor: float = 2.0


def laser_scan(site: Site, points: int | None = None, config: LaserConfig = LaserConfig(), seed: int = 0) -> SiteScan:
    """The helicopter's dense cloud: strips of scan lines over `config.area_fraction` of the site.

    With `points`, the line and angle spacing are scaled together (from one
    pilot scan) so that the cloud holds about that many points.
    """
    if points is not None:
        if points <= 0:
            raise ValueError(f"points must be positive, got {points}")
        pilot = _laser(site, config, np.random.default_rng(seed))
        factor = np.sqrt(len(pilot.xyz_m) / points)
        config = replace(
            config, line_spacing_m=config.line_spacing_m * factor, angle_step_deg=config.angle_step_deg * factor
        )
    return _laser(site, config, np.random.default_rng(seed))


def vision_cloud(
    site: Site, points: int | None = None, config: VisionConfig = VisionConfig(), seed: int = 0
) -> SiteScan:
    """The fixed-wing camera's sparse, noisy cloud over `config.area_fraction` (`points` overrides the density)."""
    rng = np.random.default_rng(seed)
    area = _area(site, config.area_fraction)
    x0, y0, x1, y1 = area
    wanted = round(points if points is not None else config.points_per_m2 * (x1 - x0) * (y1 - y0))
    if wanted <= 0:
        raise ValueError(f"points must be positive, got {wanted}")
    xyz, kind, sensor = np.empty((0, 3)), np.empty(0, dtype=np.uint8), np.empty((0, 3))
    while len(xyz) < wanted:  # trees drop some rays; draw until enough remain, then keep the first `wanted`
        n = int(1.25 * (wanted - len(xyz))) + 64
        more, more_kind, more_sensor = _vision_batch(site, config, area, n, rng)
        xyz, kind, sensor = np.vstack([xyz, more]), np.concatenate([kind, more_kind]), np.vstack([sensor, more_sensor])
    return SiteScan(xyz[:wanted], kind[:wanted], sensor[:wanted], area)


def _laser(site: Site, config: LaserConfig, rng: np.random.Generator) -> SiteScan:
    area = _area(site, config.area_fraction)
    x0, y0, x1, y1 = area
    half_swath = config.altitude_m * np.tan(np.radians(config.half_fov_deg))
    run_in = 0.5 * half_swath  # lines start before the area so its edges see both look directions
    lines = np.arange(x0 - run_in, x1 + run_in, config.line_spacing_m)
    n_strips = max(1, int(np.ceil((y1 - y0) / config.strip_spacing_m)))
    strips = 0.5 * (y0 + y1) + config.strip_spacing_m * (np.arange(n_strips) - (n_strips - 1) / 2)
    angles = np.radians(np.arange(-config.half_fov_deg, config.half_fov_deg + 1e-9, config.angle_step_deg))
    origins, directions = [], []
    for k, strip_y in enumerate(strips):
        along = lines if k % 2 == 0 else lines[::-1]  # lawnmower: every other strip flies back
        wobble = np.radians(config.attitude_wobble_deg)
        phase = rng.uniform(0, 2 * np.pi, 2)
        roll = wobble * np.sin(2 * np.pi * along / 37.0 + phase[0])
        pitch = wobble * np.sin(2 * np.pi * along / 53.0 + phase[1])
        theta = angles[None, :] + roll[:, None]  # across-track angle from nadir, in the scan plane
        d = np.stack(
            [
                np.broadcast_to(np.sin(pitch)[:, None], theta.shape),
                np.sin(theta) * np.cos(pitch)[:, None],
                -np.cos(theta) * np.cos(pitch)[:, None],
            ],
            axis=-1,
        ).reshape(-1, 3)
        ground = site.height(along, np.full_like(along, strip_y))
        o = np.column_stack([along, np.full_like(along, strip_y), ground + config.altitude_m])
        origins.append(np.repeat(o, len(angles), axis=0))
        directions.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    origins, directions = np.vstack(origins), np.vstack(directions)
    distance, kind, normal = site.cast(origins, directions)

    incidence = np.abs(np.einsum("ij,ij->i", normal, directions))
    keep = (distance <= config.max_range_m) & (incidence >= config.min_incidence_cos)
    keep &= rng.random(len(keep)) >= config.dropout
    roof = (kind == BARN) & (np.abs(normal[:, 2]) > 0.3)
    keep &= ~roof | (rng.random(len(keep)) >= config.barn_roof_dropout)
    origins, directions, distance, kind = origins[keep], directions[keep], distance[keep], kind[keep]

    distance = distance + rng.normal(0.0, config.range_sigma_m, len(distance))
    in_crown = kind == TREE
    distance[in_crown] += rng.exponential(config.crown_depth_m, int(in_crown.sum()))
    xyz = origins + distance[:, None] * directions
    inside = (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)
    return SiteScan(xyz[inside], kind[inside], origins[inside], area)


def _vision_batch(site: Site, config: VisionConfig, area: Area, n: int, rng: np.random.Generator):
    """n rays from cameras on the track to points spread evenly over the area: the kept noisy hits, kinds, cameras."""
    x0, y0, x1, y1 = area
    gx, gy = rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)
    aim = np.column_stack([gx, gy, site.height(gx, gy)])
    # Track lines run north–south; a point is seen from one of the two nearest, fore or aft of it.
    lane = (gx - x0) / config.track_spacing_m
    track_x = x0 + config.track_spacing_m * (np.floor(lane) + rng.integers(0, 2, n))
    camera = np.column_stack(
        [
            track_x,
            gy + rng.uniform(-config.along_track_m, config.along_track_m, n),
            np.full(n, site.height(np.mean([x0, x1]), np.mean([y0, y1])) + config.altitude_m),
        ]
    )
    directions = aim - camera
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    distance, kind, _ = site.cast(camera, directions)
    keep = np.isfinite(distance)
    keep &= (kind != TREE) | (rng.random(n) < config.tree_keep)
    camera, directions, distance, kind = camera[keep], directions[keep], distance[keep], kind[keep]
    m = len(distance)

    sigma = config.depth_sigma_m * (distance / config.altitude_m) ** 2
    sigma *= np.where(kind == TREE, config.tree_sigma_factor, 1.0)
    sigma *= np.where(rng.random(m) < config.tail_fraction, 4.0, 1.0)
    depth = rng.normal(0.0, sigma)
    gross = rng.random(m) < config.outlier_fraction
    depth[gross] = rng.choice([-1.0, 1.0], int(gross.sum())) * rng.uniform(1.0, 6.0, int(gross.sum()))
    lateral = rng.normal(0.0, 1.0, (m, 3)) * (config.lateral_fraction * sigma)[:, None]
    lateral -= np.einsum("ij,ij->i", lateral, directions)[:, None] * directions  # across the ray only
    xyz = camera + (distance + depth)[:, None] * directions + lateral
    inside = (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)
    return xyz[inside], kind[inside], camera[inside]


def _random_tree(rng: np.random.Generator) -> Tree:
    conifer = rng.random() < 0.3
    height = rng.uniform(7.0, 15.0) if conifer else rng.uniform(5.0, 13.0)
    radius = rng.uniform(1.5, 2.6) if conifer else rng.uniform(2.0, 4.0)
    angle = rng.uniform(0, 2 * np.pi)
    blob = (0.55 * np.cos(angle), 0.55 * np.sin(angle), rng.uniform(0.5, 0.8))
    return Tree((0.0, 0.0), float(height), float(radius), bool(conifer), tuple(float(b) for b in blob))


def _area(site: Site, fraction: Area) -> Area:
    width, depth = site.size_m
    fx0, fy0, fx1, fy1 = fraction
    if not (0 <= fx0 < fx1 <= 1 and 0 <= fy0 < fy1 <= 1):
        raise ValueError(
            f"area_fraction must be (x0, y0, x1, y1) with 0 ≤ x0 < x1 ≤ 1 and 0 ≤ y0 < y1 ≤ 1, got {fraction}"
        )
    return fx0 * width, fy0 * depth, fx1 * width, fy1 * depth


def _box_mesh(length: float, width: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box centred on the z axis, `length` along x."""
    hl, hw = length / 2, width / 2
    vertices = np.array([[x, y, z] for z in (z0, z1) for x, y in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw))])
    triangles = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],  # bottom, top
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )
    return vertices, triangles


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    vertices, triangles, offset = [], [], 0
    for v, t in parts:
        vertices.append(np.asarray(v, dtype=np.float64))
        triangles.append(np.asarray(t, dtype=np.int64) + offset)
        offset += len(v)
    return np.vstack(vertices), np.vstack(triangles)


def _place(vertices: np.ndarray, centre: tuple[float, float], heading_rad: float) -> np.ndarray:
    """Rotate about z by the heading, then move to the centre."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    x, y = vertices[:, 0], vertices[:, 1]
    return np.column_stack([centre[0] + c * x - s * y, centre[1] + s * x + c * y, vertices[:, 2]])


def _as_tensors(vertices: np.ndarray, triangles: np.ndarray):
    import open3d as o3d

    return (
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
    )
