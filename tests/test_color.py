"""Absorption from pigments, Blender values and colours; spectrum_to_rgb; one fiber's colour.

Where expected values come from is said in each test: published constants (pbrt, Mitsuba,
Blender source), published formulas evaluated independently with ``math``, colour-science's
own ``sd_to_XYZ`` / ``XYZ_to_RGB`` path, or an independent quadrature of ``bcsdf_far``.
"""

import inspect
import math
import warnings

import colour
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rtol_for
from jax.test_util import check_grads

import hairjax
from hairjax import _color, _pigments

PBRT_EU = (0.419, 0.697, 1.37)
PBRT_PHEO = (0.187, 0.4, 1.05)
BLENDER_EU = (0.506, 0.841, 1.653)
BLENDER_PHEO = (0.343, 0.733, 1.924)
WL31 = np.arange(400.0, 701.0, 10.0)
WL_FINE = np.arange(360.0, 781.0, 1.0)

# One jitted wrapper per public function used in loops, so that each shape compiles once.
_far = jax.jit(lambda p, wo, wi: hairjax.bcsdf_far(p, wo, wi))
_near = jax.jit(lambda p, wo, wi, h: hairjax.bcsdf(p, wo, wi, h))


def chiang_polynomial(b):
    """Chiang et al. 2016 eq. 9 as printed (pbrt SigmaAFromReflectance), written out term by term."""
    return 5.969 - 0.215 * b + 2.532 * b**2 - 10.73 * b**3 + 5.574 * b**4 + 0.245 * b**5


# --- Melanin ---------------------------------------------------------------------------------


def test_rgb_melanin_coefficients_are_pbrts_exactly(dtype):
    """pbrt-v3/v4 SigmaAFromConcentration and Mitsuba 3's hair plugin: eumelanin
    (0.419, 0.697, 1.37) and pheomelanin (0.187, 0.4, 1.05) per unit concentration."""
    one, zero = jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype)
    eu = hairjax.sigma_a_from_melanin(one, zero)
    pheo = hairjax.sigma_a_from_melanin(zero, one)
    assert eu.dtype == jnp.dtype(dtype) and eu.shape == (3,)
    np.testing.assert_array_equal(np.asarray(eu), np.asarray(PBRT_EU, dtype))
    np.testing.assert_array_equal(np.asarray(pheo), np.asarray(PBRT_PHEO, dtype))
    # pbrt's default hair: eumelanin 1.3.
    mix = hairjax.sigma_a_from_melanin(jnp.asarray(1.3, dtype), jnp.asarray(0.2, dtype))
    expected = 1.3 * np.asarray(PBRT_EU) + 0.2 * np.asarray(PBRT_PHEO)
    np.testing.assert_allclose(np.asarray(mix), expected, rtol=rtol_for(dtype, 1e-15, 1e-7))


def test_melanin_broadcasts():
    """Concentrations broadcast together and gain a trailing channel axis."""
    eu = jnp.linspace(0.0, 8.0, 4)[:, None]
    pheo = jnp.array([0.0, 0.5, 2.0])
    assert hairjax.sigma_a_from_melanin(eu, pheo).shape == (4, 3, 3)
    assert hairjax.sigma_a_from_melanin(eu, pheo, wavelengths=WL31).shape == (4, 3, 31)


def test_spectral_curves_at_tabulated_points(dtype):
    """Donner & Jensen 2006's power laws in mm^-1 at 400-700 nm: values computed separately
    with Python floats, 6.6e10 * l**-3.33 and 2.9e14 * l**-4.75 (eumelanin 67.916 mm^-1 =
    679 cm^-1 at 500 nm, Jacques' melanosome value), times MELANIN_SCALE_MM."""
    table = {  # nm: (eumelanin, pheomelanin) in mm^-1
        400.0: (142.7855189861344, 126.65228778807402),
        500.0: (67.9162692041523, 43.88241065774736),
        600.0: (37.00839678761747, 18.457783964937395),
        700.0: (22.14968030664257, 8.875284999387258),
    }
    wl = np.array(sorted(table))
    eu = hairjax.sigma_a_from_melanin(jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype), wavelengths=wl)
    pheo = hairjax.sigma_a_from_melanin(jnp.asarray(0.0, dtype), jnp.asarray(1.0, dtype), wavelengths=wl)
    assert eu.dtype == jnp.dtype(dtype)  # the grid is cast to the concentrations' dtype
    k = _color.MELANIN_SCALE_MM
    rtol = rtol_for(dtype, 1e-13, 2e-6)
    np.testing.assert_allclose(np.asarray(eu) / k, [table[x][0] for x in wl], rtol=rtol)
    np.testing.assert_allclose(np.asarray(pheo) / k, [table[x][1] for x in wl], rtol=rtol)
    for x, (e, p) in table.items():  # the table itself is the published law
        assert math.isclose(6.6e10 * x**-3.33, e, rel_tol=1e-14)
        assert math.isclose(2.9e14 * x**-4.75, p, rel_tol=1e-14)


