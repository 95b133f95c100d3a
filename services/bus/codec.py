"""The wire (DESIGN.md, Wire): control messages as pydantic JSON; clouds and grids as a JSON header plus arrays.

Every payload that comes in is decoded here, and whatever is wrong with it
(too big, cut short, not JSON, an unknown kind, an unsupported version, a
field out of range, a dtype or shape that does not add up) is one
PayloadError naming the problem: never a json, pydantic or numpy traceback
in a service. The Zenoh encoding says which of the two forms a payload is,
and a decoder given the sample's encoding refuses the other form.

Bulk layout, all little-endian:

    b"SKYB" | header length (uint32) | header JSON (UTF-8) | zero padding to 8 bytes
    | each array's raw bytes, in header order, each padded to 8 bytes

Arrays start on 8-byte boundaries, so they are read in place without a
misaligned view. Sizes are checked against the payload's length and the
limit before anything is allocated, so a header claiming a huge shape costs
nothing.
"""

from __future__ import annotations

import json
import math
import re
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar, Generic, Literal, NamedTuple, TypeVar

import numpy as np
import pyproj
import zenoh
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, NonNegativeInt, ValidationError

from mapping.cloud import ATTRIBUTE_DTYPES, CloudError, PointCloud
from services.common import describe

MAX_CONTROL_BYTES = 1 << 20  # 1 MiB: a plan TST of thousands of nodes fits many times over
MAX_BULK_BYTES = 1 << 30  # 1 GiB: ~40 M points with a few attributes
MAX_HEADER_BYTES = 1 << 16  # a WKT CRS is ~2 kB; the rest is a few names and numbers
BULK_VERSION = 1

JSON_ENCODING = zenoh.Encoding.APPLICATION_JSON
CLOUD_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("skyfuse.cloud")
GRID_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("skyfuse.grid")

Payload = bytes | bytearray | memoryview | zenoh.ZBytes
M = TypeVar("M", bound=BaseModel)
T = TypeVar("T")

_MAGIC = b"SKYB"
_PREFIX = struct.Struct("<4sI")
_ALIGN = 8
_EPSG = re.compile(r"EPSG:(\d{1,6})")


class PayloadError(ValueError):
    """A payload that cannot be used; the message says what is wrong with it."""


class Encoded(NamedTuple):
    """Bytes to put on the bus and the Zenoh encoding that says how to read them."""

    payload: bytes
    encoding: zenoh.Encoding


# Control messages


class Messages(Generic[M]):
    """The control messages one key accepts: decoding picks the model by `kind` and checks `version`.

    Each model has a `kind` field whose default is its kind (a Literal) and a
    `version` field whose default is the version it writes. It reads that
    version, or those in a `SUPPORTED_VERSIONS` class attribute when it can
    read older ones too.
    """

    def __init__(self, *models: type[M], max_bytes: int = MAX_CONTROL_BYTES) -> None:
        if not models:
            raise ValueError("a key accepts at least one kind of message")
        self.max_bytes = max_bytes
        self._models: dict[str, type[M]] = {}
        self._versions: dict[str, frozenset[int]] = {}
        for model in models:
            kind = _default(model, "kind", str)
            if kind in self._models:
                raise ValueError(f"kind {kind!r} is given twice ({self._models[kind].__name__}, {model.__name__})")
            self._models[kind] = model
            self._versions[kind] = frozenset(
                getattr(model, "SUPPORTED_VERSIONS", None) or {_default(model, "version", int)}
            )

    @property
    def kinds(self) -> tuple[str, ...]:
        """The kinds this key accepts."""
        return tuple(self._models)

    def decode(self, payload: Payload, encoding: zenoh.Encoding | None = None) -> M:
        """The message in `payload`, validated; PayloadError saying what is wrong otherwise."""
        raw = _bytes(payload)
        _check_size(len(raw), self.max_bytes)
        _check_encoding(encoding, JSON_ENCODING)
        data = _json(raw, "payload")
        if not isinstance(data, dict):
            raise PayloadError(f"expected a JSON object, got {_json_type(data)}")
        kind = data.get("kind")
        if not isinstance(kind, str) or kind not in self._models:
            got = "no kind" if kind is None else f"unknown kind {_short(kind)}"
            raise PayloadError(f"{got}; this key accepts {', '.join(map(repr, self._models))}")
        version = data.get("version")
        if isinstance(version, bool) or not isinstance(version, int):
            raise PayloadError(f"{kind}: version must be an integer, got {_short(version)}")
        if version not in self._versions[kind]:
            supported = ", ".join(map(str, sorted(self._versions[kind])))
            raise PayloadError(f"{kind}: version {version} is not supported (supported: {supported})")
        try:
            return self._models[kind].model_validate(data)
        except ValidationError as exc:
            raise PayloadError(f"{kind}: {describe(exc)}") from None


