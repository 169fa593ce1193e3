"""Robustness (issue 5): bad input is refused clearly, odd but valid input works, inputs are left untouched,
generated inputs never crash the core, results are bit-identical, streaming memory stays flat.

The dead-bins-and-missing-scans accuracy check of Example 1 lives in
``tests/test_identify.py::test_dead_bins_and_missing_scans_are_left_out``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap
import time

import cdmpm
import numpy as np
import pytest
from cdmpm import (
    CDProcess,
    ClosedLoopIdentifier,
    MismatchMonitor,
    MPCConfig,
    NoiseModel,
    SpatialParams,
    _core,
    identify,
    simulate,
)
from cdmpm import io as cio
from cdmpm.cli import main as cli_main
from cdmpm.errors import (
    CdmpmError,
    DataError,
    DimensionError,
    NotIdentifiableError,
    ParameterError,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

# A small process (12 bins, 4 actuators) keeps every call in milliseconds.
SMALL = {"na": 2, "nb": 6, "p": 6}
MON = dict(window=80, step=20, identifier=cdmpm.WindowIdentifier(**SMALL),
           features={"temporal": cdmpm.TemporalFeatures(n_lags=10, n_nonparametric=5)},
           detector=cdmpm.PartDetector(n_resample=50))


def _parts(**changes):
    """MON with some parts' parameters changed: ``identifier__na=-1``, ``detector__nu=0``, ..."""
    mon = MismatchMonitor(centres=[0.0], bin_width=1.0, **copy.deepcopy(MON)).set_params(**changes)
    return {k: mon.get_params(deep=False)[k] for k in (*MON, "votes")}


@pytest.fixture(scope="module")
def proc():
    return CDProcess(12, cdmpm.uniform_centres(4, 3), 20.0, SpatialParams(0.4, 60.0, 0.1, 1.5), 0.8, delay=1, p=6,
                     noise=NoiseModel.white(0.01))


@pytest.fixture(scope="module")
def data(proc):
    return simulate(proc, 400, controller=None, input_std=1.0, seed=1)


@pytest.fixture(scope="module")
def kw(proc):
    return dict(centres=proc.centres, bin_width=proc.bin_width, delay=1, **SMALL)


@pytest.fixture(scope="module")
def monitor(proc, data):
    return MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=1, **MON).fit(data.y[:300],
                                                                                              data.u[:300])


def _raises(fn, exc, *words):
    """``fn()`` raises ``exc`` (never a PanicException, a BaseException) with every word in its message."""
    try:
        fn()
    except BaseException as e:  # noqa: BLE001 - a PanicException must be seen, not slip through
        assert isinstance(e, exc), f"expected {exc}, got {type(e).__name__}: {e}"
        msg = str(e)
        assert "\n" not in msg.strip() or isinstance(e, OSError), f"multi-line message: {msg!r}"
        for w in words:
            assert w in msg, f"{w!r} not in the message {msg!r}"
        return e
    raise AssertionError(f"no exception; expected {exc}")


# -- the battery of bad inputs ----------------------------------------------------------------------------------------

def _identify_cases(y, u, kw):
    cen = kw["centres"]
    m = y.shape[1]
    inf_y = y.copy()
    inf_y[3, 2] = np.inf
    return [
        ("y 1-d", lambda: identify(y[:, 0], u, **kw), DimensionError, ["y", "(400,)"]),
        ("y 3-d", lambda: identify(y[None], u, **kw), DimensionError, ["y", "shape"]),
        ("y empty", lambda: identify(y[:0], u[:0], **kw), DimensionError, ["y", "empty"]),
        ("y inf", lambda: identify(inf_y, u, **kw), ParameterError, ["y", "infinite"]),
        ("y str", lambda: identify("y", u, **kw), TypeError, ["y"]),
        ("y complex", lambda: identify(y + 0j, u, **kw), TypeError, ["y", "complex"]),
        ("y object", lambda: identify(np.array([[1.0, None]]), u, **kw), TypeError, ["y", "object"]),
        ("y ragged", lambda: identify([[1.0, 2.0], [3.0]], u, **kw), DimensionError, ["y"]),
        ("scans differ", lambda: identify(y[:-1], u, **kw), DimensionError, ["399", "400"]),
        ("centres short", lambda: identify(y, u, **{**kw, "centres": cen[:-1]}), DimensionError, ["centres", "3"]),
        ("centres NaN", lambda: identify(y, u, **{**kw, "centres": np.r_[cen[:-1], np.nan]}), ParameterError,
         ["centres", "NaN"]),
        ("centres 2-d", lambda: identify(y, u, **{**kw, "centres": cen[None]}), DimensionError, ["centres"]),
        ("bin_width 0", lambda: identify(y, u, **{**kw, "bin_width": 0}), ParameterError, ["bin_width", "0"]),
        ("bin_width NaN", lambda: identify(y, u, **{**kw, "bin_width": np.nan}), ParameterError, ["bin_width"]),
        ("bin_width str", lambda: identify(y, u, **{**kw, "bin_width": "20"}), TypeError, ["bin_width"]),
        ("delay 0", lambda: identify(y, u, **{**kw, "delay": 0}), ParameterError, ["delay", "0"]),
        ("delay 1.5", lambda: identify(y, u, **{**kw, "delay": 1.5}), TypeError, ["delay", "1.5"]),
        ("delay > N", lambda: identify(y, u, **{**kw, "delay": 10**9}), ParameterError, ["delay"]),
        ("na -1", lambda: identify(y, u, **{**kw, "na": -1}), ParameterError, ["na", "-1"]),
        ("nb > N", lambda: identify(y, u, **{**kw, "nb": 10**6}), ParameterError, ["nb"]),
        ("p 1", lambda: identify(y, u, **{**kw, "p": 1}), ParameterError, ["p", "1"]),
        ("p huge", lambda: identify(y, u, **{**kw, "p": 10**7}), ParameterError, ["p"]),
        ("n_iter 0", lambda: identify(y, u, **{**kw, "n_iter": 0}), ParameterError, ["n_iter"]),
        ("tol -1", lambda: identify(y, u, **{**kw, "tol": -1}), ParameterError, ["tol"]),
        ("regularization", lambda: identify(y, u, **{**kw, "regularization": "ridge"}), ParameterError,
         ["regularization", "ridge"]),
        ("backend", lambda: identify(y, u, **{**kw, "backend": "c"}), ParameterError, ["backend", "'c'"]),
        ("valid_bins short", lambda: identify(y, u, **{**kw, "valid_bins": np.ones(m - 1, bool)}), DimensionError,
         ["valid_bins", f"({m},)"]),
        ("valid_bins none", lambda: identify(y, u, **{**kw, "valid_bins": np.zeros(m, bool)}),
         NotIdentifiableError, ["valid bins"]),
        ("all NaN", lambda: identify(np.full_like(y, np.nan), u, **kw), NotIdentifiableError, ["valid bins"]),
        ("u constant", lambda: identify(y, np.ones_like(u), **kw), NotIdentifiableError, ["u", "constant"]),
        ("y constant", lambda: identify(np.ones_like(y), u, **kw), NotIdentifiableError, ["y", "constant"]),
        ("too short", lambda: identify(y[:5], u[:5], **kw), ParameterError, ["scans"]),
        ("every other scan missing",
         lambda: identify(np.where((np.arange(len(y)) % 2 == 0)[:, None], np.nan, y), u, **kw),
         NotIdentifiableError, ["usable scans"]),
        ("estimator without centres", lambda: ClosedLoopIdentifier().fit(y, u), ParameterError,
         ["centres", "bin_width"]),
        ("estimator bad delay", lambda: ClosedLoopIdentifier(**{**kw, "delay": 0}).fit(y, u), ParameterError,
         ["delay"]),
        ("estimator unknown param", lambda: ClosedLoopIdentifier().set_params(gain=1), ParameterError, ["gain"]),
    ]


