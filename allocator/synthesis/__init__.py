"""Accuracy synthesis: the probability that the error stays within a limit for a scheme.

* :mod:`allocator.synthesis.exact` — exact first-order probability, covariance, critical pose.
* :mod:`allocator.synthesis.montecarlo` — Monte Carlo on the nonlinear chain.
* :mod:`allocator.synthesis.certificate` — a branch-and-bound proof of P ≥ target over the
  whole continuous workspace (:func:`allocator.certify`).
* :mod:`allocator.synthesis.orientation` — P(tool-axis deviation ≤ θ), the joint probability
  with e_v by Monte Carlo, its Gaussian-correlation lower bound and the pose minimising it.

The names of :mod:`allocator.synthesis.exact` are re-exported here, so
``allocator.synthesis.probability(...)`` and ``allocator.synthesis.critical_pose(...)`` work.
"""

from allocator.synthesis.exact import (
    DEFAULT_RADIUS,
    CriticalPose,
    covariance,
    critical_pose,
    probabilities_on_poses,
    probability,
)

__all__ = [
    "DEFAULT_RADIUS", "CriticalPose", "covariance", "critical_pose", "probabilities_on_poses",
    "probability",
]
