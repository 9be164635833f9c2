"""What ``hairjax export`` writes, rendered by Mitsuba 3 and Blender Cycles, against hairjax.

Expected values: hairjax's ``bcsdf`` (near field, each pixel column across a resolved fiber)
and ``bcsdf_far`` (a pixel wider than the fiber), times the light's irradiance, with the
renderer's own I0 approximation (Mitsuba's 11-term series, ``longitudinal="mitsuba"``;
Cycles' is pbrt's, ``"pbrt"``); the renderers are the independent side. The scene, the
projection factors and the agreement criterion (|difference| < 4 standard errors of the
column mean from the rows' scatter plus a float32 floor of 5e-4; width-integrated and
far-field values < 3 standard errors and < 1 %) are experiments/render_check.py's and
docs/rendering.md's. Renders run in child processes: a renderer that aborts fails its test
with the child's output, it cannot stop the suite. Without the renderer the tests skip,
naming what to install.
"""

import math
import os
import sys

import numpy as np
import pytest
from peers import MITSUBA_SKIP_REASON, mitsuba_variants

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import render_check as rc  # noqa: E402

from hairjax import export  # noqa: E402


def _cycles_or_skip():
    try:
        rc.blender_python()
    except rc.RendererUnavailable as e:
        pytest.skip(str(e))


def _mitsuba_or_skip():
    if "llvm_ad_rgb" not in mitsuba_variants():
        pytest.skip(MITSUBA_SKIP_REASON)


def _failures(records):
    """One line per configuration that misses the criterion (empty when all agree)."""
    lines = []
    for r in records:
        n, f = r["near"], r["far"]
        if not (n["ok"] and f["ok"]):
            lines.append(
                f"{r['params']}/{r['view']}: near max|z| {n['max_abs_z']:.1f}, max rel {n['max_rel']:.4f}, "
                f"width-integrated {np.round(n['total_rel'], 5)}, far {np.round(f['rel'], 5)} "
                f"(z {np.round(f['z'], 1)})"
            )
    return lines


# --- Blender Cycles -------------------------------------------------------------------------


def test_blender_snippet_builds_the_node():
    """The exported snippet runs in Blender 4.5 (it raised KeyError on 'Random Color' before) and
    leaves the node as exported: Chiang, absorption, Offset = -alpha, Coat and randomness 0."""
    _cycles_or_skip()
    params = rc.PARAMS["eta_high"]
    node = rc.blender_node(rc.export_text(params, "cycles"))
    assert node["model"] == "CHIANG" and node["parametrization"] == "ABSORPTION" and node["linked"]
    inputs = node["inputs"]
    np.testing.assert_allclose(inputs["Absorption Coefficient"], params["sigma_a"], rtol=1e-6)
    assert inputs["IOR"] == pytest.approx(params["eta"], rel=1e-6)
    assert inputs["Roughness"] == pytest.approx(params["beta_m"], rel=1e-6)
    assert inputs["Radial Roughness"] == pytest.approx(params["beta_n"], rel=1e-6)
    assert inputs["Offset"] == pytest.approx(-math.radians(params["alpha_deg"]), rel=1e-6)
    assert inputs["Coat"] == 0.0 and inputs["Random Roughness"] == 0.0
    assert set(export.to_blender({"params": dict(params, scale=1.0)})["inputs"]) <= set(inputs)


def test_blender_huang_snippet_builds_the_node():
    """The snippet exported for an elliptical result runs in Blender 4.5 and leaves a Huang node
    with the exported Aspect Ratio, absorption per curve radius and Offset (every socket it sets
    is one the Huang node shows)."""
    _cycles_or_skip()
    result = {"cross_section": "random", "params": dict(rc.PARAMS["eta_high"], scale=1.0, aspect=0.7)}
    b = export.to_blender(result)
    node = rc.blender_node(export.export(result, "blender"))
    assert node["model"] == "HUANG" and node["parametrization"] == "ABSORPTION" and node["linked"]
    inputs = node["inputs"]
    assert set(b["inputs"]) <= set(inputs)
    assert inputs["Aspect Ratio"] == pytest.approx(0.7, rel=1e-6)
    np.testing.assert_allclose(
        inputs["Absorption Coefficient"], b["inputs"]["Absorption Coefficient"], rtol=1e-6
    )
    assert inputs["Offset"] == pytest.approx(-math.radians(rc.PARAMS["eta_high"]["alpha_deg"]), rel=1e-6)


