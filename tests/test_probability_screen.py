"""Screens of the ball probability: closed-form eigenvalues and certain pass / fail answers.

Oracles: LAPACK's eigenvalues; the exact probability (contour integral) for every
certain answer, on random covariances and on covariances placed a hair inside and
outside the level.
"""

from __future__ import annotations

import numpy as np
import pytest

from allocator.errors import AllocatorError
from allocator.prob import ball_probability
from allocator.prob.screen import BallScreen, eigenvalues_3x3

from .test_allocation_tangent import _spd


def test_closed_form_eigenvalues_match_lapack_also_when_repeated_or_zero() -> None:
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((6, 3, 3)))
    special = np.einsum("mij,mj,mkj->mik", q, np.array(
        [[1.0, 1.0, 1.0], [2.0, 2.0, 0.5], [2.0, 0.5, 0.5], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [3.0, 1e-9, 0.0]]), q)
    cov = np.concatenate([_spd(rng, 2000, 12.0), special, np.zeros((1, 3, 3)), np.diag([4.0, 1.0, 2.0])[None]])
    got = eigenvalues_3x3(cov)
    want = np.linalg.eigvalsh(cov)[:, ::-1]
    scale = np.maximum(want[:, :1], 1e-300)
    assert np.all(np.abs(got - want) <= 1e-7 * scale)
    # Largest first, to rounding (an isotropic matrix has three equal ones).
    assert np.all(got[:, 0] >= got[:, 1] - 1e-14 * scale[:, 0]) and np.all(got[:, 1] >= got[:, 2] - 1e-14 * scale[:, 0])


def test_closed_form_eigenvalues_hold_at_any_scale_and_for_tiny_off_diagonals() -> None:
    near = np.eye(3)[None].repeat(2, axis=0)
    near[0, 0, 1] = near[0, 1, 0] = 1e-120  # p³ of the unscaled matrix would underflow
    near[1, 1, 2] = near[1, 2, 1] = 1e-60
    assert np.allclose(eigenvalues_3x3(near), 1.0, rtol=1e-12, atol=0)
    base = _spd(np.random.default_rng(2), 300, 6.0)
    for scale in (1e-300, 1e-150, 1e-105, 1e105, 1e150, 1e300):
        got = eigenvalues_3x3(base * scale)
        want = np.linalg.eigvalsh(base * scale)[:, ::-1]
        assert np.all(np.abs(got - want) <= 1e-7 * want[:, :1])


def test_the_table_is_in_units_of_the_radius_and_bad_rows_are_left_undecided() -> None:
    unit, tiny = BallScreen(1.0, 0.8), BallScreen(1e-80, 0.8)
    assert np.allclose(unit.pass_at, tiny.pass_at, rtol=1e-12) and np.allclose(unit.fail_at, tiny.fail_at, rtol=1e-12)
    cov = _spd(np.random.default_rng(3), 2000, 6.0) * np.exp(np.random.default_rng(4).uniform(-6, 3, (2000, 1, 1)))
    passes, fails = tiny.decide(cov * 1e-160)
    assert np.array_equal((passes, fails), unit.decide(cov))
    bad = np.stack([np.full((3, 3), np.nan), np.diag([np.inf, 1.0, 1.0]), np.zeros((3, 3))])
    passes, fails = unit.decide(bad)
    assert passes.tolist() == [False, False, True] and not fails.any()  # zero covariance: P = 1


@pytest.mark.parametrize("radius, level", [(0.0, 0.5), (-1.0, 0.5), (float("nan"), 0.5), (1.0, 0.0), (1.0, 1.0),
                                           (1.0, float("nan"))])
def test_a_screen_refuses_bad_input_in_one_line(radius: float, level: float) -> None:
    with pytest.raises(AllocatorError, match="BallScreen: .* allowed: "):
        BallScreen(radius, level)


@pytest.mark.parametrize("level", [1e-6, 0.3, 0.667, 0.95, 0.999999])
def test_certain_answers_agree_with_the_exact_probability(level: float) -> None:
    rng = np.random.default_rng(int(level * 1e6))
    radius = 1.3
    # Scales that put the covariances on both sides of the level.
    cov = _spd(rng, 6000, 10.0) * np.exp(rng.uniform(-12.0, 12.0, size=(6000, 1, 1)))
    screen = BallScreen(radius, level)
    passes, fails = screen.decide(cov)
    p = ball_probability(cov, radius)
    assert not np.any(passes & (p < level))
    assert not np.any(fails & (p >= level))
    assert not np.any(passes & fails)
    # The screen is useful: it settles most rows (a broken table settles few or none).
    assert (passes | fails).mean() > 0.9
    assert passes.any() and fails.any()


def test_rows_a_hair_from_the_level_are_never_answered_wrongly() -> None:
    rng = np.random.default_rng(5)
    radius, level = 0.05, 0.667
    shape = _spd(rng, 400, 8.0)
    # Per shape, bisect the scale s at which P(s Σ) crosses the level, then step 1e-7 off.
    lo, hi = np.full(400, 1e-6), np.full(400, 1e2)
    for _ in range(80):
        mid = np.sqrt(lo * hi)
        ok = ball_probability(shape * mid[:, None, None], radius) >= level
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    inside = shape * (lo * (1 - 1e-7))[:, None, None]
    outside = shape * (hi * (1 + 1e-7))[:, None, None]
    screen = BallScreen(radius, level)
    p_in, f_in = screen.decide(inside)
    p_out, f_out = screen.decide(outside)
    assert not f_in.any() and not p_out.any()
    # Further off, the same shapes are settled.
    p_far, _ = screen.decide(shape * (lo * 0.5)[:, None, None])
    _, f_far = screen.decide(shape * (hi * 2.0)[:, None, None])
    assert p_far.all() and f_far.all()


def test_table_is_monotone_and_a_level_next_to_one_certifies_no_pass() -> None:
    screen = BallScreen(0.2, 0.8)
    for table in (screen.pass_at, screen.fail_at):
        assert np.all(np.diff(table, axis=0) <= 0) and np.all(np.diff(table, axis=1) <= 0)
    assert np.all(screen.pass_at < screen.fail_at)
    near_one = BallScreen(1.0, 1.0 - 1e-10)
    assert np.all(near_one.pass_at == 0.0)
    cov = _spd(np.random.default_rng(1), 500, 6.0) * 1e-3
    passes, fails = near_one.decide(cov)
    p = ball_probability(cov, 1.0)
    assert not passes.any() and not np.any(fails & (p >= 1.0 - 1e-10))
