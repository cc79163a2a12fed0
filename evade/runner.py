"""The library API of what the commands do: replay one drive (:func:`replay` -> :class:`Run`),
and run a batch of drives (:func:`batch`) through one executor interface (inline, a process pool
or Dask distributed), with cache, gates, baselines and JUnit output; also the per-drive evaluation
of tune-covariances on the same executor. docs/dev/api.md shows how to call it.

This is the top floor of evade/: the one module of the core that uses evade.formats (reading the
drive, writing the run directory) and evade.reports (metrics, the report). The CLI parses options,
calls these functions and prints.
"""

from __future__ import annotations

import concurrent.futures as cf
import fnmatch
import glob
import json
import math
import os
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from evade import __version__
from evade import stages as stage_table
from evade.errors import ConfigError, EvadeError
from evade.formats.rundir import Run
from evade.gates import (Gate, GateResult, GateSpec, evaluate_gates, flatten, fmt_value,  # noqa: F401 - API
                         load_gates, metric_values, not_available)

PathLike = str | os.PathLike


def _as_list(profile: PathLike | Sequence[PathLike] | None) -> list[str]:
    """``profile=`` of the API: one overlay file, several, or none."""
    if profile is None:
        return []
    if isinstance(profile, (str, os.PathLike)):
        return [str(profile)]
    return [str(p) for p in profile]


# ----------------------------------------------------------------------------------------- replay
# Files `evade replay` (and `evade batch`) write into a run directory (formats/rundir.py, the
# report of reports/report.py, batch's cache stamp); a leftover .<name>.tmp<pid> of an interrupted
# atomic write counts too. Only these are ever removed from a run directory.
_RUN_FILES = {"metrics.json", "run.toml", "run.log", "cache.json", "report.md", "report.html", "tables.json",
              ".evade-incomplete"}   # the last: formats.outdir.INCOMPLETE, an interrupted run's mark
_RUN_PATTERNS = ("reference_*.parquet", "table_*.csv", ".*.tmp*")


def _is_run_file(name: str) -> bool:
    if name in _RUN_FILES or name in {f"{n}.parquet" for n in (*stage_table.table_files(), *stage_table.optional_files())}:
        return True
    if any(fnmatch.fnmatchcase(name, pat) for pat in _RUN_PATTERNS):
        return True
    if name.endswith(".png"):
        try:
            from evade.reports import FIGURE_KEYS     # not evade.reports.plots: no matplotlib for this
        except ImportError:  # pragma: no cover - reports are part of evade
            return False
        return name[:-4] in FIGURE_KEYS
    return False


def clear_run_dir(out: Path, log: Any) -> None:
    """Prepare ``out`` for a new run. In a run directory of an earlier run (it holds run.toml) the
    files evade writes are removed, so that nothing of the earlier run (a report after
    --no-report, a control.parquet after --stages nav, reference tables) survives beside the new
    one; any other file or folder is kept and named in a warning. So is a directory an interrupted
    run left (formats.outdir.INCOMPLETE); the mark is set before anything is removed, so an
    interrupted clearing is redone next time."""
    from evade.formats.outdir import INCOMPLETE, is_incomplete, mark_incomplete

    if not out.is_dir():
        return
    entries = sorted(out.iterdir())
    ours = [e for e in entries if e.is_file() and _is_run_file(e.name)]
    other = [e for e in entries if e not in ours]
    if other:
        names = ", ".join(e.name + ("/" if e.is_dir() else "") for e in other[:8]) + (" ..." if len(other) > 8 else "")
        log.warning("replay", f"{out}: keeps {len(other)} file(s) evade did not write: {names}",
                    key="run_dir_foreign_files")
    if not (out / "run.toml").exists() and not is_incomplete(out):
        return   # not an earlier run: nothing is removed (files of the same name are overwritten)
    mark_incomplete(out)
    ours = [e for e in ours if e.name != INCOMPLETE]
    for e in ours:
        try:
            e.unlink()
        except FileNotFoundError:
            pass
    if ours:
        log.info("replay", f"{out}: replaced the earlier run ({len(ours)} file(s) removed)")


def warn_tuned_base(profiles: Sequence[str], profile: Any, log: Any) -> None:
    """A --profile overlay written by tune-covariances applied on top of another base profile
    than it was tuned on (its fingerprints, evade.tuning.BASE_TAG): a warning in the run log."""
    from evade.tuning import base_fingerprint, read_base_tag

    for p in profiles:
        try:
            tag = read_base_tag(Path(p).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError):
            continue
        if not tag or not tag[0]:
            continue
        fps, keys = tag
        fp = base_fingerprint(profile, keys)
        if fp not in fps:
            log.warning("replay", f"{p}: tuned by tune-covariances on base profile {', '.join(fps)}, but this drive's "
                                  f"profile apart from the tuned keys is {fp} (defaults + attached profile.toml + "
                                  "--profile + --set): the tuned values may not carry over; replay with the options "
                                  "the tuning used (see the overlay's header) or tune on this drive",
                        key="tuned_overlay_other_base")




