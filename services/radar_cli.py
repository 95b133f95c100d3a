"""`skyfuse radar`: point clouds from TI mmWave UART recordings and DCA1000 raw captures, and the radar simulator.

Thin like services/cli.py: each command checks its options, calls the
agents.radar function that does the work, prints a summary and writes its
file whole or not at all. numpy and agents.radar are imported inside the
commands so that `skyfuse --help` stays instant.
"""

from __future__ import annotations

import enum
from pathlib import Path

import typer

from services.cli_help import Group, choice_value, command_for, config_option
from services.common import EXIT_CODES_HELP, console, fail

radar_app = typer.Typer(
    cls=Group,
    help="FMCW radar: UART recordings and DCA1000 captures to point clouds, and the raw-ADC simulator.",
    no_args_is_help=True,
)


class Cfar(str, enum.Enum):
    """RawChainConfig.cfar_kind: the CFAR detector."""

    ca = "ca"
    caso = "caso"
    cago = "cago"
    os = "os"


class DopplerWindow(str, enum.Enum):
    """RawChainConfig.doppler_window: the Doppler FFT window (rect's sidelobes pass a range-only CFAR as ghosts)."""

    hann = "hann"
    hamming = "hamming"
    blackman = "blackman"
    rect = "rect"


class Layout(str, enum.Enum):
    """The DCA1000's LVDS layout: four_lane (xWR12xx/14xx) or two_lane (xWR16xx/18xx)."""

    four_lane = "four_lane"
    two_lane = "two_lane"


class IQOrder(str, enum.Enum):
    """The order of a complex sample's halves: iq, or qi for a capture with I and Q swapped."""

    iq = "iq"
    qi = "qi"


def _read_cfg(path: Path):
    from agents.radar.config import RadarConfigError, read_cfg

    try:
        return read_cfg(path)
    except RadarConfigError as exc:
        fail(str(exc))


def _check_cloud_out(out: Path) -> None:
    """Refuse an output cloud path before any work: a suffix write_cloud knows and an existing folder."""
    from mapping.io import supported_suffixes

    if out.suffix.lower() not in supported_suffixes():
        fail(
            f"--out {out}: unknown cloud format {out.suffix or '(no suffix)'!r}; use one of {', '.join(supported_suffixes())}"
        )
    if not out.parent.is_dir():
        fail(f"--out {out}: the folder {out.parent} does not exist")


def _write_cloud(detections, out: Path) -> None:
    from mapping.io import CloudFileError, write_cloud

    if len(detections) == 0:
        fail(f"no points were detected, so {out} was not written")
    try:
        write_cloud(detections.to_point_cloud(), out)
    except CloudFileError as exc:
        fail(str(exc))


def _points_summary(counts) -> str:
    import numpy as np

    if len(counts) == 0:
        return "no frames"
    counts = np.asarray(counts)
    return f"points per frame min {counts.min()}, median {np.median(counts):g}, max {counts.max()}"


@radar_app.command("uart", cls=command_for(), epilog=EXIT_CODES_HELP)
def uart(
    recording: Path = typer.Argument(..., metavar="FILE.dat", help="UART capture of the demo's data port (.dat)."),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="CLOUD", help="Point cloud to write (.ply, .laz, .las, .pcd, .xyz)."
    ),
    cfg: Path | None = typer.Option(
        None, "--cfg", metavar="FILE.cfg", help="The demo .cfg the radar ran: gives SDK 1.x/2.x points their velocity."
    ),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="List every frame, not only the first ones."),
    first: int = typer.Option(5, "--first", min=0, metavar="N", help="Frames listed without --verbose."),
) -> None:
    """Decode a TI mmWave UART recording (magic-word framed TLV packets) into a sensor-frame point cloud.

    Prints the frames, the points per frame and the bytes skipped while
    resynchronising. Without --cfg, SDK 1.x/2.x points have no velocity (NaN).

    Example: skyfuse radar uart ../shared/data/radar/scatterplot_only.dat --cfg ../shared/data/radar/1443config.cfg --out out/scatter.ply
    """
    from agents.radar.uart import UartError, read_uart_file

    _check_cloud_out(out)
    config = _read_cfg(cfg) if cfg else None
    try:
        recording_data = read_uart_file(recording, config)
    except UartError as exc:
        fail(str(exc))
    summary = recording_data.summary
    frames = recording_data.frames
    if not frames:
        fail(
            f"{recording}: no TI UART packet found ({summary.skipped_bytes + summary.leading_bytes} bytes, "
            f"no magic word 02 01 04 03 06 05 08 07 followed by a valid packet)"
        )

    from rich import box
    from rich.table import Table

    screen = console()
    counts = [len(frame.detections) for frame in frames]
    shown = frames if verbose else frames[:first]
    if shown:
        table = Table(box=box.SIMPLE_HEAD)
        for column in ("frame", "points", "TLVs"):
            table.add_column(column, justify="right" if column != "TLVs" else "left")
        for frame in shown:
            tlvs = " ".join(f"{kind}×{n}" if n > 1 else str(kind) for kind, n in sorted(frame.tlv_counts.items()))
            table.add_row(str(frame.frame_number), str(len(frame.detections)), tlvs)
        screen.print(table)
        if len(shown) < len(frames):
            screen.print(f"… {len(frames) - len(shown)} more frames (--verbose lists them all)")
    screen.print(f"{recording.name}: {summary.frames} frames, {summary.points} points; {_points_summary(counts)}")
    screen.print(
        f"skipped bytes {summary.skipped_bytes} (dropped packets {summary.dropped_packets}); "
        f"{summary.leading_bytes} bytes before the first magic word"
    )
    _write_cloud(recording_data.detections, out)
    screen.print(f"wrote {out}")


