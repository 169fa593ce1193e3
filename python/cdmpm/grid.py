"""The condition-grid study (SPEC section 5): the monitor on the scenario matrix under every grid condition.

The study has two stages, because they cost very different amounts:

1. :func:`identify_case` simulates one (condition, case, seed) and identifies every window with the monitor's
   default identification settings (a default :class:`cdmpm.WindowIdentifier`); the per-window estimates
   (:class:`cdmpm.features.WindowEstimate`) are kept in a cache folder as NPZ, one file per run. This is the
   expensive part (seconds per run).
2. :func:`score_case` fits the monitor's detectors on the training windows of a cached run and scores the rest,
   then :func:`cdmpm.study.evaluate` measures it against the scenario's ground truth. This takes milliseconds, so
   every detection choice can be compared on the whole grid from one cache.

Windows that end before the change are the same in every case of a condition and seed (the simulation draws the
same noise), so each case after the first reuses them from ``no_change``.

A cached run records the identification settings and the cdmpm version it was made with; a run made otherwise is
identified again. A change to the identification code itself under the same version is not seen: clear the cache
after one.
"""

from __future__ import annotations

import copy
import csv
import functools
import multiprocessing as mp
import pathlib
import sys
import time

import numpy as np

from . import scenarios as _scenarios
from .features import WindowEstimate
from .monitor import MismatchMonitor
from .study import evaluate
from .windows import WindowIdentifier, window_ends

__all__ = ["cache_path", "format_summary", "identify_case", "identify_run", "load_record", "replay", "replay_run",
           "run_grid", "save_record", "score_case", "summarise", "write_csv"]

def _fingerprint(identify_options=None) -> str:
    """The identification settings and version a cached run is valid for."""
    return _fingerprint_of(tuple(sorted((identify_options or {}).items())))


@functools.cache
def _fingerprint_of(options: tuple) -> str:
    import json

    from . import __version__

    mon = MismatchMonitor(centres=[0.0], bin_width=1.0)
    settings = {"window": mon.window, "step": mon.step, **WindowIdentifier(**dict(options)).get_params()}
    # Settings added later leave the fingerprint of the value that reproduces the identification before them
    # unchanged, so existing caches stay valid: recentre=False, share_prefilter="arx" (0.10's, asked for by name
    # since "refit" became the default) and so on.
    for key, default in (("alignment", None), ("shape_at_mapping", True), ("recentre", False),
                         ("alignment_window", None), ("noise_prior", True), ("shape_prior", "none"),
                         ("share_prefilter", "arx")):
        if settings.get(key) == default:
            settings.pop(key)
    # The estimate's format: 2 keeps the first-lag share, which records of format 1 lack; 3 the noise features'
    # standard errors (WindowEstimate.noise_se, which records of format 2 lack); 4 the knot sums' covariance that
    # the spatial summary's standard errors come from (WindowEstimate.knot_sums_cov).
    return json.dumps({"version": __version__, "estimate_format": 4, **{k: repr(v) for k, v in settings.items()}},
                      sort_keys=True)


def cache_path(cache_dir, condition: str, case: str, seed: int) -> pathlib.Path:
    safe = condition.replace("=", "_")
    return pathlib.Path(cache_dir) / safe / case / f"seed{int(seed):03d}.npz"


def _monitor(scenario) -> MismatchMonitor:
    proc = scenario.process
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    mon.n_bins_ = proc.n_bins
    return mon


def identify_case(condition: str, case: str, seed: int, cache_dir, *, reuse=None, identify_options=None,
                  n_jobs: int | None = None) -> dict:
    """Simulate one run of the grid, identify all its windows (training and scoring), and cache the estimates.

    ``reuse``: the cached record of ``no_change`` for the same condition and seed; its windows that end at or
    before the change are taken from it. ``identify_options``: :class:`cdmpm.WindowIdentifier` parameters other
    than the defaults (keep one cache folder per setting). ``n_jobs``: threads for the windows (the monitor's
    convention; 1 inside the grid's own worker processes). A run already in the cache is read, not redone.
    Returns the record (also written to ``cache_path``).
    """
    scen = _scenarios.condition_grid()[condition][case]
    return identify_run(scen, seed, cache_path(cache_dir, condition, case, seed), reuse=reuse,
                        identify_options=identify_options, n_jobs=n_jobs)


