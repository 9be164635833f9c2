"""The assembled fiber scattering function: energy, lobe-method agreement, gradients, edges.

Expected values come from closed forms (normalisation of M_p and N_p), from the
high-accuracy reference quadrature, and from finite differences; the pbrt and Mitsuba
numbers are in tests/test_compat.py.
"""

import functools
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import hairjax

BETAS = (0.1, 0.3, 0.5, 0.9)


def _direction(theta, phi):
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)


def _sphere_grid(n_theta=400, n_phi=1024):
    """Gauss-Legendre in theta_i times the periodic trapezoid rule in phi_i (spectral for
    smooth periodic integrands); weights include cos(theta_i) for the solid angle."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    theta = 0.5 * np.pi * x
    w_theta = 0.5 * np.pi * w * np.cos(theta)
    phi = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
    wi = _direction(theta[:, None], phi[None, :])
    weight = w_theta[:, None] * (2 * np.pi / n_phi) * np.ones_like(phi)[None, :]
    return jnp.asarray(wi), jnp.asarray(weight)


@jax.jit
def _furnace(params, wo, h, wi, weight):
    return jnp.einsum("tpc,tp->c", hairjax.bcsdf(params, wo, wi, h), weight)


@jax.jit
def _furnace_far(params, wo, wi, weight):
    return jnp.einsum("tpc,tp->c", hairjax.bcsdf_far(params, wo, wi, order=32), weight)


@pytest.mark.slow
def test_white_furnace_near_field():
    """At sigma_a = 0 the integral of bcsdf over the sphere of wi is 1 (to 1e-3 or better),
    for beta_m, beta_n in {0.1, 0.3, 0.5, 0.9}, several h and wo, with tilt; and below 1
    with absorption. Expected value 1: M_p and N_p are normalised and sum_p A_p = 1."""
    wi, weight = _sphere_grid()
    worst = 0.0
    for beta_m, beta_n in itertools.product(BETAS, BETAS):
        for h, theta_o, alpha in ((-0.7, 0.3, 0.035), (0.2, -1.2, -0.05), (0.95, 1.45, 0.0)):
            wo = jnp.asarray(_direction(theta_o, 0.4))
            white = hairjax.HairParams(1.55, [0.0], beta_m, beta_n, alpha)
            total = _furnace(white, wo, h, wi, weight)
            worst = max(worst, float(jnp.max(jnp.abs(total - 1.0))))
            dark = hairjax.HairParams(1.55, [0.3, 2.0], beta_m, beta_n, alpha)
            assert np.all(np.asarray(_furnace(dark, wo, h, wi, weight)) < 1.0)
    assert worst < 1e-3, worst


@pytest.mark.slow
def test_white_furnace_far_field():
    """bcsdf_far at sigma_a = 0 also integrates to 1: its h-quadrature weights sum to 1 and
    each node's lobes are normalised, whatever the order."""
    wi, weight = _sphere_grid()
    for beta_m, beta_n in ((0.1, 0.1), (0.3, 0.9), (0.9, 0.3)):
        wo = jnp.asarray(_direction(0.6, -1.0))
        total = _furnace_far(hairjax.HairParams(1.55, [0.0], beta_m, beta_n, 0.04), wo, wi, weight)
        np.testing.assert_allclose(np.asarray(total), 1.0, atol=1e-3)


def _cone_scan(theta_o, n_phi=181):
    phi = np.linspace(-np.pi, np.pi, n_phi)
    return jnp.asarray(_direction(theta_o, 0.0)), jnp.asarray(_direction(-theta_o, phi)), phi


def test_far_quadrature_converges_to_reference():
    """Gauss-Legendre in gamma_i converges geometrically to the reference: the error falls by
    at least 10x per doubling of the order at beta_n = 0.3 (docs/models.md). Measured when
    written: 0.12, 6.0e-3, 2.8e-4, 3.2e-7 (max error / max value) for orders 8, 16, 32, 64."""
    params = hairjax.HairParams(1.55, [0.3, 0.6, 1.2], 0.3, 0.3, 0.03)
    wo, wi, _ = _cone_scan(0.3, 61)
    ref = hairjax.bcsdf_far(params, wo, wi, azimuthal="reference")
    errs = []
    for order in (8, 16, 32, 64):
        val = hairjax.bcsdf_far(params, wo, wi, order=order)
        errs.append(float(jnp.max(jnp.abs(val - ref)) / jnp.max(ref)))
    assert all(b < a / 10 for a, b in zip(errs, errs[1:])), errs