def no_imu_message(drive: PathLike, info: Mapping[str, Any], profile: Any) -> str:
    """The one line for a drive no channel gives an imu table: what it has, what would feed imu."""
    feeds = {c["topic"]: c.get("feeds") or "nothing" for c in info.get("channels", [])}
    shown = ", ".join(f"{t} ({f})" for t, f in feeds.items()) or "no channels"
    buses = sorted({spec["bus"] for name, spec in profile["signals"].items() if name.startswith("imu_")})
    return (f"{drive}: no IMU data, nothing replayed: no channel feeds the imu table (it has {shown}); "
            f"expected a sensor_msgs/msg/Imu topic (or one mapped with channels.topics.\"<topic>\" = \"imu\") "
            f"or the profile's [signals.imu_*] on CAN bus {', '.join(buses) or '(none mapped)'}")


def replay(drive: PathLike, profile: PathLike | Sequence[PathLike] | None = (), stages: Sequence[str] | None = None,
           out_dir: PathLike | None = None, *, sets: Sequence[str] = (), dbc: Mapping[str, str] | None = None,
           report: bool = True, command_line: str | None = None, progress: Callable[..., None] | None = None,
           cached: Mapping[str, Any] | None = None, extra_meta: Mapping[str, Any] | None = None) -> Run:
    """Decode ``drive``, replay ``stages`` (default: every stage of evade.stages.TABLE) and compute
    its metrics, on the profile `evade replay` uses: the defaults, the drive's attached profile,
    the overlay file(s) ``profile``, then ``sets`` ("section.key=value"). ``dbc``: {bus: DBC file}
    instead of the drive's attachments. With ``out_dir`` the run directory is written there (the
    files of an earlier run replaced) and, with ``report``, its report; the Run's ``path`` says
    where (None without ``out_dir``). Raises evade.errors.EvadeError for a bad drive or profile."""
    from evade import pipeline
    from evade.formats.drive import open_drive
    from evade.formats.outdir import writing
    from evade.formats.rundir import file_sha256, json_safe, write_run
    from evade.reports import metrics as metrics_mod

    profiles = _as_list(profile)
    stages = stage_table.names() if stages is None else tuple(stages)
    started = time.time()
    d = open_drive(drive, profiles=profiles, sets=sets, dbc_overrides=dbc, progress=progress)
    if "imu" not in d.tables and "nav" in stage_table.with_needs(stages) and "nav" not in (cached or {}):
        raise ConfigError(no_imu_message(drive, d.info, d.profile))
    result = pipeline.replay(d.tables, d.truth, d.profile, d.log, stages=stages, progress=progress, cached=cached)
    metrics = metrics_mod.compute(result, d.log, tables=d.tables, profile=d.profile)
    metrics["drive"] = {"file": str(drive), "duration_s": d.info.get("duration_s"), "time_sync": d.info.get("time_sync")}
    warn_tuned_base(profiles, d.profile, d.log)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        clear_run_dir(out, d.log)
    metrics["run_log"] = d.log.to_dict()
    meta = {"drive": str(drive), "drive_sha256": file_sha256(drive), "profile_hash": d.profile.hash(),
            "profile_sources": list(d.profile.sources), "command": command_line, "stages": list(stages),
            "started_unix": started, "finished_unix": time.time(), **dict(extra_meta or {})}
    profile_toml = d.profile.to_toml()
    refs = {k: v for k, v in result.references.items() if k != "truth"}   # the truth is in the drive
    run = Run(out, tables=result.tables(), references=refs, metrics=metrics,
              meta={"version": __version__, **{k: v for k, v in meta.items() if v is not None}},
              profile=tomllib.loads(profile_toml), log=d.log,
              missing=[f"{t}.parquet" for t in stage_table.table_files() if t not in result.tables()])
    if out is not None:
        with writing(out):
            write_run(out, tables=run.tables, references=result.references, metrics=metrics, profile_toml=profile_toml,
                      run_meta=meta, log_text=d.log.format())
            if report:
                from evade.reports.report import write_report

                # the report of the tables just written, handed over instead of read back from the Parquet;
                # its metrics as metrics.json holds them (NaN as null)
                write_report([out], out, runs=[replace(run, metrics=json_safe(metrics))])
    return run


def replay_drive(drive: PathLike, out_dir: PathLike, *, profiles: Sequence[str] = (), sets: Sequence[str] = (),
                 dbc_overrides: Mapping[str, str] | None = None, stages: Sequence[str] = ("nav", "vse", "control"),
                 report: bool = True, command_line: str | None = None, progress_cb: Callable | None = None,
                 cached: Mapping[str, Any] | None = None, extra_meta: Mapping[str, Any] | None = None):
    """The form the CLI used before :func:`replay`: returns (metrics, run log)."""
    run = replay(drive, profiles, stages, out_dir, sets=sets, dbc=dbc_overrides, report=report,
                 command_line=command_line, progress=progress_cb, cached=cached, extra_meta=extra_meta)
    return run.metrics, run.log


def profile_skeleton(drive: PathLike, *, dbc: Mapping[str, str] | None = None) -> Any:
    """The profile skeleton `evade profile init PATH --from DRIVE` writes: ``[signals]`` guessed
    from the DBC signals of the drive's buses (attachments, or ``dbc`` = {bus: DBC file}) by name
    and unit, ``[channels.topics]`` from a ROS 2 bag's topics, and every car-specific value the
    stages read on this drive as ``nan  # REQUIRED: ...``. Returns an
    evade.formats.profile_skeleton.Skeleton (``.text``, ``.signals``, ``.required``, ...)."""
    from evade.formats.profile_skeleton import build_skeleton

    return build_skeleton(drive, dbc)


