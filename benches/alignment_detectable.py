"""The smallest mapping error one window detects, over the error's size and the window's length.

    python benches/alignment_detectable.py --n-seeds 20

Closed loop (Example 1's plant with the reference condition's noise, rho = 0.3, Table 2 MPC): for each seed, a
run without a mapping error and one per error size (``delta0`` in bins, or ``delta1`` as shrinkage), the error
present from the start; the last ``W`` scans of each run are identified with ``alignment=True`` for every window
length ``W``. A window detects the error when its estimate lies outside the two-sided 1 % band of the no-error
windows of that length (``2.576`` times their spread over seeds, about zero: a per-window test, before votes). The
table gives the fraction of seeds detected, the median estimate and the median standard error.
"""

from __future__ import annotations

import argparse

import cdmpm
import numpy as np
from cdmpm import PlantChange, scenarios


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--windows", type=int, nargs="+", default=[200, 400, 800])
    ap.add_argument("--shifts", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    ap.add_argument("--shrinkages", type=float, nargs="+", default=[0.005, 0.01, 0.02])
    args = ap.parse_args(argv)
    proc = cdmpm.CDProcess.paper_example(noise=scenarios.scenario_matrix()["no_change"].noise)
    cases = [("none", 0.0, 0.0)] + [("delta0", s, 0.0) for s in args.shifts] + [("delta1", 0.0, -s)
                                                                              for s in args.shrinkages]
    n = max(args.windows)
    est: dict = {}
    for seed in range(args.n_seeds):
        for name, d0, d1 in cases:
            sim = cdmpm.simulate(proc, n, warmup=300, seed=seed,
                                 changes=[PlantChange("delta0", 0, value=d0), PlantChange("delta1", 0, value=d1)])
            for W in args.windows:
                try:
                    al = cdmpm.identify(sim.y[-W:], sim.u[-W:], centres=proc.centres, bin_width=proc.bin_width,
                                        delay=2, alignment=True, pole_jackknife=False).alignment
                except cdmpm.NotIdentifiableError:
                    continue
                est.setdefault((name, d0, d1, W), []).append((al.delta0, al.delta1, al.delta0_se, al.delta1_se))
    print(f"{'error':>18s} " + " ".join(f"{'W=' + str(W) + ' det/med/se':>26s}" for W in args.windows))
    for name, d0, d1 in cases:
        cells = []
        for W in args.windows:
            e = np.array(est.get((name, d0, d1, W), []))
            null = np.array(est.get(("none", 0.0, 0.0, W), []))
            k = 1 if name == "delta1" else 0
            band = 2.576 * null[:, k].std()
            det = np.mean(np.abs(e[:, k]) > band)
            cells.append(f"{det:5.2f} {np.median(e[:, k]):9.4f} {np.median(e[:, k + 2]):8.4f}")
        label = "no error (delta0)" if name == "none" else (f"shift {d0:g} bin" if name == "delta0"
                                                          else f"shrinkage {-d1:.1%}")
        print(f"{label:>18s} " + " ".join(f"{c:>26s}" for c in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
