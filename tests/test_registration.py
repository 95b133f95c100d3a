"""registration.api: every method through one `register`, in world coordinates, UTM-sized or not."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.cloud import PointCloud
from registration import open3d_methods as o3m
from registration.api import (
    METHODS,
    RegistrationError,
    config_model,
    local_from_world,
    register,
    transform_cloud,
    world_from_local,
)
from registration.metrics import transform_errors

UTM_SHIFT = np.array([500_000.0, 6_480_000.0, 100.0])
# NDT's default voxel (Table 3's Δr = 1 m) needs 6 target points per 1 m cell; this target has ~4 per m² of surface.
EASY_CONFIG = {"ndt": {"voxel_size": 2.0}}
ALL_METHODS = list(METHODS)


def _surface_samples(rng: np.random.Generator, points_per_m2: float) -> np.ndarray:
    """A gently sloped 40 m × 40 m ground with four boxes of different sizes: no symmetry for ICP to slide along."""
    patches = [((-20, -20, 0), (40, 0, 0), (0, 40, 0))]
    for (x, y), (dx, dy, dz) in [
        ((-12, -8), (6, 4, 5)),
        ((6, 4), (5, 8, 3)),
        ((-4, 10), (3, 3, 8)),
        ((9, -13), (8, 3, 2)),
    ]:
        o, X, Y, Z = np.array([x, y, 0.0]), np.array([dx, 0, 0.0]), np.array([0, dy, 0.0]), np.array([0, 0, dz])
        patches += [(o + Z, X, Y), (o, X, Z), (o + Y, X, Z), (o, Y, Z), (o + X, Y, Z)]  # roof and four walls
    points = []
    for corner, u, v in patches:
        n = int(points_per_m2 * np.linalg.norm(np.cross(u, v)))
        a, b = rng.uniform(0, 1, (2, n, 1))
        points.append(np.asarray(corner) + a * np.asarray(u) + b * np.asarray(v))
    xyz = np.concatenate(points)
    xyz[:, 2] += 0.03 * xyz[:, 0] + 0.02 * rng.standard_normal(len(xyz))  # slope and 2 cm noise
    return xyz


def _rigid(yaw_pitch_roll_deg, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("ZYX", yaw_pitch_roll_deg, degrees=True).as_matrix()
    matrix[:3, 3] = translation
    return matrix


# The truth: target-from-source, ~1 m and ~3°.
TRUTH = _rigid([3.0, 1.0, -1.0], [0.8, -0.6, 0.3])


def _apply(matrix: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ matrix[:3, :3].T + matrix[:3, 3]


@pytest.fixture(scope="module")
def scene():
    """(source, target) at the origin: independent samplings, the source sparser and inside the target's area."""
    target = _surface_samples(np.random.default_rng(0), 4.0)
    surface = _surface_samples(np.random.default_rng(1), 2.0)
    surface = surface[np.all(np.abs(surface[:, :2]) < 15, axis=1)]
    return _apply(np.linalg.inv(TRUTH), surface), target


