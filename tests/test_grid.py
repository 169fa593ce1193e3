"""The condition-grid study (cdmpm.grid): the cached two-stage study measures exactly the monitor a user runs."""

import json
import pathlib

import numpy as np
import pytest
from cdmpm import MismatchMonitor, grid, scenarios


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    cache = tmp_path_factory.mktemp("grid")
    results = grid.run_grid(["reference"], ["no_change", "gain_x1.5"], [0], cache_dir=cache)
    return cache, results


def test_cached_study_equals_the_monitor_run_directly(cached):
    cache, _ = cached
    scen = scenarios.condition_grid()["reference"]["gain_x1.5"]
    sim = scen.run(0)
    a, b = scen.training
    proc = scen.process
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay).fit(sim.y[a:b],
                                                                                             sim.u[a:b])
    direct = mon.score(sim.y[b:], sim.u[b:], t0=b)
    rec = grid.load_record(grid.cache_path(cache, "reference", "gain_x1.5", 0))
    mon2 = grid._monitor(scen)
    setup = mon2._setup()
    mon2._fit_rows(rec["train_end"], rec["train_rows"], rec["identifier"], setup)
    replay, _ = mon2._report(rec["score_end"], np.full(len(rec["score_end"]), np.nan), rec["score_rows"],
                             setup.votes.start(setup.parts), setup)
    np.testing.assert_array_equal(direct.end, replay.end)
    for name in ("p_temporal", "p_spatial", "p_noise", "s_spatial"):
        # Windows before the change come from the no-change run of the same seed: the same scans, the same bits.
        np.testing.assert_array_equal(getattr(direct, name), getattr(replay, name), err_msg=name)


def test_grid_results_and_table(cached, tmp_path):
    cache, results = cached
    assert [(r["condition"], r["scenario"], r["seed"]) for r in results] == [("reference", "no_change", 0),
                                                                               ("reference", "gain_x1.5", 0)]
    table = grid.summarise(results)
    assert table[("reference", "no_change")]["false_process"] == 0.0
    gain = table[("reference", "gain_x1.5")]
    assert gain["detected"] >= 0.8 and gain["wrong_part"] == 0.0
    text = grid.format_summary(table)
    assert "worst condition per measure" in text and "gain_x1.5" in text
    path = grid.write_csv(tmp_path / "grid.csv", results)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("condition,scenario,seed") and len(lines) == 3
    # Scoring again from the cache only gives the same results.
    again = grid.run_grid(["reference"], ["no_change", "gain_x1.5"], [0], cache_dir=cache, identify=False)
    assert json.dumps(again) == json.dumps(results)  # (NaN rates where a run has no such windows)


def test_unknown_condition_and_identification_options_are_refused(cached, tmp_path):
    with pytest.raises(ValueError, match="rho=0.9"):
        grid.run_grid(["rho=0.9"], None, [0], cache_dir=tmp_path)
    cache, _ = cached
    with pytest.raises(ValueError, match="window"):
        grid.run_grid(["reference"], ["no_change"], [0], cache_dir=cache, options={"window": 200}, identify=False)


# -- the full grid, on demand (about 45 minutes on 2 cores the first time; the cache makes later runs quick) -----

_CACHE = pathlib.Path(__file__).resolve().parents[1] / ".cache" / "grid"


@pytest.fixture(scope="module")
def full_grid():
    results = grid.run_grid(None, None, range(20), cache_dir=_CACHE, jobs=2)
    return grid.summarise(results)


def _rates(table, key, cases):
    return {k: m[key] for k, m in table.items() if k[1] in cases and key in m}


_NORMAL = ("no_change", "noise_change", "gain_x1.5", "width_x1.5", "time_constant_x2", "delay_plus_1",
           "noise_and_width")
_PROCESS = ("gain_x1.5", "width_x1.5", "time_constant_x2", "delay_plus_1", "noise_and_width")


@pytest.mark.slow
def test_grid_false_process_alarms(full_grid):
    rates = _rates(full_grid, "false_process", _NORMAL)
    assert np.mean(list(rates.values())) <= 0.01 and max(rates.values()) <= 0.03, rates


