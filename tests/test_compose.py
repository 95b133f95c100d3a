"""docker-compose.yml and deploy/: every command parses against the real CLI, every bus process is a client of the
router, every image is built or pinned, the router's config (zenoh's own parser) keeps the maps in a storage,
every file a command names exists in the image, and no two containers share a volume.

Docker is not on the test machines, so the containers are not run here; the deployment itself is
`tests/test_deployment.py`, the same processes on loopback. What the router's storage adds, a map that
`skyfuse map get` still gets while the maps service is away, is run here against a stand-in for the storage.
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import shlex
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import typer
import yaml
import zenoh

from delegation.profiles import Fleet
from services.cli import app
from services.inputs import read_model

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES: dict[str, dict] = COMPOSE["services"]
ROUTER = "zenohd"
ROUTER_CONFIG = ROOT / "deploy" / "zenohd.json5"
ROUTER_ENDPOINT = "tcp/zenohd:7447"
DOCKERFILE = (ROOT / "Dockerfile").read_text()
DEMO_SETTINGS = "examples/motala/demo/"  # the settings `skyfuse demo` flies with (services.demo.config)
WAIT_S = 60.0  # a CLI process under the load of a shared 2-core machine


def _skyfuse_args(service: dict) -> list[str]:
    command = service["command"]
    if command[:2] == ["sh", "-c"]:  # a shell line around one skyfuse command, for an environment variable
        command = shlex.split(command[2].replace('"$$MISSION"', "m1").removeprefix("exec "))
    assert command[0] == "skyfuse", command
    return command[1:]


SKYFUSE = {name: _skyfuse_args(s) for name, s in SERVICES.items() if name != ROUTER}


def _option(args: list[str], *flags: str) -> str | None:
    for flag in flags:
        if flag in args:
            return args[args.index(flag) + 1]
    return None


# the commands


@pytest.mark.parametrize("name", sorted(SKYFUSE))
def test_each_service_command_parses_with_the_cli(name):
    args = SKYFUSE[name]
    group = typer.main.get_command(app)
    context = group.make_context("skyfuse", list(args))
    path = []
    while hasattr(context.command, "resolve_command"):  # a group: down to the leaf command, which checks options
        # (typer's vendored click keeps the subcommand words in _protected_args)
        sub_name, sub, rest = context.command.resolve_command(context, [*context._protected_args, *context.args])
        path.append(sub_name)
        context = sub.make_context(sub_name, rest, parent=context)
    assert path == args[: len(path)] and not context.args, (path, context.args)


def _copied_into_the_image(relative: str) -> bool:
    top = relative.split("/")[0]
    return re.search(rf"^COPY {re.escape(top)} {re.escape(top)}$", DOCKERFILE, re.MULTILINE) is not None


def _settings_model(path: str):
    """The pydantic model the command reads a settings file of examples/motala/demo/ into (services.demo.config)."""
    from agents.agent import AgentConfig
    from agents.sitl.config import SitlConfig
    from services.maps_service import MapsServiceConfig
    from services.registration_service import RegistrationServiceConfig

    name = Path(path).name
    if name.startswith("agent-"):
        return AgentConfig
    if name.startswith("sitl-"):
        return SitlConfig
    return {"registration.yaml": RegistrationServiceConfig, "maps.yaml": MapsServiceConfig}[name]


@pytest.mark.parametrize("name", sorted(SKYFUSE))
def test_files_a_service_reads_exist_in_the_image_and_load(name):
    from services.common import load_config

    missing = []
    for arg in SKYFUSE[name]:
        if not arg.startswith(("examples/", "deploy/")):
            continue
        assert _copied_into_the_image(arg), f"{name}: {arg} is not copied into the image"
        if arg.startswith(DEMO_SETTINGS) and not (ROOT / arg).exists():
            missing.append(arg)
            continue
        assert (ROOT / arg).is_file(), (name, arg)
        if not arg.startswith(DEMO_SETTINGS):
            continue
        settings = load_config(_settings_model(arg), ROOT / arg)  # a file the command accepts, not only one there
        stem = Path(arg).stem
        if stem.startswith("agent-"):
            assert settings.sensor == stem.removeprefix("agent-"), (name, arg, settings.sensor)
        if stem.startswith("sitl-"):  # the LiDAR helicopter's GNSS is RTK-grade; the others fly 1-3 m off
            bias = float(np.linalg.norm(settings.errors.gnss_bias_m))
            assert bias <= 0.05 if stem == "sitl-rmax0" else 1.0 <= bias <= 3.0, (arg, bias)
    if missing:
        pytest.skip(f"{', '.join(missing)} come(s) with `skyfuse demo`, not in this checkout yet")


def test_every_bus_process_is_a_client_of_the_router_and_each_vehicle_talks_to_its_agent_only():
    for name, args in SKYFUSE.items():
        if args[0] == "sitl":
            continue
        assert _option(args, "-m", "--mode") == "client", name
        assert _option(args, "-e", "--connect") == ROUTER_ENDPOINT, name
        assert _option(args, "-l", "--listen") is None, name  # a client listens on nothing: all goes by the router
        assert ROUTER in SERVICES[name]["depends_on"], name
    for name, args in SKYFUSE.items():
        if args[0] == "sitl":
            agent = _option(args, "--mavlink").split(":")[1]
            assert agent == name.replace("sitl-", "agent-") and agent in SERVICES, (name, agent)
            assert _option(SKYFUSE[agent], "--mavlink") == "udpin:0.0.0.0:14550", agent
    router = SERVICES[ROUTER]
    assert router["command"] == ["-c", "/etc/zenoh/zenohd.json5"]
    assert "./deploy/zenohd.json5:/etc/zenoh/zenohd.json5:ro" in router["volumes"]


def test_every_image_is_built_or_pinned_and_the_router_is_the_python_packages_zenoh():
    for name, service in SERVICES.items():
        image = service.get("image")
        if "build" not in service:
            assert image and re.fullmatch(r"[\w./-]+:\d[\w.-]*", image), f"{name}: image {image!r} is not pinned"
        assert image is None or not image.endswith(":latest"), name
    assert SERVICES[ROUTER]["image"] == f"eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}"
    project = SERVICES["operator"]["image"]
    assert project == f"skyfuse:{tomllib.loads((ROOT / 'pyproject.toml').read_text())['project']['version']}"
    assert {s["image"] for n, s in SERVICES.items() if n != ROUTER} == {project}  # one Dockerfile, one image


def test_no_two_containers_share_a_volume_and_the_stores_are_the_operators_and_the_maps_services():
    owners: dict[str, list[str]] = {}
    for name, service in SERVICES.items():
        assert not set(service) & {"volumes_from", "network_mode", "ipc", "pid"}, name  # nothing shared beside
        for volume in service.get("volumes", []):
            owners.setdefault(volume.split(":")[0], []).append(name)
    assert {source: names for source, names in owners.items() if len(names) > 1} == {}
    assert owners["missions"] == ["operator"] and owners["maps"] == ["maps"]
    assert set(COMPOSE["volumes"]) == {"missions", "maps"}
    for role, volume in (("operator", "missions"), ("maps", "maps")):
        store = _option(SKYFUSE[role], "--store")
        mounted = [v.split(":")[1] for v in SERVICES[role]["volumes"] if v.startswith(f"{volume}:")]
        assert Path(store).parent == Path(mounted[0]), role  # the store is on the volume, not in the container


def test_three_vehicles_at_the_radar_fleets_starts_with_one_home_altitude_each_with_its_settings():
    fleet = read_model(ROOT / "examples/motala/fleet-radar.yaml", Fleet)
    airframes = {"rotary-wing": "rmax", "fixed-wing": "techpod", "multicopter": "quad"}
    sensors = {"rmax0": "lidar", "fw0": "camera", "radar0": "radar"}
    altitudes, sysids = set(), set()
    for profile in fleet.agents:
        agent, sitl = SKYFUSE[f"agent-{profile.id}"], SKYFUSE[f"sitl-{profile.id}"]
        assert _option(agent, "--fleet") == "examples/motala/fleet-radar.yaml" and _option(agent, "--id") == profile.id
        assert _option(agent, "-c", "--config") == f"{DEMO_SETTINGS}agent-{sensors[profile.id]}.yaml"
        assert profile.sensors[0].type == sensors[profile.id]
        lat, lon, alt = (float(v) for v in _option(sitl, "--home").split(","))
        assert (lat, lon) == (profile.start.lat, profile.start.lon), profile.id
        assert _option(sitl, "--platform") == airframes[profile.platform], profile.id
        assert _option(sitl, "-c", "--config") == f"{DEMO_SETTINGS}sitl-{profile.id}.yaml", profile.id
        altitudes.add(alt)
        sysids.add(_option(sitl, "--sysid"))
    assert len(fleet.agents) == 3 and len(altitudes) == 1 and len(sysids) == 3
    assert sum(args[0] == "sitl" for args in SKYFUSE.values()) == 3


def test_the_dockerfile_installs_the_project_without_its_test_extra_and_runs_as_another_user():
    assert re.search(r"^FROM python:3\.11-slim-\w+$", DOCKERFILE, re.MULTILINE)  # pyproject: requires-python >= 3.11
    assert re.search(r"pip install --no-cache-dir \.( |$)", DOCKERFILE, re.MULTILINE)  # `.`, not `.[test]`
    assert "libusb-1.0-0" in DOCKERFILE  # open3d's libOpen3D links it
    user = re.findall(r"^USER (\S+)$", DOCKERFILE, re.MULTILINE)
    assert user and user[-1] not in ("root", "0")
    for package in ("tst", "delegation", "agents", "mapping", "registration", "services"):  # pyproject's packages
        assert _copied_into_the_image(package), package


# the router's config


@pytest.mark.parametrize("path", sorted((ROOT / "deploy").glob("*.json5")), ids=lambda p: p.name)
def test_each_router_config_parses_listens_without_scouting_and_stores_the_maps(path):
    from services.bus.keys import Keys

    config = zenoh.Config.from_file(str(path))  # zenoh's parser: JSON5, and every core key checked by name
    value = lambda key: json.loads(config.get_json(key))
    assert value("mode") == "router"
    assert value("listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert value("scouting/multicast/enabled") is False
    assert value("timestamping/enabled")["router"] is True  # a storage keeps samples by their timestamps
    manager = value("plugins/storage_manager")
    assert manager["__required__"] is True
    [storage] = manager["storages"].values()
    assert storage == {"key_expr": "skyfuse/maps/**", "volume": "memory"}
    stored = zenoh.KeyExpr(storage["key_expr"])
    for layer in ("cloud", "dem"):
        assert stored.includes(zenoh.KeyExpr(Keys().map("m1", layer)))
    assert not stored.intersects(zenoh.KeyExpr(Keys().cloud("m1", "rmax0", 0)))  # only the maps: chunks pass by


# the storage: a map version outlives the maps service


@contextmanager
def _storage_stand_in(bus, key_expr: str) -> Iterator[dict]:
    """What the router's memory storage does (zenoh-plugin-storage-manager): a subscriber on `key_expr` keeps
    each key's latest sample; a queryable replies it as it came (payload, encoding, timestamp) on its key."""
    latest: dict[str, tuple[bytes, zenoh.Encoding, object]] = {}
    lock = threading.Lock()

    def keep(sample: zenoh.Sample) -> None:
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                latest[str(sample.key_expr)] = (sample.payload.to_bytes(), sample.encoding, sample.timestamp)
            else:
                latest.pop(str(sample.key_expr), None)

    def reply(query: zenoh.Query) -> None:
        with query:
            with lock:
                matching = [(key, kept) for key, kept in latest.items() if query.key_expr.intersects(key)]
            for key, (payload, encoding, timestamp) in matching:
                query.reply(key, payload, encoding=encoding, timestamp=timestamp)

    declared = [bus.session.declare_subscriber(key_expr, keep), bus.session.declare_queryable(key_expr, reply)]
    try:
        yield latest
    finally:
        for entity in reversed(declared):
            entity.undeclare()


