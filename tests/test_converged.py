"""The converged model (hairjax.converged): explicit lobes until the paths left carry 1e-8.

Expected values come from the library's unrolled kernels where the lobes beyond p_max carry
nothing (an absorbing fiber, where bcsdf(p_max=8) is the same physics computed another way:
lobe offsets from complex products, M_p folded into the detector), from the closed form of
energy conservation (at sigma_a = 0 the sum over every path is 1, so the integral over the
sphere is 1), and from central differences for the forward-mode derivative.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hairjax
from hairjax import converged

jax.config.update("jax_enable_x64", True)

EU = np.array([0.419, 0.697, 1.37])  # pbrt's eumelanin absorption per unit concentration
FLOOR = 1e-3


def _params(c, beta_m=0.1, beta_n=0.2):
    return hairjax.HairParams(eta=1.55, sigma_a=c * EU, beta_m=beta_m, beta_n=beta_n, alpha=np.radians(2.0))


def _pairs(n, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(2, n, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    return jnp.asarray(w[0]), jnp.asarray(w[1]), jnp.asarray(rng.uniform(-1.0, 1.0, n))


_near = jax.jit(converged.bcsdf, static_argnames=("tol", "max_lobes"))
_far = jax.jit(converged.bcsdf_far, static_argnames=("tol", "max_lobes"))
_explicit_near = jax.jit(hairjax.bcsdf, static_argnames="p_max")
_explicit_far = jax.jit(
    lambda p, wo, wi, p_max: hairjax.bcsdf_far(p, wo, wi, azimuthal="reference", p_max=p_max),
    static_argnums=3,
)


def _error(value, reference):
    return float(np.max(np.abs(np.asarray(value) - reference) / np.maximum(np.abs(reference), FLOOR)))


def test_equals_explicit_lobes_where_the_tail_vanishes():
    """Black hair (sigma_a = 8 eumelanin): T^8 < 1e-20, so the converged model is
    bcsdf(p_max=8) with the residual lobe, near and far (far on the same reference rule), to
    rounding of two different evaluations."""
    wo, wi, h = _pairs(64)
    params = _params(8.0)
    assert _error(_explicit_near(params, wo, wi, h, p_max=8), np.asarray(_near(params, wo, wi, h))) < 1e-6
    assert _error(_explicit_far(params, wo, wi, 8), np.asarray(_far(params, wo, wi))) < 1e-6


def test_explicit_lobes_converge_to_it():
    """Brown hair (sigma_a = 1.3 eumelanin): the error of p_max explicit lobes plus the uniform
    residual falls as p_max grows, from tens of percent at the default p_max = 3 (the residual
    lobe's shape) to below 1e-5 at p_max = 16, where (F T)^16 is that small."""
    wo, wi, h = _pairs(64, seed=1)
    params = _params(1.3)
    near, far = np.asarray(_near(params, wo, wi, h)), np.asarray(_far(params, wo, wi))
    near_errors = [_error(_explicit_near(params, wo, wi, h, p_max=p), near) for p in (3, 8, 16)]
    far_errors = [_error(_explicit_far(params, wo, wi, p), far) for p in (3, 8, 16)]
    for errors in (near_errors, far_errors):
        assert errors[0] > 1e-2 and errors[0] > errors[1] > errors[2], errors
        assert errors[2] < 1e-5, errors


def test_tolerance_bounds_what_the_stop_leaves_out():
    """Blond hair, far field: stopping at tol = 1e-6 instead of 1e-10 changes values by at most
    ~tol of the light (the paths left over are moved, not dropped: they stay as a uniform lobe,
    so the change is below their share)."""
    wo, wi, _ = _pairs(16, seed=2)
    params = _params(0.3, beta_m=0.3, beta_n=0.3)
    loose, tight = np.asarray(_far(params, wo, wi, tol=1e-6)), np.asarray(_far(params, wo, wi, tol=1e-10))
    assert np.max(np.abs(loose - tight)) < 1e-6 and not np.array_equal(loose, tight)


def test_far_field_is_converged_in_the_node_count(monkeypatch):
    """The far field's rule (256 x 16 Gauss-Legendre nodes in gamma_i, every lobe) against four
    times as many nodes (1024 x 16), blond hair at beta_n = 0.05, where the lobes are narrowest
    among these tests: the same values to 1e-10 relative (floor 1e-3), so the node count adds
    nothing to the converged model's error."""
    from hairjax._farfield import gauss

    wo, wi, _ = _pairs(8, seed=4)
    params = _params(0.3, beta_m=0.1, beta_n=0.05)
    # A fresh trace for each rule (the rule is read when the program is traced).
    base = np.asarray(jax.jit(lambda p, a, b: converged.bcsdf_far(p, a, b))(params, wo, wi))
    monkeypatch.setattr(converged, "REFERENCE_RULE", gauss(16, 1024))
    finer = np.asarray(jax.jit(lambda p, a, b: converged.bcsdf_far(p, a, b))(params, wo, wi))
    assert not np.array_equal(base, finer)  # two different sums
    assert _error(base, finer) < 1e-10


@pytest.mark.slow
def test_white_fiber_conserves_energy():
    """At sigma_a = 0 every path together carries all the light (sum_p A_p = 1) and each M_p,
    N_p is normalised, so the near field integrates to 1 over the sphere of wi (to the sphere
    quadrature's 1e-3, tests/test_bcsdf.py), at h where many lobes are needed (0.95)."""
    from test_bcsdf import _direction, _sphere_grid

    wi, weight = _sphere_grid()
    for h, theta_o in ((-0.4, 0.3), (0.95, -1.1)):
        params = hairjax.HairParams(1.55, [0.0], 0.3, 0.3, 0.035)
        wo = jnp.asarray(_direction(theta_o, 0.4))
        total = jnp.einsum("tpc,tp->c", _near(params, wo, wi, h), weight)
        np.testing.assert_allclose(np.asarray(total), 1.0, atol=1e-3)


def test_forward_mode_derivative_matches_central_differences():
    """jax.jvp through the loop (reverse mode cannot differentiate a loop whose length depends
    on the values): d/d eta of the far field against a central difference of step 1e-5."""
    wo, wi, _ = _pairs(8, seed=3)
    params = _params(1.3, beta_m=0.3, beta_n=0.3)

    def far(eta):
        return _far(
            hairjax.HairParams(eta, params.sigma_a, params.beta_m, params.beta_n, params.alpha), wo, wi
        )

    _, tangent = jax.jvp(far, (jnp.asarray(1.55),), (jnp.asarray(1.0),))
    central = (far(1.55 + 1e-5) - far(1.55 - 1e-5)) / 2e-5
    assert np.all(np.isfinite(np.asarray(tangent)))
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(central), rtol=1e-5, atol=1e-9)


def test_bad_options_and_precision_are_refused():
    wo, wi, h = _pairs(2)
    params = _params(1.3)
    with pytest.raises(ValueError, match=r"tol must be in \(0, 1\)"):
        converged.bcsdf(params, wo, wi, h, tol=0.0)
    with pytest.raises(ValueError, match="max_lobes"):
        converged.bcsdf_far(params, wo, wi, max_lobes=2)
    with jax.enable_x64(False):
        with pytest.raises(ValueError, match="jax_enable_x64"):
            converged.bcsdf_far(hairjax.HairParams(), np.float32(wo), np.float32(wi))