# ------------------------------------------------------------------------------------------ batch
def expand_inputs(items: Sequence[str]) -> list[Path]:
    """Drives, directories (searched for *.mcap recursively) and globs -> sorted unique drive paths."""
    found: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            hits = sorted(p.rglob("*.mcap"))
        elif any(ch in item for ch in "*?["):
            hits = sorted(Path(h) for h in glob.glob(item, recursive=True))
        elif p.is_file():
            hits = [p]
        else:
            raise ConfigError(f"{item}: no such file or directory")
        if not hits:
            raise ConfigError(f"{item}: matches no drive (*.mcap)")
        found += hits
    unique: dict[str, Path] = {}
    for h in found:
        unique.setdefault(str(h.resolve()), h)
    return list(unique.values())


def run_names(drives: Sequence[Path]) -> list[str]:
    """Run directory names from the drive names; parent folders are added where stems collide."""
    stems = [d.stem for d in drives]
    names = []
    for d, s in zip(drives, stems):
        names.append(s if stems.count(s) == 1 else f"{d.parent.name}__{s}")
    return names


def cache_key(drive: Path, profiles: Sequence[str], sets: Sequence[str], stages: Sequence[str]) -> dict[str, str]:
    from evade.formats.drive import read_profile_attachment
    from evade.formats.rundir import file_sha256
    from evade.profile import load_profile

    prof = load_profile(profiles, attachment=read_profile_attachment(drive), sets=sets)
    return {"drive_sha256": file_sha256(drive), "profile_hash": prof.hash(), "version": __version__,
            "stages": ",".join(stages)}


def cached_metrics(run_dir: Path, key: Mapping[str, str]) -> dict[str, Any] | None:
    """metrics.json of a batch's earlier run of the same drive, profile, version and stages
    (its cache.json equal to ``key``), None when there is none: no stamp, another key, a run an
    interrupt left incomplete (formats.outdir), or a stamp or metrics.json cut by a kill."""
    from evade.formats.outdir import is_incomplete

    stamp, mf = run_dir / "cache.json", run_dir / "metrics.json"
    if is_incomplete(run_dir) or not stamp.exists() or not mf.exists():
        return None
    try:
        if json.loads(stamp.read_text(encoding="utf-8")) != key:
            return None
        return json.loads(mf.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def replay_task(drive: str, out_dir: str, profiles: Sequence[str], sets: Sequence[str], stages: Sequence[str],
                report: bool, force: bool) -> dict[str, Any]:
    """One drive of a batch (runs in a worker process or on a Dask worker). Never raises for a bad
    drive: the row says why."""
    from evade.formats.rundir import write_json

    t0 = time.time()
    row: dict[str, Any] = {"drive": drive, "run": out_dir, "status": "ok", "error": None, "cached": False}
    try:
        key = cache_key(Path(drive), profiles, sets, stages)
        row.update(key)
        stamp = Path(out_dir) / "cache.json"
        metrics = None if force else cached_metrics(Path(out_dir), key)
        if metrics is not None:
            row["cached"] = True
        else:
            stamp.unlink(missing_ok=True)
            metrics = replay(drive, profiles, stages, out_dir, sets=sets, report=report,
                             extra_meta={"batch": True}).metrics
            write_json(stamp, key)
        row["metrics"] = metric_values(metrics)
        row["missing"] = dict(metrics.get("missing") or {})
    except EvadeError as exc:
        row.update(status="failed", error=str(exc), metrics={})
    except Exception as exc:  # noqa: BLE001 - the one per-drive handler: a bug in a stage must not take
        # the other drives down; the row says what happened and the batch exits 4 (docs/cli.md)
        row.update(status="failed", error=f"internal error: {type(exc).__name__}: {exc}", metrics={})
    row["seconds"] = time.time() - t0
    return row


def worker_died_row(args: tuple, exc: BaseException) -> dict[str, Any]:
    """The row of a batch drive whose worker process died before it finished (replay_task's args;
    seconds 0: the time it ran is not known)."""
    return {"drive": args[0], "run": args[1], "status": "failed", "cached": False, "metrics": {}, "seconds": 0.0,
            "error": f"worker process died before this drive finished ({exc}); its run directory is marked "
                     "incomplete: re-run the batch (finished drives are served from their run directories)"}


def _preload() -> None:
    import evade.control  # noqa: F401
    import evade.formats.drive  # noqa: F401
    import evade.nav  # noqa: F401
    import evade.pipeline  # noqa: F401
    import evade.reports.metrics  # noqa: F401
    import evade.vse  # noqa: F401


class Executor:
    """One interface for a local process pool and a Dask cluster: submit() and as_completed()."""

    def __init__(self, jobs: int = 1, scheduler: str | None = None, local_cluster: int | None = None) -> None:
        self.kind = "process"
        self._client = None
        self._cluster = None
        self._pool: cf.Executor | None = None
        if scheduler or local_cluster:
            try:
                from distributed import Client, LocalCluster
            except ImportError as exc:  # pragma: no cover - dependency is declared
                raise ConfigError(f"dask.distributed is not installed: {exc}") from None
            if local_cluster:
                self._cluster = LocalCluster(n_workers=local_cluster, threads_per_worker=1, processes=True,
                                             dashboard_address=None)
                self._client = Client(self._cluster)
            else:
                try:
                    self._client = Client(scheduler, timeout="5s")
                except (OSError, TimeoutError) as exc:
                    raise ConfigError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})") from None
            self.kind = "dask"
        elif jobs > 1:
            _preload()  # forked workers inherit the imported stages instead of importing them each
            self._pool = cf.ProcessPoolExecutor(max_workers=jobs)
        else:
            self._pool = None  # in-process, sequential: simplest to debug
            self.kind = "inline"

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        """One call; returns an object whose result() gives its value or raises its error."""
        if self._client is not None:
            return self._client.submit(fn, *args, pure=False)
        if self._pool is not None:
            return self._pool.submit(fn, *args)
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args))
        except EvadeError as exc:   # inline: the caller sees the error from result(), as with a pool
            fut.set_exception(exc)
        return fut

    def map_unordered(self, fn: Callable[..., Any], argsets: Sequence[tuple],
                      on_broken: Callable[[tuple, BaseException], Any] | None = None) -> Iterator[Any]:
        """fn(*a) for every ``a`` of ``argsets``, in the order they finish. ``on_broken(a, exc)``
        gives the value for a call whose local worker process died (SIGKILL, out of memory: the
        pool is broken and every call not finished fails); without it the error is raised."""
        if self._client is not None:
            from distributed import as_completed

            futures = [self._client.submit(fn, *a, pure=False) for a in argsets]
            for fut in as_completed(futures):
                yield fut.result()
        elif self._pool is not None:
            futures = {self._pool.submit(fn, *a): a for a in argsets}
            for fut in cf.as_completed(futures):
                try:
                    value = fut.result()
                except BrokenProcessPool as exc:
                    if on_broken is None:
                        raise
                    value = on_broken(futures[fut], exc)
                yield value
        else:
            for a in argsets:
                yield fn(*a)

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        if self._pool is not None:
            self._pool.shutdown()



