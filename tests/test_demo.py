"""`skyfuse demo` (issue 13): its judgement against the truth, its products, its processes, its bad input."""

from __future__ import annotations

import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyproj
import pytest
from shapely.geometry import box
from typer.testing import CliRunner

from mapping.cloud import PointCloud
from services.bus.codec import Raster
from services.cli import app
from services.common import ConfigError
from services.demo import summary as judge
from services.demo.config import DemoConfig
from services.demo.processes import ProcessError, ProcessGroup
from services.demo.products import agent_cloud, robot_versions, track_geojson
from services.demo.recorder import AgentRecord, TrackPoint

ROOT = Path(__file__).resolve().parents[1]
UTM33 = pyproj.CRS.from_epsg(32633)


# the judgement


def test_a_correction_that_undoes_the_bias_has_no_residual():
    bias = judge.bias_enu((2.0, -1.5, 0.3))  # north, east, down
    assert bias.tolist() == [-1.5, 2.0, -0.3]
    assert judge.residual_m(bias, -bias) == pytest.approx(0.0)
    assert judge.residual_m(bias, None) == pytest.approx(np.linalg.norm(bias))  # unregistered: the whole bias
    assert judge.residual_m(bias, -bias + [0.0, 0.3, 0.4]) == pytest.approx(0.5)


def test_coverage_counts_the_cells_of_the_area_that_hold_a_point():
    area = box(500_000, 6_480_000, 500_100, 6_480_050)  # 100 × 50 m, UTM-sized numbers
    rng = np.random.default_rng(1)
    west = np.column_stack([rng.uniform(500_000, 500_050, 40_000), rng.uniform(6_480_000, 6_480_050, 40_000)])
    cloud = PointCloud(np.column_stack([west, np.zeros(len(west))]), UTM33)
    assert judge.coverage(area, cloud, 1.0) == pytest.approx(0.5, abs=0.01)
    assert judge.coverage(area, cloud, 10.0) == pytest.approx(0.5, abs=0.01)
    assert judge.covered_area_m2(cloud, 1.0) == pytest.approx(2500, rel=0.01)
    empty = PointCloud(np.empty((0, 3)), UTM33)
    assert judge.coverage(area, empty, 1.0) == 0.0


def test_the_free_region_leaves_out_the_no_fly_zones():
    region = box(15.0, 58.5, 15.004, 58.502)
    zone = box(15.001, 58.5005, 15.002, 58.5015)
    free = judge.free_region(region, [zone], UTM33)
    whole = judge.free_region(region, [], UTM33)
    assert free.area == pytest.approx(whole.area - judge.free_region(zone, [], UTM33).area, rel=1e-6)


class _FlatWorld:
    """The part of agents.sim.World the judge reads: an origin and a terrain."""

    origin_utm = np.array([500_000.0, 6_480_000.0, 100.0])

    def ground_height(self, x, y):
        return 0.01 * np.asarray(x)  # a 1 % slope eastwards


def test_ground_errors_compare_the_dems_observed_cells_with_the_terrain():
    world = _FlatWorld()
    west, north, px = 500_000.0, 6_480_040.0, 2.0
    cols = np.arange(20)
    truth_row = 100.0 + 0.01 * (cols + 0.5) * px  # the terrain at each cell centre
    elevation = np.tile(truth_row, (20, 1)).astype(np.float32) + 0.25
    elevation[:, :5] = np.nan  # unobserved cells count for nothing
    raster = Raster(
        {"elevation": elevation, "variance": np.zeros_like(elevation), "traversability": np.zeros_like(elevation)},
        (west, px, 0.0, north, 0.0, -px),
        UTM33,
    )
    errors = judge.ground_errors(raster, world, box(west, north - 40, west + 40, north))
    assert len(errors) == 15 * 20
    assert judge.rmse(errors) == pytest.approx(0.25, abs=1e-3)
    assert len(judge.ground_errors(raster, world, box(west, north - 40, west + 9, north))) == 0
    assert judge.rmse(np.empty(0)) is None


# the products


def test_a_track_is_one_linestring_of_the_positions_flown():
    t = datetime(2026, 6, 12, 13, 0, tzinfo=UTC)
    record = AgentRecord("fw0", track=[TrackPoint(15.0, 58.5, 200.0, t), TrackPoint(15.001, 58.5, 201.0, t)])
    record.started_at = t
    feature = track_geojson(record, "fixed-wing", "camera")["features"][0]
    assert feature["geometry"] == {"type": "LineString", "coordinates": [[15.0, 58.5, 200.0], [15.001, 58.5, 201.0]]}
    assert feature["properties"]["agent"] == "fw0" and feature["properties"]["started_at"] == t.isoformat()
    record.track.append(TrackPoint(15.002, 58.5, None, t))  # an altitude missing: 2D throughout
    assert all(
        len(c) == 2 for c in track_geojson(record, "fixed-wing", "camera")["features"][0]["geometry"]["coordinates"]
    )


def test_an_agents_cloud_is_its_chunks_in_sequence_order():
    chunks = {2: PointCloud(np.full((2, 3), 2.0), UTM33), 0: PointCloud(np.zeros((1, 3)), UTM33)}
    assert agent_cloud(chunks).world_xyz[:, 0].tolist() == [0.0, 2.0, 2.0]
    assert agent_cloud({}) is None


def test_the_robots_versions_are_the_whole_folders(tmp_path):
    for number, whole in ((1, True), (2, True), (3, False)):
        folder = tmp_path / f"v{number:04d}"
        folder.mkdir()
        if whole:
            (folder / "version.json").write_text("{}")
    (tmp_path / "v0001.staging").mkdir()
    assert robot_versions(tmp_path) == [1, 2]