def identify_run(scenario, seed: int, path, *, reuse=None, identify_options=None, n_jobs: int | None = None) -> dict:
    """:func:`identify_case` for any :class:`cdmpm.scenarios.Scenario` (a machine the grid does not hold, say),
    cached at ``path``; ``reuse`` must then be a record of the same plant and noise without the change."""
    path = pathlib.Path(path)
    if path.exists():
        try:
            return load_record(path, identify_options=identify_options)
        except ValueError:  # made with other settings: identify again
            pass
    sim = scenario.run(seed)
    mon = _monitor(scenario)
    mon.n_jobs = n_jobs
    mon.identifier = WindowIdentifier(**(identify_options or {}))
    setup = mon._setup()
    W, S = setup.window, setup.step
    a, b = scenario.training
    if reuse is None:
        y, u = mon._arrays(sim.y[a:b], sim.u[a:b], setup, "y_train", "u_train")
        ident = copy.deepcopy(setup.identifier).fit(y, u, setup.nominal, window=W, step=S)
        ends_train = window_ends(y.shape[0], W, S)
        rows_train = mon._rows(y, u, ends_train, ident, setup)
    else:
        ident, ends_train, rows_train = reuse["identifier"], reuse["train_end"], reuse["train_rows"]
    ends = window_ends(sim.y.shape[0] - b, W, S) + b
    change = min((ev.start for ev in scenario.truth), default=sim.y.shape[0])
    rows = []
    for e in ends:
        if reuse is not None and e <= change:
            rows.append(reuse["score_rows"][int(np.flatnonzero(reuse["score_end"] == e)[0])])
        else:
            rows.append(mon._row(sim.y[max(e - setup.span, 0):e], sim.u[max(e - setup.span, 0):e], ident, setup))
    record = {"train_end": np.asarray(ends_train), "train_rows": rows_train, "score_end": ends, "score_rows": rows,
              "identifier": ident}
    save_record(path, record, identify_options=identify_options)
    return record


def _rows_arrays(rows, prefix: str) -> dict:
    est = WindowEstimate.stack([r["estimate"] for r in rows])
    out = {f"{prefix}_{k}": v for k, v in est.items()}
    out[f"{prefix}_variance"] = np.array([r["variance"] for r in rows])
    return out


def _rows_from(npz, prefix: str) -> list:
    ests = WindowEstimate.unstack({k[len(prefix) + 1:]: npz[k] for k in npz.files if k.startswith(prefix + "_")
                                   and k != f"{prefix}_variance" and k != f"{prefix}_end"})
    var = npz[f"{prefix}_variance"]
    return [{"estimate": e, "variance": float(v)} for e, v in zip(ests, var)]


def save_record(path, record, *, identify_options=None) -> None:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"train_end": record["train_end"], "score_end": record["score_end"],
              "fingerprint": _fingerprint(identify_options)}
    arrays.update(_rows_arrays(record["train_rows"], "train"))
    arrays.update(_rows_arrays(record["score_rows"], "score"))
    if record["identifier"].offsets_ is not None:
        arrays["op_y"], arrays["op_u"] = record["identifier"].offsets_
    if getattr(record["identifier"], "shape_prior_", None) is not None:
        arrays["shape_prior"] = record["identifier"].shape_prior_
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    tmp.replace(path)


def load_record(path, *, identify_options=None) -> dict:
    """A cached run; ValueError if it was made with other identification settings or another cdmpm version."""
    with np.load(path, allow_pickle=False) as npz:
        if "fingerprint" not in npz.files or str(npz["fingerprint"]) != _fingerprint(identify_options):
            raise ValueError(f"{path} was identified with other settings or another cdmpm version")
        # The identifier the run was made with (the settings the fingerprint checked), so that a case identified
        # later from this record's reused windows is identified alike (alignment=True, say).
        ident = WindowIdentifier(**(identify_options or {}))
        ident.offsets_ = (npz["op_y"], npz["op_u"]) if "op_y" in npz.files else None
        ident.regularization_ = None  # the default priors="window": every window tunes its own
        ident.shape_prior_ = np.array(npz["shape_prior"]) if "shape_prior" in npz.files else None
        return {"train_end": npz["train_end"], "score_end": npz["score_end"], "train_rows": _rows_from(npz, "train"),
                "score_rows": _rows_from(npz, "score"), "identifier": ident}


def replay(condition: str, case: str, record: dict, *, options=None) -> tuple:
    """The monitor fitted on a cached run's training windows and its report of the rest: ``(monitor, report)``.

    ``options`` are monitor parameters of the detection stage, as :meth:`cdmpm.MismatchMonitor.set_params` takes
    them (``detector__false_alarm_rate``, ``votes__n_recent``, ``features__temporal__kind``, ...); the
    identifier's and the window's are refused, because the cached windows were identified with their defaults.
    """
    return replay_run(_scenarios.condition_grid()[condition][case], record, options=options)


