"""ICP, point-to-plane ICP, GICP and NDT through Open3D: the baselines of the collaborative reconstruction paper.

The paper (Tables 1–3) runs PCL's point-to-point ICP, GICP and NDT against
IPDA. Here Open3D does the work, in a local metric frame: every function
takes N×3 float64 offsets from a local origin (`registration.api` makes them
from world coordinates) and returns the target-from-source transform in that
frame. Parameter names follow Open3D; each field says which of the paper's
symbols it is:

    d_c      max correspondence distance      ICPConfig.max_correspondence_distance
    ε_T      transformation convergence       relative_fitness / relative_rmse (ICP family),
                                              transformation_epsilon (NDT)
    iter_max maximum number of iterations     max_iterations
    ls       voxel-grid leaf size             leaf_size (0: no downsampling)
    Δr       NDT resolution                   NDTConfig.voxel_size
    Δx       NDT step size                    none: Open3D's NDT takes full Gauss–Newton steps

The defaults are the paper's (Table 2 for ICP and GICP; Table 3's Δr = 1.0 and
iter_max = 500 for NDT, since Table 2's Δr = 0.1 needs a very dense target).
The paper's ε_T = 1e-16 means "stop only at a fixed point": Open3D stops the
ICP family when fitness and inlier RMSE both change by less than their
thresholds, so both default to 1e-16.

The per-iteration history (the paper's Figs. 14–15) comes from running the
method one iteration at a time, each call starting from the previous
estimate, and applying Open3D's own stopping rule between calls, plus a stop
at a fixed point (a step under a nanometre and a nanoradian), which rounding
can otherwise hide from a rule at 1e-16: see `_run_icp_family` and `_run_ndt`. `history=False` makes one native call
instead, which is faster but reports no history and no iteration count
(iterations is −1). Open3D does not say why that call stopped, so there
`converged` means that one more iteration from the result would pass the
stopping rule (or move it by under a nanometre): at the paper's thresholds
that is the same thing, with looser ones a loop that did stop on its rule
can still fail the probe.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation

from mapping.frame import checked_metric_xyz
from registration.metrics import rotation_error
from registration.result import IterationRecord, RegistrationResult

_reg = o3d.pipelines.registration

# --------------------------------------------------------------------------- configs


class ICPConfig(BaseModel):
    """Point-to-point ICP (Besl & McKay; the paper's PCL baseline), with the paper's Table 2 values.

    Distances are in the local frame's unit: metres.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_correspondence_distance: float = Field(10.0, gt=0, description="d_c: pairs farther apart are ignored")
    max_iterations: int = Field(500, ge=1, description="iter_max")
    relative_fitness: float = Field(
        1e-16, ge=0, description="stop when fitness changes by less than this (and RMSE too); ε_T of the paper"
    )
    relative_rmse: float = Field(
        1e-16, ge=0, description="stop when inlier RMSE changes by less than this (and fitness too); ε_T of the paper"
    )
    transformation_epsilon: float = Field(
        0.0,
        ge=0,
        description="also stop when an iteration moves less than this, PCL-style: squared translation ≤ ε "
        "and 1 − cos(angle) ≤ ε; 0 disables; needs history=True (Open3D has no such rule)",
    )
    leaf_size: float = Field(0.0, ge=0, description="ls: voxel-grid downsampling of both clouds; 0 keeps every point")
    history: bool = Field(True, description="record every iteration; False makes one native Open3D call")

    @model_validator(mode="after")
    def _epsilon_needs_the_stepped_loop(self) -> ICPConfig:
        if self.transformation_epsilon > 0 and not self.history:
            raise ValueError("transformation_epsilon needs history=True: Open3D's native loop has no such rule")
        return self


class PlaneICPConfig(ICPConfig):
    """Point-to-plane ICP (Chen & Medioni): ICP's parameters plus how the target's normals are estimated."""

    normal_radius: float = Field(1.0, gt=0, description="radius of the hybrid search for target normals")
    normal_max_neighbors: int = Field(30, ge=3, description="at most this many neighbours per target normal")


class GICPConfig(ICPConfig):
    """Generalized ICP (Segal et al. 2009), with the paper's Table 2 values.

    Each point's covariance is a plane: Open3D builds R·diag(ε, 1, 1)·Rᵀ from
    the normal of its `covariance_neighbors` nearest neighbours, as the GICP
    paper does with 20.
    """

    covariance_neighbors: int = Field(20, ge=3, description="nearest neighbours per local plane (GICP paper: 20)")
    plane_epsilon: float = Field(1e-3, gt=0, description="ε: the covariance's variance along the normal")


class NDTConfig(BaseModel):
    """Open3D 0.20's Normal Distributions Transform: a Gauss–Newton point-to-distribution variant (Biber & Straßer).

    Open3D models each target voxel of `voxel_size` as a Gaussian and
    minimises the source points' squared Mahalanobis distances to them. The
    paper's Δr is the voxel size. Its Δx is the maximum step of the
    Moré–Thuente line search in PCL's NDT; Open3D takes full Gauss–Newton
    steps, so Δx has no counterpart here. ε_T is `transformation_epsilon` (the
    norm of the update twist), as in PCL. NDT forms no point pairs, so fitness
    and inlier RMSE are measured at `inlier_distance`, the ICP methods' d_c.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_size: float = Field(1.0, gt=0, description="Δr: edge of the target's voxel Gaussians (Table 3)")
    max_iterations: int = Field(500, ge=1, description="iter_max (Table 3)")
    transformation_epsilon: float = Field(1e-16, gt=0, description="ε_T: stop when the update twist's norm is below")
    relative_objective: float = Field(
        1e-16, gt=0, description="stop when the mean Mahalanobis objective changes by less than this fraction"
    )
    min_points_per_voxel: int = Field(6, ge=4, description="target points a voxel needs to hold a Gaussian")
    covariance_regularization: float = Field(
        1e-3, gt=0, lt=1, description="smallest eigenvalue, as a fraction of the largest, of a voxel's covariance"
    )
    outlier_threshold: float = Field(9.0, gt=0, description="largest squared Mahalanobis distance counted")
    neighbor_search: Literal["center", "faces"] = Field(
        "faces", description="voxels searched per point: its own (center), or also its six face neighbours (faces)"
    )
    inlier_distance: float = Field(10.0, gt=0, description="distance for the reported fitness and inlier RMSE")
    leaf_size: float = Field(0.0, ge=0, description="ls: voxel-grid downsampling of both clouds; 0 keeps every point")
    history: bool = Field(True, description="record every iteration; False makes one native Open3D call")

    def option(self, max_iterations: int | None = None) -> _reg.NormalDistributionsTransformOption:
        """These values as Open3D's option, with `max_iterations` in place of the configured one if given."""
        return _reg.NormalDistributionsTransformOption(
            voxel_size=self.voxel_size,
            min_points_per_voxel=self.min_points_per_voxel,
            covariance_regularization=self.covariance_regularization,
            transformation_epsilon=self.transformation_epsilon,
            relative_objective=self.relative_objective,
            max_iteration=self.max_iterations if max_iterations is None else max_iterations,
            outlier_threshold=self.outlier_threshold,
            neighbor_search_type=0 if self.neighbor_search == "center" else 1,
        )


# --------------------------------------------------------------------------- the four methods


def align_icp(
    source_local: np.ndarray, target_local: np.ndarray, config: ICPConfig | None = None, init: np.ndarray | None = None
) -> RegistrationResult:
    """Point-to-point ICP in the local frame: Open3D's `registration_icp` with `TransformationEstimationPointToPoint`."""
    config = config or ICPConfig()
    clouds = _Clouds.make(source_local, target_local, config.leaf_size)
    estimation = _reg.TransformationEstimationPointToPoint()
    return _run_icp_family("icp", clouds, config, _reg.registration_icp, estimation, init)


def align_icp_plane(
    source_local: np.ndarray,
    target_local: np.ndarray,
    config: PlaneICPConfig | None = None,
    init: np.ndarray | None = None,
) -> RegistrationResult:
    """Point-to-plane ICP in the local frame: `registration_icp` with `TransformationEstimationPointToPlane`."""
    config = config or PlaneICPConfig()
    clouds = _Clouds.make(source_local, target_local, config.leaf_size)
    # Once, before the loop: every iteration must see the same normals.
    clouds.target.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(config.normal_radius, config.normal_max_neighbors)
    )
    estimation = _reg.TransformationEstimationPointToPlane()
    return _run_icp_family("icp-plane", clouds, config, _reg.registration_icp, estimation, init)


