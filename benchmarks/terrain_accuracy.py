"""Terrain accuracy against ground truth, skyfuse beside a naive baseline on the same input.

Ground segmentation on ISPRS filter-test sample 12 (../shared/data/ground/samp12.txt,
the reference labels): skyfuse's SMRF with the published defaults, against a
grid-minimum baseline (lowest point of each 10 m cell, ground within 0.5 m of
it). Errors as ISPRS defines them: total, type I (bare earth rejected), type II
(objects accepted).

DEM on the synthetic parking lot (mapping.sim.parking_lot: known heightfield,
two cars, a lamppost, a moving car's trail), LiDAR-like (σ 3 cm) and
radar-like (σ 0.3 m, 5 % ghosts): skyfuse's whole terrain pipeline against the
grid average of every point (no ground segmentation). RMSE against the bare
earth on open ground cells and under the objects, and the share of object cells
marked non-traversable.

    python benchmarks/terrain_accuracy.py            # 5 timing runs per case
    python benchmarks/terrain_accuracy.py --quick    # one run, parking lot only if the data is missing
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SAMP12 = ROOT / ".." / "shared" / "data" / "ground" / "samp12.txt"


def timed(function, runs: int):
    """The function's result and the median of `runs` wall-clock timings."""
    seconds, result = [], None
    for _ in range(runs):
        start = time.perf_counter()
        result = function()
        seconds.append(time.perf_counter() - start)
    return result, statistics.median(seconds)


def grid_minimum_ground(xyz: np.ndarray, cell_m: float = 10.0, threshold_m: float = 0.5) -> np.ndarray:
    """Baseline: ground is within threshold of its cell's lowest point."""
    cells = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / cell_m).astype(np.int64)
    key = cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]
    lowest = np.full(key.max() + 1, np.inf)
    np.minimum.at(lowest, key, xyz[:, 2])
    return xyz[:, 2] - lowest[key] <= threshold_m


def ground_rows(runs: int) -> list[tuple]:
    from mapping.terrain.ground import ground_errors, smrf_ground

    if not SAMP12.exists():
        print(f"skipping ISPRS sample 12: {SAMP12} is missing", file=sys.stderr)
        return []
    data = np.loadtxt(SAMP12)
    xyz = data[:, :3] - data[:, :3].min(axis=0)
    truth = data[:, 3] == 0
    rows = []
    for name, method in (
        ("skyfuse SMRF", lambda: smrf_ground(xyz)),
        ("grid minimum", lambda: grid_minimum_ground(xyz)),
    ):
        mask, seconds = timed(method, runs)
        errors = ground_errors(mask, truth)
        rows.append(
            (
                "samp12",
                name,
                f"{100 * errors.total:.2f}%",
                f"{100 * errors.type_i:.2f}%",
                f"{100 * errors.type_ii:.2f}%",
                "",
                "",
                "",
                seconds,
            )
        )
    return rows


def grid_average_dem(xyz: np.ndarray, resolution_m: float):
    """Baseline: the plain mean of every point in each cell."""
    from mapping.terrain.dem import DEMConfig, build_dem

    return build_dem(xyz, resolution_m, np.ones(len(xyz)), DEMConfig())


def dem_rows(runs: int) -> list[tuple]:
    import pyproj
    import shapely

    from mapping.cloud import PointCloud
    from mapping.sim.parking_lot import ParkingLot
    from mapping.terrain.pipeline import TerrainConfig, build_terrain

    origin = np.array([500_000.0, 6_480_000.0, 90.0])
    rows = []
    for label, sigma, ghosts, density, resolution in (
        ("lot lidar", 0.03, 0.0, 20, 0.5),
        ("lot radar", 0.3, 0.05, 10, 1.0),
    ):
        scan = ParkingLot().simulate(sigma, ghosts, density, seed=3)
        cloud = PointCloud(
            scan.xyz_m + origin,
            pyproj.CRS.from_epsg(32633),
            attributes={"variance": np.full(len(scan.xyz_m), sigma**2)},
        )
        objects = shapely.union_all(list(scan.footprints.values()))
        config = TerrainConfig(resolution_m=resolution)
        result, seconds = timed(lambda: build_terrain(cloud, config), runs)
        shift = result.frame.origin - origin
        baseline, baseline_seconds = timed(lambda: grid_average_dem(scan.xyz_m - shift, resolution), runs)
        for name, dem, blocked_layer, spent in (
            ("skyfuse pipeline", result.dem, result.traversability, seconds),
            ("grid average", baseline, None, baseline_seconds),
        ):
            x, y = np.meshgrid(*dem.grid.centres())
            x, y = x + shift[0], y + shift[1]
            error = dem.elevation + shift[2] - scan.height(x, y)  # against the bare earth, under objects too
            known = np.isfinite(error)
            ground = ~shapely.contains_xy(objects.buffer(resolution), x, y) & known
            on_objects = shapely.contains_xy(objects, x, y) & known
            blocked = f"{(blocked_layer[on_objects] == 0).mean():.0%}" if blocked_layer is not None else "—"
            rms = lambda cells: f"{np.sqrt(np.mean(error[cells] ** 2)):.3f}"  # noqa: E731
            rows.append((label, name, "", "", "", rms(ground), rms(on_objects), blocked, spent))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5, help="timing runs per case; the table shows medians")
    parser.add_argument("--quick", action="store_true", help="one run per case (a smoke test)")
    args = parser.parse_args()
    runs = 1 if args.quick else args.runs

    rows = ground_rows(runs) + dem_rows(runs)
    header = ("case", "method", "total", "type I", "type II", "RMSE m", "under objects", "objects blocked", "seconds")
    widths = (10, 18, 8, 8, 8, 8, 14, 16, 8)
    print(f"median of {runs} run(s) per timing; accuracy is deterministic\n")
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("-" * (sum(widths) + 2 * len(widths)))
    for row in rows:
        cells = [*(str(c) for c in row[:-1]), f"{row[-1]:.3f}"]
        print("  ".join(c.ljust(w) for c, w in zip(cells, widths)))
    by_case: dict[str, list[tuple]] = {}
    for row in rows:
        by_case.setdefault(row[0], []).append(row)
    print()
    for case, (ours, baseline) in by_case.items():
        if ours[2]:
            ratio = float(baseline[2].rstrip("%")) / max(float(ours[2].rstrip("%")), 1e-9)
            print(f"{case}: baseline total error / skyfuse = {ratio:.1f}×")
        else:
            print(
                f"{case}: baseline RMSE / skyfuse = {float(baseline[5]) / float(ours[5]):.1f}× on ground cells, "
                f"{float(baseline[6]) / float(ours[6]):.1f}× under objects"
            )
    print("\nGoals: samp12 total error ≤ 5 %; lot DEM RMSE ≤ 0.15 m (LiDAR), ≤ 0.5 m (radar).")


if __name__ == "__main__":
    main()
