"""The one stage table of the replay: every stage of the chain is one :class:`Stage` entry here.

An entry names the stage, the stages it needs (their result tables are its inputs), the function
that runs it, the run-directory tables it writes, its metric section and keys (the patterns of
docs/metrics.md the batch's columns, gates and tune objectives accept), the profile sections it
reads, and what ``evade tune-covariances --stage`` may tune in it. Everything that used to list the
stages reads this table: the replay (:mod:`evade.pipeline`), ``--stages`` parsing, the run
directory's file names (:mod:`evade.formats.rundir`), tune-covariances and the batch's metric
columns (:mod:`evade.runner`).

Adding a stage is one entry in :data:`TABLE` (after the stages it needs) plus its own module and
its test. The table is read at call time, so a test may extend it temporarily
(``monkeypatch.setattr(evade.stages, "TABLE", evade.stages.TABLE + (toy,))``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from evade.errors import DataError
from evade.profile import Profile
from evade.runlog import RunLog

if TYPE_CHECKING:      # the CLI reads this table to build its options: `evade --help` need not import pandas
    import pandas as pd


class StageSkipped(Exception):
    """Raised by a stage's function when the drive lacks what it needs: the stage is recorded as
    not run with ``why`` (metrics.json "missing"), the replay goes on."""

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why


@dataclass(frozen=True)
class StageInput:
    """What a stage's function is handed: the drive's canonical tables, the simulator's truth
    (or None), the effective profile, the run log, a progress callback, the result tables of
    the stages it needs (by table name; for ``nav`` the causal solution the chain reads), and
    whether the stage was asked for by name (``--stages``) rather than needed by a later one."""

    tables: Mapping[str, pd.DataFrame]
    truth: pd.DataFrame | None
    profile: Profile
    log: RunLog
    progress: Callable[..., None] | None
    inputs: Mapping[str, pd.DataFrame]
    requested: bool


@dataclass(frozen=True)
class Tuning:
    """What ``tune-covariances --stage NAME`` tunes: the profile sections whose keys take effect
    in this stage (a key of another stage's section is refused), the default objective and the
    NEES/NIS objective of ``--objective consistency`` (None: not defined for this stage)."""

    name: str
    sections: tuple[str, ...]
    objective: str
    consistency: str | None = None


@dataclass(frozen=True)
class Stage:
    name: str
    needs: tuple[str, ...]
    run: Callable[[StageInput], Mapping[str, pd.DataFrame | None]]  # -> {table name: table}
    table: str                                  # the run-directory table it writes: <table>.parquet
    without_needs: str = ""                     # "missing" reason when a needed stage has no result
    optional_tables: Mapping[str, str] = field(default_factory=dict)  # other tables -> the schema they follow
    metric_section: str = ""                    # its section of metrics.json ("" = the stage name)
    metric_keys: tuple[str, ...] = ()           # regular expressions of its dotted metric keys
    metrics: Callable[[pd.DataFrame, Any], dict] | None = None  # its metrics.json section (None: reports.metrics)
    profile_sections: tuple[str, ...] = ()      # the profile sections it reads
    tuning: Tuning | None = None
    references: Callable[[StageInput, Any], dict[str, pd.DataFrame]] | None = None  # frames its result is compared in
    columns: Mapping[str, Any] = field(default_factory=dict)  # unit/frame/description (evade.schema.Col) by column
    # the car-specific profile keys it reads (evade.profile.REQUIRED_KEYS): always, and only when
    # the drive has a table (drive table -> keys); the replay's preflight refuses to run the stage
    # while one of them is unset (NaN, as `evade profile init --from` leaves them)
    requires: tuple[str, ...] = ()
    requires_with: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def required_keys(self, tables: Any) -> tuple[str, ...]:
        """The car-specific keys this stage reads on a drive with ``tables`` (names or a mapping)."""
        keys = list(self.requires)
        for table, more in self.requires_with.items():
            if table in tables:
                keys += [k for k in more if k not in keys]
        return tuple(keys)

    @property
    def section(self) -> str:
        return self.metric_section or self.name

    @property
    def tables(self) -> tuple[str, ...]:
        return (self.table, *self.optional_tables)


# --------------------------------------------------------------------------- the stages' functions
def _run_nav(x: StageInput) -> dict[str, pd.DataFrame | None]:
    imu = x.tables.get("imu")
    if imu is None or "gnss" not in x.tables:
        why = "the drive has no " + " and no ".join(n for n, ok in (("imu", imu is not None), ("gnss", "gnss" in x.tables))
                                                    if not ok) + " table"
        if x.requested and x.profile["replay"]["navigation"] == "filter":
            raise DataError(f"navigation needs IMU and GNSS data: {why} (check the profile's [signals.imu_*] mapping "
                            "and `evade info`)")
        raise StageSkipped(why)
    from evade import nav as nav_stage

    causal, smoothed = nav_stage.run_nav_solutions(x.tables, x.profile, x.log, progress=x.progress)
    # with a smoother the smoothed solution is the navigation result that is evaluated; the
    # estimator and the controller see the causal one of the same filter pass, what a real-time
    # filter could have given them
    return {"nav": causal if smoothed is None else smoothed, "nav_causal": None if smoothed is None else causal}


def _run_vse(x: StageInput) -> dict[str, pd.DataFrame | None]:
    if "vehicle" not in x.tables:
        why = "the drive has no vehicle table (wheel speeds, steering angle)"
        x.log.warning("pipeline", "state estimation skipped: " + why, key="vse_skipped")
        raise StageSkipped(why)
    from evade import vse as vse_stage

    return {"vse": vse_stage.run_vse(x.tables, x.inputs["nav"], x.profile, x.log, progress=x.progress)}


def _run_control(x: StageInput) -> dict[str, pd.DataFrame | None]:
    from evade import control as control_stage

    return {"control": control_stage.run_open_loop(x.tables, x.inputs["nav"], x.inputs["vse"], x.profile, x.log,
                                                   progress=x.progress)}


def _covers(table: pd.DataFrame, tcol: str, t0: float, what: str, log: RunLog) -> bool:
    """Whether ``table`` has samples on both sides of the manoeuvre start ``t0`` (its m-frame
    origin is interpolated there); says so in the run log when not."""
    from evade.nav import reaches_origin

    t = table[tcol].to_numpy(float) if tcol in table and len(table) else np.zeros(0)
    if reaches_origin(t, t0):
        return True
    t = t[np.isfinite(t)]
    span = f"{t[0]:.3f}..{t[-1]:.3f} s" if len(t) else "no samples"
    log.warning("pipeline", f"{what} does not cover the manoeuvre start t0 = {t0:.3f} s ({span}): "
                "no metrics against it", key="reference_short")
    return False


def gnss_baseline(gnss: pd.DataFrame, nav: pd.DataFrame, t0: float, profile: Profile,
                  r_imu_antenna_b=None) -> pd.DataFrame | None:
    """The raw-sensor baseline for the navigation table: the receiver's own position moved from
    the antenna to CG with the filter's attitude and put through the same m-frame transformation,
    and its velocity, at the epochs' validity times. ``r_imu_antenna_b`` (default
    mounting.r_imu_antenna_b_m): another receiver's antenna, e.g. a reference receiver's, whose
    velocity is then moved to the IMU as well (with the rates of the differentiated attitude),
    comparable with nav.vel_n/vel_e."""
    from evade.nav.maneuver import body_rate_from_euler, dcm_b_n_rows, move_velocity, reaches_origin, to_m_frame

    g = gnss[np.isfinite(gnss["t_valid"]) & gnss["valid"].astype(bool)].sort_values("t_valid")
    t = g["t_valid"].to_numpy(float)
    ok = np.isfinite(nav["yaw"].to_numpy(float))  # the filter's attitude once initialised
    tn = nav["t"].to_numpy(float)[ok]
    if len(t) < 2 or len(tn) < 2 or not reaches_origin(t, t0):
        return None
    att = {c: np.interp(t, tn, np.unwrap(nav[c].to_numpy(float)[ok]), left=np.nan, right=np.nan)
           for c in ("roll", "pitch", "yaw")}
    antenna = profile["mounting"]["r_imu_antenna_b_m"] if r_imu_antenna_b is None else r_imu_antenna_b
    r_antenna_cg_b = np.subtract(profile["mounting"]["r_imu_cg_b_m"], antenna)
    x_m, y_m, _ = to_m_frame(t, g["lat"].to_numpy(float), g["lon"].to_numpy(float), g["height"].to_numpy(float),
                             att["roll"], att["pitch"], att["yaw"], t0, r_antenna_cg_b, keep_before=1)
    vel = g[["vel_n", "vel_e", "vel_d"]].to_numpy(float)
    if r_imu_antenna_b is not None:   # the baseline keeps the receiver's own velocity, as before
        ok = np.isfinite(att["roll"]) & np.isfinite(att["pitch"]) & np.isfinite(att["yaw"])
        moved = np.full_like(vel, np.nan)
        if ok.sum() >= 2:
            a = {c: v[ok] for c, v in att.items()}
            w_b = body_rate_from_euler(t[ok], a["roll"], a["pitch"], a["yaw"])
            moved[ok] = move_velocity(vel[ok], dcm_b_n_rows(a["roll"], a["pitch"], a["yaw"]), w_b,
                                      -np.asarray(antenna, float))
        vel = moved
    import pandas as pd

    return pd.DataFrame({"t": t, "x_m": x_m, "y_m": y_m, "vel_n": vel[:, 0], "vel_e": vel[:, 1]})


def _nav_references(x: StageInput, result: Any) -> dict[str, pd.DataFrame]:
    """The reference frames that need the navigation solution: OxTS, truth and GNSS in the m-frame
    of the solution's own origin time, and the Correvit moved to CG with its attitude; the
    references replay.reference names besides (evade.sources)."""
    from evade import nav as nav_stage

    refs: dict[str, pd.DataFrame] = {}
    nav = result.nav if result.nav is not None else result.nav_for_chain
    # the origin time of the navigation solution's own m-frame, so that every m-frame shares it
    # exactly (10 ms are 0.17 m at 17 m/s); the window start when the drive has no manoeuvre
    t0 = nav_stage.maneuver_origin_time(nav)
    if not np.isfinite(t0):
        t0 = result.window[0]
    tables, truth, profile = x.tables, x.truth, x.profile
    if "reference" in tables and np.isfinite(t0) and _covers(tables["reference"], "t", t0, "the OxTS reference", x.log):
        refs["ref_m"] = nav_stage.reference_m_frame(tables["reference"], t0, profile)
    if truth is not None and np.isfinite(t0) and _covers(truth, "t", t0, "the truth", x.log):
        refs["truth_m"] = nav_stage.truth_m_frame(truth, t0, profile)
    if "gnss" in tables and np.isfinite(t0) and result.nav is not None:
        gnss_m = gnss_baseline(tables["gnss"], result.nav, t0, profile)
        if gnss_m is not None:
            refs["gnss_m"] = gnss_m
    if "correvit" in tables:
        from evade import vse as vse_stage

        ref = vse_stage.correvit_at_cg(tables["correvit"], result.nav_for_chain, profile)
        choice = result.reference_choice
        only_correvit = choice is not None and choice.chosen == "correvit"   # it judges v_x, v_y only
        if "yaw_rate" not in ref and "reference" in tables and "w_z" in tables["reference"] and not only_correvit:
            oxts = tables["reference"]  # the Correvit has no yaw rate: the OxTS' (FRD -> FLU, (4.3))
            ref = ref.assign(yaw_rate=np.interp(ref["t"], oxts["t"], -oxts["w_z"], left=np.nan, right=np.nan))
        refs["correvit_cg"] = ref
    if np.isfinite(t0):
        refs.update(_chosen_references(x, result, nav, t0))
    return refs


def _chosen_references(x: StageInput, result: Any, nav: pd.DataFrame, t0: float) -> dict[str, pd.DataFrame]:
    """The frames of the references only replay.reference brings in: the second GNSS receiver
    (gnss_reference_m) and the external table (external_m, external_cg) in the m-frame, and the
    OxTS at CG for the estimator (oxts_cg)."""
    from evade import nav as nav_stage
    from evade.nav.external import navigation_from_ins, vehicle_velocities

    choice, tables, profile = result.reference_choice, x.tables, x.profile
    if choice is None:
        return {}
    refs: dict[str, pd.DataFrame] = {}
    kinds = {choice.nav, choice.vse}
    m = profile["mounting"]
    if "gnss" in kinds and "gnss_reference" in tables:
        g = gnss_baseline(tables["gnss_reference"], nav, t0, profile, m["r_imu_gnss_reference_b_m"])
        if g is not None:
            refs["gnss_reference_m"] = g
    if "external" in kinds and "external_reference" in tables:
        ext = tables["external_reference"]
        if _covers(ext, "t", t0, "the external reference", x.log):
            refs["external_m"] = nav_stage.point_m_frame(ext, t0, profile, m["r_imu_external_reference_b_m"])
        if choice.vse == "external" and {"f_x", "f_y", "f_z"} <= set(ext.columns):
            refs["external_cg"] = vehicle_velocities(navigation_from_ins(
                ext, m["r_imu_external_reference_b_m"], None, profile, RunLog(), "the external reference"))
    if choice.vse == "oxts" and "reference" in tables:
        refs["oxts_cg"] = vehicle_velocities(navigation_from_ins(tables["reference"], m["r_imu_oxts_b_m"], None,
                                                                 profile, RunLog(), "the OxTS"))
    return refs


# --------------------------------------------------------------------------------------- the table
_STAT = r"(max|rmse|mean|p95|n)"
_NAV_SUB = r"(\.(vs_truth|baseline_gnss|causal|causal\.vs_truth|reference_vs_truth))?"

TABLE: tuple[Stage, ...] = (
    Stage("nav", (), _run_nav, "nav", optional_tables={"nav_causal": "nav"},
          metric_keys=(rf"nav{_NAV_SUB}\.(pos_x|pos_y|pos_hor|vel_n|vel_e|vel_hor|yaw)\.{_STAT}",
                       rf"nav{_NAV_SUB}\.pos_step_max", r"nav\.(gnss_updates|gnss_rejected)",
                       r"nav\.consistency\.(nis_all|nis_in_95_share|rejected_share|rejection_ratio|reject_run_max|epochs"
                       r"|nees_pos_in_95_share)"),
          profile_sections=("nav",),
          requires=("mounting.r_imu_antenna_b_m", "mounting.r_imu_cg_b_m"),
          requires_with={"reference": ("mounting.r_imu_oxts_b_m",), "correvit": ("mounting.r_imu_correvit_b_m",)},
          tuning=Tuning("nav", ("nav",), "nav.pos_hor.rmse + nav.pos_hor.max",  # Table 3.1 criteria
                        "abs(log(consistency.nav.nees_pos)) + abs(log(consistency.nav.nis))"),
          references=_nav_references),
    Stage("vse", ("nav",), _run_vse, "vse", without_needs="no navigation solution",
          metric_keys=(rf"vse(\.vs_truth|\.smoothed)?\.(vx|vy|yaw_rate)\.{_STAT}", rf"vse\.fused\.vy\.{_STAT}",
                       rf"vse\.baseline_wheel_speed\.vx\.{_STAT}",
                       r"vse\.(theta_fx|theta_fy|theta_fy_adapting_share|theta_fy_sigma_data)"),
          profile_sections=("vse",),
          # without a vehicle table the stage is skipped, so its keys are needed only with one
          requires_with={"vehicle": ("vehicle.mass_kg", "vehicle.yaw_inertia_kgm2", "vehicle.l_f_m", "vehicle.l_r_m",
                                     "vehicle.track_front_m", "vehicle.track_rear_m", "vehicle.h_cg_m",
                                     "tyre.cornering_stiffness_front_npr", "tyre.cornering_stiffness_rear_npr",
                                     "tyre.long_stiffness_front_n", "tyre.long_stiffness_rear_n",
                                     "mounting.r_imu_cg_b_m", "signals.steer_angle.factor")},
          # ch. 4.7: v_y, the quantity no series sensor measures
          tuning=Tuning("vse", ("vse",), "vse.vy.rmse", "abs(log(consistency.vse.nees_vy))")),
    Stage("control", ("nav", "vse"), _run_control, "control",
          without_needs="needs the navigation and state-estimation results",
          metric_keys=(rf"control\.(dy|dy_true|dy_ref|v_cg)\.{_STAT}",
                       r"control\.(a_y_peak|a_hor_peak|slip_violation_max|qp_failures|steps)",
                       rf"control\.vs_recorded\.(steer_angle_ref|accel_ref)\.{_STAT}",
                       r"control\.(solve_ms|step_ms)\.(median|p99|max|first|max_after_first)"),
          profile_sections=("disturbance", "path", "mpc", "speed_profile"),
          requires_with={"vehicle": ("vehicle.mass_kg", "vehicle.yaw_inertia_kgm2", "vehicle.l_f_m", "vehicle.l_r_m",
                                     "vehicle.steer_time_constant_s", "vehicle.brake_time_constant_s",
                                     "tyre.cornering_stiffness_front_npr", "tyre.cornering_stiffness_rear_npr")},
          tuning=Tuning("disturbance", ("disturbance", "mpc"), "control.dy.rmse")),
)


# ------------------------------------------------------------------------------- reading the table
def all_stages() -> tuple[Stage, ...]:
    """The stages in the order they run (each after the stages it needs)."""
    return TABLE


def names() -> tuple[str, ...]:
    return tuple(s.name for s in TABLE)


def get(name: str) -> Stage:
    for s in TABLE:
        if s.name == name:
            return s
    raise KeyError(name)


def with_needs(requested: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The requested stages and every stage they need, in table order."""
    want = set(requested)
    for s in reversed(TABLE):
        if s.name in want:
            want.update(s.needs)
    return tuple(s.name for s in TABLE if s.name in want)


