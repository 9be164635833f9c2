"""hairjax._thirdparty: the private names of JAX and optimistix that hairjax reads still exist.

Expected values: optimistix's own ``RESULTS.successful`` (code 0, the name "successful")
and the outcome of a solve that cannot converge in one step; JAX's trace changes inside
``jit``. A failure here means a new release of JAX or optimistix moved a private name:
update hairjax/_thirdparty.py (the only place that reads them).
"""

import jax
import jax.numpy as jnp
import optimistix as optx

from hairjax import _thirdparty


def test_optimistix_result_codes():
    """The code of ``RESULTS.successful`` is 0 and is named "successful"; a solve stopped at
    max_steps reports a nonzero code with a name."""
    names = _thirdparty.result_names()
    assert int(_thirdparty.result_code(optx.RESULTS.successful)) == 0, "optimistix RESULTS codes moved"
    assert names.get(0) == "successful", f"optimistix RESULTS names moved: {names}"
    sol = optx.least_squares(
        lambda x, _: x**3 - 2.0,
        optx.LevenbergMarquardt(1e-12, 1e-12),
        jnp.asarray(5.0),
        max_steps=1,
        throw=False,
    )
    code = int(_thirdparty.result_code(sol.result))
    assert code != 0 and code in names, (code, names)


def test_jax_current_trace():
    """current_trace() returns a trace object, and a different one inside jit (what the
    deferred checks rely on); None would silently keep every check in the program."""
    outer = _thirdparty.current_trace()
    assert outer is not None, (
        "jax._src.core.trace_ctx.trace is gone: hairjax._thirdparty.current_trace needs updating"
    )
    inner = []
    jax.jit(lambda x: inner.append(_thirdparty.current_trace()) or x)(1.0)
    assert inner[0] is not None and inner[0] is not outer


def test_jax_is_eager():
    """is_eager() is True at top level and False under jit, vmap and grad (what the eager
    drivers' dispatch relies on; False everywhere would silently make every eager call op by op)."""
    assert _thirdparty.is_eager(), (
        "jax._src.core.EvalTrace moved: hairjax._thirdparty.is_eager needs updating"
    )
    seen = []

    def probe(x):
        seen.append(_thirdparty.is_eager())
        return x

    jax.jit(probe)(1.0)
    jax.vmap(probe)(jnp.ones(2))
    jax.grad(probe)(1.0)
    assert seen == [False, False, False], seen
