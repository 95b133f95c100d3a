"""The maps' pure pieces (the version and finality rule, the bbox crops, the files a robot gets) and the
MapsService in-process: a slow build drops no chunk, and with a store the numbering survives a restart."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyproj
import pytest

from mapping.cloud import PointCloud
from registration.fusion import FusionConfig, fuse
from services.bus.chunks import ChunkMeta, encode_chunk
from services.bus.codec import PayloadError, Raster
from services.bus.session import BusConfig, Mode, open_session
from services.inputs import read_tst
from services.map_files import write_map_version
from services.map_versions import (
    MapVersion,
    MapVersionMeta,
    crop_cloud,
    crop_raster,
    decode_dem_layer,
    is_final,
    paired_version,
    parse_bbox,
    publish_due,
)
from services.maps_service import MapsService, MapsServiceConfig
from services.store import MissionStore
from tests.bus_peers import router_session

CRS = pyproj.CRS.from_epsg(32633)
GOAL = Path(__file__).resolve().parents[1] / "examples" / "motala" / "goal.json"
WAIT_S = 30.0


def _raster(rows: int = 4, cols: int = 5, west: float = 500_000.0, north: float = 6_480_020.0, px: float = 2.0):
    elevation = np.arange(rows * cols, dtype=np.float32).reshape(rows, cols) + 100
    bands = {"elevation": elevation, "variance": np.full_like(elevation, 0.01), "traversability": elevation / 200}
    return Raster(bands, (west, px, 0.0, north, 0.0, -px), CRS)


# the version and finality rule


def test_a_version_is_final_once_done_and_every_leaf_agents_last_chunk_came():
    agents = frozenset({"a", "b"})
    assert not is_final(False, agents, agents, 0.0, 10.0)  # all chunks in, but not done
    assert not is_final(True, agents, frozenset({"a"}), 1.0, 10.0)  # done, b's last chunk missing
    assert is_final(True, agents, agents, 0.0, 10.0)
    assert is_final(True, agents, frozenset({"a"}), 10.0, 10.0)  # b's last chunk lost: 10 s quiet end the wait
    assert not is_final(True, frozenset(), frozenset({"a"}), 1.0, 10.0)  # no plan heard: only the grace
    assert is_final(True, frozenset(), frozenset(), 10.0, 10.0)
    # registration still holds b's chunks (pending): quiet as it is while it registers, the grace does not end it
    assert not is_final(True, agents, frozenset({"a"}), 100.0, 10.0, pending=frozenset({"b"}))


def test_a_version_is_due_after_the_interval_with_new_points_or_at_once_when_final():
    assert publish_due(0.0, None, 2.0, True, False)  # the first points: at once
    assert not publish_due(1.0, 0.0, 2.0, True, False)
    assert publish_due(2.0, 0.0, 2.0, True, False)
    assert not publish_due(9.0, 0.0, 2.0, False, False)  # nothing new
    assert publish_due(0.5, 0.0, 2.0, False, True)  # the final one does not wait


# crops and queries


def test_parse_bbox_takes_four_ordered_numbers_and_says_what_is_wrong():
    assert parse_bbox("1,2,3.5,4") == (1.0, 2.0, 3.5, 4.0)
    for text, problem in (("1,2,3", "four numbers"), ("1,2,x,4", "all numbers"), ("3,2,1,4", "xmin < xmax")):
        with pytest.raises(ValueError, match=problem):
            parse_bbox(text)


def test_a_cloud_crop_keeps_exactly_the_points_inside_the_box():
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 100, 5000), rng.uniform(0, 50, 5000), rng.normal(0, 1, 5000)])
    cloud = PointCloud(xyz + [500_000, 6_480_000, 0], CRS, None, {"intensity": rng.random(5000).astype(np.float32)})
    box = (500_010.0, 6_480_005.0, 500_030.0, 6_480_025.0)
    cropped = crop_cloud(cloud, box)
    inside = (xyz[:, 0] >= 10) & (xyz[:, 0] <= 30) & (xyz[:, 1] >= 5) & (xyz[:, 1] <= 25)
    assert len(cropped) == inside.sum() > 0
    np.testing.assert_array_equal(cropped.attributes["intensity"], cloud.attributes["intensity"][inside])


def test_a_raster_crop_keeps_the_cells_the_box_touches_on_the_same_grid():
    raster = _raster()  # x 500000..500010, y 6480012..6480020, 2 m cells
    cropped = crop_raster(raster, (500_003.0, 6_480_013.0, 500_005.0, 6_480_015.0))
    assert cropped.shape == (2, 2)
    assert cropped.geotransform == (500_002.0, 2.0, 0.0, 6_480_016.0, 0.0, -2.0)
    np.testing.assert_array_equal(cropped.bands["elevation"], raster.bands["elevation"][2:4, 1:3])
    assert crop_raster(raster, (0.0, 0.0, 10.0, 10.0)) is None
    whole = crop_raster(raster, (499_000.0, 6_479_000.0, 501_000.0, 6_481_000.0))
    assert whole.shape == raster.shape and whole.geotransform == raster.geotransform


def test_a_cropped_version_that_misses_the_map_is_a_payload_error_naming_the_mission():
    meta = MapVersionMeta(mission="m-7", map_version=3, points=0)
    version = MapVersion(meta, PointCloud(np.zeros((0, 3)), CRS), _raster())
    with pytest.raises(PayloadError, match="the bbox misses the map of mission m-7"):
        version.cropped((0.0, 0.0, 1.0, 1.0))


def test_layers_of_different_versions_do_not_pair():
    cloud = PointCloud(np.zeros((1, 3)), CRS)
    one, two = (MapVersionMeta(mission="m", map_version=n, points=1) for n in (1, 2))
    assert paired_version((one, cloud), (one, _raster())).meta == one
    with pytest.raises(PayloadError, match="version 1 of m, the dem version 2"):
        paired_version((one, cloud), (two, _raster()))


# the files


def test_a_version_is_written_whole_and_its_dem_tif_holds_the_bands_as_sent(tmp_path):
    import rasterio

    from mapping.io import read_cloud

    xyz = np.column_stack([np.linspace(500_000, 500_009, 50), np.linspace(6_480_012, 6_480_019, 50), np.ones(50)])
    version = MapVersion(
        MapVersionMeta(mission="m", map_version=12, final=True, points=50), PointCloud(xyz, CRS), _raster()
    )
    folder = write_map_version(tmp_path, version)
    assert folder == tmp_path / "v0012"
    assert sorted(p.name for p in folder.iterdir()) == ["cloud.laz", "dem.tif", "version.json"]
    with rasterio.open(folder / "dem.tif") as tif:
        assert [tif.descriptions[i] for i in range(tif.count)] == ["elevation", "variance", "traversability"]
        assert tuple(tif.transform)[:6] == (2.0, 0.0, 500_000.0, 0.0, -2.0, 6_480_020.0)
        assert tif.crs.to_epsg() == 32633
        for index, name in enumerate(("elevation", "variance", "traversability"), start=1):
            np.testing.assert_allclose(tif.read(index), version.dem.bands[name], rtol=1e-6)
    np.testing.assert_allclose(read_cloud(folder / "cloud.laz").world_xyz, xyz, atol=1e-3)
    info = json.loads((folder / "version.json").read_text())
    assert info["map_version"] == 12 and info["final"] is True and info["mission"] == "m"


def test_a_version_that_cannot_be_written_leaves_nothing(tmp_path, monkeypatch):
    import services.map_files as map_files

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("mapping.io.write_cloud", broken)
    version = MapVersion(
        MapVersionMeta(mission="m", map_version=1, points=1), PointCloud(np.zeros((1, 3)) + 500_000, CRS), _raster()
    )
    with pytest.raises(OSError, match="disk full"):
        map_files.write_map_version(tmp_path / "out", version)
    assert not (tmp_path / "out").exists()


def test_map_get_refuses_a_malformed_bbox_before_joining_the_bus(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "map", "get", "m1", "--out", str(tmp_path), "--bbox", "1,2,3"],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
    )
    assert result.returncode == 2
    assert "--bbox '1,2,3': expected xmin,ymin,xmax,ymax (four numbers), got 3 values" in result.stderr


def test_map_follow_with_no_router_to_reach_says_so_and_writes_nothing(tmp_path):
    from tests.bus_peers import free_endpoint

    args = ["map", "follow", "m1", "--out", str(tmp_path / "o"), "--timeout", "2", "-e", free_endpoint()]
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=WAIT_S
    )
    assert result.returncode == 1, result.stderr
    assert "no router or peer reached within 2 s" in result.stderr
    assert not (tmp_path / "o").exists()


# the service in-process


def _lot(n: int = 8000, seed: int = 0) -> np.ndarray:
    from mapping.sim import ParkingLot

    xyz = ParkingLot().simulate(density_per_m2=8.0, seed=seed).xyz_m
    return xyz[np.random.default_rng(seed).permutation(len(xyz))[:n]] + [500_000, 6_480_000, 100]


def _send(bus, mission: str, agent: str, seq: int, xyz: np.ndarray, last: bool = False) -> None:
    meta = ChunkMeta(mission=mission, agent=agent, seq=seq, last=last)
    bus.put(bus.keys.registered(mission, agent, seq), encode_chunk(PointCloud(xyz, CRS), meta))


def _versions(bus, mission: str) -> list[MapVersionMeta]:
    got: list[MapVersionMeta] = []
    bus.subscribe_latest(bus.keys.map(mission, "dem"), decode_dem_layer, lambda key, v: got.append(v[0]))
    return got


def _until(condition, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_chunks_that_come_during_a_slow_build_are_all_fused_into_the_next_version(monkeypatch):
    import services.maps_service as maps_service

    real_build = maps_service.build_terrain
    building = threading.Event()

    def slow_build(cloud, config, **options):
        building.set()
        time.sleep(1.5)
        return real_build(cloud, config, **options)

    monkeypatch.setattr(maps_service, "build_terrain", slow_build)
    xyz = _lot()
    chunks = np.array_split(xyz, 12)
    config = MapsServiceConfig(publish_interval_s=0.2)
    with router_session() as router, open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus:
        with MapsService(bus, config) as service:
            versions = _versions(router, "slow")
            time.sleep(0.5)
            _send(router, "slow", "a", 0, chunks[0])
            assert building.wait(WAIT_S)
            for seq, chunk in enumerate(chunks[1:], start=1):  # all while the first build sleeps
                _send(router, "slow", "a", seq, chunk)
            expected = len(fuse([("a", PointCloud(xyz, CRS))], FusionConfig()))
            _until(lambda: service.latest("slow") is not None and service.latest("slow").meta.points == expected)
            _until(lambda: versions and versions[-1].points == expected)
    assert [v.map_version for v in versions] == sorted({v.map_version for v in versions})
    assert len(versions) == 2  # the first chunk's, then everything that came during its build


def test_with_a_store_versions_are_recorded_and_numbering_continues_after_a_restart(tmp_path):
    config = MapsServiceConfig(publish_interval_s=0.2)
    xyz = _lot()
    with router_session() as router:
        with MissionStore(tmp_path / "missions.db") as store:
            store.add_mission(read_tst(GOAL), mission_id="m-store")
        for run in range(2):
            with (
                MissionStore(tmp_path / "missions.db") as store,
                open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus,
                MapsService(bus, config, store) as service,
            ):
                time.sleep(0.5)
                _send(router, "m-store", "a", run, xyz[run::2])
                _until(lambda: service.latest("m-store") is not None)  # recorded in the store before it is out
                latest = service.latest("m-store").meta.map_version
                stored = store.map_versions("m-store")
        assert latest == 2  # the second run went on from the first's version 1
        assert [(v.layer, v.version) for v in stored] == [("cloud", 1), ("cloud", 2), ("dem", 1), ("dem", 2)]
        for record in stored:
            assert (store.maps_dir / record.file).is_file()
        assert stored[0].file == "m-store/v0001/cloud.laz" and stored[2].count > 0


def test_map_get_with_no_maps_service_on_the_bus_says_so_and_writes_nothing(tmp_path):
    with router_session() as router:
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.cli",
                "map",
                "get",
                "m1",
                "--out",
                str(tmp_path / "o"),
                "-e",
                router.endpoint,
            ],
            capture_output=True,
            text=True,
            timeout=WAIT_S,
        )
    assert result.returncode == 1, result.stderr
    assert "no maps service answered on skyfuse/maps/m1/cloud" in result.stderr
    assert not (tmp_path / "o").exists()


def test_a_maps_store_of_its_own_records_the_mission_from_its_plan(tmp_path):
    from services.bus.codec import JSON_ENCODING, encode_message
    from services.operator import PlanMessage
    from tst.serialization import to_data

    root = read_tst(GOAL)  # a goal file names no ids: each read makes new ones
    plan = PlanMessage(mission="m-own", plan_version=1, tst=to_data(root))
    config = MapsServiceConfig(publish_interval_s=0.2)
    with (
        router_session() as router,
        MissionStore(tmp_path / "maps.db") as store,
        open_session(BusConfig(mode=Mode.client, connect=[router.endpoint])) as bus,
        MapsService(bus, config, store) as service,
    ):
        router.latest_publisher(router.keys.plan("m-own"), JSON_ENCODING).put(encode_message(plan).payload)
        time.sleep(0.5)
        _send(router, "m-own", "a", 0, _lot())
        _until(lambda: service.latest("m-own") is not None)
        assert store.mission("m-own").goal.id == root.id
        assert [(v.layer, v.version) for v in store.map_versions("m-own")] == [("cloud", 1), ("dem", 1)]


def test_aligned_terrain_puts_every_versions_cells_on_one_lattice():
    from mapping.terrain.export import north_up_transform
    from mapping.terrain.pipeline import TerrainConfig, build_terrain

    xyz = _lot(20_000) + [0.37, 0.81, 0]  # a corner off the lattice
    config = TerrainConfig(resolution_m=0.5)
    for part in (xyz[xyz[:, 0] < 500_030.2], xyz):  # a growing map: half of it, then all
        result = build_terrain(PointCloud(part, CRS), config, aligned=True)
        west, _, _, north, _, _ = north_up_transform(result.dem, result.frame)
        assert west % 0.5 == 0.0 and north % 0.5 == 0.0, (west, north)
    unaligned = build_terrain(PointCloud(xyz, CRS), config)
    assert north_up_transform(unaligned.dem, unaligned.frame)[0] % 0.5 != 0.0
