"""mapping.io: clouds survive every file format with their CRS and attributes; bad files get a clear error."""

import os
from pathlib import Path

import laspy
import numpy as np
import open3d as o3d
import pyproj
import pytest

from mapping.cloud import PointCloud
from mapping.frame import MetricFrame
from mapping.geo import ECEF, ecef2geodetic, geodetic2utm, reproject_xyz, utm_crs_for_xyz
from mapping.io import CloudFileError, read_cloud, supported_suffixes, write_cloud

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
real_data = pytest.mark.skipif(not DATA.exists(), reason="../shared/data is missing: real-data tests need it")

SUFFIXES = [".las", ".laz", ".ply", ".pcd", ".xyz", ".txt"]
# How far a coordinate may move in a round trip: LAS keeps a 1 mm grid, text 0.1 mm decimals.
TOLERANCE = {".las": 0.0005, ".laz": 0.0005, ".ply": 0.0, ".pcd": 0.0, ".xyz": 0.00005, ".txt": 0.00005}


def three_points(crs=32633) -> PointCloud:
    """Three points in UTM 33N with every attribute a cloud can carry."""
    return PointCloud(
        np.array(
            [
                [500_000.0004, 6_480_000.0009, 101.2504],
                [500_010.5, 6_480_020.25, 99.5],
                [499_990.125, 6_479_990.5, 100.0],
            ]
        ),
        crs,
        attributes={
            "intensity": [10, 200, 65535],
            "classification": [2, 1, 2],
            "time": [1_700_000_000.125, 1_700_000_000.25, 1_700_000_000.375],
            "snr": [12.5, -3.0, 0.0],
            "velocity": [-1.25, 0.0, 3.5],
            "variance": [0.01, 0.02, 0.03],
            "sensor": [1, 3, 3],
        },
    )


def assert_same_cloud(back: PointCloud, cloud: PointCloud, tolerance: float) -> None:
    assert back.xyz.dtype == np.float64 and back.origin is None
    assert np.abs(back.xyz - cloud.world_xyz).max() <= tolerance
    assert (back.crs is None) == (cloud.crs is None) and (cloud.crs is None or back.crs.equals(cloud.crs))
    assert sorted(back.attributes) == sorted(cloud.attributes)
    for name, values in cloud.attributes.items():
        assert back.attributes[name].dtype == values.dtype
        assert np.array_equal(back.attributes[name], values), name


# --- round trips -----------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_every_format_round_trips_coordinates_crs_and_attributes(tmp_path, suffix):
    cloud = three_points()
    write_cloud(cloud, tmp_path / f"cloud{suffix}")
    assert_same_cloud(read_cloud(tmp_path / f"cloud{suffix}"), cloud, TOLERANCE[suffix])


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_a_cloud_without_a_crs_comes_back_without_one(tmp_path, suffix):
    cloud = PointCloud(np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]))
    write_cloud(cloud, tmp_path / f"cloud{suffix}")
    assert_same_cloud(read_cloud(tmp_path / f"cloud{suffix}"), cloud, TOLERANCE[suffix])


def test_formats_without_a_crs_carry_it_in_a_wkt_sidecar(tmp_path):
    write_cloud(three_points(), tmp_path / "cloud.ply")
    assert sorted(os.listdir(tmp_path)) == ["cloud.ply", "cloud.ply.prj"]
    assert pyproj.CRS.from_wkt((tmp_path / "cloud.ply.prj").read_text()).to_epsg() == 32633


def test_overwriting_with_a_cloud_without_crs_removes_the_stale_sidecar(tmp_path):
    write_cloud(three_points(), tmp_path / "cloud.pcd")
    write_cloud(PointCloud(np.zeros((1, 3))), tmp_path / "cloud.pcd")
    assert os.listdir(tmp_path) == ["cloud.pcd"] and read_cloud(tmp_path / "cloud.pcd").crs is None


def test_las_uses_point_format_6_a_wkt_crs_and_extra_bytes(tmp_path):
    write_cloud(three_points(), tmp_path / "cloud.las")
    las = laspy.read(tmp_path / "cloud.las")
    assert las.point_format.id == 6 and "gps_time" in las.point_format.dimension_names
    assert las.header.global_encoding.wkt and las.header.parse_crs().to_epsg() == 32633
    assert set(las.point_format.extra_dimension_names) == {"snr", "velocity", "variance", "sensor"}
    assert np.allclose(las.header.scales, 0.001)


