"""Static path planning of ch. 5.5: the evasion path y^m = f_path(x^m) (5.57) in the m-frame,
relative yaw angle and lateral displacement (5.59)-(5.63), curvature now and over the horizon
(5.64)-(5.72).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evade.errors import ProfileError
from evade.geo import wrap_angle


class Path:
    """An injective path y(x) with first and second derivative (5.57)."""

    x_end_m: float = math.inf

    def y(self, x):
        raise NotImplementedError

    def dy(self, x):
        raise NotImplementedError

    def d2y(self, x):
        raise NotImplementedError


@dataclass(frozen=True)
class TanhPath(Path):
    """The double lane change (6.1)-(6.2).

    ERRATA: the printed (6.1) reads dy1 (1 + tanh z1) - dy2 (1 + tanh z1); the physically right
    form is dy1/2 (1 + tanh z1) - dy2/2 (1 + tanh z2) (a 3.5 m lane change, peak a_y ~ 7 m/s^2
    at 15.5 m/s). z14 is illegible in the text and taken as 2.0 like z24.
    """

    dy1: float
    dy2: float
    z11: float
    z12: float
    z13: float
    z14: float
    z21: float
    z22: float
    z23: float
    z24: float
    x_end_m: float = math.inf

    def _z(self, x):
        # (6.2)
        k1, k2 = self.z11 / self.z12, self.z21 / self.z22
        return k1 * (x - self.z13) - self.z14, k2 * (x - self.z23) - self.z24, k1, k2

    # each of y, dy, d2y is written once over a namespace with tanh and cosh: numpy's for arrays,
    # the math module's for one station (the planner's Newton steps and horizon recurrence call
    # them one float at a time, ~30 times per controller step, where numpy's 0-d overhead was 3 us)
    def y(self, x):
        return self._y(*_operand(x))

    def dy(self, x):
        return self._dy(*_operand(x))

    def d2y(self, x):
        return self._d2y(*_operand(x))

    def _y(self, x, m):
        # (6.1) with the ERRATA correction
        z1, z2, _, _ = self._z(x)
        return 0.5 * self.dy1 * (1.0 + m.tanh(z1)) - 0.5 * self.dy2 * (1.0 + m.tanh(z2))

    def _dy(self, x, m):
        z1, z2, k1, k2 = self._z(x)
        return 0.5 * self.dy1 * k1 / m.cosh(z1) ** 2 - 0.5 * self.dy2 * k2 / m.cosh(z2) ** 2

    def _d2y(self, x, m):
        z1, z2, k1, k2 = self._z(x)
        return (-self.dy1 * k1 * k1 * m.tanh(z1) / m.cosh(z1) ** 2
                + self.dy2 * k2 * k2 * m.tanh(z2) / m.cosh(z2) ** 2)


def _operand(x):
    """(x, the namespace to evaluate with): a Python float with the math module, else an array with numpy."""
    if isinstance(x, float):
        return x, math
    return np.asarray(x, dtype=float), np


class TablePath(Path):
    """A path from a table (x_i, y_i), x strictly increasing, as a C2 cubic spline (optionally smoothed)."""

    def __init__(self, x_m, y_m, smoothing: float = 0.0, x_end_m: float = math.inf, source: str = "path") -> None:
        from scipy.interpolate import CubicSpline, make_smoothing_spline
        x = np.asarray(x_m, dtype=float)
        y = np.asarray(y_m, dtype=float)
        if x.ndim != 1 or x.shape != y.shape or x.size < 4:
            raise ProfileError(f"{source}: table_x_m and table_y_m must be arrays of the same length >= 4 "
                               f"(got {x.size} and {y.size})")
        bad = np.nonzero(np.diff(x) <= 0)[0]
        if bad.size:
            raise ProfileError(f"{source}: table_x_m must be strictly increasing (5.57: y(x) injective); "
                               f"entry {bad[0] + 1} = {x[bad[0] + 1]} follows {x[bad[0]]}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ProfileError(f"{source}: table path contains non-finite values")
        self._spl = (make_smoothing_spline(x, y, lam=smoothing) if smoothing > 0.0
                     else CubicSpline(x, y, bc_type="natural"))
        self._d1 = self._spl.derivative(1)
        self._d2 = self._spl.derivative(2)
        self.x_end_m = min(x_end_m, float(x[-1]))

    def y(self, x):
        return self._spl(x)

    def dy(self, x):
        return self._d1(x)

    def d2y(self, x):
        return self._d2(x)


def path_from_profile(profile) -> Path:
    cfg = profile["path"]
    if cfg["kind"] == "table":
        return TablePath(cfg["table_x_m"], cfg["table_y_m"], cfg["spline_smoothing"], cfg["end_x_m"],
                         source="path.table_x_m/table_y_m")
    return TanhPath(cfg["dy1_m"], cfg["dy2_m"], cfg["z11"], cfg["z12_m"], cfg["z13_m"], cfg["z14"],
                    cfg["z21"], cfg["z22_m"], cfg["z23_m"], cfg["z24"], cfg["end_x_m"])


def relative_yaw(path: Path, x_m: float, yaw_m: float) -> float:
    """(5.59, ERRATA) dpsi = psi^m - arctan(f'_path(x^m_k)), wrapped to (-pi, pi]."""
    return float(wrap_angle(yaw_m - math.atan(float(path.dy(x_m)))))


def project_perpendicular(path: Path, x_m: float, y_m: float, yaw_m: float,
                          tol: float = 1e-10, max_iter: int = 20) -> tuple[float, float, int]:
    """(5.60)-(5.62) projection of the CG perpendicular to the vehicle axis onto the path.

    Solves g(xb) = (xb - x) + tan(psi) (f(xb) - y) = 0 by Newton's method from xb = x;
    returns (xb, yb, iterations).
    """
    t = math.tan(yaw_m)
    xb = x_m
    for it in range(1, max_iter + 1):
        g = (xb - x_m) + t * (float(path.y(xb)) - y_m)            # (5.62)
        dg = 1.0 + t * float(path.dy(xb))
        step = g / dg
        xb -= step
        if abs(step) < tol:
            return xb, float(path.y(xb)), it
    return xb, float(path.y(xb)), max_iter


def lateral_displacement(x_m: float, y_m: float, xb: float, yb: float) -> float:
    """(5.63) dy = ||p - p_bar|| sign(y^m - y_bar^m)."""
    return math.hypot(x_m - xb, y_m - yb) * (1.0 if y_m - yb >= 0.0 else -1.0)


def curvature(path: Path, x_m):
    """(5.65) kappa = f'' / (1 + f'^2)^(3/2) (positive for a left turn)."""
    d1 = path.dy(x_m)
    return path.d2y(x_m) / (1.0 + d1 * d1) ** 1.5


def predicted_curvature(path: Path, x_bar: float, v_cg: float, ts: float, hp: int) -> np.ndarray:
    """(5.64), (5.66)-(5.72): kappa_(k+j|k), j = 0..Hp-1, following the path at constant v_CG."""
    xs = np.empty(hp)
    x = x_bar
    for j in range(hp):
        xs[j] = x
        d1 = float(path.dy(x))
        x = x + v_cg * ts / math.sqrt(1.0 + d1 * d1)      # (5.70), (5.71)
    return np.asarray(curvature(path, xs), dtype=float)


@dataclass
class PlannerOutput:
    dpsi: float
    dy: float
    kappa: np.ndarray      # (Hp,) curvature over the horizon, kappa[0] at the projected point
    x_bar: float
    y_bar: float
    newton_iterations: int


def plan(path: Path, x_m: float, y_m: float, yaw_m: float, v_cg: float, ts: float, hp: int,
         tol: float = 1e-10, max_iter: int = 20) -> PlannerOutput:
    """One planner step (5.58): dpsi, dy for the disturbance estimator, the curvature vector (5.64)."""
    xb, yb, it = project_perpendicular(path, x_m, y_m, yaw_m, tol, max_iter)
    return PlannerOutput(relative_yaw(path, x_m, yaw_m), lateral_displacement(x_m, y_m, xb, yb),
                         predicted_curvature(path, xb, v_cg, ts, hp), xb, yb, it)
