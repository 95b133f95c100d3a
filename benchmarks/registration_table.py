"""Vision-to-laser registration: the collaborative reconstruction paper's Experiments I and II (Tables 2, 3).

Clouds (mapping.sim.site): a dense laser cloud from the helicopter's 2D line
scanner strips over a synthetic site with houses, a barn, trees and cars,
and a sparse vision cloud of the same site a while later (cars moved, trees
felled, grown or shrunk, bushes added, a small house gone): about a fifth of
the density, photogrammetric noise spread wider and growing with range, and
a wider area around the laser's, off-centre, so only part of it overlaps the
laser cloud. At full size the clouds hold the paper's counts: 568,839 laser
points and 163,595 vision points.
The vision cloud is the source, the laser cloud the target, both placed in
UTM 33N (EPSG:32633) near Motala, so every method sees UTM-sized coordinates.

Cases. The source is misaligned by a rotation about its centroid and a shift;
the truth is the inverse, and every method starts from the identity.
- I (Table 2's parameters): 3.1, −2.4, 0.9 m and 0.006, −0.008, 0.012 rad (roll,
  pitch, yaw): "several metres and a small rotation", as in Experiment III's
  reported offset.
- II (Table 3's parameters): a large random misalignment, drawn from a seed:
  yaw ±0.15–0.25 rad, roll and pitch within ±0.03 rad, 3–6 m horizontally in a
  random direction, within ±2 m vertically. The drawn values are printed.

Methods, with the paper's parameters (Table 1's symbols): ICP, GICP and NDT
(Open3D, registration.open3d_methods), IPDA with Gaussian and with Student-t
weights (registration.ipda), all through registration.api.register, and the
peer, small_gicp's GICP (PyPI small-gicp) on the same clouds, with GICP's d_c,
iter_max and ls and small_gicp's own convergence criteria. NDT's step size Δx
has no counterpart in Open3D's NDT (full Gauss–Newton steps) and is shown in
brackets. Experiment I in the paper ran only IPDA-t; IPDA-Gaussian runs there
with Table 2's IPDA values. Table 3's method labels are lost in the paper's
text; its rows are read in the order of Table 2 with the two IPDA variants
first (t, then Gaussian), which matches its discussion (IPDA-t best, then
GICP, then ICP; NDT diverged). IPDA's σ and ν are not in the paper: the
config's defaults are used, and printed.

Times are wall-clock medians of whole calls (preprocessing included). The
Open3D methods run as one native call (history=False) and their iteration
count is read from Open3D's own debug log of that call; small_gicp uses all
CPUs, as Open3D and IPDA do.

Errors. e_trans = ‖t_est − t_gt‖ and e_rot = the angle of R_gtᵀ·R_est
(registration.metrics), with both transforms written in a frame centred on
the source's true centroid, so e_trans is how far the cloud's centre is off,
whatever the CRS's origin (in UTM coordinates a 0.01 rad error would move t by
kilometres). A row marked "worse" ended farther off than it started, in
e_trans or in e_rot.

Real pair (../shared/data/registration): source.ply, target.ply and the
reference T_target_source.txt; the source is made sparse and noisy (one
point in five, σ = 5 cm per axis). Case "real I" starts at the file's
misalignment with Table 2's parameters; "real II" adds case II's misalignment
on top, with Table 3's.

    python benchmarks/registration_table.py            # paper scale, 3 timing runs per method
    python benchmarks/registration_table.py --quick    # small clouds, one run (a smoke test, < 60 s)
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
REAL = ROOT / ".." / "shared" / "data" / "registration"
ORIGIN = np.array([500_000.0, 6_487_700.0, 90.0])  # UTM 33N, near Motala: the paper's site
EPSG = 32633
QUICK_POINTS = (12_000, 2_000)  # laser, vision: each method still aligns case II

CASE_I = ((0.006, -0.008, 0.012), (3.1, -2.4, 0.9))  # (roll, pitch, yaw) rad, (x, y, z) m


@dataclass(frozen=True)
class Method:
    """One row: a method with the paper's parameters (Table 1's symbols) and what the paper measured."""

    label: str
    method: str  # a registration.api method, or "small_gicp"
    params: dict
    paper: tuple[float, float, int] | None = None  # e_trans, e_rot, iterations

    def config(self) -> dict:
        """The paper's parameters as the registration.api config of the method."""
        p = self.params
        if self.method in ("icp", "gicp"):
            return {
                "max_correspondence_distance": p["d_c"],
                "max_iterations": p["iter_max"],
                "relative_fitness": p["eps_T"],
                "relative_rmse": p["eps_T"],
                "leaf_size": p["ls"],
            }
        if self.method == "ndt":
            return {
                "voxel_size": p["dr"],
                "max_iterations": p["iter_max"],
                "transformation_epsilon": p["eps_T"],
                "leaf_size": p["ls"],
            }
        if self.method == "ipda":
            return {
                "r_kd": p["r_kd"],
                "n_kd": p["n_kd"],
                "max_iterations": p["iter_max"],
                "leaf_size": p["ls"],
                "weights": p["weights"],
            }
        return dict(p)

    def describe(self) -> str:
        """The parameters as the paper's tables print them."""
        parts = []
        for key, value in self.params.items():
            if key == "weights":
                parts.append("student-t" if value == "student-t" else "Gaussian")
            elif key == "eps_T":
                parts.append(f"ε_T {value:.0e}")
            elif key == "dx":
                parts.append(f"(Δx {value:g})")  # no counterpart in Open3D's NDT
            else:
                parts.append(f"{SYMBOLS[key]} {value:g}")
        return ", ".join(parts)


