"""`skyfuse fly LEAF.json --mavlink udpin:127.0.0.1:14550 --sensor lidar|camera|radar --out DIR`.

Flies one scan-map-single leaf against a running vehicle (`skyfuse sitl`) with
`agents.agent.Agent`, and writes what it captured: one LAZ per chunk (or one
merged cloud.laz), poses.csv (the estimated poses the cloud was georeferenced
with: the autopilot's, or with --pose-source ins the agent's own INS/GNSS
filter's at the IMU rate) and flight.json (a summary). The mission is the leaf's path, then its way home's
bends (params.homing, routed round the no-fly zones; not captured, as the take-off and transit are not). Once
the last item is reached the vehicle is told `--on-complete` (rtl by default, or land, or hold: through the
bridge's BridgeConfig.after_mission), so it does not hover at the last waypoint until its battery fails; after
the way home, RTL's straight leg is the routed one's last. Everything is written to a
`mapping.atomic.staged_folder` and moved into DIR at the end, so a failed run leaves nothing.
Heavy modules are imported inside the command, so `skyfuse --help` is instant.
"""

from __future__ import annotations

import enum
import signal
from pathlib import Path

import typer

from services.cli_help import choice_value, config_option
from services.common import console, fail


class Sensor(str, enum.Enum):
    """AgentConfig.sensor: which simulated sensor captures."""

    lidar = "lidar"
    camera = "camera"
    radar = "radar"


class PoseSource(str, enum.Enum):
    """AgentConfig.pose_source: whose estimate georeferences the clouds."""

    autopilot = "autopilot"
    ins = "ins"


class OnComplete(str, enum.Enum):
    """What the vehicle is told once the last mission item is reached (the bridge's BridgeConfig.after_mission)."""

    rtl = "rtl"
    land = "land"
    hold = "hold"


def fly_command(
    leaf_file: Path = typer.Argument(..., metavar="LEAF", help="A scan-map-single node (.json), or a plan.json tree."),
    config_file: Path | None = config_option("AgentConfig"),
    mavlink: str = typer.Option(
        "udpin:127.0.0.1:14550", "--mavlink", metavar="URL", help="MAVLink connection string (pymavlink syntax)."
    ),
    sensor: Sensor | None = typer.Option(
        None, "--sensor", "-s", help="Simulated sensor: lidar, camera or radar; {default sensor}."
    ),
    out: Path = typer.Option(
        Path("out/fly"),
        "--out",
        "-o",
        metavar="DIR",
        help="Directory for the clouds, poses.csv, flight.json.",
    ),
    leaf_ref: str | None = typer.Option(
        None,
        "--leaf",
        metavar="REF",
        help="In a plan tree: the leaf's id (or its first 8 hex), name, or agent.",
    ),
    merge: bool = typer.Option(
        False,
        "--merge",
        help="Write one merged cloud.laz instead of one LAZ per chunk.",
    ),
    chunk_s: float | None = typer.Option(
        None,
        "--chunk",
        metavar="SECONDS",
        help="Vehicle seconds of capture per chunk; {default chunk_s}.",
    ),
    timeout: float | None = typer.Option(
        None,
        "--timeout",
        metavar="SECONDS",
        help="Wall seconds the flight may take before it is aborted (RTL); {default flight_timeout_s}.",
    ),
    heartbeat_timeout: float = typer.Option(
        10.0, "--heartbeat-timeout", metavar="SECONDS", help="Wall seconds to wait for the vehicle."
    ),
    seed: int | None = typer.Option(
        None, "--seed", metavar="N", help="Seed of the simulated world and sensor noise; {default seed}."
    ),
    pose_source: PoseSource | None = typer.Option(
        None,
        "--pose-source",
        help="Georeference with the autopilot's estimate, or 'ins': the agent's own INS/GNSS filter on the "
        "vehicle's HIGHRES_IMU and GPS_RAW_INT (aligned at rest before take-off); {default pose_source}.",
    ),
    on_complete: OnComplete = typer.Option(
        OnComplete.rtl,  # not the bridge's default (hold): a flown leaf should not hover until its battery fails
        "--on-complete",
        help="Once the mission is done: return to launch (a rotorcraft lands there, a fixed-wing loiters), land where "
        "it is, or hold there.",
    ),
) -> None:
    """Fly one leaf through the MAVLink bridge, capture it with a simulated sensor, and write the clouds.

    Example (the vehicle starts at rmax0's start in examples/motala/fleet.yaml; --home is latitude first):

             skyfuse sitl --mavlink udpout:127.0.0.1:14550 --speedup 10 --home 58.5295,14.9990,100 &
             skyfuse plan examples/motala/goal.json --fleet examples/motala/fleet.yaml --out out/plan
             skyfuse fly out/plan/plan.json --leaf rmax0 --mavlink udpin:127.0.0.1:14550 --sensor lidar --out out/fly
    """
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from agents.agent import AgentConfig
    from agents.errors import AgentError
    from agents.leaf import load_leaf
    from agents.mavlink.bridge import BridgeConfig
    from agents.mavlink.link import LinkError, parse_connection
    from services.common import ConfigError, load_config

    # Everything the user gave is checked before a socket is opened or a file written.
    flags = {
        "sensor": choice_value(sensor),
        "chunk_s": chunk_s,
        "flight_timeout_s": timeout,
        "seed": seed,
        "pose_source": choice_value(pose_source),
    }
    names = {"sensor": "--sensor", "chunk_s": "--chunk", "flight_timeout_s": "--timeout", "seed": "--seed",
             "pose_source": "--pose-source"}  # fmt: skip
    try:
        config = load_config(AgentConfig, config_file, flags=flags, flag_names=names)
        bridge_config = BridgeConfig(after_mission=on_complete.value)
        leaf = load_leaf(leaf_file, ref=leaf_ref)
        parse_connection(mavlink)
    except (ConfigError, AgentError, LinkError) as exc:
        fail(str(exc))
    if out.exists() and not out.is_dir():
        fail(f"--out {out} exists and is not a directory")
    stopped_by = _stop_on_sigterm()
    try:
        summary = _fly(leaf, mavlink, config, bridge_config, out, merge, heartbeat_timeout)
    except (AgentError, LinkError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        name = signal.Signals(stopped_by[0]).name
        fail(f"stopped by {name}: the flight was aborted (RTL) and nothing was written", code=128 + stopped_by[0])
    console().print(
        f"leaf {summary['leaf']}: {summary['items_reached']}/{summary['items_total']} items, "
        f"{summary['points']} points in {summary['chunks']} chunks → {out}"
    )
    done = summary["on_complete"]
    if done["result"] not in ("accepted", None):  # the data is written; say the vehicle did not take the order
        console(stderr=True).print(
            f"[bold yellow]warning:[/] --on-complete {done['action']}: the vehicle answered {done['result']}; "
            "it holds where the mission ended"
        )


def _stop_on_sigterm() -> list[int]:
    """SIGTERM (what docker and systemd send) takes Ctrl-C's way out: abort to RTL, write nothing.

    Returns the signal that stopped the flight, SIGINT unless SIGTERM came.
    """
    stopped_by = [signal.SIGINT.value]

    def terminate(signum, _frame):
        stopped_by[0] = signum
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, terminate)
    return stopped_by


