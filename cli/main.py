"""The ``evade`` command.

Exit codes: 0 ok; 1 runtime error (bad or damaged input); 2 usage or configuration error (bad
option, profile key, gates file); 3 quality gates failed; 4 some drives of a batch failed.
"""

from __future__ import annotations

import gc
import importlib
import importlib.util
import signal
import sys
import threading

import click

from evade import __version__
from evade.cli.common import Ctx
from evade.errors import EvadeError

# command name -> "module:attribute"; modules are imported only when the command runs, so
# `evade --help` stays fast.
COMMANDS: dict[str, str] = {
    "info": "evade.cli.info:info",
    "import": "evade.cli.import_cmd:import_cmd",
    "pack": "evade.cli.pack:pack",
    "profile": "evade.cli.profile_cmd:profile",
    "simulate": "evade.cli.simulate:simulate",
    "replay": "evade.cli.replay:replay",
    "report": "evade.cli.report:report",
    "tune-covariances": "evade.cli.tune:tune_covariances",
    "identify-tyres": "evade.cli.identify:identify_tyres",
    "batch": "evade.cli.batch:batch",
    "export": "evade.cli.export:export",
    "warmup": "evade.cli.warmup:warmup",
}

HELP = """Decode, replay and evaluate recorded evasion-manoeuvre test drives.

\b
Typical session:
  evade info drive.mcap                 what is in the drive, is it sane?
  evade import drive.mcap -o tables/    every canonical table as Parquet
  evade replay drive.mcap -o run/       navigation -> state estimation -> MPC, metrics, report
  evade report run/ other_run/          compare runs side by side
  evade simulate sample_logs/scenarios/dlc_manual_1g.toml -o drive.mcap

\b
Exit codes: 0 ok, 1 runtime error, 2 usage/configuration error,
            3 quality gates failed, 4 some drives of a batch failed.
"""


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return [name for name, target in COMMANDS.items() if importlib.util.find_spec(target.split(":")[0])]

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        target = COMMANDS.get(name)
        if target is None:
            return None
        module, attr = target.split(":")
        if importlib.util.find_spec(module) is None:
            return None
        return getattr(importlib.import_module(module), attr)


@click.group(cls=LazyGroup, help=HELP, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="evade")
@click.option("-v", "--verbose", count=True, help="More diagnostics on stderr (repeatable).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable JSON on stdout.")
@click.option("--debug", is_flag=True, help="Show Python tracebacks for errors.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: bool, as_json: bool, debug: bool) -> None:
    ctx.obj = Ctx(json=as_json, verbosity=-1 if quiet else verbose, debug=debug)


def _global_flag(args: list[str], names: tuple[str, ...]) -> bool:
    """Whether one of ``names`` is among the group's options (the arguments before the command)."""
    for a in args:
        if not a.startswith("-"):
            return False
        if a in names:
            return True
    return False


# The collector's thresholds for an ``evade`` process (CPython's default is 700, 10, 10).
GC_THRESHOLDS_PROCESS = (50_000, 20, 20)


def collect_less_in_this_process() -> None:
    """Tune the cyclic garbage collector for one short command in its own process.

    A replay allocates millions of small container objects that live until the process ends (the
    numba dispatchers and their cached kernels, pandas' and matplotlib's objects): with CPython's
    default thresholds the young-generation passes over them take about 0.15 s of the sample
    drive's 2-s replay (docs/performance.md, "Garbage collection"). Only the process's own entry
    point does this; ``main(argv)`` called from Python code (tests, notebooks) leaves the caller's
    collector alone.
    """
    gc.set_threshold(*GC_THRESHOLDS_PROCESS)


# glibc's malloc for an ``evade`` process (mallopt(3)): arrays up to 32 MiB come from the heap, and
# up to 1 GiB freed at its top stays there for the next ones instead of going back to the kernel.
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
MALLOC_PROCESS = ((M_MMAP_THRESHOLD, 32 << 20), (M_TRIM_THRESHOLD, 1 << 30), (M_TOP_PAD, 64 << 20))


def keep_freed_memory_in_this_process() -> bool:
    """Let glibc's malloc keep the memory numpy and pandas free for their next arrays.

    By default, an array above malloc's mmap threshold (128 KiB at first, then the largest freed
    one) is mapped for itself and unmapped when freed, and the heap's free top beyond twice that is
    returned to the kernel: the next array of that size is fresh memory again, and its first touch
    costs a page fault per 4 KiB. A one-hour replay makes about 230 k of them, 1.2-1.9 s of kernel
    time; with these settings about 160 k (docs/performance.md, nineteenth session). The peak RSS
    does not change (the freed memory is reused, not added). Only the process's own entry point
    does this, as with the collector. Returns whether glibc took the settings (False elsewhere:
    musl, macOS, Windows)."""
    import ctypes
    import platform

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in MALLOC_PROCESS)