def no_payload(payload: Payload, encoding: zenoh.Encoding | None = None) -> None:
    """The decoder of a query that takes no payload (a profile, a map version): anything sent is refused."""
    if len(payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else payload):
        raise PayloadError("this query takes no payload")


def encode_message(message: BaseModel, max_bytes: int = MAX_CONTROL_BYTES) -> Encoded:
    """`message` as JSON bytes; refused here when a receiver would refuse it for its size."""
    _default(type(message), "kind", str)
    _default(type(message), "version", int)
    payload = message.model_dump_json().encode()
    _check_size(len(payload), max_bytes)
    return Encoded(payload, JSON_ENCODING)


class ErrorReply(BaseModel):
    """What a queryable answers when it cannot use a query: the problem, in words (DESIGN.md, Wire)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["error"] = "error"
    version: int = 1
    message: str


# Bulk data: the values


@dataclass(frozen=True)
class Raster:
    """North-up float32 bands on one grid in a CRS, as a GeoTIFF holds them; row 0 is the north edge.

    `geotransform` is GDAL's (west, pixel width, 0, north, 0, −pixel height),
    in the CRS's units: the wire carries what a GeoTIFF writer needs.
    """

    bands: Mapping[str, np.ndarray]
    geotransform: tuple[float, float, float, float, float, float]
    crs: pyproj.CRS

    def __post_init__(self) -> None:
        if not self.bands:
            raise ValueError("a raster has at least one band")
        bands = {}
        shape = None
        for name, band in self.bands.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"band names are non-empty strings, got {name!r}")
            array = np.asarray(band, dtype=np.float32)
            if array.ndim != 2 or (shape is not None and array.shape != shape):
                raise ValueError(f"band {name!r} has shape {array.shape}; bands are 2-D, all of one shape")
            shape = array.shape
            bands[name] = array
        transform = tuple(float(v) for v in self.geotransform)
        if len(transform) != 6 or not all(math.isfinite(v) for v in transform):
            raise ValueError(f"geotransform must be 6 finite numbers, got {self.geotransform!r}")
        if transform[1] == 0 or transform[5] == 0:
            raise ValueError(f"geotransform has a zero pixel size: {transform!r}")
        if not isinstance(self.crs, pyproj.CRS):
            raise ValueError(f"crs must be a pyproj.CRS, got {type(self.crs).__name__}")
        object.__setattr__(self, "bands", bands)
        object.__setattr__(self, "geotransform", transform)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of every band."""
        return next(iter(self.bands.values())).shape


class Bulk(NamedTuple, Generic[T]):
    """A decoded cloud or raster, with the sender's metadata (mission, map version, seq…)."""

    data: T
    meta: dict[str, Any]


# Bulk data: the header


Meta = dict[str, bool | int | FiniteFloat | str | None]


class _ArraySpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=64)
    dtype: str = Field(max_length=8)  # numpy's little-endian spelling: "<f8", "|u1"
    shape: list[NonNegativeInt] = Field(min_length=1, max_length=2)


class _Header(BaseModel):
    model_config = ConfigDict(extra="forbid")
    KIND: ClassVar[str]
    kind: str
    version: int
    crs: str = Field(min_length=1)  # "EPSG:<code>" or WKT
    arrays: list[_ArraySpec] = Field(max_length=64)
    meta: Meta = {}


