"""Does a final prediction-error refinement of (theta_S, f) improve the closed-loop estimates? (uncertainty issue)

    python benches/pem_refinement.py [--seeds 40]

For each seed of Example 1 under the Table 2 MPC (600 samples, the last 400 identified): identify as usual,
then, with the identified noise model ``A`` held fixed, minimise the pooled one-step prediction error of
``A y = (1 - f) / (1 - f q^-1) A G(theta_S) u(t - d)`` over ``(theta_S, f)`` from the ALS estimate (the core's
``temporal_profile`` gives the sum of squares for any knots and pole). Prints the median knot error (of the
nonparametric knots ``c``, of step 7's fitted response, and of the refined one) and ``|f - f0|``, with the window
means removed (the default) and with the true operating point.
"""

from __future__ import annotations

import argparse
import sys

import cdmpm
import numpy as np
from cdmpm import CDProcess, SpatialParams, identify, spatial_knots
from scipy import optimize

ident = sys.modules["cdmpm.identify"]


def refine(res, y, u, proc, detrend):
    yy, uu, bins, scans, ys, us = ident._prepare(y, u, proc.centres, None, detrend, scale=True)
    win = ident._make_window("rust", yy, uu, proc.centres, proc.p, proc.delay, res.a.size,
                             res.b.size - 1, bins, scans)
    g = ys / us
    p = res.c.size

    def sse(x):
        f = 1.0 / (1.0 + np.exp(-x[4]))
        try:
            th = SpatialParams(x[0], np.exp(x[1]), x[2], np.exp(x[3]))
        except cdmpm.ParameterError:
            return np.inf
        c = spatial_knots(th, proc.bin_width, p) / g
        P, Q, syt = win.temporal_profile(res.a, c, np.array([f]))
        return float(syt - 2 * (1 - f) * P[0] + (1 - f) ** 2 * Q[0])

    s = res.spatial
    x0 = np.array([s.gain, np.log(s.width), s.divergence, np.log(max(s.attenuation, 1e-3)),
                   np.log(res.f / (1 - res.f))])
    r = optimize.minimize(sse, x0, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000})
    x = r.x
    th = SpatialParams(x[0], np.exp(x[1]), x[2], np.exp(x[3]))
    return th, 1.0 / (1.0 + np.exp(-x[4]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40)
    args = ap.parse_args(argv)
    proc = CDProcess.paper_example()
    truth = proc.knots
    for name, detrend in (("window means removed", True), ("true operating point", False)):
        rows = []
        for seed in range(args.seeds):
            sim = cdmpm.simulate(proc, 400, warmup=200, seed=seed)
            res = identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay,
                           detrend=detrend)
            th, f = refine(res, sim.y, sim.u, proc, detrend)
            c_pem = spatial_knots(th, proc.bin_width, res.c.size)
            c_fit = spatial_knots(res.spatial, proc.bin_width, res.c.size)  # step 7's response at the knots
            err = lambda c: np.linalg.norm(c - truth) / np.linalg.norm(truth)  # noqa: E731
            rows.append((err(res.c), err(c_fit), abs(res.f - proc.pole), err(c_pem), abs(f - proc.pole)))
        m = np.median(np.array(rows), axis=0)
        print(f"{name}: ALS knots {m[0]:.3f} (theta_S fit {m[1]:.3f}), |f - f0| {m[2]:.4f};  "
              f"refined knots {m[3]:.3f}, |f - f0| {m[4]:.4f}  ({args.seeds} seeds)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
