"""Point-cloud files in and out: LAS/LAZ, PLY, PCD and text, one adapter per format.

`read_cloud` and `write_cloud` pick the adapter from the file's suffix. Every
cloud comes back as float64 world coordinates with its CRS (DESIGN.md,
Frames): LAS carries its CRS in a WKT VLR; PLY, PCD and text carry none, so
it travels in a sidecar `<file>.prj` holding WKT. Bad files raise
`CloudFileError`, naming the file and the problem, never a library's
traceback; writes go to a temporary file that replaces the target only once
complete, so there is never partial output (DESIGN.md, Errors).
"""

from __future__ import annotations

import math
import os
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import pyproj

from mapping.atomic import replaced_atomically
from mapping.cloud import ATTRIBUTE_DTYPES, CloudError, PointCloud, crs_units
from mapping.geo import METRES_PER_DEGREE


class CloudFileError(ValueError):
    """A cloud file that cannot be read or written: `path` names it, `problem` says why."""

    def __init__(self, path: os.PathLike | str, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# What an adapter's reader returns: float64 N×3 xyz, attributes by ATTRIBUTE_DTYPES name, the file's CRS.
_Read = tuple[np.ndarray, dict[str, np.ndarray], pyproj.CRS | None]


@dataclass(frozen=True)
class _Format:
    name: str
    read: Callable[[Path], _Read]
    write: Callable[[PointCloud, Path], None]
    sidecar_crs: bool  # the format holds no CRS: it goes in <file>.prj
    # writes a subset in chunks, write(cloud, path, keep=mask), with no selected copy of the whole cloud
    writes_subsets: bool = False


# --- the public interface ------------------------------------------------------------------------


def read_cloud(path: os.PathLike | str, crs=None) -> PointCloud:
    """The cloud in `path`, as float64 world coordinates with the file's CRS.

    `crs` (anything pyproj accepts: an EPSG code, WKT, a CRS) supplies the CRS
    of a file that has none, and overrides the file's own when it is wrong.
    Points whose coordinates are not finite (the holes of an organised PCD)
    are dropped.
    """
    path = Path(path)
    fmt = _format_for(path)
    if not path.exists():
        raise CloudFileError(path, "no such file")
    if not path.is_file():
        raise CloudFileError(path, "is not a regular file")
    if path.stat().st_size == 0:
        raise CloudFileError(path, "is empty (0 bytes)")
    override = _user_crs(path, crs)
    try:
        xyz, attributes, file_crs = fmt.read(path)
    except CloudFileError:
        raise
    except Exception as exc:  # laspy, lazrs, open3d and numpy each raise their own kinds; the user sees one
        raise CloudFileError(path, f"cannot be read as {fmt.name}: {exc}") from exc
    if override is None and fmt.sidecar_crs:
        file_crs = _read_sidecar_crs(path)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        xyz, attributes = xyz[finite], {name: values[finite] for name, values in attributes.items()}
    if len(xyz) == 0:
        raise CloudFileError(path, "holds no points" if finite.size == 0 else "holds no points with finite coordinates")
    return PointCloud(xyz, override if override is not None else file_crs, None, attributes)


def write_cloud(cloud: PointCloud, path: os.PathLike | str, keep: np.ndarray | None = None) -> None:
    """Write `cloud` to `path` in the format its suffix names, atomically, with its CRS and attributes.

    `keep` (a boolean mask) writes only those points, as `cloud.select(keep)` would; LAS and LAZ pick them
    chunk by chunk, so a subset of 30 M points costs no second copy of the cloud.
    """
    path = Path(path)
    fmt = _format_for(path)
    if keep is not None:
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (len(cloud),):
            raise ValueError(f"keep has shape {keep.shape}, expected one flag per point ({len(cloud)},)")
    if (len(cloud) if keep is None else int(np.count_nonzero(keep))) == 0:
        raise CloudFileError(path, "the cloud has no points, and a file of none could not be read back")
    if not path.parent.is_dir():
        raise CloudFileError(path, f"directory {path.parent} does not exist")
    if keep is not None and not fmt.writes_subsets:
        cloud, keep = cloud.select(keep), None
    try:
        with replaced_atomically(path) as tmp:
            fmt.write(cloud, tmp) if keep is None else fmt.write(cloud, tmp, keep=keep)
            if fmt.sidecar_crs:
                _write_sidecar_crs(path, cloud.crs)  # settled just before the data replaces the old file
    except CloudFileError:
        raise
    except Exception as exc:  # disk full, permissions, a library refusing the data
        raise CloudFileError(path, f"cannot be written as {fmt.name}: {exc}") from exc


def supported_suffixes() -> tuple[str, ...]:
    """The file suffixes read_cloud and write_cloud know."""
    return tuple(_FORMATS)


# --- shared helpers ------------------------------------------------------------------------------


@contextmanager
def _prefetched(items: Iterable) -> Iterator[Iterator]:
    """`items`, made one ahead on a thread: the next chunk's laspy record is made while lazrs compresses
    this one (without the GIL, on its own threads). Errors reach the consumer; leaving early stops the thread.

    Reading gains nothing this way (measured: lazrs's parallel decompression already keeps both cores busy).
    """
    ready: queue.Queue = queue.Queue(maxsize=1)
    stop = threading.Event()
    done = object()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        ready.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            ready.put((done, None))
        except BaseException as exc:  # handed to the consumer, raised there
            ready.put((done, exc))

    def consume() -> Iterator:
        while True:
            item, exc = ready.get()
            if exc is not None:
                raise exc
            if item is done:
                return
            yield item

    producer = threading.Thread(target=produce, name="laz-prefetch", daemon=True)
    producer.start()
    try:
        yield consume()
    finally:
        stop.set()
        while producer.is_alive():  # unblock a producer waiting to put, then let it finish
            try:
                ready.get(timeout=0.1)
            except queue.Empty:
                pass


def _format_for(path: Path) -> _Format:
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        what = f"suffix {path.suffix!r}" if path.suffix else "no suffix"
        raise CloudFileError(path, f"unsupported cloud file ({what}); supported: {', '.join(_FORMATS)}")
    return fmt


def _user_crs(path: Path, crs) -> pyproj.CRS | None:
    if crs is None:
        return None
    try:
        return pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise CloudFileError(path, f"crs={crs!r} is not a CRS pyproj knows: {exc}") from exc


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".prj")