def test_reference_is_converged_at_low_roughness():
    """The reference mode at beta_n = 0.01 changes by < 1e-4 when its nodes are quadrupled."""
    from hairjax import _bcsdf, _farfield, _longitudinal

    params = hairjax.HairParams(1.55, [0.3], 0.3, 0.01, 0.0)
    wo, wi, _ = _cone_scan(0.2, 61)
    ref = hairjax.bcsdf_far(params, wo, wi, azimuthal="reference")
    sin_o, cos_o, sin_i, cos_i, phi = _angles(wo, wi)
    m = _longitudinal.longitudinal_terms(
        params.beta_m, params.alpha, sin_o, cos_o, sin_i, cos_i, p_max=3, longitudinal="exact"
    )
    an = _bcsdf.far_azimuthal_terms(
        params.eta,
        params.sigma_a,
        params.beta_n,
        sin_o,
        cos_o,
        phi,
        p_max=3,
        detector="logistic",
        rule=_farfield.gauss(16, 1024),
    )
    fine = _bcsdf.lobe_sum(m, an, True)
    assert float(jnp.max(jnp.abs(fine - ref)) / jnp.max(ref)) < 1e-4


def _angles(wo, wi):
    from hairjax._directions import direction_angles

    so, co, po = direction_angles(wo)
    si, ci, pi_ = direction_angles(wi)
    return so, co, si, ci, pi_ - po


@pytest.mark.parametrize("dtype, tol", [(np.float32, 1e-5), (np.float64, 5e-14)])
def test_directions_are_read_by_angle_not_length(dtype, tol):
    """The validation accepts directions of length 1 +- 1e-3; their angles, and so S, must not
    depend on that length. Expected values (closed form): sin^2 + cos^2 = 1 to rounding, the
    angles of the unit direction, and S of the unit directions (relative ``tol``: a few ulps
    of the angles, times the lobes' slopes; measured 2.6e-6 float32, 4.5e-15 float64). Reading
    sin theta as the raw w.x would miss by up to the 1e-3 of the length."""
    from hairjax._directions import direction_angles

    rng = np.random.default_rng(5)
    wo = _direction(rng.uniform(-1.5, 1.5, 500), rng.uniform(-3, 3, 500))
    wi = _direction(rng.uniform(-1.5, 1.5, 500), rng.uniform(-3, 3, 500))
    h = rng.uniform(-1, 1, 500)
    scale_o = 1.0 + rng.uniform(-9e-4, 9e-4, (500, 1))
    scale_i = 1.0 + rng.uniform(-9e-4, 9e-4, (500, 1))
    unit = [jnp.asarray(x, dtype) for x in (wo, wi, h)]
    scaled = [jnp.asarray(wo * scale_o, dtype), jnp.asarray(wi * scale_i, dtype), unit[2]]
    s, c, _ = direction_angles(scaled[0])
    s1, c1, _ = direction_angles(unit[0])
    np.testing.assert_allclose(s * s + c * c, 1.0, rtol=0, atol=4 * np.finfo(dtype).eps)
    np.testing.assert_allclose(s, s1, rtol=0, atol=4 * np.finfo(dtype).eps)
    np.testing.assert_allclose(c, c1, rtol=0, atol=4 * np.finfo(dtype).eps)
    params = jax.tree.map(
        lambda x: jnp.asarray(x, dtype), hairjax.HairParams(1.55, [0.2, 0.4, 0.8], 0.3, 0.3, 0.035)
    )
    a = np.asarray(hairjax.bcsdf(params, *unit), np.float64)
    b = np.asarray(hairjax.bcsdf(params, *scaled), np.float64)
    # relative, with a floor well below the typical bracket value (~0.1)
    assert float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-3))) < tol


