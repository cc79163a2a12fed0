"""The replay: canonical tables of one drive -> the stages of evade.stages.TABLE (navigation ->
state estimation -> control).

Each stage is a function of tables that returns a table (see docs/dev/interfaces.md and
evade/stages.py); this module only runs them in the table's order, decides the evaluation window, and puts the references (OxTS, Correvit, the
simulator's truth) into the frames the metrics compare in. It never opens a file.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from evade import faults, frozen, sources
from evade.clockstep import repair_clock_steps
from evade import stages as stage_table
from evade.errors import DataError, ProfileError
from evade.profile import Profile, is_unset, required_doc
from evade.runlog import RunLog
from evade.stages import Stage, StageInput, StageSkipped, gnss_baseline  # noqa: F401 - gnss_baseline: old home

STAGES = stage_table.names()  # the stages of evade.stages.TABLE when this module was imported


@dataclass
class ReplayResult:
    nav: pd.DataFrame | None = None
    vse: pd.DataFrame | None = None
    control: pd.DataFrame | None = None
    references: dict[str, pd.DataFrame] = field(default_factory=dict)
    window: tuple[float, float, str] = (float("nan"), float("nan"), "none")
    stage_seconds: dict[str, float] = field(default_factory=dict)
    drive_seconds: float = 0.0
    missing: dict[str, str] = field(default_factory=dict)  # stage -> why it did not run
    nav_causal: pd.DataFrame | None = None  # the causal solution when nav.smoother smooths nav
    extra: dict[str, pd.DataFrame] = field(default_factory=dict)  # tables of stages without a field here
    # replay.navigation other than "filter": the navigation the later stages read, and what it is
    navigation: pd.DataFrame | None = None
    navigation_source: Any = None     # evade.sources.NavigationSource (None: the filter)
    reference_choice: Any = None      # evade.sources.ReferenceChoice (None: decided by the metrics)

    @property
    def nav_for_chain(self) -> pd.DataFrame | None:
        """What the later stages read: the navigation of replay.navigation when it is not the
        filter's, else always the causal navigation solution."""
        if self.navigation is not None:
            return self.navigation
        return self.nav_causal if self.nav_causal is not None else self.nav

    def get(self, table: str) -> pd.DataFrame | None:
        """A result table by its run-directory name (see evade.stages)."""
        return getattr(self, table) if table in _FIELDS else self.extra.get(table)

    def put(self, table: str, df: pd.DataFrame | None) -> None:
        if table in _FIELDS:
            setattr(self, table, df)
        elif df is not None:
            self.extra[table] = df

    def tables(self) -> dict[str, pd.DataFrame]:
        return {k: v for k, v in (("nav", self.nav), ("nav_causal", self.nav_causal), ("vse", self.vse),
                                  ("control", self.control), *self.extra.items()) if v is not None}


_FIELDS = ("nav", "nav_causal", "vse", "control")


def maneuver_window(tables: Mapping[str, pd.DataFrame], profile: Profile, log: RunLog) -> tuple[float, float, str]:
    """(t0, t1, source): the first contiguous span of the manoeuvre flag, or the whole drive."""
    margin = profile["replay"]["window_margin_s"]
    cmd = tables.get("commands")
    if profile["replay"]["window"] == "maneuver" and cmd is not None and "maneuver_active" in cmd and cmd["maneuver_active"].any():
        t = cmd["t"].to_numpy()
        flag = cmd["maneuver_active"].to_numpy(bool)
        i0 = int(np.argmax(flag))
        rest = np.flatnonzero(~flag[i0:])
        i1 = i0 + int(rest[0]) - 1 if len(rest) else len(flag) - 1
        if flag.sum() > i1 - i0 + 1:
            log.info("pipeline", "the manoeuvre flag has several spans; the first one is the evaluation window")
        cut = _flag_cut_by_data_end(cmd, i1, tables, log)
        return float(t[i0] - margin), float(t[i1] + margin), "maneuver flag" + (" (cut by the end of the commands data)" if cut else "")
    imu = tables.get("imu")
    base = imu if imu is not None else next(iter(tables.values()), None)
    if base is None or not len(base):
        return float("nan"), float("nan"), "none"
    tcol = "t" if "t" in base else "t_valid"
    if profile["replay"]["window"] == "maneuver":
        log.warning("pipeline", "no manoeuvre flag in the drive: the whole drive is the evaluation window",
                    key="no_maneuver_flag")
    return float(base[tcol].iloc[0]), float(base[tcol].iloc[-1]), "whole drive"


