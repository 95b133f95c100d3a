"""What `skyfuse plan` writes: plan.json (the TST), plan.geojson (for QGIS) and plan.png.

All three are rendered first and written last, staged together and renamed
into place, so a failure never leaves a half-written plan behind; they get
the umask's modes, like every other output.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import shapely

from delegation.keep_out import keep_out_zone
from delegation.plan import AgentRow, PlanResult, default_mission_start
from delegation.planning_frame import PlanningFrame
from delegation.profiles import Fleet
from mapping.atomic import replaced_together
from mapping.geo import LonLat
from tst.model import Node
from tst.serialization import dumps


def write_plan(goal: Node, result: PlanResult, fleet: Fleet, out_dir: Path) -> list[Path]:
    """Write the three plan files into out_dir; returns their paths."""
    contents = {
        "plan.json": dumps(result.plan, "json").encode(),
        "plan.geojson": (json.dumps(plan_geojson(goal, result, fleet), indent=1) + "\n").encode(),
        "plan.png": plan_png(goal, result, fleet),
    }
    out_dir = Path(out_dir)
    written = [out_dir / name for name in contents]
    with replaced_together(written) as stand_ins:
        for stand_in, data in zip(stand_ins, contents.values()):
            stand_in.write_bytes(data)
    return written


def plan_result_from_tree(goal: Node, plan: Node, fleet: Fleet) -> PlanResult:
    """The figures `write_plan` draws, from a delegated plan tree alone (one heard on the bus, say).

    The parts are the leaves' regions, the frame the goal's scan region; each
    agent's cost is the flight time its leaves estimate (`duration_s`), which
    is what its bid was made of.
    """
    scan = next((n for _, n in goal.walk() if n.kind in ("goal", "scan-map") and hasattr(n.params, "region")), None)
    leaves = [n for _, n in plan.walk() if n.kind == "scan-map-single" and n.agent]
    if scan is not None:
        frame = PlanningFrame.for_scan(scan.params.region, scan.params.no_fly)
    else:
        frame = PlanningFrame.around(shapely.union_all([leaf.params.region.to_shapely() for leaf in leaves]))
    parts = {leaf.id: frame.to_metric(leaf.params.region.to_shapely()) for leaf in leaves}
    platforms = {a.id: a.platform for a in fleet.agents}
    rows = []
    for agent in dict.fromkeys(leaf.agent for leaf in leaves):
        mine = [leaf for leaf in leaves if leaf.agent == agent]
        duration = sum(leaf.params.duration_s or 0.0 for leaf in mine)
        rows.append(
            AgentRow(
                agent=agent,
                platform=platforms.get(agent, ""),
                leaves=len(mine),
                sensor=mine[0].params.sensor or "",
                altitude_m=mine[0].params.altitude_m or 0.0,
                area_m2=sum(parts[leaf.id].area for leaf in mine),
                path_length_m=sum(leaf.params.path_length_m or 0.0 for leaf in mine),
                duration_s=duration,
                cost_s=duration,
                coverage_fraction=float("nan"),  # not known from the tree
                keep_out_m=max(leaf.params.keep_out_m or 0.0 for leaf in mine),
                kept_out_m2=sum(leaf.params.kept_out_m2 or 0.0 for leaf in mine),
            )
        )
    start = plan.ts.earliest or default_mission_start(goal)
    return PlanResult(True, plan, start, frame=frame, parts=parts, agents=rows)


def goal_areas(goal: Node):
    """The goal's region and no-fly zones (lon/lat), from whichever node holds them."""
    for _, node in goal.walk():
        p = node.params
        if hasattr(p, "region") and node.kind in ("goal", "scan-map"):
            return p.region.to_shapely(), [a.to_shapely() for a in p.no_fly]
    return None, []


def plan_geojson(goal: Node, result: PlanResult, fleet: Fleet) -> dict:
    """RFC 7946 FeatureCollection in WGS84: region, no-fly zones, each agent's part, path and way home, starts.

    The way home ("homing") runs from the path's last waypoint through the leaf's `homing` bends to the
    agent's start, where RTL lands it: the whole leg flown after the survey.

    Polygons wind as §3.1.6 asks: exteriors counter-clockwise, holes clockwise.
    Positions are 2D: a third coordinate would be read as metres above the
    WGS84 ellipsoid (§3.1.1), while the plan knows heights only above the
    take-off point, so those go into `altitude_above_takeoff_m`.
    """
    features = []

    def add(geom, **props):
        geom = shapely.orient_polygons(shapely.force_2d(geom), exterior_cw=False)
        features.append({"type": "Feature", "geometry": shapely.geometry.mapping(geom), "properties": props})

    region, no_fly = goal_areas(goal)
    if region is not None:
        add(region, role="region", name=goal.label, kept_out_m2=round(result.kept_out_m2, 1))
    for zone in no_fly:
        add(zone, role="no-fly")
    rows = {row.agent: row for row in result.agents}
    for _, leaf in result.plan.walk():
        if leaf.kind != "scan-map-single" or not leaf.agent:
            continue
        p = leaf.params
        add(
            leaf.params.region.to_shapely(),
            role="part",
            agent=leaf.agent,
            node=str(leaf.id),
            name=leaf.label,
            sensor=p.sensor,
            altitude_above_takeoff_m=p.altitude_m,
            area_m2=round(result.parts[leaf.id].area, 1),
            keep_out_m=p.keep_out_m,
            kept_out_m2=round(p.kept_out_m2 or 0.0, 1),
        )
        if len(p.path) >= 2:
            row = rows.get(leaf.agent)
            add(
                shapely.LineString([(w.lon, w.lat) for w in p.path]),
                role="path",
                agent=leaf.agent,
                node=str(leaf.id),
                length_m=round(p.path_length_m or 0.0, 1),
                speed_mps=p.speed_mps,
                swath_m=p.swath_m,
                cost_s=round(row.cost_s, 1) if row else None,
                keep_out_m=p.keep_out_m,
                altitude_above_takeoff_m=p.altitude_m,
            )  # the survey altitude every waypoint is flown at
        if p.path and (home := _home(fleet, leaf.agent)) is not None:
            way = shapely.LineString([(w.lon, w.lat) for w in [p.path[-1], *p.homing]] + [home])
            add(
                way,
                role="homing",
                agent=leaf.agent,
                node=str(leaf.id),
                bends=len(p.homing),
                length_m=round(result.frame.to_metric(way).length, 1),
                keep_out_m=p.keep_out_m,
                altitude_above_takeoff_m=p.altitude_m,
            )
    for agent in fleet.agents:
        add(shapely.Point(agent.start.lon, agent.start.lat), role="start", agent=agent.id, platform=agent.platform)
    return {"type": "FeatureCollection", "features": features}