def test_marschner_roots_agree_with_reference_at_low_roughness():
    """Exact-root Marschner N_p equals the reference at beta_n = 0.01 for R and TT (no caustic),
    to 1e-3 relative, away from the lobe edges; the cubic approximation is visibly worse."""
    params = hairjax.HairParams(1.55, [0.4], 0.3, 0.01, 0.0)
    wo, wi, phi = _cone_scan(0.25, 91)
    for p_max in (1, 2):  # R alone, then R + TT
        ref = hairjax.bcsdf_far(params, wo, wi, azimuthal="reference", p_max=p_max, residual=False)
        roots = hairjax.bcsdf_far(params, wo, wi, azimuthal="marschner", p_max=p_max, residual=False)
        cubic = hairjax.bcsdf_far(params, wo, wi, azimuthal="marschner_cubic", p_max=p_max, residual=False)
        # Away from where R meets its grazing edges (|phi| = pi/2 on this cone, and pi), where
        # the detector-free density falls to 0 but a detector of any width smears it.
        ok = (np.abs(np.abs(phi) - np.pi / 2) > 0.3) & (np.abs(phi) < np.pi - 0.3)
        rel = np.abs(np.asarray(roots - ref))[ok] / np.asarray(ref)[ok]
        assert np.max(rel) < 1e-3, np.max(rel)
        if p_max == 2:
            rel_c = np.abs(np.asarray(cubic - ref))[ok] / np.asarray(ref)[ok]
            assert np.max(rel_c) > 10 * np.max(rel)


def test_marschner_trt_caustic_is_finite():
    """The TRT root sum is infinite at the caustic; the caustic handling keeps it finite."""
    params = hairjax.HairParams(1.55, [0.1], 0.3, 0.1, 0.0)
    wo, wi, _ = _cone_scan(0.1, 721)
    val = hairjax.bcsdf_far(params, wo, wi, azimuthal="marschner")
    assert np.all(np.isfinite(np.asarray(val))) and float(jnp.max(val)) < 1e3


@pytest.mark.parametrize("longitudinal", ["exact", "pbrt", "mitsuba"])
def test_longitudinal_modes_agree_within_two_percent(longitudinal):
    """pbrt's and Mitsuba's I0 approximations stay within ~2 % of the exact Bessel lobe
    (docs/models.md, "The I0 approximations of pbrt and Mitsuba"), over beta_m in [0.05, 1] and random directions."""
    rng = np.random.default_rng(1)
    wo = jnp.asarray(_direction(rng.uniform(-1.4, 1.4, 4000), rng.uniform(-3, 3, 4000)))
    wi = jnp.asarray(_direction(rng.uniform(-1.4, 1.4, 4000), rng.uniform(-3, 3, 4000)))
    for beta_m in (0.05, 0.2, 0.5, 1.0):
        params = hairjax.HairParams(1.55, [0.5], beta_m, 0.5, 0.0)
        exact = hairjax.bcsdf(params, wo, wi, 0.3)
        other = hairjax.bcsdf(params, wo, wi, 0.3, longitudinal=longitudinal)
        big = np.asarray(exact) > 1e-3 * float(jnp.max(exact))
        rel = np.abs(np.asarray(other / exact - 1.0))[big]
        assert np.max(rel) < 0.025


def test_exact_mp_normalised_and_stable_for_tiny_variance():
    """int M_p cos(theta_i) d theta_i = 1 for v from 1e-4 to 10, and no overflow in float32."""
    from hairjax._longitudinal import mp

    x, w = np.polynomial.legendre.leggauss(4000)
    theta_i = 0.5 * np.pi * x
    for v in (1e-4, 1e-3, 0.05, 1.0, 10.0):
        for theta_o in (0.0, 0.7, -1.4):
            m = mp(v, np.sin(theta_i), np.cos(theta_i), np.sin(theta_o), np.cos(theta_o))
            np.testing.assert_allclose(
                float(jnp.sum(m * np.cos(theta_i) * w * 0.5 * np.pi)), 1.0, rtol=2e-3 if v < 1e-3 else 1e-8
            )
            m32 = mp(
                jnp.float32(v),
                jnp.asarray(np.sin(theta_i), jnp.float32),
                jnp.asarray(np.cos(theta_i), jnp.float32),
                jnp.float32(np.sin(theta_o)),
                jnp.float32(np.cos(theta_o)),
            )
            assert m32.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(m32)))
            np.testing.assert_allclose(
                np.asarray(m32), np.asarray(m), rtol=2e-3, atol=1e-6 * float(jnp.max(m))
            )


@pytest.mark.parametrize(
    "dtype, value_tol, slope_tol", [(jnp.float32, 1e-6, 1e-5), (jnp.float64, 1e-14, 1e-14)]
)
def test_log_i0e_matches_scipy(dtype, value_tol, slope_tol):
    """log i0e and its slope I1/I0 - 1 against scipy.special (Cephes, float64) for x in [0, 1e6].

    float32 uses hairjax's fitted polynomials; the bound is a few ulp of the value (jax's own
    float32 i0e is 4e-7 off). The slope is what reverse mode uses (custom JVP).
    """
    from scipy.special import i0e, i1e

    from hairjax._longitudinal import log_i0e

    x = np.concatenate([np.linspace(0.0, 10.0, 5001), np.geomspace(10.0, 1e6, 5001)])
    xx = jnp.asarray(x, dtype)
    x64 = np.asarray(xx, np.float64)
    value = np.asarray(log_i0e(xx), np.float64)
    slope = np.asarray(jax.vmap(jax.grad(log_i0e))(xx), np.float64)
    assert np.max(np.abs(value - np.log(i0e(x64)))) < value_tol
    assert np.max(np.abs(slope - (i1e(x64) / i0e(x64) - 1.0))) < slope_tol