H = TypeVar("H", bound=_Header)
# The dtypes arrays may have on the wire: the cloud's xyz (float64, or float32 offsets), its attributes, grid bands.
_WIRE_DTYPES = frozenset(
    np.dtype(d).newbyteorder("<").str for d in (np.float64, np.float32, *ATTRIBUTE_DTYPES.values())
)


class _CloudHeader(_Header):
    KIND = "cloud"
    kind: Literal["cloud"]
    origin: list[FiniteFloat] | None = Field(None, min_length=3, max_length=3)  # of float32 xyz offsets


class _GridHeader(_Header):
    KIND = "grid"
    kind: Literal["grid"]
    geotransform: list[FiniteFloat] = Field(min_length=6, max_length=6)


# Bulk data: clouds


def encode_cloud(cloud: PointCloud, meta: Mapping[str, Any] | None = None) -> Encoded:
    """`cloud` as it is held: float64 world xyz, or float32 offsets and their origin; its attributes beside.

    A cloud without a CRS is refused (CloudError): a bare array whose frame is unknown never travels.
    """
    crs = cloud.require_crs("a cloud on the bus")
    arrays = {"xyz": cloud.xyz, **cloud.attributes}
    origin = None if cloud.origin is None else [float(v) for v in cloud.origin]
    header = _header(_CloudHeader, crs, arrays, meta, origin=origin)
    return Encoded(_pack(header, arrays.values()), CLOUD_ENCODING)


def decode_cloud(
    payload: Payload, encoding: zenoh.Encoding | None = None, max_bytes: int = MAX_BULK_BYTES
) -> Bulk[PointCloud]:
    """The cloud in `payload` and its metadata; PayloadError saying what is wrong otherwise."""
    raw = _bulk(payload, encoding, CLOUD_ENCODING, max_bytes)
    header = _read_header(raw, _CloudHeader)
    specs = header.arrays
    if not specs or specs[0].name != "xyz":
        raise PayloadError("a cloud's first array must be 'xyz'")
    expected = {"xyz": np.dtype("<f8") if header.origin is None else np.dtype("<f4")}
    for spec in specs[1:]:
        if spec.name not in ATTRIBUTE_DTYPES:
            raise PayloadError(f"unknown attribute {spec.name!r}; known: {', '.join(ATTRIBUTE_DTYPES)}")
        expected[spec.name] = ATTRIBUTE_DTYPES[spec.name].newbyteorder("<")
    count = specs[0].shape[0]
    for spec in specs:
        want = (count, 3) if spec.name == "xyz" else (count,)
        if tuple(spec.shape) != want:
            raise PayloadError(f"array {spec.name!r} has shape {spec.shape}, expected {list(want)}")
    _check_dtypes(specs, expected)
    values = _read_arrays(raw, header, max_bytes)
    try:
        cloud = PointCloud(
            values.pop("xyz"), _crs(header.crs), None if header.origin is None else np.array(header.origin), values
        )
    except CloudError as exc:
        raise PayloadError(str(exc)) from None
    return Bulk(cloud, dict(header.meta))


# Bulk data: grids


def encode_raster(raster: Raster, meta: Mapping[str, Any] | None = None) -> Encoded:
    """`raster`'s bands as float32 arrays, in their order, with the geotransform and CRS in the header."""
    header = _header(_GridHeader, raster.crs, raster.bands, meta, geotransform=list(raster.geotransform))
    return Encoded(_pack(header, raster.bands.values()), GRID_ENCODING)


def decode_raster(
    payload: Payload, encoding: zenoh.Encoding | None = None, max_bytes: int = MAX_BULK_BYTES
) -> Bulk[Raster]:
    """The raster in `payload` and its metadata; PayloadError saying what is wrong otherwise."""
    raw = _bulk(payload, encoding, GRID_ENCODING, max_bytes)
    header = _read_header(raw, _GridHeader)
    specs = header.arrays
    if not specs:
        raise PayloadError("a grid has at least one band")
    for spec in specs:
        if len(spec.shape) != 2 or spec.shape != specs[0].shape:
            raise PayloadError(f"band {spec.name!r} has shape {spec.shape}; bands are 2-D, all of one shape")
    _check_dtypes(specs, {spec.name: np.dtype("<f4") for spec in specs})
    try:
        raster = Raster(_read_arrays(raw, header, max_bytes), tuple(header.geotransform), _crs(header.crs))  # type: ignore[arg-type]
    except ValueError as exc:
        raise PayloadError(str(exc)) from None
    return Bulk(raster, dict(header.meta))


