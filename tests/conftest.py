"""Test configuration: float64 available (tests pick their dtype explicitly), and JAX's
persistent compilation cache. The cache holds only programs without hairjax's run-time
checks: jax does not store programs with host callbacks, and equinox's ``error_if`` is one
(docs/performance.md), so most of the suite's compile time is paid in every run."""

import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
_cache = os.environ.get("HAIRJAX_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

DTYPES = ("float32", "float64")


@pytest.fixture(params=DTYPES)
def dtype(request):
    return request.param


def rtol_for(dtype, f64=1e-10, f32=1e-4):
    return f64 if str(dtype) == "float64" else f32
