"""The wire codecs: control messages and bulk arrays round-trip, and every corrupt payload is one PayloadError."""

import json
import struct
from typing import ClassVar, Literal

import numpy as np
import pyproj
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, Field

from delegation.messages import Bid, DelegateReply
from mapping.cloud import CloudError, PointCloud
from services.bus.codec import (
    CLOUD_ENCODING,
    GRID_ENCODING,
    JSON_ENCODING,
    Messages,
    PayloadError,
    Raster,
    decode_cloud,
    decode_raster,
    encode_cloud,
    encode_message,
    encode_raster,
)

UTM33 = pyproj.CRS.from_epsg(32633)


class Ping(BaseModel):
    kind: Literal["ping"] = "ping"
    version: int = 2
    seq: int = Field(ge=0)
    note: str = ""


class Pong(BaseModel):
    kind: Literal["pong"] = "pong"
    version: int = 1
    SUPPORTED_VERSIONS: ClassVar[frozenset[int]] = frozenset({0, 1})
    seq: int


PINGS = Messages(Ping, Pong)


def _json(data) -> bytes:
    return json.dumps(data).encode()


# Control messages


def test_a_message_round_trips_as_json_with_the_json_encoding():
    encoded = encode_message(Ping(seq=3, note="hé"))
    assert encoded.encoding == JSON_ENCODING
    assert json.loads(encoded.payload) == {"kind": "ping", "version": 2, "seq": 3, "note": "hé"}
    assert PINGS.decode(encoded.payload, encoded.encoding) == Ping(seq=3, note="hé")
    assert PINGS.decode(zenoh.ZBytes(encoded.payload)) == Ping(seq=3, note="hé")


def test_the_registry_picks_the_model_by_kind():
    assert PINGS.kinds == ("ping", "pong")
    assert PINGS.decode(_json({"kind": "pong", "version": 0, "seq": 1})) == Pong(version=0, seq=1)


def test_delegation_messages_travel_as_they_are():
    bids = Messages(Bid, DelegateReply)
    bid = Bid(auction_id="00000000-0000-0000-0000-000000000001", agent="uav1", ok=True, cost_s=12.5)
    assert bids.decode(encode_message(bid).payload) == bid


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"{", "not JSON"),
        (b"\xff\xfe", "not JSON"),
        (b'{"kind": "ping", "version": 2, "seq": NaN}', "NaN is not JSON"),
        (b"[1, 2]", "expected a JSON object, got an array"),
        (b"[" * 100_000, "not JSON"),
        (_json({"version": 2, "seq": 1}), "no kind; this key accepts 'ping', 'pong'"),
        (_json({"kind": "bid", "version": 1}), "unknown kind 'bid'; this key accepts 'ping', 'pong'"),
        (_json({"kind": ["ping"], "version": 2}), "unknown kind"),
        (_json({"kind": "ping", "seq": 1}), "ping: version must be an integer, got None"),
        (_json({"kind": "ping", "version": "2", "seq": 1}), "version must be an integer"),
        (_json({"kind": "ping", "version": True, "seq": 1}), "version must be an integer"),
        (_json({"kind": "ping", "version": 1, "seq": 1}), r"ping: version 1 is not supported \(supported: 2\)"),
        (_json({"kind": "pong", "version": 2, "seq": 1}), r"supported: 0, 1"),
        (_json({"kind": "ping", "version": 2, "seq": -1}), "ping: seq: Input should be greater than or equal to 0"),
        (_json({"kind": "ping", "version": 2}), "ping: seq: Field required"),
    ],
)
def test_a_bad_control_payload_is_a_payload_error_naming_the_problem(payload, reason):
    with pytest.raises(PayloadError, match=reason):
        PINGS.decode(payload)


def test_a_long_value_is_cut_short_in_the_error():
    with pytest.raises(PayloadError) as caught:
        PINGS.decode(_json({"kind": "k" * 100_000, "version": 1}))
    assert len(str(caught.value)) < 200 and str(caught.value).startswith("unknown kind 'kkk")