# Bulk data: framing


def _header(
    model: type[H], crs: pyproj.CRS, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None, **fields: Any
) -> H:
    specs = [{"name": name, "dtype": _little(a).dtype.str, "shape": list(a.shape)} for name, a in arrays.items()]
    try:
        return model.model_validate(
            {
                "kind": model.KIND,
                "version": BULK_VERSION,
                "crs": _crs_text(crs),
                "arrays": specs,
                "meta": dict(meta or {}),
                **fields,
            }
        )
    except ValidationError as exc:
        raise PayloadError(f"cannot encode: {describe(exc)}") from None


def _pack(header: _Header, arrays: Iterable[np.ndarray]) -> bytes:
    text = header.model_dump_json(exclude_none=True).encode()
    if len(text) > MAX_HEADER_BYTES:
        raise PayloadError(f"header of {len(text):,} bytes is over the limit of {MAX_HEADER_BYTES:,}")
    parts: list[Any] = [_PREFIX.pack(_MAGIC, len(text)), text, _padding(_PREFIX.size + len(text))]
    for array in arrays:
        data = _little(array)
        parts += [memoryview(data.reshape(-1).view(np.uint8)), _padding(data.nbytes)]
    return b"".join(parts)


def _read_header(raw: bytes | bytearray | memoryview, model: type[H]) -> H:
    """The header of a bulk payload, validated as `model`; its arrays are the caller's to check."""
    if len(raw) < _PREFIX.size:
        raise PayloadError(f"truncated: {len(raw)} bytes, and the header alone needs {_PREFIX.size}")
    magic, length = _PREFIX.unpack_from(raw)
    if magic != _MAGIC:
        raise PayloadError(f"not a skyfuse bulk payload: it starts with {bytes(raw[:4])!r}, not {_MAGIC!r}")
    if length > MAX_HEADER_BYTES:
        raise PayloadError(f"header claims {length:,} bytes, over the limit of {MAX_HEADER_BYTES:,}")
    if _PREFIX.size + length > len(raw):
        raise PayloadError(f"truncated: the header claims {length:,} bytes, {len(raw) - _PREFIX.size:,} follow")
    data = _json(raw[_PREFIX.size : _PREFIX.size + length], "header")
    if not isinstance(data, dict):
        raise PayloadError(f"header: expected a JSON object, got {_json_type(data)}")
    kind = model.KIND
    if data.get("kind") != kind:
        raise PayloadError(f"expected a {kind} payload, got kind {_short(data.get('kind'))}")
    if type(data.get("version")) is not int or data["version"] != BULK_VERSION:
        raise PayloadError(
            f"{kind}: version {_short(data.get('version'))} is not supported (supported: {BULK_VERSION})"
        )
    try:
        header = model.model_validate(data)
    except ValidationError as exc:
        raise PayloadError(f"{kind} header: {describe(exc)}") from None
    names = [spec.name for spec in header.arrays]
    if len(set(names)) != len(names):
        raise PayloadError(f"{kind} header names an array twice: {names}")
    return header


def _read_arrays(raw: bytes | bytearray | memoryview, header: _Header, max_bytes: int) -> dict[str, np.ndarray]:
    """The arrays `header` describes, once the sizes it claims add up to the payload's."""
    (length,) = struct.unpack_from("<I", raw, 4)
    offsets = []
    offset = _aligned(_PREFIX.size + length)
    for spec in header.arrays:
        if spec.dtype not in _WIRE_DTYPES:
            raise PayloadError(f"array {spec.name!r}: dtype {spec.dtype!r} is not one of {sorted(_WIRE_DTYPES)}")
        # Python ints: a huge claimed shape cannot overflow, and is refused before anything is allocated.
        offsets.append(offset)
        offset = _aligned(offset + math.prod(spec.shape) * np.dtype(spec.dtype).itemsize)
        if offset > max_bytes:
            raise PayloadError(f"{header.kind} header claims over {max_bytes:,} bytes of arrays (the limit)")
    if offset != len(raw):
        problem = "truncated" if offset > len(raw) else "trailing bytes"
        raise PayloadError(f"{problem}: the header describes {offset:,} bytes, the payload has {len(raw):,}")
    # Writable copies: a service may filter or shift a cloud in place, and bytes are immutable.
    return {
        spec.name: np.frombuffer(raw, np.dtype(spec.dtype), math.prod(spec.shape), start).reshape(spec.shape).copy()
        for spec, start in zip(header.arrays, offsets)
    }