def junit_xml(rows: Sequence[Mapping[str, Any]], gate_results: Mapping[str, list[GateResult]]) -> str:
    """JUnit XML of a batch: one testsuite per drive, a "replay" testcase (an error when the drive
    could not be replayed) and one testcase per gate or baseline check (a failure with the value)."""
    root = ET.Element("testsuites", name="evade batch")
    for row in rows:
        name = Path(row["run"]).name
        results = gate_results.get(row["run"], [])
        errors = 1 if row["status"] != "ok" else 0
        suite = ET.SubElement(root, "testsuite", name=name, tests=str(len(results) + 1),
                              failures=str(sum(1 for g in results if not g.passed)), errors=str(errors),
                              time=f"{row.get('seconds', 0):.3f}")
        props = ET.SubElement(suite, "properties")
        for k, v in sorted((row.get("metrics") or {}).items()):
            ET.SubElement(props, "property", name=k, value=str(v))
        ET.SubElement(props, "property", name="drive", value=str(row["drive"]))
        case = ET.SubElement(suite, "testcase", classname=name, name="replay")
        if errors:
            ET.SubElement(case, "error", message=row["error"] or "")
        for g in results:
            case = ET.SubElement(suite, "testcase", classname=name, name=g.name)
            ET.SubElement(ET.SubElement(case, "properties"), "property", name="value", value=str(g.value))
            if not g.passed:
                ET.SubElement(case, "failure", message=g.message).text = str(g.value)
    ET.indent(root, space="")
    return ET.tostring(root, encoding="unicode", xml_declaration=False).join(
        ['<?xml version="1.0" encoding="UTF-8"?>\n', "\n"])


@dataclass
class BatchResult:
    """What :func:`batch` did: one row per drive (name, drive, run, status ok / gate_failed /
    failed, error, cached, seconds, metrics, gate_failures), the summary.json document, and the
    exit status the CLI returns (0 all pass, 3 a gate failed, 4 a drive could not be replayed)."""

    out_dir: Path
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    exit_status: int
    executor: str
    gate_results: dict[str, list[GateResult]] = field(default_factory=dict)

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == "failed"]

    @property
    def gate_failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == "gate_failed"]

    @property
    def cached(self) -> int:
        return sum(bool(r.get("cached")) for r in self.rows)


@dataclass(frozen=True)
class BatchOptions:
    """How a batch replays each drive (profile overlays, --set, stages, report, cache) and where
    its work runs (``jobs`` local processes, a Dask ``scheduler`` address or a ``local_cluster``)."""

    profiles: tuple[str, ...] = ()
    sets: tuple[str, ...] = ()
    stages: tuple[str, ...] | None = None
    report: bool = False
    force: bool = False
    jobs: int = 1
    scheduler: str | None = None
    local_cluster: int | None = None