def _pipeline_rgb_per_unit_concentration(wl):
    """spectrum_to_rgb of the two unscaled power laws (mm^-1): the 'colour pipeline' for RGB
    absorption coefficients (the small-absorption limit, where RGB absorption is linear)."""
    k = _color.MELANIN_SCALE_MM
    eu = hairjax.sigma_a_from_melanin(1.0, 0.0, wavelengths=wl) / k
    pheo = hairjax.sigma_a_from_melanin(0.0, 1.0, wavelengths=wl) / k
    return np.stack(
        [np.asarray(hairjax.spectrum_to_rgb(eu, wl)), np.asarray(hairjax.spectrum_to_rgb(pheo, wl))]
    )


def test_melanin_scale_is_the_fit_to_pbrt():
    """MELANIN_SCALE_MM is the one length K minimising sum (log(K a_i) - log p_i)^2 over pbrt's
    six constants p_i, a_i = spectrum_to_rgb of the curves on 360-780 nm at 1 nm: log K = mean log(p / a)."""
    a = _pipeline_rgb_per_unit_concentration(WL_FINE)
    p = np.array([PBRT_EU, PBRT_PHEO])
    k = math.exp(np.mean(np.log(p / a)))
    assert math.isclose(k, _color.MELANIN_SCALE_MM, rel_tol=1e-9)


def test_spectral_derived_rgb_vs_pbrt_as_documented():
    """The residuals docs/colour.md reports: spectral -> RGB coefficients within 10 % of pbrt's,
    red low (-5.5 %, -9.2 %), green and blue high; pbrt's shape reproduced to 1.1 % instead by
    point-sampling the same laws at (640, 547, 446) nm with one scale (see the docs)."""
    derived = _color.MELANIN_SCALE_MM * _pipeline_rgb_per_unit_concentration(WL_FINE)
    rel = derived / np.array([PBRT_EU, PBRT_PHEO]) - 1.0
    documented = np.array([[-0.0547, 0.0380, 0.0536], [-0.0919, 0.0157, 0.0488]])
    np.testing.assert_allclose(rel, documented, atol=1e-4)
    assert np.max(np.abs(rel)) < 0.1
    lam = np.array([640.36, 546.95, 446.42])  # effective wavelengths fitted in the docs' script
    point = np.stack([6.6e10 * lam**-3.33, 2.9e14 * lam**-4.75]) * 0.0139094
    assert np.max(np.abs(point / np.array([PBRT_EU, PBRT_PHEO]) - 1.0)) < 0.012


def test_blender_constants_are_pbrts_times_one_factor_per_pigment():
    """Blender's constants (Cycles bsdf_principled_hair_sigma_from_concentration) are pbrt's
    per pigment times 1.2073 (eumelanin) and 1.8333 (pheomelanin), to Blender's 3-4 digits."""
    np.testing.assert_array_equal(_pigments.BLENDER_EUMELANIN_SIGMA_A, BLENDER_EU)
    np.testing.assert_array_equal(_pigments.BLENDER_PHEOMELANIN_SIGMA_A, BLENDER_PHEO)
    np.testing.assert_allclose(np.array(BLENDER_EU) / PBRT_EU, 1.2073, rtol=1.5e-3)
    np.testing.assert_allclose(np.array(BLENDER_PHEO) / PBRT_PHEO, 1.8333, rtol=1.5e-3)