def test_an_oversized_message_is_refused_before_parsing():
    small = Messages(Ping, max_bytes=100)
    with pytest.raises(PayloadError, match="payload of 1,000 bytes is over the limit of 100"):
        small.decode(b" " * 1000)
    with pytest.raises(PayloadError, match="over the limit"):
        encode_message(Ping(seq=1, note="x" * 200), max_bytes=100)


def test_a_bulk_encoding_on_a_control_key_is_refused():
    with pytest.raises(PayloadError, match="encoding 'application/octet-stream;skyfuse.cloud'"):
        PINGS.decode(encode_message(Ping(seq=1)).payload, CLOUD_ENCODING)


def test_a_model_without_kind_or_version_defaults_cannot_be_registered():
    class Bare(BaseModel):
        kind: str

    with pytest.raises(TypeError, match="'kind' field with a str default"):
        Messages(Bare)
    with pytest.raises(ValueError, match="kind 'ping' is given twice"):
        Messages(Ping, Ping)


# Bulk: clouds


def _cloud(n: int, seed: int = 0, crs=UTM33) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * [300.0, 300.0, 20.0] + [512_345.678901, 5_123_456.789012, 250.0]
    return PointCloud(
        xyz,
        crs,
        attributes={
            "intensity": rng.random(n),
            "time": 1.7e9 + np.arange(n) * 1e-6,
            "sensor": np.full(n, 3),
            "classification": rng.integers(0, 10, n),
            "red": rng.integers(0, 65535, n),
        },
    )


def _same(a: PointCloud, b: PointCloud) -> None:
    assert b.xyz.dtype == a.xyz.dtype and np.array_equal(a.xyz, b.xyz)
    assert (a.origin is None and b.origin is None) or np.array_equal(a.origin, b.origin)
    assert b.crs == a.crs
    assert list(b.attributes) == list(a.attributes)
    for name, values in a.attributes.items():
        assert b.attributes[name].dtype == values.dtype and np.array_equal(b.attributes[name], values)


def test_a_million_point_cloud_round_trips_bit_for_bit_with_its_crs_and_attributes():
    cloud = _cloud(1_000_000)
    encoded = encode_cloud(cloud, {"mission": "m1", "seq": 4, "final": False, "rate_hz": 10.0})
    assert encoded.encoding == CLOUD_ENCODING
    decoded = decode_cloud(encoded.payload, encoded.encoding)
    _same(cloud, decoded.data)
    assert decoded.meta == {"mission": "m1", "seq": 4, "final": False, "rate_hz": 10.0}
    assert decoded.data.xyz.flags.writeable  # a service may shift it in place


def test_a_local_cloud_travels_as_float32_offsets_and_its_origin():
    local = _cloud(1000).to_local()
    encoded = encode_cloud(local)
    assert len(encoded.payload) < len(encode_cloud(local.to_world()).payload)
    _same(local, decode_cloud(zenoh.ZBytes(encoded.payload)).data)


def test_any_bytes_like_payload_decodes():
    payload = encode_cloud(_cloud(7)).payload
    for form in (bytearray(payload), memoryview(payload), memoryview(np.frombuffer(payload, np.uint64))):
        _same(_cloud(7), decode_cloud(form).data)


def test_a_crs_without_an_epsg_code_travels_as_wkt():
    compound = pyproj.CRS("EPSG:32633+5773")  # UTM 33N + EGM96 height: no single EPSG code
    decoded = decode_cloud(encode_cloud(_cloud(10, crs=compound)).payload).data
    assert decoded.crs == compound


def test_an_empty_cloud_round_trips():
    empty = PointCloud(np.zeros((0, 3)), UTM33)
    assert len(decode_cloud(encode_cloud(empty).payload).data) == 0


def test_a_cloud_with_no_crs_never_travels():
    with pytest.raises(CloudError, match="a cloud on the bus needs the cloud's CRS"):
        encode_cloud(PointCloud(np.zeros((3, 3))))


def test_metadata_must_be_finite_json_scalars():
    with pytest.raises(PayloadError, match="cannot encode: meta.x"):
        encode_cloud(_cloud(3), {"x": float("nan")})
    with pytest.raises(PayloadError, match="cannot encode: meta.x"):
        encode_cloud(_cloud(3), {"x": [1, 2]})