def test_exact_mp_custom_derivative_matches_autodiff_of_the_formula():
    """The hand-written JVP of log M_p equals plain autodiff of d'Eon's formula (jax i0e),
    w.r.t. v and both inclinations, from v = 1e-3 to 100 (float64)."""
    from jax.scipy.special import i0e

    from hairjax._longitudinal import log_mp_exact, one_minus_cos_sum

    def plain(v, ti, to):
        si, ci, so, co = jnp.sin(ti), jnp.cos(ti), jnp.sin(to), jnp.cos(to)
        inv_v = 1.0 / v
        return (
            -jnp.log(v)
            - jnp.log1p(-jnp.exp(-2.0 * inv_v))
            - one_minus_cos_sum(si, ci, so, co) * inv_v
            + jnp.log(i0e(ci * co * inv_v))
        )

    def ours(v, ti, to):
        return log_mp_exact(v, jnp.sin(ti), jnp.cos(ti), jnp.sin(to), jnp.cos(to))

    rng = np.random.default_rng(5)
    for v in (1e-3, 0.05, 0.3, 4.0, 100.0):
        for ti, to in rng.uniform(-1.5, 1.5, (4, 2)):
            g = jax.grad(ours, argnums=(0, 1, 2))(v, ti, to)
            g_ref = jax.grad(plain, argnums=(0, 1, 2))(v, ti, to)
            np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-12 * max(1.0, abs(float(g_ref[0]))))
        check_grads(ours, (v, 0.4, -0.2), order=2, modes=("fwd", "rev"), eps=1e-4 * min(v, 1.0))


FIELDS = ("eta", "sigma_a", "beta_m", "beta_n", "alpha")


def _params_fn(fn, base):
    def f(eta, sigma_a, beta_m, beta_n, alpha):
        return fn(hairjax.HairParams(eta, sigma_a, beta_m, beta_n, alpha))

    return f, (base.eta, base.sigma_a, base.beta_m, base.beta_n, base.alpha)


def test_check_grads_every_parameter():
    """Derivatives w.r.t. every HairParams field match finite differences, near and far field."""
    base = hairjax.HairParams(1.55, jnp.array([0.3, 0.9]), 0.35, 0.4, 0.05)
    wo = jnp.asarray(_direction(0.3, 0.2))
    wi = jnp.asarray(_direction([-0.25, 0.1], [2.5, -1.0]))
    near = jax.jit(lambda p: hairjax.bcsdf(p, wo, wi, 0.3))
    far = jax.jit(lambda p: hairjax.bcsdf_far(p, wo, wi, order=16))
    for fn in (near, far):
        f, args = _params_fn(fn, base)
        check_grads(f, args, order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-5)


EDGE_BETA = (0.01, 1.0)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_finite_values_and_gradients_on_edges(dtype):
    """Values and gradients w.r.t. all parameters finite at beta = 0.01 and 1, h = +-1,
    grazing wo and wi (theta = +-pi/2, and directions along the axis), sigma_a = 0, eta = 1.
    (Mitsuba's azimuthal-roughness gradient is NaN below beta_n ~ 0.15.)"""
    dt = jnp.dtype(dtype)
    thetas = (0.0, np.pi / 2, -np.pi / 2 + 1e-7, 1.2)
    wo = _direction(np.array(thetas)[:, None], np.array([0.0, 2.0])[None, :]).reshape(-1, 3)
    wi = _direction(np.array(thetas)[None, :], np.array([np.pi, -0.5])[:, None]).reshape(-1, 3)
    wo, wi = jnp.asarray(np.repeat(wo, 8, 0)[: 8 * 8], dt), jnp.asarray(np.tile(wi, (8, 1))[: 8 * 8], dt)
    near = jax.jit(lambda p, h: hairjax.bcsdf(p, wo, wi, h))
    far = jax.jit(lambda p, h: hairjax.bcsdf_far(p, wo, wi, order=8))
    grads = [jax.jit(jax.grad(lambda p, h, fn=fn: jnp.sum(fn(p, h)))) for fn in (near, far)]
    for h in (-1.0, 1.0, 0.0):
        for beta_m, beta_n, sigma, eta in itertools.product(EDGE_BETA, EDGE_BETA, (0.0, 5.0), (1.0, 1.55)):
            base = hairjax.HairParams(
                jnp.asarray(eta, dt),
                jnp.asarray([sigma], dt),
                jnp.asarray(beta_m, dt),
                jnp.asarray(beta_n, dt),
                jnp.asarray(0.05, dt),
            )
            for fn, grad in zip((near, far), grads):
                val = fn(base, jnp.asarray(h, dt))
                assert val.dtype == dt and np.all(np.isfinite(np.asarray(val)))
                g = grad(base, jnp.asarray(h, dt))
                for name in FIELDS:
                    assert np.all(np.isfinite(np.asarray(getattr(g, name)))), (
                        name,
                        h,
                        beta_m,
                        beta_n,
                        sigma,
                        eta,
                    )


