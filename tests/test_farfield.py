"""The far field's panel rule: its detector integrals, and the rule against the reference.

Expected values come from direct numerical integration (a fine Gauss-Legendre sum of the
detector density itself, which the closed forms under test do not use) and from the
reference far field (4,096 Gauss-Legendre nodes in gamma_i).
"""

import functools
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


S_VALUES = np.array([0.002, 0.03, 0.3, 2.0])


def _direct_moments(x0, d_phi, s, kind):
    """int_0^1 (1, t) D(x0 - t dPhi) dt by 1,000 Gauss-Legendre nodes of the density, per case
    (the cases along the last axis, broadcast against the scales ``s``)."""
    t, w = np.polynomial.legendre.leggauss(1000)
    t, w = 0.5 * (t[:, None, None] + 1.0), 0.5 * w[:, None, None]
    x = jnp.asarray(x0 - t * d_phi)
    d = np.asarray(
        jax.jit(lambda x, s: _azimuthal.detector_density(wrap_angle(x), s, kind))(x, jnp.asarray(s))
    )
    return np.sum(w * d, 0), np.sum(w * t * d, 0)


@functools.partial(jax.jit, static_argnums=3)
def _moments(x0, d_phi, s, kind):
    a = _azimuthal.node_detector(x0, s, kind)
    b = _azimuthal.node_detector(wrap_angle(x0 - d_phi), s, kind)
    return _azimuthal.panel_moments(a, b, d_phi, s)


@pytest.mark.parametrize("kind", ["logistic", "gaussian"])
def test_panel_moments_equal_direct_integrals(kind):
    """W0 and W1 of one panel equal the detector integrated numerically, to 1e-6 of the
    detector's peak (the end-point forms' truncation is below 7e-7, hairjax._azimuthal.panel_moments), at scales s from 0.002 to 2, on panels that are narrow and wide against
    the detector, that cross the wrap at +-pi, and (dPhi below PANEL_TAYLOR s) in the Taylor
    form."""
    rng = np.random.default_rng(3)
    s = S_VALUES[:, None]
    ones = np.ones_like(s)
    x0 = np.concatenate(
        [
            np.broadcast_to(rng.uniform(-math.pi, math.pi, 12), (4, 12)),
            ones * [3.1, -3.1, 0.01, 0.0, 1.0],
            0.3 * s,
        ],
        -1,
    )
    d_phi = np.concatenate(
        [
            np.broadcast_to(rng.uniform(-0.4, 0.4, 12), (4, 12)),
            ones * [-0.2, 0.2, 0.02],
            0.9 * _azimuthal.PANEL_TAYLOR * s,
            ones * 1e-9,
            0.04 * s,
        ],
        -1,
    )
    w0, w1 = (np.asarray(v) for v in _moments(jnp.asarray(x0), jnp.asarray(d_phi), jnp.asarray(s), kind))
    e0, e1 = _direct_moments(x0, d_phi, s, kind)
    peak = np.asarray(_azimuthal.detector_density(jnp.zeros_like(s), jnp.asarray(s), kind))
    for got, want in ((w0, e0), (w1, e1)):
        assert np.all(np.abs(got - want) <= 1e-6 * np.maximum(np.abs(want), peak)), np.max(
            np.abs(got - want) / peak
        )


@pytest.mark.parametrize("kind", ["logistic", "gaussian"])
def test_node_detector_is_consistent(kind):
    """dF/dx = D, dS/dx = F and dD/dx = D' on [-pi, pi] (autodiff of the closed forms, the
    derivatives at x = 0 included), and F(pi) is the period's mass."""
    s = jnp.asarray(0.2)
    x = jnp.linspace(-math.pi, math.pi, 301)
    nd = _azimuthal.node_detector(x, s, kind)

    def d_dx(name):
        return jax.vmap(jax.grad(lambda v: getattr(_azimuthal.node_detector(v, s, kind), name)))(x)

    np.testing.assert_allclose(d_dx("f"), nd.density, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d_dx("big_s"), nd.f, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d_dx("density"), nd.slope, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(nd.f[-1], nd.mass, rtol=1e-12)


def _far(rule, beta_n):
    return np.asarray(_far_program(rule, jnp.asarray(beta_n)))


@functools.partial(jax.jit, static_argnums=0)
def _far_program(rule, beta_n):
    """The far field on one cone (theta_o = 0.2, 91 azimuths) on ``rule``."""
    params = hairjax.HairParams(1.55, [0.3], 0.3, beta_n, math.radians(2.0))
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
    return _bcsdf.lobe_sum(m, an, True)


@pytest.mark.parametrize("beta_n", [0.6, 0.1, 0.01])
def test_panel_rule_converges_to_the_reference(beta_n):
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


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"azimuthal": "panels", "order": 64},
        {"azimuthal": "marschner"},
        {"order": 16, "cross_section": hairjax.Ellipse(1.0, 0.8, 0.3)},
    ],
    ids=["default", "panels", "marschner", "ellipse"],
)
def test_per_sample_parameters_equal_one_call_per_sample(kwargs):
    """bcsdf_far with a parameter set per direction pair (every field batched) equals one
    call per pair: the rule's node axis goes after the samples' axes. beta_n >= 0.3 keeps
    every pair on the same rule of the default (FAR_LEVELS), so the two agree to rounding."""
    n = 4
    rng = np.random.default_rng(5)
    w = rng.normal(size=(2, n, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    fields = dict(
        eta=np.linspace(1.4, 1.7, n),
        sigma_a=np.outer(np.linspace(0.2, 1.0, n), [1.0, 2.0, 3.0]),
        beta_m=np.linspace(0.2, 0.5, n),
        beta_n=np.linspace(0.3, 0.6, n),
        alpha=np.linspace(0.0, 0.05, n),
    )
    far = jax.jit(lambda p, wo, wi: hairjax.bcsdf_far(p, wo, wi, **kwargs))
    batched = np.asarray(far(hairjax.HairParams(**fields), w[0], w[1]))
    one_by_one = np.stack(
        [
            np.asarray(far(hairjax.HairParams(**{k: v[i] for k, v in fields.items()}), w[0][i], w[1][i]))
            for i in range(n)
        ]
    )
    assert batched.shape == (n, 3)
    np.testing.assert_allclose(batched, one_by_one, rtol=1e-10)
