"""Axle tyre model of the prediction models and the slip angle limits of ch. 5.4 / app. E.1.

The prediction models use one lateral magic formula per axle (5.8, 5.34): the normalised curve
``f_y(alpha)`` of (2.21) with B from the axle's cornering stiffness (2.23), E from the peak slip
angle (2.25) and D = mu F_z (2.22); the formulas are those of :mod:`evade.tyre`, the parameters
are the controller's own (possibly distorted, ch. 6.2.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from evade import tyre
from evade.roots import brentq


@dataclass(frozen=True)
class AxleTyre:
    """Magic-formula parameters of one axle (both tyres together)."""

    b: float           # stiffness factor B_y (2.23) [1/rad]
    c: float           # shape factor C_y (2.21) [-]
    e: float           # curvature factor E_y (2.25) [-]
    alpha_peak: float  # slip angle of the force peak alpha_PMF,max (Table B.1) [rad]

    @staticmethod
    def from_stiffness(c_alpha_axle_npr: float, d_nom_n: float, alpha_peak_rad: float,
                       shape_c: float) -> "AxleTyre":
        b = stiffness_factor_b(c_alpha_axle_npr, shape_c, d_nom_n)
        return AxleTyre(b, shape_c, curvature_factor_e(b, shape_c, alpha_peak_rad), alpha_peak_rad)


def stiffness_factor_b(c_alpha_npr: float, shape_c: float, d_nom_n: float) -> float:
    # (2.23) B = c_alpha / (C D_nom)
    return float(tyre.pacejka_stiffness_factor(c_alpha_npr, shape_c, d_nom_n))


def curvature_factor_e(b: float, shape_c: float, alpha_peak_rad: float) -> float:
    # (2.25) E so that the peak of (2.21) lies at alpha_max
    return float(tyre.pacejka_curvature_factor(b, shape_c, alpha_peak_rad))


def magic_formula_normalised(alpha_rad, axle: AxleTyre):
    """(2.21) f_y(alpha) = sin(C atan(B a - E (B a - atan(B a)))), in [-1, 1] (evade.tyre)."""
    return tyre.pacejka_normalized(alpha_rad, axle.b, axle.c, axle.e)


def magic_formula_slope(alpha_rad, axle: AxleTyre):
    """d f_y / d alpha of (2.21) [1/rad] (analytic, evade.tyre)."""
    return tyre.pacejka_normalized_slope(alpha_rad, axle.b, axle.c, axle.e)


def linear_limit_alpha(alpha0: float, force0: float, slope0: float, force_limit: float) -> float:
    """(5.55) slip angle where the tangent at (alpha0, F0) reaches the force limit."""
    if slope0 <= 0.0:
        return math.copysign(math.inf, force_limit - force0)
    return (force_limit - force0) / slope0 + alpha0


def slip_angle_limits(alpha0: float, force_peak_n: float, axle: AxleTyre, xi_alpha: float,
                      ) -> tuple[float, float]:
    """Operating-point dependent (alpha_min, alpha_max) of one axle, (5.52)-(5.56).

    ``force_peak_n`` is the force of the axle at the peak (theta mu F_z, reduced by the friction
    ellipse in the combined model); the tangent (5.52) is taken on the same scaled curve.
    """
    alpha_pmf = axle.alpha_peak
    if -alpha_pmf < alpha0 < alpha_pmf:
        # (5.52) tangent at the operating point, (5.55) its intersections with +-F_max
        f0 = force_peak_n * float(magic_formula_normalised(alpha0, axle))
        k0 = force_peak_n * float(magic_formula_slope(alpha0, axle))
        lin_max = linear_limit_alpha(alpha0, f0, k0, force_peak_n)
        lin_min = linear_limit_alpha(alpha0, f0, k0, -force_peak_n)
        # (5.53), (5.54)
        return max(-xi_alpha * alpha_pmf, lin_min), min(xi_alpha * alpha_pmf, lin_max)
    # (5.56) unstable region: force the slip angle back into the stable one
    return -xi_alpha * alpha_pmf, xi_alpha * alpha_pmf


def xi_alpha_bound(axle: AxleTyre, steer_max_rad: float) -> float:
    """App. E.1: the largest xi_alpha for which c_delta of (E.1) stays positive.

    Solves (E.2) f_y'(alpha) cos(delta_max) - f_y(alpha) sin(delta_max) = 0 for alpha in
    (0, alpha_PMF,max) and returns alpha_f,0,max / alpha_PMF,max (E.3). The curve is point
    symmetric, so the bound on the negative side is the same.
    """
    def c_delta(a: float) -> float:
        return (float(magic_formula_slope(a, axle)) * math.cos(steer_max_rad)
                - float(magic_formula_normalised(a, axle)) * math.sin(steer_max_rad))

    hi = axle.alpha_peak
    if c_delta(hi) >= 0.0:   # only if delta_max <= 0: no sign change before the peak
        return 1.0
    root = brentq(c_delta, 0.0, hi, xtol=1e-12)      # scipy.optimize.brentq's steps (evade.roots)
    return root / axle.alpha_peak
