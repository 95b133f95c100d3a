"""`skyfuse sitl`: run one simulated MAVLink 2 vehicle (agents.sitl) until Ctrl-C or SIGTERM.

Thin like services/cli.py: it builds a SitlConfig from the flags, runs the
vehicle in this process, and prints one line per state change (mode, arming,
take-off, landing, mission upload, item reached). agents.sitl (and so
pymavlink and numpy) is imported inside the command so that `skyfuse --help`
stays instant.
"""

from __future__ import annotations

import sys

import typer

from services.common import fail

PLATFORMS = ("rmax", "techpod", "quad")
AUTOPILOTS = ("px4", "ardupilot")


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
    platform: str = typer.Option(
        "rmax", "--platform", help="Airframe: rmax (helicopter), techpod (fixed-wing) or quad."
    ),
    sysid: int = typer.Option(1, "--sysid", help="MAVLink system id (1-255)."),
    connect: str = typer.Option(
        "udpout:127.0.0.1:14550",
        "--connect",
        help="Where to talk: udpout|udpin|tcp|tcpin:HOST:PORT (pymavlink syntax).",
    ),
    speedup: float = typer.Option(
        1.0, "--speedup", help="Simulated seconds per wall second (time_boot_ms is simulated)."
    ),
    autopilot: str = typer.Option("px4", "--autopilot", help="Mode numbering and parameter names: px4 or ardupilot."),
    home: str | None = typer.Option(None, "--home", help="Home as LAT,LON,ALT (degrees, degrees, metres AMSL)."),
    gnss_bias: str | None = typer.Option(
        None, "--gnss-bias", help="GNSS/estimate bias N,E,D in metres (default: drawn per vehicle from the sysid)."
    ),
    perfect: bool = typer.Option(False, "--perfect", help="No navigation error at all: the estimate is the truth."),
    telemetry_rate: float = typer.Option(
        10.0, "--telemetry-rate", help="Hz (simulated) of position, attitude and SIM_STATE."
    ),
    raw_sensors: bool = typer.Option(
        True, "--raw-sensors/--no-raw-sensors", help="Send HIGHRES_IMU (50 Hz) and GPS_RAW_INT (20 Hz)."
    ),
    signing_key: str | None = typer.Option(
        None, "--signing-key", help="64 hex digits: sign messages, reject unsigned ones."
    ),
) -> None:
    """Run a simulated MAVLink 2 vehicle (PX4- or ArduPilot-style) until Ctrl-C or SIGTERM.

    Example: skyfuse sitl --platform rmax --sysid 1 --connect udpout:127.0.0.1:14550 --speedup 10
    """
    import signal

    from agents.sitl.errors import ErrorModel
    from agents.sitl.vehicle import SimulatedVehicle, SitlConfig, SitlError

    if platform not in PLATFORMS:
        fail(f"--platform {platform!r} is not one of {', '.join(PLATFORMS)}")
    if autopilot not in AUTOPILOTS:
        fail(f"--autopilot {autopilot!r} is not one of {', '.join(AUTOPILOTS)}")
    fields: dict = {
        "platform": platform, "sysid": sysid, "connect": connect, "speedup": speedup, "autopilot": autopilot,
        "telemetry_rate_hz": telemetry_rate, "raw_sensors": raw_sensors, "signing_key_hex": signing_key,
    }  # fmt: skip
    if home is not None:
        fields["home_lat"], fields["home_lon"], fields["home_alt_m"] = _floats(home, 3, "--home", "LAT,LON,ALT")
    if perfect and gnss_bias is not None:
        fail("--perfect and --gnss-bias contradict each other; give one")
    if perfect:
        fields["errors"] = ErrorModel.perfect()
    elif gnss_bias is not None:
        if not 1 <= sysid <= 255:
            fail(f"--sysid {sysid} is not in 1..255")
        bias = _floats(gnss_bias, 3, "--gnss-bias", "N,E,D metres")
        fields["errors"] = ErrorModel.per_vehicle(sysid).model_copy(update={"gnss_bias_m": bias})
    try:
        config = SitlConfig.make(**fields)
        vehicle = SimulatedVehicle(config, on_event=lambda line: print(line, flush=True))
    except SitlError as exc:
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
    sys.stdout.flush()