def align_gicp(
    source_local: np.ndarray, target_local: np.ndarray, config: GICPConfig | None = None, init: np.ndarray | None = None
) -> RegistrationResult:
    """Generalized ICP in the local frame: Open3D's `registration_generalized_icp`."""
    config = config or GICPConfig()
    clouds = _Clouds.make(source_local, target_local, config.leaf_size)
    # Open3D turns normals into plane covariances on every call; estimating the normals once here keeps the
    # planes fixed across the one-iteration calls, as they are inside a single native call.
    neighbours = o3d.geometry.KDTreeSearchParamKNN(config.covariance_neighbors)
    clouds.source.estimate_normals(neighbours)
    clouds.target.estimate_normals(neighbours)
    estimation = _reg.TransformationEstimationForGeneralizedICP(config.plane_epsilon)
    return _run_icp_family("gicp", clouds, config, _reg.registration_generalized_icp, estimation, init)


def align_ndt(
    source_local: np.ndarray, target_local: np.ndarray, config: NDTConfig | None = None, init: np.ndarray | None = None
) -> RegistrationResult:
    """NDT in the local frame: Open3D 0.20's `registration_ndt`."""
    config = config or NDTConfig()
    clouds = _Clouds.make(source_local, target_local, config.leaf_size)
    return _run_ndt(clouds, config, init)


