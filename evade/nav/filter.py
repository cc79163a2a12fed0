"""The navigation filter of ch. 3 as one object (streaming) and as a replay over canonical tables.

:class:`NavigationFilter` runs INS mechanisation and covariance prediction per IMU sample
(numba kernels of evade.nav.eskf), initialises from GNSS velocity heading and accelerometer
levelling, and processes GNSS epochs with lever arm, course aiding, chi-square gate, the delay mode
of ``nav.delay_mode`` and the operating mode (nominal / LWM / DR, ch. 3.7.2) selected by the
manoeuvre flag. The replay of a drive's tables through it (``run_nav``, the ``nav.parquet``
table) is evade.nav.replay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from evade.consistency import chi2_quantile
from evade.covcheck import check_stack, covcheck_on
from evade.faults import GNSS_FORCED, GNSS_OUTAGE, IMU_GAP, FaultEvent
from evade.geo import dcm_from_euler, earth_rate_n, geodetic_add_ned, normal_gravity, quat_from_dcm
from evade.nav.aid import (AID_COUNTERS, VehicleAidSetup, VehicleUpdateLog, propagate_with_vehicle_rows,
                           repropagate_with_vehicle_updates, row_values, vehicle_aid_step)
from evade.nav.delay import StateBuffer, buffer_capacity
from evade.nav.eskf import (B_COURSE, B_POS, B_VEL, E_ATT, GAP_MIN_PERIODS, N_ERR, AidingSetup, GnssEpoch,
                            correct_state, gnss_update, propagate_block)
from evade.nav.gate import capped_factor, readmit_due, readmit_factor, scaled_nav_covariance
from evade.nav.imu_model import (bias_noise_psd, bias_rates_per_s, gauss_markov_warning, imu_error_initial_sigma,
                                 imu_error_noise_psd, imu_model_overridden, imu_state_count, resolve_imu_model)
from evade.nav.ins import I_BW, I_HEIGHT, I_LAT, I_POS, I_Q, I_VEL, N_STATE, N_U, U_F, U_W
from evade.nav.standstill import heading_realigned, standstill_start, standstill_update, vertical_lever_arm
from evade.runlog import RunLog

STAGE = "nav"
ERR_NAMES = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw",
             "bias_f_x", "bias_f_y", "bias_f_z", "bias_w_x", "bias_w_y", "bias_w_z")
SCALE_NAME = "wheel_scale"   # the 16th error state's name (nav.wheel_aiding; column wheel_scale, sigma_wheel_scale)
# the IMU error states' names (nav.imu_error_states; columns NAME and sigma_NAME), in state order
IMU_ERR_NAMES = (tuple(f"scale_{s}_{a}" for s in "fw" for a in "xyz")
                 + tuple(f"misalign_f_{a}" for a in ("xy", "xz", "yz"))
                 + tuple(f"misalign_w_{a}" for a in ("xy", "xz", "yx", "yz", "zx", "zy"))
                 + tuple(f"lever_arm_corr_{a}" for a in "xyz") + ("time_offset",))


def process_noise_psd(nav: Mapping[str, Any], scale_state: bool = False) -> np.ndarray:
    """Diagonal of Q (C.30): [n_a, n_w, n_ba, n_bw] variances per axis (Table C.1; the bias PSDs
    of evade.nav.imu_model.bias_noise_psd), with the wheel-speed scale-factor slot its random walk
    (W_SW), and with the IMU error states theirs."""
    q_ba, q_bw = bias_noise_psd(nav)
    q = np.repeat([nav["sigma_acc_noise"] ** 2, nav["sigma_gyro_noise"] ** 2, q_ba, q_bw], 3).astype(float)
    n_imu = imu_state_count(nav)
    if scale_state or n_imu:
        q = np.append(q, float(nav["sigma_wheel_scale_noise"]) ** 2)
    return np.append(q, imu_error_noise_psd(nav)) if n_imu else q


def initial_covariance(nav: Mapping[str, Any], static_aligned: bool, scale_state: bool = False) -> np.ndarray:
    """P_0 from the profile's init_sigma_* keys (the thesis does not state its P_0)."""
    n_imu = imu_state_count(nav)
    sig = np.concatenate([nav["init_sigma_pos_m"], [nav["init_sigma_vel_mps"]] * 3, nav["init_sigma_att_rad"],
                          [nav["init_sigma_acc_bias"]] * 3,
                          [nav["init_sigma_gyro_bias_static" if static_aligned else "init_sigma_gyro_bias"]] * 3]
                         + ([[nav["init_sigma_wheel_scale"]]] if scale_state or n_imu else [])
                         + ([imu_error_initial_sigma(nav)] if n_imu else []))
    return np.diag(np.asarray(sig, float) ** 2)


def speed_slope(t: np.ndarray, speed: np.ndarray, sigma_speed: float) -> tuple[float, float]:
    """Least-squares slope of the GNSS speed over time (the along-track acceleration for the
    levelling) and its standard error sigma / sqrt(sum (t - mean t)^2), for white speed noise."""
    dt = t - t.mean()
    sxx = float(dt @ dt)
    if len(t) < 2 or sxx <= 0.0:
        return 0.0, math.inf
    return float(dt @ (speed - speed.mean()) / sxx), sigma_speed / math.sqrt(sxx)


