"""Cost of the mapping estimate per window: ``identify`` with and without ``alignment=True`` on Example 1.

    python benches/bench_alignment.py [--repeats 20]

One closed-loop window (m = 222, n = 74, N = 400, Table 2 MPC, shift 1 bin); the median wall time of each
path over the repeats, and their difference (the alignment's own cost), with the machine's load average (the
development machine is shared: read the numbers with it).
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
