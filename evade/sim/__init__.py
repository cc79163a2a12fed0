"""The simulator: vehicle plant, actuators, drivers, road, scenarios and the sensor models (the
package evade.sim.sensors); independent of the estimators and the MPC in both directions (see
docs/dev/interfaces.md, section evade.sim).

    scen = load_scenario(text, source="dlc_manual_1g.toml")
    out = simulate(scen, seed=0, controller=None)   # -> SimOutput(truth, streams, plant, info)
"""

from __future__ import annotations

from evade.sim.plant import PLANT_COLUMNS
from evade.sim.scenario import Scenario, load_scenario
from evade.sim.simulate import Controller, SimOutput, simulate

__all__ = ["load_scenario", "simulate", "Scenario", "SimOutput", "Controller", "PLANT_COLUMNS"]