def level_attitude(f_mean_b: np.ndarray, a_kin_b: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) from the mean specific force minus the kinematic acceleration (levelling):
    f^b = a^b - g^b with g^b = g[-sin(theta), sin(phi)cos(theta), cos(phi)cos(theta)] (3.5)."""
    fx, fy, fz = f_mean_b - a_kin_b
    roll = math.atan2(-fy, -fz)
    pitch = math.atan2(fx, math.hypot(fy, fz))
    return roll, pitch


@dataclass(frozen=True)
class FilterSetup:
    """The filter's fixed configuration, derived from the profile once."""

    nav: Mapping[str, Any]        # the profile's nav section
    r_ant_b: np.ndarray           # lever arm IMU -> GNSS antenna, b-frame [m] (mounting.r_imu_antenna_b_m)
    dt_nominal: float             # IMU sample interval [s] (nav.sample_time_s, or the drive's)
    q_psd: np.ndarray             # diagonal of Q (C.30)
    gate: dict[int, float]        # chi-square gate per degrees of freedom (nav.gate_probability)
    delay_mode: str               # ignore | approx | reprocess (ch. 3.5.2)
    aiding: AidingSetup           # the part evade.nav.eskf.gnss_update reads
    vehicle: VehicleAidSetup      # vehicle-motion aiding (evade.nav.aid)
    scale_state: bool             # the state carries the wheel-speed scale factor (I_SW, E_SW)
    bias_rate_per_s: np.ndarray   # 1/tau of the Gauss-Markov biases, 0 for random walks (evade.nav.imu_model)
    n_imu: int                    # IMU error states after the wheel-speed slot (nav.imu_error_states)
    gap_var: np.ndarray           # [sigma_f^2, sigma_w^2] of the unknown input over an IMU gap (eskf.gap_noise_psd)

    @property
    def n_state(self) -> int:
        return N_STATE + int(self.scale_state or self.n_imu > 0) + self.n_imu

    @property
    def n_err(self) -> int:
        return self.n_state - 1

    @classmethod
    def from_profile(cls, profile: Any, sample_time_s: float | None = None,
                     scale_state: bool | None = None) -> FilterSetup:
        """``scale_state`` None: the scale factor is a state exactly when nav.wheel_aiding is on."""
        nav = profile["nav"]
        if nav.get("imu_model", "custom") != "custom":     # a sensor profile sets the keys left at their defaults
            from evade.profile import defaults
            nav = resolve_imu_model(nav, defaults()["nav"])
        r_ant_b = np.asarray(profile["mounting"]["r_imu_antenna_b_m"], float)
        gate = {m: float(chi2_quantile(nav["gate_probability"], m)) for m in (1, 2, 3)}
        aiding = AidingSetup(r_ant_b, gate[1], gate[3], float(nav["course_yaw_rate_max_rad_s"]),
                             float(nav["course_speed_min_mps"]))
        dt = float(nav["sample_time_s"] if sample_time_s is None else sample_time_s)
        scale = bool(nav["wheel_aiding"]) if scale_state is None else bool(scale_state)
        return cls(nav, r_ant_b, dt, process_noise_psd(nav, scale), gate, nav["delay_mode"], aiding,
                   VehicleAidSetup.from_profile(profile, gate), scale, bias_rates_per_s(nav), imu_state_count(nav),
                   np.array([float(nav["imu_gap_sigma_acc_mps2"]) ** 2, float(nav["imu_gap_sigma_gyro_radps"]) ** 2]))


@dataclass
class Solution:
    """The propagated solution: state and covariance after the newest IMU sample."""

    x: np.ndarray = field(default_factory=lambda: np.zeros(N_STATE))
    P: np.ndarray = field(default_factory=lambda: np.zeros((N_ERR, N_ERR)))
    t: float = -math.inf              # time of the newest IMU sample passed in
    u: np.ndarray | None = None       # that sample [f_b, w_b]
    k: int = -1                       # global index of the newest propagated sample
    initialised: bool = False
    maneuver: bool = False            # the operating mode's manoeuvre flag (ch. 3.7.2)
    n_fed: int = 0                    # IMU rows passed in (incl. skipped), for run_nav's row index
    segment: int = -1                 # initialisation counter (history segments)
    standstill: bool = False          # nav.standstill_solution: running until the motion initialisation
    heading_aligned: bool = True      # False while the standstill solution's heading is unknown


@dataclass
class InitWindow:
    """What the initialisation collects: the IMU window, GNSS speeds, static alignment."""

    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    u: np.ndarray = field(default_factory=lambda: np.zeros((0, N_U)))
    static_since: float | None = None           # validity time since which the car stands
    static_bias_w: np.ndarray | None = None     # gyro bias from the static alignment
    speed_hist: list[tuple[float, float]] = field(default_factory=list)   # (t_valid, horizontal speed)


@dataclass
class GnssBookkeeping:
    """Per-drive bookkeeping of the GNSS epochs: outages, the gate's reject streak, course aiding."""

    last_t: float | None = None             # validity time of the newest usable epoch
    interval_s: float = math.inf            # time from the usable epoch before it to the newest one
    consecutive_rejects: int = 0            # position blocks rejected in a row
    reject_streak: int = 0                  # epochs with a rejected position or velocity block in a row
    last_clean_t: float = -math.inf         # validity time of the newest epoch without such a rejection
    last_epoch_t: float = -math.inf         # validity time of the newest epoch the gate tested
    last_applied_t_valid: float = -math.inf
    t_turning: float = -math.inf            # newest IMU time with |yaw rate| above course_yaw_rate_max


@dataclass
class VehicleBookkeeping:
    """The vehicle-motion updates applied within the ring buffer (re-applied when a delayed GNSS
    epoch is reprocessed before them) and the time of the newest one (nav.vehicle_aid_rate_hz)."""

    applied: VehicleUpdateLog                 # at their global samples k
    last_t: float = -math.inf