def test_melanin_validation_names_the_argument():
    """Negative or non-finite concentrations and out-of-table wavelengths raise, naming the argument."""
    with pytest.raises(Exception, match=r"eumelanin must be finite and in \[0, inf\)"):
        hairjax.sigma_a_from_melanin(-0.1, 0.0)
    with pytest.raises(Exception, match=r"pheomelanin must be finite and in \[0, inf\)"):
        hairjax.sigma_a_from_melanin(1.0, jnp.array([0.0, -1.0]))
    with pytest.raises(Exception, match="eumelanin must be"):
        hairjax.sigma_a_from_melanin(jnp.nan, 0.0, wavelengths=WL31)
    with pytest.raises(ValueError, match=r"wavelengths must lie in \[360, 780\] nm"):
        hairjax.sigma_a_from_melanin(1.0, 0.0, wavelengths=[350.0, 500.0])
    with pytest.raises(ValueError, match=r"wavelengths must lie in \[360, 780\] nm"):
        hairjax.sigma_a_from_melanin(1.0, 0.0, wavelengths=[500.0, 800.0])
    # Traced wavelengths are checked at run time.
    fn = jax.jit(lambda wl: hairjax.sigma_a_from_melanin(1.0, 0.0, wavelengths=wl))
    assert fn(jnp.array([450.0, 550.0])).shape == (2,)
    with pytest.raises(Exception, match="wavelengths must be in"):
        fn(jnp.array([300.0, 550.0])).block_until_ready()


# --- spectrum_to_rgb -------------------------------------------------------------------------


