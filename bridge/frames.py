"""Frames, quaternions and the conversions between the paper and MAVLink.

Conventions
-----------
Quaternions are Hamilton, scalar first: ``q = [w, x, y, z]``. ``q_AB`` rotates
vectors from frame B into frame A: ``v_A = R(q_AB) v_B``.

The paper's frames (Näf et al., Sec. II):

* ``I`` — the paper's inertial frame. The paper fixes only that gravity acts
  along −z (each AM pushes along +z to carry the load). We take **NWU**:
  x north, y west, z up.
* ``B`` — the payload body frame, centred at the payload's *true* centre of
  mass, **FLU** (x forward, y left, z up). Each AM force is ``[0, 0, F]`` in B.

MAVLink's frames (common.xml, ATTITUDE_QUATERNION / LOCAL_POSITION_NED):

* world **NED** (x north, y east, z down), earth-fixed;
* body **FRD** (x forward, y right, z down).

Both pairs differ by the same half turn about x, ``C = diag(1, -1, -1)``:
``v_NED = C v_I`` and ``v_FRD = C v_B``. Hence

``R_NED<-FRD = C R_I<-B C``  and, for quaternions,
``q_NED_FRD = [w, x, -y, -z]`` when ``q_IB = [w, x, y, z]``.

The identity attitude of the paper (q_d in Table I) is the identity attitude in
MAVLink too (roll = pitch = yaw = 0, facing north). Body rates map like any
body vector: ``omega_FRD = C omega_B``.

All functions are pure (no I/O) and accept numpy arrays; vector functions accept
a single vector of shape (3,) or a stack of shape (N, 3).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "C_FLIP",
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_canonical",
    "quat_rotmat",
    "rotate",
    "rotate_inverse",
    "paper_quat_to_mavlink",
    "mavlink_quat_to_paper",
    "paper_body_to_frd",
    "frd_to_paper_body",
    "paper_world_to_ned",
    "ned_to_paper_world",
    "euler_zyx_from_quat",
    "quat_from_euler_zyx",
    "yaw_from_quat",
    "attitude_error_angle",
]

#: Half turn about x: maps NWU <-> NED and FLU <-> FRD (its own inverse).
C_FLIP = np.diag([1.0, -1.0, -1.0])
_FLIP = np.array([1.0, -1.0, -1.0])
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
_QFLIP = np.array([1.0, 1.0, -1.0, -1.0])  # [w, x, y, z] → [w, x, -y, -z]: conjugation by C_FLIP


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` of quaternions ``[w, x, y, z]``.

    Parameters
    ----------
    p, q : array_like, shape (4,) or (..., 4)
        Quaternions, scalar first (need not be unit); stacks broadcast.

    Returns
    -------
    numpy.ndarray, shape (4,) or (..., 4)
        ``p ⊗ q``; for unit quaternions ``R(p ⊗ q) = R(p) R(q)``.
    """
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if p.ndim == 1 and q.ndim == 1:  # the controllers' hot path: scalar arithmetic is ~6x faster
        return np.array(_hamilton(*p, *q))
    return np.stack(_hamilton(*np.moveaxis(p, -1, 0), *np.moveaxis(q, -1, 0)), axis=-1)


def _hamilton(pw, px, py, pz, qw, qx, qy, qz):
    """Components of the Hamilton product (scalars or arrays)."""
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``[w, -x, -y, -z]`` (shape (4,) or (..., 4)); the inverse of a unit quaternion."""
    return np.asarray(q, dtype=float) * _CONJ


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Return ``q / |q|``.

    Raises
    ------
    ValueError
        If ``q`` is not finite or has (near) zero norm.
    """
    q = np.asarray(q, dtype=float)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} cannot be normalized")
    return q / norm


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """Return the representative of ``±q`` with ``w >= 0`` (same rotation)."""
    q = np.asarray(q, dtype=float)
    return -q if q[0] < 0 else q


_ROTMAT_LAST: dict[bytes, np.ndarray] = {}


def _xyzw(q: np.ndarray) -> np.ndarray:
    """``[w, x, y, z]`` → scipy's ``[x, y, z, w]`` (what ``scalar_first=True`` does, without its
    ``np.roll``: 13 instead of 22 µs a ``Rotation``, same numbers)."""
    return np.array((q[1], q[2], q[3], q[0]))