class NavigationFilter:
    """Streaming navigation filter: ``on_imu(t, f_b, w_b)``, ``on_gnss(row)``, ``state``.

    ``set_maneuver(active)`` switches the operating mode (ch. 3.7.2). GNSS rows are mappings with the
    canonical ``gnss`` columns (t_valid, t_avail, lat, lon, height, vel_n/e/d, course, h_acc, v_acc,
    s_acc, course_acc, fix_type, num_sv, valid); each must be passed once all IMU samples up to its
    t_avail have been passed.
    """

    def __init__(self, profile: Any, log: RunLog | None = None, record_history: bool = False,
                 sample_time_s: float | None = None, scale_state: bool = False) -> None:
        """``scale_state``: carry the wheel-speed scale factor (I_SW, E_SW) for ``on_vehicle``'s
        wheel row; run_nav passes it when nav.wheel_aiding is on and the drive has the rear wheel
        speeds. Without it the filter is the thesis' 15-state one (the NHC and ZUPT rows still work)."""
        self.setup = FilterSetup.from_profile(profile, sample_time_s, scale_state)
        self.log = log if log is not None else RunLog()
        self.buf = StateBuffer(buffer_capacity(self.setup.nav["delay_buffer_s"], self.setup.dt_nominal),
                               self.setup.n_state)
        self.sol = Solution(x=np.zeros(self.setup.n_state), P=np.zeros((self.setup.n_err, self.setup.n_err)))
        self.init = InitWindow()
        self.gnss = GnssBookkeeping()
        self.veh = VehicleBookkeeping(VehicleUpdateLog(self.buf.capacity + 8))
        self.check_cov = covcheck_on(profile)        # debug.check_covariance (evade.covcheck)
        warn = gauss_markov_warning(self.setup.nav)
        if warn:
            self.log.warning(STAGE, warn, key="bias_model")
        if self.setup.nav.get("imu_model", "custom") != "custom":
            from evade.profile import defaults
            kept = imu_model_overridden(profile["nav"], defaults()["nav"])
            self.log.info(STAGE, f"nav.imu_model = {self.setup.nav['imu_model']}: sensor profile applied"
                          + (f"; kept from the profile (not at their defaults): {', '.join(kept)}" if kept else ""),
                          key="imu_model")
        self.bridge_nodes = np.zeros(0)       # times of evade.nav.bridge's nodes in IMU gaps
        # final (after all reprocessing) a-posteriori t, x, P, u per propagated sample, collected as
        # samples leave the ring buffer, with a segment number per initialisation (smoother input)
        self.history: dict[str, list[np.ndarray]] | None = (
            {"t": [], "x": [], "P": [], "u": [], "seg": []} if record_history else None)

    # the solution's public parts (read-only views of self.sol and self.setup)
    cfg = property(lambda self: self.setup.nav, doc="the profile's nav section")
    x = property(lambda self: self.sol.x, doc="state (layout of evade.nav.ins) after the newest sample")
    P = property(lambda self: self.sol.P, doc="error-state covariance (layout of evade.nav.eskf)")
    t = property(lambda self: self.sol.t, doc="time of the newest IMU sample passed in")
    initialised = property(lambda self: self.sol.initialised)

    # ------------------------------------------------------------------ history (offline smoother)
    def _history_take(self, k_lo: int, k_hi: int) -> None:
        if self.history is None or k_hi < k_lo:
            return
        s = np.arange(k_lo, k_hi + 1) % self.buf.capacity
        h = self.history
        h["t"].append(self.buf.t[s].copy())
        h["x"].append(self.buf.x[s].copy())
        h["P"].append(self.buf.P[s].copy())
        h["u"].append(self.buf.u[s].copy())
        h["seg"].append(np.full(len(s), self.sol.segment))

    def flush_history(self) -> None:
        """Move the samples still in the ring buffer into the history (at the end of a drive and
        before a re-initialisation: nothing can change them any more)."""
        if self.history is not None and self.sol.initialised:
            self._history_take(self.buf.oldest(), self.buf.k)

    def history_arrays(self) -> dict[str, np.ndarray]:
        """The history as arrays: t (N,), x (N, N_STATE), P (N, N_ERR, N_ERR), u (N, N_U), seg (N,)."""
        h = self.history or {"t": [], "x": [], "P": [], "u": [], "seg": []}
        ns, ne = self.setup.n_state, self.setup.n_err
        shapes = {"t": (0,), "x": (0, ns), "P": (0, ne, ne), "u": (0, N_U), "seg": (0,)}
        return {k: np.concatenate(v) if v else np.zeros(shapes[k]) for k, v in h.items()}

    # ------------------------------------------------------------------ state
    @property
    def mode(self) -> str:
        if not self.sol.initialised:
            return "init"
        if self.sol.maneuver and self.setup.nav["maneuver_mode"] in ("lwm", "dr"):
            return self.setup.nav["maneuver_mode"]
        return "nominal"

    @property
    def state(self) -> dict[str, Any]:
        return {"t": self.sol.t, "x": self.sol.x.copy(), "P": self.sol.P.copy(), "mode": self.mode,
                "initialised": self.sol.initialised}

    def set_maneuver(self, active: bool) -> None:
        self.sol.maneuver = bool(active)

    def initialise(self, x: np.ndarray, P: np.ndarray) -> None:
        """Start filtering from a given state (layout of evade.nav.ins) and covariance at the time
        of the newest IMU sample (instead of the automatic GNSS/levelling initialisation)."""
        if self.sol.u is None:
            raise ValueError("NavigationFilter.initialise: pass at least one IMU sample first")
        self.flush_history()
        x, P = np.asarray(x, float), np.asarray(P, float)
        if len(x) == N_STATE and self.setup.n_state > N_STATE:   # a 16-entry state: the extra states 0,
            tail = np.diag(initial_covariance(self.setup.nav, False, self.setup.scale_state))[N_ERR:]   # P_0 of the profile
            x = np.append(x, np.zeros(self.setup.n_state - N_STATE))
            P = np.pad(P, ((0, len(tail)), (0, len(tail))))
            P[N_ERR:, N_ERR:] = np.diag(tail)
        self.sol.x = x.copy()
        self.sol.P = P.copy()
        self.sol.k += 1
        self.sol.segment += 1
        self.buf.reset(self.sol.k, self.sol.t, self.sol.x, self.sol.P, self.sol.u)
        self.sol.initialised = True
        self.sol.standstill = False
        self.sol.heading_aligned = True
        self.gnss.last_applied_t_valid = -math.inf
        self.gnss.consecutive_rejects = 0
        self.gnss.reject_streak = 0
        self.gnss.last_clean_t = -math.inf
        self.gnss.last_epoch_t = -math.inf
        self.veh.applied.clear()

    # ------------------------------------------------------------------ IMU
    def on_imu(self, t: float, f_b, w_b) -> None:
        u = np.concatenate([np.asarray(f_b, float), np.asarray(w_b, float)])[None, :]
        self.feed_imu(np.array([float(t)]), u)

    def feed_imu(self, t: np.ndarray, u: np.ndarray, out_x: np.ndarray | None = None,
                 out_sig: np.ndarray | None = None) -> None:
        """Propagate over IMU samples t (n,), u (n, 6) = [f_x, f_y, f_z, w_x, w_y, w_z] (b-frame).

        Rows of out_x/out_sig (when given) receive the state and sigmas after each sample; rows
        before the initialisation are left untouched (NaN in run_nav).
        """
        n = len(t)
        t = np.ascontiguousarray(t, float)
        u = np.ascontiguousarray(u, float)
        if out_x is None:
            out_x = np.full((n, self.setup.n_state), np.nan)
            out_sig = np.full((n, self.setup.n_err), np.nan)
        if self.sol.initialised and self.sol.standstill:
            self._window_add(t, u)         # the motion initialisation still needs the window
        i = 0
        while i < n:
            if not self.sol.initialised:
                self._window_add(t[i:], u[i:])
                self.sol.t, self.sol.u = float(t[-1]), u[-1].copy()
                self.sol.n_fed += n - i
                return
            k_old = self.sol.k
            snap = self._history_snapshot(k_old, n - i)
            n_done, gaps = propagate_block(self.sol.x, self.sol.P, self.sol.u, self.sol.t, t[i:], u[i:], self.setup.q_psd,
                                           self.setup.bias_rate_per_s, self.setup.dt_nominal, self.setup.gap_var,
                                           self.setup.nav["imu_gap_max_s"], self.sol.k + 1,
                                           self.buf.t, self.buf.x, self.buf.P, self.buf.u,
                                           out_x[i:], out_sig[i:])
            if gaps:
                logged = self._log_bridged_gaps(t[i:i + n_done])
                if logged:
                    self.log.count("nav.imu_gaps_bridged", logged)
            if self.check_cov and n_done:
                sl = np.arange(k_old + 1, k_old + n_done + 1) % self.buf.capacity
                check_stack(self.buf.P[sl], self.buf.t[sl], STAGE, "IMU propagation")
            self._history_commit(snap, k_old, n_done)
            self._advance(t[i:], u[i:], out_x[i:], n_done)
            i += n_done
            if i >= n:
                break
            dt = t[i] - self.sol.t
            if dt <= 0.0:
                self.log.count("nav.imu_non_monotonic")
                out_x[i] = self.sol.x
                out_sig[i] = np.sqrt(np.maximum(np.diag(self.sol.P), 0.0))
                self.sol.n_fed += 1
                i += 1
            else:
                self.log.fault(FaultEvent(IMU_GAP, "imu", self.sol.t, float(t[i]), 1,
                                          f"IMU gap of {dt:.3f} s (> nav.imu_gap_max_s = "
                                          f"{self.setup.nav['imu_gap_max_s']} s): re-initialising", STAGE),
                               level="warning", key="imu_gap_reinit", t=float(t[i]))
                self.log.count("nav.reinit")
                self.flush_history()
                self.sol.initialised = False
                self.sol.standstill = False
                self.init = InitWindow(static_bias_w=self.init.static_bias_w)   # the static bias is kept

    def feed_imu_with_vehicle(self, t: np.ndarray, u: np.ndarray, out_x: np.ndarray, out_sig: np.ndarray,
                              row_end: np.ndarray, row_t: np.ndarray, row_v: np.ndarray,
                              maneuver: np.ndarray) -> tuple[int, int]:
        """feed_imu(t, u) with the ``vehicle`` rows j passed to on_vehicle after the first
        row_end[j] samples (row_t, row_v: evade.nav.aid.vehicle_table_arrays; maneuver: the
        manoeuvre flag at each row), in one compiled call (propagate_with_vehicle_rows): the
        samples and CAN rows between two GNSS epochs, with the same results as the calls one event
        at a time. Returns (samples done, rows done). It does nothing, (0, 0), where only those
        calls apply (:meth:`vehicle_batches`), and stops before an IMU gap or a sample out of
        order, from where the caller goes on with feed_imu and on_vehicle."""
        if not self.vehicle_batches():
            return 0, 0
        n = len(t)
        if n >= self.buf.capacity:      # the history's snapshot holds one buffer's worth: fewer rows
            r = int(np.searchsorted(row_end, self.buf.capacity - 1, side="right"))
            if r == 0:
                return 0, 0
            row_end, row_t, row_v, maneuver = row_end[:r], row_t[:r], row_v[:r], maneuver[:r]
            n = int(row_end[-1])
            t, u, out_x, out_sig = t[:n], u[:n], out_x[:n], out_sig[:n]
        k_old = self.sol.k
        snap = self._history_snapshot(k_old, n)
        a = self.veh.applied
        counts = np.zeros(len(AID_COUNTERS), np.int64)
        n_done, rows_done, gaps, self.veh.last_t, a.n = propagate_with_vehicle_rows(
            self.setup.vehicle, self.sol.x, self.sol.P, self.sol.u, self.sol.t, k_old, t, u, self.setup.q_psd,
            self.setup.bias_rate_per_s, self.setup.dt_nominal, self.setup.gap_var, self.setup.nav["imu_gap_max_s"],
            self.buf.t, self.buf.x, self.buf.P, self.buf.u, out_x, out_sig, row_end, row_t, row_v, maneuver,
            self.veh.last_t, a.k, a.y, a.var, a.flags, a.scalars, a.n, self.setup.delay_mode == "reprocess", counts)
        if gaps:
            logged = self._log_bridged_gaps(t[:n_done])
            if logged:
                self.log.count("nav.imu_gaps_bridged", logged)
        self._history_commit(snap, k_old, n_done)
        self._advance(t, u, out_x, n_done)
        self._count_vehicle_rows(counts)
        if rows_done:
            self.sol.maneuver = bool(maneuver[rows_done - 1])
        return n_done, rows_done

    def _count_vehicle_rows(self, counts: np.ndarray) -> None:
        """The run-log counters vehicle_aid_step tallied (evade.nav.aid.AID_COUNTERS)."""
        for name, c in zip(AID_COUNTERS, counts.tolist()):
            if c:
                self.log.count(f"nav.{name}", c)

    def vehicle_batches(self) -> bool:
        """Whether feed_imu_with_vehicle runs: an initialised filter, not at standstill (whose
        initialisation window is fed sample by sample), the vehicle aids on, and no per-step
        covariance check (debug.check_covariance checks after every vehicle update)."""
        return (self.sol.initialised and not self.sol.standstill and not self.check_cov
                and self.setup.vehicle.any)

    def _history_snapshot(self, k_old: int, n: int):
        """nav.smoother = rts: the buffer slots that n samples after sample k_old overwrite and that
        hold samples which have left the buffer window (final): (lo, hi, copies), else None."""
        if self.history is None:
            return None
        lo = max(self.buf.k_first, k_old + 1 - self.buf.capacity)
        hi = k_old + n - self.buf.capacity
        if hi < lo:
            return None
        sl = np.arange(lo, hi + 1) % self.buf.capacity
        return lo, hi, (self.buf.t[sl].copy(), self.buf.x[sl].copy(), self.buf.P[sl].copy(), self.buf.u[sl].copy())

    def _history_commit(self, snap, k_old: int, n_done: int) -> None:
        """Append to the history the snapshot's samples that n_done samples have overwritten."""
        if snap is None:
            return
        lo, hi, arrays = snap
        m = min(hi, k_old + n_done - self.buf.capacity) - lo + 1
        if m > 0:
            for key, a in zip(("t", "x", "P", "u"), arrays):
                self.history[key].append(a[:m])
            self.history["seg"].append(np.full(m, self.sol.segment))

    def _advance(self, t: np.ndarray, u: np.ndarray, out_x: np.ndarray, n_done: int) -> None:
        """The solution's sample counter, time and input after the first n_done samples t, u."""
        if not n_done:
            return
        if self.setup.nav["course_straight_s"] > 0.0:   # only the windowed course check needs it
            self._note_turning(t[:n_done], u[:n_done], out_x[:n_done])
        self.sol.k += n_done
        self.buf.k = self.sol.k
        self.sol.t, self.sol.u = float(t[n_done - 1]), u[n_done - 1].copy()
        self.sol.n_fed += n_done

    def set_bridge_nodes(self, t_nodes: np.ndarray) -> None:
        """The times of the nodes evade.nav.bridge put into IMU gaps: the intervals that end or
        start at one belong to a gap the bridge has already logged (one event per gap)."""
        self.bridge_nodes = np.sort(np.asarray(t_nodes, float))

    def _is_bridge_node(self, t: np.ndarray) -> np.ndarray:
        nodes = self.bridge_nodes
        if not len(nodes):
            return np.zeros(len(t), bool)
        j = np.minimum(np.searchsorted(nodes, t), len(nodes) - 1)
        return nodes[j] == t

    def _log_bridged_gaps(self, t: np.ndarray) -> int:
        """A fault event per IMU gap propagate_block bridged in the samples ``t`` it has just run
        (at least two samples missing, as it counts them), with its span; how many."""
        t_prev = self.sol.t
        ends = np.r_[t_prev, t]
        dt = np.diff(ends)
        gaps = np.flatnonzero(dt > GAP_MIN_PERIODS * self.setup.dt_nominal)
        node = self._is_bridge_node(ends)
        gaps = gaps[~(node[gaps] | node[gaps + 1])]
        for j in gaps:
            t0 = t_prev if j == 0 else float(t[j - 1])
            self.log.fault(FaultEvent(IMU_GAP, "imu", t0, float(t[j]), 1,
                                      f"IMU gap of {t[j] - t0:.3f} s bridged (<= nav.imu_gap_max_s = "
                                      f"{self.setup.nav['imu_gap_max_s']} s): the input interpolated, "
                                      "the covariance grown by nav.imu_gap_sigma_*", STAGE))
        return len(gaps)

    def _note_turning(self, t: np.ndarray, u: np.ndarray, x: np.ndarray) -> None:
        """Remember the newest sample whose yaw rate exceeds the course-aiding threshold (3.47)."""
        rate = np.abs(yaw_rate_n_rows(x, u))
        over = np.flatnonzero(rate > self.setup.nav["course_yaw_rate_max_rad_s"])
        if len(over):
            self.gnss.t_turning = float(t[over[-1]])

    def _driving_straight(self, t_valid: float) -> bool:
        """Course aiding allowed for an epoch valid at ``t_valid``: no yaw rate above the threshold
        from ``course_straight_s`` before it up to the newest IMU sample (evade's addition to the
        instantaneous check of (3.47), which the thesis applies at the one sample t_valid: the
        course lags the heading by the sideslip angle, which decays only after the car has stopped
        turning)."""
        return self.gnss.t_turning < t_valid - self.setup.nav["course_straight_s"]

    def _window_add(self, t: np.ndarray, u: np.ndarray) -> None:
        keep_from = t[-1] - self.setup.nav["init_window_s"]
        wt = np.concatenate([self.init.t, t])
        wu = np.concatenate([self.init.u, u])
        sel = wt >= keep_from
        self.init.t, self.init.u = wt[sel], wu[sel]

    # ------------------------------------------------------------------ GNSS
    def _gnss_usable(self, row: Mapping[str, Any]) -> bool:
        cfg = self.setup.nav
        for c in ("t_avail", "lat", "lon", "height", "vel_n", "vel_e", "vel_d"):
            v = row.get(c)
            if v is None or not math.isfinite(v):
                return False
        valid = row.get("valid")
        if valid is not None and not bool(valid):
            return False
        fix = row.get("fix_type")
        if fix is not None and math.isfinite(fix) and fix < cfg["gnss_min_fix_type"]:
            return False
        nsv = row.get("num_sv")
        if nsv is not None and math.isfinite(nsv) and nsv < cfg["gnss_min_num_sv"]:
            return False
        return True

    def on_gnss(self, row: Mapping[str, Any]) -> dict[str, Any] | None:
        """Process one GNSS epoch; returns its innovations/NIS/gate report (None when not used)."""
        t_avail = float(row["t_avail"])
        t_valid = float(row.get("t_valid", np.nan))
        if not math.isfinite(t_valid):
            t_valid = t_avail
        if not self._gnss_usable(row):
            self.log.count("nav.gnss_unusable")
            return None
        if self.gnss.last_t is not None and t_valid - self.gnss.last_t > self.setup.nav["gnss_outage_s"]:
            self.log.fault(FaultEvent(GNSS_OUTAGE, "gnss", self.gnss.last_t, t_valid, 0,
                                      f"GNSS outage of {t_valid - self.gnss.last_t:.2f} s (no usable epoch): "
                                      "inertial navigation only", STAGE), level="warning")
        self.gnss.interval_s = math.inf if self.gnss.last_t is None else t_valid - self.gnss.last_t
        self.gnss.last_t = t_valid
        speed = math.hypot(row["vel_n"], row["vel_e"])
        if not self.sol.initialised or self.sol.standstill:
            self.init.speed_hist = [h for h in self.init.speed_hist if h[0] >= t_valid - self.setup.nav["init_window_s"]]
            self.init.speed_hist.append((t_valid, speed))
            was_standstill = self.sol.standstill
            self._try_initialise(row, t_valid, speed)
            if not (was_standstill and self.sol.standstill):
                return None                 # not yet, or just (re-)initialised from this epoch
            if not self.sol.heading_aligned and speed >= self.setup.nav["standstill_heading_speed_mps"]:
                self._standstill_realign(row, t_valid)
                return None
        mode = self.mode
        if mode == "dr":
            self.log.count("nav.gnss_discarded_dr")
            return None
        # the state the measurement refers to
        if self.setup.delay_mode == "ignore":
            k_v, t_kv, x_v, P_v, u_v, tau = self.sol.k, self.sol.t, self.sol.x.copy(), self.sol.P.copy(), self.sol.u.copy(), 0.0
        else:
            k_v = self.buf.find(t_valid)
            if k_v is None:
                self.log.count("nav.gnss_too_old")
                return None
            if self.setup.delay_mode == "reprocess" and t_valid < self.gnss.last_applied_t_valid:
                # re-propagation would drop the later update already in the buffer
                self.log.count("nav.gnss_out_of_order")
                return None
            t_kv, x_v, P_v, u_v = self.buf.get(k_v)
            tau = max(0.0, t_valid - t_kv)
        report = self._update(row, mode, k_v, x_v, P_v, u_v, tau, t_valid)
        if self.check_cov:   # with reprocessing also every re-propagated step from the updated one on
            ks = (np.arange(k_v, self.sol.k + 1) if self.setup.delay_mode == "reprocess" and k_v is not None
                  else np.array([self.sol.k]))
            sl = ks % self.buf.capacity
            check_stack(np.concatenate([self.buf.P[sl], self.sol.P[None]]),
                        np.concatenate([self.buf.t[sl], [t_valid]]), STAGE, "GNSS update")
        report["t_valid"], report["t_avail"] = t_valid, t_avail
        return report

    def _update(self, row, mode, k_v, x_v, P_v, u_v, tau, t_valid) -> dict[str, Any]:
        """Gate and update (evade.nav.eskf.gnss_update), then apply per delay mode."""
        cfg = self.setup.nav
        sp, sv, sc = self._noise(row, mode)
        meas = np.array([row["lat"], row["lon"], row["height"], row["vel_n"], row["vel_e"], row["vel_d"],
                         row.get("course", np.nan)], float)
        C = self.sol.P if self.setup.delay_mode == "approx" else P_v          # (3.46): C_k,k-n = P_k^-
        force = self.gnss.consecutive_rejects >= cfg["gate_max_consecutive"]
        course_on = (cfg["course_aiding"] and not self.sol.standstill
                     and (cfg["course_straight_s"] <= 0.0 or self._driving_straight(t_valid)))
        epoch = GnssEpoch(meas, sp, sv, sc, tau, normal_gravity(x_v[I_LAT], x_v[I_HEIGHT]), bool(course_on),
                          bool(force))
        aligned = self.sol.heading_aligned       # standstill solution: the vertical lever arm only
        aiding = self.setup.aiding if aligned else self.setup.aiding._replace(
            r_ant_b_m=vertical_lever_arm(self.setup.r_ant_b))
        res = gnss_update(x_v, C, u_v, epoch, aiding)
        if not aligned and res.n_used:
            res = standstill_update(res, x_v, C, u_v, sp, sv, self.setup.r_ant_b)
        nis_b, acc, m = res.nis_blocks, res.accepted, res.n_used
        report: dict[str, Any] = {"innov": res.innov, "nis": res.nis, "gated": False, "updated": m > 0,
                                  "course_aided": bool(acc[B_COURSE])}
        if nis_b[B_POS] > self.setup.gate[3]:
            if force:
                self.log.fault(FaultEvent(GNSS_FORCED, "gnss", t_valid, t_valid, self.gnss.consecutive_rejects,
                                          f"{self.gnss.consecutive_rejects} consecutive GNSS positions rejected by "
                                          "the gate: accepting this one (the filter, not the receiver, is assumed "
                                          "off)", STAGE), level="warning", key="gate_forced")
                self.gnss.consecutive_rejects = 0
            else:
                self.gnss.consecutive_rejects += 1
        else:
            self.gnss.consecutive_rejects = 0
        for j, name in ((B_POS, "pos"), (B_VEL, "vel"), (B_COURSE, "course")):
            if math.isfinite(nis_b[j]) and not acc[j]:
                report["gated"] = True
                self.log.count(f"nav.gnss_rejected_{name}")
        report["nis_formed"], report["n_formed"] = res.nis_formed, res.n_formed
        if acc[B_COURSE]:
            self.log.count("nav.course_updates")
        due = readmit_due(self.gnss, res, t_valid, cfg["gate_readmit"], cfg["gnss_outage_s"],
                          int(cfg["readmit_tracking_epochs"]))
        f = (capped_factor(readmit_factor(res, x_v, C, u_v, sp, sv, aiding.r_ant_b_m), C,
                           cfg["readmit_max_sigma_pos_m"]) if due else 1.0)
        report["inflation"] = f
        if m == 0 and f == 1.0:
            return report
        if m:
            self.log.count("nav.gnss_updates")
        P_post = res.P
        if f > 1.0:
            self.log.count("nav.gate_inflations")
            P_post = scaled_nav_covariance(res.P, f)
        if self.setup.delay_mode == "reprocess":
            self.buf.put(k_v, correct_state(x_v, res.dx), P_post)
            self._reprocess_from(k_v)
            s = self.buf.slot(self.sol.k)
            self.sol.x[:] = self.buf.x[s]
            self.sol.P[:, :] = self.buf.P[s]
        else:   # ignore: H, dy from now; approx (3.43)-(3.45): H, dy from k-n, gain with C = P_k^-
            self.sol.x[:] = correct_state(self.sol.x, res.dx)
            self.sol.P[:, :] = P_post
            self.buf.put(self.sol.k, self.sol.x, self.sol.P)
        self.gnss.last_applied_t_valid = t_valid
        return report

    # ------------------------------------------------------------------ vehicle motion (evade.nav.aid)
    def _reprocess_from(self, k_v: int) -> None:
        """Full reprocessing from the updated slot k_v (ch. 3.5.2.1), re-applying the vehicle-motion
        updates made after it at their own samples (their residuals from the re-run states)."""
        b, a = self.buf, self.veh.applied
        if a.n == 0:
            b.reprocess_from(k_v, self.setup.q_psd, self.setup.bias_rate_per_s, self.setup.dt_nominal,
                             self.setup.gap_var)
            return
        first, count = a.window()
        repropagate_with_vehicle_updates(k_v, b.k, self.setup.q_psd, self.setup.bias_rate_per_s, self.setup.dt_nominal,
                                         self.setup.gap_var, b.t, b.x, b.P, b.u, self.setup.vehicle.r_ra_b_m, a.k, a.y,
                                         a.var, a.flags, a.scalars, first, count)

    def on_vehicle(self, row: Mapping[str, Any]) -> dict[str, Any] | None:
        """Process one ``vehicle`` row (t, wheel_speed_fl..rr [m/s], brake_pressure [Pa]) at the
        newest IMU sample (pass it once the IMU samples up to its t have been passed): wheel speed,
        non-holonomic constraint or zero-velocity update as switched on in [nav] (evade.nav.aid).
        Returns the innovations and gate results, None when nothing was formed."""
        vs = self.setup.vehicle
        t_row = float(row["t"])
        if not vs.any or not self.sol.initialised or t_row < self.veh.last_t + vs.period_s - 1e-9:
            return None
        a = self.veh.applied
        keep = self.setup.delay_mode == "reprocess"
        counts = np.zeros(len(AID_COUNTERS), np.int64)
        _, formed, _, _, zupt, innov, nis_b, acc, m = vehicle_aid_step(
            vs, *row_values(row), self.sol.x, self.sol.P, self.sol.u, max(0.0, t_row - self.sol.t),
            bool(self.sol.maneuver), self.buf.x, self.buf.P, self.buf.slot(self.sol.k), a.k, a.y, a.var, a.flags,
            a.scalars, a.next_slot(), self.sol.k, keep, counts)
        self._count_vehicle_rows(counts)
        if not formed:
            return None
        self.veh.last_t = t_row
        if m:
            if keep:
                a.n += 1
            if self.check_cov:
                check_stack(self.sol.P[None], np.array([t_row]), STAGE, "vehicle update")
        return {"innov": innov, "nis_blocks": nis_b, "accepted": acc, "zupt": zupt}

    def _noise(self, row: Mapping[str, Any], mode: str) -> tuple[np.ndarray, np.ndarray, float]:
        """Standard deviations (position NED [3], velocity [3], course) of R_nom or R_lw (Table C.2)."""
        c = self.setup.nav
        if mode == "lwm":
            return (np.asarray(c["sigma_pos_lw_m"], float), np.full(3, c["sigma_vel_lw_mps"]),
                    c["sigma_course_lw_rad"])
        sp = np.asarray(c["sigma_pos_nom_m"], float)
        sv = np.full(3, c["sigma_vel_nom_mps"])
        sc = c["sigma_course_nom_rad"]
        if c["gnss_noise"] == "receiver":
            h, v, s, ca = (float(row.get(k, np.nan)) for k in ("h_acc", "v_acc", "s_acc", "course_acc"))
            if np.isfinite(h) and np.isfinite(v):
                sp = np.array([max(h, c["receiver_min_pos_m"])] * 2 + [max(v, c["receiver_min_pos_m"])])
            if np.isfinite(s):
                sv = np.full(3, max(s, c["receiver_min_vel_mps"]))
            if np.isfinite(ca):
                sc = max(ca, c["receiver_min_course_rad"])
        return sp * correlated_noise_factor(self.gnss.interval_s, float(c["gnss_pos_corr_time_s"])), sv, sc

    # ------------------------------------------------------------------ initialisation
    def _try_initialise(self, row: Mapping[str, Any], t_valid: float, speed: float) -> None:
        cfg = self.setup.nav
        if len(self.init.t) < 2 or self.sol.u is None or self.sol.t < t_valid:
            return
        covered = self.init.t[-1] - self.init.t[0]
        if speed < cfg["static_speed_mps"]:
            if self.init.static_since is None:
                self.init.static_since = t_valid
            if t_valid - self.init.static_since >= cfg["init_window_s"] and covered >= 0.8 * cfg["init_window_s"]:
                self._static_alignment(float(row["lat"]), t_valid)
            if cfg["standstill_solution"] and not self.sol.initialised:
                self._standstill_initialise(row, t_valid)
            return
        self.init.static_since = None
        if speed < cfg["init_speed_mps"] or covered < 0.8 * cfg["init_window_s"]:
            return
        if len(self.init.speed_hist) < 3 or self.init.speed_hist[-1][0] - self.init.speed_hist[0][0] < 0.6 * cfg["init_window_s"]:
            return                                            # the speed slope needs the whole window too
        f_mean = self.init.u[:, U_F:U_F + 3].mean(axis=0)
        w_mean = self.init.u[:, U_W:U_W + 3].mean(axis=0)
        static = self.init.static_bias_w is not None
        bias_w = self.init.static_bias_w if static else np.zeros(3)
        ht, hv = np.array(self.init.speed_hist).T
        sig_speed = float(row.get("s_acc", np.nan))
        if not np.isfinite(sig_speed) or cfg["gnss_noise"] != "receiver":
            sig_speed = cfg["sigma_vel_nom_mps"]
        a_x, sig_a_x = speed_slope(ht, hv, sig_speed)          # along-track acceleration
        a_y = speed * (w_mean[2] - bias_w[2])                 # centripetal, FRD (right positive)
        sig_a_y = speed * cfg["init_sigma_gyro_bias_static" if static else "init_sigma_gyro_bias"]
        roll, pitch = level_attitude(f_mean, np.array([a_x, a_y, 0.0]))
        g = normal_gravity(float(row["lat"]), float(row["height"]))
        P0 = initial_covariance(cfg, static, self.setup.scale_state)
        # the levelling error the kinematic acceleration's uncertainty leaves (roll from a_y, pitch from a_x)
        P0[E_ATT, E_ATT] += (sig_a_y / g) ** 2                  # roll
        P0[E_ATT + 1, E_ATT + 1] += (sig_a_x / g) ** 2          # pitch
        yaw = math.atan2(row["vel_e"], row["vel_n"])          # GNSS velocity heading
        r_bn = dcm_from_euler(roll, pitch, yaw)
        v_ant = np.array([row["vel_n"], row["vel_e"], row["vel_d"]], float)
        v_imu = v_ant - r_bn @ np.cross(w_mean - bias_w, self.setup.r_ant_b)
        d_ned = -r_bn @ self.setup.r_ant_b + v_imu * (self.sol.t - t_valid)
        lat, lon, h = geodetic_add_ned(float(row["lat"]), float(row["lon"]), float(row["height"]), d_ned)
        x = np.zeros(self.setup.n_state)         # the wheel scale factor, if a state, starts at 0
        x[I_POS:I_POS + 3] = lat, lon, h
        x[I_VEL:I_VEL + 3] = v_imu
        x[I_Q:I_Q + 4] = quat_from_dcm(r_bn)
        x[I_BW:I_BW + 3] = bias_w
        self.initialise(x, P0)
        self.log.info(STAGE, f"initialised from GNSS heading {math.degrees(yaw):.1f} deg at "
                      f"{speed:.1f} m/s, levelled roll {math.degrees(roll):.2f} deg, pitch "
                      f"{math.degrees(pitch):.2f} deg (levelling sigma roll {math.degrees(math.sqrt(P0[E_ATT, E_ATT])):.2f}, "
                      f"pitch {math.degrees(math.sqrt(P0[E_ATT + 1, E_ATT + 1])):.2f} deg)"
                      + (", gyro bias from static alignment" if static else ""),
                      t=self.sol.t, key="init")

    def _standstill_initialise(self, row: Mapping[str, Any], t_valid: float) -> None:
        """nav.standstill_solution: a solution from the first standing epoch on (evade.nav.standstill);
        the car's first motion initialises everything anew (_try_initialise), as without it."""
        sel = self.init.t <= t_valid
        if sel.sum() < 2:
            return
        st = standstill_start(self.setup.nav, row, self.init.u[sel], self.init.static_bias_w, self.setup.r_ant_b,
                              self.setup.n_state, self.setup.scale_state)
        self.initialise(st.x, st.P)
        self.sol.standstill = True
        self.sol.heading_aligned = False
        self.log.info(STAGE, f"standstill solution from the first standing fix: levelled roll {math.degrees(st.roll):.2f} deg, "
                      f"pitch {math.degrees(st.pitch):.2f} deg, heading unknown (sigma "
                      f"{math.degrees(self.setup.nav['init_sigma_yaw_standstill_rad']):.0f} deg) until the car moves",
                      t=self.sol.t, key="standstill_solution")

    def _standstill_realign(self, row: Mapping[str, Any], t_valid: float) -> None:
        """The standstill solution's heading from the GNSS velocity once the car moves (evade.nav.standstill)."""
        x, P = heading_realigned(self.setup.nav, row, self.sol.x, self.sol.P, self.setup.r_ant_b,
                                 self.sol.t - t_valid, self.setup.scale_state)
        self.initialise(x, P)
        self.sol.standstill = True
        self.log.info(STAGE, f"standstill solution: heading {math.degrees(math.atan2(row['vel_e'], row['vel_n'])):.1f} deg "
                      f"from the GNSS velocity at {math.hypot(row['vel_n'], row['vel_e']):.2f} m/s",
                      t=self.sol.t, key="standstill_heading")

    def _static_alignment(self, lat: float, t_valid: float) -> None:
        """Standing still: levelling and gyro bias = mean rate - earth rate's vertical component,
        over the window's samples up to the standing epoch's validity time."""
        sel = self.init.t <= t_valid
        if sel.sum() < 2:
            return
        f_mean = self.init.u[sel, U_F:U_F + 3].mean(axis=0)
        w_mean = self.init.u[sel, U_W:U_W + 3].mean(axis=0)
        roll, pitch = level_attitude(f_mean, np.zeros(3))
        r_bn = dcm_from_euler(roll, pitch, 0.0)
        w_ie_vertical = np.array([0.0, 0.0, earth_rate_n(lat)[2]])
        first = self.init.static_bias_w is None
        self.init.static_bias_w = w_mean - r_bn.T @ w_ie_vertical
        if first:
            self.log.info(STAGE, f"static alignment: roll {math.degrees(roll):.2f} deg, pitch "
                          f"{math.degrees(pitch):.2f} deg, gyro bias {np.degrees(self.init.static_bias_w).round(4)} deg/s; "
                          "waiting for motion to take the heading", t=self.sol.t, key="static_alignment")


