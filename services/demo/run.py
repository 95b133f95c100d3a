"""`skyfuse demo`: the whole heterogeneous mission in one command, every process of a deployment on loopback.

It starts `skyfuse serve all` (an embedded router and every service), one
`skyfuse sitl` vehicle and one `skyfuse agent --mavlink` per fleet agent,
submits the goal as an operator would, starts a robot's `skyfuse map
follow`, and shows each agent's progress and the map versions until the map
is final. Then it writes the products (`services.demo.products`), judges them
against the simulation's truth (`services.demo.summary`), writes
`summary.json` and `report.html`, and stops every process. It exits 0 only
when every check passed.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from services.common import ConfigError, console
from services.demo.config import SITL_PLATFORMS, DemoConfig
from services.demo.processes import ProcessError, ProcessGroup, free_port, skyfuse_command
from services.demo.summary import Check

# What a previous run left in the folder and this one writes again: removed first, so nothing stale is judged.
PRODUCTS = ("plan.json", "plan.geojson", "plan.png", "map.laz", "dem.tif", "mesh.ply", "summary.json", "report.html")
FOLDERS = ("agents", "robot", "logs")
SETTLE_S = 3.0  # corrections may still be refined after the final map: wait until none came for this long


class DemoError(RuntimeError):
    """The demo could not run (a process died, the mission did not end in time): one line for the user."""


@dataclass
class DemoAgent:
    """One fleet agent with the files its processes read."""

    id: str
    platform: str
    sensor: str
    agent_config: Path
    sitl_config: Path
    start_lonlat: tuple[float, float]


@dataclass
class DemoRun:
    config: DemoConfig
    out: Path
    checks: list[Check] = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)
    mission_s: float | None = None  # start-up to the final map

    def check(self, name: str, ok: bool, detail: str, goal: bool = False) -> None:
        """Record a check (or a goal); a later one of the same name (a product written again) replaces it."""
        self.checks = [c for c in self.checks if c.name != name] + [Check(name, bool(ok), detail, goal)]


def demo_agents(config: DemoConfig, fleet) -> list[DemoAgent]:
    """The fleet's agents with their settings files; ConfigError naming the first that is missing."""
    agents = []
    for profile in fleet.agents:
        if not profile.sensors:
            raise ConfigError(f"{config.fleet}: agent {profile.id} has no sensor to fly with")
        sensor = profile.sensors[0].type
        agents.append(
            DemoAgent(
                id=profile.id,
                platform=profile.platform,
                sensor=sensor,
                agent_config=config.setting(f"agent-{sensor}.yaml"),
                sitl_config=config.setting(f"sitl-{profile.id}.yaml"),
                start_lonlat=(profile.start.lon, profile.start.lat),
            )
        )
    return agents


