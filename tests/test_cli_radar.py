"""`skyfuse radar uart|raw|simulate` as a user meets them: files in, a cloud or a capture out, bad input named in one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from agents.radar.config import parse_cfg, read_cfg
from agents.radar.dca1000 import bytes_per_frame, read_dca1000
from agents.radar.uart import read_uart_file
from mapping.io import read_cloud
from services.cli import app

ROOT = Path(__file__).resolve().parent.parent
RADAR_DATA = ROOT / ".." / "shared" / "data" / "radar"
needs_data = pytest.mark.skipif(
    not RADAR_DATA.exists(), reason="../shared/data/radar is missing: real-data tests need it"
)

# A small IWR1443 config: 3 Tx (Tx0, Tx2, Tx1), 4 Rx, 16 loops, 128 complex samples (short_range_3D.cfg's chirp).
CFG = """\
channelCfg 15 7 0
adcCfg 2 1
profileCfg 0 77 7 7 57.14 0 0 70 1 128 2604 0 0 30
chirpCfg 0 0 0 0 0 0 0 1
chirpCfg 1 1 0 0 0 0 0 4
chirpCfg 2 2 0 0 0 0 0 2
frameCfg 0 2 16 0 33.333 1 0
cfarCfg 0 2 8 4 3 0 1280
peakGrouping 1 1 1 1 114
multiObjBeamForming 1 0.5
clutterRemoval 0
"""
# Two targets in front of the radar, well inside the 6 m range of CFG.
TARGETS = [
    {"range_m": 2.0, "azimuth_rad": 0.2, "velocity_mps": -0.5},
    {"range_m": 3.5, "azimuth_rad": -0.3, "elevation_rad": 0.1, "velocity_mps": 0.4},
]

runner = CliRunner()


def radar(*args: str):
    return runner.invoke(app, ["radar", *map(str, args)])


def assert_fails_in_one_line(result, *words: str) -> None:
    """Exit code 1, one `error:` line on stderr naming `words`, and no traceback."""
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])


def assert_refused_as_usage(result, option: str, value: str) -> None:
    """Exit code 2: typer's choices refused `value` for `option`, naming both, without a traceback."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    message = " ".join(result.stderr.replace("│", " ").split())  # typer's usage box, its lines joined
    assert f"'{option}'" in message and f"'{value}' is not one of" in message, result.stderr


@pytest.fixture()
def files(tmp_path: Path) -> Path:
    (tmp_path / "radar.cfg").write_text(CFG)
    (tmp_path / "targets.json").write_text(json.dumps(TARGETS))
    return tmp_path


# --------------------------------------------------------------------------- uart


@needs_data
def test_uart_prints_frames_points_and_skipped_bytes_and_writes_every_point(tmp_path):
    recording, cfg = RADAR_DATA / "raw_data_sample.dat", RADAR_DATA / "1443config.cfg"
    expected = read_uart_file(recording, read_cfg(cfg))
    out = tmp_path / "cloud.laz"
    result = radar("uart", recording, "--cfg", cfg, "--out", out)
    assert result.exit_code == 0, result.output
    summary = expected.summary
    assert f"{summary.frames} frames, {summary.points} points" in result.stdout
    counts = [len(f.detections) for f in expected.frames]
    assert f"min {min(counts)}, median {np.median(counts):g}, max {max(counts)}" in result.stdout
    assert f"skipped bytes {summary.skipped_bytes}" in result.stdout
    assert f"{summary.leading_bytes} bytes before the first magic word" in result.stdout
    cloud = read_cloud(out)
    assert len(cloud) == summary.points
    np.testing.assert_allclose(cloud.xyz, expected.detections.xyz, atol=1e-3)  # LAZ keeps millimetres
    assert np.isfinite(cloud.attributes["velocity"]).all()  # the cfg gives SDK 2.x points their velocity


@needs_data
def test_uart_writes_the_ply_the_issue_names_with_velocity_snr_and_frame(tmp_path):
    recording = RADAR_DATA / "scatterplot_only.dat"
    out = tmp_path / "cloud.ply"
    result = radar("uart", recording, "--cfg", RADAR_DATA / "1443config.cfg", "--out", out)
    assert result.exit_code == 0, result.output
    cloud = read_cloud(out)
    assert len(cloud) == read_uart_file(recording).summary.points
    assert {"velocity", "snr", "frame"} <= set(cloud.attributes)


