"""References give value, first and second derivatives exactly; splines are C2 and at rest at the ends."""

import numpy as np
import pytest

import formatrix as fx

REFS = [fx.PaperPath(), fx.WaypointSpline(times=[0, 4, 10], points=[[0, 0], [2, 1], [5, 5]]),
        fx.StackedReference(parts=(fx.PaperPath(duration=30.0), fx.ConstantReference(value=[0.3])))]


@pytest.mark.parametrize("ref", REFS, ids=["paper", "spline", "stacked"])
def test_derivatives_are_exact(ref):
    t = np.linspace(-2, 60, 501)
    h = 1e-5
    v, dv, ddv = ref(t)
    np.testing.assert_allclose(dv, (ref(t + h)[0] - ref(t - h)[0]) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(ddv, (ref(t + h)[1] - ref(t - h)[1]) / (2 * h), atol=1e-6)


@pytest.mark.parametrize("ref", REFS, ids=["paper", "spline", "stacked"])
def test_c2_everywhere(ref):
    t = np.linspace(-2, 60, 20001)
    for k in range(3):
        jumps = np.abs(np.diff(ref(t)[k], axis=0)).max()
        assert jumps < 0.05


def test_spline_at_rest_at_the_ends_and_interpolates():
    ref = fx.WaypointSpline(times=[0, 4, 10], points=[[0, 0], [2, 1], [5, 5]])
    for t in (0.0, 10.0):
        _, v, a = ref(t)
        assert np.all(v == 0) and np.abs(a).max() < 1e-12
    np.testing.assert_allclose(ref(np.array([0.0, 4.0, 10.0]))[0], [[0, 0], [2, 1], [5, 5]], atol=1e-12)


def test_bad_waypoints():
    with pytest.raises(fx.FormatrixValueError, match="strictly increasing"):
        fx.WaypointSpline(times=[0, 0], points=[[0, 0], [1, 1]])
    with pytest.raises(fx.FormatrixValueError, match="one row per time"):
        fx.WaypointSpline(times=[0, 1, 2], points=[[0, 0], [1, 1]])


def test_waypoint_spline_in_jax_is_numpys_piece_by_piece():
    # JAX evaluates a short spline piece by piece (no searchsorted / take: the batch-last engine keeps
    # every primitive); at the knots, between them and beyond the ends it is the numpy spline
    jax = pytest.importorskip("jax")
    from formatrix.engines import jax_engine  # noqa: F401  (float64)

    ref = fx.WaypointSpline(times=[0.0, 15.0, 30.0, 40.0],
                            points=[[-4.0, 2.0, 2.5], [0.0, 4.0, 4.0], [4.0, 0.0, 5.0], [5.0, -2.0, 4.0]])
    t = np.concatenate([np.linspace(-2.0, 42.0, 221), ref.times])
    for a, b in zip(ref.evaluate(t), jax.jit(ref.evaluate)(jax.numpy.asarray(t))):
        np.testing.assert_allclose(np.asarray(b), a, rtol=1e-13, atol=1e-13 * np.abs(a).max())
