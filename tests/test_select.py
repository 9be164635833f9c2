"""hairjax.select_model: the selected configuration meets the target on held-out parameters,
and is cheaper than the default when the scene allows (dark hair: fewer bounces).

Expected values: the error of the selected configuration against the reference (for the
circle the converged model, hairjax.converged: explicit lobes until the paths left carry 1e-8
of the light, float64, exact Bessel), re-measured on parameters and directions not used in
the selection. Selections with the same arguments are made once per process,
and the held-out sets have the selection's shapes, so that the candidates' compiled
programs serve both.
"""

import functools
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from hairjax import HairParams
from hairjax._farfield import FAR_LEVELS
from hairjax._select import (
    ModelConfig,
    _proxy_cost,
    model_error,
    probe_pairs,
    reference_values,
    sample_params,
    select_model,
)

DARK = dict(sigma_a=((3.0, 5.0, 8.0), (5.0, 8.0, 12.0)), beta_m=(0.2, 0.4), beta_n=(0.2, 0.4))
BLOND = dict(sigma_a=((0.05, 0.1, 0.2), (0.1, 0.2, 0.4)), beta_m=(0.15, 0.3), beta_n=(0.2, 0.4))
ROUGH = dict(beta_m=(0.5, 0.7), beta_n=(0.6, 0.8))
BROWN = dict(sigma_a=((0.4, 0.7, 1.3), (0.7, 1.1, 2.2)), beta_m=(0.25, 0.4), beta_n=(0.25, 0.45))
WHITE = dict(sigma_a=((0.0, 0.0, 0.0), (0.02, 0.03, 0.05)), beta_m=(0.2, 0.3), beta_n=(0.2, 0.3))
RANGES = {"dark": DARK, "blond": BLOND, "rough": ROUGH, "brown": BROWN}
# Near field: 3 parameter samples of 128 pairs; far field: 192 pairs (timed on the probe's
# own shape, so that timing reuses the error search's programs).
NEAR = dict(field="near", samples=3, pairs=128, time_best=1, time_pairs=1 << 12)
FAR = dict(field="far", pairs=192, time_best=1, time_pairs=192)


@functools.cache
def _selection(name, field, samples=None):
    kw = dict(NEAR if field == "near" else FAR)
    if samples is not None:
        kw["samples"] = samples
    return select_model(1e-2, params=RANGES[name], **kw)


def _held_out_error(config, ranges, pairs, samples=3):
    """Max error over ``samples`` new parameter draws and two sets of ``pairs`` new directions."""
    params = sample_params(ranges, samples, seed=99)  # different draws from the same range
    worst = 0.0
    for seed in (7, 8):  # different directions
        wo, wi, h = probe_pairs(pairs, seed=seed)
        refs = reference_values(config.field, params, wo, wi, h)
        worst = max(worst, model_error(config, params, wo, wi, h, refs))
    return worst


@pytest.mark.parametrize("name", ["dark", "brown"])
def test_selection_meets_target_on_held_out_parameters(name):
    """The near-field choice meets 0.5 tol on its probe set and tol on held-out parameters
    and directions: 5 draws (as many as the selection's 2 corners and 3 draws, one shape)
    times 256 pairs."""
    tol = 1e-2
    sel = _selection(name, "near")
    assert sel.error <= 0.5 * tol
    assert _held_out_error(sel.config, RANGES[name], NEAR["pairs"], samples=5) <= tol


def test_white_hair_near_field_is_refused_with_the_way_out():
    """Nearly white fibers (sigma_a 0 to 0.05) leave light in narrow lobes through many more
    paths than 16: against the converged model no candidate reaches 1e-2 pointwise in the near
    field (16 explicit lobes are off by 0.2 at sigma_a = 0, docs/models.md), and the refusal
    names the converged model as the model to use."""
    with pytest.raises(ValueError, match=r"p_max = 16 .*hairjax\.converged"):
        select_model(1e-2, params=WHITE, **NEAR)


def test_brown_hair_needs_more_lobes_than_the_default():
    """The default p_max = 3 gives every path beyond TRT to a uniform lobe, which is off by
    O(1) pointwise for brown hair against the converged model (docs/models.md): the selection
    takes more explicit lobes, and reports the default's error as over the tolerance."""
    sel = _selection("brown", "near")
    assert sel.config.p_max > sel.default.p_max and sel.default_error > 1e-2


def test_dark_hair_needs_fewer_bounces_and_is_cheaper():
    """Dark fibers absorb the higher paths, so fewer explicit lobes meet the target. Cheaper is
    judged by the operation-count model, not by a wall-clock time (speed lives in benchmarks)."""
    sel = _selection("dark", "near")
    assert sel.config.p_max < sel.default.p_max or not sel.config.residual
    assert _proxy_cost(sel.config) < _proxy_cost(sel.default)


