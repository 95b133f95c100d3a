import numpy as np
import pyproj
import pytest

from mapping.cloud import PointCloud
from services.bus.chunks import ChunkMeta, check_chunk_key, decode_chunk, encode_chunk
from services.bus.codec import PayloadError, encode_cloud
from services.bus.keys import CloudKey, Keys

UTM = pyproj.CRS.from_epsg(32633)


def _cloud(n=5):
    xyz = np.column_stack([500_000 + np.arange(n, dtype=float), 6_480_000 + np.zeros(n), np.full(n, 100.0)])
    return PointCloud(xyz, UTM)


def test_a_chunk_round_trips_with_its_meta():
    meta = ChunkMeta(mission="m1", agent="uav1", seq=4, leaf="abc", sensor="camera", t0=1.0, t1=3.0, anchor=True)
    chunk = decode_chunk(*encode_chunk(_cloud(), meta))
    assert chunk.meta == meta
    np.testing.assert_array_equal(chunk.cloud.xyz, _cloud().xyz)


def test_a_chunk_whose_header_is_not_a_chunk_meta_names_the_field():
    encoded = encode_cloud(_cloud(), {"kind": "cloud-chunk", "version": 1, "mission": "m1", "agent": "a", "seq": -1})
    with pytest.raises(PayloadError, match="seq"):
        decode_chunk(*encoded)
    with pytest.raises(PayloadError, match="version"):
        decode_chunk(
            *encode_cloud(_cloud(), {"kind": "cloud-chunk", "version": 2, "mission": "m", "agent": "a", "seq": 0})
        )


def test_a_chunk_must_come_on_its_own_key():
    keys = Keys()
    meta = ChunkMeta(mission="m1", agent="uav1", seq=4)
    assert check_chunk_key(keys, keys.cloud("m1", "uav1", 4), meta) == CloudKey("m1", "uav1", 4)
    with pytest.raises(PayloadError, match="agent uav1"):
        check_chunk_key(keys, keys.cloud("m1", "uav2", 4), meta)
    with pytest.raises(PayloadError, match="not a chunk"):
        check_chunk_key(keys, keys.status("m1"), meta)