def quat_rotmat(q_ab: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R_A<-B`` (3×3) of the unit quaternion ``q_AB = [w, x, y, z]``.

    The matrix of the last quaternion is kept: the plant converts every vehicle's setpoint
    with the same payload attitude within a control step (one scipy ``Rotation`` instead of n).
    A fresh copy is returned, so callers may modify it.
    """
    q = np.asarray(q_ab, dtype=float)
    key = q.tobytes()
    m = _ROTMAT_LAST.get(key)
    if m is None:
        m = Rotation.from_quat(_xyzw(q)).as_matrix()
        _ROTMAT_LAST.clear()
        _ROTMAT_LAST[key] = m
    return m.copy()


def rotate(q_ab: np.ndarray, v_b: np.ndarray) -> np.ndarray:
    """Express vector(s) ``v_B`` in frame A: ``v_A = R(q_AB) v_B``.

    Parameters
    ----------
    q_ab : array_like, shape (4,)
        Unit quaternion ``[w, x, y, z]``, B → A.
    v_b : array_like, shape (3,) or (N, 3)
        Vector(s) in B, any unit.
    """
    return np.asarray(v_b, dtype=float) @ quat_rotmat(q_ab).T


def rotate_inverse(q_ab: np.ndarray, v_a: np.ndarray) -> np.ndarray:
    """Express vector(s) ``v_A`` in frame B: ``v_B = R(q_AB)^T v_A``."""
    return np.asarray(v_a, dtype=float) @ quat_rotmat(q_ab)


def paper_quat_to_mavlink(q_ib: np.ndarray) -> np.ndarray:
    """Paper attitude ``q_IB`` (body FLU → world NWU) to MAVLink ``q`` (body FRD → world NED).

    Returns ``[w, x, -y, -z]`` (conjugation by the half turn ``C_FLIP``).
    """
    return np.asarray(q_ib, dtype=float) * _QFLIP  # × ±1 is exact: the same numbers as negating y, z


def mavlink_quat_to_paper(q_ned_frd: np.ndarray) -> np.ndarray:
    """MAVLink ``q`` (body FRD → world NED) to the paper's ``q_IB`` (FLU → NWU)."""
    return paper_quat_to_mavlink(q_ned_frd)  # the map is its own inverse


def paper_body_to_frd(v_b: np.ndarray) -> np.ndarray:
    """Body vector(s) from the paper's FLU body frame to MAVLink body FRD (same units)."""
    return np.asarray(v_b, dtype=float) * _FLIP


def frd_to_paper_body(v_frd: np.ndarray) -> np.ndarray:
    """Body vector(s) from MAVLink FRD to the paper's FLU body frame (same units)."""
    return np.asarray(v_frd, dtype=float) * _FLIP


def paper_world_to_ned(v_i: np.ndarray) -> np.ndarray:
    """World vector(s) from the paper's NWU inertial frame to MAVLink local NED."""
    return np.asarray(v_i, dtype=float) * _FLIP


def ned_to_paper_world(v_ned: np.ndarray) -> np.ndarray:
    """World vector(s) from MAVLink local NED to the paper's NWU inertial frame."""
    return np.asarray(v_ned, dtype=float) * _FLIP


def euler_zyx_from_quat(q_ned_frd: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] (intrinsic Z-Y-X, as MAVLink ATTITUDE) of ``q`` body FRD → NED."""
    yaw, pitch, roll = Rotation.from_quat(_xyzw(np.asarray(q_ned_frd, dtype=float))).as_euler("ZYX")
    return float(roll), float(pitch), float(yaw)


def quat_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` from roll, pitch, yaw [rad] (intrinsic Z-Y-X), w ≥ 0."""
    q = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat(scalar_first=True)
    return quat_canonical(q)


def yaw_from_quat(q_ned_frd: np.ndarray) -> float:
    """Heading [rad, clockwise from north seen from above] of ``q`` body FRD → NED."""
    return euler_zyx_from_quat(q_ned_frd)[2]


def attitude_error_angle(q: np.ndarray, q_d: np.ndarray) -> float:
    """Rotation angle [rad] of ``q^-1 ⊗ q_d``, i.e. ``2 acos |q_e,w|`` in [0, π]."""
    q_e = quat_multiply(quat_conjugate(q), q_d)
    w = min(1.0, abs(float(q_e[0])) / float(np.linalg.norm(q_e)))
    return 2.0 * float(np.arccos(w))
