"""Importance sampling (hairjax.sample / hairjax.pdf), tested the way pbrt and Mitsuba test
their hair samplers: sample weights at sigma_a = 0, the pdf against the sampler, a chi-square
goodness-of-fit of sampled directions against the pdf, normalisation, sampled vs uniform
estimates of an integral, and finiteness of values and gradients at the domain's edges.

Expected values come from the model's own invariants (docs/theory.md §8: the bracket
integrates to 1 at sigma_a = 0, each lobe M_p N_p integrates to 1) and from deterministic
Gauss-Legendre quadrature over the sphere, dw = d(sin theta) d(phi), which shares no code
with the sampler.
"""

import functools

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import hairjax
from hairjax import _sampling

sample = jax.jit(hairjax.sample, static_argnames=("p_max", "longitudinal"))
pdf = jax.jit(hairjax.pdf, static_argnames=("p_max", "longitudinal"))
bcsdf = jax.jit(hairjax.bcsdf, static_argnames=("p_max", "longitudinal"))


def _direction(theta, phi=0.0):
    """pbrt frame: x along the fiber, theta the inclination to the normal plane."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], axis=-1)


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)


def _sphere_rule(n_z, n_phi, order):
    """Gauss-Legendre product rule on the sphere in (z = sin theta, phi): cells of equal area.

    Returns the nodes as directions (n_z, n_phi, order^2, 3), their weights (same leading
    shape, summing to 4 pi) and the cell edges.
    """
    x, w = np.polynomial.legendre.leggauss(order)
    z_edges = np.linspace(-1.0, 1.0, n_z + 1)
    phi_edges = np.linspace(-np.pi, np.pi, n_phi + 1)
    hz, hp = 0.5 * np.diff(z_edges)[0], 0.5 * np.diff(phi_edges)[0]
    z = (0.5 * (z_edges[1:] + z_edges[:-1]))[:, None] + hz * x[None, :]  # (n_z, order)
    phi = (0.5 * (phi_edges[1:] + phi_edges[:-1]))[:, None] + hp * x[None, :]  # (n_phi, order)
    zz = np.broadcast_to(z[:, None, :, None], (n_z, n_phi, order, order))
    pp = np.broadcast_to(phi[None, :, None, :], (n_z, n_phi, order, order))
    c = np.sqrt(1.0 - zz * zz)
    dirs = np.stack([zz, c * np.cos(pp), c * np.sin(pp)], axis=-1).reshape(n_z, n_phi, order * order, 3)
    weights = np.broadcast_to((hz * hp) * (w[:, None] * w[None, :]).ravel(), (n_z, n_phi, order * order))
    return dirs, weights, z_edges, phi_edges


# ----------------------------------------------------------------------------
# Weights, pdf consistency, shapes and dtypes
# ----------------------------------------------------------------------------
BETAS = (0.1, 0.3, 0.5, 0.9)
H_VALUES = (-0.9, -0.3, 0.2, 0.8)
THETA_O = (-1.2, -0.4, 0.0, 0.7, 1.4)


def _weight_grid(n_samples, seed):
    """All (beta_m, beta_n, h, theta_o) combinations, tilt 3 deg, sigma_a = 0 (RGB)."""
    bm, bn, h, th = np.meshgrid(BETAS, BETAS, H_VALUES, THETA_O, indexing="ij")
    bm, bn, h, th = (a.reshape(-1, 1) for a in (bm, bn, h, th))  # (K, 1): one row per configuration
    params = hairjax.HairParams(
        eta=1.55, sigma_a=(0.0, 0.0, 0.0), beta_m=bm, beta_n=bn, alpha=np.radians(3.0)
    )
    wo = _direction(th, 0.3 * th)  # (K, 1, 3)
    u = np.random.default_rng(seed).random((bm.shape[0], n_samples, 4))
    return params, wo, h, u


@jax.jit
def _sample_and_pdf(params, wo, h, u):
    wi, density, weight = hairjax.sample(params, wo, h, u)
    return wi, density, weight, hairjax.pdf(params, wo, wi, h)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_weights_are_one_at_zero_absorption_and_pdf_matches(dtype):
    """At sigma_a = 0 every weight bcsdf / pdf is 1 (within 1e-3; pbrt's sampling-weights test),
    for beta_m, beta_n in {0.1, 0.3, 0.5, 0.9}, four h, five theta_o, tilt 3 deg; and the pdf
    sample returns equals pdf(wo, wi, h).

    Expected values: 1, because with the exact lobe the sampler's density is the bracket
    itself divided by sum_p A_p, which is 1 at sigma_a = 0 (docs/theory.md §8).
    """
    params, wo, h, u = _weight_grid(48, seed=1)
    wi, density, weight, density_again = _sample_and_pdf(
        _cast(params, dtype), jnp.asarray(wo, dtype), jnp.asarray(h, dtype), jnp.asarray(u, dtype)
    )
    k, n = u.shape[:2]
    assert wi.shape == (k, n, 3) and density.shape == (k, n) and weight.shape == (k, n, 3)
    assert wi.dtype == density.dtype == weight.dtype == jnp.dtype(dtype)
    wi, density, weight = (np.asarray(a, np.float64) for a in (wi, density, weight))
    assert np.all(np.isfinite(wi)) and np.all(density > 0)
    np.testing.assert_allclose(np.linalg.norm(wi, axis=-1), 1.0, atol=1e-6 if dtype == "float32" else 1e-13)
    tol = 1e-3 if dtype == "float32" else 1e-10
    assert np.abs(weight - 1.0).max() < tol
    np.testing.assert_allclose(
        np.asarray(density_again, np.float64), density, rtol=1e-5 if dtype == "float32" else 1e-12
    )


@jax.jit
def _sample_pbrt_weights(params, wo, h, u):
    wi, density, weight = hairjax.sample(params, wo, h, u, longitudinal="pbrt")
    return (
        density,
        weight,
        hairjax.pdf(params, wo, wi, h),
        hairjax.bcsdf(params, wo, wi, h, longitudinal="pbrt"),
    )


@pytest.mark.slow
def test_weights_follow_the_model_lobe():
    """With longitudinal="pbrt" the pdf is still the exact lobe's density (pdf(wo, wi, h)) and
    the weight is pbrt's bracket over it: within ~2 % of 1 at sigma_a = 0, not 1 (pbrt's I0
    is up to ~2 % off, docs/models.md, "The I0 approximations of pbrt and Mitsuba"). Expected values: hairjax.pdf and
    hairjax.bcsdf(longitudinal="pbrt") at the sampled wi."""
    params, wo, h, u = _weight_grid(8, seed=2)
    density, weight, density_again, bracket = (np.asarray(a) for a in _sample_pbrt_weights(params, wo, h, u))
    np.testing.assert_allclose(density, density_again, rtol=1e-12)
    np.testing.assert_allclose(weight, bracket / density[..., None], rtol=1e-12)
    assert 1e-4 < np.abs(weight - 1).max() < 0.02


def test_luminance_rule():
    """Lobe probabilities use pbrt's RGB luminance for three channels and the channel mean
    otherwise. Expected values: 0.212671 r + 0.715160 g + 0.072169 b (pbrt's RGBSpectrum::y)."""
    x = jnp.asarray([[1.0, 2.0, 4.0], [0.5, 0.5, 0.5]])
    np.testing.assert_allclose(_sampling.luminance(x), [0.212671 + 1.43032 + 0.288676, 0.5], rtol=1e-15)
    np.testing.assert_allclose(_sampling.luminance(jnp.asarray([[1.0, 3.0], [2.0, 2.0]])), [2.0, 2.0])
    np.testing.assert_allclose(_sampling.luminance(jnp.asarray([[0.7]])), [0.7])


def test_choose_lobe_is_pbrts_walk():
    """choose_lobe gives the first p with u < a_0 + ... + a_p (pbrt-v3's walk subtracting
    apPdf), p_max past the last explicit lobe. Expected values: worked by hand."""
    a = [jnp.asarray(0.2), jnp.asarray(0.5), jnp.asarray(0.0), jnp.asarray(0.3)]
    u = jnp.asarray([0.0, 0.19999, 0.2, 0.69999, 0.7, 0.99999])
    np.testing.assert_array_equal(_sampling.choose_lobe(u, a), [0, 0, 1, 1, 3, 3])


# ----------------------------------------------------------------------------
# Distribution: chi-square goodness of fit and normalisation
# ----------------------------------------------------------------------------
CHI2_CASES = [
    # beta_m, beta_n, h, theta_o, alpha_deg, sigma_a
    (0.3, 0.3, 0.4, 0.5, 2.0, (0.2, 0.4, 0.8)),
    (0.15, 0.5, -0.8, -1.0, -3.0, (0.05, 0.1, 0.2)),
    (0.6, 0.2, 0.95, 1.3, 5.0, (0.0, 0.0, 0.0)),
]


def _case_params(cases):
    bm, bn, h, th, alpha, sig = (np.asarray(c, float) for c in zip(*cases))
    params = hairjax.HairParams(
        eta=1.55,
        sigma_a=sig[:, None, :],
        beta_m=bm[:, None],
        beta_n=bn[:, None],
        alpha=np.radians(alpha)[:, None],
    )
    return params, _direction(th[:, None], 0.7), h[:, None]


@functools.lru_cache(maxsize=None)
def _chi2_data(n_samples=200_000, n_z=24, n_phi=48, order=8, seed=20261213):
    """Sampled histograms and quadrature-expected counts for CHI2_CASES (computed once)."""
    params, wo, h = _case_params(CHI2_CASES)
    u = np.random.default_rng(seed).random((len(CHI2_CASES), n_samples, 4))
    wi, _, _ = sample(params, wo, h, u)
    wi = np.asarray(wi)
    dirs, weights, z_edges, phi_edges = _sphere_rule(n_z, n_phi, order)
    flat = dirs.reshape(1, -1, 3)
    observed = np.stack(
        [np.histogram2d(w[:, 0], np.arctan2(w[:, 2], w[:, 1]), bins=[z_edges, phi_edges])[0] for w in wi]
    )

    def expected(p):
        density = np.asarray(pdf(p, wo, flat, h)).reshape((len(CHI2_CASES),) + weights.shape)
        return n_samples * np.sum(density * weights, axis=-1)

    wrong = hairjax.HairParams(params.eta, params.sigma_a, params.beta_m, 1.15 * params.beta_n, params.alpha)
    return observed, expected(params), expected(wrong), n_samples


def _chi2_p_value(observed, expected):
    """Pearson chi-square with cells of expected count < 5 pooled into one (pbrt's test)."""
    small = expected < 5
    obs = np.append(observed[~small], observed[small].sum())
    exp = np.append(expected[~small], expected[small].sum())
    if exp[-1] == 0:
        obs, exp = obs[:-1], exp[:-1]
    statistic = np.sum((obs - exp) ** 2 / exp)
    return stats.chi2.sf(statistic, obs.size - 1)


@pytest.mark.parametrize("case", range(len(CHI2_CASES)))
def test_chi_square_sampled_directions_follow_pdf(case):
    """200k sampled directions binned in 24 x 48 equal-area (sin theta, phi) cells against the
    counts that the pdf predicts: p-value > 0.01 (fixed seed). A 15 % change of beta_n in the
    pdf is rejected (p < 1e-6), so the test has power.

    Expected values: N times the integral of hairjax.pdf over each cell by an 8 x 8
    Gauss-Legendre rule; the cells' sum is 1 to 1e-6 (the quadrature is accurate).
    """
    observed, expected, expected_wrong, n = _chi2_data()
    assert abs(expected[case].sum() / n - 1.0) < 1e-6
    assert _chi2_p_value(observed[case], expected[case]) > 0.01
    assert _chi2_p_value(observed[case], expected_wrong[case]) < 1e-6


@jax.jit
def _pdf_integrals(params, wo, h, dirs, weights):
    """Quadrature of pdf over the sphere per configuration (params (K, 1) and wo (K, 1, 3))."""
    return jnp.sum(hairjax.pdf(params, wo, dirs, h) * weights, axis=-1)


def test_pdf_integrates_to_one():
    """The pdf integrates to 1 over the sphere, for beta_m, beta_n from 0.1 to 0.9, sigma_a > 0,
    tilt of both signs, h and theta_o across their ranges (to 1e-5).

    Expected value: 1 (a mixture of lobes M_p N_p that each integrate to 1, with weights that
    sum to 1); integral by a 64 x 64 cell, 6 x 6 node Gauss-Legendre rule in (sin theta, phi).
    """
    cases = [
        (0.1, 0.1, 0.0, 0.2, 2.0, (0.2, 0.4, 0.8)),
        (0.1, 0.9, -0.99, -1.3, -4.0, (1.0, 2.0, 3.0)),
        (0.9, 0.1, 0.7, 1.0, 6.0, (0.0, 0.0, 0.0)),
        (0.5, 0.5, 0.3, 1.5, 2.0, (0.3, 0.3, 0.3)),
        (0.2, 0.3, 1.0, -0.6, 0.0, (5.0, 0.1, 0.0)),
    ]
    params, wo, h = _case_params(cases)
    dirs, weights, _, _ = _sphere_rule(64, 64, 6)
    total = np.asarray(_pdf_integrals(params, wo, h, dirs.reshape(1, -1, 3), weights.reshape(1, -1)))
    np.testing.assert_allclose(total, 1.0, atol=1e-5)


# ----------------------------------------------------------------------------
# Monte Carlo estimates
# ----------------------------------------------------------------------------
def _g(w):
    """A smooth positive test function on the sphere."""
    return 1.0 + 0.5 * w[..., 0] - 0.3 * w[..., 2] + 0.25 * w[..., 1] ** 2


@functools.partial(jax.jit, static_argnames="longitudinal")
def _estimates(params, wo, h, u, w_uniform, w_quad, quad_weights, *, longitudinal):
    wi, _, weight = hairjax.sample(params, wo, h, u, longitudinal=longitudinal)
    sampled = weight * _g(wi)[..., None]
    uniform = (
        4.0
        * jnp.pi
        * hairjax.bcsdf(params, wo, w_uniform, h, longitudinal=longitudinal)
        * _g(w_uniform)[..., None]
    )
    quad = (
        hairjax.bcsdf(params, wo, w_quad, h, longitudinal=longitudinal)
        * (_g(w_quad) * quad_weights)[..., None]
    )
    return sampled, uniform, jnp.sum(quad, axis=0)


@pytest.mark.parametrize("longitudinal", ["exact", pytest.param("pbrt", marks=pytest.mark.slow)])
def test_sampled_and_uniform_estimates_agree(longitudinal):
    """int bcsdf(wo, wi) g(wi) dwi for a smooth g, sigma_a > 0 (RGB), tilt 2 deg: the
    importance-sampled estimate (mean of weight * g) and the uniform-sphere estimate agree
    within 5 combined standard errors, both agree with quadrature, and sampling has the
    smaller variance (pbrt's sampled-vs-uniform test). With longitudinal="pbrt" the pdf is
    still the sampler's exact density, so the estimate of pbrt's own integral is unbiased.

    Expected value: 96 x 96 cell, 4 x 4 node Gauss-Legendre quadrature of bcsdf * g.
    """
    params = hairjax.HairParams(
        eta=1.55, sigma_a=(0.3, 0.6, 1.2), beta_m=0.25, beta_n=0.35, alpha=np.radians(2.0)
    )
    wo, h, n = _direction(0.6, 0.4), 0.3, 100_000
    rng = np.random.default_rng(7)
    u = rng.random((n, 4))
    z, phi = rng.uniform(-1.0, 1.0, n), rng.uniform(-np.pi, np.pi, n)
    w_uniform = np.stack([z, np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi)], axis=-1)
    dirs, weights, _, _ = _sphere_rule(96, 96, 4)
    sampled, uniform, quad = (
        np.asarray(a)
        for a in _estimates(
            params, wo, h, u, w_uniform, dirs.reshape(-1, 3), weights.reshape(-1), longitudinal=longitudinal
        )
    )
    mean_s, se_s = sampled.mean(0), sampled.std(0) / np.sqrt(n)
    mean_u, se_u = uniform.mean(0), uniform.std(0) / np.sqrt(n)
    assert np.all(np.abs(mean_s - mean_u) < 5 * np.sqrt(se_s**2 + se_u**2))
    assert np.all(np.abs(mean_s - quad) < 5 * se_s)
    assert np.all(np.abs(mean_u - quad) < 5 * se_u)
    assert np.all(se_s < 0.5 * se_u)


