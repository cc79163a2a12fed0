"""The IMU error model of the navigation filter (evade, beyond the thesis; issue 16, docs/nav.md
"IMU error model"): sensor profiles, the Gauss-Markov bias parameters, and the noise and initial
covariance of the optional scale-factor and misalignment states.

``nav.imu_model`` names a sensor profile (:data:`IMU_PROFILES`, values from the data sheets named
there); it sets every key of the profile that is still at its default, so an explicit key (one
set to any other value) overrides it. ``nav.bias_model`` = "gauss_markov" makes both biases
first-order Gauss-Markov processes (instability sigma_b, correlation time tau) instead of random
walks; ``nav.imu_error_states`` adds the scale factors ("scale", 6 states) and the misalignment
("scale_misalignment", 6 + 3 + 6 states: the accelerometer's symmetric non-orthogonality, the gyro's
six off-diagonal entries) and with "all" the correction of the GNSS antenna lever arm (3 more) after the wheel-speed slot of the state (evade.nav.ins),
with "all_time_offset" also the IMU-GNSS time offset (1 more, a random walk: evade.nav.eskf.time_offset_of).
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from evade.errors import ConfigError
from evade.nav.eskf import gauss_markov_psd

DEG = math.pi / 180.0
MICRO_G = 9.80665e-6        # [m/s^2]

# number of IMU error states per nav.imu_error_states (layout in evade.nav.ins / evade.nav.eskf)
IMU_ERROR_STATES = {"none": 0, "scale": 6, "scale_misalignment": 15, "all": 18, "all_time_offset": 19}

# sensor profiles: the [nav] keys each one sets (noise densities in the profile's units, i.e. per
# sqrt(Hz) with the thesis' Q_k = Q / T_s; bias instability = the Gauss-Markov sigma_b)
IMU_PROFILES: dict[str, dict[str, Any]] = {
    # the thesis' IMU (Table C.1): the defaults of the [nav] section, random-walk biases
    "thesis": {},
    # consumer MEMS: noise densities of the Bosch BMI088 data sheet (accelerometer 175 ug/sqrt(Hz),
    # gyro 0.014 deg/s/sqrt(Hz), gyro bias stability 2 deg/h); sensitivity tolerances and cross-axis
    # sensitivity of the TDK ICM-20948 data sheet (accelerometer +-0.5 %, gyro +-1.5 %, cross-axis
    # +-2 %, taken as 3 sigma), accelerometer bias instability 50 ug (class-typical; neither data
    # sheet states it), correlation times 100 s (class-typical Allan minimum)
    "consumer_mems": {
        "sigma_acc_noise": 175.0 * MICRO_G,
        "sigma_gyro_noise": 0.014 * DEG,
        "acc_bias_instability": 50.0 * MICRO_G,
        "acc_bias_tau_s": 100.0,
        "gyro_bias_instability": 2.0 * DEG / 3600.0,
        "gyro_bias_tau_s": 100.0,
        "init_sigma_acc_scale": 0.005 / 3.0,
        "init_sigma_gyro_scale": 0.015 / 3.0,
        "init_sigma_acc_misalignment": 0.02 / 3.0,
        "init_sigma_gyro_misalignment": 0.02 / 3.0,
    },
    # tactical grade (Honeywell HG1700-AG58 class: angle random walk 0.125 deg/sqrt(h), velocity
    # random walk 0.065 m/s/sqrt(h), gyro bias instability 1 deg/h, scale factors 150 / 300 ppm,
    # misalignment 0.5 mrad); accelerometer bias instability 10 ug, correlation times 300 s
    "tactical": {
        "sigma_acc_noise": 0.065 / 60.0,
        "sigma_gyro_noise": 0.125 / 60.0 * DEG,
        "acc_bias_instability": 10.0 * MICRO_G,
        "acc_bias_tau_s": 300.0,
        "gyro_bias_instability": 1.0 * DEG / 3600.0,
        "gyro_bias_tau_s": 300.0,
        "init_sigma_acc_scale": 300e-6,
        "init_sigma_gyro_scale": 150e-6,
        "init_sigma_acc_misalignment": 0.5e-3,
        "init_sigma_gyro_misalignment": 0.5e-3,
    },
}


def _with_rw_equivalent(keys: Mapping[str, Any]) -> dict[str, Any]:
    """A profile's keys plus the random-walk bias noises of the same driving PSD 2 sigma_b^2 / tau
    (for nav.bias_model = "random_walk" with a sensor profile)."""
    out = dict(keys)
    if "acc_bias_instability" in keys:
        out["sigma_acc_bias_noise"] = math.sqrt(gauss_markov_psd(keys["acc_bias_instability"], keys["acc_bias_tau_s"]))
        out["sigma_gyro_bias_noise"] = math.sqrt(gauss_markov_psd(keys["gyro_bias_instability"],
                                                                  keys["gyro_bias_tau_s"]))
    return out


def resolve_imu_model(nav: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """The nav section with ``nav.imu_model``'s profile applied to every key still equal to its
    default (``defaults``: the default nav section); "custom" returns the section as it is."""
    name = nav.get("imu_model", "custom")
    out = dict(nav)
    if name == "custom":
        return out
    if name not in IMU_PROFILES:
        raise ConfigError(f"nav.imu_model = {name!r}: expected one of custom | {' | '.join(IMU_PROFILES)}")
    for key, value in _with_rw_equivalent(IMU_PROFILES[name]).items():
        if key in defaults and nav.get(key) == defaults[key]:
            out[key] = value
    return out


def imu_model_overridden(nav: Mapping[str, Any], defaults: Mapping[str, Any]) -> list[str]:
    """The keys of ``nav.imu_model``'s profile that the section sets itself (so they override it)."""
    name = nav.get("imu_model", "custom")
    if name not in IMU_PROFILES:
        return []
    return sorted(k for k in _with_rw_equivalent(IMU_PROFILES[name]) if k in defaults and nav.get(k) != defaults[k])


