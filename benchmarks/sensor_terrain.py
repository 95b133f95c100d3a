"""Terrain from every sensor the agents fly, scored against the simulated world's true ground.

The Motala goal is planned for examples/motala/fleet-radar.yaml (three leaves:
rmax0 with the LiDAR at 48 m, fw0 with the camera at 100 m, radar0 with the
FMCW radar at 10 m). Each leaf is flown in-process over its simulated world
(`agents.sensors.world_for_leaf`, seed 0): the planned path, kinematically
(`agents.sim.flights.path_trajectory`, the true pose, no navigation error: a
GNSS bias is registration's to remove, not terrain's), captured by the leaf's
sensor in 2 s chunks (`agents.georeference.capture_chunk`, as `skyfuse fly` does) and
written as cloud.laz, with the sensor's per-point "sigma" extra dimension.

Then, on the same cloud file, each method runs in its own process (wall time
and peak RSS from wait4, medians of --runs):

- skyfuse: `skyfuse terrain CLOUD --resolution 1` (its dem.tif is scored);
- skyfuse, no sigma: the same cloud without the sigma dimension, so terrain
  estimates the noise from the cloud itself;
- baseline: lowest point per 10 m cell, ground within 0.5 m of it, plain grid
  mean per 1 m cell, the same traversability scoring on it.

Scored inside the leaf's region, per 1 m cell, against the world (`World.ground_height`
and a 3 × 3 raycast per cell for what stands there):
- RMSE of the DEM on true ground cells (nothing standing on them);
- open ground traversable: true ground cells, terrain slope < 10°, 2 m from any
  object, with traversability ≥ 0.5 (unknown counts as not traversable);
- obstacles blocked: cells mostly covered (5 of 9 rays) by something ≥ 0.3 m above
  the ground, with traversability < 0.5 or unknown (a lamppost's pole covers no cell);
- time and peak memory; and `skyfuse terrain` on a 30 M-point LiDAR cloud
  (the rmax0 flight at its finest setting, tiled) for the scale goal, beside
  the LAZ codec alone on the same file (laspy + lazrs read it and write it
  back, 2 M points a chunk): the floor under any command that reads a LAZ
  and writes its ground as one.

    python benchmarks/sensor_terrain.py              # 3 runs per method, full leaves, the 30 M case
    python benchmarks/sensor_terrain.py --quick      # the first 15 s of each leaf, 1 run, 100 k points
    python benchmarks/sensor_terrain.py --runs 1 --sensor radar --no-scale --keep DIR   # one leaf, kept
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
GOAL = ROOT / "examples" / "motala" / "goal.json"
FLEET = ROOT / "examples" / "motala" / "fleet-radar.yaml"
RESOLUTION_M = 1.0
HOME_ALT_M = 100.0
GOALS = {"lidar": 0.15, "camera": 0.3, "radar": 0.5}  # RMSE, m
FLAT_SLOPE_DEG = 10.0
OBJECT_MARGIN_M = 2.0
OBSTACLE_HEIGHT_M = 0.3
QUICK_SECONDS = 15.0  # --quick flies this much of each leaf
QUICK_SCALE_POINTS = 100_000


# --- flying the leaves ----------------------------------------------------------------------------


def planned_leaves() -> list:
    """The scan-map-single leaves of the Motala goal over the radar fleet, with each agent's start."""
    from delegation.plan import plan_mission
    from delegation.profiles import Fleet
    from services.inputs import read_model
    from tst.serialization import loads

    fleet = read_model(FLEET, Fleet)
    result = plan_mission(loads(GOAL.read_text(), "json"), fleet)
    if not result.ok:
        raise SystemExit(f"the Motala goal could not be planned: {result.reason}")
    starts = {agent.id: agent.start for agent in fleet.agents}
    leaves = [node for _, node in result.plan.walk() if node.kind == "scan-map-single"]
    return [(leaf, starts[leaf.agent]) for leaf in leaves]


