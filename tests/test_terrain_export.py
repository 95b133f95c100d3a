"""mapping.terrain.export: the GeoTIFF and the PLY mesh, back in the CRS's coordinates and units."""

import numpy as np
import pyproj
import pytest

from mapping.cloud import Units, crs_units
from mapping.frame import MetricFrame
from mapping.terrain.dem import DEM, Grid
from mapping.terrain.export import surface_mesh, write_geotiff, write_mesh

rasterio = pytest.importorskip("rasterio")
o3d = pytest.importorskip("open3d")

UTM_33N = pyproj.CRS("EPSG:32633")
OREGON_FEET = pyproj.CRS("EPSG:2994")  # NAD83(HARN) / Oregon GIC Lambert (ft), as autzen_trim


def _dem(nan_cell=(2, 3)) -> DEM:
    """4 rows × 5 columns of 0.5 m cells, local metres; elevation = 10 + row + col / 10, one cell empty."""
    grid = Grid(x0=2.0, y0=6.0, resolution=0.5, nx=5, ny=4)
    rows, cols = np.indices(grid.shape)
    elevation = 10.0 + rows + cols / 10
    variance = np.full(grid.shape, 0.04)
    count = np.full(grid.shape, 3)
    filled = np.zeros(grid.shape, dtype=bool)
    filled[1, 1], count[1, 1] = True, 0
    if nan_cell is not None:
        elevation[nan_cell] = variance[nan_cell] = np.nan
        count[nan_cell] = 0
    return DEM(elevation, variance, count, filled, grid)


def _utm_frame() -> MetricFrame:
    return MetricFrame(np.array([500_000.0, 5_000_000.0, 100.0]), Units(1.0, 1.0), UTM_33N)


# --- GeoTIFF -------------------------------------------------------------------------------------------


def test_geotiff_reopens_with_crs_nodata_bands_and_a_transform_to_world_coordinates(tmp_path):
    dem = _dem()
    traversable = np.full(dem.grid.shape, 0.75)
    layers = {
        "elevation": dem.elevation,
        "variance": dem.variance,
        "count": dem.count,
        "filled": dem.filled,
        "traversability": traversable,
    }
    path = write_geotiff(tmp_path / "dem.tif", dem, layers, UTM_33N, _utm_frame())
    with rasterio.open(path) as tif:
        assert pyproj.CRS(tif.crs.to_wkt()).equals(UTM_33N)
        assert tif.count == 5 and tif.dtypes == ("float32",) * 5
        assert tif.descriptions == ("elevation", "variance", "count", "filled", "traversability")
        assert np.isnan(tif.nodata)
        # Cell (row 1, col 3) has its centre at local (2 + 3.5 · 0.5, 6 − 1.5 · 0.5) = (3.75, 5.25) m.
        assert tif.xy(1, 3) == pytest.approx((500_003.75, 5_000_005.25))
        assert tif.res == (0.5, 0.5)
        elevation, variance, count, filled, score = tif.read()
    assert elevation[1, 3] == pytest.approx(100.0 + 11.3)  # the frame's origin z + local metres
    assert variance[1, 3] == pytest.approx(0.04) and count[0, 0] == 3 and score[0, 0] == 0.75
    assert filled[1, 1] == 1 and count[1, 1] == 0
    for band in (elevation, variance, count, filled, score):
        assert np.isnan(band[2, 3])  # every band is nodata where the DEM has no elevation


def test_unknown_traversability_is_nodata_in_its_band_alone_and_says_what_nan_means(tmp_path):
    dem = _dem()
    score = np.full(dem.grid.shape, 0.5)
    score[0, 4] = np.nan  # the elevation is known here, the traversability is not
    layers = {"elevation": dem.elevation, "filled": dem.filled, "traversability": score}
    path = write_geotiff(tmp_path / "dem.tif", dem, layers, UTM_33N, _utm_frame())
    with rasterio.open(path) as tif:
        elevation, filled, known = (tif.read(i, masked=True) for i in (1, 2, 3))
        meaning = tif.tags(3)["meaning"]
    assert known.mask[0, 4] and not elevation.mask[0, 4] and not filled.mask[0, 4]
    assert known.mask.sum() == 2 and elevation.mask.sum() == 1  # (0, 4) and the DEM's empty cell (2, 3)
    assert "NaN" in meaning and "unknown" in meaning


