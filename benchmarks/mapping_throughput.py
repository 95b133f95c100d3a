"""Mapping throughput: pose integration (eq. 9 of the radar paper) and DEM gridding.

Pose integration: 10 M sensor-frame points, each with its own timestamp, go
through a mounting extrinsic and a 100 Hz trajectory into the world
(`mapping.integrate.integrate_points`). Baselines, in the same run:
  * a per-point Python loop (bisect, slerp and lerp with `math`), what a
    first implementation does; it runs on a 20 k-point subset and its rate is
    extrapolated to points/s, and its output is checked against ours;
  * scipy's `Slerp` + `Rotation.apply` with `np.interp`, the vectorised peer,
    on all the points.
Goal: at least 5 M points/s.

DEM: 10 M points of rolling terrain over 1 km² gridded at 0.5 m
(`mapping.terrain.dem.build_dem`), against `scipy.interpolate.griddata`
(linear) onto the same cell centres. griddata's Delaunay of 10 M points takes
minutes and many GB, so by default it runs on a square tile holding ~1 M of
the same points and its time is scaled by the point count; Delaunay grows as
N log N, so the scaled figure flatters griddata. `--griddata-full` runs it
on all the points once instead. Goal: under 10 s.

    python benchmarks/mapping_throughput.py            # full sizes, 5 runs each
    python benchmarks/mapping_throughput.py --quick    # small sizes once, griddata on a 20 k tile (a smoke test)
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from bisect import bisect_right
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mapping.integrate import integrate_points  # noqa: E402
from mapping.pose import Pose, Trajectory  # noqa: E402

LOOP_SUBSET = 20_000
GRIDDATA_TILE_POINTS = 1_000_000
# --quick: griddata on a tile of this many points, scaled as in the full run (its Delaunay and point
# location on all 200 k quick points take ~10 s, most of the smoke test)
QUICK_GRIDDATA_TILE_POINTS = 20_000


def median_time(fn, runs: int) -> tuple[float, object]:
    """The median wall time of `runs` calls, and the last result."""
    times, result = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


# --- pose integration -------------------------------------------------------------


def flight(seconds: float, rate_hz: float = 100.0, seed: int = 0) -> Trajectory:
    """A wobbling survey leg at 30 m over UTM-sized coordinates, ENU from FLU."""
    rng = np.random.default_rng(seed)
    times = 1.7e9 + np.arange(0.0, seconds, 1.0 / rate_hz)
    s = times - times[0]
    positions = np.stack([5.0 * s, 20.0 * np.sin(0.05 * s), 30.0 + 0.5 * np.sin(1.3 * s)], axis=1)
    positions += [512_345.0, 6_489_012.0, 95.0]
    euler = np.stack([0.3 * np.sin(0.02 * s), 0.05 * np.sin(2.1 * s), 0.08 * np.sin(1.7 * s)], axis=1)
    euler += rng.normal(scale=0.002, size=euler.shape)
    return Trajectory(times, Rotation.from_euler("ZYX", euler).as_quat(scalar_first=True), positions)


def scan(n: int, trajectory: Trajectory, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame points in a 25° cone down the boresight, with time-ordered capture times."""
    rng = np.random.default_rng(seed)
    times = np.sort(rng.uniform(trajectory.start, trajectory.end, n))
    r = rng.uniform(5.0, 40.0, n)
    off_axis = np.radians(25.0) * np.sqrt(rng.uniform(size=n))
    around = rng.uniform(0.0, 2 * np.pi, n)
    across = r * np.sin(off_axis)
    points = np.column_stack([across * np.cos(around), across * np.sin(around), r * np.cos(off_axis)])
    return points, times


MOUNT = Pose(Rotation.from_euler("xz", [180.0, 1.5], degrees=True).as_quat(scalar_first=True), [0.10, 0.0, -0.05])


