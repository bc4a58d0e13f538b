"""Rigid-body transforms as plain functions on numeric or CasADi symbolic arrays.

A transform is kept as a pair ``(R, t)`` (3×3 rotation, 3-vector translation) so that
points can be propagated through a chain without forming 4×4 products; ``homogeneous``
assembles the 4×4 matrix when one is wanted. Every function accepts ``numpy`` arrays or
floats, or CasADi ``SX``/``MX`` expressions, and returns the same kind.

Conventions (column vectors): ``p_parent = R @ p_child + t``.
The small error transform is ``E(δ) = Trans(ex, ey, ez) · Rx(ax) · Ry(ay) · Rz(az)``.
"""

from __future__ import annotations

from typing import Any, Sequence

import casadi as ca
import numpy as np

Array = Any  # numpy.ndarray or a CasADi matrix

ERROR_COMPONENTS: tuple[str, ...] = ("ex", "ey", "ez", "ax", "ay", "az")
"""Names of the six small errors of an error slot, in their fixed order."""

ANGULAR_COMPONENTS: tuple[str, ...] = ("ax", "ay", "az")


def is_angular(parameter: str) -> bool:
    """True for an angular error parameter (a name ending in ``.ax``, ``.ay`` or ``.az``)."""
    return parameter.rsplit(".", 1)[-1] in ANGULAR_COMPONENTS


def _symbolic(*values: Any) -> bool:
    return any(isinstance(v, (ca.SX, ca.MX, ca.DM)) for v in values)


def _matrix(rows: Sequence[Sequence[Any]]) -> Array:
    flat = [v for row in rows for v in row]
    if _symbolic(*flat):
        return ca.vertcat(*[ca.horzcat(*row) for row in rows])
    return np.array(rows, dtype=float)


def _cos_sin(angle: Any) -> tuple[Any, Any]:
    if _symbolic(angle):
        return ca.cos(angle), ca.sin(angle)
    return np.cos(angle), np.sin(angle)


def rot_x(angle: Any) -> Array:
    """Rotation by ``angle`` (rad) about the x axis."""
    c, s = _cos_sin(angle)
    return _matrix([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle: Any) -> Array:
    """Rotation by ``angle`` (rad) about the y axis."""
    c, s = _cos_sin(angle)
    return _matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(angle: Any) -> Array:
    """Rotation by ``angle`` (rad) about the z axis."""
    c, s = _cos_sin(angle)
    return _matrix([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rot_xyz(rx: Any, ry: Any, rz: Any) -> Array:
    """Fixed-axis X, then Y, then Z rotation: ``R = Rz(rz) · Ry(ry) · Rx(rx)`` (rad)."""
    return matmul(rot_z(rz), matmul(rot_y(ry), rot_x(rx)))


def rot_axis(axis: Sequence[float], angle: Any) -> Array:
    """Rotation by ``angle`` (rad) about the unit vector ``axis`` (Rodrigues' formula)."""
    kx, ky, kz = (float(a) for a in axis)
    c, s = _cos_sin(angle)
    v = 1 - c
    return _matrix(
        [
            [c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s],
            [ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s],
            [kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v],
        ]
    )


def matmul(a: Array, b: Array) -> Array:
    """Matrix product for numeric or symbolic operands."""
    if _symbolic(a, b):
        return ca.mtimes(a, b)
    return np.asarray(a) @ np.asarray(b)


def transpose(a: Array) -> Array:
    """Transpose for numeric or symbolic operands."""
    return a.T


def apply(rotation: Array, translation: Array, point: Array) -> Array:
    """Map ``point`` from the child frame to the parent frame: ``R p + t``."""
    return matmul(rotation, point) + translation


def apply_inverse(rotation: Array, translation: Array, point: Array) -> Array:
    """Map ``point`` from the parent frame to the child frame: ``Rᵀ (p − t)``."""
    return matmul(transpose(rotation), point - translation)


def small_error(delta: Sequence[Any]) -> tuple[Array, Array]:
    """Exact small-error transform ``Trans(ex, ey, ez) · Rx(ax) · Ry(ay) · Rz(az)``.

    Parameters
    ----------
    delta
        Six values ``(ex, ey, ez, ax, ay, az)`` in mm and rad.

    Returns
    -------
    (R, t)
        Rotation ``Rx(ax) Ry(ay) Rz(az)`` and translation ``(ex, ey, ez)``.
    """
    ex, ey, ez, ax, ay, az = delta
    rotation = matmul(rot_x(ax), matmul(rot_y(ay), rot_z(az)))
    translation = ca.vertcat(ex, ey, ez) if _symbolic(*delta) else np.array([ex, ey, ez], float)
    return rotation, translation


def skew(v: Sequence[float]) -> np.ndarray:
    """The cross-product matrix ``[v]×`` of a numeric 3-vector (``[v]× u = v × u``)."""
    x, y, z = (float(c) for c in np.asarray(v, dtype=float).ravel())
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """The rotation vector ``log(R)^∨`` (axis × angle, rad) of rotations ``(..., 3, 3)``.

    The angle is taken as ``atan2(‖w‖, (tr R − 1)/2)`` with ``w = vee(R − Rᵀ)/2``, which stays
    accurate for the tiny angles of geometric errors, where ``arccos`` of the trace loses
    every digit. Angles up to π − 1e-6 are served; at π itself the axis is not defined by ``w``.
    """
    m = np.asarray(rotation, dtype=float)
    w = 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1)
    s = np.linalg.norm(w, axis=-1)
    c = 0.5 * (np.trace(m, axis1=-2, axis2=-1) - 1.0)
    angle = np.arctan2(s, c)
    with np.errstate(divide="ignore", invalid="ignore"):
        # angle / sin(angle) → 1 + angle²/6 as the angle vanishes.
        scale = np.where(s > 1e-9, angle / np.where(s > 1e-9, s, 1.0), 1.0 + s * s / 6.0)
    return scale[..., None] * w


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between vectors ``(..., 3)``, accurate for tiny angles (``atan2`` form)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def small_error_first_order(delta: Sequence[float]) -> np.ndarray:
    """First-order form ``I + ΔT`` of the small-error transform (the paper's Eq. 3), 4×4."""
    ex, ey, ez, ax, ay, az = (float(v) for v in delta)
    return np.array(
        [[1, -az, ay, ex], [az, 1, -ax, ey], [-ay, ax, 1, ez], [0, 0, 0, 1]], dtype=float
    )


def homogeneous(rotation: Array, translation: Array) -> np.ndarray:
    """Assemble the 4×4 homogeneous matrix of a numeric ``(R, t)``."""
    out = np.eye(4)
    out[:3, :3] = np.asarray(rotation, dtype=float)
    out[:3, 3] = np.asarray(translation, dtype=float).ravel()
    return out
