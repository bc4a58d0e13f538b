"""Correlated error parameters: the ``[[correlations]]`` section of a model file.

A group names parameters (names or shell-style patterns) or components (all the
parameters they govern) and one coefficient ``ρ`` in [−1, 1]: every pair of distinct
parameters in the group has correlation ``ρ``. Pairs no group names are uncorrelated; a
pair may take its coefficient from one group only. The correlation matrix ``C`` of all
governed parameters must be positive semi-definite, which the loader checks per
connected cluster of groups.

The parameter covariance is then ``D C D`` with ``D = diag(σ)`` (σ of the grades, see
:mod:`allocator.model.tolerances`): correlations change how the errors combine, not how
large each one is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from ..errors import ModelError
from .validate import Reader

if TYPE_CHECKING:
    from .machine import Machine

PSD_TOLERANCE = 1e-10
"""Smallest eigenvalue accepted as zero (rounding of a singular but valid matrix)."""


@dataclass(frozen=True)
class Correlation:
    """One ``[[correlations]]`` group: every pair of distinct ``parameters`` has ``coefficient``."""

    parameters: tuple[str, ...]
    coefficient: float
    key: str
    """Dotted key of the group in the model file (``correlations[0]``), for messages."""
    description: str = ""


def parse_correlations(top: Reader, machine: "Machine") -> tuple[Correlation, ...]:
    """Read and validate the ``[[correlations]]`` array of tables of a model file.

    Parameters
    ----------
    top
        Reader of the whole model file.
    machine
        The machine built so far (joints and components known).

    Returns
    -------
    tuple of Correlation
        Empty when the section is absent.

    Raises
    ------
    ModelError
        Unknown keys, names or patterns that match no governed parameter, a coefficient
        outside [−1, 1], fewer than two parameters, a pair set by two groups, or a
        correlation matrix that is not positive semi-definite (naming the group(s) and the
        smallest eigenvalue).
    """
    if not top.has("correlations"):
        return ()
    governed = machine.governing_component
    groups: list[Correlation] = []
    pair_owner: dict[tuple[str, str], str] = {}
    for g in top.tables("correlations"):
        g.only(("parameters", "components", "coefficient", "description"))
        if g.has("parameters") == g.has("components"):
            raise ModelError(g.file, g.key, "both 'parameters' and 'components'" if g.has("parameters")
                             else "neither 'parameters' nor 'components'",
                             "exactly one of parameters = [names or patterns] or components = [names]")
        names: list[str] = []
        if g.has("parameters"):
            for pat in g.strings("parameters"):
                hits = [p for p in machine.match(pat) if p in governed]
                if not hits:
                    raise g.fail("parameters", pat, "a name or pattern matching at least one governed error parameter (e.g. 'o-a1.mot.e*')")
                names.extend(h for h in hits if h not in names)
        else:
            for cname in g.strings("components"):
                if cname not in machine.components:
                    raise g.fail("components", cname, "one of " + ", ".join(repr(c) for c in machine.components))
                names.extend(p for p in machine.components[cname].parameters if p not in names)
        rho = g.number("coefficient", low=-1.0, high=1.0, what="a correlation coefficient")
        if len(names) < 2:
            raise g.fail("parameters" if g.has("parameters") else "components", names, "a group of at least two distinct parameters")
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                pair = (a, b) if a < b else (b, a)
                if pair in pair_owner:
                    raise ModelError(g.file, g.key, f"the pair {pair[0]!r}, {pair[1]!r} also set by {pair_owner[pair]}",
                                     "each pair of parameters in at most one group")
                pair_owner[pair] = g.key
        own = Correlation(tuple(names), float(rho), g.key, g.string("description", ""))
        lam = float(np.linalg.eigvalsh(_group_matrix(own)).min())
        if lam < -PSD_TOLERANCE:
            raise g.fail("coefficient", rho, f"a coefficient that keeps the group's correlation matrix positive "
                         f"semi-definite (its smallest eigenvalue is {lam:.6g}; with {len(names)} parameters "
                         f"ρ >= {-1.0 / (len(names) - 1):.6g})")
        groups.append(own)
    out = tuple(groups)
    for cluster in clusters(out):
        params = tuple(dict.fromkeys(p for grp in cluster for p in grp.parameters))
        lam = float(np.linalg.eigvalsh(correlation_matrix(out, params)).min())
        if lam < -PSD_TOLERANCE:
            keys = ", ".join(grp.key for grp in cluster)
            raise ModelError(top.file, keys, f"smallest eigenvalue {lam:.6g} of their joint correlation matrix",
                             "groups whose coefficients together give a positive semi-definite correlation matrix")
    return out


def _group_matrix(group: Correlation) -> np.ndarray:
    n = len(group.parameters)
    return np.full((n, n), group.coefficient) + (1.0 - group.coefficient) * np.eye(n)


def clusters(groups: Sequence[Correlation]) -> list[list[Correlation]]:
    """Groups joined by shared parameters (connected components), in file order."""
    out: list[list[Correlation]] = []
    for grp in groups:
        touching = [c for c in out if any(set(g.parameters) & set(grp.parameters) for g in c)]
        merged = [grp]
        for c in touching:
            out.remove(c)
            merged = c + merged
        out.append(merged)
    return out


def correlation_matrix(groups: Sequence[Correlation], parameters: Sequence[str]) -> np.ndarray:
    """Correlation matrix ``C`` of ``parameters`` (in that order) under the groups."""
    index = {p: i for i, p in enumerate(parameters)}
    c = np.eye(len(parameters))
    for grp in groups:
        cols = [index[p] for p in grp.parameters if p in index]
        for a in cols:
            for b in cols:
                if a != b:
                    c[a, b] = grp.coefficient
    return c


def machine_correlation(machine: "Machine", parameters: Sequence[str]) -> np.ndarray | None:
    """``C`` of ``parameters`` for a machine, or None when it is the identity.

    None keeps the uncorrelated code paths (and their numbers, bit for bit) wherever no
    non-zero coefficient touches the parameters: ρ = 0 is the independent model exactly.
    """
    groups = getattr(machine, "correlations", ())
    if not groups:
        return None
    c = correlation_matrix(groups, parameters)
    if np.array_equal(c, np.eye(len(parameters))):
        return None
    return c


def correlation_factor(machine: "Machine", parameters: Sequence[str]) -> np.ndarray | None:
    """``F`` with ``F Fᵀ = C`` for ``parameters`` (``V √Λ`` of the eigen-decomposition), or None when ``C = I``.

    With it correlated standard normals are ``F z``, ``z ~ N(0, I)``: the form the Monte
    Carlo draws, importance sampling and the workspace certificate take. The loader has
    checked ``C ⪰ 0``; eigenvalues within rounding of zero (``n ε λ_max``, either sign)
    are zero, so a singular C (ρ = 1) gives exactly zero columns rather than ~1e-8 ones.
    """
    c = machine_correlation(machine, parameters)
    if c is None:
        return None
    lam, vec = np.linalg.eigh(c)
    lam = np.where(lam <= len(lam) * np.finfo(float).eps * max(float(lam[-1]), 0.0), 0.0, lam)
    return vec * np.sqrt(lam)


def clusters_of(machine: "Machine", parameters: Sequence[str]) -> list[tuple[str, ...]]:
    """Sets of ``parameters`` joined by non-zero correlations (singletons left out)."""
    c = machine_correlation(machine, parameters)
    if c is None:
        return []
    n = len(parameters)
    label = list(range(n))

    def find(i: int) -> int:
        while label[i] != i:
            label[i] = label[label[i]]
            i = label[i]
        return i

    for a, b in zip(*np.nonzero(c)):
        if a != b:
            label[find(int(a))] = find(int(b))
    groups: dict[int, list[str]] = {}
    for i, p in enumerate(parameters):
        groups.setdefault(find(i), []).append(p)
    return [tuple(g) for g in groups.values() if len(g) > 1]


def to_dict(groups: Sequence[Correlation]) -> list[dict[str, Any]]:
    """JSON-ready groups (for reports)."""
    return [{"key": g.key, "parameters": list(g.parameters), "coefficient": g.coefficient} for g in groups]
