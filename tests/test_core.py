"""The projected 2D kernels against the independent 3D ray tracer (hairjax.reference).

The tracer does vector Snell, 3D Fresnel at the true incidence angle and Beer-Lambert along
the real 3D path; it shares no code with the kernels under test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import hairjax
from hairjax import reference

RNG = np.random.default_rng(20261213)


def _random_rays(n, *, eta_range=(1.01, 3.0), theta_max=np.radians(89.9)):
    theta = RNG.uniform(-theta_max, theta_max, n)
    phi = RNG.uniform(-np.pi, np.pi, n)
    h = RNG.uniform(-1.0, 1.0, n)
    h[:4] = [-1.0, 1.0, 0.0, 0.999999]
    eta = RNG.uniform(*eta_range, n)
    wo = np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)
    return theta, h, eta, wo


def test_projected_fresnel_equals_3d_fresnel():
    """Both polarisations from the projected plane equal reference.fresnel_3d at the true angle.

    Expected values: reference.fresnel_3d(cos(theta) cos(gamma_i), eta), the textbook 3D
    Fresnel equations, over theta in (-89.9, 89.9) deg, h in [-1, 1], eta in [1.01, 3].
    """
    theta, h, eta, _ = _random_rays(20000)
    r_s, r_p = hairjax.fresnel_components(h, theta, eta)
    cos_3d = np.cos(theta) * np.sqrt(1.0 - h * h)
    ref_s, ref_p = reference.fresnel_3d(cos_3d, eta)
    np.testing.assert_allclose(np.asarray(r_s), ref_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r_p), ref_p, rtol=0, atol=1e-12)
    f = hairjax.fresnel(h, theta, eta)
    np.testing.assert_allclose(np.asarray(f), 0.5 * (ref_s + ref_p), rtol=0, atol=1e-12)


def test_unpolarised_fresnel_fractions():
    """F and 1 - F of the lobes (each one fraction, hairjax._fresnel.unpolarised) against the
    textbook 3D Fresnel equations, and finite with finite derivatives for any eta >= 1.

    Expected values: reference.fresnel_3d(cos(theta) cos(gamma_i), eta) in float64, with
    1 - F as (t_s + t_p) / 2 from t = 1 - r of the reference (relative, where 1 - F > 1e-6:
    float64 1 - r keeps ~10 digits there). Then, in float32 and float64, eta from 1 to 1e15
    at grazing theta and |h| = 1, where the form must stay within range (its terms are
    divided by eta) and take the eta = 1 limit F = 0 where all its terms vanish.
    """
    from hairjax._attenuation import path_geometry

    theta, h, eta, _ = _random_rays(20000)
    sin_t, cos_t = np.sin(theta), np.cos(theta)
    geo = path_geometry(jnp.asarray(h), jnp.asarray(sin_t), jnp.asarray(cos_t), jnp.asarray(eta))
    ref_s, ref_p = reference.fresnel_3d(cos_t * np.sqrt(1.0 - h * h), eta)
    np.testing.assert_allclose(np.asarray(geo.f), 0.5 * (ref_s + ref_p), rtol=0, atol=1e-12)
    ref_t = 0.5 * ((1.0 - ref_s) + (1.0 - ref_p))
    keep = ref_t > 1e-6
    np.testing.assert_allclose(np.asarray(geo.one_minus_f)[keep], ref_t[keep], rtol=1e-8)

    grid = np.array(
        np.meshgrid(
            (-1.0, 0.3, 1.0), (0.0, 1e-7, 0.5, 1.0), (1.0, 1.0 + 1e-6, 1.55, 1e3, 1e9, 1e15), indexing="ij"
        )
    ).reshape(3, -1)
    for dtype in ("float32", "float64"):
        h, cos_theta, eta = (jnp.asarray(x, dtype) for x in grid)
        sin_theta = jnp.sqrt(1.0 - cos_theta * cos_theta)

        def parts(h, cos_theta, eta):
            g = path_geometry(h, sin_theta, cos_theta, eta)
            return jnp.stack([g.f, g.one_minus_f])

        vals = parts(h, cos_theta, eta)
        assert np.all(np.isfinite(vals)) and np.all((vals >= 0) & (vals <= 1 + 1e-6)), dtype
        np.testing.assert_allclose(np.asarray(vals.sum(0)), 1.0, rtol=1e-5 if dtype == "float32" else 1e-12)
        for k in range(3):
            grad = jax.grad(lambda *a: jnp.sum(parts(*a)), argnums=k)(h, cos_theta, eta)
            assert np.all(np.isfinite(grad)), (dtype, k)
        at_one = np.asarray(eta) == 1.0
        assert np.all(np.asarray(vals[0])[at_one] <= 1e-6), dtype  # no reflection at eta = 1


def test_eta_prime_for_snell_eta_double_prime_only_for_parallel_fresnel():
    """Using eta'' in Snell's law (the classic mistake) is wrong by up to ~0.65 in r_p.

    Independent check that the test above is sensitive: the wrong formula, written out here,
    disagrees with the 3D reference by a large margin.
    """
    theta = np.radians(np.linspace(0, 85, 200))[:, None]
    h = np.linspace(-0.999, 0.999, 201)[None, :]
    eta = 1.55
    eta2 = np.asarray(hairjax.anti_bravais_index(theta, eta))
    cos_gi = np.sqrt(1 - h * h)
    sin_gt_wrong = np.clip(h / eta2, -1, 1)
    cos_gt_wrong = np.sqrt(1 - sin_gt_wrong**2)
    r_p_wrong = ((eta2 * cos_gi - cos_gt_wrong) / (eta2 * cos_gi + cos_gt_wrong)) ** 2
    _, ref_p = reference.fresnel_3d(np.cos(theta) * cos_gi, eta)
    assert np.max(np.abs(r_p_wrong - ref_p)) > 0.3


def test_bravais_closed_forms():
    """eta'(0) = eta''(0) = eta; eta' eta'' = eta^2 (seed, section 3)."""
    theta = np.linspace(-1.5, 1.5, 31)
    for eta in (1.01, 1.55, 3.0):
        e1 = np.asarray(hairjax.bravais_index(theta, eta))
        e2 = np.asarray(hairjax.anti_bravais_index(theta, eta))
        np.testing.assert_allclose(e1 * e2, eta * eta, rtol=1e-13)
        np.testing.assert_allclose(hairjax.bravais_index(0.0, eta), eta, rtol=1e-15)
        assert np.all(e1 >= eta - 1e-15)


@pytest.mark.parametrize("p", range(6))
def test_attenuation_and_exit_azimuth_equal_3d_tracer(p):
    """A_p and Phi(p, h) equal the 3D tracer's throughput and exit azimuth, to 1e-10.

    Expected values: reference.trace (vector Snell, 3D Fresnel, Beer-Lambert on the 3D path).
    Azimuths compared modulo 2 pi; |h| <= 0.9999 for the azimuth, where the asin in the
    closed form is well conditioned (at |h| = 1 d gamma / dh is infinite).
    """
    theta, h, eta, wo = _random_rays(3000, eta_range=(1.01, 2.5), theta_max=np.radians(89.0))
    sigma_a = RNG.uniform(0.0, 3.0, (theta.size, 3))
    tr = reference.trace(wo, h, eta, sigma_a, p)
    a_p = np.asarray(hairjax.attenuation(p, h, theta, eta, sigma_a))
    np.testing.assert_allclose(a_p, tr.throughput, rtol=1e-10, atol=1e-13)
    phi = np.asarray(hairjax.exit_azimuth(p, h, theta, eta))
    d = reference.wrap_angle(phi - tr.phi_diff)
    ok = np.abs(h) <= 0.9999
    np.testing.assert_allclose(d[ok], 0.0, atol=1e-10)


def test_paths_sum_to_one_without_absorption():
    """At sigma_a = 0, A_0 + ... + A_{P-1} + residual(P) = 1 (energy); also vs the tracer's residual."""
    theta, h, eta, wo = _random_rays(2000)
    for p_max in (1, 2, 3, 5):
        total = sum(hairjax.attenuation(p, h, theta, eta, 0.0) for p in range(p_max))
        total = total + hairjax.attenuation_residual(p_max, h, theta, eta, 0.0)
        np.testing.assert_allclose(np.asarray(total), 1.0, atol=1e-12)
    sigma_a = RNG.uniform(0.0, 2.0, theta.size)
    ref = reference.trace_all(wo, h, eta, sigma_a, 3)
    # A per-ray sigma_a is a one-channel axis (a bare (N,) would be read as N channels).
    res = hairjax.attenuation_residual(3, h, theta, eta, sigma_a[:, None])[:, 0]
    np.testing.assert_allclose(np.asarray(res), ref.residual, rtol=1e-9, atol=1e-13)


