"""Map versions for ROS 2 robots on rmw_zenoh (issue 13): keys, graph tokens, attachment and CDR as rmw_zenoh has them.

The formats are checked against ros2/rmw_zenoh's own sources and examples
(docs/design.md, rmw_zenoh_cpp/src/detail/liveliness_utils.cpp,
attachment_helpers.cpp), and the payloads are decoded with rosbags' CDR
deserialiser for ROS 2 Jazzy's types: a reader that is not ours. Real Zenoh
sessions on loopback; a late subscriber is an advanced subscriber querying
history, as rmw_zenoh's TRANSIENT_LOCAL subscriptions are.
"""

from __future__ import annotations

import re
import struct
import sys
import threading
import time

import numpy as np
import pyproj
import pytest
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_typestore

from mapping.cloud import PointCloud
from services.bus.codec import Raster
from services.bus.session import BusConfig, Mode, open_session
from services.map_versions import MAP_VERSIONS, MapVersion, MapVersionMeta, decode_dem_layer
from services.ros2.graph import Durability, Node, Qos, RosType, entity_gid, topic_key
from services.ros2.messages import OCCUPANCY_GRID, POINT_CLOUD2
from services.ros2.publisher import Ros2MapPublisher
from services.store import MissionState
from tests.bus_peers import CLI_ENV, ROOT, router_session, run_cli
from tests.mavlink_peers import log_tail, peer_process, stop_group, wait_until
from tests.test_maps_service import Mission, _lot_cloud, _strips

WAIT_S = 60.0  # generous on two shared cores; a hang still fails
TYPES = get_typestore(Stores.ROS2_JAZZY)
CRS = pyproj.CRS.from_epsg(32633)
STRING = RosType("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")

# The topic key as rmw_zenoh builds it: liveliness_utils.cpp, TopicInfo::TopicInfo (domain id, the name without its
# leading and trailing slash, the type, the hash), the type as type_support_common.cpp's _create_type_name spells it
# (`<pkg>::msg::` + `dds_::` + name + `_`) and the hash as rosidl_stringify_type_hash does (`RIHS01_` + 64 hex).
TOPIC_KEY = re.compile(
    r"(?P<domain>\d+)/(?P<topic>[^/]+(?:/[^/]+)*)/(?P<type>\w+::msg::dds_::\w+_)/(?P<hash>RIHS01_[0-9a-f]{64})"
)
ENTITY_KINDS = {"NN", "MP", "MS", "SS", "SC"}  # liveliness_utils.cpp, str_to_entity


def parse_token(key: str) -> dict:
    """A liveliness token's parts, checked as liveliness_utils.cpp's Entity::make(keyexpr) and keyexpr_to_qos do."""
    parts = key.split("/")
    assert len(parts) >= 9 and all(parts), key  # KEYEXPR_INDEX_MIN + 1, no empty part
    admin, domain, zid, nid, eid, kind, enclave, namespace, node = parts[:9]
    assert admin == "@ros2_lv" and kind in ENTITY_KINDS and domain.isdigit(), key
    token = {"domain": int(domain), "zid": zid, "nid": nid, "eid": eid, "kind": kind, "node": node.replace("%", "/")}
    token.update(enclave=enclave.replace("%", "/"), namespace=namespace.replace("%", "/"))
    if kind == "NN":
        assert len(parts) == 9, key
        return token
    assert len(parts) == 13, key  # KEYEXPR_INDEX_MAX + 1
    topic, type_name, type_hash, qos = parts[9:]
    fields = qos.split(":")
    assert len(fields) >= 6, qos
    history, deadline, lifespan, liveliness = (f.split(",") for f in fields[2:6])
    assert len(history) >= 2 and len(deadline) >= 2 and len(lifespan) >= 2 and len(liveliness) >= 3, qos
    for value in [fields[0], fields[1], *history, *deadline, *lifespan, *liveliness]:
        assert value == "" or value.isdigit(), qos  # empty: rmw_zenoh's default
    token.update(topic=topic.replace("%", "/"), type=type_name, hash=type_hash, qos=qos)
    token.update(durability=int(fields[1] or Durability.VOLATILE), depth=int(history[1] or 42))
    return token


def parse_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, gid): rmw_zenoh's positional attachment (docs/design.md, Publishers)."""
    assert len(raw) == 8 + 8 + 1 + 16, raw
    sequence, timestamp, gid_length = struct.unpack_from("<qqB", raw)
    assert gid_length == 16
    return sequence, timestamp, raw[17:]