def _coloured_lidar(n: int = 200) -> PointCloud:
    """A LiDAR cloud with everything LAS 1.4 can hold: 16-bit colour, intensity, GPS time, multiple returns."""
    rng = np.random.default_rng(4)
    returns = rng.integers(1, 5, n).astype(np.uint8)
    return PointCloud(
        np.column_stack([500_000 + rng.uniform(0, 50, n), 6_480_000 + rng.uniform(0, 50, n), rng.normal(100, 1, n)]),
        32633,
        attributes={
            "intensity": rng.integers(0, 65536, n),
            "time": 1_300_000_000 + np.sort(rng.uniform(0, 60, n)),
            "red": rng.integers(0, 65536, n),
            "green": rng.integers(0, 65536, n),
            "blue": rng.integers(0, 65536, n),
            "number_of_returns": returns,
            "return_number": np.minimum(rng.integers(1, 5, n), returns),
            "classification": np.full(n, 2),
        },
    )


def test_las_is_valid_1_4_and_keeps_colour_intensity_gps_time_and_returns(tmp_path):
    cloud = _coloured_lidar()
    write_cloud(cloud, tmp_path / "ground.laz")
    las = laspy.read(tmp_path / "ground.laz")
    assert str(las.header.version) == "1.4" and las.point_format.id == 7  # format 6 plus RGB
    returns, count = np.asarray(las.return_number), np.asarray(las.number_of_returns)
    assert (returns >= 1).all() and (count >= returns).all()
    for las_name, name in [
        ("red", "red"),
        ("green", "green"),
        ("blue", "blue"),
        ("intensity", "intensity"),
        ("gps_time", "time"),
        ("return_number", "return_number"),
        ("number_of_returns", "number_of_returns"),
    ]:
        assert np.array_equal(np.asarray(las[las_name]), cloud.attributes[name]), name
    assert_same_cloud(read_cloud(tmp_path / "ground.laz"), cloud, 0.0005)


def test_a_cloud_without_returns_or_colour_is_written_as_single_returns_in_format_6(tmp_path):
    write_cloud(three_points(), tmp_path / "cloud.laz")
    las = laspy.read(tmp_path / "cloud.laz")
    assert las.point_format.id == 6 and "red" not in las.point_format.dimension_names
    assert (las.return_number == 1).all() and (las.number_of_returns == 1).all()  # LAS 1.4: never 0
    assert "return_number" not in read_cloud(tmp_path / "cloud.laz").attributes  # 1 of 1 is the default


def test_inconsistent_returns_are_written_consistently(tmp_path):
    cloud = PointCloud(np.zeros((3, 3)), 32633, attributes={"return_number": [0, 3, 2], "number_of_returns": [0, 1, 4]})
    write_cloud(cloud, tmp_path / "cloud.las")
    las = laspy.read(tmp_path / "cloud.las")
    assert list(las.return_number) == [1, 3, 2] and list(las.number_of_returns) == [1, 3, 4]


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz"])
def test_colour_survives_the_other_formats(tmp_path, suffix):
    cloud = _coloured_lidar(20)
    write_cloud(cloud, tmp_path / f"cloud{suffix}")
    back = read_cloud(tmp_path / f"cloud{suffix}")
    for name in ("red", "green", "blue"):
        assert np.array_equal(back.attributes[name], cloud.attributes[name]), name


def test_las_keeps_fractional_intensities_beside_the_integer_field(tmp_path):
    cloud = PointCloud(np.zeros((3, 3)), 32633, attributes={"intensity": [0.25, 1.5, 70_000.0]})
    write_cloud(cloud, tmp_path / "cloud.laz")
    assert np.array_equal(read_cloud(tmp_path / "cloud.laz").attributes["intensity"], [0.25, 1.5, 70_000.0])
    assert list(laspy.read(tmp_path / "cloud.laz").intensity) == [0, 2, 65535]  # what other tools see


