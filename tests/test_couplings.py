"""ECB springs: the paper's barrier Hamiltonian (Section IX) and a quadratic spring."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import formatrix as fx
from formatrix.exceptions import FormatrixTypeError, FormatrixValueError

from strategies import SETTINGS

z_stars = st.floats(0.1, 5.0)
strengths = st.floats(0.1, 100.0)
#: zt / z*: from just above the collision (z = 0.05 z*) to ten rest lengths of traction
fractions = st.one_of(st.just(0.0), st.floats(-0.95, 10.0))


def paper_barrier(zt, zs, mu):
    """The paper's H_ck, transcribed literally (Section IX), scalar."""
    if zt < 0:
        return (zt + zs**3 / (2 * (zt + zs) ** 2) - zs / 2) * mu
    return 3 / (2 * zs) * mu * zt**2


def springs(zs, strength):
    return [fx.BarrierSpring(z_star=zs, mu=strength), fx.QuadraticSpring(z_star=zs, k=strength)]


def central(fun, x, h):
    return (fun(x + h) - fun(x - h)) / (2 * h)


# --- the barrier spring ---------------------------------------------------------------------

@SETTINGS
@given(z_stars, strengths, fractions)
def test_barrier_matches_the_paper_formula(zs, mu, frac):
    zt = frac * zs
    s = fx.BarrierSpring(z_star=zs, mu=mu)
    assert float(s.energy(np.array([zt]))[0]) == pytest.approx(paper_barrier(zt, zs, mu), rel=1e-12, abs=1e-12 * mu)


@SETTINGS
@given(z_stars, strengths)
def test_barrier_is_c1_and_c2_at_zero(zs, mu):
    """One-sided derivatives of H and of f_r agree at zt = 0 (the paper: 'continuous derivative')."""
    s = fx.BarrierSpring(z_star=zs, mu=mu)
    H = lambda x: float(s.energy(np.array([x]))[0])  # noqa: E731
    f = lambda x: float(s.force(np.array([x]))[0])  # noqa: E731
    h = 1e-7 * zs
    assert H(0.0) == 0.0 and f(0.0) == 0.0
    # dH/dzt from the left and from the right, both 0 (to O(h))
    left, right = (H(0.0) - H(-h)) / h, (H(h) - H(0.0)) / h
    assert left == pytest.approx(0.0, abs=1e-5 * mu) and right == pytest.approx(0.0, abs=1e-5 * mu)
    # d f/dzt from both sides, both 3 mu / z*
    k = 3 * mu / zs
    assert (f(0.0) - f(-h)) / h == pytest.approx(k, rel=1e-5)
    assert (f(h) - f(0.0)) / h == pytest.approx(k, rel=1e-5)
    # the analytic left limits of the compression branch meet the traction branch
    eps = 1e-9 * zs
    assert f(-eps) == pytest.approx(0.0, abs=1e-6 * mu)
    assert float(s.stiffness(np.array([-eps]))[0]) == pytest.approx(k, rel=1e-6)
    assert float(s.stiffness(np.array([0.0]))[0]) == pytest.approx(k, rel=1e-12)
    assert float(s.stiffness(np.array([eps]))[0]) == pytest.approx(k, rel=1e-12)


@SETTINGS
@given(z_stars, strengths)
def test_barrier_force_tends_to_minus_infinity_as_the_distance_tends_to_zero(zs, mu):
    s = fx.BarrierSpring(z_star=zs, mu=mu)
    z = zs * np.logspace(-1, -8, 8)  # distances decreasing to 0
    f = s.force(z - zs)
    assert np.all(np.diff(f) < 0)
    assert f[-1] < -1e20 * mu
    # at and beyond the collision the spring is infinitely compressed
    with np.errstate(all="raise"):
        assert s.force(np.array([-zs]))[0] == -np.inf
        assert s.energy(np.array([-zs]))[0] == np.inf
        assert s.stiffness(np.array([-zs]))[0] == np.inf
        assert s.force(np.array([-2 * zs]))[0] == -np.inf
    # the energy barrier grows without bound too
    assert s.energy(z - zs)[-1] > 1e10 * mu * zs


