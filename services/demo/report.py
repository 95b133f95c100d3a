"""The demo's report: one HTML file an operator opens offline (issue 13, "What it writes", report.html).

`write_report(out_dir)` reads what `skyfuse demo` wrote into `out_dir` (the
plan, each agent's track and clouds, the DEM, summary.json; the layout is the
demo's contract in its brief) and writes `out_dir/report.html`. The file
stands alone: figures are PNG data URIs drawn by matplotlib's Agg renderer,
the style sheet is inline, and there is no script. Its sections:

- the mission: state, duration, and how many checks passed;
- the plan on the region: each agent's part, the no-fly zones, the tracks flown;
- the clouds coloured by agent before and after registration: top views of a
  random sample (`CLOUD_SAMPLE_POINTS` in all), and profiles across the
  border between two agents' parts, drawn from every point of a thin strip,
  where a GNSS bias of 1–3 m shows as two surfaces apart, or a roof edge twice;
- the DEM's hillshade beside its traversability layer;
- the summary's tables (agents, the map), its checks, and the mission's timeline.

The demo writes the report also after a failed check, so a missing or damaged
input never stops it: the panel that needed the file says what is missing
instead. Every map panel is drawn in the map CRS about one origin, so the
panels line up. Each LAZ file is read once, in chunks: the sample for the top
views and, at full density, the points near part borders for the profiles.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from mapping.atomic import replaced_atomically

REPORT_NAME = "report.html"
CLOUD_SAMPLE_POINTS = 2_000_000  # binned for the two top views together: 2 m pixels over a square kilometre
BAND_HALF_WIDTH_M = 30.0  # points this near a border between two parts are kept at full density, for the profiles
PROFILE_LENGTH_M = 40.0
PROFILE_HALF_WIDTHS_M = (1.0, 2.5)  # the strip's half width; the wider one when the narrow strip holds few points
PROFILE_MIN_POINTS = 100
CELL_M = 2.0  # the grid on which the overlap is found and compared
EDGE_SLOPE = 0.5  # a rise of 1 m per 2 m cell: a roof edge or a wall, where a horizontal shift shows
ROOF_ROUGHNESS_M = 0.5  # the heights in a cell of a roof beside an edge span less than this; a crown's more
PROFILE_CANDIDATES = 2000  # cells tried for a profile's centre: enough to find the roofs in a border's overlap
READ_CHUNK_POINTS = 1_000_000
# matplotlib's tab10 without its red, which marks the no-fly zones
AGENT_COLOURS = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
NO_FLY_COLOUR = "#d62728"
DPI = 100
PNG_COMPRESSION = 3  # zlib level: a third of the time of the default 6, for a few per cent more bytes


class Unavailable(Exception):
    """An input a panel needs is missing or damaged; the message names the file and says why, for the panel."""


# --- the report --------------------------------------------------------------------------------------


def write_report(out_dir: Path) -> Path:
    """Write `out_dir/report.html` from the demo's files in `out_dir`, atomically; returns its path.

    Only a folder that does not exist or cannot be written raises (OSError):
    missing or damaged inputs become notes in the panels that needed them.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise FileNotFoundError(f"{out_dir}: no such folder")
    demo = Demo.read(out_dir)
    clouds = Clouds(demo)
    sections = [
        _section("Plan and flown tracks", lambda: _plan_panel(demo)),
        _section("Clouds by agent, before and after registration", lambda: _cloud_panel(demo, clouds)),
        _section("Across part borders: a GNSS bias shows here", lambda: _profile_panel(demo, clouds)),
        _section("Terrain: hillshade and traversability", lambda: _terrain_panel(demo)),
        _section("Agents and the map", lambda: _tables(demo)),
        _section("Checks", lambda: _checks(demo)),
        _section("Timeline", lambda: _timeline_panel(demo)),
    ]
    page = _page(demo, sections)
    path = out_dir / REPORT_NAME
    with replaced_atomically(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path


def _section(title: str, draw: Callable[[], str]) -> str:
    """One section of the page; an input it cannot use turns its body into a note saying so."""
    try:
        body = draw()
    except Unavailable as exc:
        body = _note(str(exc))
    except Exception as exc:  # an input damaged in a way not foreseen: the rest of the report must still be written
        body = _note(f"this panel could not be drawn: {type(exc).__name__}: {exc}")
    return f"<section>\n<h2>{html.escape(title)}</h2>\n{body}\n</section>"


def _note(text: str) -> str:
    return f'<p class="missing">{html.escape(text)}</p>'


def _notes(texts: list[str]) -> str:
    return "\n".join(_note(t) for t in texts)


# --- the inputs --------------------------------------------------------------------------------------


@dataclass
class Demo:
    """What the report knows of the demo's folder before it draws: the summary, the plan, agents and frame."""

    root: Path
    summary: dict | None
    summary_problem: str | None
    plan: list[dict] | None  # plan.geojson's features
    plan_problem: str | None
    agents: list[str]
    crs: Any  # pyproj.CRS of the map, or None when no file tells it
    origin: tuple[float, float] | None  # the map-CRS easting and northing drawn as (0, 0)

    @classmethod
    def read(cls, root: Path) -> Demo:
        summary, summary_problem = _try(lambda: _summary(root))
        plan, plan_problem = _try(lambda: _features(root, "plan.geojson"))
        agents = _agent_names(root, summary, plan)
        try:
            crs = _map_crs(root, agents, plan)
            origin = _plot_origin(root, agents, plan, crs)
        except Exception:  # a region pyproj cannot place: the map panels say they lack a CRS, the rest is drawn
            crs, origin = None, None
        return cls(root, summary, summary_problem, plan, plan_problem, agents, crs, origin)

    def colour(self, agent: str) -> str:
        index = self.agents.index(agent) if agent in self.agents else len(self.agents)
        return AGENT_COLOURS[index % len(AGENT_COLOURS)]

    def rel(self, path: Path) -> str:
        """`path` as the operator sees it in the folder: agents/fw0/raw.laz."""
        try:
            return str(path.relative_to(self.root))
        except ValueError:
            return str(path)

    def agent_rows(self) -> dict[str, dict]:
        rows = (self.summary or {}).get("agents") or []
        return {row["agent"]: row for row in rows if isinstance(row, dict) and "agent" in row}

    def reference_agent(self) -> str | None:
        """The agent the others are compared with: the one that flew with the smallest GNSS bias (the map's anchor)."""
        rows = self.agent_rows()

        def bias(agent: str) -> float:
            vector = rows.get(agent, {}).get("gnss_bias_enu_m")
            try:
                return float(np.linalg.norm(np.asarray(vector, dtype=float)))
            except (TypeError, ValueError):
                return math.inf

        return min(self.agents, key=lambda a: (bias(a), self.agents.index(a)), default=None)

    def to_plot(self, geom):
        """A lon/lat shapely geometry in the map CRS, about the plotting origin."""
        import shapely

        from mapping.geo import geometry_lonlat2utm

        if self.crs is None or self.origin is None:
            raise Unavailable("no file tells the map's CRS (dem.tif, map.laz, the agents' clouds, plan.geojson)")
        x0, y0 = self.origin
        return shapely.transform(geometry_lonlat2utm(shapely.force_2d(geom), self.crs), lambda xy: xy - (x0, y0))

    def parts(self) -> dict[str, Any]:
        """Each agent's part of the region (the union of its leaves' parts), in plot coordinates."""
        import shapely

        if self.plan is None:
            raise Unavailable(self.plan_problem or "plan.geojson is missing")
        parts: dict[str, list] = {}
        for feature in self.plan:
            props = feature.get("properties") or {}
            if props.get("role") == "part" and props.get("agent"):
                parts.setdefault(props["agent"], []).append(self.to_plot(_shape(feature, "plan.geojson")))
        return {agent: shapely.union_all(geoms) for agent, geoms in parts.items()}

    def axis_labels(self, ax) -> None:
        x0, y0 = self.origin or (0.0, 0.0)
        name = self.crs.name if self.crs is not None else "CRS unknown"
        ax.set_xlabel(f"easting − {x0:,.0f} m ({name})")
        ax.set_ylabel(f"northing − {y0:,.0f} m")
        ax.set_aspect("equal")


def _try(read: Callable[[], Any]) -> tuple[Any, str | None]:
    try:
        return read(), None
    except Unavailable as exc:
        return None, str(exc)


def _json(root: Path, name: str) -> Any:
    path = root / name
    if not path.is_file():
        raise Unavailable(f"{name} is missing")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise Unavailable(f"{name} cannot be read: {exc}") from exc


# summary.json's sections and what each must be (the demo's contract); a missing one is only missing
SUMMARY_SECTIONS = {"mission": dict, "agents": list, "map": dict, "checks": list, "timeline": list}


def _summary(root: Path) -> dict:
    summary = _json(root, "summary.json")
    if not isinstance(summary, dict):
        raise Unavailable(f"summary.json holds {_json_kind(summary)}, not an object")
    for key, kind in SUMMARY_SECTIONS.items():
        if summary.get(key) is not None and not isinstance(summary[key], kind):
            found = _json_kind(summary[key])
            raise Unavailable(f"summary.json's {key!r} is {found}, not {_json_kind(kind())}")
    return summary


def _json_kind(value: Any) -> str:
    """What a JSON value is, in JSON's words."""
    kinds = {bool: "true or false", dict: "an object", list: "a list", str: "a string", type(None): "null"}
    return kinds.get(type(value), "a number")


def _features(root: Path, name: str) -> list[dict]:
    collection = _json(root, name)
    features = collection.get("features") if isinstance(collection, dict) else None
    if not isinstance(features, list):
        raise Unavailable(f"{name} is not a GeoJSON FeatureCollection")
    kept = [f for f in features if isinstance(f, dict) and isinstance(f.get("geometry"), dict)]
    return [{**f, "properties": f.get("properties") if isinstance(f.get("properties"), dict) else {}} for f in kept]


def _agent_names(root: Path, summary: dict | None, plan: list[dict] | None) -> list[str]:
    """Every agent any input names, in the summary's order, then the plan's, then the folders'."""
    names = [row.get("agent") for row in (summary or {}).get("agents") or [] if isinstance(row, dict)]
    names += [f["properties"].get("agent") for f in plan or [] if f["properties"].get("role") == "part"]
    folder = root / "agents"
    names += sorted(p.name for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
    return list(dict.fromkeys(str(n) for n in names if n))


def _map_crs(root: Path, agents: list[str], plan: list[dict] | None):
    """The map CRS: the clouds', else the DEM's, else the region's UTM zone (the one the plan was made in)."""
    import pyproj

    clouds = [root / "map.laz"] + [root / "agents" / a / name for a in agents for name in ("registered.laz", "raw.laz")]
    for path in clouds:
        try:
            crs = _las_header(path, path.name)[1]
        except Unavailable:
            continue
        if crs is not None:
            return crs
    try:
        import rasterio

        with rasterio.open(root / "dem.tif") as tif:
            if tif.crs is not None:
                return pyproj.CRS.from_wkt(tif.crs.to_wkt())
    except Exception:  # no DEM, or one without a CRS: the region decides
        pass
    region = _region(plan)
    if region is not None:
        from mapping.geo import utm_crs_for_geometry

        return utm_crs_for_geometry(region)
    return None


def _shape(feature: dict, name: str):
    """A GeoJSON feature's geometry as shapely's; Unavailable, naming the file, when it is damaged."""
    import shapely

    try:
        return shapely.geometry.shape(feature["geometry"])
    except Exception as exc:  # shapely raises its own kinds and ValueError, TypeError, KeyError for bad JSON
        raise Unavailable(f"{name} holds a damaged geometry: {type(exc).__name__}: {exc}") from exc


def _region(plan: list[dict] | None):

    for feature in plan or []:
        if feature["properties"].get("role") == "region":
            try:
                return _shape(feature, "plan.geojson")
            except Unavailable:  # the plan panel says so when it draws it
                return None
    return None


def _plot_origin(root: Path, agents: list[str], plan: list[dict] | None, crs) -> tuple[float, float] | None:
    """The region's south-west corner in the map CRS, else the first cloud's, rounded down to 10 m: UTM numbers
    are too large to read on an axis. None without either (the DEM's corner will do)."""
    import laspy

    region = _region(plan)
    west = south = math.nan
    if region is not None and crs is not None:
        from mapping.geo import geometry_lonlat2utm

        west, south, _, _ = geometry_lonlat2utm(region, crs).bounds
    for path in [root / "agents" / a / f"{stage}.laz" for a in agents for stage in Clouds.STAGES]:
        if math.isfinite(west) and math.isfinite(south):
            break
        try:
            with laspy.open(path) as reader:
                west, south = (float(v) for v in reader.header.mins[:2])
        except Exception:  # missing or damaged: the next one
            continue
    if not (math.isfinite(west) and math.isfinite(south)):
        return None
    return (math.floor(west / 10.0) * 10.0, math.floor(south / 10.0) * 10.0)


# --- the clouds --------------------------------------------------------------------------------------


def _las_header(path: Path, name: str):
    """(point count, CRS or None) from a LAS/LAZ header, without reading the points; `name` is the file's in
    the messages."""
    import laspy

    if not path.is_file():
        raise Unavailable(f"{name} is missing")
    try:
        with laspy.open(path) as reader:
            return int(reader.header.point_count), reader.header.parse_crs()
    except Exception as exc:  # laspy raises its own kinds, and OSError, for a damaged file
        raise Unavailable(f"{name} cannot be read: {exc}") from exc


@dataclass
class CloudSample:
    """One LAZ file, read once: a random sample for the top views, and every point near the part borders."""

    count: int
    sample: np.ndarray  # N×3, plot coordinates
    near_borders: np.ndarray  # M×3, plot coordinates


@dataclass(frozen=True)
class BandMask:
    """An area rasterised on CELL_M cells: a million points are tested by indexing, not one by one by GEOS."""

    west: float
    south: float
    inside: np.ndarray  # (ny, nx) bool, row 0 the south edge

    @classmethod
    def of(cls, area) -> BandMask:
        import shapely

        west, south, east, north = area.bounds
        nx, ny = int((east - west) // CELL_M) + 1, int((north - south) // CELL_M) + 1
        x, y = np.meshgrid(west + (np.arange(nx) + 0.5) * CELL_M, south + (np.arange(ny) + 0.5) * CELL_M)
        # cells the area touches at all, so that no point within it is lost to the cells' size
        return cls(west, south, shapely.intersects_xy(area.buffer(CELL_M * 0.71), x, y))

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        col = np.floor((xyz[:, 0] - self.west) / CELL_M).astype(np.int64)
        row = np.floor((xyz[:, 1] - self.south) / CELL_M).astype(np.int64)
        ny, nx = self.inside.shape
        valid = (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
        keep = np.zeros(len(xyz), dtype=bool)
        keep[valid] = self.inside[row[valid], col[valid]]
        return keep


@dataclass
class Clouds:
    """Each agent's raw and registered cloud, read on first use, with what could not be read."""

    demo: Demo
    _read: dict[tuple[str, str], CloudSample | str] = field(default_factory=dict)
    _borders: BandMask | None = None
    _prepared: bool = False
    _profiles: tuple[list[Profile], list[str]] | None = None

    STAGES = ("raw", "registered")

    def get(self, agent: str, stage: str) -> CloudSample:
        """The agent's `stage` cloud, or Unavailable saying why not."""
        self._read_all()
        value = self._read.get((agent, stage), f"agents/{agent}/{stage}.laz is missing")
        if isinstance(value, str):
            raise Unavailable(value)
        return value

    def border_band(self):
        """The strips along the borders between parts whose points are kept whole, or None without a plan."""
        if not self._prepared:
            try:
                import shapely

                parts = self.demo.parts()
                lines = [
                    shapely.intersection(a.boundary, b.buffer(1.0))
                    for i, a in enumerate(parts.values())
                    for b in list(parts.values())[i + 1 :]
                ]
                band = shapely.union_all([line.buffer(BAND_HALF_WIDTH_M) for line in lines if line.length > 1.0])
                self._borders = None if band.is_empty else BandMask.of(band)
            except Unavailable:
                self._borders = None
            self._prepared = True
        return self._borders

    def _read_all(self) -> None:
        if self._read:
            return
        demo = self.demo
        counts: dict[tuple[str, str], int] = {}
        for agent in demo.agents:
            for stage in self.STAGES:
                path = demo.root / "agents" / agent / f"{stage}.laz"
                try:
                    counts[(agent, stage)] = _las_header(path, demo.rel(path))[0]
                except Unavailable as exc:
                    self._read[(agent, stage)] = str(exc)
        fraction = min(1.0, CLOUD_SAMPLE_POINTS / max(1, sum(counts.values())))
        band = self.border_band()
        for (agent, stage), _ in counts.items():
            path = demo.root / "agents" / agent / f"{stage}.laz"
            try:
                self._read[(agent, stage)] = self._sample(path, fraction, band)
            except Unavailable as exc:
                self._read[(agent, stage)] = f"{demo.rel(path)} cannot be read: {exc}"

    def _sample(self, path: Path, fraction: float, band: BandMask | None) -> CloudSample:
        import laspy

        rng = np.random.default_rng(0)
        samples, near = [], []
        try:
            with laspy.open(path) as reader:
                count = int(reader.header.point_count)
                x0, y0 = self.demo.origin or (0.0, 0.0)  # None only when no cloud's header could be read
                for chunk in reader.chunk_iterator(READ_CHUNK_POINTS):
                    xyz = np.column_stack([np.asarray(chunk.x) - x0, np.asarray(chunk.y) - y0, np.asarray(chunk.z)])
                    samples.append(xyz[rng.random(len(xyz)) < fraction])
                    if band is not None:
                        near.append(xyz[band.contains(xyz)])
        except Exception as exc:  # a damaged or truncated LAZ: laspy and lazrs raise their own kinds
            raise Unavailable(str(exc)) from exc
        if count == 0:
            raise Unavailable("it holds no points")
        empty = np.empty((0, 3))
        return CloudSample(count, np.concatenate(samples or [empty]), np.concatenate(near or [empty]))


# --- the panels --------------------------------------------------------------------------------------


def _figure(**kwargs):
    """A matplotlib Figure outside pyplot: no global state, drawn by Agg when saved as PNG."""
    from matplotlib.figure import Figure

    return Figure(dpi=DPI, **kwargs)


def _img(fig, alt: str) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, pil_kwargs={"compress_level": PNG_COMPRESSION})
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _agent_handles(demo: Demo, agents: list[str], **style) -> list:
    from matplotlib.lines import Line2D

    style = {"marker": "o", "ls": "none", "ms": 7, **style}
    return [Line2D([], [], color=demo.colour(a), label=a, **style) for a in agents]


def _add_polygon(ax, geom, **style) -> None:
    from shapely.plotting import patch_from_polygon

    for polygon in getattr(geom, "geoms", [geom]):
        if polygon.geom_type == "Polygon" and not polygon.is_empty:
            ax.add_patch(patch_from_polygon(polygon, **style))
            style.pop("label", None)  # one legend entry per call


def _plan_panel(demo: Demo) -> str:
    if demo.plan is None:
        raise Unavailable(f"the plan cannot be drawn: {demo.plan_problem}")
    notes: list[str] = []
    region = _region(demo.plan)
    west, south, east, north = demo.to_plot(region).bounds if region is not None else (0.0, 0.0, 1.0, 1.0)
    # as tall as the region, beside a legend of about 4 in
    height = float(np.clip(8.0 * (north - south) / max(east - west, 1.0) + 1.2, 4.0, 9.0))
    fig = _figure(figsize=(13.0, height), layout="constrained")
    ax = fig.add_subplot()
    for feature in demo.plan:
        props = feature.get("properties") or {}
        role, agent = props.get("role"), props.get("agent")
        try:
            geom = demo.to_plot(_shape(feature, "plan.geojson"))
        except Unavailable as exc:  # one damaged feature: the others are still drawn
            notes.append(f"{exc} (role {role!r})")
            continue
        if role == "part" and agent:
            colour = demo.colour(agent)
            _add_polygon(ax, geom, facecolor=colour, alpha=0.22, edgecolor=colour, lw=1.0)
        elif role == "region":
            _add_polygon(ax, geom, facecolor="none", edgecolor="black", lw=1.5, label="region")
        elif role == "no-fly":
            style = dict(facecolor=NO_FLY_COLOUR, alpha=0.35, edgecolor=NO_FLY_COLOUR, hatch="//", label="no-fly")
            _add_polygon(ax, geom, **style)
        elif role == "start" and agent:
            ax.plot(geom.x, geom.y, marker="^", ms=10, color=demo.colour(agent), mec="black", ls="none")
    flown = []
    for agent in demo.agents:
        path = demo.root / "agents" / agent / "track.geojson"
        try:
            name = demo.rel(path)
            lines = [demo.to_plot(_shape(f, name)) for f in _features(demo.root, name)]
        except Unavailable as exc:
            notes.append(f"{agent}'s track: {exc}")
            continue
        length = 0.0
        for line in lines:
            if line.geom_type in ("LineString", "MultiLineString") and not line.is_empty:
                for part in getattr(line, "geoms", [line]):
                    xy = np.asarray(part.coords)
                    ax.plot(xy[:, 0], xy[:, 1], color=demo.colour(agent), lw=1.1)
                length += line.length
        flown.append((agent, length))
    handles = _legend_entries(demo, ax, flown)
    fig.legend(handles=handles, loc="outside right upper", fontsize=9, frameon=False)
    ax.autoscale_view()
    demo.axis_labels(ax)
    ax.set_title("each agent's part (filled) and the track it flew (line)")
    return _img(fig, "the plan on the region with the flown tracks") + _notes(notes)


def _legend_entries(demo: Demo, ax, flown: list[tuple[str, float]]) -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    rows = demo.agent_rows()
    lengths = dict(flown)
    entries = []
    for agent in demo.agents:
        row = rows.get(agent, {})
        what = ", ".join(str(row[k]) for k in ("platform", "sensor") if row.get(k))
        label = f"{agent}" + (f" ({what})" if what else "")
        if agent in lengths:
            label += f", flew {lengths[agent] / 1000:.2f} km"
        entries.append(Line2D([], [], color=demo.colour(agent), lw=6, alpha=0.5, label=label))
    handles, labels = ax.get_legend_handles_labels()
    areas = {label: h for h, label in zip(handles, labels) if isinstance(h, Patch)}  # one entry per kind of area
    take_off = Line2D([], [], marker="^", ms=9, color="white", mec="black", ls="none", label="take-off")
    return [*entries, *areas.values(), take_off]


def _cloud_panel(demo: Demo, clouds: Clouds) -> str:
    if not demo.agents:
        raise Unavailable("no agent is named in summary.json or plan.geojson, and agents/ is missing")
    notes: list[str] = []
    layers: dict[str, list[tuple[str, np.ndarray]]] = {stage: [] for stage in Clouds.STAGES}
    totals = dict.fromkeys(Clouds.STAGES, 0)
    for stage in Clouds.STAGES:
        for agent in demo.agents:
            try:
                cloud = clouds.get(agent, stage)
            except Unavailable as exc:
                notes.append(str(exc))
                continue
            layers[stage].append((demo.colour(agent), cloud.sample))
            totals[stage] += cloud.count
    drawn = [xyz for stage in layers.values() for _, xyz in stage if len(xyz)]
    if not drawn:
        raise Unavailable("no cloud could be read: " + "; ".join(notes))
    everything = np.concatenate(drawn)
    bounds = (*everything[:, :2].min(axis=0), *everything[:, :2].max(axis=0))
    width, height = bounds[2] - bounds[0], bounds[3] - bounds[1]
    fig = _figure(figsize=(14, float(np.clip(6.2 * height / max(width, 1.0) + 1.3, 3.5, 9.0))), layout="constrained")
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    titles = ("before registration (raw.laz)", "after registration (registered.laz)")
    for ax, stage, title in zip(axes, Clouds.STAGES, titles):
        image, extent, cell = _top_view(layers[stage], bounds)
        ax.imshow(image, extent=extent, origin="lower", interpolation="nearest")
        shown = sum(len(xyz) for _, xyz in layers[stage])
        ax.set_title(f"{title}\n{totals[stage]:,} points; a sample of {shown:,} in {cell:.1f} m pixels", fontsize=10)
        _draw_parts_outline(demo, ax)
        demo.axis_labels(ax)
    for label, line in _profile_lines(demo, clouds):
        for ax in axes:
            ax.plot(line[:, 0], line[:, 1], color="black", lw=1.8)
            ax.annotate(label, line[-1], textcoords="offset points", xytext=(4, 4), fontsize=10, weight="bold")
    handles = _agent_handles(demo, demo.agents, marker="s")
    fig.legend(handles=handles, loc="outside right upper", frameon=False)
    caption = (
        "<p>Seen from above, each pixel has the colour of the agents whose points fall in it (mixed where clouds "
        "overlap), shaded by the highest point's height so buildings and trees stand out. Dashed: the parts; "
        "A, B…: the profiles below.</p>"
    )
    return (
        caption + _img(fig, "top views of the clouds coloured by agent, before and after registration") + _notes(notes)
    )


def _top_view(layers: list[tuple[str, np.ndarray]], bounds: tuple) -> tuple[np.ndarray, tuple, float]:
    """An RGBA image of clouds seen from above: each pixel the mean colour of its points' agents, shaded by the
    hillshade of the highest point; transparent where no point fell. Returns it, its extent and its pixel size."""
    from matplotlib.colors import LightSource, to_rgb

    west, south, east, north = bounds
    points = sum(len(xyz) for _, xyz in layers)
    # fine enough for the figure, coarse enough that a pixel holds about four points of the sample
    cell = max(
        max(east - west, north - south) / 700.0, math.sqrt(4.0 * (east - west) * (north - south) / max(points, 1))
    )
    nx, ny = int((east - west) // cell) + 1, int((north - south) // cell) + 1
    weight = np.zeros(nx * ny)
    colour = np.zeros((nx * ny, 3))
    top = np.full(nx * ny, -np.inf)
    for name, xyz in layers:
        index = ((xyz[:, 1] - south) // cell).astype(np.int64) * nx + ((xyz[:, 0] - west) // cell).astype(np.int64)
        counts = np.bincount(index, minlength=nx * ny)
        weight += counts
        colour += counts[:, None] * np.asarray(to_rgb(name))
        np.maximum.at(top, index, xyz[:, 2])
    seen = weight > 0
    colour[seen] /= weight[seen, None]
    height = np.where(seen, top, np.min(top[seen]) if seen.any() else 0.0)
    colour, height, seen = _filled_holes(colour.reshape(ny, nx, 3), height.reshape(ny, nx), seen.reshape(ny, nx))
    colour, height, seen = colour.reshape(-1, 3), height, seen.reshape(-1)
    # LightSource reads row 0 as the north edge; this image's row 0 is the south one
    shade = LightSource(azdeg=315, altdeg=45).hillshade(height[::-1], dx=cell, dy=cell)[::-1].reshape(-1)
    image = np.zeros((nx * ny, 4))
    image[:, :3] = colour * (0.55 + 0.45 * shade[:, None])
    image[:, 3] = seen
    return image.reshape(ny, nx, 4), (west, west + nx * cell, south, south + ny * cell), cell


def _filled_holes(colour: np.ndarray, height: np.ndarray, seen: np.ndarray):
    """Empty pixels with at least five seen neighbours of eight take their mean: a sparse cloud's sample leaves
    such holes inside what it covers, while its edges, and true gaps wider than a pixel, stay empty."""
    ny, nx = seen.shape
    padded = [np.pad(a, [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2)) for a in (colour, height, seen.astype(float))]
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
    shifted = lambda a, dy, dx: a[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx]
    neighbours = sum(shifted(padded[2], dy, dx) for dy, dx in offsets)
    hole = ~seen & (neighbours >= 5)
    if not hole.any():
        return colour, height, seen
    total = np.maximum(neighbours, 1.0)
    mean_colour = sum(shifted(padded[0], dy, dx) * shifted(padded[2], dy, dx)[..., None] for dy, dx in offsets)
    mean_height = sum(shifted(padded[1], dy, dx) * shifted(padded[2], dy, dx) for dy, dx in offsets)
    colour, height = colour.copy(), height.copy()
    colour[hole] = (mean_colour / total[..., None])[hole]
    height[hole] = (mean_height / total)[hole]
    return colour, height, seen | hole


def _draw_parts_outline(demo: Demo, ax) -> None:
    try:
        parts = demo.parts()
    except Unavailable:
        return
    for geom in parts.values():
        _add_polygon(ax, geom, facecolor="none", edgecolor="0.35", lw=0.6, ls="--")


# --- profiles across part borders ----------------------------------------------------------------------


@dataclass
class Profile:
    """A line across the border of `agent`'s part and `partner`'s, where the two clouds overlap."""

    agent: str
    partner: str
    centre: np.ndarray  # (2,), plot coordinates
    direction: np.ndarray  # (2,), unit
    why: str

    @property
    def line(self) -> np.ndarray:
        half = 0.5 * PROFILE_LENGTH_M * self.direction
        return np.array([self.centre - half, self.centre + half])


def _pairs(demo: Demo) -> list[tuple[str, str, Any]]:
    """(agent, partner, border): each agent but the reference, with the neighbour of the smallest GNSS bias."""
    import shapely

    parts = demo.parts()
    reference = demo.reference_agent()
    ranking = [reference] + [a for a in demo.agents if a != reference]
    pairs, seen = [], set()
    for agent in ranking[1:]:
        if agent not in parts:
            continue
        for partner in ranking:
            if partner == agent or partner not in parts or frozenset((agent, partner)) in seen:
                continue
            border = shapely.intersection(parts[partner].boundary, parts[agent].buffer(1.0))
            if border.length > 1.0:
                pairs.append((agent, partner, border))
                seen.add(frozenset((agent, partner)))
                break
    return pairs


def _profiles(demo: Demo, clouds: Clouds) -> tuple[list[Profile], list[str]]:
    """Where to cut each pair's profile, chosen on the raw clouds; and why a pair has none."""
    if clouds._profiles is None:
        profiles, notes = [], []
        for agent, partner, border in _pairs(demo):
            try:
                a, p = clouds.get(agent, "raw").near_borders, clouds.get(partner, "raw").near_borders
                profiles.append(_profile_place(agent, partner, a, p, border))
            except Unavailable as exc:
                notes.append(f"{agent} against {partner}: {exc}")
        clouds._profiles = (profiles, notes)
    return clouds._profiles


def _profile_lines(demo: Demo, clouds: Clouds) -> list[tuple[str, np.ndarray]]:
    try:
        profiles, _ = _profiles(demo, clouds)
    except Unavailable:
        return []
    return [(chr(ord("A") + i), p.line) for i, p in enumerate(profiles)]


def _profile_place(agent: str, partner: str, a: np.ndarray, p: np.ndarray, border) -> Profile:
    """Where to cut the profile of `agent`'s points `a` against `partner`'s `p` (both: their points near the border).

    The candidates are the cells both clouds hold. A candidate scores the share of a profile through it that
    runs over such cells, and more where the partner's surface has an edge there (the lowest point per cell
    rises by EDGE_SLOPE: a tree, seen through, rises less), and most where the top beside that edge is flat,
    as a roof is: a horizontal shift then shows as the edge drawn twice. The line runs up that edge, or, on
    flat ground, across the border.
    """

    if len(a) == 0 or len(p) == 0:
        raise Unavailable("no points near their common border")
    lo = np.minimum(a[:, :2].min(axis=0), p[:, :2].min(axis=0))
    span = np.maximum(a[:, :2].max(axis=0), p[:, :2].max(axis=0)) - lo
    nx, ny = int(span[0] // CELL_M) + 1, int(span[1] // CELL_M) + 1

    def cells(xyz: np.ndarray) -> np.ndarray:
        ij = ((xyz[:, :2] - lo) // CELL_M).astype(np.int64)
        return ij[:, 1] * nx + ij[:, 0]

    count_p = np.bincount(cells(p), minlength=nx * ny)
    both = (np.bincount(cells(a), minlength=nx * ny) >= 2) & (count_p >= 2)
    if not both.any():
        raise Unavailable("their clouds do not overlap near the border")
    lowest, highest = np.full(nx * ny, np.inf), np.full(nx * ny, -np.inf)
    np.minimum.at(lowest, cells(p), p[:, 2])
    np.maximum.at(highest, cells(p), p[:, 2])
    surface = np.where(count_p > 0, lowest, np.nan).reshape(ny, nx)
    roughness = np.where(count_p >= 3, highest - lowest, np.inf)
    grad_y, grad_x = np.gradient(surface, CELL_M)
    slope = np.nan_to_num(np.hypot(grad_x, grad_y).reshape(-1))

    candidates = np.flatnonzero(both)
    if len(candidates) > PROFILE_CANDIDATES:
        candidates = np.sort(np.random.default_rng(2).choice(candidates, PROFILE_CANDIDATES, replace=False))
    rows, cols = np.divmod(candidates, nx)
    centres = lo + (np.column_stack([cols, rows]) + 0.5) * CELL_M
    direction = _border_normals(border, centres)
    edge = slope[candidates] >= EDGE_SLOPE
    uphill = np.column_stack([grad_x.reshape(-1)[candidates], grad_y.reshape(-1)[candidates]])
    direction[edge] = uphill[edge] / slope[candidates][edge, None]

    def lookup(grid: np.ndarray, xy: np.ndarray, outside):
        ij = ((xy - lo) // CELL_M).astype(np.int64)
        valid = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
        flat = np.where(valid, ij[..., 1] * nx + ij[..., 0], 0)
        return np.where(valid, grid[flat], outside)

    flat_top = edge & (lookup(roughness, centres + 2.0 * CELL_M * direction, np.inf) < ROOF_ROUGHNESS_M)
    along = np.linspace(-0.5 * PROFILE_LENGTH_M, 0.5 * PROFILE_LENGTH_M, 21)
    line = centres[:, None, :] + along[None, :, None] * direction[:, None, :]
    covered = lookup(both, line, False).mean(axis=1)
    best = int(np.argmax(covered * (1.0 + edge + 2.0 * flat_top) + 1e-3 * slope[candidates]))
    why = "up a roof's edge" if flat_top[best] else "up an edge" if edge[best] else "across the border"
    return Profile(agent, partner, centres[best], direction[best], why)


def _border_normals(border, xy: np.ndarray) -> np.ndarray:
    """Unit normals of the border (a lineal geometry) at its points nearest `xy` (N×2), smoothed over 20 m:
    the partition's borders step along its grid."""
    import shapely

    lines = [g for g in shapely.get_parts(border) if g.geom_type in ("LineString", "LinearRing", "MultiLineString")]
    merged = shapely.line_merge(shapely.union_all(lines)) if lines else None
    if merged is None or merged.is_empty:
        return np.tile([1.0, 0.0], (len(xy), 1))
    where = shapely.line_locate_point(merged, shapely.points(xy))
    ahead = shapely.get_coordinates(shapely.line_interpolate_point(merged, where + 10.0))
    behind = shapely.get_coordinates(shapely.line_interpolate_point(merged, where - 10.0))
    tangent = ahead - behind
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    return np.where(length > 1e-6, normal / np.maximum(length, 1e-12), [1.0, 0.0])


def _strip(profile: Profile, xyz: np.ndarray, half_width: float) -> np.ndarray:
    """The points within `half_width` of the profile's line: (distance along it, height)."""
    offset = xyz[:, :2] - profile.centre
    along = offset @ profile.direction
    across = offset @ np.array([-profile.direction[1], profile.direction[0]])
    keep = (np.abs(along) <= 0.5 * PROFILE_LENGTH_M) & (np.abs(across) <= half_width)
    return np.column_stack([along[keep] + 0.5 * PROFILE_LENGTH_M, xyz[keep, 2]])


def _height_offset(a: np.ndarray, p: np.ndarray) -> tuple[float, int] | None:
    """The median, over the cells both clouds hold, of the difference of their mean heights: a vertical bias."""
    if len(a) == 0 or len(p) == 0:
        return None
    lo = np.minimum(a[:, :2].min(axis=0), p[:, :2].min(axis=0))
    keys = [(np.floor((xyz[:, :2] - lo) / CELL_M).astype(np.int64) @ np.array([1, 1 << 32])) for xyz in (a, p)]
    means = []
    for key, xyz in zip(keys, (a, p)):
        unique, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        means.append((unique, np.bincount(inverse, xyz[:, 2]) / counts, counts))
    (ua, za, ca), (up, zp, cp) = means
    common, ia, ip = np.intersect1d(ua, up, return_indices=True)
    good = (ca[ia] >= 2) & (cp[ip] >= 2)
    if not good.any():
        return None
    return float(np.median(za[ia][good] - zp[ip][good])), int(good.sum())


def _profile_panel(demo: Demo, clouds: Clouds) -> str:
    profiles, notes = _profiles(demo, clouds)
    if not profiles:
        raise Unavailable("no profile: " + ("; ".join(notes) if notes else "no two agents' parts share a border"))
    fig = _figure(figsize=(14, 3.6 * len(profiles) + 0.4), layout="constrained")
    axes = fig.subplots(len(profiles), 2, squeeze=False)
    offsets: dict[tuple[str, str], tuple[float, int] | None] = {}
    for index, (profile, row) in enumerate(zip(profiles, axes)):
        label = chr(ord("A") + index)
        heights = []
        for ax, stage, when in zip(row, Clouds.STAGES, ("before registration", "after registration")):
            try:
                a = clouds.get(profile.agent, stage).near_borders
                p = clouds.get(profile.partner, stage).near_borders
            except Unavailable as exc:
                ax.text(0.5, 0.5, str(exc), ha="center", va="center", wrap=True, transform=ax.transAxes)
                notes.append(str(exc))
                continue
            for half_width in PROFILE_HALF_WIDTHS_M:
                strips = {
                    agent: _strip(profile, xyz, half_width) for agent, xyz in ((profile.partner, p), (profile.agent, a))
                }
                if min(len(s) for s in strips.values()) >= PROFILE_MIN_POINTS:
                    break
            # the denser cloud first, so that the sparser one stays visible on top of it
            for agent, strip in sorted(strips.items(), key=lambda item: -len(item[1])):
                size = float(np.clip(1500.0 / max(len(strip), 1), 4.0, 14.0))  # a sparse cloud's points larger
                ax.scatter(strip[:, 0], strip[:, 1], s=size, lw=0, color=demo.colour(agent), alpha=0.75, label=agent)
                heights.append(strip[:, 1])
            offset = _height_offset(a, p)
            offsets[(label, stage)] = offset
            said = f"median Δz {offset[0]:+.2f} m" if offset else "no common cells"
            ax.set_title(f"{label}, {when}: {profile.agent} against {profile.partner} ({said})", fontsize=10)
            ax.set_xlabel(f"along profile {label}, {profile.why} (m), strip ±{half_width:g} m")
            ax.set_ylabel("height (m, map CRS)")
            ax.grid(alpha=0.3)
        if heights:
            everything = np.concatenate(heights)
            low, high = np.percentile(everything, [0.5, 99.5]) if len(everything) else (0.0, 1.0)
            pad = max(1.0, 0.1 * (high - low))
            for ax in row:
                ax.set_ylim(low - pad, high + pad)
                ax.set_xlim(0, PROFILE_LENGTH_M)
        row[1].legend(handles=_agent_handles(demo, [profile.partner, profile.agent]), loc="best", fontsize=9)
    caption = (
        "<p>Each profile cuts the two clouds across the border of two agents' parts, where both saw the ground "
        "(its line is drawn on the top views above). Before registration the agent's GNSS bias shows as two surfaces "
        "apart, or an edge drawn twice; after, they lie on one another. Δz compares the clouds' mean heights in "
        f"{CELL_M:g} m cells within {BAND_HALF_WIDTH_M:g} m of the border.</p>"
    )
    table = _offset_table(profiles, offsets)
    return caption + _img(fig, "profiles across part borders, before and after registration") + table + _notes(notes)


def _offset_table(profiles: list[Profile], offsets: dict[tuple[str, str], tuple[float, int] | None]) -> str:
    """The profiles' Δz as text too: the page can be searched, and a test can read it."""

    def show(offset: tuple[float, int] | None) -> str:
        return "—" if offset is None else f"{offset[0]:+.2f} m ({offset[1]:,} cells)"

    rows = []
    for index, profile in enumerate(profiles):
        label = chr(ord("A") + index)
        rows.append(
            f"<tr><td>{label}</td><td>{html.escape(profile.agent)} − {html.escape(profile.partner)}</td>"
            f"<td>{show(offsets.get((label, 'raw')))}</td><td>{show(offsets.get((label, 'registered')))}</td>"
            f"<td>{html.escape(profile.why)}</td></tr>"
        )
    head = "<tr><th>profile</th><th>Δz of</th><th>before</th><th>after</th><th>where</th></tr>"
    return f'<table class="offsets">\n<thead>{head}</thead>\n<tbody>\n' + "\n".join(rows) + "\n</tbody>\n</table>"


# --- terrain -----------------------------------------------------------------------------------------


def _terrain_panel(demo: Demo) -> str:
    from matplotlib.colors import LightSource
    from matplotlib.patches import Patch

    from services.terrain_files import UNKNOWN_COLOUR

    elevation, traversability, extent, pixel, step = _read_dem(demo)
    finite = np.isfinite(elevation)
    if not finite.any():
        raise Unavailable("dem.tif has no cell with an elevation")
    shade = LightSource(azdeg=315, altdeg=45).hillshade(
        np.where(finite, elevation, np.nanmin(elevation)), vert_exag=1.0, dx=pixel, dy=pixel
    )
    width, height = extent[1] - extent[0], extent[3] - extent[2]
    fig = _figure(figsize=(14, float(np.clip(6.0 * height / max(width, 1.0) + 1.3, 3.5, 9.0))), layout="constrained")
    left, right = fig.subplots(1, 2, sharex=True, sharey=True)
    left.imshow(np.where(finite, shade, np.nan), cmap="gray", extent=extent, interpolation="nearest")
    tint = left.imshow(elevation, cmap="terrain", alpha=0.35, extent=extent, interpolation="nearest")
    fig.colorbar(tint, ax=left, label="elevation (m)", shrink=0.85)
    native = pixel / step
    left.set_title(f"hillshade, {native:g} m cells" + (f" (1 in {step} drawn)" if step > 1 else ""))
    if traversability is None:
        right.text(0.5, 0.5, "dem.tif has no traversability band", ha="center", transform=right.transAxes)
    else:
        colours = _colormap("RdYlGn").with_extremes(bad=UNKNOWN_COLOUR)
        image = right.imshow(traversability, cmap=colours, vmin=0, vmax=1, extent=extent, interpolation="nearest")
        fig.colorbar(image, ax=right, label="traversability (0 blocked, 1 free)", shrink=0.85)
        unknown = float(np.isnan(traversability).mean())
        right.legend(
            handles=[Patch(color=UNKNOWN_COLOUR, label=f"unknown ({unknown:.0%} of cells)")],
            loc="lower right",
            fontsize=9,
        )
        right.set_title("traversability")
    for ax in (left, right):
        _draw_parts_outline(demo, ax)
        demo.axis_labels(ax)
    return _img(fig, "the DEM's hillshade beside its traversability layer")


def _colormap(name: str):
    import matplotlib

    return matplotlib.colormaps[name]


def _read_dem(demo: Demo) -> tuple[np.ndarray, np.ndarray | None, tuple, float, int]:
    """Elevation and traversability (NaN where nodata) decimated for drawing, their extent, the drawn cell size,
    and the decimation step."""
    import rasterio

    path = demo.root / "dem.tif"
    if not path.is_file():
        raise Unavailable("dem.tif is missing")
    try:
        with rasterio.open(path) as tif:
            names = list(tif.descriptions)
            step = max(1, math.ceil(max(tif.height, tif.width) / 1200))  # no more cells than the figure has pixels

            def band(name: str, default: int) -> np.ndarray | None:
                index = names.index(name) + 1 if name in names else default
                if index > tif.count:
                    return None
                data = tif.read(index, masked=True)[::step, ::step]
                return np.ma.filled(data.astype(np.float64), np.nan)

            elevation, traversability = band("elevation", 1), band("traversability", 3)
            west, south, east, north = tif.bounds
            pixel = abs(tif.transform.a) * step
    except rasterio.errors.RasterioError as exc:
        raise Unavailable(f"dem.tif cannot be read: {exc}") from exc
    if demo.origin is None:
        demo.origin = (math.floor(west / 10.0) * 10.0, math.floor(south / 10.0) * 10.0)
    x0, y0 = demo.origin
    return elevation, traversability, (west - x0, east - x0, south - y0, north - y0), pixel, step


# --- tables ------------------------------------------------------------------------------------------


def _number(digits: int, unit: str = "") -> Callable[[Any], str]:
    def show(value: Any) -> str:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            return "—" if value is None else html.escape(str(value))
        return f"{value:,.{digits}f}{unit}"

    return show


def _vector(value: Any) -> str:
    try:
        return ", ".join(f"{float(v):+.2f}" for v in value)
    except (TypeError, ValueError):
        return "—" if value is None else html.escape(str(value))


def _text(value: Any) -> str:
    return "—" if value is None else html.escape(str(value))


def _percent(value: Any) -> str:
    return _number(1, " %")(value * 100 if isinstance(value, int | float) and not isinstance(value, bool) else value)


AGENT_COLUMNS = (
    ("agent", "agent", _text),
    ("platform", "platform", _text),
    ("sensor", "sensor", _text),
    ("points", "points", _number(0)),
    ("area (ha)", "area_ha", _number(2)),
    ("GNSS bias e, n, u (m)", "gnss_bias_enu_m", _vector),
    ("correction e, n, u (m)", "correction_enu_m", _vector),
    ("registration", "registration_state", _text),
    ("residual before (m)", "residual_before_m", _number(2)),
    ("residual after (m)", "residual_after_m", _number(2)),
    ("ground RMSE (m)", "ground_rmse_m", _number(3)),
)
MAP_COLUMNS = (
    ("versions", "versions", _number(0)),
    ("final version", "final_version", _text),
    ("points", "points", _number(0)),
    ("free region covered", "coverage_free", _percent),
    ("ground RMSE (m)", "ground_rmse_m", _number(3)),
    ("robot's version", "robot_version", _text),
)


def _table(columns, rows: list[dict], first_cell: Callable[[dict], str] | None = None) -> str:
    head = "".join(f"<th>{html.escape(title)}</th>" for title, _, _ in columns)
    body = []
    for row in rows:
        cells = [show(row.get(key)) for _, key, show in columns]
        if first_cell is not None:
            cells[0] = first_cell(row)
        body.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n" + "\n".join(body) + "\n</tbody>\n</table>"


def _tables(demo: Demo) -> str:
    if demo.summary is None:
        raise Unavailable(f"no table: {demo.summary_problem}")
    rows = [r for r in demo.summary.get("agents") or [] if isinstance(r, dict)]

    def swatch(row: dict) -> str:
        agent = str(row.get("agent"))
        return f'<span class="swatch" style="background:{demo.colour(agent)}"></span>{html.escape(agent)}'

    parts = ["<h3>Agents</h3>", _table(AGENT_COLUMNS, rows, swatch) if rows else _note("summary.json lists no agent")]
    parts.append(
        '<p class="legend">The residual is the registration\'s error against the truth; before registration it is '
        "the agent's bias. The ground RMSE compares the map's ground with the world's.</p>"
    )
    parts.append("<h3>The map</h3>")
    fused = demo.summary.get("map")
    parts.append(_table(MAP_COLUMNS, [fused]) if isinstance(fused, dict) else _note("summary.json has no map record"))
    return "\n".join(parts)


def _checks(demo: Demo) -> str:
    if demo.summary is None:
        raise Unavailable(f"no checks: {demo.summary_problem}")
    checks = [c for c in demo.summary.get("checks") or [] if isinstance(c, dict)]
    if not checks:
        return _note("summary.json lists no check")
    rows = []
    for check in sorted(checks, key=lambda c: c.get("goal") is True):  # the checks, then the goals
        ok, goal = check.get("ok") is True, check.get("goal") is True
        word = ("met" if ok else "not met") if goal else ("ok" if ok else "failed")
        verdict = f'<span class="{"ok" if ok else "failed"}">{word}</span>'
        kind = "goal" if goal else "check"
        rows.append(
            f"<tr><td>{verdict}</td><td>{kind}</td><td>{_text(check.get('name'))}</td>"
            f"<td>{_text(check.get('detail'))}</td></tr>"
        )
    head = "<thead><tr><th></th><th></th><th>name</th><th>detail</th></tr></thead>"
    return f'<table class="checks">\n{head}\n<tbody>\n' + "\n".join(rows) + "\n</tbody>\n</table>"


# --- the timeline ------------------------------------------------------------------------------------


def _events(demo: Demo) -> list[dict]:
    if demo.summary is None:
        raise Unavailable(f"no timeline: {demo.summary_problem}")
    events = []
    for event in demo.summary.get("timeline") or []:
        try:
            events.append({**event, "t_s": float(event["t_s"])})
        except (TypeError, KeyError, ValueError):
            continue  # an event without a time cannot be placed
    if not events:
        raise Unavailable("summary.json has no timeline")
    return sorted(events, key=lambda e: e["t_s"])


def _timeline_panel(demo: Demo) -> str:
    events = _events(demo)
    agents = list(dict.fromkeys([*demo.agents, *(e["agent"] for e in events if e.get("agent"))]))
    rows = ["delegation", *agents, "map versions", "mission"]
    level = {name: len(rows) - 1 - i for i, name in enumerate(rows)}
    end = max(e["t_s"] for e in events)
    fig = _figure(figsize=(14, 0.55 * len(rows) + 1.6), layout="constrained")
    ax = fig.add_subplot()
    open_leaves: dict[str, float] = {}
    versions = 0
    for event in events:
        kind, agent, t = event.get("kind"), event.get("agent"), event["t_s"]
        if kind == "leaf-start" and agent:
            open_leaves[agent] = t
        elif kind == "leaf-done" and agent:
            start = open_leaves.pop(agent, 0.0)
            ax.broken_barh([(start, t - start)], (level[agent] - 0.3, 0.6), color=demo.colour(agent))
            ax.text(t, level[agent], f" {t - start:.0f} s", va="center", fontsize=8)
        elif kind == "map-version":
            versions += 1
            ax.vlines(t, level["map versions"] - 0.3, level["map versions"] + 0.3, color="black", lw=1.2)
        elif kind in ("delegation", "mission"):
            row = level["delegation" if kind == "delegation" else "mission"]
            ax.plot(t, row, marker="D", color="black", ms=6)
            ax.annotate(_short(event.get("text")), (t, row), textcoords="offset points", xytext=(6, 4), fontsize=8)
    for agent, start in open_leaves.items():  # started, never done: hatched to the last event
        ax.broken_barh(
            [(start, end - start)],
            (level[agent] - 0.3, 0.6),
            facecolor="none",
            edgecolor=demo.colour(agent),
            hatch="//",
        )
        ax.text(end, level[agent], " not done", va="center", fontsize=8)
    labels = {**{r: r for r in rows}, "map versions": f"map versions ({versions})"}
    ax.set_yticks([level[r] for r in rows], [labels[r] for r in rows])
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.set_xlim(0, max(end * 1.08, 1.0))
    ax.set_xlabel("seconds since the goal was submitted")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title("the mission: delegation, each agent's leaf (bar, from start to done), map versions (ticks)")
    listing = "\n".join(
        f"<tr><td>{e['t_s']:.1f}</td><td>{_text(e.get('kind'))}</td><td>{_text(e.get('agent'))}</td><td>{_text(e.get('text'))}</td></tr>"
        for e in events
    )
    table = (
        f"<details><summary>all {len(events)} events</summary>\n<table>\n"
        "<thead><tr><th>t (s)</th><th>kind</th><th>agent</th><th>text</th></tr></thead>\n"
        f"<tbody>\n{listing}\n</tbody>\n</table>\n</details>"
    )
    return _img(fig, "the mission's timeline") + "\n" + table


def _short(text: Any, limit: int = 40) -> str:
    text = "" if text is None else str(text)
    return text if len(text) <= limit else text[: limit - 1] + "…"


# --- the page ----------------------------------------------------------------------------------------

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 1.5em auto; max-width: 1420px;
       padding: 0 1em; color: #222; }
h1 { margin-bottom: 0.2em; }
h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }
img { max-width: 100%; height: auto; display: block; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
td { font-variant-numeric: tabular-nums; }
td:first-child { white-space: nowrap; }
.missing { background: #fff4ce; border-left: 4px solid #d8a300; padding: 0.5em 0.8em; }
.ok { color: #1a7f37; font-weight: 600; }
.failed { color: #c62828; font-weight: 600; }
.swatch { display: inline-block; width: 0.9em; height: 0.9em; margin-right: 0.4em; vertical-align: -0.1em;
          border-radius: 2px; }
.legend, .meta { color: #555; font-size: 0.92em; }
dl.mission { display: grid; grid-template-columns: max-content auto; gap: 0.2em 1em; }
dl.mission dt { font-weight: 600; }
dl.mission dd { margin: 0; }
"""


def _page(demo: Demo, sections: list[str]) -> str:
    mission = (demo.summary or {}).get("mission") or {}
    title = f"skyfuse demo: {mission.get('goal') or mission.get('id') or demo.root.name}"
    written = datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    header = [
        f"<h1>{html.escape(str(title))}</h1>",
        f'<p class="meta">from {html.escape(str(demo.root))}, written {written}</p>',
    ]
    header.append(_mission_block(demo, mission))
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{html.escape(str(title))}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n"
        + "\n".join(header)
        + "\n"
        + "\n".join(sections)
        + "\n</body>\n</html>\n"
    )


def _mission_block(demo: Demo, mission: dict) -> str:
    if demo.summary is None:
        return _note(f"no mission record: {demo.summary_problem}")
    state = str(mission.get("state"))
    every = [c for c in demo.summary.get("checks") or [] if isinstance(c, dict)]
    checks = [c for c in every if c.get("goal") is not True]
    goals = [c for c in every if c.get("goal") is True]
    failed = [str(c.get("name")) for c in checks if c.get("ok") is not True]
    if not checks:
        verdict = "no checks recorded"
    elif failed:
        verdict = f'<span class="failed">{len(failed)} of {len(checks)} checks failed</span>: ' + html.escape(
            ", ".join(failed)
        )
    else:
        verdict = f'<span class="ok">all {len(checks)} checks passed</span>'
    missed = [str(c.get("name")) for c in goals if c.get("ok") is not True]
    if goals:
        verdict += (
            f'; <span class="failed">{len(missed)} of {len(goals)} goals not met</span>: '
            + html.escape(", ".join(missed))
            if missed
            else f'; <span class="ok">all {len(goals)} goals met</span>'
        )
    # services.store.MissionState's ends: done, or failed and aborted; a state on the way is shown plain
    state_class = "ok" if state == "done" else "failed" if state in ("failed", "aborted") else "plain"
    duration = mission.get("duration_s")
    items = [
        ("mission", _text(mission.get("id"))),
        (
            "state",
            f'<span class="{state_class}">{html.escape(state)}</span>'
            + (f" — {_text(mission.get('message'))}" if mission.get("message") else ""),
        ),
        ("duration", _number(1, " s")(duration)),
        ("started / ended", f"{_text(mission.get('started_at'))} / {_text(mission.get('ended_at'))}"),
        ("fleet", _text(mission.get("fleet"))),
        ("checks", verdict),
    ]
    return '<dl class="mission">\n' + "\n".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in items) + "\n</dl>"


# --- re-rendering by hand ----------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """`python -m services.demo.report DIR`: write DIR/report.html again from the demo's files in DIR."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0] in ("-h", "--help"):
        print(
            "usage: python -m services.demo.report DIR   (writes DIR/report.html from the demo's files)",
            file=sys.stderr,
        )
        return 2
    try:
        print(write_report(Path(args[0])))
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