# Few samples: these renders resolve differences of about 1-3 % (the experiment resolves 0.1 %).
TEST_REL_LIMIT = 0.03
TILTED = ("eta_high", "front")  # alpha = 4 deg


@pytest.fixture(scope="module")
def cycles_run():
    """A few configurations (tilt of both signs, front, back and grazing light) in one Blender
    process, and the tilted one once more with the old export's Offset = +alpha."""
    _cycles_or_skip()
    configs = [TILTED, ("black", "back"), ("eta_low", "grazing_light")]
    spec = rc.scene_spec(
        rc.PARAMS[TILTED[0]], rc.VIEWS[TILTED[1]], "near", renderer="cycles", spp=64, rows=24
    )
    flipped = dict(
        spec, export=spec["export"].replace('["Offset"].default_value = -', '["Offset"].default_value = ')
    )
    assert flipped["export"] != spec["export"]
    records, (flipped_render,) = rc.check(
        "cycles",
        configs,
        spp=64,
        rows=24,
        far_spp=128,
        far_rows=64,
        rel_limit=TEST_REL_LIMIT,
        also=[flipped],
        exact=False,
    )
    return records, flipped, flipped_render


def test_cycles_renders_the_exported_fit(cycles_run):
    """Near and far field of Cycles' Principled Hair (Chiang, 3D curves) agree with hairjax (pbrt's I0)."""
    records = cycles_run[0]
    assert not _failures(records), "\n".join(_failures(records))


def test_cycles_offset_sign(cycles_run):
    """With the exported Offset (= -alpha) the tilted fiber renders as hairjax predicts (the test
    above); with Offset = +alpha (the old export) the same scene is off by many standard errors."""
    records, flipped, (image, offsets) = cycles_run
    assert records[0]["near"]["ok"]
    expected = rc.predict(
        flipped, rc.PARAMS[TILTED[0]], offsets, rc.model_function("cycles", bessel="compat")
    )
    bad = rc.compare(image, expected, rel_limit=TEST_REL_LIMIT)
    assert not bad["ok"] and bad["max_abs_z"] > 50 and np.abs(bad["total_rel"]).max() > 0.05


# --- Mitsuba 3 ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mitsuba_records():
    """The same kind of configurations; the back-lit one needs the TT lobe through the fiber."""
    _mitsuba_or_skip()
    configs = [("brown", "side"), ("blond", "back"), ("smooth", "grazing_view")]
    return rc.check("mitsuba", configs, spp=256, rows=24, far_spp=1024, far_rows=64, rel_limit=TEST_REL_LIMIT)


def test_mitsuba_renders_the_exported_fit(mitsuba_records):
    """Near and far field of Mitsuba's hair BSDF on a bsplinecurve agree with hairjax (Mitsuba's I0)."""
    assert not _failures(mitsuba_records), "\n".join(_failures(mitsuba_records))


def test_mitsuba_exact_bessel_differs_as_documented(mitsuba_records):
    """Against hairjax's exact lobe the renders differ by Mitsuba's I0 approximation alone: well
    under 2.5 % (docs/models.md) in the width-integrated value of every configuration."""
    for r in mitsuba_records:
        assert np.abs(r["near_exact"]["total_rel"]).max() < 0.025, (r["params"], r["view"])


def test_a_crashing_renderer_fails_only_its_own_call():
    """Dr.Jit on Debian's libLLVM 15 aborts the process at its first kernel; the child dies and
    this process gets a RuntimeError with the child's message instead."""
    llvm15 = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"
    if not os.path.exists(llvm15):
        pytest.skip(f"{llvm15} is not installed (Debian: apt-get install -y libllvm15) to simulate the abort")
    _mitsuba_or_skip()
    spec = rc.scene_spec(
        rc.PARAMS["brown"], rc.VIEWS["front"], "near", renderer="mitsuba", spp=4, rows=4, width=8
    )
    with pytest.raises(RuntimeError, match="render child exited with"):
        rc.render([spec], env={"DRJIT_LIBLLVM_PATH": llvm15}, timeout=300)