def _check_dtypes(specs: list[_ArraySpec], expected: Mapping[str, np.dtype]) -> None:
    for spec in specs:
        want = expected[spec.name]
        if spec.dtype != want.str:
            raise PayloadError(f"array {spec.name!r} has dtype {spec.dtype!r}, expected {want.str!r}")


def _little(array: np.ndarray) -> np.ndarray:
    array = np.asarray(array)
    return np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))


def _aligned(offset: int) -> int:
    return -(-offset // _ALIGN) * _ALIGN


def _padding(length: int) -> bytes:
    return b"\0" * (_aligned(length) - length)


# CRS on the wire: an EPSG code when it says all, else WKT


@lru_cache(maxsize=64)
def _crs_text(crs: pyproj.CRS) -> str:
    code = crs.to_epsg()
    if code is not None and pyproj.CRS.from_epsg(code) == crs:
        return f"EPSG:{code}"
    return crs.to_wkt()


@lru_cache(maxsize=64)
def _crs(text: str) -> pyproj.CRS:
    # Only EPSG codes and WKT: PROJ strings and URLs could make pyproj look beyond its database.
    try:
        match = _EPSG.fullmatch(text)
        return pyproj.CRS.from_epsg(int(match.group(1))) if match else pyproj.CRS.from_wkt(text)
    except pyproj.exceptions.CRSError as exc:
        raise PayloadError(f"crs {text[:80]!r} is neither a known EPSG code nor WKT: {exc}") from None


# Shared checks


def _bytes(payload: Payload) -> bytes | bytearray | memoryview:
    if isinstance(payload, zenoh.ZBytes):
        return payload.to_bytes()
    if isinstance(payload, memoryview) and payload.itemsize != 1:
        return payload.cast("B")  # len() of a view of floats counts floats, not bytes
    return payload


def _bulk(
    payload: Payload, encoding: zenoh.Encoding | None, expected: zenoh.Encoding, max_bytes: int
) -> bytes | bytearray | memoryview:
    raw = _bytes(payload)
    _check_size(len(raw), max_bytes)
    _check_encoding(encoding, expected)
    return raw


def _check_size(size: int, limit: int) -> None:
    if size > limit:
        raise PayloadError(f"payload of {size:,} bytes is over the limit of {limit:,}")


def _check_encoding(encoding: zenoh.Encoding | None, expected: zenoh.Encoding) -> None:
    if encoding is not None and str(encoding) != str(expected):
        raise PayloadError(f"encoding {_short(str(encoding))}, expected {str(expected)!r}")


def _json(raw: bytes | bytearray | memoryview, what: str) -> Any:
    try:
        return json.loads(bytes(raw), parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        raise PayloadError(f"{what} is not JSON: {reason}") from None


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")  # Python's json reads NaN and Infinity; no other reader does


def _short(value: Any) -> str:
    text = repr(value)  # a sender's value in an error: a log line, not a copy of a megabyte
    return text if len(text) <= 80 else text[:77] + "..."


def _json_type(value: Any) -> str:
    return {list: "an array", str: "a string", bool: "a boolean", type(None): "null"}.get(type(value), "a number")


def _default(model: type[BaseModel], name: str, kind: type) -> Any:
    field = model.model_fields.get(name)
    if field is None or not isinstance(field.default, kind) or isinstance(field.default, bool):
        raise TypeError(f"{model.__name__} needs a {name!r} field with a {kind.__name__} default to go on the bus")
    return field.default


ERROR_REPLIES = Messages(ErrorReply)  # what `Bus.ask` reads an error reply with