SYMBOLS = {"d_c": "d_c", "iter_max": "iter", "ls": "ls", "r_kd": "r_kd", "n_kd": "n_kd", "dr": "Δr"}
ICP_TABLE = {"d_c": 10, "eps_T": 1e-16, "iter_max": 500, "ls": 0.0}
# Table 2 (Exp. I) and Table 3 (Exp. II), in the order the paper lists them; small_gicp takes GICP's values.
TABLES = {
    "I": [
        Method("ICP", "icp", ICP_TABLE, (0.1992, 0.0091, 100)),
        Method("GICP", "gicp", ICP_TABLE, (4.075, 0.0473, 6)),
        Method(
            "NDT", "ndt", {"dx": 0.1, "dr": 0.1, "eps_T": 1e-16, "iter_max": 1000, "ls": 0.0}, (1.8213, 0.025, 1000)
        ),
        Method("IPDA-Gaussian", "ipda", {"r_kd": 5.0, "n_kd": 50, "iter_max": 1000, "ls": 0.0, "weights": "gaussian"}),
        Method(
            "IPDA-t",
            "ipda",
            {"r_kd": 5.0, "n_kd": 50, "iter_max": 1000, "ls": 0.0, "weights": "student-t"},
            (0.5160, 0.0129, 34),
        ),
        Method("small_gicp", "small_gicp", ICP_TABLE),
    ],
    "II": [
        Method("ICP", "icp", {**ICP_TABLE, "ls": 1.5}, (6.1891, 0.0278, 190)),
        Method("GICP", "gicp", {**ICP_TABLE, "ls": 0.1}, (2.6757, 0.0201, 33)),
        Method(
            "NDT", "ndt", {"dx": 0.1, "dr": 1.0, "eps_T": 1e-16, "iter_max": 500, "ls": 0.0}, (22.2777, 0.1126, 500)
        ),
        Method(
            "IPDA-Gaussian",
            "ipda",
            {"r_kd": 5.0, "n_kd": 200, "iter_max": 200, "ls": 1.5, "weights": "gaussian"},
            (3.3278, 0.0243, 80),
        ),
        Method(
            "IPDA-t",
            "ipda",
            {"r_kd": 5.0, "n_kd": 200, "iter_max": 200, "ls": 1.5, "weights": "student-t"},
            (0.1152, 0.011, 74),
        ),
        Method("small_gicp", "small_gicp", {**ICP_TABLE, "ls": 0.1}),
    ],
}


@dataclass
class Case:
    """Source and target in one local frame (world = local + ORIGIN), and the true target-from-source there."""

    name: str
    table: str  # "I" or "II": which parameters
    source: np.ndarray
    target: np.ndarray
    truth: np.ndarray  # 4×4 target-from-source, local frame
    centre: np.ndarray  # the source's true centroid, local frame: where the errors are measured


