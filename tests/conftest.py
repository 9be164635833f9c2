"""Test configuration: float64 available (tests pick their dtype explicitly), and JAX's
persistent compilation cache (HAIRJAX_JAX_CACHE, else .jax_cache in the checkout; .ci/run
keeps one across runs). The cache holds the programs without host callbacks: the chunked
drivers' and select_model's (their checks are deferred out of the program,
hairjax._validate.deferred), and the many small programs of eager operations. A program that
holds equinox's ``error_if`` (the run-time checks of a traced call) carries its callback's
address, which enters JAX's cache key, so it is compiled again in every process
(docs/performance.md)."""

import os

import jax
import peers
import pytest

jax.config.update("jax_enable_x64", True)
_cache = os.environ.get("HAIRJAX_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
# Every cacheable program goes to the persistent cache, however quick its compile: the suite
# compiles thousands of small programs (eager operations, each test's shapes), and with a 0.5 s
# threshold most of them were compiled again in every run (test_core.py: 68 s warm with the
# threshold, 30 s without).
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

DTYPES = ("float32", "float64")


@pytest.fixture(params=DTYPES)
def dtype(request):
    return request.param


def rtol_for(dtype, f64=1e-10, f32=1e-4):
    return f64 if str(dtype) == "float64" else f32


def _peer(variant):
    ok, reason = peers.mitsuba_status(variant)
    if not ok:
        pytest.skip(reason)


@pytest.fixture(scope="session")
def mitsuba_llvm():
    """Mitsuba 3's vectorised llvm_ad_rgb variant (tests/peers.py), or a skip with the reason
    and the install hint."""
    _peer("llvm_ad_rgb")


@pytest.fixture(scope="session")
def mitsuba_scalar():
    """Mitsuba 3's scalar_rgb variant (needs no LLVM), or a skip with the reason."""
    _peer("scalar_rgb")


@pytest.hookimpl(wrapper=True)
def pytest_pyfunc_call(pyfuncitem):
    """A peer that dies mid-test (tests/peers.py runs it in a child process) skips the test
    with the reason, rather than failing it: the peer is missing here, hairjax is not wrong."""
    try:
        return (yield)
    except peers.PeerUnavailable as exc:
        pytest.skip(str(exc))
