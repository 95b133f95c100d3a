"""Raw-ADC radar chain: skyfuse (agents.radar.chain) against OpenRadar (PyPI `openradar`, imported as `mmwave`).

Cube. The thesis's Table 1 chirp (77 GHz, 65.998 MHz/µs, 5000 ksps, 256
complex samples: 4.4 cm range bins) on the IWR1443's 3 Tx × 4 Rx, with 128
loops: 128 chirps per Tx, 384 chirps per frame, so after the TDM demux the
cube is 128 chirps × 12 virtual channels × 256 samples, the issue's size
(the 128 is the Doppler dimension). Frames come from
`agents.radar.simulate.simulate_frames`: a handful of point targets spread
in range, velocity and azimuth (the truth), complex white noise at
--snr-db per ADC sample, independent noise per frame.

Steps compared, the same on both sides: range FFT (Hann) → Doppler FFT
(Hann) → non-coherent integration over the 12 channels as TI's detection
matrix Σ log2|X| → CA-CFAR along Doppler and along range, a cell detected
when both pass (OpenRadar's demo scheme; skyfuse's cfar_dimensions
"range_doppler") with the same guard and training cells and the same offset
in dB → peak grouping (local maxima). skyfuse runs the range FFT, Doppler
FFT and integration of a `chain.FramePlan`'s `processing.SpectrumPlan` (as
the chain does: complex64 in place, windows made once, the fftshift folded
into the Doppler window, buffers reused from frame to frame; the same
results as `processing.range_fft`, `doppler_fft`, `integrate`), then
`chain.detect` and `chain.candidate_cells`; OpenRadar runs `dsp.range_processing`,
`dsp.doppler_processing` (its TDM demux, FFT and log2 sum), `dsp.ca_` along
each axis (one call per axis over the whole map: its demo's
`np.apply_along_axis` per row and column is slower), and
`dsp.peak_grouping_along_doppler` (its vectorised peak grouping; the
range-and-Doppler `dsp.peak_grouping` is tried once and its failure shown).
OpenRadar's CFAR windows wrap on both axes, skyfuse clips the range axis.
Static clutter removal is off on both (the config says clutterRemoval 0).
Both FFTs are Hann on both sides, skyfuse's chain default: OpenRadar's
functions default to no window (rect) and are asked for `Window.HANNING`,
numpy's symmetric Hann, where skyfuse takes scipy's periodic one (the same
work; the sidelobes differ a little).

skyfuse only: TDM phase correction, the azimuth FFT, the elevation from the
phase, multi-object beamforming and the Cartesian points (the "skyfuse full
chain" row, `chain.process_frame`), whose points on targets are scored for
elevation (degrees) and velocity (Doppler bins) against the truth: the TDM
correction and the velocity use the interpolated Doppler. OpenRadar's angle
step `dsp.naive_xyz` is called once on the detections to show whether it
runs under numpy 2.

Truth. A detection finds a target when it lies within 1 range bin and 1
Doppler bin (circular) of it; a detection near no target is a false alarm.

Times are medians over --runs passes over all the frames, after one warm-up
pass, in ms per frame; the methods take turns within each pass, so the
machine's load falls on all alike. A second table times each stage alone
on the previous stage's output (inputs in cache), to show where the time
goes; the stages add up to less than a whole frame, whose input is new (not
in cache). "one core" runs the skyfuse rows again in a child process with
OMP_NUM_THREADS, OPENBLAS_NUM_THREADS and MKL_NUM_THREADS set to
1 before numpy is imported and the process pinned to one CPU with
os.sched_setaffinity (threadpoolctl is not installed).

    python benchmarks/radar_pipeline.py             # 16 frames, 7 runs
    python benchmarks/radar_pipeline.py --quick     # 2 frames, 2 runs (a smoke test, < 20 s)
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

ONE_CORE_FLAG = "--one-core-worker"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

if ONE_CORE_FLAG in sys.argv:  # before numpy loads its thread pools
    for _name in THREAD_VARIABLES:
        os.environ[_name] = "1"
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.radar import chain as radar_chain  # noqa: E402
from agents.radar import processing  # noqa: E402
from agents.radar.config import RadarConfig, parse_cfg  # noqa: E402
from agents.radar.simulate import Target, simulate_frames  # noqa: E402

# The thesis's Table 1 chirp with the IWR1443's three Tx (Tx0, Tx2, Tx1 as in short_range_3D.cfg) and 128 loops.
BENCH_CFG = """\
sensorStop
flushCfg
dfeDataOutputMode 1
channelCfg 15 7 0
adcCfg 2 1
adcbufCfg 0 1 0 1
profileCfg 0 77 7 6 60 0 0 65.998 1 256 5000 0 0 30
chirpCfg 0 0 0 0 0 0 0 1
chirpCfg 1 1 0 0 0 0 0 4
chirpCfg 2 2 0 0 0 0 0 2
frameCfg 0 2 128 0 100 1 0
cfarCfg 0 2 8 4 3 0 1280
peakGrouping 1 1 1 1 255
multiObjBeamForming 1 0.5
clutterRemoval 0
sensorStart
"""

# (range m, radial velocity m/s, azimuth deg, elevation deg): spread over the map, off the bin centres.
TRUTH = [
    (1.53, 0.0, 0.0, 0.0),
    (2.71, -1.23, 12.0, 5.0),
    (4.06, 0.61, -25.0, 0.0),
    (5.93, 2.44, 35.0, -8.0),
    (7.48, -3.05, -10.0, 10.0),
    (9.37, 1.88, 20.0, 0.0),
]


def bench_config() -> RadarConfig:
    return parse_cfg(BENCH_CFG, source="benchmarks/radar_pipeline.py")


def bench_chain(radar: RadarConfig) -> radar_chain.RawChainConfig:
    """The skyfuse chain of the comparison: the steps OpenRadar has, with the cfg's 15 dB threshold."""
    return radar_chain.RawChainConfig.from_radar_config(
        radar,
        integration="log2",
        cfar_kind="ca",
        cfar_dimensions="range_doppler",
        window="hann",
        doppler_window="hann",
        guard=(2, 4),
        training=(8, 8),
    )


