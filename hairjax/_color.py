"""Absorption from pigments, artist parameters and target colours; the colour of one fiber.

All absorption coefficients here are per unit fiber radius (hairjax's and pbrt's unit), with a
trailing channel axis: 3 for RGB, or one entry per wavelength.

Pigments (RGB; pbrt-v3/v4 ``SigmaAFromConcentration``, Mitsuba 3 ``hair``):
    sigma_a = c_eu (0.419, 0.697, 1.37) + c_pheo (0.187, 0.4, 1.05).
Pigments (spectral): the power laws of Donner & Jensen 2006 ("A Spectral Shading Model for
Human Skin", EGSR), in mm^-1 with lambda in nm,
    sigma_eu(lambda) = 6.6e10 lambda^-3.33,     sigma_pheo(lambda) = 2.9e14 lambda^-4.75,
times one length, ``MELANIN_SCALE_MM``, that turns mm^-1 into pbrt's per-radius,
per-unit-concentration units. That length is fitted so that :func:`hairjax.spectrum_to_rgb` of
the two curves reproduces pbrt's six RGB numbers as closely as one number can (least squares
in log; docs/colour.md gives the residuals and why they are not zero).

Blender (Cycles ``svm_node_closure_bsdf`` / OSL ``node_principled_hair_bsdf.osl``,
"Melanin concentration" parametrisation):
    m' = -ln(max(1 - m, 1e-4)),  c_eu = m' (1 - redness),  c_pheo = m' redness,
    sigma_a = c_eu (0.506, 0.841, 1.653) + c_pheo (0.343, 0.733, 1.924)
              + sigma_a_from_color(tint, radial_roughness).

Target colours (Chiang et al. 2016, section 4.2; pbrt ``SigmaAFromReflectance``, Blender
``sigma_from_reflectance``), fitted to multiple scattering in a volume of hair:
    sigma_a = (ln c / (5.969 - 0.215 b + 2.532 b^2 - 10.73 b^3 + 5.574 b^4 + 0.245 b^5))^2,
with b = beta_n, and its inverse c = exp(-sqrt(sigma_a) * (...)).

One fiber: :func:`fiber_albedo` is the fraction of the light falling on a fiber that it
scatters, per channel: the far-field BCSDF (:func:`hairjax.bcsdf_far`) integrated over the
sphere of scattered directions. Because every M_p is normalised in theta and every azimuthal
detector in phi, that integral is exactly (1/2) int sum_p A_p(h) dh, which is evaluated here
by Gauss-Legendre quadrature; it depends on eta and sigma_a only, not on the roughnesses or the
tilt. Averaged over directions of incidence under uniform illumination it is the fiber's
colour (:func:`fiber_color`); :func:`sigma_a_from_fiber_color` inverts it by Newton's method
(optimistix).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._attenuation import path_factors
from ._custom_types import RGB, Angle, Channels, PerChannel, Scalar
from ._params import HairParams, validate_params
from ._pigments import (  # noqa: F401 (the constants are part of this module's documented surface)
    BLENDER_EUMELANIN_SIGMA_A,
    BLENDER_PHEOMELANIN_SIGMA_A,
    EUMELANIN_SIGMA_A,
    PHEOMELANIN_SIGMA_A,
)
from ._quadrature import half_offset_rule, inclination_rule
from ._safe import safe_div
from ._spectral import VISIBLE_RANGE_NM, concrete_wavelengths, spectrum_to_rgb
from ._validate import (
    COLOR,
    NONNEGATIVE,
    UNIT_INTERVAL,
    Range,
    check,
    check_beta,
    check_eta,
    check_theta,
    int_option,
    range_rule,
)

# --- Constants, each with its source -------------------------------------------------------

# pbrt's and Blender's RGB coefficients: hairjax._pigments.
BLENDER_MELANIN_FLOOR = 1e-4  # the max(1 - m, 0.0001) in Blender's -ln(1 - m) remap

# Donner & Jensen 2006, absorption of eumelanin and pheomelanin: (prefactor in mm^-1, exponent)
# for sigma(lambda) = prefactor * lambda_nm ** -exponent.
EUMELANIN_POWER_LAW = (6.6e10, 3.33)
PHEOMELANIN_POWER_LAW = (2.9e14, 4.75)

# Length (mm) mapping the power laws onto pbrt's units: the least-squares fit in log of
# K * spectrum_to_rgb(curve) to pbrt's six constants, on 360-780 nm at 1 nm
# (re-derived in tests/test_color.py::test_melanin_scale_is_the_fit_to_pbrt).
MELANIN_SCALE_MM = 0.014276515771220723

# Chiang et al. 2016 eq. 9 polynomial in beta_n (pbrt SigmaAFromReflectance, Blender
# bsdf_principled_hair_albedo_roughness_scale), lowest power first.
CHIANG_COLOR_POLYNOMIAL = (5.969, -0.215, 2.532, -10.73, 5.574, 0.245)


# --- Validation helpers --------------------------------------------------------------------

WAVELENGTH = Range(
    lambda x: (x >= VISIBLE_RANGE_NM[0]) & (x <= VISIBLE_RANGE_NM[1]),
    f"in [{VISIBLE_RANGE_NM[0]:g}, {VISIBLE_RANGE_NM[1]:g}] nm",
)


def _checked(x, rng: Range, name):
    return check(x, range_rule(rng), name)


def _weak(x):
    """Sequences of Python numbers count as weakly typed, like Python scalars."""
    if isinstance(x, (list, tuple)) and all(
        isinstance(v, (int, float)) for v in np.ravel(np.asarray(x, dtype=object))
    ):
        return 1.0
    return x


def _inexact_dtype(*xs):
    """The floating dtype the inputs promote to (Python numbers and tuples of them are weak)."""
    return jnp.result_type(*(_weak(x) for x in xs), 1.0)


def _spectral_grid(wavelengths, dtype, name="wavelengths"):
    """Wavelengths (nm) as an array of ``dtype``: checked with ValueError when concrete,
    with ``eqx.error_if`` when traced."""
    if isinstance(wavelengths, jax.core.Tracer):
        return _checked(jnp.asarray(wavelengths, dtype), WAVELENGTH, name)
    return jnp.asarray(concrete_wavelengths(wavelengths, name), dtype)


# --- Pigments ------------------------------------------------------------------------------


def eumelanin_spectrum(wavelengths):
    """sigma_a of unit eumelanin concentration per unit radius at ``wavelengths`` (nm):
    MELANIN_SCALE_MM * 6.6e10 * lambda^-3.33 (Donner & Jensen 2006 power law)."""
    a, k = EUMELANIN_POWER_LAW
    wl = jnp.asarray(wavelengths)
    return (MELANIN_SCALE_MM * a) * wl ** (-k)


def pheomelanin_spectrum(wavelengths):
    """sigma_a of unit pheomelanin concentration per unit radius: MELANIN_SCALE_MM * 2.9e14 * lambda^-4.75."""
    a, k = PHEOMELANIN_POWER_LAW
    wl = jnp.asarray(wavelengths)
    return (MELANIN_SCALE_MM * a) * wl ** (-k)


def sigma_a_from_melanin(eumelanin: Scalar, pheomelanin: Scalar = 0.0, *, wavelengths=None) -> PerChannel:
    """Absorption of a fiber from its eumelanin and pheomelanin concentrations.

    Args:
      eumelanin, pheomelanin: concentrations, >= 0, broadcasting together (pbrt's scale:
        blonde ~0.3, brown ~1.3, black ~8 eumelanin; red hair mostly pheomelanin).
      wavelengths: None for RGB; otherwise (N,) wavelengths in nm within [360, 780].

    Returns:
      (..., 3) with no wavelengths: c_eu (0.419, 0.697, 1.37) + c_pheo (0.187, 0.4, 1.05),
      exactly pbrt's and Mitsuba's. (..., N) with wavelengths: c_eu sigma_eu(lambda) +
      c_pheo sigma_pheo(lambda) from the Donner & Jensen 2006 power laws, in the same units
      (per unit fiber radius, per unit concentration: ``MELANIN_SCALE_MM`` converts mm^-1).
      The dtype follows the concentrations (the wavelengths are a grid and are cast to it).
    """
    dtype = _inexact_dtype(eumelanin, pheomelanin)
    eu = _checked(jnp.asarray(eumelanin, dtype), NONNEGATIVE, "eumelanin")
    pheo = _checked(jnp.asarray(pheomelanin, dtype), NONNEGATIVE, "pheomelanin")
    if wavelengths is None:
        sig_eu = jnp.asarray(EUMELANIN_SIGMA_A, dtype)
        sig_pheo = jnp.asarray(PHEOMELANIN_SIGMA_A, dtype)
    else:
        wl = _spectral_grid(wavelengths, dtype)
        if wl.ndim != 1:
            raise ValueError(f"wavelengths must be 1-D, got shape {wl.shape}")
        sig_eu, sig_pheo = eumelanin_spectrum(wl), pheomelanin_spectrum(wl)
    return eu[..., None] * sig_eu + pheo[..., None] * sig_pheo


# --- Target colours (Chiang 2016) -----------------------------------------------------------


def chiang_color_scale(beta_n):
    """5.969 - 0.215 b + 2.532 b^2 - 10.73 b^3 + 5.574 b^4 + 0.245 b^5, b = beta_n (Horner form)."""
    total = 0.0
    for coefficient in reversed(CHIANG_COLOR_POLYNOMIAL):
        total = total * beta_n + coefficient
    return total


def _chiang_sigma_a(color, beta_n, color_name, beta_name):
    dtype = _inexact_dtype(color, beta_n)
    c = _checked(jnp.asarray(color, dtype), COLOR, color_name)
    b = check_beta(jnp.asarray(beta_n, dtype), beta_name)
    if c.ndim < 1:
        raise ValueError(f"{color_name} must have a trailing channel axis (e.g. RGB), got shape {c.shape}")
    return jnp.square(jnp.log(c) / chiang_color_scale(b)[..., None])


def sigma_a_from_color(color: Channels, beta_n: Scalar = 0.3) -> PerChannel:
    """Chiang et al. 2016's absorption for a target hair colour (pbrt ``SigmaAFromReflectance``).

    sigma_a = (ln c / P(beta_n))^2, P the polynomial of :func:`chiang_color_scale`. Chiang et al.
    fitted it to the multiply scattered colour of a volume of fibers (a rendered head of hair),
    not to one fiber: for one fiber's colour use :func:`sigma_a_from_fiber_color`.

    Args:
      color: (..., C) linear colour per channel in (0, 1] (1 gives sigma_a = 0); any C.
      beta_n: azimuthal roughness in (0, 1], broadcasting with color's leading axes.

    Returns (..., C). Differentiable everywhere on (0, 1], with derivative 0 at c = 1.
    """
    return _chiang_sigma_a(color, beta_n, "color", "beta_n")


def color_from_sigma_a(sigma_a: Channels, beta_n: Scalar = 0.3) -> PerChannel:
    """Inverse of :func:`sigma_a_from_color`: c = exp(-sqrt(sigma_a) P(beta_n)).

    The same map Blender uses for the hair albedo (``bsdf_hair_chiang_albedo``). Its derivative
    in sigma_a is unbounded at sigma_a = 0 (sqrt); it is returned as -inf there, not NaN.
    """
    dtype = _inexact_dtype(sigma_a, beta_n)
    s = jnp.asarray(sigma_a, dtype)
    s = _checked(s, NONNEGATIVE, "sigma_a")
    b = check_beta(jnp.asarray(beta_n, dtype), "beta_n")
    if s.ndim < 1:
        raise ValueError(f"sigma_a must have a trailing channel axis, got shape {s.shape}")
    return jnp.exp(-jnp.sqrt(s) * chiang_color_scale(b)[..., None])


def sigma_a_from_dye(tint: Channels, beta_n: Scalar = 0.3) -> PerChannel:
    """Added absorption of a dye of colour ``tint`` (Blender's principled-hair "Tint").

    The dye's colour goes through Chiang's mapping, sigma_dye = (ln tint / P(beta_n))^2, and is
    added to the pigments' absorption: sigma_a = sigma_melanin + sigma_dye. White (1, 1, 1)
    adds nothing. Same arguments as :func:`sigma_a_from_color`; the name states the intent.
    """
    return _chiang_sigma_a(tint, beta_n, "tint", "beta_n")


def sigma_a_from_blender(
    melanin=0.8,
    melanin_redness=1.0,
    tint=(1.0, 1.0, 1.0),
    radial_roughness=0.3,
    *,
    random_color=0.0,
    random=0.5,
):
    """Blender Cycles' principled hair BSDF, "Melanin concentration" parametrisation.

    Blender's own steps (Cycles ``svm_node_closure_bsdf``, OSL ``node_principled_hair_bsdf``):
      1. m = melanin (1 + 2 (random - 0.5) random_color)   (per-strand randomisation)
      2. m' = -ln(max(1 - m, 1e-4))                         (0..1 slider to 0..9.21)
      3. eumelanin = m' (1 - melanin_redness), pheomelanin = m' melanin_redness
      4. sigma_a = eumelanin (0.506, 0.841, 1.653) + pheomelanin (0.343, 0.733, 1.924)
                   + sigma_a_from_color(tint, radial_roughness)

    Args:
      melanin, melanin_redness: Blender's sliders, in [0, 1] (defaults 0.8 and 1.0, Blender's).
      tint: (..., 3) dye colour in (0, 1]; white adds nothing.
      radial_roughness: Blender's radial roughness = beta_n, in (0, 1] (it only enters through
        the tint's mapping here).
      random_color, random: Blender's "Random Color" amount and the strand's random number, both
        in [0, 1]; the default (no randomisation) gives factor 1.

    Returns (..., 3), per unit fiber radius (Blender's units are the same as pbrt's).
    """
    dtype = _inexact_dtype(melanin, melanin_redness, tint, radial_roughness, random_color, random)
    m = _checked(jnp.asarray(melanin, dtype), UNIT_INTERVAL, "melanin")
    r = _checked(jnp.asarray(melanin_redness, dtype), UNIT_INTERVAL, "melanin_redness")
    rc = _checked(jnp.asarray(random_color, dtype), UNIT_INTERVAL, "random_color")
    u = _checked(jnp.asarray(random, dtype), UNIT_INTERVAL, "random")
    m = m * (1.0 + 2.0 * (u - 0.5) * rc)
    quantity = -jnp.log(jnp.maximum(1.0 - m, BLENDER_MELANIN_FLOOR))
    eu = quantity * (1.0 - r)
    pheo = quantity * r
    sigma = eu[..., None] * jnp.asarray(BLENDER_EUMELANIN_SIGMA_A, dtype) + pheo[..., None] * jnp.asarray(
        BLENDER_PHEOMELANIN_SIGMA_A, dtype
    )
    tint = jnp.asarray(tint, dtype)
    if tint.ndim < 1 or tint.shape[-1] != 3:
        raise ValueError(f"tint must have a trailing RGB axis of length 3, got shape {tint.shape}")
    return sigma + _chiang_sigma_a(tint, radial_roughness, "tint", "radial_roughness")


# --- One fiber's colour ---------------------------------------------------------------------


def _absorbed_kernel(eta, sigma_a, theta, *, order: int, theta_order: int, opaque: bool = False):
    """Unvalidated absorbed fraction 1 - rho: eta (...), sigma_a (..., C), theta None or (...).

    Per ray, 1 - A_0 - sum_{p>=1} A_p = (1 - F)(1 - T) / ((1 - F) + F (1 - T)): written so it is
    exactly 0 at sigma_a = 0 and has no cancellation for light colours. ``opaque`` gives its
    limit as sigma_a -> infinity, 1 - F.
    """
    dtype = jnp.result_type(eta, sigma_a)
    batch = jnp.broadcast_shapes(
        jnp.shape(eta), sigma_a.shape[:-1], () if theta is None else jnp.shape(theta)
    )
    ones = (1,) * len(batch)
    h_np, wh_np = half_offset_rule(order)
    h = jnp.asarray(h_np, dtype).reshape((-1, 1) + ones)
    wh = jnp.asarray(wh_np, dtype)
    if theta is None:
        th_np, wt_np = inclination_rule(theta_order)
        th = jnp.asarray(th_np, dtype).reshape((1, -1) + ones)
        wt = jnp.asarray(wt_np, dtype)
    else:
        th = jnp.asarray(theta, dtype)[None, None]
        wt = jnp.ones((1,), dtype)
    pf = path_factors(h, jnp.sin(th), jnp.cos(th), eta, sigma_a, channel_axis=True)
    if opaque:
        absorbed = pf.one_minus_f * jnp.ones_like(pf.t)
    else:
        denom = pf.one_minus_f + pf.f * pf.one_minus_t
        absorbed = pf.one_minus_f * safe_div(pf.one_minus_t, denom)
    return jnp.einsum("ij...c,i,j->...c", absorbed, wh, wt)


# The drivers are jitted once per shape and configuration (the kernel itself stays a plain
# function, inlined wherever it is traced).
_absorbed = jax.jit(_absorbed_kernel, static_argnames=("order", "theta_order", "opaque"))


def _check_rule_orders(order, theta_order):
    int_option("order", order, 1)
    int_option("theta_order", theta_order, 1)


def fiber_albedo(
    params: HairParams, *, theta: Angle | None = None, order: int = 64, theta_order: int = 16
) -> PerChannel:
    """Fraction of the incident light a fiber scatters, per channel: shape (..., C).

    The far-field BCSDF integrated over the sphere of scattered directions,
    rho(theta) = int S_far(wo, wi) d wi = (1/2) int_{-1}^{1} [A_0(h) + sum_{p>=1} A_p(h)] dh,
    exact because the longitudinal lobes and azimuthal detectors are normalised: so it does
    not depend on beta_m, beta_n or the tilt. rho = 1 at sigma_a = 0 (nothing absorbed); as
    sigma_a -> infinity it falls to the mean Fresnel reflectance (about 0.10 for eta = 1.55 under uniform light).

    Args:
      params: :class:`HairParams` (eta and sigma_a are used; all fields are validated).
      theta: None for uniform illumination from all directions (the cos^2-weighted mean over
        the inclination of incidence, :func:`hairjax._quadrature.inclination_rule`); or the inclination of
        incidence in radians, [-pi/2, pi/2], broadcasting with the parameters.
      order: Gauss-Legendre nodes in gamma_i over half the fiber (64: ~1e-12 for eta 1.55).
      theta_order: nodes over theta when ``theta`` is None.
    """
    _check_rule_orders(order, theta_order)
    params = validate_params(params)
    if theta is not None:
        theta = jnp.abs(check_theta(jnp.asarray(theta)))
    return 1.0 - _absorbed(params.eta, params.sigma_a, theta, order=order, theta_order=theta_order)


def fiber_color(
    params: HairParams,
    *,
    wavelengths=None,
    theta: Angle | None = None,
    order: int = 64,
    theta_order: int = 16,
) -> RGB:
    """A fiber's colour under CIE D65: linear sRGB (..., 3) of :func:`fiber_albedo`.

    With ``wavelengths`` (nm) params.sigma_a is spectral, one channel per wavelength, and the
    albedo spectrum is converted with :func:`hairjax.spectrum_to_rgb`. Without, sigma_a must
    have 3 channels, read as linear sRGB primaries lit by D65 white (the RGB-rendering
    convention of pbrt-v3, Mitsuba's RGB variants and Blender), and the albedo is the colour.
    """
    albedo = fiber_albedo(params, theta=theta, order=order, theta_order=theta_order)
    if wavelengths is None:
        if albedo.shape[-1] != 3:
            raise ValueError(
                f"params.sigma_a has {albedo.shape[-1]} channels: pass its wavelengths (nm) to make "
                "a colour of a spectrum, or use 3 (RGB) channels"
            )
        return albedo
    return spectrum_to_rgb(albedo, wavelengths)


def _albedo_residual(sigma, args):
    """rho(sigma) - target, as (1 - target) - absorbed(sigma): exactly 0 at sigma = 0 for white."""
    absorbed_target, eta, theta, order, theta_order = args
    absorbed = _absorbed_kernel(eta, sigma[None], theta, order=order, theta_order=theta_order)
    return absorbed_target - absorbed[0]


def _solve_one_albedo(target, eta, theta, *, order, theta_order, tol, max_steps):
    """Scalar Newton for rho(sigma) = target from sigma = 0 (rho is convex and decreasing in
    sigma, so the iterates increase monotonically to the root without overshooting)."""
    import optimistix as optx  # on first use: importing it costs ~0.1 s

    solution = optx.root_find(
        _albedo_residual,
        optx.Newton(rtol=tol, atol=tol),
        jnp.zeros_like(target),
        args=(1.0 - target, eta, theta, order, theta_order),
        max_steps=max_steps,
        throw=True,
    )
    return solution.value


@functools.partial(jax.jit, static_argnames=("order", "theta_order", "tol", "max_steps"))
def _solve_albedo_batch(target, eta, theta, *, order, theta_order, tol, max_steps):
    """Independent scalar solves over flat arrays of targets, eta (and theta, or None)."""
    solve = functools.partial(
        _solve_one_albedo, order=order, theta_order=theta_order, tol=tol, max_steps=max_steps
    )
    return jax.vmap(solve, in_axes=(0, 0, None if theta is None else 0))(target, eta, theta)


def sigma_a_from_fiber_color(
    color: Channels,
    eta: Scalar = 1.55,
    *,
    theta: Angle | None = None,
    order: int = 64,
    theta_order: int = 16,
    max_steps: int = 256,
) -> PerChannel:
    """The absorption whose single-fiber colour (:func:`fiber_albedo`) is ``color``.

    The single-fiber alternative to Chiang's :func:`sigma_a_from_color`: solves, channel by
    channel, rho(sigma_a; eta) = color with optimistix's Newton method, started at
    sigma_a = 0 (on this convex, decreasing function Newton's iterates rise monotonically to
    the root). Gradients with respect to color and eta come from the implicit function theorem
    (optimistix's default adjoint) and are finite on (floor, 1], including color = 1.

    Args:
      color: (..., C) target albedo per channel (linear; RGB, or one per wavelength), in
        (0, 1]. It must exceed the albedo of a fully absorbing fiber, its Fresnel reflection
        alone (about 0.10 at eta 1.55 under uniform light, 0.075 at normal incidence: the floor no absorption can go
        below); a target at or below it raises an error naming ``color``.
      eta: refractive index, broadcasting with color's leading axes.
      theta, order, theta_order: the geometry and quadrature of :func:`fiber_albedo`.
      max_steps: Newton iterations allowed (targets near the floor need the most).

    Returns (..., C) sigma_a per unit fiber radius, in color's dtype.
    """
    _check_rule_orders(order, theta_order)
    int_option("max_steps", max_steps, 1)
    dtype = _inexact_dtype(color, eta)
    c = _checked(jnp.asarray(color, dtype), COLOR, "color")
    if c.ndim < 1:
        raise ValueError(f"color must have a trailing channel axis, got shape {c.shape}")
    eta = check_eta(jnp.asarray(eta, dtype))
    if theta is not None:
        theta = jnp.abs(check_theta(jnp.asarray(theta, dtype)))
    # Targets must lie above the floor, the albedo as sigma_a -> infinity (Fresnel alone).
    floor = 1.0 - _absorbed(
        eta, jnp.ones((1,), dtype), theta, order=order, theta_order=theta_order, opaque=True
    )
    above_floor = Range(
        lambda x: x > floor,
        "above the albedo of a fully absorbing fiber (its Fresnel reflection "
        "alone, about 0.1 at eta = 1.55 under uniform light): no sigma_a makes a single fiber darker",
    )
    c = _checked(c, above_floor, "color")
    tol = max(1e3 * float(jnp.finfo(dtype).eps), 1e-12)
    shape = c.shape
    lead = lambda x: x[..., None] if jnp.ndim(x) else x  # noqa: E731 - give it the channel axis
    eta_b = jnp.broadcast_to(lead(eta), shape).reshape(-1)
    theta_b = None if theta is None else jnp.broadcast_to(lead(theta), shape).reshape(-1)
    flat = _solve_albedo_batch(
        c.reshape(-1), eta_b, theta_b, order=order, theta_order=theta_order, tol=tol, max_steps=max_steps
    )
    return flat.reshape(shape)


def blender_melanin_quantity(melanin):
    """Blender's remap of the Melanin slider to a concentration: -ln(max(1 - m, 1e-4))."""
    m = _checked(jnp.asarray(melanin, _inexact_dtype(melanin)), UNIT_INTERVAL, "melanin")
    return -jnp.log(jnp.maximum(1.0 - m, BLENDER_MELANIN_FLOOR))