# Names and hashes, against rmw_zenoh's published examples and rosbags' Jazzy types


def test_the_jazzy_type_hashes_are_rosbags_and_its_hash_of_string_is_rmw_zenohs():
    assert TYPES.hash_rihs01(STRING.name) == STRING.hash  # rmw_zenoh docs/design.md's chatter example
    for ros_type in (OCCUPANCY_GRID, POINT_CLOUD2):
        assert TYPES.hash_rihs01(ros_type.name) == ros_type.hash, ros_type.name
    assert OCCUPANCY_GRID.dds_name == "nav_msgs::msg::dds_::OccupancyGrid_"
    assert POINT_CLOUD2.dds_name == "sensor_msgs::msg::dds_::PointCloud2_"


def test_keys_and_tokens_spell_rmw_zenohs_own_examples():
    """docs/design.md's examples, from the demo_nodes_cpp talker and listener, character for character."""
    assert topic_key(0, "/robot1/chatter", STRING) == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING.hash}"
    listener = Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    talker = Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
    assert talker.publisher_token(10, "/chatter", STRING, Qos(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING.hash}/::,7:,:,:,,"
    )
    assert parse_token(talker.publisher_token(10, "/chatter", STRING, Qos(depth=7)))["depth"] == 7


# One version, by hand: its cells and points known


def _version(number: int, traversability: np.ndarray) -> MapVersion:
    """4 × 6 cells of 0.5 m whose north-west corner is at (500 010, 6 480 002) in UTM 33N, and three points."""
    zeros = np.zeros_like(traversability)
    bands = {"elevation": zeros, "variance": zeros, "traversability": traversability}
    dem = Raster(bands, (500_010.0, 0.5, 0.0, 6_480_002.0, 0.0, -0.5), CRS)
    xyz = np.array([[500_010.25, 6_480_001.75, 101.5], [500_012.75, 6_480_000.25, 99.0], [500_011.0, 6_480_001.0, 1e2]])
    cloud = PointCloud(xyz, CRS, attributes={"intensity": np.array([1.0, 2.0, 3.0])})
    meta = MapVersionMeta(mission="ros-1", map_version=number, points=len(cloud))
    return MapVersion(meta, cloud, dem)


def _traversability() -> np.ndarray:
    band = np.full((4, 6), 0.25, dtype=np.float32)
    band[0, 5] = 1.0  # the north-east cell: free
    band[3, 0] = 0.0  # the south-west cell: blocked
    band[1, 2] = np.nan  # unknown
    return band


