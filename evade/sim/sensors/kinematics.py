"""Kinematics of a point on the rigid vehicle body and small geodetic offsets (app. C).

The simulator keeps its own copies of these formulas (not evade.geo): a wrong formula there
cannot then hide itself in a simulated drive."""

from __future__ import annotations

import math

import numpy as np

# WGS84 (as the receiver reports it)
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def dcm_b_to_n(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R_b_n (N, 3, 3) from Euler angles, z-y-x sequence (app. C, NED / FRD)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cp * cy
    R[..., 0, 1] = sr * sp * cy - cr * sy
    R[..., 0, 2] = cr * sp * cy + sr * sy
    R[..., 1, 0] = cp * sy
    R[..., 1, 1] = sr * sp * sy + cr * cy
    R[..., 1, 2] = cr * sp * sy - sr * cy
    R[..., 2, 0] = -sp
    R[..., 2, 1] = sr * cp
    R[..., 2, 2] = cr * cp
    return R


def specific_force_at_point_b(f_cg_b: np.ndarray, w_b: np.ndarray, wdot_b: np.ndarray,
                              d_b: np.ndarray) -> np.ndarray:
    """Specific force at a point ``d_b`` from CG on the rigid body (b-frame):
    f_P = f_CG + wdot x d + w x (w x d) (the lever-arm terms of the rigid-body acceleration).
    The plant's w_b is w_ib (with earth rate, ~7e-5 rad/s); its effect on the lever-arm terms is
    below 1e-8 m/s^2 and is not separated out."""
    d = np.broadcast_to(d_b, f_cg_b.shape)
    return f_cg_b + np.cross(wdot_b, d) + np.cross(w_b, np.cross(w_b, d))


def velocity_at_point_n(vel_cg_n: np.ndarray, R_b_n: np.ndarray, w_b: np.ndarray, d_b: np.ndarray) -> np.ndarray:
    """Velocity of a point ``d_b`` from CG: v_P^n = v_CG^n + R_b^n (w^b x d^b) (cf. 4.1-4.3)."""
    return vel_cg_n + np.einsum("nij,nj->ni", R_b_n, np.cross(w_b, np.broadcast_to(d_b, w_b.shape)))


def wgs84_radii(lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Meridian radius R_M and normal radius R_N of the WGS84 ellipsoid (app. C)."""
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - WGS84_E2 * s2)
    return WGS84_A * (1.0 - WGS84_E2) / w**3, WGS84_A / w


def offset_llh(lat: np.ndarray, lon: np.ndarray, height: np.ndarray,
               d_n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """lat, lon, height of a point displaced by the small NED vector ``d_n`` (m)."""
    R_M, R_N = wgs84_radii(lat)
    lat2 = lat + d_n[:, 0] / (R_M + height)
    lon2 = lon + d_n[:, 1] / ((R_N + height) * np.cos(lat))
    return lat2, lon2, height - d_n[:, 2]



def wrap_pi(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi

