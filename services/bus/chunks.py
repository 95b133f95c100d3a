"""Cloud chunks on the bus: `clouds/<mid>/<agent>/<seq>` from agents, `registered/...` from registration.

A chunk is a bulk cloud (`codec.encode_cloud`) whose header meta is a
`ChunkMeta`: which mission, agent and leaf it belongs to, its seq, the
vehicle-clock window it covers, the sensor, whether its agent is an absolute
anchor (RTK-grade positioning), and whether it is the agent's last chunk of
the leaf. Decoding checks the meta against the model and against the key it
came on, so a chunk cannot claim to be another agent's.
"""

from __future__ import annotations

from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationError

from mapping.cloud import PointCloud
from services.bus.codec import MAX_BULK_BYTES, Bulk, Encoded, Payload, PayloadError, decode_cloud, encode_cloud
from services.bus.keys import CloudKey, Keys, RegisteredKey
from services.bus.session import asked_key
from services.common import describe


class ChunkMeta(BaseModel):
    """What a cloud chunk's header says about it."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["cloud-chunk"] = "cloud-chunk"
    version: Literal[1] = 1
    mission: str = Field(min_length=1, max_length=128)
    agent: str = Field(min_length=1, max_length=64)
    seq: int = Field(ge=0)
    leaf: str = Field("", max_length=128, description="the scan-map-single leaf's id")
    sensor: Literal["lidar", "camera", "radar"] = "lidar"
    t0: FiniteFloat = Field(0.0, description="vehicle-clock start of the capture window (s)")
    t1: FiniteFloat = Field(0.0, description="vehicle-clock end of the capture window (s)")
    anchor: bool = Field(False, description="the agent has RTK-grade positioning: an absolute anchor of the map")
    last: bool = Field(False, description="the agent's last chunk of the leaf")
    sent_at: FiniteFloat | None = Field(None, description="the sender's wall clock (Unix s) when it published")


class Chunk(BaseModel):
    """A decoded chunk: its cloud and what its header says."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)
    cloud: PointCloud
    meta: ChunkMeta


def encode_chunk(cloud: PointCloud, meta: ChunkMeta) -> Encoded:
    """`cloud` with `meta` in its header."""
    return encode_cloud(cloud, meta.model_dump(mode="json"))


def decode_chunk(payload: Payload, encoding: zenoh.Encoding | None = None, max_bytes: int = MAX_BULK_BYTES) -> Chunk:
    """The chunk in `payload`; PayloadError naming what is wrong (the cloud, or a meta field) otherwise."""
    bulk: Bulk[PointCloud] = decode_cloud(payload, encoding, max_bytes)
    return Chunk(cloud=bulk.data, meta=chunk_meta(bulk.meta))


def chunk_meta(meta: dict[str, Any]) -> ChunkMeta:
    """`meta` as a ChunkMeta; PayloadError naming the field otherwise."""
    try:
        return ChunkMeta.model_validate(meta)
    except ValidationError as exc:
        raise PayloadError(f"chunk header: {describe(exc)}") from None


def check_chunk_key(keys: Keys, key: str, meta: ChunkMeta) -> CloudKey | RegisteredKey:
    """The parsed key of a chunk, if it names the mission, agent and seq its header says; PayloadError otherwise."""
    parsed = asked_key(keys, key, (CloudKey, RegisteredKey), "a chunk's")
    said = (meta.mission, meta.agent, meta.seq)
    if (parsed.mission, parsed.agent, parsed.seq) != said:
        raise PayloadError(f"the chunk on {key} says it is mission {said[0]}, agent {said[1]}, seq {said[2]}")
    return parsed
