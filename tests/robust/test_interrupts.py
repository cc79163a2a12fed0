"""SIGINT, SIGKILL and a killed worker in `evade replay`, `import`, `batch` and `tune-covariances`:
the command is started as a subprocess (tests/robust/paused_evade.py pauses it at a known point
once it has begun writing), interrupted with a real signal, its output directory checked for
anything a later run would take as complete, then the command is run again and its output
compared with a clean run's. Also the lock of `evade batch` (two batches on one directory, a
stale lock of a killed batch) and the trace of an interrupted tuning."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from evade.errors import ConfigError, EvadeError
from evade.formats import outdir
from evade.formats.parquet import read_table
from evade.formats.rundir import read_run

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SAMPLES = ROOT / "sample_logs"
DLC = SAMPLES / "dlc_manual_1g.mcap"
ACCEL = SAMPLES / "accel_dlc.mcap"
PAUSED = HERE / "paused_evade.py"


def _fingerprint_module():
    spec = importlib.util.spec_from_file_location("regression_fingerprint", ROOT / "tests/regression/fingerprint.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


FP = _fingerprint_module()


def evade(*args, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "evade.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def sigint_as_in_a_terminal() -> None:
    """preexec_fn of the commands these tests interrupt: SIGINT at its default, as in a terminal
    where a user presses Ctrl-C. A job a non-interactive shell starts in the background (`.ci/run
    &`, nohup) has SIGINT ignored, every child inherits that, and Python then installs no
    KeyboardInterrupt handler: the test's SIGINT would be ignored and the command run on."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_paused(target: str, ready: Path, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(PAUSED), target, str(ready), "--", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_as_in_a_terminal)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300) -> int:
    """Wait until ``path`` exists (the paused process wrote its pid there); -> that pid."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if path.exists() and path.read_text():
            return int(path.read_text())
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the command ended (exit {proc.returncode}) before the pause point: {err[-2000:]}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"{path} did not appear within {timeout} s")


def finish(proc: subprocess.Popen, timeout: float = 120) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def same_run(a: Path, b: Path) -> list[str]:
    """The regression fingerprint's differences (every metric, every column's sums), the events of
    the run directory's own bookkeeping (stage "replay": "replaced the earlier run") left out."""
    fa, fb = FP.fingerprint(a), FP.fingerprint(b)
    for fp in (fa, fb):
        fp["events"] = [e for e in fp["events"] if e[0] != "replay"]
    return FP.differences(fa, fb)


@pytest.fixture(scope="module")
def clean_nav_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "run"
    p = evade("replay", DLC, "-o", out, "--stages", "nav", "--no-report")
    assert p.returncode == 0, p.stderr
    return out


# ------------------------------------------------------------------------------------ replay
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_replay_interrupted_while_writing_is_marked_and_redone(tmp_path, clean_nav_run, sig):
    out, ready = tmp_path / "run", tmp_path / "ready"
    # an earlier complete run in the directory: the interrupted one must not leave it looking intact
    assert evade("replay", DLC, "-o", out, "--stages", "nav", "--no-report").returncode == 0
    proc = start_paused("evade.formats.rundir:write_table", ready, "replay", DLC, "-o", out, "--stages", "nav",
                        "--no-report")
    pid = wait_for(ready, proc)
    assert pid == proc.pid
    os.kill(pid, sig)
    code, err = finish(proc)
    assert code == (130 if sig == signal.SIGINT else -signal.SIGKILL), err
    if sig == signal.SIGINT:
        assert "evade: interrupted" in err
    assert outdir.is_incomplete(out)
    assert not (out / "metrics.json").exists() and not (out / "run.toml").exists()
    with pytest.raises(EvadeError, match="incomplete run"):
        read_run(out)
    rep = evade("report", out, "-o", tmp_path / "rep")
    assert rep.returncode == 1 and "incomplete run" in rep.stderr
    again = evade("replay", DLC, "-o", out, "--stages", "nav", "--no-report")
    assert again.returncode == 0, again.stderr
    assert not outdir.is_incomplete(out)
    assert not list(out.glob(".*.tmp*"))
    assert same_run(clean_nav_run, out) == []


