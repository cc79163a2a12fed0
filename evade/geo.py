"""WGS84 geometry, gravity, earth and transport rate, and rotation algebra (ch. 3.3, app. C).

Conventions (ch. 3.3.1): n = NED, b = forward-right-down at the IMU. Quaternions are
``[a, b, c, d]`` with the scalar first (3.4, C.5) and Hamilton product (C.7), so that
``R(q1 o q2) = R(q1) R(q2)`` with the DCM of (C.8). ``R_b_n`` rotates b-frame vectors into n.

Height: the thesis counts its altitude positive *downwards* ("negative when the vehicle is located
above the reference ellipsoid", ch. 3.3.1), which is why (3.17)-(3.19) read ``R - h`` and
``h_dot = v_d``. evade uses the ellipsoidal height positive up, as GNSS receivers and the OxTS
report it; every formula below is the thesis' one with ``h -> -height``, i.e. ``R + height`` and
``height_dot = -v_d``.

All functions are numba-compiled (``@evade.jit.kernel``, numba's njit with an on-disk cache) so the filter kernels can call them; they
are plain functions of floats and small arrays and can be used from Python as well.
"""

from __future__ import annotations

import math

import numpy as np

from evade.jit import kernel

# WGS84 defining constants (NIMA TR8350.2)
WGS84_A_M = 6378137.0                    # semi-major axis [m]
WGS84_F = 1.0 / 298.257223563            # flattening [-]
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)     # first eccentricity squared [-]
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)  # semi-minor axis [m]
OMEGA_IE_RAD_S = 7.292115e-5             # earth rotation rate Omega (C.20) [rad/s]
WGS84_GM = 3.986004418e14                # gravitational constant [m^3/s^2]
# Somigliana normal gravity on the ellipsoid (NIMA TR8350.2 eq. 4-1)
GAMMA_E = 9.7803253359                   # normal gravity at the equator [m/s^2]
SOMIGLIANA_K = 0.00193185265241          # [-]


@kernel
def radii_of_curvature(lat):
    """(R_n, R_e): north-south (meridian) and east-west (prime vertical) radius [m] ((3.17), (3.18)).

    Accepts a float or an array of latitudes."""
    s = np.sin(lat)
    w2 = 1.0 - WGS84_E2 * s * s
    r_e = WGS84_A_M / np.sqrt(w2)
    r_n = WGS84_A_M * (1.0 - WGS84_E2) / (w2 * np.sqrt(w2))
    return r_n, r_e


@kernel
def normal_gravity(lat: float, height: float) -> float:
    """Magnitude of WGS84 normal gravity (gravitation + centrifugal) at ``lat``, ``height`` [m/s^2].

    Somigliana on the ellipsoid with the second-order free-air correction (NIMA TR8350.2 4-1, 4-3);
    g^n of (3.16) is ``[0, 0, normal_gravity]`` (the normal-gravity deflection is neglected).
    """
    s2 = math.sin(lat) ** 2
    g0 = GAMMA_E * (1.0 + SOMIGLIANA_K * s2) / math.sqrt(1.0 - WGS84_E2 * s2)
    m = OMEGA_IE_RAD_S ** 2 * WGS84_A_M ** 2 * WGS84_B_M / WGS84_GM
    a = WGS84_A_M
    return g0 * (1.0 - 2.0 / a * (1.0 + WGS84_F + m - 2.0 * WGS84_F * s2) * height
                 + 3.0 / (a * a) * height * height)


@kernel
def normal_gravity_dh(lat: float, height: float) -> float:
    """d normal_gravity / d height [1/s^2] (vertical gravity gradient, about -3.1e-6)."""
    s2 = math.sin(lat) ** 2
    g0 = GAMMA_E * (1.0 + SOMIGLIANA_K * s2) / math.sqrt(1.0 - WGS84_E2 * s2)
    m = OMEGA_IE_RAD_S ** 2 * WGS84_A_M ** 2 * WGS84_B_M / WGS84_GM
    a = WGS84_A_M
    return g0 * (-2.0 / a * (1.0 + WGS84_F + m - 2.0 * WGS84_F * s2) + 6.0 / (a * a) * height)


@kernel(inline="always")
def earth_rate_n_into(lat: float, out: np.ndarray) -> None:
    """out = omega_ie^n = [Omega cos(lat), 0, -Omega sin(lat)] (C.20) [rad/s]."""
    out[0] = OMEGA_IE_RAD_S * math.cos(lat)
    out[1] = 0.0
    out[2] = -OMEGA_IE_RAD_S * math.sin(lat)


@kernel
def earth_rate_n(lat: float) -> np.ndarray:
    """omega_ie^n (C.20) [rad/s] (:func:`earth_rate_n_into`)."""
    out = np.empty(3)
    earth_rate_n_into(lat, out)
    return out


