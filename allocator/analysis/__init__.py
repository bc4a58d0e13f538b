"""Analysis of an error model over the workspace, before any tolerance scheme is chosen.

* :mod:`allocator.analysis.workspace` — sweeps, error maps, station comparison, max-error pose.
* :mod:`allocator.analysis.sensitivity` — Eq. (6) workspace-averaged sensitivities and
  variance contributions.
"""