# --------------------------------------------------------------------------- the ICP family's loop


def _run_icp_family(
    method: str,
    clouds: _Clouds,
    config: ICPConfig,
    register: Callable[..., _reg.RegistrationResult],
    estimation: _reg.TransformationEstimation,
    init: np.ndarray | None,
) -> RegistrationResult:
    """Open3D's ICP loop, one iteration per call, each iteration recorded.

    `register` (Open3D's `registration_icp` or `registration_generalized_icp`,
    with `estimation`) evaluates the start, then per iteration: pairs within
    d_c, the update, the new fitness and RMSE; it stops once both changed by
    less than relative_fitness and relative_rmse.
    `iterate(T, 1)` is exactly one such iteration from T, and returns the
    fitness and RMSE after it, so applying the same test between calls
    reproduces the native loop. The results agree to rounding (about 1e-15 on
    the test scene), not bit for bit: each call transforms the source from
    scratch where the native loop composes updates, and Open3D's parallel
    pair search sums in varying order. That rounding is also why the loop
    stops at a fixed point too (`_FIXED_POINT_EPSILON`): at the paper's
    ε_T = 1e-16 the RMSE test alone may never pass.
    """

    def iterate(start: np.ndarray, iterations: int) -> _reg.RegistrationResult:
        """One Open3D call from `start`, capped at `iterations`."""
        return register(
            clouds.source,
            clouds.target,
            config.max_correspondence_distance,
            start,
            estimation,
            _criteria(config, iterations),
        )

    started = time.perf_counter()
    start = _start(init)
    if not config.history:
        native = iterate(start, config.max_iterations)
        transformation = np.array(native.transformation)
        # Open3D does not say whether it stopped early; one more iteration tells whether the result is a fixed
        # point, which is what "converged" means here. At thresholds of 1e-16 the rule itself compares RMSEs
        # to the last bit, so a step of under a nanometre and a nanoradian counts as well.
        probe = iterate(transformation, 1)
        increment = np.array(probe.transformation) @ np.linalg.inv(transformation)
        converged = probe.fitness > 0 and (
            _icp_rule(config, native, probe) or _small_increment(increment, _FIXED_POINT_EPSILON)
        )
        return clouds.result(method, config.max_correspondence_distance, transformation, -1, converged, [], started)

    previous = _reg.evaluate_registration(clouds.source, clouds.target, config.max_correspondence_distance, start)
    transformation, history, converged = start, [], False
    for _ in range(config.max_iterations):
        step = iterate(transformation, 1)
        estimate = np.array(step.transformation)
        increment = estimate @ np.linalg.inv(transformation)
        transformation = estimate
        history.append(IterationRecord(transformation, float(step.inlier_rmse)))
        if step.fitness == 0:  # no pairs within d_c: nothing moves, and nothing was aligned
            break
        if (
            _icp_rule(config, previous, step)
            or _small_increment(increment, config.transformation_epsilon)
            or _small_increment(increment, _FIXED_POINT_EPSILON)
        ):
            converged = True
            break
        previous = step
    return clouds.result(
        method, config.max_correspondence_distance, transformation, len(history), converged, history, started
    )