@SETTINGS
@given(z_stars, strengths, st.floats(1e-12, 1e-3))
def test_barrier_has_no_cancellation_near_the_rest_length(zs, mu, frac):
    """For small compression H ~ 3 mu zt^2 / (2 z*) and f ~ 3 mu zt / z*, to full relative precision.

    (A literal transcription of the paper's formula loses every digit here and can even give H < 0.)
    """
    s = fx.BarrierSpring(z_star=zs, mu=mu)
    zt = -frac * zs
    H = float(s.energy(np.array([zt]))[0])
    f = float(s.force(np.array([zt]))[0])
    # series in x = zt / z*: H = (3 mu zt^2 / (2 z*)) (1 - 4x/3 + 5x^2/3 ...), f = (3 mu zt / z*) (1 - 2x + 10x^2/3 ...)
    assert H > 0.0
    assert H == pytest.approx(1.5 * mu * zt**2 / zs * (1 - 4 * zt / (3 * zs)), rel=2 * frac**2 + 1e-12)
    assert f == pytest.approx(3 * mu * zt / zs * (1 - 2 * zt / zs), rel=4 * frac**2 + 1e-12)


def test_barrier_docstring_values():
    s = fx.BarrierSpring(z_star=1.5, mu=10.0)
    np.testing.assert_allclose(s.force(np.array([0.0, -1.0, 0.5])), [0.0, -260.0, 10.0])
    np.testing.assert_allclose(s.energy(np.array([0.0, 0.5])), [0.0, 2.5])


# --- properties shared by both springs ------------------------------------------------------

@SETTINGS
@given(z_stars, strengths, fractions)
def test_energy_is_nonnegative_with_minimum_zero_at_the_rest_length(zs, strength, frac):
    zt = frac * zs
    for s in springs(zs, strength):
        H = float(s.energy(np.array([zt]))[0])
        assert H >= 0.0
        assert float(s.energy(np.array([0.0]))[0]) == 0.0
        if abs(zt) > 1e-150:  # below, zt^2 underflows
            assert H > 0.0
            # the sign of the force: attraction in traction, repulsion in compression
            assert np.sign(s.force(np.array([zt]))[0]) == np.sign(zt)
        assert float(s.stiffness(np.array([zt]))[0]) > 0.0  # strictly convex


@SETTINGS
@given(z_stars, strengths, fractions)
def test_force_is_the_derivative_of_the_energy(zs, strength, frac):
    """f_r = dH/dzt (central differences)."""
    zt = frac * zs
    h = 1e-5 * (zt + zs)  # small beside the distance to the collision
    for s in springs(zs, strength):
        H = lambda x: s.energy(np.array([x]))[0]  # noqa: E731
        f = float(s.force(np.array([zt]))[0])
        assert central(H, zt, h) == pytest.approx(f, rel=1e-6, abs=1e-7 * strength)


@SETTINGS
@given(z_stars, strengths, fractions)
def test_stiffness_is_the_derivative_of_the_force(zs, strength, frac):
    zt = frac * zs
    # f_r is C1 but its second derivative jumps at zt = 0, where the central difference is
    # only first-order accurate: a small step and a tolerance that allows O(h) there
    h = 1e-6 * (zt + zs)
    for s in springs(zs, strength):
        f = lambda x: s.force(np.array([x]))[0]  # noqa: E731
        k = float(s.stiffness(np.array([zt]))[0])
        assert central(f, zt, h) == pytest.approx(k, rel=1e-5)


@SETTINGS
@given(z_stars, strengths, st.floats(-0.95, 5.0), st.floats(-0.95, 5.0))
def test_force_is_monotone(zs, strength, a, b):
    lo, hi = sorted((a * zs, b * zs))
    for s in springs(zs, strength):
        assert s.force(np.array([lo]))[0] <= s.force(np.array([hi]))[0]


