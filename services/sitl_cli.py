"""`skyfuse sitl`: run one simulated MAVLink 2 vehicle (agents.sitl) until Ctrl-C or SIGTERM.

Thin like services/cli.py: it builds a SitlConfig from `-c` and the flags
(`services.common.load_config`), runs the vehicle in this process, and prints
one line per state change (mode, arming, take-off, landing, mission upload,
item reached). Every flag defaults to None, so SitlConfig supplies the value;
agents.sitl (and so pymavlink and numpy) is imported inside the command, and
by the help, so that `skyfuse --help` stays instant.
"""

from __future__ import annotations

import enum
from pathlib import Path

import typer

from services.cli_help import choice_value, config_option
from services.common import ConfigError, fail


class Platform(str, enum.Enum):
    """SitlConfig.platform: the airframe preset."""

    rmax = "rmax"
    techpod = "techpod"
    quad = "quad"


class Autopilot(str, enum.Enum):
    """SitlConfig.autopilot: whose mode numbers and parameter names to imitate."""

    px4 = "px4"
    ardupilot = "ardupilot"


def _floats(text: str, count: int, option: str, meaning: str) -> tuple[float, ...]:
    import math

    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        fail(f"{option} {text!r} must be {meaning} ({count} numbers separated by commas)")
    return values


def sitl_command(
    config_file: Path | None = config_option("SitlConfig"),
    platform: Platform | None = typer.Option(
        None, "--platform", help="Airframe: rmax (helicopter), techpod (fixed-wing) or quad; {default platform}."
    ),
    sysid: int | None = typer.Option(None, "--sysid", metavar="1-255", help="MAVLink system id; {default sysid}."),
    mavlink: str | None = typer.Option(
        None,
        "--mavlink",
        metavar="URL",
        help="Where to talk: udpout|udpin|tcp|tcpin:HOST:PORT (pymavlink syntax); {default connect}.",
    ),
    speedup: float | None = typer.Option(
        None,
        "--speedup",
        metavar="X",
        help="Simulated seconds per wall second (time_boot_ms is simulated); {default speedup}.",
    ),
    autopilot: Autopilot | None = typer.Option(
        None, "--autopilot", help="Mode numbering and parameter names: px4 or ardupilot; {default autopilot}."
    ),
    home: str | None = typer.Option(
        None,
        "--home",
        metavar="LAT,LON,ALT",
        help="Home, latitude first: degrees, degrees, metres AMSL; default {value home_lat},{value home_lon},"
        "{value home_alt_m}.",
    ),
    gnss_bias: str | None = typer.Option(
        None,
        "--gnss-bias",
        metavar="N,E,D",
        help="GNSS/estimate bias north, east, down in metres (default: drawn per vehicle from the sysid).",
    ),
    perfect: bool = typer.Option(False, "--perfect", help="No navigation error at all: the estimate is the truth."),
    telemetry_rate: float | None = typer.Option(
        None,
        "--telemetry-rate",
        metavar="HZ",
        help="Rate (simulated) of position, attitude and SIM_STATE; {default telemetry_rate_hz}.",
    ),
    raw_sensors: bool | None = typer.Option(
        None,
        "--raw-sensors/--no-raw-sensors",
        help="Send HIGHRES_IMU (50 Hz) and GPS_RAW_INT (20 Hz); {default raw_sensors}.",
    ),
    signing_key: str | None = typer.Option(
        None, "--signing-key", metavar="HEX", help="64 hex digits: sign messages, reject unsigned ones."
    ),
) -> None:
    """Run a simulated MAVLink 2 vehicle (PX4- or ArduPilot-style) until Ctrl-C or SIGTERM.

    Example: skyfuse sitl --platform rmax --sysid 1 --mavlink udpout:127.0.0.1:14550 --speedup 10
    """
    import signal

    from agents.sitl import ErrorModel, SimulatedVehicle, SitlConfig, SitlError
    from services.common import load_config

    flags: dict = {
        "platform": choice_value(platform), "sysid": sysid, "connect": mavlink, "speedup": speedup, "autopilot": choice_value(autopilot),
        "telemetry_rate_hz": telemetry_rate, "raw_sensors": raw_sensors, "signing_key_hex": signing_key,
    }  # fmt: skip
    if home is not None:
        flags["home_lat"], flags["home_lon"], flags["home_alt_m"] = _floats(home, 3, "--home", "LAT,LON,ALT")
    if perfect and gnss_bias is not None:
        fail("--perfect and --gnss-bias contradict each other; give one")
    names = {"platform": "--platform", "sysid": "--sysid", "connect": "--mavlink", "speedup": "--speedup",
             "autopilot": "--autopilot", "telemetry_rate_hz": "--telemetry-rate", "signing_key_hex": "--signing-key",
             "home_lat": "--home", "home_lon": "--home", "home_alt_m": "--home"}  # fmt: skip
    try:
        config = load_config(SitlConfig, config_file, flags=flags, flag_names=names)
        if perfect:
            config = config.model_copy(update={"errors": ErrorModel.perfect()})
        elif gnss_bias is not None:
            bias = _floats(gnss_bias, 3, "--gnss-bias", "N,E,D metres")
            errors = ErrorModel.per_vehicle(config.sysid).model_copy(update={"gnss_bias_m": bias})
            config = config.model_copy(update={"errors": errors})
        vehicle = SimulatedVehicle(config, on_event=lambda line: print(line, flush=True))
    except (ConfigError, SitlError) as exc:
        fail(str(exc))
    signal.signal(signal.SIGTERM, lambda *_: vehicle.stop())
    try:
        vehicle.run()
    except SitlError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.stop()
    print(f"stopped at t={vehicle.time_s:.2f} s (simulated)", flush=True)
