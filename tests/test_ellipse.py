"""Elliptical cross-sections: the exact 2D trace against the independent 3D ray tracer.

The tracer (hairjax.reference) intersects 3D rays with the elliptical cylinder, refracts with
vector Snell at the true index and weighs every interaction by the 3D Fresnel equations; it
shares no code with the projected 2D trace under test, which uses the Bravais index eta' for
Snell and perpendicular Fresnel and the anti-Bravais eta'' for parallel Fresnel
(docs/cross_sections.md §2). The tracer's ellipse is not rotated, so a rotated section is
compared by turning the incident direction the other way (the fiber frame's azimuths shift by
the rotation, relative azimuths do not).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import hairjax
from hairjax import reference

RNG = np.random.default_rng(20261219)
P_MAX = 6
N = 320  # rays per evaluation: one shape for every test, so that each program compiles once


@jax.jit
def _attenuations(h, theta, eta, sigma_a, section, phi):
    """[A_0, ..., A_5, A_{>= 3}] of hairjax.attenuation / attenuation_residual, stacked."""
    lobes = [
        hairjax.attenuation(p, h, theta, eta, sigma_a, cross_section=section, phi=phi) for p in range(P_MAX)
    ]
    lobes.append(hairjax.attenuation_residual(3, h, theta, eta, sigma_a, cross_section=section, phi=phi))
    return jnp.stack(lobes)


@jax.jit
def _lobes(h, theta, eta, sigma_a, section, phi):
    """[A_0, A_1, A_2, A_{>= 3}] (..., C) and [Phi(0), Phi(1), Phi(2)]: what the BCSDF uses."""
    lobes = [hairjax.attenuation(p, h, theta, eta, sigma_a, cross_section=section, phi=phi) for p in range(3)]
    lobes.append(hairjax.attenuation_residual(3, h, theta, eta, sigma_a, cross_section=section, phi=phi))
    if isinstance(section, hairjax.Ellipse) and section.rotation is None:
        return jnp.stack(lobes), None
    return jnp.stack(lobes), jnp.stack(
        [hairjax.exit_azimuth(p, h, theta, eta, cross_section=section, phi=phi) for p in range(3)]
    )


@jax.jit
def _azimuths(h, theta, eta, section, phi):
    """[Phi(0), ..., Phi(5)] of hairjax.exit_azimuth, stacked."""
    return jnp.stack(
        [hairjax.exit_azimuth(p, h, theta, eta, cross_section=section, phi=phi) for p in range(P_MAX)]
    )


SHAPES = 8  # distinct (a, b) of the random cases: the tracer takes one shape per call


def _random_cases():
    """N rays over SHAPES random ellipses (a / b in [0.5, 2]), each ray with its own rotation."""
    a = np.repeat(RNG.uniform(0.5, 2.0, SHAPES), N // SHAPES)
    b = a / np.repeat(RNG.uniform(0.5, 2.0, SHAPES), N // SHAPES)
    rotation = RNG.uniform(-np.pi, np.pi, N)
    theta = RNG.uniform(-1.45, 1.45, N)
    phi = RNG.uniform(-np.pi, np.pi, N)
    h = RNG.uniform(-1.0, 1.0, N)
    h[:3] = [-1.0, 1.0, 0.0]
    eta = RNG.uniform(1.05, 2.5, N)
    sigma_a = RNG.uniform(0.0, 2.0, (N, 3))
    return a, b, rotation, theta, phi, h, eta, sigma_a


def _wo(theta, phi):
    return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)


def _trace(a, b, rotation, theta, phi, h, eta, sigma_a, p_max=P_MAX):
    """hairjax.reference.trace_all of every ray on its unrotated ellipse, the incident azimuth
    turned by -rotation: throughput (p_max, N, C), wrapped exit azimuth and TIR flags (p_max, N),
    and the residual (N, C) of all paths p >= p_max."""
    out = [np.zeros((p_max, N, 3)), np.zeros((p_max, N)), np.zeros((p_max, N), bool), np.zeros((N, 3))]
    for a0, b0 in dict.fromkeys(zip(a, b)):
        k = (a == a0) & (b == b0)
        res = reference.trace_all(
            _wo(theta[k], phi[k] - rotation[k]),
            h[k],
            eta[k],
            sigma_a[k],
            p_max,
            shape=reference.Ellipse(a0, b0),
        )
        out[0][:, k], out[1][:, k], out[2][:, k], out[3][k] = (
            res.throughput,
            res.phi_diff,
            res.tir,
            res.residual,
        )
    return out


@pytest.mark.slow
def test_ellipse_paths_match_the_3d_tracer():
    """A_p and Phi(p) for p = 0..5 of random ellipses (a/b in [0.5, 2], any rotation, theta up to
    83 deg, eta in [1.05, 2.5], RGB sigma_a) equal the 3D tracer's to 1e-10 (float64).

    Expected values: hairjax.reference.trace_all on the unrotated Ellipse(a, b) with the
    incident azimuth turned by -rotation. Phi is compared wrapped (the tracer reports exit
    directions), where the path leaves (not totally internally reflected).
    """
    cases = _random_cases()
    a, b, rotation, theta, phi, h, eta, sigma_a = cases
    section = hairjax.Ellipse(a, b, rotation)
    throughput, phi_diff, tir, _ = _trace(*cases)
    got = np.asarray(_attenuations(h, theta, eta, sigma_a, section, phi))
    azimuths = np.asarray(_azimuths(h, theta, eta, section, phi))
    for p in range(P_MAX):
        np.testing.assert_allclose(got[p], throughput[p], rtol=0, atol=1e-10, err_msg=f"A_{p}")
        leaves = ~tir[p]
        assert leaves.sum() > 100, p
        wrapped = np.asarray(reference.wrap_angle(azimuths[p] - phi_diff[p]))
        np.testing.assert_allclose(wrapped[leaves], 0.0, atol=1e-10, err_msg=f"Phi_{p}")


@pytest.mark.slow
def test_ellipse_residual_exact_where_documented():
    """The residual A_{>= p_max} equals the tracer's sum over all longer paths where its closed
    form is exact: at sigma_a = 0 (every ray leaves in the end), and for the circle at any
    sigma_a; elsewhere it is the documented one-bounce closure, within 2e-2 of the tracer on
    average for light hair (sigma_a = 0.2, aspect 0.6-0.85).

    Expected values: hairjax.reference.trace_all's residual (traced until 1e-15 remains).
    """
    a, b, rotation, theta, phi, h, eta, sigma_a = _random_cases()
    zero = np.zeros((N, 3))
    got = _attenuations(h, theta, eta, zero, hairjax.Ellipse(a, b, rotation), phi)[-1]
    want = _trace(a, b, rotation, theta, phi, h, eta, zero, p_max=3)[3]
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-10)
    # The circle through the general trace, absorbing.
    ones, zeros = np.ones(N), np.zeros(N)
    got = _attenuations(h, theta, eta, sigma_a, hairjax.Ellipse(ones, ones, zeros), phi)[-1]
    want = _trace(ones, ones, zeros, theta, phi, h, eta, sigma_a, p_max=3)[3]
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-10)
    # An absorbing ellipse: the closure's documented mean error.
    light = np.full((N, 3), 0.2)
    for aspect in (0.6, 0.85):
        got = _attenuations(h, theta, eta, light, hairjax.Ellipse(ones, aspect * ones, zeros), phi)[-1]
        want = _trace(ones, ones * aspect, zeros, theta, phi, h, eta, light, p_max=3)[3]
        assert np.mean(np.abs(np.asarray(got) - want)) < 2e-2, aspect


@pytest.mark.parametrize("rotation", [0.7, None])
def test_ellipse_energy_at_zero_absorption(rotation):
    """At sigma_a = 0 the A_p, p < 3, and the residual sum to 1 for every offset, inclination
    and rotation, and for the random orientation (closed form: every ray that enters leaves)."""
    _, _, _, theta, phi, h, eta, _ = _random_cases()
    zero = np.zeros((N, 3))
    for aspect in (0.5, 0.85, 1.0, 1.9):
        section = hairjax.Ellipse(
            np.ones(N), np.full(N, aspect), None if rotation is None else np.full(N, rotation)
        )
        lobes, _ = _lobes(h, theta, eta, zero, section, phi)
        np.testing.assert_allclose(np.asarray(lobes.sum(0)), 1.0, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_unit_ellipse_equals_circle_values_and_gradients():
    """Ellipse(1, 1) at any rotation and incident azimuth gives the circle's A_p (p = 0..5), the
    residual and Phi(p) to 1e-12, and the same gradients in h, theta, eta and sigma_a (float64).

    Expected values: the circular kernels (hairjax.Circle(), the default), closed forms of
    docs/theory.md §4-§5 that share no code with the 2D trace.
    """
    _, _, rotation, theta, phi, h, eta, sigma_a = _random_cases()
    h = np.clip(h, -0.99, 0.99)
    unit = hairjax.Ellipse(np.ones(N), np.ones(N), rotation)
    circle = hairjax.Circle()
    np.testing.assert_allclose(
        _attenuations(h, theta, eta, sigma_a, unit, phi),
        _attenuations(h, theta, eta, sigma_a, circle, phi),
        rtol=0,
        atol=1e-12,
    )
    np.testing.assert_allclose(
        _azimuths(h, theta, eta, unit, phi), _azimuths(h, theta, eta, circle, phi), rtol=0, atol=1e-12
    )

    def loss(section, h, theta, eta, sigma_a):
        lobes, azimuths = _lobes(h, theta, eta, sigma_a, section, phi)
        return jnp.sum(lobes) + jnp.sum(jnp.sin(azimuths))

    grad = jax.jit(jax.grad(loss, argnums=(1, 2, 3, 4)))
    for g_e, g_c in zip(grad(unit, h, theta, eta, sigma_a), grad(circle, h, theta, eta, sigma_a)):
        np.testing.assert_allclose(np.asarray(g_e), np.asarray(g_c), rtol=1e-9, atol=1e-11)


def test_ellipse_symmetries():
    """Turning the ellipse by pi changes nothing; mirroring the section about the incident
    direction (rotation -> 2 phi - rotation, h -> -h) mirrors the exit azimuths (Phi -> -Phi)
    and keeps the attenuations. Both are exact symmetries of the geometry."""
    a, b, rotation, theta, phi, h, eta, sigma_a = _random_cases()
    base, phi_base = _lobes(h, theta, eta, sigma_a, hairjax.Ellipse(a, b, rotation), phi)
    turned, phi_turned = _lobes(h, theta, eta, sigma_a, hairjax.Ellipse(a, b, rotation + np.pi), phi)
    np.testing.assert_allclose(turned, base, rtol=0, atol=1e-12)
    np.testing.assert_allclose(phi_turned, phi_base, rtol=0, atol=1e-10)
    mirrored, phi_mirrored = _lobes(-h, theta, eta, sigma_a, hairjax.Ellipse(a, b, 2.0 * phi - rotation), phi)
    np.testing.assert_allclose(mirrored, base, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(reference.wrap_angle(np.asarray(phi_mirrored + phi_base))), 0.0, atol=1e-10
    )


def _edge_points(dtype):
    """Edges of the domain, each at four shapes (a = b, flat, tall, large): grazing h, theta near
    and at pi/2, total internal reflection (high eta at high eccentricity), eta = 1."""
    h = [-1.0, 1.0, 0.0, 0.999999, -0.5, 0.3, 1.0, 0.7]
    theta = [0.0, 1.5707, -np.pi / 2 * (1 - 1e-7), 0.3, 1.2, np.pi / 2, 0.9, -0.2]
    eta = [1.55, 1.0, 2.5, 1.0 + 1e-6, 3.0, 1.55, 1.55, 2.0]
    rotation = [0.0, 0.3, np.pi / 2, -1.0, 2.0, 0.1, 0.0, 0.5]
    a = [[1.0], [1.0], [0.5], [2.0]]
    b = [[1.0], [0.5], [1.0], [1.0]]
    return [jnp.broadcast_to(jnp.asarray(x, dtype), (4, 8)) for x in (h, theta, eta, rotation, a, b)]


@jax.jit
def _edge_value_and_grad(h, theta, eta, rotation, a, b):
    def total(h, theta, eta, sigma, a, b, rotation):
        lobes, azimuths = _lobes(h, theta, eta, sigma, hairjax.Ellipse(a, b, rotation), 0.2)
        return jnp.sum(lobes) + 1e-3 * jnp.sum(azimuths)

    sigma = jnp.full(h.shape + (2,), 0.3, h.dtype)
    return jax.value_and_grad(total, argnums=tuple(range(7)))(h, theta, eta, sigma, a, b, rotation)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_ellipse_values_and_gradients_finite_on_edges(dtype):
    """Values and gradients in eta, sigma_a, a, b, rotation, h and theta are finite at the edges
    of the domain, in float32 and float64, for A_p, the residual and Phi(p)."""
    value, grads = _edge_value_and_grad(*_edge_points(dtype))
    assert value.dtype == dtype and np.isfinite(value)
    for name, g in zip(("h", "theta", "eta", "sigma_a", "a", "b", "rotation"), grads):
        assert g.dtype == dtype and np.all(np.isfinite(g)), (dtype, name)


@pytest.mark.slow
def test_ellipse_gradients_match_finite_differences():
    """jax.test_util.check_grads (reverse mode, first order) in h, theta, eta, sigma_a, a, b and
    rotation, inside the domain, float64."""
    h = jnp.asarray([0.35, -0.6, 0.9])
    theta, eta, sigma, a, b, rot = (jnp.asarray(x) for x in (0.4, 1.6, [0.5, 0.1], 1.1, 0.8, 0.3))

    @jax.jit
    def f(h, theta, eta, sigma, a, b, rot):
        lobes, azimuths = _lobes(h, theta, eta, sigma, hairjax.Ellipse(a, b, rot), -0.6)
        return jnp.concatenate([lobes.ravel(), azimuths.ravel()])

    check_grads(f, (h, theta, eta, sigma, a, b, rot), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-6)


@pytest.mark.slow
def test_random_orientation_is_the_width_weighted_average():
    """rotation=None averages over rotations weighted by the shadow's half-width
    H = sqrt(a^2 sin^2 psi + b^2 cos^2 psi), psi the incident azimuth in the ellipse's axes, at
    psi_k = pi (k + 1/2) / K (the nodes placed relative to the incident direction), and so it
    does not depend on the frame the directions are given in.

    Expected values: the same average formed here from fixed-rotation evaluations at the
    rotations phi - psi_k. Tolerance rtol 1e-10: the library forms the rotation as
    atan2(sin phi, cos phi) - psi_k, which differs from phi - psi_k by rounding (~1e-16), and
    a steep lobe amplifies that to ~1e-12 relative (measured 1.03e-12 at one of 3840 values).
    """
    _, _, _, theta, phi, h, eta, sigma_a = _random_cases()
    ones = np.ones(N)
    random = hairjax.Ellipse(ones, 0.7 * ones, None)
    k = random.orientations
    psi = np.pi * (np.arange(k) + 0.5) / k
    width = np.sqrt(np.sin(psi) ** 2 + 0.49 * np.cos(psi) ** 2)
    each = np.stack(
        [_lobes(h, theta, eta, sigma_a, hairjax.Ellipse(ones, 0.7 * ones, phi - q), phi)[0] for q in psi]
    )
    want = np.einsum("k,kpnc->pnc", width, each) / width.sum()
    got = np.asarray(_lobes(h, theta, eta, sigma_a, random, phi)[0])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-15)
    # The same rays from another azimuth of wo (a turned frame): the same values.
    np.testing.assert_allclose(
        np.asarray(_lobes(h, theta, eta, sigma_a, random, phi + 1.1)[0]), got, rtol=1e-10, atol=1e-15
    )


def test_cross_section_errors():
    """Bad sections are refused with the field and its range: eagerly at construction, and in
    the program for traced values; a non-section object, or exit_azimuth of the random
    orientation, raises a ValueError naming the argument."""
    with pytest.raises(ValueError, match=r"cross_section\.a must be finite and in \(0, inf\)"):
        hairjax.Ellipse(0.0, 1.0)
    with pytest.raises(ValueError, match=r"cross_section\.b must be finite and in \(0, inf\)"):
        hairjax.Ellipse(1.0, np.nan)
    with pytest.raises(ValueError, match=r"cross_section\.rotation must be finite"):
        hairjax.Ellipse(1.0, 1.0, np.inf)
    with pytest.raises(ValueError, match="orientations must be a Python int >= 1"):
        hairjax.Ellipse(1.0, 1.0, None, orientations=0)
    with pytest.raises(ValueError, match="cross_section must be hairjax.Circle"):
        hairjax.attenuation(0, 0.1, 0.2, 1.5, 0.1, cross_section=reference.Ellipse(1.0, 2.0))
    with pytest.raises(ValueError, match="needs a fixed rotation"):
        hairjax.exit_azimuth(1, 0.1, 0.2, 1.5, cross_section=hairjax.Ellipse(1.0, 0.5, None))

    @jax.jit
    def traced(b):
        return hairjax.attenuation(1, 0.1, 0.2, 1.5, 0.1, cross_section=hairjax.Ellipse(1.0, b))

    assert np.isfinite(traced(0.5))
    with pytest.raises(Exception, match=r"cross_section\.b must be finite and in \(0, inf\)"):
        traced(-0.5).block_until_ready()


# ----------------------------------------------------------------------------
# The full function: bcsdf, bcsdf_far, sample and pdf with an elliptical section
# ----------------------------------------------------------------------------
def _sphere_rule(n_z, n_phi, order):
    """Gauss-Legendre product rule in (z = sin theta, phi) over the sphere: (directions (M, 3),
    weights (M,) summing to 4 pi), cells of equal area."""
    x, w = np.polynomial.legendre.leggauss(order)
    z = (np.linspace(-1.0, 1.0, n_z + 1)[:-1, None] + (1.0 + x[None]) / n_z).ravel()
    phi = (np.linspace(-np.pi, np.pi, n_phi + 1)[:-1, None] + np.pi * (1.0 + x[None]) / n_phi).ravel()
    wz = np.tile(w / n_z, n_z)
    wp = np.tile(w * np.pi / n_phi, n_phi)
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    c = np.sqrt(1.0 - zz * zz)
    dirs = np.stack([zz, c * np.cos(pp), c * np.sin(pp)], -1).reshape(-1, 3)
    return dirs, np.outer(wz, wp).ravel()


SECTIONS = [(0.5, 0.3), (0.85, 1.1), (1.0, 0.0), (0.85, None), (1.9, -0.6)]  # (aspect, rotation)


def _section_batch(dtype="float64"):
    """The SECTIONS as one batched Ellipse (K, 1) (the random orientation separately)."""
    fixed = [(k, r) for k, r in SECTIONS if r is not None]
    a = np.ones((len(fixed), 1))
    b = np.array([[k] for k, _ in fixed])
    rot = np.array([[r] for _, r in fixed])
    return hairjax.Ellipse(a.astype(dtype), b.astype(dtype), rot.astype(dtype))


@functools.partial(jax.jit, static_argnames="far")
def _sphere_integral(params, section, wo, dirs, weights, far):
    h = 0.37
    if far:
        value = hairjax.bcsdf_far(params, wo, dirs, cross_section=section, order=32)
    else:
        value = hairjax.bcsdf(params, wo, dirs, h, cross_section=section)
    return jnp.sum(value * weights[..., None], axis=-2)


@pytest.mark.slow
@pytest.mark.parametrize("far", [False, True])
def test_ellipse_bcsdf_integrates_to_one(far):
    """At sigma_a = 0, bcsdf (h = 0.37) and bcsdf_far integrate to 1 over the sphere of wi, to
    1e-3, for aspect 0.5, 0.85, 1 and 1.9 at several rotations and for the random orientation,
    from an inclined wo at two azimuths.

    Expected value: 1 (the A_p sum to 1 at sigma_a = 0 and every lobe M_p N_p integrates to 1);
    the integral by a 24 x 48 cell, 4 x 4 node Gauss-Legendre rule in (sin theta, phi).
    """
    dirs, weights = _sphere_rule(24, 48, 4)
    params = hairjax.HairParams(eta=1.55, sigma_a=[0.0, 0.0], beta_m=0.3, beta_n=0.3, alpha=np.radians(2.0))
    for phi_o in (0.2, 1.9):
        wo = _wo(0.45, phi_o)
        for section in (_section_batch(), hairjax.Ellipse(1.0, 0.85, None)):
            total = np.asarray(_sphere_integral(params, section, wo, dirs, weights, far))
            np.testing.assert_allclose(total, 1.0, atol=1e-3)


N_SAMPLES = 8192  # = the cells' quadrature nodes below (16 x 32 cells of 4 x 4), one shape for all
_sample = jax.jit(hairjax.sample)
_pdf = jax.jit(hairjax.pdf)
_bcsdf = jax.jit(hairjax.bcsdf)
SAMPLED_SECTIONS = (hairjax.Ellipse(1.0, 0.6, 0.5), hairjax.Ellipse(1.0, 0.7, None))


def _sampling_case(sigma_a):
    params = hairjax.HairParams(eta=1.6, sigma_a=sigma_a, beta_m=0.25, beta_n=0.3, alpha=np.radians(3.0))
    return params, _wo(0.5, 0.8), np.random.default_rng(20261219).random((12 * N_SAMPLES, 4))


@pytest.mark.slow
def test_ellipse_sampling_weights_and_pdf():
    """Sampled directions of an elliptical fiber: their pdf equals hairjax.pdf at them, their
    weights equal bcsdf / pdf, and at sigma_a = 0 every weight is 1 (to 1e-12, a fixed rotation
    and the random orientation).

    Expected values: hairjax.pdf and hairjax.bcsdf evaluated at the sampled wi; the weight 1
    at sigma_a = 0 follows from sum_p A_p = 1 and lobes that each integrate to 1.
    """
    params, wo, u = _sampling_case([0.1, 0.3, 0.6])
    white, _, _ = _sampling_case([0.0, 0.0, 0.0])
    for section in SAMPLED_SECTIONS:
        wi, density, weight = (
            np.asarray(x)[:N_SAMPLES] for x in _sample(params, wo, 0.4, u, cross_section=section)
        )
        np.testing.assert_allclose(
            np.asarray(_pdf(params, wo, wi, 0.4, cross_section=section)), density, rtol=1e-12
        )
        value = np.asarray(_bcsdf(params, wo, wi, 0.4, cross_section=section))
        np.testing.assert_allclose(weight * density[:, None], value, rtol=1e-10, atol=1e-300)
        _, _, weight = _sample(white, wo, 0.4, u, cross_section=section)
        np.testing.assert_allclose(np.asarray(weight), 1.0, atol=1e-12)


@pytest.mark.slow
def test_ellipse_sampled_directions_follow_pdf():
    """~100k sampled directions in 16 x 32 equal-area cells against the counts the pdf predicts
    (Pearson chi-square, cells of expected count < 5 pooled): p > 1e-3 at a fixed rotation and
    for the random orientation; the pdf of another rotation is rejected (p < 1e-6), so the test
    has power.

    Expected values: N times the integral of hairjax.pdf over each cell (4 x 4 Gauss-Legendre).
    """
    from scipy import stats

    params, wo, u = _sampling_case([0.1, 0.3, 0.6])
    n_z, n_phi = 16, 32
    dirs, weights = _sphere_rule(n_z, n_phi, 4)
    n = u.shape[0]

    def expected(section):
        density = np.asarray(_pdf(params, wo, dirs, 0.4, cross_section=section))
        return (density * weights).reshape(n_z, 4, n_phi, 4).sum((1, 3)) * n

    def p_value(observed, exp):
        small = exp < 5
        obs, exp = (
            np.append(observed[~small], observed[small].sum()),
            np.append(exp[~small], exp[small].sum()),
        )
        return stats.chi2.sf(np.sum((obs - exp) ** 2 / exp), obs.size - 1)

    edges = [np.linspace(-1, 1, n_z + 1), np.linspace(-np.pi, np.pi, n_phi + 1)]
    observed = []
    for section in SAMPLED_SECTIONS:
        wi = np.asarray(_sample(params, wo, 0.4, u, cross_section=section)[0])
        observed.append(np.histogram2d(wi[:, 0], np.arctan2(wi[:, 2], wi[:, 1]), bins=edges)[0])
        exp = expected(section)
        assert abs(exp.sum() / n - 1.0) < 1e-3
        assert p_value(observed[-1], exp) > 1e-3, section
    assert p_value(observed[0], expected(hairjax.Ellipse(1.0, 0.6, 0.9))) < 1e-6


@jax.jit
def _full_functions(params, section, wo, wi, h, u):
    near = hairjax.bcsdf(params, wo, wi, h, cross_section=section)
    far = hairjax.bcsdf_far(params, wo, wi, cross_section=section, order=32)
    sampled, density, weight = hairjax.sample(params, wo, h, u, cross_section=section)
    return near, far, sampled, density, weight


def _full_inputs(n=64, dtype="float64"):
    rng = np.random.default_rng(7)
    wo = _wo(rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n))
    wi = _wo(rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n))
    h = rng.uniform(-1.0, 1.0, n)
    u = rng.uniform(0.0, 1.0, (n, 4))
    params = hairjax.HairParams(eta=1.55, sigma_a=[0.3, 0.6, 1.2], beta_m=0.3, beta_n=0.35, alpha=0.04)
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return jax.tree.map(cast, params), cast(wo), cast(wi), cast(h), cast(u)


@pytest.mark.slow
@jax.jit
def _near_far_grad(params, section, wo, wi, h):
    """The gradient of sum(bcsdf) + sum(bcsdf_far) in the fields of params and of the section."""

    def loss(params, section):
        near = hairjax.bcsdf(params, wo, wi, h, cross_section=section)
        return jnp.sum(near) + jnp.sum(hairjax.bcsdf_far(params, wo, wi, cross_section=section, order=32))

    return jax.grad(loss, argnums=(0, 1))(params, section)


def test_unit_ellipse_equals_circle_in_the_full_function():
    """Ellipse(1, 1) at any rotation gives the circle's bcsdf, bcsdf_far, sample and pdf to 1e-12
    (float64), and the same gradients of bcsdf and bcsdf_far in the five fields of HairParams.

    Expected values: the circular drivers (hairjax.Circle(), the default).
    """
    params, wo, wi, h, u = _full_inputs()
    unit = hairjax.Ellipse(1.0, 1.0, 0.8)
    for got, want in zip(
        _full_functions(params, unit, wo, wi, h, u), _full_functions(params, hairjax.Circle(), wo, wi, h, u)
    ):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-13)

    g_e, g_c = (_near_far_grad(params, section, wo, wi, h)[0] for section in (unit, hairjax.Circle()))
    for x, y in zip(jax.tree.leaves(g_e), jax.tree.leaves(g_c)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_ellipse_full_function_finite_with_finite_gradients():
    """In float32, bcsdf, bcsdf_far and sample of a randomly oriented elliptical fiber (aspect 0.5)
    are finite at random directions including grazing offsets, and so are the gradients of bcsdf
    and bcsdf_far in every field of HairParams and in a and b (float64: the values in the tests
    above, the gradients compared with the circle's and with finite differences)."""
    params, wo, wi, h, u = _full_inputs(dtype="float32")
    h = h.at[:4].set(jnp.asarray([-1.0, 1.0, 0.0, 0.999], "float32"))
    section = hairjax.Ellipse(jnp.float32(1.0), jnp.float32(0.5), None)
    for x in _full_functions(params, section, wo, wi, h, u):
        assert x.dtype == "float32" and np.all(np.isfinite(x))
    for g in jax.tree.leaves(_near_far_grad(params, section, wo, wi, h)):
        assert g.dtype == "float32" and np.all(np.isfinite(g))


@pytest.mark.slow
def test_ellipse_full_function_gradients_match_finite_differences():
    """check_grads (reverse mode, first order) of bcsdf and bcsdf_far in a, b, rotation and the
    five fields of HairParams, float64, at one inclined pair of directions."""
    params = hairjax.HairParams(eta=1.55, sigma_a=[0.3, 0.8], beta_m=0.3, beta_n=0.4, alpha=0.05)
    wo, wi = jnp.asarray(_wo(0.4, 0.3)), jnp.asarray(_wo(-0.3, 2.2))

    @jax.jit
    def f(eta, sigma_a, beta_m, beta_n, alpha, a, b, rotation):
        p = hairjax.HairParams(eta, sigma_a, beta_m, beta_n, alpha)
        section = hairjax.Ellipse(a, b, rotation)
        near = hairjax.bcsdf(p, wo, wi, 0.3, cross_section=section)
        far = hairjax.bcsdf_far(p, wo, wi, cross_section=section, order=32)
        return jnp.concatenate([near, far])

    args = (params.eta, params.sigma_a, params.beta_m, params.beta_n, params.alpha) + tuple(
        jnp.asarray(x) for x in (1.1, 0.75, 0.6)
    )
    check_grads(f, args, order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-5)


def _trimmed_logistic_samples(rng, s, n):
    """Draws of the logistic of scale s restricted to [-pi, pi] (inverse CDF, NumPy)."""
    lo, hi = 1.0 / (1.0 + np.exp(np.pi / s)), 1.0 / (1.0 + np.exp(-np.pi / s))
    y = lo + rng.uniform(0.0, 1.0, n) * (hi - lo)
    return -s * np.log(1.0 / y - 1.0)


@pytest.mark.slow
def test_far_field_lobes_match_traced_histograms():
    """At low roughness (beta_n = 0.05) the far field's azimuthal lobes [N_p A_p](phi), p = R, TT,
    TRT, integrated over 10-degree bins, match histograms of 2e5 rays traced in 3D through
    ellipses of aspect 0.6 and 0.85 at three rotations, within the histograms' noise: over all
    bins chi-square / dof < 1.3 (4 sigma for its 373 bins) and no bin beyond 4.5 standard
    errors. This includes the TRT caustics, which move and split with the rotation.

    Expected values: hairjax.reference.trace_all with h uniform in [-1, 1]; each ray's exit
    azimuth is spread by a draw of the trimmed logistic of the model's scale s, so that the
    histogram estimates (1/2) int A_p(h) int_bin D(phi - Phi_p(h)) dphi dh exactly. The model
    side is the reference rule over h (256 x 16 nodes) and 32 Gauss-Legendre nodes per bin.
    """
    from hairjax._azimuthal import azimuthal_scale
    from hairjax._ellipse import Vec
    from hairjax._farfield import convolve, gauss, traced_paths

    eta, sigma, theta_o, phi_o, n = 1.55, 0.2, 0.3, 0.4, 200_000
    s = float(azimuthal_scale(0.05))
    edges = np.radians(np.arange(-180, 181, 10))
    x, w8 = np.polynomial.legendre.leggauss(32)  # per bin: the lobes are 0.6 deg wide
    half = 0.5 * np.diff(edges)[0]
    phi_nodes = (0.5 * (edges[1:] + edges[:-1]))[:, None] + half * x[None]
    rng = np.random.default_rng(20261219)
    chi2, dof, worst = 0.0, 0, 0.0
    for aspect in (0.6, 0.85):
        for rotation in (0.0, 0.6, 1.3):
            # The tracer: unrotated ellipse, incident azimuth turned by -rotation.
            h = rng.uniform(-1.0, 1.0, n)
            res = reference.trace_all(
                _wo(theta_o, phi_o - rotation) * np.ones((n, 1)),
                h,
                eta,
                sigma,
                3,
                shape=reference.Ellipse(1.0, aspect),
            )
            # The model: the far-field kernel's lobes at the bins' nodes.
            psi = phi_o - rotation
            paths = traced_paths(
                jnp.asarray(eta),
                jnp.asarray([sigma]),
                jnp.asarray(np.cos(theta_o)),
                Vec(jnp.asarray(np.cos(psi)), jnp.asarray(np.sin(psi))),
                1.0,
                aspect,
                p_max=3,
                rule=gauss(16, 256),
            )
            lobes = convolve(
                paths,
                jnp.asarray(phi_nodes.ravel()),
                jnp.asarray(s),
                detector="logistic",
                rule=gauss(16, 256),
            )
            for p in range(3):
                model = (np.asarray(lobes[p])[:, 0].reshape(phi_nodes.shape) * w8 * half).sum(1)
                spread = reference.wrap_angle(res.phi_diff[p] + _trimmed_logistic_samples(rng, s, n))
                weight = np.where(res.tir[p], 0.0, res.throughput[p])
                counts = np.histogram(spread, bins=edges, weights=weight)[0] / n
                second = np.histogram(spread, bins=edges, weights=weight * weight)[0] / n
                stderr = np.sqrt(np.maximum(second - counts * counts, 0.0) / n)
                used = stderr > 0
                z = (model[used] - counts[used]) / stderr[used]
                chi2, dof = chi2 + np.sum(z * z), dof + used.sum()
                worst = max(worst, np.max(np.abs(z)))
                # Bins without traced rays carry (almost) nothing in the model either.
                assert np.all(model[~used] < 1e-4), (aspect, rotation, p)
    assert chi2 / dof < 1.3, chi2 / dof
    assert worst < 4.5, worst
