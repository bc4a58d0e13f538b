"""Accuracy synthesis of the tool direction: tilt probability, joint probability, joint critical pose.

First order, the tilt of the tool axis is ``t = T δ`` with the tilt map ``T = −[a]× J_ε``
(:meth:`ErrorModel.tilt_jacobian`), so ``t ~ N(0, Σ_t)``, ``Σ_t = T diag(σ²) Tᵀ`` of rank 2
(``aᵀ t = 0``), and ``P(deviation ≤ θ) = P(‖t‖ ≤ θ)`` is the same ball probability as the
position's (:func:`allocator.prob.ball_probability` handles the rank-deficient Σ_t).

The joint event ``{e_v ≤ r} ∩ {deviation ≤ θ}`` is, to first order, the intersection of two
symmetric convex sets in δ; for a centred Gaussian δ the Gaussian correlation inequality
(Royen 2014) gives ``P(joint) ≥ P(e_v ≤ r) · P(deviation ≤ θ)``, the bound the allocation
constrains. The joint probability itself is estimated by Monte Carlo on the exact
nonlinear chain (:func:`joint_monte_carlo`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from allocator import _lazy_function

minimize = _lazy_function("scipy.optimize", "minimize")

from allocator.errors import AllocatorError
from allocator.kinematics.errormodel import error_model
from allocator.model.machine import Machine, Station
from allocator.model.tolerances import resolve_grades, scales
from allocator.prob import ball_probability, wilson_interval
from allocator.synthesis.checks import check_samples, check_seed
from allocator.synthesis.exact import (
    DEFAULT_RADIUS, CriticalPose, Grades, _check_radius, _grid, _sandwich, parameter_covariance,
    probabilities_on_poses,
)



ANGLE_LIMIT_FLOOR = 1e-12
"""rad: the smallest angle limit θ. No machine holds its tool axis to a picoradian, and far
below it θ² underflows in the ball probability (near 1e-165 rad the eigen-solver fails)."""


def check_angle_limit(angle_limit: float) -> float:
    """The limit θ on the tool-axis deviation as a float (rad); one clear line otherwise."""
    if isinstance(angle_limit, bool) or not isinstance(angle_limit, (int, float, np.floating, np.integer)) \
            or not math.isfinite(float(angle_limit)) or angle_limit < ANGLE_LIMIT_FLOOR:
        raise AllocatorError(
            f"angle_limit: found {angle_limit!r}; allowed: a finite angle in rad, at least {ANGLE_LIMIT_FLOOR:g}"
        )
    return float(angle_limit)


def tilt_covariance(
    machine: Machine,
    grades: Grades,
    *,
    station: str | int | Station = 1,
    pose: Mapping[str, float],
    distribution: str = "normal",
) -> np.ndarray:
    """First-order covariance ``Σ_t = T diag(σ²) Tᵀ`` (rad², part frame) of the tool-axis tilt."""
    model = error_model(machine, station)
    tilt = model.tilt_jacobian(pose)
    return _sandwich(tilt, *parameter_covariance(machine, grades, model.parameters, distribution))


def tilt_probability(
    machine: Machine,
    grades: Grades,
    *,
    station: str | int | Station = 1,
    pose: Mapping[str, float],
    angle_limit: float,
    distribution: str = "normal",
) -> float:
    """Exact first-order ``P(tool-axis deviation ≤ angle_limit)`` at one station and pose.

    Parameters
    ----------
    machine, grades
        The machine and a scheme name or component → grade mapping.
    station, pose
        Where; a pose maps variable names to model units (mm, degrees).
    angle_limit
        θ, rad.
    distribution
        ``"normal"``, or ``"uniform"`` (then the Gaussian with the same covariance).

    Returns
    -------
    float
    """
    theta = check_angle_limit(angle_limit)
    cov = tilt_covariance(machine, grades, station=station, pose=pose, distribution=distribution)
    return float(ball_probability(cov, theta))


def tilt_probabilities_on_poses(
    machine: Machine, grades: Grades, station: str | int | Station, poses: np.ndarray, angle_limit: float,
    distribution: str = "normal",
) -> np.ndarray:
    """Exact first-order P(deviation ≤ θ) at many internal-unit poses (N, n_var), vectorised."""
    theta = check_angle_limit(angle_limit)
    model = error_model(machine, station)
    tilt = model.tilt_jacobians(poses)
    cov = _sandwich(tilt, *parameter_covariance(machine, grades, model.parameters, distribution))
    return np.asarray(ball_probability(cov, theta), dtype=float).reshape(len(tilt))


def joint_bound(
    machine: Machine,
    grades: Grades,
    *,
    station: str | int | Station = 1,
    pose: Mapping[str, float],
    radius: float = DEFAULT_RADIUS,
    angle_limit: float,
    distribution: str = "normal",
) -> dict[str, float]:
    """``P_pos``, ``P_tilt`` and the Gaussian-correlation lower bound ``P_pos · P_tilt`` at one pose.

    Returns
    -------
    dict
        ``p_position``, ``p_tilt`` and ``p_joint_bound``.
    """
    from allocator.synthesis.exact import covariance

    radius = _check_radius(radius)
    cov = covariance(machine, grades, station=station, pose=pose, distribution=distribution)
    p_pos = float(ball_probability(cov, radius))
    p_tilt = tilt_probability(machine, grades, station=station, pose=pose, angle_limit=angle_limit,
                              distribution=distribution)
    return {"p_position": p_pos, "p_tilt": p_tilt, "p_joint_bound": p_pos * p_tilt}


# -- Monte Carlo on the nonlinear chain ------------------------------------------------

@dataclass
class JointEstimate:
    """Monte Carlo estimate of ``P(e_v ≤ r and deviation ≤ θ)`` at one station and pose.

    ``p_position`` and ``p_tilt`` are the marginal fractions of the same draws; ``ci`` is
    the Wilson interval of the joint fraction at ``confidence``.
    """

    p: float
    ci: tuple[float, float]
    confidence: float
    samples: int
    hits: int
    p_position: float
    p_tilt: float
    seed: int
    distribution: str
    station: str
    pose: dict[str, float]
    radius: float
    angle_limit: float
    elapsed_s: float = 0.0

    def to_dict(self) -> dict:
        return {
            "p": self.p, "ci": list(self.ci), "confidence": self.confidence, "samples": self.samples,
            "hits": self.hits, "p_position": self.p_position, "p_tilt": self.p_tilt, "seed": self.seed,
            "distribution": self.distribution, "station": self.station, "pose": self.pose,
            "radius": self.radius, "angle_limit": self.angle_limit, "elapsed_s": self.elapsed_s,
        }


def joint_monte_carlo(
    machine: Machine,
    grades: Grades,
    *,
    station: str | int | Station,
    pose: Mapping[str, float],
    radius: float = DEFAULT_RADIUS,
    angle_limit: float,
    samples: int = 200_000,
    seed: int = 0,
    distribution: str = "model",
    confidence: float = 0.95,
    chunk: int = 1 << 16,
) -> JointEstimate:
    """``P(e_v ≤ r and tool-axis deviation ≤ θ)`` by sampling the exact nonlinear chain.

    Draws come in chunks, each from its own child of ``SeedSequence(seed)``: the numbers
    depend on ``(seed, samples, chunk)`` only. Both errors are evaluated exactly for each
    draw (:meth:`ErrorModel.errors`, :meth:`ErrorModel.tool_axis_deviations`).

    Parameters
    ----------
    machine, grades, station, pose
        As for :func:`tilt_probability`.
    radius, angle_limit
        Limits on e_v (mm) and on the deviation (rad).
    samples, seed, distribution
        Number of draws, seed, and the shapes as in
        :func:`allocator.synthesis.montecarlo.simulate`: ``"model"`` (each component's
        shape from the model file, all normal unless it says otherwise), ``"normal"``
        (σ = t/6) or ``"uniform"`` over the band. With ``[[correlations]]`` in the model the
        draws are correlated as there (a Gaussian copula for shapes other than normal).
    confidence
        Level of the Wilson interval.
    chunk
        Draws per evaluation batch.
    """
    radius = _check_radius(radius)
    theta = check_angle_limit(angle_limit)
    check_seed(seed)
    check_samples(samples)
    start = time.perf_counter()
    assignment = resolve_grades(machine, grades)
    model = error_model(machine, station)
    # Correlated or shaped parameters are drawn as simulate draws them: standard normals
    # through a factor of the correlation matrix, then each parameter's σ and shape.
    from allocator.synthesis.montecarlo import transform_for

    shaped = transform_for(machine, assignment, model.parameters, distribution)
    sc = scales(machine, assignment, "normal" if distribution == "model" else distribution)
    scale = np.array([sc[p] for p in model.parameters])
    q = model.pose_vector(pose)
    total = int(samples)
    children = np.random.SeedSequence(int(seed)).spawn(-(-total // chunk))
    joint = pos = tilt = done = 0
    for child in children:
        m = min(chunk, total - done)
        gen = np.random.Generator(np.random.PCG64(child))
        if shaped is not None:
            d = shaped(gen.standard_normal((m, len(scale))))
        elif distribution != "uniform":
            d = gen.standard_normal((m, len(scale))) * scale
        else:
            d = gen.uniform(-1.0, 1.0, (m, len(scale))) * scale
        poses = np.broadcast_to(q, (m, len(q))).copy()  # a batch input needs one row per item
        ok_pos = np.linalg.norm(model.errors(poses, d), axis=1) <= radius
        ok_tilt = model.tool_axis_deviations(poses, d) <= theta
        pos += int(ok_pos.sum())
        tilt += int(ok_tilt.sum())
        joint += int((ok_pos & ok_tilt).sum())
        done += m
    lo, hi = wilson_interval(joint, total, confidence=confidence)
    return JointEstimate(
        joint / total, (float(lo), float(hi)), float(confidence), total, joint, pos / total, tilt / total,
        int(seed), distribution, model.station.name, {k: float(v) for k, v in pose.items()}, radius, theta,
        time.perf_counter() - start,
    )


# -- the worst pose of the joint bound ------------------------------------------------

@dataclass
class JointCriticalPose(CriticalPose):
    """The station and pose where the joint bound ``P_pos · P_tilt`` is smallest.

    ``probability`` keeps its meaning, ``P(e_v ≤ r)`` at that pose; ``joint_bound`` is the
    value the search minimised.
    """

    angle_limit: float = float("nan")
    p_tilt: float = float("nan")
    joint_bound: float = float("nan")

    def to_dict(self) -> dict:
        out = super().to_dict()
        out.update({"angle_limit": self.angle_limit, "p_tilt": self.p_tilt, "joint_bound": self.joint_bound})
        return out


def joint_critical_pose(
    machine: Machine,
    grades: Grades,
    *,
    radius: float = DEFAULT_RADIUS,
    angle_limit: float,
    stations: Sequence[str | int | Station] | None = None,
    grid: Any = None,
    refine: int = 3,
    seed: int = 0,
) -> JointCriticalPose:
    """Minimise the joint bound ``P(e_v ≤ r) · P(deviation ≤ θ)`` over stations × the variable box.

    The starting design is that of :func:`allocator.synthesis.critical_pose` (``grid`` and
    ``seed`` as there); the best ``refine`` points of each station are refined by bounded
    L-BFGS-B on the product.
    """
    radius = _check_radius(radius)
    theta = check_angle_limit(angle_limit)
    assignment = resolve_grades(machine, grades)
    poses, _ = _grid(machine, grid, seed=seed)
    bounds = machine.bounds_internal()
    scale = np.maximum(bounds[:, 1] - bounds[:, 0], 1e-9)
    chosen = [machine.station(s) for s in (stations if stations is not None else machine.stations)]
    best: tuple[float, str, np.ndarray, float, float] | None = None
    per_station: dict[str, dict] = {}
    for st in chosen:
        model = error_model(machine, st)
        var, corr = parameter_covariance(machine, assignment, model.parameters, "normal")

        def parts(q: np.ndarray) -> tuple[float, float]:
            q = np.clip(q, bounds[:, 0], bounds[:, 1])
            jac, tilt = model.jacobian(q), model.tilt_jacobian(q)
            return (float(ball_probability(_sandwich(jac, var, corr), radius)),
                    float(ball_probability(_sandwich(tilt, var, corr), theta)))

        p_pos = probabilities_on_poses(machine, assignment, st, poses, radius)
        p_tilt = tilt_probabilities_on_poses(machine, assignment, st, poses, theta)
        values = p_pos * p_tilt
        order = np.argsort(values)[:refine]
        i0 = order[0]
        st_best = (float(values[i0]), poses[i0], float(p_pos[i0]), float(p_tilt[i0]))
        for i in order:
            res = minimize(
                lambda u: float(np.prod(parts(bounds[:, 0] + u * scale))), (poses[i] - bounds[:, 0]) / scale,
                method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(scale), options={"maxiter": 60},
            )
            q = bounds[:, 0] + np.clip(res.x, 0, 1) * scale
            a, b = parts(q)
            if a * b < st_best[0]:
                st_best = (a * b, q, a, b)
        per_station[st.name] = {"pose": machine.pose_mapping(st_best[1]), "probability": st_best[2],
                                "p_tilt": st_best[3], "joint_bound": st_best[0]}
        if best is None or st_best[0] < best[0]:
            best = (st_best[0], st.name, st_best[1], st_best[2], st_best[3])
    if best is None:
        raise AllocatorError("stations: found an empty selection; allowed: at least one station")
    return JointCriticalPose(best[1], machine.pose_mapping(best[2]), best[3], radius, assignment, per_station,
                             angle_limit=theta, p_tilt=best[4], joint_bound=best[0])