def test_the_plan_files_of_a_plan_heard_on_the_bus(tmp_path):
    """A plan tree alone (as the delegation service publishes it) draws as `skyfuse plan` draws it."""
    from delegation.plan import plan_mission
    from delegation.profiles import Fleet
    from services.inputs import read_model, read_tst
    from services.plan_files import plan_result_from_tree, write_plan
    from tst.serialization import to_data
    from tst.validate import parse_tst

    goal = read_tst(ROOT / "examples/motala/goal.json")
    fleet = read_model(ROOT / "examples/motala/fleet.yaml", Fleet)
    planned = plan_mission(goal, fleet)
    heard = parse_tst(json.loads(json.dumps(to_data(planned.plan))))
    result = plan_result_from_tree(goal, heard, fleet)
    assert {row.agent for row in result.agents} == {row.agent for row in planned.agents}
    for leaf_id, part in planned.parts.items():
        assert result.parts[leaf_id].symmetric_difference(part).area < 1e-6 * part.area
    write_plan(goal, result, fleet, tmp_path)
    parts = [
        f for f in json.loads((tmp_path / "plan.geojson").read_text())["features"] if f["properties"]["role"] == "part"
    ]
    assert {f["properties"]["agent"] for f in parts} == {row.agent for row in planned.agents}
    assert (tmp_path / "plan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# the processes


def test_a_process_group_waits_for_ready_and_names_a_child_that_died(tmp_path):
    with ProcessGroup(tmp_path / "logs", stop_timeout_s=2.0) as group:
        ready = group.start("ready", [sys.executable, "-c", "print('ready', flush=True); import time; time.sleep(60)"])
        group.wait_for(ready, "ready", 20.0)
        dead = group.start("dead", [sys.executable, "-c", "import sys; print('bad settings'); sys.exit(3)"])
        with pytest.raises(ProcessError, match=r"dead exited with 3(.|\n)*bad settings"):
            group.wait_for(dead, "ready", 20.0)
        with pytest.raises(ProcessError, match="dead exited"):
            group.check_alive()
        started = time.monotonic()
    assert ready.process.returncode is not None and time.monotonic() - started < 5.0  # SIGTERM ended the sleep


def test_a_child_that_ignores_sigterm_is_killed(tmp_path):
    code = (
        "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); time.sleep(60)"
    )
    with ProcessGroup(tmp_path / "logs", stop_timeout_s=0.5) as group:
        stubborn = group.start("stubborn", [sys.executable, "-c", code])
        group.wait_for(stubborn, "ready", 20.0)
    assert stubborn.process.returncode == -9


# bad input


def test_a_missing_settings_file_is_named(tmp_path):
    config = DemoConfig(settings=tmp_path)
    with pytest.raises(ConfigError, match=r"agent-lidar.yaml: no such settings file"):
        config.setting("agent-lidar.yaml")


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"goal": "nowhere/goal.json"}, "goal nowhere/goal.json does not exist"),
        ({"speedup": 0}, "speedup"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_demo_config_gives_one_line_and_starts_nothing(tmp_path, config, message):
    path = tmp_path / "demo.json"
    path.write_text(json.dumps(config))
    result = CliRunner().invoke(app, ["demo", "-c", str(path), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1, result.output
    assert "error:" in result.output and message in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out" / "logs").exists()


# the whole demo, on a small field


@pytest.mark.slow
def test_the_demo_flies_three_agents_and_judges_what_it_made(tmp_path):
    """`skyfuse demo` on a 7 ha field with the Motala fleet's three agents and the demo's settings files: the
    mission ends done, every product is there, the robot holds the maps service's final version, and the exit
    code says whether every check passed (the goals are measured, not required here)."""
    import subprocess

    data = ROOT / "tests" / "data" / "demo-small"
    config = tmp_path / "demo.json"
    config.write_text(
        json.dumps(
            {
                "goal": str(data / "goal.json"),
                "fleet": str(data / "fleet.yaml"),
                "settings": str(ROOT / "examples" / "motala" / "demo"),
                "mission_timeout_s": 400,
            }
        )
    )
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "-c", str(config), "--out", str(out)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mission"]["state"] == "done", (done.stdout, done.stderr)
    checks = {c["name"]: c for c in summary["checks"]}
    # the exit code follows the checks; the goals (residuals, coverage, time) are reported, met or not
    assert (done.returncode == 0) == all(c["ok"] for c in checks.values() if not c["goal"]), (done.returncode, checks)
    assert {n for n, c in checks.items() if c["goal"]} >= {"fw0 registration", "radar0 registration", "coverage"}
    for name in ("mission done", "robot has the latest map", "every product written"):
        assert checks[name]["ok"], checks[name]
    assert summary["map"]["robot_version"] == summary["map"]["final_version"] >= 1
    agents = {a["agent"]: a for a in summary["agents"]}
    assert agents["rmax0"]["registration_state"] == "anchor" and agents["rmax0"]["residual_after_m"] <= 0.05
    for agent in ("fw0", "radar0"):  # the biases flown are the sitl files' (NED → ENU)
        bias = yaml_bias(ROOT / "examples" / "motala" / "demo" / f"sitl-{agent}.yaml")
        assert agents[agent]["gnss_bias_enu_m"] == pytest.approx(judge.bias_enu(bias).tolist(), abs=1e-3)
        assert agents[agent]["points"] > 0 and (out / "agents" / agent / "track.geojson").is_file()
    assert {e["kind"] for e in summary["timeline"]} >= {"delegation", "leaf-start", "leaf-done", "map-version"}
    assert "<html" in (out / "report.html").read_text()[:500].lower()


def yaml_bias(path: Path) -> list[float]:
    import yaml

    return yaml.safe_load(path.read_text())["errors"]["gnss_bias_m"]
