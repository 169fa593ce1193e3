"""Benchmark of a loop-year on a Dask cluster (issue 12): write a synthetic record in chunks, score it on 1 and 2
local workers, and report the throughput (windows per second), its ratio and the peak memory per worker.

Run: ``PYTHONPATH=python python benches/loop_year.py [--quick] [--days D] [--workers 1 2] [--store DIR]``.
``--quick`` is a month (30 days); the default is a year (365 days of scans every 12 s: 2.63 million scans, 4.7 GB
of y and u, some 26,000 windows). Prints timings; not a test. Targets (issue 12): the throughput on 2 workers at
least 1.8x that on 1, and at most 2 GB per worker, independent of the record's length.

How the record is made: :func:`cdmpm.simulate` runs one closed loop from rest to the end and keeps no state a
later call could continue from (the plant state, the noise filters and the MPC's warm start live inside the call),
so the year is simulated as independent segments of ``--segment`` scans (default 20,000, 2.8 days), each its own
closed-loop run of the scenario matrix's ``no_change`` plant (seed = segment index, 200 scans of warmup), appended
in order to a Zarr record (:class:`cdmpm.io.ZarrWriter`). The segments are simulated as tasks on the cluster, a
few at a time, so the client holds a few segments at most. At each join the loop restarts from a warmed-up state;
the windows that straddle a join (window / segment, 2 %) see two runs.

Peak memory per worker is the worker process's peak resident set (VmHWM) on a cluster started for that scoring run
alone, so it includes the worker's start (the imports) and nothing of the writing.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import shutil
import sys
import tempfile
import threading
import time

import cdmpm
import numpy as np
from cdmpm import cluster, io, scenarios

SCANS_PER_DAY = 24 * 3600 // 12


def _segment(job: tuple) -> tuple:
    """One independent closed-loop segment (runs on a worker)."""
    seed, n = job
    sim = scenarios.scenario_matrix()["no_change"].run(seed, n_samples=n)
    return sim.y, sim.u


def _status_mb(key: str) -> float:
    """A memory figure of this process from /proc/self/status (MB)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0  # kB
    raise RuntimeError(f"no {key} in /proc/self/status (the benchmark's memory figures need Linux)")


def _peak_rss_mb() -> float:
    """This process's peak resident set (MB): VmHWM, the high-water mark of its own memory map since it started.

    Not ``getrusage``'s ``ru_maxrss``: Linux carries that over fork and exec, so a worker spawned by the client
    would report the client's peak.
    """
    return _status_mb("VmHWM")


def _rss_mb() -> float:
    """This process's resident set now (MB): VmRSS."""
    return _status_mb("VmRSS")


