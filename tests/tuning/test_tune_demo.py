"""Reduced version of benchmarks/bench_tune.py (issue 8, "Show"): from a profile whose R_lw and
R_nom GNSS position noise are 10x too small, tuning over two simulated double lane changes with a
few evaluations improves the objective on them and the horizontal RMSE on a held-out drive."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from evade.profile import defaults

SCENARIO = Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"


@pytest.mark.slow
def test_nav_tuning_from_10x_off_improves_the_held_out_drive(tmp_path, capsys):
    from evade.cli.main import main

    drives = []
    for seed in (1, 2, 4):
        out = tmp_path / f"dlc{seed}.mcap"
        assert main(["-q", "simulate", str(SCENARIO), "-o", str(out), "--seed", str(seed)]) == 0
        drives.append(str(out))
    prof = defaults()
    sets = []
    for key in ("sigma_pos_lw_m", "sigma_pos_nom_m"):
        sets += ["--set", f"nav.{key}={json.dumps([x / 10.0 for x in prof['nav'][key]])}"]
    capsys.readouterr()
    code = main(["--json", "-q", "tune-covariances", *drives[:2], "--validate", drives[2], "--stage", "nav",
                 "--param", "nav.sigma_pos_lw_m", "--param", "nav.sigma_pos_nom_m", *sets,
                 "--objective", "nav.pos_hor.rmse", "--max-evals", "8", "-j", "1", "-o", str(tmp_path / "t.toml")])
    res = json.loads(capsys.readouterr().out)
    assert code == 0
    assert res["objective"] < res["objective_start"]
    held = drives[2]
    print(f"held-out RMSE {res['before'][held]:.3f} -> {res['after'][held]:.3f} m; best {res['best']}")
    assert res["after"][held] < res["before"][held]
    # the tuned vectors keep the shape of the start vectors (one scale factor each)
    lw = res["best"]["nav.sigma_pos_lw_m"]
    nom = res["best"]["nav.sigma_pos_nom_m"]
    assert lw[0] == lw[1] == lw[2] and nom[0] == nom[1] and nom[2] == pytest.approx(2 * nom[0])