def _flag_cut_by_data_end(cmd: pd.DataFrame, i1: int, tables: Mapping[str, pd.DataFrame], log: RunLog) -> bool:
    """The manoeuvre flag is still set at the last row of the commands table while other data go
    on: the recording of the commands is cut (damaged chunk, truncated file), and so is the window."""
    if i1 != len(cmd) - 1:
        return False
    t_end = float(cmd["t"].iloc[-1])
    imu = tables.get("imu")
    t_imu = float(imu["t"].iloc[-1]) if imu is not None and len(imu) else t_end
    log.warning("pipeline", f"the manoeuvre flag is still set where the commands data end (t = {t_end:.3f} s"
                + (f", {t_imu - t_end:.2f} s before the IMU data end" if t_imu > t_end + 0.05 else "")
                + "): the evaluation window ends there, probably before the manoeuvre did "
                "(see the damaged or missing data above)", key="window_cut")
    return True


def wheel_speed_baseline(vehicle: pd.DataFrame) -> pd.DataFrame:
    """The raw-sensor baseline for v_x: the mean of the four wheel speeds."""
    cols = [c for c in ("wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr") if c in vehicle]
    return pd.DataFrame({"t": vehicle["t"].to_numpy(), "v_x": vehicle[cols].mean(axis=1).to_numpy()})


@dataclass(frozen=True)
class MissingValue:
    """A car-specific profile key a stage to run needs and that is not set (NaN)."""

    key: str
    what: str                   # what it is, with its unit
    stages: tuple[str, ...]     # the stages to run that read it
    source: str                 # where it was left unset (the profile file, --set ..., defaults)
    vector: bool = False        # a [forward, right, down] lever arm

    def line(self) -> str:
        where = self.source if self.source.endswith(".toml") else "your profile (--profile)"
        value = "[x,y,z]" if self.vector else "..."
        return (f"profile key {self.key} is not set (REQUIRED: {self.what}; read by stage"
                f"{'s' if len(self.stages) > 1 else ''} {', '.join(self.stages)}); set it in {where} "
                f"or with --set {self.key}={value}")


def missing_values(tables: Mapping[str, Any], profile: Profile, stages: tuple[str, ...] | None = None
                   ) -> list[MissingValue]:
    """Every car-specific key a stage of ``stages`` (and the stages they need) reads on a drive with
    ``tables`` and that ``profile`` leaves unset, in the table's order of stages."""
    to_run = stage_table.with_needs(stage_table.names() if stages is None else tuple(stages))
    readers: dict[str, list[str]] = {}
    for stage in stage_table.all_stages():
        if stage.name in to_run:
            for key in stage.required_keys(tables):
                readers.setdefault(key, []).append(stage.name)
    out = []
    for key, names in readers.items():
        try:
            value = profile.get(key)
        except ProfileError:
            continue   # e.g. a [signals.X] entry the profile does not have
        if is_unset(value):
            out.append(MissingValue(key, required_doc(key), tuple(names), profile.origins.get(key, "defaults"),
                                    isinstance(value, list)))
    return out


def preflight(tables: Mapping[str, Any], profile: Profile, stages: tuple[str, ...] | None = None) -> None:
    """Before any stage runs: a ProfileError naming every unset car-specific key the requested
    stages need, one line each (``evade profile init --from`` leaves them NaN)."""
    missing = missing_values(tables, profile, stages)
    if missing:
        raise ProfileError("\n".join(m.line() for m in missing))