# A step under a nanometre and a nanoradian: the estimate is at a fixed point to rounding. Open3D's rule at
# thresholds of 1e-16 asks for an RMSE unchanged to the last bits; the native loop, which composes its
# updates, gets there, but the stepped loop re-transforms the source on every call, so its RMSE keeps
# jittering by a few ulps at the fixed point and the rule alone would run to max_iterations.
_FIXED_POINT_EPSILON = 1e-18


def _icp_rule(config: ICPConfig, before: _reg.RegistrationResult, after: _reg.RegistrationResult) -> bool:
    """Open3D's stopping test: fitness and inlier RMSE both changed by less than their thresholds."""
    return (
        abs(after.fitness - before.fitness) < config.relative_fitness
        and abs(after.inlier_rmse - before.inlier_rmse) < config.relative_rmse
    )


def _small_increment(increment: np.ndarray, epsilon: float) -> bool:
    """PCL's transformation epsilon: ‖Δt‖² ≤ ε and 1 − cos(Δθ) ≤ ε (its rotation threshold is 1 − ε)."""
    if epsilon <= 0:
        return False
    angle = rotation_error(increment, np.eye(4))
    # 1 − cos θ as 2·sin²(θ/2): no cancellation near zero.
    return float(increment[:3, 3] @ increment[:3, 3]) <= epsilon and 2.0 * np.sin(angle / 2) ** 2 <= epsilon


def _criteria(config: ICPConfig, iterations: int) -> _reg.ICPConvergenceCriteria:
    return _reg.ICPConvergenceCriteria(
        relative_fitness=config.relative_fitness, relative_rmse=config.relative_rmse, max_iteration=iterations
    )


# --------------------------------------------------------------------------- NDT's loop


def _run_ndt(clouds: _Clouds, config: NDTConfig, init: np.ndarray | None) -> RegistrationResult:
    """Open3D's NDT loop, one Gauss–Newton iteration per call, each iteration recorded.

    Open3D's `registration_ndt` iterates: the mean Mahalanobis objective at
    the current pose; from the second iteration on, stop if it changed by less
    than relative_objective; the update; stop if the update twist's norm is
    below transformation_epsilon. A call with max_iteration=1 is the update
    step alone. Open3D does not return the objective, so `_NDTObjective`
    evaluates it on the same voxel Gaussians; the twist comes back from the
    change of pose. Each call rebuilds the target's voxels, which is what
    makes the history slower than one native call.
    """
    started = time.perf_counter()
    start = _start(init)
    objective = _NDTObjective(clouds.target_points, config)
    if not config.history:
        transformation = _ndt_call(clouds, config, start, config.max_iterations)
        probe = _ndt_call(clouds, config, transformation, 1)
        converged = _ndt_rule(config, clouds.source_points, transformation, probe, objective)
        return clouds.result("ndt", config.inlier_distance, transformation, -1, converged, [], started)

    transformation, history, converged = start, [], False
    cost = objective(clouds.source_points, transformation)
    for _ in range(config.max_iterations):
        estimate = _ndt_call(clouds, config, transformation, 1)
        if np.array_equal(estimate, transformation):
            break  # Open3D refused the step: too few residuals, or a degenerate Hessian (it logs which)
        twist = _update_twist(estimate @ np.linalg.inv(transformation))
        transformation = estimate
        new_cost = objective(clouds.source_points, transformation)
        history.append(IterationRecord(transformation, new_cost))
        if np.linalg.norm(twist) < config.transformation_epsilon:
            converged = True
            break
        if _relative_change(cost, new_cost) < config.relative_objective:
            converged = True
            break
        cost = new_cost
    return clouds.result("ndt", config.inlier_distance, transformation, len(history), converged, history, started)


def _ndt_call(clouds: _Clouds, config: NDTConfig, start: np.ndarray, iterations: int) -> np.ndarray:
    result = _reg.registration_ndt(clouds.source, clouds.target, config.option(iterations), start)
    return np.array(result.transformation)


