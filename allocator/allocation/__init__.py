"""Least-cost precision-grade allocation.

- ``AllocationProblem``: the abstract problem (grades, variances, costs, Jacobians).
- ``solve``: exact MILP master + probability-oracle cuts (HiGHS, SCIPY fallback).
- ``brute_force``: enumeration, the oracle for small instances.
- ``TangentCuts``: valid linear rows from the concavity of ``log P`` in the
  log-variances, for one's own master problems.
- ``relax``: convex continuous relaxation (LMI, Clarabel): a lower bound and a
  continuous design.
- ``pareto_front`` / ``best_probability_within_budget``: cost against target.
- Cost–tolerance models: ``CostTable``, ``ReciprocalPower``, ``Reciprocal``,
  ``Spotts``, ``Exponential``, ``cost_model_from_dict``.
"""

import importlib

# Names load with their module on first use: the model loader needs only the cost models,
# and `allocator check` should not pay for the searches, the relaxation and cvxpy.
_WHERE = {
    "all_optima": "bruteforce", "brute_force": "bruteforce",
    "CostModel": "costs", "CostTable": "costs", "Exponential": "costs", "Reciprocal": "costs",
    "ReciprocalPower": "costs", "Spotts": "costs", "cost_model_from_dict": "costs",
    "solve": "exact",
    "BudgetResult": "pareto", "ParetoPoint": "pareto", "best_probability_within_budget": "pareto",
    "pareto_front": "pareto",
    "AllocationProblem": "problem",
    "RelaxationResult": "relaxation", "relax": "relaxation",
    "AllocationResult": "result",
    "TangentCuts": "tangent",
}


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))


__all__ = [
    "AllocationProblem",
    "AllocationResult",
    "solve",
    "brute_force",
    "all_optima",
    "relax",
    "RelaxationResult",
    "pareto_front",
    "best_probability_within_budget",
    "ParetoPoint",
    "BudgetResult",
    "CostModel",
    "CostTable",
    "ReciprocalPower",
    "Reciprocal",
    "Spotts",
    "Exponential",
    "cost_model_from_dict",
    "TangentCuts",
]
