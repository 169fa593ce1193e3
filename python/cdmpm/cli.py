"""The ``cdmpm`` command line: ``demo``, ``simulate``, ``identify``, ``scenarios``.

Every command that writes files refuses to overwrite existing ones unless given ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from . import scenarios
from .errors import CdmpmError
from .identify import identify
from .io import load_data


def _write_json(path: pathlib.Path, doc: dict, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    path.write_text(json.dumps(doc, indent=2) + "\n")


def _estimates(res) -> dict:
    return {
        "gain": res.spatial.gain,
        "width_mm": res.spatial.width,
        "divergence": res.spatial.divergence,
        "attenuation": res.spatial.attenuation,
        "pole": res.f,
        "temporal_gain_h": res.h,
        "delay": res.delay,
        "knots": res.c.tolist(),
        "loss_history": res.loss_history.tolist(),
        "iterations": res.diagnostics.n_iter,
        "identifiable": res.diagnostics.identifiable,
        "excitation": res.diagnostics.excitation,
        "noise_variance": res.diagnostics.noise_variance,
    }


def cmd_demo(args) -> int:
    """Example 1 of the paper in closed loop: simulate, identify the last 400 scans, compare with the truth."""
    out = pathlib.Path(args.out)
    target = out / "identification.json"
    if target.exists() and not args.overwrite:
        raise FileExistsError(f"{target} exists; pass --overwrite to replace it")
    out.mkdir(parents=True, exist_ok=True)
    scen = scenarios.paper_example_1()
    proc = scen.process
    t0 = time.perf_counter()
    print(f"Simulating {scen.name}: {scen.n_samples} scans under the CD-MPC (seed {args.seed}) ...")
    sim = scen.run(args.seed, progress=not args.quiet)
    start, stop = scen.training
    print(f"Identifying the process from routine closed-loop scans {start}..{stop - 1} ...")
    res = identify(sim.y[start:stop], sim.u[start:stop], centres=proc.centres, bin_width=proc.bin_width,
                   delay=proc.delay)
    truth = proc.spatial
    rows = [
        ("gain", truth.gain, res.spatial.gain),
        ("width [mm]", truth.width, res.spatial.width),
        ("divergence", truth.divergence, res.spatial.divergence),
        ("attenuation", truth.attenuation, res.spatial.attenuation),
        ("pole f", proc.pole, res.f),
    ]
    print(f"\n{'parameter':14s} {'true':>10s} {'estimate':>10s}")
    for name, true, est in rows:
        print(f"{name:14s} {true:10.4f} {est:10.4f}")
    knot_err = float(np.linalg.norm(res.c - proc.knots) / np.linalg.norm(proc.knots))
    print(f"\nspatial knots: relative error {knot_err:.1%}; loss per iteration {np.round(res.loss_history, 6)}")
    doc = {"scenario": scen.name, "seed": args.seed, "true": {n: t for n, t, _ in rows},
           "estimate": _estimates(res), "knot_error": knot_err, "seconds": time.perf_counter() - t0}
    _write_json(target, doc, args.overwrite)
    print(f"wrote {target} ({doc['seconds']:.1f} s)")
    return 0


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
    for key in ("gain", "width_mm", "divergence", "attenuation", "pole", "delay", "iterations", "identifiable"):
        print(f"{key:14s} {est[key]}")
    if args.json:
        _write_json(pathlib.Path(args.json), est, args.overwrite)
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cdmpm", description="Model-plant mismatch detection for CD processes")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the paper's example end to end on built-in data")
    p.add_argument("--out", default="cdmpm-demo", help="folder for figures and tables (default cdmpm-demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace files from an earlier run")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_demo)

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
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_identify)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CdmpmError, FileExistsError, FileNotFoundError, ValueError, TypeError) as exc:
        print(f"cdmpm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
