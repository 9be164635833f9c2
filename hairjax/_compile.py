"""The XLA options hairjax compiles its own drivers with (docs/performance.md).

Two per-compilation options of XLA's CPU backend, given through ``jax.jit(...,
compiler_options=...)`` for the programs hairjax compiles itself (the chunked drivers,
select_model's timings), without touching the user's process-wide ``XLA_FLAGS``:

- ``xla_cpu_prefer_vector_width=512``: XLA emits 256-bit vectors by default, even on CPUs
  with AVX-512; values are bit-identical. On a CPU without AVX-512, LLVM's target features
  cap the width and the option changes nothing.
- ``xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT``: by default
  XLA hands reductions to the YNNPACK library, whose sums of hairjax's (N, C) and (N, 4)
  gradient terms over N are slower than XLA's own reduction loops; dots stay with YNNPACK.
  The sums differ only by rounding order. The option is experimental in XLA, so it is used
  only where this jaxlib accepts it.

Their effect is measured by ``experiments/benchmarks/bench_bcsdf.py`` (the "XLA default
options" rows; docs/performance.md, Performance invariants: "compiler options").

Inside your own ``jax.jit``, pass ``compiler_options=hairjax.compiler_options()`` for the
same code.
"""

import functools
import os

import jax
import numpy as np

VECTOR_WIDTH = "xla_cpu_prefer_vector_width"
YNN_FUSION = "xla_cpu_experimental_ynn_fusion_type"
_CPU_OPTIONS = {VECTOR_WIDTH: 512, YNN_FUSION: "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


@functools.lru_cache(maxsize=None)
def _accepted(name, value) -> bool:
    """Whether this jaxlib's CPU compiler knows the option (one tiny compile per process)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(np.float32(0)).compile()
    except Exception:  # noqa: BLE001 - an unknown or malformed option: leave it out
        return False
    return True


def compiler_options(backend=None):
    """XLA compile options for hairjax's kernels on ``backend`` (default: JAX's default backend).

    On CPU: ``{"xla_cpu_prefer_vector_width": 512, "xla_cpu_experimental_ynn_fusion_type":
    "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}`` (module doc), less any option the user already
    set in ``XLA_FLAGS`` (their choice is kept) or that this jaxlib does not accept; ``{}`` on
    other backends. The result is a new dict; pass it to ``jax.jit(f, compiler_options=...)``.
    """
    if (backend or jax.default_backend()) != "cpu":
        return {}
    flags = os.environ.get("XLA_FLAGS", "")
    return {k: v for k, v in _CPU_OPTIONS.items() if k not in flags and _accepted(k, v)}


def jit(fn, options=None, **kwargs):
    """``jax.jit(fn, **kwargs)`` compiled with ``options``: ``None`` for :func:`compiler_options`,
    a dict of XLA options otherwise (``{}``: XLA's defaults)."""
    if options is None:
        options = compiler_options()
    elif not isinstance(options, dict):
        raise TypeError(
            f"compiler_options must be a dict of XLA options or None, got {type(options).__name__}"
        )
    return jax.jit(fn, compiler_options=dict(options), **kwargs) if options else jax.jit(fn, **kwargs)