def test_clear_of_an_interrupted_run_removes_its_files(tmp_path, clean_nav_run):
    """A run interrupted before run.toml was written (no run.toml, the mark left) counts as an
    earlier run: the next replay with fewer stages removes its tables instead of keeping them."""
    out = tmp_path / "run"
    out.mkdir()
    for name in ("nav.parquet", "vse.parquet", "control.parquet"):
        (out / (name)).write_bytes(b"left by an interrupted run")
    outdir.mark_incomplete(out)
    p = evade("replay", DLC, "-o", out, "--stages", "nav", "--no-report")
    assert p.returncode == 0, p.stderr
    assert not (out / "vse.parquet").exists() and not (out / "control.parquet").exists()
    assert same_run(clean_nav_run, out) == []


# ------------------------------------------------------------------------------------ import
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_import_interrupted_adds_no_table_and_reruns_cleanly(tmp_path, sig):
    clean = tmp_path / "clean"
    assert evade("import", DLC, "-o", clean).returncode == 0
    out, ready = tmp_path / "tables", tmp_path / "ready"
    proc = start_paused("evade.formats.parquet:TableWriter.close", ready, "import", DLC, "-o", out)
    os.kill(wait_for(ready, proc), sig)
    code, _ = finish(proc)
    assert code != 0
    assert list(out.glob("*.parquet")) == []          # staged: the one written table is not in OUT
    again = evade("import", DLC, "-o", out)
    assert again.returncode == 0, again.stderr
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []   # staging folder removed
    names = sorted(p.name for p in clean.glob("*.parquet"))
    assert sorted(p.name for p in out.glob("*.parquet")) == names and names
    for n in names:
        a, b = read_table(clean / n), read_table(out / n)
        assert a.equals(b), n


# ------------------------------------------------------------------------------------- batch
def _batch_rows(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((out / "summary.json").read_text())["drives"]}


def test_batch_with_a_killed_worker_fails_those_drives_and_resumes(tmp_path):
    out, ready = tmp_path / "batch", tmp_path / "ready"
    clean = tmp_path / "clean"
    base = ["batch", DLC, ACCEL, "--stages", "nav"]
    assert evade(*base, "-o", clean, "-j", "1").returncode == 0
    proc = start_paused("evade.formats.rundir:write_table", ready, *base, "-o", out, "-j", "2")
    worker = wait_for(ready, proc)
    assert worker != proc.pid                       # the pause is in a worker process
    os.kill(worker, signal.SIGKILL)
    code, err = finish(proc, timeout=600)
    assert code == 4, err
    rows = _batch_rows(out)
    died = [r for r in rows.values() if r["status"] == "failed"]
    assert died and all("worker process died" in r["error"] for r in died)
    for r in died:
        assert not (Path(r["run"]) / "cache.json").exists()
    assert not (out / outdir.LOCK).exists()
    again = evade(*base, "-o", out, "-j", "1")
    assert again.returncode == 0, again.stderr
    rows = _batch_rows(out)
    assert all(r["status"] == "ok" for r in rows.values())
    for name in rows:
        assert same_run(clean / "runs" / name, out / "runs" / name) == [], name
        assert not outdir.is_incomplete(out / "runs" / name)


def test_a_second_batch_on_the_same_directory_is_refused(tmp_path):
    out, ready = tmp_path / "batch", tmp_path / "ready"
    proc = start_paused("evade.formats.rundir:write_table", ready, "batch", DLC, "--stages", "nav", "-o", out)
    try:
        wait_for(ready, proc)
        second = evade("batch", DLC, "--stages", "nav", "-o", out)
        assert second.returncode == 2
        assert f"another evade batch (pid {proc.pid}" in second.stderr and str(out) in second.stderr
        assert (out / outdir.LOCK).exists()
    finally:
        proc.send_signal(signal.SIGINT)
        code, _ = finish(proc)
    assert code == 130
    assert not (out / outdir.LOCK).exists()         # released on SIGINT


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_stale_lock_of_a_killed_batch_is_taken_over(tmp_path):
    out = tmp_path / "batch"
    out.mkdir()
    import socket

    dead = _dead_pid()
    (out / outdir.LOCK).write_text(json.dumps({"pid": dead, "host": socket.gethostname(), "started": "1"}))
    p = evade("batch", DLC, "--stages", "nav", "-o", out)
    assert p.returncode == 0, p.stderr
    assert json.loads((out / "run.json").read_text())["stale_lock_taken_over"]["pid"] == dead
    assert not (out / outdir.LOCK).exists()