@pytest.mark.slow
def test_rough_far_field_needs_fewer_nodes():
    """Wide azimuthal lobes are resolved by fewer Gauss-Legendre nodes than the 64 the default
    rule takes for them (hairjax._farfield.FAR_LEVELS)."""
    sel = _selection("rough", "far", samples=2)
    assert sel.config.order is not None and sel.config.order < FAR_LEVELS[0][1].order
    assert _held_out_error(sel.config, ROUGH, FAR["pairs"], samples=2) <= 1e-2


@pytest.mark.slow
def test_far_field_selection_probes_the_low_roughness_corner():
    """Held-out error <= tol. Regression: from random draws alone the selection chose 32 nodes
    for this range and missed the tolerance on held-out draws (1.3e-2,
    experiments/select_examples.py); the probe set now includes the range's low-roughness
    corners, where fixed orders alias."""
    tol = 1e-2
    sel = _selection("brown", "far", samples=4)
    assert sel.error <= 0.5 * tol
    assert _held_out_error(sel.config, BROWN, FAR["pairs"]) <= tol


def test_config_is_callable_and_validates():
    cfg = ModelConfig("near", 2, True, "exact", None, "float32")
    wo, wi, h = probe_pairs(4)
    assert cfg(sample_params({}, 1)[0], wo, wi, h).dtype == np.float32
    with pytest.raises(ValueError):
        select_model(0.0)
    with pytest.raises(ValueError):
        select_model(1e-2, field="sideways")


_WITHOUT_X64 = """
import json, warnings
warnings.simplefilter("error")
import jax, numpy as np, hairjax
from hairjax._select import ModelConfig, probe_pairs
sel = hairjax.select_model(1e-2, pairs=128, time_best=1, time_pairs=1 << 12)
try:
    ModelConfig("near", 3, True, "exact", None, "float64")(hairjax.HairParams(), *probe_pairs(4))
    refused = ""
except ValueError as e:
    refused = str(e)
print(json.dumps(dict(config=sel.config._asdict(), error=sel.error, default=sel.default._asdict(),
                      default_error=sel.default_error, x64=jax.config.read("jax_enable_x64"), refused=refused)))
"""


def test_select_model_without_x64_measures_against_a_float64_reference():
    """In a process with jax's default float32 (no x64 flag; this test process has x64 on, so
    a child runs it): no warning (warnings are errors there), the user's flag stays off, only
    float32 candidates (and a float32 default) are offered, a float64 configuration refuses to
    run with the way to enable it, and the reported error is the float32 error measured
    against a float64 reference. Expected value: model_error of the chosen configuration
    against reference_values recomputed here with x64 on, on the same probe set: the same
    float32 program against the same float64 reference, so the same number (a truncated
    reference would make the error 0 or a different figure)."""
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)
    if jax.config.jax_compilation_cache_dir:  # tests/conftest.py
        env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    run = subprocess.run(
        [sys.executable, "-c", _WITHOUT_X64], env=env, capture_output=True, text=True, timeout=900
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["x64"] is False
    assert out["config"]["dtype"] == "float32" and out["default"]["dtype"] == "float32"
    assert "jax_enable_x64" in out["refused"]
    config = ModelConfig(**out["config"])
    # The child's HairParams() holds float32 values: the same values here.
    params = [jax.tree.map(lambda x: np.asarray(x, np.float32), HairParams())]
    wo, wi, h = probe_pairs(128, 0)
    refs = reference_values("near", params, wo, wi, h)
    assert 0.0 < out["error"] <= 0.5e-2
    assert out["error"] == pytest.approx(model_error(config, params, wo, wi, h, refs), rel=1e-6)


@pytest.mark.slow
def test_select_model_considers_the_cross_section():
    """For an elliptical scene the reference is the exact elliptical model and the candidates
    include the circle of equal area. A nearly round fiber (aspect 0.9999) gets the circle; a
    flat one (aspect 0.7) keeps its section, the circle being far outside the tolerance there.
    Expected values: the circle's error against the exact elliptical reference, measured here
    with model_error (6e-3 at aspect 0.9999 on 256 probe pairs, ~400 at 0.7, relative with the
    1e-3 floor), against the search's target safety * tolerance = 1e-2."""
    import hairjax

    near_round = hairjax.Ellipse(0.9999**-0.5, 0.9999**0.5, 0.3)
    chosen = hairjax.select_model(2e-2, cross_section=near_round, pairs=64, time_best=1)
    assert chosen.config.section == "circle" and chosen.error <= 1e-2
    assert chosen.default.section == "ellipse"  # the library's default evaluates the section itself
    flat = hairjax.Ellipse(0.7**-0.5, 0.7**0.5, 0.3)
    chosen = hairjax.select_model(2e-2, cross_section=flat, pairs=64, time_best=1)
    assert chosen.config.section == "ellipse" and chosen.error <= 1e-2
    wo, wi, h = probe_pairs(64, 0)
    circle = ModelConfig("near", 3, True, "exact", None, "float64", "circle")
    assert model_error(circle, [HairParams()], wo, wi, h, cross_section=flat) > 1.0
    with pytest.raises(ValueError, match="cross_section must be hairjax.Circle"):
        hairjax.select_model(2e-2, cross_section="ellipse")