@pytest.mark.slow
def test_grid_false_noise_alarms(full_grid):
    rates = _rates(full_grid, "false_noise", _NORMAL)
    assert np.mean(list(rates.values())) <= 0.01, rates


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured: 0.26 process alarms after a noise change from the low-pass filter "
                                       "(temporal features move with the noise model; docs/monitoring.md)")
def test_grid_noise_change_raises_no_process_alarm(full_grid):
    rates = _rates(full_grid, "wrong_part", ("noise_change",))
    assert max(rates.values()) <= 0.02, rates


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured: wrong-part alarms up to 0.39 in the low-pass condition "
                                       "(docs/monitoring.md)")
def test_grid_wrong_part_alarms(full_grid):
    rates = _rates(full_grid, "wrong_part", _PROCESS)
    assert max(rates.values()) <= 0.05, rates


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured: detection 0.88 averaged over the grid; gain x1.5 and delay + 1 "
                                       "miss windows, training on 2000 scans most (docs/monitoring.md)")
def test_grid_detection(full_grid):
    det = _rates(full_grid, "detected", _PROCESS + ("noise_change",))
    worst = _rates(full_grid, "detected_min", _PROCESS + ("noise_change",))
    assert np.mean(list(det.values())) >= 0.95 and min(worst.values()) >= 0.8, (det, worst)


def test_identification_options_get_their_own_fingerprint(tmp_path):
    opts = {"operating_point": "window"}
    results = grid.run_grid(["reference"], ["no_change"], [0], cache_dir=tmp_path, identify_options=opts)
    assert len(results) == 1
    path = grid.cache_path(tmp_path, "reference", "no_change", 0)
    assert grid.load_record(path, identify_options=opts)["identifier"].offsets_ is None
    with pytest.raises(ValueError, match="other settings"):
        grid.load_record(path)  # the defaults identify otherwise: never mixed up
    # A setting added later keeps the caches of its default valid, and its other values get their own.
    assert grid._fingerprint({"noise_prior": False}) == grid._fingerprint()  # (the default since 0.7)
    assert grid._fingerprint({"noise_prior": True}) != grid._fingerprint()


def test_a_run_of_any_scenario_is_cached_and_replayed_as_the_monitor_scores_it(tmp_path):
    # A scenario the grid does not hold (its change at 4600, not the matrix's 5000): the cached windows before the
    # change come from its no-change run, and the replay is the monitor's own report bit for bit.
    import dataclasses

    from cdmpm.simulate import PlantChange

    ref = scenarios.condition_grid()["reference"]["no_change"]
    base = dataclasses.replace(ref, name="short", n_samples=5600)
    changed = dataclasses.replace(base, name="short_gain", changes=(PlantChange("gain", 4600, factor=1.5, ramp=300),))
    rec0 = grid.identify_run(base, 0, tmp_path / "base.npz")
    rec = grid.identify_run(changed, 0, tmp_path / "gain.npz", reuse=rec0)
    assert (tmp_path / "gain.npz").exists()
    sim = changed.run(0)
    proc = changed.process
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay).fit(sim.y[:4000],
                                                                                             sim.u[:4000])
    direct = mon.score(sim.y[4000:], sim.u[4000:], t0=4000)
    _, replay = grid.replay_run(changed, grid.load_record(tmp_path / "gain.npz"))
    np.testing.assert_array_equal(direct.end, replay.end)
    for name in ("p_temporal", "p_spatial", "p_noise", "alarm_spatial"):
        np.testing.assert_array_equal(getattr(direct, name), getattr(replay, name), err_msg=name)
    # Windows that end after the change were identified on the changed run, not copied from the base.
    after = rec["score_end"] > 4600
    assert after.any() and not np.array_equal(
        np.array([r["estimate"].f for r, a in zip(rec["score_rows"], after) if a]),
        np.array([r["estimate"].f for r, a in zip(rec0["score_rows"], after) if a]))
