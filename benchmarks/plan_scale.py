"""How planning scales: 3 agents over 1 km², 30 over 10 km², 100 over 100 km².

Times each stage of `skyfuse plan` (expansion, auction, partitioning, coverage,
schedule) and reports the median of several runs. The same region and fleet
are also planned with a naive baseline partition, vertical strips cut to the
requested areas (what a first implementation does), so the table shows what
the geodesic-Voronoi partition buys in makespan, balance and compactness.

    python benchmarks/plan_scale.py            # all three cases, 3 runs each
    python benchmarks/plan_scale.py --quick    # smallest case once (a smoke test)
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import shapely

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from delegation import delegate as delegate_module  # noqa: E402
from delegation.partition import PartitionResult, partition_region  # noqa: E402
from delegation.plan import plan_mission  # noqa: E402
from delegation.profiles import AgentProfile, Fleet  # noqa: E402
from mapping.geo import geometry_utm2lonlat, utm2lonlat, utm_crs_for_bounds  # noqa: E402
from tst.model import node_from_dict  # noqa: E402

START = datetime(2026, 6, 12, 11, 0, tzinfo=UTC)
CRS = utm_crs_for_bounds(15.0, 58.53, 15.0, 58.53)
ORIGIN = (500_000.0, 6_487_700.0)  # UTM 33N, near Motala
STAGES = ("expansion", "auction", "partitioning", "coverage", "schedule")


def scenario(n_agents: int, area_km2: float, seed: int = 7):
    """A concave region (an L with a bite) of the given area, a hole, a no-fly zone, and a mixed fleet."""
    side = math.sqrt(area_km2 * 1e6 / 0.8)  # the L keeps ~80 % of its square
    x0, y0 = ORIGIN
    square = shapely.box(x0, y0, x0 + side, y0 + side)
    bite = shapely.box(x0 + 0.6 * side, y0 + 0.6 * side, x0 + side, y0 + side)
    hole = shapely.Point(x0 + 0.25 * side, y0 + 0.3 * side).buffer(0.06 * side, quad_segs=4)
    region = square.difference(bite).difference(hole)
    no_fly = shapely.box(x0 + 0.5 * side, y0 + 0.2 * side, x0 + 0.58 * side, y0 + 0.3 * side)
    scale = math.sqrt(area_km2)  # bigger regions need longer endurance and a later deadline
    rng = np.random.default_rng(seed)
    kinds = ["lidar", "camera", "radar"]
    agents = []
    for i in range(n_agents):
        kind = kinds[i % 3]
        angle = rng.uniform(0, 2 * np.pi)
        sx, sy = x0 + side / 2 + 0.6 * side * np.cos(angle), y0 + side / 2 + 0.6 * side * np.sin(angle)
        lon, lat = utm2lonlat(sx, sy, CRS)
        common = {"id": f"{kind}{i:03d}", "start": {"lon": float(lon), "lat": float(lat)}}
        if kind == "lidar":
            agents.append(
                AgentProfile(
                    platform="rotary-wing",
                    sensors=[{"type": "lidar", "fov_deg": 190, "range_m": 80, "rate_hz": 25}],
                    cruise_speed_mps=6,
                    endurance_s=3600 * scale,
                    survey_altitude_m=48,
                    min_altitude_m=10,
                    **common,
                )
            )
        elif kind == "camera":
            agents.append(
                AgentProfile(
                    platform="fixed-wing",
                    sensors=[{"type": "camera", "fov_deg": 70, "range_m": 1000, "rate_hz": 1}],
                    cruise_speed_mps=12,
                    endurance_s=5400 * scale,
                    survey_altitude_m=100,
                    min_altitude_m=60,
                    min_turn_radius_m=30,
                    **common,
                )
            )
        else:
            agents.append(
                AgentProfile(
                    platform="multicopter",
                    sensors=[{"type": "radar", "fov_deg": 120, "range_m": 25, "rate_hz": 10}],
                    cruise_speed_mps=4,
                    endurance_s=1500 * scale,
                    survey_altitude_m=10,
                    min_altitude_m=5,
                    **common,
                )
            )
    to_lonlat = lambda g: shapely.geometry.mapping(geometry_utm2lonlat(g, CRS))  # noqa: E731
    goal = node_from_dict(
        {
            "kind": "goal",
            "name": f"bench-{n_agents}",
            "params": {"goal": "map-region", "region": to_lonlat(region), "no_fly": [to_lonlat(no_fly)]},
            "constraints": [{"type": "time-window", "not_after": "2026-06-14T00:00:00Z"}],
        }
    )
    return goal, Fleet(agents=agents), region.difference(no_fly).area


def strip_partition(region, weights, starts, config=None) -> PartitionResult:
    """Naive baseline: vertical strips of the requested areas, left to right, agents ordered by start x."""
    minx, miny, maxx, maxy = region.bounds
    fractions = np.asarray(weights, float) / np.sum(weights)
    order = np.argsort(starts[:, 0], kind="stable")
    parts: list = [None] * len(weights)
    left = minx
    total = region.area
    acc = 0.0
    for k, i in enumerate(order):
        acc += fractions[i]
        if k == len(order) - 1:
            right = maxx
        else:  # bisection for the cut whose left side holds the accumulated share
            lo, hi = left, maxx
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if region.intersection(shapely.box(minx, miny, mid, maxy)).area < acc * total:
                    lo = mid
                else:
                    hi = mid
            right = 0.5 * (lo + hi)
        piece = region.intersection(shapely.box(left, miny, right, maxy))
        # coverage wants one polygon: keep the biggest piece (the rest stays unplanned, which
        # is exactly the weakness of strips in a concave region)
        pieces = sorted(getattr(piece, "geoms", [piece]), key=lambda g: -g.area)
        parts[i] = pieces[0]
        left = right
    areas = np.array([p.area for p in parts])
    targets = fractions * total
    perimeters = np.array([p.length for p in parts])
    return PartitionResult(
        parts,
        targets,
        areas,
        (areas - targets) / targets,
        4 * np.pi * areas / perimeters**2,
        0.0,
        0,
        np.array([[p.centroid.x, p.centroid.y] for p in parts]),
        0,
    )


def run_once(goal, fleet, free_area, partitioner):
    delegate_module.partition_region = partitioner
    try:
        t0 = time.perf_counter()
        result = plan_mission(goal, fleet, START)
        total = time.perf_counter() - t0
    finally:
        delegate_module.partition_region = partition_region
    if not result.ok:
        raise SystemExit(f"planning failed: {result.reason}")
    part = result.partitions[0]
    covered = sum(r.area_m2 * r.coverage_fraction for r in result.agents)
    return {
        "total": total,
        **{s: result.timings.get(s, 0.0) for s in STAGES},
        "makespan_min": result.makespan_s / 60,
        "area_error": part.max_area_error,
        "compactness": part.min_compactness,
        # of the whole free region less the keep-out margin: strips may leave pieces out; the parts' overlap
        # bands (part_overlap_m) count twice, so a whole cover is a little over 100 %
        "covered": covered / (free_area - result.kept_out_m2),
        "kept_out": result.kept_out_m2 / free_area,  # of the free region, lost to the margin
        "leaves": len(result.agents),
    }


def median_of(runs: list[dict]) -> dict:
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3, help="runs per case; the table shows medians")
    parser.add_argument("--quick", action="store_true", help="only the 3-agent case, once")
    args = parser.parse_args()
    cases = [(3, 1.0), (30, 10.0), (100, 100.0)]
    runs = args.runs
    if args.quick:
        cases, runs = cases[:1], 1

    print(f"median of {runs} run(s) per case; times in seconds; {len(cases)} case(s)\n")
    header = f"{'case':<22}{'planner':<10}{'total':>7}" + "".join(f"{s[:9]:>10}" for s in STAGES)
    header += f"{'makespan':>10}{'area err':>9}{'PP min':>8}{'covered':>9}{'kept out':>9}"
    print(header)
    print("-" * len(header))
    for n, area in cases:
        goal, fleet, free_area = scenario(n, area)
        label = f"{n} agents, {area:g} km²"
        rows = {}
        for name, partitioner in (("skyfuse", partition_region), ("strips", strip_partition)):
            rows[name] = median_of([run_once(goal, fleet, free_area, partitioner) for _ in range(runs)])
            r = rows[name]
            print(
                f"{label:<22}{name:<10}{r['total']:>7.2f}"
                + "".join(f"{r[s]:>10.3f}" for s in STAGES)
                + f"{r['makespan_min']:>9.1f}m{r['area_error']:>9.2%}{r['compactness']:>8.2f}{r['covered']:>9.1%}"
                + f"{r['kept_out']:>9.1%}"
            )
            sys.stdout.flush()
        ours, base = rows["skyfuse"], rows["strips"]
        print(
            f"{'':<22}{'ratio':<10}{ours['total'] / base['total']:>7.2f}  "
            f"(skyfuse/strips: makespan {ours['makespan_min'] / base['makespan_min']:.2f}, "
            f"compactness {ours['compactness'] / max(base['compactness'], 1e-9):.2f})"
        )
    print("\nGoals: 3 agents < 1 s, 100 agents < 10 s (total).")


if __name__ == "__main__":
    main()
