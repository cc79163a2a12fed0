"""Benchmark: where the resident memory of one `evade replay` goes, part by part (issue 19).

Replays one drive in this process (``evade.runner.replay``, with the report unless
``--no-report``) and prints VmRSS and VmHWM (peak) of the process, from /proc/self/status, after
the imports and before/after each part: decoding the drive's channels, reading the truth
attachment, the whole decode, each stage, the metrics, the run directory and the report, with the
part's wall seconds. The drives of benchmarks/bench_replay.py fit (its cache folder).

    python benchmarks/bench_replay_memory.py /tmp/evade_bench_replay/oval_3600s.mcap /tmp/run_mem
"""

from __future__ import annotations

import argparse
import functools
import time


def status_mb() -> dict[str, int]:
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS", "VmHWM")):
                key, value = line.split(":")
                out[key] = int(value.split()[0]) // 1024
    return out


def probed(fn, label):
    @functools.wraps(fn)
    def wrapper(*a, **k):
        before, t = status_mb(), time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            after = status_mb()
            print(f"{label(*a) if callable(label) else label}: RSS {before['VmRSS']} -> {after['VmRSS']} MB, "
                  f"peak {before['VmHWM']} -> {after['VmHWM']} MB, {time.perf_counter() - t:.1f} s", flush=True)
    return wrapper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("drive")
    ap.add_argument("out")
    ap.add_argument("--no-report", action="store_true")
    a = ap.parse_args()
    print("start:", status_mb(), flush=True)
    import evade.formats.drive as drive
    import evade.formats.rundir as rundir
    import evade.pipeline as pipeline
    import evade.reports.metrics as metrics
    import evade.reports.report as report
    import evade.runner as runner
    print("imports:", status_mb(), flush=True)
    drive._decode = probed(drive._decode, "decode of the channels")
    drive._truth = probed(drive._truth, "truth attachment")
    drive.open_drive = probed(drive.open_drive, "open_drive (both)")
    pipeline._run_stage = probed(pipeline._run_stage, lambda result, stage, x: f"stage {stage.name}")
    metrics.compute = probed(metrics.compute, "metrics")
    rundir.write_run = probed(rundir.write_run, "run directory")
    report.write_report = probed(report.write_report, "report")
    runner.replay(a.drive, (), None, a.out, report=not a.no_report)
    print("end:", status_mb())


if __name__ == "__main__":
    main()