@radar_app.command("raw", cls=command_for("agents.radar.chain:RawChainConfig"), epilog=EXIT_CODES_HELP)
def raw(
    capture: Path = typer.Argument(..., metavar="FILE.bin", help="DCA1000 raw ADC capture (.bin)."),
    cfg: Path = typer.Option(
        ..., "--cfg", metavar="FILE.cfg", help="The demo .cfg the radar ran: chirps, frame, CFAR, peak grouping, MOBF."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="CLOUD", help="Point cloud to write (.ply, .laz, .las, .pcd, .xyz)."
    ),
    config_file: Path | None = config_option("RawChainConfig fields over the chain the .cfg sets up"),
    cfar: Cfar | None = typer.Option(None, "--cfar", help="CFAR detector (default: the cfg's cfarCfg)."),
    mobf: bool | None = typer.Option(None, "--mobf/--no-mobf", help="Multi-object beamforming (default: the cfg's)."),
    azel: bool | None = typer.Option(
        None, "--azel", help="2-D azimuth-elevation FFT map with CFAR: several points per cell; {default azel}."
    ),
    doppler_window: DopplerWindow | None = typer.Option(
        None,
        "--doppler-window",
        help="Doppler FFT window (rect's sidelobes pass a range-only CFAR as ghosts); {default doppler_window}.",
    ),
    layout: Layout = typer.Option(
        Layout.four_lane, "--layout", help="LVDS layout: four_lane (xWR12xx/14xx) or two_lane (xWR16xx/18xx)."
    ),
    iq_order: IQOrder = typer.Option(IQOrder.iq, "--iq-order", help="iq, or qi for a capture with I and Q swapped."),
) -> None:
    """Run the host-side chain (range and Doppler FFTs, CFAR, peak grouping, angles) on a DCA1000 capture.

    Example: skyfuse radar raw out/cube.bin --cfg ../shared/data/radar/short_range_3D.cfg --cfar os --mobf --out out/raw.ply
    """
    _check_cloud_out(out)
    config = _read_cfg(cfg)

    import numpy as np
    from pydantic import ValidationError
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from agents.radar.angles import AngleError
    from agents.radar.chain import RawChainConfig, process_frames
    from agents.radar.dca1000 import DCA1000Error, read_dca1000
    from services.common import ConfigError, describe, load_settings

    flags = {
        "cfar_kind": choice_value(cfar),
        "mobf": mobf,
        "azel": azel,
        "doppler_window": choice_value(doppler_window),
    }
    try:
        overrides, source = load_settings(config_file, flags=flags)
        chain = RawChainConfig.from_radar_config(config, **overrides)
    except ConfigError as exc:
        fail(str(exc))
    except ValidationError as exc:
        fail(f"{source or cfg}: the chain cannot run this config: {describe(exc)}")
    except ValueError as exc:
        fail(f"{cfg}: the chain cannot run this config: {exc}")
    try:
        frames = read_dca1000(capture, config, layout=layout.value, iq_order=iq_order.value)
    except DCA1000Error as exc:
        fail(str(exc))

    columns = (TextColumn("frames"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    try:
        with Progress(*columns, console=console(stderr=True), transient=True) as progress:
            detections = process_frames(progress.track(frames, total=len(frames)), config, chain)
    except AngleError as exc:  # an FFT size the array's rows do not fit: known at the first frame
        fail(f"{source or cfg}: the chain cannot run this config: {exc}")
    per_frame = np.bincount(detections.frame, minlength=len(frames))

    screen = console()
    screen.print(f"{capture.name}: {len(frames)} frames, {len(detections)} points; {_points_summary(per_frame)}")
    screen.print(
        f"chain: {chain.cfar_kind} CFAR ({chain.cfar_dimensions}) at {chain.offset_db:g} dB, "
        f"Doppler window {chain.doppler_window}, peak grouping {'on' if chain.peak_grouping else 'off'}, "
        f"MOBF {'on' if chain.mobf else 'off'}, "
        f"angles {'az-el map' if chain.azel else 'azimuth FFT + elevation phase'}"
    )
    _write_cloud(detections, out)
    screen.print(f"wrote {out}")


@radar_app.command("simulate", cls=command_for("agents.radar.simulate:CaptureSimulation"), epilog=EXIT_CODES_HELP)
def simulate(
    targets: Path = typer.Option(
        ..., "--targets", "-t", metavar="FILE", help='Targets JSON: [{"range_m": 2.0, "azimuth_rad": 0.1, ...}].'
    ),
    cfg: Path = typer.Option(
        ..., "--cfg", metavar="FILE.cfg", help="TI demo .cfg giving the chirps, frame and virtual array."
    ),
    out: Path = typer.Option(..., "--out", "-o", metavar="FILE.bin", help="DCA1000 capture to write (.bin)."),
    config_file: Path | None = config_option("CaptureSimulation"),
    frames: int | None = typer.Option(
        None, "--frames", "-n", metavar="N", help="Frames, each with its own noise; {default frames}."
    ),
    snr_db: float | None = typer.Option(
        None, "--snr-db", metavar="DB", help="Per-sample SNR of an rcs-1 target, dB; {default snr_db}."
    ),
    seed: int | None = typer.Option(
        None, "--seed", metavar="N", help="Noise seed: the same seed gives the same file; {default seed}."
    ),
    adc_scale: float | None = typer.Option(
        None,
        "--adc-scale",
        metavar="COUNTS",
        help="ADC counts per unit amplitude (int16 capture); {default adc_scale}.",
    ),
    layout: Layout | None = typer.Option(
        None, "--layout", help="LVDS layout: four_lane (xWR12xx/14xx) or two_lane (xWR16xx/18xx); {default layout}."
    ),
    iq_order: IQOrder | None = typer.Option(
        None, "--iq-order", help="iq, or qi for a swapped capture; {default iq_order}."
    ),
) -> None:
    """Synthesise the raw ADC frames a config produces for point targets and write them as a DCA1000 .bin.

    Example: skyfuse radar simulate --targets targets.json --cfg ../shared/data/radar/short_range_3D.cfg --out out/cube.bin --frames 4
    """
    from agents.radar.simulate import CaptureSimulation
    from services.common import ConfigError, load_config

    flags = {"frames": frames, "snr_db": snr_db, "seed": seed, "adc_scale": adc_scale, "layout": choice_value(layout),
             "iq_order": choice_value(iq_order)}  # fmt: skip
    names = {"frames": "--frames", "snr_db": "--snr-db", "seed": "--seed", "adc_scale": "--adc-scale"}
    try:
        run = load_config(CaptureSimulation, config_file, flags=flags, flag_names=names)
    except ConfigError as exc:
        fail(str(exc))
    if not out.parent.is_dir():
        fail(f"--out {out}: the folder {out.parent} does not exist")
    config = _read_cfg(cfg)

    from agents.radar.dca1000 import DCA1000Error, write_dca1000
    from agents.radar.simulate import TargetsFileError, read_targets, simulate_frames
    from mapping.atomic import replaced_together

    try:
        scene = read_targets(targets)
    except TargetsFileError as exc:
        fail(str(exc))
    if not scene:
        fail(f"{targets}: the list of targets is empty")
    beyond = [i for i, t in enumerate(scene) if t.range_m > config.max_range_m]
    cube = simulate_frames(config, scene, run.snr_db, run.frames, run.seed, adc_scale=run.adc_scale)
    try:
        with replaced_together([out]) as (stand_in,):
            written = write_dca1000(stand_in, cube, config, layout=run.layout, iq_order=run.iq_order)
    except (DCA1000Error, OSError) as exc:
        fail(f"{out}: {exc}")

    screen = console()
    screen.print(
        f"{len(scene)} targets, {run.frames} frames of {config.num_chirps_per_frame} chirps × {config.num_rx} rx × "
        f"{config.num_samples} samples, SNR {run.snr_db:g} dB per sample, seed {run.seed}"
    )
    if beyond:
        screen.print(
            f"[yellow]warning:[/] targets {', '.join(map(str, beyond))} lie beyond the maximum range "
            f"{config.max_range_m:.2f} m and alias"
        )
    screen.print(f"wrote {out} ({written:,} bytes, {run.layout}, {run.iq_order})")
