"""Constant false alarm rate (CFAR) detectors: CA, CASO, CAGO and OS, in 1-D and 2-D.

The thesis's detector (section 4.2.3) is CA-CFAR: the noise level at the cell
under test (CUT) is the mean of the training cells on either side, guard cells
next to the CUT are left out so the target does not raise its own threshold,
and a CUT is a detection when it exceeds the noise level plus an offset in dB.
The radar paper's firmware (section 3.2) uses the same with an 8-cell window
and 4 guard cells. The variants (Richards, *Fundamentals of Radar Signal
Processing*, ch. 6; Rohling 1983 for OS):

- ``ca``   cell averaging: the mean of all training cells;
- ``caso`` smallest-of: the smaller of the leading and lagging window means
  (keeps a target next to another target; TI's xWR14xx range CFAR);
- ``cago`` greatest-of: the larger of the two (fewer false alarms at clutter edges);
- ``os``   ordered statistic: the k-th smallest training cell (robust to
  interfering targets in the window).

Domains. ``domain="linear"``: the map is power (|X|², e.g. the non-coherent
integration over channels); the threshold is ``factor · noise`` with
``factor = 10^(offset_db/10)``. ``domain="log"``: the map is a logarithm of
power or magnitude (a dB map, or TI's log2 magnitude); the noise estimate is
taken over the log values, as TI's firmware does, and the threshold is
``noise + offset_db / log_unit_db``, where ``log_unit_db`` is how many dB one
unit of the map is (1 for a dB map, 20·log10 2 ≈ 6.02 for log2 of
magnitude, 10·log10 2 ≈ 3.01 for log2 of power). The design-Pfa formulas
(`ca_threshold_factor`, `os_threshold_factor`) hold for the linear domain.

Edges, per axis: ``"wrap"`` treats the axis as circular (Doppler, whose FFT
is periodic); ``"clip"`` uses only the training cells that lie inside the map
(range: no cells beyond bin 0 or the last bin). With ``clip`` the CA mean is
over the cells present, CASO/CAGO fall back to the one window present when
the other lies wholly outside, and OS takes the same rank fraction k/N of the
cells present; the offset is not adapted, so the false-alarm rate rises
slightly within (guard + training) cells of a clipped edge.

Everything is vectorised: CA, CASO and CAGO are box sums (by doubling in 1-D,
from an integral image in 2-D); OS gathers the training cells with
``sliding_window_view`` and partitions them. No Python loop runs over cells.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.lib.stride_tricks import as_strided, sliding_window_view
from scipy.optimize import brentq

CFARKind = Literal["ca", "caso", "cago", "os"]
EdgeMode = Literal["wrap", "clip"]
Domain = Literal["linear", "log"]

CFAR_KINDS: tuple[str, ...] = ("ca", "caso", "cago", "os")


class CFARError(ValueError):
    """A CFAR parameter or input map is invalid."""


@dataclass(frozen=True)
class CFARResult:
    """What a CFAR pass found, cell by cell (same shape as the input map).

    `detections` is the boolean mask map > threshold; `noise` is the noise
    estimate in the map's own domain; `threshold` the value the CUT had to exceed.
    """

    detections: np.ndarray
    threshold: np.ndarray
    noise: np.ndarray


# --------------------------------------------------------------------------- design Pfa


def ca_threshold_factor(num_training: int, pfa: float) -> float:
    """CA-CFAR factor α for a design false-alarm probability, square-law detector.

    With N training cells of exponentially distributed noise power (complex
    Gaussian noise, |X|²), Pfa = (1 + α/N)^(−N), so α = N·(Pfa^(−1/N) − 1)
    (Richards, eq. 6.17). Multiply the CA noise mean by α, or use the offset
    10·log10 α dB.
    """
    _check_pfa(num_training, pfa)
    n = float(num_training)
    return n * (pfa ** (-1.0 / n) - 1.0)


def os_threshold_factor(num_training: int, rank: int, pfa: float) -> float:
    """OS-CFAR factor α for a design Pfa when the noise estimate is the `rank`-th smallest of N cells.

    Pfa = ∏_{i=0}^{k−1} (N − i) / (N − i + α) for exponential noise power
    (Rohling 1983); solved for α numerically.
    """
    _check_pfa(num_training, pfa)
    if not 1 <= rank <= num_training:
        raise CFARError(f"OS rank must be in 1..{num_training} (the training cells), got {rank}")
    i = np.arange(rank, dtype=np.float64)
    n = float(num_training)

    def log_pfa_gap(alpha: float) -> float:
        return float(np.sum(np.log(n - i) - np.log(n - i + alpha)) - np.log(pfa))

    high = 1.0
    while log_pfa_gap(high) > 0.0:
        high *= 2.0
    return float(brentq(log_pfa_gap, 0.0, high, xtol=1e-12))


def factor_to_offset_db(factor: float) -> float:
    """The offset in dB equivalent to a linear threshold factor: 10·log10(factor)."""
    if not factor > 0:
        raise CFARError(f"a threshold factor must be positive, got {factor}")
    return float(10.0 * np.log10(factor))


def _check_pfa(num_training: int, pfa: float) -> None:
    if num_training < 1:
        raise CFARError(f"need at least one training cell, got {num_training}")
    if not 0.0 < pfa < 1.0:
        raise CFARError(f"Pfa must be in (0, 1), got {pfa}")


# --------------------------------------------------------------------------- 1-D


def cfar_1d(
    power: np.ndarray,
    *,
    guard: int,
    training: int,
    offset_db: float,
    kind: CFARKind = "ca",
    edge: EdgeMode = "clip",
    domain: Domain = "linear",
    log_unit_db: float = 1.0,
    os_rank: int | None = None,
    axis: int = -1,
) -> CFARResult:
    """1-D CFAR along `axis` of `power` (any other axes are independent rows).

    `guard` and `training` are cells on EACH side of the CUT (TI's cfarCfg
    winLen is `training`, guardLen is `guard`). `os_rank` is k for OS-CFAR
    among the 2·training cells (default: 3/4 of them, Rohling's usual choice).
    """
    data = _checked_map(power, domain)
    _check_window(guard, training, "")
    kind = _checked_kind(kind)
    axis = _checked_axis(axis, data.ndim)
    length = data.shape[axis]
    if edge == "wrap" and 2 * (guard + training) + 1 > length:
        raise CFARError(
            f"a wrapped window of {2 * (guard + training) + 1} cells does not fit an axis of {length} cells"
        )
    if kind == "os":
        moved = np.moveaxis(data, axis, -1)
        noise = _os_noise_1d(moved, guard, training, edge, _os_rank(os_rank, 2 * training))
        noise = np.moveaxis(noise, -1, axis)
    else:  # along the axis in place: no transposed copies in or out
        noise = _cell_average_noise_1d(data, guard, training, edge, kind, axis)
    return _decide(data, noise, offset_db, domain, log_unit_db)


def _cell_average_noise_1d(x: np.ndarray, g: int, t: int, edge: str, kind: str, axis: int = -1) -> np.ndarray:
    axis %= x.ndim
    n = x.shape[axis]
    pad = g + t

    def along(start: int, stop: int | None) -> tuple[slice, ...]:
        return (slice(None),) * axis + (slice(start, stop),)

    # the map padded once along the axis, in float64: wrap copies the other end, clip pads
    # zeros (counted out below)
    padded = np.empty(x.shape[:axis] + (n + 2 * pad,) + x.shape[axis + 1 :], dtype=np.float64)
    padded[along(pad, pad + n)] = x
    if edge == "wrap":
        padded[along(0, pad)] = x[along(n - pad, None)]
        padded[along(pad + n, None)] = x[along(0, pad)]
    else:
        padded[along(0, pad)] = 0.0
        padded[along(pad + n, None)] = 0.0
    # box[j] = sum of the t padded cells from j; cell i (padded index i + pad) has its lagging
    # window [i − g − t, i − g) at box[i] and its leading window (i + g, i + g + t] at box[i + pad + g + 1]
    box = _box_sums(padded, t, axis)
    lead_at = pad + g + 1
    lag_count, lead_count = (c.reshape((n,) + (1,) * (x.ndim - axis - 1)) for c in _window_counts_1d(n, g, t, edge))
    return _combine_windows(box[along(0, n)], lag_count, box[along(lead_at, lead_at + n)], lead_count, kind)


def _box_sums(values: np.ndarray, width: int, axis: int = -1) -> np.ndarray:
    """Sums of `width` consecutive cells along `axis`: out[…, j, …] = values[…, j, …] + … + values[…, j + width − 1, …].

    By doubling (sums of 2, 4, 8, … cells, each two shifted copies of the
    last) and adding the widths that make up `width`: about 2·log2(width)
    vectorised adds. A cumulative sum does it in one pass, but numpy's is a
    serial loop, 3× slower here, and its differences cancel badly next to a
    strong target in a power map; these sums add only the cells they cover.
    The adds run over the whole C-ordered array as one contiguous line, a
    shift along `axis` being a shift by that axis's stride (much faster than
    row by row, and no transposes): a sum that runs past the end of the
    axis lands only in its last width − 1 places, which the result leaves out.
    """
    values = np.ascontiguousarray(values)
    axis %= values.ndim
    unit = int(np.prod(values.shape[axis + 1 :], dtype=np.int64))  # one step along the axis, in cells
    flat = values.reshape(-1)
    length = flat.size - (width - 1) * unit
    total = None
    partial, span, offset = flat, 1, 0  # partial[j] = sum of `span` cells from j along the axis
    while True:
        if width & 1:
            term = partial[offset * unit : offset * unit + length]
            total = term.copy() if total is None else np.add(total, term, out=total)
            offset += span
        width >>= 1
        if not width:
            break
        partial = partial[: -span * unit] + partial[span * unit :]
        span *= 2
    shape = values.shape[:axis] + (values.shape[axis] - (flat.size - length) // unit,) + values.shape[axis + 1 :]
    return as_strided(total, shape=shape, strides=values.strides, writeable=False)


@lru_cache(maxsize=64)
def _window_counts_1d(n: int, g: int, t: int, edge: str) -> tuple[np.ndarray, np.ndarray]:
    """Training cells inside the line, lagging and leading, per cell (all 2·t of them when wrapped); read-only."""
    pad = g + t
    box = _box_sums(_inside(n, pad, edge), t)
    lag, lead = box[:n].copy(), box[pad + g + 1 : pad + g + 1 + n].copy()
    lag.setflags(write=False)
    lead.setflags(write=False)
    return lag, lead


def _os_noise_1d(x: np.ndarray, g: int, t: int, edge: str, rank: int) -> np.ndarray:
    pad = g + t
    values = _padded(x, ((pad, pad),), (edge,), fill=np.nan)
    windows = sliding_window_view(values, 2 * pad + 1, axis=-1)
    keep = np.r_[0:t, t + 2 * g + 1 : 2 * pad + 1]
    return _ordered_statistic(windows[..., keep], rank, 2 * t)


# --------------------------------------------------------------------------- 2-D


def cfar_2d(
    power: np.ndarray,
    *,
    guard: int | Sequence[int],
    training: int | Sequence[int],
    offset_db: float,
    kind: CFARKind = "ca",
    edge: EdgeMode | Sequence[EdgeMode] = ("wrap", "clip"),
    domain: Domain = "linear",
    log_unit_db: float = 1.0,
    os_rank: int | None = None,
) -> CFARResult:
    """2-D CFAR over a map (axis 0, axis 1): a rectangular training ring around a guard box.

    `guard` and `training` are cells on each side, per axis (an int is used for
    both). The default edges suit a range-Doppler map laid out (Doppler, range):
    Doppler wraps, range is clipped. For CASO/CAGO the ring is split into a
    lagging half (rows before the CUT, and the CUT's row to its left) and a
    leading half (the mirror image), the 2-D analogue of the 1-D windows.
    """
    data = _checked_map(power, domain)
    if data.ndim != 2:
        raise CFARError(f"cfar_2d needs a 2-D map, got shape {data.shape}")
    g = _pair(guard, "guard")
    t = _pair(training, "training")
    edges = (edge, edge) if isinstance(edge, str) else tuple(edge)
    if len(edges) != 2 or any(e not in ("wrap", "clip") for e in edges):
        raise CFARError(f"edge must be 'wrap', 'clip' or a pair of them, got {edge!r}")
    for ax in range(2):
        _check_window(g[ax], t[ax], f" on axis {ax}")
        if edges[ax] == "wrap" and 2 * (g[ax] + t[ax]) + 1 > data.shape[ax]:
            raise CFARError(f"a wrapped window does not fit axis {ax} of {data.shape[ax]} cells")
    ring = (2 * (g[0] + t[0]) + 1) * (2 * (g[1] + t[1]) + 1) - (2 * g[0] + 1) * (2 * g[1] + 1)
    kind = _checked_kind(kind)
    if kind == "os":
        noise = _os_noise_2d(data, g, t, edges, _os_rank(os_rank, ring))
    else:
        noise = _cell_average_noise_2d(data, g, t, edges, kind)
    return _decide(data, noise, offset_db, domain, log_unit_db)


def _cell_average_noise_2d(x: np.ndarray, g: tuple[int, int], t: tuple[int, int], edges, kind: str) -> np.ndarray:
    p0, p1 = g[0] + t[0], g[1] + t[1]
    values = _padded(x, ((p0, p0), (p1, p1)), edges)
    sv = _integral_image(values)
    n0, n1 = x.shape
    # cells per axis that lie inside the map (all of them on a wrapped axis): counts are separable
    c0 = _axis_counts(n0, p0, edges[0])
    c1 = _axis_counts(n1, p1, edges[1])

    def box(a0: int, b0: int, a1: int, b1: int) -> tuple[np.ndarray, np.ndarray]:
        """Sum and count over offsets [a0, b0] × [a1, b1] (inclusive) around every cell."""
        if a0 > b0 or a1 > b1:
            return np.zeros((n0, n1)), np.zeros((n0, n1))
        r0, r1 = p0 + a0, p0 + b0 + 1
        q0, q1 = p1 + a1, p1 + b1 + 1
        total = (
            sv[r1 : r1 + n0, q1 : q1 + n1]
            - sv[r0 : r0 + n0, q1 : q1 + n1]
            - sv[r1 : r1 + n0, q0 : q0 + n1]
            + sv[r0 : r0 + n0, q0 : q0 + n1]
        )
        count = np.outer(c0[r1 : r1 + n0] - c0[r0 : r0 + n0], c1[q1 : q1 + n1] - c1[q0 : q0 + n1])
        return total, count

    if kind == "ca":  # the whole ring: outer box minus the guard box
        outer, outer_n = box(-p0, p0, -p1, p1)
        inner, inner_n = box(-g[0], g[0], -g[1], g[1])
        return (outer - inner) / np.maximum(outer_n - inner_n, 1.0)
    # lagging half: rows −p0..−1 outside the guard box, plus the CUT's row to the left of the guard
    rows_before, rows_before_n = box(-p0, -1, -p1, p1)
    guard_before, guard_before_n = box(-g[0], -1, -g[1], g[1])
    left, left_n = box(0, 0, -p1, -g[1] - 1)
    lag_sum = rows_before - guard_before + left
    lag_count = rows_before_n - guard_before_n + left_n
    rows_after, rows_after_n = box(1, p0, -p1, p1)
    guard_after, guard_after_n = box(1, g[0], -g[1], g[1])
    right, right_n = box(0, 0, g[1] + 1, p1)
    lead_sum = rows_after - guard_after + right
    lead_count = rows_after_n - guard_after_n + right_n
    return _combine_windows(lag_sum, lag_count, lead_sum, lead_count, kind)


def _axis_counts(n: int, pad: int, edge: str) -> np.ndarray:
    """Cumulative count (leading zero) of in-map cells along one padded axis."""
    return np.concatenate([[0.0], np.cumsum(_inside(n, pad, edge))])


def _inside(n: int, pad: int, edge: str) -> np.ndarray:
    """1 for the cells of an axis of n cells padded by `pad` on each side that lie in the map, else 0."""
    inside = np.ones(n + 2 * pad)
    if edge != "wrap":
        inside[:pad] = 0.0
        inside[pad + n :] = 0.0
    return inside


def _os_noise_2d(x: np.ndarray, g: tuple[int, int], t: tuple[int, int], edges, rank: int) -> np.ndarray:
    p0, p1 = g[0] + t[0], g[1] + t[1]
    values = _padded(x, ((p0, p0), (p1, p1)), edges, fill=np.nan)
    windows = sliding_window_view(values, (2 * p0 + 1, 2 * p1 + 1))
    ring = np.ones((2 * p0 + 1, 2 * p1 + 1), dtype=bool)
    ring[t[0] : t[0] + 2 * g[0] + 1, t[1] : t[1] + 2 * g[1] + 1] = False
    cells = windows[:, :, ring]  # (n0, n1, ring cells): a gather, one copy
    return _ordered_statistic(cells, rank, int(ring.sum()))


# --------------------------------------------------------------------------- shared pieces


def _decide(data: np.ndarray, noise: np.ndarray, offset_db: float, domain: str, log_unit_db: float) -> CFARResult:
    if not np.isfinite(offset_db):
        raise CFARError(f"offset_db must be finite, got {offset_db}")
    if domain == "linear":
        threshold = noise * (10.0 ** (offset_db / 10.0))
    else:
        if not log_unit_db > 0:
            raise CFARError(f"log_unit_db must be positive (dB per unit of the log map), got {log_unit_db}")
        threshold = noise + offset_db / log_unit_db
    return CFARResult(detections=data > threshold, threshold=threshold, noise=noise)


def _combine_windows(lag_sum, lag_count, lead_sum, lead_count, kind: str) -> np.ndarray:
    if kind == "ca":
        noise = np.add(lag_sum, lead_sum)
        noise /= np.maximum(lag_count + lead_count, 1.0)  # in place: one map-sized array, not two
        return noise
    with np.errstate(invalid="ignore", divide="ignore"):
        lag_mean = np.where(lag_count > 0, lag_sum / np.maximum(lag_count, 1.0), np.nan)
        lead_mean = np.where(lead_count > 0, lead_sum / np.maximum(lead_count, 1.0), np.nan)
    pick = np.fmin if kind == "caso" else np.fmax  # fmin/fmax ignore the NaN of an empty window
    return pick(lag_mean, lead_mean)


def _ordered_statistic(cells: np.ndarray, rank: int, full: int) -> np.ndarray:
    """k-th smallest along the last axis; NaN marks cells outside a clipped edge."""
    if not np.isnan(cells).any():
        return np.partition(cells, rank - 1, axis=-1)[..., rank - 1]
    present = np.sum(~np.isnan(cells), axis=-1)
    ordered = np.sort(cells, axis=-1)  # NaN sorts last
    k = np.clip(np.ceil(rank * present / full).astype(np.int64), 1, np.maximum(present, 1)) - 1
    return np.take_along_axis(ordered, k[..., None], axis=-1)[..., 0]


def _padded(x: np.ndarray, pads, edges, fill: float = 0.0) -> np.ndarray:
    """Pad the trailing axes, in float64: wrap copies the other end; clip fills with `fill`."""
    values = x.astype(np.float64, copy=False)
    for i, (pad, edge) in enumerate(zip(pads, edges)):
        width = [(0, 0)] * values.ndim
        width[x.ndim - len(pads) + i] = pad
        if edge == "wrap":
            values = np.pad(values, width, mode="wrap")
        else:
            values = np.pad(values, width, mode="constant", constant_values=fill)
    return values


def _integral_image(a: np.ndarray) -> np.ndarray:
    s = np.zeros((a.shape[0] + 1, a.shape[1] + 1))
    np.cumsum(a, axis=0, out=s[1:, 1:])
    np.cumsum(s[1:, 1:], axis=1, out=s[1:, 1:])
    return s


def _checked_map(power: np.ndarray, domain: str) -> np.ndarray:
    data = np.asarray(power)
    if domain not in ("linear", "log"):
        raise CFARError(f"domain must be 'linear' (a power map) or 'log' (a log map), got {domain!r}")
    if data.ndim < 1 or data.size == 0:
        raise CFARError("the CFAR input map is empty")
    if np.iscomplexobj(data):
        raise CFARError("CFAR takes a real power or log map, not complex spectra (use |X|² first)")
    if not np.all(np.isfinite(data)):
        raise CFARError("the CFAR input map contains NaN or infinite values")
    if domain == "linear" and np.any(data < 0):
        raise CFARError("a linear-domain CFAR map is power and cannot be negative; pass domain='log' for a log map")
    return data


def _check_window(guard: int, training: int, where: str) -> None:
    if guard < 0 or training < 1:
        raise CFARError(f"need guard ≥ 0 and training ≥ 1 cells{where}, got guard={guard}, training={training}")


def _checked_kind(kind: str) -> str:
    if kind not in CFAR_KINDS:
        raise CFARError(f"unknown CFAR kind {kind!r}; choose one of {', '.join(CFAR_KINDS)}")
    return kind


def _checked_axis(axis: int, ndim: int) -> int:
    if not -ndim <= axis < ndim:
        raise CFARError(f"axis {axis} is out of range for a {ndim}-D map")
    return axis % ndim


def _os_rank(rank: int | None, cells: int) -> int:
    if rank is None:
        return max(1, round(0.75 * cells))
    if not 1 <= rank <= cells:
        raise CFARError(f"OS rank must be in 1..{cells} (the training cells), got {rank}")
    return rank


def _pair(value: int | Sequence[int], name: str) -> tuple[int, int]:
    if isinstance(value, (int, np.integer)):
        return int(value), int(value)
    pair = tuple(int(v) for v in value)
    if len(pair) != 2:
        raise CFARError(f"{name} must be an int or a pair (axis 0, axis 1), got {value!r}")
    return pair  # type: ignore[return-value]
