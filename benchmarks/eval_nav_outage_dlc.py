"""The 15-s GNSS outage from 3 s before the manual double lane change, per seed, taken apart (issue 16).

    python benchmarks/eval_nav_outage_dlc.py [--seeds 10] [--first 1] [--work DIR] [--variant NAME=KEY=VALUE,...]

Simulates ``sample_logs/scenarios/dlc_manual_1g.toml`` with the wheel-speed errors of
docs/sim-wheel-speeds.md and the GNSS out from 9.94 s for 15 s (the manoeuvre starts at 12.94 s, so
the outage begins 3 s before it and lasts past the drive's end), replays the causal filter with the
sample vehicle's tuning (aids on, the defaults, plus each ``--variant``) and prints per seed the
horizontal max over the manoeuvre window against the truth (issue 16's bound: 0.35 m on every seed)
and the errors at t0 that the m-frame error is made of, each next to the filter's own 1 sigma:

- ``yaw``: the yaw error at t0. The m-frame is anchored at the filter's own pose at t0, so a yaw
  error alone only rotates the frame; it enters where the n-frame velocity does not follow the
  yaw (``v_lat``);
- ``v_lon``, ``v_lat``: the velocity error at t0 in the filter's own body axes (v_lat: the error of
  the velocity's direction against the filter's heading, i.e. what turns the dead-reckoned path
  inside the m-frame; v_lon: the along-track error);
- ``v_lat - v yaw``: v_lat less the yaw error's share (the speed times the yaw error): the error of
  the velocity's direction against the truth's body axes. With the NHC before the window the
  filter's velocity turns with its yaw, so v_lat ~ v x yaw and this is ~0: a yaw error at t0 then
  rotates the m-frame and the dead-reckoned path alike and leaves no m-frame error;
- ``f_x``, ``f_y``: the error of the specific force the filter integrates at t0 along and across
  (accelerometer bias error and g x the pitch or roll error), which bend the path by 0.5 f T^2
  over the window;
- ``w_z``: the gyro z bias error, which turns the path by 0.5 w_z v T^2;
- ``end lon / lat``: the m-frame error at the window's end, split into its x and y parts.

Variants are named profile overrides, e.g. ``--variant nhcwin=nav.nhc_in_maneuver=true,nav.nhc_sideslip=model``.

``--information`` adds, per seed and variant, what the filter's own covariance says of the m-frame
error at the window's end (the information argument of docs/nav.md "A 15-s GNSS outage"): with
no update inside the window (the defaults: GNSS out, wheel and NHC rows off in the manoeuvre) the
error at the end is linear in the error state at t0 and the one at the end,

    e_m = M R0^T (dp(t1) - dp(t0)) + dpsi(t0) J p_m(t1),   J = [[0, -1], [1, 0]]

(dp the NED position error, dpsi the yaw error, R0 the rotation by the filter's yaw at t0,
M = diag(1, -1) for the m-frame's left-pointing y, p_m the m-frame position; the script checks the
map on the achieved errors, "map check"), and their joint covariance is
[[P0, P0 Phi^T], [Phi P0, P1]] with Phi the product of the filter's own transitions over the
window (evade.nav.smoother.transition_interval). Printed:
its 1-sigma along and across, the NEES of the achieved end error against it (2 on average for a
consistent filter), and P(|e_m| > 0.35 m) for a Gaussian of that covariance, with the number of
seeds that would then be expected within and the probability that all are. Once per run it also
prints what the wheel speeds would tell inside the window (``wheel_slip_in_window``, from the
simulator's truth: the plant, and so its slip, is the same on every seed): the rear axle's slip
velocity there, and what a linear drive-force slip model with the profile's own tyre data predicts
of it.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evade.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
SENSORS = ["vehicle.wheel_radius_error_max=0.015", "vehicle.wheel_teeth=48", "gnss.outage_start_s=9.94",
           "gnss.outage_duration_s=15"]
BOUND_M = 0.35
GRAVITY = 9.81


@dataclass(frozen=True)
class OutageDiagnosis:
    """One causal replay of one drive: the window's horizontal max and the errors at t0 (own 1 sigma)."""

    hor_max_m: float
    yaw_deg: tuple[float, float]
    v_lon_mps: tuple[float, float]
    v_lat_mps: tuple[float, float]
    v_lat_body_mps: float
    f_x_mps2: tuple[float, float]
    f_y_mps2: tuple[float, float]
    w_z_dps: tuple[float, float]
    end_lon_m: float
    end_lat_m: float


