"""What `skyfuse register` writes: the three outputs together or not at all, and a plot that starts at the guess."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapping.cloud import PointCloud
from registration.metrics import transform_errors
from registration.result import IterationRecord, RegistrationResult
from services.register_files import convergence_figure, write_registration


def shifted(dx: float, yaw: float = 0.0) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    matrix[0, 3] = dx
    return matrix


@pytest.fixture
def result() -> RegistrationResult:
    steps = [(0.6, 0.02, 3.0), (0.9, 0.01, 2.0), (1.0, 0.0, 1.0)]  # x shift, yaw, cost: converging on shifted(1.0)
    history = [IterationRecord(shifted(dx, yaw), cost) for dx, yaw, cost in steps]
    return RegistrationResult("icp", history[-1].transformation, 1.0, 0.1, len(history), True, history)


@pytest.fixture
def cloud() -> PointCloud:
    return PointCloud(np.random.default_rng(3).uniform(0, 10, (100, 3)), "EPSG:32633")


def test_the_convergence_plot_starts_at_iteration_0_with_the_initial_error(result):
    truth, initial = shifted(1.0), shifted(0.2, 0.05)
    fig = convergence_figure(result, truth, initial)
    e_trans, e_rot = (ax.lines[0] for ax in fig.axes)
    np.testing.assert_array_equal(e_trans.get_xdata(), [0, 1, 2, 3])
    assert (e_trans.get_ydata()[0], e_rot.get_ydata()[0]) == pytest.approx(transform_errors(initial, truth))
    assert (e_trans.get_ydata()[-1], e_rot.get_ydata()[-1]) == pytest.approx(result.errors_against(truth))


def test_without_an_initial_guess_iteration_0_is_the_identity(result):
    truth = shifted(1.0)
    e_trans = convergence_figure(result, truth).axes[0].lines[0]
    assert e_trans.get_xdata()[0] == 0 and e_trans.get_ydata()[0] == pytest.approx(1.0)


def test_cloud_transform_and_plot_are_written_together(tmp_path, result, cloud):
    out, transform, plot = tmp_path / "aligned.laz", tmp_path / "t" / "T.txt", tmp_path / "conv.png"
    written = write_registration(cloud, out, result, transform_path=transform, plot_path=plot, truth=shifted(1.0))
    assert written == [out, transform, plot]
    np.testing.assert_allclose(np.loadtxt(transform), result.transformation)
    assert out.stat().st_size > 0 and plot.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aligned.laz", "conv.png", "t"]


def test_a_failure_in_the_last_write_leaves_nothing_half_written(tmp_path, result, cloud, monkeypatch):
    out, transform, plot = tmp_path / "aligned.laz", tmp_path / "T.txt", tmp_path / "conv.png"
    out.write_bytes(b"the previous run's cloud")
    real_write_bytes = Path.write_bytes

    def disk_full_for_the_plot(self, data):
        if self.name == plot.name:
            raise OSError(28, "No space left on device")
        return real_write_bytes(self, data)

    monkeypatch.setattr(Path, "write_bytes", disk_full_for_the_plot)
    with pytest.raises(OSError, match="No space left"):
        write_registration(cloud, out, result, transform_path=transform, plot_path=plot, truth=shifted(1.0))
    assert out.read_bytes() == b"the previous run's cloud"
    assert not transform.exists() and not plot.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aligned.laz"]  # no staging folder left


def test_a_cloud_without_a_crs_leaves_no_stale_prj_beside_it(tmp_path, result):
    out = tmp_path / "aligned.ply"
    write_registration(PointCloud(np.ones((10, 3)) * np.arange(10)[:, None], "EPSG:32633"), out, result)
    assert "32633" in (tmp_path / "aligned.ply.prj").read_text()  # the sidecar moved with its cloud
    write_registration(PointCloud(np.ones((10, 3)) * np.arange(10)[:, None]), out, result)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aligned.ply"]
