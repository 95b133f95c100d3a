"""IPDA: Iterative Probabilistic Data Association (Agamennoni et al., IROS 2016).

The method of "Point Clouds Registration with Probabilistic Data
Association", as the collaborative reconstruction paper uses it (section 3.3,
Tables 1–3) and as ethz-asl/robust_point_cloud_registration implements it.
One outer iteration:

1. **Associate.** Every transformed source point takes the target points
   within r_kd, at most n_kd of them (the nearest). A point with none gets no
   weight.
2. **Weigh.** Each pair's residual r = (q − T·p)/σ gives s = ‖r‖². Over one
   source point's neighbours the weights are a softmax, the E-step of an EM
   over "which neighbour is this point's match":
   Gaussian w = softmax(−s/2); Student-t with ν degrees of freedom
   w = softmax(−(ν+3)/2 · log(1 + s/ν)) · (ν+3)/(ν+s).
3. **Optimise.** Levenberg–Marquardt on SE(3) with the association fixed and
   the weights refreshed after every accepted step (the reference refreshes
   them in a Ceres iteration callback).

Outer iterations repeat 1–3 from the new estimate until the increment or the
relative cost drop is small.

The cost LM minimises is each source point's negative log-likelihood under a
uniform mixture over its neighbours,

    c_i = −log( (1/n_i) · Σ_j exp ℓ(s_ij) ) + 3·log σ,

with ℓ the log-kernel of step 2 (−s/2, or −(ν+3)/2·log(1+s/ν)). Its gradient
is exactly Σ_ij w_ij·J_iᵀ r_ij with the weights of step 2, so LM with JᵀWJ
as its Hessian is the reference's iteratively reweighted least squares, with
a cost to accept or reject each step on. The history records the mean c_i.

Implementation: the target kd-tree is built once; one padded k-nearest query
per outer iteration gives an N×n_kd neighbour array, so every step is a dense
array operation, done in row blocks that stay in cache. The Jacobian of a
pair's residual depends only on its source point, so the 6×6 normal
equations need only the per-point sums Σ_j w_ij and Σ_j w_ij·(q_ij − x_i).
Two accelerations leave the method's fixed point alone: the first outer
iterations run on even subsets of the source (`coarse_pairs`,
`coarse_to_fine`), and consistent increments are extrapolated
(`extrapolate`, see _Extrapolation).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mapping.filters import voxel_ids
from mapping.frame import checked_metric_xyz
from registration.metrics import check_transform
from registration.result import IterationRecord, RegistrationResult

# Per-pair arrays are float32: they hold local offsets shorter than r_kd, where float32's 1e-7
# relative rounding is far below any sensor's noise, and it halves the hot loop's memory traffic.
# Sums over pairs are float64.
_PAIR_DTYPE = np.float32
# ‖d‖² of a missing neighbour: huge but finite, so its weight underflows to exactly 0 and 0·s stays
# 0 (no mask needed). Scaled by 1/σ² with σ ≥ 1e-3 m it is still a finite float32.
_MISSING_SQ = 1e30
# σ's M-step counts a source point only if its nearest neighbour is within the χ²₃ 99 % quantile of s
# (3.37σ): otherwise the bounded but non-zero pull of gross outliers, scene changes and points past
# the target's edge would inflate σ, and a larger σ weighs those outliers more (see IPDAConfig).
_INLIER_S = 11.345
# Pairs per block of the row-blocked passes: ~1 MB per float32 array, so a block's temporaries stay
# in cache and below glibc's mmap threshold (no page faults from fresh N×k arrays on every step).
_BLOCK_PAIRS = 1 << 18


class IPDAConfig(BaseModel):
    """IPDA parameters. r_kd 5, n_kd 50, ls 0 and Student-t weights are the paper's Table 2.

    `sigma` scales the residuals (metres). None, the default, estimates it:
    a fixed 1 m (the reference's unscaled residuals) weighs every neighbour
    within a metre about equally, and on the project's real scan pair ends
    0.17 m off where the estimate ends 0.02 m off. The estimate starts at the
    RMS per-axis offset of all pairs of the first association. After each
    outer iteration it takes the EM scale update at LM's final weights,
    σ² = Σ_i∈I Σ_j w_ij ‖q_ij − x_i‖² / (3·|I|) (for Student-t weights the
    t-distribution's M-step, for Gaussian the mixture's), clipped: I holds
    the source points whose nearest neighbour lies within 3.37σ (s below
    χ²₃'s 99 % quantile). Unclipped, outliers inflate σ (each pulls with a
    bounded weight, (ν+3)·σ² at most), which weighs outliers more in turn:
    on the benchmark site's Exp. II case with Table 3's setting, the clipped
    estimate ends 0.024 m off, the plain one 0.130 m. σ never goes below
    `sigma_min`.

    Stopping: the outer loop has converged when one iteration's LM moves the
    source centroid by less than `translation_tolerance` and rotates it by
    less than `rotation_tolerance`, or lowers the cost on that iteration's
    association by less than `relative_cost_tolerance` (relative). The same
    rules end an iteration's LM steps early. `max_iterations` counts outer
    iterations over all stages (see `coarse_pairs`).

    `inlier_distance` (None: r_kd) is the radius of the result's Open3D-style
    fitness and inlier_rmse, computed on the full source cloud.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    r_kd: float = Field(5.0, gt=0, description="kd-tree search radius (m), the paper's r_kd")
    n_kd: int = Field(50, ge=1, description="at most this many neighbours per source point, the paper's n_kd")
    max_iterations: int = Field(100, ge=1, description="outer iterations (associations), the paper's iter_max")
    inner_iterations: int = Field(4, ge=1, description="LM steps per association")
    weights: Literal["student-t", "gaussian"] = "student-t"
    dof: float = Field(5.0, gt=0, description="ν, the Student-t degrees of freedom")
    sigma: float | None = Field(None, gt=0, description="residual scale (m); None estimates it")
    sigma_min: float = Field(1e-3, ge=1e-3, description="floor of the estimated sigma (m)")
    relative_cost_tolerance: float = Field(1e-6, ge=0)
    translation_tolerance: float = Field(1e-4, ge=0, description="m, movement of the source centroid")
    rotation_tolerance: float = Field(1e-5, ge=0, description="rad")
    leaf_size: float = Field(0.0, ge=0, description="voxel leaf (m) downsampling the source, the paper's ls; 0: none")
    lm_lambda0: float = Field(1e-4, gt=0, description="initial LM damping, relative to diag(JᵀWJ)")
    lm_lambda_factor: float = Field(10.0, gt=1, description="λ grows by this on a rejected step, shrinks on a kept one")
    inlier_distance: float | None = Field(None, gt=0, description="fitness/inlier_rmse radius (m); None uses r_kd")
    coarse_pairs: int = Field(500_000, ge=0, description="start on ~coarse_pairs/n_kd source points, then 4× more")
    extrapolate: bool = Field(True, description="try longer steps along consistent increments (see _Extrapolation)")

    @model_validator(mode="after")
    def _sigma_is_above_its_floor(self) -> IPDAConfig:
        if self.sigma is not None and self.sigma < self.sigma_min:
            raise ValueError(f"sigma ({self.sigma}) must not be below sigma_min ({self.sigma_min})")
        return self


def align_ipda(
    source: np.ndarray,
    target: np.ndarray,
    config: IPDAConfig | None = None,
    init: np.ndarray | None = None,
) -> RegistrationResult:
    """Align `source` (N×3) to `target` (M×3) by IPDA; both in one local metric frame, float64.

    `init` is the initial target-from-source 4×4 (identity if None). The
    result's transformation maps source points onto the target. Its history
    holds one record per outer iteration: the estimate after it and the mean
    cost per associated source point (module docstring). If no source point
    ever has a target point within r_kd, the result is `init`, unconverged.
    """
    config = config or IPDAConfig()
    started = time.perf_counter()
    source, target, transform = _checked_inputs(source, target, init)
    points = _spatially_ordered(voxel_downsample(source, config.leaf_size))
    index = TargetIndex(target)

    history: list[IterationRecord] = []
    sigma, converged = config.sigma, False
    for stage_points in coarse_to_fine(points, config.coarse_pairs // config.n_kd):
        transform, sigma, converged = _outer_iterations(index, stage_points, transform, sigma, config, history)

    fitness, inlier_rmse = inlier_figures(index, _apply(transform, source), config.inlier_distance or config.r_kd)
    return RegistrationResult(
        method="ipda-t" if config.weights == "student-t" else "ipda-gaussian",
        transformation=transform,
        fitness=fitness,
        inlier_rmse=inlier_rmse,
        iterations=len(history),
        converged=converged,
        history=history,
        seconds=time.perf_counter() - started,
    )


def _outer_iterations(
    index: TargetIndex,
    points: np.ndarray,
    transform: np.ndarray,
    sigma: float | None,
    config: IPDAConfig,
    history: list[IterationRecord],
) -> tuple[np.ndarray, float | None, bool]:
    """Associate, weigh, optimise, until a stopping rule holds or `history` reaches max_iterations.

    Within one call and at a fixed σ the recorded costs never rise (see
    _Extrapolation); a new σ or a new point set starts a new scale.
    """
    if len(history) >= config.max_iterations:
        return transform, sigma, False
    pairs = associate(index, _apply(transform, points), config)
    if pairs is None:  # no source point has a target point within r_kd
        return transform, sigma, False
    sigma = sigma or initial_sigma(pairs, config)
    extrapolation = _Extrapolation(config)
    while len(history) < config.max_iterations:
        step = levenberg_marquardt(pairs, sigma, config)
        plain, plain_cost = step.increment @ transform, mean_cost(pairs, step.cost, sigma)
        if step.small_increment or step.small_cost_drop:
            history.append(IterationRecord(transformation=plain, cost=plain_cost))
            return plain, sigma, True
        # Try going further along this increment. The trial stands only if the cost at its fresh
        # association beats what LM reached, an upper bound of the plain estimate's own cost.
        trial = extrapolation.propose(step, pairs.radius, plain)
        trial_pairs = associate(index, _apply(trial, points), config) if trial is not None else None
        trial_cost = association_cost(trial_pairs, sigma, config) if trial_pairs is not None else np.inf
        if extrapolation.judge(trial_cost < plain_cost):
            index.retire(pairs)
            transform, pairs, cost = trial, trial_pairs, trial_cost
        else:
            index.retire(trial_pairs)
            index.retire(pairs)
            transform, cost = plain, plain_cost
            pairs = associate(index, _apply(transform, points), config)
        history.append(IterationRecord(transformation=transform.copy(), cost=cost))
        if config.sigma is None:
            sigma = step.sigma_estimate
        if pairs is None:
            break
    return transform, sigma, False


# --------------------------------------------------------------------------- input and preprocessing


def _checked_inputs(source: np.ndarray, target: np.ndarray, init: np.ndarray | None):
    clouds = []
    for name, cloud in (("source", source), ("target", target)):
        cloud = checked_metric_xyz(cloud, name)
        if len(cloud) < 3:
            raise ValueError(f"{name} needs at least 3 points to fix a rigid transform, got {len(cloud)}")
        clouds.append(cloud)
    transform = np.eye(4) if init is None else check_transform(init, "init").copy()
    return clouds[0], clouds[1], transform


def voxel_downsample(points: np.ndarray, leaf_size: float) -> np.ndarray:
    """One point per occupied voxel of edge `leaf_size`, the centroid of its points (PCL's VoxelGrid); 0 keeps all.

    The paper's ls. Averaging tames photogrammetric noise, but at sharp edges
    a centroid floats off the surfaces. Keeping the real point nearest each
    centroid instead was tried: with Table 3's setting it did better on the
    box houses of tests/test_ipda.py (0.053 m against 0.090 m), worse on the
    benchmark site's case II (0.063 m against 0.024 m).
    """
    if leaf_size <= 0:
        return points
    voxel, count = voxel_ids(np.floor((points - points.min(axis=0)) / leaf_size).astype(np.int64))
    return np.column_stack([np.bincount(voxel, weights=points[:, c]) for c in range(3)]) / count[:, None]


def _spatially_ordered(points: np.ndarray) -> np.ndarray:
    # kd-tree leaf order: neighbouring queries hit the same target cells (warm caches), and a stride
    # through it is an even spatial subset.
    return points[cKDTree(points).indices] if len(points) > 1 else points


def coarse_to_fine(points: np.ndarray, coarse_points: int) -> list[np.ndarray]:
    """The point sets the outer iterations run on, in turn: even subsets growing 4× from `coarse_points`, then all.

    Far from the solution, IPDA's progress per association hardly depends on
    how many source points take part, but its cost does; so the walk to the
    solution runs on every n-th point in kd-tree leaf order, the slow final
    approach on 4× as many, and only the last iterations on them all. A
    subset is used while the cloud has at least twice its size; 0 skips them.
    `align_ipda` starts at coarse_pairs/n_kd points: an association costs in
    proportion to its pairs.
    """
    stages, size = [], coarse_points
    while 0 < size and 2 * size <= len(points):
        stages.append(points[:: len(points) // size])
        size *= 4
    return [*stages, points]


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    # Written out rather than `points @ R.T`: a threaded BLAS call on an N×3·3×3 product is 10× slower
    # here, and its spinning threads then slow the kd-tree search that follows.
    rotation = transform[:3, :3]
    rotated = points[:, :1] * rotation[:, 0] + points[:, 1:2] * rotation[:, 1] + points[:, 2:] * rotation[:, 2]
    return rotated + transform[:3, 3]


def _blocks(rows: int, width: int) -> list[slice]:
    step = max(1, _BLOCK_PAIRS // max(width, 1))
    return [slice(start, min(start + step, rows)) for start in range(0, rows, step)]


# --------------------------------------------------------------------------- association


class TargetIndex:
    """The target cloud's kd-tree, built once, and a float32 copy of the target about its centroid.

    "The nearest n_kd within r_kd" (PCL's radiusSearch with a max_nn, as the
    reference calls it) is a k-nearest search whose results beyond r_kd are
    dropped. The search is Open3D's (nanoflann, multithreaded): on 163k
    queries × 50 neighbours in 569k points it took 0.6–0.8 of the time of
    scipy's cKDTree with `workers=-1` on two cores (with n_kd 200, the same).
    The float32 copy halves the traffic of gathering the neighbour offsets;
    about the centroid its rounding is ~1e-7 of the cloud's extent.
    """

    def __init__(self, target: np.ndarray):
        import open3d as o3d  # heavy: imported when a registration runs, not with the module

        self._tensor = o3d.core.Tensor
        self._search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(target))
        self._search.knn_index()
        self.size = len(target)
        self.centre = target.mean(axis=0)
        self.local = (target - self.centre).astype(_PAIR_DTYPE)
        self._spare: list[Association] = []

    def buffers(self, rows: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Offset arrays for a new association, reusing a retired one's: first-touching ~100 MB of fresh
        pages costs more than the neighbour search on it."""
        for i, old in enumerate(self._spare):
            if old.offsets.shape == (rows, k, 3):
                del self._spare[i]
                return old.offsets, old.offsets_sq
        return np.empty((rows, k, 3), dtype=_PAIR_DTYPE), np.empty((rows, k), dtype=_PAIR_DTYPE)

    def retire(self, pairs: Association | None) -> None:
        """Hand back an association that is no longer used, for `buffers` to reuse."""
        if pairs is not None:
            self._spare = [pairs, *self._spare[:1]]

    def nearest_within(self, points: np.ndarray, k: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices and squared distances (N×k, nearest first); beyond `radius` the distance is +inf."""
        index, sq_distance = self._search.knn_search(self._tensor(np.ascontiguousarray(points)), min(k, self.size))
        index, sq_distance = index.numpy(), sq_distance.numpy()
        sq_distance[sq_distance > radius**2] = np.inf
        return index, sq_distance


@dataclass
class Association:
    """The padded neighbour array of one outer iteration, for the source points that have a neighbour.

    offsets[i, j] = q_ij − x_i (target neighbour minus transformed source
    point); offsets_sq is its squared norm. Where a point has fewer than k
    neighbours within r_kd, offsets_sq is _MISSING_SQ and the offset is that
    of a farther point: the pair's weight underflows to exactly 0.
    """

    points: np.ndarray  # (n, 3) float64, the transformed source points x_i
    offsets: np.ndarray  # (n, k, 3) _PAIR_DTYPE
    offsets_sq: np.ndarray  # (n, k) _PAIR_DTYPE
    log_counts: np.ndarray  # (n,) float64, log of the number of neighbours within r_kd
    pivot: np.ndarray  # (3,) the centroid of `points`: increments rotate about it
    radius: float  # RMS distance of `points` from the pivot: turns a rotation into a length
    start: tuple[float, _Evaluation] | None = None  # (σ, the evaluation at the points' own positions)

    @property
    def count(self) -> int:
        return len(self.points)

    def blocks(self) -> list[slice]:
        return _blocks(self.count, self.offsets.shape[1])

    def evaluate_start(self, sigma: float, config: IPDAConfig) -> _Evaluation:
        if self.start is None or self.start[0] != sigma:
            self.start = (sigma, _evaluate(self, np.eye(4), sigma, config))
        return self.start[1]


def associate(index: TargetIndex, points: np.ndarray, config: IPDAConfig) -> Association | None:
    """Step 1: the target points within r_kd of each transformed source point, at most n_kd (the nearest)."""
    k = min(config.n_kd, index.size)
    offsets, offsets_sq = index.buffers(len(points), k)
    counts = np.empty(len(points), dtype=np.int64)
    local_points = (points - index.centre).astype(_PAIR_DTYPE)
    for rows in _blocks(len(points), max(k // 4, 1)):  # 4× longer blocks: each search call has a fixed cost
        neighbour, sq_distance = index.nearest_within(points[rows], k, config.r_kd)
        np.take(index.local, neighbour, axis=0, out=offsets[rows])
        offsets[rows] -= local_points[rows, None, :]
        np.minimum(sq_distance, _MISSING_SQ, out=offsets_sq[rows], casting="unsafe")
        counts[rows] = np.isfinite(sq_distance).sum(axis=1)
    keep = counts > 0
    if not keep.any():
        return None
    if not keep.all():
        points, offsets, offsets_sq, counts = points[keep], offsets[keep], offsets_sq[keep], counts[keep]
    width = int(counts.max())  # neighbours come nearest first: the columns past the widest row are empty
    if width < k:
        offsets, offsets_sq = np.ascontiguousarray(offsets[:, :width]), np.ascontiguousarray(offsets_sq[:, :width])
    pivot = points.mean(axis=0)
    radius = float(np.sqrt(np.einsum("nc,nc->", points - pivot, points - pivot) / len(points)))
    return Association(points, offsets, offsets_sq, np.log(counts), pivot, radius)


def association_cost(pairs: Association, sigma: float, config: IPDAConfig) -> float:
    """The mean cost per associated source point, at the association's own positions (σ term included)."""
    return mean_cost(pairs, pairs.evaluate_start(sigma, config).cost, sigma)


def mean_cost(pairs: Association, total: float, sigma: float) -> float:
    """The mean c_i over the associated source points, given their Σ c_i without the 3·log σ term.

    Points without a neighbour are left out rather than charged a cost: with
    a partial overlap, any charge pulls the estimate towards poses that keep
    more of the source over the target.
    """
    return total / pairs.count + 3.0 * np.log(sigma)


def initial_sigma(pairs: Association, config: IPDAConfig) -> float:
    """σ's starting value when it is estimated: the RMS per-axis offset over all pairs of the first association."""
    found = pairs.offsets_sq < _MISSING_SQ
    mean_sq = float(pairs.offsets_sq.sum(where=found, dtype=np.float64)) / (3 * int(found.sum()))
    return max(float(np.sqrt(mean_sq)), config.sigma_min)


# --------------------------------------------------------------------------- weights


def gaussian_weights(s: np.ndarray) -> np.ndarray:
    """w_ij = softmax_j(−s_ij/2) over each row of s (K×n_kd; +inf marks a missing neighbour)."""
    return _weights_and_cost(np.array(s, dtype=np.float64, ndmin=2), "gaussian", 0.0)[0]


def student_t_weights(s: np.ndarray, dof: float) -> np.ndarray:
    """w_ij = softmax_j(−(ν+3)/2·log(1+s_ij/ν)) · (ν+3)/(ν+s_ij) over each row of s (+inf: missing)."""
    return _weights_and_cost(np.array(s, dtype=np.float64, ndmin=2), "student-t", dof)[0]


def _weights_and_cost(s: np.ndarray, kind: str, dof: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 on K×k squared scaled residuals: the weights, and each row's −log Σ_j exp ℓ_ij.

    Each row needs one finite entry at least.
    """
    if kind == "student-t":
        expected_precision = (dof + 3.0) / (dof + s)  # E[u], the t's latent precision, given s
        logits = np.log1p(s / dof)
        logits *= -(dof + 3.0) / 2.0
    else:
        expected_precision = None
        logits = s * -0.5
    top = logits.max(axis=1)
    logits -= top[:, None]
    share = np.exp(logits, out=logits)
    total = share.sum(axis=1, dtype=np.float64)
    share *= (1.0 / total).astype(share.dtype)[:, None]
    if expected_precision is not None:
        share *= expected_precision
    return share, -(top + np.log(total))


# --------------------------------------------------------------------------- Levenberg–Marquardt on SE(3)


def apply_increment(delta: np.ndarray, transform: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """exp(δ) left-multiplied onto `transform`, with δ = (rotation vector ω, translation v) about `pivot` c.

    The increment maps x ↦ Exp(ω)·(x − c) + c + v. Rotating about the source's
    centroid rather than the frame's origin keeps rotation and translation
    apart in the normal equations.
    """
    rotation = Rotation.from_rotvec(delta[:3]).as_matrix()
    increment = np.eye(4)
    increment[:3, :3] = rotation
    increment[:3, 3] = pivot + delta[3:] - rotation @ pivot
    return increment @ transform


@dataclass
class _Evaluation:
    """The cost at one increment, and what the normal equations and the σ update need there."""

    increment: np.ndarray  # 4×4, applied to the association's points
    cost: float  # Σ_i c_i without the 3·log σ term
    weight_sum: np.ndarray  # (n,) W_i = Σ_j w_ij
    weighted_offset: np.ndarray  # (n, 3) m_i = Σ_j w_ij (q_ij − x_i), x_i where the association took it
    inlier_sq: float  # Σ_ij w_ij ‖q_ij − x_i'‖² over the points whose nearest s is below _INLIER_S
    inlier_count: int  # how many points those are

    def sigma_update(self, sigma: float, config: IPDAConfig) -> float:
        """σ's clipped EM update, √(inlier_sq / (3·inlier_count)); σ itself if no point is an inlier."""
        if self.inlier_count == 0:
            return sigma
        return max(float(np.sqrt(self.inlier_sq / (3.0 * self.inlier_count))), config.sigma_min)


def _evaluate(pairs: Association, increment: np.ndarray, sigma: float, config: IPDAConfig) -> _Evaluation:
    """Residuals, weights and cost of every pair, with the association's points moved by `increment`."""
    moved = (_apply(increment, pairs.points) - pairs.points).astype(_PAIR_DTYPE)  # u_i = x_i' − x_i
    moved_sq = np.einsum("nc,nc->n", moved, moved)
    inv_var = _PAIR_DTYPE(1.0 / sigma**2)
    weight_sum = np.empty(pairs.count)
    weighted_offset = np.empty((pairs.count, 3))
    cost = inlier_sq = 0.0
    inlier_count = 0
    for rows in pairs.blocks():
        offsets = pairs.offsets[rows]
        # s·σ² = ‖d − u‖² = ‖d‖² − 2·d·u + ‖u‖²: one read of the offsets, no block×k×3 temporary.
        s = np.matmul(offsets, moved[rows, :, None])[..., 0]
        s *= -2.0
        s += pairs.offsets_sq[rows]
        s += moved_sq[rows, None]
        np.maximum(s, 0.0, out=s)
        s *= inv_var
        weights, row_cost = _weights_and_cost(s, config.weights, config.dof)
        weight_sum[rows] = weights.sum(axis=1)
        weighted_offset[rows] = np.matmul(weights[:, None, :], offsets)[:, 0]
        cost += float(row_cost.sum(dtype=np.float64))
        inlier = s.min(axis=1) < _INLIER_S
        inlier_sq += float(np.einsum("nk,nk->", weights[inlier], s[inlier]))
        inlier_count += int(inlier.sum())
    cost += float(pairs.log_counts.sum())
    return _Evaluation(increment, cost, weight_sum, weighted_offset, inlier_sq / inv_var, inlier_count)


def _normal_equations(pairs: Association, at: _Evaluation) -> tuple[np.ndarray, np.ndarray]:
    """JᵀWJ and JᵀWr, both times σ², at an evaluation, from per-point sums: O(n), not O(n·k).

    A pair's Jacobian is its source point's, J_i = ∂r/∂δ = [[x_i' − c]×, −I]/σ for δ applied by
    `apply_increment` about the pivot c; it is never formed, only its sums weighted by W_i.
    """
    x = _apply(at.increment, pairs.points)
    y = x - pairs.pivot
    w = at.weight_sum
    a = at.weighted_offset - w[:, None] * (x - pairs.points)  # Σ_j w_ij (q_ij − x_i') = m_i − W_i·u_i
    s0, s1, s2 = w.sum(), np.einsum("n,nc->c", w, y), np.einsum("n,na,nb->ab", w, y, y)
    hessian = np.zeros((6, 6))
    hessian[:3, :3] = np.trace(s2) * np.eye(3) - s2  # Σ W_i [y_i]×ᵀ[y_i]×
    hessian[:3, 3:] = _skew(s1)
    hessian[3:, :3] = -_skew(s1)
    hessian[3:, 3:] = s0 * np.eye(3)
    gradient = np.concatenate([np.cross(a, y).sum(axis=0), -a.sum(axis=0)])
    return hessian, gradient


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass
class LMStep:
    """What one outer iteration's LM run achieved."""

    increment: np.ndarray  # 4×4, left-multiplied onto the target-from-source estimate
    cost: float  # final Σ_i c_i over the associated points, without the 3·log σ term
    small_increment: bool
    small_cost_drop: bool
    sigma_estimate: float  # σ's clipped EM update at the final weights
    twist: np.ndarray  # (rotation vector, displacement of the pivot) of the increment
    pivot: np.ndarray  # where the increment took the association's pivot


def levenberg_marquardt(pairs: Association, sigma: float, config: IPDAConfig) -> LMStep:
    """Step 3: damped Gauss–Newton on one association's cost, the weights refreshed after each accepted step."""
    current = pairs.evaluate_start(sigma, config)
    start_cost = current.cost
    damping = config.lm_lambda0
    for _ in range(config.inner_iterations):
        hessian, gradient = _normal_equations(pairs, current)
        diagonal = np.diag(hessian) + 1e-12 * np.trace(hessian)  # keeps a degenerate direction solvable
        delta = np.linalg.solve(hessian + damping * np.diag(diagonal), -gradient)
        candidate = _evaluate(pairs, apply_increment(delta, current.increment, pairs.pivot), sigma, config)
        if candidate.cost < current.cost:
            drop = (current.cost - candidate.cost) / max(current.cost, 1e-300)
            current, damping = candidate, damping / config.lm_lambda_factor
            if drop < config.relative_cost_tolerance or _is_small(delta[3:], delta[:3], config):
                break
        else:
            damping *= config.lm_lambda_factor
    moved = current.increment[:3, :3] @ pairs.pivot + current.increment[:3, 3] - pairs.pivot
    rotvec = Rotation.from_matrix(current.increment[:3, :3]).as_rotvec()
    return LMStep(
        increment=current.increment,
        cost=current.cost,
        small_increment=_is_small(moved, rotvec, config),
        small_cost_drop=start_cost - current.cost <= config.relative_cost_tolerance * start_cost,
        sigma_estimate=current.sigma_update(sigma, config),
        twist=np.concatenate([rotvec, moved]),
        pivot=pairs.pivot + moved,
    )


def _is_small(translation: np.ndarray, rotation: np.ndarray, config: IPDAConfig) -> bool:
    small_translation = np.linalg.norm(translation) < config.translation_tolerance
    return bool(small_translation and np.linalg.norm(rotation) < config.rotation_tolerance)


# --------------------------------------------------------------------------- outer-loop acceleration


class _Extrapolation:
    """Besl & McKay's accelerated ICP (PAMI 1992, section IV-B), with a safeguard.

    With n_kd capping the neighbours on a dense target, one association lets
    the source move only a fraction of a neighbourhood, so from far away IPDA
    walks in many small steps that point the same way. When an increment
    agrees with the one before (cosine above ALIGNED, rotations weighted by
    the cloud's RMS radius), the estimate is tried `factor` increments further
    on. The trial stands only if the cost at its fresh association is below
    the cost LM reached, an upper bound of the plain estimate's own cost (the
    nearest n_kd neighbours fit at least as well as the old ones), so the
    recorded costs never rise. A trial that stands doubles the factor (up
    to MAX_FACTOR); one that falls quarters it, a turn of direction halves it.
    """

    ALIGNED = 0.8
    MAX_FACTOR = 64.0

    def __init__(self, config: IPDAConfig):
        self.enabled = config.extrapolate
        self.factor = 1.0
        self.previous: np.ndarray | None = None
        self.tried = False

    def propose(self, step: LMStep, radius: float, plain: np.ndarray) -> np.ndarray | None:
        """The trial estimate after `plain`, or None when the increments do not agree (or it is off)."""
        direction = np.concatenate([step.twist[:3] * radius, step.twist[3:]])
        previous, self.previous = self.previous, direction
        self.tried = False
        if not self.enabled or previous is None:
            return None
        norms = np.linalg.norm(previous) * np.linalg.norm(direction)
        if norms == 0 or previous @ direction < self.ALIGNED * norms:
            self.factor = max(1.0, self.factor / 2)
            return None
        self.tried = True
        return apply_increment(self.factor * step.twist, plain, step.pivot)

    def judge(self, better: bool) -> bool:
        """Whether the trial stands: it must have been tried, and be `better`."""
        if not self.tried:
            return False
        self.factor = min(2.0 * self.factor, self.MAX_FACTOR) if better else max(1.0, self.factor / 4)
        return better


# --------------------------------------------------------------------------- quality figures


def inlier_figures(index: TargetIndex, aligned_source: np.ndarray, inlier_distance: float) -> tuple[float, float]:
    """Open3D's fitness (the share of source points with a target point within the distance) and inlier RMSE."""
    _, sq_distance = index.nearest_within(aligned_source, 1, inlier_distance)
    inliers = sq_distance[np.isfinite(sq_distance)]
    fitness = len(inliers) / len(aligned_source)
    return fitness, float(np.sqrt(np.mean(inliers))) if len(inliers) else 0.0