# Bulk: grids


def _raster() -> Raster:
    elevation = np.arange(12, dtype=np.float32).reshape(3, 4)
    elevation[0, 0] = np.nan  # nodata travels as NaN
    return Raster(
        {"elevation": elevation, "variance": np.full((3, 4), 0.01, np.float32)},
        (512_000.0, 0.5, 0.0, 5_123_000.0, 0.0, -0.5),
        UTM33,
    )


def test_a_raster_round_trips_with_its_band_order_geotransform_and_crs():
    raster = _raster()
    encoded = encode_raster(raster, {"version": 7})
    assert encoded.encoding == GRID_ENCODING
    decoded = decode_raster(encoded.payload, encoded.encoding)
    assert list(decoded.data.bands) == ["elevation", "variance"]
    for name, band in raster.bands.items():
        np.testing.assert_array_equal(decoded.data.bands[name], band)
        assert decoded.data.bands[name].dtype == np.float32
    assert decoded.data.geotransform == raster.geotransform
    assert decoded.data.crs == UTM33 and decoded.data.shape == (3, 4)
    assert decoded.meta == {"version": 7}


@pytest.mark.parametrize(
    ("bands", "transform", "reason"),
    [
        ({}, (0, 1, 0, 0, 0, -1), "at least one band"),
        ({"a": np.zeros(4)}, (0, 1, 0, 0, 0, -1), "2-D"),
        ({"a": np.zeros((2, 2)), "b": np.zeros((2, 3))}, (0, 1, 0, 0, 0, -1), "all of one shape"),
        ({"a": np.zeros((2, 2))}, (0, 1, 0, float("inf"), 0, -1), "6 finite numbers"),
        ({"a": np.zeros((2, 2))}, (0, 1, 0, 0, 0), "6 finite numbers"),
        ({"a": np.zeros((2, 2))}, (0, 0, 0, 0, 0, -1), "zero pixel size"),
    ],
)
def test_a_raster_refuses_bands_and_transforms_a_geotiff_could_not_hold(bands, transform, reason):
    with pytest.raises(ValueError, match=reason):
        Raster(bands, transform, UTM33)


# Bulk: corrupt payloads