def _write_sidecar_crs(path: Path, crs: pyproj.CRS | None) -> None:
    prj = _sidecar(path)
    if crs is None:
        prj.unlink(missing_ok=True)  # a stale .prj would tag these points with another cloud's CRS
        return
    with replaced_atomically(prj) as tmp:
        tmp.write_text(crs.to_wkt() + "\n", encoding="utf-8")


def _read_sidecar_crs(path: Path) -> pyproj.CRS | None:
    prj = _sidecar(path)
    if not prj.exists():
        return None
    try:
        return pyproj.CRS.from_user_input(prj.read_text(encoding="utf-8").strip())
    except (OSError, UnicodeDecodeError, pyproj.exceptions.CRSError) as exc:
        raise CloudFileError(prj, f"the CRS sidecar of {path.name} is not WKT pyproj can read: {exc}") from exc


def _metres_per_unit(crs: pyproj.CRS | None) -> tuple[float, float]:
    """Metres per horizontal and vertical unit; a degree counts as METRES_PER_DEGREE, no CRS as metres."""
    if crs is None:
        return 1.0, 1.0
    try:
        units = crs_units(crs)
        return units.horizontal_m, units.vertical_m
    except CloudError:
        vertical = [a.unit_conversion_factor for a in crs.axis_info if a.direction == "up"]
        return METRES_PER_DEGREE, vertical[0] if vertical else 1.0