def test_dir_lock_rules(tmp_path):
    with outdir.DirLock(tmp_path, "evade batch") as lock:
        assert lock.took_over is None
        with pytest.raises(ConfigError, match=rf"another evade batch \(pid {os.getpid()}"):
            outdir.DirLock(tmp_path, "evade batch").acquire()
    assert not (tmp_path / outdir.LOCK).exists()
    (tmp_path / outdir.LOCK).write_text('{"pid": 1')          # cut by a kill while being written
    with outdir.DirLock(tmp_path, "evade batch") as lock:
        assert lock.took_over is not None
    # our own pid with another start time: a later process that reused the pid of a killed batch
    import socket

    (tmp_path / outdir.LOCK).write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                                    "started": "no such start time"}))
    with outdir.DirLock(tmp_path, "evade batch") as lock:
        assert lock.took_over is not None and lock.took_over.pid == os.getpid()


def test_batch_cache_ignores_a_cut_stamp_and_an_incomplete_run(tmp_path):
    out = tmp_path / "batch"
    assert evade("batch", DLC, "--stages", "nav", "-o", out).returncode == 0
    run = out / "runs" / DLC.stem
    stamp = (run / "cache.json").read_text()
    (run / "cache.json").write_text(stamp[: len(stamp) // 2])      # cut by a kill
    p = evade("--json", "batch", DLC, "--stages", "nav", "-o", out)
    assert p.returncode == 0, p.stderr
    assert _batch_rows(out)[DLC.stem]["cached"] is False
    assert json.loads((run / "cache.json").read_text()) == json.loads(stamp)
    p = evade("batch", DLC, "--stages", "nav", "-o", out)
    assert _batch_rows(out)[DLC.stem]["cached"] is True
    outdir.mark_incomplete(run)
    p = evade("batch", DLC, "--stages", "nav", "-o", out)
    assert p.returncode == 0 and _batch_rows(out)[DLC.stem]["cached"] is False
    assert not outdir.is_incomplete(run)


# ------------------------------------------------------------------------------------ tuning
TUNE = ["tune-covariances", DLC, "--stage", "nav", "--param", "nav.sigma_pos_lw_m", "--max-evals", "4", "-j", "1"]


def test_tune_interrupted_leaves_no_overlay_and_resumes_to_the_clean_result(tmp_path):
    clean = tmp_path / "clean.toml"
    p = evade("--json", *TUNE, "-o", clean)
    assert p.returncode == 0, p.stderr
    best = json.loads(p.stdout)["best"]
    out = tmp_path / "nav.toml"
    trace = tmp_path / "nav.toml.trace.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "evade.cli", *map(str, TUNE), "-o", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_as_in_a_terminal)
    t_end = time.monotonic() + 600
    while not (trace.exists() and trace.read_text().count("\n") >= 2):
        assert proc.poll() is None, "tuning ended before its second evaluation"
        assert time.monotonic() < t_end
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    code, err = finish(proc)
    assert code == 130, err
    assert not out.exists() and not out.with_name(out.name + ".report.md").exists()
    with trace.open("a") as fh:
        fh.write('{"values": {"nav.sigma_pos_lw_m": 0.')   # a record cut as SIGKILL would leave it
    p = evade("--json", *TUNE, "-o", out)
    assert p.returncode == 0, p.stderr
    assert "resuming: " in p.stderr
    assert json.loads(p.stdout)["best"] == best
    lines = trace.read_text().splitlines()
    assert sum(1 for ln in lines if ln.startswith('{"values": {"nav.sigma_pos_lw_m": 0.') and not ln.endswith("}")) == 1
    assert sum(1 for ln in lines if ln.endswith("}")) == 4      # every evaluation once, none glued to the cut line