def replay_run(scenario, record: dict, *, options=None) -> tuple:
    """:func:`replay` of a run of any :class:`cdmpm.scenarios.Scenario` (:func:`identify_run`'s record)."""
    options = dict(options or {})
    fixed = sorted(k for k in options if k.split("__")[0] in ("identifier", "window", "step", "centres",
                                                             "bin_width", "delay"))
    if fixed:
        raise ValueError(f"options {fixed} change the identification, which the cache holds at the monitor's "
                         f"defaults; only detection options can be compared on cached windows")
    mon = _monitor(scenario).set_params(**options)
    # The identifier the windows were identified with (its settings set each part's window).
    mon.identifier = WindowIdentifier(**record["identifier"].get_params())
    setup = mon._setup()
    mon._fit_rows(record["train_end"], record["train_rows"], record["identifier"], setup)
    ends = record["score_end"]
    rep, _ = mon._report(ends, np.full(len(ends), np.nan), record["score_rows"], setup.votes.start(setup.parts),
                         setup)
    return mon, rep


def score_case(condition: str, case: str, record: dict, *, options=None) -> dict:
    """Fit the detectors on a cached run's training windows, score the rest, evaluate against the truth
    (:func:`replay`, then :func:`cdmpm.study.evaluate`)."""
    _, rep = replay(condition, case, record, options=options)
    scen = _scenarios.condition_grid()[condition][case]
    out = evaluate(scen, rep)
    out["condition"] = condition
    truth = scen.truth
    out["ramp"] = (max(ev.end for ev in truth) - min(ev.start for ev in truth)) if truth else 0
    return out


def summarise(results) -> dict:
    """Per condition and case: mean over seeds of the study's measures (see :func:`format_summary`)."""
    groups: dict = {}
    for r in results:
        groups.setdefault((r["condition"], r["scenario"]), []).append(r)
    table = {}
    for key, rs in groups.items():
        table[key] = _measures(rs)
    return table


def _measures(rs) -> dict:
    """False process / noise alarms before the change, detection of the changed part, wrong-part alarms after it."""
    out: dict = {"seeds": len(rs)}
    process = [p for p in rs[0]["parts"] if p != "noise"]  # spatial, temporal and any registered process part
    pre_proc = [max(r["parts"][p]["alarm_pre"] for p in process) for r in rs]
    out["false_process"] = float(np.mean(pre_proc))
    out["false_noise"] = float(np.mean([r["parts"]["noise"]["alarm_pre"] for r in rs]))
    changed = [p for p, d in rs[0]["parts"].items() if d["changed"]]
    if changed:
        det = [min(r["parts"][p]["alarm_post"] for p in changed) for r in rs]
        out["detected"] = float(np.mean(det))
        out["detected_min"] = float(np.min(det))
        wrong = [max([r["parts"][p]["alarm_post"] for p in process if p not in changed] or [0.0])
                 for r in rs]
        out["wrong_part"] = float(np.mean(wrong))
        out["wrong_part_max"] = float(np.max(wrong))
        delays = [max(r["parts"][p]["delay"] if r["parts"][p]["delay"] is not None else np.inf for p in changed)
                  - r["ramp"] for r in rs]
        out["delay_median"] = float(np.median(delays))
    return out


_MEASURES = (("false_process", "false proc"), ("false_noise", "false noise"), ("detected", "detected"),
             ("detected_min", "det. min"), ("wrong_part", "wrong part"), ("wrong_part_max", "wrong max"),
             ("delay_median", "delay med"))


def format_summary(table: dict) -> str:
    """Plain-text table of :func:`summarise`, then the worst condition per measure and the grid averages.

    Rates are fractions of windows: before the change (false alarms), once the change has settled (detection:
    the changed part's alarm; wrong part: a process part that did not change). ``det. min`` and ``wrong max``
    are the worst seed; ``delay med`` is the median over seeds of the first right alarm after the change
    settled, in samples.
    """
    head = f"{'condition':16s} {'case':18s} " + " ".join(f"{t:>11s}" for _, t in _MEASURES)
    lines = [head]
    for (cond, case), m in table.items():
        cells = [("" if k not in m else f"{m[k]:11.3f}" if k != "delay_median" else f"{m[k]:11.0f}").rjust(11)
                 for k, _ in _MEASURES]
        lines.append(f"{cond:16s} {case:18s} " + " ".join(cells))
    lines.append("")
    lines.append("worst condition per measure (mean over seeds):")
    worst = {
        "false process alarms, normal windows": ("false_process", max, lambda case: True),
        "false noise alarms, normal windows": ("false_noise", max, lambda case: case != "noise_change"),
        "process alarms after a noise-only change": ("wrong_part", max, lambda case: case == "noise_change"),
        "wrong-part alarms after a process change": ("wrong_part", max,
                                                     lambda case: case not in ("noise_change", "no_change")),
        "detection of the changed part": ("detected", min, lambda case: case != "no_change"),
    }
    for text, (key, pick, use) in worst.items():
        items = [(m[key], cond, case) for (cond, case), m in table.items() if key in m and use(case)]
        if items:
            v, cond, case = pick(items)
            avg = float(np.mean([i[0] for i in items]))
            lines.append(f"  {text:45s} grid mean {avg:6.3f}   worst {v:6.3f} ({cond}, {case})")
    return "\n".join(lines)