def _attribute_arrays(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-point columns named as in ATTRIBUTE_DTYPES (CloudCompare's `scalar_` prefix dropped), flattened."""
    attributes = {}
    colours = columns.get("colors")  # Open3D reads a PLY's red, green, blue as one N×3 array
    if colours is not None and colours.ndim == 2 and colours.shape[1] == 3 and colours.dtype == np.uint16:
        columns = {**columns, "red": colours[:, 0], "green": colours[:, 1], "blue": colours[:, 2]}
    for key, values in columns.items():
        name = key.lower().removeprefix("scalar_")
        values = np.asarray(values)
        if name in ATTRIBUTE_DTYPES and name not in attributes and values.size == len(values):
            attributes[name] = values.reshape(-1)
    return attributes


# --- LAS and LAZ (laspy with lazrs) --------------------------------------------------------------

# Point format 6 (LAS 1.4) has gps_time, 8-bit classes and a WKT CRS; 7 adds RGB, used when the cloud has
# colour. The attributes LAS lacks ride as extra bytes. LAS intensity is an integer 0..65535; other
# intensities also go into `intensity_f32`. Fields a cloud lacks are written as zeros, and zeros throughout
# are read as absent, except the return number and count, which LAS 1.4 requires to be at least 1: a
# cloud without them is written as single returns (1 of 1).
_LAS_POINT_FORMAT = 6
_LAS_POINT_FORMAT_RGB = 7
_LAS_RGB = ("red", "green", "blue")
_LAS_RETURNS = ("return_number", "number_of_returns")
_LAS_MAX_RETURN = 15  # 4 bits in point formats 6 to 10
_LAS_EXTRA = ("snr", "velocity", "variance", "sigma", "sensor", "frame")
_LAS_FLOAT_INTENSITY = "intensity_f32"
_LAS_PRECISION_M = 0.001  # the coordinate grid step: a millimetre, whatever the CRS's unit
_INT32_REACH = 2**31 - 2


# Points decoded per read: 2 M points are ~80 MB of raw records, never the whole file at once (a
# 30 M-point file held whole as a laspy record costs 1.2 GB next to the float64 coordinates).
_LAS_CHUNK_POINTS = 2_000_000


def _read_las(path: Path) -> _Read:
    """Read in chunks straight into float64 xyz and the attribute arrays (no whole-file laspy record)."""
    import laspy

    with path.open("rb") as f:
        if f.read(4) != b"LASF":
            raise CloudFileError(path, "is not a LAS/LAZ file: it does not start with 'LASF'")
    with laspy.open(path) as reader:
        header = reader.header
        declared = header.point_count
        extra = set(header.point_format.extra_dimension_names)
        dims = set(header.point_format.dimension_names)
        # attribute name → the LAS dimension it is read from
        sources = {
            "intensity": _LAS_FLOAT_INTENSITY if _LAS_FLOAT_INTENSITY in extra else "intensity",
            "classification": "classification",
            **({"time": "gps_time"} if "gps_time" in dims else {}),  # as stored: GPS week or adjusted standard time
            **{name: name for name in _LAS_RGB + _LAS_RETURNS if name in dims},
        }
        sources.update({name: name for name in _LAS_EXTRA if name in extra})
        xyz = np.empty((declared, 3), dtype=np.float64)
        columns: dict[str, np.ndarray] = {}
        start = 0
        for chunk in reader.chunk_iterator(_LAS_CHUNK_POINTS):
            stop = start + len(chunk)
            if stop > declared:
                break
            xyz[start:stop, 0], xyz[start:stop, 1], xyz[start:stop, 2] = chunk.x, chunk.y, chunk.z
            for name, dim in sources.items():
                values = np.asarray(chunk[dim])
                if name not in columns:
                    columns[name] = np.empty(declared, dtype=values.dtype)
                columns[name][start:stop] = values
            start = stop
        crs = header.parse_crs()
    if start != declared:
        raise CloudFileError(path, f"the header declares {declared} points but {start} could be read")
    if not columns:  # no points at all: the columns still exist, empty
        columns = {name: np.empty(0) for name in sources}
    extras = {name: columns.pop(name) for name in _LAS_EXTRA if name in columns}
    # Every LAS point has these fields; one that is zero throughout was never filled in (class 0 is "never
    # classified"), so it is left out rather than passed on as data.
    attributes = {name: values for name, values in columns.items() if values.any()}
    if all(np.all(attributes.get(name, 0) <= 1) for name in _LAS_RETURNS):  # single returns: the default
        attributes = {name: values for name, values in attributes.items() if name not in _LAS_RETURNS}
    attributes.update(extras)
    return xyz, attributes, crs


def _las_grid(lo: np.ndarray, hi: np.ndarray, crs: pyproj.CRS | None) -> tuple[np.ndarray, np.ndarray]:
    """Offsets and scales: a millimetre grid about whole units near the centre, coarser only where int32
    cannot reach the cloud's extent (`lo`, `hi`: its bounding box)."""
    horizontal_m, vertical_m = _metres_per_unit(crs)
    scales = np.array(
        [10.0 ** math.floor(math.log10(_LAS_PRECISION_M / m) + 1e-9) for m in (horizontal_m, horizontal_m, vertical_m)]
    )
    offsets = np.floor(0.5 * (lo + hi))
    reach = np.maximum(hi - offsets, offsets - lo)
    while (reach / scales > _INT32_REACH).any():
        scales = np.where(reach / scales > _INT32_REACH, scales * 10.0, scales)
    return offsets, scales


def _write_las(cloud: PointCloud, tmp: Path, compress: bool, keep: np.ndarray | None = None) -> None:
    import laspy

    attributes = cloud.attributes
    world = cloud.world_xyz
    # The points written, chunk by chunk of _LAS_CHUNK_POINTS: a slice, or the index of `keep`'s points in it.
    starts = range(0, len(cloud), _LAS_CHUNK_POINTS)
    if keep is None:
        chunks = [slice(start, start + _LAS_CHUNK_POINTS) for start in starts]
    else:
        chunks = [start + np.flatnonzero(keep[start : start + _LAS_CHUNK_POINTS]) for start in starts]
        chunks = [index for index in chunks if len(index)]
    intensity = attributes.get("intensity")
    lossless = intensity is None or all(_whole_uint16(intensity[index]) for index in chunks)
    coloured = any(name in attributes for name in _LAS_RGB)
    header = laspy.LasHeader(point_format=_LAS_POINT_FORMAT_RGB if coloured else _LAS_POINT_FORMAT, version="1.4")
    extra = [name for name in _LAS_EXTRA if name in attributes] + ([] if lossless else [_LAS_FLOAT_INTENSITY])
    header.add_extra_dims(
        [laspy.ExtraBytesParams(name, ATTRIBUTE_DTYPES.get(name, np.dtype(np.float32))) for name in extra]
    )
    lo = np.min([world[index].min(axis=0) for index in chunks], axis=0)
    hi = np.max([world[index].max(axis=0) for index in chunks], axis=0)
    header.offsets, header.scales = _las_grid(lo, hi, cloud.crs)
    if cloud.crs is not None:
        header.add_crs(cloud.crs)
    # In chunks of _LAS_CHUNK_POINTS: never a whole-file laspy record (or selected copy) beside the cloud.
    records = (
        _las_points(
            header,
            world[index],
            {name: v[index] for name, v in attributes.items()},
            intensity if intensity is None else intensity[index],
            lossless,
        )
        for index in chunks
    )
    with (
        laspy.open(str(tmp), mode="w", header=header, do_compress=compress) as writer,
        _prefetched(records) as prepared,
    ):
        for points in prepared:
            writer.write_points(points)


def _whole_uint16(values: np.ndarray) -> bool:
    """Whether every value is an integer LAS intensity (0..65535) exactly."""
    return bool(np.all((values >= 0) & (values <= 65535) & (np.round(values) == values)))


def _las_points(header, world: np.ndarray, attributes: dict[str, np.ndarray], intensity, lossless: bool):
    """One chunk of `_write_las`'s points as a laspy record."""
    import laspy

    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(len(world), header=header))
    grid = np.round((world - header.offsets) / header.scales).astype(np.int32)
    las.X, las.Y, las.Z = grid[:, 0], grid[:, 1], grid[:, 2]
    if intensity is not None:
        las.intensity = np.clip(np.nan_to_num(np.round(intensity)), 0, 65535).astype(np.uint16)
        if not lossless:
            las[_LAS_FLOAT_INTENSITY] = intensity
    if "classification" in attributes:
        las.classification = attributes["classification"]
    if "time" in attributes:
        las.gps_time = attributes["time"]
    for name in _LAS_RGB:
        if name in attributes:
            las[name] = attributes[name]
    single = np.ones(len(world), dtype=np.uint8)
    returns = np.clip(attributes.get("return_number", single), 1, _LAS_MAX_RETURN)
    las.return_number = returns
    las.number_of_returns = np.clip(attributes.get("number_of_returns", single), returns, _LAS_MAX_RETURN)
    for name in _LAS_EXTRA:
        if name in attributes:
            las[name] = attributes[name]
    return las.points


# --- PLY and PCD (Open3D's tensor API, which keeps named attributes) -----------------------------


_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def _ply_point_count(path: Path) -> int:
    """The vertex count a PLY header declares, after checking a binary file is long enough to hold it:
    Open3D fills a truncated file's missing points with whatever was in memory, and says so only on stderr."""
    with path.open("rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    lines = head[: end if end >= 0 else len(head)].decode("latin-1").splitlines()
    if not lines or lines[0].strip() != "ply":
        raise CloudFileError(path, "is not a PLY file: it does not start with 'ply'")
    if end < 0:
        raise CloudFileError(path, "its PLY header has no end_header line")
    body = end + len(b"end_header") + (2 if head[end + 10 : end + 12] == b"\r\n" else 1)
    binary = any(
        line.split()[:2] in (["format", "binary_little_endian"], ["format", "binary_big_endian"]) for line in lines
    )
    elements: list[list] = []  # [name, count, bytes per row or None when a row holds lists]
    for line in lines:
        words = line.split()
        if words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0])
        elif words[:1] == ["property"] and elements and elements[-1][2] is not None:
            elements[-1][2] = None if words[1] == "list" else elements[-1][2] + _PLY_SIZES.get(words[1], 0)
    vertices = next((count for name, count, _ in elements if name == "vertex"), None)
    if vertices is None:
        raise CloudFileError(path, "its PLY header declares no vertex element")
    if binary and all(size is not None for _, _, size in elements):
        _check_length(path, vertices, body + sum(count * size for _, count, size in elements))
    elif not binary:
        _check_rows(path, vertices, body, sum(count for _, count, _ in elements))
    return vertices


