"""The benchmarks stay runnable: each one's quick variant runs to its table."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run_benchmark(script: str, *args: str) -> list[str]:
    """Run benchmarks/`script` with `args`; its stdout lines (it must exit 0)."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.splitlines()


def test_plan_scale_quick_prints_its_table_with_the_baseline_ratio():
    lines = run_benchmark("plan_scale.py", "--quick")
    assert any(line.startswith("3 agents, 1 km²       skyfuse") for line in lines)
    assert any(line.startswith("3 agents, 1 km²       strips") for line in lines)
    assert any("ratio" in line and "makespan" in line for line in lines)
    covered = next(line for line in lines if "skyfuse" in line).split()[-2]
    # skyfuse covers the whole free region; the parts' overlap bands (part_overlap_m) count twice, hence ≥ 100 %
    assert 100.0 <= float(covered.rstrip("%")) < 110.0, covered


def test_mapping_throughput_quick_prints_both_sections_with_their_baselines():
    lines = run_benchmark("mapping_throughput.py", "--quick")
    for section, method in [
        ("pose", "skyfuse integrate_points"),
        ("pose", "per-point Python loop"),
        ("dem", "skyfuse build_dem"),
        ("dem", "scipy griddata"),
    ]:
        assert any(line.startswith(section) and method in line for line in lines), (section, method)
    assert sum("×" in line for line in lines) >= 3  # a ratio per baseline


def test_terrain_accuracy_quick_scores_skyfuse_and_its_baselines_against_truth():
    lines = run_benchmark("terrain_accuracy.py", "--quick")
    for case, method in [
        ("lot lidar", "skyfuse pipeline"),
        ("lot lidar", "grid average"),
        ("lot radar", "skyfuse pipeline"),
        ("lot radar", "grid average"),
    ]:
        assert any(line.startswith(case) and method in line for line in lines), (case, method)
    assert any(line.startswith("lot radar: baseline RMSE / skyfuse") for line in lines)


def test_registration_table_quick_runs_every_method_and_the_peer():
    lines = run_benchmark("registration_table.py", "--quick", "--no-real")
    rows = [line.split()[0] for line in lines if line.startswith("        ")]
    for method in ("ICP", "GICP", "NDT", "IPDA-Gaussian", "IPDA-t", "small_gicp"):
        assert method in rows, method
    assert any("IPDA-t time / Open3D GICP time" in line for line in lines)


def test_estimation_accuracy_scores_the_filter_against_raw_gnss_on_the_truth():
    lines = run_benchmark("estimation_accuracy.py", "--runs", "1")
    rows = {line[:36].strip(): line[36:].split() for line in lines if line[:1].isalpha() or line.startswith("  …")}
    gnss_noise, ins_noise = map(float, rows["position noise (bias removed), m"][:2])
    assert ins_noise < gnss_noise  # the filter removes the fixes' white noise
    assert float(rows["… with the magnetometer, mrad"][1]) < float(rows["heading RMS on straight legs, mrad"][1])


def test_sensor_terrain_quick_scores_every_sensor_against_the_worlds_ground_and_the_baseline():
    lines = run_benchmark("sensor_terrain.py", "--quick")
    for sensor in ("lidar", "camera", "radar"):
        for method in ("skyfuse ", "skyfuse, no sigma", "baseline"):
            assert any(line.startswith(sensor) and method in line for line in lines), (sensor, method)
        assert any(line.startswith(f"{sensor}: baseline RMSE / skyfuse") for line in lines), sensor
    assert any(line.startswith("scale") and "points:" in line for line in lines)
    lidar = next(line for line in lines if line.startswith("lidar") and "skyfuse " in line and "no sigma" not in line)
    assert float(lidar.split()[3]) < 0.15  # the LiDAR DEM is within its goal even on 15 s of flight


def _bus_rows(lines: list[str]) -> dict[str, list[str]]:
    """benchmarks/bus.py's table: section and method (the first 47 columns) → the other columns' words."""
    return {
        line[:47].strip(): line[47:].split() for line in lines if line.startswith(("map ", "auction ", "register "))
    }


def test_bus_quick_delivers_the_map_and_runs_the_auction_against_their_peers():
    rows = _bus_rows(run_benchmark("bus.py", "--quick", "--skip", "registration"))
    delivery = rows["map      bus: put → decoded, other process"]
    assert delivery[:2] == ["20,000", "pts"] and 0 < float(delivery[2]) < 5.0, delivery
    laz = rows["map      LAZ write_cloud + read_cloud (peer)"]
    assert float(laz[2]) > 0 and laz[4].endswith("×"), laz  # the peer's time and its ratio
    auction = rows["auction  ZenohBroker, 2 processes"]
    assert auction[:2] == ["6", "bids"] and 0 < float(auction[2]) < 5.0, auction
    assert rows["auction  LocalBroker, in-process (baseline)"][4].endswith("×")
    assert not any(key.startswith("register") for key in rows)


@pytest.mark.slow
def test_bus_quick_times_registration_behind_three_agents():
    rows = _bus_rows(run_benchmark("bus.py", "--quick", "--skip", "map", "--skip", "auction"))
    anchor = rows["register rmax0: lidar 25 Hz, anchor"]
    assert anchor[:2] == ["19,050", "pts"] and 0 < float(anchor[2]) < 30.0, anchor
    assert "3/3 chunks" in " ".join(anchor), anchor  # the RTK agent's chunks all come out, as they are
    for agent in ("fw0: camera 1 Hz, GNSS bias", "radar0: radar 10 Hz, GNSS bias"):
        assert f"register {agent}" in rows, agent
