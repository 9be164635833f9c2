"""Spectra to colour: reflectance or transmittance spectra under CIE D65 to linear sRGB.

The colour science is colour-science's (``colour``), not hand-written: the CIE 1931
2-degree colour matching functions and the CIE D65 spectral distribution it ships, its
``sd_to_XYZ`` (classical integration) and its ``XYZ_to_RGB`` to sRGB. Because that chain is
linear in the spectrum's values, it is one (N, 3) matrix for a given set of N wavelengths:

    rgb = values @ W(wavelengths),   W[j] = RGB of the unit spectrum at wavelength j,

computed once per wavelength tuple (NumPy, outside any trace, cached) and normalised column
by column so that the constant spectrum 1 maps to exactly (1, 1, 1). The product itself is a
plain ``jnp`` matrix product: jittable, differentiable, any leading axes.

Tables used (both from colour-science's bundled datasets, nothing is downloaded):
  CIE 1931 2 Degree Standard Observer, 360-830 nm at 1 nm; CIE D65, 300-780 nm at 5 nm.
Wavelengths must therefore lie in [360, 780] nm, the range both tables cover.
"""

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import RGB, Spectrum

VISIBLE_RANGE_NM = (360.0, 780.0)
OBSERVER = "CIE 1931 2 Degree Standard Observer"
ILLUMINANT = "D65"
COLOURSPACE = "sRGB"


def concrete_wavelengths(wavelengths, name: str = "wavelengths") -> np.ndarray:
    """``wavelengths`` as a 1-D float64 NumPy array inside the tables' range, or ValueError.

    They must be concrete (a sequence, NumPy array or committed JAX array): the colour
    tables depend on them, so they are static configuration, not traced values.
    """
    traced = ValueError(
        f"{name} must be concrete (a NumPy array or a sequence of floats, in nm), not a traced "
        "JAX value: close over them instead of passing them through jit or vmap"
    )
    if isinstance(wavelengths, jax.core.Tracer):
        raise traced
    try:
        wl = np.asarray(wavelengths, dtype=np.float64)
    except jax.errors.TracerArrayConversionError:
        raise traced from None
    if wl.ndim != 1 or wl.size < 1:
        raise ValueError(f"{name} must be a 1-D sequence of wavelengths in nm, got shape {wl.shape}")
    lo, hi = VISIBLE_RANGE_NM
    if not np.all(np.isfinite(wl)) or np.any(wl < lo) or np.any(wl > hi):
        raise ValueError(
            f"{name} must lie in [{lo:g}, {hi:g}] nm (the range of the CIE 1931 2-degree observer "
            f"and the CIE D65 tables), got values in [{np.nanmin(wl):g}, {np.nanmax(wl):g}] nm"
        )
    return wl


@functools.lru_cache(maxsize=1)
def _colour():
    """colour-science, imported on first use with the process's NumPy print options kept: its
    import switches NumPy to the legacy print mode of NumPy 1.13 for every caller."""
    options = np.get_printoptions()
    import colour

    np.set_printoptions(**options)
    return colour


def _uniform_shape(wl: np.ndarray, name: str):
    """colour's SpectralShape for uniformly spaced, increasing wavelengths, or ValueError."""
    SpectralShape = _colour().SpectralShape

    if wl.size < 2:
        raise ValueError(f"{name} must hold at least 2 wavelengths to integrate over, got {wl.size}")
    steps = np.diff(wl)
    interval = (wl[-1] - wl[0]) / (wl.size - 1)
    if not (interval > 0 and np.allclose(steps, interval, rtol=1e-9, atol=1e-9)):
        raise ValueError(
            f"{name} must be increasing and uniformly spaced (colour-science's integration needs a "
            f"regular spectral shape), got steps between {steps.min():g} and {steps.max():g} nm"
        )
    shape = SpectralShape(float(wl[0]), float(wl[-1]), float(interval))
    if len(shape.wavelengths) != wl.size or not np.allclose(shape.wavelengths, wl, rtol=0, atol=1e-6):
        raise ValueError(
            f"{name} do not form a regular spectral shape: {wl[0]:g} to {wl[-1]:g} nm step {interval:g}"
        )
    return shape


@functools.lru_cache(maxsize=64)
def _weights_cached(wl_tuple: tuple) -> np.ndarray:
    colour = _colour()

    wl = np.asarray(wl_tuple, dtype=np.float64)
    shape = _uniform_shape(wl, "wavelengths")
    cmfs = colour.MSDS_CMFS[OBSERVER]
    illuminant = colour.SDS_ILLUMINANTS[ILLUMINANT]
    with warnings.catch_warnings():
        # colour warns that it aligns (interpolates) the tables to the requested shape:
        # that alignment is the documented behaviour of its array path.
        warnings.simplefilter("ignore")
        xyz = colour.sd_to_XYZ(np.eye(wl.size), cmfs, illuminant, method="Integration", shape=shape)
    rgb = colour.XYZ_to_RGB(xyz / 100.0, COLOURSPACE)  # no adaptation: sRGB's white is D65
    rgb = np.asarray(rgb, dtype=np.float64)
    white = rgb.sum(axis=0)
    weights = rgb / white
    weights.setflags(write=False)
    return weights