def test_channel_axis_broadcasts():
    """A trailing channel axis on sigma_a gives per-channel results equal to scalar calls."""
    sigma_a = jnp.array([0.2, 0.5, 1.7])
    h = jnp.linspace(-1, 1, 7)
    a = hairjax.attenuation(2, h, 0.3, 1.55, sigma_a)
    assert a.shape == (7, 3)
    for c in range(3):
        np.testing.assert_allclose(a[:, c], hairjax.attenuation(2, h, 0.3, 1.55, sigma_a[c]), rtol=1e-14)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_dtype_follows_inputs(dtype):
    h = jnp.asarray(0.3, dtype)
    out = hairjax.attenuation(
        1, h, jnp.asarray(0.2, dtype), jnp.asarray(1.55, dtype), jnp.asarray([0.1, 0.2], dtype)
    )
    assert out.dtype == jnp.dtype(dtype)
    assert hairjax.exit_azimuth(2, h, jnp.asarray(0.2, dtype), jnp.asarray(1.55, dtype)).dtype == jnp.dtype(
        dtype
    )
    assert hairjax.fresnel(h, jnp.asarray(0.2, dtype), jnp.asarray(1.55, dtype)).dtype == jnp.dtype(dtype)


def test_jit_vmap_grad_compose():
    f = jax.jit(jax.vmap(jax.grad(lambda h, e: hairjax.attenuation(1, h, 0.3, e, 0.5)), in_axes=(0, None)))
    g = f(jnp.linspace(-0.9, 0.9, 5), 1.6)
    assert g.shape == (5,) and np.all(np.isfinite(g))


