"""evade.runner, the library API behind the commands: the example of docs/dev/api.md runs as it is
written; the JUnit XML is built by ElementTree, parses and escapes what it carries."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import pytest

from evade.gates import GateResult
from evade.runner import junit_xml


def test_the_api_example_of_the_docs_runs(repo_root, tmp_path, monkeypatch, capsys):
    if not (repo_root / "sample_logs" / "dlc_manual_1g.mcap").exists():
        pytest.skip("sample drive not generated")
    text = (repo_root / "docs" / "dev" / "api.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1
    monkeypatch.chdir(repo_root)
    exec(compile(blocks[0], "docs/dev/api.md", "exec"), {"WORK_DIR": str(tmp_path), "__name__": "api_example"})
    out = capsys.readouterr().out
    assert "max horizontal error [m]:" in out and "dlc_manual_1g ok" in out
    assert (tmp_path / "run" / "metrics.json").exists() and not (tmp_path / "run" / "report.md").exists()


def test_junit_xml_parses_and_escapes():
    nasty = 'a < b & "c" > \'d\' ]]> \u00e9'
    rows = [{"run": "/x/runs/d<1>", "drive": "/x/d&1.mcap", "status": "ok", "error": None, "seconds": 1.5,
             "metrics": {"nav.pos_hor.max": 0.25}},
            {"run": "/x/runs/bad", "drive": "/x/bad.mcap", "status": "failed", "error": nasty, "seconds": 0.1,
             "metrics": {}}]
    gates = {"/x/runs/d<1>": [GateResult("nav.pos_hor.max <= 0.1", False, 0.25, nasty),
                              GateResult("vse.vy.rmse <= 1", True, 0.5, "")]}
    text = junit_xml(rows, gates)
    assert text.startswith('<?xml version="1.0" encoding="UTF-8"?>\n')
    root = ET.fromstring(text.encode("utf-8"))
    assert root.tag == "testsuites" and root.get("name") == "evade batch"
    s1, s2 = root.findall("testsuite")
    assert (s1.get("name"), s1.get("tests"), s1.get("failures"), s1.get("errors"), s1.get("time")) == \
        ("d<1>", "3", "1", "0", "1.500")
    props = {p.get("name"): p.get("value") for p in s1.find("properties")}
    assert props == {"nav.pos_hor.max": "0.25", "drive": "/x/d&1.mcap"}
    cases = s1.findall("testcase")
    assert [c.get("name") for c in cases] == ["replay", "nav.pos_hor.max <= 0.1", "vse.vy.rmse <= 1"]
    failure = cases[1].find("failure")
    assert failure.get("message") == nasty and failure.text == "0.25"
    assert cases[2].find("failure") is None and cases[2].find("properties/property").get("value") == "0.5"
    assert s2.get("errors") == "1" and s2.find("testcase/error").get("message") == nasty


def test_no_broad_except_outside_the_documented_handlers(repo_root):
    """cli/ and evade/tuning.py catch what they expect; the top-level handler of cli/main.py and
    the per-drive handlers of evade/runner.py are the documented exceptions."""
    allowed = {"cli/main.py": 1, "evade/runner.py": 2}
    for rel in ("cli/tune.py", "cli/jobs.py", "cli/main.py", "cli/batch.py", "evade/tuning.py", "evade/runner.py"):
        text = (repo_root / rel).read_text(encoding="utf-8")
        assert len(re.findall(r"except Exception\b", text)) == allowed.get(rel, 0), rel


def test_the_report_of_a_replay_uses_the_tables_in_memory(repo_root, tmp_path, monkeypatch):
    """The report evade replay writes is made from the tables it has just computed: reading the
    run directory's Parquet back is made to fail, and the report is still written, with plots."""
    from evade import runner
    from evade.formats import rundir

    drive = repo_root / "sample_logs" / "dlc_manual_1g.mcap"
    if not drive.exists():
        pytest.skip("sample drive not generated")

    def no_read_back(path, *a, **k):
        raise AssertionError(f"the report read {path} back")

    monkeypatch.setattr(rundir, "read_table", no_read_back)
    run = runner.replay(drive, stages=["nav"], out_dir=tmp_path / "run")
    report = (tmp_path / "run" / "report.md").read_text(encoding="utf-8")
    assert "Navigation performance over the evaluation window (cf. Table 3.1)" in report
    assert list((tmp_path / "run").glob("*.png"))
    assert run.path == tmp_path / "run" and run.log is not None
