"""Benchmark of the constrained CD-MPC (issue 11, deliverable 3): one step on the fast paths against clarabel on
the same condensed QP, free and binding, at paper size and at 2000 x 300 (Hu = 4); and the issue's reproduction
(Example 1 plant, ``MPCConfig(du_max=0.05, bend_max=0.2, u_min=-1, u_max=1)``, the reel moisture profile
resampled, centred and scaled to std 0.5) for 2,000 scans.

Run: ``PYTHONPATH=python python benches/bench_mpc.py [--steps N] [--scans N] [--check-every K] [--skip-large]``.
Prints medians and ratios from one run; not a test. Targets (issue 11): a binding step <= 5 ms at paper size and
<= 100 ms at 2000 x 300, the same optimum as clarabel (cost to 1e-8 relative, moves to 1e-5); 2,000 scans of the
reproduction in <= 15 s with every constraint to 1e-6 and the moves to clarabel's at every step.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import cdmpm
import numpy as np
from cdmpm.mpc import CDMPC, MPCConfig

ISSUE_11 = MPCConfig(du_max=0.05, bend_max=0.2, u_min=-1, u_max=1)


def _median(fn, repeat: int) -> tuple[float, float]:
    """Median wall time and median CPU time of this process (single-threaded BLAS: on a machine shared with
    other jobs the CPU time is what the step costs, the wall time what it took)."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def _reel(n_bins: int) -> np.ndarray:
    prof = cdmpm.datasets.reel_moisture_profile().resample(n_bins)
    prof = prof - prof.mean()
    return 0.5 * prof / prof.std()


def _large_process() -> cdmpm.CDProcess:
    """The 2000-bin, 300-actuator array of benches/bench_identify.py."""
    centres = cdmpm.uniform_centres(300, 7)[:300] * (2000 / 2100)
    return cdmpm.CDProcess(n_bins=2000, centres=centres, bin_width=5.0,
                           spatial=cdmpm.SpatialParams(0.4, 60.0, 0.1, 1.5), pole=0.9, delay=2, p=30,
                           noise=cdmpm.CDProcess.paper_example().noise)


def _cost(ctrl: CDMPC, g: np.ndarray, U: np.ndarray) -> float:
    x = U.ravel()
    return float(x @ ctrl.hessian @ x + 2.0 * g @ x)


def bench_steps(name: str, proc: cdmpm.CDProcess, n_steps: int, n_clarabel: int) -> None:
    """Per-step times over a closed-loop run of the reproduction (binding) and of the noise-free loop with the
    disturbance scaled by 1e-3 (free): the path that ran, and clarabel on the same QP for the first steps."""
    t0 = time.perf_counter()
    ctrl = CDMPC(proc, ISSUE_11)
    build = time.perf_counter() - t0
    n_var = ctrl.control_horizon * ctrl.n_actuators
    print(f"{name}: {n_var} moves, {ctrl._rows.shape[0]} two-sided rows, banded bandwidth "
          f"{ctrl._banded.bandwidth}; controller built in {build:.2f} s")
    dist = _reel(proc.n_bins)
    solve = ctrl.solve
    quiet = proc.replace(noise=cdmpm.NoiseModel.white(0.0))
    for state, plant, scale in (("free", quiet, 1e-3), ("binding", proc, 1.0)):
        rec: dict = {"fast": [], "clarabel": [], "paths": [], "dx": 0.0, "dj": 0.0, "it": [], "it_ref": []}

        def timed(g, u_prev, rec=rec, **kw):
            t0, c0 = time.perf_counter(), time.process_time()
            sol = solve(g, u_prev, **kw)
            rec["fast"].append((time.perf_counter() - t0, time.process_time() - c0))
            rec["paths"].append(sol.path)
            rec["it"].append(sol.iterations)
            if len(rec["clarabel"]) < n_clarabel:
                t0, c0 = time.perf_counter(), time.process_time()
                ref = solve(g, u_prev, force_clarabel=True)
                rec["clarabel"].append((time.perf_counter() - t0, time.process_time() - c0))
                rec["it_ref"].append(ref.iterations)
                rec["dx"] = max(rec["dx"], float(np.max(np.abs(sol.moves - ref.moves))))
                j, j_ref = _cost(ctrl, g, sol.moves), _cost(ctrl, g, ref.moves)
                rec["dj"] = max(rec["dj"], abs(j - j_ref) / abs(j_ref))
            return sol

        ctrl.solve = timed  # type: ignore[method-assign]
        cdmpm.simulate(plant, n_steps, controller=ctrl, disturbance=scale * dist, seed=0)
        ctrl.solve = solve  # type: ignore[method-assign]
        paths = {p: rec["paths"].count(p) for p in dict.fromkeys(rec["paths"])}
        fw, fc = (statistics.median(v) for v in zip(*rec["fast"], strict=True))
        cw, cc = (statistics.median(v) for v in zip(*rec["clarabel"], strict=True))
        print(f"  {state}, {n_steps} steps ({', '.join(f'{k} {v}' for k, v in paths.items())}): fast path "
              f"{1e3 * fw:.2f} ms wall / {1e3 * fc:.2f} ms CPU (median {statistics.median(rec['it']):.0f} it.); "
              f"clarabel on the first {len(rec['clarabel'])} QPs {1e3 * cw:.1f} / {1e3 * cc:.1f} ms "
              f"({statistics.median(rec['it_ref']):.0f} it.); ratio {cw / fw:.0f}x wall / "
              f"{cc / max(fc, 1e-9):.0f}x CPU; "
              f"max |du| {rec['dx']:.1e}, max cost rel. diff {rec['dj']:.1e}")