def spectrum_to_rgb_matrix(wavelengths) -> np.ndarray:
    """The (N, 3) matrix W with linear sRGB = values @ W (see :func:`spectrum_to_rgb`).

    Row j is colour-science's D65 / CIE 1931 2-degree / sRGB colour of the spectrum that is 1 at
    wavelength j and 0 elsewhere; each column is divided by its sum, so the rows sum to (1, 1, 1).
    Computed once per wavelength tuple (NumPy, float64) and cached; read-only.
    """
    wl = concrete_wavelengths(wavelengths)
    return _weights_cached(tuple(float(x) for x in wl))


def white_balance(wavelengths) -> np.ndarray:
    """RGB of the constant spectrum 1 before normalisation (how far from (1, 1, 1) colour-science's
    D65 lands in sRGB on this grid; the normalisation in :func:`spectrum_to_rgb` divides it out)."""
    colour = _colour()

    wl = concrete_wavelengths(wavelengths)
    shape = _uniform_shape(wl, "wavelengths")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xyz = colour.sd_to_XYZ(
            np.ones(wl.size),
            colour.MSDS_CMFS[OBSERVER],
            colour.SDS_ILLUMINANTS[ILLUMINANT],
            method="Integration",
            shape=shape,
        )
    return np.asarray(colour.XYZ_to_RGB(xyz / 100.0, COLOURSPACE), dtype=np.float64)


def spectrum_to_rgb(values: Spectrum, wavelengths) -> RGB:
    """Linear sRGB of a reflectance or transmittance spectrum seen under CIE D65.

    Args:
      values: (..., N) spectral values (reflectance, transmittance, albedo: 1 = white) at
        ``wavelengths``; the last axis is the spectral one. Any float dtype; traced is fine.
      wavelengths: (N,) increasing, uniformly spaced wavelengths in nm within [360, 780],
        concrete (they select the cached colour tables).

    Returns:
      (..., 3) linear sRGB (no transfer function applied, not clipped), in ``values``' dtype.
      The constant spectrum 1 gives (1, 1, 1) exactly.

    Method: colour-science's ``sd_to_XYZ(..., method="Integration", shape=...)`` with the
    CIE 1931 2-degree observer and D65, then ``XYZ_to_RGB(XYZ / 100, "sRGB")``, divided
    channel-wise by the same for the constant spectrum 1 (a correction of about 2e-4, from
    colour-science's D65 table not landing exactly on sRGB's white point). The whole chain is
    linear, so it is applied as one matrix product (:func:`spectrum_to_rgb_matrix`).
    """
    weights = spectrum_to_rgb_matrix(wavelengths)
    values = jnp.asarray(values)
    if values.ndim < 1 or values.shape[-1] != weights.shape[0]:
        raise ValueError(
            f"values must have a trailing spectral axis of length {weights.shape[0]} (one per "
            f"wavelength), got shape {values.shape}"
        )
    dtype = jnp.result_type(values, 1.0)
    return jnp.matmul(values.astype(dtype), jnp.asarray(weights, dtype))


def wavelength_display_colors(wavelengths) -> np.ndarray:
    """(N, 3) display colours (sRGB-encoded, in [0, 1]) of monochromatic light at each wavelength,
    for drawing spectral channels: colour-science's CIE 1931 xyz of the wavelength, to linear sRGB,
    negative parts removed, scaled to a maximum of 1, then encoded with the sRGB transfer function.
    Only for pictures: not a colorimetric quantity."""
    colour = _colour()

    wl = concrete_wavelengths(wavelengths)
    xyz = colour.wavelength_to_XYZ(wl, colour.MSDS_CMFS[OBSERVER])
    rgb = np.asarray(colour.XYZ_to_RGB(xyz, COLOURSPACE), dtype=np.float64)
    rgb = np.clip(rgb, 0.0, None)
    rgb = rgb / np.maximum(rgb.max(axis=-1, keepdims=True), 1e-12)
    return np.clip(colour.cctf_encoding(rgb, function="sRGB"), 0.0, 1.0)


def encode_srgb(rgb) -> np.ndarray:
    """Linear sRGB to display values in [0, 1]: clipped, then colour-science's sRGB transfer function."""
    colour = _colour()

    rgb = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)
    return np.clip(colour.cctf_encoding(rgb, function="sRGB"), 0.0, 1.0)


def luminance_weights() -> np.ndarray:
    """Y row of sRGB's RGB-to-XYZ matrix (colour-science): Y = rgb @ weights."""
    colour = _colour()

    return np.asarray(colour.RGB_COLOURSPACES[COLOURSPACE].matrix_RGB_to_XYZ[1], dtype=np.float64)
