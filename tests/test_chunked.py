"""Chunked drivers: the same numbers as one call, in cache-sized compiled calls.

Expected values: the direct (unchunked) call of the same function, and jax.value_and_grad
of the same loss on all samples at once.
"""

import functools

import equinox as eqx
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
    np.testing.assert_allclose(
        hairjax.chunked(far, chunk=300)(PARAMS, wo, wi), far(PARAMS, wo, wi), rtol=1e-10
    )
    # a scalar h goes to every chunk
    np.testing.assert_allclose(
        hairjax.chunked(hairjax.bcsdf, chunk=300)(PARAMS, wo, wi, 0.4),
        hairjax.bcsdf(PARAMS, wo, wi, 0.4),
        rtol=1e-10,
    )


def test_chunked_sub_blocks_give_the_same_values_and_errors():
    """Calls made of independent sub-blocks (``blocks``) equal the direct call, a bad sample in
    a later block of a later chunk raises the kernel's own error, and the default block count
    Expected values: the unchunked call."""
    wo, wi, h = _pairs(1000, seed=3)
    direct = hairjax.bcsdf(PARAMS, wo, wi, h)
    for blocks in (3, 4):  # 3 chunks of 300 (blocks of 75 or 100) and one of 100
        out = hairjax.chunked(hairjax.bcsdf, chunk=300, blocks=blocks)(PARAMS, wo, wi, h)
        np.testing.assert_allclose(out, direct, rtol=1e-10, atol=0)
    np.testing.assert_allclose(
        hairjax.chunked(hairjax.bcsdf, chunk=300, blocks=4)(PARAMS, wo, wi, 0.4),
        hairjax.bcsdf(PARAMS, wo, wi, 0.4),
        rtol=1e-10,
    )
    with pytest.raises(Exception, match="h must be finite and in"):
        hairjax.chunked(hairjax.bcsdf, chunk=300, blocks=4)(PARAMS, wo, wi, h.at[550].set(2.0))
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match="blocks must be None or an int >= 1"):
            hairjax.chunked(hairjax.bcsdf, blocks=bad)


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


def test_chunked_value_and_grad_sub_blocks_give_the_same_values_and_errors():
    """Gradient calls summed over independent sub-blocks (``blocks``) equal the full
    jax.value_and_grad, in float64 to 1e-10; a bad sample in a later block raises the kernel's
    own error. Expected values: the unchunked gradient."""
    wo, wi, h = _pairs(700, seed=5)
    target = 0.8 * hairjax.bcsdf(PARAMS, wo, wi, h)

    def loss(p, wo, wi, h, target):
        return jnp.sum((hairjax.bcsdf(p, wo, wi, h, gradient="closed") - target) ** 2)

    value_ref, grad_ref = jax.value_and_grad(loss)(PARAMS, wo, wi, h, target)
    for blocks in (2, 3):  # chunks of 256, 256 and 188 samples, each in 2 or 3 blocks
        value, grad = hairjax.chunked_value_and_grad(
            loss, PARAMS, wo, wi, h, target, chunk=256, blocks=blocks
        )
        np.testing.assert_allclose(value, value_ref, rtol=1e-12)
        for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(grad_ref)):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
    with pytest.raises(Exception, match="h must be finite and in"):
        hairjax.chunked_value_and_grad(loss, PARAMS, wo, wi, h.at[500].set(2.0), target, chunk=256, blocks=2)
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match="blocks must be None or an int >= 1"):
            hairjax.chunked_value_and_grad(loss, PARAMS, wo, wi, h, target, blocks=bad)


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


