"""hairjax.export: pbrt-v4, Mitsuba 3 and Blender (Chiang) inputs from fitted parameters.

Expected values: the renderers' parameter names and units (pbrt-v4 ``HairMaterial``;
Mitsuba 3 ``hair`` plugin, documented in tests/peers.py; Blender's Principled Hair BSDF,
Cycles ``bsdf_hair_chiang``): tilt in degrees for pbrt and Mitsuba, radians for Blender's
Python API, sigma_a per unit fiber radius everywhere, Mitsuba's ext_ior = 1.
"""

import json
import math
import re

import numpy as np
import peers
import pytest

import hairjax
from hairjax import export

RESULT = {
    "params": {
        "eta": 1.56,
        "sigma_a": [0.5, 0.9, 1.7],
        "beta_m": 0.24,
        "beta_n": 0.31,
        "alpha_deg": 2.5,
        "scale": 3.0,
    },
    "channels": ["r", "g", "b"],
}


def test_pbrt_line():
    """One Material "hair" statement with pbrt-v4's parameter names; alpha in degrees."""
    line = export.to_pbrt(RESULT)
    assert line.startswith('Material "hair" ')
    assert '"rgb sigma_a" [ 0.5 0.9 1.7 ]' in line
    for key, val in (("eta", 1.56), ("beta_m", 0.24), ("beta_n", 0.31), ("alpha", 2.5)):
        m = re.search(rf'"float {key}" \[ ([0-9.e+-]+) \]', line)
        assert m and float(m.group(1)) == pytest.approx(val, rel=1e-8), key


def test_pbrt_spectral_line():
    """Spectral channels become pbrt's piecewise-linear "spectrum" (wavelength value pairs)."""
    r = {
        "params": dict(RESULT["params"], sigma_a=[1.0, 0.7, 0.5, 0.4]),
        "channels": ["450", "550", "650", "700"],
    }
    line = export.to_pbrt(r)
    assert '"spectrum sigma_a" [ 450 1 550 0.7 650 0.5 700 0.4 ]' in line
    with pytest.raises(ValueError, match="one entry per sigma_a channel"):
        export.to_pbrt(r, wavelengths=[450, 550])


def test_mitsuba_dict():
    d = export.to_mitsuba(RESULT)
    assert d["type"] == "hair" and d["ext_ior"] == 1.0 and d["int_ior"] == 1.56
    assert d["sigma_a"] == {"type": "rgb", "value": [0.5, 0.9, 1.7]}
    assert d["longitudinal_roughness"] == 0.24 and d["azimuthal_roughness"] == 0.31 and d["scale_tilt"] == 2.5
    json.dumps(d)


def test_mitsuba_dict_loads_in_mitsuba(mitsuba_scalar):
    """If Mitsuba 3 is installed, the dictionary loads and keeps the values (its traverse keys,
    read through tests/peers.py)."""
    params = peers.mitsuba_traverse(export.to_mitsuba(RESULT), ["eta", "scale_tilt"])
    assert float(params["eta"]) == pytest.approx(1.56, rel=1e-6)
    assert float(params["scale_tilt"]) == pytest.approx(2.5, rel=1e-6)


def test_blender_inputs_and_snippet():
    """Chiang model, absorption parametrisation; Offset = -alpha in radians (Cycles 4.5 negates its
    Offset: hairjax.export's module doc); Coat and randomness off; no Random Color socket."""
    b = export.to_blender(RESULT)
    assert b["model"] == "CHIANG" and b["parametrization"] == "ABSORPTION"
    i = b["inputs"]
    assert i["Absorption Coefficient"] == [0.5, 0.9, 1.7] and i["IOR"] == 1.56
    assert i["Roughness"] == 0.24 and i["Radial Roughness"] == 0.31
    assert i["Offset"] == pytest.approx(-math.radians(2.5)) and b["offset_deg"] == -2.5
    assert i["Coat"] == 0.0 and i["Random Roughness"] == 0.0 and "Random Color" not in i
    assert 'node.inputs["Offset"].default_value = -0.043633231' in b["python"]
    compile(b["python"], "<blender>", "exec")  # valid Python


ELLIPTICAL = {
    "cross_section": "ellipse",
    "params": dict(RESULT["params"], aspect=0.64, rotation_deg=30.0),
}


