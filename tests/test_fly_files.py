"""What `skyfuse fly` writes about its poses: one row per time, in the cloud's CRS, the later chunk's on overlap."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from services.fly_files import POSES_HEADER, pose_table, write_poses


def chunk(times, x0, origin=(500_000.0, 6_480_000.0, 0.0)):
    n = len(times)
    translations = np.c_[x0 + np.arange(n, dtype=float), np.zeros(n), np.full(n, 25.0)]
    quaternions = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    poses = SimpleNamespace(times=np.asarray(times, float), translations=translations, rotations_wxyz=quaternions)
    return SimpleNamespace(poses=poses, origin=np.asarray(origin))


def test_poses_are_sorted_by_time_each_time_once_from_the_later_chunk_and_offset_by_the_origin():
    first, second = chunk([0.0, 0.1, 0.2], x0=0.0), chunk([0.2, 0.3], x0=100.0)  # both have 0.2 s
    table = pose_table([second, first])  # out of order: the table sorts by time
    assert table[:, 0].tolist() == [0.0, 0.1, 0.2, 0.3]
    assert table[:, 1].tolist() == [500_000.0, 500_001.0, 500_002.0, 500_101.0]  # 0.2 s: the chunk listed last
    assert table.shape == (4, 8) and np.all(table[:, 2] == 6_480_000.0) and np.all(table[:, 4] == 1.0)


def test_the_poses_file_names_its_columns_and_frames(tmp_path):
    path = tmp_path / "poses.csv"
    write_poses(path, [chunk([1.0, 2.0], x0=0.0)])
    lines = path.read_text().splitlines()
    assert lines[0] == "# " + POSES_HEADER
    assert lines[1] == "1.000000,500000.0000,6480000.0000,25.0000,1.00000000,0.00000000,0.00000000,0.00000000"
