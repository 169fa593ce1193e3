"""Cost of the mapping estimate per window: ``identify`` with and without ``alignment=True`` on Example 1.

    python benches/bench_alignment.py [--repeats 20]

One closed-loop window (m = 222, n = 74, N = 400, Table 2 MPC, shift 1 bin); the median wall time of each
path over the repeats, and their difference (the alignment's own cost), with the machine's load average (the
development machine is shared: read the numbers with it). Then the mapping estimate alone on that window
(:class:`cdmpm.alignment.AlignmentProblem` and :func:`cdmpm.alignment.estimate_alignment`) with the core's
criterion and with the NumPy oracle, interleaved, and the ratio of their medians (a ratio from one run, which a
busy machine moves less than the times).
"""

from __future__ import annotations

import argparse
import os
import time

import cdmpm
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args(argv)
    proc = cdmpm.CDProcess.paper_example()
    sim = cdmpm.simulate(proc, 400, warmup=200, seed=0, changes=[cdmpm.PlantChange("delta0", 0, value=1.0)])
    kw = dict(centres=proc.centres, bin_width=proc.bin_width, delay=2, pole_jackknife=False)
    times: dict = {False: [], True: []}
    for _ in range(args.repeats):
        for al in (False, True):
            t = time.perf_counter()
            res = cdmpm.identify(sim.y, sim.u, alignment=al, **kw)
            times[al].append(time.perf_counter() - t)
    base, full = (1e3 * float(np.median(times[k])) for k in (False, True))
    print(f"identify: {base:.1f} ms; with alignment=True: {full:.1f} ms; the mapping estimate: {full - base:.1f} ms "
          f"({res.alignment.n_evaluations} evaluations of the criterion; load average {os.getloadavg()[0]:.1f})")
    mapping_backends(sim, proc, args.repeats)
    return 0


def mapping_backends(sim, proc, repeats: int) -> None:
    """The mapping estimate of one window (the problem's products included) on each backend, interleaved."""
    import importlib

    import threadpoolctl

    ident = importlib.import_module("cdmpm.identify")
    win, un, bins, _, _, yn = ident._window_for(sim.y, sim.u, proc.centres, proc.p, proc.delay, 20, 50, None, True,
                                                "rust")
    c0 = cdmpm.spatial_knots(ident._default_init(proc.centres, proc.bin_width, proc.p), proc.bin_width, proc.p)
    als = ident._alternate_core(win, c0, 20, 5, 1e-6, "kernel")
    spacing = float(np.median(np.diff(proc.centres)))
    times: dict = {"rust": [], "numpy": []}
    est = {}
    with threadpoolctl.threadpool_limits(1):  # as the monitor's windows run (docs/speed.md)
        _time(times, est, repeats, yn, un, win, bins, proc, als, spacing)
    rust, ref = (1e3 * float(np.median(times[k])) for k in ("rust", "numpy"))
    print(f"mapping estimate: core {rust:.2f} ms, NumPy {ref:.2f} ms (one BLAS thread), {ref / rust:.1f}x; delta0 "
          f"{est['rust'].delta0:.6f} / {est['numpy'].delta0:.6f} bin (load average {os.getloadavg()[0]:.1f})")


def _time(times, est, repeats, yn, un, win, bins, proc, als, spacing) -> None:
    from cdmpm.alignment import AlignmentProblem, estimate_alignment

    for _ in range(repeats):
        for backend in times:
            t = time.perf_counter()
            prob = AlignmentProblem(yn, un, als["a"], als["b"], proc.delay, win.usable_times, bins, proc.centres,
                                    proc.p, als["P3"], backend=backend)
            est[backend] = estimate_alignment(prob, als["c"], s2=float(als["s2"]), max_shift=spacing,
                                              max_edge_shift=spacing)
            times[backend].append(time.perf_counter() - t)


if __name__ == "__main__":
    raise SystemExit(main())
