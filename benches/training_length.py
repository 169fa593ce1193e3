"""The monitor trained on 8000 scans instead of the grid's 4000 (docs/monitoring.md, docs/alignment.md).

    python benches/training_length.py --change gain --n-seeds 20 --jobs 2
    python benches/training_length.py --change shift --n-seeds 20 --jobs 2

The grid's reference condition (Example 2's plant, rho = 0.3, Table 2 MPC) run for 12,000 scans, the monitor
trained on the first 8000, a change from 9000 ramped over 300 scans, and the same seeds without it.

- ``--change gain``: gain x1.5, the monitor's defaults;
- ``--change shift``: a 1-bin shift, the monitor with the alignment part, scored twice:
  ``WindowIdentifier(alignment_window=None)`` and ``=800``.

Prints, over the windows before the change and those that start after it has settled, each part's alarm rate
(mean over seeds, lowest and highest seed), the process alarms (spatial or temporal), and the alarm calibration's
``n_effective`` of the part that should find the change.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp

import numpy as np
from cdmpm import MismatchMonitor, PlantChange, WindowIdentifier, scenarios
from cdmpm.alignment import AlignmentFeatures

TRAIN, START, RAMP, N_SCANS = 8000, 9000, 300, 12000
CHANGES = {"gain": (PlantChange("gain", START, factor=1.5, ramp=RAMP),),
           "shift": (PlantChange("delta0", START, value=1.0, ramp=RAMP),)}
#: Per change: the part that should find it, and the monitors to score (label -> MismatchMonitor options).
SETUPS = {
    "gain": ("spatial", {"default": {}}),
    "shift": ("alignment", {f"span={span}": {"identifier": WindowIdentifier(alignment_window=span),
                                             "features": {"alignment": AlignmentFeatures()}}
                            for span in (None, 800)}),
}


def one(job: tuple) -> dict:
    change, changed, seed = job
    base = scenarios.condition_grid()["reference"]["no_change"]
    scen = dataclasses.replace(base, n_samples=N_SCANS, changes=CHANGES[change] if changed else (),
                               training=(0, TRAIN))
    sim = scen.run(seed)
    proc = scen.process
    target, monitors = SETUPS[change]
    out = {}
    for label, options in monitors.items():
        mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, n_jobs=1,
                              **options)
        mon.fit(sim.y[:TRAIN], sim.u[:TRAIN])
        rep = mon.score(sim.y[TRAIN:], sim.u[TRAIN:], t0=TRAIN)
        pre, post = rep.end <= START, rep.end - mon.window >= START + RAMP
        alarms = {**rep.alarm, "process": rep.alarm["spatial"] | rep.alarm["temporal"]}
        out[label] = {name: (float(a[pre].mean()), float(a[post].mean())) for name, a in alarms.items()}
        out[label]["n_effective"] = mon.calibration_[target].n_effective
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--change", choices=list(CHANGES), default="gain")
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    jobs = [(args.change, changed, s) for changed in (False, True) for s in range(args.n_seeds)]
    with mp.get_context("forkserver").Pool(args.jobs) as pool:
        res = pool.map(one, jobs, chunksize=1)
    target, monitors = SETUPS[args.change]
    for changed in (False, True):
        rs = [r for (_, c, _), r in zip(jobs, res) if c == changed]
        for label in monitors:
            n_eff = np.median([r[label]["n_effective"] for r in rs])
            print(f"{'changed' if changed else 'no change'}, {label}: alarm rate before / settled "
                  f"(lowest, highest seed); {target} n_effective {n_eff:.1f}")
            for name in rs[0][label]:
                if name == "n_effective":
                    continue
                pre, post = (np.array([r[label][name][k] for r in rs]) for k in range(2))
                print(f"  {name:10s} {pre.mean():.3f} / {post.mean():.3f}  ({post.min():.2f}, {post.max():.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