def test_compiler_options_are_per_kernel_and_leave_values_alone(monkeypatch):
    """The drivers compile with hairjax.compiler_options() (512-bit vectors and XLA's own
    reduction loops on CPU) unless told otherwise. Expected values: the same driver compiled
    with XLA's defaults ({}). Elementwise code at another vector width may contract
    multiply-adds differently, so float32 values agree to a few ulps (2e-6), float64 to
    1e-13; the gradients are sums over the pairs in another order, so they agree to the
    rounding of a 3000-term float32 sum (1e-5; float64 1e-12)."""
    from hairjax import _compile

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    wide_ynn = {
        "xla_cpu_prefer_vector_width": 512,
        "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT",
    }
    assert hairjax.compiler_options("cpu") == wide_ynn
    assert hairjax.compiler_options("gpu") == {}
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
    # the user's own XLA_FLAGS choice is kept
    assert hairjax.compiler_options("cpu") == {
        "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"
    }
    monkeypatch.delenv("XLA_FLAGS")
    # an option this jaxlib does not know is left out rather than failing every compile
    with monkeypatch.context() as m:
        m.setattr(
            _compile, "_CPU_OPTIONS", {**_compile._CPU_OPTIONS, "xla_cpu_no_such_option_for_hairjax": 1}
        )
        assert hairjax.compiler_options("cpu") == wide_ynn
    wo, wi, h = _pairs(3000, seed=2)
    loss = lambda q, a, b, c: hairjax.bcsdf(q, a, b, c).sum()  # noqa: E731
    for dtype, rtol, grad_rtol in ((jnp.float32, 2e-6, 1e-5), (jnp.float64, 1e-13, 1e-12)):
        p = jax.tree.map(lambda x: jnp.asarray(x, dtype), PARAMS)
        args = (wo.astype(dtype), wi.astype(dtype), h.astype(dtype))
        wide = hairjax.chunked(hairjax.bcsdf, chunk=1024)(p, *args)
        plain = hairjax.chunked(hairjax.bcsdf, chunk=1024, compiler_options={})(p, *args)
        assert wide.dtype == plain.dtype == dtype
        np.testing.assert_allclose(wide, plain, rtol=rtol, atol=0)
        _, g_wide = hairjax.chunked_value_and_grad(loss, p, *args, chunk=1024)
        _, g_plain = hairjax.chunked_value_and_grad(loss, p, *args, chunk=1024, compiler_options={})
        for a, b in zip(jax.tree.leaves(g_wide), jax.tree.leaves(g_plain)):
            assert a.dtype == b.dtype == dtype
            np.testing.assert_allclose(a, b, rtol=grad_rtol, atol=0)
    with pytest.raises(TypeError, match="compiler_options must be a dict"):
        hairjax.chunked(hairjax.bcsdf, compiler_options="wide")(PARAMS, wo, wi, h)
    with pytest.raises(TypeError, match="compiler_options must be a dict"):
        hairjax.chunked_value_and_grad(
            lambda p, a, b, c: hairjax.bcsdf(p, a, b, c).sum(), PARAMS, wo, wi, h, compiler_options=512
        )


def _bad_h_at(h, k):
    return h.at[k].set(2.0)


