"""The simulator: vehicle plant, actuators, drivers, road, scenarios and the sensor models (the
package evade.sim.sensors); independent of the estimators and the MPC in both directions (see
docs/dev/interfaces.md, section evade.sim).

    scen = load_scenario(text, source="dlc_manual_1g.toml")
    out = simulate(scen, seed=0, controller=None)   # -> SimOutput(truth, streams, plant, info)
"""

from __future__ import annotations

import hashlib
from pathlib import Path

_COMPILED = ("plant", "actuators", "drivers", "simulate")


def _drop_stale_numba_cache() -> None:
    """numba's on-disk cache keys a compiled function on its own source file only, but the loop
    of simulate.py and the plant derivative compile in functions of the other modules: when any
    of them changes, drop the cached machine code of all of them (once; it recompiles in ~20 s)."""
    here = Path(__file__).resolve().parent
    cache = here / "__pycache__"
    try:
        digest = hashlib.sha256(b"".join((here / f"{m}.py").read_bytes() for m in _COMPILED)).hexdigest()[:16]
        stamp = cache / "evade_sim_sources.sha256"
        if stamp.is_file() and stamp.read_text() == digest:
            return
        for m in _COMPILED:
            for f in list(cache.glob(f"{m}.*.nbi")) + list(cache.glob(f"{m}.*.nbc")):
                f.unlink()
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        pass                                  # read-only install: numba falls back to its own cache dir


_drop_stale_numba_cache()

from evade.sim.plant import PLANT_COLUMNS  # noqa: E402
from evade.sim.scenario import Scenario, load_scenario  # noqa: E402
from evade.sim.simulate import Controller, SimOutput, simulate  # noqa: E402

__all__ = ["load_scenario", "simulate", "Scenario", "SimOutput", "Controller", "PLANT_COLUMNS"]
