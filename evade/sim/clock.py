"""The three clocks of a simulated drive.

* simulation time ``t_sim`` [s]: the plant's integration variable, true time since the start;
* GPS time: ``(week, t_gps)``, GPS week and time of week [s], which advances exactly with
  ``t_sim`` (the receiver and the OxTS are disciplined to it);
* logger clock ``t_log`` [s]: the MCAP ``log_time`` of the recording PC, a free-running oscillator
  with an offset and a constant frequency error, ``t_log = offset + (1 + drift_ppm 1e-6) t_sim``.

The replay maps GPS time back onto the logger clock through the time pulse (ch. 3.5.2); the drift
makes that mapping non-trivial, as on the real car.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WEEK_S = 604800.0


@dataclass(frozen=True)
class SimClock:
    """GPS and logger time as functions of simulation time."""

    gps_week: int = 1760              # GPS week of the start (1760 = Sep 2013, the thesis' tests)
    gps_tow_start_s: float = 302400.0  # GPS time of week at t_sim = 0 [s]
    log_offset_s: float = 1000.0       # logger clock at t_sim = 0 [s]
    drift_ppm: float = 20.0            # logger oscillator frequency error [ppm]

    def t_log(self, t_sim: np.ndarray | float) -> np.ndarray | float:
        """Logger clock: offset + (1 + drift) t_sim."""
        return self.log_offset_s + (1.0 + self.drift_ppm * 1e-6) * np.asarray(t_sim, dtype=np.float64)

    def gps(self, t_sim: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(t_gps time of week [s], week) at ``t_sim``, rolling over at the end of the week."""
        total = self.gps_tow_start_s + np.asarray(t_sim, dtype=np.float64)
        wk = np.floor(total / WEEK_S)
        return total - wk * WEEK_S, (self.gps_week + wk).astype(np.int64)
