"""The symbolic geometric error model of one station (CasADi SX).

For station *i* the tool point is propagated from the tool body up to the common ancestor
of tool and part, and back down into the part frame (paper Eq. 2 and 5)::

    p_b(q, δ) = T_part(q, δ)⁻¹ · T_tool(q, δ) · p_t ,   e(q, δ) = p_b(q, δ) − p_b(q, 0)

with every joint ``T = T_nom · E(δ_pos) · M(q) · E(δ_mot)`` and the exact small-error
transform ``E``. The Jacobian ``J(q) = ∂e/∂δ`` is taken at δ = 0, so it is the paper's
first-order model (Eq. 3–5). Points are propagated transform by transform rather than by
4×4 products, which keeps the expression graph small.
"""

from __future__ import annotations

import weakref
from functools import cached_property
from typing import TYPE_CHECKING, Mapping, Sequence

import casadi as ca
import numpy as np

from allocator.kinematics import transforms as tf
from allocator.errors import AllocatorError
from allocator.kinematics.evaluate import evaluate_batch

if TYPE_CHECKING:
    from allocator.model.machine import Joint, Machine, Station


def _joint_parts(joint: "Joint", q: ca.SX, variables: Sequence[str], delta: dict[str, ca.SX]):
    """The four factors (R, t) of one joint, outermost first."""
    r_nom = tf.rot_xyz(*joint.rotation)
    t_nom = np.array(joint.translation, float).reshape(3, 1)

    def slot(name: str):
        present = joint.errors.get(name, ())
        if not present:
            return None
        vals = [delta[f"{joint.label}.{name}.{c}"] if c in present else 0 for c in tf.ERROR_COMPONENTS]
        return tf.small_error([ca.SX(v) if not isinstance(v, ca.SX) else v for v in vals])

    if joint.type == "fixed":
        motion = None
    else:
        qv = q[variables.index(joint.variable)]
        if joint.type == "prismatic":
            motion = (np.eye(3), ca.vertcat(*[a * qv for a in joint.axis]))
        else:
            motion = (tf.rot_axis(joint.axis, qv), np.zeros((3, 1)))
    return [(r_nom, t_nom), slot("pos"), motion, slot("mot")]


def _down(joint, q, variables, delta, point, rot):
    """Child-frame point and frame orientation → parent frame through one joint."""
    for part in reversed(_joint_parts(joint, q, variables, delta)):
        if part is not None:
            point = tf.apply(part[0], part[1], point)
            rot = tf.matmul(part[0], rot)
    return point, rot


def _up(joint, q, variables, delta, point, rot):
    """Parent-frame point and frame orientation → child frame through one joint."""
    for part in _joint_parts(joint, q, variables, delta):
        if part is not None:
            point = tf.apply_inverse(part[0], part[1], point)
            rot = tf.matmul(tf.transpose(part[0]), rot)
    return point, rot