def test_las_keeps_millimetres_in_feet_and_in_degrees(tmp_path):
    feet = PointCloud(np.array([[636_001.0013, 848_935.2002, 406.2571], [637_179.2, 849_497.9, 520.5]]), 2992)
    write_cloud(feet, tmp_path / "feet.las")
    assert np.abs(read_cloud(tmp_path / "feet.las").xyz - feet.xyz).max() <= 0.0005  # feet: finer than 1 mm
    degrees = PointCloud(np.array([[15.000000004, 58.53, 100.0004], [15.02, 58.54, 120.0]]), 4979)
    write_cloud(degrees, tmp_path / "degrees.las")
    back = read_cloud(tmp_path / "degrees.las").xyz
    assert np.abs(back[:, :2] - degrees.xyz[:, :2]).max() <= 1e-9  # a nanodegree: 0.1 mm
    assert np.abs(back[:, 2] - degrees.xyz[:, 2]).max() <= 5e-4


def test_a_local_float32_cloud_is_written_in_world_coordinates(tmp_path):
    world = three_points()
    write_cloud(world.to_local(), tmp_path / "cloud.ply")
    back = read_cloud(tmp_path / "cloud.ply")
    assert back.origin is None and np.abs(back.xyz - world.xyz).max() < 1e-4  # float32 offsets: ~10 µm


def test_text_reads_whitespace_or_commas_and_maps_named_columns(tmp_path):
    (tmp_path / "plain.xyz").write_text("1 2 3 7\n4\t5\t6\t8\n")  # no names: the fourth column is ignored
    (tmp_path / "named.txt").write_text("//X,Y,Z,Intensity,label\n1.5, 2, 3, 40, 9\n4, 5, 6, 50, 9\n")
    (tmp_path / "reordered.txt").write_text("# classification z y x\n2 3 2 1\n# a comment\n\n1 6 5 4\n")
    plain = read_cloud(tmp_path / "plain.xyz")
    assert plain.xyz.tolist() == [[1, 2, 3], [4, 5, 6]] and plain.attributes == {}
    named = read_cloud(tmp_path / "named.txt")
    assert named.xyz.tolist() == [[1.5, 2, 3], [4, 5, 6]] and named.attributes["intensity"].tolist() == [40, 50]
    assert list(named.attributes) == ["intensity"]  # 'label' is no attribute
    reordered = read_cloud(tmp_path / "reordered.txt")
    assert reordered.xyz.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert reordered.attributes["classification"].tolist() == [2, 1]


def test_the_crs_argument_supplies_a_missing_crs_and_overrides_a_sidecar(tmp_path):
    (tmp_path / "cloud.xyz").write_text("500000 6480000 100\n")
    assert read_cloud(tmp_path / "cloud.xyz").crs is None
    assert read_cloud(tmp_path / "cloud.xyz", crs=32633).crs.to_epsg() == 32633
    (tmp_path / "cloud.xyz.prj").write_text("not a CRS at all")
    assert read_cloud(tmp_path / "cloud.xyz", crs="EPSG:32634").crs.to_epsg() == 32634  # the bad sidecar unread


def test_non_finite_points_are_dropped_with_their_attributes(tmp_path):
    (tmp_path / "holes.txt").write_text("x y z intensity\n1 2 3 10\nnan nan nan 20\n4 5 6 30\n")
    cloud = read_cloud(tmp_path / "holes.txt")
    assert len(cloud) == 2 and cloud.attributes["intensity"].tolist() == [10, 30]