def _check_length(path: Path, points: int, needed: int) -> None:
    size = path.stat().st_size
    if size < needed:
        raise CloudFileError(path, f"is truncated: {points} points need {needed} bytes, the file has {size}")


def _check_rows(path: Path, points: int, body: int, rows: int) -> None:
    """An ASCII body holds one row a line; Open3D pads a short one with zeros, so count them first."""
    with path.open("rb") as f:
        f.seek(body)
        found = sum(1 for line in f if line.strip())
    if found < rows:
        raise CloudFileError(path, f"is truncated: {points} points need {rows} rows, the file has {found}")


def _pcd_point_count(path: Path) -> int:
    """The point count a PCD header declares, after checking an uncompressed body can hold it."""
    with path.open("rb") as f:
        head = f.read(1 << 16)
    fields: dict[str, list[str]] = {}
    body, offset = None, 0
    for line in head.splitlines(keepends=True):
        offset += len(line)
        words = line.decode("latin-1").split()
        if words and not words[0].startswith("#"):
            fields[words[0].upper()] = words[1:]
        if words[:1] == ["DATA"]:
            body = offset
            break
    if "FIELDS" not in fields:
        raise CloudFileError(path, "is not a PCD file: its header has no FIELDS line")
    if body is None:
        raise CloudFileError(path, "its PCD header has no DATA line")
    try:
        points = int(fields["POINTS"][0]) if "POINTS" in fields else int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        counts = fields.get("COUNT") or ["1"] * len(fields["SIZE"])
        row = sum(int(size) * int(count) for size, count in zip(fields["SIZE"], counts, strict=True))
    except (KeyError, IndexError, ValueError):
        raise CloudFileError(path, "its PCD header gives no point count or field sizes") from None
    kind = fields["DATA"][0].lower() if fields["DATA"] else ""
    if kind == "binary":
        _check_length(path, points, body + points * row)
    elif kind == "ascii":
        _check_rows(path, points, body, points)
    return points