@kernel(inline="always")
def transport_rate_n_into(lat: float, height: float, vel_n: np.ndarray, out: np.ndarray) -> None:
    """out = omega_en^n = [v_e/(R_e+h), -v_n/(R_n+h), -v_e tan(lat)/(R_e+h)] (C.21, height up) [rad/s]."""
    r_n, r_e = radii_of_curvature(lat)
    out[0] = vel_n[1] / (r_e + height)
    out[1] = -vel_n[0] / (r_n + height)
    out[2] = -vel_n[1] * math.tan(lat) / (r_e + height)


@kernel
def transport_rate_n(lat: float, height: float, vel_n: np.ndarray) -> np.ndarray:
    """omega_en^n (C.21, height up) [rad/s] (:func:`transport_rate_n_into`)."""
    out = np.empty(3)
    transport_rate_n_into(lat, height, vel_n, out)
    return out


@kernel(inline="always")
def skew_into(a: np.ndarray, out: np.ndarray) -> None:
    """out = [a x], so that a x b = [a x] b (C.9), (C.10)."""
    out[0, 0] = 0.0
    out[0, 1] = -a[2]
    out[0, 2] = a[1]
    out[1, 0] = a[2]
    out[1, 1] = 0.0
    out[1, 2] = -a[0]
    out[2, 0] = -a[1]
    out[2, 1] = a[0]
    out[2, 2] = 0.0


@kernel
def skew(a: np.ndarray) -> np.ndarray:
    """[a x] (C.9), (C.10) (:func:`skew_into`)."""
    out = np.empty((3, 3))
    skew_into(a, out)
    return out


@kernel(inline="always")
def quat_mul_into(q1: np.ndarray, q2: np.ndarray, out: np.ndarray) -> None:
    """out = q1 o q2 (C.6), (C.7); ``out`` must not alias the inputs."""
    a1, b1, c1, d1 = q1[0], q1[1], q1[2], q1[3]
    a2, b2, c2, d2 = q2[0], q2[1], q2[2], q2[3]
    out[0] = a1 * a2 - b1 * b2 - c1 * c2 - d1 * d2
    out[1] = b1 * a2 + a1 * b2 - d1 * c2 + c1 * d2
    out[2] = c1 * a2 + d1 * b2 + a1 * c2 - b1 * d2
    out[3] = d1 * a2 - c1 * b2 + b1 * c2 + a1 * d2


