"""evade batch over simulated drives: process pool and a real Dask LocalCluster give identical
summaries; a damaged drive fails its row (exit 4) while the others pass; a failing gate gives
exit 3 and a JUnit failure carrying the value; the second run is served from the cache; bad
arguments are exit 2 before any work."""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from evade.cli.main import main

SCENARIO = Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"
STAGES = ["--stages", "nav"]


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("drives")
    for seed in (1, 2):
        assert main(["-q", "simulate", str(SCENARIO), "-o", str(d / f"dlc_seed{seed}.mcap"), "--seed", str(seed),
                     "--duration", "16"]) == 0
    return d


def _summary(out: Path) -> dict:
    return {r["name"]: r for r in json.loads((out / "summary.json").read_text())["drives"]}


def test_pool_and_dask_give_identical_summaries_and_cache(drives, tmp_path):
    from distributed import LocalCluster

    a, b = tmp_path / "pool", tmp_path / "dask"
    assert main(["-q", "batch", str(drives), "-o", str(a), "-j", "2", *STAGES]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert main(["-q", "batch", str(drives), "-o", str(b), "--scheduler", cluster.scheduler_address, *STAGES]) == 0
    sa, sb = _summary(a), _summary(b)
    assert set(sa) == {"dlc_seed1", "dlc_seed2"}
    for name in sa:
        assert sa[name]["status"] == "ok", sa[name]["error"]
        figures = lambda m: {k: v for k, v in m.items() if not k.startswith("stages.")}  # noqa: E731 - timings differ
        assert figures(sa[name]["metrics"]) == figures(sb[name]["metrics"])
        assert sa[name]["metrics"]["nav.pos_hor.rmse"] is not None
    run = json.loads((b / "run.json").read_text())
    assert run["executor"] == "dask" and run["exit_status"] == 0
    assert (a / "runs" / "dlc_seed1" / "nav.parquet").exists() and (a / "summary.parquet").exists()
    # second run: every drive from the cache, same figures
    assert main(["-q", "batch", str(drives), "-o", str(a), *STAGES]) == 0
    again = _summary(a)
    assert all(r["cached"] for r in again.values()), again
    assert {n: r["metrics"] for n, r in again.items()} == {n: r["metrics"] for n, r in sa.items()}
    # --force replays
    assert main(["-q", "batch", str(drives / "dlc_seed1.mcap"), "-o", str(a), "--force", *STAGES]) == 0
    assert not _summary(a)["dlc_seed1"]["cached"]


def test_damaged_drive_fails_its_row_with_exit_4(drives, tmp_path):
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(drives / "dlc_seed1.mcap", mixed / "good.mcap")
    data = (drives / "dlc_seed2.mcap").read_bytes()
    (mixed / "damaged.mcap").write_bytes(data[:3000])
    out = tmp_path / "out"
    assert main(["-q", "batch", str(mixed), "-o", str(out), "--junit", str(tmp_path / "j.xml"), *STAGES]) == 4
    s = _summary(out)
    assert s["good"]["status"] == "ok"
    assert s["damaged"]["status"] == "failed" and s["damaged"]["error"]
    suites = {ts.get("name"): ts for ts in ET.parse(tmp_path / "j.xml").getroot()}
    assert suites["damaged"].get("errors") == "1" and suites["good"].get("errors") == "0"


def test_failing_gate_exit_3_and_junit_failure_with_value(drives, tmp_path):
    gates = tmp_path / "gates.toml"
    gates.write_text('gates = ["nav.pos_hor.max <= 0.000001", "nav.pos_hor.rmse <= 1000"]\n')
    out = tmp_path / "g"
    rc = main(["-q", "batch", str(drives / "dlc_seed1.mcap"), "-o", str(out), "--gates", str(gates),
               "--junit", str(tmp_path / "junit.xml"), *STAGES])
    assert rc == 3
    root = ET.parse(tmp_path / "junit.xml").getroot()
    cases = {tc.get("name"): tc for tc in root.iter("testcase")}
    fail = cases["nav.pos_hor.max <= 1e-06"].find("failure")
    value = _summary(out)["dlc_seed1"]["metrics"]["nav.pos_hor.max"]
    assert fail is not None and str(value) in fail.get("message")
    assert cases["nav.pos_hor.rmse <= 1000"].find("failure") is None


def test_baseline_regression_gate(drives, tmp_path):
    out = tmp_path / "b"
    base = tmp_path / "baseline.json"
    assert main(["-q", "batch", str(drives / "dlc_seed1.mcap"), "-o", str(out), "--baseline", str(base),
                 "--update-baseline", *STAGES]) == 0
    doc = json.loads(base.read_text())
    doc["drives"][0]["metrics"]["nav.pos_hor.rmse"] *= 0.5  # pretend the old version was twice as good
    base.write_text(json.dumps(doc))
    gates = tmp_path / "gates.toml"
    gates.write_text('gates = []\n[baseline]\nrel_tol = 0.1\n"nav.pos_hor.rmse" = 0.1\n')
    assert main(["-q", "batch", str(drives / "dlc_seed1.mcap"), "-o", str(out), "--baseline", str(base),
                 "--gates", str(gates), *STAGES]) == 3


@pytest.mark.parametrize("args, text", [
    (["nothing/*.mcap"], "matches no drive"),
    (["--gates", "GATES", "DRIVE"], "unknown metric key 'nav.pos_horizontal.max'"),
    (["--scheduler", "tcp://127.0.0.1:9", "DRIVE"], "cannot reach the Dask scheduler"),
])
def test_bad_arguments_exit_2_before_any_work(drives, tmp_path, capsys, args, text):
    gates = tmp_path / "gates.toml"
    gates.write_text('gates = ["nav.pos_horizontal.max <= 0.5"]\n')
    args = [str(gates) if a == "GATES" else str(drives / "dlc_seed1.mcap") if a == "DRIVE" else
            str(tmp_path / a) if a.startswith("nothing") else a for a in args]
    out = tmp_path / "o"
    assert main(["batch", *args, "-o", str(out), *STAGES]) == 2
    err = capsys.readouterr().err
    assert text in err and "Traceback" not in err
    assert not (out / "summary.json").exists()