def test_identify_refuses_bad_input(data, kw):
    for name, fn, exc, words in _identify_cases(data.y, data.u, kw):
        try:
            _raises(fn, exc, *words)
        except AssertionError as e:
            raise AssertionError(f"case {name!r}: {e}") from None


# Arguments identify once let through (a wrong exception type or a silent wrong answer).
def test_identify_init_spatial_must_be_spatial_params(data, kw):
    _raises(lambda: identify(data.y, data.u, **kw, init_spatial=(0.3, 60, 0.2, 4)), TypeError, "init_spatial")


def test_identify_tol_must_be_a_number(data, kw):
    _raises(lambda: identify(data.y, data.u, **kw, tol="small"), (TypeError, ParameterError), "tol")


def test_identify_valid_bins_must_be_boolean(data, kw):
    _raises(lambda: identify(data.y, data.u, **kw, valid_bins=np.full(12, np.nan)), (TypeError, ParameterError),
            "valid_bins")


def test_identify_huge_delay(data, kw):
    _raises(lambda: identify(data.y, data.u, **{**kw, "delay": 2**70}), ParameterError, "delay")


def test_identify_is_unit_free(data, kw):
    """identify works in RMS-normalised units: y in other units scales the gain, nothing else. A power of two
    scales every number exactly, so the results are the same bits; another factor rounds the data, which can move
    the priors' tuning within its stopping rule (1e-9 of the marginal likelihood), and the estimates with it by
    far less than their standard errors."""
    ref = identify(data.y, data.u, **kw)
    for factor in (2.0**-900, 0.5, 2.0**900):
        res = identify(data.y * factor, data.u, **kw)
        np.testing.assert_array_equal(res.c, ref.c * factor)
        assert res.f == ref.f
        np.testing.assert_array_equal(res.a, ref.a)
    for factor in (1e300, 1e-300, 7.5):
        res = identify(data.y * factor, data.u, **kw)
        np.testing.assert_allclose(res.c, ref.c * factor, rtol=1e-6)
        assert res.f == pytest.approx(ref.f, rel=1e-7)
        np.testing.assert_allclose(res.a, ref.a, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(res.c_se, ref.c_se * factor, rtol=1e-5)
        assert res.f_se == pytest.approx(ref.f_se, rel=1e-5)
        assert np.all(np.abs(res.c - ref.c * factor) < 1e-3 * res.c_se)


def test_identify_tiny_scale(data, kw):
    y = data.y * 1e-300
    try:
        res = identify(y, data.u, **kw)
    except CdmpmError:
        return
    assert np.all(np.isfinite(res.c))


def test_model_classes_refuse_bad_input():
    sp = SpatialParams(0.4, 60.0, 0.1, 1.5)
    cases = [
        (lambda: SpatialParams(np.nan, 60, 0, 1), ParameterError, ["gain"]),
        (lambda: SpatialParams("a", 60, 0, 1), TypeError, ["gain"]),
        (lambda: SpatialParams(1j, 60, 0, 1), TypeError, ["gain"]),
        (lambda: SpatialParams(1, np.array([1.0, 2.0]), 0, 1), TypeError, ["width"]),
        (lambda: SpatialParams(1, 0, 0, 1), ParameterError, ["width"]),
        (lambda: SpatialParams(1, 60, 0, -1), ParameterError, ["attenuation"]),
        (lambda: SpatialParams.from_array([1, 2, 3]), ParameterError, ["4 values"]),
        (lambda: SpatialParams.from_array("abcd"), TypeError, ["spatial parameters"]),
        (lambda: NoiseModel((2.0,), (1.0,)), ParameterError, ["num", "monic"]),
        (lambda: NoiseModel((1.0,), (1.0, -1.5)), ParameterError, ["den", "stable"]),
        (lambda: NoiseModel((1.0, -1.5), (1.0,)), ParameterError, ["num", "inversely stable"]),
        (lambda: NoiseModel((), (1.0,)), DimensionError, ["num", "empty"]),
        (lambda: NoiseModel("ab", (1.0,)), TypeError, ["num"]),
        (lambda: NoiseModel(((1.0, 0.2), (1.0, 0.1)), (1.0,)), DimensionError, ["num"]),
        (lambda: NoiseModel((1.0, np.nan), (1.0,)), ParameterError, ["num", "NaN"]),
        (lambda: NoiseModel((1.0, 1j), (1.0,)), TypeError, ["num", "complex"]),
        (lambda: NoiseModel(variance=-1), ParameterError, ["variance"]),
        (lambda: NoiseModel(variance=None), TypeError, ["variance"]),
        (lambda: NoiseModel(rho=1.0), ParameterError, ["rho"]),
        (lambda: NoiseModel(rho=np.array([0.1, 0.2])), TypeError, ["rho"]),
        (lambda: NoiseModel().impulse_response(0), ParameterError, ["n"]),
        (lambda: CDProcess(1.5, [0.0], 20.0, sp, 0.9), TypeError, ["n_bins", "1.5"]),
        (lambda: CDProcess(0, [0.0], 20.0, sp, 0.9), ParameterError, ["n_bins"]),
        (lambda: CDProcess(None, [0.0], 20.0, sp, 0.9), TypeError, ["n_bins"]),
        (lambda: CDProcess(12, [0.0], 20.0, sp, 1.0), ParameterError, ["pole"]),
        (lambda: CDProcess(12, [0.0], 20.0, sp, "0.9"), TypeError, ["pole"]),
        (lambda: CDProcess(12, [0.0], 20.0, (0.4, 60, 0.1, 1.5), 0.9), TypeError, ["spatial"]),
        (lambda: CDProcess(12, [0.0], 20.0, sp, 0.9, noise="white"), TypeError, ["noise"]),
        (lambda: CDProcess(12, [0.0], 20.0, sp, 0.9, delay=0), ParameterError, ["delay"]),
        (lambda: CDProcess(12, [0.0], 20.0, sp, 0.9, p=1), ParameterError, ["p"]),
        (lambda: CDProcess(12, [], 20.0, sp, 0.9), DimensionError, ["centres"]),
        (lambda: CDProcess(12, [np.inf], 20.0, sp, 0.9), ParameterError, ["centres"]),
        (lambda: CDProcess(12, [0.0], -1.0, sp, 0.9), ParameterError, ["bin_width"]),
        (lambda: CDProcess(12, [0.0], 20.0, sp, 0.9, ts=0), ParameterError, ["ts"]),
        (lambda: cdmpm.uniform_centres("a", 3), TypeError, ["n_actuators"]),
        (lambda: cdmpm.uniform_centres(4, 0), ParameterError, ["bins_per_actuator"]),
        (lambda: cdmpm.zone_centres(3, 60.0, 20.0, offset=np.nan), ParameterError, ["offset"]),
        (lambda: cdmpm.zone_centres(3, 60.0, 20.0, shrinkage=1.0), ParameterError, ["shrinkage"]),
        (lambda: cdmpm.spatial_knots(sp, 20.0, -1), ParameterError, ["p"]),
        (lambda: cdmpm.basis_matrices(5, [1.0], "3"), TypeError, ["p"]),
        (lambda: cdmpm.response_matrix(sp, -1, [1.0], 20.0, 3), ParameterError, ["n_bins"]),
        (lambda: cdmpm.knots_to_matrix(np.ones(3), 5, [1.0], p=5), DimensionError, ["c", "p"]),
        (lambda: MPCConfig(q1=-1), ParameterError, ["q1"]),
        (lambda: MPCConfig(q1="a"), TypeError, ["q1"]),
        (lambda: MPCConfig(q1=np.inf), ParameterError, ["q1"]),
        (lambda: MPCConfig(q2=0, q3=0), ParameterError, ["q2", "q3"]),
        (lambda: MPCConfig(horizon=0), ParameterError, ["horizon"]),
        (lambda: MPCConfig(horizon=2.5), TypeError, ["horizon"]),
        (lambda: MPCConfig(horizon=3, control_horizon=5), ParameterError, ["control_horizon"]),
        (lambda: MPCConfig(u_min=1, u_max=0), ParameterError, ["u_min"]),
        (lambda: MPCConfig(du_max=0), ParameterError, ["du_max"]),
        (lambda: MPCConfig(y_target=[0.0, np.nan]), ParameterError, ["y_target"]),
        (lambda: MPCConfig(u_target="abc"), TypeError, ["u_target"]),
    ]
    for fn, exc, words in cases:
        _raises(fn, exc, *words)


def test_simulate_refuses_bad_input(proc):
    cases = [
        (lambda: simulate("plant", 10), TypeError, ["process"]),
        (lambda: simulate(proc, 0), ParameterError, ["n_samples"]),
        (lambda: simulate(proc, 10.5), TypeError, ["n_samples"]),
        (lambda: simulate(proc, 10, warmup=-1), ParameterError, ["warmup"]),
        (lambda: simulate(proc, 10, seed=-1), ParameterError, ["seed"]),
        (lambda: simulate(proc, 10, noise="white"), TypeError, ["noise"]),
        (lambda: simulate(proc, 10, controller="mpc"), TypeError, ["controller"]),
        (lambda: simulate(proc, 10, changes=[1]), TypeError, ["changes"]),
        (lambda: simulate(proc, 10, inputs=np.ones((10, 4))), ParameterError, ["inputs"]),
        (lambda: simulate(proc, 10, controller=None, inputs=np.ones((9, 4))), DimensionError, ["inputs"]),
        (lambda: simulate(proc, 10, controller=None, inputs=np.full((10, 4), np.nan)), ParameterError, ["inputs"]),
        (lambda: simulate(proc, 10, controller=None, input_std=-1), ParameterError, ["input_std"]),
        (lambda: simulate(proc, 10, disturbance=np.ones(5)), DimensionError, ["disturbance"]),
        (lambda: simulate(proc, 10, disturbance=np.full(12, np.inf)), ParameterError, ["disturbance"]),
        (lambda: simulate(proc, 10, realism=cdmpm.Realism(edge_bins=6)), ParameterError, ["edge_bins"]),
        (lambda: simulate(proc, 10, realism=cdmpm.Realism(dead_bins=(12,))), ParameterError, ["dead_bins"]),
        (lambda: simulate(proc, 10, realism=cdmpm.Realism(missing_scans=(10,))), ParameterError,
         ["missing_scans"]),
        (lambda: simulate(proc, 10, realism=cdmpm.Realism(stuck_actuators=((4, 0),))), ParameterError,
         ["stuck_actuators"]),
        (lambda: cdmpm.Realism(missing_scan_rate=1.0), ParameterError, ["missing_scan_rate"]),
        (lambda: cdmpm.PlantChange("colour", 5, value=1.0), ParameterError, ["parameter"]),
        (lambda: cdmpm.PlantChange("gain", 5), ParameterError, ["value"]),
        (lambda: cdmpm.PlantChange("gain", -1, value=1.0), ParameterError, ["start"]),
        (lambda: cdmpm.PlantChange("delay", 5, value=1.5), ParameterError, ["delay"]),
        (lambda: cdmpm.PlantChange("noise", 5, value=0.1), ParameterError, ["noise"]),
        (lambda: simulate(proc, 10, changes=[cdmpm.PlantChange("pole", 2, value=1.5)]), ParameterError, ["pole"]),
    ]
    for fn, exc, words in cases:
        _raises(fn, exc, *words)


def test_monitor_refuses_bad_input(proc, data, monitor):
    y, u = data.y, data.u
    base = dict(centres=proc.centres, bin_width=proc.bin_width, delay=1, **MON)

    def fit(**changes):
        return lambda: MismatchMonitor(**{**base, **changes}).fit(y, u)

    cases = [
        (fit(window=1), ParameterError, ["window"]),
        (fit(window=1000), DataError, ["1000"]),
        (fit(step=0), ParameterError, ["step"]),
        (fit(**_parts(votes__threshold=2)), ParameterError, ["threshold"]),
        (fit(**_parts(detector__inflation=-1)), ParameterError, ["inflation"]),
        (fit(centres=None), TypeError, ["centres"]),
        (fit(bin_width=-1), ParameterError, ["bin_width"]),
        (fit(**_parts(identifier__valid_bins=np.ones(5, bool))), DimensionError, ["valid_bins"]),
        (fit(**_parts(identifier__valid_bins=np.full(12, np.nan))), ParameterError, ["valid_bins", "nan"]),
        (fit(**_parts(identifier__valid_bins=np.ones((3, 4), bool))), DimensionError, ["valid_bins"]),
        (fit(**_parts(identifier__na=-1)), ParameterError, ["na"]),
        (fit(**_parts(identifier__nb="x")), TypeError, ["nb"]),
        (fit(**_parts(identifier__tol="x")), TypeError, ["tol"]),
        (fit(**_parts(detector__nu=0)), ParameterError, ["nu"]),
        (fit(**_parts(detector__rbf_gamma="auto")), ParameterError, ["rbf_gamma"]),
        (fit(**_parts(detector__resampling="bootstrap")), ParameterError, ["resampling"]),
        (fit(**_parts(detector__seed=-1)), ParameterError, ["seed"]),
        (fit(**_parts(identifier__init_spatial=(1, 2, 3, 4))), ParameterError, ["init_spatial"]),
        (fit(**_parts(features__temporal__n_lags=1)), ParameterError, ["n_lags"]),
        (lambda: MismatchMonitor(**base).fit(y, np.ones_like(u)), DataError, ["identifiable windows"]),
        (lambda: MismatchMonitor(**base).fit(np.full_like(y, np.nan), u), DataError, ["identifiable windows"]),
        (lambda: MismatchMonitor(**base).fit(y, u[:, :2]), DimensionError, ["u_train", "2"]),
        (lambda: MismatchMonitor(**base).fit(y[:-1], u), DimensionError, ["y_train", "u_train"]),
        (lambda: MismatchMonitor(**base).score(y, u), ParameterError, ["not fitted"]),
        (lambda: MismatchMonitor(**base).update(y[0], u[0]), ParameterError, ["not fitted"]),
        (lambda: monitor.score(y[:, :10], u), DimensionError, ["y", "10", "12"]),
        (lambda: monitor.score(y[:10], u[:10]), DataError, ["10 scans"]),
        (lambda: monitor.score(y, u, t0="a"), TypeError, ["t0"]),
        (lambda: monitor.score(y, u, t0=-1), ParameterError, ["t0"]),
        (lambda: monitor.score(np.where(np.eye(*y.shape) > 0, np.inf, y), u), ParameterError, ["y", "infinite"]),
        (lambda: monitor.update(y[0], u[0, :2]), DimensionError, ["u", "2"]),
        (lambda: monitor.update(y[:2], u[:3]), DimensionError, ["y", "u"]),
        (lambda: monitor.update(y[None, :2], u[:2]), DimensionError, ["y", "shape"]),
        (lambda: monitor.update(y[0, :5], u[0]), DimensionError, ["y", "5"]),
        (lambda: monitor.update(np.full(12, np.inf), u[0]), ParameterError, ["y", "infinite"]),
        (lambda: monitor.update("scan", u[0]), TypeError, ["y"]),
        (lambda: monitor.update(y[0], u[0], ts="now"), TypeError, ["ts"]),
        (lambda: monitor.update(y[0], u[0], ts=np.inf), ParameterError, ["ts"]),
        (lambda: monitor.reset(t0=-5), ParameterError, ["t0"]),
    ]
    for fn, exc, words in cases:
        _raises(fn, exc, *words)
    monitor.reset()


def test_monitor_scores_unidentifiable_windows_as_such(monitor, data):
    rep = monitor.score(data.y, np.ones_like(data.u))
    assert not rep.identifiable.any()
    assert not (rep.alarm_spatial.any() or rep.alarm_temporal.any() or rep.alarm_noise.any())
    assert set(rep.verdict) == {rep.verdict[0]} and "mismatch" not in rep.verdict[0]


def _saved_monitor(monitor, tmp_path):
    js, nz = monitor.save(tmp_path / "m")
    return js, nz, json.loads(js.read_text())


def test_monitor_load_refuses_corrupt_files(monitor, tmp_path):
    js, nz, doc = _saved_monitor(monitor, tmp_path)
    with np.load(nz) as z:
        arrays = {k: z[k] for k in z.files}
    n = [0]

    def variant(jtext=None, arrs=None, raw=None):
        """A damaged copy; a damaged NPZ gets its hash recorded, so that what is checked is its content."""
        n[0] += 1
        base = tmp_path / f"v{n[0]}"
        if raw is not None:
            base.with_suffix(".npz").write_bytes(raw)
        elif arrs is not None:
            np.savez(base.with_suffix(".npz"), **arrs)
        else:
            shutil.copy(nz, base.with_suffix(".npz"))
        if jtext is None:
            d = json.loads(js.read_text())
            d["npz_sha256"] = hashlib.sha256(base.with_suffix(".npz").read_bytes()).hexdigest()
            jtext = json.dumps(d)
        base.with_suffix(".json").write_text(jtext)
        return base

    def doc_with(fn):
        d = json.loads(json.dumps(doc))
        fn(d)
        return json.dumps(d)

    cases = [
        variant("{not json"),
        variant("[1, 2]"),
        variant(doc_with(lambda d: d.pop("params"))),
        variant(doc_with(lambda d: d.pop("fitted"))),
        variant(doc_with(lambda d: d["params"].update(window="x"))),
        variant(doc_with(lambda d: d["params"].update(bogus=1))),
        variant(doc_with(lambda d: d["params"]["detector"]["spatial"].update(inflation="x"))),
        variant(doc_with(lambda d: d["params"]["detector"].update(alignment={}))),
        variant(doc_with(lambda d: d["params"]["votes"].update(n_recent=0))),
        variant(doc_with(lambda d: d["params"]["features"][0].update(part="unknown"))),
        variant(doc_with(lambda d: d["identifier"]["params"].update(init_spatial={"gain": 1}))),
        variant(doc_with(lambda d: d["identifier"]["params"].update(priors="sometimes"))),
        variant(doc_with(lambda d: d["state"].update(count=-1))),
        variant(doc_with(lambda d: d["state"]["votes"]["votes"].update(spatial="x"))),
        variant(doc_with(lambda d: d["state"]["votes"]["votes"].pop("noise"))),
        variant(doc_with(lambda d: d.pop("npz_sha256"))),
        variant(doc_with(lambda d: d.update(npz_sha256="0" * 64))),
        variant(doc_with(lambda d: d["fitted"].update(variance_train="x"))),
        variant(doc_with(lambda d: d["fitted"].update(variance_train=-1.0))),
        variant(doc_with(lambda d: d.update(version=99))),
        variant(doc_with(lambda d: d["params"]["features"][2]["params"].update(n_lags=7))),  # != the models
        variant(arrs={**arrays, "state_y": arrays["state_y"][:, :3]}),
        variant(raw=b"garbage"),
        variant(raw=nz.read_bytes()[:200]),
        variant(arrs={"centres": np.array([object()], dtype=object)}),
        variant(arrs={k: v for k, v in arrays.items() if k != "noise_shrinkage"}),
        variant(arrs={**arrays, "spatial_precision": arrays["spatial_precision"][:, :1]}),
        variant(arrs={**arrays, "spatial_scale": arrays["spatial_scale"] * np.nan}),
        variant(arrs={**arrays, "temporal_mean": arrays["temporal_mean"][:-1]}),
        variant(doc_with(lambda d: d["fitted"]["calibration"]["spatial"].pop("threshold"))),
        variant(doc_with(lambda d: d["fitted"].pop("calibration"))),
    ]
    for base in cases:
        _raises(lambda base=base: MismatchMonitor.load(base), DataError)
    _raises(lambda: MismatchMonitor.load(tmp_path / "absent"), FileNotFoundError, "absent")
    _raises(lambda: monitor.save(tmp_path / "m"), FileExistsError, "overwrite")


def test_monitor_round_trip_keeps_the_number_of_bins(monitor, data, tmp_path):
    js, _, _ = _saved_monitor(monitor, tmp_path)
    back = MismatchMonitor.load(js)
    _raises(lambda: back.score(data.y[:, :11], data.u), DimensionError, "12")
    np.testing.assert_array_equal(back.score(data.y, data.u).p_spatial, monitor.score(data.y, data.u).p_spatial)


def test_io_refuses_corrupt_files(data, proc, tmp_path):
    good = dict(y=data.y, u=data.u, ts=12.0, centres=proc.centres, bin_width=20.0)

    def npz(name, **arrays):
        path = tmp_path / f"{name}.npz"
        np.savez(path, **arrays)
        return path

    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04garbage")
    (tmp_path / "text.npz").write_bytes(b"hello")
    (tmp_path / "truncated.npz").write_bytes(npz("whole", **good).read_bytes()[:300])
    np.save(tmp_path / "single.npy", data.y)
    cases = [
        (tmp_path / "missing.npz", FileNotFoundError, ["missing.npz"]),
        (tmp_path, FileNotFoundError, []),
        (npz("nokey", **{k: v for k, v in good.items() if k != "u"}), DataError, ["'u'"]),
        (npz("pickled", **{**good, "y": np.array([[object()]], dtype=object)}), DataError, ["pickle"]),
        (tmp_path / "garbage.npz", DataError, ["garbage.npz"]),
        (tmp_path / "text.npz", DataError, ["text.npz"]),
        (tmp_path / "truncated.npz", DataError, ["truncated.npz"]),
        (tmp_path / "single.npy", DataError, ["single.npy"]),
        (npz("ts2", **{**good, "ts": np.array([1.0, 2.0])}), DataError, ["ts"]),
        (npz("tsstr", **{**good, "ts": np.array("abc")}), TypeError, ["ts"]),
        (npz("bw", **{**good, "bin_width": -1.0}), ParameterError, ["bin_width"]),
        (npz("ushort", **{**good, "u": data.u[:-1]}), DimensionError, ["scans"]),
        (npz("y1d", **{**good, "y": data.y[:, 0]}), DimensionError, ["y"]),
        (npz("cen", **{**good, "centres": proc.centres[:2]}), DimensionError, ["centres"]),
        (npz("vb", **{**good, "valid_bins": np.ones(3, bool)}), DimensionError, ["valid_bins"]),
        (npz("vbhalf", **{**good, "valid_bins": np.full(12, 0.5)}), ParameterError, ["valid_bins"]),
        (npz("ystr", **{**good, "y": np.array([["a"]])}), TypeError, ["y"]),
    ]
    for path, exc, words in cases:
        _raises(lambda path=path: cio.load_data(path), exc, *words)
    assert cio.load_data(npz("ok", **good)).y.shape == data.y.shape


def test_load_csv_refuses_bad_files(tmp_path):
    def csv(name, text):
        path = tmp_path / name
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        return path

    u = csv("u.csv", "1\n2\n")
    args = dict(ts=1.0, centres=[1.0], bin_width=1.0)
    cases = [
        (csv("ragged.csv", "1,2,3\n4,5\n"), {}, DataError, ["different numbers of columns"]),
        (csv("word.csv", "a,b,c\n1,x,3\n4,5,6\n"), {}, DataError, ["non-numeric", "'x'"]),
        (csv("comment.csv", "# only a comment\n"), {}, DataError, ["no data rows"]),
        (csv("header.csv", "a,b\n"), {}, DataError, ["no data rows"]),
        (csv("inf.csv", "1,inf\n2,3\n"), {}, ParameterError, ["y", "infinite"]),
        (csv("long.csv", "1,2\n3,4\n5,6\n"), {}, DimensionError, ["3", "2"]),
        (csv("binary.csv", b"\xff\xfe\x00garbage"), {}, DataError, ["binary.csv"]),
        (csv("semicolon.csv", "1;2\n3;4\n"), {}, DataError, ["non-numeric"]),
        (tmp_path / "absent.csv", {}, FileNotFoundError, ["absent.csv"]),
        (csv("ok.csv", "1,2\n3,4\n"), {"ts": "a"}, TypeError, ["ts"]),
        (csv("ok2.csv", "1,2\n3,4\n"), {"ts": -1.0}, ParameterError, ["ts"]),
        (csv("ok3.csv", "1,2\n3,4\n"), {"valid_bins": [1, 0, 1]}, DimensionError, ["valid_bins"]),
    ]
    for path, extra, exc, words in cases:
        _raises(lambda path=path, extra=extra: cio.load_csv(path, u, **{**args, **extra}), exc, *words)
    ok = cio.load_csv(csv("fine.csv", "bin0,bin1\n1,\n3,nan\n"), u, **args)
    assert ok.y.shape == (2, 2) and np.isnan(ok.y[:, 1]).all()


def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, capsys, data, proc):
    good = tmp_path / "good.npz"
    np.savez(good, y=data.y, u=data.u, ts=12.0, centres=proc.centres, bin_width=20.0)
    (tmp_path / "bad.npz").write_bytes(b"not an archive")
    cases = [
        [],
        ["bogus"],
        ["identify"],
        ["identify", str(good), "--delay", "x"],
        ["identify", str(good), "--delay", "0"],
        ["identify", str(good), "--na", "-1"],
        ["identify", str(good), "--window", "a:b"],
        ["identify", str(good), "--window", "5:3"],
        ["identify", str(tmp_path / "absent.npz")],
        ["identify", str(tmp_path / "bad.npz")],
        ["monitor", "--train", str(good)],
        ["monitor", "--train", str(good), "--data", str(good), "--window", "1", "--out", str(tmp_path)],
        ["simulate", "no_such_scenario", "-o", str(tmp_path / "x.npz")],
        ["scenarios", "--write", "no_such_scenario", str(tmp_path / "x.toml")],
    ]
    for argv in cases:
        try:
            rc = cli_main(argv)
        except SystemExit as e:  # argparse
            rc = e.code
        err = capsys.readouterr().err.strip()
        assert rc == 2, (argv, rc, err)
        assert err.startswith("cdmpm") and "error" in err and len(err.splitlines()) == 1, (argv, err)
        assert "Traceback" not in err


