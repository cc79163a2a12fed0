"""The closed loop: the simulator's plant driven by the control chain (ch. 6 in simulation).

This runner is the only place that knows both sides: it is handed a scenario (``evade.sim``) and
builds a controller object for ``evade.sim.simulate(scen, seed, controller=...)`` around
:class:`evade.control.chain.ControlChain`; neither package imports the other.

Chains
- ``*-truth`` variants: the chain is fed by the simulated OxTS RT3003 reference (the simulator's
  truth plus the reference sensor's noise, at the OxTS measurement point, transformed to CG and
  the m-frame with :func:`evade.nav.reference_m_frame`), in place of navigation filter and VSE.
  This mirrors the thesis' "OxTS-based" runs (ch. 6.2.1.2, 6.3.3), except that v_x, v_y and the
  yaw rate also come from the OxTS. theta_Fy for the adaptive variant is then the surrogate
  :func:`theta_fy_surrogate` (measured / predicted lateral force, low-passed), not the VSE's.
- the plain names run the whole chain of Fig. 5.2 on the simulated sensors: the streaming
  navigation filter (evade.nav.NavigationFilter) on the IMU and u-blox rows, and the VSE
  (evade.vse.StreamingVSE, fed the filter's CG rows and the CAN rows as they arrive; its rows are
  run_vse's, final once the CAN data brackets them).

Profile: the scenario's own (``scen.profile``: the defaults with its ``[profile]`` overlay, e.g. the
sim-matched ``[profile.nav]`` tuning of the simulated sensors). A ``profile`` passed to :func:`run`
replaces it as a whole; with the thesis' nav defaults (tuned on the real car's sensors) the
filter's relative position error over a DLC is ~0.8 m instead of ~0.2 m, hence the warning of
:func:`make_controller` when the nav sections differ.

Steering weight (Table 6.1): R = 400 for the low-cost (navigation-filter-fed) chain and for the
distorted tyre set, R = 100 (``mpc.lateral.r_steer_rtk``) for the nominal OxTS-fed (RTK-grade) one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from evade.control import ControllerSpec, controllers
from evade.control.chain import ControlChain, Estimates
from evade.control.lateral import lateral_axle_forces, lateral_model_from_profile
from evade.control.path import plan
from evade.errors import ConfigError
from evade.runlog import RunLog


def _profile_of(scen: Any, profile=None):
    if profile is not None:
        return profile
    prof = getattr(scen, "profile", None)
    if prof is not None and hasattr(prof, "data"):
        return prof
    from evade.profile import defaults
    return defaults()


def theta_fy_surrogate(a_y_meas: float, x: np.ndarray, model, mass_kg: float) -> float | None:
    """theta_Fy with which the nominal model's lateral force matches the measured one:
    m a_y / (F_y,f cos(delta) + F_y,r) (cf. (5.8), (4.x)); None where the force is too small."""
    fyf, fyr = lateral_axle_forces(x, model, 1.0)
    f_model = fyf * math.cos(x[3]) + fyr
    if abs(f_model) < 1.0 * mass_kg:      # |a_y| < 1 m/s^2: not observable, hold
        return None
    return float(np.clip(mass_kg * a_y_meas / f_model, 0.2, 1.5))


@dataclass
class TruthChainController:
    """Controller protocol object of evade.sim: (t_log, sensor batch) -> (delta_ref, a_x,ref, active)."""

    profile: Any
    spec: ControllerSpec
    backend: str | None = None
    theta_time_constant_s: float = 0.3
    log: RunLog = field(default_factory=RunLog)
    use_vse: bool = True   # NavChainController: v_x, v_y, psi', theta_Fy from the streaming VSE (else nav's)

    def __post_init__(self) -> None:
        model = lateral_model_from_profile(self.profile, self.spec.mu_factor, self.spec.stiffness_factor)
        self.chain = ControlChain(self.profile, self.spec.kind, backend=self.backend, adaptive=self.spec.adaptive,
                                  log=self.log, lateral_model=model)
        self.model = model
        self.sample_time_s = self.chain.sample_time_s
        sig = self.profile["signals"].get("steer_angle", {})
        self._lut = (np.asarray(sig.get("lut_in", []), float), np.asarray(sig.get("lut_out", []), float))
        self.t0: float | None = None
        self._origin: pd.DataFrame | None = None
        self._ref_tail: pd.DataFrame | None = None
        self.steer_angle = 0.0
        self.theta_fy = 1.0
        self.rows: list[dict] = []
        self.out = (0.0, 0.0, False)
        from evade.nav.maneuver import CausalAngularAcceleration
        m = self.profile["mounting"]
        self.r_oxts_cg = np.asarray(m["r_imu_cg_b_m"], float) - np.asarray(m["r_imu_oxts_b_m"], float)
        self._oxts_w_dot = CausalAngularAcceleration(self.profile["vse"]["cg_angular_acceleration_cutoff_hz"])
        self._oxts_cg: tuple[float, float, float] | None = None

    def _steer_angle(self, vehicle: pd.DataFrame | None) -> None:
        if vehicle is None or len(vehicle) == 0:
            return
        if "steer_angle" in vehicle:
            self.steer_angle = float(vehicle["steer_angle"].iloc[-1])
            return
        bevel = math.radians(float(vehicle["steer_bevel_deg"].iloc[-1]))
        lut_in, lut_out = self._lut
        self.steer_angle = float(np.interp(bevel, lut_in, lut_out)) if lut_in.size >= 2 else bevel

    def _trigger_time(self, trig: pd.DataFrame | None) -> float | None:
        if trig is None or len(trig) == 0:
            return None
        on = trig["maneuver_trigger"].to_numpy(bool)
        return float(trig["t"].to_numpy(float)[on][0]) if on.any() else None

    def _update_theta_surrogate(self, v_x: float, v_y: float, yaw_rate: float, a_y: float) -> None:
        """Adaptive variants without the VSE: theta_Fy low-passed from the measured over the
        modelled lateral force (theta_fy_surrogate)."""
        if not self.spec.adaptive:
            return
        x = np.array([v_x, v_y, yaw_rate, self.steer_angle, 0.0, 0.0, 0.0])
        th = theta_fy_surrogate(a_y, x, self.model, self.model.mass_kg)
        if th is not None:
            k = self.sample_time_s / (self.theta_time_constant_s + self.sample_time_s)
            self.theta_fy += k * (th - self.theta_fy)

    def _oxts_at_cg(self, ref: pd.DataFrame) -> None:
        """(psi', a_x, a_y) at CG in the heading-level frame from the RT3003's raw rates and
        specific force at its mount (4.1)-(4.3) with the complete rigid-body transfer, as the
        navigation chain's cg_outputs: f_CG = f + w x (w x r) + w_dot x r, r = r_OxTS,CG, w_dot causal
        (CausalAngularAcceleration). The raw f_x at the mount reads ~0.7 m/s^2 off the CG's a_x in a
        lane change at 0.6 rad/s (centripetal w^2 r_x, g sin(theta)), which (5.45) would take for
        braking."""
        from evade.nav.maneuver import cg_outputs, dcm_b_n_rows
        f_b = ref[["f_x", "f_y", "f_z"]].to_numpy(float)
        w_b = ref[["w_x", "w_y", "w_z"]].to_numpy(float)
        w_dot = self._oxts_w_dot.step(ref["t"].to_numpy(float), w_b)
        r_bn = dcm_b_n_rows(*(ref[c].to_numpy(float)[-1:] for c in ("roll", "pitch", "heading")))
        zero = np.zeros((1, 3))
        vel = ref[["vel_n", "vel_e", "vel_d"]].to_numpy(float)[-1:]
        cg = cg_outputs(f_b[-1:], w_b[-1:], zero, zero, vel, r_bn, self.r_oxts_cg, w_dot[-1:])
        self._oxts_cg = (float(cg["yaw_rate_cg"][0]), float(cg["a_x_cg"][0]), float(cg["a_y_cg"][0]))

    def step(self, t_log: float, batch: dict[str, pd.DataFrame]) -> tuple[float, float, bool]:
        self._steer_angle(batch.get("vehicle"))
        ref = batch.get("reference")
        if ref is not None and len(ref):
            self._oxts_at_cg(ref)
        if self.chain.finished:
            return 0.0, 0.0, False
        if self.t0 is None:
            t_trig = self._trigger_time(batch.get("trigger"))
            if t_trig is None or ref is None or len(ref) == 0:
                return 0.0, 0.0, False
            after = ref[ref["t"] >= t_trig]
            if len(after) == 0:
                return 0.0, 0.0, False
            self.t0 = float(after["t"].iloc[0])
            self._origin = after.iloc[:1]
        if ref is None or len(ref) == 0:
            return self.out
        from evade.nav import reference_m_frame
        rows = ref[ref["t"] >= self.t0]
        if len(rows) == 0:
            return self.out
        mf = reference_m_frame(pd.concat([self._origin, rows], ignore_index=True), self.t0, self.profile)
        last = mf.iloc[-1]
        psi = float(last["yaw"])
        vn, ve = float(last["vel_n_cg"]), float(last["vel_e_cg"])
        v_x = vn * math.cos(psi) + ve * math.sin(psi)
        v_y = vn * math.sin(psi) - ve * math.cos(psi)      # FLU: positive to the left
        yaw_rate, a_x, a_y = self._oxts_cg                 # (4.1)-(4.3) at CG, level frame
        self._update_theta_surrogate(v_x, v_y, yaw_rate, a_y)
        est = Estimates(float(last["t"]), float(last["x_m"]), float(last["y_m"]), float(last["yaw_m"]),
                        v_x, v_y, yaw_rate, self.steer_angle, self.theta_fy, a_x, a_y)
        if not self.chain.active and not self.chain.finished:
            self.chain.start(est)
        row = self.chain.step(est)
        if row is not None:
            row["t_log"] = t_log
            self.rows.append(row)
            self.out = (row["steer_angle_ref"], row["accel_ref"], True)
        elif not self.chain.active:
            self.out = (0.0, 0.0, False)
        # steering/braking: between controller steps the last command is held (ZOH)
        return self.out

    def table(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows)


class NavChainController(TruthChainController):
    """The chain on simulated sensors: IMU and u-blox NAV-PVT through the streaming navigation
    filter (evade.nav.NavigationFilter, LWM mode during the manoeuvre), CG outputs (4.1)-(4.5) and
    the m-frame (3.63)-(3.75) as in run_nav; v_x, v_y, psi_dot and theta_Fy from the streaming
    VSE (``use_vse``; while the VSE is inactive: the nav's CG velocity in the vehicle frame,
    the bias-compensated gyro (4.3) and the surrogate of :func:`theta_fy_surrogate`). GNSS rows
    carry the simulator's true t_valid (a perfect time-pulse mapping).

    The CG specific force includes w_dot x r (docs/vse.md, "Inputs from the navigation filter") with
    the angular acceleration of :class:`evade.nav.maneuver.CausalAngularAcceleration` at
    ``vse.cg_angular_acceleration_cutoff_hz``: a closed loop cannot filter zero-phase, so the
    offline setting ``vse.cg_angular_acceleration = "zero_phase"`` selects the causal estimate here
    ("none": (4.1) as printed, the VSE then adds its model's psi'')."""

    def __post_init__(self) -> None:
        super().__post_init__()
        from evade.nav import NavigationFilter
        from evade.nav.aid import RowThinner
        # the simulator's vehicle table always has the four wheel speeds: the scale-factor state
        # exactly when nav.wheel_aiding is on, as run_nav gives it on a drive with rear wheel speeds
        self.nav = NavigationFilter(self.profile, self.log, scale_state=bool(self.profile["nav"]["wheel_aiding"]))
        self._veh_thin = RowThinner(self.nav.setup.vehicle.period_s)
        self._pending_vehicle: list[dict] = []
        self._origin_state: tuple | None = None
        self.r_imu_cg = np.asarray(self.profile["mounting"]["r_imu_cg_b_m"], float)
        self._last_u: np.ndarray | None = None
        from evade.nav.maneuver import CausalAngularAcceleration
        vcfg = self.profile["vse"]
        self._w_dot_filter = (None if vcfg["cg_angular_acceleration"] == "none"
                              else CausalAngularAcceleration(vcfg["cg_angular_acceleration_cutoff_hz"]))
        self._last_w_dot: np.ndarray | None = None
        self._pending: list[dict] = []
        self.nav_cg_rows: list[pd.DataFrame] = []    # the CG rows (nav.parquet columns) fed to the VSE
        self._vse_active: pd.Series | None = None     # the VSE's newest final row that was active
        self.vse_ms: list[float] = []
        # ch. 6.2.2: the distorted tyre parameter set is the one of the estimator too (its theta_Fy
        # converged to 0.83 / 0.44), so the VSE runs with the same mu and c_alpha factors
        from evade.tyre import distorted_profile
        self.vse_profile = distorted_profile(self.profile, self.spec.mu_factor, self.spec.stiffness_factor)
        if self.vse_profile["vse"]["adaptation"] == "yardstick":
            # the closed loop is the thesis' experiment (ch. 6.2.2, the adaptive MPC fed by theta_Fy):
            # its rule. The streaming nav rows (_nav_rows) carry no sigma columns, so a selector would
            # judge by nav's v_y at the floor sigma only; docs/control.md's figures are the thesis rule's.
            self.vse_profile = self.vse_profile.overlay({"vse": {"adaptation": "thesis"}},
                                                        "closed loop: no yardstick in the streaming nav rows")
        from evade.vse import StreamingVSE
        self.vse = StreamingVSE(self.vse_profile, self.log)

    def _angular_acceleration(self, arr: np.ndarray, out_x: np.ndarray) -> np.ndarray | None:
        """omega_dot_ib^b of the IMU rows just propagated, causal, from the bias-compensated rates
        w* = w - b_w (3.62) (None with vse.cg_angular_acceleration = "none")."""
        if self._w_dot_filter is None:
            return None
        from evade.nav.ins import I_BW
        w_s = arr[:, 4:7] - np.nan_to_num(out_x[:, I_BW:I_BW + 3])
        w_dot = self._w_dot_filter.step(arr[:, 0], w_s)
        self._last_w_dot = w_dot[-1].copy()
        return w_dot

    def _nav_rows(self, arr: np.ndarray, out_x: np.ndarray, w_dot: np.ndarray | None) -> pd.DataFrame:
        """The nav.parquet CG columns the VSE reads (4.1)-(4.5), for the IMU rows just propagated."""
        from evade.nav.replay import quat_to_euler_rows
        from evade.nav.ins import I_BA, I_BW, I_Q, I_VEL
        from evade.nav.maneuver import cg_outputs, dcm_b_n_rows
        init = np.isfinite(out_x[:, 0])
        roll, pitch, yaw = quat_to_euler_rows(np.nan_to_num(out_x[:, I_Q:I_Q + 4], nan=0.0))
        r_bn = dcm_b_n_rows(roll, pitch, yaw)
        cg = cg_outputs(arr[:, 1:4], arr[:, 4:7], np.nan_to_num(out_x[:, I_BA:I_BA + 3]),
                        np.nan_to_num(out_x[:, I_BW:I_BW + 3]),
                        out_x[:, I_VEL:I_VEL + 3], r_bn, self.r_imu_cg, w_dot)
        df = pd.DataFrame({"t": arr[:, 0], **{k: np.where(init, v, np.nan) for k, v in cg.items()},
                           "yaw": np.where(init, yaw, np.nan)})
        df["mode"] = np.where(init, "nominal", "init")
        return df

    def _vse_feed(self, nav_rows: pd.DataFrame | None, vehicle_rows: pd.DataFrame | None) -> None:
        """Pass the new CG and CAN rows to the streaming VSE; keep its newest final active row."""
        t0 = time.perf_counter()
        out = self.vse.feed(nav_rows, vehicle_rows)
        self.vse_ms.append((time.perf_counter() - t0) * 1e3)
        if len(out):
            act = out["active"].to_numpy(bool) & np.isfinite(out["v_x"].to_numpy(float))
            if act.any():
                self._vse_active = out[act].iloc[-1]

    def _vse_now(self) -> dict[str, float] | None:
        """The VSE's estimate now: its newest active row, if not older than 25 ms (two vehicle
        samples) behind the newest navigation row (final rows lag the newest CAN sample by up to
        one CAN period; while the VSE pauses, the chain falls back to the navigation's outputs)."""
        last = self._vse_active
        if last is None or self.nav.t - float(last["t"]) > 0.025:
            return None
        return {c: float(last[c]) for c in ("v_x", "v_y", "yaw_rate", "theta_fy")}

    def _feed(self, batch: dict[str, pd.DataFrame]) -> None:
        if "gnss" in batch or "gnss_pvt" not in batch:
            tabs = batch                       # the simulator hands canonical tables
        else:                                  # raw sensor streams: convert them
            from evade.sim.sensors import canonical_tables
            tabs = canonical_tables(batch, *self._lut)
        imu = tabs.get("imu")
        cg_rows = None
        if imu is not None and len(imu):
            arr = imu[["t", "f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]].to_numpy(float)
            out_x = np.full((len(arr), self.nav.setup.n_state), np.nan)
            out_sig = np.full((len(arr), self.nav.setup.n_err), np.nan)
            self.nav.feed_imu(arr[:, 0], arr[:, 1:7], out_x, out_sig)
            self._last_u = arr[-1, 1:7]
            w_dot = self._angular_acceleration(arr, out_x)
            if self.use_vse:
                cg_rows = self._nav_rows(arr, out_x, w_dot)
                self.nav_cg_rows.append(cg_rows)
        veh = tabs.get("vehicle")
        if self.use_vse:
            self._vse_feed(cg_rows, veh if veh is not None and len(veh) else None)
        gnss = tabs.get("gnss")
        if gnss is not None and len(gnss):
            self._pending.extend(gnss.sort_values("t_avail").to_dict("records"))
        self._queue_vehicle_rows(veh)
        self._nav_events()
        self._steer_angle(tabs.get("vehicle"))

    def _queue_vehicle_rows(self, veh: pd.DataFrame | None) -> None:
        """The CAN rows the vehicle-motion aids use (nav.wheel_aiding / nhc_aiding / zupt_aiding),
        thinned to nav.vehicle_aid_rate_hz as run_nav thins them."""
        if veh is None or len(veh) == 0 or not self.nav.setup.vehicle.any:
            return
        from evade.nav.aid import vehicle_records
        self._pending_vehicle.extend(r for r in vehicle_records(veh) if self._veh_thin.keep(r["t"]))

    def _nav_events(self) -> None:
        """GNSS rows (at t_avail) and vehicle rows (at t) to the filter in time order, GNSS first
        at a tie (run_nav's order), each once the IMU samples up to its time have been passed
        (filter contract)."""
        now = self.nav.t + 1e-9
        while True:
            t_g = self._pending[0]["t_avail"] if self._pending else math.inf
            t_v = self._pending_vehicle[0]["t"] if self._pending_vehicle else math.inf
            if min(t_g, t_v) > now:
                return
            if t_g <= t_v:
                self.nav.on_gnss(self._pending.pop(0))
            else:
                self.nav.on_vehicle(self._pending_vehicle.pop(0))

    def _pose(self):
        """(t, lat, lon, h, roll, pitch, yaw, vel_n_cg, vel_e_cg, yaw_rate_cg, a_x_cg, a_y_cg) now."""
        from evade.nav.replay import quat_to_euler_rows
        from evade.nav.ins import I_BA, I_BW, I_Q, I_VEL
        from evade.nav.maneuver import cg_outputs, dcm_b_n_rows
        x = self.nav.x
        roll, pitch, yaw = (float(a[0]) for a in quat_to_euler_rows(x[None, I_Q:I_Q + 4]))
        u = self._last_u
        r_bn = dcm_b_n_rows(np.array([roll]), np.array([pitch]), np.array([yaw]))
        w_dot = None if self._last_w_dot is None else self._last_w_dot[None, :]
        cg = cg_outputs(u[None, 0:3], u[None, 3:6], x[None, I_BA:I_BA + 3], x[None, I_BW:I_BW + 3],
                        x[None, I_VEL:I_VEL + 3], r_bn,
                        self.r_imu_cg, w_dot)
        return (self.nav.t, x[0], x[1], x[2], roll, pitch, yaw, float(cg["vel_n_cg"][0]),
                float(cg["vel_e_cg"][0]), float(cg["yaw_rate_cg"][0]), float(cg["a_x_cg"][0]),
                float(cg["a_y_cg"][0]))

    def step(self, t_log: float, batch: dict[str, pd.DataFrame]) -> tuple[float, float, bool]:
        from evade.nav.maneuver import to_m_frame
        self._feed(batch)
        if self.chain.finished or not self.nav.initialised or self._last_u is None:
            return (0.0, 0.0, False) if not self.chain.active else self.out
        pose = self._pose()
        if self._origin_state is None:
            t_trig = self._trigger_time(batch.get("trigger"))
            if t_trig is None:
                return 0.0, 0.0, False
            self.nav.set_maneuver(True)
            self._origin_state = pose
            self.t0 = pose[0]
        o = self._origin_state
        cols = [np.array([o[i], pose[i]]) for i in range(7)]
        x_m, y_m, yaw_m = to_m_frame(*cols, o[0], self.r_imu_cg)
        psi, vn, ve = pose[6], pose[7], pose[8]
        v_x = vn * math.cos(psi) + ve * math.sin(psi)
        v_y = vn * math.sin(psi) - ve * math.cos(psi)
        yaw_rate, a_x, a_y = pose[9], pose[10], pose[11]
        vse = self._vse_now() if self.use_vse else None
        if vse is not None:
            # the chain of Fig. 5.2: v_x, v_y, psi_dot and theta_Fy from the vehicle state estimator
            v_x, v_y, yaw_rate, self.theta_fy = vse["v_x"], vse["v_y"], vse["yaw_rate"], vse["theta_fy"]
        else:
            self._update_theta_surrogate(v_x, v_y, yaw_rate, a_y)
        est = Estimates(pose[0], float(x_m[1]), float(y_m[1]), float(yaw_m[1]), v_x, v_y, yaw_rate,
                        self.steer_angle, self.theta_fy, a_x, a_y)
        if not self.chain.active and not self.chain.finished:
            self.chain.start(est)
        row = self.chain.step(est)
        if row is not None:
            row["t_log"] = t_log
            row["nav_mode"] = self.nav.mode
            row["vse_used"] = vse is not None
            self.rows.append(row)
            self.out = (row["steer_angle_ref"], row["accel_ref"], True)
        elif not self.chain.active:
            self.out = (0.0, 0.0, False)
            self.nav.set_maneuver(False)
        return self.out


def recorded_profile_overlay(name: str) -> dict[str, Any]:
    """The [mpc] keys that make the replay's controller the one named ``name`` (controller kind,
    adaptation, the distorted tyre model of ch. 6.2.2), for the profile a closed-loop drive carries.
    The chain it was fed by (nav or OxTS) and Table 6.1's R of the OxTS-fed runs are not profile
    settings: the replay always feeds the navigation filter and the VSE."""
    from evade.control import controllers
    spec = controllers()[name]
    mpc: dict[str, Any] = {"controller": spec.kind, "adaptive": bool(spec.adaptive)}
    if spec.mu_factor != 1.0 or spec.stiffness_factor != 1.0:
        mpc["lateral"] = {"model_mu_factor": float(spec.mu_factor),
                          "model_cornering_stiffness_factor": float(spec.stiffness_factor)}
    return {"mpc": mpc}


def make_controller(name: str, scen: Any = None, seed: int = 0, profile=None, backend: str | None = None):
    """The controller object for ``evade simulate --controller NAME`` (names: evade.control.controllers())."""
    specs = controllers()
    if name not in specs:
        raise ConfigError(f"--controller {name}: unknown; choose one of {', '.join(specs)}")
    spec = specs[name]
    prof = _profile_of(scen, profile)
    log = RunLog()
    own = getattr(scen, "profile", None)
    if profile is not None and own is not None and hasattr(own, "data") and dict(own["nav"]) != dict(profile["nav"]):
        diff = sorted(k for k in set(own["nav"]) | set(profile["nav"]) if own["nav"].get(k) != profile["nav"].get(k))
        log.warning("closed_loop", f"the profile passed in replaces the scenario's {getattr(scen, 'source', '')} "
                    f"profile and differs from its [profile.nav] in {', '.join(diff)}: the navigation filter "
                    "does not run with the scenario's sensor tuning", key="profile_nav_differs")
    prof = _steering_weight_table_6_1(prof, spec)
    if spec.chain == "truth":
        return TruthChainController(prof, spec, backend=backend, log=log)
    return NavChainController(prof, spec, backend=backend, log=log)


def _steering_weight_table_6_1(profile, spec: ControllerSpec):
    """Table 6.1: R = 400 for the low-cost chain and the distorted tyre set (mpc.lateral.r_steer),
    R = 100 for the nominal RTK-based steering-only controller (mpc.lateral.r_steer_rtk): the
    OxTS-fed variants with nominal tyre parameters."""
    rtk_nominal = (spec.kind == "lateral" and spec.chain == "truth" and spec.mu_factor == 1.0
                   and spec.stiffness_factor == 1.0)
    if not rtk_nominal:
        return profile
    r = float(profile["mpc"]["lateral"]["r_steer_rtk"])
    return profile.overlay({"mpc": {"lateral": {"r_steer": r}}},
                           f"Table 6.1: R = {r:g} for the nominal RTK-based (OxTS-fed) steering-only controller")


def run(scenario: Any, controller: str | Any, seed: int = 0, profile=None, backend: str | None = None):
    """Simulate ``scenario`` closed-loop -> (SimOutput, control table of the chain)."""
    from evade.sim import simulate
    ctl = make_controller(controller, scenario, seed, profile, backend) if isinstance(controller, str) else controller
    out = simulate(scenario, seed=seed, controller=ctl)
    table = ctl.table()
    if len(table):
        table["dy_true"] = true_displacement(out.truth, table["t"].to_numpy(float), ctl.chain, ctl.profile)
    return out, table


def true_displacement(truth: pd.DataFrame, t: np.ndarray, chain: ControlChain, profile) -> np.ndarray:
    """dy of the simulator's true CG pose in the same m-frame (origin at t[0]) at the times t."""
    from evade.nav import truth_m_frame
    tm = truth_m_frame(truth, float(t[0]), profile)
    ok = np.isfinite(tm["x_m"].to_numpy(float))
    tt = tm["t"].to_numpy(float)[ok]
    xs = np.interp(t, tt, tm["x_m"].to_numpy(float)[ok])
    ys = np.interp(t, tt, tm["y_m"].to_numpy(float)[ok])
    ps = np.interp(t, tt, np.unwrap(tm["yaw_m"].to_numpy(float)[ok]))
    return np.array([plan(chain.path, xs[i], ys[i], ps[i], 1.0, chain.ctrl.sample_time_s, 1, *chain.newton).dy
                     for i in range(t.size)])


def m_frame_position_error(truth_m: pd.DataFrame, control: pd.DataFrame) -> np.ndarray:
    """Horizontal error [m] of the CG position the chain was fed (control.x_m, y_m: navigation
    filter or OxTS) against the truth in the same m-frame (truth_m_frame at the chain's t0), per
    control row."""
    ok = np.isfinite(truth_m["x_m"].to_numpy(float))
    tt = truth_m["t"].to_numpy(float)[ok]
    t = control["t"].to_numpy(float)
    ex = control["x_m"].to_numpy(float) - np.interp(t, tt, truth_m["x_m"].to_numpy(float)[ok])
    ey = control["y_m"].to_numpy(float) - np.interp(t, tt, truth_m["y_m"].to_numpy(float)[ok])
    return np.hypot(ex, ey)


def closed_loop_metrics(out, control: pd.DataFrame, profile, speed_reference: bool = False) -> dict[str, float]:
    """Path-following figures of Table 6.3 against the simulator's truth over the controller's window."""
    from evade.control.path import path_from_profile
    from evade.control.speed_profile import SpeedProfile
    from evade.nav import truth_m_frame
    if len(control) == 0:
        return {"n": 0}
    t0, t1 = float(control["t"].iloc[0]), float(control["t"].iloc[-1])
    truth = out.truth
    tm = truth_m_frame(truth, t0, profile)
    win = (tm["t"] >= t0) & (tm["t"] <= t1)
    path = path_from_profile(profile)
    dy = np.array([plan(path, r.x_m, r.y_m, r.yaw_m, 15.0, 0.02, 1).dy
                   for r in tm.loc[win, ["x_m", "y_m", "yaw_m"]].itertuples()])
    tw = truth[(truth["t"] >= t0) & (truth["t"] <= t1)]
    alpha_f = 0.5 * (tw["alpha_fl"] + tw["alpha_fr"]).abs()
    alpha_r = 0.5 * (tw["alpha_rl"] + tw["alpha_rr"]).abs()
    res = {
        "n": int(win.sum()), "t0": t0, "t1": t1,
        "dy_max_m": float(np.abs(dy).max()), "dy_rmse_m": float(np.sqrt(np.mean(dy ** 2))),
        "a_y_peak_mps2": float(tw["a_y"].abs().max()),
        "a_h_peak_mps2": float(np.hypot(tw["a_x"], tw["a_y"]).max()),
        "alpha_front_max_rad": float(alpha_f.max()), "alpha_rear_max_rad": float(alpha_r.max()),
        "alpha_limit_rad": float(profile["tyre"]["alpha_max_rad"]),
        "qp_failures": int((control["status"] != "solved").sum()), "solve_ms_median": float(control["solve_ms"].median()),
        "step_ms_median": float(control["step_ms"].median()), "step_ms_p99": float(control["step_ms"].quantile(0.99)),
        "dy_est_max_m": float(control["dy"].abs().max()),
        "dy_est_rmse_m": float(np.sqrt(np.mean(control["dy"].to_numpy(float) ** 2))),
    }
    e_pos = m_frame_position_error(tm, control)
    res["pose_err_max_m"] = float(e_pos.max())
    res["pose_err_end_m"] = float(e_pos[-1])
    imu = out.streams.get("imu") if getattr(out, "streams", None) else None
    if imu is not None and len(imu) and "f_y" in imu:
        sel = (imu["t"] >= t0) & (imu["t"] <= t1)
        # what an IMU shows (incl. g sin(roll) and lever arm), as the thesis' 8.3-8.4 m/s^2 were measured
        res["a_y_imu_peak_mps2"] = float(imu.loc[sel, "f_y"].abs().max())
    if speed_reference:
        v0 = float(np.hypot(tw["v_x"].iloc[0], tw["v_y"].iloc[0]))
        sp = SpeedProfile.from_profile(profile, v0)
        v = np.hypot(tw["v_x"], tw["v_y"]).to_numpy()
        ev = v - sp.reference(tw["t"].to_numpy() - t0)
        res.update(v_err_max_mps=float(np.abs(ev).max()), v_rmse_mps=float(np.sqrt(np.mean(ev ** 2))))
    return res