# ----------------------------------------------------------------------------
# Edges: finiteness of values and gradients
# ----------------------------------------------------------------------------
def _edge_inputs():
    """h = +-1 and 0; grazing wo (theta_o = +-90 deg exactly and 89.4 deg), normal wo;
    beta_m = beta_n = 0.01 and 1; sigma_a = 0 (the residual's 0/0 edge) and > 0;
    u at 0, at 1 and inside."""
    wo = np.concatenate(
        [np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]), _direction([1.56, -1.56, 0.0], [0.0, 2.0, -1.0])]
    )
    h = np.array([-1.0, 1.0, 0.0])
    u = np.array(
        [
            [0.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 1.0],
            [0.3, 0.5, 0.25, 0.999999],
            [0.9, 1e-7, 0.75, 1e-7],
            [0.6, 0.5, 0.5, 0.5],
        ]
    )
    shape = (wo.shape[0], h.shape[0], u.shape[0])
    return (
        np.broadcast_to(wo[:, None, None, :], shape + (3,)),
        np.broadcast_to(h[None, :, None], shape),
        np.broadcast_to(u[None, None, :, :], shape + (4,)),
    )


EDGE_PARAMS = [
    dict(eta=1.55, sigma_a=(0.0, 0.0, 0.0), beta_m=0.01, beta_n=0.01, alpha=np.radians(2.0)),
    dict(eta=1.55, sigma_a=(0.5, 1.0, 2.0), beta_m=0.01, beta_n=0.01, alpha=np.radians(-2.0)),
    dict(eta=1.33, sigma_a=(0.0, 0.1, 0.0), beta_m=1.0, beta_n=1.0, alpha=0.0),
]