def _conjugate(matrix: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The same motion in a frame whose origin is `shift` away: S·T·S⁻¹."""
    there, back = np.eye(4), np.eye(4)
    there[:3, 3], back[:3, 3] = shift, -shift
    return there @ matrix @ back


@pytest.fixture(scope="module")
def results(scene):
    """Each method's result at the origin and on the scene moved to UTM-sized coordinates, computed once."""
    source, target = scene
    cache = {}

    def get(method: str, where: str):
        if (method, where) not in cache:
            shift = UTM_SHIFT if where == "utm" else np.zeros(3)
            crs = "EPSG:32632" if where == "utm" else None
            cache[method, where] = register(
                PointCloud(source + shift, crs), PointCloud(target + shift, crs), method, EASY_CONFIG.get(method)
            )
        return cache[method, where]

    return get


# --------------------------------------------------------------------------- recovering a known transform


@pytest.mark.parametrize("method", ALL_METHODS)
def test_every_method_recovers_a_known_transform_on_an_easy_scene(results, method):
    result = results(method, "origin")
    e_trans, e_rot = result.errors_against(TRUTH)
    assert transform_errors(np.eye(4), TRUTH)[0] > 1.0  # it starts a metre and 3° off
    assert e_trans < 0.1 and e_rot < np.radians(0.3), (e_trans, np.degrees(e_rot))
    assert result.converged and result.method == method
    assert result.fitness > 0.95 and result.inlier_rmse < 0.5


@pytest.mark.parametrize("method", ALL_METHODS)
def test_utm_sized_coordinates_give_the_same_alignment_as_at_the_origin(results, scene, method):
    at_origin, at_utm = results(method, "origin"), results(method, "utm")
    truth_utm = _conjugate(TRUTH, UTM_SHIFT)
    # The world transform differs (it rotates about a far-away origin); moved back, it is the same estimate.
    np.testing.assert_allclose(_conjugate(at_utm.transformation, -UTM_SHIFT), at_origin.transformation, atol=1e-6)
    assert at_utm.errors_against(truth_utm)[1] == pytest.approx(at_origin.errors_against(TRUTH)[1], abs=1e-6)
    e_trans_back = transform_errors(_conjugate(at_utm.transformation, -UTM_SHIFT), TRUTH)[0]
    assert e_trans_back == pytest.approx(at_origin.errors_against(TRUTH)[0], abs=1e-6)
    # And the world transform puts the UTM source points where the origin run puts the origin ones.
    source = scene[0]
    moved = transform_cloud(PointCloud(source + UTM_SHIFT, "EPSG:32632"), at_utm.transformation)
    np.testing.assert_allclose(moved.world_xyz - UTM_SHIFT, _apply(at_origin.transformation, source), atol=1e-6)
    assert np.abs(moved.world_xyz - _apply(truth_utm, source + UTM_SHIFT)).max() < 0.5


def test_float32_offsets_from_a_utm_origin_register_like_float64_world_points(results, scene):
    source, target = scene
    as_local = register(
        PointCloud(source + UTM_SHIFT, "EPSG:32632").to_local(),
        PointCloud(target + UTM_SHIFT, "EPSG:32632").to_local(),
        "icp-plane",
    )
    # float32 offsets from the minimum corner resolve ~4 µm over 60 m; the transform agrees to about that.
    np.testing.assert_allclose(
        _conjugate(as_local.transformation, -UTM_SHIFT), results("icp-plane", "origin").transformation, atol=1e-4
    )


def test_config_distances_are_metres_even_when_the_crs_is_in_feet(results, scene):
    feet = 0.3048
    source, target = scene
    result = register(
        PointCloud(source / feet, "EPSG:2992"), PointCloud(target / feet, "EPSG:2992"), "icp-plane"
    )  # NAD83 / Oregon GIC Lambert, international feet
    metric = results("icp-plane", "origin").transformation
    np.testing.assert_allclose(result.transformation[:3, :3], metric[:3, :3], atol=1e-9)
    np.testing.assert_allclose(result.transformation[:3, 3] * feet, metric[:3, 3], atol=1e-9)


# --------------------------------------------------------------------------- history


@pytest.mark.parametrize("method", ALL_METHODS)
def test_history_has_one_record_per_iteration_ending_at_the_result(results, method):
    for where in ("origin", "utm"):
        result = results(method, where)
        assert result.iterations == len(result.history) > 1
        np.testing.assert_array_equal(result.history[-1].transformation, result.transformation)


@pytest.mark.parametrize("method", ALL_METHODS)
def test_errors_fall_over_the_iterations_on_the_easy_scene(results, method):
    errors = results(method, "origin").history_errors(TRUTH)
    initial = np.array(transform_errors(np.eye(4), TRUTH))
    assert np.all(errors[-1] < 0.1 * initial)
    # Overall, not necessarily every step: the second half of the run stays below where the first half started.
    half = len(errors) // 2
    assert np.all(errors[half:, 0] <= errors[0, 0]) and errors[half:, 0].max() < initial[0]


@pytest.mark.parametrize(
    ("method", "config"),
    [
        ("icp", {}),
        ("icp-plane", {}),
        ("gicp", {}),
        ("ndt", {"voxel_size": 2.0}),
        # Each of NDT's two stopping rules decisive in turn, to show the stepped loop stops where Open3D does.
        ("ndt", {"voxel_size": 2.0, "relative_objective": 1e-3}),
        ("ndt", {"voxel_size": 2.0, "transformation_epsilon": 1e-3}),
        ("ndt", {"voxel_size": 2.0, "relative_objective": 1e-3, "neighbor_search": "center"}),
        ("icp", {"relative_fitness": 1e-3, "relative_rmse": 1e-3}),
    ],
)
def test_one_iteration_at_a_time_reproduces_a_single_native_call(scene, method, config):
    source, target = scene
    model = config_model(method)
    stepped = register(PointCloud(source), PointCloud(target), method, model(**config))
    native = register(PointCloud(source), PointCloud(target), method, model(**config, history=False))
    assert native.iterations == -1 and native.history == []
    np.testing.assert_allclose(stepped.transformation, native.transformation, atol=1e-9)
    assert stepped.converged
    last_step = np.abs(stepped.history[-1].transformation - stepped.history[-2].transformation).max()
    if config in ({}, {"voxel_size": 2.0}):
        assert native.converged  # at the paper's 1e-16 both stop at a fixed point, and the probe sees one
    else:
        assert last_step > 1e-6  # so stopping one iteration early or late would have shown at 1e-9


def test_stepped_loop_stops_at_a_fixed_point_even_when_rounding_jitters_the_rmse(scene, monkeypatch):
    # On large clouds each one-iteration call's RMSE differs from the last in its final bits even at the
    # fixed point, so Open3D's 1e-16 rule alone never fires. Summing ~10⁵ squared distances in a varying
    # order leaves about 1e-15 m of jitter on an RMSE of centimetres: that jitter stands in for it here.
    source, target = scene
    reference = register(PointCloud(source), PointCloud(target), "gicp")
    native_icp = o3m._reg.registration_generalized_icp
    rng = np.random.default_rng(3)

    def jittered(*args):
        result = native_icp(*args)
        result.inlier_rmse = result.inlier_rmse + 1e-15 * rng.standard_normal()
        return result

    monkeypatch.setattr(o3m._reg, "registration_generalized_icp", jittered)
    stepped = register(PointCloud(source), PointCloud(target), "gicp")
    assert stepped.converged
    assert stepped.iterations <= reference.iterations + 2 < o3m.GICPConfig().max_iterations
    np.testing.assert_allclose(stepped.transformation, reference.transformation, atol=1e-9)


def test_transformation_epsilon_stops_icp_early_but_only_in_the_stepped_loop(scene):
    source, target = scene
    plain = register(PointCloud(source), PointCloud(target), "icp")
    early = register(PointCloud(source), PointCloud(target), "icp", {"transformation_epsilon": 1e-6})
    assert early.converged and early.iterations < plain.iterations
    assert transform_errors(early.transformation, plain.transformation)[0] < 0.01
    with pytest.raises(RegistrationError, match="transformation_epsilon needs history=True"):
        register(PointCloud(source), PointCloud(target), "icp", {"transformation_epsilon": 1e-6, "history": False})


def test_ndt_records_its_objective_as_the_cost(results):
    costs = np.array([record.cost for record in results("ndt", "origin").history])
    assert np.isfinite(costs).all() and costs[-1] < costs[0]


def test_ndt_objective_is_the_same_with_a_dense_or_a_sorted_voxel_index(scene, monkeypatch):
    source, target = scene
    config = o3m.NDTConfig(voxel_size=2.0)
    dense = o3m._NDTObjective(target, config)
    monkeypatch.setattr(o3m, "_DENSE_NDT_GRID_CELLS", 0)
    sorted_codes = o3m._NDTObjective(target, config)
    assert dense.table is not None and sorted_codes.table is None
    for pose in (np.eye(4), TRUTH):
        assert sorted_codes(source, pose) == dense(source, pose)


# --------------------------------------------------------------------------- configs


def test_leaf_size_downsamples_before_registering(scene):
    source, target = scene
    result = register(PointCloud(source), PointCloud(target), "gicp", {"leaf_size": 1.0})
    assert result.errors_against(TRUTH)[0] < 0.2  # Table 3 runs GICP with ls 0.1 and ICP with 1.5


# --------------------------------------------------------------------------- bad input


@pytest.fixture
def clouds(scene):
    return PointCloud(scene[0], "EPSG:32632"), PointCloud(scene[1], "EPSG:32632")


def test_unknown_method_lists_the_methods(clouds):
    with pytest.raises(ValueError, match="unknown registration method 'cpd'.*icp, icp-plane, gicp, ndt, ipda"):
        register(*clouds, "cpd")


@pytest.mark.parametrize("role", ["source", "target"])
def test_empty_cloud_is_refused(clouds, role):
    empty = PointCloud(np.zeros((0, 3)), "EPSG:32632")
    source, target = (empty, clouds[1]) if role == "source" else (clouds[0], empty)
    with pytest.raises(RegistrationError, match=f"{role} cloud is empty"):
        register(source, target, "icp")


def test_nan_coordinates_are_refused_with_their_count(clouds):
    xyz = clouds[0].xyz.copy()
    xyz[[3, 7]] = np.nan
    xyz[11, 2] = np.inf
    with pytest.raises(RegistrationError, match=f"source cloud has 3 of {len(xyz)} points with NaN or infinite"):
        register(PointCloud(xyz, "EPSG:32632"), clouds[1], "gicp")


def test_mismatched_crs_is_refused(clouds):
    other = PointCloud(clouds[1].xyz, "EPSG:32633")
    with pytest.raises(RegistrationError, match="source CRS EPSG:32632 differs from target CRS EPSG:32633"):
        register(clouds[0], other, "icp")


@pytest.mark.parametrize("missing", ["source", "target"])
def test_one_cloud_without_a_crs_is_refused_by_name(clouds, missing):
    source = PointCloud(clouds[0].xyz) if missing == "source" else clouds[0]
    target = PointCloud(clouds[1].xyz) if missing == "target" else clouds[1]
    with pytest.raises(RegistrationError, match=f"{missing} cloud has no CRS but the .* is in EPSG:32632"):
        register(source, target, "ndt")


@pytest.mark.parametrize(
    ("init", "problem"),
    [(np.eye(3), "must be 4×4"), (np.diag([2.0, 1, 1, 1]), "not a rotation"), (np.full((4, 4), np.nan), "NaN")],
)
def test_init_must_be_a_rigid_transform(clouds, init, problem):
    with pytest.raises(RegistrationError, match=problem):
        register(*clouds, "icp", init=init)


def test_bad_config_names_the_field(clouds):
    with pytest.raises(RegistrationError, match="icp config: max_correspondence_distance: .*greater than 0"):
        register(*clouds, "icp", {"max_correspondence_distance": -1})
    with pytest.raises(RegistrationError, match="extra_field"):
        register(*clouds, "icp", {"extra_field": 1})
    with pytest.raises(RegistrationError, match="ndt takes a NDTConfig or a dict of its fields, got a ICPConfig"):
        register(*clouds, "ndt", o3m.ICPConfig())


def test_ndt_without_populated_voxels_says_what_to_change(clouds):
    with pytest.raises(RegistrationError, match="no voxel of 0.05 m .*raise voxel_size"):
        register(*clouds, "ndt", {"voxel_size": 0.05})


# --------------------------------------------------------------------------- frames


def test_init_is_given_in_world_coordinates(results, scene):
    source, target = scene
    near_truth = _conjugate(_rigid([2.9, 1.0, -1.0], [0.75, -0.6, 0.3]), UTM_SHIFT)
    result = register(
        PointCloud(source + UTM_SHIFT, "EPSG:32632"),
        PointCloud(target + UTM_SHIFT, "EPSG:32632"),
        "icp-plane",
        init=near_truth,
    )
    assert result.iterations < results("icp-plane", "utm").iterations
    assert transform_errors(_conjugate(result.transformation, -UTM_SHIFT), TRUTH)[0] < 0.05


def test_local_and_world_transforms_convert_both_ways_without_loss():
    origin = UTM_SHIFT + [0.3, 0.7, 0.1]
    world = world_from_local(TRUTH, origin, 0.3048)
    np.testing.assert_allclose(local_from_world(world, origin, 0.3048), TRUTH, atol=1e-9)
    point = np.array([12.0, -3.0, 4.0])  # local metres
    np.testing.assert_allclose(
        _apply(world, point / 0.3048 + origin), _apply(TRUTH, point) / 0.3048 + origin, rtol=0, atol=1e-8
    )


def test_transform_cloud_keeps_attributes_and_float64_world_precision():
    xyz = UTM_SHIFT + np.array([[0.0, 0, 0], [1e-6, 2e-6, 3e-6], [10.0, 0, 0]])
    cloud = PointCloud(xyz, "EPSG:32632", attributes={"intensity": [1, 2, 3], "classification": [2, 2, 1]})
    moved = transform_cloud(cloud, _rigid([0, 0, 0], [0.25, 0, 0]))
    np.testing.assert_allclose(moved.world_xyz - xyz, [[0.25, 0, 0]] * 3, rtol=0, atol=1e-9)
    assert moved.crs.equals(cloud.crs) and moved.xyz.dtype == np.float64
    assert moved.attributes["classification"].tolist() == [2, 2, 1]
    # A quarter turn about the first point: micrometre offsets survive next to UTM magnitudes.
    turned = transform_cloud(cloud, _conjugate(_rigid([90, 0, 0], [0, 0, 0]), xyz[0]))
    expected = [[0.0, 0, 0], [-2e-6, 1e-6, 3e-6], [0, 10.0, 0]]
    np.testing.assert_allclose(turned.world_xyz - xyz[0], expected, rtol=0, atol=1e-8)
    with pytest.raises(RegistrationError, match="not a rotation"):
        transform_cloud(cloud, np.diag([1.0, 1, 2, 1]))
