"""Eager calls of the public drivers run as one compiled program (hairjax._compile.eager_compiled).

Expected values come from the same drivers run op by op (``fn.op_by_op``, the plain function
the dispatch wraps), which is what an eager call did before; the two differ only by XLA's
fusion, i.e. by rounding. The error messages are those of the op-by-op checks.
"""

import logging
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hairjax
from hairjax import compat

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")

WO = np.array([[0.6, 0.8, 0.0], [0.0, 0.6, -0.8], [0.28, 0.96, 0.0]])
WI = np.array([[-0.6, 0.0, 0.8], [0.8, -0.6, 0.0], [0.0, 0.0, 1.0]])
H = np.array([0.3, -0.7, 0.95])


def _op_by_op(driver):
    """The plain function an eager-compiled driver wraps."""
    return driver.op_by_op


def _params():
    return hairjax.HairParams(eta=1.55, sigma_a=[0.2, 0.4, 0.8], beta_m=0.3, beta_n=0.3, alpha=0.035)


@pytest.mark.parametrize(
    "call",
    [
        lambda f, p: f(hairjax.bcsdf)(p, WO, WI, H),
        lambda f, p: f(hairjax.bcsdf)(p, WO, WI, 0.25, p_max=2, longitudinal="pbrt"),
        lambda f, p: f(hairjax.bcsdf_far)(p, WO, WI, order=16),
        lambda f, p: f(hairjax.bcsdf_value_and_grad)(p, WO, WI, H)[1].eta,
        lambda f, p: f(compat.pbrt_f)(p, WO, WI, H),
        lambda f, p: f(compat.mitsuba_eval)(p, WO, WI),
    ],
    ids=["bcsdf", "bcsdf options", "bcsdf_far", "value_and_grad", "pbrt_f", "mitsuba_eval"],
)
def test_eager_values_equal_op_by_op(call):
    """The compiled eager call and the op-by-op driver agree to float32 rounding."""
    p = _params()
    eager = np.asarray(call(lambda fn: fn, p), np.float64)
    op = np.asarray(call(lambda fn: fn.op_by_op, p), np.float64)
    np.testing.assert_allclose(eager, op, rtol=2e-6, atol=1e-12)


def test_a_new_python_float_is_an_input_not_a_compilation(caplog):
    """Python numbers become arrays before the compiled call: a second h value compiles nothing."""
    p, wo, wi = _params(), jnp.asarray(WO[0]), jnp.asarray(WI[0])
    hairjax.bcsdf(p, wo, wi, 0.1).block_until_ready()
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        caplog.clear()
        hairjax.bcsdf(p, wo, wi, 0.2).block_until_ready()
    compiles = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert compiles == [], compiles


def test_eager_errors_name_the_argument():
    """A failed deferred check reruns op by op and raises the usual message; static options too."""
    p, wo, wi = _params(), jnp.asarray(WO[0]), jnp.asarray(WI[0])
    with pytest.raises(Exception, match="wo must be a finite unit vector"):
        hairjax.bcsdf(p, 2.0 * wo, wi, 0.3)
    with pytest.raises(Exception, match=r"h must be finite and in \[-1, 1\]"):
        hairjax.bcsdf(p, wo, wi, 1.5)
    with pytest.raises(Exception, match="wo must be a finite unit vector"):
        compat.mitsuba_eval(p, jnp.asarray(WI[0]), 0.5 * wo)  # Mitsuba's (wi, wo) order
    # (The scalar reads np.int64(3), or 3 in a process that imported colour-science itself, as
    # tests/test_color.py does: its import sets NumPy's legacy print mode.)
    with pytest.raises(ValueError, match=r"p_max must be a Python int >= 1, got (np\.int64\(3\)|3)$"):
        hairjax.bcsdf(p, wo, wi, 0.3, p_max=np.int64(3))
    with pytest.raises(ValueError, match="longitudinal must be one of"):
        hairjax.bcsdf(p, wo, wi, 0.3, longitudinal=["exact"])


def test_under_a_trace_the_driver_is_part_of_the_callers_program():
    """Inside jit, grad and vmap the driver is traced as plain JAX (no nested compiled call)."""
    p = _params()
    wo, wi, h = (jnp.asarray(x) for x in (WO, WI, H))
    direct = np.asarray(_op_by_op(hairjax.bcsdf)(p, wo, wi, h))
    np.testing.assert_allclose(np.asarray(jax.jit(hairjax.bcsdf)(p, wo, wi, h)), direct, rtol=2e-6)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(hairjax.bcsdf, (None, 0, 0, 0))(p, wo, wi, h)), direct, rtol=2e-6
    )
    g = jax.grad(lambda q: jnp.sum(hairjax.bcsdf(q, wo, wi, h)))(p)
    assert np.isfinite(float(g.eta))
    # Called eagerly the driver would be one nested jit named after it; traced, it is inlined.
    jaxpr = jax.make_jaxpr(lambda q: hairjax.bcsdf(q, wo, wi, h))(p)
    nested = [e.params.get("name") for e in jaxpr.jaxpr.eqns if "name" in e.params]
    assert "bcsdf" not in nested, nested


def _cache_dir(env):
    code = "import jax, hairjax; print(jax.config.jax_compilation_cache_dir)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={
            **{k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"},
            "PYTHONPATH": ROOT,
            **env,
        },
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip().splitlines()[-1]


def test_import_turns_on_the_persistent_cache_unless_told_otherwise(tmp_path):
    """import hairjax sets HAIRJAX_CACHE as jax's cache; =off leaves it unset; a directory the
    process chose first (JAX_COMPILATION_CACHE_DIR) is kept."""
    mine, theirs = str(tmp_path / "hairjax"), str(tmp_path / "theirs")
    assert _cache_dir({"HAIRJAX_CACHE": mine}) == mine
    assert _cache_dir({"HAIRJAX_CACHE": "off"}) == "None"
    assert _cache_dir({"HAIRJAX_CACHE": mine, "JAX_COMPILATION_CACHE_DIR": theirs}) == theirs