def _home(fleet: Fleet, agent_id: str) -> LonLat | None:
    """Where the agent took off and comes home to: its start."""
    agent = next((a for a in fleet.agents if a.id == agent_id), None)
    return None if agent is None else LonLat(lon=agent.start.lon, lat=agent.start.lat)


def plan_png(goal: Node, result: PlanResult, fleet: Fleet) -> bytes:
    """A map of the plan in its planning frame: region, holes, no-fly zones, parts by agent, paths."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    frame = result.frame
    region = frame.region
    x0, y0 = region.bounds[0], region.bounds[1]  # plot about a local origin: UTM numbers are large

    def patch(geom, **style):
        verts, codes = [], []
        for poly in getattr(geom, "geoms", [geom]):
            for ring in [poly.exterior, *poly.interiors]:
                xy = np.asarray(ring.coords)[:, :2] - (x0, y0)
                verts.extend(xy)
                codes.extend([MplPath.MOVETO] + [MplPath.LINETO] * (len(xy) - 2) + [MplPath.CLOSEPOLY])
        return PathPatch(MplPath(np.asarray(verts), codes), **style)

    fig, ax = plt.subplots(figsize=(11, 7), dpi=110)
    ax.add_patch(patch(region, facecolor="none", edgecolor="black", lw=1.5, label="region"))
    colours = dict(zip([a.id for a in fleet.agents], plt.get_cmap("tab10").colors * 10))
    for _, leaf in result.plan.walk():
        if leaf.kind != "scan-map-single" or not leaf.agent:
            continue
        colour = colours[leaf.agent]
        ax.add_patch(patch(result.parts[leaf.id], facecolor=colour, alpha=0.25, edgecolor=colour, lw=1))
        if leaf.params.path:
            lon = [w.lon for w in leaf.params.path]
            lat = [w.lat for w in leaf.params.path]
            path = frame.to_metric(shapely.LineString(list(zip(lon, lat))))
            xy = np.asarray(path.coords) - (x0, y0)
            ax.plot(
                xy[:, 0],
                xy[:, 1],
                color=colour,
                lw=0.8,
                label=f"{leaf.agent} ({leaf.params.sensor}, {leaf.params.altitude_m:g} m)",
            )
            if (home := _home(fleet, leaf.agent)) is not None:  # the way home, dashed
                way = [(w.lon, w.lat) for w in [leaf.params.path[-1], *leaf.params.homing]] + [home]
                xy = np.asarray(frame.to_metric(shapely.LineString(way)).coords) - (x0, y0)
                ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=0.8, ls=":")
    for zone in frame.no_fly_zones:
        ax.add_patch(patch(zone, facecolor="red", alpha=0.35, edgecolor="red", hatch="//", label="no-fly"))
    margin = max((row.keep_out_m for row in result.agents), default=0.0)
    if frame.no_fly is not None and margin > 0.0:  # the widest margin kept: parts and paths stay outside this line
        zones = keep_out_zone(frame.no_fly, margin)
        ax.add_patch(patch(zones, facecolor="none", edgecolor="red", ls="--", lw=0.8, label=f"keep-out {margin:g} m"))
    for agent in fleet.agents:
        start = frame.to_metric(shapely.Point(agent.start.lon, agent.start.lat))
        ax.plot(start.x - x0, start.y - y0, marker="^", color=colours[agent.id], mec="black", ms=9)
        ax.annotate(agent.id, (start.x - x0, start.y - y0), textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_xlabel(f"easting − {x0:.0f} m ({frame.crs.name})")
    ax.set_ylabel(f"northing − {y0:.0f} m")
    ax.set_title(f"{goal.label}: {len(result.agents)} agents, makespan {result.makespan_s / 60:.1f} min")
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    ax.legend(unique.values(), unique.keys(), loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
