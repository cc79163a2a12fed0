"""Velocity reference of ch. 6.3.1 and its stop logic.

The reference v_CG,ref is the initial speed integrated with piecewise-constant accelerations
(-5 m/s^2 for 0-0.8 s, -1.5 to 1.3 s, 0 to 3 s, -2 to 5 s, -8 after; steering and rolling
resistance neglected). The stop logic saturates the reference handed to the MPC at v_floor
(1 m/s), keeps the deceleration constant once standstill is reached within the prediction
horizon, and disables estimators and controller below v_disable (2 m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evade.errors import ProfileError


@dataclass(frozen=True)
class SpeedProfile:
    v0_mps: float
    phase_start_s: np.ndarray
    phase_accel_mps2: np.ndarray
    v_floor_mps: float
    v_disable_mps: float

    @staticmethod
    def from_profile(profile, v0_mps: float) -> "SpeedProfile":
        c = profile["speed_profile"]
        t = np.asarray(c["phase_start_s"], float)
        a = np.asarray(c["phase_accel_mps2"], float)
        if t.size == 0 or t.size != a.size or t[0] != 0.0 or np.any(np.diff(t) <= 0):
            raise ProfileError("speed_profile.phase_start_s must start at 0, increase strictly and have "
                               "as many entries as speed_profile.phase_accel_mps2")
        return SpeedProfile(float(v0_mps), t, a, c["v_ref_floor_mps"], c["v_disable_mps"])

    def raw(self, t_rel):
        """Reference speed at t_rel seconds after manoeuvre start, >= 0 (ch. 6.3.1)."""
        t_rel = np.maximum(np.asarray(t_rel, dtype=float), 0.0)
        ends = np.append(self.phase_start_s[1:], np.inf)
        dur = np.clip(t_rel[..., None] - self.phase_start_s, 0.0, ends - self.phase_start_s)
        return np.maximum(self.v0_mps + dur @ self.phase_accel_mps2, 0.0)

    def reference(self, t_rel):
        """The reference handed to the MPC: saturated at v_floor (stop logic)."""
        return np.maximum(self.raw(t_rel), self.v_floor_mps)

    def horizon(self, t_rel: float, ts: float, hp: int) -> np.ndarray:
        """v_ref at t + j T_s, j = 1..H_p."""
        return self.reference(t_rel + ts * np.arange(1, hp + 1))

    def standstill_in_horizon(self, t_rel: float, ts: float, hp: int) -> bool:
        """Stop logic: the (unsaturated) reference reaches the floor at the end of the horizon."""
        return bool(self.raw(t_rel + ts * hp) <= self.v_floor_mps)