def _timed(result: ReplayResult, stage: str, fn: Callable[[], Any]) -> Any:
    t0 = time.perf_counter()
    out = fn()
    result.stage_seconds[stage] = time.perf_counter() - t0
    return out


def replay(tables: Mapping[str, pd.DataFrame], truth: pd.DataFrame | None, profile: Profile, log: RunLog,
           stages: tuple[str, ...] | None = None, progress: Callable[..., None] | None = None,
           cached: Mapping[str, pd.DataFrame] | None = None) -> ReplayResult:
    """Run the requested stages (default: all of evade.stages.TABLE) and the stages they need, in
    the table's order. ``cached`` may hold results of earlier stages (e.g. the navigation table
    when only the estimator is being tuned, with ``nav_causal`` beside it when it was smoothed)
    which are then used as they are."""
    known = stage_table.names()
    stages = known if stages is None else tuple(stages)
    unknown = [s for s in stages if s not in known]
    if unknown:
        raise DataError(f"unknown stage(s) {', '.join(unknown)}; expected some of {', '.join(known)}")
    preflight(tables, profile, stages)
    log.add_faults(faults.scan_inputs(tables))      # faults visible in the input tables (evade.faults)
    tables = repair_clock_steps(tables, profile["time"]["clock_step_back"], log)
    cached = dict(cached or {})
    tables = frozen.mask_frozen(tables, profile, log)   # frozen signals treated as missing
    result = ReplayResult()
    result.window = maneuver_window(tables, profile, log)
    imu = tables.get("imu")
    if imu is not None and len(imu) > 1:
        result.drive_seconds = float(imu["t"].iloc[-1] - imu["t"].iloc[0])
    if truth is not None:
        result.references["truth"] = truth
    result.reference_choice = sources.choose_reference(tables, truth, profile)
    to_run = stage_table.with_needs(stages)
    chain_nav = sources.chain_navigation(tables, profile, log)
    if chain_nav is not None:
        result.navigation, result.navigation_source = chain_nav
        # the later stages need only this table: the filter runs when it is asked for itself
        to_run = tuple(s for s in to_run if s != "nav" or s in stages)
        if "nav" not in to_run:
            result.missing["nav"] = (f"not asked for: the later stages read the navigation of "
                                     f"{result.navigation_source.table} (replay.navigation = "
                                     f"{result.navigation_source.kind})")
    for stage in stage_table.all_stages():
        x = StageInput(tables, truth, profile, log, progress, _inputs(result, stage), stage.name in stages)
        if stage.table in cached:
            for name in stage.tables:
                result.put(name, cached.get(name))
        elif stage.name in to_run:
            _run_stage(result, stage, x)
        if stage.references is not None and (result.get(stage.table) is not None
                                             or (stage.table == "nav" and result.navigation is not None)):
            result.references.update(stage.references(x, result))
    if "vehicle" in tables:
        result.references["wheel_speed_vx"] = wheel_speed_baseline(tables["vehicle"])
    for stage, why in result.missing.items():
        log.info("pipeline", f"stage {stage} not run: {why}")
    log.add_faults(faults.scan_results(result.tables()))
    return result


def _inputs(result: ReplayResult, stage: Stage) -> dict[str, pd.DataFrame]:
    """The result tables of the stages ``stage`` needs; for nav the causal solution (with a
    smoother the estimator and the controller read what a real-time filter could have given)."""
    out = {}
    for need in stage.needs:
        table = stage_table.get(need).table
        df = result.nav_for_chain if table == "nav" else result.get(table)
        if df is not None:
            out[table] = df
    return out


def _run_stage(result: ReplayResult, stage: Stage, x: StageInput) -> None:
    if any(stage_table.get(n).table not in x.inputs for n in stage.needs):
        result.missing[stage.name] = stage.without_needs or f"needs {', '.join(stage.needs)}"
        return
    try:
        out = _timed(result, stage.name, lambda: stage.run(x))
    except StageSkipped as skip:
        result.missing[stage.name] = skip.why
        return
    for name, df in out.items():
        result.put(name, df)
