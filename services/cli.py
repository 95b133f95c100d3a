"""The `skyfuse` command line. Thin: each command parses, calls one function, and prints.

Heavy modules are imported inside the commands so that `--help` is instant.
"""

from __future__ import annotations

import enum
import sys
from datetime import datetime
from pathlib import Path

import typer

from services.cli_help import Group, command_for, config_option
from services.common import EXIT_CODES_HELP, console, fail

app = typer.Typer(
    cls=Group,
    name="skyfuse",
    help="Multi-agent mission and delegation service for heterogeneous UAVs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
tst_app = typer.Typer(cls=Group, help="Task Specification Trees: schema, validation and drawing.", no_args_is_help=True)
app.add_typer(tst_app, name="tst")
from services.radar_cli import radar_app  # noqa: E402  (typer only; its commands import the radar modules)

app.add_typer(radar_app, name="radar")
from services.fly_cli import fly_command  # noqa: E402  (typer only; the command imports the agent)

FLY_EXIT_CODES = "Exit codes: 0 done, 1 bad input or a failed flight, 2 bad usage, 130 Ctrl-C, 143 SIGTERM (either way the vehicle RTLs and nothing is written)."
app.command("fly", cls=command_for("agents.agent:AgentConfig"), epilog=FLY_EXIT_CODES)(fly_command)
from services.sitl_cli import sitl_command  # noqa: E402  (typer only; the command imports agents.sitl)

app.command("sitl", cls=command_for("agents.sitl:SitlConfig"), epilog=EXIT_CODES_HELP)(sitl_command)
from services.serve_cli import SERVE_EXIT_CODES, serve_command  # noqa: E402  (typer only; the command opens the bus)

app.command("serve", cls=command_for(), epilog=SERVE_EXIT_CODES)(serve_command)
from services.submit_cli import SUBMIT_EXIT_CODES, submit_command  # noqa: E402  (typer only; the command opens the bus)

app.command("submit", cls=command_for(), epilog=SUBMIT_EXIT_CODES)(submit_command)
from services.abort_cli import ABORT_EXIT_CODES, abort_command  # noqa: E402  (typer only; the command opens the bus)

app.command("abort", cls=command_for(), epilog=ABORT_EXIT_CODES)(abort_command)
from services.demo_cli import DEMO_EXIT_CODES, demo_command  # noqa: E402  (typer only; the command runs the demo)

app.command("demo", cls=command_for("services.demo.config:DemoConfig"), epilog=DEMO_EXIT_CODES)(demo_command)


def _read_tst(path: Path):
    from services.inputs import InputError, read_tst
    from tst.validate import TSTValidationError

    try:
        return read_tst(path)
    except (InputError, TSTValidationError) as exc:
        fail(str(exc))


PLAN_EXIT_CODES = "Exit codes: 0 planned, 1 bad input, 2 bad usage or a goal that cannot be satisfied."


@app.command(cls=command_for(), epilog=PLAN_EXIT_CODES)
def plan(
    goal: Path = typer.Argument(..., metavar="GOAL", help="Goal TST (.json or .yaml)."),
    fleet: Path = typer.Option(
        ..., "--fleet", "-f", metavar="FILE", help="Fleet file listing agent profiles (.yaml or .json)."
    ),
    out: Path = typer.Option(
        Path("out/plan"), "--out", "-o", metavar="DIR", help="Directory for plan.json, plan.geojson and plan.png."
    ),
    start: str | None = typer.Option(
        None,
        "--start",
        metavar="TIME",
        help="Mission start, ISO 8601 with timezone. Default: the goal's not_before, else now.",
    ),
    config: Path | None = config_option("PlanConfig"),
) -> None:
    """Expand, auction and allocate a goal TST over a fleet; write the plan TST, GeoJSON and a picture.

    Example: skyfuse plan examples/motala/goal.json --fleet examples/motala/fleet.yaml --out out/plan
    """
    from rich import box
    from rich.table import Table

    from delegation.plan import PlanConfig, plan_mission
    from delegation.profiles import Fleet
    from mapping.atomic import check_output_folder
    from services.common import ConfigError, load_config
    from services.goal_reach import reach_problem
    from services.inputs import InputError, read_model
    from services.plan_files import write_plan
    from tst.render import render_tree

    goal_tst = _read_tst(goal)
    try:
        fleet_model = read_model(fleet, Fleet)
        plan_config = load_config(PlanConfig, config)
    except (InputError, ConfigError) as exc:
        fail(str(exc))
    mission_start = _parse_start(start) if start else None
    try:
        check_output_folder(out)
    except OSError as exc:
        fail(f"--out {exc}")
    if problem := reach_problem(goal_tst, fleet_model):
        fail(f"the goal cannot be satisfied: {problem}", code=2)

    out_console = console()
    with console(stderr=True).status(f"delegating {goal_tst.label} over {len(fleet_model.agents)} agents…"):
        result = plan_mission(goal_tst, fleet_model, mission_start, plan_config)
    if not result.ok:
        fail(f"the goal cannot be satisfied: {result.reason}", code=2)

    out_console.print(render_tree(result.plan), markup=False)
    table = Table(
        title=f"plan for {goal_tst.label}, mission start {result.mission_start.isoformat()}", box=box.SIMPLE_HEAD
    )
    columns = (
        "agent",
        "platform",
        "sensor",
        "alt m",
        "area ha",
        "path km",
        "flight min",
        "done at min",
        "coverage",
        "margin m",
        "lost ha",
    )
    for column in columns:
        table.add_column(column, justify="left" if column in ("agent", "platform", "sensor") else "right")
    for row in result.agents:
        table.add_row(
            row.agent,
            row.platform,
            row.sensor,
            f"{row.altitude_m:g}",
            f"{row.area_m2 / 1e4:.2f}",
            f"{row.path_length_m / 1000:.2f}",
            f"{row.duration_s / 60:.1f}",
            f"{row.cost_s / 60:.1f}",
            f"{row.coverage_fraction:.1%}",
            f"{row.keep_out_m:g}",
            f"{row.kept_out_m2 / 1e4:.2f}",
        )
    out_console.print(table)
    for partition in result.partitions:
        out_console.print(
            f"partition: {len(partition.parts)} parts, worst area error {partition.max_area_error:.2%}, "
            f"compactness (Polsby–Popper) min {partition.compactness.min():.2f}"
        )
    if result.kept_out_m2 > 0.0:
        outside = result.kept_out_m2 + sum(row.area_m2 for row in result.agents)
        out_console.print(
            f"keep-out: {result.kept_out_m2 / 1e4:.2f} ha beside the no-fly zones lost to the margin "
            f"({result.kept_out_m2 / outside:.1%} of the ground outside them)"
        )
    try:
        written = write_plan(goal_tst, result, fleet_model, out)
    except OSError as exc:  # disk full, permissions: nothing was written
        fail(f"cannot write the plan into {out}: {exc}")
    out_console.print("wrote " + ", ".join(str(p) for p in written))


class Ground(str, enum.Enum):
    """TerrainConfig.ground: the ground segmentation."""

    smrf = "smrf"
    dbscan = "dbscan"


@app.command(cls=command_for("mapping.terrain.pipeline:TerrainConfig"), epilog=EXIT_CODES_HELP)
def terrain(
    cloud_file: Path = typer.Argument(..., metavar="CLOUD", help="Point cloud: .las, .laz, .ply, .pcd or .xyz."),
    out: Path = typer.Option(
        Path("out/terrain"),
        "--out",
        "-o",
        metavar="DIR",
        help="Directory for dem.tif, mesh.ply, ground.laz, terrain.png.",
    ),
    resolution: float | None = typer.Option(
        None, "--resolution", "-r", metavar="METRES", help="DEM cell size in metres; {default resolution_m}."
    ),
    ground: Ground | None = typer.Option(
        None,
        "--ground",
        "-g",
        help="Ground segmentation: smrf (aerial LiDAR) or dbscan (the radar paper's); {default ground}.",
    ),
    crs: str | None = typer.Option(
        None, "--crs", metavar="CRS", help="CRS for a file that carries none, e.g. EPSG:32633."
    ),
    config: Path | None = config_option("TerrainConfig"),
) -> None:
    """Build terrain layers from a cloud: ground points, a DEM GeoTIFF, a surface mesh and a picture.

    The GeoTIFF's bands: elevation, variance, count, filled, traversability, in the cloud's CRS.

    Example: skyfuse terrain ../shared/data/lidar/autzen_trim.laz --out out/autzen --resolution 1
    """
    from mapping.atomic import check_output_folder
    from mapping.cloud import CloudError
    from mapping.io import CloudFileError, read_cloud
    from mapping.terrain.dem import GridSizeError
    from mapping.terrain.pipeline import TerrainConfig, build_terrain
    from services.common import ConfigError, load_config
    from services.terrain_files import write_terrain

    flags = {"resolution_m": resolution, "ground": None if ground is None else ground.value}
    try:
        terrain_config = load_config(
            TerrainConfig, config, flags=flags, flag_names={"resolution_m": "--resolution", "ground": "--ground"}
        )
    except ConfigError as exc:
        fail(str(exc))
    crs_override = _parse_crs(crs) if crs else None
    try:
        check_output_folder(out)
    except OSError as exc:
        fail(f"--out {exc}")

    out_console = console()
    status = console(stderr=True).status(f"reading {cloud_file}…")
    try:
        with status:
            cloud = read_cloud(cloud_file, crs=crs_override)
            if cloud.crs is None:
                fail(
                    f"{cloud_file}: the file carries no CRS, and a georeferenced DEM needs one; pass --crs, e.g. --crs EPSG:32633"
                )
            result = build_terrain(cloud, terrain_config, progress=lambda step: status.update(f"{step}…"))
            status.update("writing files…")
            written = write_terrain(result, out)
    except (CloudFileError, CloudError, GridSizeError) as exc:
        fail(f"{cloud_file}: {exc}" if str(cloud_file) not in str(exc) else str(exc))
    except OSError as exc:  # disk full, permissions: nothing was written
        fail(f"cannot write the terrain into {out}: {exc}")

    from rich import box
    from rich.table import Table

    table = Table(title=f"terrain of {cloud_file.name} in {result.cloud.crs.name}", box=box.SIMPLE_HEAD)
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for name, value in result.summary().items():
        table.add_row(name, f"{value:,}")
    table.add_row("resolution", f"{terrain_config.resolution_m:g} m")
    out_console.print(table)
    out_console.print("seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in result.seconds.items()))
    ground_share = result.ground.sum() / len(result.ground)
    if ground_share < 0.1:
        hint = (
            "give the drone's sensed ground level as dbscan.sensed_ground_z_m in --config, or use --ground smrf"
            if terrain_config.ground == "dbscan"
            else "check the cloud's CRS units and the SMRF settings"
        )
        console(stderr=True).print(f"[yellow]warning:[/] only {ground_share:.1%} of the points are ground; {hint}")
    out_console.print("wrote " + ", ".join(str(p) for p in written))


class Method(str, enum.Enum):
    """registration.api.METHODS: the registration methods."""

    ipda = "ipda"
    icp = "icp"
    icp_plane = "icp-plane"
    gicp = "gicp"
    ndt = "ndt"


@app.command(cls=command_for(), epilog=EXIT_CODES_HELP)
def register(
    source: Path = typer.Argument(..., metavar="SOURCE", help="Cloud to move: .las, .laz, .ply, .pcd or .xyz."),
    target: Path = typer.Argument(..., metavar="TARGET", help="Cloud to align to, in the same CRS."),
    method: Method = typer.Option(Method.ipda, "--method", help="The registration method."),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="CLOUD", help="The aligned source cloud (.laz, .las, .ply, .pcd, .xyz)."
    ),
    init: Path | None = typer.Option(
        None, "--init", metavar="FILE", help="Initial target-from-source 4×4 transform (text)."
    ),
    truth: Path | None = typer.Option(
        None, "--truth", metavar="FILE", help="Reference 4×4 transform: print e_trans and e_rot."
    ),
    plot: Path | None = typer.Option(
        None, "--plot", metavar="PNG", help="Convergence plot (.png): errors with --truth, else cost."
    ),
    save_transform: Path | None = typer.Option(
        None, "--save-transform", metavar="FILE", help="Write the estimated 4×4 here."
    ),
    param: list[str] = typer.Option(
        [], "--param", "-p", metavar="KEY=VALUE", help="Method parameter, repeatable, e.g. -p r_kd=5; overrides -c."
    ),
    config: Path | None = config_option("The method's config", "-p and the flags"),
    crs: str | None = typer.Option(
        None, "--crs", metavar="CRS", help="CRS for clouds that carry none (both), e.g. EPSG:32633."
    ),
) -> None:
    """Align SOURCE to TARGET and write the aligned source; with --truth, print e_trans and e_rot.

    Example: skyfuse register ../shared/data/registration/source.ply ../shared/data/registration/target.ply
    --method ipda --truth ../shared/data/registration/T_target_source.txt --plot out/conv.png --out out/aligned.laz
    """
    import numpy as np

    from mapping.atomic import check_outputs
    from mapping.cloud import CloudError
    from mapping.io import CloudFileError, read_cloud
    from registration.api import RegistrationError, config_model, transform_cloud
    from registration.api import register as align
    from registration.metrics import transform_errors
    from registration.transform_file import TransformFileError, read_transform
    from services.common import ConfigError, load_config, parse_overrides
    from services.register_files import write_registration

    method = method.value
    model = config_model(method)
    try:
        if unknown := sorted(set(parse_overrides(param)) - set(model.model_fields)):
            fail(f"{method} has no parameter {', '.join(unknown)}; it has {', '.join(model.model_fields)}")
        method_config = load_config(model, config, param)
    except ConfigError as exc:
        fail(f"{method} parameters: {exc}")
    crs_override = _parse_crs(crs) if crs else None
    try:
        check_outputs([out, save_transform, plot])
    except (OSError, ValueError) as exc:
        fail(str(exc))

    status = console(stderr=True).status(f"reading {source.name} and {target.name}…")
    try:
        with status:
            init_matrix = read_transform(init) if init else None
            truth_matrix = read_transform(truth) if truth else None
            source_cloud = read_cloud(source, crs=crs_override)
            target_cloud = read_cloud(target, crs=crs_override)
            status.update(f"registering {len(source_cloud):,} onto {len(target_cloud):,} points with {method}…")
            result = align(source_cloud, target_cloud, method, method_config, init_matrix)
            status.update(f"writing {out}…")
            write_registration(
                transform_cloud(source_cloud, result.transformation),
                out,
                result,
                transform_path=save_transform,
                plot_path=plot,
                truth=truth_matrix,
                initial=init_matrix,
            )
    except (CloudFileError, CloudError, TransformFileError, RegistrationError) as exc:
        fail(str(exc))
    except OSError as exc:  # disk full, permissions: nothing was written
        fail(f"cannot write the outputs: {exc}")

    with np.printoptions(precision=6, suppress=True):
        typer.echo(
            f"{result.method}: {result.iterations} iterations, converged {result.converged}, "
            f"fitness {result.fitness:.4f}, inlier RMSE {result.inlier_rmse:.4f}, {result.seconds:.2f} s"
        )
        typer.echo(f"target-from-source:\n{result.transformation}")
    if truth_matrix is not None:
        e_trans, e_rot = transform_errors(result.transformation, truth_matrix)
        e0_trans, e0_rot = transform_errors(init_matrix if init_matrix is not None else np.eye(4), truth_matrix)
        typer.echo(f"initial e_trans {e0_trans:.4f}, e_rot {e0_rot:.5f} rad")
        typer.echo(f"final   e_trans {e_trans:.4f}, e_rot {e_rot:.5f} rad")
    typer.echo("wrote " + ", ".join(str(p) for p in (out, save_transform, plot) if p))


def _parse_crs(text: str):
    import pyproj

    try:
        return pyproj.CRS.from_user_input(text)
    except pyproj.exceptions.CRSError:
        fail(f"--crs {text!r} is not a CRS pyproj knows, e.g. EPSG:32633")


def _parse_start(text: str) -> datetime:
    try:
        value = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        fail(f"--start {text!r} is not an ISO 8601 time, e.g. 2026-06-12T13:00:00+02:00")
    if value.tzinfo is None:
        fail("--start needs a timezone, e.g. 2026-06-12T13:00:00+02:00")
    return value


@tst_app.command("schema", cls=command_for(), epilog=EXIT_CODES_HELP)
def tst_schema() -> None:
    """Print the JSON Schema of a TST document.

    Example: skyfuse tst schema > tst.schema.json
    """
    import json

    from tst.serialization import json_schema

    sys.stdout.write(json.dumps(json_schema(), indent=2) + "\n")


@tst_app.command("validate", cls=command_for(), epilog=EXIT_CODES_HELP)
def tst_validate(file: Path = typer.Argument(..., metavar="FILE", help="TST file (.json, .yaml or .yml).")) -> None:
    """Check a TST file; each error names the node's path and the field. Exit 1 if invalid.

    Example: skyfuse tst validate examples/motala/goal.json
    """
    node = _read_tst(file)
    count = sum(1 for _ in node.walk())
    typer.echo(f"{file}: valid TST, {count} node{'s' * (count != 1)}, root {node.kind}")


@tst_app.command("show", cls=command_for(), epilog=EXIT_CODES_HELP)
def tst_show(file: Path = typer.Argument(..., metavar="FILE", help="TST file (.json, .yaml or .yml).")) -> None:
    """Draw a TST as a tree, with (S) sequence and (C) concurrency markers.

    Example: skyfuse tst show out/plan/plan.json
    """
    from tst.render import render_tree

    typer.echo(render_tree(_read_tst(file)))


from services.agent_cli import agent_command  # noqa: E402  (typer only; the commands import the bus)
from services.status_cli import status_command  # noqa: E402

app.command("agent", cls=command_for(), epilog=EXIT_CODES_HELP)(agent_command)
app.command("status", cls=command_for(), epilog=EXIT_CODES_HELP)(status_command)
from services.map_cli import map_app  # noqa: E402  (typer only; the commands open the bus)

app.add_typer(map_app, name="map")

if __name__ == "__main__":
    app()