def simulate(work: Path, seeds: list[int]) -> list[Path]:
    import sys
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from eval_nav_seeds import scenario_with_sensors

    scen = scenario_with_sensors(work, SENSORS)
    out = []
    for seed in seeds:
        path = work / "drives" / f"dlc_manual_1g_s{seed:03d}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists():
            rc = main(["-q", "simulate", str(scen), "-o", str(path), "--seed", str(seed)])
            if rc:
                raise SystemExit(f"evade simulate {scen} --seed {seed} failed (exit {rc})")
        out.append(path)
    return out


@dataclass(frozen=True)
class CausalReplay:
    """One causal replay of a drive with a variant's overrides: its profile, nav table and the
    filter's history (run_nav_solutions(history_out=...)), shared by diagnose and end_information."""

    profile: object
    nav: object
    history: dict


def replay_causal(drive, sets: list[str]) -> CausalReplay:
    from evade.nav.replay import run_nav_solutions
    from evade.runlog import RunLog

    prof = drive.profile.with_set(["nav.smoother=none", *sets])
    hist: dict = {}
    nav, _ = run_nav_solutions(drive.tables, prof, RunLog(), history_out=hist)
    return CausalReplay(prof, nav, hist)


def diagnose(drive, sets: list[str], replayed: CausalReplay | None = None) -> OutageDiagnosis:
    from evade import nav as nv
    from evade.nav.maneuver import truth_at_imu

    r = replayed or replay_causal(drive, sets)
    prof, nav = r.profile, r.nav
    tr = truth_at_imu(drive.truth, prof)
    t = nav["t"].to_numpy(float)
    w = np.flatnonzero(nav["maneuver_active"].to_numpy(bool) & np.isfinite(nav["x_m"].to_numpy(float)))
    k0 = int(w[0])
    t0 = float(t[k0])

    def truth(col, angle=False):
        v = tr[col].to_numpy(float)
        return float(np.interp(t0, tr["t"], np.unwrap(v) if angle else v))

    def row(col):
        return float(nav[col].iloc[k0])

    yaw = row("yaw")
    e_yaw = math.remainder(yaw - truth("yaw", True), 2 * math.pi)
    dvn, dve = row("vel_n") - truth("vel_n"), row("vel_e") - truth("vel_e")
    c, s = math.cos(yaw), math.sin(yaw)
    sn, se = row("sigma_vel_n"), row("sigma_vel_e")
    v_lon, v_lat = c * dvn + s * dve, -s * dvn + c * dve
    sig_lon, sig_lat = math.hypot(c * sn, s * se), math.hypot(s * sn, c * se)   # diagonal part only
    e_roll = math.remainder(row("roll") - truth("roll", True), 2 * math.pi)
    e_by = row("bias_f_y") - truth("bias_f_y") if "bias_f_y" in tr else math.nan
    e_fy = -e_by + GRAVITY * e_roll          # f* = f~ - b^: a bias over-estimate lowers f*, a roll error adds g
    sig_fy = math.hypot(row("sigma_bias_f_y"), GRAVITY * row("sigma_roll"))
    e_pitch = math.remainder(row("pitch") - truth("pitch", True), 2 * math.pi)
    e_fx = -(row("bias_f_x") - truth("bias_f_x")) - GRAVITY * e_pitch
    sig_fx = math.hypot(row("sigma_bias_f_x"), GRAVITY * row("sigma_pitch"))
    speed = math.hypot(truth("vel_n"), truth("vel_e"))
    e_wz = row("bias_w_z") - truth("bias_w_z") if "bias_w_z" in tr else math.nan
    tm = nv.truth_m_frame(drive.truth, t0, prof)
    ok = np.isfinite(tm["x_m"].to_numpy(float))
    tw = t[w]
    ex = nav["x_m"].to_numpy(float)[w] - np.interp(tw, tm["t"][ok], tm["x_m"][ok])
    ey = nav["y_m"].to_numpy(float)[w] - np.interp(tw, tm["t"][ok], tm["y_m"][ok])
    return OutageDiagnosis(float(np.hypot(ex, ey).max()), (math.degrees(e_yaw), math.degrees(row("sigma_yaw"))),
                           (v_lon, sig_lon), (v_lat, sig_lat), v_lat - speed * e_yaw, (e_fx, sig_fx), (e_fy, sig_fy),
                           (math.degrees(-e_wz), math.degrees(row("sigma_bias_w_z"))), float(ex[-1]), float(ey[-1]))