def _split(payload: bytes) -> tuple[dict, bytes]:
    (length,) = struct.unpack_from("<I", payload, 4)
    start = -(-(8 + length) // 8) * 8
    return json.loads(payload[8 : 8 + length]), payload[start:]


def _join(header: dict | bytes, data: bytes) -> bytes:
    text = header if isinstance(header, bytes) else json.dumps(header, separators=(",", ":")).encode()
    pad = b"\0" * (-(8 + len(text)) % 8)
    return b"SKYB" + struct.pack("<I", len(text)) + text + pad + data


def _edited(payload: bytes, edit) -> bytes:
    header, data = _split(payload)
    edit(header)
    return _join(header, data)


SMALL = encode_cloud(_cloud(50)).payload


def test_the_test_helpers_rebuild_a_payload_exactly():
    header, data = _split(SMALL)
    assert _join(header, data) == SMALL


def test_every_truncation_is_a_payload_error():
    for cut in range(len(SMALL)):
        with pytest.raises(PayloadError):
            decode_cloud(SMALL[:cut])


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (lambda h: h["arrays"][0].update(dtype="<f4"), "array 'xyz' has dtype '<f4', expected '<f8'"),
        (lambda h: h["arrays"][1].update(dtype=">f4"), "array 'intensity' has dtype '>f4', expected '<f4'"),
        (lambda h: h["arrays"][1].update(dtype="O"), "dtype 'O', expected '<f4'"),
        (lambda h: [a.update(shape=[10**15, *a["shape"][1:]]) for a in h["arrays"]], "claims over 1,073,741,824"),
        (lambda h: h["arrays"][1].update(shape=[2**62, 2**62]), "'intensity' has shape"),
        (lambda h: h["arrays"][0].update(shape=[-1, 3]), "greater than or equal to 0"),
        (lambda h: h["arrays"][0].update(shape=[50, 4]), "'xyz' has shape"),
        (lambda h: h["arrays"][1].update(shape=[49]), "'intensity' has shape \\[49\\], expected \\[50\\]"),
        (lambda h: h["arrays"][1].update(name="colour"), "unknown attribute 'colour'"),
        (lambda h: h["arrays"][2].update(name="intensity"), "names an array twice"),
        (lambda h: h["arrays"].reverse(), "first array must be 'xyz'"),
        (lambda h: h.update(kind="grid"), "expected a cloud payload, got kind 'grid'"),
        (lambda h: h.update(version=2), "version 2 is not supported"),
        (lambda h: h.update(version=True), "version True is not supported"),
        (lambda h: h.update(crs="EPSG:999999"), "is neither a known EPSG code nor WKT"),
        (lambda h: h.update(crs="+proj=utm +zone=33"), "neither a known EPSG code nor WKT"),
        (lambda h: h.update(meta={"a": {"b": 1}}), "meta.a"),
        (lambda h: h.update(extra=1), "extra: Extra inputs are not permitted"),
        (lambda h: h.pop("crs"), "crs: Field required"),
    ],
)
def test_a_header_that_does_not_add_up_is_a_payload_error(edit, reason):
    with pytest.raises(PayloadError, match=reason):
        decode_cloud(_edited(SMALL, edit))


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "truncated: 0 bytes"),
        (b"PK\x03\x04" + SMALL[4:], "not a skyfuse bulk payload"),
        (b"SKYB" + struct.pack("<I", 2**31) + SMALL[8:], "header claims 2,147,483,648 bytes"),
        (_join(b'{"kind": "cloud",', b""), "header is not JSON"),
        (_join(b'{"kind": "cloud", "version": NaN}', b""), "NaN is not JSON"),
        (_join(b"[1]", b""), "header: expected a JSON object"),
        (
            _join(json.dumps(_split(SMALL)[0] | {"origin": [0, "INF", 0]}).replace('"INF"', "1e999").encode(), b""),
            "origin.1: Input should be a finite number",
        ),
        (SMALL + b"\0" * 8, "trailing bytes: the header describes"),
        (SMALL[:-8], "truncated: the header describes"),
    ],
)
def test_a_payload_that_is_not_what_it_claims_is_a_payload_error(payload, reason):
    with pytest.raises(PayloadError, match=reason):
        decode_cloud(payload)


def test_the_size_limit_and_the_encoding_are_checked():
    with pytest.raises(PayloadError, match="over the limit of 1,000"):
        decode_cloud(SMALL, max_bytes=1000)
    with pytest.raises(PayloadError, match="encoding 'application/json'"):
        decode_cloud(SMALL, JSON_ENCODING)
    with pytest.raises(PayloadError, match="expected a grid payload, got kind 'cloud'"):
        decode_raster(SMALL)
    with pytest.raises(PayloadError, match="encoding"):
        decode_raster(encode_raster(_raster()).payload, CLOUD_ENCODING)


def test_a_grid_with_ragged_bands_or_another_dtype_is_refused():
    payload = encode_raster(_raster()).payload
    with pytest.raises(PayloadError, match="band 'variance' has shape"):
        decode_raster(_edited(payload, lambda h: h["arrays"][1].update(shape=[4, 3])))
    with pytest.raises(PayloadError, match="expected '<f4'"):
        decode_raster(_edited(payload, lambda h: h["arrays"][1].update(dtype="<f8")))
    with pytest.raises(PayloadError, match="zero pixel size"):
        decode_raster(_edited(payload, lambda h: h["geotransform"].__setitem__(1, 0.0)))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(SMALL) - 1), st.integers(1, 255))
def test_any_flipped_byte_decodes_or_is_a_payload_error(position, flip):
    corrupt = bytearray(SMALL)
    corrupt[position] ^= flip
    try:
        decode_cloud(bytes(corrupt))
    except PayloadError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_are_a_payload_error(noise):
    with pytest.raises(PayloadError):
        decode_cloud(b"SKYB" + noise)
    with pytest.raises(PayloadError):
        PINGS.decode(noise)