def _ndt_rule(
    config: NDTConfig, source: np.ndarray, before: np.ndarray, after: np.ndarray, objective: _NDTObjective
) -> bool:
    """The probe after a native call: the step from `before` to `after` stops Open3D's loop, or is negligible."""
    if np.array_equal(before, after):
        return False
    increment = after @ np.linalg.inv(before)
    if np.linalg.norm(_update_twist(increment)) < config.transformation_epsilon:
        return True
    if _small_increment(increment, _FIXED_POINT_EPSILON):
        return True
    return _relative_change(objective(source, before), objective(source, after)) < config.relative_objective


def _relative_change(before: float, after: float) -> float:
    """|before − after| / |before|, as Open3D computes it; NaN (no residuals) never passes a threshold."""
    return abs(before - after) / max(abs(before), np.finfo(np.float64).eps)


def _update_twist(update: np.ndarray) -> np.ndarray:
    """The 6-vector Open3D's NDT solved for: (rx, ry, rz, tx, ty, tz) with R = Rz·Ry·Rx.

    Open3D turns the solution into a matrix with `TransformVector6dToMatrix4d`,
    three angle-axis rotations about z, y and x; the intrinsic ZYX Euler
    angles of the update undo that.
    """
    angles = Rotation.from_matrix(update[:3, :3]).as_euler("ZYX")
    return np.concatenate([angles, update[:3, 3]])


_DENSE_NDT_GRID_CELLS = 2**24  # 128 MB of int64 at most


class _NDTObjective:
    """The mean squared Mahalanobis distance Open3D's NDT minimises, on its voxel Gaussians.

    Voxels are `round(p / voxel_size)` on the target; one with at least
    min_points_per_voxel points holds a Gaussian whose covariance eigenvalues
    are raised to covariance_regularization × the largest. A source point
    contributes its squared Mahalanobis distance to each searched voxel (its
    own, and with neighbor_search="faces" its six face neighbours) where that is at
    most outlier_threshold; the objective is the mean over those terms, NaN
    with fewer than 6.
    """

    def __init__(self, target: np.ndarray, config: NDTConfig) -> None:
        self.config = config
        keys = _round_half_away(target / config.voxel_size)
        cells, voxel, count = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        voxel = voxel.reshape(-1)
        full = count >= config.min_points_per_voxel
        if not full.any():
            raise ValueError(
                f"NDT found no voxel of {config.voxel_size:g} m with {config.min_points_per_voxel} target points "
                f"(the densest has {count.max()}); raise voxel_size or lower min_points_per_voxel"
            )
        mean = np.column_stack([np.bincount(voxel, weights=target[:, a]) for a in range(3)]) / count[:, None]
        spread = target - mean[voxel]
        outer = spread[:, :, None] * spread[:, None, :]
        covariance = np.stack(
            [np.bincount(voxel, weights=outer[:, i, j]) for i in range(3) for j in range(3)], axis=1
        ).reshape(-1, 3, 3)
        cells, mean, covariance = cells[full], mean[full], covariance[full] / (count[full] - 1)[:, None, None]
        values, vectors = np.linalg.eigh(covariance)
        largest = values.max(axis=1)
        usable = largest > 0
        values = np.maximum(values, (largest * config.covariance_regularization)[:, None])[usable]
        vectors = vectors[usable]
        self.information = np.einsum("vik,vk,vjk->vij", vectors, 1.0 / values, vectors)
        self.mean = mean[usable]
        self.low = cells[usable].min(axis=0) - 1
        self.extent = cells[usable].max(axis=0) + 2 - self.low
        if float(np.prod(self.extent.astype(np.float64))) >= 2**62:
            raise ValueError(f"the target spans too many {config.voxel_size:g} m voxels for NDT; raise voxel_size")
        self.grid_cells = grid_cells = int(np.prod(self.extent))
        codes = self._code(cells[usable] - self.low)  # sorted: np.unique sorts the cells lexicographically
        # Voxel lookup: a dense cell → voxel table when the grid is small (unsorted searchsorted is the slow
        # part otherwise), else binary search in the sorted codes.
        self.table = None
        if grid_cells <= _DENSE_NDT_GRID_CELLS:
            self.table = np.full(grid_cells, -1, dtype=np.int64)
            self.table[codes] = np.arange(len(codes))
        self.codes = codes

    def __call__(self, source: np.ndarray, transformation: np.ndarray) -> float:
        """The objective with the source moved by `transformation`."""
        points = source @ transformation[:3, :3].T + transformation[:3, 3]
        cell = _round_half_away(points / self.config.voxel_size) - self.low
        # A point whose own cell is off the padded grid has no Gaussian within one face of it.
        on_grid = np.flatnonzero(np.all((cell >= 0) & (cell < self.extent), axis=1))
        # Face neighbours as code offsets. The grid has an empty margin of one cell, so a step that wraps
        # around a row lands in the margin (or off the grid) and finds nothing, as it should.
        ny, nz = self.extent[1], self.extent[2]
        steps = np.array([0, -ny * nz, ny * nz, -nz, nz, -1, 1])
        if self.config.neighbor_search == "center":
            steps = steps[:1]
        code = (self._code(cell[on_grid])[:, None] + steps).ravel()
        point = np.repeat(on_grid, len(steps))
        valid = (code >= 0) & (code < self.grid_cells)
        voxel = np.full(len(code), -1)
        voxel[valid] = self._voxel_of(code[valid])
        point, voxel = point[voxel >= 0], voxel[voxel >= 0]
        diff = points[point] - self.mean[voxel]
        distance = np.einsum("ni,nij,nj->n", diff, self.information[voxel], diff)
        kept = distance[np.isfinite(distance) & (distance <= self.config.outlier_threshold)]
        return float(kept.sum()) / len(kept) if len(kept) >= 6 else float("nan")

    def _code(self, shifted: np.ndarray) -> np.ndarray:
        return (shifted[:, 0] * self.extent[1] + shifted[:, 1]) * self.extent[2] + shifted[:, 2]

    def _voxel_of(self, code: np.ndarray) -> np.ndarray:
        """The Gaussian's index for each cell code, −1 where the cell holds none."""
        if self.table is not None:
            return self.table[code]
        index = np.minimum(np.searchsorted(self.codes, code), len(self.codes) - 1)
        return np.where(self.codes[index] == code, index, -1)


