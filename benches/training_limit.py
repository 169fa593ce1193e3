"""What a training period of n windows allows: the best invariant monitor on ideal Gaussian features.

An ideal part: its features are Gaussian windows that overlap as the monitor's do (window / step = 4, so windows
``l`` steps apart correlate by ``1 - l / 4``), with no drift, no outliers and no estimation bias, and a change
that moves their mean by ``shift`` standard deviations along one feature. The monitor knows this structure but
not the mean or the covariance, which it learns from the training windows (sample mean and covariance, Hotelling's
``T2``: the invariant test). Its threshold is the exact one for the per-window rate the vote needs (the monitor's
default 1 % alarm rate, 3 of 5 windows), found by simulating the null, which no estimate of it can improve.

Each simulated "seed" draws one training period and 24 settled windows after the change, and its detection is the
share of those windows with an alarm, as in the grid. The table gives the mean over seeds and how often a seed
falls below 80 %: the grid's acceptance asks for none in 20 seeds. A monitor that learns the normal spread from
the data cannot do better than this on average; the real one, whose features drift and are not Gaussian, does
worse.

    python benches/training_limit.py                        # n = 17 and 37 windows (2000 and 4000 scans)
    python benches/training_limit.py --n-windows 17 --dims 2 10 --shifts 4 6 8
"""

from __future__ import annotations

import argparse

import numpy as np
from cdmpm.detectors import window_rate

OVERLAP = 4  # window / step
SETTLED = 24  # settled windows after a change in the grid's runs (ends 5600-8000)


def windows(rng, reps: int, n: int, d: int) -> np.ndarray:
    """``reps`` sequences of ``n`` unit-variance windows, ``l`` apart correlated by ``1 - l / OVERLAP``."""
    blocks = rng.standard_normal((reps, n + OVERLAP - 1, d))
    return sum(blocks[:, i:i + n] for i in range(OVERLAP)) / np.sqrt(OVERLAP)


def statistic(train: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Hotelling's ``T2 / d`` of the windows ``new`` (reps, m, d) against each rep's training windows."""
    n = train.shape[1]
    mean = train.mean(axis=1, keepdims=True)
    dev = train - mean
    prec = np.linalg.inv(np.einsum("rni,rnj->rij", dev, dev) / (n - 1))
    e = new - mean
    return np.einsum("rmi,rij,rmj->rm", e, prec, e) / train.shape[2]


def seed_detection(rng, reps: int, n: int, d: int, shift: float, threshold: float, n_recent: int,
                   votes: int) -> np.ndarray:
    """Per simulated seed: the share of settled windows with an alarm (``votes`` of the last ``n_recent``)."""
    train = windows(rng, reps, n, d)
    after = windows(rng, reps, SETTLED + n_recent - 1, d)
    after[..., 0] += shift
    out = statistic(train, after) > threshold
    counts = np.stack([out[:, i:i + SETTLED] for i in range(n_recent)]).sum(axis=0)
    return np.mean(counts >= votes, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-windows", type=int, nargs="+", default=[17, 37])
    ap.add_argument("--dims", type=int, nargs="+", default=[2])
    ap.add_argument("--shifts", type=float, nargs="+", default=[3, 4, 4.8, 6, 8])
    ap.add_argument("--alarm-rate", type=float, default=0.01)
    ap.add_argument("--reps", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    n_recent, votes = 5, 3  # VoteRule's defaults: threshold 0.6 of 5 windows
    rate = window_rate(args.alarm_rate, n_recent=n_recent, votes=votes, window_fraction=1 / OVERLAP)
    rng = np.random.default_rng(args.seed)
    print(f"per-window rate {rate:.4f} for alarms in {args.alarm_rate:.3f} of normal windows ({votes} of {n_recent})")
    print(f"{'windows':>7s} {'dims':>4s} {'threshold':>9s} {'shift':>5s} {'detected':>8s} "
          f"{'seeds < 0.8':>11s} {'P(20 seeds all >= 0.8)':>22s}")
    for n in args.n_windows:
        for d in args.dims:
            null = statistic(windows(rng, args.reps, n, d), windows(rng, args.reps, 1, d))[:, 0]
            threshold = float(np.quantile(null, 1.0 - rate))
            for shift in args.shifts:
                det = seed_detection(rng, args.reps // 4, n, d, shift, threshold, n_recent, votes)
                low = float(np.mean(det < 0.8))
                print(f"{n:7d} {d:4d} {threshold:9.2f} {shift:5.1f} {det.mean():8.3f} {low:11.3f} "
                      f"{(1 - low) ** 20:22.3f}")


if __name__ == "__main__":
    main()