def read_baseline(path: PathLike) -> dict[str, dict[str, Any]]:
    """{run name: metric values} of an earlier batch's summary.json."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"--baseline {path}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--baseline {path}: not a summary.json ({exc})") from None
    return {r["name"]: r.get("metrics", {}) for r in doc.get("drives", [])}


def batch(drives: Sequence[PathLike], out_dir: PathLike, *, profile: PathLike | Sequence[PathLike] | None = (),
          sets: Sequence[str] = (), stages: Sequence[str] | None = None, gates: PathLike | GateSpec | None = None,
          baseline: PathLike | None = None, update_baseline: bool = False, junit: PathLike | None = None,
          jobs: int = 1, scheduler: str | None = None, local_cluster: int | None = None, force: bool = False,
          report: bool = False, on_row: Callable[[dict[str, Any], int], None] | None = None,
          on_start: Callable[[int], None] | None = None, command_line: str | None = None) -> BatchResult:
    """Replay every drive of ``drives`` (files, directories searched for *.mcap, globs) into
    OUT_DIR/runs/<drive>/, check ``gates`` (a gates.toml or a GateSpec) and the ``baseline``
    summary.json, and write summary.parquet/.md/.json, run.json and, with ``junit``, JUnit XML.
    Unchanged drives are served from their run directory unless ``force``. ``on_start(total)`` is
    called once the arguments are checked, ``on_row(row, total)`` as each drive finishes.
    ConfigError for bad arguments, before any work."""
    started = time.time()
    opts = BatchOptions(tuple(_as_list(profile)), tuple(sets), None if stages is None else tuple(stages), report,
                        force, jobs, scheduler, local_cluster)
    paths = expand_inputs([str(d) for d in drives])
    spec = load_gates(gates) if gates is not None and not isinstance(gates, GateSpec) else gates
    from evade.profile import load_profile

    load_profile(opts.profiles, sets=opts.sets)  # validate overlays before any work
    base_values = read_baseline(baseline) if baseline and not update_baseline else None
    out = Path(out_dir)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    from evade.formats.outdir import DirLock

    with DirLock(out, "evade batch") as lock:
        return _locked_batch(paths, out, opts, spec, base_values, lock, started, update_baseline=update_baseline,
                             baseline=baseline, junit=junit, on_row=on_row, on_start=on_start,
                             command_line=command_line)


def _locked_batch(paths: Sequence[Path], out: Path, opts: BatchOptions, spec: GateSpec | None,
                  base_values: Mapping[str, Any] | None, lock: Any, started: float, *, update_baseline: bool,
                  baseline: PathLike | None, junit: PathLike | None,
                  on_row: Callable[[dict[str, Any], int], None] | None, on_start: Callable[[int], None] | None,
                  command_line: str | None) -> BatchResult:
    """The batch itself, with OUT_DIR locked (formats.outdir.DirLock, ``lock``) against a second batch."""
    from evade.formats.rundir import write_json, write_text

    executor = Executor(jobs=opts.jobs, scheduler=opts.scheduler, local_cluster=opts.local_cluster)
    try:
        if on_start is not None:
            on_start(len(paths))
        rows, gate_results = _run_batch(executor, paths, out, opts, spec, base_values, on_row)
    finally:
        executor.close()
    rows.sort(key=lambda r: r["name"])
    failed = any(r["status"] == "failed" for r in rows)
    exit_status = 4 if failed else (3 if any(r["status"] == "gate_failed" for r in rows) else 0)
    summary = {"evade_version": __version__, "drives": [
        {k: r.get(k) for k in ("name", "drive", "run", "status", "error", "cached", "seconds", "drive_sha256", "profile_hash")}
        | {"metrics": r.get("metrics") or {}} for r in rows]}
    write_summary(out, rows, summary)
    took_over = None if lock.took_over is None else {"pid": lock.took_over.pid, "host": lock.took_over.host}
    write_json(out / "run.json", {"evade_version": __version__, "inputs": {r["drive"]: r.get("drive_sha256") for r in rows},
                                  "profile_hashes": sorted({r.get("profile_hash") for r in rows if r.get("profile_hash")}),
                                  "executor": executor.kind, "started_unix": started, "finished_unix": time.time(),
                                  "exit_status": exit_status,
                                  "command": command_line or " ".join(["evade"] + sys.argv[1:]),
                                  **({"stale_lock_taken_over": took_over} if took_over else {})})
    if junit:
        write_text(Path(junit), junit_xml(rows, gate_results))
    if update_baseline and baseline:
        write_json(Path(baseline), summary)
    return BatchResult(out, rows, summary, exit_status, executor.kind, gate_results)


def _run_batch(executor: Executor, paths: Sequence[Path], out: Path, opts: BatchOptions, spec: GateSpec | None,
               base_values: Mapping[str, Any] | None, on_row: Callable[[dict[str, Any], int], None] | None,
               ) -> tuple[list[dict[str, Any]], dict[str, list[GateResult]]]:
    """Replay the drives on the executor and check each row as it comes in."""
    stage_list = list(opts.stages if opts.stages is not None else stage_table.names())
    argsets = [(str(d), str(out / "runs" / n), list(opts.profiles), list(opts.sets), stage_list, opts.report,
                opts.force) for d, n in zip(paths, run_names(paths))]
    rows: list[dict[str, Any]] = []
    gate_results: dict[str, list[GateResult]] = {}
    for row in executor.map_unordered(replay_task, argsets, on_broken=worker_died_row):
        row["name"] = Path(row["run"]).name
        results = evaluate_gates(row.get("metrics") or {}, spec,
                                 (base_values or {}).get(row["name"]) if base_values else None,
                                 row.get("missing"), stage_list)
        failures = [g.message for g in results if not g.passed]
        if row["status"] == "ok":
            gate_results[row["run"]] = results
            if failures:
                row["status"] = "gate_failed"
                row["error"] = "; ".join(failures)
                row["gate_failures"] = failures
        rows.append(row)
        if on_row is not None:
            on_row(row, len(paths))
    return rows, gate_results


SUMMARY_KEYS = ("nav.pos_hor.max", "nav.pos_hor.rmse", "nav.pos_step_max", "vse.vy.rmse", "control.dy.max",
                "control.dy.rmse")   # the columns of summary.md (summary.parquet/.json hold every metric)


def write_summary(out: Path, rows: list[dict], summary: dict) -> None:
    """summary.parquet (one row per drive, a column per metric key), summary.json and summary.md."""
    import pandas as pd

    from evade.formats.parquet import write_table
    from evade.formats.rundir import write_json, write_text

    flat = [{"name": r["name"], "drive": r["drive"], "status": r["status"], "error": r["error"] or "",
             "cached": bool(r.get("cached")), "seconds": r.get("seconds"), **(r.get("metrics") or {})} for r in rows]
    write_table(pd.DataFrame(flat), out / "summary.parquet", table="summary")
    write_json(out / "summary.json", summary)
    keys = SUMMARY_KEYS
    lines = ["| drive | status | " + " | ".join(keys) + " |", "|---|---|" + "---:|" * len(keys)]
    for r in flat:
        vals = [r.get(k) for k in keys]
        lines.append(f"| {r['name']} | {r['status']} | " + " | ".join("–" if v is None else f"{v:.3f}" for v in vals) + " |")
    errs = []
    for r in rows:
        if r.get("gate_failures"):
            errs += [f"- {r['name']}: {len(r['gate_failures'])} check(s) failed:"] + [f"  - {m}" for m in r["gate_failures"]]
        elif r.get("error"):
            errs.append(f"- {r['name']}: {r['error']}")
    write_text(out / "summary.md", "# evade batch summary\n\n" + "\n".join(lines) + "\n\n" + "\n".join(errs) + "\n")


# ----------------------------------------------------------------------- tune-covariances' replays
_DRIVES: dict[tuple, Any] = {}
_CACHED: dict[tuple, dict] = {}


def evaluate_drive(drive: str, profiles: Sequence[str], sets: Sequence[str], overlay: Mapping[str, Any],
                   stage: str) -> dict[str, Any]:
    """Metric values (and consistency keys) of one drive replayed with ``overlay`` ({dotted profile
    key: value}) for ``tune-covariances --stage STAGE``; the stages the tuned one needs are computed
    once per worker with the base profile and reused."""
    from evade import pipeline
    from evade.formats.drive import open_drive
    from evade.reports import metrics as metrics_mod
    from evade.runlog import RunLog
    from evade.tuning import consistency_metrics

    key = (drive, tuple(profiles), tuple(sets))
    if key not in _DRIVES:
        _DRIVES[key] = open_drive(drive, profiles=profiles, sets=sets)
    d = _DRIVES[key]
    stages = stage_table.tuning_stages()[stage]
    if key not in _CACHED and len(stages) > 1:
        base = pipeline.replay(d.tables, d.truth, d.profile, RunLog(), stages=stages[:-1])
        _CACHED[key] = base.tables()
    doc: dict[str, dict[str, Any]] = {}
    for k, v in overlay.items():
        section, _, name = k.rpartition(".")
        doc.setdefault(section, {})[name] = v
    prof = d.profile.overlay(doc, "tuning").check()   # ranges and cross-key constraints, as replay's
    res = pipeline.replay(d.tables, d.truth, prof, RunLog(), stages=stages, cached=_CACHED.get(key))
    values = metric_values(metrics_mod.compute(res, profile=prof))
    values.update(consistency_metrics(res, prof))
    return values


def forget_drives() -> None:
    """Drop the drives and results :func:`evaluate_drive` keeps (in this process) for the next call."""
    _DRIVES.clear()
    _CACHED.clear()


def evaluate_drive_task(drive: str, profiles: Sequence[str], sets: Sequence[str], overlay: Mapping[str, Any],
                        stage: str) -> dict[str, Any]:
    """:func:`evaluate_drive` on an executor: a drive that fails gives {"error": reason} (the
    tuning excludes and names it) instead of taking the search down."""
    try:
        return evaluate_drive(drive, profiles, sets, overlay, stage)
    except EvadeError as exc:
        return {"error": str(exc).splitlines()[0]}
    except Exception as exc:  # noqa: BLE001 - the one per-drive handler: a bug in a stage excludes the
        # drive, named in the report, as a batch row says why (docs/cli.md)
        return {"error": f"{type(exc).__name__}: {exc}".splitlines()[0]}


@dataclass(frozen=True)
class TuneDrives:
    """The drives of a tuning: tuned on, held out (``validation``), all of them in order, the
    base --profile/--set, and the drives whose own profile could not be loaded (-> why)."""

    drives: tuple[str, ...]
    validation: tuple[str, ...]
    all_drives: tuple[str, ...]
    profiles: tuple[str, ...]
    sets: tuple[str, ...]
    base_errors: Mapping[str, str]


@dataclass(frozen=True)
class TuneSearch:
    """What :func:`tune_search` found: the optimiser's result (evade.tuning.TuneResult), the
    objective before tuning, the drives used and excluded (-> why), and each drive's metric
    values before and after."""

    result: Any
    start_objective: float
    good: tuple[str, ...]
    bad: Mapping[str, str]
    before: Mapping[str, dict]
    after: Mapping[str, dict]


def read_trace(path: Path, obj: Any, plist: Sequence[Any], drives: Sequence[str]) -> dict[tuple, float]:
    """Earlier evaluations of the same objective, parameters and drives (resume)."""
    memo: dict[tuple, float] = {}
    if not path.exists():
        return memo
    keys = sorted(p.key for p in plist)
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by an interrupted run
        if (rec.get("objective_expr") == obj.expr and sorted(rec.get("values", {})) == keys
                and sorted(rec.get("drives", drives)) == sorted(drives)):
            memo[tuple(round(rec["values"][p.key], 12) for p in plist)] = rec["objective"]
    return memo


def _end_cut_line(path: Path) -> None:
    """End the line an interrupted run left cut at the end of the trace, so that the next record
    appended starts a line of its own (read_trace skips the cut one)."""
    try:
        with path.open("rb") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() == 0:
                return
            fh.seek(-1, os.SEEK_END)
            cut = fh.read(1) != b"\n"
    except FileNotFoundError:
        return
    if cut:
        with path.open("ab") as fh:
            fh.write(b"\n")


def tune_search(td: TuneDrives, stage: str, plist: Sequence[Any], obj: Any, trace_path: Path, *, method: str,
                max_evals: int, jobs: int, seed: int, memo: Mapping[tuple, float] | None = None,
                say: Callable[[str], None] = lambda msg: None,
                progress: Callable[[float], Any] | None = None) -> TuneSearch:
    """tune-covariances' search: every drive replayed on its own profile, the ones that fail or
    leave ``obj`` undefined excluded, then evade.tuning.optimise over the mean objective of the
    others, each evaluation appended to ``trace_path``; then the best values replayed on every
    drive. ``progress(start_objective)`` gives a context manager yielding optimise()'s callback."""
    import contextlib

    from evade.tuning import optimise, profile_values

    _end_cut_line(trace_path)
    executor = Executor(jobs=jobs)
    try:
        def per_drive(values: Mapping[str, float] | None, which: Sequence[str]) -> dict[str, dict]:
            """Replay ``which`` with the searched ``values`` (None: each drive's own profile unchanged)."""
            prof_vals = profile_values(plist, values) if values is not None else {}
            futs = {d: executor.submit(evaluate_drive_task, d, list(td.profiles), list(td.sets), prof_vals, stage)
                    for d in which}
            try:
                return {d: fut.result() for d, fut in futs.items()}
            except BrokenProcessPool as exc:
                raise EvadeError(f"a worker process died during the search ({exc}); the evaluations so far are in "
                                 f"{trace_path}: run the same command again to resume from it") from None

        say(f"replaying {len(td.all_drives)} drive(s) with their own profiles ...")
        before = per_drive(None, [d for d in td.all_drives if d not in td.base_errors])
        before.update({d: {"error": why} for d, why in td.base_errors.items()})
        bad = {d: r["error"] for d, r in before.items() if "error" in r}
        for d, r in before.items():
            if d not in bad and not math.isfinite(obj(r)):
                missing = [k for k in obj.keys if r.get(k) is None]
                bad[d] = f"objective undefined (no value for {', '.join(missing) or 'the expression'})"
        good = [d for d in td.drives if d not in bad]
        for d, why in bad.items():
            say(f"excluded {d}: {why}")
        if not good:
            raise EvadeError("no tuning drive could be replayed: " + "; ".join(f"{d}: {w}" for d, w in bad.items()))
        start_objective = _mean(obj(before[d]) for d in good)

        def f(values: Mapping[str, float]) -> float:
            res = per_drive(values, good)
            scores = [obj(r) if "error" not in r else float("nan") for r in res.values()]
            val = _mean(scores) if all(math.isfinite(x) for x in scores) else float("inf")
            with trace_path.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps({"values": dict(values), "profile_values": profile_values(plist, values),
                                     "objective": val, "objective_expr": obj.expr, "drives": list(td.drives),
                                     "used": good, "per_drive": {d: obj(r) if "error" not in r else None
                                                                 for d, r in res.items()},
                                     "time": time.time()}) + "\n")
            return val

        with (progress(start_objective) if progress else contextlib.nullcontext(None)) as show:
            result = optimise(f, plist, method=method, max_evals=max_evals, seed=seed, callback=show, memo=memo)
        after = per_drive(result.best.values, [d for d in td.all_drives if d not in bad])
    finally:
        executor.close()
        forget_drives()
    return TuneSearch(result, start_objective, tuple(good), bad, before, after)