def test_written_files_get_the_usual_permissions(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    write_cloud(three_points(), tmp_path / "cloud.laz")
    assert (tmp_path / "cloud.laz").stat().st_mode & 0o777 == 0o666 & ~umask


# --- atomic writes ----------------------------------------------------------------------------------


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    write_cloud(three_points(), tmp_path / "cloud.ply")
    before = (tmp_path / "cloud.ply").read_bytes()

    def half_a_file(filename, pointcloud, **kwargs):
        Path(filename).write_bytes(b"ply\nformat binary_little_endian 1.0\n")
        return False  # Open3D's way of failing

    monkeypatch.setattr(o3d.t.io, "write_point_cloud", half_a_file)
    with pytest.raises(CloudFileError, match="cloud.ply: cannot be written as PLY: Open3D refused"):
        write_cloud(three_points(crs=32634), tmp_path / "cloud.ply")
    assert (tmp_path / "cloud.ply").read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["cloud.ply", "cloud.ply.prj"]
    assert read_cloud(tmp_path / "cloud.ply").crs.to_epsg() == 32633  # the sidecar is the old one too


def test_a_las_write_that_dies_midway_leaves_nothing(tmp_path, monkeypatch):
    def disk_full(self, points):  # the header is on disk already; the points never make it
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(laspy.LasWriter, "write_points", disk_full)
    with pytest.raises(CloudFileError, match="No space left"):
        write_cloud(three_points(), tmp_path / "cloud.laz")
    assert os.listdir(tmp_path) == []


# --- bad input: always a CloudFileError that names the file ----------------------------------------


def test_an_unknown_suffix_lists_the_supported_ones(tmp_path):
    with pytest.raises(CloudFileError, match=r"unsupported cloud file \(suffix '\.e57'\); supported: \.las, \.laz"):
        read_cloud(tmp_path / "scan.e57")
    with pytest.raises(CloudFileError, match="no suffix"):
        write_cloud(three_points(), tmp_path / "scan")
    assert supported_suffixes() == tuple(SUFFIXES)


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(CloudFileError) as error:
        read_cloud(tmp_path / "nowhere.laz")
    assert error.value.path == tmp_path / "nowhere.laz" and error.value.problem == "no such file"
    assert str(error.value) == f"{tmp_path / 'nowhere.laz'}: no such file"


def test_a_directory_is_not_a_cloud(tmp_path):
    (tmp_path / "folder.las").mkdir()
    with pytest.raises(CloudFileError, match="not a regular file"):
        read_cloud(tmp_path / "folder.las")


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_a_zero_byte_file_is_empty(tmp_path, suffix):
    (tmp_path / f"empty{suffix}").write_bytes(b"")
    with pytest.raises(CloudFileError, match=r"is empty \(0 bytes\)"):
        read_cloud(tmp_path / f"empty{suffix}")


@pytest.mark.parametrize(
    "suffix, problem",
    [
        (".las", "is not a LAS/LAZ file: it does not start with 'LASF'"),
        (".laz", "is not a LAS/LAZ file"),
        (".ply", "is not a PLY file: it does not start with 'ply'"),
        (".pcd", "is not a PCD file: its header has no FIELDS line"),
        (".xyz", r"is not a text file \(it is not UTF-8\)"),
    ],
)
def test_a_file_of_another_kind_is_refused_by_name(tmp_path, suffix, problem):
    (tmp_path / f"photo{suffix}").write_bytes(b"\xff\xd8\xff\xe0 a JPEG, say " * 10)
    with pytest.raises(CloudFileError, match=f"photo{suffix}: {problem}"):
        read_cloud(tmp_path / f"photo{suffix}")


@pytest.mark.parametrize("suffix", [".las", ".laz", ".ply", ".pcd", ".xyz"])
def test_a_truncated_file_is_corrupt_not_short(tmp_path, suffix):
    xyz = np.random.default_rng(0).uniform(0, 100, (500, 3))
    cloud = PointCloud(xyz, 32633, attributes={"intensity": np.arange(500)})
    write_cloud(cloud, tmp_path / f"whole{suffix}")
    data = (tmp_path / f"whole{suffix}").read_bytes()
    (tmp_path / f"half{suffix}").write_bytes(data[: len(data) // 2])
    with pytest.raises(CloudFileError, match=f"half{suffix}: .*(truncated|could be read|cannot be read|column)"):
        read_cloud(tmp_path / f"half{suffix}")


@pytest.mark.parametrize("write_ascii", [False, True])
@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_open3d_files_truncated_anywhere_are_caught(tmp_path, suffix, write_ascii):
    # Open3D reads these as full clouds, padding the missing points, and warns only on stderr.
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.arange(300.0).reshape(100, 3)))
    o3d.t.io.write_point_cloud(str(tmp_path / f"whole{suffix}"), pcd, write_ascii=write_ascii)
    data = (tmp_path / f"whole{suffix}").read_bytes()
    (tmp_path / f"cut{suffix}").write_bytes(data[: len(data) - 40])
    with pytest.raises(CloudFileError, match="is truncated"):
        read_cloud(tmp_path / f"cut{suffix}")


@pytest.mark.parametrize(
    "name, content",
    [
        (
            "none.ply",
            "ply\nformat ascii 1.0\nelement vertex 0\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n",
        ),
        ("none.pcd", "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA ascii\n"),
        ("header-only.txt", "# x y z intensity\n"),
        ("comments-only.xyz", "# exported by hand\n\n"),
    ],
)
def test_a_file_of_no_points_is_refused(tmp_path, name, content):
    (tmp_path / name).write_text(content)
    with pytest.raises(CloudFileError, match=f"{name}: holds no points"):
        read_cloud(tmp_path / name)


def test_a_las_file_of_no_points_is_refused(tmp_path):
    header = laspy.LasHeader(point_format=6, version="1.4")
    laspy.LasData(header).write(str(tmp_path / "none.las"))
    with pytest.raises(CloudFileError, match="none.las: holds no points"):
        read_cloud(tmp_path / "none.las")


def test_only_non_finite_points_is_no_points(tmp_path):
    (tmp_path / "nan.xyz").write_text("nan 1 2\n")
    with pytest.raises(CloudFileError, match="holds no points with finite coordinates"):
        read_cloud(tmp_path / "nan.xyz")


@pytest.mark.parametrize(
    "content, problem",
    [
        ("1 2 3\n4 5 6\n7 8\n", "line 3 has 2 column(s), expected 3"),
        ("1 2\n3 4\n", "line 1 has 2 column(s); x y z needs 3"),
        ("x y z intensity\n1 2 3\n", "line 2 has 3 column(s), expected 4"),
        ("1,2,3\n4,5,6,7\n", "line 2 has 4 column(s), expected 3"),
        ("1 2 3\n4 five 6\n", "line 2: 'five' is not a number"),
    ],
)
def test_a_text_file_with_wrong_columns_names_the_line(tmp_path, content, problem):
    (tmp_path / "bad.xyz").write_text(content)
    with pytest.raises(CloudFileError) as error:
        read_cloud(tmp_path / "bad.xyz")
    assert error.value.problem == problem


def test_a_corrupt_sidecar_is_named(tmp_path):
    write_cloud(three_points(), tmp_path / "cloud.ply")
    (tmp_path / "cloud.ply.prj").write_text("PROJCRS[oops")
    with pytest.raises(CloudFileError, match=r"cloud.ply.prj: the CRS sidecar of cloud.ply is not WKT"):
        read_cloud(tmp_path / "cloud.ply")


def test_a_crs_argument_pyproj_does_not_know_is_refused(tmp_path):
    write_cloud(three_points(), tmp_path / "cloud.las")
    with pytest.raises(CloudFileError, match="crs='EPSG:99999' is not a CRS pyproj knows"):
        read_cloud(tmp_path / "cloud.las", crs="EPSG:99999")


def test_writes_refuse_an_empty_cloud_and_a_missing_directory(tmp_path):
    with pytest.raises(CloudFileError, match="the cloud has no points"):
        write_cloud(PointCloud(np.empty((0, 3))), tmp_path / "empty.las")
    with pytest.raises(CloudFileError, match="directory .*no-such-dir does not exist"):
        write_cloud(three_points(), tmp_path / "no-such-dir" / "cloud.las")
    assert os.listdir(tmp_path) == []


def test_every_bad_input_error_is_a_value_error():
    assert issubclass(CloudFileError, ValueError)


# --- the real files in ../shared/data ---------------------------------------------------------------


@pytest.fixture(scope="module")
def lone_star() -> PointCloud:
    return read_cloud(DATA / "lidar" / "lone-star.copc.laz")


@pytest.fixture(scope="module")
def autzen() -> PointCloud:
    return read_cloud(DATA / "lidar" / "autzen_trim.laz")


@real_data
@pytest.mark.parametrize(
    "name, points, epsg",
    [
        ("lidar/hexbin-crop.las", 38_367, 32642),
        ("lidar/noise-clean.las", 1_065, None),  # no CRS VLR at all: pass crs= to use it
        ("registration/source.ply", 69_792, None),
        ("ground/samp12.txt", 52_119, None),
    ],
)
def test_the_real_files_read_with_their_point_counts_and_crs(name, points, epsg):
    cloud = read_cloud(DATA / name)
    assert len(cloud) == points and cloud.xyz.dtype == np.float64
    assert (cloud.crs.to_epsg() if cloud.crs else None) == epsg


@real_data
def test_cloudcompare_scalar_intensity_becomes_intensity():
    cloud = read_cloud(DATA / "registration" / "source.ply")  # its field is 'scalar_intensity'
    assert list(cloud.attributes) == ["intensity"] and cloud.attributes["intensity"].max() > 0


@real_data
def test_lone_star_round_trips_through_laz_to_the_millimetre(tmp_path, lone_star):
    write_cloud(lone_star, tmp_path / "lone-star.laz")
    back = read_cloud(tmp_path / "lone-star.laz")
    assert back.crs.is_geocentric and np.abs(back.xyz - lone_star.xyz).max() <= 0.0005 + 1e-9  # its grid: 0.25 mm
    assert np.array_equal(back.attributes["intensity"], lone_star.attributes["intensity"])


@real_data
def test_lone_star_in_ecef_converted_to_utm_agrees_with_a_direct_pyproj_transform(lone_star):
    assert lone_star.crs.is_geocentric and lone_star.crs.to_epsg() == 4978 and len(lone_star) == 518_862
    utm = utm_crs_for_xyz(lone_star.xyz, lone_star.crs)
    # Ours: ECEF -> WGS84 lon/lat/h -> UTM, two cached transforms. Theirs: one pyproj pipeline.
    ours = np.column_stack(geodetic2utm(*ecef2geodetic(*lone_star.xyz.T), utm))
    direct = pyproj.Transformer.from_crs(pyproj.CRS.from_epsg(4978), utm, always_xy=True)
    theirs = np.column_stack(direct.transform(*lone_star.xyz.T))
    assert np.abs(ours - theirs).max() < 0.001
    assert np.abs(reproject_xyz(lone_star.xyz, ECEF, utm) - theirs).max() < 0.001


@real_data
def test_lone_star_is_labelled_ecef_but_its_numbers_are_utm_12n(lone_star):
    # Its points are 4,945 km from the Earth's centre, 1,433 km under the ellipsoid near 84°E on the equator.
    # Read as UTM 12N metres they sit on Lone Star Geyser, Yellowstone (44.42°N, 110.81°W, ~2,330 m).
    _, _, h = ecef2geodetic(*lone_star.xyz[:1000].T)
    assert np.all((-1.44e6 < h) & (h < -1.43e6))
    assert utm_crs_for_xyz(lone_star.xyz, lone_star.crs).to_epsg() == 32645  # 84.02°E: UTM 45N
    fixed = read_cloud(DATA / "lidar" / "lone-star.copc.laz", crs=32612)
    lonlat = reproject_xyz(fixed.xyz[:1000], fixed.crs, 4979)
    assert np.allclose(lonlat[:, :2].mean(axis=0), [-110.807, 44.418], atol=0.01)


@real_data
def test_autzen_is_in_feet_and_its_metric_extent_is_the_feet_extent_times_0_3048(autzen):
    assert len(autzen) == 110_000 and autzen.crs.is_projected
    assert autzen.units.horizontal_m == 0.3048 and autzen.units.vertical_m == 0.3048  # international feet
    extent_ft = np.ptp(autzen.xyz, axis=0)
    frame = MetricFrame.for_cloud(autzen)
    extent_m = np.ptp(frame.to_metric(autzen.xyz), axis=0)
    assert np.allclose(extent_m, extent_ft * 0.3048)
    assert 350 < extent_m[0] < 365 and 165 < extent_m[1] < 175  # 1,177.5 ft × 562.7 ft: the stadium
    assert np.allclose(frame.to_world(frame.to_metric(autzen.xyz)), autzen.xyz)


@real_data
def test_autzen_reprojected_to_its_utm_zone_has_the_same_metric_extent(autzen):
    utm = utm_crs_for_xyz(autzen.xyz, autzen.crs)
    assert utm.to_epsg() == 32610
    in_utm = autzen.with_xyz(reproject_xyz(autzen.xyz, autzen.crs, utm), utm)
    assert in_utm.units.horizontal_m == 1.0
    in_metres = MetricFrame.for_cloud(autzen).to_metric(autzen.xyz)
    # Heights are only rescaled, so the vertical extent is the feet extent × 0.3048 exactly.
    assert np.isclose(np.ptp(in_utm.xyz[:, 2]), np.ptp(autzen.xyz[:, 2]) * 0.3048)
    # Horizontally the Lambert grid is turned ~1.7° against UTM's (their meridians converge differently), so
    # axis-aligned extents differ; distances agree up to the projections' scale factors (< 0.05 % here).
    pairs = np.random.default_rng(0).integers(0, len(autzen), size=(1000, 2))
    far = np.linalg.norm(in_metres[pairs[:, 0], :2] - in_metres[pairs[:, 1], :2], axis=1) > 50
    lambert_m = np.linalg.norm(in_metres[pairs[far, 0], :2] - in_metres[pairs[far, 1], :2], axis=1)
    utm_m = np.linalg.norm(in_utm.xyz[pairs[far, 0], :2] - in_utm.xyz[pairs[far, 1], :2], axis=1)
    assert np.abs(utm_m / lambert_m - 1).max() < 5e-4


# --- writing a subset (keep=) ----------------------------------------------------------------------


def _cloud_with_a_fractional_intensity_outside_the_subset(n: int = 5000) -> tuple[PointCloud, np.ndarray]:
    rng = np.random.default_rng(7)
    world = np.array([500_000.0, 6_480_000.0, 100.0]) + rng.random((n, 3)) * [300, 200, 20]
    intensity = rng.integers(0, 65535, n).astype(np.float64)
    keep = rng.random(n) < 0.7
    intensity[np.flatnonzero(~keep)[0]] = 0.5  # in the cloud, not in the subset: the subset is lossless
    world[np.flatnonzero(~keep)[1]] = [400_000.0, 6_000_000.0, -50.0]  # far outside the subset's box
    cloud = PointCloud(
        world,
        32633,
        attributes={
            "intensity": intensity,
            "time": rng.random(n) * 1e3,
            "sensor": rng.integers(0, 4, n),
            "classification": np.full(n, 2),
        },
    )
    return cloud, keep


@pytest.mark.parametrize("suffix", [".laz", ".las", ".ply"])
def test_writing_with_keep_is_writing_the_selected_cloud(tmp_path, suffix, monkeypatch):
    import mapping.io as cloud_io

    monkeypatch.setattr(cloud_io, "_LAS_CHUNK_POINTS", 1000)  # several chunks, each with a different count kept
    cloud, keep = _cloud_with_a_fractional_intensity_outside_the_subset()
    write_cloud(cloud, tmp_path / f"kept{suffix}", keep=keep)
    write_cloud(cloud.select(keep), tmp_path / f"selected{suffix}")
    kept, selected = read_cloud(tmp_path / f"kept{suffix}"), read_cloud(tmp_path / f"selected{suffix}")
    assert len(kept) == keep.sum()
    assert_same_cloud(kept, selected, 0.0)
    if suffix != ".ply":  # the same grid (from the subset's box) and no float intensity column
        a, b = laspy.read(tmp_path / f"kept{suffix}"), laspy.read(tmp_path / f"selected{suffix}")
        assert np.array_equal(a.header.offsets, b.header.offsets) and np.array_equal(a.header.scales, b.header.scales)
        assert list(a.point_format.extra_dimension_names) == list(b.point_format.extra_dimension_names)
        assert "intensity_f32" not in a.point_format.extra_dimension_names
        assert bytes(a.points.array) == bytes(b.points.array)


def test_keep_must_flag_each_point_and_pick_at_least_one(tmp_path):
    cloud = three_points()
    with pytest.raises(ValueError, match="one flag per point"):
        write_cloud(cloud, tmp_path / "cloud.laz", keep=np.array([True, False]))
    with pytest.raises(CloudFileError, match="no points"):
        write_cloud(cloud, tmp_path / "cloud.laz", keep=np.zeros(3, dtype=bool))
    assert not (tmp_path / "cloud.laz").exists()


def test_a_failure_while_the_next_chunk_is_made_on_the_thread_reaches_the_caller(tmp_path, monkeypatch):
    import threading

    import mapping.io as cloud_io

    monkeypatch.setattr(cloud_io, "_LAS_CHUNK_POINTS", 1000)
    made = []
    real = cloud_io._las_points

    def failing_on_the_third(*args):
        made.append(1)
        if len(made) == 3:
            raise MemoryError("no room for chunk 3")
        return real(*args)

    monkeypatch.setattr(cloud_io, "_las_points", failing_on_the_third)
    cloud, _ = _cloud_with_a_fractional_intensity_outside_the_subset()
    with pytest.raises(CloudFileError, match="no room for chunk 3"):
        write_cloud(cloud, tmp_path / "cloud.laz")
    assert list(tmp_path.iterdir()) == []
    assert not [t for t in threading.enumerate() if t.name == "laz-prefetch"]  # the thread has ended