def _fly(leaf, mavlink, config, bridge_config, out, merge, heartbeat_timeout) -> dict:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    from agents.agent import Agent
    from agents.errors import AgentError
    from agents.mavlink.bridge import BridgeError, MavlinkBridge
    from agents.sensors import world_for_leaf
    from delegation.profiles import AgentProfile
    from mapping.atomic import staged_folder
    from mapping.geo import LonLatAlt
    from mapping.io import CloudFileError
    from services.fly_files import flight_summary, write_chunks, write_merged, write_poses, write_summary

    first = leaf.params.path[0]
    profile = AgentProfile(
        id=leaf.agent or "fly",
        platform="rotary-wing",
        cruise_speed_mps=leaf.params.speed_mps or 5.0,
        endurance_s=3600.0,
        start={"lon": first.lon, "lat": first.lat},
    )
    on_complete = bridge_config.after_mission
    with MavlinkBridge(mavlink, config=bridge_config) as bridge:
        try:
            info = bridge.wait_heartbeat(heartbeat_timeout)
            home = bridge.wait_position()
        except BridgeError as exc:
            raise AgentError(f"{exc} (is `skyfuse sitl --mavlink ...` running and sending to {mavlink}?)") from None
        world = world_for_leaf(
            leaf, LonLatAlt(lon=home.lon_deg, lat=home.lat_deg, alt_m=home.alt_amsl_m), seed=config.seed
        )
        agent = Agent(profile, config=config, world=world)
        with staged_folder(out) as stage:
            with Progress(
                TextColumn(f"[bold]sysid {info.system_id}[/] {{task.description}}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("items · {task.fields[points]} points in {task.fields[chunks]} chunks"),
                TimeElapsedColumn(),
                console=console(stderr=True),
                transient=False,
            ) as progress:
                task = progress.add_task(
                    "flying", total=len(leaf.params.path) + len(leaf.params.homing) + 1, points=0, chunks=0
                )

                def show(p) -> None:
                    progress.update(
                        task,
                        completed=p.items_reached,
                        total=p.items_total,
                        description=p.state,
                        points=p.points,
                        chunks=p.chunks,
                    )

                flight = agent.fly(leaf, bridge, on_progress=show)
                try:
                    chunks = write_chunks(flight, stage, merge)
                except CloudFileError as exc:
                    raise AgentError(str(exc)) from None
            report = flight.report
            if report is None or not report.completed:
                why = report.abort_reason if report is not None else "no report"
                raise AgentError(f"the flight did not complete ({why}); nothing was written")
            if not chunks:
                raise AgentError(
                    f"the flight completed but the {config.sensor} returned nothing: is the leaf's altitude "
                    f"({leaf.params.path[0].alt:g} m) within its range?"
                )
            if merge:
                write_merged(chunks, stage / "cloud.laz")
            write_poses(stage / "poses.csv", chunks)
            summary = flight_summary(leaf, profile.id, config, world.crs, report, chunks, info, home, on_complete)
            write_summary(stage / "flight.json", summary)
        return summary
