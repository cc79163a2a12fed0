"""Delayed GNSS measurements (ch. 3.5.2).

A GNSS solution valid at t_valid reaches the filter at t_avail = t_valid + T_t,GNSS (3.42). The
filter keeps a ring buffer of its recent states, covariances and IMU samples (one slot per IMU
sample, ``nav.delay_buffer_s`` long), which serves the three ways of handling the delay
(``nav.delay_mode``):

- ``ignore``: the measurement is applied at t_avail as if it were valid then;
- ``approx``: the sub-optimal update (3.43)-(3.46): residual and H from the buffered state at the
  validity time k-n, gain and covariance update with C_k,k-n = P_k^- (3.46), the correction applied
  to the current state;
- ``reprocess``: full reprocessing (ch. 3.5.2.1): roll back to the buffered slot of t_valid, update
  there, and re-run mechanisation and covariance prediction with the stored IMU samples up to now
  (evade.nav.eskf.repropagate). The result is the filter that had received the measurement on time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from evade.nav.eskf import N_ERR, repropagate
from evade.nav.ins import N_STATE, N_U


@dataclass
class StateBuffer:
    """Ring buffer of (t, x, P, u) per IMU sample; global sample counter ``k`` of the newest slot."""

    capacity: int
    n_state: int = N_STATE   # N_STATE, or N_STATE + 1 with the wheel-speed scale factor (evade.nav.aid)
    t: np.ndarray = field(init=False)
    x: np.ndarray = field(init=False)
    P: np.ndarray = field(init=False)
    u: np.ndarray = field(init=False)
    k: int = -1          # global index of the newest sample
    k_first: int = 0     # oldest global index that belongs to the current initialisation

    def __post_init__(self) -> None:
        self.t = np.full(self.capacity, np.nan)
        n_err = N_ERR + self.n_state - N_STATE
        self.x = np.zeros((self.capacity, self.n_state))
        self.P = np.zeros((self.capacity, n_err, n_err))
        self.u = np.zeros((self.capacity, N_U))

    def reset(self, k: int, t: float, x: np.ndarray, P: np.ndarray, u: np.ndarray) -> None:
        """Start a new initialisation at global sample k."""
        self.k = k
        self.k_first = k
        s = k % self.capacity
        self.t[s], self.x[s], self.P[s], self.u[s] = t, x, P, u

    def oldest(self) -> int:
        return max(self.k_first, self.k - self.capacity + 1)

    def slot(self, k: int) -> int:
        return k % self.capacity

    def find(self, t_valid: float) -> int | None:
        """Global index of the newest buffered sample with t <= t_valid (None if outside the buffer)."""
        lo = self.oldest()
        if self.k < lo or t_valid < self.t[self.slot(lo)]:
            return None
        # samples are time-ordered: binary search over global indices lo..k
        a, b = lo, self.k
        while a < b:
            m = (a + b + 1) // 2
            if self.t[self.slot(m)] <= t_valid:
                a = m
            else:
                b = m - 1
        return a

    def get(self, k: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        s = self.slot(k)
        return float(self.t[s]), self.x[s].copy(), self.P[s].copy(), self.u[s].copy()

    def put(self, k: int, x: np.ndarray, P: np.ndarray) -> None:
        s = self.slot(k)
        self.x[s] = x
        self.P[s] = P

    def reprocess_from(self, k_valid: int, q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt_nominal: float,
                       gap_var: np.ndarray) -> None:
        """Re-run the filter from the (already updated) slot k_valid to the newest sample;
        ``bias_rate_per_s`` the Gauss-Markov bias rates, ``gap_var`` the input variances of a gap
        (evade.nav.eskf.gap_noise_psd). With vehicle-motion updates to re-apply on the way:
        evade.nav.aid.repropagate_with_vehicle_updates."""
        if k_valid < self.k:
            repropagate(k_valid, self.k, q_psd, bias_rate_per_s, dt_nominal, gap_var, self.t, self.x, self.P, self.u)


def buffer_capacity(delay_buffer_s: float, sample_time_s: float) -> int:
    """Ring-buffer length in samples for ``nav.delay_buffer_s`` (at least two)."""
    return max(2, int(math.ceil(delay_buffer_s / sample_time_s)) + 2)
