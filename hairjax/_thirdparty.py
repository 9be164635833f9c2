"""The only uses of other libraries' private names, each behind a small function.

Neither JAX nor optimistix has a public form of what these read. tests/test_thirdparty.py
exercises each one, so that a release of either library that moves them fails there, with a
message that names the function here, rather than somewhere deep in a fit or a check.

- :func:`current_trace`: the trace JAX ops are recorded into now (``jax._src.core``), which
  the deferred input checks compare against (:func:`hairjax._validate.deferred`), and
  :func:`is_eager`, whether that trace is the eager one (:func:`hairjax._compile.eager_compiled`).
- :func:`result_code` and :func:`result_names`: optimistix's solver outcome as an integer
  array and the names of its codes (``RESULTS`` is an equinox enumeration whose items expose
  neither publicly); a fit carries the code through ``jit``, ``vmap`` and ``lax.map`` and
  names it on the host.
"""

import functools


def current_trace():
    """The trace jax ops are recorded into now, or None if this jax does not expose it (then
    nothing is deferred and every check stays in the program: slower, never wrong)."""
    try:
        from jax._src import core

        return core.trace_ctx.trace
    except (ImportError, AttributeError):
        return None


def result_code(result):
    """The integer code (a jax array) of an optimistix ``RESULTS`` item, e.g. ``sol.result``."""
    return result._value


@functools.lru_cache(maxsize=1)
def result_names():
    """optimistix ``RESULTS`` code -> name (0 -> "successful")."""
    import optimistix as optx

    return {int(item._value): name for name, item in optx.RESULTS._name_to_item.items()}


def is_eager() -> bool:
    """Whether jax ops run eagerly now (no ``jit``, ``vmap``, ``grad`` or other trace is active);
    False if this jax does not expose it (then eager calls stay op by op: slower, never wrong)."""
    try:
        from jax._src import core

        return isinstance(core.trace_ctx.trace, core.EvalTrace)
    except (ImportError, AttributeError):
        return False
