"""The far field's panel rule: its detector integrals, and the rule against the reference.

Expected values come from direct numerical integration (a fine Gauss-Legendre sum of the
detector density itself, which the closed forms under test do not use) and from the
reference far field (4,096 Gauss-Legendre nodes in gamma_i).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hairjax
from hairjax import _azimuthal, _bcsdf, _farfield, _longitudinal
from hairjax._directions import direction_angles
from hairjax._safe import wrap_angle

jax.config.update("jax_enable_x64", True)


def _direct_moments(x0, d_phi, s, kind):
    """int_0^1 (1, t) D(x0 - t dPhi) dt by 4,000 Gauss-Legendre nodes of the density, per case."""
    t, w = np.polynomial.legendre.leggauss(4000)
    t, w = 0.5 * (t[:, None] + 1.0), 0.5 * w[:, None]
    x = wrap_angle(jnp.asarray(x0[None, :] - t * d_phi[None, :]))
    d = np.asarray(_azimuthal.detector_density(x, jnp.asarray(s), kind))
    return np.sum(w * d, 0), np.sum(w * t * d, 0)


@pytest.mark.parametrize("kind", ["logistic", "gaussian"])
@pytest.mark.parametrize("s", [0.002, 0.03, 0.3, 2.0])
def test_panel_moments_equal_direct_integrals(kind, s):
    """W0 and W1 of one panel equal the detector integrated numerically, to 1e-7 of the
    detector's peak, on panels that are narrow and wide against the detector, that cross the
    wrap at +-pi, and (dPhi below PANEL_TAYLOR s) in the Taylor form."""
    rng = np.random.default_rng(3)
    x0 = np.concatenate([rng.uniform(-math.pi, math.pi, 12), [3.1, -3.1, 0.01, 0.0, 1.0, 0.3 * s]])
    d_phi = np.concatenate(
        [rng.uniform(-0.4, 0.4, 12), [-0.2, 0.2, 0.02, 0.9 * _azimuthal.PANEL_TAYLOR * s, 1e-9, 0.04 * s]]
    )
    w0, w1 = (np.asarray(v) for v in _azimuthal.panel_moments(jnp.asarray(x0), jnp.asarray(d_phi), s, kind))
    e0, e1 = _direct_moments(x0, d_phi, s, kind)
    peak = float(_azimuthal.detector_density(jnp.asarray(0.0), jnp.asarray(s), kind))
    np.testing.assert_allclose(w0, e0, rtol=1e-7, atol=1e-7 * peak)
    np.testing.assert_allclose(w1, e1, rtol=1e-7, atol=1e-7 * peak)


@pytest.mark.parametrize("kind", ["logistic", "gaussian"])
def test_detector_cdf_is_the_antiderivative(kind):
    """dF/dx = D and dS/dx = F on [-3 pi, 3 pi] (autodiff of the closed forms), and F gains
    the period's mass per turn: the periodic extension the panel rule integrates."""
    s = jnp.asarray(0.2)
    x = jnp.linspace(-3.0 * math.pi, 3.0 * math.pi, 301)
    f, big_s = _azimuthal.detector_cdf(x, s, kind)
    df = jax.vmap(jax.grad(lambda v: _azimuthal.detector_cdf(v, s, kind)[0]))(x)
    ds = jax.vmap(jax.grad(lambda v: _azimuthal.detector_cdf(v, s, kind)[1]))(x)
    density = _azimuthal.detector_density(wrap_angle(x), s, kind)
    np.testing.assert_allclose(df, density, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ds, f, rtol=1e-9, atol=1e-12)
    f_up, _ = _azimuthal.detector_cdf(x[:101] + 2.0 * math.pi, s, kind)
    mass = _azimuthal.detector_cdf(jnp.asarray(math.pi), s, kind)[0]
    np.testing.assert_allclose(f_up - f[:101], mass, rtol=1e-12)


def _far(rule, beta_n, sigma_a=0.3):
    params = hairjax.HairParams(1.55, [sigma_a], 0.3, beta_n, math.radians(2.0))
    t = 0.2
    phi = np.linspace(-math.pi, math.pi, 91)
    wo = jnp.asarray(np.broadcast_to([math.sin(t), math.cos(t), 0.0], (91, 3)))
    wi = jnp.asarray(
        np.stack([-np.sin(t) * np.ones(91), np.cos(t) * np.cos(phi), np.cos(t) * np.sin(phi)], -1)
    )
    so, co, po = direction_angles(wo)
    si, ci, pi_ = direction_angles(wi)
    m = _longitudinal.longitudinal_terms(
        params.beta_m, params.alpha, so, co, si, ci, p_max=3, longitudinal="exact"
    )
    an = _bcsdf.far_azimuthal_terms(
        params.eta, params.sigma_a, params.beta_n, so, co, pi_ - po, p_max=3, detector="logistic", rule=rule
    )
    return np.asarray(_bcsdf.lobe_sum(m, an, True))


@pytest.mark.parametrize("beta_n", [0.6, 0.1, 0.01])
def test_panel_rule_converges_at_second_order_to_the_reference(beta_n):
    """The panel rule's error against the reference falls with the panel count, at every
    roughness (where 64 Gauss-Legendre nodes alias, beta_n = 0.1 and 0.01, too), and at 256
    panels is below 5e-3 relative (floor 1e-3 of the peak)."""
    ref = _far(_bcsdf.REFERENCE_RULE, beta_n)
    floor = 1e-3 * np.max(ref)
    errs = [
        float(np.max(np.abs(_far(_farfield.OffsetRule("panel", k), beta_n) - ref) / np.maximum(ref, floor)))
        for k in (32, 64, 128, 256)
    ]
    assert errs[-1] < 5e-3, errs
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
