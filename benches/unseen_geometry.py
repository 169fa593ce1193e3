"""The monitor on a geometry the condition grid does not hold: a real machine's non-integer mapping.

    python benches/unseen_geometry.py --n-seeds 10 --jobs 2 [--first-seed 20] [--cases no_change gain_x1.5] \
        [--cache .cache/unseen_geometry] [--local-radius 5 6 7] [--machine wide-zone] [--priors none] \
        [--noise-prior] [--zero-mean-knots] [--covariate-taper 2 3] [--rho 0] [--share-prefilter refit]

466 bins of 15 mm, 91 zones of 78 mm, the sheet 1.5 % narrower at the scanner (benches/alignment_real_machine.py's
plant: Example 1's gain, divergence, attenuation and pole with a 180 mm width), the reference condition's noise
(rho = 0.3), the Table 2 MPC, the scenario matrix's changes from scan 5000, training on 0-4000. Each run is
identified once (and kept in the cache folder, as the grid's runs are: :func:`cdmpm.grid.identify_run`) and
scored by each monitor variant below (the detection stage only, as `cdmpm study --grid --cached-only` does), so
the variants see the same windows. Prints, per case and variant, the mean over seeds of
the false process alarms before the change, the changed part's alarm rate in the settled windows (lowest seed),
and the alarms on process parts that did not change, and the median over seeds of the settled windows' shift of
``[log g_near, log g_far]`` in training spreads (:func:`gain_shift`). ``--machine wide-zone``: a second geometry,
600 bins of 10 mm and 60 zones of 100 mm with a 200 mm response (:func:`wide_zones`).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import multiprocessing as mp
import pathlib

import cdmpm
import numpy as np
from alignment_real_machine import process  # the same machine (benches/ is on the path)
from cdmpm import PartDetector, SpatialFeatures, VoteRule, grid, scenarios
from cdmpm.scenarios import Scenario
from cdmpm.study import evaluate

#: 0.6's detectors: the covariates tapered over 2.5-3.5 training spreads (0.7: 2-3), the training scale (0.9: pooled).
TAPER_06 = {"detector": PartDetector(covariate_taper=(2.5, 3.5), scale="training")}
CASES = ("no_change", "noise_change", "gain_x1.5", "width_x1.5", "time_constant_x2", "delay_plus_1")
VARIANTS = {
    "default": {},
    "0.9 (spatial part on the training scale)": {"detector": {"spatial": PartDetector(scale="training")}},
    "0.8 (the training scale)": {"detector": PartDetector(scale="training")},
    "0.6's covariate taper (2.5-3.5)": TAPER_06,
    "0.5 (radius of twice the spacing)": {"local_radius": "zones", **TAPER_06},
    "0.4 (a part one vote short held)": {"votes": VoteRule(holdoff_started=True), "local_radius": "zones",
                                         **TAPER_06},
    "leave one window out": {"detector": PartDetector(n_folds=None)},
    "0.3 (no covariates, hold-off 6)": {"features": {"spatial": SpatialFeatures(given_temporal=False)},
                                        "votes": VoteRule(noise_holdoff=6, holdoff_raised=True,
                                                          holdoff_started=True),
                                        "local_radius": "zones"},
}


def wide_zones() -> cdmpm.CDProcess:
    """600 bins of 10 mm, 60 zones of 100 mm with 1 % shrinkage, a 200 mm response: 10 bins per zone and a
    response of half maximum at about 6 bins, where twice the spacing (20 bins) reaches past its first zero."""
    base = cdmpm.CDProcess.paper_example()
    s = base.spatial
    return cdmpm.CDProcess(n_bins=600, centres=cdmpm.zone_centres(60, 100.0, 10.0, shrinkage=0.01), bin_width=10.0,
                           spatial=cdmpm.SpatialParams(s.gain, 200.0, s.divergence, s.attenuation), pole=base.pole,
                           delay=2, p=30, noise=scenarios.scenario_matrix()["no_change"].noise)


MACHINES = {"91-zone": (process, "a 466-bin, 91-zone machine"), "wide-zone": (wide_zones, "a 600-bin, 60-zone machine")}


def scenario(case: str, machine: str = "91-zone", rho: float | None = None) -> Scenario:
    """The scenario matrix's ``case`` on ``machine``; ``rho``: the spatial correlation of the noise before and
    after a noise change (default the matrix's, 0.3)."""
    matrix = scenarios.scenario_matrix()[case]
    make, text = MACHINES[machine]
    proc, changes = make(), matrix.changes
    if rho is not None:
        proc = dataclasses.replace(proc, noise=dataclasses.replace(proc.noise, rho=rho))
        changes = tuple(dataclasses.replace(c, value=dataclasses.replace(c.value, rho=rho))
                        if c.parameter == "noise" else c for c in changes)
    return Scenario(name=case, description=f"{matrix.description} on {text}", process=proc,
                    n_samples=matrix.n_samples, warmup=matrix.warmup, controller=matrix.controller,
                    changes=changes, training=matrix.training)


def one(job: tuple) -> list:
    """Every case of one seed: identified (the cache's windows, or identified now: ``no_change`` first, whose
    windows before the change the other cases reuse), then scored by each variant."""
    seed, cases, cache, variants, machine, opts, rho = job
    path = lambda c: pathlib.Path(cache) / c / f"seed{seed:03d}.npz"  # noqa: E731
    base = grid.identify_run(scenario("no_change", machine, rho), seed, path("no_change"), n_jobs=1,
                             identify_options=opts)
    out = []
    for case in cases:
        scen = scenario(case, machine, rho)
        rec = base if case == "no_change" else grid.identify_run(scen, seed, path(case), reuse=base, n_jobs=1,
                                                                 identify_options=opts)
        for name, options in variants.items():
            mon, rep = grid.replay_run(scen, rec, options=copy.deepcopy(options))
            out.append({**evaluate(scen, rep), "variant": name, "seed": seed,
                        "gain_shift": gain_shift(mon, rec, scen)})
    return out


def gain_shift(mon, rec, scen) -> np.ndarray:
    """The mean of ``[log g_near, log g_far]`` over the windows that start after the change has settled, less
    the training windows' mean, in training standard deviations (NaN without a change)."""
    if not scen.truth:
        return np.full(2, np.nan)
    nominal = mon._setup().nominal
    summary = SpatialFeatures(given_temporal=False)
    train = np.array([summary(r["estimate"], nominal) for r in rec["train_rows"]])
    settled = max(ev.end for ev in scen.truth) + int(mon.window)
    after = [summary(r["estimate"], nominal) for e, r in zip(rec["score_end"], rec["score_rows"]) if e >= settled]
    if not after:
        return np.full(2, np.nan)
    return (np.nanmean(after, axis=0) - np.nanmean(train, axis=0)) / np.nanstd(train, axis=0, ddof=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--machine", choices=list(MACHINES), default="91-zone")
    ap.add_argument("--cache", help="folder of the identified runs (default .cache/unseen_geometry, with the machine "
                                    "appended for another than the 91-zone one)")
    ap.add_argument("--priors", choices=("window", "training", "none"), default="window",
                    help="WindowIdentifier(priors=) of the identification (another than the default gets its own "
                         "cache folder)")
    ap.add_argument("--rho", type=float, default=None,
                    help="the noise's spatial correlation before and after a noise change (default the matrix's "
                         "0.3; another gets its own cache folder)")
    ap.add_argument("--noise-prior", action="store_true",
                    help="WindowIdentifier(noise_prior=True), the identification up to 0.6 (its own cache folder)")
    ap.add_argument("--zero-mean-knots", action="store_true",
                    help="WindowIdentifier(shape_prior='none'), the knots' zero-mean prior of 0.7 and before (its own "
                         "cache folder; with --noise-prior, 0.6's identification)")
    ap.add_argument("--share-prefilter", choices=("refit", "arx"), default="refit",
                    help="WindowIdentifier(share_prefilter=) of the identification (default 'refit'; its cache "
                         "folder ends in _share-refit, and 'arx', 0.10's, reads the folders without the suffix)")
    ap.add_argument("--local-radius", type=float, nargs="+", default=[], metavar="BINS",
                    help="also score the default with each of these fixed spatial radii")
    ap.add_argument("--covariate-taper", type=float, nargs=2, action="append", default=[], metavar=("START", "END"),
                    help="also score the default with this PartDetector(covariate_taper=) (repeatable)")
    args = ap.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.n_seeds)
    variants = {**VARIANTS, **{f"radius {r:g} bins": {"local_radius": r} for r in args.local_radius},
                **{f"covariate taper {lo:g}-{hi:g}": {"detector": PartDetector(covariate_taper=(lo, hi))}
                   for lo, hi in args.covariate_taper}}
    cache = args.cache or (".cache/unseen_geometry" + ("" if args.machine == "91-zone" else f"_{args.machine}")
                           + ("" if args.priors == "window" else f"_priors-{args.priors}")
                           + ("_noise-prior" if args.noise_prior else "")
                           + ("_zero-mean" if args.zero_mean_knots else "")
                           + ("" if args.rho is None else f"_rho-{args.rho:g}")
                           + ("" if args.share_prefilter == "arx" else f"_share-{args.share_prefilter}"))
    opts = {**({} if args.priors == "window" else {"priors": args.priors}),
            **({"noise_prior": True} if args.noise_prior else {}),
            **({"shape_prior": "none"} if args.zero_mean_knots else {}),
            "share_prefilter": args.share_prefilter}
    jobs = [(s, args.cases, cache, variants, args.machine, opts, args.rho) for s in seeds]
    with mp.get_context("forkserver").Pool(args.jobs) as pool:
        res = [r for rs in pool.map(one, jobs, chunksize=1) for r in rs]
    print("case             variant                            false proc   detected (lowest)   wrong part"
          "   gain shift: near, far")
    for case in args.cases:
        for name in variants:
            rs = [r for r in res if r["scenario"] == case and r["variant"] == name]
            process_parts = [p for p in rs[0]["parts"] if p != "noise"]
            false = np.mean([max(r["parts"][p]["alarm_pre"] for p in process_parts) for r in rs])
            changed = [p for p, d in rs[0]["parts"].items() if d["changed"]]
            line = f"{case:16s} {name:34s} {false:10.3f}"
            if changed:
                det = [min(r["parts"][p]["alarm_post"] for p in changed) for r in rs]
                wrong = [max([r["parts"][p]["alarm_post"] for p in process_parts if p not in changed] or [0.0])
                         for r in rs]
                line += f"   {np.mean(det):8.3f} ({np.min(det):.2f})   {np.mean(wrong):10.3f}"
                near, far = np.nanmedian([r["gain_shift"] for r in rs], axis=0)
                line += f"   {near:+6.2f} {far:+6.2f}"
            print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
