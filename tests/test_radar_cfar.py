"""agents.radar.cfar: CA, CASO, CAGO and OS CFAR in 1-D and 2-D, checked against a cell-by-cell reference."""

import numpy as np
import pytest

from agents.radar import cfar as C


def _reference_noise_1d(x: np.ndarray, g: int, t: int, kind: str, edge: str, rank: int | None = None) -> np.ndarray:
    """The textbook definition, one cell at a time (small maps only)."""
    n = len(x)
    out = np.empty(n)
    for i in range(n):
        lag = [i - g - j for j in range(1, t + 1)]
        lead = [i + g + j for j in range(1, t + 1)]
        if edge == "wrap":
            lag, lead = [k % n for k in lag], [k % n for k in lead]
        else:
            lag, lead = [k for k in lag if 0 <= k < n], [k for k in lead if 0 <= k < n]
        if kind == "ca":
            out[i] = x[lag + lead].mean()
        elif kind in ("caso", "cago"):
            means = [x[w].mean() for w in (lag, lead) if w]
            out[i] = min(means) if kind == "caso" else max(means)
        else:
            cells = np.sort(x[lag + lead])
            k = int(np.ceil(rank * len(cells) / (2 * t)))
            out[i] = cells[max(k, 1) - 1]
    return out


def _reference_noise_2d(x: np.ndarray, g, t, kind: str, edges) -> np.ndarray:
    n0, n1 = x.shape
    out = np.empty_like(x, dtype=float)
    for i in range(n0):
        for j in range(n1):
            lag, lead = [], []
            for di in range(-g[0] - t[0], g[0] + t[0] + 1):
                for dj in range(-g[1] - t[1], g[1] + t[1] + 1):
                    if abs(di) <= g[0] and abs(dj) <= g[1]:
                        continue
                    a, b = i + di, j + dj
                    if edges[0] == "wrap":
                        a %= n0
                    if edges[1] == "wrap":
                        b %= n1
                    if not (0 <= a < n0 and 0 <= b < n1):
                        continue
                    (lag if (di < 0 or (di == 0 and dj < 0)) else lead).append(x[a, b])
            if kind == "ca":
                out[i, j] = np.mean(lag + lead)
            else:
                means = [np.mean(w) for w in (lag, lead) if w]
                out[i, j] = min(means) if kind == "caso" else max(means)
    return out


@pytest.mark.parametrize("edge", ["wrap", "clip"])
@pytest.mark.parametrize("kind", ["ca", "caso", "cago", "os"])
def test_1d_noise_estimate_matches_the_cell_by_cell_definition(kind, edge):
    x = np.random.default_rng(1).exponential(size=40)
    result = C.cfar_1d(x, guard=2, training=4, offset_db=0.0, kind=kind, edge=edge, os_rank=6)
    expected = _reference_noise_1d(x, 2, 4, kind, edge, rank=6)
    np.testing.assert_allclose(result.noise, expected, rtol=1e-12)


@pytest.mark.parametrize("kind", ["ca", "caso", "cago"])
def test_2d_noise_estimate_matches_the_cell_by_cell_definition(kind):
    x = np.random.default_rng(2).exponential(size=(12, 20))
    result = C.cfar_2d(x, guard=(1, 2), training=(2, 3), offset_db=0.0, kind=kind, edge=("wrap", "clip"))
    expected = _reference_noise_2d(x, (1, 2), (2, 3), kind, ("wrap", "clip"))
    np.testing.assert_allclose(result.noise, expected, rtol=1e-10)


def test_2d_os_takes_the_kth_smallest_of_the_training_ring():
    x = np.random.default_rng(3).exponential(size=(10, 10))
    rank = 10
    result = C.cfar_2d(x, guard=1, training=1, offset_db=0.0, kind="os", edge="wrap", os_rank=rank)
    i, j = 4, 7  # ring of 24 cells: the 5×5 box minus the 3×3 guard box
    box = np.roll(np.roll(x, 2 - i, axis=0), 2 - j, axis=1)[:5, :5].copy()
    box[1:4, 1:4] = np.nan
    assert result.noise[i, j] == np.sort(box[~np.isnan(box)])[rank - 1]