class _MemorySampler(threading.Thread):
    """The largest worker's resident set every ``every`` seconds while the scoring runs: whether a worker's
    memory levels off or keeps growing with the record's length."""

    def __init__(self, client, every: float):
        super().__init__(daemon=True)
        self.client, self.every, self.samples = client, every, []
        self._stop_event = threading.Event()
        self.t0 = time.perf_counter()

    def run(self) -> None:
        while not self._stop_event.wait(self.every):
            try:
                rss = max(self.client.run(_rss_mb).values())
            except Exception:  # the cluster is closing: the samples so far stand
                return
            self.samples.append((time.perf_counter() - self.t0, rss))

    def stop(self) -> list:
        self._stop_event.set()
        self.join()
        return self.samples


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def write_record(path: pathlib.Path, n_scans: int, segment: int, workers: int) -> float:
    """Simulate ``n_scans`` scans in segments on a local cluster and append them to a Zarr record; seconds."""
    proc = scenarios.scenario_matrix()["no_change"].process
    writer = io.ZarrWriter(path, centres=proc.centres, bin_width=proc.bin_width, scan_interval=proc.ts,
                           mode="overwrite")
    sizes = [min(segment, n_scans - a) for a in range(0, n_scans, segment)]
    t = time.perf_counter()
    with cluster.connect(workers=workers) as client:
        results: dict = {}
        nxt = 0
        for i, (y, u) in cluster.map_unordered(client, _segment, [(k + 1, n) for k, n in enumerate(sizes)]):
            results[i] = (y, u)
            if nxt not in results:
                continue
            while nxt in results:  # appended in order; at most a few segments wait here
                y, u = results.pop(nxt)
                writer.append(y, u, (writer.n_scans + np.arange(y.shape[0])) * proc.ts)
                nxt += 1
            print(f"\r  wrote {writer.n_scans:,} of {n_scans:,} scans ({time.perf_counter() - t:.0f} s)", end="",
                  file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return time.perf_counter() - t


def trained_monitor() -> cdmpm.MismatchMonitor:
    """A monitor trained on 4,000 scans of normal operation (seed 0, not a segment of the record)."""
    scen = scenarios.scenario_matrix()["no_change"]
    sim = scen.run(0, n_samples=4000)
    proc = scen.process
    mon = cdmpm.MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    return mon.fit(sim.y, sim.u)


def score_on(mon, rec, workers: int, scans: int, every: float = 30.0) -> dict:
    """Score the first ``scans`` scans of the record on a fresh local cluster of ``workers`` processes; the
    largest worker's resident set is sampled every ``every`` seconds."""
    y, u, ts = rec.y[:scans], rec.u[:scans], rec.ts[:scans]
    with cluster.connect(workers=workers) as client:
        client.run(lambda: __import__("cdmpm.monitor"))  # the import is the cluster's start, not the scoring
        cpu0 = sum(client.run(_cpu_seconds).values())
        sampler = _MemorySampler(client, every)
        t = time.perf_counter()
        sampler.start()
        rep = mon.score(y, u, ts=ts, client=client, progress=True)
        dt = time.perf_counter() - t
        samples = sampler.stop()
        cpu = sum(client.run(_cpu_seconds).values()) - cpu0
        peaks = client.run(_peak_rss_mb)
    # The CPU the workers got: on a shared machine, other processes' load shows as utilisation below 1.
    return {"workers": workers, "windows": len(rep), "seconds": dt, "windows_per_s": len(rep) / dt,
            "peak_mb": max(peaks.values()), "client_peak_mb": _peak_rss_mb(), "report": rep,
            "utilisation": cpu / (dt * workers), "windows_per_cpu_s": len(rep) / cpu, "rss": samples}


def conversion_speed(rec, tmp: pathlib.Path, n: int = 20_000) -> None:
    """``cdmpm convert`` of NPZ and CSV exports of ``n`` scans, against the in-memory CSV reader."""
    from cdmpm.convert import convert

    n = min(n, rec.n_scans)
    y, u = np.asarray(rec.y[:n]), np.asarray(rec.u[:n])
    io.save_data(tmp / "seg.npz", io.CDData(y, u, 12.0, rec.centres, rec.bin_width, rec.valid_bins))
    for name, x in (("y", y), ("u", u)):
        np.savetxt(tmp / f"{name}.csv", x, delimiter=",", fmt="%.17g")
    t = time.perf_counter()
    convert(tmp / "seg.npz", tmp / "npz.zarr")
    t_npz = time.perf_counter() - t
    t = time.perf_counter()
    convert(tmp / "y.csv", tmp / "csv.zarr", u=tmp / "u.csv", centres=rec.centres, bin_width=rec.bin_width,
            scan_interval=12.0)
    t_csv = time.perf_counter() - t
    t = time.perf_counter()
    io.load_csv(tmp / "y.csv", tmp / "u.csv", ts=12.0, centres=rec.centres, bin_width=rec.bin_width)
    t_load = time.perf_counter() - t
    mb = (tmp / "y.csv").stat().st_size / 1e6
    print(f"conversion of {n:,} scans x {y.shape[1]} bins: NPZ -> Zarr {t_npz:.2f} s ({n / t_npz:,.0f} scans/s); "
          f"CSV ({mb:.0f} MB) -> Zarr {t_csv:.2f} s ({n / t_csv:,.0f} scans/s); cdmpm.io.load_csv of the same "
          f"CSV in memory {t_load:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a month (30 days) instead of a year")
    ap.add_argument("--days", type=float, help="days of scans every 12 s (default 365, --quick 30)")
    ap.add_argument("--score-days", type=float, help="score only the first D days (default: the whole record)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local worker counts to score on")
    ap.add_argument("--segment", type=int, default=20_000, help="scans per simulated segment")
    ap.add_argument("--store", help="the Zarr record (default: a temporary folder, removed at the end); an "
                                    "existing record of the right length is reused")
    ap.add_argument("--no-convert", action="store_true", help="skip the conversion timings")
    ap.add_argument("--every", type=float, default=30.0, help="seconds between samples of the workers' memory")
    args = ap.parse_args()
    days = args.days if args.days is not None else (30 if args.quick else 365)
    n_scans = int(round(days * SCANS_PER_DAY))
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="cdmpm-loop-year-"))
    store = pathlib.Path(args.store) if args.store else tmp / "loop.zarr"
    try:
        reuse = store.exists() and io.open_zarr(store).n_scans == n_scans
        print(f"record: {days:g} days, {n_scans:,} scans of 222 bins and 74 actuators "
              f"({n_scans * (222 + 74 + 1) * 8 / 1e9:.2f} GB as float64) at {store}")
        if reuse:
            print("  reusing the existing record")
        else:
            dt = write_record(store, n_scans, args.segment, max(args.workers))
            print(f"  simulated and written in {dt:.0f} s ({n_scans / dt:,.0f} scans/s, on {max(args.workers)} "
                  f"workers); the client's peak memory so far {_peak_rss_mb():.0f} MB")
        rec = io.open_zarr(store)
        size = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())
        print(f"  store on disk: {size / 1e9:.2f} GB, chunks of {rec.y.chunks[0][0]} scans")
        if not args.no_convert:
            conversion_speed(rec, tmp)
        mon = trained_monitor()
        scans = n_scans if args.score_days is None else min(n_scans, int(round(args.score_days * SCANS_PER_DAY)))
        results = []
        for w in args.workers:
            r = score_on(mon, rec, w, scans, args.every)
            results.append(r)
            print(f"{w} worker(s): {r['windows']:,} windows of {scans:,} scans in {r['seconds']:.1f} s = "
                  f"{r['windows_per_s']:.2f} windows/s; peak memory per worker {r['peak_mb']:.0f} MB "
                  f"(client {r['client_peak_mb']:.0f} MB); the workers' CPU {r['utilisation']:.0%} of "
                  f"{w} core(s), {r['windows_per_cpu_s']:.1f} windows per CPU second; load average "
                  f"{os.getloadavg()[0]:.1f}")
            if r["rss"]:
                share = r["windows"] / r["seconds"]
                print("  largest worker's resident set during the run (MB), at about N windows done: " + ", ".join(
                    f"{t * share:,.0f}: {mb:.0f}" for t, mb in r["rss"]))
        first = results[0]
        for r in results[1:]:
            same = all(np.array_equal(getattr(first["report"], c), getattr(r["report"], c),
                                      equal_nan=getattr(first["report"], c).dtype.kind == "f")
                       for c in first["report"].columns)
            print(f"throughput ratio {r['workers']} / {first['workers']} workers: "
                  f"{r['windows_per_s'] / first['windows_per_s']:.2f}x (target >= 1.8x for 2 / 1); "
                  f"reports identical: {same}")
        print(f"(machine: {os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at the end)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