@dataclass(frozen=True)
class EndInformation:
    """The filter's own covariance of the m-frame error at the window's end, and the achieved error."""

    sigma_lon_m: float
    sigma_lat_m: float
    nees: float
    p_exceed: float            # P(|e_m(t1)| > BOUND_M) for N(0, cov)
    p_exceed_lon: float        # P(|e_m,x(t1)| > BOUND_M): the along-track part alone
    updates_in_window: int
    map_error_m: float         # |the linear map applied to the achieved errors - the achieved m-frame error|


def end_information(drive, sets: list[str], replayed: CausalReplay | None = None) -> EndInformation:
    from evade.nav import truth_at_imu, truth_m_frame
    from evade.nav.eskf import E_ATT, E_POS
    from evade.nav.smoother import transition_interval
    from evade.tuning import horizontal_error_n_m

    r = replayed or replay_causal(drive, sets)
    prof, nav, hist = r.profile, r.nav, r.history
    t = nav["t"].to_numpy(float)
    w = np.flatnonzero(nav["maneuver_active"].to_numpy(bool) & np.isfinite(nav["x_m"].to_numpy(float)))
    k0, k1 = int(w[0]), int(w[-1])
    th = hist["t"]
    i0, i1 = (int(np.searchsorted(th, t[k])) for k in (k0, k1))
    n = hist["P"].shape[1]
    phi = np.eye(n)
    updates = 0
    for i in range(i0, i1):
        _, p_pred, phi_i = transition_interval(hist["x"][i], hist["P"][i], hist["u"][i], hist["u"][i + 1],
                                               th[i + 1] - th[i], hist["q_psd"], hist["bias_rate_per_s"],
                                               hist["dt_nominal"], hist["gap_var"])
        phi = phi_i @ phi
        updates += int(np.abs(hist["P"][i + 1] - p_pred).max() > 1e-9 * np.abs(p_pred).max())
    p0, p1 = hist["P"][i0], hist["P"][i1]
    # the joint covariance of the two error states holds without an update inside the window; with
    # one (a variant with the NHC or the wheel row in the manoeuvre) the cross term would need its
    # gain, so the figures are not formed
    cov = np.block([[p0, p0 @ phi.T], [phi @ p0, p1]]) if updates == 0 else np.full((2 * n, 2 * n), np.nan)
    yaw0 = float(nav["yaw"].iloc[k0])
    c, s = math.cos(yaw0), math.sin(yaw0)
    m_r0t = np.array([[c, s], [s, -c]])                  # M R0^T
    p_m = np.array([nav["x_m"].iloc[k1], nav["y_m"].iloc[k1]], float)
    a = np.zeros((2, 2 * n))
    a[:, E_POS:E_POS + 2] = -m_r0t
    a[:, n + E_POS:n + E_POS + 2] = m_r0t
    a[:, E_ATT + 2] = [-p_m[1], p_m[0]]                  # J p_m (yaw error = the attitude error's down part)
    cov_e = a @ cov @ a.T
    tm = truth_m_frame(drive.truth, t[k0], prof)
    ok = np.isfinite(tm["x_m"].to_numpy(float))
    e = np.array([nav["x_m"].iloc[k1] - np.interp(t[k1], tm["t"][ok], tm["x_m"][ok]),
                  nav["y_m"].iloc[k1] - np.interp(t[k1], tm["t"][ok], tm["y_m"][ok])])
    # the map on the achieved errors (estimate - truth at the IMU), against the achieved m-frame error
    tr = truth_at_imu(drive.truth, prof)
    yaw_t0 = float(np.interp(t[k0], tr["t"], np.unwrap(tr["yaw"].to_numpy(float))))
    d_n, d_e = horizontal_error_n_m(nav, tr)
    x_err = np.zeros(2 * n)
    for off, k in ((0, k0), (n, k1)):
        x_err[off + E_POS], x_err[off + E_POS + 1] = d_n[k], d_e[k]
    x_err[E_ATT + 2] = math.remainder(yaw0 - yaw_t0, 2 * math.pi)
    map_error = float(np.abs(a @ x_err - e).max())
    if updates:
        return EndInformation(math.nan, math.nan, math.nan, math.nan, math.nan, updates, map_error)
    z = np.random.default_rng(0).multivariate_normal(np.zeros(2), cov_e, 400_000)
    return EndInformation(math.sqrt(cov_e[0, 0]), math.sqrt(cov_e[1, 1]), float(e @ np.linalg.solve(cov_e, e)),
                          float((np.hypot(z[:, 0], z[:, 1]) > BOUND_M).mean()),
                          float(math.erfc(BOUND_M / (math.sqrt(2.0 * cov_e[0, 0])))), updates, map_error)