def test_1d_runs_along_the_chosen_axis_of_a_stack_of_rows():
    x = np.random.default_rng(4).exponential(size=(30, 5))
    stacked = C.cfar_1d(x, guard=1, training=3, offset_db=6.0, axis=0)
    one_column = C.cfar_1d(x[:, 2], guard=1, training=3, offset_db=6.0)
    np.testing.assert_allclose(stacked.threshold[:, 2], one_column.threshold)


def test_offset_in_db_multiplies_a_power_map_and_adds_to_a_log_map():
    x = np.random.default_rng(5).exponential(size=64) + 0.1
    linear = C.cfar_1d(x, guard=1, training=4, offset_db=10.0, domain="linear")
    np.testing.assert_allclose(linear.threshold, 10.0 * linear.noise)
    db_map = 10 * np.log10(x)
    log = C.cfar_1d(db_map, guard=1, training=4, offset_db=10.0, domain="log")  # one unit = 1 dB
    np.testing.assert_allclose(log.threshold, log.noise + 10.0)
    log2_magnitude = np.log2(np.sqrt(x))  # TI's log2 |X|: one unit is 20·log10(2) dB
    ti = C.cfar_1d(log2_magnitude, guard=1, training=4, offset_db=12.0, domain="log", log_unit_db=20 * np.log10(2))
    np.testing.assert_allclose(ti.threshold - ti.noise, 12.0 / (20 * np.log10(2)))


def test_a_lone_target_is_detected_and_its_guard_cells_keep_it_from_raising_its_own_threshold():
    x = np.ones(64)
    x[30] = 100.0
    x[31] = 50.0  # the target's spill into the next bin: a guard cell
    result = C.cfar_1d(x, guard=1, training=8, offset_db=10.0)
    assert result.detections[30] and result.detections.sum() == 2  # 30 and its spill 31
    assert result.noise[30] == pytest.approx(1.0)


def test_smallest_of_keeps_a_weak_target_beside_a_strong_one_that_cell_averaging_masks():
    x = np.ones(80)
    x[40] = 30.0  # weak target
    x[45:50] = 300.0  # strong extended return in the leading window
    ca = C.cfar_1d(x, guard=2, training=8, offset_db=10.0, kind="ca")
    caso = C.cfar_1d(x, guard=2, training=8, offset_db=10.0, kind="caso")
    assert not ca.detections[40]
    assert caso.detections[40]


def test_greatest_of_suppresses_false_alarms_at_a_clutter_edge():
    x = np.concatenate([np.ones(40), 20.0 * np.ones(40)])
    x[37] = 15.0  # just before the edge: above the quiet side, below the clutter
    cago = C.cfar_1d(x, guard=1, training=6, offset_db=6.0, kind="cago")
    caso = C.cfar_1d(x, guard=1, training=6, offset_db=6.0, kind="caso")
    assert caso.detections[37] and not cago.detections[37]


def test_ordered_statistic_ignores_an_interfering_target_in_the_window():
    x = np.ones(64)
    x[30] = 20.0
    x[36] = 1e4  # interferer inside the training window of cell 30
    ca = C.cfar_1d(x, guard=1, training=8, offset_db=10.0, kind="ca")
    os_ = C.cfar_1d(x, guard=1, training=8, offset_db=10.0, kind="os", os_rank=12)
    assert not ca.detections[30]
    assert os_.detections[30]


