"""Identification speed: the Rust core against the plain NumPy reference, in one run (SPEC section 7).

    python benches/bench_identify.py [--quick]

Prints, per problem size, the median wall time of ``cdmpm.identify`` on each backend and their ratio, for the
default path (priors tuned by marginal likelihood in the window, the window's means removed, so on closed-loop
data the pole jackknife runs) and for the monitor's path (priors fixed, the operating point given, no jackknife),
plus the cost per m*N to show how it scales, where a paper window's time goes stage by stage, and
``MismatchMonitor.score`` on 1 and 2 threads (``n_jobs``).
Data are closed-loop simulations (the CD-MPC on); the large case is open loop (the MPC at that size is the
simulator's business).
"""

from __future__ import annotations

import argparse
import statistics
import time

import cdmpm
import numpy as np


def median_time(fn, repeat: int) -> float:
    fn()  # warm-up: imports, caches, first-touch allocations
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def case(name, proc, data, *, repeat_rust, repeat_numpy, numpy=True):
    kw = dict(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, n_iter=5, tol=0.0)
    tuned = cdmpm.identify(data.y, data.u, **kw)
    # The monitor's path: priors held fixed and the training operating point removed, so no pole jackknife.
    point = (np.nanmean(data.y, axis=0), np.nanmean(data.u, axis=0))
    fixed = dict(kw, regularization=tuned.regularization, detrend=point)
    m, n = data.y.shape[1], data.u.shape[1]
    N = data.y.shape[0]
    print(f"\n{name}: m={m} bins, n={n} actuators, N={N} scans, na=20, nb=50, p={proc.p}, K=5")
    # The monitor's windows tune their priors without the noise model's (WindowIdentifier(noise_prior=False)).
    for label, args in (("tuned priors (default)", kw), ("tuned, no noise prior", dict(kw, noise_prior=False)),
                        ("fixed priors (monitor)", fixed)):
        rust = median_time(lambda args=args: cdmpm.identify(data.y, data.u, backend="rust", **args), repeat_rust)
        line = f"  {label:24s} rust {rust * 1e3:9.2f} ms   ({rust / (m * N) * 1e9:6.2f} ns per bin-scan)"
        if numpy:
            ref = median_time(lambda args=args: cdmpm.identify(data.y, data.u, backend="numpy", **args),
                              repeat_numpy)
            line += f"   numpy {ref * 1e3:9.1f} ms   ratio {ref / rust:7.1f}x"
        print(line)


# Stages of a window: (label, file, function, its caller); cProfile's cumulative time of those calls.
STAGES = (
    ("preparing the window (checks, scaling, the core's Window)", "identify.py", "_window_for", "identify"),
    ("steps 1-3, the alternating loop and the priors' tuning (one core call)", "identify.py", "_alternate_core",
     "_fit_window"),
    ("step 5, the pole's fit, profile and first-lag sums (one core call)", "", "temporal_step", "_fit_window"),
    ("residuals and the input mapped to the bins", "identify.py", "_residuals_and_mapped_input", "identify"),
    ("posterior covariances", "identify.py", "_covariances", "identify"),
    ("the residuals' bin-lag products (rows' correlation)", "uncertainty.py", "lag_products", "identify"),
    ("the feedback test", "validation.py", "feedback_strength", "identify"),
    ("step 7, theta_S (8 starts)", "identify.py", "_fit_spatial", "identify"),
    ("step 7, the whitened refit", "identify.py", "_refit_spatial", "identify"),
    ("theta_S's covariance", "uncertainty.py", "spatial_covariance", "identify"),
)