def _round_half_away(values: np.ndarray) -> np.ndarray:
    """Eigen's round(): halves away from zero (numpy's rint rounds them to even), as int64."""
    whole = np.trunc(values)
    return (whole + np.where(np.abs(values - whole) >= 0.5, np.sign(values), 0.0)).astype(np.int64)


# --------------------------------------------------------------------------- clouds and results


class _Clouds:
    """The Open3D clouds a method iterates on (downsampled by ls) and the full ones it is judged on."""

    def __init__(self, source: np.ndarray, target: np.ndarray, leaf_size: float) -> None:
        self.full_source = _o3d_cloud(source)
        self.full_target = _o3d_cloud(target)
        if leaf_size > 0:
            self.source = self.full_source.voxel_down_sample(leaf_size)
            self.target = self.full_target.voxel_down_sample(leaf_size)
        else:  # the same clouds: the normals the methods estimate leave evaluate_registration's figures alone
            self.source, self.target = self.full_source, self.full_target
        self.source_points = np.asarray(self.source.points)
        self.target_points = np.asarray(self.target.points)

    @classmethod
    def make(cls, source: np.ndarray, target: np.ndarray, leaf_size: float) -> _Clouds:
        return cls(_checked(source, "source_local"), _checked(target, "target_local"), leaf_size)

    def result(
        self,
        method: str,
        inlier_distance: float,
        transformation: np.ndarray,
        iterations: int,
        converged: bool,
        history: list[IterationRecord],
        started: float,
    ) -> RegistrationResult:
        """The result, with fitness and inlier RMSE from `evaluate_registration` on the full clouds."""
        quality = _reg.evaluate_registration(self.full_source, self.full_target, inlier_distance, transformation)
        return RegistrationResult(
            method=method,
            transformation=transformation,
            fitness=float(quality.fitness),
            inlier_rmse=float(quality.inlier_rmse),
            iterations=iterations,
            converged=converged,
            history=history,
            seconds=time.perf_counter() - started,
        )


def _checked(xyz: np.ndarray, name: str) -> np.ndarray:
    points = checked_metric_xyz(xyz, name)
    if len(points) == 0:
        raise ValueError(f"{name} has no points")
    return points


def _o3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _start(init: np.ndarray | None) -> np.ndarray:
    return np.eye(4) if init is None else np.array(init, dtype=np.float64)