def _colour_science_rgb(values, wl):
    """colour-science's own path: sd_to_XYZ (Integration, array input with its shape), then
    XYZ_to_RGB to sRGB, each divided by the same for the constant spectrum 1."""
    shape = colour.SpectralShape(wl[0], wl[-1], wl[1] - wl[0])
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    d65 = colour.SDS_ILLUMINANTS["D65"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xyz = colour.sd_to_XYZ(values, cmfs, d65, method="Integration", shape=shape)
        white = colour.sd_to_XYZ(np.ones(len(wl)), cmfs, d65, method="Integration", shape=shape)
    return colour.XYZ_to_RGB(xyz / 100, "sRGB") / colour.XYZ_to_RGB(white / 100, "sRGB")


@pytest.mark.parametrize(
    "wl",
    [
        WL31,
        np.arange(360.0, 781.0, 5.0),
        np.arange(380.0, 781.0, 1.0),
        np.arange(400.0, 701.0, 20.0),
        np.arange(420.0, 681.0, 7.5),
    ],
    ids=["400-700/10", "360-780/5", "380-780/1", "400-700/20", "420-680/7.5"],
)
def test_spectrum_to_rgb_matches_colour_science(wl):
    """Equal to colour-science's sd_to_XYZ / XYZ_to_RGB path to 1e-6, for random spectra in
    [0, 1], smooth ones and a melanin-fiber transmittance, on several grids."""
    rng = np.random.default_rng(4)
    spectra = np.concatenate(
        [
            rng.uniform(0.0, 1.0, (5, wl.size)),
            0.5 + 0.5 * np.sin(np.outer([1.0, 2.0, 3.0], (wl - 360.0) / 70.0)),
            np.exp(-2.0 * np.asarray(hairjax.sigma_a_from_melanin(1.3, 0.3, wavelengths=wl)))[None],
        ]
    )
    ours = np.asarray(hairjax.spectrum_to_rgb(jnp.asarray(spectra), wl))
    ref = np.stack([_colour_science_rgb(s, wl) for s in spectra])
    np.testing.assert_allclose(ours, ref, atol=1e-6, rtol=0)
    # The batched path of colour-science agrees too.
    np.testing.assert_allclose(ours, _colour_science_rgb(spectra, wl), atol=1e-6, rtol=0)


def test_spectrum_to_rgb_white_linearity_dtype_jit(dtype):
    """Constant 1 -> (1, 1, 1); linear; dtype follows values; jit and grad give the matrix."""
    ones = jnp.ones((2, WL31.size), dtype)
    white = hairjax.spectrum_to_rgb(ones, WL31)
    assert white.dtype == jnp.dtype(dtype) and white.shape == (2, 3)
    np.testing.assert_allclose(np.asarray(white), 1.0, rtol=rtol_for(dtype, 1e-14, 1e-6))
    w = hairjax.spectrum_to_rgb_matrix(WL31)
    assert w.shape == (31, 3) and not w.flags.writeable
    fn = jax.jit(lambda v: hairjax.spectrum_to_rgb(v, WL31))
    v = jnp.linspace(0.1, 0.9, 31).astype(dtype)
    np.testing.assert_allclose(
        np.asarray(fn(v)), np.asarray(v, np.float64) @ w, rtol=rtol_for(dtype, 1e-13, 1e-5)
    )
    jac = jax.jacobian(fn)(v)
    np.testing.assert_allclose(np.asarray(jac), w.T, rtol=rtol_for(dtype, 1e-13, 1e-6), atol=1e-7)
    # The correction that makes white exactly (1, 1, 1) is small: colour-science's D65 on a
    # 1 nm grid lands within 2e-4 of sRGB's white.
    np.testing.assert_allclose(hairjax._spectral.white_balance(WL_FINE), 1.0, atol=2e-4)


def test_spectrum_to_rgb_bad_input_names_the_argument():
    """Out-of-table, non-uniform, decreasing or traced wavelengths, and a wrong spectral axis."""
    v = jnp.ones(3)
    with pytest.raises(ValueError, match=r"wavelengths must lie in \[360, 780\] nm"):
        hairjax.spectrum_to_rgb(v, [300.0, 400.0, 500.0])
    with pytest.raises(ValueError, match=r"wavelengths must lie in \[360, 780\] nm"):
        hairjax.spectrum_to_rgb(v, [700.0, 750.0, 800.0])
    with pytest.raises(ValueError, match="wavelengths must be increasing and uniformly spaced"):
        hairjax.spectrum_to_rgb(v, [400.0, 450.0, 600.0])
    with pytest.raises(ValueError, match="wavelengths must be increasing and uniformly spaced"):
        hairjax.spectrum_to_rgb(v, [600.0, 500.0, 400.0])
    with pytest.raises(ValueError, match="wavelengths must hold at least 2"):
        hairjax.spectrum_to_rgb(jnp.ones(1), [500.0])
    with pytest.raises(ValueError, match="values must have a trailing spectral axis of length 31"):
        hairjax.spectrum_to_rgb(jnp.ones(30), WL31)
    with pytest.raises(ValueError, match="wavelengths must be concrete"):
        jax.jit(hairjax.spectrum_to_rgb)(jnp.ones(31), jnp.asarray(WL31))


# --- Chiang's colour mapping and its inverse ---------------------------------------------------


def test_sigma_a_from_color_is_chiangs_formula(dtype):
    """pbrt's SigmaAFromReflectance, sigma_a = (ln c / P(beta_n))^2, evaluated with math."""
    c = (0.5, 0.25, 0.1)
    for b in (0.1, 0.3, 0.8, 1.0):
        got = hairjax.sigma_a_from_color(jnp.asarray(c, dtype), jnp.asarray(b, dtype))
        assert got.dtype == jnp.dtype(dtype)
        expected = [(math.log(x) / chiang_polynomial(b)) ** 2 for x in c]
        np.testing.assert_allclose(np.asarray(got), expected, rtol=rtol_for(dtype, 1e-13, 1e-5))


def test_chiang_round_trip(dtype):
    """color_from_sigma_a inverts sigma_a_from_color on (0, 1] and back, batched beta_n."""
    c = jnp.asarray(np.linspace(0.02, 1.0, 12).reshape(4, 3), dtype)
    b = jnp.asarray([0.1, 0.3, 0.6, 1.0], dtype)
    sigma = hairjax.sigma_a_from_color(c, b)
    np.testing.assert_allclose(
        np.asarray(hairjax.color_from_sigma_a(sigma, b)), np.asarray(c), rtol=rtol_for(dtype, 1e-13, 1e-5)
    )
    s = jnp.asarray(np.linspace(0.0, 5.0, 12).reshape(4, 3), dtype)
    np.testing.assert_allclose(
        np.asarray(hairjax.sigma_a_from_color(hairjax.color_from_sigma_a(s, b), b)),
        np.asarray(s),
        rtol=rtol_for(dtype, 1e-12, 1e-4),
        atol=rtol_for(dtype, 1e-14, 1e-6),
    )


def test_chiang_gradients_finite_at_white(dtype):
    """d sigma / d c = 2 ln c / (c P^2) is 0 at c = 1 and finite just below; check_grads inside."""
    below = 1.0 - (1e-6 if dtype == "float64" else 1e-3)
    grad_c = jax.jit(jax.grad(lambda x: hairjax.sigma_a_from_color(jnp.stack([x, 0.5 * x]), 0.3)[0]))
    assert grad_c(jnp.asarray(1.0, dtype)) == 0.0
    assert np.isfinite(grad_c(jnp.asarray(below, dtype)))
    gb = jax.grad(lambda b: hairjax.sigma_a_from_color(jnp.asarray([0.4, 1.0], dtype), b).sum())(
        jnp.asarray(0.3, dtype)
    )
    assert np.isfinite(gb)
    if dtype == "float64":
        check_grads(jax.jit(hairjax.sigma_a_from_color), (jnp.array([0.3, 0.7]), jnp.array(0.4)), order=1)
        check_grads(jax.jit(hairjax.color_from_sigma_a), (jnp.array([0.3, 2.0]), jnp.array(0.4)), order=1)
    # The inverse's derivative at sigma_a = 0 is unbounded: -inf, not NaN.
    g0 = jax.grad(lambda s: hairjax.color_from_sigma_a(s[None], 0.3)[0])(jnp.asarray(0.0, dtype))
    assert g0 == -np.inf


def test_colour_validation_names_the_argument():
    """Colours outside (0, 1] and roughness outside (0, 1] raise, naming the argument."""
    for bad in (0.0, -0.2, 1.0001, np.nan):
        with pytest.raises(Exception, match=r"color must be in \(0, 1\]"):
            hairjax.sigma_a_from_color(jnp.array([0.5, bad, 0.5]), 0.3)
    with pytest.raises(Exception, match=r"beta_n must be finite and in \(0, 1\]"):
        hairjax.sigma_a_from_color(jnp.array([0.5]), 0.0)
    with pytest.raises(Exception, match=r"sigma_a must be finite and in \[0, inf\)"):
        hairjax.color_from_sigma_a(jnp.array([-1.0]), 0.3)
    with pytest.raises(ValueError, match="color must have a trailing channel axis"):
        hairjax.sigma_a_from_color(0.5, 0.3)


# --- Blender and dye ---------------------------------------------------------------------------


def test_blender_principled_hair_formulas(dtype):
    """Blender's steps written out: m' = -ln(max(1 - m, 1e-4)), eu = m'(1 - r), pheo = m' r,
    sigma = eu (0.506, 0.841, 1.653) + pheo (0.343, 0.733, 1.924) + Chiang(tint, radial_roughness)."""

    def blender(m, r, tint=(1.0, 1.0, 1.0), rr=0.3, rc=0.0, u=0.5):
        m = m * (1.0 + 2.0 * (u - 0.5) * rc)
        q = -math.log(max(1.0 - m, 1e-4))
        return [
            q * (1 - r) * e + q * r * p + (math.log(t) / chiang_polynomial(rr)) ** 2
            for e, p, t in zip(BLENDER_EU, BLENDER_PHEO, tint)
        ]

    f = lambda *a, **k: np.asarray(hairjax.sigma_a_from_blender(*a, **k))  # noqa: E731
    rtol = rtol_for(dtype, 1e-13, 2e-6)
    d = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    default = hairjax.sigma_a_from_blender()  # Blender's node defaults: 0.8, 1.0, white, 0.3
    np.testing.assert_allclose(np.asarray(default), blender(0.8, 1.0), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(default), -math.log(0.2) * np.array(BLENDER_PHEO), rtol=1e-13)
    np.testing.assert_allclose(f(d(0.5), d(0.3)), blender(0.5, 0.3), rtol=rtol)
    np.testing.assert_allclose(f(d(1.0), d(0.0)), blender(1.0, 0.0), rtol=rtol)  # the 1e-4 floor: 9.21
    np.testing.assert_allclose(f(d(0.0), d(0.5)), 0.0, atol=0)
    tint = (0.9, 0.5, 0.4)
    np.testing.assert_allclose(f(d(0.3), d(0.2), d(tint), d(0.5)), blender(0.3, 0.2, tint, 0.5), rtol=rtol)
    np.testing.assert_allclose(
        f(d(0.6), d(0.2), random_color=d(0.5), random=d(0.9)), blender(0.6, 0.2, rc=0.5, u=0.9), rtol=rtol
    )
    assert hairjax.sigma_a_from_blender(d(0.5), d(0.3)).dtype == jnp.dtype(dtype)
    if dtype == "float64":
        check_grads(
            jax.jit(lambda m, r: hairjax.sigma_a_from_blender(m, r)),
            (jnp.array(0.6), jnp.array(0.3)),
            order=1,
        )


def test_blender_validation_names_the_argument():
    """Slider values outside [0, 1] and tints outside (0, 1] raise, naming the argument."""
    with pytest.raises(Exception, match=r"melanin must be finite and in \[0, 1\]"):
        hairjax.sigma_a_from_blender(1.2)
    with pytest.raises(Exception, match=r"melanin_redness must be finite and in \[0, 1\]"):
        hairjax.sigma_a_from_blender(0.5, -0.1)
    with pytest.raises(Exception, match=r"tint must be in \(0, 1\]"):
        hairjax.sigma_a_from_blender(0.5, 0.5, (1.0, 0.0, 1.0))
    with pytest.raises(Exception, match=r"radial_roughness must be finite and in \(0, 1\]"):
        hairjax.sigma_a_from_blender(0.5, 0.5, radial_roughness=1.5)
    with pytest.raises(Exception, match=r"tint must be in \(0, 1\]"):
        hairjax.sigma_a_from_dye(jnp.array([1.0, 2.0, 1.0]), 0.3)
    with pytest.raises(ValueError, match="tint must have a trailing RGB axis"):
        hairjax.sigma_a_from_blender(0.5, 0.5, (1.0, 1.0))
    with pytest.raises(Exception, match=r"random_color must be finite and in \[0, 1\]"):
        hairjax.sigma_a_from_blender(0.5, 0.5, random_color=2.0)


def test_dye_adds_chiang_absorption():
    """A dye of colour tint adds (ln tint / P)^2; white adds nothing; on melanin it only darkens."""
    base = hairjax.sigma_a_from_melanin(0.3, 0.1)
    np.testing.assert_array_equal(np.asarray(hairjax.sigma_a_from_dye(jnp.ones(3), 0.3)), 0.0)
    dye = hairjax.sigma_a_from_dye(jnp.array([0.9, 0.3, 0.6]), 0.3)
    expected = [(math.log(t) / chiang_polynomial(0.3)) ** 2 for t in (0.9, 0.3, 0.6)]
    np.testing.assert_allclose(np.asarray(dye), expected, rtol=1e-13)
    dyed = base + dye
    params = lambda s: hairjax.HairParams(sigma_a=s)  # noqa: E731
    assert np.all(
        np.asarray(hairjax.fiber_albedo(params(dyed))) < np.asarray(hairjax.fiber_albedo(params(base)))
    )


# --- Spectral evaluation of the scattering functions ------------------------------------------------


def _directions(dtype):
    rng = np.random.default_rng(11)
    w = rng.normal(size=(2, 5, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    return jnp.asarray(w[0], dtype), jnp.asarray(w[1], dtype)


def test_bcsdf_far_with_31_wavelengths_matches_a_loop(dtype):
    """bcsdf_far (and bcsdf) with sigma_a over 31 wavelengths equals 31 one-channel calls."""
    sigma = hairjax.sigma_a_from_melanin(jnp.asarray(1.3, dtype), jnp.asarray(0.4, dtype), wavelengths=WL31)
    wo, wi = _directions(dtype)
    h = jnp.asarray(np.linspace(-0.9, 0.9, 5), dtype)
    d = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    make = lambda s: hairjax.HairParams(eta=d(1.55), sigma_a=s, beta_m=d(0.3), beta_n=d(0.3), alpha=d(0.035))  # noqa: E731
    rtol = rtol_for(dtype, 1e-12, 1e-5)
    all_far = _far(make(sigma), wo, wi)
    assert all_far.shape == (5, 31)
    loop_far = np.stack([np.asarray(_far(make(sigma[j : j + 1]), wo, wi))[:, 0] for j in range(31)], axis=-1)
    np.testing.assert_allclose(np.asarray(all_far), loop_far, rtol=rtol, atol=1e-12)
    if dtype == "float64":  # the near field shares the kernel; one dtype suffices
        all_near = _near(make(sigma), wo, wi, h)
        loop_near = np.stack(
            [np.asarray(_near(make(sigma[j : j + 1]), wo, wi, h))[:, 0] for j in range(31)], axis=-1
        )
        np.testing.assert_allclose(np.asarray(all_near), loop_near, rtol=rtol, atol=1e-12)


# --- One fiber's colour -------------------------------------------------------------------------


def test_fiber_albedo_white_furnace_and_floor(dtype):
    """rho = 1 at sigma_a = 0 (nothing absorbed) for any eta and geometry, decreasing in sigma_a,
    and tending to the mean Fresnel reflectance (the opaque limit) for large sigma_a."""
    d = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    p = hairjax.HairParams(eta=d([1.0, 1.33, 1.55, 2.0]), sigma_a=d(np.zeros((4, 3))))
    for theta in (None, 0.0, 0.7, 1.5):
        np.testing.assert_allclose(
            np.asarray(hairjax.fiber_albedo(p, theta=theta)), 1.0, rtol=rtol_for(dtype, 1e-14, 1e-6)
        )
    sig = d(np.array([0.0, 0.1, 0.5, 2.0, 10.0, 60.0]))
    rho = np.asarray(hairjax.fiber_albedo(hairjax.HairParams(sigma_a=sig)))
    assert np.all(np.diff(rho[:5]) < 0)  # strictly, until float32 reaches the floor
    floor = 1.0 - float(_color._absorbed(d(1.55), d([1.0]), None, order=64, theta_order=16, opaque=True)[0])
    assert 0.095 < floor < 0.103  # about 0.1 under uniform light (documented)
    assert abs(rho[-1] - floor) < 1e-6


def _sphere_integral_of_bcsdf_far(params, theta_o, n_theta=64, n_phi=64):
    """int bcsdf_far(wo, wi) d wi by Gauss-Legendre in theta_i (d wi = cos theta d theta d phi)
    and the periodic trapezoid rule in phi: an independent quadrature of the public BCSDF."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    theta = 0.5 * np.pi * x
    wt = 0.5 * np.pi * w * np.cos(theta)
    phi = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
    t, f = np.meshgrid(theta, phi, indexing="ij")
    wi = np.stack([np.sin(t), np.cos(t) * np.cos(f), np.cos(t) * np.sin(f)], axis=-1)
    wo = np.array([np.sin(theta_o), np.cos(theta_o), 0.0])
    s = _far(params, jnp.asarray(wo), jnp.asarray(wi))
    return np.einsum("ijc,i->c", np.asarray(s), wt) * (2.0 * np.pi / n_phi)


@pytest.mark.parametrize("beta_m, beta_n, alpha_deg", [(0.3, 0.3, 2.0), (0.6, 0.8, -3.0)])
def test_fiber_albedo_is_the_sphere_integral_of_bcsdf_far(beta_m, beta_n, alpha_deg):
    """fiber_albedo(theta) equals an independent quadrature of bcsdf_far over the sphere, for two
    roughness / tilt settings: the albedo depends on eta and sigma_a only."""
    sigma = hairjax.sigma_a_from_melanin(1.3, 0.3)
    params = hairjax.HairParams.from_degrees(sigma_a=sigma, beta_m=beta_m, beta_n=beta_n, alpha_deg=alpha_deg)
    for theta_o in (0.0, 0.5):
        numeric = _sphere_integral_of_bcsdf_far(params, theta_o)
        closed = np.asarray(hairjax.fiber_albedo(params, theta=theta_o))
        np.testing.assert_allclose(numeric, closed, rtol=2e-4)


def test_fiber_color_rgb_and_spectral():
    """fiber_color is the albedo for RGB, and spectrum_to_rgb of the albedo spectrum otherwise."""
    rgb = hairjax.HairParams(sigma_a=hairjax.sigma_a_from_melanin(1.3, 0.0))
    np.testing.assert_array_equal(np.asarray(hairjax.fiber_color(rgb)), np.asarray(hairjax.fiber_albedo(rgb)))
    spec = hairjax.HairParams(sigma_a=hairjax.sigma_a_from_melanin(1.3, 0.0, wavelengths=WL31))
    got = hairjax.fiber_color(spec, wavelengths=WL31)
    np.testing.assert_allclose(
        np.asarray(got), np.asarray(hairjax.spectrum_to_rgb(hairjax.fiber_albedo(spec), WL31)), rtol=1e-14
    )
    # Brown: red above green above blue, in both.
    assert np.all(np.diff(np.asarray(got)) < 0) and np.all(np.diff(np.asarray(hairjax.fiber_color(rgb))) < 0)
    with pytest.raises(ValueError, match="pass its wavelengths"):
        hairjax.fiber_color(spec)


def test_sigma_a_from_fiber_color_round_trip(dtype):
    """fiber_albedo(sigma_a_from_fiber_color(c)) = c, from white down to near the floor, with a
    batch of eta (and, in float64, at a fixed inclination); white gives exactly 0."""
    d = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    c = d([[1.0, 0.9, 0.5], [0.3, 0.2, 0.12]])
    eta = d([1.55, 1.4])
    sigma = hairjax.sigma_a_from_fiber_color(c, eta)
    assert sigma.dtype == jnp.dtype(dtype) and sigma.shape == (2, 3)
    assert float(sigma[0, 0]) == 0.0
    back = hairjax.fiber_albedo(hairjax.HairParams(eta=eta, sigma_a=sigma))
    np.testing.assert_allclose(np.asarray(back), np.asarray(c), rtol=rtol_for(dtype, 1e-10, 2e-5))
    if dtype == "float64":
        s0 = hairjax.sigma_a_from_fiber_color(d([0.5, 0.2]), theta=d(0.4))
        back0 = hairjax.fiber_albedo(hairjax.HairParams(sigma_a=s0), theta=d(0.4))
        np.testing.assert_allclose(np.asarray(back0), [0.5, 0.2], rtol=1e-10)


def test_sigma_a_from_fiber_color_gradients():
    """Implicit-function gradients: finite at c = 1 (= 1 / rho'(0)) and equal to central
    differences inside; finite in eta."""
    f = lambda c, e: hairjax.sigma_a_from_fiber_color(c, e)  # noqa: E731
    c = jnp.array([1.0, 0.8, 0.4, 0.15])
    jac_c, jac_eta = jax.jacrev(f, argnums=(0, 1))(c, 1.55)
    jac = np.diag(np.asarray(jac_c))
    rho = lambda s: hairjax.fiber_albedo(hairjax.HairParams(sigma_a=jnp.stack([s])))[0]  # noqa: E731
    np.testing.assert_allclose(jac[0], 1.0 / jax.grad(rho)(0.0), rtol=1e-10)
    step = 1e-6 * jnp.array([0.0, 1.0, 1.0, 1.0])  # white stays white (c > 1 is not allowed)
    fd = (np.asarray(f(c + step, 1.55)) - np.asarray(f(c - step, 1.55)))[1:] / 2e-6
    np.testing.assert_allclose(jac[1:], fd, rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(jac_eta)))


def test_sigma_a_from_fiber_color_rejects_unreachable_targets():
    """Below the opaque fiber's albedo (~0.1) no absorption suffices: an error naming color."""
    with pytest.raises(Exception, match="color must be above the albedo of a fully absorbing fiber"):
        hairjax.sigma_a_from_fiber_color(jnp.array([0.5, 0.08, 0.5]))
    with pytest.raises(Exception, match=r"color must be in \(0, 1\]"):
        hairjax.sigma_a_from_fiber_color(jnp.array([1.2]))


def test_chiang_needs_far_less_absorption_than_one_fiber():
    """Chiang's map is fitted to multiple scattering in a volume, which darkens: the same target
    needs more than 10 times less absorption than a single fiber of that colour (beta_n = 0.3)."""
    c = jnp.array([0.9, 0.8, 0.6, 0.5, 0.3, 0.2])  # six, as in the round trip: one compilation
    ratio = np.asarray(hairjax.sigma_a_from_fiber_color(c) / hairjax.sigma_a_from_color(c, 0.3))
    assert np.all(ratio > 10.0)


# --- Conventions ------------------------------------------------------------------------------


def test_public_colour_functions_take_options_by_keyword():
    """Options (wavelengths, theta, quadrature orders, randomisation) are keyword-only."""
    keyword_only = {
        hairjax.sigma_a_from_melanin: {"wavelengths"},
        hairjax.fiber_albedo: {"theta", "order", "theta_order"},
        hairjax.fiber_color: {"wavelengths", "theta", "order", "theta_order"},
        hairjax.sigma_a_from_fiber_color: {"theta", "order", "theta_order", "max_steps"},
        hairjax.sigma_a_from_blender: {"random_color", "random"},
    }
    for fn, names in keyword_only.items():
        params = inspect.signature(fn).parameters
        for name in names:
            assert params[name].kind is inspect.Parameter.KEYWORD_ONLY, (fn.__name__, name)


def test_colour_science_leaves_numpy_print_options_alone():
    """hairjax's first use of colour-science keeps the process's NumPy print options (colour's
    import sets the legacy print mode of NumPy 1.13, under which np.int64(3) prints as 3). Run in a
    fresh process: this file imports colour itself."""
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np, hairjax; hairjax.spectrum_to_rgb_matrix(np.arange(400.0, 701.0, 10.0)); "
        "print(repr(np.int64(3)), np.get_printoptions()['legacy'])"
    )
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "PYTHONPATH": root},
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.split() == ["np.int64(3)", "False"], out.stdout