def test_gradient_wrt_directions_finite_along_axis():
    """A direction exactly along the fiber axis has no azimuth; its gradient stays finite."""
    params = hairjax.HairParams()
    wo = jnp.array([0.3, 0.954, 0.0]) / jnp.linalg.norm(jnp.array([0.3, 0.954, 0.0]))
    g = jax.grad(lambda wi: jnp.sum(hairjax.bcsdf(params, wo, wi, 0.2)))(jnp.array([1.0, 0.0, 0.0]))
    assert np.all(np.isfinite(np.asarray(g)))


def test_spectral_channels_match_per_channel_loop():
    """Any number of channels in one call equals a loop over single channels."""
    sigma = jnp.linspace(0.05, 3.0, 31)
    wo = jnp.asarray(_direction(0.3, 0.0))
    wi = jnp.asarray(_direction(-0.2, np.linspace(-3, 3, 17)))
    allc = hairjax.bcsdf_far(hairjax.HairParams(1.55, sigma, 0.3, 0.3, 0.03), wo, wi, order=16)
    for c in (0, 7, 30):
        one = hairjax.bcsdf_far(hairjax.HairParams(1.55, sigma[c : c + 1], 0.3, 0.3, 0.03), wo, wi, order=16)
        np.testing.assert_allclose(np.asarray(allc[:, c]), np.asarray(one[:, 0]), rtol=1e-13)


def test_new_parameter_values_do_not_recompile():
    f = jax.jit(lambda p, wo, wi: hairjax.bcsdf(p, wo, wi, 0.1))
    wo, wi = jnp.asarray(_direction(0.3, 0.0)), jnp.asarray(_direction(-0.3, 2.0))
    f(hairjax.HairParams(1.55, [0.1, 0.2, 0.3]), wo, wi)
    n = f._cache_size()
    f(hairjax.HairParams(1.6, [0.4, 0.2, 0.1], 0.2, 0.7, 0.01), wo, wi)
    assert f._cache_size() == n


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_direction_rule_reads_the_decoded_length(dtype):
    """The unit-length rule of wo and wi reads the decode's cos theta, NaN where |w| fails
    (hairjax._validate.flag_failed_direction; docs/performance.md), not w again.
    Expected, from the documented rule (|w|^2 within 2e-3 of 1): lengths 1 +- 0.9e-3 pass,
    1 +- 1.1e-3, 0, NaN and Inf components fail with a message naming the argument."""
    wo, wi = _direction(0.3, 0.0).astype(dtype), _direction(-0.3, 2.0).astype(dtype)
    params = jax.tree.map(lambda x: jnp.asarray(x, dtype), hairjax.HairParams())
    for scale in (1.0 - 0.9e-3, 1.0 + 0.9e-3):
        assert np.all(np.isfinite(np.asarray(hairjax.bcsdf(params, wo * scale, wi, 0.0))))
    bad = [
        wo * (1.0 - 1.1e-3),
        wo * (1.0 + 1.1e-3),
        0.0 * wo,
        np.array([np.nan, 0.0, 1.0], dtype),
        np.array([0.0, np.inf, 0.0], dtype),
    ]
    for w in bad:
        with pytest.raises(Exception, match="wo must be a finite unit vector"):
            hairjax.bcsdf(params, w, wi, 0.0)
        with pytest.raises(Exception, match="wi must be a finite unit vector"):
            hairjax.bcsdf_value_and_grad(params, wo, w, 0.0)


