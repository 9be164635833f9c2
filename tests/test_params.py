"""HairParams: concrete values are refused at construction with a ValueError naming the field
and its range; traced values are checked where they are used, inside the program; pytrees
that jax rebuilds (tree maps, gradients, cotangents, solver iterates) are never refused.

Expected values: the ranges documented on :class:`hairjax.HairParams` (eta >= 1,
sigma_a >= 0, beta_m and beta_n in (0, 1], alpha finite), and the in-program messages of
``bcsdf`` (tests/test_bcsdf.py).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import hairjax
from hairjax import HairParams

WO = np.array([0.3, 0.954, 0.0]) / np.linalg.norm([0.3, 0.954, 0.0])
WI = np.array([-0.2, -0.3, 0.93]) / np.linalg.norm([-0.2, -0.3, 0.93])

BAD = [
    (dict(eta=0.5), r"HairParams\.eta must be finite and in \[1, inf\), got 0\.5$"),
    (dict(eta=np.inf), r"HairParams\.eta must be finite and in \[1, inf\), got inf$"),
    (
        dict(sigma_a=[0.2, -0.1, 0.3]),
        r"HairParams\.sigma_a must be finite and in \[0, inf\), got \[-0\.1\d*\] \(1 of 3",
    ),
    (dict(beta_m=0.0), r"HairParams\.beta_m must be finite and in \(0, 1\], got 0\.0$"),
    (dict(beta_n=1.5), r"HairParams\.beta_n must be finite and in \(0, 1\], got 1\.5$"),
    (dict(alpha=np.nan), r"HairParams\.alpha must be finite, got nan$"),
]


@pytest.mark.parametrize(
    "kwargs, message", BAD, ids=[next(iter(k)) + "=" + str(next(iter(k.values()))) for k, _ in BAD]
)
def test_construction_refuses_concrete_values_out_of_range(kwargs, message):
    with pytest.raises(ValueError, match=message):
        HairParams(**kwargs)


def test_construction_names_every_bad_field_and_summarises_a_batch():
    """Two bad fields are both named; a batch names how many values are out of range and
    shows the first few of them, not the whole array. ``from_degrees`` checks too."""
    with pytest.raises(ValueError, match=r"HairParams\.eta .*; HairParams\.beta_n "):
        HairParams(eta=0.9, beta_n=0.0)
    beta = np.linspace(0.5, 1.5, 1001)  # 500 values above 1
    with pytest.raises(
        ValueError, match=r"HairParams\.beta_m must be finite and in \(0, 1\], got \[1\.001.*\] \(500 of 1001"
    ):
        HairParams(beta_m=beta)
    with pytest.raises(ValueError, match=r"HairParams\.eta must be finite and in \[1, inf\), got 0\.8"):
        HairParams.from_degrees(eta=0.8)
    # the edges of the ranges are allowed
    HairParams(eta=1.0, sigma_a=0.0, beta_m=1.0, beta_n=1e-6, alpha=0.0)


def test_traced_construction_is_checked_in_the_program():
    """Under jit, vmap and grad the fields are tracers: construction does not look at them,
    and a bad value is still refused where bcsdf uses it, naming params.<field>."""
    f = jax.jit(lambda eta: hairjax.bcsdf(HairParams(eta=eta), WO, WI, 0.2))
    assert np.all(np.isfinite(np.asarray(f(1.6))))
    with pytest.raises(Exception, match=r"params\.eta must be finite and in \[1, inf\)"):
        jax.block_until_ready(f(0.5))
    etas = jax.vmap(lambda eta: HairParams(eta=eta).eta)(jnp.array([0.5, 1.5]))  # no use, no check
    np.testing.assert_array_equal(np.asarray(etas), [0.5, 1.5])
    g = jax.grad(lambda b: jnp.sum(hairjax.bcsdf(HairParams(beta_m=b), WO, WI, 0.2)))(0.3)
    assert np.isfinite(float(g))


def test_rebuilt_pytrees_are_not_refused():
    """jax.tree.map, eqx.tree_at, gradients and cotangents rebuild a HairParams without
    constructing it: negative or zero entries (a derivative d/d eta < 0, a zero beta) are
    legitimate there. The eager bcsdf_value_and_grad returns such a gradient."""
    p = HairParams()
    assert float(jax.tree.map(lambda x: -x, p).eta) == pytest.approx(-1.55)
    assert float(eqx.tree_at(lambda q: q.beta_m, p, 0.0).beta_m) == 0.0
    zero = jax.tree.map(jnp.zeros_like, p)
    assert float(zero.beta_n) == 0.0
    _, grad = hairjax.bcsdf_value_and_grad(p, WO, WI, 0.2, -np.ones(3))  # minus: every sign flips
    autodiff = jax.grad(lambda q: -jnp.sum(hairjax.bcsdf(q, WO, WI, 0.2)))(p)
    assert isinstance(grad, HairParams) and isinstance(autodiff, HairParams)
    assert any(float(np.min(np.asarray(leaf))) < 0 for leaf in jax.tree.leaves(grad))
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(autodiff)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9)
    # a parameter set rebuilt out of range is still refused where it is used
    with pytest.raises(Exception, match=r"params\.beta_m must be finite and in \(0, 1\]"):
        hairjax.bcsdf(eqx.tree_at(lambda q: q.beta_m, p, 0.0), WO, WI, 0.2)


def test_optimistix_iterates_over_hair_params():
    """A least-squares solve with a HairParams as the unknown: optimistix builds zeros,
    steps and tangents of it as pytrees (negative steps included). Expected solution: the
    residual's zero, eta = 1.6, sigma_a = (0.5, 1, 2), beta_m = 0.25, beta_n = 0.35, alpha = 0.05."""
    target = HairParams(1.6, [0.5, 1.0, 2.0], 0.25, 0.35, 0.05)

    def residual(p, _):
        return jax.tree.map(lambda a, b: a - b, p, target)

    sol = optx.least_squares(residual, optx.GaussNewton(rtol=1e-10, atol=1e-10), HairParams(), max_steps=8)
    for a, b in zip(jax.tree.leaves(sol.value), jax.tree.leaves(target)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