# -- odd but valid input ------------------------------------------------------------------------------------------

def _same(r1, r2):
    for name in ("a", "b", "c", "c_als", "loss_history"):
        np.testing.assert_array_equal(getattr(r1, name), getattr(r2, name), err_msg=name)
    assert r1.f == r2.f and r1.spatial == r2.spatial


def test_layouts_and_dtypes_give_the_same_result(data, kw):
    y, u = data.y, data.u
    ref = identify(y, u, **kw)
    _same(ref, identify(np.asfortranarray(y), np.asfortranarray(u), **kw))
    wide_y, wide_u = np.repeat(y, 2, axis=1), np.repeat(u, 2, axis=1)
    _same(ref, identify(wide_y[:, ::2], wide_u[:, ::2], **kw))
    _same(ref, identify(y.tolist(), u.tolist(), **{**kw, "centres": list(kw["centres"])}))
    y32, u32 = y.astype(np.float32), u.astype(np.float32)
    _same(identify(y32.astype(float), u32.astype(float), **kw), identify(y32, u32, **kw))
    rev = identify(np.ascontiguousarray(y[::-1])[::-1], u[::-1][::-1], **kw)  # negative strides
    _same(ref, rev)
    assert np.all(np.isfinite(ref.c))


def test_single_actuator_and_non_integer_mapping():
    # 78 mm zones over 15 mm bins: 5.2 bins per zone, with 2 % shrinkage.
    centres = cdmpm.zone_centres(6, 78.0, 15.0, shrinkage=0.02)
    proc = CDProcess(32, centres, 15.0, SpatialParams(0.4, 100.0, 0.1, 1.5), 0.8, delay=1, p=8,
                     noise=NoiseModel.white(0.001))
    sim = simulate(proc, 300, controller=None, seed=2)
    res = identify(sim.y, sim.u, centres=centres, bin_width=15.0, delay=1, na=2, nb=6, p=8)
    assert np.all(np.isfinite(res.c)) and res.diagnostics.identifiable
    err = np.linalg.norm(res.c - proc.knots) / np.linalg.norm(proc.knots)
    assert err < 0.2
    one = CDProcess(7, [3.0], 20.0, SpatialParams(0.4, 60.0, 0.1, 1.5), 0.8, delay=1, p=4,
                    noise=NoiseModel.white(0.001))
    sim1 = simulate(one, 300, controller=None, seed=3)
    res1 = identify(sim1.y, sim1.u, centres=[3.0], bin_width=20.0, delay=1, na=2, nb=6, p=4)
    assert res1.c.shape == (4,) and np.all(np.isfinite(res1.c))
    assert ClosedLoopIdentifier(centres=[3.0], bin_width=20.0, delay=1, na=2, nb=6, p=4).fit(
        sim1.y, sim1.u).result_.c.shape == (4,)