def misalignment(angles_rad, translation_m, centre: np.ndarray) -> np.ndarray:
    """x ↦ R·(x − c) + c + t, with R from extrinsic roll, pitch, yaw."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", angles_rad).as_matrix()
    m[:3, 3] = centre + np.asarray(translation_m) - m[:3, :3] @ centre
    return m


def case_ii_misalignment(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Case II's random draw: ((roll, pitch, yaw), (x, y, z))."""
    rng = np.random.default_rng(seed)
    yaw = rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.25)
    angles = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), yaw])
    heading, shift = rng.uniform(0, 2 * np.pi), rng.uniform(3.0, 6.0)
    return angles, np.array([shift * np.cos(heading), shift * np.sin(heading), rng.uniform(-2.0, 2.0)])


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def shifted(transform: np.ndarray, by: np.ndarray) -> np.ndarray:
    """The same rigid motion written in a frame whose origin is at `by`: S⁻¹·T·S."""
    from registration.api import local_from_world

    return local_from_world(transform, by)


def synthetic_cases(quick: bool, seed: int) -> list[Case]:
    from mapping.sim.site import PAPER_LASER_POINTS, PAPER_VISION_POINTS, Site, laser_scan, vision_cloud

    site = Site.generate(seed)
    n_laser, n_vision = QUICK_POINTS if quick else (PAPER_LASER_POINTS, PAPER_VISION_POINTS)
    laser = laser_scan(site, n_laser, seed=seed).xyz_m
    vision = vision_cloud(site.changed(seed + 1), n_vision, seed=seed).xyz_m
    centre = vision.mean(axis=0)
    cases = []
    for name, (angles, translation) in (("I", CASE_I), ("II", case_ii_misalignment(seed + 2))):
        move = misalignment(angles, translation, centre)
        cases.append(Case(name, name, apply(move, vision), laser, np.linalg.inv(move), centre))
    return cases


def real_cases(seed: int) -> list[Case]:
    from mapping.io import read_cloud
    from registration.transform_file import read_transform

    if not REAL.exists():
        print(f"skipping the real pair: {REAL} is missing", file=sys.stderr)
        return []
    source = read_cloud(REAL / "source.ply").world_xyz
    target = read_cloud(REAL / "target.ply").world_xyz
    reference = read_transform(REAL / "T_target_source.txt")
    rng = np.random.default_rng(seed)
    sparse = source[rng.random(len(source)) < 0.2]
    sparse = sparse + rng.normal(0.0, 0.05, sparse.shape)
    centre = apply(reference, sparse).mean(axis=0)
    angles, translation = case_ii_misalignment(seed + 2)
    move = misalignment(angles, translation, sparse.mean(axis=0))  # in the source's own frame
    return [
        Case("real I", "I", sparse, target, reference, centre),
        Case("real II", "II", apply(move, sparse), target, reference @ np.linalg.inv(move), centre),
    ]


def run_api(case: Case, method: Method):
    """registration.api.register on UTM-placed clouds; the estimate back in the local frame.

    The Open3D methods make one native call (history=False: the per-iteration
    history costs 2–6× the time), and their iteration count comes from
    Open3D's own debug log of that call.
    """
    import pyproj

    from mapping.cloud import PointCloud
    from registration.api import register

    crs = pyproj.CRS.from_epsg(EPSG)
    source, target = PointCloud(case.source + ORIGIN, crs), PointCloud(case.target + ORIGIN, crs)
    if method.method == "ipda":
        result = register(source, target, method.method, method.config())
        return shifted(result.transformation, ORIGIN), result.iterations, result.converged
    with open3d_iteration_log() as log:
        result = register(source, target, method.method, {**method.config(), "history": False})
    return shifted(result.transformation, ORIGIN), log.iterations, result.converged