def table_files() -> tuple[str, ...]:
    """The run-directory tables the stages write when they run (<name>.parquet)."""
    return tuple(s.table for s in TABLE)


def optional_files() -> dict[str, str]:
    """Tables a run may hold besides the stages' -> the stage table whose columns they follow."""
    return {k: v for s in TABLE for k, v in s.optional_tables.items()}


def stage_of_table(table: str) -> Stage | None:
    return next((s for s in TABLE if table in s.tables), None)


def metric_sections() -> tuple[str, ...]:
    """The sections of metrics.json that hold metric keys: each stage's, then "stages" (timing)."""
    return (*(s.section for s in TABLE), "stages")


def metric_key_re() -> re.Pattern[str]:
    """Every documented metric key (docs/metrics.md): the stages' patterns and their timing."""
    patterns = [p for s in TABLE for p in s.metric_keys]
    patterns.append(rf"stages\.({'|'.join(re.escape(n) for n in names())})\.(seconds|real_time_factor)")
    return re.compile("^(" + "|".join(patterns) + ")$")


def stage_of_metric(key: str) -> str:
    """The stage a dotted metric key belongs to (``stages.<name>.*`` -> name)."""
    parts = key.split(".")
    if parts[0] == "stages" and len(parts) > 1:
        return parts[1]
    return next((s.name for s in TABLE if s.section == parts[0]), parts[0])


def tuning_stages() -> dict[str, tuple[str, ...]]:
    """tune-covariances --stage NAME -> the stages replayed to evaluate it (the tuned one last)."""
    return {s.tuning.name: with_needs((s.name,)) for s in TABLE if s.tuning is not None}


def tuning_of(name: str) -> tuple[Stage, Tuning]:
    """The stage and its Tuning for ``tune-covariances --stage NAME``."""
    for s in TABLE:
        if s.tuning is not None and s.tuning.name == name:
            return s, s.tuning
    raise KeyError(name)
