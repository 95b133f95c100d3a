"""registration.ipda: IPDA (Agamennoni et al. 2016) recovers known transforms, robustly, at GICP-like cost."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from registration import ipda
from registration.ipda import IPDAConfig, align_ipda
from registration.metrics import transform_errors

# --------------------------------------------------------------------------- scenes


def _terrain_height(xy: np.ndarray) -> np.ndarray:
    return 0.8 * np.sin(xy[..., 0] / 23.0) + 0.5 * np.cos(xy[..., 1] / 17.0)


def _house(rng, n: int, centre_xy, size_xy, height: float, yaw: float) -> np.ndarray:
    """n points on a box's flat roof and four walls, standing on the terrain, by area."""
    sx, sy = size_xy
    areas = np.array([sx * sy, sx * height, sx * height, sy * height, sy * height])
    roof, wall_n, wall_s, wall_e, wall_w = rng.multinomial(n, areas / areas.sum())
    u = lambda m: rng.uniform(-0.5, 0.5, m)
    parts = [
        np.column_stack([u(roof) * sx, u(roof) * sy, np.full(roof, height)]),
        np.column_stack([u(wall_n) * sx, np.full(wall_n, sy / 2), (u(wall_n) + 0.5) * height]),
        np.column_stack([u(wall_s) * sx, np.full(wall_s, -sy / 2), (u(wall_s) + 0.5) * height]),
        np.column_stack([np.full(wall_e, sx / 2), u(wall_e) * sy, (u(wall_e) + 0.5) * height]),
        np.column_stack([np.full(wall_w, -sx / 2), u(wall_w) * sy, (u(wall_w) + 0.5) * height]),
    ]
    box = np.concatenate(parts)
    c, s = np.cos(yaw), np.sin(yaw)
    box[:, :2] = box[:, :2] @ np.array([[c, s], [-s, c]])
    return box + np.array([*centre_xy, _terrain_height(np.asarray(centre_xy))])


def _houses(rng, count: int, half: float) -> list[tuple]:
    return [
        (
            tuple(rng.uniform(-0.8 * half, 0.8 * half, 2)),
            tuple(rng.uniform(6, 14, 2)),
            rng.uniform(3, 8),
            rng.uniform(0, np.pi),
        )
        for _ in range(count)
    ]


