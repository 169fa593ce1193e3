"""The alignment part on the condition grid: detection, wrong-part alarms and the mapping estimates over seeds.

    python benches/study_alignment.py --conditions reference --cases no_change shift_1 width_x1.5 gain_x1.5 \
        --n-seeds 20 --jobs 2 --cache .cache/grid_alignment

Stage 1 (cached, seconds per run): :func:`cdmpm.grid.identify_case` with ``WindowIdentifier(alignment=True,
shape_at_mapping=False)``, so every window keeps both the knots of the nominal mapping and those fitted with the
estimated one. Stage 2 scores each run twice with the alignment part added: the shape part reading the nominal
knots (``shape=nominal``) and reading the knots at the estimated mapping (``shape=mapping``, the identifier's
default ``shape_at_mapping=True``). Per case it prints the mean over seeds of the alarm rates of every part before
the change and once it has settled, the worst seed, the median over seeds of the settled windows' median mapping
estimates, and the median delay of the first alignment alarm after the change has settled.
"""

from __future__ import annotations

import argparse
import ast
import copy

import numpy as np
from cdmpm import PartDetector, grid, scenarios
from cdmpm.alignment import AlignmentFeatures

IDENTIFY = {"alignment": True, "shape_at_mapping": False}


def _shape_at_mapping(record: dict) -> dict:
    out = copy.copy(record)
    for key in ("train_rows", "score_rows"):
        out[key] = [{**r, "estimate": r["estimate"].shape_at_mapping()} for r in record[key]]
    return out


def _settled_estimates(scen, record) -> np.ndarray:
    """``(delta0, delta1)`` of the windows that start after the change has settled."""
    settled = max((ev.end for ev in scen.truth), default=None)
    ends = np.asarray(record["score_end"])
    keep = ends - 400 >= settled if settled is not None else ends > 0
    est = np.array([r["estimate"].alignment for r, k in zip(record["score_rows"], keep) if k])
    return est.reshape(-1, 2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", nargs="+", default=["reference"])
    ap.add_argument("--cases", nargs="+", default=["no_change", "shift_1", "width_x1.5", "gain_x1.5"])
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--cache", default=".cache/grid_alignment")
    ap.add_argument("--cached-only", action="store_true")
    ap.add_argument("--kinds", nargs="+", default=["mapping"], help="AlignmentFeatures kinds to score")
    ap.add_argument("--shapes", nargs="+", default=["nominal", "mapping"], help="knots the shape part reads")
    ap.add_argument("--alignment-window", type=int, default=None,
                    help="WindowIdentifier(alignment_window=): scans the mapping estimate reads (one cache per value)")
    ap.add_argument("--scale-window", nargs="*", default=[], metavar="PART",
                    help="parts whose detector is PartDetector(scale='window') (each window's standard errors)")
    ap.add_argument("--noise-prior", action="store_true",
                    help="identify with the noise model's prior, as up to 0.6 (and read caches made so)")
    ap.add_argument("--option", action="append", default=[], help="a detection option, name=value (as "
                    "MismatchMonitor.set_params takes it, e.g. votes__n_average=2)")
    args = ap.parse_args(argv)
    seeds = range(args.n_seeds)
    identify = dict(IDENTIFY)
    if args.alignment_window is not None:
        identify["alignment_window"] = args.alignment_window
    if args.noise_prior:
        identify["noise_prior"] = True
    if not args.cached_only:
        grid.run_grid(args.conditions, args.cases, seeds, cache_dir=args.cache, jobs=args.jobs,
                      identify_options=identify, progress=True, identify=True)
    table = scenarios.condition_grid()
    extra = {}
    for text in args.option:
        name, _, value = text.partition("=")
        extra[name] = ast.literal_eval(value)
    for cond, kind, shape in ((c, k, s) for c in args.conditions for k in args.kinds for s in args.shapes):
        options = {"features": {"alignment": AlignmentFeatures(kind=kind)}, **extra}
        if args.scale_window:
            options["detector"] = {part: PartDetector(scale="window") for part in args.scale_window}
        print(f"\n{cond}, kind={kind}, shape={shape}: mean over seeds (worst seed) of the alarm rates, "
              "pre-change / settled")
        print(f"{'case':16s} {'seeds':>5s} " + " ".join(f"{p + ' pre/post':>22s}" for p in
                                                      ("alignment", "spatial", "temporal", "noise"))
              + f" {'delta0 med':>10s} {'delta1 med':>10s} {'delay':>6s}")
        for case in args.cases:
            scen = table[cond][case]
            rows, est = [], []
            for s in seeds:
                path = grid.cache_path(args.cache, cond, case, s)
                if not path.exists():
                    continue
                rec = grid.load_record(path, identify_options=identify)
                if shape == "mapping" and args.alignment_window is None:
                    # (with a longer span the identifier hands the shape part the nominal knots)
                    rec = _shape_at_mapping(rec)
                rows.append(grid.score_case(cond, case, rec, options=options))
                e = _settled_estimates(scen, rec)
                est.append(np.nanmedian(e, axis=0) if len(e) else np.full(2, np.nan))
            if not rows:
                continue
            cells = []
            for p in ("alignment", "spatial", "temporal", "noise"):
                pre = np.array([r["parts"][p]["alarm_pre"] for r in rows])
                post = np.array([r["parts"][p]["alarm_post"] for r in rows])
                worst_post = post.min() if rows[0]["parts"][p]["changed"] else post.max()
                cells.append(f"{pre.mean():5.3f}({pre.max():4.2f})/{post.mean():5.3f}({worst_post:4.2f})")
            delays = [r["parts"]["alignment"]["delay"] for r in rows]
            ramp = max((ev.end - ev.start for ev in scen.truth), default=0)
            d = [x - ramp for x in delays if x is not None]
            e = np.array(est)
            print(f"{case:16s} {len(rows):5d} " + " ".join(f"{c:>22s}" for c in cells)
                  + f" {np.nanmedian(e[:, 0]):10.3f} {np.nanmedian(e[:, 1]):10.4f} "
                  + (f"{np.median(d):6.0f}" if d else f"{'-':>6s}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
