"""hairjax.simulate: goniophotometer geometry, model readings, noise, and the 3D-tracer source.

Expected values: the scan definitions (Marschner et al. 2003 section 3); the model's own
high-accuracy quadrature (``azimuthal="reference"``); energy conservation of the traced
light (sum of exit densities = 1 at sigma_a = 0, less the energy the tracer reports lost);
and, for the tracer, the model's far-field azimuthal marginal at zero tilt, where the
projected 2D formulation is exact (docs/theory.md §1).
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import hairjax
from hairjax import _quadrature
from hairjax import _simulate as S


def test_scan_geometry_is_what_a_goniophotometer_does():
    """Azimuthal scans at theta_o = -theta_i + offset over the circle; plane scans at phi_o - phi_i in {0, 180}."""
    g = S.scan_geometry(
        theta_i_deg=(20.0,), cone_offsets_deg=(0.0, 10.0), n_phi=36, n_theta=19, exclude_deg=5.0
    )
    ti, to = np.degrees(g["theta_i"]), np.degrees(g["theta_o"])
    dphi = np.degrees(np.angle(np.exp(1j * (g["phi_o"] - g["phi_i"]))))
    az = g["kind"] == 0
    assert np.all(ti == 20.0)
    assert set(np.round(to[az], 9)) == {-20.0, -10.0}
    assert np.sum(az & (np.round(to, 9) == -20.0)) == 36  # the cone scan never comes near the light
    pl = g["kind"] == 1
    assert set(np.round(np.abs(dphi[pl]), 6)) <= {0.0, 180.0}
    # The detector is never within exclude_deg of the light.
    cosang = np.sum(
        np.asarray(hairjax.io.direction(g["theta_i"], g["phi_i"]))
        * np.asarray(hairjax.io.direction(g["theta_o"], g["phi_o"])),
        -1,
    )
    assert np.all(cosang < math.cos(math.radians(5.0)))
    assert np.sum(pl) == 2 * 19 - 1  # the plane scan at phi_o = phi_i crosses the light at theta_o = 20 deg
    with pytest.raises(ValueError, match="n_phi"):
        S.scan_geometry(n_phi=0)
    with pytest.raises(ValueError, match="outside"):
        S.scan_geometry(theta_i_deg=(-85.0,), cone_offsets_deg=(10.0,))


def test_aperture_rule_integrates_the_disc():
    """The polar Gauss rule: weights sum to 1, mean of r^2 over a disc of radius a is a^2 / 2, of r^4 a^4 / 3."""
    a = 0.02
    r, psi, w = _quadrature.disc_rule(a)
    assert math.isclose(w.sum(), 1.0, rel_tol=1e-14)
    assert math.isclose(np.sum(w * r**2), a**2 / 2, rel_tol=1e-12)
    assert math.isclose(np.sum(w * r**4), a**4 / 3, rel_tol=1e-12)
    assert abs(np.sum(w * r * np.cos(psi))) < 1e-16


def test_model_readings_default_quadrature_matches_reference():
    """256 Gauss-Legendre nodes (the simulator's default) equal the 4096-node reference to ~1e-10 relative."""
    p = hairjax.HairParams(1.55, (0.5, 0.9, 1.7), 0.25, 0.3, math.radians(2.0))
    g = S.scan_geometry(theta_i_deg=(30.0,), n_phi=12, n_theta=6)
    a = S.model_values(p, g, aperture_deg=0.0)
    b = S.model_values(p, g, aperture_deg=0.0, azimuthal="reference")
    assert np.max(np.abs(a - b)) <= 1e-10 * np.max(b)
    direct = np.asarray(
        hairjax.bcsdf_far(
            p,
            hairjax.io.direction(g["theta_o"], g["phi_o"]),
            hairjax.io.direction(g["theta_i"], g["phi_i"]),
            order=256,
        )
    )
    np.testing.assert_allclose(a, direct, rtol=1e-13, atol=0)


def test_noise_is_what_sigma_says():
    """(reading / scale - clean) / (sigma / scale) is N(0, 1): mean 0 +- 4/sqrt(n), std 1 +- 4/sqrt(2n)."""
    rng = np.random.default_rng(3)
    clean = rng.uniform(0.01, 1.0, (4000, 3))
    g = {k: np.zeros(4000) for k in ("theta_i", "phi_i", "theta_o", "phi_o")}
    d = S.add_noise(clean, geometry=g, noise_relative=0.02, noise_additive=0.005, scale=7.0, seed=4)
    z = (np.asarray(d.value) - 7.0 * clean) / np.asarray(d.sigma)
    n = z.size
    assert abs(z.mean()) < 4 / math.sqrt(n)
    assert abs(z.std() - 1) < 4 / math.sqrt(2 * n)
    sig = np.asarray(d.sigma) / 7.0
    np.testing.assert_allclose(sig, np.sqrt((0.02 * clean) ** 2 + (0.005 * clean.max(0)) ** 2), rtol=1e-12)
    out = S.add_noise(
        clean, geometry=g, noise_relative=0.0, noise_additive=1e-6, outlier_fraction=0.1, seed=5
    )
    ratio = np.asarray(out.value)[:, 0] / clean[:, 0]
    frac = np.mean(ratio > 1.5)
    assert 0.08 < frac < 0.12 and ratio.max() <= 5.0 + 1e-6
    with pytest.raises(ValueError, match="sigma = 0"):
        S.add_noise(np.zeros((3, 1)), geometry={k: np.zeros(3) for k in g}, noise_relative=0.01)
    with pytest.raises(ValueError, match="noise_relative must be finite and >= 0"):
        S.add_noise(clean, geometry=g, noise_relative=-1.0)


def test_simulate_model_source_end_to_end():
    """simulate() = scale * model readings + noise, with channel names and sigma."""
    p = hairjax.HairParams()
    g = S.scan_geometry(theta_i_deg=(0.0, 30.0), n_phi=12, n_theta=6)
    d = hairjax.simulate(p, g, scale=3.0, noise_relative=0.0, noise_additive=1e-9, aperture_deg=0.0, order=64)
    assert d.channels == ("r", "g", "b")
    clean = S.model_values(p, g, aperture_deg=0.0, order=64)
    np.testing.assert_allclose(np.asarray(d.value), 3.0 * clean, rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="source must be one of"):
        hairjax.simulate(p, g, source="nope")


def _sphere_grid(theta_l, n_theta=120, n_phi=72):
    """Detector directions uniform in sin(theta) x phi (equal solid angle each) for one light."""
    s = -1.0 + (np.arange(n_theta) + 0.5) * 2.0 / n_theta
    ph = -np.pi + (np.arange(n_phi) + 0.5) * 2.0 * np.pi / n_phi
    ss, pp = np.meshgrid(s, ph, indexing="ij")
    n = ss.size
    g = {
        "theta_i": np.full(n, theta_l),
        "phi_i": np.zeros(n),
        "theta_o": np.arcsin(ss.ravel()),
        "phi_o": pp.ravel(),
    }
    return g, (2.0 / n_theta) * (2.0 * np.pi / n_phi), ss.shape


@pytest.mark.slow
def test_tracer_readings_conserve_energy():
    """At sigma_a = 0 the traced exit densities p = reading cos(theta_o) / cos(theta_i) integrate to 1 - lost.

    The residual paths p >= p_max and the rays of inconsistent tilted geometry are reported
    in info["dropped"]; the integral must equal 1 minus that, to the Monte Carlo error.
    """
    theta_l = math.radians(30.0)
    p = hairjax.HairParams(1.55, (0.0, 0.0, 0.0), 0.3, 0.3, math.radians(2.0))
    g, d_omega, _ = _sphere_grid(theta_l, n_theta=90, n_phi=36)
    value, mc, info = S.tracer_values(p, g, aperture_deg=1.5, rays=100_000, p_max=6, seed=1)
    dens = value[:, 0] * np.cos(g["theta_o"]) / math.cos(theta_l)
    total = float(np.sum(dens) * d_omega)
    assert abs(total - (1.0 - info["dropped"])) < 0.01, (total, info)


@pytest.mark.slow
def test_tracer_azimuthal_marginal_matches_model_without_tilt():
    """With no mean tilt, the tracer's phi-marginal equals the model's far-field sum_p A_p N_p.

    At alpha = 0 the projected 2D formulation is exact (docs/theory.md §1); the tracer's tilts
    get a 1 deg spread only so that the histogram is smooth in theta (its effect on the
    phi-marginal is ~0.1 %). Remaining differences: the Monte Carlo error (~1 %). The model
    is evaluated with the light as its incident direction (``wo``), where bcsdf_far is the
    density of exit directions, with the Gaussian detector of the tracer's azimuthal spread,
    and without the residual lobe (the tracer drops paths p >= 4).
    """
    theta_l = math.radians(30.0)
    p = hairjax.HairParams(1.55, (0.4, 0.8, 1.6), 0.3, 0.3, 0.0)
    g, d_omega, shape = _sphere_grid(theta_l, n_theta=240, n_phi=24)
    value, mc, info = S.tracer_values(p, g, aperture_deg=1.0, rays=200_000, p_max=4, tilt_std_deg=1.0, seed=2)
    dens = (value * (np.cos(g["theta_o"]) / math.cos(theta_l))[:, None]).reshape(shape + (3,))
    tracer_marginal = dens.sum(0) * (2.0 / shape[0])  # integral over sin(theta_o), per phi
    phis = g["phi_o"].reshape(shape)[0]
    s_grid = -1.0 + (np.arange(400) + 0.5) * 2.0 / 400
    t_grid = np.arcsin(s_grid)
    wd = hairjax.io.direction(
        jnp.asarray(t_grid)[:, None] + jnp.zeros((1, shape[1])),
        jnp.zeros((400, 1)) + jnp.asarray(phis)[None, :],
    )
    wl = hairjax.io.direction(jnp.full(wd.shape[:-1], theta_l), jnp.zeros(wd.shape[:-1]))
    f = hairjax.bcsdf_far(p, wl, wd, detector="gaussian", order=128, p_max=4, residual=False)
    model_marginal = np.asarray(f).sum(0) * (2.0 / 400)
    rel = np.abs(tracer_marginal - model_marginal) / model_marginal.max(0)
    assert rel.max() < 0.03, rel.max()