def per_point_loop(points: np.ndarray, times: np.ndarray, extrinsic: Pose, trajectory: Trajectory) -> np.ndarray:
    """The naive baseline: one Python iteration per point, slerp and lerp written out with `math`."""
    knots = trajectory.times.tolist()
    quats = trajectory.rotations_wxyz.tolist()
    positions = trajectory.translations.tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = extrinsic.rotation_matrix.tolist()
    ex, ey, ez = extrinsic.translation.tolist()
    out = []
    for (x, y, z), t in zip(points.tolist(), times.tolist()):
        bx = r00 * x + r01 * y + r02 * z + ex
        by = r10 * x + r11 * y + r12 * z + ey
        bz = r20 * x + r21 * y + r22 * z + ez
        i = min(max(bisect_right(knots, t) - 1, 0), len(knots) - 2)
        u = (t - knots[i]) / (knots[i + 1] - knots[i])
        q0, q1 = quats[i], quats[i + 1]
        dot = sum(a * b for a, b in zip(q0, q1))
        if dot < 0:
            q1, dot = [-c for c in q1], -dot
        theta = math.acos(min(dot, 1.0))
        if theta < 1e-8:
            a, b = 1.0 - u, u
        else:
            a, b = math.sin((1 - u) * theta) / math.sin(theta), math.sin(u * theta) / math.sin(theta)
        w, qx, qy, qz = (a * c0 + b * c1 for c0, c1 in zip(q0, q1))
        norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
        w, qx, qy, qz = w / norm, qx / norm, qy / norm, qz / norm
        p0, p1 = positions[i], positions[i + 1]
        tx, ty, tz = (c0 + u * (c1 - c0) for c0, c1 in zip(p0, p1))
        out.append(
            (
                (1 - 2 * (qy * qy + qz * qz)) * bx + 2 * (qx * qy - w * qz) * by + 2 * (qx * qz + w * qy) * bz + tx,
                2 * (qx * qy + w * qz) * bx + (1 - 2 * (qx * qx + qz * qz)) * by + 2 * (qy * qz - w * qx) * bz + ty,
                2 * (qx * qz - w * qy) * bx + 2 * (qy * qz + w * qx) * by + (1 - 2 * (qx * qx + qy * qy)) * bz + tz,
            )
        )
    return np.array(out)


def scipy_peer(points: np.ndarray, times: np.ndarray, extrinsic: Pose, trajectory: Trajectory) -> np.ndarray:
    """The vectorised peer: scipy's Slerp and Rotation.apply, np.interp for the translation."""
    body = Rotation.from_quat(extrinsic.rotation_wxyz, scalar_first=True).apply(points) + extrinsic.translation
    rotations = Slerp(trajectory.times, Rotation.from_quat(trajectory.rotations_wxyz, scalar_first=True))(times)
    translation = np.column_stack([np.interp(times, trajectory.times, trajectory.translations[:, k]) for k in range(3)])
    return rotations.apply(body) + translation


def pose_section(n_points: int, runs: int) -> list[tuple]:
    trajectory = flight(seconds=max(n_points / 20_000, 10.0))  # ~20 k points/s of flight, a 100 Hz pose stream
    points, times = scan(n_points, trajectory)
    print(f"pose integration: {n_points:,} points, {len(trajectory):,} poses at 100 Hz", flush=True)

    ours_s, world = median_time(lambda: integrate_points(points, times, MOUNT, trajectory), runs)
    print(f"  skyfuse done ({ours_s:.3f} s median)", flush=True)
    peer_s, peer_world = median_time(lambda: scipy_peer(points, times, MOUNT, trajectory), runs)
    print(f"  scipy peer done ({peer_s:.3f} s median)", flush=True)
    subset = min(LOOP_SUBSET, n_points)
    pick = np.linspace(0, n_points - 1, subset).astype(int)
    loop_s, loop_world = median_time(lambda: per_point_loop(points[pick], times[pick], MOUNT, trajectory), runs)
    print(f"  per-point loop done ({loop_s:.3f} s median on {subset:,} points)", flush=True)

    peer_diff = float(np.abs(peer_world - world).max())
    loop_diff = float(np.abs(loop_world - world[pick]).max())
    ours_rate = n_points / ours_s
    return [
        ("pose", "skyfuse integrate_points", n_points, ours_s, ours_rate, 1.0, "goal ≥ 5 M pts/s"),
        (
            "pose",
            "scipy Slerp+apply (peer)",
            n_points,
            peer_s,
            n_points / peer_s,
            ours_rate / (n_points / peer_s),
            f"max |Δ| {peer_diff:.1e} m",
        ),
        (
            "pose",
            "per-point Python loop",
            subset,
            loop_s,
            subset / loop_s,
            ours_rate / (subset / loop_s),
            f"{subset // 1000} k subset, rate extrapolated; max |Δ| {loop_diff:.1e} m",
        ),
    ]


# --- DEM --------------------------------------------------------------------------


