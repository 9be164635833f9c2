"""Chunked drivers: the same numbers as one call, in cache-sized compiled calls.

Expected values: the direct (unchunked) call of the same function, and jax.value_and_grad
of the same loss on all samples at once.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hairjax


def _pairs(n, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2, n, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return jnp.asarray(v[0]), jnp.asarray(v[1]), jnp.asarray(rng.uniform(-1, 1, n))


PARAMS = hairjax.HairParams(1.55, jnp.array([0.2, 0.5, 1.0]), 0.3, 0.35, 0.035)


def test_chunked_values_equal_one_call_including_a_short_last_chunk():
    wo, wi, h = _pairs(1000)
    direct = hairjax.bcsdf(PARAMS, wo, wi, h)
    for chunk in (333,):  # 3 chunks of 333 and one of 1
        out = hairjax.chunked(hairjax.bcsdf, chunk=chunk)(PARAMS, wo, wi, h)
        assert out.shape == direct.shape
        # Different shapes may round differently (vector body vs scalar remainder loop): 1e-10.
        np.testing.assert_allclose(out, direct, rtol=1e-10, atol=0)
    far = functools.partial(hairjax.bcsdf_far, order=16)
    np.testing.assert_allclose(hairjax.chunked(far, chunk=300)(PARAMS, wo, wi), far(PARAMS, wo, wi), rtol=1e-10)
    # a scalar h goes to every chunk
    np.testing.assert_allclose(hairjax.chunked(hairjax.bcsdf, chunk=300)(PARAMS, wo, wi, 0.4),
                               hairjax.bcsdf(PARAMS, wo, wi, 0.4), rtol=1e-10)


def test_chunked_value_and_grad_equals_the_full_gradient():
    wo, wi, h = _pairs(700, seed=1)
    target = 0.9 * hairjax.bcsdf(PARAMS, wo, wi, h)

    def loss(p, wo, wi, h, target):
        return jnp.sum((hairjax.bcsdf(p, wo, wi, h) - target) ** 2)

    value, grad = hairjax.chunked_value_and_grad(loss, PARAMS, wo, wi, h, target, chunk=256)
    value_ref, grad_ref = jax.value_and_grad(loss)(PARAMS, wo, wi, h, target)
    np.testing.assert_allclose(value, value_ref, rtol=1e-12)
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(grad_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)


def test_chunked_rejects_bad_arguments():
    wo, wi, h = _pairs(10)
    with pytest.raises(ValueError, match="argument 2 has 9 samples"):
        hairjax.chunked(hairjax.bcsdf)(PARAMS, wo, wi, h[:9])
    with pytest.raises(ValueError, match="chunk must be an int >= 1"):
        hairjax.chunked(hairjax.bcsdf, chunk=0)(PARAMS, wo, wi, h)
    with pytest.raises(ValueError, match="all are scalars"):
        hairjax.chunked(hairjax.bcsdf)(PARAMS, 1.0, 1.0, 0.0)
    # the kernel's own validation still names the argument
    with pytest.raises(Exception, match="h must be finite and in"):
        hairjax.chunked(hairjax.bcsdf, chunk=4)(PARAMS, wo, wi, h.at[7].set(2.0))