def _edge_loss(params, wo, h, u):
    wi, density, weight = hairjax.sample(params, wo, h, u)
    return jnp.sum(wi) + jnp.sum(jnp.log1p(density)) + jnp.sum(weight), (wi, density, weight)


# One compiled function gives the samples, the loss and its gradient (compiles dominate).
_edge_value_and_grad = jax.jit(jax.value_and_grad(_edge_loss, has_aux=True))


@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
def test_sample_finite_with_finite_gradients_at_edges(dtype):
    """wi, pdf, weight and d(wi, pdf, weight)/d(params) are finite at h = +-1, grazing and
    exactly axial wo, beta = 0.01 and 1, sigma_a = 0, u at 0 and 1, in float32 and float64
    (docs/stability.md items 3-7). Expected values: finiteness; pdf >= 0, weight >= 0."""
    wo, h, u = _edge_inputs()
    wo, h, u = jnp.asarray(wo, dtype), jnp.asarray(h, dtype), jnp.asarray(u, dtype)
    for kw in EDGE_PARAMS:
        params = _cast(hairjax.HairParams(**kw), dtype)
        (value, (wi, density, weight)), grad = _edge_value_and_grad(params, wo, h, u)
        for a in (wi, density, weight):
            assert a.dtype == jnp.dtype(dtype)
            assert np.all(np.isfinite(np.asarray(a))), kw
        assert np.all(np.asarray(density) >= 0) and np.all(np.asarray(weight) >= 0)
        assert np.isfinite(float(value))
        for leaf in jax.tree_util.tree_leaves(grad):
            assert leaf.dtype == jnp.dtype(dtype)
            assert np.all(np.isfinite(np.asarray(leaf))), (kw, grad)


