"""Benchmark of the closed-loop simulator (SPEC section 7): Example 2's length with the MPC on, and one MPC step
on each QP path (unconstrained shortcut, banded, clarabel) with the paper's 296-variable QP (benches/bench_mpc.py
times the constrained paths in depth).

Run: ``PYTHONPATH=python python benches/bench_simulate.py [--repeat N] [--skip-example-2]``. Prints timings;
not a test. Target: 12,200 scans with the MPC in <= 20 s (goal 12 s) on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import time

import cdmpm
import numpy as np
from cdmpm.mpc import CDMPC, MPCConfig


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_example_2() -> None:
    scenario = cdmpm.scenarios.paper_example_2()
    t0 = time.perf_counter()
    sim = scenario.run(seed=0)
    elapsed = time.perf_counter() - t0
    total = scenario.n_samples + scenario.warmup
    print(f"Example 2, {total} scans with the MPC: {elapsed:.2f} s ({1e3 * elapsed / total:.3f} ms/scan; "
          f"target <= 20 s, goal 12 s)")
    print(f"  solver: {sim.solver.summary()}")
    active = {k: int(v.sum()) for k, v in sim.active.items()}
    print(f"  steps with an active constraint on the applied move: {active}")


def bench_steps(repeat: int) -> None:
    proc = cdmpm.CDProcess.paper_example()
    ctrl = CDMPC(proc, MPCConfig())
    n_var = ctrl.control_horizon * ctrl.n_actuators
    print(f"one MPC step, {n_var} variables, {ctrl._A.shape[0]} constraint rows (best of {repeat}):")
    rng = np.random.default_rng(0)

    y_small = 0.1 * rng.normal(size=proc.n_bins)
    g, u_prev = ctrl.qp_data(y_small)
    t_fast = _best(lambda: ctrl.solve(g, u_prev), repeat)
    t_fast_cl = _best(lambda: ctrl.solve(g, u_prev, force_clarabel=True), repeat)
    print(f"  unconstrained state: shortcut {1e3 * t_fast:.3f} ms, clarabel on the same QP {1e3 * t_fast_cl:.1f} ms")

    x = np.arange(proc.n_bins)
    y_big = 40 * np.sin(2 * np.pi * x / 60)  # drives actuators into their bounds
    g, u_prev = ctrl.qp_data(y_big)
    sol = ctrl.solve(g, u_prev)
    binding = [k for k, v in sol.active.items() if v]
    t_cl = _best(lambda: ctrl.solve(g, u_prev, force_clarabel=True), repeat)
    it = ctrl.solve(g, u_prev, force_clarabel=True).iterations
    def cold():  # no warm start (a repeated solve would start from its own answer)
        ctrl._warm = None
        return ctrl.solve(g, u_prev)

    banded = cold()
    t_banded = _best(cold, repeat)
    print(f"  binding state ({', '.join(binding) or 'later moves'} active): clarabel {1e3 * t_cl:.1f} ms "
          f"({it} iterations, incl. polish); {banded.path} path ({banded.status}) {1e3 * t_banded:.2f} ms; "
          f"ratio clarabel/shortcut {t_cl / t_fast:.0f}x, clarabel/banded {t_cl / t_banded:.0f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--skip-example-2", action="store_true")
    args = ap.parse_args()
    bench_steps(args.repeat)
    if not args.skip_example_2:
        bench_example_2()


if __name__ == "__main__":
    main()
