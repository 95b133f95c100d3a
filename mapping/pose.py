"""Rigid poses, quaternions, trajectories, and the NED/FRD ↔ ENU/FLU change of frames.

Conventions (DESIGN.md, Poses): a pose is world-from-body, p_world = R · p_body + t.
Quaternions are scalar-first (w, x, y, z), active (they rotate vectors, not
frames), unit, and canonical (w >= 0; when w == 0, the first non-zero of x, y,
z is positive), so that one rotation has one stored quaternion.

Every rotation here is checked against `scipy.spatial.transform.Rotation` in
tests/test_pose.py. Equation 8 of the radar terrain-mapping paper
("Modelling of Terrain Surfaces Using Aerial Radar Mapping", §3.5) is *not*
the matrix to use as printed; see `quat_to_matrix`.

The functions are flat and named after their transform, like pymap3d's:
`ned2enu`, `frd_to_flu`, `pose_ned_frd_to_enu_flu`. No frame is implicit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class PoseError(ValueError):
    """A pose, quaternion or trajectory that cannot be used as asked."""


# ---------------------------------------------------------------------------
# Quaternions (w, x, y, z), vectorised over leading axes


def _as_quats(q: np.ndarray, name: str = "quaternion") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise PoseError(f"{name} must have 4 components (w, x, y, z) on its last axis, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise PoseError(f"{name} has non-finite components")
    return q


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """`q` and -q are the same rotation: pick w > 0 (on a tie, the first non-zero of x, y, z > 0)."""
    q = np.array(q, dtype=np.float64)  # a copy, flipped in place
    flip = q[..., 0] < 0
    tie = q[..., 0] == 0
    if np.any(tie):  # a half-turn: rare, so the scan is kept off the common path
        sign = np.zeros(q.shape[:-1])
        for k in (1, 2, 3):
            sign = np.where(sign == 0, np.sign(q[..., k]), sign)
        flip |= tie & (sign < 0)
    np.negative(q, out=q, where=flip[..., None])
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit, canonical quaternions; a zero quaternion is refused."""
    q = _as_quats(q)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise PoseError("a zero quaternion is not a rotation")
    return quat_canonical(q / norm)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a ⊗ b: the rotation b, then a (R(a ⊗ b) = R(a) · R(b))."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """The inverse rotation of a unit quaternion."""
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """The active rotation matrix of unit quaternions (w, x, y, z): (..., 4) -> (..., 3, 3).

    This is eq. 8 of the radar paper, corrected. As printed, eq. 8 is

        [1-2q2²-2q3²    2(q1q2+q0q3)   2(q1q2-q0q3)]
        [2(q1q2-q0q3)   1-2q1²-2q3²    2(q2q3+q0q1)]
        [2(q1q3+q0q2)   2(q2q3-q0q1)   1-2q1²-2q2²]

    Checked against scipy, that is the *transpose* (the passive, frame-rotating
    form) of the matrix eq. 9 needs, with one typo on top: entry (1, 3) reads
    2(q1q2 − q0q3), a copy of entry (2, 1), where the transposed form has
    2(q1q3 − q0q2). So the printed matrix is not even orthogonal. The active
    matrix, which rotates body vectors into the world as eq. 9 uses it, is
    the transpose of the corrected one, and equals `Rotation.as_matrix()`:

        [1-2(y²+z²)   2(xy-wz)     2(xz+wy)  ]
        [2(xy+wz)     1-2(x²+z²)   2(yz-wx)  ]
        [2(xz-wy)     2(yz+wx)     1-2(x²+y²)]
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (yy + zz)
    m[..., 0, 1] = 2 * (xy - wz)
    m[..., 0, 2] = 2 * (xz + wy)
    m[..., 1, 0] = 2 * (xy + wz)
    m[..., 1, 1] = 1 - 2 * (xx + zz)
    m[..., 1, 2] = 2 * (yz - wx)
    m[..., 2, 0] = 2 * (xz - wy)
    m[..., 2, 1] = 2 * (yz + wx)
    m[..., 2, 2] = 1 - 2 * (xx + yy)
    return m


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Canonical unit quaternions of rotation matrices: (..., 3, 3) -> (..., 4).

    Shepperd's method: of the four ways to read the quaternion from the matrix,
    take the one with the largest square root (the trace or a diagonal entry),
    which keeps the division well conditioned for every attitude.
    """
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise PoseError(f"a rotation matrix must be 3×3, got shape {m.shape}")
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4w², 4x², 4y², 4z², each from the diagonal.
    squares = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    best = np.argmax(squares, axis=-1)
    r = np.sqrt(np.maximum(np.take_along_axis(squares, best[..., None], axis=-1)[..., 0], 1e-300))  # 2|q_best|
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    candidates = np.stack(
        [
            np.stack([r, d21 / r, d02 / r, d10 / r], axis=-1),
            np.stack([d21 / r, r, s10 / r, s02 / r], axis=-1),
            np.stack([d02 / r, s10 / r, r, s21 / r], axis=-1),
            np.stack([d10 / r, s02 / r, s21 / r, r], axis=-1),
        ],
        axis=-2,
    )
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :] * 0.5
    return quat_normalize(q)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors `v` (..., 3) rotated by unit quaternions `q` (..., 4), broadcasting.

    v' = v + w·t + u × t with u = (x, y, z) and t = 2 u × v: the same as
    R(q) · v, in fewer operations than forming R.
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    vx, vy, vz = np.moveaxis(v, -1, 0)
    tx = 2 * (y * vz - z * vy)
    ty = 2 * (z * vx - x * vz)
    tz = 2 * (x * vy - y * vx)
    return np.stack(
        [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)], axis=-1
    )


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation vectors (axis × angle, rad): (..., 3) -> (..., 4); exact near zero too."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(θ/2)/θ → 1/2 − θ²/48 as θ → 0: the series keeps small rotations exact without dividing by ~0.
    small = angle < 1e-4
    scale = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), rotvec * scale], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis × angle, the short way round, |angle| ≤ π) of unit quaternions: (..., 4) -> (..., 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return v * np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation from q0 (u = 0) to q1 (u = 1), the short way round; broadcasting."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    q1 = np.where((np.sum(q0 * q1, axis=-1) < 0)[..., None], -q1, q1)
    theta = _angle_between(q0, q1)
    a, b = _slerp_weights(theta, u)
    return quat_canonical(a[..., None] * q0 + b[..., None] * q1)


def _angle_between(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """The angle θ between unit 4-vectors (half the rotation angle), well conditioned near 0."""
    return 2 * np.arctan2(np.linalg.norm(q1 - q0, axis=-1), np.linalg.norm(q1 + q0, axis=-1))


# Below this, sin(kθ)/sin(θ) = k to double precision, so the floor costs nothing
# and spares a branch for identical consecutive attitudes.
_MIN_THETA = 1e-8


def _slerp_weights(theta: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    theta = np.maximum(theta, _MIN_THETA)
    inv_sin = 1.0 / np.sin(theta)
    return np.sin((1 - u) * theta) * inv_sin, np.sin(u * theta) * inv_sin


# ---------------------------------------------------------------------------
# Pose


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)  # a private copy
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Pose:
    """A world-from-body rigid transform: p_world = R(rotation_wxyz) · p_body + translation."""

    rotation_wxyz: np.ndarray  # (4,) unit, canonical
    translation: np.ndarray  # (3,)

    def __post_init__(self) -> None:
        q = _as_quats(self.rotation_wxyz, "rotation_wxyz")
        if q.shape != (4,):
            raise PoseError(f"rotation_wxyz must have shape (4,), got {q.shape}")
        t = np.asarray(self.translation, dtype=np.float64)
        if t.shape != (3,):
            raise PoseError(f"translation must have shape (3,), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise PoseError("translation has non-finite components")
        object.__setattr__(self, "rotation_wxyz", _readonly(quat_normalize(q)))
        object.__setattr__(self, "translation", _readonly(t))

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray, atol: float = 1e-6) -> Pose:
        """A pose from a 4×4 homogeneous transform, refused unless its 3×3 block is a rotation."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise PoseError(f"a pose matrix must be 4×4, got shape {m.shape}")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
            raise PoseError(f"the last row of a pose matrix must be [0, 0, 0, 1], got {m[3].tolist()}")
        rotation = m[:3, :3]
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=atol) or np.linalg.det(rotation) < 0:
            raise PoseError("the 3×3 block of a pose matrix must be a rotation (orthonormal, determinant +1)")
        return cls(matrix_to_quat(rotation), m[:3, 3])

    @property
    def rotation_matrix(self) -> np.ndarray:
        """R, 3×3."""
        return quat_to_matrix(self.rotation_wxyz)

    @property
    def matrix(self) -> np.ndarray:
        """The 4×4 homogeneous transform."""
        m = np.eye(4)
        m[:3, :3] = self.rotation_matrix
        m[:3, 3] = self.translation
        return m

    def __matmul__(self, other: Pose) -> Pose:
        """Composition: (a @ b).apply(p) == a.apply(b.apply(p)); world_from_body @ body_from_sensor."""
        if not isinstance(other, Pose):
            return NotImplemented
        return Pose(
            quat_multiply(self.rotation_wxyz, other.rotation_wxyz),
            quat_rotate(self.rotation_wxyz, other.translation) + self.translation,
        )

    def inverse(self) -> Pose:
        """body-from-world for a world-from-body pose."""
        q_inv = quat_conjugate(self.rotation_wxyz)
        return Pose(q_inv, -quat_rotate(q_inv, self.translation))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points (3,) or (N, 3) in the body frame, in the world frame (float64)."""
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1:] != (3,) or p.ndim > 2:
            raise PoseError(f"points must be (3,) or N×3, got shape {p.shape}")
        out = p @ self.rotation_matrix.T
        out += self.translation  # in place: a broadcast sum would allocate a second N×3 array
        return out

    def isclose(self, other: Pose, atol: float = 1e-9) -> bool:
        """Same rotation matrix and translation, entry by entry, to `atol`."""
        return bool(
            np.allclose(self.rotation_matrix, other.rotation_matrix, rtol=0.0, atol=atol)
            and np.allclose(self.translation, other.translation, rtol=0.0, atol=atol)
        )

    def __repr__(self) -> str:
        q = ", ".join(f"{v:.6g}" for v in self.rotation_wxyz)
        t = ", ".join(f"{v:.6g}" for v in self.translation)
        return f"Pose(rotation_wxyz=[{q}], translation=[{t}])"


# ---------------------------------------------------------------------------
# Trajectory


@dataclass(frozen=True, eq=False)
class Trajectory:
    """World-from-body poses at strictly increasing times, interpolated by slerp (rotation) and lerp (translation)."""

    times: np.ndarray  # (M,) seconds
    rotations_wxyz: np.ndarray  # (M, 4)
    translations: np.ndarray  # (M, 3)

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=np.float64)
        if times.ndim != 1 or len(times) == 0:
            raise PoseError(f"trajectory times must be a non-empty 1-D array, got shape {times.shape}")
        if not np.all(np.isfinite(times)):
            raise PoseError("trajectory times must be finite")
        steps = np.diff(times)
        if np.any(steps <= 0):
            i = int(np.argmax(steps <= 0)) + 1
            kind = "a duplicate" if steps[i - 1] == 0 else "out of order"
            raise PoseError(
                f"trajectory times must be strictly increasing: times[{i}] = {float(times[i])!r} is {kind} "
                f"after times[{i - 1}] = {float(times[i - 1])!r}"
            )
        q = _as_quats(self.rotations_wxyz, "rotations_wxyz")
        if q.shape != (len(times), 4):
            raise PoseError(f"rotations_wxyz must be {len(times)}×4 (one per time), got shape {q.shape}")
        t = np.asarray(self.translations, dtype=np.float64)
        if t.shape != (len(times), 3):
            raise PoseError(f"translations must be {len(times)}×3 (one per time), got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise PoseError("translations have non-finite components")
        q = quat_normalize(q)
        object.__setattr__(self, "times", _readonly(times))
        object.__setattr__(self, "rotations_wxyz", _readonly(q))
        object.__setattr__(self, "translations", _readonly(t))
        object.__setattr__(self, "_segments", _Segments.of(times, q, t))

    @classmethod
    def from_poses(cls, times: np.ndarray, poses: list[Pose]) -> Trajectory:
        return cls(
            np.asarray(times, dtype=np.float64),
            np.array([p.rotation_wxyz for p in poses]).reshape(-1, 4),
            np.array([p.translation for p in poses]).reshape(-1, 3),
        )

    def __len__(self) -> int:
        return len(self.times)

    @property
    def start(self) -> float:
        return float(self.times[0])

    @property
    def end(self) -> float:
        return float(self.times[-1])

    def _query_times(self, times: np.ndarray, clamp: bool) -> np.ndarray:
        """The query timestamps as a 1-D float64 array, refused if any lies outside without `clamp`."""
        t = np.asarray(times, dtype=np.float64)
        if t.ndim != 1:
            raise PoseError(f"query timestamps must be 1-D, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise PoseError("query timestamps must be finite")
        if not clamp and len(t):
            outside = (t < self.times[0]) | (t > self.times[-1])
            if np.any(outside):
                raise PoseError(
                    f"{int(outside.sum())} of {len(t)} timestamps lie outside the trajectory "
                    f"[{self.start!r}, {self.end!r}] (earliest {float(t.min())!r}, latest {float(t.max())!r}); "
                    "pass clamp=True to hold the first and last poses"
                )
        return t

    def _interpolate(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """w, x, y, z, tx, ty, tz (unit, not canonical) at checked times, each 1-D: slerp and lerp in a segment."""
        seg = self._segments
        # Searching only the knots this block spans keeps the search in cache for time-ordered points.
        lo = max(int(np.searchsorted(seg.times, t.min(), side="right")) - 1, 0)
        hi = int(np.searchsorted(seg.times, t.max(), side="right")) + 1
        i = np.searchsorted(seg.times[lo:hi], t, side="right")
        i += lo - 1
        np.clip(i, 0, len(seg.inv_dt) - 1, out=i)
        u = t - seg.times.take(i)
        u *= seg.inv_dt.take(i)
        np.clip(u, 0.0, 1.0, out=u)  # moves only clamped times
        theta = seg.theta.take(i)
        inv_sin = seg.inv_sin.take(i)
        a = np.sin((1.0 - u) * theta)
        a *= inv_sin
        b = np.sin(np.multiply(u, theta, out=theta))
        b *= inv_sin
        q = [a * q0.take(i) + b * q1.take(i) for q0, q1 in zip(seg.q0, seg.q1)]
        p = []
        for knots in seg.p:
            start = knots.take(i)
            step = knots.take(i + 1)
            step -= start
            step *= u
            step += start
            p.append(step)
        return (*q, *p)

    def at(self, times: np.ndarray, *, clamp: bool = False, as_matrix: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """World-from-body rotations and translations at `times` (N,), vectorised.

        Returns (R N×3×3, t N×3), or (q N×4 canonical, t N×3) with
        as_matrix=False. A timestamp outside [start, end] is an error unless
        clamp=True, which holds the first or last pose there (no extrapolation).
        """
        t = self._query_times(times, clamp)
        rotations = np.empty((len(t), 3, 3) if as_matrix else (len(t), 4))
        translations = np.empty((len(t), 3))
        for chunk in _chunks(len(t)):  # blocks that stay in cache run faster than whole arrays
            w, x, y, z, *translation = self._interpolate(t[chunk])
            q = np.stack([w, x, y, z], axis=-1)
            rotations[chunk] = quat_to_matrix(q) if as_matrix else quat_canonical(q)
            translations[chunk] = np.stack(translation, axis=-1)
        return rotations, translations

    def apply(self, points_body: np.ndarray, times: np.ndarray, *, clamp: bool = False) -> np.ndarray:
        """Body-frame points (N×3), each taken at its own time (N,), in the world: R(t_i) · p_i + T(t_i)."""
        p = np.asarray(points_body, dtype=np.float64)
        t = self._query_times(times, clamp)
        if p.ndim != 2 or p.shape[1] != 3:
            raise PoseError(f"points must be N×3, got shape {p.shape}")
        if len(t) != len(p):
            raise PoseError(f"{len(p)} points but {len(t)} timestamps; give one timestamp per point")
        out = np.empty_like(p)
        for chunk in _chunks(len(t)):
            w, x, y, z, tx, ty, tz = self._interpolate(t[chunk])
            vx, vy, vz = p[chunk, 0], p[chunk, 1], p[chunk, 2]
            # R(q) v = v + w c + u × c with c = 2 u × v (see quat_rotate), component by component.
            cx = y * vz - z * vy
            cx *= 2
            cy = z * vx - x * vz
            cy *= 2
            cz = x * vy - y * vx
            cz *= 2
            tx += vx
            tx += w * cx
            tx += y * cz - z * cy
            ty += vy
            ty += w * cy
            ty += z * cx - x * cz
            tz += vz
            tz += w * cz
            tz += x * cy - y * cx
            out[chunk, 0], out[chunk, 1], out[chunk, 2] = tx, ty, tz
        return out

    def pose_at(self, time: float, *, clamp: bool = False) -> Pose:
        """The interpolated pose at one time."""
        w, x, y, z, tx, ty, tz = self._interpolate(self._query_times(np.array([time], dtype=np.float64), clamp))
        return Pose(np.concatenate([w, x, y, z]), np.concatenate([tx, ty, tz]))


@dataclass(frozen=True)
class _Segments:
    """Per segment, everything that does not depend on the query time, as contiguous columns."""

    times: np.ndarray  # (K + 1,) knots
    inv_dt: np.ndarray  # (K,)
    theta: np.ndarray  # (K,) angle between the segment's quaternions, floored at _MIN_THETA
    inv_sin: np.ndarray  # (K,)
    q0: tuple[np.ndarray, ...]  # w, x, y, z at each segment's start
    q1: tuple[np.ndarray, ...]  # ... at its end, on the same hemisphere as q0 (the short way round)
    p: tuple[np.ndarray, ...]  # x, y, z at the knots

    @classmethod
    def of(cls, times: np.ndarray, q: np.ndarray, t: np.ndarray) -> _Segments:
        if len(times) == 1:  # one pose: a constant segment, so interpolation needs no special case
            times, q, t = np.array([times[0], times[0] + 1.0]), np.repeat(q, 2, axis=0), np.repeat(t, 2, axis=0)
        q0 = q[:-1]
        q1 = q[1:] * np.where(np.sum(q0 * q[1:], axis=1) < 0, -1.0, 1.0)[:, None]
        theta = np.maximum(_angle_between(q0, q1), _MIN_THETA)
        columns = lambda a: tuple(np.ascontiguousarray(a[:, k]) for k in range(a.shape[1]))  # noqa: E731
        return cls(times, 1.0 / np.diff(times), theta, 1.0 / np.sin(theta), columns(q0), columns(q1), columns(t))


_CHUNK = 1 << 16


def _chunks(n: int, size: int = _CHUNK):
    """Slices covering range(n) in blocks of `size`."""
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))


# ---------------------------------------------------------------------------
# NED/FRD ↔ ENU/FLU. MAVLink reports NED world and FRD body axes; skyfuse keeps
# ENU/FLU (z up), converted exactly once, in the bridge (DESIGN.md, Poses).

# Both changes of basis are proper half-turns (det +1), so each is its own inverse:
# C = [[0, 1, 0], [1, 0, 0], [0, 0, -1]] about (1, 1, 0)/√2, and D = diag(1, -1, -1) about forward.
_Q_NED_ENU = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
_Q_FRD_FLU = np.array([0.0, 1.0, 0.0, 0.0])


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise PoseError(f"points must have 3 coordinates on their last axis, got shape {p.shape}")
    return p


def ned2enu(points: np.ndarray) -> np.ndarray:
    """World points (north, east, down) -> (east, north, up)."""
    p = _as_points(points)
    return np.stack([p[..., 1], p[..., 0], -p[..., 2]], axis=-1)


def enu2ned(points: np.ndarray) -> np.ndarray:
    """World points (east, north, up) -> (north, east, down)."""
    return ned2enu(points)  # the swap is its own inverse


def frd_to_flu(points: np.ndarray) -> np.ndarray:
    """Body vectors (forward, right, down) -> (forward, left, up)."""
    return _as_points(points) * np.array([1.0, -1.0, -1.0])


def flu_to_frd(points: np.ndarray) -> np.ndarray:
    """Body vectors (forward, left, up) -> (forward, right, down)."""
    return frd_to_flu(points)


def quat_ned_frd_to_enu_flu(q_ned_frd: np.ndarray) -> np.ndarray:
    """Attitudes NED-from-FRD (..., 4) as ENU-from-FLU: R' = C · R · D, C = NED→ENU, D = FLU→FRD.

    Both the world and the body change basis. Yaw ψ (from north, clockwise)
    becomes 90° − ψ (from east, counter-clockwise); a nose-up attitude stays
    nose-up (its pitch angle changes sign, since FLU's y axis points left).
    """
    q = quat_normalize(q_ned_frd)
    return quat_canonical(quat_multiply(quat_multiply(_Q_NED_ENU, q), _Q_FRD_FLU))


def quat_enu_flu_to_ned_frd(q_enu_flu: np.ndarray) -> np.ndarray:
    """Attitudes ENU-from-FLU as NED-from-FRD (the inverse of `quat_ned_frd_to_enu_flu`)."""
    q = quat_normalize(q_enu_flu)
    return quat_canonical(quat_multiply(quat_multiply(_Q_NED_ENU, q), _Q_FRD_FLU))  # both are involutions


def pose_ned_frd_to_enu_flu(pose: Pose) -> Pose:
    """A world(NED)-from-body(FRD) pose as world(ENU)-from-body(FLU)."""
    return Pose(quat_ned_frd_to_enu_flu(pose.rotation_wxyz), ned2enu(pose.translation))


def pose_enu_flu_to_ned_frd(pose: Pose) -> Pose:
    """A world(ENU)-from-body(FLU) pose as world(NED)-from-body(FRD)."""
    return Pose(quat_enu_flu_to_ned_frd(pose.rotation_wxyz), enu2ned(pose.translation))
