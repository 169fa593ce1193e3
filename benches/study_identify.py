"""Identification accuracy over many seeds: open and closed loop, with and without per-window mean removal.

    python benches/study_identify.py [--seeds 40] [--start 0]

For Example 1 (400 scans; closed loop: the CD-MPC of paper Table 2 after a 200-scan start-up), prints the median
relative knot error, the median |f - f0| and, as a yardstick, the median |f - f0| of the output-error fit of step 5
given the *true* A and G on the same (mean-removed) data: what the data allow for the pole. The last row takes the
operating point from a longer record instead of the window means: the same 400-scan window at the end of a
4400-scan run, offsets = the means of the 4000 scans before it (``identify(..., detrend=(y_offset, u_offset))``).
"""

from __future__ import annotations

import argparse

import cdmpm
import numpy as np
from cdmpm import reference


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=40)
    parser.add_argument("--start", type=int, default=0)
    args = parser.parse_args()
    proc = cdmpm.CDProcess.paper_example()
    E = cdmpm.basis_matrices(proc.n_bins, proc.centres, proc.p)
    a_true = proc.noise.inverse_impulse_response(21)[1:]
    kw = dict(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    seeds = range(args.start, args.start + args.seeds)
    print(f"Example 1, 400 scans, seeds {seeds.start}..{seeds.stop - 1}")
    print(f"{'case':34s} {'knot err':>9s} {'|f-f0|':>8s} {'oracle |f-f0|':>14s}")
    for loop in ("open", "closed"):
        sims = [
            cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=s) if loop == "open"
            else cdmpm.simulate(proc, 400, warmup=200, seed=s)
            for s in seeds
        ]
        oracle = []
        for sim in sims:
            y, u = sim.y - sim.y.mean(axis=0), sim.u - sim.u.mean(axis=0)
            win = reference.NumpyWindow(y, u, E, proc.delay, 20, 50, np.ones(proc.n_bins, bool), np.ones(400, bool))
            oracle.append(abs(win.temporal_fit(a_true, proc.knots, 1e-4, 0.9999)[1] - proc.pole))
        for detrend in (True, False):
            knots, poles = [], []
            for sim in sims:
                res = cdmpm.identify(sim.y, sim.u, detrend=detrend, **kw)
                knots.append(np.linalg.norm(res.c - proc.knots) / np.linalg.norm(proc.knots))
                poles.append(abs(res.f - proc.pole))
            name = f"{loop} loop, {'window means removed' if detrend else 'no mean removal'}"
            extra = f"{np.median(oracle):14.4f}" if detrend else ""
            print(f"{name:34s} {np.median(knots):9.3f} {np.median(poles):8.4f} {extra}")
    knots, poles = [], []
    for s in seeds:
        sim = cdmpm.simulate(proc, 4400, warmup=200, seed=s)
        offsets = (sim.y[:4000].mean(axis=0), sim.u[:4000].mean(axis=0))
        res = cdmpm.identify(sim.y[4000:], sim.u[4000:], detrend=offsets, **kw)
        knots.append(np.linalg.norm(res.c - proc.knots) / np.linalg.norm(proc.knots))
        poles.append(abs(res.f - proc.pole))
    print(f"{'closed loop, means of 4000 earlier':34s} {np.median(knots):9.3f} {np.median(poles):8.4f}")


if __name__ == "__main__":
    main()