def test_invalid_parameters_name_the_field():
    """Bad values that reach bcsdf (here through eqx.tree_at, as a traced value would: a
    concrete one is refused by HairParams itself, tests/test_params.py) raise naming
    params.<field>; bad shapes and options raise ValueError."""
    wo, wi = jnp.asarray(_direction(0.3, 0.0)), jnp.asarray(_direction(-0.3, 2.0))
    bad = {
        "eta": 0.9,
        "sigma_a": jnp.array([-0.1, 0.2, 0.3]),
        "beta_m": 0.0,
        "beta_n": 1.5,
        "alpha": jnp.nan,
    }
    for name, value in bad.items():
        params = eqx.tree_at(lambda p, name=name: getattr(p, name), hairjax.HairParams(), jnp.asarray(value))
        with pytest.raises(Exception, match=rf"params\.{name} must be"):
            hairjax.bcsdf(params, wo, wi, 0.0)
    with pytest.raises(Exception, match="h must be"):
        hairjax.bcsdf(hairjax.HairParams(), wo, wi, 1.5)
    with pytest.raises(Exception, match="wi must be"):
        hairjax.bcsdf(hairjax.HairParams(), wo, 2 * wi, 0.0)
    with pytest.raises(ValueError, match="longitudinal must be"):
        hairjax.bcsdf(hairjax.HairParams(), wo, wi, 0.0, longitudinal="bessel")
    with pytest.raises(ValueError, match="azimuthal must be"):
        hairjax.bcsdf_far(hairjax.HairParams(), wo, wi, azimuthal="roots")


@pytest.mark.parametrize("azimuthal", ["marschner", "marschner_cubic"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_marschner_values_and_gradients_finite(azimuthal, dtype):
    """Marschner's root sum stays finite at grazing theta_o, eta' >= 2 and eta near 1, and so
    do its gradients (implicit derivative of the bisected roots). Known exception, documented
    in docs/stability.md: d/d eta at eta = 1 exactly in float32, where TT is a Dirac delta."""
    dt = jnp.dtype(dtype)
    wo = jnp.asarray(_direction(np.array([0.0, 1.2, np.pi / 2]), 0.0), dt)
    wi = jnp.asarray(
        _direction(
            np.array([0.0, -1.2, np.pi / 2])[:, None], np.array([0.0, 1.0, np.pi, -2.0])[None]
        ).reshape(-1, 3),
        dt,
    )
    wo, wi = jnp.repeat(wo, wi.shape[0], 0), jnp.tile(wi, (3, 1))
    f = jax.jit(lambda p: jnp.sum(hairjax.bcsdf_far(p, wo, wi, azimuthal=azimuthal)))
    for eta in (1.0, 1.001, 1.55, 2.5):
        params = hairjax.HairParams(
            jnp.asarray(eta, dt),
            jnp.asarray([0.5], dt),
            jnp.asarray(0.3, dt),
            jnp.asarray(0.3, dt),
            jnp.asarray(0.05, dt),
        )
        assert np.isfinite(float(f(params)))
        if eta == 1.0 and dtype == "float32":
            continue
        g = jax.grad(f)(params)
        for name in FIELDS:
            assert np.all(np.isfinite(np.asarray(getattr(g, name)))), (name, eta)


def _random_pairs(n, seed, dtype=np.float64):
    rng = np.random.default_rng(seed)
    wo = _direction(rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n))
    wi = _direction(rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n))
    return jnp.asarray(wo, dtype), jnp.asarray(wi, dtype), jnp.asarray(rng.uniform(-1, 1, n), dtype)


CLOSED_PARAMS = (
    hairjax.HairParams(1.55, jnp.array([0.06, 0.1, 0.2]), 0.3, 0.3, 0.035),  # blond, typical
    hairjax.HairParams(1.3, jnp.array([2.0, 3.5, 5.0]), 0.08, 0.9, -0.05),  # dark, smooth, rough N
    hairjax.HairParams(2.2, jnp.array([0.0, 0.5, 0.0]), 0.9, 0.05, 0.1),  # eta' > 2, no absorption
)