def test_nan_edge_bins_and_nan_rows_are_left_out(data, kw):
    y = data.y.copy()
    y[:, :2] = np.nan
    y[:, -2:] = np.nan
    y[[50, 51, 200], :] = np.nan
    y[120, 5] = np.nan  # one missing reading drops the scan
    res = identify(y, data.u, **kw)
    assert np.all(np.isfinite(res.c)) and np.isfinite(res.f)
    assert res.diagnostics.valid_bins.tolist() == [False] * 2 + [True] * 8 + [False] * 2
    clean = identify(data.y[:, 2:-2], data.u, **{**kw, "centres": kw["centres"] - 2})
    assert res.diagnostics.n_usable_times < clean.diagnostics.n_usable_times
    vb = np.ones(12, bool)
    vb[:2] = vb[-2:] = False
    masked = identify(data.y, data.u, **kw, valid_bins=vb.astype(int))
    assert masked.diagnostics.valid_bins.tolist() == vb.tolist()


def test_monitor_accepts_odd_layouts(monitor, data):
    y, u = data.y[:200], data.u[:200]
    ref = monitor.score(y, u)
    for yy, uu in ((np.asfortranarray(y), np.asfortranarray(u)), (y.tolist(), u.tolist()),
                   (np.repeat(y, 2, axis=1)[:, ::2], np.repeat(u, 2, axis=1)[:, ::2])):
        np.testing.assert_array_equal(monitor.score(yy, uu).p_spatial, ref.p_spatial)
    holes = y.copy()
    holes[:, 0] = np.nan
    holes[30] = np.nan
    rep = monitor.score(holes, u)
    assert len(rep) == len(ref)


