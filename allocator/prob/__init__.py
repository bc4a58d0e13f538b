"""Probability that a Gaussian volumetric error stays inside a ball, with bounds and intervals.

* :func:`quadratic_form_cdf` — exact CDF of ``Σ w_i Z_i²`` (positive weights).
* :func:`ball_probability` — ``P(‖e‖ ≤ r)`` for ``e ~ N(0, Σ)``, single or batched,
  and :func:`ball_probability_gradient`, its gradient in ``Σ``.
* :func:`sufficient_variance_bound`, :func:`necessary_variance_bound` — the linear
  variance conditions the optimiser uses as cuts.
* :class:`BallScreen` — certain answers to ``P(‖e‖ ≤ r) ≥ level`` without the
  contour integral, for searches that ask it many times.
* :func:`wilson_interval` — binomial interval for Monte Carlo estimates.
"""

from allocator.prob.bounds import necessary_variance_bound, sufficient_variance_bound
from allocator.prob.gchisq import ball_probability, ball_probability_gradient, quadratic_form_cdf
from allocator.prob.intervals import wilson_interval
from allocator.prob.screen import BallScreen

__all__ = [
    "BallScreen",
    "ball_probability",
    "ball_probability_gradient",
    "necessary_variance_bound",
    "quadratic_form_cdf",
    "sufficient_variance_bound",
    "wilson_interval",
]
