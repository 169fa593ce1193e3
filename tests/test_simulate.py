"""Tests of the plant simulator: dynamics against plain references, schedules, noise, realism, reproducibility."""

from __future__ import annotations

import cdmpm
import numpy as np
import pytest
from cdmpm import NoiseModel, PlantChange, Realism, simulate
from cdmpm.errors import DimensionError, ParameterError
from scipy import signal


@pytest.fixture(scope="module")
def small():
    """A small plant (30 bins, 10 actuators) so reference loops stay quick."""
    return cdmpm.CDProcess(
        n_bins=30,
        centres=cdmpm.uniform_centres(10, 3),
        bin_width=20.0,
        spatial=cdmpm.SpatialParams(0.4, 150.0, 0.1, 1.5),
        pole=0.8,
        delay=2,
        ts=12.0,
        p=10,
        noise=NoiseModel((1.0, -0.6), (1.0, 0.4), 0.01),
    )


def _reference_plant(proc, u, G_t=None, pole_t=None, delay_t=None):
    """y_i(t) = h/(1 - f q^-1) [G u(t-d)]_i by the textbook recursion, with optional per-sample parameters."""
    T = u.shape[0]
    x = np.zeros(proc.n_bins)
    out = np.zeros((T, proc.n_bins))
    for t in range(T):
        G = proc.G if G_t is None else G_t[t]
        f = proc.pole if pole_t is None else pole_t[t]
        d = proc.delay if delay_t is None else delay_t[t]
        ud = u[t - d] if t >= d else np.zeros(proc.n_actuators)
        x = f * x + (1 - f) * (G @ ud)
        out[t] = x
    return out


def test_open_loop_matches_lfilter(small):
    sim = simulate(small, 200, controller=None, noise=NoiseModel.white(0.0), seed=4)
    w = sim.u @ small.G.T
    ref = signal.lfilter([0.0, 0.0, 1 - small.pole], [1.0, -small.pole], w, axis=0)
    assert np.allclose(sim.y, ref, atol=1e-12)
    assert sim.solver is None and not any(a.any() for a in sim.active.values())
    assert np.allclose(sim.u.std(), 1.0, atol=0.05)  # default white input, unit std


def test_given_inputs_and_input_std(small):
    u = np.random.default_rng(0).normal(size=(50, 10))
    sim = simulate(small, 50, controller=None, inputs=u, noise=NoiseModel.white(0.0))
    assert np.array_equal(sim.u, u)
    quiet = simulate(small, 50, controller=None, input_std=0.0, noise=NoiseModel.white(0.0))
    assert not quiet.u.any() and not quiet.y.any()


def test_noise_is_the_filtered_innovation(small):
    sim = simulate(small, 500, controller=None, input_std=0.0, seed=1)
    assert np.allclose(sim.v, signal.lfilter([1.0, -0.6], [1.0, 0.4], sim.e, axis=0), atol=1e-12)
    assert np.allclose(sim.y, sim.v)
    assert sim.e.std() == pytest.approx(0.1, rel=0.05)


def test_spatial_correlation_of_the_innovation(small):
    noise = NoiseModel.white(0.04, rho=0.6)
    e = simulate(small, 3000, controller=None, input_std=0.0, noise=noise, seed=2).e
    assert e.var() == pytest.approx(0.04, rel=0.05)
    lag1 = np.mean(e[:, 1:] * e[:, :-1]) / e.var()
    assert lag1 == pytest.approx(0.6, abs=0.03)
    lag2 = np.mean(e[:, 2:] * e[:, :-2]) / e.var()
    assert lag2 == pytest.approx(0.36, abs=0.03)


def test_gradual_noise_change_is_a_direct_form_recursion(small):
    after = NoiseModel((1.0, 0.7, 0.2), (1.0, -0.5), 0.02)
    ch = PlantChange("noise", 40, value=after, ramp=50)
    sim = simulate(small, 150, controller=None, input_std=0.0, changes=[ch], seed=3)
    P = sim.plant
    assert P.noise_index[39] == 0 and P.noise_index[90] == 1 and P.noise_index[65] == pytest.approx(0.5)
    assert np.allclose(P.noise_num[65], [1.0, 0.05, 0.1]) and np.allclose(P.noise_den[65], [1.0, -0.05, 0.0])
    assert P.noise_variance[65] == pytest.approx(0.015)
    # The per-sample recursion, written out.
    e, num, den = sim.e, P.noise_num, P.noise_den
    v = np.zeros_like(e)
    for t in range(e.shape[0]):
        for k in range(num.shape[1]):
            if t - k >= 0:
                v[t] += num[t, k] * e[t - k]
                if k:
                    v[t] -= den[t, k] * v[t - k]
    assert np.allclose(sim.v, v, atol=1e-12)
    assert P.noise_at(149) == after


