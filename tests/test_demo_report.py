"""The demo's report.html: one self-contained page from the demo's folder, whatever is missing from it."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely

from mapping.cloud import Units
from mapping.frame import MetricFrame
from mapping.geo import geometry_utm2lonlat, lonlat2utm, utm_crs_for_bounds
from mapping.io import write_cloud
from mapping.terrain.dem import DEM, Grid
from mapping.terrain.export import write_geotiff
from services.demo.report import main, write_report

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CRS = utm_crs_for_bounds(15.0, 58.53, 15.01, 58.535)  # UTM 33N
WEST, SOUTH = (float(v) for v in lonlat2utm(15.0, 58.53, CRS))
# Three parts side by side, 100 m × 200 m each; the anchor (RTK) flies the middle one, so both others border it.
AGENTS = {
    "fw0": dict(platform="fixed-wing", sensor="camera", part=(0, 100), bias=(2.0, -1.0, 1.5)),
    "rmax0": dict(platform="rotary-wing", sensor="lidar", part=(100, 200), bias=(0.02, 0.0, 0.01)),
    "radar0": dict(platform="multicopter", sensor="radar", part=(200, 300), bias=(-1.5, 2.0, -1.0)),
}
# Buildings (west, south, east, north, height) astride both borders, where a bias shows twice.
BUILDINGS = [(90.0, 80.0, 110.0, 92.0, 6.0), (192.0, 120.0, 206.0, 140.0, 8.0)]


def surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The world's top surface in local metres: a gentle tilt, and the buildings' flat roofs."""
    z = 100.0 + 0.01 * x + 0.005 * y
    for west, south, east, north, height in BUILDINGS:
        z = z + height * ((x >= west) & (x < east) & (y >= south) & (y < north))
    return z


def part_polygon(west: float, east: float) -> shapely.Polygon:
    return shapely.box(WEST + west, SOUTH, WEST + east, SOUTH + 200.0)


def lonlat(geom) -> dict:
    return shapely.geometry.mapping(shapely.orient_polygons(geometry_utm2lonlat(geom, CRS), exterior_cw=False))


def feature(geom, **props) -> dict:
    return {"type": "Feature", "geometry": lonlat(geom), "properties": props}


