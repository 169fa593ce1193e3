"""Markdown tables of the condition grid for docs/monitoring.md, from the cached runs (see benches/study_grid.py).

    python benches/grid_tables.py [--cache .cache/grid] [--n-seeds 20] [--identify-option recentre=False]

(``--identify-option``: the identification settings the cache was made with, as ``cdmpm study`` takes them; a
cache made before ``recentre`` existed needs ``recentre=False``.)

Scores the cached grid with each monitor variant compared in docs/monitoring.md and prints: the worst condition
and grid mean per acceptance measure for every variant, the default's detection and delay per case, and the
realised false-alarm rates for several targets. Needs the identified grid in the cache (``cdmpm study --grid``).
"""

from __future__ import annotations

import argparse
import ast

import numpy as np
from cdmpm import grid

FIRST_ROUND_FEATURES = dict(features__temporal__kind="combined", features__spatial__kind="nonparametric",
                            features__noise__n_lags=30)
VARIANTS = {
    "first round (uncalibrated SVM, knots and IR features)": dict(
        detector__kind="svm", detector__false_alarm_rate=None, **FIRST_ROUND_FEATURES),
    "calibrated SVM, first-round features": dict(detector__kind="svm", **FIRST_ROUND_FEATURES),
    "calibrated Gaussian, first-round features": dict(FIRST_ROUND_FEATURES),
    "calibrated SVM, summary features": dict(detector__kind="svm"),
    "default (calibrated Gaussian, summary features)": {},
    "default with 0.2's temporal features (the nonparametric lag ratio)": dict(features__temporal__kind="lag_ratio"),
    "default, features averaged over 3 windows": dict(votes__n_average=3),
    "0.3's spatial part and hold-off (no covariates, 6 windows, raised alarms held)": dict(
        features__spatial__given_temporal=False, votes__noise_holdoff=6, votes__holdoff_raised=True,
        votes__holdoff_started=True, local_radius="zones"),
    "0.4's hold-off (a part one vote short held)": dict(votes__holdoff_started=True, local_radius="zones",
                                                         detector__covariate_taper=(2.5, 3.5)),
    "0.5's spatial radius (twice the actuator spacing)": dict(local_radius="zones",
                                                               detector__covariate_taper=(2.5, 3.5)),
    "0.6's covariate taper (2.5-3.5 training spreads)": dict(detector__covariate_taper=(2.5, 3.5)),
    "default, the calibration leaving one window out": dict(detector__n_folds=None),
    "default, the temporal part given the spatial summary too": dict(features__temporal__given_spatial=True),
}
PROCESS = ("gain_x1.5", "width_x1.5", "time_constant_x2", "delay_plus_1", "noise_and_width")


def measures(table) -> dict:
    def pick(key, cases):
        return {k: m[key] for k, m in table.items() if k[1] in cases and key in m}

    out = {}
    for name, key, cases, worst in (
            ("false process alarms", "false_process", None, max), ("false noise alarms", "false_noise", None, max),
            ("process alarms after noise-only", "wrong_part", ("noise_change",), max),
            ("wrong-part alarms after process change", "wrong_part", PROCESS, max),
            ("detection of the changed part", "detected", PROCESS + ("noise_change",), min)):
        vals = pick(key, cases or {k[1] for k in table})
        (cond, case), v = worst(vals.items(), key=lambda kv: kv[1])
        out[name] = (float(np.mean(list(vals.values()))), v, f"{cond}, {case}")
    return out


def cache_arguments(description: str, argv=None) -> tuple:
    """``(args, identify_options)`` of the arguments every cached-grid script takes: ``--cache``, ``--n-seeds`` and
    ``--identify-option NAME=VALUE`` (repeatable; the settings the cache was identified with)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--cache", default=".cache/grid")
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--identify-option", action="append", default=[], metavar="NAME=VALUE")
    args = ap.parse_args(argv)
    options = {name: ast.literal_eval(value) for name, _, value in (t.partition("=") for t in args.identify_option)}
    return args, options


def main(argv=None) -> int:
    args, identify_options = cache_arguments(__doc__.splitlines()[0], argv)
    seeds = range(args.n_seeds)

    def table(options):
        return grid.summarise(grid.run_grid(None, None, seeds, cache_dir=args.cache, options=options,
                                            identify_options=identify_options or None, identify=False))

    tables = {name: table(opts) for name, opts in VARIANTS.items()}
    names = list(measures(next(iter(tables.values()))))
    print("| variant | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(names))
    for variant, t in tables.items():
        m = measures(t)
        print(f"| {variant} | " + " | ".join(f"{m[n][0]:.3f} (worst {m[n][1]:.3f})" for n in names) + " |")
    print()
    default = tables["default (calibrated Gaussian, summary features)"]
    print("| case | detected, grid mean | worst condition (mean over seeds) | worst seed-case | median delay after "
          "settling (samples) |")
    print("| --- | --- | --- | --- | --- |")
    for case in ("noise_change",) + PROCESS:
        rows = {k[0]: m for k, m in default.items() if k[1] == case}
        det = {c: m["detected"] for c, m in rows.items()}
        wc = min(det, key=det.get)
        delays = [m["delay_median"] for m in rows.values()]
        print(f"| {case} | {np.mean(list(det.values())):.3f} | {det[wc]:.3f} ({wc}) | "
              f"{min(m['detected_min'] for m in rows.values()):.3f} | {np.median(delays):.0f} |")
    print()
    print("| false_alarm_rate | false process alarms, mean (worst) | false noise alarms, mean (worst) | "
          "detection, mean |")
    print("| --- | --- | --- | --- |")
    for rate in (0.003, 0.01, 0.03, 0.1):
        m = measures(table({"detector__false_alarm_rate": rate}))
        fp, fn, det = m["false process alarms"], m["false noise alarms"], m["detection of the changed part"]
        print(f"| {rate} | {fp[0]:.3f} ({fp[1]:.3f}) | {fn[0]:.3f} ({fn[1]:.3f}) | {det[0]:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