@pytest.mark.parametrize("p_max, residual", [(3, True), (1, True), (2, False), (4, True)])
def test_closed_gradient_equals_autodiff(p_max, residual):
    """gradient="closed" and bcsdf_value_and_grad against reverse-mode autodiff of the plain
    kernel (gradient="autodiff", itself checked against finite differences above): the same
    values (to rounding for the fused pass, which sums the terms in another order), and parameter gradients of a weighted sum equal to rounding, float64."""
    wo, wi, h = _random_pairs(300, 7)
    weight = jnp.asarray(np.random.default_rng(8).uniform(-1, 2, (300, 3)))

    def loss(params, gradient):
        return jnp.sum(
            weight * hairjax.bcsdf(params, wo, wi, h, p_max=p_max, residual=residual, gradient=gradient)
        )

    ref = jax.jit(jax.value_and_grad(functools.partial(loss, gradient="autodiff")))
    closed = jax.jit(jax.value_and_grad(functools.partial(loss, gradient="closed")))
    fused = jax.jit(
        lambda p: hairjax.bcsdf_value_and_grad(p, wo, wi, h, weight, p_max=p_max, residual=residual)
    )
    plain = jax.jit(lambda p: hairjax.bcsdf(p, wo, wi, h, p_max=p_max, residual=residual))
    for params in CLOSED_PARAMS:
        value_ref, grad_ref = ref(params)
        value, grad = closed(params)
        s, grad_fused = fused(params)
        np.testing.assert_allclose(
            np.asarray(s), np.asarray(plain(params)), rtol=1e-13
        )  # other summation order; exp(log M) at log M ~ -60
        np.testing.assert_allclose(float(value), float(value_ref), rtol=1e-13)
        for name in FIELDS:
            want = np.asarray(getattr(grad_ref, name))
            scale = np.max(np.abs(want))
            for got in (grad, grad_fused):
                np.testing.assert_allclose(
                    np.asarray(getattr(got, name)), want, rtol=1e-11, atol=1e-13 * scale, err_msg=name
                )


def test_closed_gradient_batched_parameters_and_directions():
    """Per-sample parameters (a fiber per pair, as in a fit over many fibers) get per-sample
    gradients, and derivatives w.r.t. wo, wi and h under gradient="closed" equal autodiff's."""
    wo, wi, h = _random_pairs(64, 3)
    rng = np.random.default_rng(4)
    params = hairjax.HairParams(
        jnp.asarray(rng.uniform(1.2, 2.0, 64)),
        jnp.asarray(rng.uniform(0, 3, (64, 3))),
        jnp.asarray(rng.uniform(0.05, 0.9, 64)),
        0.4,
        jnp.asarray(rng.uniform(-0.1, 0.1, 64)),
    )

    def loss(p, wo, wi, h, gradient):
        return jnp.sum(jnp.sin(hairjax.bcsdf(p, wo, wi, h, gradient=gradient)))

    args = (params, wo, wi, h)
    ref = jax.jit(jax.grad(functools.partial(loss, gradient="autodiff"), argnums=(0, 1, 2, 3)))(*args)
    got = jax.jit(jax.grad(functools.partial(loss, gradient="closed"), argnums=(0, 1, 2, 3)))(*args)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        assert a.shape == b.shape
        np.testing.assert_allclose(
            np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-13 * np.max(np.abs(np.asarray(b)))
        )
    s, g = hairjax.bcsdf_value_and_grad(params, wo, wi, h)
    g_ref = jax.grad(lambda p: jnp.sum(hairjax.bcsdf(p, wo, wi, h)))(params)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(
            np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-13 * np.max(np.abs(np.asarray(b)))
        )


def test_closed_gradient_broadcast_spectral_parameters():
    """The per-channel adjoint with parameters that broadcast against the directions: a
    5-wavelength sigma_a per fiber (2, 1, 5), eta per fiber (2, 1), beta_n per direction
    (3,), directions (2, 3, 3), and a cotangent with every axis. Expected values: reverse-mode
    autodiff of the plain kernel (gradient="autodiff"), shapes included."""
    rng = np.random.default_rng(11)
    wo, wi, h = (x.reshape((2, 3) + x.shape[1:]) for x in _random_pairs(6, 12))
    params = hairjax.HairParams(
        jnp.asarray(rng.uniform(1.3, 1.9, (2, 1))),
        jnp.asarray(rng.uniform(0.0, 4.0, (2, 1, 5))),
        0.35,
        jnp.asarray(rng.uniform(0.2, 0.6, 3)),
        -0.04,
    )
    cotangent = jnp.asarray(rng.normal(size=(2, 3, 5)))

    def loss(p, gradient):
        return jnp.sum(cotangent * hairjax.bcsdf(p, wo, wi, h, gradient=gradient))

    ref = jax.grad(functools.partial(loss, gradient="autodiff"))(params)
    got = jax.grad(functools.partial(loss, gradient="closed"))(params)
    s, fused = hairjax.bcsdf_value_and_grad(params, wo, wi, h, cotangent)
    np.testing.assert_allclose(np.asarray(s), np.asarray(hairjax.bcsdf(params, wo, wi, h)), rtol=1e-12)
    for grads in (got, fused):
        for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(ref)):
            assert a.shape == b.shape and a.dtype == b.dtype
            np.testing.assert_allclose(
                np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-13 * np.max(np.abs(np.asarray(b)))
            )