def run_demo(config: DemoConfig, out: Path, *, keep_running: bool = False) -> int:
    """Fly the demo mission into `out`; 0 when every check passed, 1 otherwise (the failed checks printed)."""
    from delegation.profiles import Fleet
    from services.inputs import read_model, read_tst

    config.check_inputs()
    goal = read_tst(config.goal)
    fleet = read_model(config.fleet, Fleet)
    agents = demo_agents(config, fleet)
    registration_config, maps_config = config.setting("registration.yaml"), config.setting("maps.yaml")
    _clear(out)
    run = DemoRun(config, out)
    err = console(stderr=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ProcessGroup(out / "logs") as processes:
        err.print(f"starting the router and services on {endpoint}, and {len(agents)} vehicles with their agents")
        serve = processes.start(
            "serve",
            skyfuse_command(
                "serve", "all", "--store", str(out / "logs" / "missions.db"), "-l", endpoint,
                "--registration-config", str(registration_config), "--maps-config", str(maps_config),
            ),
        )  # fmt: skip
        processes.wait_for(serve, "serving", config.start_timeout_s)
        children = []
        for sysid, agent in enumerate(agents, start=1):
            port = free_port(socket.SOCK_DGRAM)
            lon, lat = agent.start_lonlat
            processes.start(
                f"sitl-{agent.id}",
                skyfuse_command(
                    "sitl", "--mavlink", f"udpout:127.0.0.1:{port}", "--speedup", f"{config.speedup:g}",
                    "--home", f"{lat},{lon},{config.home_alt_m:g}", "--platform", SITL_PLATFORMS[agent.platform],
                    "--sysid", str(sysid), "-c", str(agent.sitl_config),
                ),
            )  # fmt: skip
            children.append(
                processes.start(
                    f"agent-{agent.id}",
                    skyfuse_command(
                        "agent",
                        "--fleet",
                        str(config.fleet),
                        "--id",
                        agent.id,
                        "--mavlink",
                        f"udpin:127.0.0.1:{port}",
                        "-c",
                        str(agent.agent_config),
                        "-m",
                        "client",
                        "-e",
                        endpoint,
                    ),
                )  # fmt: skip
            )
        for child in children:
            processes.wait_for(child, "ready", config.start_timeout_s)
        err.print(f"all up in {time.monotonic() - run.started:.1f} s; submitting {config.goal}")
        _fly(run, processes, endpoint, goal, fleet, agents, keep_running)
        if keep_running:
            err.print(f"--keep-running: the system stays up on {endpoint} until Ctrl-C")
            try:
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:
                pass
            err.print("stopping every process")
    return _verdict(run)


def _fly(
    run: DemoRun, processes: ProcessGroup, endpoint: str, goal, fleet, agents: list[DemoAgent], keep_running: bool
) -> None:
    """Submit, follow to the final map, then write and judge the products (even after a failure: what exists).

    The processes stop before the products are written, unless `keep_running`: idle vehicles still simulate
    at the full speedup, and the products need only what was heard and what the robot wrote.
    """
    from services.bus.session import BusConfig, Mode, open_session
    from services.demo.recorder import MissionRecorder

    config, out = run.config, run.out
    with open_session(BusConfig(mode=Mode.client, connect=[endpoint])) as bus:
        mission = _submit(bus, goal)
        recorder = MissionRecorder(bus, mission).start()
        robot = processes.start(
            "robot",
            skyfuse_command(
                "map", "follow", mission, "--out", str(out / "robot"), "--timeout", f"{config.mission_timeout_s:g}",
                "-e", endpoint,
            ),
        )  # fmt: skip
        final = None
        try:
            final = _follow(run, recorder, processes, [a.id for a in agents])
        except (ProcessError, DemoError) as exc:
            run.check("mission ran", False, str(exc))
        if final is not None:
            run.mission_s = time.monotonic() - run.started
            _wait_for_robot(run, bus, processes, robot, final)
            _settle(recorder)
        if not keep_running:
            console(stderr=True).print("stopping every process; writing the products")
            processes.close()
        _products(run, recorder, goal, fleet, agents, final)


def _submit(bus, goal) -> str:
    from services.bus.codec import encode_message
    from services.operator import SUBMITTED, Submit
    from tst.serialization import to_data

    answers = bus.ask(bus.keys.submit(), encode_message(Submit(goal=to_data(goal))), SUBMITTED.decode, 10.0)
    accepted = [a.value for a in answers if a.value is not None]
    if not accepted:
        reasons = "; ".join(a.error for a in answers if a.error) or "no operator answered within 10 s"
        raise DemoError(f"the operator refused the goal: {reasons}")
    return accepted[0].mission


def _follow(run: DemoRun, recorder, processes: ProcessGroup, agent_ids: list[str]):
    """Progress bars per agent and a line per map version, until the mission ended and its map is final.

    The map versions shown are those the robot wrote. Returns the final
    version's meta, or None when the mission failed.
    """
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

    from services.store import MissionState

    config, robot_dir = run.config, run.out / "robot"
    deadline = time.monotonic() + config.mission_timeout_s
    columns = (
        TextColumn("[bold]{task.fields[name]:<7}[/] {task.description:<8}"),
        BarColumn(),
        TaskProgressColumn(),
        TextColumn("{task.fields[detail]}"),
        TimeElapsedColumn(),
    )
    latest = None
    printed_events = 0
    with Progress(*columns, console=console(stderr=True)) as progress:
        bars = {a: progress.add_task("waiting", total=1.0, name=a, detail="") for a in agent_ids}
        map_bar = progress.add_task("no map", total=None, name="robot", detail="")
        while True:
            processes.check_alive()
            with recorder.changed:
                recorder.changed.wait(0.5)
                events, printed_events = recorder.timeline[printed_events:], len(recorder.timeline)
                states = {a: r.state for a, r in recorder.agents.items() if r.state is not None}
                status = recorder.status
            for event in events:
                if event.kind in ("delegation", "mission"):
                    progress.console.print(f"{event.t_s:6.1f} s  {event.text}", markup=False)
            for agent, state in states.items():
                if agent in bars:
                    detail = f"{state.chunks} chunks · {state.points:,} points"
                    progress.update(bars[agent], completed=state.leaf_progress or 0.0, description=state.leaf_state,
                                    detail=detail)  # fmt: skip
            for meta in _new_versions(robot_dir, latest):  # what the robot received, as it wrote them
                latest = meta
                final = " (final)" * meta.final
                recorder.note("map-version", f"version {meta.map_version}{final}: {meta.points:,} points")
                progress.update(map_bar, description=f"v{meta.map_version}{final}", detail=f"{meta.points:,} points")
            if status is not None and status.state in (MissionState.FAILED, MissionState.ABORTED):
                run.check("mission done", False, f"{status.state.value}: {status.message}")
                return None
            if status is not None and status.state == MissionState.DONE and latest is not None and latest.final:
                run.check("mission done", True, status.message)
                return latest
            if time.monotonic() > deadline:
                state = status.state.value if status else "not heard"
                where = f"map version {latest.map_version}" if latest else "no map yet"
                raise DemoError(f"no final map within {config.mission_timeout_s:g} s (mission {state}, {where})")


def _new_versions(robot_dir: Path, latest):
    """The robot's versions newer than `latest` (a MapVersionMeta or None), rising."""
    from services.demo.products import robot_versions
    from services.map_files import version_folder
    from services.map_versions import version_meta

    known = latest.map_version if latest is not None else 0
    for number in robot_versions(robot_dir):
        if number > known:
            info = json.loads((version_folder(robot_dir, number) / "version.json").read_text())
            yield version_meta({k: info[k] for k in ("mission", "map_version", "final", "points")})


def _wait_for_robot(run: DemoRun, bus, processes: ProcessGroup, robot, final) -> None:
    """The robot exits 0 once it wrote the final version, which must be the maps service's latest."""
    from services.map_versions import MAP_VERSIONS

    try:
        robot.process.wait(timeout=30.0)
    except subprocess.TimeoutExpired:
        processes.stop(robot)
    answers = bus.ask(bus.keys.map_version(final.mission), None, MAP_VERSIONS.decode, 5.0)
    latest = max((a.value.map_version for a in answers if a.value is not None), default=None)
    run.check(
        "robot has the latest map",
        latest == final.map_version and robot.process.returncode == 0,
        f"the robot's last version is v{final.map_version} (final), the maps service's latest v{latest}; "
        f"map follow exited {robot.process.returncode}",
    )


def _settle(recorder, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with recorder.changed:
            heard = recorder.corrections_at
        if heard is not None and time.monotonic() - heard >= SETTLE_S:
            return
        time.sleep(0.5)


def _products(run: DemoRun, recorder, goal, fleet, agents: list[DemoAgent], final) -> None:
    from services.demo import products
    from services.operator import leaf_agents
    from tst.validate import parse_tst

    out = run.out
    with recorder.changed:
        plan = recorder.plan
    plan_tree = parse_tst(plan.tst) if plan is not None else None
    attempt = _Attempt(run)
    if plan_tree is not None:
        attempt("plan files", lambda: products.write_plan_files(out, goal, plan_tree, fleet))
    for agent in agents:
        record = recorder.record(agent.id)
        attempt(f"{agent.id} files", lambda r=record, a=agent: products.write_agent_files(out, r, a.platform, a.sensor))
    if final is not None:
        attempt("final map", lambda: products.copy_final_map(out, out / "robot", final.map_version))
    summary = attempt("summary", lambda: _summary(run, recorder, goal, plan_tree, agents, final))
    flew = set(leaf_agents(plan_tree)) if plan_tree is not None else set()
    if summary is not None:
        _write_json(out / "summary.json", summary)
    _check_products(run, agents, flew, expect=[n for n in PRODUCTS if n != "report.html"])
    if summary is not None:  # with every check so far: the report shows them
        summary["checks"] = [c.as_dict() for c in run.checks]
        _write_json(out / "summary.json", summary)
    attempt("report", lambda: _report(out))
    if not (out / "report.html").is_file():  # the one product the report cannot list itself
        _check_products(run, agents, flew, expect=list(PRODUCTS))
        if summary is not None:
            summary["checks"] = [c.as_dict() for c in run.checks]
            _write_json(out / "summary.json", summary)


def _check_products(run: DemoRun, agents: list[DemoAgent], flew: set[str], expect: list[str]) -> None:
    out = run.out
    missing = [name for name in expect if not (out / name).is_file()]
    for agent in (a for a in agents if a.id in flew):
        for name in ("track.geojson", "raw.laz", "registered.laz"):
            if not (out / "agents" / agent.id / name).is_file():
                missing.append(f"agents/{agent.id}/{name}")
    run.check("every product written", not missing, "missing: " + ", ".join(missing) if missing else f"in {out}")


class _Attempt:
    """Run one product step; a failure becomes a failed check naming it, and the next step still runs."""

    def __init__(self, run: DemoRun):
        self.run = run

    def __call__(self, name: str, step):
        try:
            return step()
        except Exception as exc:  # noqa: BLE001 - any failure of a product is a failed check, not a traceback
            self.run.check(name, False, f"{type(exc).__name__}: {exc}")
            return None


def _report(out: Path) -> Path:
    from services.demo.report import write_report

    return write_report(out)


def _summary(run: DemoRun, recorder, goal, plan_tree, agents: list[DemoAgent], final) -> dict:
    """summary.json's content, and the registration, coverage and time checks."""
    from agents.sensors import mission_region, world_for_region
    from agents.sitl.config import SitlConfig
    from agents.sitl.errors import ErrorModel
    from mapping.io import read_cloud
    from services.common import load_config
    from services.demo import summary as judge
    from services.demo.products import agent_cloud, read_raster, robot_versions
    from services.maps_service import MapsServiceConfig
    from services.plan_files import goal_areas

    config, out = run.config, run.out
    cell_m = load_config(MapsServiceConfig, config.setting("maps.yaml")).terrain.resolution_m  # coverage per DEM cell
    with recorder.changed:
        corrections = recorder.corrections.agents if recorder.corrections else {}
        status = recorder.status
        timeline = [e.as_dict() for e in recorder.timeline]
    region, no_fly = goal_areas(goal)
    dem = read_raster(out / "dem.tif") if (out / "dem.tif").is_file() else None
    world = world_for_region(mission_region(plan_tree), config.home_alt_m) if plan_tree is not None else None
    free = judge.free_region(region, no_fly, dem.crs) if dem is not None else None
    parts = {}
    if plan_tree is not None and dem is not None:
        for _, leaf in plan_tree.walk():
            if leaf.kind == "scan-map-single" and leaf.agent:
                part = judge.free_region(leaf.params.region.to_shapely(), no_fly, dem.crs)
                parts[leaf.agent] = part if leaf.agent not in parts else parts[leaf.agent].union(part)

    records = []
    for sysid, agent in enumerate(agents, start=1):
        sitl = load_config(SitlConfig, agent.sitl_config, flags={"sysid": sysid})
        bias = judge.bias_enu((sitl.errors or ErrorModel.per_vehicle(sysid)).gnss_bias_m)
        entry = corrections.get(agent.id)
        correction = entry.translation_m if entry is not None and entry.state in ("registered", "anchor") else None
        record = recorder.record(agent.id)
        cloud = agent_cloud(record.registered) or agent_cloud(record.raw)
        residual = judge.residual_m(bias, correction)
        ground = judge.ground_errors(dem, world, parts[agent.id]) if agent.id in parts and world else np.empty(0)
        records.append(
            {
                "agent": agent.id,
                "platform": agent.platform,
                "sensor": agent.sensor,
                "points": sum(len(c) for c in record.registered.values()),
                "points_sent": sum(len(c) for c in record.raw.values()),
                "area_ha": round(judge.covered_area_m2(cloud, cell_m) / 1e4, 2) if cloud else 0.0,
                "gnss_bias_enu_m": [round(float(v), 3) for v in bias],
                "correction_enu_m": None if correction is None else [round(float(v), 3) for v in correction],
                "registration_state": entry.state if entry is not None else "not heard",
                "inlier_rmse_m": entry.inlier_rmse_m if entry is not None else None,
                "residual_before_m": round(float(np.linalg.norm(bias)), 3),
                "residual_after_m": round(residual, 3),
                "ground_rmse_m": _rounded(judge.rmse(ground)),
            }
        )
        if agent.id not in parts:
            records[-1].update(registration_state="no leaf", residual_after_m=None, correction_enu_m=None)
            continue  # the auction gave it nothing to fly
        run.check(
            f"{agent.id} registration",
            residual <= config.max_residual_m,
            f"{records[-1]['registration_state']}: residual {residual:.3f} m against the truth "
            f"(goal ≤ {config.max_residual_m:g} m; its bias was {np.linalg.norm(bias):.2f} m)",
            goal=True,
        )

    versions = [e for e in timeline if e["kind"] == "map-version"]
    map_record = {"versions": len(versions), "final_version": None, "points": None}
    if final is not None:
        map_record.update(final_version=final.map_version, points=final.points)
    if dem is not None and free is not None:
        fused = read_cloud(out / "map.laz")
        share = judge.coverage(free, fused, cell_m)
        map_record["coverage_free"] = round(share, 4)
        map_record["ground_rmse_m"] = _rounded(judge.rmse(judge.ground_errors(dem, world, free)))
        run.check(
            "coverage",
            share >= config.min_coverage,
            f"{share:.2%} of the free region's {cell_m:g} m cells hold a fused point "
            f"(goal ≥ {config.min_coverage:.0%})",
            goal=True,
        )
    robot = robot_versions(out / "robot")
    map_record["robot_version"] = robot[-1] if robot else None
    if run.mission_s is not None:
        run.check(
            "mission time",
            run.mission_s <= config.mission_budget_s,
            f"start-up to final map in {run.mission_s:.1f} s (goal ≤ {config.mission_budget_s:g} s)",
            goal=True,
        )
    ended = datetime.now(UTC)
    return {
        "mission": {
            "id": recorder.mission,
            "state": status.state.value if status else "not heard",
            "message": status.message if status else "",
            "duration_s": round(run.mission_s, 1) if run.mission_s is not None else None,
            "speedup": config.speedup,
            "ended_at": ended.isoformat(),
            "goal": str(config.goal),
            "fleet": str(config.fleet),
        },
        "agents": records,
        "map": map_record,
        "checks": [c.as_dict() for c in run.checks],
        "timeline": timeline,
    }


def _rounded(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(value, digits)


def _write_json(path: Path, data: dict) -> None:
    from mapping.atomic import replaced_atomically

    with replaced_atomically(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


def _clear(out: Path) -> None:
    """Remove what an earlier run wrote into `out` (only the demo's own names), then make it."""
    out.mkdir(parents=True, exist_ok=True)
    for name in PRODUCTS:
        (out / name).unlink(missing_ok=True)
    for name in FOLDERS:
        shutil.rmtree(out / name, ignore_errors=True)


def _verdict(run: DemoRun) -> int:
    """Print the checks and goals; 0 when every check passed (the goals are reported, met or not)."""
    from rich.table import Table

    table = Table(title=f"skyfuse demo: {run.out}", title_justify="left")
    for column in ("", "", "", "detail"):
        table.add_column(column)
    for check in sorted(run.checks, key=lambda c: c.goal):
        verdict = (
            ("[green]met[/]" if check.ok else "[yellow]not met[/]")
            if check.goal
            else ("[green]ok[/]" if check.ok else "[bold red]FAILED[/]")
        )
        table.add_row("goal" if check.goal else "check", check.name, verdict, check.detail)
    out = console()
    out.print(table)
    failed = [c.name for c in run.checks if not c.ok and not c.goal]
    missed = [c.name for c in run.checks if not c.ok and c.goal]
    if failed:
        console(stderr=True).print(f"[bold red]error:[/] the demo failed: {', '.join(failed)}", soft_wrap=True)
        return 1
    goals = f"; goals not met: {', '.join(missed)}" if missed else "; every goal met"
    out.print(f"the mission succeeded and every product is there{goals}; open {run.out / 'report.html'}", markup=False)
    return 0