class open3d_iteration_log:
    """Captures Open3D's debug lines ("ICP Iteration #k", "NDT Iteration #k") from C++ stdout; counts the first run's.

    skyfuse's native path makes one more single-iteration call after the
    main one (to tell whether the result is a fixed point); its lines start
    again at #0 and are not counted.
    """

    def __enter__(self):
        import tempfile

        import open3d as o3d

        sys.stdout.flush()
        self._level = o3d.utility.get_verbosity_level()
        self._file = tempfile.TemporaryFile(mode="w+b")
        self._saved = os.dup(1)
        os.dup2(self._file.fileno(), 1)
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Debug)
        self.iterations = -1
        return self

    def __exit__(self, *exc) -> None:
        import re

        import open3d as o3d

        o3d.utility.set_verbosity_level(self._level)
        os.dup2(self._saved, 1)
        os.close(self._saved)
        self._file.seek(0)
        text = self._file.read().decode(errors="replace")
        self._file.close()
        # "Iteration #k" opens update k; "iteration k: too few effective residuals" refuses it (NDT).
        events = [
            (int(opened or refused), bool(refused))
            for opened, refused in re.findall(r"(?:ICP|NDT) Iteration #(\d+)|NDT iteration (\d+): too few", text)
        ]
        # Within one call the numbers only grow; the first that does not starts the next call.
        restart = next((i for i in range(1, len(events)) if events[i][0] <= events[i - 1][0]), len(events))
        run = events[:restart]
        if run:
            last, refused = run[-1]
            self.iterations = last if refused else last + 1


def run_small_gicp(case: Case, method: Method):
    """The peer: small_gicp's GICP (voxel grid at ls, 20-neighbour covariances), on the local clouds."""
    import small_gicp

    p, threads = method.params, os.cpu_count() or 1
    source, target = small_gicp.PointCloud(case.source), small_gicp.PointCloud(case.target)
    if p["ls"] > 0:
        source = small_gicp.voxelgrid_sampling(source, p["ls"], num_threads=threads)
        target = small_gicp.voxelgrid_sampling(target, p["ls"], num_threads=threads)
    tree = small_gicp.KdTree(target, num_threads=threads)
    small_gicp.estimate_covariances(target, tree, num_neighbors=20, num_threads=threads)
    small_gicp.estimate_covariances(source, num_neighbors=20, num_threads=threads)
    result = small_gicp.align(
        target,
        source,
        tree,
        registration_type="GICP",
        max_correspondence_distance=p["d_c"],
        max_iterations=p["iter_max"],
        num_threads=threads,
    )
    return np.array(result.T_target_source), result.iterations, result.converged