REAR_DRIVE_SHARE = 0.4     # the simulated car's 4MOTION: evade/sim/scenario.py drive_split_front = 0.6


def wheel_slip_in_window(drive) -> str:
    """The rear axle's slip velocity lambda v_x in the manoeuvre window (the simulator's truth)
    against the linear slip model lambda = F_x,r / (2 C_lambda) with the rear drive force
    F_x,r = share m (a_x + l_r / l a_y delta) (the acceleration plus the front lateral force's
    share along the body x axis) and C_lambda the profile's tyre.long_stiffness_rear_n; and the
    model's gain fitted to the truth itself (what no filter has)."""
    tr, v = drive.truth, drive.profile["vehicle"]
    t, vx = tr["t"].to_numpy(float), tr["v_x"].to_numpy(float)
    lam = 0.5 * (tr["lambda_rl"] + tr["lambda_rr"]).to_numpy(float)
    wheelbase = float(v["l_f_m"]) + float(v["l_r_m"])
    cornering = (tr["a_y"] * tr["steer_angle"]).to_numpy(float)        # a_y delta: the front force along x
    a_drive = tr["a_x"].to_numpy(float) + float(v["l_r_m"]) / wheelbase * cornering
    win = tr["maneuver_active"].to_numpy(bool)
    gain = REAR_DRIVE_SHARE * float(v["mass_kg"]) / (2.0 * float(drive.profile["tyre"]["long_stiffness_rear_n"]))
    fit = t > t[0] + 3.0
    gain_fit = float(np.linalg.lstsq(a_drive[fit, None], lam[fit], rcond=None)[0][0])
    slip = lam * vx
    res = (lam - gain * a_drive) * vx
    res_fit = (lam - gain_fit * a_drive) * vx
    return (f"rear-axle slip velocity in the window: mean {slip[win].mean():.3f} m/s, max {slip[win].max():.3f}; "
            f"the profile's slip model (gain {gain:.4f} per m/s^2) leaves mean {res[win].mean():+.3f}, "
            f"RMS {np.sqrt(np.mean(res[win] ** 2)):.3f} m/s; the gain fitted to the truth ({gain_fit:.4f}) "
            f"mean {res_fit[win].mean():+.3f}, RMS {np.sqrt(np.mean(res_fit[win] ** 2)):.3f} m/s")


def _fmt(pair, prec=3) -> str:
    return f"{pair[0]:+.{prec}f} ({pair[1]:.{prec}f})"