# -- inputs are never modified ----------------------------------------------------------------------------------

def test_inputs_are_left_untouched(proc, data, kw, monitor):
    y = data.y.copy()
    y[:, 0] = np.nan
    y[10] = np.nan
    u = np.asfortranarray(data.u)
    centres = np.array(kw["centres"])
    vb = np.ones(12, bool)
    vb[-1] = False
    keep = [a.copy() for a in (y, u, centres, vb)]
    identify(y, u, **{**kw, "centres": centres}, valid_bins=vb)
    ClosedLoopIdentifier(**{**kw, "centres": centres}).fit(y, u, valid_bins=vb)
    monitor.score(y[:200], u[:200])
    for t in range(90):
        monitor.update(y[t], u[t])
    monitor.reset()
    mon = MismatchMonitor(centres=centres, bin_width=20.0, delay=1, **_parts(identifier__valid_bins=vb))
    mon.fit(data.y[:300].copy(), data.u[:300].copy())
    for a, b in zip((y, u, centres, vb), keep):
        np.testing.assert_array_equal(a, b)
    inputs = data.u[:50].copy()
    dist = np.linspace(0, 1, 12)
    target = np.zeros(12)
    keep = [a.copy() for a in (inputs, dist, target)]
    simulate(proc, 50, controller=None, inputs=inputs, disturbance=dist)
    simulate(proc, 20, controller=MPCConfig(y_target=target), disturbance=dist)
    for a, b in zip((inputs, dist, target), keep):
        np.testing.assert_array_equal(a, b)
    c = proc.centres.copy()
    CDProcess(12, c, 20.0, proc.spatial, 0.8)
    np.testing.assert_array_equal(c, proc.centres)


