"""Fitted parameters as renderer input: pbrt-v4, Mitsuba 3 and Blender (Cycles: Chiang, or Huang for an ellipse).

All three renderers implement the model hairjax fits (Chiang et al. 2016 with d'Eon's
longitudinal lobes) with the same roughness maps, so the numbers carry over with these
conversions (docs/rendering.md has the table with the render checks behind it):

==================  =================  ====================  =============================
hairjax             pbrt-v4 ``hair``   Mitsuba 3 ``hair``    Blender Principled Hair (Chiang)
==================  =================  ====================  =============================
eta                 "float eta"        int_ior (ext_ior 1)   IOR
sigma_a (1/radius)  "rgb sigma_a"      sigma_a (rgb)         Absorption Coefficient
beta_m              "float beta_m"     longitudinal_rough.   Roughness
beta_n              "float beta_n"     azimuthal_roughness   Radial Roughness
alpha (radians)     "float alpha" deg  scale_tilt (degrees)  Offset = -alpha (radians in
                                                             Python, degrees in the UI)
==================  =================  ====================  =============================

Units of sigma_a: hairjax, pbrt, Mitsuba and Blender all take the absorption coefficient per
unit fiber *radius* (the chord through the unit circle is 2 cos gamma_t), independent of the
scene's length unit and of the curve width. A coefficient per unit length (e.g. mm^-1 from
a spectrophotometer) converts with :func:`sigma_a_per_radius` (times the radius in that
unit); :func:`sigma_a_per_length` goes back.

Scale tilt: hairjax, pbrt-v4 and Mitsuba 3 rotate the inclination of the direction the
model treats as incident (the camera side), theta_o, by -2 alpha, +alpha, +4 alpha for R,
TT, TRT (docs/models.md, longitudinal lobes). Cycles 4.5 does the same rotation with its
own tilt, but ``bsdf_hair_chiang_setup`` first negates the node's ``Offset``
(``bsdf->alpha = -bsdf->alpha``), so ``Offset = -alpha``. Cycles' Chiang model is then
hairjax's with pbrt's I0 approximation (``longitudinal="pbrt"``): docs/rendering.md has the
source lines and the renders that confirm it.

Mitsuba's default ``ext_ior`` is 1.000277 (air); the fit's eta is relative to the medium
around the fiber, so ``ext_ior`` is set to 1 and ``int_ior`` to eta. Blender's ``Coat`` and
``Random Roughness`` inputs are set to 0, which is the model fitted; Blender 4.5 has no
``Random Color`` input in the absorption parametrisation (it belongs to the melanin one).
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np

from ._pigments import BLENDER_EUMELANIN_SIGMA_A, BLENDER_PHEOMELANIN_SIGMA_A

FORMATS = ("pbrt", "mitsuba", "blender")


def sigma_a_per_radius(sigma_a_per_length, radius):
    """sigma_a per unit fiber radius from sigma_a per unit length and the radius in that length unit."""
    radius = float(radius)
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be finite and > 0, got {radius!r}")
    return np.asarray(sigma_a_per_length, dtype=float) * radius


def sigma_a_per_length(sigma_a_per_radius_, radius):
    """sigma_a per unit length (the unit of ``radius``) from sigma_a per unit fiber radius."""
    radius = float(radius)
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be finite and > 0, got {radius!r}")
    return np.asarray(sigma_a_per_radius_, dtype=float) / radius


def _values(source):
    """(eta, sigma_a list, beta_m, beta_n, alpha_deg, channels) from a result."""
    from ._fit import FitResult
    from ._params import HairParams
    from .io import result_params

    if isinstance(source, FitResult):
        source = source.to_dict()
    if isinstance(source, HairParams):
        return (
            float(source.eta),
            [float(x) for x in np.asarray(source.sigma_a).reshape(-1)],
            float(source.beta_m),
            float(source.beta_n),
            math.degrees(float(source.alpha)),
            None,
        )
    if isinstance(source, dict):
        p = result_params(source)
        return p["eta"], p["sigma_a"], p["beta_m"], p["beta_n"], p["alpha_deg"], source.get("channels")
    raise TypeError(f"expected HairParams, FitResult or a result dict, got {type(source).__name__}")


def _section(source):
    """(kind, aspect, rotation_deg) of a result's cross-section (aspect 1 for the circle)."""
    from ._fit import FitResult
    from .io import result_params

    if isinstance(source, FitResult):
        source = source.to_dict()
    if not isinstance(source, dict) or source.get("cross_section", "circle") == "circle":
        return "circle", 1.0, None
    p = result_params(source)
    return source["cross_section"], p["aspect"], p.get("rotation_deg")


def _warn_circle_only(source, renderer):
    """A Python warning when the result's section is not the circle: ``renderer`` takes circles only."""
    kind = _section(source)[0]
    if kind != "circle":
        warnings.warn(
            f"the fitted cross-section ({kind}) is dropped: {renderer}'s hair model is circle-only; the export is the "
            "circle of equal area (sigma_a per its radius), which renders the elliptical fiber's lobes only "
            "approximately",
            UserWarning,
            stacklevel=3,
        )


