"""hairjax.mitsuba: hairjax's model as a Mitsuba 3 BSDF ("hairjax").

Expected values: Mitsuba's own ``hair`` BSDF (an independent C++ implementation of the same
model) where the plugin uses Mitsuba's I0 (bessel="mitsuba"); hairjax.bcsdf / pdf in float64
where it uses the exact one, which checks the frame mapping (docs/rendering.md, section 4);
the white furnace (sigma_a = 0: the sampling weights average to 1, docs/models.md
"Sampling"); renders of one fiber against hairjax's prediction and against native ``hair``
(experiments/render_check.py's scene and criterion). Renders run in child processes.
"""

import os
import sys

import numpy as np
import pytest
from peers import MITSUBA_SKIP_REASON, mitsuba_variants

pytestmark = pytest.mark.skipif("llvm_ad_rgb" not in mitsuba_variants(), reason=MITSUBA_SKIP_REASON)

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import render_check as rc  # noqa: E402

import hairjax  # noqa: E402
from hairjax import export  # noqa: E402

# One wavefront length for every test (the plugin compiles one JAX program per length bucket).
LANES = 4096
PARAMS = {"eta": 1.55, "sigma_a": [0.5, 0.9, 1.7], "beta_m": 0.25, "beta_n": 0.3, "alpha_deg": 2.5}


@pytest.fixture(scope="module")
def mi():
    import mitsuba

    mitsuba.set_variant("llvm_ad_rgb")
    import hairjax.mitsuba  # noqa: F401 - registers "hairjax"

    return mitsuba


def _directions(n, seed=0):
    rng = np.random.default_rng(seed)
    wi = rng.normal(size=(3, n))
    wi /= np.linalg.norm(wi, axis=0)
    wi[2] = np.abs(wi[2])  # the camera side of the surface it hit
    wo = rng.normal(size=(3, n))
    wo /= np.linalg.norm(wo, axis=0)
    return wi.astype(np.float32), wo.astype(np.float32)


def _eval(mi, bsdf, wi, wo):
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, wi.shape[1])
    si.wi = mi.Vector3f(*wi)
    ctx = mi.BSDFContext()
    value = np.asarray(bsdf.eval(ctx, si, mi.Vector3f(*wo)), dtype=np.float64)
    density = np.asarray(bsdf.pdf(ctx, si, mi.Vector3f(*wo)), dtype=np.float64)
    return value.reshape(3, -1), density.reshape(-1)


def _exported(**bsdf):
    return dict(export.to_mitsuba({"params": dict(PARAMS, scale=1.0)}), type="hairjax", **bsdf)


def test_compat_eval_matches_native_hair(mi):
    """bessel="mitsuba": eval agrees with Mitsuba's own hair BSDF to float32 rounding."""
    wi, wo = _directions(LANES)
    native, _ = _eval(mi, mi.load_dict(export.to_mitsuba({"params": dict(PARAMS, scale=1.0)})), wi, wo)
    plugin, _ = _eval(mi, mi.load_dict(_exported(bessel="mitsuba")), wi, wo)
    keep = native > 1e-4 * native.max()
    rel = np.abs(plugin[keep] / native[keep] - 1.0)
    assert np.median(rel) < 1e-5 and np.quantile(rel, 0.999) < 2e-3, (np.median(rel), rel.max())


def test_exact_eval_and_pdf_are_hairjax(mi):
    """bessel="exact": eval and pdf are hairjax.bcsdf / hairjax.pdf (float64) with the camera
    direction si.wi as wo, Mitsuba's wo as wi, x <-> y swapped, h = -wi.x / |wi.xz|."""
    wi, wo = _directions(LANES, seed=1)
    value, density = _eval(mi, mi.load_dict(_exported(bessel="exact")), wi, wo)
    params = hairjax.HairParams.from_degrees(
        **{k: tuple(v) if k == "sigma_a" else v for k, v in PARAMS.items()}
    )
    v, light = wi.astype(np.float64)[[1, 0, 2]].T, wo.astype(np.float64)[[1, 0, 2]].T
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    h = np.clip(-v[:, 1] / np.hypot(v[:, 1], v[:, 2]), -1.0, 1.0)
    expected = np.asarray(hairjax.bcsdf(params, v, light, h)).T
    expected_pdf = np.asarray(hairjax.pdf(params, v, light, h))
    keep = expected > 1e-4 * expected.max()
    assert np.quantile(np.abs(value[keep] / expected[keep] - 1.0), 0.999) < 2e-3
    keep = expected_pdf > 1e-4 * expected_pdf.max()
    assert np.quantile(np.abs(density[keep] / expected_pdf[keep] - 1.0), 0.999) < 2e-3


