"""The command line as a user meets it: real processes, files written or not, never a traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import shapely
from shapely.geometry import shape

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "motala"


def skyfuse(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def planned(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("plan")
    return skyfuse("plan", str(EXAMPLE / "goal.json"), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(out)), out


def test_plan_prints_the_tree_and_a_row_per_agent(planned):
    proc, _ = planned
    assert proc.returncode == 0, proc.stderr
    assert "(C) conc 'map-motala'" in proc.stdout
    assert proc.stdout.count("scan-map-single") == 2
    for agent in ("rmax0", "fw0"):
        assert any(line.lstrip("│ ").startswith(agent) for line in proc.stdout.splitlines())


def test_plan_writes_a_tst_geojson_and_picture(planned):
    _, out = planned
    assert sorted(p.name for p in out.iterdir()) == ["plan.geojson", "plan.json", "plan.png"]
    check = skyfuse("tst", "validate", str(out / "plan.json"))
    assert check.returncode == 0 and "valid TST" in check.stdout
    features = json.loads((out / "plan.geojson").read_text())["features"]
    roles = [f["properties"]["role"] for f in features]
    assert roles.count("part") == 2 and roles.count("path") == 2 and roles.count("no-fly") == 1
    parts = [shape(f["geometry"]) for f in features if f["properties"]["role"] == "part"]
    region = shape(next(f["geometry"] for f in features if f["properties"]["role"] == "region"))
    assert all(-180 <= x <= 180 for p in parts for x in p.bounds[::2])  # WGS84 lon/lat
    assert shapely.union_all(parts).symmetric_difference(region).area / region.area < 0.05  # minus the no-fly zone
    assert (out / "plan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _polygons(geometry: dict) -> list[shapely.Polygon]:
    geom = shape(geometry)
    return list(getattr(geom, "geoms", [geom])) if geom.geom_type in ("Polygon", "MultiPolygon") else []


def test_plan_geojson_and_json_wind_exteriors_counter_clockwise_and_holes_clockwise(planned):
    _, out = planned
    features = json.loads((out / "plan.geojson").read_text())["features"]
    leaves = json.loads((out / "plan.json").read_text())["children"]
    polygons = [(f["properties"]["role"], p) for f in features for p in _polygons(f["geometry"])]
    polygons += [("plan.json part", p) for leaf in leaves for p in _polygons(leaf["params"]["region"])]
    roles = [role for role, _ in polygons]
    assert [roles.count(r) for r in ("region", "no-fly", "part", "plan.json part")] == [1, 1, 2, 2]
    assert any(p.interiors for role, p in polygons if role == "region")  # the pond: a hole to check
    for role, polygon in polygons:
        assert polygon.exterior.is_ccw, role
        assert not any(hole.is_ccw for hole in polygon.interiors), role


def test_plan_geojson_positions_carry_no_height_and_name_the_altitude_above_take_off(planned):
    _, out = planned
    features = json.loads((out / "plan.geojson").read_text())["features"]
    assert not any(shape(f["geometry"]).has_z for f in features)  # a z would be read as above the ellipsoid
    leaves = {leaf["id"]: leaf["params"] for leaf in json.loads((out / "plan.json").read_text())["children"]}
    for feature in features:
        props = feature["properties"]
        if props["role"] in ("part", "path"):
            assert props["altitude_above_takeoff_m"] == leaves[props["node"]]["altitude_m"]
            assert {w["alt"] for w in leaves[props["node"]]["path"]} == {props["altitude_above_takeoff_m"]}


def test_plan_files_honour_the_umask(tmp_path):
    out = tmp_path / "plan"
    args = ["plan", str(EXAMPLE / "goal.json"), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(out)]
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        umask=0o027,
    )
    assert proc.returncode == 0, proc.stderr
    assert {p.name: p.stat().st_mode & 0o777 for p in out.iterdir()} == dict.fromkeys(
        ["plan.geojson", "plan.json", "plan.png"], 0o640
    )


def test_plan_out_naming_an_existing_file_is_refused_before_planning(tmp_path):
    existing = tmp_path / "plan.txt"
    existing.write_text("keep me")
    for out in (existing, existing / "sub"):
        proc = skyfuse("plan", str(EXAMPLE / "goal.json"), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(out))
        assert proc.returncode == 1 and "Traceback" not in proc.stderr
        assert f"--out {out}:" in proc.stderr and "expected a folder" in proc.stderr
        assert "scan-map-single" not in proc.stdout  # refused before delegating
    assert existing.read_text() == "keep me"


def _swapped(position: list) -> list:
    if isinstance(position[0], (int, float)):
        return [position[1], position[0], *position[2:]]
    return [_swapped(p) for p in position]


def test_a_goal_with_lon_and_lat_swapped_names_the_distance_and_suggests_the_swap(tmp_path):
    goal = json.loads((EXAMPLE / "goal.json").read_text())
    for area in [goal["params"]["region"], *goal["params"]["no_fly"]]:
        area["coordinates"] = _swapped(area["coordinates"])
    (tmp_path / "swapped.json").write_text(json.dumps(goal))
    out = tmp_path / "plan"
    proc = skyfuse("plan", str(tmp_path / "swapped.json"), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(out))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    message = " ".join(proc.stderr.split())
    assert "the region of 'map-motala' lies" in message and "km from the nearest agent" in message
    assert "longitude and latitude swapped" in message and "0.1 km from rmax0" in message
    assert " s)" not in message  # the check comes before delegation's schedule arithmetic
    assert not out.exists()


def test_a_far_region_that_swapping_would_not_bring_near_names_only_the_distance(tmp_path):
    goal = json.loads((EXAMPLE / "goal.json").read_text())
    for area in [goal["params"]["region"], *goal["params"]["no_fly"]]:
        area["coordinates"] = [[[lon + 3.0, lat] for lon, lat in ring] for ring in area["coordinates"]]
    (tmp_path / "far.json").write_text(json.dumps(goal))
    out = tmp_path / "o"
    proc = skyfuse("plan", str(tmp_path / "far.json"), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(out))
    message = " ".join(proc.stderr.split())
    assert proc.returncode == 2 and "km from the nearest agent, fw0" in message and "swapped" not in message
    distance_km = float(message.split(" lies ")[1].split(" km")[0].replace(",", ""))
    assert 150 < distance_km < 180  # 3° of longitude at 58.5° N is 175 km, less the way to the region's east edge


def test_an_unsatisfiable_goal_exits_non_zero_with_the_reason_and_writes_nothing(tmp_path):
    out = tmp_path / "plan"
    proc = skyfuse(
        "plan", str(EXAMPLE / "goal-impossible.json"), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(out)
    )
    assert proc.returncode == 2
    assert "cannot be satisfied" in proc.stderr and "window closes at 300 s" in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not out.exists()


@pytest.mark.parametrize(
    "content, expected",
    [
        ("{", "not valid JSON"),
        ('{"kind": "goal", "params": {"goal": "map-region"}}', "/ (goal): params.region: Field required"),
        (
            '{"kind": "seq", "children": [{"kind": "hover", "params": {"duration_s": -1}}]}',
            "/children/0 (hover): params.duration_s",
        ),
    ],
)
def test_a_bad_goal_gets_a_message_naming_the_problem(tmp_path, content, expected):
    goal = tmp_path / "goal.json"
    goal.write_text(content)
    for proc in (
        skyfuse("tst", "validate", str(goal)),
        skyfuse("plan", str(goal), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(tmp_path / "o")),
    ):
        assert proc.returncode == 1
        assert expected in proc.stderr
        assert "Traceback" not in proc.stderr


def test_a_missing_or_bad_fleet_file_is_named(tmp_path):
    proc = skyfuse("plan", str(EXAMPLE / "goal.json"), "--fleet", str(tmp_path / "nope.yaml"))
    assert proc.returncode == 1 and "nope.yaml: no such file" in proc.stderr
    bad = tmp_path / "fleet.yaml"
    bad.write_text("agents:\n  - id: x\n    platform: balloon\n")
    proc = skyfuse("plan", str(EXAMPLE / "goal.json"), "--fleet", str(bad))
    assert proc.returncode == 1 and "agents.0.platform" in proc.stderr and "Traceback" not in proc.stderr


def test_tst_show_draws_sequence_and_concurrency_markers(planned):
    _, out = planned
    proc = skyfuse("tst", "show", str(out / "plan.json"))
    assert proc.returncode == 0
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("(C) conc") and lines[1].startswith(("├── scan-map-single", "└── scan-map-single"))


@pytest.fixture(scope="module")
def schema_validator():
    import jsonschema

    proc = skyfuse("tst", "schema")
    schema = json.loads(proc.stdout)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("goal", sorted(p.name for p in EXAMPLE.glob("*.json")))
def test_the_printed_schema_accepts_every_example_goal(schema_validator, goal):
    # goal-impossible.json is a valid TST that no fleet can satisfy in time
    assert [e.message for e in schema_validator.iter_errors(json.loads((EXAMPLE / goal).read_text()))] == []


def test_the_printed_schema_accepts_a_plan_that_skyfuse_plan_wrote(schema_validator, planned):
    _, out = planned
    assert [e.message for e in schema_validator.iter_errors(json.loads((out / "plan.json").read_text()))] == []


def _broken(change) -> dict:
    goal = json.loads((EXAMPLE / "goal.json").read_text())
    change(goal)
    return goal


@pytest.mark.parametrize(
    "broken",
    [
        _broken(lambda g: g.update(kind="scan-mapx")),  # an unknown kind
        _broken(lambda g: g["params"].pop("region")),  # a required field missing
        _broken(lambda g: g["params"].update(overlap="a fifth")),  # a number of the wrong type
    ],
    ids=["unknown kind", "missing region", "overlap not a number"],
)
def test_the_printed_schema_refuses_broken_goals_as_skyfuse_does(schema_validator, broken, tmp_path):
    assert not schema_validator.is_valid(broken)
    (tmp_path / "broken.json").write_text(json.dumps(broken))
    assert skyfuse("tst", "validate", str(tmp_path / "broken.json")).returncode == 1


def test_yaml_goals_work_like_json(tmp_path):
    import yaml

    goal = tmp_path / "goal.yaml"
    goal.write_text(yaml.safe_dump(json.loads((EXAMPLE / "goal.json").read_text())))
    proc = skyfuse("tst", "validate", str(goal))
    assert proc.returncode == 0, proc.stderr


def test_start_takes_an_iso_time_with_a_timezone_and_refuses_one_without(tmp_path):
    args = ["plan", str(EXAMPLE / "goal.json"), "--fleet", str(EXAMPLE / "fleet.yaml"), "--out", str(tmp_path / "o")]
    proc = skyfuse(*args, "--start", "2026-06-12T13:10:00+02:00")
    assert proc.returncode == 0, proc.stderr
    assert "mission start 2026-06-12T13:10:00+02:00" in proc.stdout
    proc = skyfuse(*args, "--start", "2026-06-12T13:10:00")
    assert proc.returncode == 1 and "--start needs a timezone" in proc.stderr