def imu_state_count(nav: Mapping[str, Any]) -> int:
    """IMU error states after the wheel-speed slot (0, 6, 15 or 18), from nav.imu_error_states."""
    name = nav.get("imu_error_states", "none")
    if name not in IMU_ERROR_STATES:
        raise ConfigError(f"nav.imu_error_states = {name!r}: expected one of {' | '.join(IMU_ERROR_STATES)}")
    return IMU_ERROR_STATES[name]


def bias_rates_per_s(nav: Mapping[str, Any]) -> np.ndarray:
    """1/tau per bias [accelerometer x, y, z, gyro x, y, z]; zeros for random walks."""
    if nav.get("bias_model", "random_walk") == "random_walk":
        return np.zeros(6)
    return np.repeat([1.0 / float(nav["acc_bias_tau_s"]), 1.0 / float(nav["gyro_bias_tau_s"])], 3)


def bias_noise_psd(nav: Mapping[str, Any]) -> tuple[float, float]:
    """Driving-noise PSD of the accelerometer and gyro biases: sigma_*_bias_noise^2 for random
    walks, 2 sigma_b^2 / tau for Gauss-Markov biases."""
    if nav.get("bias_model", "random_walk") == "random_walk":
        return float(nav["sigma_acc_bias_noise"]) ** 2, float(nav["sigma_gyro_bias_noise"]) ** 2
    return (gauss_markov_psd(float(nav["acc_bias_instability"]), float(nav["acc_bias_tau_s"])),
            gauss_markov_psd(float(nav["gyro_bias_instability"]), float(nav["gyro_bias_tau_s"])))


def _per_state(nav: Mapping[str, Any], init: bool) -> np.ndarray:
    """The enabled IMU error states' initial sigmas (``init``) or random-walk noises, in the state
    order s_a (3), s_w (3), m_a (3), m_w (6), lever arm (3), time offset (1)."""
    def key(what: str) -> float:
        return float(nav[f"init_sigma_{what}" if init else f"sigma_{what}_noise"])
    vals = ([key("acc_scale")] * 3 + [key("gyro_scale")] * 3 + [key("acc_misalignment")] * 3
            + [key("gyro_misalignment")] * 6 + [key("lever_arm")] * 3 + [key("time_offset")])
    return np.asarray(vals[:imu_state_count(nav)], float)


def imu_error_noise_psd(nav: Mapping[str, Any]) -> np.ndarray:
    """Random-walk PSDs of the enabled IMU error states (the tail of q_psd)."""
    return _per_state(nav, False) ** 2


def imu_error_initial_sigma(nav: Mapping[str, Any]) -> np.ndarray:
    """Initial standard deviations of the enabled IMU error states (the tail of P_0's diagonal)."""
    return _per_state(nav, True)


def gauss_markov_warning(nav: Mapping[str, Any]) -> str | None:
    """A warning when nav.bias_model = "gauss_markov" meets a turn-on bias prior far above the
    instability: the Gauss-Markov bias reverts to zero with tau, so a turn-on bias the filter has
    learnt decays from its estimate between GNSS epochs and in an outage (measured: 15-s outage
    error 4.0 m vs 0.31 m with random-walk biases on the consumer part, docs/nav.md)."""
    if nav.get("bias_model", "random_walk") != "gauss_markov":
        return None
    ratio = max(float(nav["init_sigma_acc_bias"]) / float(nav["acc_bias_instability"]),
                float(nav["init_sigma_gyro_bias"]) / float(nav["gyro_bias_instability"]))
    if ratio <= 10.0:
        return None
    return (f"nav.bias_model = gauss_markov with an initial bias sigma {ratio:.0f} x the bias instability "
            "(nav.init_sigma_*_bias vs nav.*_bias_instability): the Gauss-Markov bias reverts to 0 with tau, "
            "so a turn-on bias of that size is pulled off its estimate; use it for a part whose turn-on bias "
            "is calibrated away, else nav.bias_model = random_walk (docs/nav.md \"IMU error model\")")
