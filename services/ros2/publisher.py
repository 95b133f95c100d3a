"""`Ros2MapPublisher`: every map version also as ROS 2 topics that rmw_zenoh robots read, with no bridge.

On the maps service's session it shows one ROS node (`/skyfuse_maps`) to
rmw_zenoh's graph (its liveliness tokens: `ros2 node list`, `ros2 topic
list`) with two publishers, both RELIABLE, TRANSIENT_LOCAL, depth 1 (as
Nav2's map_server), so a robot that subscribes late gets the latest map at
once:

    MapVersion ─► messages.occupancy_grid ─► <domain>/skyfuse/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_…
               └► messages.point_cloud2   ─► <domain>/skyfuse/cloud/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_…

Each publisher is the bus's latest publisher (an advanced publisher caching
its last sample, which rmw_zenoh's TRANSIENT_LOCAL subscriptions query, and
blocking under congestion: a map must arrive whole), and each sample carries
rmw_zenoh's attachment. The map frame's origin is fixed by the first version
(`messages.MapFrame`) and kept while versions stay in its CRS, so a robot's
frame does not move between versions; it is logged.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from services.bus.session import Bus, undeclare_all
from services.map_versions import MapVersion
from services.ros2.graph import MAP_QOS, Node, RosType, attachment, entity_gid, topic_key
from services.ros2.messages import OCCUPANCY_GRID, POINT_CLOUD2, MapFrame, occupancy_grid, point_cloud2

log = logging.getLogger(__name__)

MAP_TOPIC = "/skyfuse/map"
CLOUD_TOPIC = "/skyfuse/cloud"
NODE_NAME = "skyfuse_maps"
MAX_DOMAIN_ID = 232  # the largest ROS_DOMAIN_ID ROS 2 allows


@dataclass
class _Topic:
    """One ROS publisher: its key, token, gid, Zenoh publisher and next sequence number (from 1, as rmw_zenoh)."""

    key: str
    token: str
    gid: bytes
    publisher: Any = None
    sequence: int = 1
    lock: threading.Lock = field(default_factory=threading.Lock)

    def put(self, payload: bytes, stamp_ns: int) -> None:
        with self.lock:
            self.publisher.put(payload, attachment=attachment(self.sequence, stamp_ns, self.gid))
            self.sequence += 1


class Ros2MapPublisher:
    """Publishes each MapVersion given to `publish` as ROS 2 topics in `domain_id`; a context manager."""

    def __init__(
        self,
        bus: Bus,
        domain_id: int = 0,
        node_name: str = NODE_NAME,
        map_topic: str = MAP_TOPIC,
        cloud_topic: str = CLOUD_TOPIC,
    ) -> None:
        if not 0 <= domain_id <= MAX_DOMAIN_ID:
            raise ValueError(f"a ROS domain id is 0..{MAX_DOMAIN_ID}, got {domain_id}")
        self.bus = bus
        self.domain_id = domain_id
        self.node_name = node_name
        self._wanted: tuple[tuple[str, RosType], ...] = ((map_topic, OCCUPANCY_GRID), (cloud_topic, POINT_CLOUD2))
        self._topics: dict[str, _Topic] = {}
        self._declared: list[Any] = []
        self._frame: MapFrame | None = None
        self._lock = threading.Lock()  # publish runs on the maps worker, close on the main thread

    def start(self) -> Ros2MapPublisher:
        """Show the node and its publishers to the ROS graph and declare the publishers."""
        if self._declared:
            raise RuntimeError("the ROS 2 map publisher is already started")
        node = Node(self.domain_id, str(self.bus.session.info.zid()), nid=0, name=self.node_name)
        self._declared.append(self.bus.token(node.token()))
        for eid, (topic, ros_type) in enumerate(self._wanted, start=1):
            token = node.publisher_token(eid, topic, ros_type, MAP_QOS)
            entry = _Topic(topic_key(self.domain_id, topic, ros_type), token, entity_gid(token))
            entry.publisher = self.bus.latest_publisher(entry.key, zenoh.Encoding.ZENOH_BYTES)
            self._declared += [entry.publisher, self.bus.token(token)]
            self._topics[topic] = entry
        log.info("ROS 2 domain %d: node /%s publishes %s", self.domain_id, self.node_name, ", ".join(self._topics))
        return self

    def keys(self) -> dict[str, str]:
        """Each topic's Zenoh key."""
        return {topic: entry.key for topic, entry in self._topics.items()}

    def publish(self, version: MapVersion) -> None:
        """The version's grid on the map topic and its cloud on the cloud topic, stamped now."""
        with self._lock:
            if not self._declared:
                return  # closed: the maps service may still be finishing a version
            frame = self._frame_for(version)
            stamp_ns = time.time_ns()
            (map_topic, _), (cloud_topic, _) = self._wanted
            self._topics[map_topic].put(occupancy_grid(version.dem, frame, stamp_ns), stamp_ns)
            self._topics[cloud_topic].put(point_cloud2(version.cloud, frame, stamp_ns), stamp_ns)

    def close(self) -> None:
        """Leave the ROS graph: undeclare the tokens and publishers."""
        with self._lock:
            declared, self._declared = self._declared, []
        undeclare_all(declared)

    def __enter__(self) -> Ros2MapPublisher:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _frame_for(self, version: MapVersion) -> MapFrame:
        frame = self._frame
        if frame is None or not frame.crs.equals(version.dem.crs):
            frame = self._frame = MapFrame.for_grid(version.dem)
            log.info(
                "ROS 2 frame %r: metres from (%.1f, %.1f, %.1f) in %s",
                "map",
                *frame.origin,
                frame.crs.to_string(),
            )
        return frame
