"""How a noise-only change moves a window's pole and spatial gain, by how the window is identified.

    python benches/noise_change_bias.py --seeds 20 21 22 23 24 25 26 27 28 [--machine grid]

The 466-bin, 91-zone machine of benches/unseen_geometry.py (``--machine wide-zone``: its 600-bin, 60-zone one;
``--machine grid``: the grid's reference condition;
``--machine uniform``: 91 zones of exactly 5 bins, 455 bins of 15.6 mm, the same response in mm),
its ``noise_change`` case: Example 2's noise filter swapped for the low-pass one at scan 5000 over 300 scans, no
process change. Every 200 scans a 400-scan window is identified in four ways:

- ``monitor``: the monitor's default (:class:`cdmpm.WindowIdentifier`: the training period's operating point,
  recentring, priors tuned per window, no pole jackknife); ``monitor, plain LS`` and ``monitor, held priors``: the
  same with ``priors="none"`` and ``priors="training"``;
- ``window means``: :func:`cdmpm.identify`'s default (each window's own means removed, the pole jackknifed);
- ``plain LS``: the same without the priors (``regularization="none"``);
- ``nb = 100``: the same with twice the temporal FIR.

Printed per seed and way: the mean pole ``f`` and gain ``g_near`` (:func:`cdmpm.features.spatial_summary` at the
radius a fitted monitor reads, :func:`cdmpm.features.response_radius` of the true response) over the
training windows (ends up to 4000) and the settled ones (starting from 5300), and the gain's shift in training
standard deviations; the truth is printed first.
"""

from __future__ import annotations

import argparse
import dataclasses
import types

import numpy as np
from cdmpm import CDProcess, WindowIdentifier, identify, scenarios, uniform_centres
from cdmpm.features import Nominal, response_radius, spatial_summary
from unseen_geometry import scenario  # the same machine (benches/ is on the path)

WAYS = ("monitor", "monitor, plain LS", "monitor, held priors", "window means", "plain LS", "nb = 100")


def nominal_of(proc) -> Nominal:
    """The nominal model with the spatial radius a fitted monitor reads by default (the true response's)."""
    radius = response_radius([proc.spatial.as_array()], proc.bin_width, proc.p)
    return Nominal(np.asarray(proc.centres), proc.bin_width, proc.delay, proc.p, radius)


def fits(sim, proc, way: str):
    nominal = nominal_of(proc)
    kw = dict(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, p=proc.p)
    priors = {"monitor, plain LS": "none", "monitor, held priors": "training"}.get(way, "window")
    ident = WindowIdentifier(p=proc.p, priors=priors).fit(sim.y[:4000], sim.u[:4000], nominal, window=400, step=100)
    for end in range(400, sim.y.shape[0] + 1, 200):
        y, u = sim.y[end - 400:end], sim.u[end - 400:end]
        if way.startswith("monitor"):
            res = ident.identify(y, u, nominal)
        elif way == "window means":
            res = identify(y, u, **kw)
        elif way == "plain LS":
            res = identify(y, u, regularization="none", **kw)
        else:
            res = identify(y, u, nb=100, **kw)
        yield end, res.f, float(np.exp(spatial_summary(res, nominal.local_radius)[0]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(20, 29)))
    ap.add_argument("--machine", choices=("91-zone", "wide-zone", "uniform", "grid"), default="91-zone")
    args = ap.parse_args(argv)
    if args.machine == "grid":
        scen = scenarios.condition_grid()["reference"]["noise_change"]
    else:
        scen = scenario("noise_change", "wide-zone" if args.machine == "wide-zone" else "91-zone")
    if args.machine == "uniform":
        p = scen.process
        scen = dataclasses.replace(scen, process=CDProcess(
            n_bins=455, centres=uniform_centres(91, 5), bin_width=15.6, spatial=p.spatial, pole=p.pole, delay=p.delay,
            p=p.p, noise=p.noise))
    proc = scen.process
    radius = nominal_of(proc).local_radius
    g_true = np.exp(spatial_summary(types.SimpleNamespace(c=proc.knots), radius)[0])
    print(f"truth: f {proc.pole:.4f}, g_near {g_true:.3f} (radius {radius:g} bins)")
    print("seed  way            f train  f after   g train  g after  shift (training sds)")
    shifts = {w: [] for w in WAYS}
    for seed in args.seeds:
        sim = scen.run(seed)
        for way in WAYS:
            end, f, g = (np.array(v) for v in zip(*fits(sim, proc, way)))
            train, after = end <= 4000, end - 400 >= 5300
            lg = np.log(g)
            shift = (lg[after].mean() - lg[train].mean()) / lg[train].std(ddof=1)
            shifts[way].append(shift)
            print(f"{seed:4d}  {way:20s}  {f[train].mean():7.4f}  {f[after].mean():7.4f}   {g[train].mean():7.3f}  "
                  f"{g[after].mean():7.3f}  {shift:+6.2f}", flush=True)
    for way in WAYS:
        print(f"median shift, {way:20s} {np.median(shifts[way]):+.2f} sds (from {min(shifts[way]):+.2f} to "
              f"{max(shifts[way]):+.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