@pytest.mark.parametrize("p", [0, 1, 2, 3])
def test_check_grads_inside_domain(p):
    """Forward- and reverse-mode derivatives against finite differences (jax.test_util)."""
    args = (jnp.array(0.37), jnp.array(0.41), jnp.array(1.55), jnp.array(0.8))
    check_grads(lambda h, t, e, s: hairjax.attenuation(p, h, t, e, s), args, order=2, modes=("fwd", "rev"))
    check_grads(lambda h, t, e: hairjax.exit_azimuth(p, h, t, e), args[:3], order=2, modes=("fwd", "rev"))
    check_grads(
        lambda h, t, e, s: hairjax.attenuation_residual(p + 1, h, t, e, s),
        args,
        order=1,
        modes=("fwd", "rev"),
    )
    check_grads(lambda h, t, e: hairjax.fresnel_components(h, t, e), args[:3], order=2, modes=("fwd", "rev"))


EDGE_H = (-1.0, 1.0, 0.0)
EDGE_THETA = (-np.pi / 2, np.pi / 2, 0.0, 1.5707)
EDGE_ETA = (1.0, 1.0 + 1e-6, 1.55)
EDGE_SIGMA = (0.0, 1e3)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_values_and_gradients_finite_on_domain_edges(dtype):
    """No NaN or Inf in values or gradients exactly at h = +-1, theta = +-pi/2, sigma_a = 0,
    sigma_a = 1e3 and eta -> 1, in both precisions (all combinations)."""
    grid = np.array(np.meshgrid(EDGE_H, EDGE_THETA, EDGE_ETA, EDGE_SIGMA, indexing="ij")).reshape(4, -1)
    h, theta, eta, sigma_a = (jnp.asarray(x, dtype) for x in grid)

    def quantities(h, theta, eta, sigma_a):
        out = [hairjax.fresnel(h, theta, eta), *hairjax.fresnel_components(h, theta, eta)]
        for p in range(4):
            out.append(hairjax.attenuation(p, h, theta, eta, sigma_a))
            out.append(hairjax.exit_azimuth(p, h, theta, eta))
        out.append(hairjax.attenuation_residual(3, h, theta, eta, sigma_a))
        return jnp.stack(out)

    vals = jax.vmap(quantities)(h, theta, eta, sigma_a)
    assert np.all(np.isfinite(vals))
    jac = jax.vmap(jax.jacrev(quantities, argnums=(0, 1, 2, 3)))(h, theta, eta, sigma_a)
    for j in jac:
        assert np.all(np.isfinite(j))