def test_unstable_noise_ramp_is_refused(small):
    # Both ends are stable (NoiseModel checks), but the coefficient average of these two cubics is not.
    a = NoiseModel((1.0,), (1.0, 0.83, 0.95, 0.39), 0.01)
    b = NoiseModel((1.0,), (1.0, -2.1, 1.84, -0.56), 0.01)
    assert np.max(np.abs(np.roots((np.array(a.den) + b.den) / 2))) > 1
    with pytest.raises(ParameterError, match="noise ramp"):
        simulate(small, 100, controller=None, noise=a, changes=[PlantChange("noise", 10, value=b, ramp=50)])


def test_spatial_and_temporal_changes_follow_the_schedule(small):
    changes = [
        PlantChange("width", 20, factor=1.5, ramp=10),
        PlantChange("gain", 30, value=0.5),
        PlantChange("pole", 40, value=0.9, ramp=20),
        PlantChange("delay", 50, offset=1),
        PlantChange("width", 70, offset=-10.0),
    ]
    sim = simulate(small, 100, controller=None, noise=NoiseModel.white(0.0), changes=changes, seed=5)
    P = sim.plant
    assert P.width[19] == 150 and P.width[20] == 150 and P.width[25] == pytest.approx(187.5) and P.width[30] == 225
    assert P.width[69] == 225 and P.width[70] == 215
    assert P.gain[29] == 0.4 and P.gain[30] == 0.5
    assert P.pole[50] == pytest.approx(0.85) and P.pole[60] == pytest.approx(0.9)
    assert P.delay[49] == 2 and P.delay[50] == 3
    G_t = [
        cdmpm.response_matrix(P.spatial_at(t), small.n_bins, small.centres, small.bin_width, small.p)
        for t in range(100)
    ]
    ref = _reference_plant(small, sim.u, G_t, P.pole, P.delay)
    assert np.allclose(sim.y, ref, atol=1e-12)
    assert P.process_at(small, 99).spatial.width == 215


def test_time_constant_ramps_linearly_in_tp(small):
    tp0 = small.time_constant
    sim = simulate(
        small, 60, controller=None, changes=[PlantChange("time_constant", 10, factor=2.0, ramp=20)], seed=0
    )
    tp = -small.ts / np.log(sim.plant.pole)
    assert tp[5] == pytest.approx(tp0) and tp[20] == pytest.approx(1.5 * tp0) and tp[40] == pytest.approx(2 * tp0)


def test_warmup_is_dropped_and_changes_count_after_it(small):
    full = simulate(small, 120, warmup=0, seed=7, controller=None, changes=[PlantChange("gain", 80, value=0.6)])
    cut = simulate(small, 100, warmup=20, seed=7, controller=None, changes=[PlantChange("gain", 60, value=0.6)])
    assert cut.y.shape == (100, 30) and cut.warmup == 20
    assert np.array_equal(full.y[20:], cut.y) and np.array_equal(full.plant.gain[20:], cut.plant.gain)


def test_same_seed_same_data_and_shared_noise(small):
    a = simulate(small, 80, seed=11)
    b = simulate(small, 80, seed=11)
    c = simulate(small, 80, seed=12)
    assert np.array_equal(a.y, b.y) and np.array_equal(a.u, b.u)
    assert not np.array_equal(a.y, c.y)
    # Open and closed loop with one seed see the same noise.
    o = simulate(small, 80, seed=11, controller=None)
    assert np.array_equal(o.v, a.v)


def test_closed_loop_reduces_a_static_disturbance(small):
    dist = 0.5 * np.sin(2 * np.pi * np.arange(30) / 30)
    sim = simulate(small, 150, disturbance=dist, noise=NoiseModel.white(0.0))
    assert np.abs(sim.y[-1]).max() < 0.6 * np.abs(dist).max()
    assert np.allclose(sim.y[0], dist)  # nothing acts before the delay


def test_disturbance_shapes(small):
    quiet = NoiseModel.white(0.0)
    d2 = np.zeros((40, 30))
    d2[10:] = 1.0
    sim = simulate(small, 40, controller=None, input_std=0.0, noise=quiet, disturbance=d2)
    assert np.array_equal(sim.y, d2)
    sim = simulate(small, 40, controller=None, input_std=0.0, noise=quiet, disturbance=d2, warmup=5)
    assert np.array_equal(sim.y, d2)  # an (N, m) disturbance starts after warmup
    with pytest.raises(DimensionError, match="disturbance"):
        simulate(small, 40, disturbance=np.zeros((39, 30)))
    with pytest.raises(DimensionError, match="disturbance"):
        simulate(small, 40, disturbance=np.zeros(29))


