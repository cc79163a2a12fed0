"""MPC step time (linearise + discretise + condense + solve) for both problems and all backends.

Prints median and p99 over a replay of states from a steering-only and a steering/braking double
lane change on the controller's own model (no simulator), after a warm-up that compiles numba.
Targets (docs/control.md): steering-only median <= 1 ms, p99 <= 2 ms; combined median <= 1.5 ms.
The thread CPU time p99 is printed beside the wall-clock p99: on a loaded machine the difference
is time the process was preempted, not work of the MPC.

    /work/venv/bin/python benchmarks/bench_mpc.py [--steps N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from evade.control.combined import SteeringBrakingController
from evade.control.lateral import SteeringController
from evade.control.mpc import condense, discretise_affine
from evade.profile import defaults


def states_lateral(n: int) -> list[tuple[np.ndarray, float, np.ndarray]]:
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        ph = 2 * math.pi * k / n
        x = np.array([15.5, 0.5 * math.sin(ph), 0.4 * math.sin(ph), 0.06 * math.sin(ph), 0.05 * math.cos(ph),
                      0.3 * math.sin(2 * ph), 0.01]) + rng.normal(0, 1e-3, 7)
        out.append((x, 0.06 * math.sin(ph), np.full(50, 0.02 * math.sin(ph))))
    return out


def bench(label, fn, states, warm=20):
    for s in states[:warm]:
        fn(*s)
    ts, cpu = [], []
    parts = []
    for s in states:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        cs = fn(*s)
        ts.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
        parts.append(cs.timing_ms)
    ts = np.array(ts)
    keys = ("linearise_ms", "discretise_ms", "condense_ms", "solve_ms")
    med = {k: np.median([p[k] for p in parts]) for k in keys}
    split = ", ".join(f"{k[:-3]} {v:.3f}" for k, v in med.items())
    print(f"{label:<34} median {np.median(ts):6.3f} ms  p99 {np.percentile(ts, 99):6.3f} ms  "
          f"max {ts.max():6.2f} ms | thread CPU p99 {np.percentile(cpu, 99):6.3f} ms  [{split}]")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1000)
    args = ap.parse_args()
    prof = defaults()
    lat_states = states_lateral(args.steps)
    comb_states = [(np.insert(x, 4, -3.0 * math.cos(i / 50)), np.array([u, -2.0]), k[:25],
                    np.linspace(16.0, 14.0, 25)) for i, (x, u, k) in enumerate(lat_states)]
    print(f"evade MPC step benchmark, {args.steps} steps per case (QP: 27 variables / 225 rows + 27 bounds "
          f"steering-only; 32 / 130 + 32 combined)")
    for backend in ("daqp", "quadprog", "osqp"):
        ctl = SteeringController(prof, backend=backend)
        bench(f"steering-only Hp=50 Hu=25 {backend}", lambda x, u, k: ctl.step(x, u, k), lat_states)
    for backend in ("daqp", "quadprog", "osqp"):
        ctl = SteeringBrakingController(prof, backend=backend)
        bench(f"steering/braking Hp=25 Hu=15 {backend}", lambda x, u, k, v: ctl.step(x, u, k, v), comb_states)
    # accuracy of OSQP at its default tolerances against the exact active-set solution
    from evade.control.qp import make_solver
    ctl = SteeringController(prof)
    exact = make_solver("daqp")
    for polish in (True, False):
        osqp_cfg = dict(prof["mpc"]["solver"], osqp_polish=polish)
        osqp = make_solver("osqp", osqp_cfg)
        dev, t_osqp, warm = [], [], None
        for x, u, k in lat_states:
            lin, alpha = ctl.linearise(x, np.array([u]), k[0], 1.0)
            a_min, a_max = ctl.limits(alpha, 1.0)
            qp, *_ = ctl.mpc.build_qp(lin, x, np.array([u]), k, np.zeros((50, 1)), a_min, a_max)
            r_ex = exact.solve(qp)
            r_os = osqp.solve(qp, warm=warm)
            warm = np.concatenate([r_os.x[1:25], [0.0], r_os.x[25:]]) if r_os.ok else None
            if r_ex.ok and r_os.ok:
                dev.append(abs(r_os.x[0] - r_ex.x[0]))
                t_osqp.append(r_os.solve_ms)
        dev = np.degrees(dev)
        print(f"OSQP eps 1e-3 polish={polish!s:<5}: first steering move vs DAQP max {dev.max():.3f} deg, "
              f"p99 {np.percentile(dev, 99):.3f} deg (rate limit 0.6 deg); solve median "
              f"{np.median(t_osqp):.3f} ms p99 {np.percentile(t_osqp, 99):.3f} ms")
    # the condensing alone against a plain numpy construction of the same matrices
    ctl = SteeringController(prof)
    x, u, k = lat_states[0]
    lin, _ = ctl.linearise(x, np.array([u]), k[0], 1.0)
    ad, bd, ed, gd = discretise_affine(lin.a, lin.b, lin.e, lin.g, 0.02)
    cz = np.vstack([lin.c_out, lin.c_alpha])
    pz = np.concatenate([lin.pi_out, lin.pi_alpha])
    condense(ad, bd, ed, gd, x, np.array([u]), k, cz, pz, 25)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        condense(ad, bd, ed, gd, x, np.array([u]), k, cz, pz, 25)
    t_numba = (time.perf_counter() - t0) / n * 1e3

    def numpy_condense():
        hp, hu = 50, 25
        powers = [np.eye(7)]
        for _ in range(hp):
            powers.append(ad @ powers[-1])
        th = np.zeros((hp * 3, hu))
        for j in range(hp):
            for q in range(min(j + 1, hu)):
                th[3 * j:3 * j + 3, q] = sum(cz @ powers[p] @ bd[:, 0] for p in range(j + 1 - q))
        return th

    t0 = time.perf_counter()
    for _ in range(20):
        numpy_condense()
    t_np = (time.perf_counter() - t0) / 20 * 1e3
    print(f"condensing alone: numba recursion {t_numba:.3f} ms, naive numpy (powers, sums) {t_np:.2f} ms")


if __name__ == "__main__":
    main()
