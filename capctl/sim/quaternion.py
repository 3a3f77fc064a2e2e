"""Quaternion algebra in MuJoCo's convention, vectorized over leading axes.

Convention (the same as MuJoCo's ``qpos`` of a free joint):

* ``q = (w, x, y, z)``, Hamilton product, unit norm.
* ``q`` rotates body-frame vectors into the inertial frame: ``v_I = R(q) v_B``.
* The kinematics are ``q_dot = 0.5 * q (x) (0, omega_B)`` with ``omega_B`` the body rate, which
  is the paper's Eq. (q_dot) written for this convention.

Everything here is pure numpy so it can be tested against scipy and used in the batched
evaluator without MuJoCo.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "cross",
    "quat_mul",
    "quat_conj",
    "quat_rotate",
    "quat_rotate_inverse",
    "quat_from_euler321",
    "quat_angle",
    "random_quaternion",
    "canonical",
    "FixedVectorRotation",
]


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p (x) q`` for arrays of shape (..., 4)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` for arrays of shape (..., 3); several times faster than ``np.cross`` on small arrays."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R(q) v``: a body-frame vector expressed in the inertial frame."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R(q)^T v``: an inertial vector expressed in the body frame."""
    return quat_rotate(quat_conj(q), v)


def quat_from_euler321(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion of a 3-2-1 (yaw about z, then pitch about y, then roll about x) rotation.

    Angles in radians. ``R = Rz(yaw) Ry(pitch) Rx(roll)``, i.e. intrinsic z-y'-x'', the
    aerospace sequence the paper uses for the attitude misalignment ``delta q``.
    """
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    qz = np.array([cy, 0.0, 0.0, sy])
    qy = np.array([cp, 0.0, sp, 0.0])
    qx = np.array([cr, sr, 0.0, 0.0])
    return quat_mul(quat_mul(qz, qy), qx)


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) of unit quaternions."""
    q = np.asarray(q, dtype=float)
    vec = np.linalg.norm(q[..., 1:], axis=-1)
    return 2.0 * np.arctan2(vec, np.abs(q[..., 0]))


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly on SO(3) (normalized 4-D Gaussian; Shoemake-equivalent)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return canonical(q)


def canonical(q: np.ndarray) -> np.ndarray:
    """The representative of ``+-q`` with ``w >= 0`` (both describe the same rotation)."""
    q = np.asarray(q, dtype=float)
    return q * np.copysign(1.0, q[..., :1])


def _rotation_quadratic_forms() -> np.ndarray:
    """``B`` of shape (3, 3, 4, 4) with ``R(q)[j, k] = q^T B[j, k] q`` for unit ``q``."""
    w, x, y, z = range(4)
    terms = {  # R[j][k] as {(a, b): coefficient} of q_a q_b
        (0, 0): {(w, w): 1, (x, x): 1, (y, y): -1, (z, z): -1},
        (0, 1): {(x, y): 2, (w, z): -2},
        (0, 2): {(x, z): 2, (w, y): 2},
        (1, 0): {(x, y): 2, (w, z): 2},
        (1, 1): {(w, w): 1, (x, x): -1, (y, y): 1, (z, z): -1},
        (1, 2): {(y, z): 2, (w, x): -2},
        (2, 0): {(x, z): 2, (w, y): -2},
        (2, 1): {(y, z): 2, (w, x): 2},
        (2, 2): {(w, w): 1, (x, x): -1, (y, y): -1, (z, z): 1},
    }
    B = np.zeros((3, 3, 4, 4))
    for (j, k), coeffs in terms.items():
        for (a, b), c in coeffs.items():
            B[j, k, a, b] += c / 2.0
            B[j, k, b, a] += c / 2.0
    return B


_B = _rotation_quadratic_forms()


class FixedVectorRotation:
    """``R(q) v`` or ``R(q)^T v`` for one fixed vector ``v`` and a batch of unit quaternions.

    Each component is a quadratic form in ``q``, so the whole batch costs one matrix product:
    several times faster than :func:`quat_rotate` for the env's per-step use.
    """

    def __init__(self, v: np.ndarray, inverse: bool = False) -> None:
        v = np.asarray(v, dtype=float)
        # forward:  (R v)_j   = sum_k v_k q^T B[j,k] q ;  inverse: (R^T v)_k = sum_j v_j q^T B[j,k] q
        forms = np.einsum("k,jkab->jab", v, _B) if not inverse else np.einsum("j,jkab->kab", v, _B)
        self._flat = forms.transpose(1, 0, 2).reshape(4, 12)  # q @ flat -> (N, 3*4)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        t = (q @ self._flat).reshape(q.shape[:-1] + (3, 4))
        return (t * q[..., None, :]).sum(axis=-1)