def _scene(rng, n: int, half: float, houses: list[tuple], noise: float, ground_share: float = 0.6) -> np.ndarray:
    """A gently rolling ground square of side 2·half with box houses on it, and Gaussian noise."""
    n_ground = int(n * ground_share)
    xy = rng.uniform(-half, half, (n_ground, 2))
    parts = [np.column_stack([xy, _terrain_height(xy)])]
    parts += [_house(rng, (n - n_ground) // len(houses), *house) for house in houses]
    points = np.concatenate(parts)
    return points + rng.normal(0.0, noise, points.shape)


def _transform(rotvec, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    matrix[:3, 3] = translation
    return matrix


def _moved_by_inverse(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The source as it arrives: `truth` (target-from-source) maps it back onto the target."""
    return (points - truth[:3, 3]) @ truth[:3, :3]


@pytest.fixture(scope="module")
def town():
    """A 60 m square with six houses: a dense 'laser' target, and a sparser, noisier 'vision' source."""
    rng = np.random.default_rng(7)
    houses = _houses(rng, 6, 30.0)
    target = _scene(rng, 40_000, 30.0, houses, noise=0.02)
    source = _scene(rng, 8_000, 25.0, houses, noise=0.05)
    return source, target


TRUTH = _transform([0.02, -0.015, 0.05], [2.5, -1.5, 0.8])  # 3.0 m and 3.2°


@pytest.fixture(scope="module")
def town_aligned(town):
    """The town's source, moved off by TRUTH's inverse, aligned with the default configuration."""
    source, target = town
    return align_ipda(_moved_by_inverse(source, TRUTH), target)


# --------------------------------------------------------------------------- accuracy


def test_a_known_transform_of_metres_and_degrees_is_recovered(town_aligned):
    result = town_aligned
    e_trans, e_rot = result.errors_against(TRUTH)
    assert result.converged and result.method == "ipda-t"
    assert e_trans < 0.02 and e_rot < 5e-4  # its fixed point is 1.0 cm off: sampling, not the optimiser
    assert result.fitness > 0.99 and result.inlier_rmse < 0.5
    assert result.iterations == len(result.history) and result.seconds > 0


def test_init_is_where_the_search_starts(town):
    source, target = town
    result = align_ipda(_moved_by_inverse(source, TRUTH), target, init=TRUTH)
    assert result.errors_against(TRUTH)[0] < 0.02
    assert result.iterations < 10  # it starts at the answer
    first = result.history[0].transformation
    assert transform_errors(first, TRUTH)[0] < 0.05


def test_gaussian_weights_align_clean_data(town):
    source, target = town
    result = align_ipda(_moved_by_inverse(source, TRUTH), target, IPDAConfig(weights="gaussian"))
    e_trans, e_rot = result.errors_against(TRUTH)
    assert result.method == "ipda-gaussian" and result.converged
    assert e_trans < 0.02 and e_rot < 1e-3


def test_a_fixed_sigma_is_used_as_given_and_the_estimated_one_is_better(town, town_aligned):
    # σ = 1 m (the reference implementation's unscaled residuals) over-smooths: every neighbour
    # within a metre weighs about the same. Estimated (the default), σ shrinks to the residuals' scale.
    source, target = town
    fixed = align_ipda(_moved_by_inverse(source, TRUTH), target, IPDAConfig(sigma=1.0)).errors_against(TRUTH)
    estimated = town_aligned.errors_against(TRUTH)
    assert estimated[0] < 0.02 and fixed[0] < 0.2
    assert estimated[0] < fixed[0]


def test_the_estimated_sigma_is_the_em_scale_of_the_residuals():
    # One neighbour per point, offsets drawn with σ = 0.05 m: the EM update returns σ itself.
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0), [0.0]), axis=-1).reshape(-1, 3) * 2.0
    target = grid + rng.normal(0, 0.05, grid.shape)
    config = IPDAConfig(n_kd=1, r_kd=0.5, weights="gaussian", sigma=None)
    pairs = ipda.associate(ipda.TargetIndex(target), grid, config)
    assert pairs.count == len(grid)
    assert ipda.initial_sigma(pairs, config) == pytest.approx(0.05, rel=0.05)
    step = ipda.levenberg_marquardt(pairs, 0.2, config)
    assert step.sigma_estimate == pytest.approx(0.05, rel=0.05)


def test_the_sigma_estimate_leaves_out_points_whose_nearest_neighbour_is_an_outlier():
    # A fifth of the points sit 0.4 m (8σ) off their only neighbour: counted, they would double σ.
    rng = np.random.default_rng(6)
    grid = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0), [0.0]), axis=-1).reshape(-1, 3) * 2.0
    target = grid + rng.normal(0, 0.05, grid.shape)
    source = grid.copy()
    source[::5, 2] += 0.4 * np.where(np.arange(len(source[::5])) % 2 == 0, 1.0, -1.0)
    config = IPDAConfig(n_kd=1, r_kd=1.0, weights="gaussian", sigma=None)
    pairs = ipda.associate(ipda.TargetIndex(target), source, config)
    step = ipda.levenberg_marquardt(pairs, 0.05, config)
    assert step.sigma_estimate == pytest.approx(0.05, rel=0.1)


def test_student_t_beats_point_to_point_icp_sparse_to_dense_with_outliers():
    # The paper's case for IPDA: a sparse, noisy vision cloud against a dense laser one. A quarter of
    # the source is outliers: a shed built since the laser flew, and clutter.
    import open3d as o3d

    rng = np.random.default_rng(11)
    houses = _houses(rng, 6, 30.0)
    target = _scene(rng, 40_000, 30.0, houses, noise=0.02)
    inliers = _scene(rng, 3_000, 25.0, houses[1:], noise=0.1)  # sparse, noisy, and one house is gone
    new_shed = _house(rng, 300, (5.0, -5.0), (6.0, 4.0), 3.0, 0.3)
    clutter = rng.uniform([-25, -25, -1], [25, 25, 10], (700, 3))
    source = _moved_by_inverse(np.concatenate([inliers, new_shed, clutter]), TRUTH)

    ipda_t = align_ipda(source, target, IPDAConfig(weights="student-t")).errors_against(TRUTH)
    cloud = lambda xyz: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    icp = o3d.pipelines.registration.registration_icp(
        cloud(source),
        cloud(target),
        1.5,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100),
    )
    icp_errors = transform_errors(icp.transformation, TRUTH)
    assert ipda_t[0] < 0.1 and ipda_t[1] < 3e-3
    assert ipda_t[0] < 0.6 * icp_errors[0] and ipda_t[1] < 0.6 * icp_errors[1]


# --------------------------------------------------------------------------- the method's parts


def test_weights_follow_the_formulas_on_hand_values():
    s = np.array([[0.0, 1.0, 4.0, np.inf]])  # the last neighbour is missing
    gauss = np.exp(-s / 2)
    np.testing.assert_allclose(ipda.gaussian_weights(s), gauss / gauss.sum(), atol=1e-15)
    nu = 5.0
    kernel = (1 + s / nu) ** (-(nu + 3) / 2)
    share = kernel / kernel.sum()
    t = ipda.student_t_weights(s, nu)
    np.testing.assert_allclose(t, share * (nu + 3) / (nu + s), atol=1e-15)
    assert t[0, 0] == pytest.approx((nu + 3) / nu * share[0, 0])  # s = 0: (ν+3)/ν times its softmax share
    assert t[0, 3] == 0.0 and ipda.gaussian_weights(s)[0, 3] == 0.0
    # A single neighbour takes the whole share: Gaussian weight 1, Student-t weight (ν+3)/(ν+s).
    assert ipda.gaussian_weights([[7.0]])[0, 0] == 1.0
    assert ipda.student_t_weights([[1.0]], nu)[0, 0] == pytest.approx((nu + 3) / (nu + 1))


def test_student_t_weights_fall_for_far_neighbours_where_gaussian_ones_vanish_sooner():
    s = np.array([[0.0, 36.0]])  # a neighbour 6σ away
    assert ipda.student_t_weights(s, 5.0)[0, 1] > 100 * ipda.gaussian_weights(s)[0, 1]


@pytest.mark.parametrize("weights", ["student-t", "gaussian"])
def test_the_normal_equations_hessian_is_jtwj_with_the_residuals_finite_difference_jacobian(weights):
    # A pair's residual (q − x')/σ depends on δ only through its source point x' = Exp(δ)·x: one 3×6
    # Jacobian per source point, so JᵀWJ·σ² = Σ_i W_i (∂x_i'/∂δ)ᵀ(∂x_i'/∂δ), whatever the neighbours.
    rng = np.random.default_rng(5)
    target = rng.uniform(0, 10, (3_000, 3))
    source = rng.uniform(1, 9, (300, 3))
    config = IPDAConfig(n_kd=20, r_kd=2.0, weights=weights)
    sigma = 0.8
    pairs = ipda.associate(ipda.TargetIndex(target), source, config)
    moved_by = ipda.apply_increment(np.array([0.05, -0.02, 0.03, 0.1, 0.2, -0.1]), np.eye(4), pairs.pivot)
    at = ipda._evaluate(pairs, moved_by, sigma, config)
    hessian, _ = ipda._normal_equations(pairs, at)

    def moved(delta):
        increment = ipda.apply_increment(delta, at.increment, pairs.pivot)
        return pairs.points @ increment[:3, :3].T + increment[:3, 3]

    step = 1e-6
    jacobian = np.stack([(moved(step * e) - moved(-step * e)) / (2 * step) for e in np.eye(6)], axis=-1)
    numeric = np.einsum("n,nci,ncj->ij", at.weight_sum, jacobian, jacobian)
    np.testing.assert_allclose(hessian, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())
    np.testing.assert_allclose(ipda.apply_increment(np.zeros(6), at.increment, pairs.pivot), at.increment)


@pytest.mark.parametrize("weights", ["student-t", "gaussian"])
def test_the_normal_equations_gradient_is_the_cost_gradient(weights):
    # JᵀWr with the softmax weights is exactly ∇ Σ c_i: LM's steps descend the cost it accepts them on.
    rng = np.random.default_rng(8)
    target = rng.uniform(0, 10, (3_000, 3))
    source = rng.uniform(1, 9, (300, 3))
    config = IPDAConfig(n_kd=20, r_kd=2.0, weights=weights)
    sigma = 0.8
    pairs = ipda.associate(ipda.TargetIndex(target), source, config)
    start = ipda._evaluate(pairs, np.eye(4), sigma, config)
    _, gradient = ipda._normal_equations(pairs, start)

    def cost(delta):
        return ipda._evaluate(pairs, ipda.apply_increment(delta, np.eye(4), pairs.pivot), sigma, config).cost

    step = 1e-3
    numeric = np.array([(cost(step * e) - cost(-step * e)) / (2 * step) for e in np.eye(6)])
    np.testing.assert_allclose(gradient / sigma**2, numeric, rtol=2e-3, atol=1e-2)


def test_history_records_every_outer_iteration_with_a_falling_cost(town_aligned):
    result = town_aligned
    costs = np.array([record.cost for record in result.history])
    assert np.all(np.isfinite(costs)) and costs[-1] < costs[0]
    assert np.all(np.diff(costs) <= 1e-3 * np.abs(costs[:-1]) + 1e-9)  # monotone, up to association changes
    errors = result.history_errors(TRUTH)
    assert errors.shape == (result.iterations, 2) and errors[-1, 0] < errors[0, 0]
    np.testing.assert_array_equal(result.history[-1].transformation, result.transformation)


def test_voxel_leaf_size_downsamples_the_source_to_voxel_centroids():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.0, 0.0], [1.7, 0.2, 0.0]])
    centroids = ipda.voxel_downsample(points, 1.0)
    np.testing.assert_allclose(sorted(centroids.tolist()), [[0.2, 0.2, 0.2], [1.6, 0.1, 0.0]])
    assert ipda.voxel_downsample(points, 0.0) is points


def test_leaf_size_and_the_paper_table_3_parameters_still_align(town):
    source, target = town
    config = IPDAConfig(r_kd=5.0, n_kd=200, max_iterations=200, leaf_size=1.5)
    e_trans, e_rot = align_ipda(_moved_by_inverse(source, TRUTH), target, config).errors_against(TRUTH)
    assert e_trans < 0.05 and e_rot < 2e-3


def test_extrapolation_reaches_the_same_estimate_in_fewer_iterations(town, town_aligned):
    source, target = town
    fast = town_aligned
    plain = align_ipda(_moved_by_inverse(source, TRUTH), target, IPDAConfig(extrapolate=False))
    assert fast.iterations < plain.iterations
    assert plain.errors_against(TRUTH)[0] < 0.02
    assert transform_errors(fast.transformation, plain.transformation)[0] < 0.005


def test_the_stages_are_even_subsets_growing_fourfold_and_the_last_uses_every_point():
    points = np.arange(100_000, dtype=np.float64)[:, None] * np.ones(3)
    coarse, middle, fine = ipda.coarse_to_fine(points, 10_000)
    assert len(coarse) == 10_000 and np.all(np.diff(coarse[:, 0]) == 10)
    assert len(middle) == 50_000 and np.all(np.diff(middle[:, 0]) == 2)  # every 2nd: at least 4× as many
    assert fine is points
    assert len(ipda.coarse_to_fine(points, 60_000)) == 1 and len(ipda.coarse_to_fine(points, 0)) == 1


def test_points_without_a_neighbour_within_r_kd_get_no_weight():
    rng = np.random.default_rng(2)
    target = rng.uniform(0, 10, (2_000, 3))
    source = np.concatenate([target[:500] + 0.01, [[100.0, 100.0, 100.0]]])
    pairs = ipda.associate(ipda.TargetIndex(target), source, IPDAConfig(r_kd=1.0))
    assert pairs.count == 500  # the far point is left out


def test_clouds_that_never_meet_give_the_initial_guess_unconverged():
    rng = np.random.default_rng(4)
    target = rng.uniform(0, 10, (500, 3))
    result = align_ipda(target + 1000.0, target, IPDAConfig(r_kd=5.0))
    assert not result.converged and result.iterations == 0
    np.testing.assert_array_equal(result.transformation, np.eye(4))
    assert result.fitness == 0.0


# --------------------------------------------------------------------------- bad input


GOOD = np.random.default_rng(0).uniform(0, 10, (100, 3))


@pytest.mark.parametrize(
    ("source", "target", "init", "message"),
    [
        (np.empty((0, 3)), GOOD, None, "source needs at least 3 points"),
        (GOOD, np.empty((0, 3)), None, "target needs at least 3 points"),
        (GOOD[:, :2], GOOD, None, "source must be an N×3"),
        (GOOD, np.where(np.arange(300).reshape(100, 3) == 7, np.nan, GOOD), None, "target holds 1 points with NaN"),
        (GOOD, GOOD, np.eye(3), "init must be 4×4"),
        (GOOD, GOOD, np.diag([2.0, 1, 1, 1]), "init's upper-left 3×3 is not a rotation"),
        (GOOD, GOOD, np.full((4, 4), np.nan), "init holds NaN"),
    ],
)
def test_bad_input_is_named(source, target, init, message):
    with pytest.raises(ValueError, match=message):
        align_ipda(source, target, init=init)


@pytest.mark.parametrize(
    ("field", "value"),
    [("r_kd", 0.0), ("n_kd", 0), ("dof", -1.0), ("sigma", 0.0), ("leaf_size", -1.0), ("weights", "cauchy")],
)
def test_bad_config_values_are_named(field, value):
    with pytest.raises(ValueError, match=field):
        IPDAConfig(**{field: value})


def test_a_fixed_sigma_below_its_floor_is_refused():
    with pytest.raises(ValueError, match="sigma_min"):
        IPDAConfig(sigma=1e-4, sigma_min=1e-3)


# --------------------------------------------------------------------------- cost


@pytest.fixture(scope="module")
def paper_sized_scene():
    """Exp. II's sizes (Figs. 18, 19): 163,595 vision points, 568,839 laser points."""
    rng = np.random.default_rng(1)
    houses = _houses(rng, 14, 90.0)
    target = _scene(rng, 568_839, 90.0, houses, noise=0.03)
    seen = [house for house in houses if max(abs(c) for c in house[0]) < 55]
    source = _scene(rng, 163_595, 60.0, seen[1:] + _houses(rng, 2, 50.0), noise=0.15)  # a house gone, two new
    truth = _transform([0.02, -0.03, 0.06], [3.0, -2.5, 1.5])
    return _moved_by_inverse(source, truth), target, truth


# Its time against Open3D GICP is measured in benchmarks/registration_table.py, not here.
@pytest.mark.slow
@pytest.mark.parametrize(
    "config",
    [IPDAConfig(), IPDAConfig(r_kd=5.0, n_kd=200, max_iterations=200, leaf_size=1.5)],
    ids=["defaults", "table-3"],
)
def test_at_the_papers_size_ipda_t_is_accurate(paper_sized_scene, config):
    source, target, truth = paper_sized_scene
    e_trans, e_rot = align_ipda(source, target, config).errors_against(truth)
    assert e_trans <= 0.10 and e_rot <= 0.01
