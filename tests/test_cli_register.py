"""`skyfuse register` as a user meets it: the real scan pair aligned against its reference, bad input named."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PAIR = ROOT / ".." / "shared" / "data" / "registration"
needs_pair = pytest.mark.skipif(
    not PAIR.exists(), reason="../shared/data/registration is missing: real-data tests need it"
)


def skyfuse(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def final_errors(stdout: str) -> tuple[float, float]:
    match = re.search(r"final\s+e_trans ([\d.]+), e_rot ([\d.]+) rad", stdout)
    assert match, stdout
    return float(match[1]), float(match[2])


@needs_pair
@pytest.mark.parametrize("method", ["ipda", "gicp"])
def test_the_real_scan_pair_aligns_to_its_reference(tmp_path, method):
    out = tmp_path / "aligned.laz"
    proc = skyfuse(
        "register",
        str(PAIR / "source.ply"),
        str(PAIR / "target.ply"),
        "--method",
        method,
        "--truth",
        str(PAIR / "T_target_source.txt"),
        "--plot",
        str(tmp_path / "conv.png"),
        "--save-transform",
        str(tmp_path / "T.txt"),
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    e_trans, e_rot = final_errors(proc.stdout)
    assert e_trans < 0.05 and e_rot < 0.005  # the reference is itself an estimate, printed to 6 digits
    assert out.exists() and (tmp_path / "conv.png").read_bytes()[:4] == b"\x89PNG"
    estimate = np.loadtxt(tmp_path / "T.txt")
    assert estimate.shape == (4, 4)


@needs_pair
def test_method_parameters_come_from_flags_and_unknown_ones_are_named(tmp_path):
    args = [
        "register",
        str(PAIR / "source.ply"),
        str(PAIR / "target.ply"),
        "--method",
        "icp",
        "--out",
        str(tmp_path / "a.ply"),
    ]
    proc = skyfuse(*args, "-p", "not_a_parameter=3")
    assert proc.returncode == 1 and "no parameter not_a_parameter" in proc.stderr and "Traceback" not in proc.stderr
    proc = skyfuse(*args, "-p", "max_iterations=abc")
    assert proc.returncode == 1 and "max_iterations" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "a.ply").exists()


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("1 0 0\n0 1 0\n", "4 rows of 4 numbers"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 2\n", "last row"),
        ("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not a rotation"),
        ("1 0 0 x\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "could not convert"),
    ],
)
def test_a_malformed_transform_file_is_named(tmp_path, content, expected):
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform(0, 10, (200, 3)))
    init = tmp_path / "init.txt"
    init.write_text(content)
    proc = skyfuse(
        "register", str(cloud), str(cloud), "--method", "icp", "--init", str(init), "--out", str(tmp_path / "o.xyz")
    )
    assert proc.returncode == 1 and expected in proc.stderr and "init.txt" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "o.xyz").exists()


def test_clouds_in_different_crss_are_refused(tmp_path):
    cloud = np.random.default_rng(1).uniform(0, 10, (300, 3))
    for name, crs in (("a", "EPSG:32633"), ("b", "EPSG:32634")):
        np.savetxt(tmp_path / f"{name}.xyz", cloud)
        (tmp_path / f"{name}.xyz.prj").write_text(__import__("pyproj").CRS.from_user_input(crs).to_wkt())
    proc = skyfuse(
        "register",
        str(tmp_path / "a.xyz"),
        str(tmp_path / "b.xyz"),
        "--method",
        "icp",
        "--out",
        str(tmp_path / "o.xyz"),
    )
    assert proc.returncode == 1 and "CRS" in proc.stderr and "Traceback" not in proc.stderr


def test_an_unknown_method_is_bad_usage_and_named(tmp_path):
    proc = skyfuse("register", "a.ply", "b.ply", "--method", "magic", "--out", str(tmp_path / "o.ply"))
    assert proc.returncode == 2 and "magic" in proc.stderr and "ipda" in proc.stderr


def test_an_output_that_names_a_folder_is_refused_before_registering(tmp_path):
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform(0, 10, (200, 3)))
    (tmp_path / "conv").mkdir()
    proc = skyfuse(
        "register",
        str(cloud),
        str(cloud),
        "--method",
        "icp",
        "--plot",
        str(tmp_path / "conv"),
        "--save-transform",
        str(tmp_path / "T.txt"),
        "--out",
        str(tmp_path / "o.xyz"),
    )
    assert proc.returncode == 1 and "conv: is a folder" in proc.stderr and "Traceback" not in proc.stderr
    assert "iterations" not in proc.stdout  # refused before registering
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.xyz", "conv"]


def test_register_writes_its_outputs_with_the_umask_modes(tmp_path):
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform(0, 10, (200, 3)))
    outputs = {"--out": tmp_path / "o.laz", "--save-transform": tmp_path / "T.txt", "--plot": tmp_path / "conv.png"}
    args = [a for flag, path in outputs.items() for a in (flag, str(path))]
    command = [sys.executable, "-m", "services.cli", "register", str(cloud), str(cloud), "--method", "icp", *args]
    proc = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300, umask=0o027)
    assert proc.returncode == 0, proc.stderr
    assert {path.stat().st_mode & 0o777 for path in outputs.values()} == {0o640}