def _mean(xs: Any) -> float:
    xs = list(xs)
    return float(sum(xs) / len(xs)) if xs else float("nan")


# the references identify-tyres reads v_x, v_y at CG from, in the order it takes the first present
IDENTIFY_REFERENCES = (("correvit_cg", "correvit"), ("oxts_cg", "oxts"), ("external_cg", "external"),
                       ("truth", "truth"))


def identify_tyres_drive(drive: PathLike, *, profiles: Sequence[str] = (), sets: Sequence[str] = (),
                         dbc: Mapping[str, str] | None = None, method: str = "forces") -> Any:
    """`evade identify-tyres`: the navigation filter on ``drive`` (or the navigation source the
    profile names), then the tyre identification of evade.identify against the drive's reference
    velocity at CG (the Correvit, else replay.reference's OxTS or external table, else a simulated
    drive's truth). ``method``: "forces" (axle-force balance) or "estimator" (the nominal estimator's
    v_y error). Returns evade.identify.TyreIdentification; ConfigError without a reference."""
    from evade import pipeline
    from evade.formats.drive import open_drive
    from evade.identify import identify_from_tables
    from evade.runlog import RunLog

    d = open_drive(drive, profiles=list(profiles), sets=sets, dbc_overrides=dbc)
    if "vehicle" not in d.tables:
        raise ConfigError(f"{drive}: no vehicle CAN table (steer_angle); check the profile's [signals]")
    result = pipeline.replay(d.tables, d.truth, d.profile, RunLog(), stages=("nav",))
    nav = result.nav if result.nav is not None else result.nav_for_chain
    refs = result.references
    name = next(((frame, label) for frame, label in IDENTIFY_REFERENCES if frame in refs), None)
    if name is None or nav is None:
        raise ConfigError(f"{drive}: no reference lateral velocity (Correvit, OxTS or external table with "
                          "--set replay.reference=oxts|external, or a simulated drive's truth) and navigation "
                          "solution; identify-tyres needs both")
    return identify_from_tables(d.tables["vehicle"], nav, refs[name[0]], d.profile, name[1], method=method)