def test_invalid_inputs_name_the_argument():
    with pytest.raises(Exception, match="eta must be"):
        hairjax.attenuation(1, 0.1, 0.1, 0.9, 0.1)
    with pytest.raises(Exception, match="eta must be"):
        hairjax.fresnel(0.1, 0.1, jnp.inf)
    with pytest.raises(Exception, match="sigma_a must be"):
        hairjax.attenuation(1, 0.1, 0.1, 1.5, -0.1)
    with pytest.raises(Exception, match=r"h must be .*\[-1, 1\]"):
        hairjax.fresnel(1.01, 0.1, 1.5)
    with pytest.raises(Exception, match="h must be"):
        hairjax.fresnel(jnp.nan, 0.1, 1.5)
    with pytest.raises(Exception, match="theta must be"):
        hairjax.exit_azimuth(0, 0.1, 2.0, 1.5)
    with pytest.raises(ValueError, match="p must be"):
        hairjax.attenuation(-1, 0.1, 0.1, 1.5, 0.1)
    with pytest.raises(ValueError, match="p_max must be"):
        hairjax.attenuation_residual(0, 0.1, 0.1, 1.5, 0.1)
    # Under jit too: the check is a run-time value check, not a trace-time one.
    with pytest.raises(Exception, match="sigma_a must be"):
        jax.jit(lambda s: hairjax.attenuation(1, 0.1, 0.1, 1.5, s))(jnp.array(-1.0))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_safe_sqrt_and_safe_div_values_and_derivatives(dtype):
    """Expected values from the definitions in hairjax/_safe.py and docs/conventions.md:
    safe_sqrt(x) = sqrt(max(x, 0)) with derivative 1 / (2 sqrt x) above 0 and 0 at and below
    0; safe_div(a, b) = a / b, and 0 with zero derivatives where b == 0. Both end in their
    sqrt or divide (for XLA's fusion, docs/performance.md): first and second derivatives
    stay finite in forward and reverse mode, and values are those of NumPy."""
    from hairjax._safe import safe_div, safe_sqrt

    x = jnp.asarray([-2.0, -1e-30, 0.0, 1e-30, 0.25, 4.0], dtype)
    np.testing.assert_array_equal(np.asarray(safe_sqrt(x)), np.sqrt(np.maximum(np.asarray(x), 0.0)))
    d = jax.vmap(jax.grad(safe_sqrt))(x)
    xs = np.asarray(x, np.float64)
    expected = np.where(xs > 0, 0.5 / np.sqrt(np.where(xs > 0, xs, 1.0)), 0.0)
    np.testing.assert_allclose(np.asarray(d, np.float64), expected, rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(jax.jacfwd(safe_sqrt))(x), np.float64), expected, rtol=1e-6
    )
    # Second derivative: -1 / (4 x^1.5) above 0 (it overflows float32 below x ~ 1e-25, as the
    # true value does), 0 at and below 0.
    x2 = x[jnp.asarray([0, 1, 2, 4, 5])]
    d2 = jax.vmap(jax.grad(jax.grad(safe_sqrt)))(x2)
    np.testing.assert_allclose(
        np.asarray(d2, np.float64), [0.0, 0.0, 0.0, -0.25 * 0.25**-1.5, -0.25 * 4.0**-1.5], rtol=1e-6
    )

    a = jnp.asarray([3.0, -2.0, 5.0], dtype)
    b = jnp.asarray([2.0, 0.0, -4.0], dtype)
    np.testing.assert_allclose(np.asarray(safe_div(a, b)), [1.5, 0.0, -1.25])
    da, db = jax.vmap(jax.grad(safe_div, argnums=(0, 1)))(a, b)
    np.testing.assert_allclose(np.asarray(da), [0.5, 0.0, -0.25])
    np.testing.assert_allclose(np.asarray(db), [-0.75, 0.0, -5.0 / 16.0])
    h = jax.vmap(jax.hessian(safe_div, argnums=(0, 1)))(a, b)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(h))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_div_by_nonnegative_values_and_derivatives(dtype):
    """div_by_nonnegative(a, b) (hairjax/_safe.py): a / b for b = 0 or b >= sqrt(finfo.tiny),
    0 where b = 0. Expected values are the quotients themselves (a / b, -a / b^2 for the
    derivatives) and 0 at b = 0; the case that made autodiff of the plain max-guarded form
    NaN is a large cotangent at b = 0 (g / sqrt(tiny)^2 overflows float32, then times 0),
    which the projection meets at eta = 1 along the fiber axis."""
    from hairjax._safe import div_by_nonnegative

    floor = float(np.sqrt(np.finfo(dtype).tiny))
    a = jnp.asarray([3.0, 0.0, 5.0, 2.0, -1.0], dtype)
    b = jnp.asarray([2.0, 0.0, 0.0, floor, 1e6], dtype)
    an, bn = np.asarray(a, np.float64), np.asarray(b, np.float64)
    positive = bn > 0
    quotient = np.where(positive, an / np.where(positive, bn, 1.0), 0.0)
    np.testing.assert_allclose(np.asarray(div_by_nonnegative(a, b), np.float64), quotient, rtol=1e-6)
    expected_da = np.where(positive, 1.0 / np.where(positive, bn, 1.0), 0.0)
    expected_db = np.where(positive, -quotient / np.where(positive, bn, 1.0), 0.0)
    for mode in (jax.grad, jax.jacfwd):
        da, db = jax.vmap(mode(div_by_nonnegative, argnums=(0, 1)))(a, b)
        np.testing.assert_allclose(np.asarray(da, np.float64), expected_da, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(db, np.float64), expected_db, rtol=1e-6)
    g = jax.grad(lambda u, v: jnp.sum(jnp.asarray(1e30, dtype) * div_by_nonnegative(u, v)), argnums=(0, 1))(
        a[1:3], b[1:3]
    )
    np.testing.assert_array_equal(np.asarray(g[0]), 0.0)
    np.testing.assert_array_equal(np.asarray(g[1]), 0.0)