# -- generated inputs: a result with finite estimates, or a cdmpm error ------------------------------------------

COUNTS = {"identify": 0, "core": 0}


@st.composite
def windows(draw):
    n = draw(st.integers(1, 5))
    k = draw(st.integers(1, 4))
    m = draw(st.integers(max(1, n * k - 3), n * k + 3))
    N = draw(st.integers(2, 160))
    delay = draw(st.integers(1, 4))
    na = draw(st.integers(0, 4))
    nb = draw(st.integers(0, 6))
    p = draw(st.integers(2, 8))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    scale_y = 10.0 ** draw(st.integers(-3, 3))
    scale_u = 10.0 ** draw(st.integers(-3, 3))
    u = scale_u * rng.standard_normal((N, n))
    y = scale_y * rng.standard_normal((N, m))
    if draw(st.booleans()):  # a response to the input, so that some windows are identifiable
        G = cdmpm.knots_to_matrix(np.exp(-np.arange(p)), m, cdmpm.uniform_centres(n, k), p)
        y[delay:] += (u[:-delay] @ G.T) * scale_y / scale_u
    nan_kind = draw(st.sampled_from(["none", "edges", "rows", "scattered", "column_and_rows", "all_rows"]))
    if nan_kind == "edges":
        e = draw(st.integers(0, m // 2))
        y[:, :e] = np.nan
        y[:, m - e:] = np.nan
    elif nan_kind == "rows":
        y[rng.random(N) < draw(st.floats(0, 0.5)), :] = np.nan
    elif nan_kind == "scattered":
        y[rng.random((N, m)) < draw(st.floats(0, 0.1))] = np.nan
    elif nan_kind == "column_and_rows":
        y[:, rng.integers(m)] = np.nan
        u[rng.random(N) < 0.05] = np.nan
    elif nan_kind == "all_rows":
        y[:] = np.nan
    if draw(st.booleans()):
        u[:, rng.integers(n)] = 0.0  # a dead actuator
    if draw(st.integers(0, 9)) == 0:
        u[:] = 1.0  # no excitation
    centres = cdmpm.uniform_centres(n, k) + draw(st.floats(-2, 2))
    reg = draw(st.sampled_from(["kernel", "kernel", "none"]))
    return dict(y=y, u=u, centres=centres, bin_width=draw(st.floats(1.0, 100.0)), delay=delay, na=na, nb=nb, p=p,
                n_iter=draw(st.integers(1, 3)), regularization=reg, detrend=draw(st.booleans()))


def _check_identify(case):
    COUNTS["identify"] += 1
    y, u = case.pop("y"), case.pop("u")
    y0, u0 = y.copy(), u.copy()
    try:
        res = identify(y, u, **case)
    except CdmpmError:
        pass
    else:
        for name in ("a", "b", "c", "c_als", "loss_history"):
            assert np.all(np.isfinite(getattr(res, name))), name
        assert np.isfinite(res.f) and 0 < res.f < 1 and np.isfinite(res.h)
        assert all(np.isfinite(v) for v in res.spatial.as_array())
        assert res.diagnostics.valid_bins.shape == (y.shape[1],)
    np.testing.assert_array_equal(y, y0)
    np.testing.assert_array_equal(u, u0)


@st.composite
def core_calls(draw):
    N = draw(st.integers(0, 60))
    m = draw(st.integers(1, 12))
    n = draw(st.integers(1, 4))
    p = draw(st.integers(1, 10))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    y = rng.standard_normal((N, m))
    u = rng.standard_normal((N, n))
    vb = rng.random(m) < draw(st.floats(0, 1))
    vs = rng.random(N) < draw(st.floats(0, 1))
    y[~vs] = np.nan
    y[:, ~vb] = np.nan
    centres = rng.uniform(-5, m + 5, n)
    return dict(y=y, u=u, vb=vb, vs=vs, centres=centres, p=p, delay=draw(st.integers(-1, 5)),
                na=draw(st.integers(-1, 5)), nb=draw(st.integers(-1, 8)), f=sorted(rng.uniform(-0.5, 1.5, 2)))


def _check_core(c):
    COUNTS["core"] += 1
    try:
        basis = _core.Basis(c["y"].shape[1], c["centres"], c["p"])
        win = _core.Window(c["y"], c["u"], basis, c["delay"], c["na"], c["nb"], c["vb"], c["vs"])
    except (CdmpmError, OverflowError):  # OverflowError: a negative int into an unsigned Rust argument
        return
    na, nb, p = c["na"], c["nb"], c["p"]
    cc = np.ones(p)
    a, b = 0.1 * np.ones(na), np.ones(nb + 1)
    G1, r1, _ = win.step1(cc)
    assert G1.shape == (na + nb + 1,) * 2 and np.all(np.isfinite(G1))
    G3, _, _ = win.step3(a, b)
    assert G3.shape == (p, p) and np.all(np.isfinite(G3))
    assert np.isfinite(win.loss(a, b, cc))
    assert win.residuals(a, b, cc).shape == (len(win.usable_times), int(c["vb"].sum()))
    x, _, _ = _core.solve_regularised(G1, r1, np.eye(na + nb + 1) * 1e-9)
    assert np.all(np.isfinite(x))
    try:
        h, f, sse = win.temporal_fit(a, cc, c["f"][0], c["f"][1])
    except CdmpmError:
        return
    assert np.isfinite(h) and np.isfinite(sse) and c["f"][0] <= f <= c["f"][1]


_QUICK = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
_LONG = settings(max_examples=7000, deadline=None, suppress_health_check=list(HealthCheck))


@_QUICK
@given(windows())
def test_identify_on_generated_windows(case):
    _check_identify(case)


@_QUICK
@given(core_calls())
def test_core_on_generated_calls(c):
    _check_core(c)


@pytest.mark.slow
def test_generated_inputs_long_run():
    """At least 10,000 generated inputs over identify and the Rust core (report: count and time)."""
    before = dict(COUNTS)
    t0 = time.perf_counter()
    settings(_LONG)(given(windows())(_check_identify))()
    settings(_LONG, max_examples=5000)(given(core_calls())(_check_core))()
    n = {k: COUNTS[k] - before[k] for k in COUNTS}
    print(f"\ngenerated inputs: identify {n['identify']}, core {n['core']}, "
          f"total {sum(n.values())} in {time.perf_counter() - t0:.0f} s")
    assert sum(n.values()) >= 10_000


# -- determinism --------------------------------------------------------------------------------------------------

_DETERMINISM_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    import cdmpm
    proc = cdmpm.CDProcess.paper_example()
    sim = cdmpm.simulate(proc, 400, warmup=100, seed=5)
    y = sim.y.copy()
    y[:, :6] = np.nan
    y[:, -6:] = np.nan
    y[[150, 151, 300]] = np.nan
    res = cdmpm.identify(y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    np.savez(sys.argv[1], a=res.a, b=res.b, c=res.c, c_als=res.c_als, loss=res.loss_history, y=sim.y, u=sim.u,
             theta=res.spatial.as_array(), f=res.f, cov=res.noise_cov)
""")


def test_identify_is_bit_identical_across_calls(data, kw):
    y = data.y.copy()
    y[:, 0] = np.nan
    first = identify(y, data.u, **kw)
    for _ in range(3):
        _same(first, identify(y, data.u, **kw))
    np.testing.assert_array_equal(first.noise_cov, identify(y, data.u, **kw).noise_cov)


def test_identify_is_bit_identical_across_thread_settings(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(_DETERMINISM_SCRIPT)
    out = {}
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads,
               "MKL_NUM_THREADS": threads, "RAYON_NUM_THREADS": threads}
        path = tmp_path / f"t{threads}.npz"
        subprocess.run([sys.executable, str(script), str(path)], env=env, check=True, timeout=600)
        with np.load(path) as z:
            out[threads] = {k: z[k] for k in z.files}
    for k in out["1"]:
        a, b = out["1"][k], out["2"][k]
        assert a.tobytes() == b.tobytes(), f"{k} differs between 1 and 2 threads"


# -- streaming memory -----------------------------------------------------------------------------------------

def _stream(monitor, proc, n_scans, seed):
    sim = simulate(proc, n_scans, controller=None, input_std=1.0, seed=seed)
    monitor.reset()
    for t in range(n_scans):
        monitor.update(sim.y[t], sim.u[t])


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not pathlib.Path("/proc/self/statm").exists(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("n_scans", [pytest.param(20_000, marks=pytest.mark.slow), 3_000])
def test_streaming_memory_stays_flat(monitor, proc, n_scans):
    """Resident memory after a warm-up stream vs after ``n_scans`` more: growth <= 8 MB. A leak of one window's
    buffers (80 x 16 floats, ~10 kB) per window would add 10 MB over the 1000 windows of 20,000 scans; one
    report (a few kB) per window, 3 MB. The tolerance covers allocator noise."""
    import tracemalloc

    _stream(monitor, proc, 1_000, seed=10)  # warm-up: caches, first allocations
    rss0 = _rss_mb()
    tracemalloc.start()
    traced0 = tracemalloc.get_traced_memory()[0]
    _stream(monitor, proc, n_scans, seed=11)
    traced1 = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    rss1 = _rss_mb()
    monitor.reset()
    assert traced1 - traced0 < 2 * 2**20, f"Python allocations grew by {(traced1 - traced0) / 2**20:.2f} MB"
    assert rss1 - rss0 < 8.0, f"resident memory grew by {rss1 - rss0:.1f} MB"


def test_core_basis_with_absurd_size_does_not_abort(tmp_path):
    # The child limits its address space, so the allocation fails at once instead of swapping.

    code = ("import resource, numpy as np\n"
            "resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))\n"
            "from cdmpm import _core\n"
            "from cdmpm.errors import CdmpmError\n"
            "try:\n    _core.Basis(10**12, np.array([1.0, 2.0]), 4)\n"
            "except (CdmpmError, MemoryError) as e:\n    print('refused', type(e).__name__)\n")
    proc = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "refused" in proc.stdout, proc.stderr[-300:]