def test_closed_gradient_matches_finite_differences():
    """The closed-form adjoint against central finite differences (independent of autodiff)."""
    base = hairjax.HairParams(1.55, jnp.array([0.3, 0.9]), 0.35, 0.4, 0.05)
    wo = jnp.asarray(_direction(0.3, 0.2))
    wi = jnp.asarray(_direction([-0.25, 0.1], [2.5, -1.0]))
    f, args = _params_fn(jax.jit(lambda p: hairjax.bcsdf(p, wo, wi, 0.3, gradient="closed")), base)
    check_grads(f, args, order=1, modes=("rev",), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_closed_gradient_finite_on_edges(dtype):
    """gradient="closed" and bcsdf_value_and_grad give finite gradients of the input dtype on
    the edges of the valid domain (beta = 0.01 and 1, h = +-1, grazing and axial directions,
    sigma_a = 0, eta = 1). Agreement with autodiff is tested on generic inputs above: at the
    corner eta = 1 with a direction along the axis d/d eta ~ 1 / cos^2 theta ~ 1e18, where
    forward- and reverse-mode autodiff themselves differ by 15 % (the closed form takes the
    forward-mode value)."""
    dt = jnp.dtype(dtype)
    thetas = (0.0, np.pi / 2, -np.pi / 2 + 1e-7, 1.2)
    wo = _direction(np.array(thetas)[:, None], np.array([0.0, 2.0])[None, :]).reshape(-1, 3)
    wi = _direction(np.array(thetas)[None, :], np.array([np.pi, -0.5])[:, None]).reshape(-1, 3)
    wo, wi = jnp.asarray(np.repeat(wo, 8, 0), dt), jnp.asarray(np.tile(wi, (8, 1)), dt)
    closed = jax.jit(jax.grad(lambda p, h: jnp.sum(hairjax.bcsdf(p, wo, wi, h, gradient="closed"))))
    fused = jax.jit(lambda p, h: hairjax.bcsdf_value_and_grad(p, wo, wi, h)[1])
    for h in (-1.0, 1.0, 0.0):
        for beta_m, beta_n, sigma, eta in itertools.product(EDGE_BETA, EDGE_BETA, (0.0, 5.0), (1.0, 1.55)):
            base = hairjax.HairParams(
                jnp.asarray(eta, dt),
                jnp.asarray([sigma], dt),
                jnp.asarray(beta_m, dt),
                jnp.asarray(beta_n, dt),
                jnp.asarray(0.05, dt),
            )
            for g in (closed(base, jnp.asarray(h, dt)), fused(base, jnp.asarray(h, dt))):
                for name in FIELDS:
                    assert getattr(g, name).dtype == dt, name
                    assert np.all(np.isfinite(np.asarray(getattr(g, name)))), (
                        name,
                        h,
                        beta_m,
                        beta_n,
                        sigma,
                        eta,
                    )


def test_closed_gradient_bad_options():
    wo, wi = jnp.asarray(_direction(0.3, 0.0)), jnp.asarray(_direction(-0.3, 2.0))
    with pytest.raises(ValueError, match="gradient must be one of"):
        hairjax.bcsdf(hairjax.HairParams(), wo, wi, 0.0, gradient="adjoint")
    with pytest.raises(ValueError, match="longitudinal='exact' and detector='logistic'"):
        hairjax.bcsdf(hairjax.HairParams(), wo, wi, 0.0, longitudinal="pbrt", gradient="closed")
    with pytest.raises(ValueError, match="cotangent of shape"):
        hairjax.bcsdf_value_and_grad(hairjax.HairParams(), wo, wi, 0.0, jnp.ones(4))
    with pytest.raises(Exception, match=r"params\.beta_m"):
        hairjax.bcsdf_value_and_grad(eqx.tree_at(lambda p: p.beta_m, hairjax.HairParams(), 0.0), wo, wi, 0.0)
