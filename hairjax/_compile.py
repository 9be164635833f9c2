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

Eager calls of the public drivers (:func:`eager_compiled`) run as one compiled program each,
with their input checks deferred, rather than op by op: op-by-op dispatch compiles every
primitive of the kernel on its first use (seconds), one program compiles in a fraction of a
second, and a program without host callbacks can be kept by jax's persistent compilation
cache (docs/performance.md, "First use").
"""

import functools
import numbers
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _thirdparty, _validate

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


CACHE_OFF = ("off", "0", "none", "false")
MIN_CACHED_COMPILE_SECS = 0.1


def cache_directory():
    """hairjax's directory for jax's persistent compilation cache: ``HAIRJAX_CACHE``, default
    ~/.cache/hairjax/jax; None if ``HAIRJAX_CACHE`` is one of off, 0, none, false."""
    directory = os.environ.get(
        "HAIRJAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "hairjax", "jax")
    )
    return None if directory.strip().lower() in CACHE_OFF else directory


def use_persistent_cache():
    """Turn on jax's persistent compilation cache in :func:`cache_directory`, unless the process
    already chose a cache directory (its choice is kept) or ``HAIRJAX_CACHE=off``.

    Only then does it also lower jax's threshold for storing a program, to
    :data:`MIN_CACHED_COMPILE_SECS`: hairjax's eager programs compile in a few tenths of a
    second, under jax's default of 1 s. Programs that hold host callbacks (``error_if``) are
    never stored by jax, so a cached program never skips a check. Returns the directory in
    use, or None.
    """
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    directory = cache_directory()
    if directory is None:
        return None
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError:
        return None  # a read-only home: compile in every process
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_SECS)
    return directory


def _as_array(x):
    """A positional argument given as a Python number or nested list of numbers, as a jax array
    (what the driver's ``jnp.asarray`` makes of it eagerly), so that a new value is a new input
    rather than a new compilation; anything else unchanged."""
    if isinstance(x, bool):
        return x
    if isinstance(x, numbers.Number) or (
        isinstance(x, (list, tuple)) and not isinstance(x, eqx.Module) and len(x) > 0
    ):
        try:
            return jnp.asarray(x)
        except (TypeError, ValueError):
            return x  # not numeric: the driver raises its own error
    return x


def eager_compiled(fn):
    """``fn``, a public driver, run eagerly as one compiled program per argument signature.

    Outside any trace (no ``jit``, ``vmap``, ``grad``), the call goes through
    ``eqx.filter_jit`` of ``fn`` with its checks deferred (:func:`hairjax._validate.deferred`):
    arrays are inputs, other leaves (options, Python-valued sections) are static. A failed
    check runs ``fn`` again op by op, which raises the usual message. Under a trace ``fn`` is
    called as it is, so it becomes part of the caller's program. The values are the kernel's
    under XLA's fusion, equal to the op-by-op values within rounding. ``HAIRJAX_EAGER=op`` (read
    at import) keeps eager calls op by op.
    """
    if os.environ.get("HAIRJAX_EAGER", "").lower() == "op":
        return fn
    program = eqx.filter_jit(_validate.deferred(fn))

    @functools.wraps(fn)
    def dispatch(*args, **kwargs):
        if not _thirdparty.is_eager() or any(isinstance(v, np.generic) for v in kwargs.values()):
            # (A NumPy scalar option would be traced as an array; fn names it in its error.)
            return fn(*args, **kwargs)
        args = tuple(_as_array(a) for a in args)
        try:
            out, failed = program(*args, **kwargs)
        except TypeError as err:
            if "unhashable" not in str(err):
                raise
            return fn(*args, **kwargs)  # an unhashable option: fn raises its own ValueError
        _validate.raise_failed([failed], lambda _: fn(*args, **kwargs))
        return out

    dispatch.op_by_op = fn
    return dispatch
