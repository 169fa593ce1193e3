"""The arithmetic floor of a window's identification on this machine: multiply-adds counted, then timed.

    python benches/window_floor.py [--repeats 21]

For the paper-size window (222 bins, 74 actuators, 400 scans, na = 20, nb = 50, p = 30) and 2000 x 300, prints:

- the multiply-adds of one step 1 and one step 3 of the alternating loop, counted stage by stage from the
  window's sparse basis (the products the core forms: ``G^T y``, ``G^T G u``, the lagged sums, the filtered
  input, the knots' normal equations), and of the loop's K = 5 iterations;
- the median time of the core's ``Window.step1`` and ``Window.step3`` and the rate they reach;
- this machine's rate for dense work on one core (NumPy's matrix product of two 1000 x 1000 matrices on one BLAS
  thread, the best the core's kernels could hope for) and the time K = 5 iterations need at that rate, beside
  the issue's per-window goals (docs/speed.md, "The floor").

The counts are of the algorithm as built (the lagged products formed once per lag with edge corrections, the
basis's pairs only); they leave out the tuning, the temporal fit and everything after the loop, so the floor is a
lower bound on a whole window.
"""

from __future__ import annotations

import argparse

import cdmpm
import numpy as np
from bench_identify import median_time  # the same timing (benches/ is on the path)
from cdmpm import _core
from threadpoolctl import threadpool_limits

NA, NB, P, DELAY = 20, 50, 30, 2
K = 5


def multiply_adds(basis, n_bins: int, n_act: int, n_scans: int) -> tuple[dict, dict]:
    """Multiply-adds of one step 1 and one step 3, stage by stage (the core's ``Window.step1`` and ``step3``)."""
    nz = np.asarray(basis.dense(np.ones(P))) != 0  # (bins, actuators)
    per_bin = nz.sum(axis=1)
    shared = (nz.T.astype(np.int64) @ nz.astype(np.int64)) > 0  # actuators that share a bin: the band of G^T G
    T = n_scans - max(NA, DELAY + NB)
    nw = NB + 1
    step1 = {
        "G^T y": int(nz.sum()) * n_scans,
        "(G^T G) u": int(shared.sum()) * n_scans,
        "lagged sums of G^T y and u": n_act * T * (nw + NA) + 2 * NA * (nw - 1) * n_act,
        "lagged sums of u and G^T G u": n_act * T * nw + 2 * (nw - 1) ** 2 * n_act,
        "G^T G": int((per_bin ** 2).sum()),
    }
    step3 = {
        "B(q) u": n_act * T * nw,
        "A(q)'s adjoint on B(q) u": n_act * (T + NA) * (NA + 1),
        "banded sum z z'": int(np.triu(shared).sum()) * T,
        "right-hand side": int(per_bin.sum()) * (T + NA),
        "knots' normal matrix": 4 * int((per_bin ** 2).sum()),
    }
    return step1, step3


def dense_rate(repeats: int) -> float:
    """Multiply-adds per second of a 1000 x 1000 matrix product on one BLAS thread."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((1000, 1000)), rng.standard_normal((1000, 1000))
    with threadpool_limits(1):
        return 1e9 / median_time(lambda: a @ b, repeats)


def case(name: str, n_bins: int, centres: np.ndarray, n_scans: int, repeats: int, rate: float, goal_ms) -> None:
    rng = np.random.default_rng(1)
    n_act = centres.size
    y, u = rng.standard_normal((n_scans, n_bins)), rng.standard_normal((n_scans, n_act))
    basis = _core.Basis(n_bins, centres, P)
    win = _core.Window(y, u, basis, DELAY, NA, NB, np.ones(n_bins, bool), np.ones(n_scans, bool))
    c = np.exp(-np.arange(P) / 5.0)
    a, b = 0.01 * np.arange(NA), 1.0 / (1.0 + np.arange(NB + 1))
    s1, s3 = multiply_adds(basis, n_bins, n_act, n_scans)
    t1 = median_time(lambda: win.step1(c), repeats)
    t3 = median_time(lambda: win.step3(a, b), repeats)
    n1, n3 = sum(s1.values()), sum(s3.values())
    print(f"\n{name}: {n_bins} bins, {n_act} actuators, {n_scans} scans")
    for label, stages, n, t in (("step 1", s1, n1, t1), ("step 3", s3, n3, t3)):
        print(f"  {label}: {n:.3g} multiply-adds in {t * 1e3:.3f} ms, {n / t / 1e9:.2f} G/s "
              f"({n / t / rate:.0%} of the dense rate)")
        for k, v in stages.items():
            print(f"      {k:32s} {v:10.3g}")
    loop = K * (n1 + n3)
    print(f"  K = {K} iterations: {loop:.3g} multiply-adds; at the dense rate {loop / rate * 1e3:.2f} ms, as timed "
          f"{K * (t1 + t3) * 1e3:.2f} ms")
    for label, ms in goal_ms.items():
        print(f"  goal {label}: {ms:g} ms for the whole window needs {loop / (ms * 1e-3) / 1e9:.1f} G/s for the "
              f"loop alone ({loop / (ms * 1e-3) / rate:.1f} x the dense rate)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=21)
    args = ap.parse_args()
    rate = dense_rate(max(args.repeats // 4, 3))
    print(f"dense rate, one core (1000 x 1000 matrix product, one BLAS thread): {rate / 1e9:.2f} G multiply-adds/s")
    with threadpool_limits(1):
        case("paper window", 222, cdmpm.uniform_centres(74, 3), 400, args.repeats, rate,
             {"default path": 4, "priors fixed": 3})
        case("2000 x 300", 2000, cdmpm.uniform_centres(300, 7)[:300] * (2000 / 2100), 400,
             max(args.repeats // 3, 3), rate, {"default path": 40, "priors fixed": 30})


if __name__ == "__main__":
    main()