def test_geotiff_in_a_feet_crs_has_pixels_and_heights_in_feet(tmp_path):
    frame = MetricFrame(np.array([4_000_000.0, 800_000.0, 300.0]), crs_units(OREGON_FEET), OREGON_FEET)
    dem = _dem()
    path = write_geotiff(tmp_path / "feet.tif", dem, frame=frame)
    with rasterio.open(path) as tif:
        assert tif.res == pytest.approx((0.5 / 0.3048, 0.5 / 0.3048))
        west, north = 4_000_000.0 + 2.0 / 0.3048, 800_000.0 + 6.0 / 0.3048
        assert (tif.transform.c, tif.transform.f) == pytest.approx((west, north))
        assert tif.descriptions == ("elevation", "variance", "count", "filled")
        assert tif.units[:2] == ("foot", "foot^2")
        elevation, variance = tif.read(1), tif.read(2)
    assert elevation[0, 0] == pytest.approx(300.0 + 10.0 / 0.3048, rel=1e-6)
    assert variance[0, 0] == pytest.approx(0.04 / 0.3048**2, rel=1e-6)


def test_geotiff_takes_the_crs_from_the_frame(tmp_path):
    path = write_geotiff(tmp_path / "dem.tif", _dem(), frame=_utm_frame())
    with rasterio.open(path) as tif:
        assert tif.crs.to_epsg() == 32633


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({}, "needs a CRS"),
        ({"crs": OREGON_FEET, "frame": MetricFrame(np.zeros(3), Units(1.0, 1.0), None)}, "units"),
        ({"crs": UTM_33N, "layers": {"elevation": np.zeros((2, 2))}}, "shape"),
    ],
)
def test_bad_geotiff_requests_are_refused_and_leave_no_file(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        write_geotiff(tmp_path / "dem.tif", _dem(), **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_geotiff_replaces_an_older_file_whole(tmp_path):
    target = tmp_path / "dem.tif"
    target.write_bytes(b"old")
    write_geotiff(target, _dem(), crs=UTM_33N)
    with rasterio.open(target) as tif:
        assert tif.count == 4
    assert [p.name for p in tmp_path.iterdir()] == ["dem.tif"]


# --- mesh -----------------------------------------------------------------------------------------------


def test_mesh_has_a_vertex_per_cell_and_two_triangles_per_block(tmp_path):
    dem = _dem(nan_cell=None)
    path = write_mesh(tmp_path / "mesh.ply", dem, _utm_frame())
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.vertices) == 20 and len(mesh.triangles) == 2 * 4 * 3
    mesh.compute_triangle_normals()
    assert (np.asarray(mesh.triangle_normals)[:, 2] > 0).all()  # anticlockwise from above: normals up


def test_mesh_vertices_are_world_coordinates_kept_in_double_precision(tmp_path):
    dem = _dem(nan_cell=None)
    path = write_mesh(tmp_path / "mesh.ply", dem, _utm_frame())
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "property double x" in header and "property double z" in header
    vertices = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices)
    # The north-west cell's centre, (2.25, 5.75) m local, at UTM magnitudes, to a micrometre.
    nw = vertices[np.argmin(vertices[:, 0] - vertices[:, 1])]
    np.testing.assert_allclose(nw, [500_002.25, 5_000_005.75, 110.0], rtol=0, atol=1e-6)


def test_a_block_with_three_cells_gives_one_triangle_and_isolated_cells_no_vertex():
    grid = Grid(0.0, 3.0, 1.0, 3, 3)
    elevation = np.full(grid.shape, np.nan)
    elevation[0, 0] = elevation[0, 1] = elevation[1, 0] = 1.0  # one 2 × 2 block with three cells
    elevation[2, 2] = 5.0  # alone
    dem = DEM(elevation, elevation * 0, np.ones(grid.shape, int), np.zeros(grid.shape, bool), grid)
    vertices, triangles = surface_mesh(dem)
    assert len(vertices) == 3 and triangles.shape == (1, 3)
    a, b, c = vertices[triangles[0]]
    assert np.cross(b - a, c - a)[2] > 0


def test_mesh_refuses_a_format_that_would_lose_precision_and_an_empty_surface(tmp_path):
    with pytest.raises(ValueError, match="PLY"):
        write_mesh(tmp_path / "mesh.stl", _dem())
    empty = _dem()
    empty.elevation[:] = np.nan
    with pytest.raises(ValueError, match="no surface"):
        write_mesh(tmp_path / "mesh.ply", empty)
    assert list(tmp_path.iterdir()) == []


def test_a_cell_an_object_claimed_without_ground_is_blocked_not_unknown_in_the_traversability_band(tmp_path):
    dem = _dem(nan_cell=(2, 3))
    score = np.full(dem.grid.shape, 0.9)
    score[2, 3] = 0.0  # no elevation, but a crown or a roof stands there (pipeline.object_cells)
    layers = {"elevation": dem.elevation, "filled": dem.filled, "traversability": score}
    path = write_geotiff(tmp_path / "dem.tif", dem, layers, UTM_33N, _utm_frame())
    with rasterio.open(path) as tif:
        elevation, filled, traversability = tif.read()
    assert np.isnan(elevation[2, 3]) and np.isnan(filled[2, 3]) and traversability[2, 3] == 0.0
