"""The GNSS validity times of a drive that knows only when each solution arrived.

With a time pulse (``/gnss/pps`` + TIM-TP) or a GPS time base the decoders map each solution's
iTOW onto the logger clock (evade.timesync). Without (an evade drive without pulses, ROS 2
NavSatFix / NavPVT, which carry only a receive stamp), the decoders leave ``t_valid`` NaN and
:func:`assign_constant_delay` sets, after every decoder has finished,

    t_valid = t_avail - d                                                   (3.42, d constant)

with d from the profile (``time.gnss_delay = "profile"``: ``time.gnss_delay_fallback_s``) or
estimated from the drive (``"estimate"``: :func:`evade.timealign.gnss_delay_details`, GNSS
velocity vs the IMU; when that fails the profile's value, with a warning naming why).
``info["time_sync"]`` and the run log say which was used.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from evade.errors import DataError
from evade.runlog import RunLog

STAGE = "timesync"


def needs_delay(gnss: pd.DataFrame | None) -> bool:
    """A gnss table whose validity times are only known from arrival (t_valid absent or all NaN)."""
    if gnss is None or len(gnss) == 0:
        return False
    return "t_valid" not in gnss or not np.isfinite(gnss["t_valid"].to_numpy(np.float64)).any()


def _estimate(tables: dict[str, pd.DataFrame], profile: Any) -> tuple[dict[str, Any], list[str]]:
    """The estimated delay as info fields, and the parts that were left out (with why)."""
    from evade.timealign import gnss_delay_details

    imu = tables.get("imu")
    if imu is None or len(imu) == 0:
        raise DataError("the drive has no imu table to compare the GNSS velocity with")
    p = profile["time"]
    res = gnss_delay_details(tables["gnss"], imu, lever_arm_b_m=profile["mounting"]["r_imu_antenna_b_m"],
                             min_speed_mps=float(p["gnss_delay_min_speed_mps"]),
                             max_delay_s=float(p["gnss_delay_max_s"]))
    est = res.estimate
    if est.offset_s < 0:
        raise DataError(f"the estimate {est.offset_s:.3f} +- {est.sigma_s:.3f} s is negative (a GNSS "
                        "solution cannot arrive before it is valid): are the IMU times late?")
    parts = est.parts or (est,)
    fields = {"delay_s": float(est.offset_s), "delay_source": "estimated", "delay_sigma_s": float(est.sigma_s),
              "quantities": [q.as_dict() for q in parts],
              "not_combined": [q.as_dict() for q in res.reported]}
    if est.chi2_dof is not None:
        fields["chi2_dof"] = float(est.chi2_dof)
    notes = list(res.skipped.values())           # each message starts with its quantity
    return fields, notes


def assign_constant_delay(tables: dict[str, pd.DataFrame], info: dict[str, Any], profile: Any,
                          log: RunLog) -> None:
    """Set the gnss table's t_valid = t_avail - d in place and info["time_sync"] (see the module
    docstring) when the table needs it; otherwise leave both as the decoders made them."""
    gnss = tables.get("gnss")
    if not needs_delay(gnss):
        return
    p = profile["time"]
    d_profile = float(p["gnss_delay_fallback_s"])
    fields: dict[str, Any] = {"delay_s": d_profile, "delay_source": "profile", "delay_sigma_s": None,
                              "quantities": []}
    if p["gnss_delay"] == "estimate":
        try:
            fields, notes = _estimate(tables, profile)
        except DataError as exc:
            fields["estimate_error"] = str(exc)
            log.warning(STAGE, f"GNSS delay estimate failed ({exc}); using {d_profile:g} s from "
                        "time.gnss_delay_fallback_s", key="gnss_delay_estimate_failed")
        else:
            names = " + ".join(q["quantity"] for q in fields["quantities"])
            log.info(STAGE, f"GNSS delay {fields['delay_s']:.3f} +- {fields['delay_sigma_s']:.3f} s estimated "
                     f"from GNSS velocity vs IMU ({names}; time.gnss_delay = estimate)", key="gnss_delay_estimated")
            for n in notes:
                log.info(STAGE, f"GNSS delay estimate: not used: {n}", key="gnss_delay_part_skipped")
    if fields["delay_source"] == "profile":
        log.warning(STAGE, f"GNSS delay {d_profile:g} s from time.gnss_delay_fallback_s: the drive has no "
                    f"time pulse (t_valid = t_avail - {d_profile:g} s, constant delay assumed)",
                    key="gnss_delay_fallback")
    out = gnss.copy()
    out["t_valid"] = out["t_avail"].to_numpy(np.float64) - fields["delay_s"]
    tables["gnss"] = out
    prior = info.get("time_sync") or {}
    info["time_sync"] = {**{k: v for k, v in prior.items() if k not in ("mode", "delay_s")},
                         "mode": "constant delay", **fields}