def test_quadratic_spring_is_k_zt_squared_over_two():
    s = fx.QuadraticSpring(z_star=1.0, k=4.0)
    zt = np.array([-0.5, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(s.energy(zt), 2.0 * zt**2)
    np.testing.assert_allclose(s.force(zt), 4.0 * zt)
    np.testing.assert_allclose(s.stiffness(zt), 4.0)


# --- per-edge parameters --------------------------------------------------------------------

@SETTINGS
@given(st.integers(1, 8), st.integers(0, 2**32 - 1))
def test_per_edge_parameters_broadcast(m, seed):
    rng = np.random.default_rng(seed)
    zs = rng.uniform(0.5, 2.0, size=m)
    mu = rng.uniform(1.0, 20.0, size=m)
    zt = zs * rng.uniform(-0.9, 2.0, size=m)
    for cls, strength in ((fx.BarrierSpring, "mu"), (fx.QuadraticSpring, "k")):
        vec = cls(z_star=zs, **{strength: mu})
        assert vec.m == m
        for name in ("energy", "force", "stiffness"):
            got = getattr(vec, name)(zt)
            assert got.shape == (m,)
            one_by_one = [float(getattr(cls(z_star=zs[k], **{strength: mu[k]}), name)(np.array([zt[k]]))[0]) for k in range(m)]
            np.testing.assert_allclose(got, one_by_one, rtol=1e-13)
        assert vec.total_energy(zt) == pytest.approx(float(np.sum(vec.energy(zt))))
        # a scalar parameter is broadcast to every edge
        mixed = cls(z_star=zs, **{strength: 7.0})
        assert mixed.m == m
        np.testing.assert_allclose(getattr(mixed, strength), np.full(m, 7.0))
        np.testing.assert_allclose(mixed.z_star, zs)


def test_m_keyword_and_params():
    s = fx.BarrierSpring(z_star=1.5, mu=10.0, m=4)
    assert s.m == 4
    assert s.params() == {"type": "barrier", "z_star": [1.5] * 4, "mu": [10.0] * 4}
    q = fx.QuadraticSpring(z_star=[1.0, 2.0], k=3.0)
    assert q.params() == {"type": "quadratic", "z_star": [1.0, 2.0], "k": [3.0, 3.0]}
    assert repr(s) == "BarrierSpring(m=4)"


def test_mismatched_parameter_lengths_name_the_parameter():
    with pytest.raises(FormatrixValueError, match="`mu` must be a scalar or have shape \\(3,\\)"):
        fx.BarrierSpring(z_star=[1.0, 2.0, 3.0], mu=[1.0, 2.0])
    with pytest.raises(FormatrixValueError, match="`z_star`"):
        fx.QuadraticSpring(z_star=[1.0, 2.0], k=[1.0, 2.0, 3.0])


@pytest.mark.parametrize("cls,second", [(fx.BarrierSpring, "mu"), (fx.QuadraticSpring, "k")])
@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf, [1.0, 0.0], [1.0, np.nan]])
def test_bad_parameters_raise_naming_the_parameter(cls, second, bad):
    with pytest.raises(FormatrixValueError, match="`z_star`"):
        cls(z_star=bad, **{second: 1.0 if np.ndim(bad) == 0 else [1.0, 1.0]})
    with pytest.raises(FormatrixValueError, match=f"`{second}`"):
        cls(z_star=1.0 if np.ndim(bad) == 0 else [1.0, 1.0], **{second: bad})


def test_bad_parameter_types():
    with pytest.raises(FormatrixTypeError, match="`mu`"):
        fx.BarrierSpring(z_star=1.0, mu="ten")


def test_coupling_is_abstract():
    with pytest.raises(TypeError):
        fx.Coupling()


def test_composite_coupling_rejects_an_edge_listed_twice_in_one_part():
    def spring():
        return fx.BarrierSpring(z_star=1.0, mu=10.0, m=2)
    with pytest.raises(FormatrixValueError, match="part 0 lists edge 1 twice"):
        fx.CompositeCoupling(m=3, parts=[([1, 1], spring()), ([0, 2], spring())])
    with pytest.raises(FormatrixValueError, match="edge 1 is given two Hamiltonians"):
        fx.CompositeCoupling(m=3, parts=[([0, 1], spring()), ([1, 2], spring())])
