"""Analysis of an error model over the workspace, before any tolerance scheme is chosen.

* :mod:`allocator.analysis.workspace` — sweeps, error maps, station comparison, max-error pose.
* :mod:`allocator.analysis.sensitivity` — Eq. (6) workspace-averaged sensitivities and
  variance contributions.
* :mod:`allocator.analysis.orientation` — orientation error of the tool frame along one
  variable (the paper's Fig. 3(b)).
"""