def test_map_get_is_answered_by_the_routers_storage_while_the_maps_service_is_away(tmp_path):
    import pyproj
    import rasterio

    from mapping.cloud import PointCloud
    from services.bus.codec import Raster
    from services.bus.session import BusConfig, Mode, open_session
    from services.map_versions import MapVersion, MapVersionMeta
    from services.maps_service import _encoded  # the layers exactly as the maps service publishes them
    from tests.bus_peers import CLI_ENV, router_session

    crs = pyproj.CRS.from_epsg(32633)
    rows, cols, px, west, north = 6, 8, 2.0, 500_000.0, 6_480_012.0
    elevation = np.arange(rows * cols, dtype=np.float32).reshape(rows, cols) + 100
    bands = {"elevation": elevation, "variance": np.full_like(elevation, 0.01), "traversability": elevation / 200}
    rng = np.random.default_rng(3)
    xyz = np.column_stack([west + rng.uniform(0, 16, 400), north - rng.uniform(0, 12, 400), rng.normal(100, 1, 400)])
    meta = MapVersionMeta(mission="m-kept", map_version=7, final=True, points=400)
    version = MapVersion(meta, PointCloud(xyz, crs), Raster(bands, (west, px, 0.0, north, 0.0, -px), crs))
    box = (500_003.0, 6_480_003.0, 500_009.0, 6_480_009.0)
    storages = json.loads(zenoh.Config.from_file(str(ROUTER_CONFIG)).get_json("plugins/storage_manager/storages"))
    [key_expr] = [storage["key_expr"] for storage in storages.values()]

    with router_session() as router, _storage_stand_in(router, key_expr) as kept:
        client = BusConfig(mode=Mode.client, connect=[router.endpoint])
        with open_session(client) as maps:  # the maps service: its two latest publishers, then it goes away
            for layer in ("cloud", "dem"):
                encoded = _encoded(version, layer)
                maps.latest_publisher(maps.keys.map(meta.mission, layer), encoded.encoding).put(encoded.payload)
            deadline = time.monotonic() + WAIT_S
            while len(kept) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
        assert sorted(kept) == ["skyfuse/maps/m-kept/cloud", "skyfuse/maps/m-kept/dem"]
        assert all(timestamp is not None for *_, timestamp in kept.values())  # the router stamped them
        asked = subprocess.run(
            [sys.executable, "-m", "services.cli", "map", "get", "m-kept", "--out", str(tmp_path),
             "--bbox", ",".join(map(str, box)), "-m", "client", "-e", router.endpoint],
            capture_output=True, text=True, env=CLI_ENV, cwd=ROOT, timeout=WAIT_S,
        )  # fmt: skip
    assert asked.returncode == 0, asked.stderr
    assert "map version 7 (final)" in asked.stdout, asked.stdout
    # The storage holds the whole version; the client crops it to --bbox, as the maps service would have.
    expected = version.cropped(box)
    written = json.loads((tmp_path / "v0007" / "version.json").read_text())
    assert (written["points"], written["dem_shape"]) == (len(expected.cloud), list(expected.dem.shape))
    crop_west, _, _, crop_north, _, _ = expected.dem.geotransform
    with rasterio.open(tmp_path / "v0007" / "dem.tif") as tif:
        np.testing.assert_array_equal(tif.read(1), expected.dem.bands["elevation"])
        assert tuple(tif.transform)[:6] == (px, 0.0, crop_west, 0.0, -px, crop_north)
    assert 0 < written["points"] < 400 and expected.dem.shape[0] < rows and expected.dem.shape[1] < cols
