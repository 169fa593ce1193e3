"""The ``cdmpm`` command line: ``demo``, ``monitor``, ``study``, ``simulate``, ``identify``, ``scenarios``,
``convert`` (NPZ / CSV to a Zarr record), ``fleet`` (many loops on a Dask cluster) and ``serve`` (the live monitor
over OPC UA).

Every command that writes files refuses to overwrite existing ones unless given ``--overwrite``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import pathlib
import sys
import time

from . import scenarios
from ._validate import refuse_overwrite
from .errors import CdmpmError
from .identify import identify
from .io import load_data


def _write_json(path: pathlib.Path, doc: dict, overwrite: bool) -> None:
    refuse_overwrite(path, overwrite, flag="--overwrite")
    path.write_text(json.dumps(doc, indent=2) + "\n")


def _estimates(res) -> dict:
    return {
        "gain": res.spatial.gain,
        "width_mm": res.spatial.width,
        "divergence": res.spatial.divergence,
        "attenuation": res.spatial.attenuation,
        "f": res.f,
        "temporal_gain_h": res.h,
        "delay": res.delay,
        "knots": res.c.tolist(),
        "loss_history": res.loss_history.tolist(),
        "iterations": res.diagnostics.n_iter,
        "identifiable": res.diagnostics.identifiable,
        "excitation": res.diagnostics.excitation,
        "noise_variance": res.diagnostics.noise_variance,
        "f_se": res.f_se,
        "f_ci95": list(res.f_ci(0.95)),
        "knots_se": res.c_se.tolist(),
        "spatial_se": dict(zip(("gain", "width_mm", "divergence", "attenuation"), res.spatial_se.as_array().tolist())),
        "spatial_ci95": dict(zip(("gain", "width_mm", "divergence", "attenuation"),
                                 zip(*(p.as_array().tolist() for p in res.spatial_ci(0.95))))),
        "undetermined": list(res.diagnostics.undetermined),
    }


_DEMO_FILES = ("fig3_identification.png", "fig4_colormaps.png", "fig5_detection.png", "report.csv", "summary.json")


def cmd_demo(args) -> int:
    """Example 2 of the paper end to end: simulate, train on 0..3999, score the rest, write figures and tables."""
    from . import plots
    from .monitor import MismatchMonitor

    out = pathlib.Path(args.out)
    targets = [out / name for name in _DEMO_FILES]
    existing = [str(t) for t in targets if t.exists()]
    if existing and not args.overwrite:
        raise FileExistsError(f"{', '.join(existing)} exist(s); pass --overwrite to replace them")
    out.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: None) if args.quiet else print
    t0 = time.perf_counter()
    scen = scenarios.paper_example_2()
    proc = scen.process
    say(f"Simulating {scen.name}: {scen.n_samples} scans under the CD-MPC (seed {args.seed}) ...")
    sim = scen.run(args.seed, progress=not args.quiet)
    a, b = scen.training
    say(f"Training the monitor on scans {a}..{b - 1} ...")
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    mon.fit(sim.y[a:b], sim.u[a:b], progress=not args.quiet)
    say(f"Scoring scans {b}..{sim.n_samples - 1} ...")
    rep = mon.score(sim.y[b:], sim.u[b:], t0=b, progress=not args.quiet)
    w = mon.window
    res = identify(sim.y[b - w:b], sim.u[b - w:b], centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    events = [(ev.start, f"{ev.part} ({ev.parameter})") for ev in scen.truth]
    plots.plot_identification(res, proc, targets[0], overwrite=args.overwrite)
    plots.plot_colormaps(sim.y, sim.u, targets[1], events=events, overwrite=args.overwrite)
    hist = sim.plant
    truth = {"gain": hist.gain, "width": hist.width, "divergence": hist.divergence, "attenuation": hist.attenuation,
             "f": hist.pole}
    plots.plot_detection(rep, targets[2], truth=truth, training=mon.training_report_, events=events,
                         overwrite=args.overwrite)
    rep.to_csv(targets[3], overwrite=args.overwrite)
    summary = rep.summary()
    summary.update(scenario=scen.name, seed=args.seed, training=[a, b],
                   events=[{"part": ev.part, "parameter": ev.parameter, "start": ev.start, "end": ev.end}
                           for ev in scen.truth],
                   baseline_first_below_0_9=next((int(e) for e, v in zip(rep.end, rep.baseline_index) if v < 0.9),
                                                 None),
                   seconds=time.perf_counter() - t0)
    _write_json(targets[4], summary, args.overwrite)
    print(f"{scen.name}, seed {args.seed}: {len(rep)} windows scored after training on {a}..{b - 1}")
    print("  " + _calibration_line(rep.summary()["calibration"]))
    for ev in scen.truth:
        print(f"  event: {ev.part} ({ev.parameter}) from {ev.start}, settled at {ev.end}")
    for part, first in summary["first_alarm"].items():
        print(f"  first {part:8s} alarm: {'none' if first is None else f'window ending {first}'}")
    print(f"  baseline index first below 0.9 at window ending {summary['baseline_first_below_0_9']}")
    for run in summary["verdict_timeline"]:
        print(f"  windows ending {run['from_end']:>5d}-{run['to_end']:>5d}: {run['verdict']}")
    print(f"wrote {len(targets)} files to {out} ({summary['seconds']:.1f} s)")
    return 0


def cmd_monitor(args) -> int:
    """Train a monitor on one data file and score another; write the report (and the monitor)."""
    from .monitor import MismatchMonitor
    from .windows import WindowIdentifier

    if args.out and args.output:
        raise CdmpmError("give either --out DIR or -o REPORT.csv, not both")
    csv_path = pathlib.Path(args.output) if args.output else pathlib.Path(args.out or ".") / "report.csv"
    json_path = csv_path.with_name(csv_path.stem + "_summary.json")
    for f in (csv_path, json_path):
        if f.exists() and not args.overwrite:
            raise FileExistsError(f"{f} exists; pass --overwrite to replace it")
    train = load_data(args.train)
    data = load_data(args.data)
    if train.u.shape[1] != data.u.shape[1] or train.y.shape[1] != data.y.shape[1]:
        raise CdmpmError(f"--train has {train.y.shape[1]} bins x {train.u.shape[1]} actuators but --data has "
                         f"{data.y.shape[1]} x {data.u.shape[1]}")
    mon = MismatchMonitor(centres=train.centres, bin_width=train.bin_width, delay=args.delay, window=args.window,
                          step=args.step, identifier=WindowIdentifier(valid_bins=train.valid_bins,
                                                                      alignment_window=args.alignment_window),
                          features=_alignment_part(args), local_radius=args.local_radius)
    mon.fit(train.y, train.u, progress=not args.quiet)
    rep = mon.score(data.y, data.u, progress=not args.quiet)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    rep.to_csv(csv_path, overwrite=args.overwrite)
    _write_json(json_path, rep.summary(), args.overwrite)
    if args.save_monitor:
        mon.save(args.save_monitor, overwrite=args.overwrite)
        print(f"saved the monitor to {args.save_monitor}(.json/.npz)")
    s = rep.summary()
    print(f"{len(rep)} windows; first alarms: " + ", ".join(f"{k} {v}" for k, v in s["first_alarm"].items()))
    print(_calibration_line(s["calibration"]))
    print("verdicts: " + ", ".join(f"{k} {v}" for k, v in s["verdict_counts"].items() if v))
    print(f"wrote {csv_path} and {json_path}")
    return 0


def _calibration_line(calibration: dict) -> str:
    """One line on how the alarm thresholds were set (``MonitorReport.summary()["calibration"]``)."""
    cals = [c for c in calibration.values() if c is not None]
    if not cals:
        return "alarm thresholds: the SVMs' own decisions (not calibrated)"
    windows = ", ".join(f"{part} {c['target_rate']:.3f}" for part, c in calibration.items() if c is not None)
    # (error_ratio is NaN where a part's scale is the training spread alone)
    pooled = ", ".join(f"{part} {c['error_ratio']:.2f}" for part, c in calibration.items()
                       if c is not None and math.isfinite(c.get("error_ratio", math.nan)))
    return (f"alarm thresholds calibrated for {cals[0]['alarm_rate']:.1%} false alarms per part on normal windows "
            f"(per-window rate {windows}"
            + (f"; scale pooled with the windows' standard errors, error ratio {pooled})" if pooled else ")"))


def _local_radius(text: str):
    """``--local-radius``: a rule's name or a number of bins (the monitor checks it)."""
    if text in ("response", "zones"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'response', 'zones' or a number of bins, got {text!r}") from None


def _alignment_part(args):
    """``features=`` of a monitor with the alignment part when ``--alignment`` (or ``--alignment-window``) is
    given (else None: the three built-in parts)."""
    if not (getattr(args, "alignment", False) or getattr(args, "alignment_window", None) is not None):
        return None
    from .alignment import AlignmentFeatures

    return {"alignment": AlignmentFeatures()}


def cmd_study(args) -> int:
    """Scenario matrix over seeds: alarm rates before/after each change and delays to the first alarm."""
    from .study import format_study, run_study

    for path in (args.json, args.csv):
        if path and pathlib.Path(path).exists() and not args.overwrite:
            raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    if args.grid:
        return _study_grid(args)
    with _client(args) as client:
        results = run_study(args.scenarios or None, args.seeds, progress=not args.quiet, client=client,
                            features=_alignment_part(args))
    print(format_study(results))
    if args.json:
        _write_json(pathlib.Path(args.json), {"results": results}, args.overwrite)
        print(f"wrote {args.json}")
    return 0


def _study_grid(args) -> int:
    import ast

    from . import grid

    def parse(texts, flag):
        out = {}
        for text in texts:
            name, sep, value = text.partition("=")
            if not sep:
                raise CdmpmError(f"{flag} takes name=value, got {text!r}")
            try:
                out[name] = ast.literal_eval(value)
            except (ValueError, SyntaxError):
                out[name] = value
        return out

    options = parse(args.option, "--option")
    identify_options = parse(args.identify_option, "--identify-option")
    if args.alignment:
        options["features"] = _alignment_part(args)
        identify_options["alignment"] = True  # the cache then holds every window's mapping estimate
    seeds = range(args.n_seeds) if args.n_seeds is not None else args.seeds
    if (args.scheduler or args.workers) and args.jobs > 1:
        raise CdmpmError("give --jobs (local processes) or --scheduler/--workers (a Dask cluster), not both")
    with _client(args) as client:
        results = grid.run_grid(args.conditions, args.scenarios, seeds, cache_dir=args.cache, jobs=args.jobs,
                                options=options, identify_options=identify_options, progress=not args.quiet,
                                identify=not args.cached_only, client=client)
    print(grid.format_summary(grid.summarise(results)))
    if args.csv:
        grid.write_csv(args.csv, results)
        print(f"wrote {args.csv}")
    if args.json:
        _write_json(pathlib.Path(args.json), {"results": results}, args.overwrite)
        print(f"wrote {args.json}")
    return 0


def _client(args):
    """A Dask client for ``--scheduler ADDRESS`` or ``--workers N`` (a local cluster), else no client."""
    if args.scheduler is None and args.workers is None:
        return contextlib.nullcontext(None)
    from .cluster import connect

    return connect(args.scheduler, args.workers)


def cmd_convert(args) -> int:
    """Convert an NPZ data file or CSV exports to a Zarr record, a block of scans at a time."""
    from .convert import convert, read_numbers

    centres = read_numbers(args.centres, "centres") if args.centres else None
    valid = read_numbers(args.valid_bins, "valid_bins") if args.valid_bins else None
    t = time.perf_counter()
    rec = convert(args.source, args.target, u=args.u, centres=centres, bin_width=args.bin_width,
                  scan_interval=args.scan_interval, valid_bins=valid, chunk_scans=args.chunk_scans,
                  overwrite=args.overwrite, progress=not args.quiet)
    dt = time.perf_counter() - t
    print(f"wrote {rec.path}: {rec.n_scans} scans, {rec.n_bins} bins, {rec.centres.size} actuators "
          f"({dt:.1f} s, {rec.n_scans / max(dt, 1e-9):,.0f} scans/s)")
    return 0


def cmd_fleet(args) -> int:
    """Score every loop of a fleet file on a Dask cluster; one report per loop and the fleet summary."""
    from . import fleet

    flt = fleet.read_fleet(args.fleet)
    out = pathlib.Path(args.out)
    fleet.check_outputs(flt, out, args.overwrite)
    out.mkdir(parents=True, exist_ok=True)
    n = len(flt.loops)

    def done(i, result):
        fleet.write_loop(result, out, overwrite=args.overwrite)
        if not args.quiet:
            fleet.say_loop(i, n, result)

    t = time.perf_counter()
    from .cluster import connect

    with connect(args.scheduler, args.workers) as client:  # a local cluster unless --scheduler
        if not args.quiet:
            print(f"fleet {flt.name}: {n} loops on {len(client.nthreads())} workers", file=sys.stderr)
        results = fleet.run_fleet(flt, client, progress=not args.quiet, on_loop=done)
    summary = fleet.write_outputs(flt, results, out, overwrite=args.overwrite)
    print(f"{summary['loops_ok']} of {n} loops scored, {summary['loops_failed']} failed "
          f"({time.perf_counter() - t:.1f} s); wrote {out}")
    for r in results:
        if r.status != "ok":
            print(f"  {r.loop.name}: failed: {r.error}", file=sys.stderr)
    return 0 if summary["loops_failed"] == 0 else 1


def cmd_simulate(args) -> int:
    """Simulate a scenario (TOML file or built-in name) and write an NPZ data file."""
    source = args.config
    scen = scenarios.Scenario.from_toml(source) if pathlib.Path(source).exists() else scenarios.get(source)
    out = pathlib.Path(args.output)
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    sim = scen.run(args.seed, progress=not args.quiet)
    sim.to_npz(out, overwrite=args.overwrite)
    print(f"wrote {out}: {sim.y.shape[0]} scans, {sim.y.shape[1]} bins, {sim.u.shape[1]} actuators")
    return 0


def cmd_scenarios(args) -> int:
    """List the built-in scenarios, or write one as a TOML file to edit."""
    if args.write is None:
        for name in scenarios.names():
            print(f"{name:28s} {scenarios.get(name).description}")
        return 0
    name, path = args.write
    scenarios.get(name).to_toml(path, overwrite=args.overwrite)
    print(f"wrote {path}")
    return 0


def cmd_identify(args) -> int:
    """Identify the process from an NPZ data file (optionally a window of it) and print the estimates."""
    data = load_data(args.data)
    start, stop = 0, data.y.shape[0]
    if args.window:
        try:
            a, b = args.window.split(":")
            start, stop = int(a or 0), int(b or stop)
        except ValueError:
            raise CdmpmError(f"--window must be START:STOP, got {args.window!r}") from None
    res = identify(data.y[start:stop], data.u[start:stop], centres=data.centres, bin_width=data.bin_width,
                   delay=args.delay, na=args.na, nb=args.nb, p=args.p, n_iter=args.n_iter,
                   valid_bins=data.valid_bins)
    est = _estimates(res)
    for key in ("gain", "width_mm", "divergence", "attenuation"):
        lo, hi = est["spatial_ci95"][key]
        print(f"{key:14s} {est[key]:.6g}  (95 % interval {lo:.4g} .. {hi:.4g})")
    print(f"{'f':14s} {est['f']:.6g}  (95 % interval {est['f_ci95'][0]:.4g} .. {est['f_ci95'][1]:.4g})")
    for key in ("delay", "iterations", "identifiable", "undetermined"):
        print(f"{key:14s} {est[key]}")
    if args.plot:
        from . import plots
        from .validation import compare, resid

        out = pathlib.Path(args.plot)
        names = ("identification.png", "resid.png", "compare.png")
        for name in names:  # every file checked before any work
            refuse_overwrite(out / name, args.overwrite, flag="--overwrite")
        out.mkdir(parents=True, exist_ok=True)
        yw, uw = data.y[start:stop], data.u[start:stop]
        plots.plot_identification(res, None, out / names[0], overwrite=args.overwrite)
        plots.plot_resid(resid(res, yw, uw), out / names[1], overwrite=args.overwrite)
        plots.plot_compare([compare(res, yw, uw, horizon=h) for h in (1, 5, None)], out / names[2],
                           overwrite=args.overwrite)
        print(f"wrote {', '.join(names)} to {out}")
    if args.json:
        _write_json(pathlib.Path(args.json), est, args.overwrite)
        print(f"wrote {args.json}")
    return 0


def cmd_serve(args) -> int:
    """Run the live monitor over OPC UA (``docs/live.md``), or print the status line of a state directory."""
    import logging

    if args.status:
        if args.config:
            raise CdmpmError("give either SERVICE.toml or --status STATE_DIR, not both")
        from .statedir import status_line

        print(status_line(args.status))
        return 0
    if not args.config:
        raise CdmpmError("serve needs SERVICE.toml (or --status STATE_DIR)")
    from .live import serve
    from .liveconfig import read_config

    config = read_config(args.config)  # checked before logging is set up: a bad file is one error line
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s level=%(levelname)s logger=%(name)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(getattr(logging, args.log_level))
    # asyncua reports every reconnection attempt with a traceback; the service logs its own line for each.
    logging.getLogger("asyncua").setLevel(max(logging.ERROR, root.level))
    try:
        serve(config, once=args.once)
    finally:
        root.removeHandler(handler)
    return 0


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit code 2 (argparse's code, without the
    usage block: the line names the bad argument and points to ``--help``)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="cdmpm", description="Model-plant mismatch detection for CD processes")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("demo", help="the paper's Example 2 end to end: figures and tables in a folder")
    p.add_argument("--out", default="cdmpm-demo", help="folder for figures and tables (default cdmpm-demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace files from an earlier run")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("monitor", help="train a mismatch monitor on one NPZ data file and score another")
    p.add_argument("--train", required=True, help="NPZ data file of normal operation (keys y, u, ts, centres, "
                   "bin_width)")
    p.add_argument("--data", required=True, help="NPZ data file to score")
    p.add_argument("--out", help="folder for report.csv and report_summary.json (default: current folder)")
    p.add_argument("-o", "--output", help="report CSV file (the summary goes next to it)")
    p.add_argument("--save-monitor", help="also save the fitted monitor as PATH.json + PATH.npz")
    p.add_argument("--delay", type=int, default=2)
    p.add_argument("--window", type=int, default=400)
    p.add_argument("--step", type=int, default=100)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--alignment", action="store_true", help="add the alignment part (the mapping error per "
                   "window: p_alignment, s_alignment, alarm_alignment; a few ms more per window)")
    p.add_argument("--alignment-window", type=int, metavar="SCANS",
                   help="scans the mapping estimate reads, ending with each window's last (at least --window; "
                        "implies --alignment; default: the window itself; docs/alignment.md)")
    p.add_argument("--local-radius", type=_local_radius, default="response", metavar="RADIUS",
                   help="the spatial summary's radius: 'response' (default: 1.5 half-widths of the training "
                        "windows' response), 'zones' (twice the actuator spacing) or a number of bins")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_monitor)

    p = sub.add_parser("study", help="the scenario matrix over several seeds (alarm rates, delays); --grid: the "
                                     "condition grid of SPEC section 5")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--scenarios", nargs="+", help="scenario names (default: the whole matrix)")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--grid", action="store_true", help="run every condition of the grid (cached; see cdmpm.grid)")
    p.add_argument("--conditions", nargs="+", help="--grid: conditions (default: all)")
    p.add_argument("--n-seeds", type=int, help="--grid: seeds 0..N-1 (instead of --seeds)")
    p.add_argument("--cache", default=".cache/grid", help="--grid: folder of the identified windows")
    p.add_argument("--jobs", type=int, default=1, help="--grid: processes for the identification")
    p.add_argument("--option", action="append", default=[], help="--grid: a detection option as set_params takes it, "
                   "name=value (detector__false_alarm_rate=0.03, votes__n_recent=3, features__temporal__kind=pole)")
    p.add_argument("--identify-option", action="append", default=[],
                   help="--grid: a WindowIdentifier parameter of the identification, name=value "
                        "(operating_point=window); use a separate --cache per setting")
    p.add_argument("--cached-only", action="store_true", help="--grid: score only the runs already in the cache")
    p.add_argument("--alignment", action="store_true", help="add the alignment part to the monitor (with --grid: "
                   "identify with alignment=True; use a separate --cache)")
    p.add_argument("--csv", help="--grid: write one row per run to this CSV file")
    _cluster_options(p, "the runs (the grid's identification)", default_local=False)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("convert", help="convert an NPZ data file or CSV exports to a Zarr record (in chunks)")
    p.add_argument("source", help="NPZ data file, or the CSV export of y (one row per scan)")
    p.add_argument("target", help="the Zarr store to write (a folder, e.g. record.zarr)")
    p.add_argument("--u", help="CSV: the export of u (one row per scan)")
    p.add_argument("--centres", help="CSV: a text file of the actuator centres in bin coordinates")
    p.add_argument("--bin-width", type=float, help="CSV: bin width in mm")
    p.add_argument("--scan-interval", type=float, help="CSV: seconds between scans (timestamps 0, dt, 2 dt, ...)")
    p.add_argument("--valid-bins", help="CSV: a text file of 0/1 per bin (default all bins)")
    p.add_argument("--chunk-scans", type=int, default=4096, help="scans per chunk of the store (default 4096)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("fleet", help="score the loops of a fleet file (TOML) on a Dask cluster")
    p.add_argument("fleet", help="fleet file: [[loop]] tables of name, monitor (saved), data (Zarr record or NPZ)")
    p.add_argument("--out", required=True, help="folder for the reports and the fleet summary")
    _cluster_options(p, "the windows", default_local=True)
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier run")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_fleet)

    p = sub.add_parser("simulate", help="simulate a scenario to an NPZ data file")
    p.add_argument("config", help="scenario TOML file, or a built-in scenario name (see `cdmpm scenarios`)")
    p.add_argument("-o", "--output", required=True, help="NPZ file to write")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("scenarios", help="list built-in scenarios or write one as TOML")
    p.add_argument("--write", nargs=2, metavar=("NAME", "PATH"), help="write scenario NAME to the TOML file PATH")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("identify", help="identify the CD process from an NPZ data file")
    p.add_argument("data", help="NPZ file with y, u, ts, centres, bin_width")
    p.add_argument("--window", help="scans START:STOP to use (default all)")
    p.add_argument("--delay", type=int, default=2)
    p.add_argument("--na", type=int, default=20)
    p.add_argument("--nb", type=int, default=50)
    p.add_argument("--p", type=int, default=30)
    p.add_argument("--n-iter", type=int, default=5)
    p.add_argument("--json", help="also write the estimates to this JSON file")
    p.add_argument("--plot", metavar="DIR", help="write the estimates with their 95 %% bands, the residual "
                   "analysis and the fit (identification.png, resid.png, compare.png)")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("serve", help="the live monitor: scans in and outputs out over OPC UA (docs/live.md)")
    p.add_argument("config", nargs="?", help="SERVICE.toml: [source], [monitor] and [sink]")
    p.add_argument("--once", action="store_true", help="recover, take the source's current scan, checkpoint and "
                   "exit (no sink; an unreachable source is an error)")
    p.add_argument("--status", metavar="STATE_DIR", help="print the status line of a state directory and exit")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.set_defaults(func=cmd_serve)
    return parser


def _cluster_options(p, what: str, *, default_local: bool) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument("--scheduler", metavar="ADDRESS", help=f"run {what} on the Dask cluster of this scheduler "
                       "(tcp://host:8786)")
    default = " (default: one per core)" if default_local else ""
    group.add_argument("--workers", type=_positive_int, metavar="N",
                       help=f"run {what} on a local Dask cluster of N worker processes{default}")


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CdmpmError, FileExistsError, FileNotFoundError, ImportError, ValueError, TypeError) as exc:
        print(f"cdmpm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
