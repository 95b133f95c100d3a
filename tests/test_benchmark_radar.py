"""The radar benchmark stays runnable: its quick variant prints the table with skyfuse's and OpenRadar's rows."""

import importlib.util

import pytest
from test_benchmarks import run_benchmark


def test_radar_pipeline_quick_times_skyfuse_and_openradar_and_scores_both_against_truth():
    lines = run_benchmark("radar_pipeline.py", "--quick")
    rows = {line[:24].strip(): line[24:].split() for line in lines if line.startswith(("skyfuse ", "OpenRadar "))}
    assert "skyfuse same steps" in rows and "skyfuse full chain" in rows and "skyfuse full, one core" in rows
    # the simulated targets are strong: skyfuse's chain finds every one, and its ms/frame is a number
    assert rows["skyfuse full chain"][1] == "100%"
    assert float(rows["skyfuse full chain"][0]) > 0
    assert any(line.startswith("skyfuse full chain on one core:") and "goal < 10 ms" in line for line in lines)
    if importlib.util.find_spec("mmwave") is None:
        pytest.skip("openradar is not installed (pip install -e '.[test]'): the OpenRadar row cannot be checked")
    assert "OpenRadar same steps" in rows, "\n".join(lines)
    assert any(line.startswith("OpenRadar time / skyfuse time, same steps:") and "goal ≥ 3×" in line for line in lines)
    assert any(line.startswith("note: dsp.naive_xyz") for line in lines)  # the angle step's fate is reported