@needs_data
def test_uart_lists_the_first_frames_or_with_verbose_every_frame(tmp_path):
    recording = RADAR_DATA / "heatmap_scatterplot.dat"
    frames = read_uart_file(recording).frames

    def listed(result) -> list[str]:
        numbers = {str(f.frame_number) for f in frames}
        return [line.split()[0] for line in result.stdout.splitlines() if line.split() and line.split()[0] in numbers]

    short = radar("uart", recording, "--out", tmp_path / "a.xyz", "--first", "3")
    full = radar("uart", recording, "--out", tmp_path / "b.xyz", "--verbose")
    assert short.exit_code == 0 and full.exit_code == 0, short.output + full.output
    assert listed(short) == [str(f.frame_number) for f in frames[:3]]
    assert f"… {len(frames) - 3} more frames" in short.stdout
    assert listed(full) == [str(f.frame_number) for f in frames]


def test_uart_of_a_missing_file_fails_and_writes_nothing(tmp_path):
    out = tmp_path / "cloud.laz"
    assert_fails_in_one_line(radar("uart", tmp_path / "none.dat", "--out", out), "none.dat")
    assert not out.exists()


def test_uart_of_bytes_without_a_packet_fails_and_writes_nothing(tmp_path):
    noise = tmp_path / "noise.dat"
    noise.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    out = tmp_path / "cloud.laz"
    assert_fails_in_one_line(radar("uart", noise, "--out", out), "no TI UART packet")
    assert not out.exists()


@needs_data
def test_uart_with_a_malformed_cfg_names_the_line_and_writes_nothing(files):
    (files / "bad.cfg").write_text(CFG.replace("frameCfg 0 2 16 0 33.333 1 0", "frameCfg 0 2 sixteen 0 33.333 1 0"))
    out = files / "cloud.laz"
    result = radar("uart", RADAR_DATA / "scatterplot_only.dat", "--cfg", files / "bad.cfg", "--out", out)
    assert_fails_in_one_line(result, "bad.cfg", "line 7", "frameCfg")
    assert not out.exists()


def test_an_output_format_no_writer_knows_is_refused_before_any_work(files):
    assert_fails_in_one_line(radar("uart", files / "any.dat", "--out", files / "cloud.obj"), "cloud.obj", ".obj")


# --------------------------------------------------------------------------- simulate


def test_simulate_writes_a_capture_of_whole_frames_and_the_same_seed_gives_the_same_bytes(files):
    config = parse_cfg(CFG)
    a, b, c = files / "a.bin", files / "b.bin", files / "c.bin"
    for out, seed in ((a, 3), (b, 3), (c, 4)):
        result = radar(
            "simulate",
            "--targets",
            files / "targets.json",
            "--cfg",
            files / "radar.cfg",
            "--out",
            out,
            "--frames",
            "2",
            "--snr-db",
            "10",
            "--seed",
            seed,
        )
        assert result.exit_code == 0, result.output
    assert a.stat().st_size == 2 * bytes_per_frame(config)
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()
    assert read_dca1000(a, config).shape == (2, config.num_chirps_per_frame, config.num_rx, config.num_samples)
    assert "wrote" in result.stdout and not [p for p in files.iterdir() if p.name.startswith(".")]


def test_simulate_takes_its_settings_from_a_config_file_and_the_flags_override_it(files):
    args = ["simulate", "--targets", files / "targets.json", "--cfg", files / "radar.cfg"]
    (files / "sim.yaml").write_text("frames: 2\nsnr_db: 10\nseed: 5\n")
    assert radar(*args, "--out", files / "flags.bin", "--frames", "2", "--snr-db", "10", "--seed", "3").exit_code == 0
    assert radar(*args, "--out", files / "file.bin", "-c", files / "sim.yaml", "--seed", "3").exit_code == 0
    assert (files / "file.bin").read_bytes() == (files / "flags.bin").read_bytes()  # the file's, then --seed's
    (files / "bad.yaml").write_text("frames: 0\n")
    out = files / "never.bin"
    assert_fails_in_one_line(radar(*args, "--out", out, "-c", files / "bad.yaml"), "bad.yaml", "frames")
    assert not out.exists()


def test_simulate_with_targets_that_are_not_json_fails_and_writes_nothing(files):
    (files / "bad.json").write_text('[{"range_m": 2.0,}]')
    out = files / "cube.bin"
    result = radar("simulate", "--targets", files / "bad.json", "--cfg", files / "radar.cfg", "--out", out)
    assert_fails_in_one_line(result, "bad.json", "not valid JSON")
    assert not out.exists()


def test_simulate_with_an_invalid_target_names_it_and_writes_nothing(files):
    (files / "bad.json").write_text(json.dumps([TARGETS[0], {"range_m": -1.0}]))
    out = files / "cube.bin"
    result = radar("simulate", "--targets", files / "bad.json", "--cfg", files / "radar.cfg", "--out", out)
    assert_fails_in_one_line(result, "target 1", "range_m")
    assert not out.exists()