def skip_the_collection_at_exit() -> None:
    """Move every object to the permanent generation before the interpreter ends.

    At exit CPython traverses the whole heap once more to collect cycles the process is about to
    drop anyway: 0.3-0.45 s after a replay of the sample drive. Frozen objects are not traversed;
    atexit handlers and buffered streams are still run and flushed as usual.
    """
    gc.freeze()


NUMBA_RUNTIME_CALLBACK = ("numba", "core", "serialize.py")   # numba_unpickle's Python half
INTERRUPT_RETRY_S = 0.005


def _in_numba_runtime_callback(frame) -> bool:
    """Whether ``frame`` or a caller of it is the Python code numba's compiled wrappers call at run
    time to unpickle a constant (the class of a returned value, an array's type, ...)."""
    while frame is not None:
        parts = frame.f_code.co_filename.replace("\\", "/").rsplit("/", 3)[-3:]
        if tuple(parts) == NUMBA_RUNTIME_CALLBACK:
            return True
        frame = frame.f_back
    return False


def interrupt_outside_numba_callbacks(signum: int, frame) -> None:
    """SIGINT handler of the ``evade`` process: KeyboardInterrupt, but never inside numba's run-time
    unpickling callback. An exception raised there is not checked by numba's wrapper: it either
    calls a NULL object (a segmentation fault) or comes out as another error, which a tuning run
    took for a failed evaluation and went on (tests/robust/test_interrupts.py; docs/reliability.md
    "Interrupted commands"). There the signal is raised again 5 ms later, outside the callback."""
    if _in_numba_runtime_callback(frame):
        threading.Timer(INTERRUPT_RETRY_S, signal.raise_signal, (signum,)).start()
        return
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import importlib.util  # noqa: F401  (used by LazyGroup)

    own_process = argv is None
    if own_process:
        collect_less_in_this_process()
        keep_freed_memory_in_this_process()
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, interrupt_outside_numba_callbacks)
    args = argv if argv is not None else sys.argv[1:]
    debug = "--debug" in args
    from evade import jitcache

    # a first run compiles numba kernels for a minute: one stderr line per kernel group, then a summary
    quiet = _global_flag(args, ("-q", "--quiet"))
    compiles = jitcache.report_compiles(None if quiet else lambda line: click.echo(line, err=True))
    try:
        return _run(args, debug)
    finally:
        if compiles is not None and compiles.summary():
            click.echo(compiles.summary(), err=True)
        jitcache.report_compiles(None)
        if own_process:
            skip_the_collection_at_exit()


def _run(argv: list[str], debug: bool) -> int:
    try:
        cli.main(args=argv, prog_name="evade", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.Abort as exc:
        if isinstance(exc.__cause__, KeyboardInterrupt):   # click turns SIGINT into Abort
            click.echo("evade: interrupted", err=True)
            return 130
        click.echo("evade: aborted", err=True)
        return 1
    except click.ClickException as exc:
        exc.show()
        return 2
    except EvadeError as exc:
        if debug:
            raise
        click.echo(f"evade: error: {exc}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        click.echo("evade: interrupted", err=True)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one top-level handler: anything not an EvadeError is a bug
        # in evade; the user gets one line and exit 1 (docs/cli.md) instead of a traceback, --debug shows it
        if debug:
            raise
        click.echo(f"evade: internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)", err=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
