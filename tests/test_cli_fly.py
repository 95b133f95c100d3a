"""`skyfuse fly LEAF --mavlink ... --sensor ... --out DIR` against `skyfuse sitl` (both real processes)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from mavlink_peers import free_udp_port, log_tail, peer_process, sitl_command, skyfuse, wait_until

HOME = "58.5,15.0,100"


def leaf(path=((15.0003, 58.5002, 25.0), (15.0015, 58.5002, 25.0)), kind="scan-map-single") -> dict:
    region = {
        "type": "Polygon",
        "coordinates": [
            [
                [15.0, 58.5],
                [15.002, 58.5],
                [15.002, 58.5005],
                [15.0, 58.5005],
                [15.0, 58.5],
            ]
        ],
    }
    return {
        "kind": kind,
        "name": "strip",
        "params": {
            "region": region,
            "sensor": "lidar",
            "speed_mps": 8.0,
            "path": [{"lon": a, "lat": b, "alt": h} for a, b, h in path],
        },
    }


def run_fly(args, timeout=90):
    import subprocess

    return subprocess.run(
        [skyfuse(), "fly", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_fly_captures_a_leaf_from_skyfuse_sitl_and_writes_clouds_and_poses(tmp_path):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    port = free_udp_port()
    out = tmp_path / "out"
    sitl = sitl_command(port, HOME)
    log = tmp_path / "sitl.log"
    with peer_process(sitl, log):
        done = run_fly(
            [
                leaf_file,
                "--mavlink",
                f"udpin:127.0.0.1:{port}",
                "--sensor",
                "lidar",
                "--out",
                out,
                "--timeout",
                "60",
            ]
        )
        # --on-complete rtl by default: the vehicle returns and lands instead of hovering at the last waypoint
        landed = wait_until(lambda: "landed" in log.read_text().split("mode RTL")[-1], 30.0, 0.2)
    assert done.returncode == 0, done.stderr + log_tail(log)
    events = log.read_text()
    assert "mode RTL" in events and events.index("mode RTL") > events.rindex("mission item"), events  # after the last
    assert landed, log_tail(log)
    assert "items" in done.stderr and "points" in done.stderr  # the progress line
    summary = json.loads((out / "flight.json").read_text())
    assert summary["items_reached"] == summary["items_total"] and summary["crs"] == "EPSG:32633"
    assert summary["on_complete"] == {"action": "rtl", "result": "accepted"}
    chunks = sorted(out.glob("chunk_*.laz"))
    assert len(chunks) == summary["chunks"] >= 3

    from mapping.io import read_cloud

    clouds = [read_cloud(p) for p in chunks]
    assert sum(len(c) for c in clouds) == summary["points"]
    assert all(c.crs.to_epsg() == 32633 and "time" in c.attributes for c in clouds)
    poses = np.loadtxt(out / "poses.csv", delimiter=",")
    assert poses.shape[1] == 8 and np.all(np.diff(poses[:, 0]) > 0)
    t = np.concatenate([c.attributes["time"] for c in clouds])
    assert poses[0, 0] <= t.min() and t.max() <= poses[-1, 0]  # the poses file covers every return
    assert not list(tmp_path.glob(".out.*")), "the staging directory was left behind"


def test_sigterm_aborts_the_flight_to_rtl_like_ctrl_c_and_writes_nothing(tmp_path):
    """What docker and systemd send: the vehicle is told to come home, exit 143, no output."""
    import signal
    import subprocess

    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    port = free_udp_port()
    out = tmp_path / "out"
    log = tmp_path / "sitl.log"
    with peer_process(sitl_command(port, HOME), log):
        fly = subprocess.Popen(
            [skyfuse(), "fly", leaf_file, "--mavlink", f"udpin:127.0.0.1:{port}", "--out", out, "--timeout", "60"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert wait_until(lambda: "armed" in log.read_text(), 30.0, 0.1), log_tail(log)
            fly.send_signal(signal.SIGTERM)
            _, stderr = fly.communicate(timeout=30)
        finally:
            fly.kill()
        rtl = wait_until(lambda: "mode RTL" in log.read_text().split("armed", 1)[-1], 15.0, 0.1)
    assert fly.returncode == 128 + signal.SIGTERM, stderr
    assert "stopped by SIGTERM" in stderr and "aborted (RTL)" in stderr and "Traceback" not in stderr, stderr
    assert rtl, log_tail(log)
    assert not out.exists() and not list(tmp_path.glob(".*staging*")), "a stopped flight left output behind"


@pytest.mark.parametrize(
    "content, reason",
    [
        ('{"kind": "scan-map-single", ', "not valid JSON"),
        (json.dumps(leaf(path=())), "empty path"),
        (json.dumps({"kind": "seq", "children": []}), "not a scan-map-single leaf"),
    ],
)
def test_a_malformed_leaf_exits_1_with_one_clear_line_and_writes_nothing(tmp_path, content, reason):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(content)
    out = tmp_path / "out"
    done = run_fly(
        [leaf_file, "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--out", out],
        timeout=30,
    )
    assert done.returncode == 1
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and reason in lines[0], done.stderr
    assert "Traceback" not in done.stderr and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["leaf.json"]


@pytest.mark.parametrize(
    "connection, reason",
    [
        ("udpin:127.0.0.1", "no port"),
        ("bogus:127.0.0.1:14550", "unknown scheme"),
        ("udpin:127.0.0.1:99999", "port"),
    ],
)
def test_a_bad_connection_string_exits_1_with_one_clear_line_and_writes_nothing(tmp_path, connection, reason):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    out = tmp_path / "out"
    done = run_fly([leaf_file, "--mavlink", connection, "--out", out], timeout=30)
    assert done.returncode == 1
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and reason in lines[0], done.stderr
    assert not out.exists()


def test_no_vehicle_on_the_link_exits_1_naming_the_link_and_writes_nothing(tmp_path):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    out = tmp_path / "out"
    done = run_fly(
        [
            leaf_file,
            "--mavlink",
            f"udpin:127.0.0.1:{free_udp_port()}",
            "--out",
            out,
            "--heartbeat-timeout",
            "1",
        ],
        timeout=30,
    )
    assert done.returncode == 1 and "no vehicle HEARTBEAT" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["leaf.json"]


def test_an_unknown_sensor_is_bad_usage(tmp_path):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    done = run_fly([leaf_file, "--sensor", "sonar", "--out", tmp_path / "out"], timeout=30)
    message = " ".join(done.stderr.replace("│", " ").split())  # typer's usage box, its lines joined
    assert (
        done.returncode == 2
        and "'--sensor'" in message
        and "'sonar' is not one of 'lidar', 'camera', 'radar'" in message
    )


def test_an_unknown_pose_source_is_bad_usage(tmp_path):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    done = run_fly([leaf_file, "--pose-source", "compass", "--out", tmp_path / "out"], timeout=30)
    message = " ".join(done.stderr.replace("│", " ").split())  # typer's usage box, its lines joined
    assert (
        done.returncode == 2
        and "'--pose-source'" in message
        and "'compass' is not one of 'autopilot', 'ins'" in message
    )


def test_fly_with_pose_source_ins_names_the_raw_messages_a_vehicle_does_not_send(tmp_path):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    port = free_udp_port()
    sitl = sitl_command(port, HOME, "--no-raw-sensors")
    with peer_process(sitl, tmp_path / "sitl.log"):
        done = run_fly([leaf_file, "--mavlink", f"udpin:127.0.0.1:{port}", "--pose-source", "ins",
                        "--out", tmp_path / "out", "--timeout", "60"])  # fmt: skip
    assert done.returncode == 1, done.stderr
    assert "HIGHRES_IMU" in done.stderr and "GPS_RAW_INT" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


def test_an_unknown_on_complete_action_is_refused_by_name_and_writes_nothing(tmp_path):
    leaf_file = tmp_path / "leaf.json"
    leaf_file.write_text(json.dumps(leaf()))
    done = run_fly([leaf_file, "--on-complete", "orbit", "--out", tmp_path / "out"], timeout=30)
    assert done.returncode == 2 and "--on-complete" in done.stderr and "'orbit' is not one of" in done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "out").exists()


def test_the_help_example_starts_the_vehicle_where_the_leaf_starts():
    import os
    import re
    import subprocess

    import yaml

    fleet = yaml.safe_load((Path(__file__).parents[1] / "examples/motala/fleet.yaml").read_text())
    start = next(a["start"] for a in fleet["agents"] if a["id"] == "rmax0")
    shown = subprocess.run([skyfuse(), "fly", "--help"], capture_output=True, text=True, timeout=30, check=False,
                           env={**os.environ, "COLUMNS": "200"}).stdout  # fmt: skip
    sitl = next(line for line in shown.splitlines() if "skyfuse sitl" in line)
    home = re.search(r"--home ([-0-9.]+),([-0-9.]+),", sitl)
    assert home is not None, sitl  # without --home the vehicle starts at the default home, kilometres away
    assert (float(home[1]), float(home[2])) == (start["lat"], start["lon"])