def _wavelengths(sigma_a, channels, wavelengths):
    if wavelengths is not None:
        wl = [float(w) for w in wavelengths]
    elif channels is not None and len(channels) == len(sigma_a) and len(sigma_a) != 3:
        try:
            wl = [float(c) for c in channels]
        except (TypeError, ValueError):
            wl = None
    else:
        wl = None
    if wl is not None and len(wl) != len(sigma_a):
        raise ValueError(
            f"wavelengths must have one entry per sigma_a channel ({len(sigma_a)}), got {len(wl)}"
        )
    if wl is None and len(sigma_a) != 3:
        raise ValueError(
            f"sigma_a has {len(sigma_a)} channels: give wavelengths (nm) for a spectral export, or fit in RGB"
        )
    return wl


def _fmt(x):
    return f"{x:.8g}"


def to_pbrt(source, *, wavelengths=None):
    """A pbrt-v4 ``Material "hair"`` line (RGB, or a piecewise-linear spectrum over ``wavelengths``).

    An elliptical section is dropped, with a warning (pbrt's hair is circle-only)."""
    _warn_circle_only(source, "pbrt-v4")
    eta, sigma_a, beta_m, beta_n, alpha_deg, channels = _values(source)
    wl = _wavelengths(sigma_a, channels, wavelengths)
    if wl is None:
        sig = f'"rgb sigma_a" [ {" ".join(_fmt(s) for s in sigma_a)} ]'
    else:
        pairs = " ".join(f"{_fmt(w)} {_fmt(s)}" for w, s in zip(wl, sigma_a))
        sig = f'"spectrum sigma_a" [ {pairs} ]'
    return (
        f'Material "hair" {sig} "float eta" [ {_fmt(eta)} ] "float beta_m" [ {_fmt(beta_m)} ] '
        f'"float beta_n" [ {_fmt(beta_n)} ] "float alpha" [ {_fmt(alpha_deg)} ]'
    )


def to_mitsuba(source, *, wavelengths=None):
    """A Mitsuba 3 ``hair`` BSDF dictionary for ``mi.load_dict`` (``ext_ior`` = 1, tilt in degrees).

    An elliptical section is dropped, with a warning (Mitsuba's hair is circle-only)."""
    _warn_circle_only(source, "Mitsuba 3")
    eta, sigma_a, beta_m, beta_n, alpha_deg, channels = _values(source)
    wl = _wavelengths(sigma_a, channels, wavelengths)
    if wl is None:
        sig = {"type": "rgb", "value": [float(s) for s in sigma_a]}
    else:
        sig = {"type": "spectrum", "value": [(float(w), float(s)) for w, s in zip(wl, sigma_a)]}
    return {
        "type": "hair",
        "int_ior": float(eta),
        "ext_ior": 1.0,
        "sigma_a": sig,
        "longitudinal_roughness": float(beta_m),
        "azimuthal_roughness": float(beta_n),
        "scale_tilt": float(alpha_deg),
    }


def _blender_melanin(sigma_a):
    """Least squares (non-negative) Blender melanin inputs reproducing an RGB sigma_a, and the fit error."""
    b = np.stack(
        [np.asarray(BLENDER_EUMELANIN_SIGMA_A), np.asarray(BLENDER_PHEOMELANIN_SIGMA_A)], 1
    )  # (3, 2)
    s = np.asarray(sigma_a, dtype=float)
    best = None
    for active in ((0, 1), (0,), (1,)):
        a = b[:, list(active)]
        x, *_ = np.linalg.lstsq(a, s, rcond=None)
        if np.all(x >= 0):
            full = np.zeros(2)
            full[list(active)] = x
            err = float(np.linalg.norm(b @ full - s) / max(np.linalg.norm(s), 1e-300))
            if best is None or err < best[1]:
                best = (full, err)
    if best is None:
        return None
    (eu, ph), err = best
    quantity = eu + ph
    return {
        "Melanin": float(1.0 - math.exp(-quantity)),
        "Melanin Redness": float(ph / quantity) if quantity > 0 else 0.0,
        "relative_error": err,
    }


