"""`evade warmup`: where the kernels are cached, and that after it a replay of the drive compiles
nothing (the warm-up's two parts, navigation and estimator/controller fed from the reference,
cover every kernel signature of the whole replay). Fresh processes throughout."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from evade.runner import sample_drive

COUNT = textwrap.dedent("""
    import json
    from evade import jit
    from evade.runner import replay, sample_drive
    replay(sample_drive(), (), None, None)
    print(json.dumps({"compiled": jit.compiled_from_source()}))
""")


def _evade(*args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "evade.cli", "--json", *args], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_where_names_the_cache_folder():
    out = _evade("warmup", "--where")
    assert "numba" in out["cache"] and out["entries"] >= 0 and out["bytes"] >= 0
    assert out["bundled"].endswith("_kernels/numba") and out["bundled_entries"] >= 0


def test_sample_drive_is_installed():
    assert sample_drive().is_file() and sample_drive().suffix == ".mcap"


SIMULATE_COUNT = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    from evade import jit
    from evade.sim import load_scenario, simulate
    counts = {}
    for path in sorted(Path(sys.argv[1]).glob("*.toml")):
        simulate(load_scenario(path.read_text(), source=str(path), overrides={"sim.duration_s": 1.0}))
        counts[path.stem] = jit.compiled_from_source()
    print(json.dumps(counts))
""")


def test_after_warmup_a_replay_and_a_simulation_compile_nothing(repo_root):
    """The warm-up's parts cover every kernel signature of the replay of the sample drive and of
    the simulation of every sample scenario (their plants, drivers and road profiles)."""
    out = _evade("warmup", "--jobs", "2")
    assert out["jobs"] == 2 and out["compiled"] + out["loaded"] > 10
    proc = subprocess.run([sys.executable, "-c", COUNT], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.splitlines()[-1]) == {"compiled": 0}
    proc = subprocess.run([sys.executable, "-c", SIMULATE_COUNT, str(repo_root / "sample_logs" / "scenarios")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    counts = json.loads(proc.stdout.splitlines()[-1])
    assert len(counts) >= 5 and set(counts.values()) == {0}, counts


def test_warmup_of_a_missing_drive_is_a_usage_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "evade.cli", "warmup", str(tmp_path / "none.mcap")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "none.mcap" in proc.stderr