def make_demo_folder(out: Path, points_per_m2: float = 0.6, seed: int = 0) -> Path:
    """A demo's output folder as the runner writes it, over a small synthetic site; returns `out`."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    region = shapely.box(WEST, SOUTH, WEST + 300.0, SOUTH + 200.0)
    no_fly = shapely.box(WEST + 240.0, SOUTH + 20.0, WEST + 270.0, SOUTH + 45.0)
    features = [feature(region, role="region", name="test-site"), feature(no_fly, role="no-fly")]
    rows = []
    for agent, spec in AGENTS.items():
        west, east = spec["part"]
        features.append(feature(part_polygon(west, east), role="part", agent=agent, sensor=spec["sensor"]))
        folder = out / "agents" / agent
        folder.mkdir(parents=True, exist_ok=True)
        # lawnmower lanes 20 m apart, lon/lat/alt
        lanes = [
            (x, y) for i, x in enumerate(np.arange(west + 10, east, 20)) for y in ((5, 195) if i % 2 == 0 else (195, 5))
        ]
        track = shapely.LineString([(WEST + x, SOUTH + y, 150.0) for x, y in lanes])
        (folder / "track.geojson").write_text(
            json.dumps(
                {
                    "type": "FeatureCollection",
                    "features": [
                        {
                            "type": "Feature",
                            "geometry": shapely.geometry.mapping(geometry_utm2lonlat(track, CRS)),
                            "properties": {"agent": agent, "platform": spec["platform"], "sensor": spec["sensor"]},
                        }
                    ],
                }
            )
        )
        # the agent sees its part and 15 m beyond, so neighbours overlap by 30 m
        lo, hi = max(0.0, west - 15.0), min(300.0, east + 15.0)
        count = int((hi - lo) * 200.0 * points_per_m2)
        x, y = rng.uniform(lo, hi, count), rng.uniform(0.0, 200.0, count)
        truth = np.column_stack([WEST + x, SOUTH + y, surface(x, y) + rng.normal(0, 0.03, count)])
        write_cloud_file(truth + np.asarray(spec["bias"]), folder / "raw.laz")
        write_cloud_file(truth + rng.normal(0, 0.05, (count, 3)), folder / "registered.laz")
        rows.append(
            {
                "agent": agent,
                "platform": spec["platform"],
                "sensor": spec["sensor"],
                "points": count,
                "area_ha": round((east - west) * 200.0 / 1e4, 2),
                "gnss_bias_enu_m": list(spec["bias"]),
                "correction_enu_m": [-b for b in spec["bias"]],
                "registration_state": "anchor" if agent == "rmax0" else "registered",
                "residual_before_m": float(np.linalg.norm(spec["bias"])),
                "residual_after_m": 0.04,
                "ground_rmse_m": 0.031,
            }
        )
    (out / "plan.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    write_dem(out / "dem.tif")
    summary = {
        "mission": {
            "id": "m-0001",
            "state": "done",
            "message": "",
            "duration_s": 96.4,
            "started_at": "2026-06-12T11:00:00+00:00",
            "ended_at": "2026-06-12T11:01:36+00:00",
            "goal": "map-motala",
            "fleet": "fleet-radar.yaml",
        },
        "agents": rows,
        "map": {
            "versions": 7,
            "final_version": 7,
            "points": 123456,
            "coverage_free": 0.995,
            "ground_rmse_m": 0.031,
            "robot_version": 7,
        },
        "checks": [
            {"name": "mission-succeeded", "ok": True, "detail": "state done"},
            {"name": "residual-after<=0.2m", "ok": False, "detail": "radar0: 0.31 m"},
            {"name": "coverage", "ok": False, "detail": "98.2 % of the cells", "goal": True},
        ],
        "timeline": [
            {"t_s": 0.0, "kind": "mission", "agent": None, "text": "submitted"},
            {"t_s": 1.2, "kind": "delegation", "agent": None, "text": "plan: 3 agents"},
            *[{"t_s": 2.0 + i, "kind": "leaf-start", "agent": a, "text": "flying"} for i, a in enumerate(AGENTS)],
            *[{"t_s": 60.0 + 10 * i, "kind": "leaf-done", "agent": a, "text": "done"} for i, a in enumerate(AGENTS)],
            *[{"t_s": 15.0 + 11 * v, "kind": "map-version", "agent": None, "text": f"v{v + 1}"} for v in range(7)],
            {"t_s": 96.4, "kind": "mission", "agent": None, "text": "done"},
        ],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return out


def write_cloud_file(xyz: np.ndarray, path: Path) -> None:
    from mapping.cloud import PointCloud

    write_cloud(PointCloud(xyz, CRS), path)


def write_dem(path: Path, resolution: float = 1.0) -> None:
    """The site's DEM as the maps service writes it: elevation, variance, traversability; a corner unknown."""
    nx, ny = 300, 200
    x = (np.arange(nx) + 0.5) * resolution
    y = 200.0 - (np.arange(ny) + 0.5) * resolution  # row 0 is the north edge
    xx, yy = np.meshgrid(x, y)
    elevation = surface(xx, yy)
    elevation[:20, :30] = np.nan  # never seen
    ground = 100.0 + 0.01 * xx + 0.005 * yy
    traversability = np.where(elevation > ground + 1.0, 0.0, np.clip(1.0 - 0.002 * xx, 0.0, 1.0))  # buildings block
    traversability[np.isnan(elevation)] = np.nan
    zeros = np.zeros((ny, nx))
    dem = DEM(elevation, zeros + 0.01, zeros.astype(np.int64), zeros.astype(bool), Grid(0.0, 0.0, resolution, nx, ny))
    frame = MetricFrame(np.array([WEST, SOUTH + 200.0, 0.0]), Units(1.0, 1.0), CRS)
    layers = {"elevation": elevation, "variance": zeros + 0.01, "traversability": traversability}
    write_geotiff(path, dem, layers, CRS, frame)


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory) -> Path:
    return make_demo_folder(tmp_path_factory.mktemp("demo"))


@pytest.fixture(scope="module")
def report(demo_folder) -> str:
    return write_report(demo_folder).read_text()


def images(page: str) -> list[bytes]:
    return [base64.b64decode(data) for data in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)]


def test_the_report_is_one_file_that_needs_no_network(demo_folder, report):
    assert (demo_folder / "report.html").is_file()
    assert not re.search(r'(src|href)\s*=\s*["\']?\s*(https?:)?//', report, re.IGNORECASE)
    assert "<script" not in report.lower() and "url(" not in report  # no code, no fetched style
    assert not list(demo_folder.glob(".report.html*"))  # the temporary file of the atomic write is gone


def test_every_figure_is_a_png_data_uri(report):
    pictures = images(report)
    assert len(pictures) == 5  # plan, clouds, profiles, terrain, timeline
    assert all(p.startswith(PNG_SIGNATURE) and len(p) > 10_000 for p in pictures)
    assert report.count("<img") == len(pictures)  # no image from anywhere else


