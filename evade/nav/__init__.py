"""Navigation filter (ch. 3): INS mechanisation + loosely coupled error-state Kalman filter with
lever arm, course aiding, GNSS delay handling, nominal/LWM/DR modes, m-frame and CG outputs.

Public API (docs/dev/interfaces.md, section evade.nav)::

    nav_df = evade.nav.run_nav(tables, profile, log, progress=None)
    nf = evade.nav.NavigationFilter(profile); nf.on_imu(t, f_b, w_b); nf.on_gnss(row); nf.state
    evade.nav.maneuver.to_m_frame(...); evade.nav.reference_m_frame(...); evade.nav.truth_m_frame(...)
"""

from evade.nav.filter import NavigationFilter, run_nav
from evade.nav.maneuver import (maneuver_origin_time, reference_m_frame, to_m_frame, truth_at_imu,
                                truth_m_frame)

__all__ = ["NavigationFilter", "run_nav", "maneuver_origin_time", "reference_m_frame", "truth_m_frame",
           "truth_at_imu", "to_m_frame"]