def _read_open3d(path: Path, count_points: Callable[[Path], int]) -> _Read:
    import open3d as o3d

    declared = count_points(path)
    if declared == 0:
        return np.empty((0, 3)), {}, None
    # Open3D answers a file it cannot parse with an empty cloud and a warning: the counts catch that.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.t.io.read_point_cloud(str(path))
    found = len(pcd.point.positions) if "positions" in pcd.point else 0
    if found != declared:
        problem = f"the header declares {declared} points but Open3D read {found}: corrupt or truncated"
        raise CloudFileError(path, problem)
    xyz = pcd.point.positions.numpy().astype(np.float64)
    columns = {key: pcd.point[key].numpy() for key in pcd.point if key != "positions"}
    return xyz, _attribute_arrays(columns), None


def _write_open3d(cloud: PointCloud, tmp: Path) -> None:
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(cloud.world_xyz)))
    for name, values in cloud.attributes.items():
        pcd.point[name] = o3d.core.Tensor(np.ascontiguousarray(values.reshape(-1, 1)))
    # Binary: Open3D's ASCII writers round float64 coordinates to a few decimals.
    if not o3d.t.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False):
        raise OSError("Open3D refused to write the file")


# --- text: x y z [more columns], whitespace or comma separated -----------------------------------
#
# Lines starting with '#' or '//' are comments. The first line may name the columns ("# x y z intensity",
# "X,Y,Z,Intensity", CloudCompare's "//X Y Z"): then x, y and z are found by name, and columns named like an
# attribute (ATTRIBUTE_DTYPES, with or without CloudCompare's "scalar_") become one. Without names the first
# three columns are x y z and the rest are ignored (samp12.txt's fourth column is the ISPRS label).