def test_sampling_is_hairjax_importance_sampling(mi):
    """sample() returns hairjax.sample's directions: its pdf is the plugin's pdf at the sampled
    direction, its weight eval / pdf, and at sigma_a = 0 the weights average to 1 (white furnace)."""
    import drjit as dr

    n = LANES
    rng = np.random.default_rng(2)
    wi, _ = _directions(n, seed=2)
    bsdf = mi.load_dict(dict(_exported(bessel="exact"), sigma_a={"type": "rgb", "value": [0.0, 0.0, 0.0]}))
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(*wi)
    ctx = mi.BSDFContext()
    bs, weight = bsdf.sample(
        ctx,
        si,
        mi.Float(rng.random(n).astype(np.float32)),
        mi.Point2f(*rng.random((2, n)).astype(np.float32)),
    )
    weight = np.asarray(weight, dtype=np.float64).reshape(3, -1)
    sampled_pdf = np.asarray(bs.pdf, dtype=np.float64)
    value, density = _eval(mi, bsdf, wi, np.asarray(bs.wo, dtype=np.float32).reshape(3, -1))
    ok = sampled_pdf > 0
    assert ok.mean() > 0.999
    np.testing.assert_allclose(density[ok], sampled_pdf[ok], rtol=2e-3)
    np.testing.assert_allclose(weight[:, ok], value[:, ok] / sampled_pdf[ok], rtol=2e-3)
    assert abs(weight.mean() - 1.0) < 2e-3  # each weight is 1 up to float32 rounding


def test_options_are_checked(mi):
    with pytest.raises(Exception, match="bessel must be one of"):
        mi.load_dict(_exported(bessel="cephes"))
    with pytest.raises(Exception, match="cross_section must be one of"):
        mi.load_dict(_exported(cross_section="ellipse"))
    with pytest.raises(Exception, match=r"aspect must be finite and in \(0, 1\]"):
        mi.load_dict(_exported(cross_section="random", aspect=1.5))


@pytest.mark.slow
def test_plugin_renders_like_native_hair_and_as_the_model_says():
    """One fiber (experiments/render_check.py): with bessel="mitsuba" the plugin's render agrees
    with hairjax's Mitsuba-I0 prediction, as native hair's does; with bessel="exact" it agrees
    with hairjax's exact prediction and misses the Mitsuba-I0 one by the I0 difference."""
    configs = [("brown", "front"), ("blond", "back")]
    plugin = {"bsdf_type": "hairjax", "import": "hairjax.mitsuba"}
    # Near (40 x 24 pixels x 64 samples) and far (5 x 48 x 256) wavefronts have the same length.
    compat, exact = (
        rc.check(
            "mitsuba",
            configs,
            spp=64,
            rows=24,
            far_spp=256,
            far_rows=48,
            rel_limit=0.03,
            extra=dict(plugin, bsdf_extra={"bessel": bessel}),
        )
        for bessel in ("mitsuba", "exact")
    )
    for c, e in zip(compat, exact):
        assert c["near"]["ok"] and c["far"]["ok"], (c["params"], c["view"])
        assert e["near_exact"]["ok"] and e["far_exact"]["ok"], (e["params"], e["view"])
        assert not e["near"]["ok"] and e["near"]["max_abs_z"] > 5, (e["params"], e["view"])


@pytest.mark.slow
def test_plugin_renders_an_elliptical_fiber_as_the_model_says():
    """An elliptical fiber of random orientation (aspect 0.7, cross_section="random") rendered by
    the plugin agrees with hairjax's exact near-field and far-field prediction for that section
    (experiments/render_check.py's criterion), and the same render misses the circle's."""
    plugin = {
        "bsdf_type": "hairjax",
        "import": "hairjax.mitsuba",
        "bsdf_extra": {"bessel": "exact", "cross_section": "random", "aspect": 0.7},
    }
    kwargs = dict(spp=64, rows=24, far_spp=256, far_rows=48, rel_limit=0.03, extra=plugin)
    configs = [("blond", "back"), ("brown", "front")]
    for record in rc.check("mitsuba", configs, aspect=0.7, **kwargs):
        assert record["near_exact"]["ok"] and record["far_exact"]["ok"], (record["params"], record["view"])
    circle = rc.check("mitsuba", configs, **kwargs)  # the same renders, the circle's prediction
    assert any(not r["near_exact"]["ok"] and r["near_exact"]["max_abs_z"] > 5 for r in circle)


@pytest.mark.slow
def test_gradients_flow_through_the_plugin(mi):
    """Mitsuba's reverse-mode AD reaches hairjax's parameters through drjit.wrap: d sum(eval) /
    d eumelanin equals the central finite difference of the plugin's own eval (float32, step 0.01)."""
    import drjit as dr

    wi, wo = _directions(LANES, seed=3)
    melanin = {k: v for k, v in _exported(bessel="exact").items() if k != "sigma_a"}
    bsdf = mi.load_dict(dict(melanin, eumelanin=1.3, pheomelanin=0.2))
    params = mi.traverse(bsdf)
    eumelanin = params["eumelanin"]
    dr.enable_grad(eumelanin)
    params["eumelanin"] = eumelanin
    params.update()
    si = dr.zeros(mi.SurfaceInteraction3f, wi.shape[1])
    si.wi = mi.Vector3f(*wi)
    value = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*wo))
    dr.backward(dr.sum(value.x + value.y + value.z))
    grad = float(np.asarray(dr.grad(params["eumelanin"])).ravel()[0])

    def total(eu):
        v, _ = _eval(mi, mi.load_dict(dict(melanin, eumelanin=eu, pheomelanin=0.2)), wi, wo)
        return v.sum()

    step = 0.01
    finite = (total(1.3 + step) - total(1.3 - step)) / (2 * step)
    assert grad < 0 and grad == pytest.approx(finite, rel=1e-2)
