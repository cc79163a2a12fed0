"""Tyre model (2.8)-(2.31): magic-formula shape, parameterisation and analytic partials."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from evade import tyre
from evade.profile import defaults


@pytest.fixture(scope="module")
def params():
    return tyre.tyre_params(defaults())


def _fd(fun, x, h=1e-6):
    return (fun(x + h) - fun(x - h)) / (2 * h)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_peak_at_configured_slip_and_slope_at_zero(params, axis):
    prof = defaults()
    t = prof["tyre"]
    fz_nom = tyre.wheel_loads_static(2098.0, 9.81, 1.35, 1.36)[0]
    if axis == "x":
        b, c, e, peak, stiff = params.b_x[0], params.c_x, params.e_x[0], t["lambda_max"], t["long_stiffness_front_n"]
    else:
        b, c, e, peak, stiff = params.b_y[0], params.c_y, params.e_y[0], t["alpha_max_rad"], t["cornering_stiffness_front_npr"]
    res = minimize_scalar(lambda s: -tyre.pacejka_normalized(s, b, c, e), bounds=(1e-4, 1.0),
                          method="bounded", options={"xatol": 1e-9})
    assert res.x == pytest.approx(peak, rel=1e-4)
    assert -res.fun == pytest.approx(1.0, abs=1e-9)          # D = mu Fz is the peak (2.17)
    slope0 = t["mu"] * fz_nom * _fd(lambda s: tyre.pacejka_normalized(s, b, c, e), 0.0)
    assert slope0 == pytest.approx(stiff, rel=1e-6)          # (2.19), (2.24)
    # point symmetric and falling beyond the peak (sliding region)
    assert tyre.pacejka_normalized(-0.05, b, c, e) == pytest.approx(-tyre.pacejka_normalized(0.05, b, c, e))
    assert tyre.pacejka_normalized(2 * peak, b, c, e) < 1.0 - 1e-3


def test_pacejka_slope_matches_finite_difference(params):
    for s in (-0.5, -0.12, -0.03, 0.0, 0.01, 0.1, 0.2, 0.35):
        for b, c, e in ((params.b_x[0], params.c_x, params.e_x[0]), (params.b_y[2], params.c_y, params.e_y[2])):
            fd = _fd(lambda z: tyre.pacejka_normalized(z, b, c, e), s)
            assert tyre.pacejka_normalized_slope(s, b, c, e) == pytest.approx(fd, rel=1e-6, abs=1e-8)


def test_slip_ratio_cases_and_partials():
    # acceleration slip: wheel faster than the hub (2.8)
    assert tyre.slip_ratio(11.0, 10.0) == pytest.approx(1 - 10 / 11)
    assert tyre.slip_ratio(9.0, 10.0) == pytest.approx(9 / 10 - 1)
    for vw, vf in ((11.0, 10.0), (9.0, 10.0)):
        dvw, dvf = tyre.slip_ratio_partials(vw, vf)
        assert dvw == pytest.approx(_fd(lambda z: tyre.slip_ratio(z, vf), vw), rel=1e-6)
        assert dvf == pytest.approx(_fd(lambda z: tyre.slip_ratio(vw, z), vf), rel=1e-6)
    arr = tyre.slip_ratio(np.array([11.0, 9.0]), np.array([10.0, 10.0]))
    np.testing.assert_allclose(arr, [1 - 10 / 11, -0.1])


def test_slip_angles_two_track_reduce_to_single_track():
    v_x, v_y, r, d, l_f, l_r = 20.0, 0.4, 0.3, 0.05, 1.35, 1.36
    hx, hy = tyre.wheel_hub_velocity(v_x, v_y, r, l_f, 0.0)
    assert tyre.slip_angle(hx, hy, d) == pytest.approx(tyre.slip_angle_front_single_track(v_x, v_y, r, d, l_f))
    hx, hy = tyre.wheel_hub_velocity(v_x, v_y, r, -l_r, 0.0)
    assert tyre.slip_angle(hx, hy, 0.0) == pytest.approx(tyre.slip_angle_rear_single_track(v_x, v_y, r, l_r))
    # left front (2.14): denominator v_x - tw/2 psi'
    hx, hy = tyre.wheel_hub_velocity(v_x, v_y, r, l_f, 0.775)
    assert tyre.slip_angle(hx, hy, d) == pytest.approx(d - np.arctan((v_y + l_f * r) / (v_x - 0.775 * r)))
    # (2.9): free rolling speed
    assert tyre.free_rolling_speed(hx, hy, d) == pytest.approx((v_x - 0.775 * r) * np.cos(d) + (v_y + l_f * r) * np.sin(d))
    dax, day = tyre.slip_angle_partials(hx, hy)
    assert dax == pytest.approx(_fd(lambda z: tyre.slip_angle(z, hy, d), hx), rel=1e-6)
    assert day == pytest.approx(_fd(lambda z: tyre.slip_angle(hx, z, d), hy), rel=1e-6)


def test_wheel_loads_sum_and_moments():
    m, g, l_f, l_r, tw_f, tw_r, h = 2098.0, 9.81, 1.35, 1.36, 1.55, 1.56, 0.53
    a_x, a_y = -4.0, 6.0
    fz = np.array(tyre.wheel_loads(m, g, l_f, l_r, tw_f, tw_r, h, a_x, a_y))
    assert fz.sum() == pytest.approx(m * g)                       # vertical equilibrium
    # pitch: braking moves load forward by m h a_x / l
    assert fz[:2].sum() - m * g * l_r / (l_f + l_r) == pytest.approx(-m * h * a_x / (l_f + l_r))
    assert fz[1] > fz[0] and fz[3] > fz[2]                        # left turn loads the right wheels
    np.testing.assert_allclose(tyre.wheel_loads(m, g, l_f, l_r, tw_f, tw_r, h, 0.0, 0.0),
                               tyre.wheel_loads_static(m, g, l_f, l_r))
    dax, day = tyre.wheel_loads_partials(m, g, l_f, l_r, tw_f, tw_r, h, a_x, a_y)
    for i in range(4):
        assert dax[i] == pytest.approx(_fd(lambda z: tyre.wheel_loads(m, g, l_f, l_r, tw_f, tw_r, h, z, a_y)[i], a_x), rel=1e-6)
        assert day[i] == pytest.approx(_fd(lambda z: tyre.wheel_loads(m, g, l_f, l_r, tw_f, tw_r, h, a_x, z)[i], a_y), rel=1e-6)


def test_friction_ellipse():
    assert tyre.friction_ellipse_factor(0.0, 1e-4) == 1.0
    assert tyre.friction_ellipse_factor(0.6, 1e-4) == pytest.approx(0.8)
    assert tyre.friction_ellipse_factor(1.0, 1e-4) == pytest.approx(1e-2)
    assert tyre.friction_ellipse_factor_slope(0.6, 1e-4) == pytest.approx(_fd(lambda z: tyre.friction_ellipse_factor(z, 1e-4), 0.6))


def test_axle_params_equal_wheel_params(params):
    ax = tyre.axle_tyre_params(defaults())
    assert ax["b_f"] == pytest.approx(params.b_y[0]) and ax["e_r"] == pytest.approx(params.e_y[2])
    assert ax["fz_f"] + ax["fz_r"] == pytest.approx(2098.0 * 9.81)


def test_distortion_of_ch_4_7_3_scales_the_force_by_1_over_1_5_to_1_over_2():
    """mu x2, cornering stiffness x1.5 (ch. 4.7.3): with the parameterisation (2.18)-(2.25) the
    true/model force ratio that theta_Fy has to reach is 1/1.5 at zero slip (the slopes) and
    exactly 1/2 at the peak slip (the peaks mu F_z), falling monotonically in between; this is why
    the adaptation needs a drive near the handling limit to settle at 0.45-0.6."""
    nominal = defaults()
    t = nominal["tyre"]
    distorted = tyre.distorted_profile(nominal, 2.0, 1.5)
    assert tyre.distorted_profile(nominal, 1.0, 1.0) is nominal
    assert distorted["tyre"]["cornering_stiffness_rear_npr"] == 1.5 * t["cornering_stiffness_rear_npr"]
    p, q = tyre.tyre_params(nominal), tyre.tyre_params(distorted)
    alpha = np.linspace(1e-5, 1.0, 201) * t["alpha_max_rad"]
    true = t["mu"] * tyre.pacejka_normalized(alpha, p.b_y[0], p.c_y, p.e_y[0])
    model = distorted["tyre"]["mu"] * tyre.pacejka_normalized(alpha, q.b_y[0], q.c_y, q.e_y[0])
    ratio = true / model
    assert ratio[0] == pytest.approx(1 / 1.5, rel=1e-6)
    assert ratio[-1] == pytest.approx(0.5, rel=1e-9)
    assert np.all(np.diff(ratio) < 0)
    assert 0.5 < ratio[100] < 0.56          # already 0.55 at half the peak slip