def correlated_noise_factor(interval_s: float, corr_time_s: float) -> float:
    """sqrt((1 + rho) / (1 - rho)), rho = exp(-interval / tau): the factor on the standard deviation
    of a first-order Gauss-Markov measurement error (correlation time tau, sampled every interval)
    that makes white-noise updates carry the information its samples really hold. The mean of N
    samples of such an error has the variance sigma^2 / N (1 + rho) / (1 - rho) for N >> 1 (the
    sum of its autocorrelation, 2 tau / interval for interval << tau), not sigma^2 / N as white
    noise would (nav.gnss_pos_corr_time_s; 1 for tau = 0, the thesis' white R, or for the first
    epoch, interval = inf)."""
    if corr_time_s <= 0.0 or not math.isfinite(interval_s) or interval_s <= 0.0:
        return 1.0
    rho = math.exp(-interval_s / corr_time_s)
    return math.sqrt((1.0 + rho) / (1.0 - rho))


def yaw_rate_n_rows(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Yaw rate about the n-frame down axis per row, psi_dot = (R_b^n)_3,: (w_ib^b - b_w) (3.47),
    from states x (n, 16) and raw IMU samples u (n, 6) (earth and transport rate neglected, as in
    the course-aiding check of evade.nav.eskf.gnss_update)."""
    a, b, c, d = (x[:, I_Q + i] for i in range(4))
    w = u[:, U_W:U_W + 3] - x[:, I_BW:I_BW + 3]
    return (2.0 * (b * d - a * c) * w[:, 0] + 2.0 * (c * d + a * b) * w[:, 1]
            + (a * a - b * b - c * c + d * d) * w[:, 2])
