"""The XLA options hairjax compiles its own drivers with (docs/performance.md).

XLA's CPU backend emits 256-bit vectors by default, even on CPUs with AVX-512. The option
``xla_cpu_prefer_vector_width=512`` can be given per compiled function (``jax.jit(...,
compiler_options=...)``), so hairjax sets it for the programs it compiles itself (the
chunked drivers, select_model's timings) without touching the user's process-wide
``XLA_FLAGS``. Measured on the 2-core AVX-512 VM of 2026-12-17: the near-field forward 1.5-1.8x
faster, values bit-identical (``experiments/benchmarks/bench_bcsdf.py``, the "XLA default
options" rows). On a CPU without AVX-512, LLVM's target features cap the width and the option
changes nothing.

Inside your own ``jax.jit``, pass ``compiler_options=hairjax.compiler_options()`` for the
same code.
"""

import os

import jax

VECTOR_WIDTH = "xla_cpu_prefer_vector_width"


def compiler_options(backend=None):
    """XLA compile options for hairjax's kernels on ``backend`` (default: JAX's default backend).

    ``{"xla_cpu_prefer_vector_width": 512}`` on CPU; ``{}`` on other backends, or when the
    user already chose a vector width in ``XLA_FLAGS`` (their choice is kept). The result is a
    new dict; pass it to ``jax.jit(f, compiler_options=...)``.
    """
    if (backend or jax.default_backend()) != "cpu" or VECTOR_WIDTH in os.environ.get("XLA_FLAGS", ""):
        return {}
    return {VECTOR_WIDTH: 512}


def jit(fn, options=None, **kwargs):
    """``jax.jit(fn, **kwargs)`` compiled with ``options``: ``None`` for :func:`compiler_options`,
    a dict of XLA options otherwise (``{}``: XLA's defaults)."""
    if options is None:
        options = compiler_options()
    elif not isinstance(options, dict):
        raise TypeError(f"compiler_options must be a dict of XLA options or None, got {type(options).__name__}")
    return jax.jit(fn, compiler_options=dict(options), **kwargs) if options else jax.jit(fn, **kwargs)