def test_doppler_wraps_so_a_target_at_the_first_bin_sees_noise_from_the_last_bins():
    x = np.ones((16, 32))
    x[-3:, :] = 10.0  # strong last Doppler rows
    wrapped = C.cfar_2d(x, guard=(0, 1), training=(3, 2), offset_db=0.0, edge=("wrap", "clip"))
    clipped = C.cfar_2d(x, guard=(0, 1), training=(3, 2), offset_db=0.0, edge=("clip", "clip"))
    assert wrapped.noise[0, 10] > 2.0  # rows −1, −2, −3 are the strong ones
    assert clipped.noise[0, 10] == pytest.approx(1.0)


@pytest.mark.parametrize("n, pfa", [(16, 1e-2), (32, 1e-3)])
def test_ca_factor_gives_the_design_false_alarm_rate_on_noise_alone(n, pfa):
    # square-law detector on complex Gaussian noise: exponential power
    rng = np.random.default_rng(11)
    cells = 400_000 if pfa < 5e-3 else 100_000
    x = rng.exponential(size=cells)
    alpha = C.ca_threshold_factor(n, pfa)
    result = C.cfar_1d(x, guard=2, training=n // 2, offset_db=C.factor_to_offset_db(alpha), edge="wrap")
    rate = result.detections.mean()
    assert pfa / 1.3 < rate < pfa * 1.3, f"false-alarm rate {rate:.2e} for design {pfa:.0e}"


def test_2d_ca_factor_gives_the_design_false_alarm_rate_on_a_noise_map():
    rng = np.random.default_rng(12)
    x = rng.exponential(size=(256, 512))  # ≈1.3·10⁵ cells
    g, t = (1, 2), (2, 4)
    ring = (2 * 3 + 1) * (2 * 6 + 1) - 3 * 5
    pfa = 1e-3
    result = C.cfar_2d(
        x, guard=g, training=t, offset_db=C.factor_to_offset_db(C.ca_threshold_factor(ring, pfa)), edge="wrap"
    )
    assert pfa / 1.5 < result.detections.mean() < pfa * 1.5


def test_os_factor_gives_the_design_false_alarm_rate_on_noise_alone():
    rng = np.random.default_rng(13)
    x = rng.exponential(size=200_000)
    n, k, pfa = 16, 12, 1e-2
    alpha = C.os_threshold_factor(n, k, pfa)
    result = C.cfar_1d(
        x, guard=1, training=n // 2, offset_db=C.factor_to_offset_db(alpha), kind="os", os_rank=k, edge="wrap"
    )
    assert pfa / 1.3 < result.detections.mean() < pfa * 1.3


def test_the_ca_factor_formula():
    assert C.ca_threshold_factor(16, 1e-3) == pytest.approx(16 * (1e-3 ** (-1 / 16) - 1))
    # with one rank spanning all cells, OS is the maximum; Pfa = N!/∏(N−i+α) reproduces it
    alpha = C.os_threshold_factor(4, 4, 1e-2)
    assert np.prod([(4 - i) / (4 - i + alpha) for i in range(4)]) == pytest.approx(1e-2)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: C.cfar_1d(np.ones(10), guard=1, training=0, offset_db=3), "training ≥ 1"),
        (lambda: C.cfar_1d(np.ones(10), guard=1, training=2, offset_db=3, kind="median"), "unknown CFAR kind"),
        (lambda: C.cfar_1d(-np.ones(10), guard=1, training=2, offset_db=3), "cannot be negative"),
        (lambda: C.cfar_1d(np.ones(10) + 0j, guard=1, training=2, offset_db=3), "not complex"),
        (lambda: C.cfar_1d(np.ones(6), guard=1, training=3, offset_db=3, edge="wrap"), "does not fit"),
        (lambda: C.cfar_2d(np.ones(10), guard=1, training=2, offset_db=3), "2-D map"),
        (lambda: C.ca_threshold_factor(8, 1.5), "Pfa must be in"),
        (lambda: C.cfar_1d(np.ones(20), guard=1, training=2, offset_db=3, kind="os", os_rank=9), "OS rank"),
    ],
)
def test_bad_parameters_raise_a_cfar_error_naming_the_problem(call, message):
    with pytest.raises(C.CFARError, match=message):
        call()
