"""The topology of a deployment (issue 12): every process of a mission as its own OS process on loopback.

`skyfuse serve all` (router, operator, delegation, registration, maps), two
`skyfuse sitl` vehicles, two `skyfuse agent`s flying them, `skyfuse submit
--wait` and a robot's `skyfuse map follow`. One vehicle has RTK-grade
positioning, the map's one absolute anchor; the other flies with a known GNSS
bias, which the registration service must find (its correction within 0.2 m
of the bias) and take out of the map the robot receives.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import yaml
from mavlink_peers import free_udp_port, log_tail, peer_process, sitl_command, skyfuse, wait_until

from services.bus.session import BusConfig, Mode, open_session
from tests.bus_peers import free_endpoint

pytestmark = pytest.mark.slow

HOME_ALT_M = 100.0  # one home altitude for the mission's vehicles: the simulated world's ground is at it
BIAS_NED_M = (1.6, -1.2, 0.0)  # rmax1's GNSS bias (north, east, down)
# The region: about 160 m × 110 m (1.8 ha) south-east of the two starts.
REGION = [[15.0000, 58.5000], [15.0027, 58.5000], [15.0027, 58.5010], [15.0000, 58.5010], [15.0000, 58.5000]]
STARTS = {"rmax0": (14.9996, 58.4998), "rmax1": (15.0031, 58.4998)}
LIDAR = {"type": "lidar", "name": "SICK LMS511", "fov_deg": 190, "range_m": 80, "reference_range_m": 40, "rate_hz": 25}


def _fleet() -> dict:
    return {
        "agents": [
            {
                "id": agent,
                "platform": "rotary-wing",
                "sensors": [LIDAR],
                "cruise_speed_mps": 8,
                "endurance_s": 3600,
                "min_altitude_m": 10,
                "max_altitude_m": 120,
                "survey_altitude_m": 30,
                "start": {"lon": lon, "lat": lat},
                "positioning": "rtk" if agent == "rmax0" else "gnss",
            }
            for agent, (lon, lat) in STARTS.items()
        ]
    }


def _goal() -> dict:
    return {
        "kind": "goal",
        "name": "map-field",
        "params": {"goal": "map-region", "region": {"type": "Polygon", "coordinates": [REGION]}, "overlap": 0.2},
        "constraints": [{"type": "altitude", "min_m": 20, "max_m": 60}],
    }


def _errors(bias_ned_m) -> dict:
    """RTK-grade positioning, with `bias_ned_m` on top: a few centimetres of noise and wander."""
    return {
        "errors": {
            "gnss_bias_m": list(bias_ned_m),
            "gnss_noise_m": 0.02,
            "gnss_noise_vertical_m": 0.03,
            "gnss_walk_m": 0.01,
            "attitude_noise_rad": 0.0005,
            "position_noise_m": 0.01,
        }
    }


def test_a_mission_flies_over_zenoh_and_mavlink_and_the_robot_gets_the_registered_map(tmp_path):
    exe = skyfuse()
    endpoint = free_endpoint()
    bus = ["-e", endpoint]
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump(_fleet()))
    goal = tmp_path / "goal.json"
    goal.write_text(json.dumps(_goal()))
    maps = tmp_path / "robot"
    logs = tmp_path / "logs"
    env = {"PYTHONUNBUFFERED": "1"}

    serve = [exe, "serve", "all", "--store", str(tmp_path / "m.db"), "-l", endpoint]
    with ExitStack() as running:  # every process is stopped on every way out, the failing ones too
        running.enter_context(peer_process(serve, logs / "serve.log", env=env))
        assert wait_until(lambda: "serving" in log_tail(logs / "serve.log"), 30), log_tail(logs / "serve.log")
        for agent, bias in (("rmax0", (0.0, 0.0, 0.0)), ("rmax1", BIAS_NED_M)):
            port = free_udp_port()
            lon, lat = STARTS[agent]
            sitl_config = tmp_path / f"{agent}-sitl.yaml"
            sitl_config.write_text(yaml.safe_dump(_errors(bias)))
            sitl = sitl_command(port, f"{lat},{lon},{HOME_ALT_M}", "-c", str(sitl_config), speedup=20)
            running.enter_context(peer_process(sitl, logs / f"{agent}-sitl.log", env=env))
            agent_cmd = [exe, "agent", "--fleet", str(fleet), "--id", agent, "--mavlink", f"udpin:127.0.0.1:{port}"]
            running.enter_context(peer_process([*agent_cmd, *bus], logs / f"{agent}.log", env=env))
        for agent in STARTS:
            log = logs / f"{agent}.log"
            assert wait_until(lambda log=log: "ready" in log_tail(log), 60), log_tail(log)
        mission = _fly_and_follow(exe, bus, goal, maps, logs, env)
        corrections = _corrections(endpoint, mission)

    versions = sorted(maps.glob("v*"))
    numbers = [json.loads((v / "version.json").read_text())["map_version"] for v in versions]
    assert len(numbers) >= 2 and numbers == sorted(set(numbers)), numbers
    last = json.loads((versions[-1] / "version.json").read_text())
    assert last["final"] is True, last
    assert (versions[-1] / "dem.tif").stat().st_size > 0 and (versions[-1] / "cloud.laz").stat().st_size > 0
    _assert_the_dem_covers_the_region(versions[-1] / "dem.tif")
    _assert_the_bias_was_found(corrections)


def _fly_and_follow(exe, bus, goal, maps, logs, env) -> str:
    submit = subprocess.Popen(
        [exe, "submit", str(goal), "--wait", "--timeout", "240", *bus],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **env},
    )
    try:
        first = submit.stdout.readline().split()
        if first[:1] != ["mission"]:
            submit.kill()
            pytest.fail(f"submit said {first}: {submit.communicate()[1]}")
        mission = first[1]
        follow_cmd = [exe, "map", "follow", mission, "--out", str(maps), "--timeout", "300", *bus]
        with peer_process(follow_cmd, logs / "follow.log", env=env) as follow:
            out, err = submit.communicate(timeout=300)
            assert submit.returncode == 0, f"{out}\n{err}\n{log_tail(logs / 'serve.log')}"
            assert wait_until(lambda: follow.poll() is not None, 120), log_tail(logs / "follow.log")
            assert follow.returncode == 0, log_tail(logs / "follow.log")
    finally:
        if submit.poll() is None:
            submit.kill()
            submit.communicate()
    return mission


def _corrections(endpoint: str, mission: str, settle_s: float = 6.0, timeout_s: float = 60.0) -> dict:
    """The registration service's corrections of the mission once they settle: registration may still refine an
    agent after the map's final version (it refines when the overlap has grown), so wait until none came for
    `settle_s`."""
    import time

    from services.registration_service import CORRECTIONS

    got = []
    with open_session(BusConfig(mode=Mode.client, connect=[endpoint])) as client:
        client.subscribe_latest(client.keys.corrections(mission), CORRECTIONS.decode, lambda _, m: got.append(m))
        assert wait_until(lambda: got, 10), "no corrections message"
        deadline = time.monotonic() + timeout_s
        heard = len(got)
        while time.monotonic() < deadline:
            time.sleep(settle_s)
            if len(got) == heard:
                break
            heard = len(got)
    return got[-1].model_dump(mode="json")


def _assert_the_dem_covers_the_region(dem_path: Path) -> None:
    import rasterio
    from pyproj import Transformer

    with rasterio.open(dem_path) as dem:
        elevation = dem.read(1, masked=True)
        to_map = Transformer.from_crs("EPSG:4326", dem.crs, always_xy=True)
        xs, ys = to_map.transform(*np.array(REGION[:-1]).T)
        rows, cols = rasterio.transform.rowcol(dem.transform, xs, ys)
        inside = elevation[min(rows) : max(rows), min(cols) : max(cols)]
    observed = 1.0 - np.ma.getmaskarray(inside).mean()
    assert inside.size > 0 and observed > 0.9, f"only {observed:.0%} of the region's cells are observed"


def _assert_the_bias_was_found(corrections: dict) -> None:
    # The correction undoes the bias: its translation is minus the bias, east-north-up.
    north, east, down = BIAS_NED_M
    correction = corrections["agents"]["rmax1"]
    error = np.subtract(correction["translation_m"], (-east, -north, down))
    assert correction["state"] == "registered" and np.linalg.norm(error) <= 0.2, (correction, error)
    assert corrections["agents"]["rmax0"]["state"] == "anchor", corrections


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