def _identify_seed(job) -> tuple:
    condition, seed, cache_dir, cases, opts, n_jobs = job
    base = identify_case(condition, "no_change", seed, cache_dir, identify_options=opts, n_jobs=n_jobs)
    for case in cases:
        if case != "no_change":
            identify_case(condition, case, seed, cache_dir, reuse=base, identify_options=opts, n_jobs=n_jobs)
    return condition, seed


def run_grid(conditions=None, cases=None, seeds=range(20), *, cache_dir=".cache/grid", jobs: int = 1,
             options=None, identify_options=None, progress: bool = False, identify: bool = True,
             client=None) -> list:
    """Run the condition grid: identify what the cache lacks (``jobs`` processes), then score every run.

    Parameters
    ----------
    conditions, cases : list of str, optional
        Default: every condition of :func:`cdmpm.scenarios.condition_grid` and every matrix case.
    seeds : iterable of int
    cache_dir : path
        Folder of the per-run estimates (created; a run already there is not identified again).
    jobs : int
        Processes for the identification stage.
    options : dict, optional
        Monitor options of the detection stage, as :meth:`cdmpm.MismatchMonitor.set_params` takes them.
    identify_options : dict, optional
        :class:`cdmpm.WindowIdentifier` parameters of the identification stage (default its defaults); runs
        cached with other settings are identified again, so keep one ``cache_dir`` per setting.
    identify : bool
        False scores only the runs already in the cache.
    client : distributed.Client, optional
        Identify on this Dask cluster instead (one task per condition and seed; ``jobs`` is then not used). Its
        workers write the cache, so ``cache_dir`` must be a folder they share with the client.

    Returns
    -------
    list of dict
        One :func:`cdmpm.study.evaluate` result per (condition, case, seed), with ``condition`` and ``seed``.
    """
    grid = _scenarios.condition_grid()
    conditions = list(grid) if conditions is None else list(conditions)
    cases = list(_scenarios.scenario_matrix()) if cases is None else list(cases)
    unknown = [c for c in conditions if c not in grid] + [c for c in cases if c not in _scenarios.scenario_matrix()]
    if unknown:
        raise ValueError(f"unknown grid condition or case {unknown}; conditions {list(grid)}, "
                         f"cases {list(_scenarios.scenario_matrix())}")
    seeds = [int(s) for s in seeds]
    if identify:
        # seed-major: early seeds first
        # Worker processes (jobs > 1) or cluster tasks are the parallelism: one thread each.
        threads = 1 if (jobs > 1 or client is not None) else None
        todo = [(c, s, cache_dir, cases, identify_options, threads) for s in seeds for c in conditions]
        t = time.perf_counter()
        if client is not None:
            from .cluster import map_unordered

            if jobs > 1:
                raise ValueError("give jobs (local processes) or a Dask client, not both")
            _report_progress((r for _, r in map_unordered(client, _identify_seed, todo)), len(todo), t, progress)
        elif jobs > 1:
            with mp.get_context("spawn").Pool(jobs) as pool:
                done = pool.imap_unordered(_identify_seed, todo)
                _report_progress(done, len(todo), t, progress)
        else:
            _report_progress(map(_identify_seed, todo), len(todo), t, progress)
    results = []
    for c in conditions:
        for case in cases:
            for s in seeds:
                path = cache_path(cache_dir, c, case, s)
                if not identify and not path.exists():
                    continue
                r = score_case(c, case, load_record(path, identify_options=identify_options), options=options)
                r["seed"] = s
                results.append(r)
    return results


def _report_progress(done, total: int, t0: float, show: bool) -> None:
    for i, (c, s) in enumerate(done, 1):
        if show:
            print(f"\ridentified {i}/{total} ({c}, seed {s}) {time.perf_counter() - t0:.0f} s", end="",
                  file=sys.stderr, flush=True)
    if show:
        print(file=sys.stderr)


def write_csv(path, results) -> pathlib.Path:
    """One row per (condition, case, seed): alarm rates before and after the change and delays per part."""
    path = pathlib.Path(path)
    fields = ["condition", "scenario", "seed", "windows_pre", "windows_post", "verdict_pre_ok", "verdict_post_ok"]
    keys = ("changed", "alarm_pre", "alarm_post", "delay")
    parts = tuple(results[0]["parts"]) if results else ("spatial", "temporal", "noise")
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(fields + [f"{p}_{k}" for p in parts for k in keys])
        for r in results:
            w.writerow([r[f] for f in fields] + [r["parts"][p][k] for p in parts for k in keys])
    return path
