"""Real-time factor of the simulator: the plant alone (RK4 at 500 Hz with actuators and drivers)
and with all sensor models, on a closed circuit driven by the preview driver.

    /work/venv/bin/python benchmarks/bench_sim.py [--minutes 10] [--no-sensors]

Target (issue "Simulate test drives"): one hour of driving with all sensors in <= 5 minutes on a
2-core machine, i.e. a real-time factor >= 12 with sensors (the plant alone >= ~20).
Prints the figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import time

from evade.sim import load_scenario, simulate

CIRCUIT = """
[meta]
name = "bench_circuit"
[sim]
duration_s = {duration}
[path]
kind = "table"
closed = true
x_m = [0.0, 300.0, 420.0, 380.0, 200.0, 0.0, -120.0, -80.0]
y_m = [0.0, 0.0, 80.0, 220.0, 260.0, 250.0, 160.0, 40.0]
[speed]
t_s = [0.0, 60.0, 120.0, 180.0]
v_mps = [15.0, 22.0, 12.0, 18.0]
[maneuver]
start_station_m = 100.0
"""


class IdleController:
    """Closes the loop at the MPC's sample time but never engages: measures the loop's own cost
    (0.02 s blocks, sensor sampling and canonical tables per call), not a controller's."""

    sample_time_s = 0.02

    def step(self, t_log, sensors):
        return 0.0, 0.0, False


def run(duration_s: float, sensors: bool, controller=None) -> float:
    scen = load_scenario(CIRCUIT.format(duration=duration_s), "bench_circuit.toml")
    t0 = time.perf_counter()
    simulate(scen, seed=0, sensors=sensors, controller=controller)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="simulated minutes per run")
    ap.add_argument("--no-sensors", action="store_true", help="plant only")
    args = ap.parse_args()
    run(5.0, sensors=not args.no_sensors)            # compile / load the numba cache
    dur = args.minutes * 60.0
    wall = run(dur, sensors=False)
    print(f"plant only   : {dur:7.0f} s simulated in {wall:7.2f} s wall -> real-time factor {dur / wall:7.1f}"
          f"  (1 h in {3600.0 / (dur / wall):6.1f} s)")
    if not args.no_sensors:
        wall = run(dur, sensors=True)
        print(f"with sensors : {dur:7.0f} s simulated in {wall:7.2f} s wall -> real-time factor {dur / wall:7.1f}"
              f"  (1 h in {3600.0 / (dur / wall):6.1f} s)")
        dur_cl = min(dur, 120.0)
        wall = run(dur_cl, sensors=True, controller=IdleController())
        print(f"closed loop  : {dur_cl:7.0f} s simulated in {wall:7.2f} s wall -> real-time factor {dur_cl / wall:7.1f}"
              f"  (50 Hz controller calls with sensors, controller cost excluded)")


if __name__ == "__main__":
    main()