# ------------------------------------------------------------------------------------------ warmup
SAMPLE_DRIVE = "dlc_manual_1g.mcap"   # shipped with evade (package evade.samples) for `evade warmup`

# The replay split into parts that compile disjoint kernels, so that `evade warmup --jobs 2` compiles
# on two cores: the navigation filter, and the estimator and the controller fed from the drive's
# reference (the same kernels and signatures as when they read the filter's table).
WARMUP_PARTS: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (("nav",), ()),
    (("vse", "control"), ("replay.navigation=reference",)),
)


def sample_drive() -> Path:
    """The sample drive installed with evade (sample_logs/dlc_manual_1g.mcap of the repository)."""
    from importlib import resources

    return Path(str(resources.files("evade.samples") / SAMPLE_DRIVE))


@dataclass(frozen=True)
class WarmupResult:
    """What :func:`warmup` did: the drive it replayed, the processes it used, the kernel
    signatures compiled and loaded from the cache, the wall time, and where the cache is."""

    drive: str
    jobs: int
    compiled: int
    loaded: int
    seconds: float
    cache: str


# `evade simulate`'s kernels: the plant and its sensors over a short drive of the default scenario
# (every sample scenario's kernels, the structural plant's and the preview driver's included)
WARMUP_SIMULATION = "[sim]\nduration_s = 2.0\nseed = 1\n"