def bench_reproduction(n_scans: int, check_every: int) -> None:
    proc = cdmpm.CDProcess.paper_example()
    dist = _reel(proc.n_bins)
    ctrl = CDMPC(proc, ISSUE_11)
    t0, c0 = time.perf_counter(), time.process_time()
    sim = cdmpm.simulate(proc, n_scans, controller=ctrl, disturbance=dist, seed=0)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"issue 11 reproduction, {n_scans} scans: {elapsed:.2f} s wall, {cpu:.2f} s CPU "
          f"({1e3 * cpu / n_scans:.2f} ms CPU/scan; target <= {15 * n_scans / 2000:.1f} s); QP wall median "
          f"{1e3 * np.median(sim.solver.solve_time):.2f} ms, "
          f"p99 {1e3 * np.percentile(sim.solver.solve_time, 99):.2f} ms")
    print(f"  solver: {sim.solver.summary()}")
    active = {k: f"{100 * v.mean():.1f}%" for k, v in sim.active.items() if v.any()}
    print(f"  steps with the constraint active on the applied move: {active}")
    # The applied profiles against every constraint (margins, <= 0 when satisfied).
    cfg, u = ISSUE_11, sim.u
    du = np.diff(u, axis=0, prepend=np.zeros((1, u.shape[1])))
    bend = u[:, :-2] - 2 * u[:, 1:-1] + u[:, 2:]
    viol = max(u.max() - cfg.u_max, cfg.u_min - u.min(), np.abs(du).max() - cfg.du_max,
               u.mean(axis=1).max() - cfg.avg_max, cfg.avg_min - u.mean(axis=1).min(),
               np.abs(bend).max() - cfg.bend_max)
    print(f"  max constraint violation of the applied profiles: {viol:.1e} (<= 0 satisfied; target <= 1e-6)")

    # A second run, every check_every-th step also solved by clarabel (untimed).
    worst = {"move": 0.0, "cost": 0.0, "viol": -np.inf, "n": 0}
    solve = ctrl.solve

    def checked(g, u_prev, **kw):
        sol = solve(g, u_prev, **kw)
        worst["viol"] = max(worst["viol"], ctrl.violation(sol.moves, u_prev))
        if ctrl.n_steps % check_every == 0:
            ref = solve(g, u_prev, force_clarabel=True)
            worst["move"] = max(worst["move"], float(np.max(np.abs(sol.moves - ref.moves))))
            j, j_ref = _cost(ctrl, g, sol.moves), _cost(ctrl, g, ref.moves)
            worst["cost"] = max(worst["cost"], abs(j - j_ref) / abs(j_ref))
            worst["n"] += 1
        return sol

    ctrl.solve = checked  # type: ignore[method-assign]
    t0 = time.perf_counter()
    cdmpm.simulate(proc, n_scans, controller=ctrl, disturbance=dist, seed=0)
    print(f"  against clarabel on {worst['n']} steps (every {check_every}; {time.perf_counter() - t0:.0f} s): "
          f"max |du| {worst['move']:.1e} (target 1e-5), max cost rel. diff {worst['cost']:.1e} (target 1e-8), "
          f"max violation of all Hu moves {worst['viol']:.1e}")


def main() -> None:
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (wall times count other jobs' load)")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60, help="closed-loop steps per per-step median (paper size)")
    ap.add_argument("--scans", type=int, default=2000, help="scans of the reproduction")
    ap.add_argument("--check-every", type=int, default=1, help="compare every K-th step with clarabel")
    ap.add_argument("--skip-large", action="store_true")
    args = ap.parse_args()
    bench_steps("paper size (Example 1)", cdmpm.CDProcess.paper_example(), args.steps, max(args.steps // 3, 3))
    if not args.skip_large:
        bench_steps("2000 bins x 300 actuators", _large_process(), max(args.steps // 3, 5), 5)
    bench_reproduction(args.scans, args.check_every)


if __name__ == "__main__":
    main()