class Received:
    """The samples a subscriber got, waited for with a timeout."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self._changed = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._changed:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), attachment))
            self._changed.notify_all()

    def wait(self, count: int, timeout_s: float = WAIT_S) -> list[tuple[str, bytes, bytes | None]]:
        with self._changed:
            if not self._changed.wait_for(lambda: len(self.samples) >= count, timeout_s):
                pytest.fail(f"{len(self.samples)} sample(s) within {timeout_s} s, expected {count}")
            return list(self.samples)


def _subscribe_as_transient_local(bus, key: str) -> Received:
    """What rmw_zenoh declares for a RELIABLE, TRANSIENT_LOCAL subscription (rmw_subscription_data.cpp, init)."""
    received = Received()
    bus._declare(  # through the Bus, so it is undeclared before its session closes
        zenoh.ext.declare_advanced_subscriber,
        bus.session,
        key,
        received,
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
        subscriber_detection=True,
    )
    return received


def _tokens(bus, domain: int) -> list[dict]:
    replies = bus.session.liveliness().get("@ros2_lv/**", timeout=5.0)
    tokens = [parse_token(str(reply.ok.key_expr)) for reply in replies if reply.ok is not None]
    return [t for t in tokens if t["domain"] == domain]


def _grid_cells(grid) -> np.ndarray:
    return np.asarray(grid.data, dtype=np.int8).reshape(grid.info.height, grid.info.width)


def test_a_late_ros_subscriber_gets_the_latest_version_as_an_occupancy_grid_and_a_cloud():
    with router_session() as bus, open_session(BusConfig(mode=Mode.client, connect=[bus.endpoint])) as serving:
        with Ros2MapPublisher(serving, domain_id=7) as ros:
            ros.publish(_version(1, _traversability()))  # before anyone subscribes: TRANSIENT_LOCAL keeps it
            keys = ros.keys()
            for topic, ros_type in (("/skyfuse/map", OCCUPANCY_GRID), ("/skyfuse/cloud", POINT_CLOUD2)):
                parsed = TOPIC_KEY.fullmatch(keys[topic])
                assert parsed is not None, keys[topic]
                assert parsed["domain"] == "7" and parsed["topic"] == topic[1:]
                assert (parsed["type"], parsed["hash"]) == (ros_type.dds_name, ros_type.hash)
            grids = _subscribe_as_transient_local(bus, keys["/skyfuse/map"])
            clouds = _subscribe_as_transient_local(bus, keys["/skyfuse/cloud"])
            (_, grid_bytes, grid_attachment), = grids.wait(1)  # fmt: skip
            (_, cloud_bytes, cloud_attachment), = clouds.wait(1)  # fmt: skip

            # The grid: south row first, so the raster's north-east cell is at high x and high y.
            assert grid_bytes[:4] == b"\x00\x01\x00\x00"  # CDR, little endian
            grid = TYPES.deserialize_cdr(grid_bytes, OCCUPANCY_GRID.name)
            assert TYPES.serialize_cdr(grid, OCCUPANCY_GRID.name) == grid_bytes  # no stray padding or bytes
            assert grid.header.frame_id == "map"
            info = grid.info
            assert (info.width, info.height, info.resolution) == (6, 4, 0.5)
            origin = info.origin
            assert (origin.position.x, origin.position.y, origin.position.z) == (10.0, 0.0, 0.0)  # 500 010 − 500 000
            assert (origin.orientation.x, origin.orientation.y, origin.orientation.z, origin.orientation.w) == (
                0.0, 0.0, 0.0, 1.0,
            )  # fmt: skip
            cells = _grid_cells(grid)
            assert cells[3, 5] == 0  # north-east, free: the last row, the last column
            assert cells[0, 0] == 100  # south-west, blocked
            assert cells[2, 2] == -1  # unknown
            assert cells[1, 1] == 75  # traversability 0.25
            assert (cells == -1).sum() == 1

            # The cloud: metres from the same origin, float32, with intensity.
            cloud = TYPES.deserialize_cdr(cloud_bytes, POINT_CLOUD2.name)
            assert TYPES.serialize_cdr(cloud, POINT_CLOUD2.name) == cloud_bytes
            assert cloud.header.frame_id == "map" and (cloud.height, cloud.width) == (1, 3)
            assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
                ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1),
            ]  # fmt: skip
            assert (cloud.point_step, cloud.row_step, cloud.is_bigendian, cloud.is_dense) == (16, 48, False, True)
            points = np.frombuffer(cloud.data, dtype="<f4").reshape(3, 4)
            expected = [[10.25, 1.75, 101.5, 1.0], [12.75, 0.25, 99.0, 2.0], [11.0, 1.0, 100.0, 3.0]]
            np.testing.assert_array_equal(points, np.array(expected, dtype=np.float32))

            # The graph: one node and its two publishers, as `ros2 topic list` would read them.
            tokens = _tokens(bus, 7)
            (node,) = [t for t in tokens if t["kind"] == "NN"]
            assert (node["node"], node["namespace"], node["enclave"], node["nid"], node["eid"]) == (
                "skyfuse_maps", "/", "/", "0", "0",
            )  # fmt: skip
            assert node["zid"] == str(serving.session.info.zid())
            publishers = {t["topic"]: t for t in tokens if t["kind"] == "MP"}
            assert set(publishers) == {"/skyfuse/map", "/skyfuse/cloud"}
            for topic, ros_type in (("/skyfuse/map", OCCUPANCY_GRID), ("/skyfuse/cloud", POINT_CLOUD2)):
                token = publishers[topic]
                assert (token["type"], token["hash"], token["zid"], token["nid"]) == (
                    ros_type.dds_name, ros_type.hash, node["zid"], "0",
                )  # fmt: skip
                assert (token["durability"], token["depth"]) == (Durability.TRANSIENT_LOCAL, 1)
            map_token_key = "/".join(["@ros2_lv", "7", node["zid"], "0", publishers["/skyfuse/map"]["eid"], "MP"])
            (map_token,) = [str(r.ok.key_expr) for r in bus.session.liveliness().get(map_token_key + "/**", timeout=5)]

            # The attachment: sequence from 1, a timestamp of now, the gid the graph derives from the token.
            sequence, stamp_ns, gid = parse_attachment(grid_attachment)
            assert sequence == 1 and abs(stamp_ns - time.time_ns()) < 60e9 and gid == entity_gid(map_token)
            assert stamp_ns == grid.header.stamp.sec * 1_000_000_000 + grid.header.stamp.nanosec
            assert parse_attachment(cloud_attachment)[0] == 1 and parse_attachment(cloud_attachment)[2] != gid

            # The next version goes to the subscriber already there, numbered on.
            second = _traversability()
            second[3, 0] = 1.0
            ros.publish(_version(2, second))
            newer = grids.wait(2)[1]
            next_sequence, next_stamp, next_gid = parse_attachment(newer[2])
            assert next_sequence == 2 and next_stamp >= stamp_ns and next_gid == gid
            assert _grid_cells(TYPES.deserialize_cdr(newer[1], OCCUPANCY_GRID.name))[0, 0] == 0

        assert _wait_gone(bus, 7)  # closed: the node and its publishers left the graph


def _wait_gone(bus, domain: int) -> bool:
    return wait_until(lambda: not _tokens(bus, domain), WAIT_S, 0.1)


# The maps service with --ros2, as its own process


def test_serve_maps_with_ros2_publishes_each_version_as_the_bus_dem_says(tmp_path):
    log = tmp_path / "serve.log"
    with router_session() as bus:
        grids = _subscribe_as_transient_local(bus, topic_key(3, "/skyfuse/map", OCCUPANCY_GRID))
        clouds = _subscribe_as_transient_local(bus, topic_key(3, "/skyfuse/cloud", POINT_CLOUD2))
        serve_args = ["serve", "maps", "--ros2", "--ros2-domain", "3", "--mode", "client", "-e", bus.endpoint]
        with peer_process([sys.executable, "-m", "services.cli", *serve_args], log, cwd=ROOT, env=CLI_ENV) as serve:
            publishing = lambda: any(t["kind"] == "MP" for t in _tokens(bus, 3))
            assert wait_until(publishing, WAIT_S, 0.1), log_tail(log)
            mission = Mission(bus, "lot-ros2")
            mission.state(MissionState.FLYING)
            xyz = _lot_cloud()[::3]  # a third of the lot's points: a quick build
            for agent, seq, points in _strips(xyz, mission.agents, per_agent=1):
                mission.send(agent, seq, points, last=True)
            mission.state(MissionState.DONE)
            final = _wait_final(bus, mission.id)
            (answer,) = bus.ask(bus.keys.map(mission.id, "dem"), None, decode_dem_layer, 10.0)
            meta, dem = answer.value
            assert meta.map_version == final.map_version
            samples = grids.wait(final.map_version)
            sequence, _, _ = parse_attachment(samples[-1][2])
            assert sequence == final.map_version  # one ROS sample per version, numbered as the versions
            grid = TYPES.deserialize_cdr(samples[-1][1], OCCUPANCY_GRID.name)
            traversability = dem.bands["traversability"]
            expected = np.where(np.isnan(traversability), -1, np.rint(100 * (1 - traversability))).astype(np.int8)
            np.testing.assert_array_equal(_grid_cells(grid), expected[::-1])
            west, cell, _, north, _, _ = dem.geotransform
            south = north - dem.shape[0] * cell
            assert grid.info.resolution == pytest.approx(cell)
            assert (grid.info.origin.position.x, grid.info.origin.position.y) == (west - 500_000, south - 6_480_000)
            cloud = TYPES.deserialize_cdr(clouds.wait(final.map_version)[-1][1], POINT_CLOUD2.name)
            assert cloud.width == final.points > 0
            stop_group(serve, WAIT_S)  # SIGTERM: a clean stop
            assert serve.returncode == 0, log_tail(log)
        assert "ROS 2 frame 'map': metres from (500000.0, 6480000.0, 0.0) in EPSG:32633" in log.read_text()


def _wait_final(bus, mission: str) -> MapVersionMeta:
    finals: list[MapVersionMeta] = []

    def final() -> bool:
        answers = bus.ask(bus.keys.map_version(mission), None, MAP_VERSIONS.decode, 10.0)
        finals.extend(a.value for a in answers if a.value is not None and a.value.final)
        return bool(finals)

    assert wait_until(final, WAIT_S, 0.2), f"no final version of {mission} within {WAIT_S} s"
    return finals[0]


def test_ros2_without_the_maps_role_is_bad_usage():
    result = run_cli("serve", "operator", "--ros2", timeout=WAIT_S)
    assert result.returncode == 2 and "--ros2 publishes the maps role's versions" in result.stderr, result.stderr