def test_the_tables_hold_each_agent_the_map_and_each_check(report):
    for agent in AGENTS:
        assert re.search(rf"<tr><td>.*{agent}</td><td>", report), agent
    assert "+2.00, -1.00, +1.50" in report  # fw0's bias, east, north, up
    assert "99.5 %" in report  # the map's coverage of the free region
    assert re.search(r'class="ok">ok</span></td><td>check</td><td>mission-succeeded</td><td>state done', report)
    assert '<dt>state</dt><dd><span class="ok">done</span>' in report
    assert re.search(
        r'class="failed">failed</span></td><td>check</td><td>residual-after&lt;=0.2m</td><td>radar0: 0.31 m', report
    )
    assert "1 of 2 checks failed" in report
    assert re.search(r'class="failed">not met</span></td><td>goal</td><td>coverage</td><td>98.2 %', report)
    assert "1 of 1 goals not met" in report
    assert 'class="missing"' not in report  # every input was there


def test_the_profiles_show_the_vertical_bias_before_and_not_after(report):
    """fw0 flew 1.5 m high and radar0 1 m low, against rmax0 (RTK): Δz says so before registration, ≈ 0 after."""
    for agent, bias_up in (("fw0", 1.5), ("radar0", -1.0)):
        found = re.search(rf"<td>{agent} − rmax0</td><td>([+-][0-9.]+) m \(.*?</td><td>([+-][0-9.]+) m \(", report)
        assert found, agent
        before, after = float(found[1]), float(found[2])
        assert before == pytest.approx(bias_up, abs=0.15)
        assert abs(after) < 0.1
    # the buildings astride both borders are where the profiles cut: a horizontal shift shows there too
    assert report.count("up a roof&#x27;s edge</td>") == 2


def test_height_offset_measures_the_vertical_bias():
    from services.demo.report import _height_offset

    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 50, (4000, 2))
    ground = np.column_stack([xy, surface(xy[:, 0], xy[:, 1])])
    offset, cells = _height_offset(ground[:2000] + (0.0, 0.0, 1.5), ground[2000:])
    assert offset == pytest.approx(1.5, abs=0.05) and cells > 100


def test_missing_and_damaged_inputs_become_notes_that_name_them(demo_folder, tmp_path):
    """The demo writes the report after a failed check too: what it cannot read is said, the rest drawn."""
    folder = shutil.copytree(demo_folder, tmp_path / "demo")
    (folder / "agents" / "radar0" / "raw.laz").unlink()
    (folder / "agents" / "fw0" / "registered.laz").write_bytes(b"LASF but not really a LAZ file")
    (folder / "summary.json").write_text('{"mission": ')
    (folder / "dem.tif").write_bytes(b"II*\x00 truncated")
    page = write_report(folder).read_text()
    assert re.search(r'class="missing">agents/radar0/raw\.laz is missing', page)
    assert re.search(r'class="missing">agents/fw0/registered\.laz cannot be read', page)
    assert "summary.json cannot be read" in page
    assert "dem.tif cannot be read" in page
    # the plan, the other clouds and fw0's profile before registration are still drawn; no terrain, no timeline
    assert len(images(page)) == 3
    # with no summary to tell the biases, the plan's first agent is the reference
    assert re.search(r"<td>rmax0 − fw0</td><td>-1\.[0-9]+ m", page)


def test_a_folder_with_nothing_in_it_still_gets_a_report(tmp_path):
    page = write_report(tmp_path).read_text()
    assert "summary.json is missing" in page and "plan.geojson is missing" in page and "dem.tif is missing" in page
    assert images(page) == []


def test_a_summary_of_the_wrong_shape_is_named(tmp_path):
    (tmp_path / "summary.json").write_text(json.dumps({"mission": {"state": "failed"}, "agents": 3}))
    page = write_report(tmp_path).read_text()
    assert "no table: summary.json&#x27;s &#x27;agents&#x27; is a number, not a list" in page


def test_python_m_writes_the_report_of_a_folder(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "services.demo.report", str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(tmp_path / "report.html")
    assert "summary.json is missing" in (tmp_path / "report.html").read_text()


def test_a_missing_folder_is_one_error_line(tmp_path, capsys):
    assert main([str(tmp_path / "nowhere")]) == 1
    assert capsys.readouterr().err == f"error: {tmp_path / 'nowhere'}: no such folder\n"
    assert main([]) == 2  # no folder given: the usage