def targets() -> list[Target]:
    return [
        Target(range_m=r, velocity_mps=v, azimuth_rad=np.radians(az), elevation_rad=np.radians(el))
        for r, v, az, el in TRUTH
    ]


def median_ms_per_frame(methods: dict, frames: np.ndarray, runs: int) -> dict[str, tuple[float, list]]:
    """Per method: the median over `runs` passes of the ms per frame, and the last pass's results.

    One warm-up pass each first (caches, FFT plans, page faults); then the
    methods take turns within every run, so a change in the machine's load
    falls on all of them alike.
    """
    results = {name: [fn(f) for f in frames] for name, fn in methods.items()}
    times: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(runs):
        for name, fn in methods.items():
            t0 = time.perf_counter()
            results[name] = [fn(f) for f in frames]
            times[name].append((time.perf_counter() - t0) * 1e3 / len(frames))
    return {name: (statistics.median(times[name]), results[name]) for name in methods}


# --- skyfuse ----------------------------------------------------------------------


def skyfuse_stages(radar: RadarConfig, chain: radar_chain.RawChainConfig) -> list[tuple[str, object]]:
    """The compared steps as (name, function of the previous step's output); the last gives (signed Doppler, range) cells.

    The FFT steps run on a `FramePlan`'s SpectrumPlan, as the chain does: windows made once, buffers reused.
    """
    spectra = radar_chain.FramePlan(radar, chain).spectra

    def range_step(frame):
        return spectra.range_fft(processing.virtual_cube(frame, radar))

    def doppler_step(spectrum):
        return spectra.integrate(spectra.doppler_fft(spectrum), mode=chain.integration)

    def cfar_step(rd_map):
        return rd_map, radar_chain.detect(rd_map, chain, radar.num_virtual)

    def grouping_step(mapped):
        rd_map, cfar = mapped
        rows, bins = radar_chain.candidate_cells(cfar, rd_map, chain)
        return np.column_stack([rows - radar.num_loops // 2, bins])

    return [
        ("range FFT", range_step),
        ("Doppler FFT + Σlog2", doppler_step),
        ("CFAR", cfar_step),
        ("peak grouping", grouping_step),
    ]


def composed(stages: list[tuple[str, object]]):
    def run(frame):
        value = frame
        for _, step in stages:
            value = step(value)
        return value

    return run


def skyfuse_full_chain(radar: RadarConfig, chain: radar_chain.RawChainConfig):
    return lambda frame: radar_chain.process_frame(frame, radar, chain)


# --- OpenRadar --------------------------------------------------------------------


def load_openradar(notes: list[str]):
    """mmwave.dsp, or None. Import problems go into `notes`; nothing of OpenRadar is changed."""
    try:
        from mmwave import dsp

        return dsp
    except ImportError as exc:
        if importlib.util.find_spec("mmwave") is None:
            notes.append("OpenRadar is not installed (pip install openradar): only skyfuse rows are shown")
            return None
        notes.append(
            f"`import mmwave` fails: {type(exc).__name__}: {exc}. mmwave/__init__.py imports "
            "mmwave.clustering, which needs scikit-learn (openradar declares no dependencies). "
            "mmwave.dsp itself needs only numpy and scipy, so it is loaded on its own, "
            "without running mmwave/__init__.py"
        )
    try:
        spec = importlib.util.find_spec("mmwave")
        package = types.ModuleType("mmwave")
        package.__path__ = list(spec.submodule_search_locations)
        sys.modules["mmwave"] = package
        return importlib.import_module("mmwave.dsp")
    except Exception as exc:  # anything OpenRadar raises is reported, not fixed
        notes.append(f"mmwave.dsp cannot be loaded either: {type(exc).__name__}: {exc}")
        return None


def openradar_stages(dsp, radar: RadarConfig, chain: radar_chain.RawChainConfig) -> list[tuple[str, object]]:
    """OpenRadar's range_processing, doppler_processing, ca_ along both axes and Doppler peak grouping, as stages."""
    offset = chain.offset_db / processing.log2_map_unit_db(radar.num_virtual)  # dB → units of the Σ log2|X| map
    (guard_doppler, guard_range), (train_doppler, train_range) = chain.guard, chain.training
    loops = radar.num_loops
    record = np.dtype({"names": ["rangeIdx", "dopplerIdx", "peakVal", "SNR"], "formats": ["<i4", "<i4", "<f4", "<f4"]})

    def range_step(frame):
        return dsp.range_processing(frame, window_type_1d=dsp.Window.HANNING)

    def doppler_step(range_cube):
        det_matrix, _ = dsp.doppler_processing(
            range_cube,
            num_tx_antennas=radar.num_tx,
            clutter_removal_enabled=False,
            interleaved=True,
            window_type_2d=dsp.Window.HANNING,
        )
        return det_matrix  # (range, Doppler), Doppler not shifted

    def cfar_step(det_matrix):
        # ca_ filters along the last axis of a whole map in one call (faster than its demo's apply_along_axis)
        threshold_doppler, _ = dsp.ca_(det_matrix, l_bound=offset, guard_len=guard_doppler, noise_len=train_doppler)
        threshold_range, noise_range = dsp.ca_(
            np.ascontiguousarray(det_matrix.T), l_bound=offset, guard_len=guard_range, noise_len=train_range
        )
        mask = (det_matrix > threshold_doppler) & (det_matrix > threshold_range.T)
        mask[: chain.min_range_bin] = False
        if chain.max_range_bin is not None:
            mask[chain.max_range_bin + 1 :] = False
        return det_matrix, mask, noise_range.T

    def grouping_step(mapped):
        det_matrix, mask, noise_range = mapped
        cells = np.argwhere(mask)
        objects = np.zeros(len(cells), dtype=record)
        objects["rangeIdx"], objects["dopplerIdx"] = cells[:, 0], cells[:, 1]
        objects["peakVal"] = det_matrix[cells[:, 0], cells[:, 1]]
        objects["SNR"] = objects["peakVal"] - noise_range[cells[:, 0], cells[:, 1]]
        grouped = dsp.peak_grouping_along_doppler(objects, det_matrix, loops)
        doppler = grouped["dopplerIdx"].astype(np.int64)
        return np.column_stack([np.where(doppler >= loops // 2, doppler - loops, doppler), grouped["rangeIdx"]])

    return [
        ("range FFT", range_step),
        ("Doppler FFT + Σlog2", doppler_step),
        ("CFAR", cfar_step),
        ("peak grouping", grouping_step),
    ]


def stage_breakdown(stages: list[tuple[str, object]], frame: np.ndarray, runs: int) -> list[float]:
    """ms of each stage alone, on the previous stage's output (median of max(runs, 5) calls; inputs stay in cache)."""
    times, value = [], frame
    for _, step in stages:
        step(value)
        samples = []
        for _ in range(max(runs, 5)):
            t0 = time.perf_counter()
            out = step(value)
            samples.append((time.perf_counter() - t0) * 1e3)
        times.append(statistics.median(samples))
        value = out
    return times


def openradar_probes(dsp, radar: RadarConfig, frame: np.ndarray, cells: np.ndarray, notes: list[str]) -> None:
    """Call OpenRadar's range-and-Doppler peak grouping and its angle step once; report what breaks."""
    range_cube = dsp.range_processing(frame, window_type_1d=dsp.Window.HANNING)
    det_matrix, aoa_input = dsp.doppler_processing(
        range_cube, num_tx_antennas=radar.num_tx, window_type_2d=dsp.Window.HANNING
    )
    doppler = np.mod(cells[:, 0], radar.num_loops)
    raw = np.column_stack([cells[:, 1], doppler, det_matrix[cells[:, 1], doppler]]).astype(np.int64)
    try:
        dsp.peak_grouping(raw, det_matrix.ravel(), radar.num_loops, radar.num_range_bins - 1, 1, 1, 1)
        notes.append("dsp.peak_grouping (range and Doppler) runs")
    except Exception as exc:
        why = (
            " (it allocates its output with 0 rows: a bug of its own, not numpy 2's)"
            if isinstance(exc, IndexError)
            else ""
        )
        notes.append(f"dsp.peak_grouping (range and Doppler) fails: {type(exc).__name__}: {exc}{why}")
    try:
        dsp.naive_xyz(aoa_input[cells[:, 1], :, doppler].T, num_tx=radar.num_tx, num_rx=radar.num_rx)
        notes.append("dsp.naive_xyz (angles) runs")
    except Exception as exc:
        notes.append(f"dsp.naive_xyz (angles) fails under numpy {np.__version__}: {type(exc).__name__}: {exc}")


# --- truth ------------------------------------------------------------------------


def truth_cells(radar: RadarConfig) -> np.ndarray:
    """(signed Doppler bin, range bin) nearest each target."""
    return np.round([(v / radar.velocity_resolution_mps, r / radar.range_resolution_m) for r, v, _, _ in TRUTH])


def score(per_frame_cells: list[np.ndarray], radar: RadarConfig) -> tuple[float, float, float]:
    """Targets found (fraction), false alarms per frame and detections per frame.

    A detection matches a target when it is within 1 range bin and 1 Doppler
    bin (circular) of the target's nearest bin.
    """
    found, false_alarms, total = 0, 0, 0
    for cells in per_frame_cells:
        near = near_targets(cells, radar)
        found += int(near.any(axis=0).sum())
        false_alarms += int((~near.any(axis=1)).sum())
        total += len(cells)
    frames = len(per_frame_cells)
    return found / (frames * len(TRUTH)), false_alarms / frames, total / frames


def near_targets(cells: np.ndarray, radar: RadarConfig) -> np.ndarray:
    """(detections, targets) mask: within 1 range bin and 1 Doppler bin (circular) of the target's nearest bin."""
    truth = truth_cells(radar)
    cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    d_doppler = (cells[:, None, 0] - truth[None, :, 0] + radar.num_loops / 2) % radar.num_loops - radar.num_loops / 2
    return (np.abs(d_doppler) <= 1) & (np.abs(cells[:, None, 1] - truth[None, :, 1]) <= 1)


def point_errors(per_frame_detections: list, radar: RadarConfig) -> tuple[np.ndarray, np.ndarray]:
    """Elevation error (degrees) and velocity error (Doppler bins) of each skyfuse point that finds a target."""
    truth = np.array([(v, el) for _, v, _, el in TRUTH])
    elevation, velocity = [], []
    for det in per_frame_detections:
        near = near_targets(cells_of(det, radar), radar)
        hit = near.any(axis=1)
        target = np.argmax(near[hit], axis=1)
        xyz = det.xyz[hit]
        elevation.append(np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1))) - truth[target, 1])
        velocity.append((det.velocity[hit] - truth[target, 0]) / radar.velocity_resolution_mps)
    return np.concatenate(elevation), np.concatenate(velocity)


def cells_of(detections, radar: RadarConfig) -> np.ndarray:
    """(signed Doppler bin, range bin) of skyfuse's points, from their range and velocity."""
    rng = np.linalg.norm(detections.xyz, axis=1)
    return np.column_stack(
        [np.round(detections.velocity / radar.velocity_resolution_mps), np.round(rng / radar.range_resolution_m)]
    )


# --- one core ---------------------------------------------------------------------


def one_core_worker(frames_n: int, runs: int, snr_db: float, seed: int) -> None:
    radar = bench_config()
    chain = bench_chain(radar)
    frames = simulate_frames(radar, targets(), snr_db, frames_n, seed)
    timed = median_ms_per_frame(
        {"same": composed(skyfuse_stages(radar, chain)), "full": skyfuse_full_chain(radar, chain)}, frames, runs
    )
    same_ms, full_ms = timed["same"][0], timed["full"][0]
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    print(json.dumps({"same_ms": same_ms, "full_ms": full_ms, "cpus": cpus}))


def one_core(frames_n: int, runs: int, snr_db: float, seed: int) -> dict | None:
    command = [
        sys.executable,
        __file__,
        ONE_CORE_FLAG,
        "--frames",
        str(frames_n),
        "--runs",
        str(runs),
        "--snr-db",
        str(snr_db),
        "--seed",
        str(seed),
    ]
    env = {**os.environ, **{name: "1" for name in THREAD_VARIABLES}}
    proc = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    if proc.returncode != 0:
        print(f"one-core run failed: {proc.stderr.strip().splitlines()[-1:]}", flush=True)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --- main -------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=7, help="timed passes over the frames; the table shows medians")
    parser.add_argument("--frames", type=int, default=16, help="simulated frames (independent noise)")
    parser.add_argument("--snr-db", type=float, default=-15.0, help="per-sample SNR of each target, dB")
    parser.add_argument("--seed", type=int, default=5, help="noise seed")
    parser.add_argument("--quick", action="store_true", help="2 frames, 2 runs (a smoke test)")
    parser.add_argument(ONE_CORE_FLAG, action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    runs, frames_n = (2, 2) if args.quick else (max(args.runs, 1), max(args.frames, 1))
    if args.one_core_worker:
        one_core_worker(frames_n, runs, args.snr_db, args.seed)
        return

    radar = bench_config()
    chain = bench_chain(radar)
    frames = simulate_frames(radar, targets(), args.snr_db, frames_n, args.seed)
    print(
        f"cube: {radar.num_loops} chirps × {radar.num_virtual} virtual channels × {radar.num_samples} samples "
        f"({radar.num_chirps_per_frame} chirps per frame, {radar.num_tx} Tx in TDM); {len(TRUTH)} targets, "
        f"SNR {args.snr_db:g} dB per sample, {frames_n} frames; range bin {radar.range_resolution_m * 100:.2f} cm, "
        f"Doppler bin {radar.velocity_resolution_mps:.3f} m/s",
        flush=True,
    )
    print(
        f"CFAR: CA along Doppler (guard {chain.guard[0]}, training {chain.training[0]}) and range "
        f"(guard {chain.guard[1]}, training {chain.training[1]}), {chain.offset_db:g} dB on Σ log2|X|",
        flush=True,
    )

    notes: list[str] = []
    methods = {"same": composed(skyfuse_stages(radar, chain)), "full": skyfuse_full_chain(radar, chain)}
    dsp = load_openradar(notes)
    if dsp is not None:
        openradar = composed(openradar_stages(dsp, radar, chain))
        try:
            openradar(frames[0])
            methods["openradar"] = openradar
        except Exception as exc:  # report where OpenRadar breaks; never patch it
            notes.append(f"OpenRadar's chain fails: {type(exc).__name__}: {exc}")
    timed = median_ms_per_frame(methods, frames, runs)

    same_ms, same_cells = timed["same"]
    full_ms, full_detections = timed["full"]
    rows = [
        ["skyfuse same steps", same_ms, *score(same_cells, radar), "range/Doppler FFT, Σlog2, CA-CFAR, 2-D grouping"],
        [
            "skyfuse full chain",
            full_ms,
            *score([cells_of(d, radar) for d in full_detections], radar),
            f"+ TDM, angles, MOBF, xyz: {np.mean([len(d) for d in full_detections]):.1f} points/frame",
        ],
    ]
    openradar_ms = None
    if "openradar" in timed:
        openradar_ms, openradar_cells = timed["openradar"]
        rows.append(
            [
                "OpenRadar same steps",
                openradar_ms,
                *score(openradar_cells, radar),
                "range_processing, doppler_processing, ca_ ×2, Doppler grouping",
            ]
        )
        notes.append(
            "OpenRadar's vectorised peak grouping compares Doppler neighbours only, so a target's range "
            "neighbours stay: its det/frame exceeds the targets found with no false alarm"
        )
        try:
            openradar_probes(dsp, radar, frames[0], same_cells[0], notes)
        except Exception as exc:
            notes.append(f"OpenRadar probes fail: {type(exc).__name__}: {exc}")
    print(
        f"  timed: skyfuse {same_ms:.2f} / {full_ms:.2f} ms per frame (same steps / full chain)"
        + (f", OpenRadar {openradar_ms:.2f}" if openradar_ms is not None else ""),
        flush=True,
    )

    single = one_core(frames_n, runs, args.snr_db, args.seed)
    if single is not None:
        where = f"CPU {single['cpus']}" if single["cpus"] else "threads 1"
        rows.append(["skyfuse full, one core", single["full_ms"], None, None, None, f"{where}, *_NUM_THREADS=1"])
        rows.append(["skyfuse same, one core", single["same_ms"], None, None, None, f"{where}, *_NUM_THREADS=1"])

    print(
        f"\nmedian of {runs} run(s) over {frames_n} frame(s); found = targets detected within 1 range and "
        "1 Doppler bin; FA = false alarms\n"
    )
    header = f"{'method':<24}{'ms/frame':>9}{'found':>8}{'FA/frame':>10}{'det/frame':>11}  note"
    print(header)
    print("-" * len(header))
    for name, ms, found, fa, det, note in rows:
        quality = f"{found:>8.0%}{fa:>10.1f}{det:>11.1f}" if found is not None else f"{'':>8}{'':>10}{'':>11}"
        print(f"{name:<24}{ms:>9.2f}{quality}  {note}")

    elevation_error, velocity_error = np.abs(point_errors(full_detections, radar))
    print(
        f"\nskyfuse full chain, its {len(elevation_error)} points on targets (5 of 6 velocities between Doppler "
        f"bins): elevation error median {np.median(elevation_error):.2f}°, max {np.max(elevation_error):.2f}°; "
        f"velocity error median {np.median(velocity_error):.3f}, max {np.max(velocity_error):.3f} bins"
    )

    print("\nstages alone, ms (each on the previous stage's output, in cache: they add up to less than a frame)\n")
    stages = skyfuse_stages(radar, chain)
    names = [name for name, _ in stages]
    ours = stage_breakdown(stages, frames[0], runs)
    theirs = stage_breakdown(openradar_stages(dsp, radar, chain), frames[0], runs) if openradar_ms is not None else None
    header = f"{'stage':<24}{'skyfuse':>9}{'OpenRadar':>11}{'ratio':>8}"
    print(header)
    print("-" * len(header))
    for i, name in enumerate(names):
        other = f"{theirs[i]:>11.2f}{theirs[i] / ours[i]:>7.1f}×" if theirs else f"{'—':>11}{'':>8}"
        print(f"{name:<24}{ours[i]:>9.2f}{other}")

    print()
    if openradar_ms is not None:
        ratio = openradar_ms / same_ms
        print(
            f"OpenRadar time / skyfuse time, same steps: {ratio:.1f}×  "
            f"(goal ≥ 3×: {'met' if ratio >= 3 else 'NOT met'})"
        )
    else:
        print("OpenRadar time / skyfuse time, same steps: not measured (goal ≥ 3×: NOT checked)")
    if single is not None:
        ok = single["full_ms"] < 10.0
        print(
            f"skyfuse full chain on one core: {single['full_ms']:.2f} ms/frame (goal < 10 ms: {'met' if ok else 'NOT met'})"
        )
    for note in notes:
        print(f"note: {note}")


if __name__ == "__main__":
    main()
