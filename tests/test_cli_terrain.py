"""`skyfuse terrain` as a user meets it: real files in, four files out, bad input named, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / ".." / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.exists(), reason="../shared/data is missing: real-data tests need it")


def skyfuse(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def autzen(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    if not DATA.exists():
        pytest.skip("../shared/data is missing: real-data tests need it")
    out = tmp_path_factory.mktemp("autzen")
    return skyfuse("terrain", str(DATA / "lidar" / "autzen_trim.laz"), "--out", str(out), "--resolution", "2"), out


@needs_data
def test_terrain_writes_a_geotiff_mesh_ground_cloud_and_picture(autzen):
    proc, out = autzen
    assert proc.returncode == 0, proc.stderr
    names = {p.name for p in out.iterdir()}
    assert {"dem.tif", "mesh.ply", "ground.laz", "terrain.png"} <= names
    assert not [n for n in names if n.startswith(".")], "the staging folder must be gone"
    assert "ground points" in proc.stdout and "wrote" in proc.stdout


@needs_data
def test_the_geotiff_is_in_the_clouds_crs_and_units(autzen):
    import rasterio

    _, out = autzen
    with rasterio.open(out / "dem.tif") as tif:
        assert tif.count == 5
        assert tif.crs is not None and "Lambert" in tif.crs.to_wkt()
        # 2 m cells in a CRS measured in feet
        assert tif.res[0] == pytest.approx(2 / 0.3048, rel=1e-6)
        elevation = tif.read(1, masked=True)
    # Autzen Stadium lies at about 130 m (≈ 430 ft) above the datum: the band is in feet, as the CRS is.
    assert 380 < float(np.ma.median(elevation)) < 480


@needs_data
def test_the_ground_cloud_is_all_class_2_and_in_the_same_crs(autzen):
    import laspy

    _, out = autzen
    ground = laspy.read(out / "ground.laz")
    assert len(ground.points) > 10_000
    assert set(np.unique(ground.classification)) == {2}
    assert "Lambert" in ground.header.parse_crs().name


@needs_data
def test_the_ground_cloud_is_las_1_4_and_keeps_the_inputs_colour_intensity_time_and_returns(autzen):
    import laspy
    from scipy.spatial import cKDTree

    _, out = autzen
    ground = laspy.read(out / "ground.laz")
    source = laspy.read(DATA / "lidar" / "autzen_trim.laz")  # LAS 1.2, format 3: RGB, GPS time, returns
    assert str(ground.header.version) == "1.4" and ground.point_format.id == 7
    returns, count = np.asarray(ground.return_number), np.asarray(ground.number_of_returns)
    assert (returns >= 1).all() and (count >= returns).all()
    distance, index = cKDTree(source.xyz).query(ground.xyz)
    assert distance.max() < 0.002  # every ground point is an input point (feet, a millimetre grid)
    for name in ("red", "green", "blue", "intensity", "gps_time", "return_number", "number_of_returns"):
        assert np.array_equal(np.asarray(ground[name]), np.asarray(source[name])[index]), name


def _one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 1, proc.stdout
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    return proc.stderr


@pytest.mark.parametrize(
    ("offset", "expected"),
    [((0, 0), "span 50° × 50°"), ((500_000, 6_480_000), "outside ±180°/±90°")],
    ids=["within-degree-range", "beyond-degree-range"],
)
def test_a_geographic_crs_on_metric_numbers_is_named_as_such(tmp_path, offset, expected):
    cloud = tmp_path / "nocrs.xyz"
    xy = np.random.default_rng(0).uniform(0, 50, (500, 2))
    xy[:2] = [[0, 0], [50, 50]]
    np.savetxt(cloud, np.c_[xy + offset, np.full(500, 10.0)])
    message = _one_line_error(skyfuse("terrain", str(cloud), "--crs", "EPSG:4326", "--out", str(tmp_path / "out")))
    assert "geographic" in message and expected in message and "--crs" in message
    assert not (tmp_path / "out").exists()


def _flat_square(tmp_path: Path, side_m: float, points: int) -> Path:
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, side_m, (points, 2))
    xy[:2] = [[0, 0], [side_m, side_m]]
    cloud = tmp_path / "square.xyz"
    np.savetxt(cloud, np.c_[xy + [500_000, 6_480_000], 100 + rng.normal(0, 0.03, points)])
    return cloud


def test_a_resolution_too_fine_names_the_cell_count_and_the_finest_that_fits(tmp_path):
    from mapping.terrain.dem import Grid

    cloud = _flat_square(tmp_path, 200.0, 5000)
    proc = skyfuse("terrain", str(cloud), "--crs", "EPSG:32633", "--resolution", "0.01", "--out", str(tmp_path / "o"))
    message = _one_line_error(proc)
    assert "400,040,001 cells" in message and "100,000,000" in message  # 20,001 × 20,001 cells over 200 m
    finest = float(message.rsplit("finest resolution that fits is ", 1)[1].split()[0])
    corner = np.array([0.0, 200.0])
    cells = [Grid.covering(corner, corner, r, max_cells=10**12).nx ** 2 for r in (finest, finest - 0.001)]
    assert cells[0] <= 100_000_000 < cells[1]  # it fits, and one step finer would not
    assert not (tmp_path / "o").exists()


def test_the_cell_limit_comes_from_the_config(tmp_path):
    cloud = _flat_square(tmp_path, 200.0, 5000)
    config = tmp_path / "terrain.yaml"
    config.write_text("dem:\n  max_cells: 10000\n")
    proc = skyfuse("terrain", str(cloud), "--crs", "EPSG:32633", "-c", str(config), "--out", str(tmp_path / "o"))
    message = _one_line_error(proc)  # 0.5 m cells: 401 × 401
    assert "160,801 cells" in message and "limit of 10,000 (dem.max_cells)" in message and "is 2.1 m" in message


def test_a_misspelt_config_key_is_refused_not_ignored(tmp_path):
    cloud = _flat_square(tmp_path, 20.0, 500)
    config = tmp_path / "terrain.yaml"
    for text, key in (("resolution: 2\n", "resolution"), ("smrf:\n  slop: 0.1\n", "smrf.slop")):
        config.write_text(text)
        proc = skyfuse("terrain", str(cloud), "--crs", "EPSG:32633", "-c", str(config), "--out", str(tmp_path / "o"))
        message = _one_line_error(proc)
        assert "terrain.yaml" in message and key in message, message
        assert not (tmp_path / "o").exists()


def test_a_ground_filter_grid_past_the_limit_is_named_with_the_cell_size_that_fits(tmp_path):
    cloud = _flat_square(tmp_path, 12_000.0, 2000)  # the 2 m DEM fits (36 M cells), SMRF's 1 m grid does not (144 M)
    # the square's own 3 cm noise, given: measuring it over 36 M mostly empty cells is most of this run's time
    config = tmp_path / "terrain.yaml"
    config.write_text("noise_sigma_m: 0.03\n")
    proc = skyfuse(
        "terrain",
        str(cloud),
        "--crs",
        "EPSG:32633",
        "--resolution",
        "2",
        "-c",
        str(config),
        "--out",
        str(tmp_path / "o"),
    )
    message = _one_line_error(proc)
    assert "ground filter" in message and "144,024,001 cells" in message and "100,000,000" in message
    finest = float(message.rsplit("finest smrf.cell_m that fits is ", 1)[1].split()[0])
    assert (
        (12_000 // finest + 1) ** 2 <= 100_000_000 < (12_000 // (finest - 0.1) + 1) ** 2
    )  # two figures: 1.3 fits, 1.2 not
    assert not (tmp_path / "o").exists()


def test_a_wide_gap_in_the_cloud_is_unknown_in_every_output_and_small_holes_are_filled(tmp_path):
    import laspy  # noqa: F401  (the ground cloud's reader is checked elsewhere)
    import matplotlib.image
    import open3d as o3d
    import rasterio

    from services.terrain_files import UNKNOWN_COLOUR

    # 60 m × 60 m of flat ground at 6 points/m², with a 20 m wide strip (x 20–40 m) that no sensor saw. At 0.5 m
    # cells, 22 % of the cells hold no point (e^-1.5): the holes between scan lines.
    rng = np.random.default_rng(6)
    xy = rng.uniform(0, 60, (21_600, 2))
    xy = xy[(xy[:, 0] < 20) | (xy[:, 0] >= 40)]
    cloud = tmp_path / "gap.xyz"
    np.savetxt(cloud, np.c_[xy + [500_000, 6_480_000], 100 + rng.normal(0, 0.03, len(xy))])
    out = tmp_path / "out"
    proc = skyfuse("terrain", str(cloud), "--crs", "EPSG:32633", "--resolution", "0.5", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "unknown cells" in proc.stdout
    with rasterio.open(out / "dem.tif") as tif:
        elevation, _, count, filled, score = tif.read()
        x, _ = tif.xy(np.zeros(tif.width, dtype=int), np.arange(tif.width))
        score_mask = tif.read(5, masked=True).mask
    x = np.asarray(x) - 500_000
    strip = (x > 21.5) & (x < 38.5)  # more than 3 cells (1.5 m) from the nearest data
    sides = (x > 1) & (x < 19) | (x > 41) & (x < 59)
    assert np.isnan(score[:, strip]).all() and np.isnan(elevation[:, strip]).all() and score_mask[:, strip].all()
    holes = (count == 0)[2:-2][:, sides]
    assert holes.mean() > 0.15  # the scatter's empty cells ...
    assert (filled[2:-2][:, sides][holes] == 1).all() and np.isfinite(score[2:-2][:, sides]).all()  # ... filled
    assert np.mean(score[2:-2][:, sides] >= 0.5) > 0.99  # flat ground: free
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    vertex_x = np.asarray(mesh.vertices)[:, 0] - 500_000
    assert len(vertex_x) and not ((vertex_x > 21.5) & (vertex_x < 38.5)).any()  # no surface over the unknown
    picture = matplotlib.image.imread(out / "terrain.png")[..., :3]
    unknown = np.array([int(UNKNOWN_COLOUR[i : i + 2], 16) for i in (1, 3, 5)]) / 255
    assert (np.abs(picture - unknown).max(axis=-1) < 1 / 255).sum() > 1000  # unknown has its own colour


@needs_data
def test_a_cloud_labelled_ecef_whose_points_are_not_is_refused_and_fixed_with_crs(tmp_path):
    import rasterio

    # lone-star.copc.laz says EPSG:4978, but holds UTM 12N metres (Lone Star Geyser, Yellowstone).
    lone_star = str(DATA / "lidar" / "lone-star.copc.laz")
    refused = skyfuse("terrain", lone_star, "--out", str(tmp_path / "wrong"))
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert "from the ellipsoid" in refused.stderr and "--crs" in refused.stderr
    assert not (tmp_path / "wrong" / "dem.tif").exists()
    fixed = skyfuse("terrain", lone_star, "--out", str(tmp_path / "right"), "--crs", "EPSG:32612", "--resolution", "2")
    assert fixed.returncode == 0, fixed.stderr
    with rasterio.open(tmp_path / "right" / "dem.tif") as tif:
        assert tif.crs.to_epsg() == 32612
        assert 2200 < float(np.ma.median(tif.read(1, masked=True))) < 2500  # the geyser basin's height, metres


def test_a_geocentric_cloud_is_gridded_in_its_utm_zone(tmp_path):
    import laspy
    import pyproj
    import rasterio

    from mapping.geo import geodetic2ecef

    rng = np.random.default_rng(2)
    east, north = rng.uniform(0, 80, (2, 8000))
    lon = 15.0 + east / 111_320 / np.cos(np.radians(58.5))
    lat = 58.5 + north / 111_320
    x, y, z = geodetic2ecef(lon, lat, 120 + rng.normal(0, 0.03, len(lon)))
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [float(x.min()), float(y.min()), float(z.min())]
    header.add_crs(pyproj.CRS.from_epsg(4978))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.write(tmp_path / "ecef.laz")
    proc = skyfuse("terrain", str(tmp_path / "ecef.laz"), "--out", str(tmp_path / "out"), "--resolution", "2")
    assert proc.returncode == 0, proc.stderr
    with rasterio.open(tmp_path / "out" / "dem.tif") as tif:
        assert tif.crs.to_epsg() == 32633
        # ellipsoidal heights carried through: 120 m everywhere the DEM has data
        assert float(np.ma.median(tif.read(1, masked=True))) == pytest.approx(120, abs=0.1)


def test_a_text_cloud_without_a_crs_is_refused_with_the_fix(tmp_path):
    cloud = tmp_path / "plain.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform(0, 50, (500, 3)))
    proc = skyfuse("terrain", str(cloud), "--out", str(tmp_path / "out"))
    assert proc.returncode == 1
    assert "no CRS" in proc.stderr and "--crs" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out" / "dem.tif").exists()


def test_a_text_cloud_with_a_crs_given_on_the_command_line_is_gridded(tmp_path):
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 60, (6000, 2))
    z = 100 + 0.05 * xy[:, 0] + rng.normal(0, 0.03, len(xy))
    cloud = tmp_path / "slope.xyz"
    np.savetxt(cloud, np.c_[xy + [500_000, 6_480_000], z])
    proc = skyfuse("terrain", str(cloud), "--out", str(tmp_path / "out"), "--crs", "EPSG:32633", "--resolution", "1")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "out" / "dem.tif").exists()


@pytest.mark.parametrize(
    ("content", "name", "expected"),
    [
        (b"", "empty.xyz", "empty"),
        (b"1 2\n3 4\n", "short.xyz", "column"),
        (b"not a las file at all", "broken.laz", "broken.laz"),
        (b"1 2 3\n", "cloud.e57", ".e57"),
    ],
)
def test_bad_clouds_get_a_message_naming_the_problem(tmp_path, content, name, expected):
    path = tmp_path / name
    path.write_bytes(content)
    proc = skyfuse("terrain", str(path), "--out", str(tmp_path / "out"), "--crs", "EPSG:32633")
    assert proc.returncode == 1, proc.stdout
    assert expected in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_missing_file_and_a_bad_option_are_named(tmp_path):
    missing = skyfuse("terrain", str(tmp_path / "nope.laz"))
    assert missing.returncode == 1 and "nope.laz" in missing.stderr and "Traceback" not in missing.stderr
    bad = skyfuse("terrain", str(tmp_path / "nope.laz"), "--resolution", "-1")
    assert bad.returncode == 1 and "resolution" in bad.stderr
    wrong = skyfuse("terrain", str(tmp_path / "nope.laz"), "--ground", "magic")
    assert wrong.returncode == 2 and "--ground" in wrong.stderr and "magic" in wrong.stderr  # typer's choices