@kernel
def quat_mul(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Quaternion product q1 o q2 (C.6), (C.7)."""
    out = np.empty(4)
    quat_mul_into(q1, q2, out)
    return out


@kernel(inline="always")
def quat_from_rotvec_into(sigma: np.ndarray, out: np.ndarray) -> None:
    """out = unit quaternion of the orientation vector sigma ((3.4), (3.14), (C.5)); series near 0."""
    angle = math.sqrt(sigma[0] ** 2 + sigma[1] ** 2 + sigma[2] ** 2)
    out[0] = math.cos(0.5 * angle)
    if angle > 1e-8:
        k = math.sin(0.5 * angle) / angle
    else:
        k = 0.5 - angle * angle / 48.0
    out[1] = k * sigma[0]
    out[2] = k * sigma[1]
    out[3] = k * sigma[2]


@kernel
def quat_from_rotvec(sigma: np.ndarray) -> np.ndarray:
    """Unit quaternion of the orientation vector sigma ((3.4), (3.14), (C.5))."""
    out = np.empty(4)
    quat_from_rotvec_into(sigma, out)
    return out


@kernel
def quat_normalise(q: np.ndarray) -> np.ndarray:
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    return q / n


@kernel(inline="always")
def quat_normalise_inplace(q: np.ndarray) -> None:
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    for i in range(4):
        q[i] /= n


@kernel(inline="always")
def dcm_from_quat_into(q: np.ndarray, r: np.ndarray) -> None:
    """r = R_i^j(q_i^j) (C.8)."""
    a, b, c, d = q[0], q[1], q[2], q[3]
    r[0, 0] = a * a + b * b - c * c - d * d
    r[0, 1] = 2.0 * (b * c - a * d)
    r[0, 2] = 2.0 * (b * d + a * c)
    r[1, 0] = 2.0 * (b * c + a * d)
    r[1, 1] = a * a - b * b + c * c - d * d
    r[1, 2] = 2.0 * (c * d - a * b)
    r[2, 0] = 2.0 * (b * d - a * c)
    r[2, 1] = 2.0 * (c * d + a * b)
    r[2, 2] = a * a - b * b - c * c + d * d


@kernel
def dcm_from_quat(q: np.ndarray) -> np.ndarray:
    """R_i^j(q_i^j) (C.8)."""
    r = np.empty((3, 3))
    dcm_from_quat_into(q, r)
    return r


@kernel
def dcm_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_b^n from roll, pitch, yaw (z-y'-x'' sequence of (3.1), (C.1)-(C.4)).

    (C.1) writes R_n^b = R_x(phi) R_y(theta) R_z(psi) but prints the factors (C.2)-(C.4) in their
    b->n (active) form; the consistent reading is R_b^n = R_z(psi) R_y(theta) R_x(phi) with the
    printed matrices, and R_n^b = R_b^n^T (3.2). That is what is implemented.
    """
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    r = np.empty((3, 3))
    r[0, 0] = cy * cp
    r[0, 1] = cy * sp * sr - sy * cr
    r[0, 2] = cy * sp * cr + sy * sr
    r[1, 0] = sy * cp
    r[1, 1] = sy * sp * sr + cy * cr
    r[1, 2] = sy * sp * cr - cy * sr
    r[2, 0] = -sp
    r[2, 1] = cp * sr
    r[2, 2] = cp * cr
    return r


@kernel
def euler_from_dcm(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of R_b^n, yaw in (-pi, pi] clockwise from north."""
    roll = math.atan2(r[2, 1], r[2, 2])
    pitch = -math.asin(min(1.0, max(-1.0, r[2, 0])))
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


@kernel
def quat_from_dcm(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (a >= 0) of a DCM (inverse of (C.8); Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    q = np.empty(4)
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q[0] = 0.25 * s
        q[1] = (r[2, 1] - r[1, 2]) / s
        q[2] = (r[0, 2] - r[2, 0]) / s
        q[3] = (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2.0
        q[0] = (r[2, 1] - r[1, 2]) / s
        q[1] = 0.25 * s
        q[2] = (r[0, 1] + r[1, 0]) / s
        q[3] = (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2.0
        q[0] = (r[0, 2] - r[2, 0]) / s
        q[1] = (r[0, 1] + r[1, 0]) / s
        q[2] = 0.25 * s
        q[3] = (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2.0
        q[0] = (r[1, 0] - r[0, 1]) / s
        q[1] = (r[0, 2] + r[2, 0]) / s
        q[2] = (r[1, 2] + r[2, 1]) / s
        q[3] = 0.25 * s
    if q[0] < 0.0:
        q = -q
    return quat_normalise(q)


@kernel
def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return quat_from_dcm(dcm_from_euler(roll, pitch, yaw))


@kernel
def ned_offset(lat: float, lon: float, height: float, lat0: float, lon0: float,
               height0: float) -> np.ndarray:
    """NED vector from (lat0, lon0, height0) to (lat, lon, height) in the local n-frame at the
    origin, with the radii at the origin ((3.70)-(3.72), height up) [m]."""
    r_n, r_e = radii_of_curvature(lat0)
    out = np.empty(3)
    out[0] = (lat - lat0) * (r_n + height0)
    out[1] = (lon - lon0) * (r_e + height0) * math.cos(lat0)
    out[2] = -(height - height0)
    return out


@kernel
def geodetic_add_ned(lat: float, lon: float, height: float, d_ned: np.ndarray) -> tuple[float, float, float]:
    """Position moved by a small NED vector d_ned ((3.52)-(3.54) with the opposite sign, height up)."""
    r_n, r_e = radii_of_curvature(lat)
    return (lat + d_ned[0] / (r_n + height),
            lon + d_ned[1] / ((r_e + height) * math.cos(lat)),
            height - d_ned[2])


@kernel
def wrap_pi(a: float) -> float:
    """The one definition of angle wrapping: a [rad] wrapped to the half-open interval (-pi, pi]
    (+pi stays +pi, -pi maps to +pi; NaN stays NaN). For floats, in numba kernels and in Python."""
    r = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if r <= -math.pi else r


@kernel
def _wrap_flat(a: np.ndarray) -> np.ndarray:
    out = np.empty_like(a)
    for i in range(a.shape[0]):
        out[i] = wrap_pi(a[i])
    return out


def wrap_angle(a):
    """:func:`wrap_pi` for scalars, lists and arrays of any shape (numpy; an ndarray of the input's
    shape, a numpy float for a scalar)."""
    arr = np.asarray(a, dtype=float)
    out = _wrap_flat(np.ascontiguousarray(arr).ravel()).reshape(arr.shape)
    return out[()] if out.ndim == 0 else out


# Small fixed-size products written out: inside numba kernels ``@`` on 3x3 arrays goes through BLAS
# with a call overhead that dominates a 3x3 product.

@kernel(inline="always")
def mat_vec3_into(r: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """out = r @ v for a 3x3 matrix (``out`` must not alias ``v``)."""
    for i in range(3):
        out[i] = r[i, 0] * v[0] + r[i, 1] * v[1] + r[i, 2] * v[2]


@kernel
def mat_vec3(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """r @ v for a 3x3 matrix."""
    out = np.empty(3)
    mat_vec3_into(r, v, out)
    return out


@kernel(inline="always")
def mat_t_vec3_into(r: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """out = r.T @ v for a 3x3 matrix (``out`` must not alias ``v``)."""
    for i in range(3):
        out[i] = r[0, i] * v[0] + r[1, i] * v[1] + r[2, i] * v[2]


@kernel(inline="always")
def mat_mul3_into(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a @ b for 3x3 matrices (``out`` must not alias ``a`` or ``b``)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