def test_simulate_with_a_malformed_cfg_fails_and_writes_nothing(files):
    (files / "bad.cfg").write_text(CFG.replace("channelCfg 15 7 0\n", ""))
    out = files / "cube.bin"
    result = radar("simulate", "--targets", files / "targets.json", "--cfg", files / "bad.cfg", "--out", out)
    assert_fails_in_one_line(result, "bad.cfg", "channelCfg")
    assert not out.exists()


# --------------------------------------------------------------------------- raw


@pytest.fixture()
def capture(files: Path) -> Path:
    out = files / "cube.bin"
    result = radar(
        "simulate",
        "--targets",
        files / "targets.json",
        "--cfg",
        files / "radar.cfg",
        "--out",
        out,
        "--frames",
        "3",
        "--snr-db",
        "15",
        "--seed",
        "1",
    )
    assert result.exit_code == 0, result.output
    return out


def test_raw_finds_the_simulated_targets_in_every_frame(files, capture):
    out = files / "cloud.laz"
    result = radar("raw", capture, "--cfg", files / "radar.cfg", "--out", out)
    assert result.exit_code == 0, result.output
    assert "3 frames" in result.stdout and "wrote" in result.stdout
    cloud = read_cloud(out)
    frames = cloud.attributes["frame"]
    assert sorted(set(frames.tolist())) == [0, 1, 2]
    for target in TARGETS:
        az, el = target["azimuth_rad"], target.get("elevation_rad", 0.0)
        truth = target["range_m"] * np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
        near = np.linalg.norm(cloud.xyz[:, :2] - truth[:2], axis=1) < 0.25  # azimuth resolution at a few metres
        assert set(frames[near].tolist()) == {0, 1, 2}, target


def test_raw_runs_each_cfar_with_mobf_and_the_azimuth_elevation_map(files, capture):
    for cfar in ("ca", "caso", "cago", "os"):
        result = radar(
            "raw",
            capture,
            "--cfg",
            files / "radar.cfg",
            "--out",
            files / f"{cfar}.xyz",
            "--cfar",
            cfar,
            "--mobf",
            "--azel",
        )
        assert result.exit_code == 0, (cfar, result.output)
        assert f"{cfar} CFAR" in result.stdout and "MOBF on" in result.stdout and "az-el map" in result.stdout
        assert len(read_cloud(files / f"{cfar}.xyz")) >= 3 * len(TARGETS) // 2


def test_raw_defaults_to_a_hann_doppler_window_and_takes_another(files, capture):
    result = radar("raw", capture, "--cfg", files / "radar.cfg", "--out", files / "hann.xyz")
    assert result.exit_code == 0 and "Doppler window hann" in result.stdout, result.output
    result = radar(
        "raw", capture, "--cfg", files / "radar.cfg", "--out", files / "rect.xyz", "--doppler-window", "rect"
    )
    assert result.exit_code == 0 and "Doppler window rect" in result.stdout, result.output
    out = files / "cloud.xyz"
    bad = radar("raw", capture, "--cfg", files / "radar.cfg", "--out", out, "--doppler-window", "kaiser")
    assert_refused_as_usage(bad, "--doppler-window", "kaiser")
    assert not out.exists()


def test_raw_of_a_capture_whose_size_does_not_match_the_cfg_fails_and_writes_nothing(files, capture):
    cut = files / "cut.bin"
    cut.write_bytes(capture.read_bytes()[:-1000])
    out = files / "cloud.laz"
    result = radar("raw", cut, "--cfg", files / "radar.cfg", "--out", out)
    assert_fails_in_one_line(result, "cut.bin", "bytes per frame")
    assert not out.exists()


def test_raw_of_a_missing_capture_or_an_unknown_cfar_fails_and_writes_nothing(files, capture):
    out = files / "cloud.laz"
    assert_fails_in_one_line(radar("raw", files / "none.bin", "--cfg", files / "radar.cfg", "--out", out), "none.bin")
    assert_refused_as_usage(
        radar("raw", capture, "--cfg", files / "radar.cfg", "--out", out, "--cfar", "max"), "--cfar", "max"
    )
    assert not out.exists()


def test_raw_with_an_angle_fft_shorter_than_the_array_fails_in_one_line_and_writes_nothing(files, capture):
    settings = files / "chain.json"
    settings.write_text('{"angle_fft_size": 3}')
    out = files / "cloud.laz"
    result = radar("raw", capture, "--cfg", files / "radar.cfg", "--out", out, "-c", settings)
    assert_fails_in_one_line(result, "chain.json", "azimuth FFT size 3")
    assert not out.exists()


def test_the_installed_command_reports_bad_input_without_a_traceback(files):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "radar",
            "raw",
            str(files / "none.bin"),
            "--cfg",
            str(files / "radar.cfg"),
            "--out",
            str(files / "cloud.ply"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error:"), proc.stderr