def fly_leaf(leaf, start, seconds: float | None, out: Path) -> tuple[object, Path, int]:
    """Fly `leaf` over its world with its sensor; cloud.laz in `out`. Returns (world, cloud path, points)."""
    from agents.georeference import capture_chunk
    from agents.sensors import make_sensor, world_for_leaf
    from agents.sim.flights import path_trajectory
    from mapping.cloud import PointCloud
    from mapping.geo import LonLatAlt
    from mapping.io import write_cloud

    params = leaf.params
    world = world_for_leaf(leaf, LonLatAlt(lon=start.lon, lat=start.lat, alt_m=HOME_ALT_M))
    lla = np.array([[w.lon, w.lat, HOME_ALT_M + w.alt] for w in params.path])
    truth = path_trajectory(world.lonlatalt_to_local(lla), params.speed_mps, bank=leaf.agent.startswith("fw"))
    end = truth.end if seconds is None else min(truth.end, truth.start + seconds)
    sensor = make_sensor(params.sensor)
    rng = np.random.default_rng(0)
    clouds = []
    for t0 in np.arange(truth.start, end, 2.0):
        captured = capture_chunk(world, sensor, truth, truth, float(t0), float(min(t0 + 2.0, end)), rng)
        if captured is not None and len(captured[0]):
            clouds.append(captured[0])
    cloud = PointCloud.concatenate(clouds)
    path = out / "cloud.laz"
    write_cloud(cloud, path)
    return world, path, len(cloud)


def without_sigma(path: Path, out: Path) -> Path:
    """The same cloud without its sigma dimension: what a cloud from elsewhere gives terrain."""
    from mapping.cloud import PointCloud
    from mapping.io import read_cloud, write_cloud

    cloud = read_cloud(path)
    bare = PointCloud(cloud.xyz, cloud.crs, cloud.origin, {k: v for k, v in cloud.attributes.items() if k != "sigma"})
    target = out / "cloud-nosigma.laz"
    write_cloud(bare, target)
    return target


# --- running each method in its own process --------------------------------------------------------


# Runs the command as a child of a small Python, which prints that child's peak RSS (kB). Linux keeps a
# process's maxrss across fork and exec, so a child of this benchmark (gigabytes of clouds and worlds)
# would report this process's size, not its own.
_PEAK_WRAPPER = (
    "import resource, subprocess, sys; code = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL); "
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(code)"
)


