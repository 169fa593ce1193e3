"""The priors' tuning: the Rust core's optimiser against scipy's L-BFGS-B on the NumPy objective, in one run.

    python benches/bench_tuning.py [--seed 0] [--every 200]

Collects the tuning problems of Example 2's windows (the monitor's identifier on the NumPy backend, training
operating point, a window ending every ``--every`` scans; a few minutes), solves each with both backends of
:func:`cdmpm.regularization.tune_priors`, and prints how often one reaches a lower ``-2 log p(Y)`` than the
other, the worst differences, and the time per tuning of each (one BLAS thread).
"""

from __future__ import annotations

import argparse
import sys
import time

import cdmpm
import numpy as np
import threadpoolctl
from cdmpm import regularization


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=200, help="scans between window ends")
    args = ap.parse_args(argv)
    scen = cdmpm.scenarios.paper_example_2()
    sim = scen.run(args.seed)
    proc = scen.process
    problems = []
    real = regularization.tune_priors

    def spy(*a, **kw):
        problems.append((a, {k: v for k, v in kw.items() if k != "backend"}))
        return real(*a, **kw)

    module = sys.modules["cdmpm.identify"]
    module.tune_priors = spy
    try:
        # The NumPy backend's loop calls tune_priors, where the spy sees each problem (the core's loop tunes
        # inside its one call); the problems are the same up to rounding.
        ident = cdmpm.WindowIdentifier(backend="numpy")
        nominal = cdmpm.features.Nominal(proc.centres, proc.bin_width, proc.delay, ident.p)
        a, b = scen.training
        ident.fit(sim.y[a:b], sim.u[a:b], nominal, window=400, step=100)
        for end in range(400, sim.y.shape[0] + 1, args.every):
            ident.estimate(sim.y[end - 400:end], sim.u[end - 400:end], nominal)
    finally:
        module.tune_priors = real
    diff, times = [], {"rust": 0.0, "numpy": 0.0}
    with threadpoolctl.threadpool_limits(1):
        for a, kw in problems:
            out = {}
            for backend in ("rust", "numpy"):
                t = time.perf_counter()
                out[backend] = real(*a, backend=backend, **kw)
                times[backend] += time.perf_counter() - t
            diff.append((out["rust"].objective - out["numpy"].objective) / abs(out["numpy"].objective))
    d = np.array(diff)
    n = len(d)
    print(f"{n} tunings of Example 2 (seed {args.seed}): the core lower by > 1e-6 relative in {(d < -1e-6).sum()}, "
          f"scipy lower by > 1e-6 in {(d > 1e-6).sum()}; worst deficit of the core {d.max():.2e}, largest gain "
          f"{-d.min():.2e}")
    print(f"time per tuning: core {times['rust'] / n * 1e3:.2f} ms, scipy + NumPy {times['numpy'] / n * 1e3:.2f} ms, "
          f"ratio {times['numpy'] / times['rust']:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