def measure(case: Case, method: Method, runs: int) -> dict:
    """Errors of the estimate and the median wall-clock time over `runs` (the estimate of the last run)."""
    run = run_small_gicp if method.method == "small_gicp" else run_api
    seconds = []
    try:
        for _ in range(runs):
            start = time.perf_counter()
            estimate, iterations, converged = run(case, method)
            seconds.append(time.perf_counter() - start)
    except Exception as exc:  # noqa: BLE001 (a method that fails is a result too: the table says why)
        return {"failed": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    from registration.metrics import transform_errors

    e_trans, e_rot = transform_errors(shifted(estimate, case.centre), shifted(case.truth, case.centre))
    return {
        "e_trans": e_trans,
        "e_rot": e_rot,
        "iterations": iterations,
        "converged": converged,
        "seconds": statistics.median(seconds),
    }


def initial_errors(case: Case) -> tuple[float, float]:
    from registration.metrics import transform_errors

    return transform_errors(np.eye(4), shifted(case.truth, case.centre))


def progress(case: Case, method: Method, runs: int) -> dict:
    print(f"  {case.name}: {method.label}, {runs} run(s)…", file=sys.stderr, flush=True)
    return measure(case, method, runs)


def row(case: Case, method: Method, r: dict, peer: dict, initial: tuple[float, float]) -> str:
    """One line of the table."""
    if "failed" in r:
        return f"{'':<8}{method.label:<15}{method.describe():<46}  failed: {r['failed']}"
    paper = f"{method.paper[0]:.4f} / {method.paper[1]:.4f} / {method.paper[2]}" if method.paper else "—"
    if case.name.startswith("real"):
        paper = ""
    ratio = f"{r['seconds'] / peer['seconds']:>7.2f}" if "seconds" in peer else f"{'—':>7}"
    iterations = r["iterations"] if r["iterations"] >= 0 else "?"
    worse = "  worse" if r["e_trans"] > initial[0] or r["e_rot"] > initial[1] else ""
    return (
        f"{'':<8}{method.label:<15}{method.describe():<46}{r['e_trans']:>9.4f}{r['e_rot']:>9.4f}"
        f"{iterations:>6}{'yes' if r['converged'] else 'no':>6}{r['seconds']:>9.2f}{ratio}   {paper:<28}{worse}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3, help="timing runs per method; the table shows medians")
    parser.add_argument("--quick", action="store_true", help="small synthetic clouds, one run (a smoke test)")
    parser.add_argument("--seed", type=int, default=0, help="site, clouds and case II's draw")
    parser.add_argument("--no-real", action="store_true", help="skip the real pair")
    args = parser.parse_args()
    runs = 1 if args.quick else args.runs

    cases = synthetic_cases(args.quick, args.seed)
    if not args.no_real:
        cases += real_cases(args.seed)
    angles, translation = case_ii_misalignment(args.seed + 2)
    print(f"median of {runs} run(s) per method; e_trans in m, e_rot in rad, time in s; {os.cpu_count()} CPU(s)")
    print(
        f"case II misalignment (seed {args.seed + 2}): roll {angles[0]:+.4f}, pitch {angles[1]:+.4f}, "
        f"yaw {angles[2]:+.4f} rad; shift {translation[0]:+.2f}, {translation[1]:+.2f}, {translation[2]:+.2f} m"
    )
    from registration.api import config_model

    ipda = config_model("ipda")()
    sigma = "estimated by EM" if ipda.sigma is None else f"{ipda.sigma:g} m"
    print(f"IPDA's σ and ν (not in the paper): the config defaults, σ {sigma}, ν {ipda.dof:g}\n")
    header = (
        f"{'case':<8}{'method':<15}{'parameters':<46}{'e_trans':>9}{'e_rot':>9}{'iter':>6}{'conv':>6}"
        f"{'time':>9}{'×peer':>7}   {'paper e_trans / e_rot / iter':<28}"
    )
    print(header)
    print("-" * len(header))
    summary: dict[tuple[str, str], dict] = {}
    for case in cases:
        e0_trans, e0_rot = initial_errors(case)
        print(
            f"{case.name:<8}{'initial':<15}{f'{len(case.source):,} source, {len(case.target):,} target points':<46}"
            f"{e0_trans:>9.4f}{e0_rot:>9.4f}"
        )
        methods = TABLES[case.table]
        peer_method = next(m for m in methods if m.method == "small_gicp")
        peer = progress(case, peer_method, runs)  # first: every row's ratio needs it
        for method in methods:
            r = peer if method is peer_method else progress(case, method, runs)
            summary[(case.name, method.label)] = r
            print(row(case, method, r, peer, (e0_trans, e0_rot)))
            sys.stdout.flush()
        print()

    print("×peer: time relative to small_gicp on the same case. worse: e_trans or e_rot above its initial value.")
    for name in [c.name for c in cases]:
        ipda, gicp = summary.get((name, "IPDA-t"), {}), summary.get((name, "GICP"), {})
        if "seconds" in ipda and "seconds" in gicp:
            per = [f"{r['seconds'] / r['iterations']:.3f}" if r["iterations"] > 0 else "?" for r in (ipda, gicp)]
            print(
                f"{name}: IPDA-t time / Open3D GICP time = {ipda['seconds'] / gicp['seconds']:.2f}× "
                f"(per iteration {per[0]} s and {per[1]} s)"
            )
    print("\nGoals:")
    two = summary.get(("II", "IPDA-t"), {})
    if "e_trans" in two:
        met = two["e_trans"] <= 0.10 and two["e_rot"] <= 0.01
        print(
            f"  IPDA-t on case II: e_trans {two['e_trans']:.4f} m ≤ 0.10 and e_rot {two['e_rot']:.4f} rad ≤ 0.01 "
            f"(paper 0.115, 0.011): {'met' if met else 'NOT met'}"
        )
    ratios = [
        summary[(n, "IPDA-t")]["seconds"] / summary[(n, "GICP")]["seconds"]
        for n in ("I", "II")
        if "seconds" in summary.get((n, "IPDA-t"), {}) and "seconds" in summary.get((n, "GICP"), {})
    ]
    if args.quick:
        print("  IPDA-t within 3× Open3D GICP's time: judged at the paper's scale only (run without --quick)")
    elif ratios:
        met = max(ratios) <= 3.0
        print(
            f"  IPDA-t within 3× Open3D GICP's time at the paper's scale: "
            f"{', '.join(f'{r:.2f}×' for r in ratios)} (cases I, II): {'met' if met else 'NOT met'}"
        )


if __name__ == "__main__":
    main()
