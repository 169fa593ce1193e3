"""Tests of the reference scenarios: the paper's settings, ground truth, TOML round trip, reproducible runs."""

from __future__ import annotations

import tomllib

import cdmpm
import numpy as np
import pytest
from cdmpm import scenarios
from cdmpm.errors import ParameterError
from cdmpm.scenarios import Scenario


def test_example_1_settings():
    s = scenarios.paper_example_1()
    p = s.process
    assert (p.n_bins, p.n_actuators, p.delay, p.ts) == (222, 74, 2, 12.0)
    assert p.bin_width == pytest.approx(20.8398) and p.pole == pytest.approx(0.9095, abs=1e-4)
    assert p.spatial == cdmpm.SpatialParams(0.38, 269.0, 0.10, 1.5)
    assert p.noise.num == (1.0, -0.6, 0.3, -0.1) and p.noise.den == (1.0, 0.4, 0.1, 0.05)
    assert (s.n_samples, s.warmup, s.training) == (600, 0, (200, 600))
    assert s.controller == cdmpm.MPCConfig() and s.truth == ()
    low = scenarios.paper_example_1(lowpass=True)
    assert low.noise.num == (1.0, 0.7, 0.4) and low.noise.den == (1.0, -0.5, 0.1)


def test_example_2_settings_and_truth():
    s = scenarios.paper_example_2()
    assert (s.n_samples, s.warmup, s.training) == (12000, 200, (0, 4000))
    assert s.noise.num == (1.0, -0.6) and s.noise.den == (1.0, 0.4)
    noise, width = s.truth
    assert (noise.part, noise.start, noise.end) == ("noise", 6000, 6300)
    assert (width.part, width.parameter, width.start, width.end) == ("spatial", "width", 8000, 8300)
    assert [s.expected_verdict(t) for t in (3999, 6000, 7999, 8000, 11999)] == [
        "normal",
        "noise",
        "noise",
        "spatial",
        "spatial",
    ]
    assert s.expected_alarms(6100) == {"spatial": False, "temporal": False, "alignment": False,
                                         "noise": False}
    assert s.expected_alarms(6300) == {"spatial": False, "temporal": False, "alignment": False,
                                         "noise": True}


def test_scenario_matrix_verdicts():
    matrix = scenarios.scenario_matrix()
    expected = {
        "no_change": "normal",
        "noise_change": "noise",
        "gain_x1.5": "spatial",
        "width_x1.5": "spatial",
        "time_constant_x2": "temporal",
        "delay_plus_1": "temporal",
        "noise_and_width": "spatial",
        "shift_0.5": "alignment",
        "shift_1": "alignment",
        "shrinkage_1pct": "alignment",
        "shrinkage_2pct": "alignment",
        "wander_1": "alignment",
    }
    assert list(matrix) == list(expected)
    for name, verdict in expected.items():
        s = matrix[name]
        assert s.expected_verdict(s.n_samples - 1) == verdict, name
        assert s.expected_verdict(s.training[1] - 1) == "normal", name
        assert all(ev.start >= s.training[1] for ev in s.truth), name
    assert matrix["noise_and_width"].changed(6000) == {"spatial": True, "temporal": False, "alignment": False,
                                                       "noise": True}


@pytest.mark.parametrize("name", scenarios.names())
def test_toml_round_trip(tmp_path, name):
    s = scenarios.get(name)
    path = s.to_toml(tmp_path / f"{name}.toml")
    with open(path, "rb") as fh:
        doc = tomllib.load(fh)  # a plain TOML file
    assert doc["name"] == name
    back = Scenario.from_toml(path)
    assert back.to_dict() == s.to_dict()
    assert np.array_equal(back.process.centres, s.process.centres)
    assert back.changes == s.changes and back.controller == s.controller


def test_toml_refuses_to_overwrite(tmp_path):
    s = scenarios.paper_example_1()
    path = s.to_toml(tmp_path / "a.toml")
    with pytest.raises(FileExistsError):
        s.to_toml(path)
    scenarios.paper_example_2().to_toml(path, overwrite=True)
    assert Scenario.from_toml(path).name == "paper_example_2"


def test_toml_with_open_loop_and_realism(tmp_path):
    s = scenarios.paper_example_1().replace(
        controller=None,
        input_std=0.5,
        realism=cdmpm.Realism(edge_bins=3, dead_bins=(40,), stuck_actuators=((5, 100),), deadband=0.01),
        changes=(cdmpm.PlantChange("delay", 300, offset=1),),
    )
    back = Scenario.from_toml(s.to_toml(tmp_path / "s.toml"))
    assert back.controller is None and back.realism == s.realism and back.input_std == 0.5
    assert back.changes == s.changes


def test_bad_toml_is_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ParameterError, match="TOML"):
        Scenario.from_toml(bad)
    doc = scenarios.paper_example_1().to_dict()
    doc["colour"] = "blue"
    with pytest.raises(ParameterError, match="colour"):
        Scenario.from_dict(doc)
    with pytest.raises(ParameterError, match="no built-in scenario"):
        scenarios.get("nonsense")


def test_run_is_reproducible_and_matches_its_toml(tmp_path):
    s = scenarios.scenario_matrix()["delay_plus_1"]
    a = s.run(seed=3, n_samples=120, warmup=20)
    b = Scenario.from_toml(s.to_toml(tmp_path / "d.toml")).run(seed=3, n_samples=120, warmup=20)
    assert np.array_equal(a.y, b.y) and np.array_equal(a.u, b.u)
    assert a.y.shape == (120, 222)


def test_scenario_validation():
    with pytest.raises(ParameterError, match="training"):
        scenarios.paper_example_1().replace(training=(0, 601))
    with pytest.raises(TypeError, match="process"):
        Scenario(name="x", description="", process=None, n_samples=10)


@pytest.mark.slow
def test_example_2_full_run():
    """The whole of Example 2 (about 6 s): in closed loop, the changes show in the true parameters."""
    s = scenarios.paper_example_2()
    sim = s.run(seed=0)
    assert sim.y.shape == (12000, 222)
    assert sim.plant.width[7999] == 269.0 and sim.plant.width[8300] == pytest.approx(403.5)
    assert sim.plant.noise_index[5999] == 0 and sim.plant.noise_index[6300] == 1
    assert sim.solver.n_failed == 0


def test_condition_grid_changes_one_factor_at_a_time():
    grid = scenarios.condition_grid()
    assert list(grid) == ["reference", "rho=0", "rho=0.6", "variance=0.005", "variance=0.02", "noise=example_1",
                          "noise=lowpass", "mpc=detuned", "training=2000"]
    ref = grid["reference"]["no_change"]
    assert ref.noise.rho == scenarios.MATRIX_RHO == 0.3 and ref.noise.variance == 0.01
    assert scenarios.scenario_matrix()["no_change"].noise == ref.noise
    assert grid["rho=0.6"]["no_change"].noise.rho == 0.6
    assert grid["variance=0.02"]["no_change"].noise.variance == 0.02
    assert grid["mpc=detuned"]["no_change"].controller.q2 == 4 * ref.controller.q2
    assert grid["training=2000"]["gain_x1.5"].training == (0, 2000)
    for name, cases in grid.items():
        assert list(cases) == list(scenarios.scenario_matrix())
        before = cases["no_change"].noise
        after = cases["noise_change"].changes[0].value
        # A noise change swaps the filter only: variance and rho stay those of the condition.
        assert (after.variance, after.rho) == (before.variance, before.rho), name
        assert (after.num, after.den) != (before.num, before.den), name
