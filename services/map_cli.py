"""`skyfuse map get|follow MISSION --out DIR`: the ground robot's client of the maps service (flow step 7).

Every version received is written as `DIR/v<NNNN>/{dem.tif, cloud.laz,
version.json}`, staged so that it is whole or absent (services.map_files).
`get` asks the queryables once (the latest version, or its crop to
--bbox: a storage's answer, the whole version, is cropped here); `follow` subscribes to both layers through the latest publishers'
caches, so a robot that joins late gets the latest version at once, pairs
cloud and dem by their map_version, and stops after writing a final one.

Heavy modules are imported inside the commands so that `--help` is instant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.bus.flags import ConnectFlag, ListenFlag, ModeFlag, ZenohConfigFlag
from services.cli_help import Group, command_for
from services.common import fail

map_app = typer.Typer(cls=Group, help="Terrain maps from the maps service: for ground robots.", no_args_is_help=True)

GET_EXIT_CODES = (
    "Exit codes: 0 written, 1 bad input or failed work (no maps service answered in --timeout, a write failed), "
    "2 bad usage (a malformed --bbox), 3 no map of the mission yet, 4 unknown mission, 5 the --bbox misses the map."
)
FOLLOW_EXIT_CODES = (
    "Exit codes: 0 a final version written, 1 the mission failed or was aborted, no router or peer reached in 10 s, "
    "or bad input or failed work, "
    "2 bad usage, 3 no final version within --timeout, 130 Ctrl-C, 143 SIGTERM (versions already written stay)."
)
MissionArg = Annotated[str, typer.Argument(metavar="MISSION", help="The mission id, as submit printed it.")]
OutOption = Annotated[
    Path, typer.Option("--out", "-o", metavar="DIR", help="Folder for v<NNNN>/{dem.tif,cloud.laz,version.json}.")
]
ASK_TRIES = 3  # a new version may come out between the two layers' queries: ask again


def _checked(mission: str, out: Path, bus_settings):
    """The BusConfig `bus_settings()` makes, once the mission id and the --out folder are usable; else fail."""
    from mapping.atomic import check_output_folder
    from services.bus.keys import KeyNameError, check_mission_id
    from services.common import ConfigError

    try:
        check_mission_id(mission)
        settings = bus_settings()
    except (KeyNameError, ConfigError) as exc:
        fail(str(exc), code=2)
    try:
        check_output_folder(out)
    except OSError as exc:
        fail(f"--out {exc}")
    return settings


REACH_S = 10.0  # how long follow waits to reach a router or peer before it says so


def _reachable_bus(bus, timeout_s: float) -> None:
    from services.status_cli import reachable

    if not reachable(bus, timeout_s):
        fail(f"no router or peer reached within {timeout_s:g} s; give one with -e ENDPOINT")


def map_get_command(
    mission: MissionArg,
    out: OutOption,
    bbox: str | None = typer.Option(
        None,
        "--bbox",
        metavar="XMIN,YMIN,XMAX,YMAX",
        help="Only this box of the map, in the map's CRS (e.g. UTM metres).",
    ),
    timeout: float = typer.Option(
        10.0, "--timeout", metavar="S", min=0.1, help="Seconds to wait for the maps service."
    ),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Fetch the latest map version of a mission (or its crop to --bbox) and write it into DIR/v<NNNN>/.

    Example: skyfuse map get 3f2a9c1d0b7e --out out/robot --bbox 500010,6480005,500040,6480030 -e tcp/127.0.0.1:7447
    """
    from services.bus.codec import PayloadError, encode_message
    from services.bus.flags import bus_config
    from services.bus.session import BusError, open_session
    from services.map_versions import MapQuery, decode_cloud_layer, decode_dem_layer, paired_version, parse_bbox

    try:
        box = parse_bbox(bbox) if bbox is not None else None
    except ValueError as exc:
        fail(f"--bbox {exc}", code=2)
    bus_settings = _checked(mission, out, lambda: bus_config(mode, connect, listen, zenoh_config))
    request = None if box is None else encode_message(MapQuery(bbox=box))

    _logging()
    try:
        with open_session(bus_settings) as bus:
            _reachable_bus(bus, timeout)
            for _ in range(ASK_TRIES):
                cloud = _ask_layer(bus, bus.keys.map(mission, "cloud"), request, decode_cloud_layer, timeout)
                dem = _ask_layer(bus, bus.keys.map(mission, "dem"), request, decode_dem_layer, timeout)
                try:
                    version = paired_version(cloud, dem)
                    break
                except PayloadError:
                    continue
            else:
                fail(f"the maps service kept publishing new versions of {mission} between its two layers; try again")
    except BusError as exc:
        fail(str(exc))
    if box is not None:  # a storage (the router's, deploy/zenohd.json5) replies its whole latest sample: crop it too
        try:
            version = version.cropped(box)
        except PayloadError as exc:
            fail(str(exc), code=5)
    _write(out, version, box)