def test_chunked_checks_are_deferred_out_of_the_program_and_still_raise():
    """The chunked drivers return their input checks as a flag instead of an error_if host
    callback (which slows calls dispatched back to back and keeps jax's persistent cache from
    storing the program), then raise on the host. Expected behaviour: the errors of the unchunked
    functions, whose messages name the argument (tests/test_bcsdf.py); the lowered program has
    no callback while the unchunked bcsdf under jit has one."""
    from hairjax import _validate

    wo, wi, h = _pairs(10)
    lowered = lambda f: jax.jit(f).lower(PARAMS, wo, wi, h).as_text()  # noqa: E731
    assert "callback" in lowered(hairjax.bcsdf)
    assert "callback" not in lowered(_validate.deferred(hairjax.bcsdf))
    forward = hairjax.chunked(hairjax.bcsdf, chunk=4)
    loss = lambda p, a, b, c: jnp.sum(hairjax.bcsdf(p, a, b, c))  # noqa: E731
    closed = lambda p, a, b, c: jnp.sum(hairjax.bcsdf(p, a, b, c, gradient="closed"))  # noqa: E731
    bad_wo = wo.at[9].set(wo[9] * 1.01)  # in the last, short chunk
    bad_params = eqx.tree_at(lambda p: p.beta_m, PARAMS, 0.0)  # as a traced value could be
    for args, match in (
        ((PARAMS, wo, wi, _bad_h_at(h, 6)), "h must be finite and in"),
        ((PARAMS, bad_wo, wi, h), "wo must be a finite unit vector"),
        ((bad_params, wo, wi, h), r"params\.beta_m"),
    ):
        with pytest.raises(Exception, match=match):
            forward(*args)
        for f in (loss, closed):
            with pytest.raises(Exception, match=match):
                hairjax.chunked_value_and_grad(f, *args, chunk=4)
    # good input: the values and gradients of one call
    np.testing.assert_allclose(forward(PARAMS, wo, wi, h), hairjax.bcsdf(PARAMS, wo, wi, h), rtol=1e-10)
    value, grad = hairjax.chunked_value_and_grad(closed, PARAMS, wo, wi, h, chunk=4)
    value_ref, grad_ref = jax.value_and_grad(loss)(PARAMS, wo, wi, h)
    np.testing.assert_allclose(value, value_ref, rtol=1e-10)
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(grad_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-14)


def test_checks_under_inner_transformations_stay_in_the_program():
    """A check traced inside vmap or an inner jit of the chunked function cannot become the
    driver's output flag (a leaked tracer, or an inner jit cached without its check): it stays
    an in-program check. Expected: values equal to the direct call, errors still raised, and the
    inner jitted function still raising when called on its own afterwards."""
    wo, wi, h = _pairs(10, seed=3)

    def vmapped(p, wo, wi, h):
        return jax.vmap(hairjax.bcsdf, in_axes=(None, 0, 0, 0))(p, wo[:, None], wi[:, None], h[:, None])[:, 0]

    np.testing.assert_allclose(
        hairjax.chunked(vmapped, chunk=4)(PARAMS, wo, wi, h), hairjax.bcsdf(PARAMS, wo, wi, h), rtol=1e-10
    )
    with pytest.raises(Exception, match="h must be finite and in"):
        hairjax.chunked(vmapped, chunk=4)(PARAMS, wo, wi, _bad_h_at(h, 5))
    inner = jax.jit(hairjax.bcsdf)
    np.testing.assert_allclose(
        hairjax.chunked(inner, chunk=5)(PARAMS, wo, wi, h), hairjax.bcsdf(PARAMS, wo, wi, h), rtol=1e-10
    )
    with pytest.raises(Exception, match="h must be finite and in"):
        inner(PARAMS, wo[:5], wi[:5], _bad_h_at(h[:5], 2))


def test_deferred_collects_both_kinds_of_check_and_raise_failed_reruns_the_first_failure():
    """hairjax._validate.deferred turns check() and checked() into one flag; raise_failed reads
    the flags and reruns the first failed call, which raises; a rerun that does not raise is an
    internal error, reported as such rather than passed over. Expected flags: the rules' own
    verdicts on these inputs (eta >= 1; h in [-1, 1])."""
    from hairjax import _validate

    def f(eta, h):
        return _validate.check_eta(eta) + _validate.checked(h, [_validate.h_rule(h)])

    g = jax.jit(_validate.deferred(f))
    assert not bool(g(1.5, 0.5)[1])
    assert bool(g(0.5, 0.5)[1]) and bool(g(1.5, 1.5)[1])
    calls = []
    assert (
        _validate.raise_failed([jnp.asarray(False), jnp.asarray(False)], calls.append) is None and not calls
    )
    with pytest.raises(Exception, match="eta must be"):
        _validate.raise_failed([jnp.asarray(False), jnp.asarray(True)], lambda k: f(0.5, 0.5))
    with pytest.raises(RuntimeError, match="internal error: call 1"):
        _validate.raise_failed([jnp.asarray(False), jnp.asarray(True), jnp.asarray(True)], lambda k: None)
