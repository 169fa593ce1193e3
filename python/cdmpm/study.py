"""Scenario study: the monitor on the SPEC section 5 scenario matrix over several seeds.

For each scenario and seed: simulate, train on the scenario's training interval, score the rest, and per model
part report the alarm rate before the change (windows ending at or before its start), after it has settled
(windows starting at or after its end), and the delay from the start of the change to the first alarm; plus the
fraction of windows with exactly the expected verdict before and after.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from . import scenarios as _scenarios
from .monitor import MismatchMonitor
from .report import PARTS

__all__ = ["evaluate", "run_study", "format_study"]


def evaluate(scenario, report) -> dict:
    """Alarm rates, delays and verdict accuracy of ``report`` against the scenario's ground truth."""
    truth = scenario.truth
    start = min((ev.start for ev in truth), default=None)
    settled = max((ev.end for ev in truth), default=None)
    end = report.end
    pre = end <= start if start is not None else np.ones(end.size, bool)
    post = (end - report.window >= settled) if settled is not None else np.zeros(end.size, bool)
    out = {"scenario": scenario.name, "windows_pre": int(pre.sum()), "windows_post": int(post.sum()), "parts": {}}
    expected_post = scenario.expected_verdict(settled, settled=True) if settled is not None else "normal"
    for part in report.parts:
        alarm = report.alarm[part]
        first = report.first_alarm(part, after=start) if start is not None else None
        out["parts"][part] = {
            "changed": bool(scenario.changed(settled if settled is not None else 0, settled=True).get(part, False)),
            "alarm_pre": float(alarm[pre].mean()) if pre.any() else float("nan"),
            "alarm_post": float(alarm[post].mean()) if post.any() else float("nan"),
            "delay": None if first is None else int(first - start),
        }
    out["verdict_pre_ok"] = float(np.mean(report.verdict[pre] == "normal")) if pre.any() else float("nan")
    out["expected_post"] = expected_post
    out["verdict_post_ok"] = float(np.mean(report.verdict[post] == expected_post)) if post.any() else float("nan")
    return out


def run_study(names=None, seeds=(0, 1, 2), *, progress: bool = False, client=None, **monitor_options) -> list:
    """Run the study; returns one :func:`evaluate` dict per (scenario, seed), with ``seed`` added.

    ``client``: a ``distributed.Client``; each (scenario, seed) is then a task on its cluster (the results are the
    same, in the same order).
    """
    matrix = _scenarios.scenario_matrix()
    names = list(matrix) if names is None else list(names)
    if client is not None:
        # The cluster's workers are the parallelism: one thread per monitor there (unless asked otherwise).
        monitor_options = {"n_jobs": 1, **monitor_options}
    jobs = [(n, int(s), monitor_options) for n in names for s in seeds]
    for name in names:  # an unknown name fails here, before any run
        if name not in matrix:
            _scenarios.get(name)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="scenarios", unit="run")
    done: Iterator[tuple]
    if client is None:
        done = ((i, _run_one(job)) for i, job in enumerate(jobs))
    else:
        from .cluster import map_unordered

        done = map_unordered(client, _run_one, jobs)
    results: list = [None] * len(jobs)
    for i, res in done:
        results[i] = res
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return results


def _run_one(job: tuple) -> dict:
    """One (scenario, seed) of the study: simulate, train, score, evaluate."""
    name, seed, monitor_options = job
    matrix = _scenarios.scenario_matrix()
    scen = matrix[name] if name in matrix else _scenarios.get(name)
    sim = scen.run(seed)
    proc = scen.process
    a, b = scen.training
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, **monitor_options)
    mon.fit(sim.y[a:b], sim.u[a:b])
    rep = mon.score(sim.y[b:], sim.u[b:], t0=b)
    res = evaluate(scen, rep)
    res["seed"] = int(seed)
    return res


def format_study(results) -> str:
    """A plain-text table: per scenario, seed and part the alarm rates pre/post and the delay to first alarm."""
    parts = tuple(results[0]["parts"]) if results else PARTS
    lines = [f"{'scenario':18s} {'seed':>4s}  " + "  ".join(f"{p + ' pre/post/delay':>26s}" for p in parts)
             + f"  {'verdict ok pre/post':>20s}"]
    for r in results:
        cells = []
        for part in parts:
            d = r["parts"][part]
            delay = "-" if d["delay"] is None else str(d["delay"])
            mark = "*" if d["changed"] else " "
            cells.append(f"{mark}{d['alarm_pre']:8.2f} {d['alarm_post']:6.2f} {delay:>9s}")
        lines.append(f"{r['scenario']:18s} {r['seed']:4d}  " + "  ".join(f"{c:>26s}" for c in cells)
                     + f"  {r['verdict_pre_ok']:9.2f} {r['verdict_post_ok']:9.2f}")
    lines.append("(* = the part that changes; delay in samples from the start of the change to the first alarm)")
    return "\n".join(lines)