def _warmup_simulation() -> tuple[int, int]:
    """The simulator's part of the warm-up (in its own process): :data:`WARMUP_SIMULATION`
    simulated, nothing written; returns the kernel signatures this process compiled and loaded."""
    from evade.sim import load_scenario, simulate

    simulate(load_scenario(WARMUP_SIMULATION, source="evade warmup"), seed=1)
    return _kernel_counts()


def _kernel_counts() -> tuple[int, int]:
    """(compiled, loaded): the kernel signatures this process compiled and loaded from the cache."""
    from evade import jit

    return jit.compiled_from_source(), sum(sum(d.stats.cache_hits.values()) for d in jit.KERNELS)


def _warmup_part(drive: str, stages: Sequence[str] | None, sets: Sequence[str]) -> tuple[int, int]:
    """One part of the warm-up (in its own process): the replay of ``stages`` without a run
    directory; returns the kernel signatures this process compiled and loaded."""
    replay(drive, (), stages, None, sets=sets)
    return _kernel_counts()


def warmup(drive: PathLike | None = None, *, jobs: int = 2) -> WarmupResult:
    """Compile (or load from the cache) every kernel `evade replay` and `evade simulate` need, by
    replaying ``drive`` (default: :func:`sample_drive`) and simulating a short drive
    (:data:`WARMUP_SIMULATION`) without writing anything: in ``jobs`` > 1 processes as the parts of
    :data:`WARMUP_PARTS` and the simulation side by side, else in one. A part that cannot run on
    this drive (no reference for the estimator's part) is replaced by the whole replay in this
    process."""
    from evade import jitcache

    path = str(drive if drive is not None else sample_drive())
    if not Path(path).is_file():
        raise ConfigError(f"{path}: no such drive to warm up on")
    started = time.time()
    counts: list[tuple[int, int]] = []
    simulation: tuple[int, int] | None = None
    parallel = False
    if jobs > 1:
        with cf.ProcessPoolExecutor(max_workers=min(jobs, len(WARMUP_PARTS) + 1)) as pool:
            futures = [pool.submit(_warmup_part, path, stages, sets) for stages, sets in WARMUP_PARTS]
            sim_future = pool.submit(_warmup_simulation)
            for fut in futures:
                try:
                    counts.append(fut.result())
                except EvadeError:
                    counts = []
                    break
            simulation = sim_future.result()
            parallel = bool(counts)
    if not counts:
        counts = [_warmup_part(path, None, ())]
    if simulation is None:
        simulation = _warmup_simulation()
    counts.append(simulation)
    return WarmupResult(path, jobs if parallel else 1, sum(c for c, _ in counts), sum(h for _, h in counts),
                        time.time() - started, jitcache.cache_location())
