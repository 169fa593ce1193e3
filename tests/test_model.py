"""The CD model: spatial response, mappings, the spatial basis and G."""

import cdmpm
import numpy as np
import pytest
from cdmpm import CDProcess, NoiseModel, SpatialParams


def test_paper_example_matches_spec():
    proc = CDProcess.paper_example()
    assert (proc.n_bins, proc.n_actuators, proc.delay, proc.p) == (222, 74, 2, 30)
    assert proc.pole == pytest.approx(0.9095, abs=5e-5)
    assert proc.G.shape == (222, 74)
    np.testing.assert_allclose(proc.centres[:3], [1.0, 4.0, 7.0])


def test_spatial_response_is_symmetric_and_peaks_at_gain_without_divergence():
    params = SpatialParams(0.5, 100.0, 0.0, 2.0)
    x = np.linspace(-300, 300, 61)
    b = cdmpm.spatial_response(x, params)
    np.testing.assert_allclose(b, b[::-1])
    assert cdmpm.spatial_response(0.0, params) == pytest.approx(0.5)


def test_basis_reproduces_response_matrix_on_integer_grid():
    proc = CDProcess.paper_example()
    E = cdmpm.basis_matrices(proc.n_bins, proc.centres, proc.p)
    # With integer distances the basis is 0/1 and sum_k c_k E_k is exactly G(theta_S) (paper Sec. 2.1).
    assert set(np.unique(E)) <= {0.0, 1.0}
    np.testing.assert_allclose(np.tensordot(proc.knots, E, axes=1), proc.G, atol=1e-15)


def test_basis_interpolates_non_integer_distances():
    centres = cdmpm.zone_centres(20, 78.0, 15.0, shrinkage=0.03, offset=11.0)
    E = cdmpm.basis_matrices(110, centres, 30)
    # every (bin, actuator) weight set sums to 1 inside the support and is a linear interpolation
    total = E.sum(axis=0)
    dist = np.abs(np.arange(110)[:, None] - centres[None, :])
    np.testing.assert_allclose(total[dist < 29], 1.0)
    knots = np.arange(30, dtype=float)  # c_k = k: G(c) must return the distance itself
    G = np.tensordot(knots, E, axes=1)
    np.testing.assert_allclose(G[dist < 29], dist[dist < 29], atol=1e-12)
    # the response tapers linearly to zero over the last bin and vanishes beyond p bins
    assert np.all(G[dist >= 30] == 0)


def test_zone_centres_equal_uniform_when_zones_are_whole_bins():
    np.testing.assert_allclose(cdmpm.zone_centres(74, 62.5194, 20.8398), cdmpm.uniform_centres(74, 3), atol=1e-9)


def test_noise_model_checks_and_inverse():
    H = NoiseModel((1.0, -0.6), (1.0, 0.4))
    h = H.impulse_response(10)
    a = H.inverse_impulse_response(10)
    np.testing.assert_allclose(np.convolve(h, a)[:10], np.eye(10)[0], atol=1e-12)
    with pytest.raises(cdmpm.ParameterError, match="monic"):
        NoiseModel((2.0,), (1.0,))
    with pytest.raises(cdmpm.ParameterError, match="stable"):
        NoiseModel((1.0,), (1.0, -1.2))
    with pytest.raises(cdmpm.ParameterError, match="rho"):
        NoiseModel(rho=1.0)
    S = NoiseModel(variance=0.02, rho=0.5).covariance(4)
    assert S[0, 2] == pytest.approx(0.02 * 0.25)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pole": 1.0}, "pole"),
        ({"delay": 0}, "delay"),
        ({"bin_width": -1.0}, "bin_width"),
        ({"centres": [[1.0]]}, "centres"),
        ({"centres": [np.nan]}, "centres"),
    ],
)
def test_process_rejects_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CDProcess.paper_example().replace(**kwargs)