class ErrorModel:
    """Volumetric error model of one station.

    Attributes
    ----------
    parameters : tuple of str
        Error-parameter names, in Jacobian column order.
    variables : tuple of str
        Joint-variable names, in pose-vector order.
    """

    def __init__(self, machine: "Machine", station: "Station") -> None:
        self.machine = machine
        self.station = station
        part_path, tool_path = machine.chain(station)
        self.parameters: tuple[str, ...] = tuple(
            p for j in [*part_path, *tool_path] for p in j.parameter_names()
        )
        self.variables: tuple[str, ...] = machine.variable_names
        self._index = {p: i for i, p in enumerate(self.parameters)}

        q = ca.SX.sym("q", len(self.variables))
        d = ca.SX.sym("delta", len(self.parameters))
        named = {p: d[i] for i, p in enumerate(self.parameters)}
        point = ca.SX(np.array(station.tool_point, float).reshape(3, 1))
        # The tool frame's orientation travels with the point: R of T_part⁻¹ · T_tool.
        rot = ca.SX.eye(3)
        for joint in reversed(tool_path):
            point, rot = _down(joint, q, self.variables, named, point, rot)
        for joint in part_path:
            point, rot = _up(joint, q, self.variables, named, point, rot)
        zero = ca.SX.zeros(d.shape)
        nominal = ca.substitute(point, d, zero)
        error = point - nominal
        jac = ca.substitute(ca.jacobian(error, d), d, zero)
        self._q, self._d = q, d
        self._point, self._nominal, self._error, self._jac = point, nominal, error, jac
        self._rot = rot
        self.tool_axis: np.ndarray = np.array(station.tool_axis, dtype=float)
        self.f_point = ca.Function("point", [q, d], [point], ["q", "delta"], ["p"])
        self.f_nominal = ca.Function("nominal", [q], [nominal], ["q"], ["p"])
        self.f_error = ca.Function("error", [q, d], [error], ["q", "delta"], ["e"])
        self.f_jacobian = ca.Function("jacobian", [q], [jac], ["q"], ["J"])

    def __repr__(self) -> str:
        return f"ErrorModel(station {self.station.name!r}, {len(self.parameters)} parameters)"

    # -- conversions at the edge ------------------------------------------------------
    def pose_vector(self, pose: Mapping[str, float] | np.ndarray) -> np.ndarray:
        """Model-unit pose mapping (mm, deg) → internal vector (mm, rad); arrays pass through."""
        if isinstance(pose, Mapping):
            return self.machine.pose_vector(pose)
        return np.asarray(pose, dtype=float)

    def delta_vector(self, delta: Mapping[str, float] | np.ndarray | None) -> np.ndarray:
        """Parameter mapping (mm / rad; missing names are 0) → vector in column order."""
        if delta is None:
            return np.zeros(len(self.parameters))
        if not isinstance(delta, Mapping):
            vec = np.asarray(delta, dtype=float)
            if vec.shape[-1] != len(self.parameters):
                raise AllocatorError(
                    f"delta: found {vec.shape[-1]} values; allowed: {len(self.parameters)} (one per parameter of station {self.station.name})"
                )
            return vec
        out = np.zeros(len(self.parameters))
        for name, value in delta.items():
            i = self._index.get(name)
            if i is None:
                if name in self.machine.parameters:
                    continue  # a parameter of another station's chain: no effect here
                raise AllocatorError(f"delta: unknown parameter {name!r}; parameters are named like {self.parameters[0]!r}")
            out[i] = float(value)
        return out

    # -- single evaluations -----------------------------------------------------------
    def error(self, pose: Mapping[str, float] | np.ndarray, delta: Mapping[str, float] | np.ndarray | None) -> np.ndarray:
        """Exact volumetric error vector ``e`` (mm, part frame) at ``pose`` for ``delta``."""
        return np.asarray(self.f_error(self.pose_vector(pose), self.delta_vector(delta))).ravel()

    def jacobian(self, pose: Mapping[str, float] | np.ndarray) -> np.ndarray:
        """First-order sensitivity ``J = ∂e/∂δ`` at δ = 0, shape (3, n)."""
        return np.asarray(self.f_jacobian(self.pose_vector(pose)))

    def nominal_point(self, pose: Mapping[str, float] | np.ndarray) -> np.ndarray:
        """Nominal tool point in the part frame (mm)."""
        return np.asarray(self.f_nominal(self.pose_vector(pose))).ravel()

    def jacobian_by_name(self, pose: Mapping[str, float] | np.ndarray) -> dict[str, list[float]]:
        """Jacobian columns keyed by parameter name."""
        jac = self.jacobian(pose)
        return {p: jac[:, i].tolist() for i, p in enumerate(self.parameters)}

    # -- batches ----------------------------------------------------------------------
    def errors(self, poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Exact errors on a batch: ``poses`` (N, n_var) internal units, ``delta`` (n,) or (N, n).

        Returns
        -------
        ndarray, shape (N, 3)
        """
        return evaluate_batch(self.f_error, np.atleast_2d(poses), delta)[0]

    def jacobians(self, poses: np.ndarray) -> np.ndarray:
        """Jacobians on a batch of internal-unit poses, shape (N, 3, n)."""
        flat = evaluate_batch(self.f_jacobian, np.atleast_2d(poses))[0]
        return flat.reshape(len(flat), len(self.parameters), 3).transpose(0, 2, 1)

    # -- orientation ------------------------------------------------------------------
    # The orientation error is ε = log(R_act · R_nomᵀ)^∨ in the part frame. The exact value
    # is taken numerically from the two rotations (a robust log); its first-order map is
    # ∂w/∂δ at δ = 0 with w = vee(M − Mᵀ)/2, M = R_act R_nomᵀ, which equals ∂ε/∂δ there.
    @cached_property
    def f_rotation(self) -> ca.Function:
        """``(q, δ) ↦ R``: orientation of the tool frame in the part frame (3×3)."""
        return ca.Function("rotation", [self._q, self._d], [self._rot], ["q", "delta"], ["R"])

    @cached_property
    def f_orientation_jacobian(self) -> ca.Function:
        """``q ↦ J_ε = ∂ε/∂δ`` at δ = 0 (3×n, rad per parameter unit)."""
        zero = ca.SX.zeros(self._d.shape)
        r_nom = ca.substitute(self._rot, self._d, zero)
        m = ca.mtimes(self._rot, r_nom.T)
        w = 0.5 * ca.vertcat(m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1])
        jac = ca.substitute(ca.jacobian(w, self._d), self._d, zero)
        return ca.Function("orientation_jacobian", [self._q], [jac], ["q"], ["J_eps"])

    def rotation(self, pose: Mapping[str, float] | np.ndarray, delta: Mapping[str, float] | np.ndarray | None = None) -> np.ndarray:
        """Orientation ``R`` (3×3) of the tool frame seen from the part frame; δ = 0 by default."""
        return np.asarray(self.f_rotation(self.pose_vector(pose), self.delta_vector(delta)))

    def orientation_error(self, pose: Mapping[str, float] | np.ndarray, delta: Mapping[str, float] | np.ndarray | None) -> np.ndarray:
        """Exact orientation error ``ε = log(R_act R_nomᵀ)^∨`` (rad, part frame), shape (3,)."""
        q = self.pose_vector(pose)
        r_act = np.asarray(self.f_rotation(q, self.delta_vector(delta)))
        r_nom = np.asarray(self.f_rotation(q, np.zeros(len(self.parameters))))
        return tf.rotation_vector(r_act @ r_nom.T)

    def orientation_jacobian(self, pose: Mapping[str, float] | np.ndarray) -> np.ndarray:
        """First-order orientation map ``J_ε = ∂ε/∂δ`` at δ = 0, shape (3, n), rad per unit."""
        return np.asarray(self.f_orientation_jacobian(self.pose_vector(pose)))

    def orientation_jacobian_by_name(self, pose: Mapping[str, float] | np.ndarray) -> dict[str, list[float]]:
        """Columns of the orientation Jacobian keyed by parameter name."""
        jac = self.orientation_jacobian(pose)
        return {p: jac[:, i].tolist() for i, p in enumerate(self.parameters)}

    def nominal_tool_axis(self, pose: Mapping[str, float] | np.ndarray) -> np.ndarray:
        """Nominal tool direction (unit vector) in the part frame."""
        return self.rotation(pose) @ self.tool_axis

    def tool_axis_deviation(self, pose: Mapping[str, float] | np.ndarray, delta: Mapping[str, float] | np.ndarray | None) -> float:
        """Exact angle (rad) between the actual and the nominal tool axis."""
        q = self.pose_vector(pose)
        r_act = np.asarray(self.f_rotation(q, self.delta_vector(delta)))
        r_nom = np.asarray(self.f_rotation(q, np.zeros(len(self.parameters))))
        return float(tf.angle_between(r_act @ self.tool_axis, r_nom @ self.tool_axis))

    def tilt_jacobian(self, pose: Mapping[str, float] | np.ndarray) -> np.ndarray:
        """First-order tilt of the tool axis ``t = ε × a = −[a]× J_ε δ``, shape (3, n).

        ``‖t‖ = ‖P⊥ ε‖`` is the first-order tool-axis deviation: a rotation about the tool
        axis does not tilt it. The map has rank ≤ 2 (``aᵀ t = 0``).
        """
        return -tf.skew(self.nominal_tool_axis(pose)) @ self.orientation_jacobian(pose)

    def rotations(self, poses: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
        """Rotations on a batch of internal-unit poses, ``delta`` (n,) or (N, n); shape (N, 3, 3)."""
        d = np.zeros(len(self.parameters)) if delta is None else delta
        flat = evaluate_batch(self.f_rotation, np.atleast_2d(poses), d)[0]
        return flat.reshape(len(flat), 3, 3).transpose(0, 2, 1)  # column-major flattening

    def orientation_errors(self, poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Exact orientation errors on a batch, shape (N, 3), rad."""
        r_act = self.rotations(poses, delta)
        r_nom = self.rotations(poses)
        if len(r_nom) == 1 and len(r_act) > 1:
            r_nom = np.broadcast_to(r_nom, r_act.shape)
        return tf.rotation_vector(r_act @ np.swapaxes(r_nom, -1, -2))

    def tool_axis_deviations(self, poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Exact tool-axis deviations on a batch, shape (N,), rad."""
        r_act = self.rotations(poses, delta)
        r_nom = self.rotations(poses)
        return tf.angle_between(r_act @ self.tool_axis, r_nom @ self.tool_axis)

    def orientation_jacobians(self, poses: np.ndarray) -> np.ndarray:
        """Orientation Jacobians on a batch of internal-unit poses, shape (N, 3, n)."""
        flat = evaluate_batch(self.f_orientation_jacobian, np.atleast_2d(poses))[0]
        return flat.reshape(len(flat), len(self.parameters), 3).transpose(0, 2, 1)

    def tilt_jacobians(self, poses: np.ndarray) -> np.ndarray:
        """Tilt maps ``−[a(q)]× J_ε(q)`` on a batch, shape (N, 3, n)."""
        axes = self.rotations(poses) @ self.tool_axis
        skews = np.zeros((len(axes), 3, 3))
        skews[:, 0, 1], skews[:, 0, 2] = -axes[:, 2], axes[:, 1]
        skews[:, 1, 0], skews[:, 1, 2] = axes[:, 2], -axes[:, 0]
        skews[:, 2, 0], skews[:, 2, 1] = -axes[:, 1], axes[:, 0]
        return -skews @ self.orientation_jacobians(poses)

    # -- derived symbolic functions ---------------------------------------------------
    @cached_property
    def f_ev_and_gradients(self) -> ca.Function:
        """``(q, δ) ↦ (e_v, ∂e_v/∂q, ∂e_v/∂δ)`` for the max-error search and Eq. (6)."""
        ev = ca.sqrt(ca.sumsqr(self._error))
        return ca.Function(
            "ev", [self._q, self._d], [ev, ca.gradient(ev, self._q), ca.gradient(ev, self._d)],
            ["q", "delta"], ["ev", "dev_dq", "dev_ddelta"],
        )

    def at_pose(self, pose: Mapping[str, float] | np.ndarray) -> ca.Function:
        """``δ ↦ e`` with the pose substituted: nominal transforms folded to constants."""
        qv = ca.DM(self.pose_vector(pose))
        expr = ca.substitute(self._error, self._q, qv)
        return ca.Function("error_at_pose", [self._d], [ca.simplify(expr)], ["delta"], ["e"])


_MODELS: "weakref.WeakKeyDictionary[Machine, dict[str, ErrorModel]]" = weakref.WeakKeyDictionary()


def error_model(machine: "Machine", station: "str | int | Station" = 1) -> ErrorModel:
    """The symbolic error model of one station of ``machine``, built once and then cached.

    Parameters
    ----------
    machine
        A loaded machine (:func:`allocator.load_model`).
    station
        Station name, 1-based index (int or digit string), or a :class:`Station`.

    Returns
    -------
    ErrorModel
        The same object on every call for the same machine and station; the cache is
        released with the machine.
    """
    st = machine.station(station)
    per_machine = _MODELS.setdefault(machine, {})
    if st.name not in per_machine:
        per_machine[st.name] = ErrorModel(machine, st)
    return per_machine[st.name]