def run_measured(command: list[str]) -> tuple[float, float]:
    """Run `command`; (wall seconds, peak RSS GB) of that process alone."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _PEAK_WRAPPER, *command], capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return seconds, int(proc.stdout.split()[-1]) / 1e6  # ru_maxrss is kB on Linux


def skyfuse_terrain(cloud: Path, out: Path, runs: int) -> tuple[dict, float, float]:
    """`skyfuse terrain` on `cloud`: its layers (from dem.tif), median seconds and peak GB."""
    command = [
        str(Path(sys.executable).parent / "skyfuse"),
        "terrain",
        str(cloud),
        "--out",
        str(out),
        "--resolution",
        f"{RESOLUTION_M:g}",
    ]
    measured = [run_measured(command) for _ in range(runs)]
    return read_dem(out / "dem.tif"), statistics.median(m[0] for m in measured), max(m[1] for m in measured)


def baseline_terrain(cloud: Path, out: Path, runs: int) -> tuple[dict, float, float]:
    """The grid-minimum / grid-mean baseline in its own process (this script's --baseline mode)."""
    target = out / "baseline.npz"
    command = [sys.executable, __file__, "--baseline", str(cloud), str(target)]
    measured = [run_measured(command) for _ in range(runs)]
    with np.load(target) as data:
        layers = {name: data[name] for name in data.files}
    return layers, statistics.median(m[0] for m in measured), max(m[1] for m in measured)


def read_dem(path: Path) -> dict:
    """elevation and traversability bands of a dem.tif, with the UTM x, y of each cell centre."""
    import rasterio

    with rasterio.open(path) as tif:
        elevation, traversability = tif.read(1), tif.read(5)
        t = tif.transform
        cols, rows = np.meshgrid(np.arange(tif.width), np.arange(tif.height))
        x, y = t * (cols + 0.5, rows + 0.5)
    return {
        "elevation": elevation.astype(np.float64),
        "traversability": traversability.astype(np.float64),
        "x": np.asarray(x),
        "y": np.asarray(y),
    }


def baseline_main(cloud_path: str, target: str) -> None:
    """Baseline: ground within 0.5 m of its 10 m cell's lowest point, grid mean, skyfuse's traversability."""
    from mapping.io import read_cloud
    from mapping.terrain.dem import DEMConfig, build_dem
    from mapping.terrain.traversability import TraversabilityConfig, traversability

    cloud = read_cloud(cloud_path)
    xyz = cloud.world_xyz
    origin = np.floor(xyz.min(axis=0))
    local = xyz - origin
    cells = np.floor(local[:, :2] / 10.0).astype(np.int64)
    key = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    lowest = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(lowest, key, local[:, 2])
    ground = local[:, 2] - lowest[key] <= 0.5
    dem = build_dem(local[ground], RESOLUTION_M, np.ones(int(ground.sum())), DEMConfig())
    score = traversability(dem.elevation, RESOLUTION_M, TraversabilityConfig())
    x, y = np.meshgrid(*dem.grid.centres())
    np.savez(target, elevation=dem.elevation + origin[2], traversability=score, x=x + origin[0], y=y + origin[1])


def codec_main(cloud_path: str, target: str) -> None:
    """The floor under any terrain command on a LAZ cloud: laspy + lazrs read it and write it back, chunked."""
    import laspy

    with laspy.open(cloud_path) as reader, laspy.open(target, mode="w", header=reader.header) as writer:
        for points in reader.chunk_iterator(2_000_000):
            writer.write_points(points)


# --- scoring against the world ----------------------------------------------------------------------


def world_truth(world, leaf, layers: dict) -> dict:
    """Per DEM cell: true ground z, region, true open ground, true obstacle (world local frame)."""
    import shapely
    from scipy import ndimage

    from agents.sim.world import MISS
    from mapping.sim.site import GROUND

    x, y = layers["x"] - world.origin_utm[0], layers["y"] - world.origin_utm[1]
    inside = shapely.contains_xy(region_polygon(world, leaf), x, y)
    ground_z = world.ground_height(x, y)
    # What stands in each cell: 3 × 3 vertical rays. An obstacle cell is mostly covered (5 of 9 rays on
    # something ≥ 0.3 m high); a cell any ray finds off the ground is not open ground.
    offsets = (np.arange(3) - 1) * RESOLUTION_M / 3
    top = world._top_z() + 10.0
    covered = np.zeros(x.shape, dtype=np.int64)
    kinds_ground = np.ones(x.shape, dtype=bool)
    for dx in offsets:
        for dy in offsets:
            px, py = (x + dx)[inside], (y + dy)[inside]
            o = np.column_stack([px, py, np.full(px.size, top)])
            hits = world.raycast(o, np.tile([0.0, 0.0, -1.0], (px.size, 1)))
            height = np.where(hits.kind == MISS, 0.0, (top - hits.distance) - world.ground_height(px, py))
            h = np.zeros(x.shape)
            h[inside] = np.nan_to_num(height)
            covered += h >= OBSTACLE_HEIGHT_M
            g = np.ones(x.shape, dtype=bool)
            g[inside] = hits.kind == GROUND
            kinds_ground &= g
    obstacle = inside & (covered >= 5)
    gy, gx = np.gradient(ground_z, RESOLUTION_M)
    flat = np.degrees(np.arctan(np.hypot(gx, gy))) < FLAT_SLOPE_DEG
    near = ndimage.binary_dilation(~kinds_ground | obstacle, iterations=int(OBJECT_MARGIN_M / RESOLUTION_M))
    return {
        "inside": inside,
        "ground_z": ground_z + world.origin_utm[2],
        "ground": inside & kinds_ground,
        "open": inside & kinds_ground & flat & ~near,
        "obstacle": obstacle,
    }


def region_polygon(world, leaf):
    """The leaf's region in the world's local frame."""
    import shapely

    region = leaf.params.region.to_shapely()

    def to_local(ring):
        lonlat = np.asarray(ring.coords)[:, :2]
        lla = np.column_stack([lonlat, np.zeros(len(lonlat))])
        return world.lonlatalt_to_local(lla)[:, :2]

    return shapely.Polygon(to_local(region.exterior), [to_local(r) for r in region.interiors])


def score(layers: dict, truth: dict) -> dict:
    """RMSE on true ground, open ground traversable, obstacles blocked, unknown share of the region."""
    error = layers["elevation"] - truth["ground_z"]
    ground = truth["ground"] & np.isfinite(error)
    trav = layers["traversability"]
    passable = np.nan_to_num(trav, nan=0.0) >= 0.5
    return {
        "rmse": float(np.sqrt(np.mean(error[ground] ** 2))) if ground.any() else float("nan"),
        "open": float(passable[truth["open"]].mean()),
        "blocked": float((~passable[truth["obstacle"]]).mean()) if truth["obstacle"].any() else float("nan"),
        "unknown": float(np.isnan(trav[truth["inside"]]).mean()),
    }


# --- the scale case -------------------------------------------------------------------------------


def scale_cloud(points: int, out: Path) -> Path:
    """A LiDAR cloud of `points` points: the rmax0 flight at 100 Hz, 1/6°, tiled side by side until it is that big."""
    from agents.georeference import capture_chunk
    from agents.sensors import world_for_leaf
    from agents.sim.flights import path_trajectory
    from agents.sim.lidar import LidarConfig, LineScanLidar
    from mapping.cloud import PointCloud
    from mapping.geo import LonLatAlt
    from mapping.io import write_cloud

    leaf, start = next((leaf, start) for leaf, start in planned_leaves() if leaf.agent == "rmax0")
    world = world_for_leaf(leaf, LonLatAlt(lon=start.lon, lat=start.lat, alt_m=HOME_ALT_M))
    lla = np.array([[w.lon, w.lat, HOME_ALT_M + w.alt] for w in leaf.params.path])
    truth = path_trajectory(world.lonlatalt_to_local(lla), leaf.params.speed_mps, bank=False)
    sensor = LineScanLidar(LidarConfig(scan_rate_hz=100.0, angular_resolution_deg=1 / 6))
    rng = np.random.default_rng(1)
    clouds, total = [], 0
    for t0 in np.arange(truth.start, truth.end, 2.0):
        captured = capture_chunk(world, sensor, truth, truth, float(t0), float(min(t0 + 2.0, truth.end)), rng)
        if captured is not None:
            clouds.append(captured[0])
            total += len(captured[0])
            if total >= points:
                break
    cloud = PointCloud.concatenate(clouds)
    xyz, attributes = cloud.world_xyz, cloud.attributes
    width = np.ptp(xyz[:, 0]) + 10.0
    tiles = int(np.ceil(points / len(cloud)))
    tiled = np.concatenate([xyz + np.array([k * width, 0.0, 0.0]) for k in range(tiles)])[:points]
    tiled_attributes = {name: np.tile(values, tiles)[:points] for name, values in attributes.items()}
    path = out / "scale.laz"
    write_cloud(PointCloud(tiled, cloud.crs, None, tiled_attributes), path)
    return path


# --- the table -------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3, help="timing runs per method; the table shows medians")
    quick_help = f"the first {QUICK_SECONDS:g} s of each leaf, one run, {QUICK_SCALE_POINTS // 1000} k points"
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--scale-points", type=int, default=None, help="points of the scale case (30 M; quick 100 k)")
    parser.add_argument("--keep", type=Path, default=None, help="keep the clouds and layers in this folder")
    parser.add_argument(
        "--sensor",
        action="append",
        choices=sorted(GOALS),
        default=None,
        help="fly only this sensor's leaf (repeatable; default: all three)",
    )
    parser.add_argument("--no-scale", action="store_true", help="skip the 30 M-point scale case")
    parser.add_argument("--baseline", nargs=2, metavar=("CLOUD", "NPZ"), help=argparse.SUPPRESS)
    parser.add_argument("--codec", nargs=2, metavar=("CLOUD", "LAZ"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.baseline:
        baseline_main(*args.baseline)
        return
    if args.codec:
        codec_main(*args.codec)
        return
    runs = 1 if args.quick else args.runs
    seconds = QUICK_SECONDS if args.quick else None
    scale_points = args.scale_points or (QUICK_SCALE_POINTS if args.quick else 30_000_000)

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="sensor_terrain_"))
    rows = []
    for leaf, start in planned_leaves():
        sensor = leaf.params.sensor
        if args.sensor and sensor not in args.sensor:
            continue
        out = work / sensor
        out.mkdir(parents=True, exist_ok=True)
        print(f"flying {leaf.agent} ({sensor})…", file=sys.stderr, flush=True)
        world, cloud, points = fly_leaf(leaf, start, seconds, out)
        for method, layers_of in (
            ("skyfuse", lambda: skyfuse_terrain(cloud, out / "skyfuse", runs)),
            ("skyfuse, no sigma", lambda: skyfuse_terrain(without_sigma(cloud, out), out / "nosigma", runs)),
            ("baseline", lambda: baseline_terrain(cloud, out, runs)),
        ):
            print(f"  {method}…", file=sys.stderr, flush=True)
            layers, spent, peak = layers_of()
            figures = score(layers, world_truth(world, leaf, layers))
            rows.append((sensor, method, points, figures, spent, peak))

    scale_seconds = scale_peak = float("nan")
    if not args.no_scale:
        print(f"scale case: {scale_points:,} points…", file=sys.stderr, flush=True)
        scale_dir = work / "scale"
        scale_dir.mkdir(parents=True, exist_ok=True)
        big = scale_cloud(scale_points, scale_dir)
        _, scale_seconds, scale_peak = skyfuse_terrain(big, scale_dir / "skyfuse", runs)
        print("  the LAZ codec alone…", file=sys.stderr, flush=True)
        codec_command = [sys.executable, __file__, "--codec", str(big), str(scale_dir / "codec.laz")]
        codec = [run_measured(codec_command) for _ in range(runs)]
        codec_seconds, codec_peak = statistics.median(c[0] for c in codec), max(c[1] for c in codec)

    print(
        f"median of {runs} run(s) per timing; {RESOLUTION_M:g} m cells; "
        f"{f'first {QUICK_SECONDS:g} s of each leaf' if args.quick else 'whole leaves'}\n"
    )
    header = ("sensor", "method", "points", "RMSE m", "open trav.", "obst. blocked", "unknown", "seconds", "peak GB")
    widths = (7, 18, 10, 7, 10, 13, 8, 8, 7)
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("-" * (sum(widths) + 2 * len(widths)))
    for sensor, method, points, f, spent, peak in rows:
        cells = (
            sensor,
            method,
            f"{points:,}",
            f"{f['rmse']:.3f}",
            f"{f['open']:.1%}",
            f"{f['blocked']:.1%}",
            f"{f['unknown']:.1%}",
            f"{spent:.1f}",
            f"{peak:.2f}",
        )
        print("  ".join(c.ljust(w) for c, w in zip(cells, widths)))
    if not args.no_scale:
        print(f"scale   skyfuse            {scale_points:,} points: {scale_seconds:.1f} s, {scale_peak:.2f} GB peak")
        print(
            f"scale   LAZ codec alone    {scale_points:,} points: {codec_seconds:.1f} s, {codec_peak:.2f} GB peak "
            f"(laspy + lazrs: read the cloud, write it back; skyfuse / codec = {scale_seconds / codec_seconds:.2f}×)"
        )
    print()
    for sensor in GOALS:
        ours = next((r for r in rows if r[0] == sensor and r[1] == "skyfuse"), None)
        base = next((r for r in rows if r[0] == sensor and r[1] == "baseline"), None)
        if ours and base:
            print(
                f"{sensor}: baseline RMSE / skyfuse = {base[3]['rmse'] / max(ours[3]['rmse'], 1e-9):.1f}×, "
                f"open ground traversable {ours[3]['open']:.1%} vs {base[3]['open']:.1%}"
            )
    verdicts = []
    for sensor, goal in GOALS.items():
        ours = next((r[3] for r in rows if r[0] == sensor and r[1] == "skyfuse"), None)
        if ours:
            verdicts.append(
                f"{sensor} RMSE {ours['rmse']:.3f} ≤ {goal} {'met' if ours['rmse'] <= goal else 'NOT met'}"
                f"; open ≥ 90 % {'met' if ours['open'] >= 0.9 else 'NOT met'}"
                f"; blocked ≥ 95 % {'met' if ours['blocked'] >= 0.95 else 'NOT met'}"
            )
    if not args.no_scale:
        verdicts.append(
            f"scale {scale_points:,} points < 40 s {'met' if scale_seconds < 40 else 'NOT met'}, "
            f"< 3 GB {'met' if scale_peak < 3 else 'NOT met'}"
        )
    print("Goals: " + "\n       ".join(verdicts))
    if args.keep:
        (work / "table.json").write_text(json.dumps([(*r[:3], r[3], r[4], r[5]) for r in rows], indent=2))


if __name__ == "__main__":
    main()
