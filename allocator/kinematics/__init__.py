"""Kinematics: elementary transforms, the symbolic error model of a station, batch evaluation.

* :mod:`allocator.kinematics.transforms` — plain functions on numeric or CasADi arrays.
* :mod:`allocator.kinematics.errormodel` — :class:`ErrorModel`, e(q, δ) and J(q) of one station.
* :mod:`allocator.kinematics.evaluate` — compiled evaluation of CasADi functions on batches.
"""