def stages(proc, data, repeat: int) -> None:
    """Where a window's time goes on the monitor's path (priors tuned, the training operating point): the
    cumulative time of each stage's function under cProfile, per window, and the share of the whole call."""
    import cProfile
    import pstats

    kw = dict(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay,
              detrend=(np.nanmean(data.y, axis=0), np.nanmean(data.u, axis=0)))
    cdmpm.identify(data.y, data.u, **kw)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeat):
        cdmpm.identify(data.y, data.u, **kw)
    prof.disable()
    table = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}

    def cumulative(file: str, name: str, caller: str | None) -> float:
        """Cumulative time per window of ``name``'s calls from ``caller`` (None: every call)."""
        out = 0.0
        for k, v in table.items():
            if (k[2] == name and k[0].endswith(file)) or k[2].startswith(f"<method '{name}' "):  # (core method)
                out += v[3] if caller is None else sum(ct for c, (_, _, _, ct) in v[4].items() if c[2] == caller)
        return out / repeat
    total = cumulative("identify.py", "identify", None)
    print(f"\nper stage, paper window, monitor's path (cProfile, {repeat} windows): {total * 1e3:.2f} ms a window")
    shown = 0.0
    for label, file, name, caller in STAGES:
        t = cumulative(file, name, caller)
        shown += t
        print(f"  {label:72s} {t * 1e3:6.2f} ms  {t / total:6.1%}")
    print(f"  {'the rest (Python glue, the pole and gain arithmetic)':72s} {(total - shown) * 1e3:6.2f} ms  "
          f"{(total - shown) / total:6.1%}")
    # The first-lag share's refitted filter (the default, share_prefilter="refit": two AR fits and two first-lag
    # sums in the core) against the ARX fit's (0.10's): interleaved calls, one run.
    times: dict = {"arx": [], "refit": []}
    for _ in range(repeat):
        for name in times:
            t0 = time.perf_counter()
            cdmpm.identify(data.y, data.u, share_prefilter=name, **kw)
            times[name].append(time.perf_counter() - t0)
    arx, refit = (statistics.median(times[k]) for k in ("arx", "refit"))
    print(f"  share_prefilter='refit' (default): {refit * 1e3:.2f} ms a window against {arx * 1e3:.2f} ms with 'arx', "
          f"{(refit - arx) * 1e3:+.2f} ms ({refit / arx:.2f}x; {repeat} interleaved calls each, no profiler)")


def threads(quick: bool) -> None:
    """``MismatchMonitor.score`` of Example 2 on 1 and 2 threads (``n_jobs``): times, ratio, and whether the
    reports are the same bit for bit. The two are timed in turn, repeat after repeat, so that a slow spell of the
    machine falls on both; the ratio is that of the medians, with the range of the repeats' own ratios."""
    scen = cdmpm.scenarios.paper_example_2()
    sim = scen.run(0)
    a, b = scen.training
    end = b + (3000 if quick else sim.y.shape[0] - b)
    proc = scen.process
    mons = {n_jobs: cdmpm.MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay,
                                          n_jobs=n_jobs).fit(sim.y[a:b], sim.u[a:b]) for n_jobs in (1, 2)}
    times: dict = {1: [], 2: []}
    reports = {}
    for n_jobs in (1, 2):  # warm-up
        reports[n_jobs] = mons[n_jobs].score(sim.y[b:end], sim.u[b:end])
    for _ in range(2 if quick else 7):
        for n_jobs in (1, 2):
            t0 = time.perf_counter()
            mons[n_jobs].score(sim.y[b:end], sim.u[b:end])
            times[n_jobs].append(time.perf_counter() - t0)
    rep1, rep2 = reports[1], reports[2]
    same = list(rep1.verdict) == list(rep2.verdict) and all(
        np.array_equal(getattr(rep1, k), getattr(rep2, k), equal_nan=True)
        for k in ("end", "f", "gain", "width", "f_se", "output_variance")) and all(
        np.array_equal(rep1.p[q], rep2.p[q], equal_nan=True) for q in rep1.p)
    t1, t2 = statistics.median(times[1]), statistics.median(times[2])
    pairs = [x / y for x, y in zip(times[1], times[2])]
    print(f"\nMismatchMonitor.score, Example 2 ({len(rep1)} windows): 1 thread {t1:.2f} s, 2 threads {t2:.2f} s, "
          f"ratio {t1 / t2:.2f}x (repeats {min(pairs):.2f}-{max(pairs):.2f}x), same report bit for bit: {same}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    args = parser.parse_args()
    rr, rn = (5, 1) if args.quick else (21, 3)

    proc = cdmpm.CDProcess.paper_example()
    data = cdmpm.simulate(proc, 400, warmup=200, seed=1)
    case("paper size (Example 1, closed loop)", proc, data, repeat_rust=rr, repeat_numpy=rn)
    stages(proc, data, 10 if args.quick else 40)

    long = cdmpm.simulate(proc, 1600, warmup=200, seed=2)
    case("paper width, 4x the scans (linear in m*N?)", proc, long, repeat_rust=max(rr // 2, 3), repeat_numpy=1,
         numpy=not args.quick)

    centres = cdmpm.uniform_centres(300, 7)[:300] * (2000 / 2100)
    big = cdmpm.CDProcess(n_bins=2000, centres=centres, bin_width=5.0, spatial=cdmpm.SpatialParams(0.4, 60.0, 0.1, 1.5),
                          pole=0.9, delay=2, p=30, noise=proc.noise)
    big_data = cdmpm.simulate(big, 400, controller=None, input_std=0.3, seed=3)
    case("large array (open loop)", big, big_data, repeat_rust=max(rr // 3, 3), repeat_numpy=1)
    threads(args.quick)


if __name__ == "__main__":
    main()