def to_blender(source):
    """Blender Principled Hair BSDF settings: node properties, inputs and a Python snippet.

    A circular result gives the Chiang model (hairjax's own, module doc); an elliptical one
    (``cross_section`` "ellipse" or "random") gives the Huang model, the only Cycles hair
    model with an elliptical section (:func:`_huang_inputs`).

    Returns a dict with ``model``, ``parametrization``, ``inputs`` (socket name -> value, the
    sockets the node shows in that model with the absorption parametrisation; ``Offset`` =
    -alpha in radians, as Blender's Python API takes angles: module doc), ``offset_deg``
    (what Blender's UI shows), an approximate ``melanin`` alternative (Blender's own pigment
    constants, with its relative error in sigma_a), ``notes`` (what the mapping leaves
    approximate; empty for Chiang) and ``python``: lines to paste into Blender's Python
    console, which leave the material in ``mat``.
    """
    eta, sigma_a, beta_m, beta_n, alpha_deg, _ = _values(source)
    if len(sigma_a) != 3:
        raise ValueError(f"Blender takes an RGB absorption coefficient; sigma_a has {len(sigma_a)} channels")
    kind, aspect, rotation_deg = _section(source)
    if kind == "circle":
        model, notes = "CHIANG", []
        inputs = {
            "Absorption Coefficient": [float(s) for s in sigma_a],
            "IOR": float(eta),
            "Roughness": float(beta_m),
            "Radial Roughness": float(beta_n),
            "Offset": -math.radians(alpha_deg),
            "Coat": 0.0,
            "Random Roughness": 0.0,
        }
    else:
        model = "HUANG"
        inputs, notes = _huang_inputs(eta, sigma_a, beta_m, beta_n, alpha_deg, kind, aspect, rotation_deg)
    py = [
        "import bpy",
        'mat = bpy.data.materials.new("hairjax_fit")',
        "mat.use_nodes = True",
        'node = mat.node_tree.nodes.new("ShaderNodeBsdfHairPrincipled")',
        f"node.model = '{model}'",
        "node.parametrization = 'ABSORPTION'",
    ]
    for k, v in inputs.items():
        val = f"({', '.join(_fmt(x) for x in v)})" if isinstance(v, list) else _fmt(v)
        py.append(f'node.inputs["{k}"].default_value = {val}')
    py.append('out = mat.node_tree.nodes["Material Output"]')
    py.append('mat.node_tree.links.new(node.outputs["BSDF"], out.inputs["Surface"])')
    py.extend(f"# {n}" for n in notes)
    return {
        "model": model,
        "parametrization": "ABSORPTION",
        "inputs": inputs,
        "offset_deg": -float(alpha_deg),
        "melanin": _blender_melanin(inputs["Absorption Coefficient"]),  # per the curve radius
        "notes": notes,
        "python": "\n".join(py),
    }


def _huang_inputs(eta, sigma_a, beta_m, beta_n, alpha_deg, kind, aspect, rotation_deg):
    """Cycles' Huang inputs for an elliptical result, and the notes on what is approximate.

    Exact: ``Aspect Ratio`` = minor / major = the fitted aspect k (<= 1); ``IOR``; ``Offset`` =
    -alpha (Cycles' Huang setup negates the tilt as its Chiang setup does). The fit's equal-area
    ellipse (semi-axes k^-1/2 and k^1/2 in units of the equal-area radius) and Cycles' ellipse
    (semi-major axis = the curve radius) differ in their length unit, so the absorption per
    curve radius is sigma_a k^-1/2. Approximate: Huang's single microfacet roughness stands for
    both beta_m and beta_n (it takes beta_m, the longitudinal width; Huang's lobes are
    microfacet lobes, not Chiang's); the Huang model's R/TT/TRT factors are left at 1.
    """
    inputs = {
        "Absorption Coefficient": [float(s) * aspect**-0.5 for s in sigma_a],
        "IOR": float(eta),
        "Roughness": float(beta_m),
        "Offset": -math.radians(alpha_deg),
        "Aspect Ratio": float(aspect),
        "Reflection": 1.0,
        "Transmission": 1.0,
        "Secondary Reflection": 1.0,
        "Random Roughness": 0.0,
    }
    notes = [
        f"Huang model: Roughness = beta_m ({beta_m:.4g}); beta_n ({beta_n:.4g}) has no Huang counterpart.",
        "Huang's microfacet lobes only approximate the fitted Chiang-style lobes (docs/fitting.md, section 5).",
        "Absorption Coefficient is per curve radius = semi-major axis: the fitted sigma_a times aspect^-1/2.",
    ]
    if kind == "ellipse":
        notes.append(
            f"Cycles puts the major axis along the curve normal: turn the normals by the fitted rotation "
            f"({rotation_deg:.4g} deg from the rig's y axis toward z) to match the measured orientation."
        )
    else:
        notes.append("Random orientation: leave Cycles' curve normals varying from fiber to fiber.")
    return inputs, notes


def export(source, to: str, *, wavelengths=None) -> str:
    """Text for ``hairjax export``: the pbrt line, Mitsuba's dict as JSON, or Blender's snippet and JSON."""
    if to == "pbrt":
        return to_pbrt(source, wavelengths=wavelengths) + "\n"
    if to == "mitsuba":
        return json.dumps(to_mitsuba(source, wavelengths=wavelengths), indent=2) + "\n"
    if to == "blender":
        b = to_blender(source)
        return (
            b["python"]
            + "\n\n# As data:\n# "
            + json.dumps({k: v for k, v in b.items() if k != "python"})
            + "\n"
        )
    raise ValueError(f"to must be one of {FORMATS}, got {to!r}")
