"""A structure-preserving integrator: the discrete-gradient scheme for the port-Hamiltonian
closed loop (``method = "discrete-gradient"``, numpy engine).

The translational closed loop is port-Hamiltonian in ``(r, p = M rdot)`` with
``W = sum_i m_i |rdot_i|^2 / 2 + U(r)``, ``U(r) = sum_k H_k(z_k(r) - z*_k)`` (paper eq. W):

    r' = M^-1 p,    p' = -grad U(r) - F(r)^T B F(r) M^-1 p + nu,

(the CbI law ``u = -F^T (f_r + B F rdot)`` plus the external law ``nu``). One step of length h
from ``y = (r, v)`` to ``y+ = (r+, v+)``, with midpoint values ``rbar, vbar, tbar``, is

    (r+ - r) / h = vbar,
    M (v+ - v) / h = u_r(tbar, rbar, vbar) - c (r+ - r),
    c = (U(r+) - U(r) - grad U(rbar) . (r+ - r)) / |r+ - r|^2,

where ``u_r`` is the closed loop's whole translational effort (formation law + external law)
evaluated at the midpoint through :meth:`ClosedLoop.rhs`, the one vector field of formatrix.
The pair ``(vbar, grad U(rbar) + c (r+ - r))`` is a discrete gradient of W in Gonzalez's sense
(kinetic part exact for a quadratic energy; potential part Gonzalez's midpoint correction), so

    W(y+) - W(y) = -h (F vbar)^T B (F vbar) + h vbar . nu(tbar, rbar, vbar)

holds exactly, up to the tolerance of the implicit solve: the energy change over each step
equals the discrete dissipation and supply. Every other block of the state (headings and
their rates of omni bases, whose orientation PD is not part of W) follows the implicit
midpoint rule, which the scheme reduces to. The scheme is symmetric, of order 2.

The implicit equation is solved by simplified Newton iterations (Jacobian of the vector field
by forward differences, refreshed when the iteration slows), to ``|delta| <= 1e-14 |y|``. Step
sizes adapt: the local error is estimated by the difference with Heun's explicit trapezoid
(also order 2, local error O(h^3)) in the ``rtol``/``atol`` norm. The energy residual of every
step is recorded (``energy_residual_max`` in the run's solver statistics, in J).

Scope: the static formation law (the dynamic law's spring energy lives in zt, not r: not
covered; an error says so). scipy provides the ``OdeSolver`` interface and the cubic Hermite
dense output; the scheme itself exists in no maintained library for this system, hence here.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from scipy.integrate import OdeSolver
from scipy.interpolate import CubicHermiteSpline

from ..exceptions import FormatrixValueError

__all__ = ["DiscreteGradient"]

_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 4.0
_NEWTON_MAX = 12


class DiscreteGradient(OdeSolver):
    """The discrete-gradient scheme as a scipy ``OdeSolver`` (step by step, dense output).

    Parameters
    ----------
    fun : callable ``fun(t, y)``
        The closed loop's right-hand side (counted and checked by the engine).
    t0, y0, t_bound : the start, the initial state and the end of the run.
    closed_loop : ClosedLoop
        Its laws give ``u_r``, ``U`` and ``grad U``; the static formation law is required.
    rtol, atol : float
        Tolerances of the step-size control.
    max_step : float [s]
        Largest step (default inf).
    first_step : float [s], optional
        Default: from the vector field's size (as scipy's explicit methods choose it).
    """

    def __init__(self, fun, t0, y0, t_bound, *, closed_loop, rtol=1e-8, atol=1e-10, max_step=np.inf,
                 first_step=None, **extraneous):
        if extraneous:
            raise FormatrixValueError(f"the discrete-gradient method takes no options {sorted(extraneous)}")
        if not closed_loop.plant.holonomic:
            raise FormatrixValueError("`method = \"discrete-gradient\"` integrates the holonomic robots' (r, v) "
                                      "form; a differential drive's state holds speeds and headings (use DOP853)")
        if closed_loop.formation.dynamic:
            raise FormatrixValueError("`method = \"discrete-gradient\"` covers the static formation law; the dynamic "
                                      "law keeps its spring energy in the controller state zt (use DOP853)")
        super().__init__(fun, t0, y0, t_bound, vectorized=False)
        self.cl = closed_loop
        self.rtol, self.atol, self.max_step = float(rtol), float(atol), float(max_step)
        lay = closed_loop.layout
        self._k = lay.n * lay.d
        self._m = np.repeat(np.asarray(closed_loop.masses, dtype=float), lay.d)   # (n d,) per coordinate
        self.f = self.fun(self.t, self.y)
        self.h = self._first_step() if first_step is None else float(first_step)
        self._jac = None
        self._lu = None
        self._lu_h = None
        self.njev = self.nlu = 0
        self.energy_residual_max = 0.0
        self.energy_residuals = []
        self._W = self._energy(self.y)

    # ------------------------------------------------------------------ the model's pieces
    def _potential(self, y):
        """``(U(r), grad U(r))``: spring energy [J] and its gradient ``F^T f_r`` [N], from the laws."""
        lay = self.cl.layout
        r, v = lay.unpack(y)[:2]
        fo = self.cl.formation.evaluate(r, np.zeros_like(v))
        U = float(np.sum(self.cl.formation.coupling.energy(fo["zt"])))
        return U, -np.asarray(fo["u"]).ravel()

    def _energy(self, y):
        v = y[self._k:2 * self._k]
        return 0.5 * float(np.sum(self._m * v * v)) + self._potential(y)[0]

    def _power(self, t, y):
        """Dissipated and supplied power [W] at a state: ``zdot^T B zdot`` and ``v . nu``."""
        d = self.cl.diagnostics(t, y)
        return d["power_dissipated"], d["power_supplied"]

    def _first_step(self):
        scale = self.atol + self.rtol * np.abs(self.y)
        d0 = np.sqrt(np.mean((self.y / scale) ** 2))
        d1 = np.sqrt(np.mean((self.f / scale) ** 2))
        h = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        return float(min(max(h, 1e-8), self.max_step, abs(self.t_bound - self.t)))

    def _jacobian(self, t, y):
        """Forward differences of the vector field at (t, y)."""
        f0 = self.fun(t, y)
        J = np.empty((y.size, y.size))
        for j in range(y.size):
            dy = np.sqrt(np.finfo(float).eps) * max(1.0, abs(y[j]))
            yj = y.copy()
            yj[j] += dy
            J[:, j] = (self.fun(t, yj) - f0) / dy
        self.njev += 1
        return J

    def _increment(self, t, h, y, y1, U0):
        """``h Phi(y, y1)``: the discrete-gradient step's right-hand side (U0 = U(r) [J])."""
        k = self._k
        ybar = 0.5 * (y + y1)
        inc = h * self.fun(t + 0.5 * h, ybar)
        dr = y1[:k] - y[:k]
        dr2 = float(dr @ dr)
        if dr2 > 0.0:
            U1, _ = self._potential(y1)
            _, gbar = self._potential(ybar)
            c = (U1 - U0 - float(gbar @ dr)) / dr2
            inc[k:2 * k] -= h * c * dr / self._m
        return inc

    def _solve(self, t, h, y, guess):
        """Simplified Newton on ``y1 = y + h Phi(y, y1)``; (y1, converged)."""
        if self._lu is None or self._lu_h != h:
            if self._jac is None:
                self._jac = self._jacobian(t, y)
            self._lu = sla.lu_factor(np.eye(y.size) - 0.5 * h * self._jac)
            self._lu_h = h
            self.nlu += 1
        y1 = guess.copy()
        prev = np.inf
        U0 = self._potential(y)[0]
        for _ in range(_NEWTON_MAX):
            res = y1 - y - self._increment(t, h, y, y1, U0)
            delta = sla.lu_solve(self._lu, -res)
            y1 = y1 + delta
            size = float(np.max(np.abs(delta)))
            if size <= 1e-14 * (1.0 + float(np.max(np.abs(y1)))):
                return y1, True
            if size > 0.5 * prev:       # slow: the Jacobian is stale
                break
            prev = size
        return y1, False

    # ------------------------------------------------------------------ OdeSolver interface
    def _step_impl(self):
        t, y, f = self.t, self.y, self.f
        direction = self.direction
        h = min(self.h, self.max_step, abs(self.t_bound - t))
        refreshed = False
        while True:
            if h < 10 * abs(np.nextafter(t, direction * np.inf) - t):
                return False, self.TOO_SMALL_STEP
            # Heun's explicit trapezoid: the predictor and the error estimate
            ye = y + h * f
            yh = y + 0.5 * h * (f + self.fun(t + h, ye))
            y1, ok = self._solve(t, h, y, yh)
            if not ok:
                if not refreshed:
                    self._jac, self._lu = None, None
                    refreshed = True
                    continue
                h *= 0.5
                self._lu = None
                continue
            scale = self.atol + self.rtol * np.maximum(np.abs(y), np.abs(y1))
            err = float(np.sqrt(np.mean(((y1 - yh) / scale) ** 2)))
            if err <= 1.0:
                break
            h *= max(_MIN_FACTOR, _SAFETY * err ** (-1.0 / 3.0))
        t_new = t + direction * h
        # the energy balance over the step: W+ - W = h (-dissipated + supplied) at the midpoint
        W1 = self._energy(y1)
        diss, supp = self._power(t + 0.5 * h, 0.5 * (y + y1))
        resid = (W1 - self._W) - h * (supp - diss)
        self.energy_residuals.append(resid)
        self.energy_residual_max = max(self.energy_residual_max, abs(resid))
        self._W = W1
        self.h_used = h
        self.y_old, self.f_old = y, f
        self.t, self.y = t_new, y1
        self.f = self.fun(t_new, y1)
        factor = _MAX_FACTOR if err == 0 else min(_MAX_FACTOR, _SAFETY * err ** (-1.0 / 3.0))
        self.h = h * max(1.0, factor) if factor >= 1.0 else h * factor
        if abs(self.h - h) > 0.2 * h:
            self._lu = None
        return True, None

    def _dense_output_impl(self):
        ts = np.array([self.t_old, self.t])
        return CubicHermiteSpline(ts, np.stack([self.y_old, self.y]), np.stack([self.f_old, self.f]), axis=0)