def _ask_layer(bus, key: str, request, decode, timeout_s: float):
    """The newest version of one layer among the answers on `key`; fails with the right code otherwise."""
    from services.map_versions import BBOX_MISSES, NO_MAP_YET, UNKNOWN_MISSION

    answers = bus.ask(key, request, decode, timeout_s)
    values = [a.value for a in answers if a.value is not None]
    if values:
        return max(values, key=lambda v: v[0].map_version)
    errors = [a.error for a in answers if a.error]
    if not errors:
        fail(f"no maps service answered on {key} within {timeout_s:g} s (is `skyfuse serve maps` running?)")
    for prefix, code in ((UNKNOWN_MISSION, 4), (NO_MAP_YET, 3), (BBOX_MISSES, 5)):
        if any(e.startswith(prefix) for e in errors):
            fail(next(e for e in errors if e.startswith(prefix)), code=code)
    fail(f"the maps service refused: {errors[0]}")


def map_follow_command(
    mission: MissionArg,
    out: OutOption,
    timeout: float | None = typer.Option(
        None, "--timeout", metavar="S", min=0.1, help="Give up (exit 3) if no final version came in S seconds."
    ),
    mode: ModeFlag = None,
    connect: ConnectFlag = None,
    listen: ListenFlag = None,
    zenoh_config: ZenohConfigFlag = None,
) -> None:
    """Write every map version of a mission as it comes, into DIR/v<NNNN>/; stop after the final one.

    Example: skyfuse map follow 3f2a9c1d0b7e --out out/robot -e tcp/127.0.0.1:7447
    """
    import queue
    import signal
    import threading
    import time

    from services.bus.flags import bus_config
    from services.bus.session import BusError, open_session
    from services.map_versions import decode_cloud_layer, decode_dem_layer, paired_version
    from services.operator import STATUSES
    from services.store import MissionState

    bus_settings = _checked(mission, out, lambda: bus_config(mode, connect, listen, zenoh_config))

    _logging()
    inbox: queue.Queue = queue.Queue()  # the callbacks only queue; files are written on this thread
    stopped: list[int] = []
    wake = threading.Event()

    def on_signal(signum, _frame) -> None:
        stopped.append(130 if signum == signal.SIGINT else 143)
        wake.set()
        inbox.put(None)

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    deadline = None if timeout is None else time.monotonic() + timeout
    written = 0  # the newest map version written
    count = 0  # how many versions were written
    layers: dict[int, dict[str, object]] = {}  # map_version → {"cloud": …, "dem": …} until both came
    try:
        with open_session(bus_settings) as bus:
            _reachable_bus(bus, REACH_S if timeout is None else min(timeout, REACH_S))
            keys = bus.keys
            bus.subscribe_latest(keys.map(mission, "cloud"), decode_cloud_layer, lambda k, v: inbox.put(("cloud", v)))
            bus.subscribe_latest(keys.map(mission, "dem"), decode_dem_layer, lambda k, v: inbox.put(("dem", v)))
            bus.subscribe_latest(keys.status(mission), STATUSES.decode, lambda k, v: inbox.put(("status", v)))
            print(f"following the map of mission {mission} into {out}", flush=True)  # whole lines: robots parse them
            while True:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    fail(f"no final map version of {mission} within {timeout:g} s ({count} version(s) written)", 3)
                try:
                    item = inbox.get(timeout=0.5 if left is None else min(0.5, left))
                except queue.Empty:
                    continue
                if item is None or stopped:
                    raise typer.Exit(stopped[0] if stopped else 130)
                kind, value = item
                if kind == "status":
                    if value.state in (MissionState.FAILED, MissionState.ABORTED):
                        fail(f"mission {mission} {value.state.value}: {value.message}", code=1)
                    continue
                meta = value[0]
                if meta.mission != mission or meta.map_version <= written:
                    continue  # a repeat from the cache, or an older version still in flight
                pair = layers.setdefault(meta.map_version, {})
                pair[kind] = value
                if len(pair) < 2:
                    continue
                version = paired_version(pair["cloud"], pair["dem"])  # type: ignore[arg-type]
                for old in [v for v in layers if v <= meta.map_version]:
                    del layers[old]
                _write(out, version, None)
                written, count = meta.map_version, count + 1
                if meta.final:
                    break
    except BusError as exc:
        fail(str(exc))


def _write(out: Path, version, bbox) -> None:
    from mapping.io import CloudFileError
    from services.map_files import write_map_version

    try:
        folder = write_map_version(out, version, bbox)
    except (OSError, CloudFileError, ValueError) as exc:  # nothing of this version was left behind
        fail(f"cannot write map version {version.meta.map_version} into {out}: {exc}")
    meta = version.meta
    print(
        f"wrote {folder}: map version {meta.map_version}{' (final)' * meta.final}, {meta.points:,} points, "
        f"dem {version.dem.shape[0]} × {version.dem.shape[1]} cells",
        flush=True,
    )


def _logging() -> None:
    import logging

    # Refused payloads (a bad version on the bus) are said on stderr, and the client goes on.
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


map_app.command("get", cls=command_for(), epilog=GET_EXIT_CODES)(map_get_command)
map_app.command("follow", cls=command_for(), epilog=FOLLOW_EXIT_CODES)(map_follow_command)