def test_realism_nan_bins_and_missing_scans(small):
    r = Realism(dead_bins=(5,), edge_bins=2, missing_scans=(10, 11), missing_scan_rate=0.1)
    sim = simulate(small, 200, realism=r, seed=3)
    cols = np.isnan(sim.y).all(axis=0)
    assert list(np.flatnonzero(cols)) == [0, 1, 5, 28, 29]
    assert np.array_equal(sim.valid_bins, ~cols)
    rows = np.isnan(sim.y[:, sim.valid_bins]).all(axis=1)
    assert rows[10] and rows[11] and 5 < rows.sum() < 45
    # The controller holds its profile on a missing scan.
    missing = np.flatnonzero(rows)
    assert all(np.array_equal(sim.u[t], sim.u[t - 1]) for t in missing if t > 0)
    assert np.isfinite(sim.u).all()


def test_realism_actuators(small):
    r = Realism(quantisation=0.05, deadband=0.02, stuck_actuators=((3, 30),))
    sim = simulate(small, 120, realism=r, seed=2, disturbance=0.3 * np.sin(np.arange(30) / 4))
    assert np.allclose(sim.u / 0.05, np.round(sim.u / 0.05))
    assert np.all(sim.u[30:, 3] == sim.u[29, 3])
    step = np.abs(np.diff(sim.u, axis=0))
    assert np.all((step == 0) | (step > 0.02 - 1e-12))
    assert not np.array_equal(sim.u, sim.u_command)
    # The plant sees the applied profile.
    assert np.allclose(sim.y, _reference_plant(small, sim.u) + sim.v + 0.3 * np.sin(np.arange(30) / 4))


@pytest.mark.parametrize(
    "kwargs, exc, name",
    [
        ({"n_samples": 0}, ParameterError, "n_samples"),
        ({"warmup": -1}, ParameterError, "warmup"),
        ({"inputs": np.zeros((10, 10))}, ParameterError, "inputs"),
        ({"controller": None, "inputs": np.zeros((10, 9))}, DimensionError, "inputs"),
        ({"controller": "mpc"}, TypeError, "controller"),
        ({"noise": (1.0,)}, TypeError, "noise"),
        ({"changes": ["width"]}, TypeError, "changes"),
        ({"realism": Realism(dead_bins=(99,))}, ParameterError, "dead_bins"),
        ({"realism": Realism(stuck_actuators=((12, 0),))}, ParameterError, "stuck_actuators"),
        ({"changes": [PlantChange("width", 0, value=-5.0)]}, ParameterError, "width"),
        ({"changes": [PlantChange("delay", 0, offset=-2)]}, ParameterError, "delay"),
    ],
)
def test_simulate_validates_arguments(small, kwargs, exc, name):
    kwargs = {"n_samples": 10, **kwargs}
    n = kwargs.pop("n_samples")
    with pytest.raises(exc, match=name):
        simulate(small, n, **kwargs)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"parameter": "speed", "start": 0, "value": 1.0}, "parameter"),
        ({"parameter": "width", "start": -1, "value": 1.0}, "start"),
        ({"parameter": "width", "start": 0}, "exactly one"),
        ({"parameter": "width", "start": 0, "value": 1.0, "factor": 2.0}, "exactly one"),
        ({"parameter": "delay", "start": 0, "value": 3, "ramp": 10}, "step"),
        ({"parameter": "delay", "start": 0, "value": 2.5}, "whole number"),
        ({"parameter": "noise", "start": 0, "factor": 2.0}, "NoiseModel"),
        ({"parameter": "width", "start": 0, "value": float("nan")}, "value"),
    ],
)
def test_plant_change_validation(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        PlantChange(**kwargs)


def test_plant_change_dict_round_trip():
    for ch in (
        PlantChange("width", 8000, factor=1.5, ramp=300),
        PlantChange("delay", 5, offset=1),
        PlantChange("noise", 6000, value=NoiseModel((1.0, 0.7), (1.0, -0.5), 0.01, 0.2), ramp=300),
    ):
        assert PlantChange.from_dict(ch.to_dict()) == ch
    assert PlantChange("noise", 1, value=NoiseModel()).part == "noise"
    assert PlantChange("delay", 1, value=3).part == "temporal"


def test_to_npz_refuses_to_overwrite(small, tmp_path):
    sim = simulate(small, 20, seed=0)
    path = tmp_path / "data.npz"
    sim.to_npz(path)
    with pytest.raises(FileExistsError):
        sim.to_npz(path)
    sim.to_npz(path, overwrite=True)
    with np.load(path) as z:
        assert np.array_equal(z["y"], sim.y) and float(z["bin_width"]) == 20.0
        assert {"y", "u", "ts", "centres", "bin_width", "valid_bins"} <= set(z.files)


def test_progress_bar_runs(small, capsys):
    simulate(small, 150, progress=True)