@pytest.mark.slow
def test_sample_gradients_match_finite_differences():
    """Inside the domain, d(loss)/d(params) of the sampled (wi, pdf, weight) matches central
    differences along random parameter directions (float64). The lobe choice is locally
    constant, so the sample is a smooth function of the parameters for fixed u.
    Expected values: (loss(p + e d) - loss(p - e d)) / (2 e), e = 1e-6."""
    rng = np.random.default_rng(3)
    params = _cast(
        hairjax.HairParams(eta=1.55, sigma_a=(0.3, 0.6, 1.2), beta_m=0.3, beta_n=0.4, alpha=np.radians(2.0)),
        "float64",
    )
    wo, h, u = _edge_inputs()
    wo = jnp.asarray(_direction(rng.uniform(-1.2, 1.2, wo.shape[:3]), 0.5))
    h, u = jnp.asarray(rng.uniform(-0.95, 0.95, h.shape)), jnp.asarray(rng.uniform(0.01, 0.99, u.shape))
    _, grad = _edge_value_and_grad(params, wo, h, u)
    loss = lambda p: float(_edge_value_and_grad(p, wo, h, u)[0][0])  # noqa: E731 - same compiled function
    flat_grad, unravel = jax.flatten_util.ravel_pytree(grad)
    for _ in range(3):
        d = rng.normal(size=flat_grad.shape)
        step = unravel(1e-6 * d)
        fd = (
            loss(jax.tree_util.tree_map(jnp.add, params, step))
            - loss(jax.tree_util.tree_map(jnp.subtract, params, step))
        ) / 2e-6
        assert float(flat_grad @ d) == pytest.approx(fd, rel=1e-5, abs=1e-6)


# ----------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------
def test_validation_messages():
    """Structural misuse raises ValueError at trace time; bad values raise an error that names
    the argument and its range (equinox.error_if)."""
    params = hairjax.HairParams()
    wo = np.array([0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="trailing axis of length 4"):
        hairjax.sample(params, wo, 0.0, np.zeros(3))
    with pytest.raises(ValueError, match="p_max"):
        hairjax.pdf(params, wo, wo, 0.0, p_max=0)
    with pytest.raises(ValueError, match="longitudinal"):
        hairjax.sample(params, wo, 0.0, np.zeros(4), longitudinal="bessel")
    with pytest.raises(Exception, match=r"u must be finite and in \[0, 1\]"):
        hairjax.sample(params, wo, 0.0, np.array([0.5, 0.5, 1.5, 0.5]))
    with pytest.raises(Exception, match=r"h must be finite and in \[-1, 1\]"):
        hairjax.pdf(params, wo, wo, 1.5)
    with pytest.raises(Exception, match=r"params.beta_n must be finite and in \(0, 1\]"):
        hairjax.sample(eqx.tree_at(lambda p: p.beta_n, params, 0.0), wo, 0.0, np.zeros(4))