def terrain(n: int, side_m: float, seed: int = 2) -> np.ndarray:
    """Rolling ground with 5 cm noise, uniform over a square of `side_m`, local metres."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, side_m, size=(n, 2))
    z = 3.0 * np.sin(xy[:, 0] / 60.0) * np.cos(xy[:, 1] / 45.0) + 0.01 * xy[:, 0] + rng.normal(scale=0.05, size=n)
    return np.column_stack([xy, z])


def griddata_time(xyz: np.ndarray, side_m: float, resolution_m: float, tile_points: int | None) -> tuple[float, int]:
    """Seconds for griddata onto the cell centres: over all points, or over a tile holding ~tile_points, scaled.

    The tile's points reach 2 m past its cells, so that, like the interior of
    the full run, every cell centre lies inside the triangulation.
    """
    from scipy.interpolate import griddata

    if tile_points is None or tile_points >= len(xyz):
        tile_side, pts = side_m, xyz
    else:
        tile_side = side_m * math.sqrt(tile_points / len(xyz))
        pts = xyz[(xyz[:, 0] < tile_side + 2.0) & (xyz[:, 1] < tile_side + 2.0)]
    centres = np.arange(0.5 * resolution_m, tile_side, resolution_m)
    gx, gy = np.meshgrid(centres, centres)
    t0 = time.perf_counter()
    griddata(pts[:, :2], pts[:, 2], (gx, gy), method="linear")
    seconds = time.perf_counter() - t0
    return seconds * len(xyz) / len(pts), len(pts)


def dem_section(
    n_points: int, side_m: float, resolution_m: float, runs: int, griddata_full: bool, tile_points: int
) -> list[tuple]:
    try:
        from mapping.terrain.dem import build_dem
    except ImportError as exc:
        print(f"DEM: skipped, mapping.terrain.dem is not importable ({exc})", flush=True)
        return []
    xyz = terrain(n_points, side_m)
    cells = round(side_m / resolution_m) ** 2
    print(
        f"DEM: {n_points:,} points over {side_m:g} m × {side_m:g} m at {resolution_m:g} m ({cells:,} cells)", flush=True
    )
    ours_s, _ = median_time(lambda: build_dem(xyz, resolution_m), runs)
    print(f"  skyfuse done ({ours_s:.3f} s median)", flush=True)
    tile = None if griddata_full else tile_points
    grid_s, used = griddata_time(xyz, side_m, resolution_m, tile)
    print(f"  griddata done ({grid_s:.3f} s{' scaled' if used < n_points else ''})", flush=True)
    if used >= n_points:
        note = "all points, one run"
    else:
        note = f"one run on a {used / 1e6:.2f} M-point tile, time scaled ×{n_points / used:.1f}"
    return [
        ("dem", "skyfuse build_dem", n_points, ours_s, n_points / ours_s, 1.0, "goal < 10 s"),
        ("dem", "scipy griddata linear", n_points, grid_s, n_points / grid_s, grid_s / ours_s, note),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5, help="runs per timing; the table shows medians")
    parser.add_argument("--quick", action="store_true", help="small sizes, one run (a smoke test)")
    parser.add_argument("--griddata-full", action="store_true", help="run griddata on every DEM point (minutes, GBs)")
    parser.add_argument("--skip-dem", action="store_true", help="only the pose-integration section")
    args = parser.parse_args()
    runs = 1 if args.quick else max(args.runs, 1)
    n_pose, n_dem, side = (200_000, 200_000, 140.0) if args.quick else (10_000_000, 10_000_000, 1000.0)

    rows = pose_section(n_pose, runs)
    if not args.skip_dem:
        tile = QUICK_GRIDDATA_TILE_POINTS if args.quick else GRIDDATA_TILE_POINTS
        rows += dem_section(n_dem, side, 0.5, runs, args.griddata_full, tile)

    print(f"\nmedian of {runs} run(s); ratio = how many times faster skyfuse is\n")
    header = f"{'section':<9}{'method':<27}{'points':>12}{'seconds':>10}{'M pts/s':>10}{'ratio':>9}  note"
    print(header)
    print("-" * len(header))
    for section, method, points, seconds, rate, ratio, note in rows:
        ratio_text = "—" if ratio == 1.0 else f"{ratio:.1f}×"
        print(f"{section:<9}{method:<27}{points:>12,}{seconds:>10.3f}{rate / 1e6:>10.2f}{ratio_text:>9}  {note}")
    print("\nGoals: pose integration ≥ 5 M points/s; DEM of 10 M points at 0.5 m < 10 s.")


if __name__ == "__main__":
    main()