@pytest.mark.parametrize("kind", ["ellipse", "random"])
def test_blender_export_of_an_elliptical_result_is_huang(kind):
    """An elliptical result exports Cycles' Huang model, the one Cycles model with an elliptical
    section. Expected values from the two conventions (docs/cross_sections.md, section 4): the
    fit's equal-area ellipse has semi-axes k^-1/2 and k^1/2, Cycles' semi-major axis is the curve
    radius and its Aspect Ratio is minor / major, so Aspect Ratio = k = 0.64 and the absorption
    per curve radius is sigma_a / 0.8; Offset = -alpha as for Chiang."""
    result = dict(ELLIPTICAL, cross_section=kind)
    if kind == "random":
        result["params"] = {k: v for k, v in result["params"].items() if k != "rotation_deg"}
    b = export.to_blender(result)
    assert b["model"] == "HUANG" and b["parametrization"] == "ABSORPTION"
    i = b["inputs"]
    assert i["Aspect Ratio"] == 0.64
    np.testing.assert_allclose(i["Absorption Coefficient"], np.array([0.5, 0.9, 1.7]) / 0.8, rtol=1e-12)
    assert i["IOR"] == 1.56 and i["Roughness"] == 0.24
    assert i["Offset"] == pytest.approx(-math.radians(2.5))
    assert "Radial Roughness" not in i and "Coat" not in i  # not shown by the Huang node
    assert any("beta_n" in n for n in b["notes"])  # the approximate roughness mapping is stated
    assert any(("rotation" in n) == (kind == "ellipse") for n in b["notes"][3:])
    assert "node.model = 'HUANG'" in b["python"]
    compile(b["python"], "<blender>", "exec")


def test_blender_export_of_a_circle_is_chiang_without_notes():
    b = export.to_blender(dict(RESULT, cross_section="circle"))
    assert b["model"] == "CHIANG" and b["notes"] == []


def test_blender_melanin_alternative_reproduces_pigment_absorption():
    """sigma_a made of Blender's own pigment constants maps back to its Melanin and Redness sliders."""
    m_true, red = 0.7, 0.2
    quantity = -math.log(1 - m_true)
    sigma = quantity * (1 - red) * np.array([0.506, 0.841, 1.653]) + quantity * red * np.array(
        [0.343, 0.733, 1.924]
    )
    b = export.to_blender({"params": dict(RESULT["params"], sigma_a=list(sigma))})
    assert b["melanin"]["Melanin"] == pytest.approx(m_true, rel=1e-9)
    assert b["melanin"]["Melanin Redness"] == pytest.approx(red, rel=1e-9)
    assert b["melanin"]["relative_error"] < 1e-12


def test_unit_conversions_round_trip():
    """sigma_a per mm of a fiber of radius 0.04 mm is 0.04 x that per unit radius, and back."""
    per_mm = np.array([12.0, 20.0, 40.0])
    per_radius = export.sigma_a_per_radius(per_mm, 0.04)
    np.testing.assert_allclose(per_radius, [0.48, 0.8, 1.6])
    np.testing.assert_allclose(export.sigma_a_per_length(per_radius, 0.04), per_mm)
    with pytest.raises(ValueError, match="radius must be finite and > 0"):
        export.sigma_a_per_radius(per_mm, 0.0)


def test_sources_and_formats():
    """HairParams and result dicts give the same text; unknown formats and bad results are errors."""
    p = hairjax.HairParams.from_degrees(
        eta=1.56, sigma_a=(0.5, 0.9, 1.7), beta_m=0.24, beta_n=0.31, alpha_deg=2.5
    )
    assert export.to_pbrt(p) == export.to_pbrt(RESULT)
    assert export.export(RESULT, "pbrt").endswith("\n")
    assert json.loads(export.export(RESULT, "mitsuba"))["type"] == "hair"
    assert "ShaderNodeBsdfHairPrincipled" in export.export(RESULT, "blender")
    with pytest.raises(ValueError, match="to must be one of"):
        export.export(RESULT, "arnold")
    with pytest.raises(
        hairjax.io.MeasurementFileError, match=r"params\.beta_n must be finite and in \(0, 1\], got 0"
    ):
        export.to_pbrt({"params": dict(RESULT["params"], beta_n=0.0)})
    with pytest.raises(ValueError, match="4 channels"):
        export.to_blender({"params": dict(RESULT["params"], sigma_a=[1.0, 0.7, 0.5, 0.4])})