def run() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first", type=int, default=1)
    ap.add_argument("--work", default=None)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE,...")
    ap.add_argument("--no-default", action="store_true", help="skip the default (aids on) variant")
    ap.add_argument("--information", action="store_true",
                    help="also the filter's own covariance of the m-frame error at the window's end (docstring)")
    args = ap.parse_args()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="evade-nav-outage-dlc-"))
    work.mkdir(parents=True, exist_ok=True)
    from evade.formats.drive import open_drive

    variants = [] if args.no_default else [("default", [])]
    for v in args.variant:
        name, _, sets = v.partition("=")
        variants.append((name, [s for s in sets.split(",") if s]))
    drives = simulate(work, list(range(args.first, args.first + args.seeds)))
    print(f"15-s GNSS outage from 3 s before the manoeuvre, causal, against the truth at t0 (own 1 sigma); work {work}")
    print(f"{'variant':>10} {'seed':>4} {'max [m]':>8} {'yaw [deg]':>16} {'v_lon [m/s]':>16} {'v_lat [m/s]':>16} "
          f"{'-v yaw':>7} {'f_x [m/s2]':>16} {'f_y [m/s2]':>16} {'w_z [deg/s]':>18} {'end x':>7} {'end y':>7}")
    res: dict[str, list[float]] = {}
    info: dict[str, list[EndInformation]] = {}
    if args.information:
        print(wheel_slip_in_window(open_drive(drives[0])))
    for path in drives:
        d = open_drive(path)
        seed = int(path.stem.rsplit("_s", 1)[1])
        for name, sets in variants:
            replayed = replay_causal(d, sets)
            r = diagnose(d, sets, replayed)
            res.setdefault(name, []).append(r.hor_max_m)
            print(f"{name:>10} {seed:>4} {r.hor_max_m:8.3f} {_fmt(r.yaw_deg):>16} {_fmt(r.v_lon_mps):>16} "
                  f"{_fmt(r.v_lat_mps):>16} {r.v_lat_body_mps:+7.3f} {_fmt(r.f_x_mps2, 4):>16} "
                  f"{_fmt(r.f_y_mps2, 4):>16} {_fmt(r.w_z_dps, 4):>18} "
                  f"{r.end_lon_m:+7.3f} {r.end_lat_m:+7.3f}", flush=True)
            if args.information:
                e = end_information(d, sets, replayed)
                info.setdefault(name, []).append(e)
                print(f"{'':>10} {'':>4} own 1 sigma at the end: along {e.sigma_lon_m:.3f} "
                      f"across {e.sigma_lat_m:.3f} m, "
                      f"NEES {e.nees:.2f}, P(> {BOUND_M} m) {e.p_exceed:.3f} (along alone {e.p_exceed_lon:.3f}), "
                      f"updates in the window {e.updates_in_window}, map check {e.map_error_m:.4f} m", flush=True)
    for name, maxes in res.items():
        print(f"{name}: horizontal max <= {BOUND_M} m on {sum(m <= BOUND_M for m in maxes)}/{len(maxes)}; "
              "per seed " + " ".join(f"{m:.2f}" for m in maxes))
        if name in info and any(e.updates_in_window for e in info[name]):
            print(f"{name}: updates inside the window: the end covariance is not formed for this variant")
        elif name in info:
            es = info[name]
            p_in = [1.0 - e.p_exceed for e in es]
            print(f"{name}: own covariance at the end: 1 sigma along {np.mean([e.sigma_lon_m for e in es]):.3f}, "
                  f"across {np.mean([e.sigma_lat_m for e in es]):.3f} m; mean NEES {np.mean([e.nees for e in es]):.2f} "
                  f"(2 if consistent); end within {BOUND_M} m expected on {sum(p_in):.1f}/{len(es)}, "
                  f"all within with probability {np.prod(p_in):.3f} "
                  f"(along-track alone {np.prod([1 - e.p_exceed_lon for e in es]):.3f}); "
                  f"map check worst {max(e.map_error_m for e in es):.4f} m")


if __name__ == "__main__":
    run()