_COMMENT = ("#", "//")
_TEXT_PRECISION_M = 1e-4  # decimals written: a tenth of a millimetre in the CRS's unit


def _split(line: str, comma: bool) -> list[str]:
    return [word.strip() for word in line.split(",")] if comma else line.split()


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _column_names(first: str) -> list[str] | None:
    stripped = first.strip()
    for mark in _COMMENT:
        stripped = stripped.removeprefix(mark)
    names = [word.lower() for word in stripped.replace(",", " ").split()]
    if {"x", "y", "z"} <= set(names) and not any(_is_number(name) for name in names):
        return names
    return None


def _read_text(path: Path) -> _Read:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise CloudFileError(path, "is not a text file (it is not UTF-8)") from None
    named = [(number, line) for number, line in enumerate(lines, 1) if line.strip()]
    names = _column_names(named[0][1]) if named else None
    rows = [(n, line) for n, line in named[1 if names else 0 :] if not line.lstrip().startswith(_COMMENT)]
    if not rows:
        return np.empty((0, 3)), {}, None
    comma = "," in rows[0][1]
    width = len(names) if names else len(_split(rows[0][1], comma))
    if width < 3:
        raise CloudFileError(path, f"line {rows[0][0]} has {width} column(s); x y z needs 3")
    try:
        table = np.loadtxt([line for _, line in rows], delimiter="," if comma else None, ndmin=2)
    except ValueError:
        table = None
    if table is None or table.shape[1] != width:
        raise CloudFileError(path, _text_problem(rows, comma, width))
    if not names:
        return table[:, :3].copy(), {}, None
    xyz = table[:, [names.index(axis) for axis in "xyz"]]
    return xyz, _attribute_arrays({name: table[:, i] for i, name in enumerate(names)}), None


def _text_problem(rows: list[tuple[int, str]], comma: bool, width: int) -> str:
    """Why np.loadtxt refused the rows: the first line with the wrong column count or a non-number."""
    for number, line in rows:
        words = _split(line, comma)
        if len(words) != width:
            return f"line {number} has {len(words)} column(s), expected {width}"
        bad = next((word for word in words if not _is_number(word)), None)
        if bad is not None:
            return f"line {number}: {bad!r} is not a number"
    return "its columns cannot be read as numbers"


def _write_text(cloud: PointCloud, tmp: Path) -> None:
    horizontal_m, vertical_m = _metres_per_unit(cloud.crs)
    decimals = [max(0, math.ceil(-math.log10(_TEXT_PRECISION_M / m) - 1e-9)) for m in (horizontal_m, vertical_m)]
    formats = [f"%.{decimals[0]}f", f"%.{decimals[0]}f", f"%.{decimals[1]}f"]
    columns = [cloud.world_xyz]
    for values in cloud.attributes.values():
        kind = values.dtype
        formats.append("%d" if kind.kind in "ui" else "%.17g" if kind == np.float64 else "%.9g")
        columns.append(values.reshape(-1, 1).astype(np.float64))
    names = ["x", "y", "z", *cloud.attributes]
    np.savetxt(tmp, np.hstack(columns), fmt=formats, header=" ".join(names), comments="# ", encoding="utf-8")


_FORMATS: dict[str, _Format] = {
    ".las": _Format("LAS", _read_las, partial(_write_las, compress=False), False, writes_subsets=True),
    ".laz": _Format("LAZ", _read_las, partial(_write_las, compress=True), False, writes_subsets=True),
    ".ply": _Format("PLY", partial(_read_open3d, count_points=_ply_point_count), _write_open3d, True),
    ".pcd": _Format("PCD", partial(_read_open3d, count_points=_pcd_point_count), _write_open3d, True),
    ".xyz": _Format("text", _read_text, _write_text, True),
    ".txt": _Format("text", _read_text, _write_text, True),
}
