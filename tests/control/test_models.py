import dataclasses

import numpy as np
import pytest

from evade.control.combined import (acceleration_reference, braking_deceleration, coasting_deceleration,
                                    combined_model_from_profile, combined_rhs, ellipse_reduction,
                                    longitudinal_axle_forces)
from evade.control.lateral import lateral_model_from_profile, lateral_rhs
from evade.control.slip_limits import (magic_formula_normalised, magic_formula_slope, slip_angle_limits,
                                       xi_alpha_bound)
from evade.profile import defaults

P = defaults()


def fd_jacobians(fn, x, u, z, model, h=1e-6):
    n, m = x.size, u.size
    a = np.zeros((n, n))
    b = np.zeros((n, m))
    for i in range(n):
        d = np.zeros(n)
        d[i] = h
        a[:, i] = (fn(x + d, u, z, model)[0] - fn(x - d, u, z, model)[0]) / (2 * h)
    for i in range(m):
        d = np.zeros(m)
        d[i] = h
        b[:, i] = (fn(x, u + d, z, model)[0] - fn(x, u - d, z, model)[0]) / (2 * h)
    e = (fn(x, u, z + h, model)[0] - fn(x, u, z - h, model)[0]) / (2 * h)
    return a, b, e


LAT_POINTS = [
    np.array([15.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    np.array([15.0, 0.4, 0.3, 0.05, 0.05, 0.2, 0.01]),
    np.array([14.0, -0.8, -0.5, -0.09, -0.1, -0.4, -0.05]),   # beyond the front peak slip
    np.array([10.0, 1.2, 0.6, 0.2, 0.3, 1.0, 0.1]),
]


@pytest.mark.parametrize("x", LAT_POINTS)
@pytest.mark.parametrize("theta", [1.0, 0.6])
def test_lateral_jacobians_match_finite_differences(x, theta):
    model = lateral_model_from_profile(P)
    u, z = np.array([0.07]), 0.02
    fn = lambda xx, uu, zz, mm: lateral_rhs(xx, uu, zz, mm, theta)
    f, a, b, e = fn(x, u, z, model)
    an, bn, en = fd_jacobians(fn, x, u, z, model)
    np.testing.assert_allclose(a, an, atol=1e-6 * max(1, np.abs(a).max()))
    np.testing.assert_allclose(b, bn, atol=1e-7)
    np.testing.assert_allclose(e, en, atol=1e-6)


COMB_POINTS = [
    np.array([20.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    np.array([18.0, 0.4, 0.3, 0.05, -5.0, 0.05, 0.2, 0.01]),
    np.array([15.0, -0.5, -0.4, -0.08, -3.0, -0.1, -0.3, 0.02]),
    np.array([16.0, 0.3, 0.2, 0.04, -11.0, 0.02, 0.1, 0.0]),   # |F_x| beyond mu F_z (5.36 branch)
]


def thesis_combined_model():
    """The thesis' (5.20): no coasting loss, whatever the defaults say."""
    return dataclasses.replace(combined_model_from_profile(P), rolling_resistance=0.0, drag_area_m2=0.0)


def coasting_combined_model():
    return dataclasses.replace(combined_model_from_profile(P), rolling_resistance=0.012, drag_area_m2=0.68)


@pytest.mark.parametrize("x", COMB_POINTS)
@pytest.mark.parametrize("make_model", [thesis_combined_model, coasting_combined_model])
def test_combined_jacobians_match_finite_differences(x, make_model):
    model = make_model()
    u, z = np.array([0.07, -4.0]), -0.015
    f, a, b, e = combined_rhs(x, u, z, model)
    an, bn, en = fd_jacobians(combined_rhs, x, u, z, model)
    np.testing.assert_allclose(a, an, atol=1e-6 * max(1, np.abs(a).max()))
    np.testing.assert_allclose(b, bn, atol=1e-7)
    np.testing.assert_allclose(e, en, atol=1e-6)


def test_combined_reduces_to_lateral_without_braking():
    lat, comb = lateral_model_from_profile(P), thesis_combined_model()
    xl = np.array([15.0, 0.4, 0.3, 0.05, 0.05, 0.2, 0.01])
    xc = np.insert(xl, 4, 0.0)
    fl = lateral_rhs(xl, np.array([0.07]), 0.02, lat)[0]
    fc = combined_rhs(xc, np.array([0.07, 0.0]), 0.02, comb)[0]
    np.testing.assert_allclose(np.delete(fc, 4), fl, rtol=1e-12, atol=1e-12)


def test_coasting_loss_of_the_unbraked_car_on_a_straight():
    # straight, unbraked, unsteered: v_x_dot = -(f_r g + rho c_w A v^2 / (2 m)), closed form
    model = coasting_combined_model()
    m = model.base.mass_kg
    for v in (5.0, 20.0, 30.0):
        x = np.array([v, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        f = combined_rhs(x, np.zeros(2), 0.0, model)[0]
        expected = -(0.012 * P["vehicle"]["gravity_mps2"] + 0.5 * 1.2 * 0.68 * v * v / m)
        assert f[0] == pytest.approx(expected, rel=1e-12)
        assert coasting_deceleration(v, model)[0] == pytest.approx(-expected, rel=1e-12)
    # at 20 m/s the Passat CC's loss is about 0.2 m/s^2 (0.12 rolling, 0.08 drag): the thesis' model has none
    assert 0.18 < coasting_deceleration(20.0, model)[0] < 0.21
    assert combined_rhs(np.array([20.0, 0, 0, 0, 0, 0, 0, 0.0]), np.zeros(2), 0.0, thesis_combined_model())[0][0] == 0.0


def test_braking_deceleration_and_its_reference_are_inverse():
    # (5.45) and (5.51) with the coasting loss: a_x,br is the brakes' share; a reference equal to the
    # estimated a_x,br asks the deceleration controller for the a_x measured
    for a_x, fyf, delta, a_coast in ((-4.0, 6000.0, 0.08, 0.23), (-0.23, 0.0, 0.0, 0.23), (-7.0, -3000.0, -0.1, 0.0)):
        a_br = braking_deceleration(a_x, fyf, delta, 2098.0, a_coast)
        assert acceleration_reference(a_br, fyf, delta, 2098.0, a_coast) == pytest.approx(a_x, abs=1e-12)
    assert braking_deceleration(-0.23, 0.0, 0.0, 2098.0, 0.23) == pytest.approx(0.0, abs=1e-15)  # coasting: no brake


def test_brake_forces_reproduce_deceleration():
    # (5.28): m a_x,br = F_x,f cos(delta) + F_x,r, with the ideal distribution (5.29), (5.32)
    m, i_br = 2098.0, 1.36 / 2.71
    for delta in (0.0, 0.1, -0.2):
        fxf, fxr, *_ = longitudinal_axle_forces(-6.0, delta, m, i_br)
        assert fxf * np.cos(delta) + fxr == pytest.approx(m * -6.0, rel=1e-12)
        assert fxf / (fxf + fxr) == pytest.approx(i_br, rel=1e-12)
    red, _ = ellipse_reduction(2.0e4, 1.0e4, 1.05)   # beyond the limit: ratio 1/xi
    assert red == pytest.approx(np.sqrt(1 - 1 / 1.05 ** 2))


def test_magic_formula_peak_and_slope():
    model = lateral_model_from_profile(P)
    tyre = model.tyre_front
    a = np.linspace(0.0, 0.3, 30001)
    f = magic_formula_normalised(a, tyre)
    assert a[np.argmax(f)] == pytest.approx(P["tyre"]["alpha_max_rad"], abs=2e-5)
    assert f.max() == pytest.approx(1.0, abs=1e-9)
    # slope at the origin times mu F_z is the axle cornering stiffness (2.23), (2.24)
    k0 = model.peak_force_front() * magic_formula_slope(0.0, tyre)
    assert k0 == pytest.approx(2 * P["tyre"]["cornering_stiffness_front_npr"], rel=1e-12)


def test_slip_limits_regions():
    model = lateral_model_from_profile(P)
    tyre, fmax = model.tyre_front, model.peak_force_front()
    xi = 0.95
    # at the origin the tangent is the cornering stiffness: alpha_LIN = mu F_z / c_alpha (5.55)
    lo, hi = slip_angle_limits(0.0, fmax, tyre, xi)
    assert hi == pytest.approx(fmax / (2 * P["tyre"]["cornering_stiffness_front_npr"]), rel=1e-12)
    assert lo == pytest.approx(-hi, rel=1e-12)
    # near the peak the tangent is flat: xi alpha_PMF wins (5.53)
    lo, hi = slip_angle_limits(0.12, fmax, tyre, xi)
    assert lo == pytest.approx(-xi * tyre.alpha_peak)
    assert hi == pytest.approx(xi * tyre.alpha_peak)
    # unstable region (5.56)
    assert slip_angle_limits(0.2, fmax, tyre, xi) == (pytest.approx(-xi * tyre.alpha_peak),
                                                      pytest.approx(xi * tyre.alpha_peak))


def test_xi_alpha_bound_makes_c_delta_vanish():
    model = lateral_model_from_profile(P)
    tyre = model.tyre_front
    dmax = P["mpc"]["lateral"]["steer_max_rad"]
    xi = xi_alpha_bound(tyre, dmax)
    a0 = xi * tyre.alpha_peak
    c = magic_formula_slope(a0, tyre) * np.cos(dmax) - magic_formula_normalised(a0, tyre) * np.sin(dmax)
    assert abs(c) < 1e-9                      # (E.2)
    assert 0.5 < xi < 1.0
    below = 0.99 * a0
    assert magic_formula_slope(below, tyre) * np.cos(dmax) - magic_formula_normalised(below, tyre) * np.sin(dmax) > 0


@pytest.mark.parametrize("x", LAT_POINTS)
def test_slip_angle_and_output_rows_match_finite_differences(x):
    from evade.control.combined import combined_outputs, combined_slip_angles
    from evade.control.lateral import lateral_slip_angles
    lat, comb = lateral_model_from_profile(P), combined_model_from_profile(P)
    h = 1e-6
    alpha, ga = lateral_slip_angles(x, lat)
    num = np.column_stack([(lateral_slip_angles(x + h * e, lat)[0] - lateral_slip_angles(x - h * e, lat)[0]) / (2 * h)
                           for e in np.eye(x.size)])
    np.testing.assert_allclose(ga, num, atol=1e-7)
    xc = np.insert(x, 4, -2.0)
    xc[0] = max(xc[0], 1.0)
    _, gc = combined_slip_angles(xc, comb)
    y, c, pi = combined_outputs(xc)
    num = np.column_stack([(combined_outputs(xc + h * e)[0] - combined_outputs(xc - h * e)[0]) / (2 * h)
                           for e in np.eye(xc.size)])
    np.testing.assert_allclose(c, num, atol=1e-7)
    np.testing.assert_allclose(c @ xc + pi, y, atol=1e-12)
    np.testing.assert_allclose(np.delete(gc, 4, axis=1), ga, atol=1e-12)
