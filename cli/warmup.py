"""``evade warmup``: compile the numba kernels of a replay ahead of the first real one."""

from __future__ import annotations

import click

from evade import jitcache
from evade.cli.common import Ctx, emit, pass_ctx


@click.command("warmup")
@click.argument("drive", required=False, type=click.Path(exists=True, dir_okay=False))
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=2, show_default=True,
              help="Processes compiling side by side (the navigation filter in one, the estimator and the "
                   "controller in the other); 1 compiles in this process.")
@click.option("--where", is_flag=True, help="Only say where the compiled kernels are cached and how much is there.")
@pass_ctx
def warmup(ctx: Ctx, drive: str | None, jobs: int, where: bool) -> None:
    """Compile every numba kernel `evade replay` and `evade simulate` need, so that their first run does not wait for it.

    \b
    evade's filters are numba kernels, compiled to machine code on first use (about a minute of
    CPU on a 2-core machine, once after an install or an edit of their sources) and cached in
    evade's user cache folder:
      $EVADE_CACHE_DIR if set, else ~/.cache/evade ($XDG_CACHE_HOME/evade) on Linux,
      ~/Library/Caches/evade on macOS, %LOCALAPPDATA%\\evade\\Cache on Windows,
    below numba/py<version>-numba<version>/<module>/<hash of the sources>/ (NUMBA_CACHE_DIR, when
    set, keeps numba's own placement). The folder serves every installation and checkout of the
    same sources, so a reinstall, a new virtual environment or a CI job that restores the folder
    starts warm. Safe to delete at any time (the next run compiles again).

    `pip install .` (any non-editable wheel build) already does this while it builds: the wheel
    carries the kernels in evade/_kernels/ and the first run copies them into the cache folder;
    EVADE_BUILD_KERNELS=0 builds a wheel without them. An editable install (`pip install -e .`)
    or another CPU compiles on first use, or here.

    The warm-up replays DRIVE (default: the sample drive installed with evade) and simulates two
    seconds of the default scenario, without writing anything; every command prints one line per
    kernel group it compiles and a summary on stderr.

    \b
    Examples:
      evade warmup                       compile for the sample drive, 2 processes
      evade warmup drive.mcap -j 1       on your own drive, in this process
      evade warmup --where               where the cache is, how many kernels it and the wheel hold
      EVADE_CACHE_DIR=.evade-cache evade warmup   a folder a CI job can cache and restore
    """
    if where:
        usage = jitcache.cache_usage()
        bundled = jitcache.cache_usage(jitcache.bundled_root() / "numba")
        emit(ctx, {"cache": jitcache.cache_location(), "root": str(usage.path), "entries": usage.entries,
                   "bytes": usage.bytes, "bundled": str(bundled.path), "bundled_entries": bundled.entries},
             f"kernel cache: {jitcache.cache_location()}\n"
             f"{usage.path}: {usage.entries} compiled kernel signature(s), {usage.bytes / 2**20:.1f} MiB\n"
             f"compiled into the installed wheel: {bundled.entries} in {bundled.path}")
        return
    from evade.runner import warmup as warmup_run

    report = jitcache.current_report()
    if report is not None:
        report.hint = False
    res = warmup_run(drive, jobs=jobs)
    emit(ctx, {"drive": res.drive, "jobs": res.jobs, "compiled": res.compiled, "loaded": res.loaded,
               "seconds": res.seconds, "cache": res.cache},
         f"warm: {res.compiled} kernel signature(s) compiled, {res.loaded} loaded from the cache, "
         f"{res.seconds:.1f} s ({res.jobs} process(es), drive {res.drive}); cache {res.cache}")
