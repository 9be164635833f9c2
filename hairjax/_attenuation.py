"""Path attenuation A_p and exit azimuth Phi(p, h) (docs/theory.md §4-§5).

A ray that enters at offset h either reflects (p = 0, R) or refracts in, reflects p - 1
times inside and refracts out (p = 1 TT, 2 TRT, ...). On a circle every internal
interaction sees the same 3D incidence angle, and by reciprocity the same unpolarised
Fresnel reflectance F, so

    A_0 = F,    A_p = (1 - F)^2 F^(p - 1) T^p,    T = exp(-sigma_a * 2 cos(gamma_t) / cos(theta_t)),

with 2 cos(gamma_t) / cos(theta_t) = 2 eta cos(gamma_t) / (eta cos theta_t) the 3D length of one
chord in units of the fiber radius (infinite only at eta = 1 along the axis, where it is
taken as 0 rather than Inf).
The paths p >= p_max sum as a geometric series in F T (closed form in
:func:`residual_kernel`).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._cross_section import Circle, check_cross_section, local_direction, over_orientations, validated
from ._custom_types import Angle, Channels, Offset, PerChannel, PerSample, Scalar
from ._ellipse import Paths
from ._ellipse import exit_azimuth as ellipse_exit_azimuth
from ._ellipse import paths as ellipse_paths
from ._fresnel import unpolarised
from ._projection import project
from ._safe import PI, div_by_nonnegative, safe_asin, safe_atan2, safe_div
from ._validate import check_eta, check_finite, check_h, check_sigma_a, check_theta, int_option


class PathFactors(NamedTuple):
    """F, 1 - F, T and 1 - T of one incident ray: everything A_p depends on."""

    f: jnp.ndarray
    one_minus_f: jnp.ndarray
    t: jnp.ndarray
    one_minus_t: jnp.ndarray


class PathGeometry(NamedTuple):
    """The per-ray part of A_p, independent of the channel: F, 1 - F and the 3D chord length."""

    f: jnp.ndarray
    one_minus_f: jnp.ndarray
    length: jnp.ndarray


def path_geometry(h, sin_theta, cos_theta, eta) -> PathGeometry:
    """Fresnel factors and chord length l = 2 cos(gamma_t) / cos(theta_t) of one ray."""
    ray = project(h, sin_theta, cos_theta, eta)
    f, one_minus_f = unpolarised(ray, cos_theta, eta)
    length = div_by_nonnegative(2.0 * eta * ray.cos_gamma_t, ray.eta_cos_theta_t)
    return PathGeometry(f, one_minus_f, length)


def absorb(geometry: PathGeometry, sigma_a, *, channel_axis: bool = False) -> PathFactors:
    """T = exp(-sigma_a l) and 1 - T; with ``channel_axis`` sigma_a's last axis is appended."""
    f, one_minus_f, length = geometry
    if channel_axis:
        f, one_minus_f, length = f[..., None], one_minus_f[..., None], length[..., None]
    x = sigma_a * length
    # The barrier keeps the powers T^p of the lobes as products of T rather than rewritten as
    # exp(-p x), one more exp per power (docs/performance.md, Performance invariants:
    # "T^p as products").
    t = jax.lax.optimization_barrier(jnp.exp(-x))
    return PathFactors(f, one_minus_f, t, -jnp.expm1(-x))


def path_factors(h, sin_theta, cos_theta, eta, sigma_a, *, channel_axis: bool = False) -> PathFactors:
    """The Fresnel and chord factors shared by every A_p.

    With ``channel_axis=False`` the channel axes must already be aligned. With
    ``channel_axis=True`` the geometry is evaluated once at its own shape and only the
    absorption is spread over sigma_a's trailing channel axis (the cheaper layout).
    """
    return absorb(path_geometry(h, sin_theta, cos_theta, eta), sigma_a, channel_axis=channel_axis)


def attenuation_from_factors(p: int, pf: PathFactors):
    """A_0 = F, A_p = (1 - F)^2 F^(p - 1) T^p (p a static int)."""
    if p == 0:
        return pf.f * jnp.ones_like(pf.t)
    return jnp.square(pf.one_minus_f) * pf.f ** (p - 1) * pf.t**p


def residual_from_factors(p_max: int, pf: PathFactors):
    """Sum of A_p over all p >= p_max in closed form (p_max >= 1).

    sum_{p >= P} (1 - F)^2 F^(p-1) T^p = (1 - F)^2 F^(P-1) T^P / (1 - F T), and with
    1 - F T = (1 - F) + F (1 - T) this is (1 - F) F^(P-1) T^P q, q = (1 - F) / ((1 - F) + F (1 - T))
    in [0, 1]. Written so, it has no 0/0 where F -> 1 and T -> 1 (grazing, sigma_a = 0):
    there q is taken as 1, its limit along sigma_a = 0.
    """
    return (
        pf.one_minus_f
        * pf.f ** (p_max - 1)
        * pf.t**p_max
        * escape_fraction(pf.f, pf.one_minus_f, pf.one_minus_t)
    )


def escape_fraction(f, one_minus_f, one_minus_t):
    """q = (1 - F) / ((1 - F) + F (1 - T)): of the light about to cross a chord, the fraction that
    leaves over all later bounces, sum_j T (F T)^j (1 - F) = T q, if each bounce repeats F and T.

    1 if the denominator is 0 (F = 1 and T = 1: nothing absorbed, so everything leaves in the end).
    """
    denom = one_minus_f + f * one_minus_t
    return jnp.where(denom > 0, safe_div(one_minus_f, denom), 1.0)


class FactorPartials(NamedTuple):
    """A lobe's attenuation and its partial derivatives in the four path factors.

    F, 1 - F, T and 1 - T are treated as independent variables (they are computed
    separately, each without cancellation); chain them with dF, d(1 - F) from the Fresnel
    terms and dT = -T dx, d(1 - T) = T dx for x = sigma_a l.
    """

    value: jnp.ndarray
    d_f: jnp.ndarray
    d_one_minus_f: jnp.ndarray
    d_t: jnp.ndarray
    d_one_minus_t: jnp.ndarray


def attenuation_partials(p: int, pf: PathFactors) -> FactorPartials:
    """A_p (as :func:`attenuation_from_factors`) and its partials; A_p = G^2 F^(p-1) T^p, G = 1 - F."""
    value = attenuation_from_factors(p, pf)
    zero = jnp.zeros_like(value)
    if p == 0:
        return FactorPartials(value, jnp.ones_like(value), zero, zero, zero)
    f, g, t = pf.f, pf.one_minus_f, pf.t
    d_f = (p - 1) * jnp.square(g) * f ** (p - 2) * t**p if p >= 2 else zero
    return FactorPartials(
        value, d_f, 2.0 * g * f ** (p - 1) * t**p, p * jnp.square(g) * f ** (p - 1) * t ** (p - 1), zero
    )


def residual_partials(p_max: int, pf: PathFactors) -> FactorPartials:
    """The residual lobe (as :func:`residual_from_factors`) and its partials.

    R = G F^(P-1) T^P q, q = G / D, D = G + F (1 - T) (q = 1 where D = 0, as in the value), so
    dq/dF = -q (1 - T) / D, dq/dG = (1 - q) / D, dq/d(1 - T) = -q F / D (all 0 where D = 0,
    the derivative of the value's ``where``).
    """
    f, g, t, u = pf
    denom = g + f * u
    positive = denom > 0
    inv_d = jnp.where(positive, 1.0 / jnp.where(positive, denom, 1.0), 0.0)
    q = jnp.where(positive, g * inv_d, 1.0)
    value = residual_from_factors(p_max, pf)
    base = f ** (p_max - 1) * t**p_max  # R = G base q
    d_f = -g * base * q * u * inv_d
    if p_max >= 2:
        d_f = d_f + (p_max - 1) * g * f ** (p_max - 2) * t**p_max * q
    # d/dG (G q) = q + G (1 - q) / D = q (2 - q) where D > 0 (G / D = q), and 1 where D = 0.
    return FactorPartials(
        value,
        d_f,
        base * q * (2.0 - q),
        p_max * g * f ** (p_max - 1) * t ** (p_max - 1) * q,
        -g * f * base * q * inv_d,
    )


def attenuation_kernel(p: int, h, sin_theta, cos_theta, eta, sigma_a):
    """A_p for a static path index p (unvalidated; channel axes already aligned)."""
    return attenuation_from_factors(p, path_factors(h, sin_theta, cos_theta, eta, sigma_a))


def residual_kernel(p_max: int, h, sin_theta, cos_theta, eta, sigma_a):
    """Sum of A_p over p >= p_max (unvalidated; channel axes already aligned)."""
    return residual_from_factors(p_max, path_factors(h, sin_theta, cos_theta, eta, sigma_a))


def refraction_angle(h, sin_theta, cos_theta, eta):
    """gamma_t, the projected refraction angle of the ray at offset h (Snell with eta')."""
    ray = project(h, sin_theta, cos_theta, eta)
    return safe_atan2(ray.sin_gamma_t, ray.cos_gamma_t)


def exit_azimuth_from_angles(p, gamma_i, gamma_t):
    """Phi(p, h) = 2 p gamma_t - 2 gamma_i + p pi (unwrapped); p a Python int or a traced one."""
    return 2.0 * p * gamma_t - 2.0 * gamma_i + p * PI


def exit_azimuth_kernel(p: int, h, sin_theta, cos_theta, eta):
    """Phi(p, h) = 2 p gamma_t - 2 gamma_i + p pi (unwrapped), gamma_i = asin h."""
    return exit_azimuth_from_angles(p, safe_asin(h), refraction_angle(h, sin_theta, cos_theta, eta))


def align_channels(sigma_a, *geometry):
    """Give geometry arrays a trailing axis when sigma_a has a channel axis.

    sigma_a is either a scalar (one grey channel, no channel axis) or has a trailing
    channel axis (RGB, or any number of wavelengths); results then end in that axis.
    """
    sigma_a = jnp.asarray(sigma_a)
    if sigma_a.ndim == 0:
        return (sigma_a, *geometry)
    return (sigma_a, *(jnp.asarray(g)[..., None] for g in geometry))


def traced_attenuations(paths: Paths, sigma_a, *, channel_axis: bool = False):
    """[A_p for p < p_max] and the residual A_{>= p_max} of a traced section (:mod:`hairjax._ellipse`).

    A_p = weight_p exp(-sigma_a L_p). The residual is the power still inside after the last
    explicit path, times T q for the next chord and interface (:func:`escape_fraction`): exact
    at sigma_a = 0 (everything inside leaves) and for the circle (every bounce repeats F and T),
    and otherwise the approximation that later bounces repeat the next one
    (docs/cross_sections.md §3). With ``channel_axis`` sigma_a's last axis is appended.
    """
    ex = (lambda x: jnp.asarray(x)[..., None]) if channel_axis else jnp.asarray  # noqa: E731
    lobes = [ex(paths.weight[0]) * jnp.ones_like(sigma_a)]
    lobes += [ex(w) * jnp.exp(-sigma_a * ex(length)) for w, length in zip(paths.weight[1:], paths.length[1:])]
    x = sigma_a * ex(paths.next_length)
    q = escape_fraction(ex(paths.next_f), ex(paths.next_one_minus_f), -jnp.expm1(-x))
    residual = ex(paths.inside) * jnp.exp(-sigma_a * ex(paths.inside_length) - x) * q
    return lobes, residual


def _validated(h, theta, eta, sigma_a):
    h, theta, eta = check_h(h), check_theta(theta), check_eta(eta)
    sigma_a = check_sigma_a(sigma_a)
    sigma_a, h, theta, eta = align_channels(sigma_a, h, theta, eta)
    return h, jnp.sin(theta), jnp.cos(theta), eta, sigma_a


def _traced(p_max, h, theta, eta, sigma_a, cross_section, phi):
    """The ellipse's A_p, p < p_max, and residual (random orientation averaged), channels last."""
    section = validated(cross_section)
    h, theta, eta = check_h(h), check_theta(theta), check_eta(eta)
    sigma_a, phi = check_sigma_a(sigma_a), check_finite(phi, "phi")
    shape = jnp.broadcast_shapes(
        h.shape, theta.shape, eta.shape, phi.shape, jnp.shape(section.a), jnp.shape(section.b)
    )
    phi = jnp.broadcast_to(phi, shape)
    cos_theta = jnp.cos(theta)

    def evaluate(w, e):
        traced = ellipse_paths(p_max, h, w, e.a, e.b, cos_theta, eta)
        return traced_attenuations(traced, sigma_a, channel_axis=sigma_a.ndim > 0)

    return over_orientations(section, jnp.cos(phi), jnp.sin(phi), evaluate)


def attenuation(
    p: int,
    h: Offset,
    theta: Angle,
    eta: Scalar,
    sigma_a: Channels,
    *,
    cross_section=Circle(),
    phi: Angle = 0.0,
) -> PerChannel:
    """Attenuation A_p of path p at offset h (docs/theory.md §4; docs/cross_sections.md §3).

    Args:
      p: path index, a Python int >= 0: 0 = R, 1 = TT, 2 = TRT, ...
      h: offset in [-1, 1], normalised by the half-width of the section's shadow (for the
        circle h = sin(gamma_i)).
      theta: inclination of the incident ray to the normal plane, radians, in [-pi/2, pi/2].
      eta: refractive index, >= 1.
      sigma_a: absorption coefficient per unit length (the fiber radius, or the unit of the
        ellipse's semi-axes), >= 0; a scalar or with a trailing channel axis, which the
        result then ends in.
      cross_section: :class:`hairjax.Circle` (default) or :class:`hairjax.Ellipse`.
      phi: azimuth of the incident direction ``wo`` in the fiber frame, radians (only a
        non-circular section depends on it).

    Returns A_0 = F, and for p >= 1 the transmittance of the entry, the reflectances of the
    p - 1 internal reflections and the transmittance of the exit, with absorption along the
    true 3D path. On the circle A_p = (1 - F)^2 F^(p-1) T^p.
    """
    int_option("p", p, 0)
    if isinstance(check_cross_section(cross_section), Circle):
        return attenuation_kernel(p, *_validated(h, theta, eta, sigma_a))
    lobes, _ = _traced(p + 1, h, theta, eta, sigma_a, cross_section, phi)
    return lobes[p]


def attenuation_residual(
    p_max: int,
    h: Offset,
    theta: Angle,
    eta: Scalar,
    sigma_a: Channels,
    *,
    cross_section=Circle(),
    phi: Angle = 0.0,
) -> PerChannel:
    """The sum of A_p over all p >= p_max; arguments as :func:`attenuation`.

    p_max is a Python int >= 1. On the circle it is the geometric series in F T in closed form;
    on an ellipse, the power inside after path p_max - 1 times the escape fraction of the next
    bounce (:func:`traced_attenuations`). At sigma_a = 0, sum_{p < p_max} A_p plus this is
    exactly 1, for every section.
    """
    int_option("p_max", p_max, 1)
    if isinstance(check_cross_section(cross_section), Circle):
        return residual_kernel(p_max, *_validated(h, theta, eta, sigma_a))
    return _traced(p_max, h, theta, eta, sigma_a, cross_section, phi)[1]


def exit_azimuth(
    p: int, h: Offset, theta: Angle, eta: Scalar, *, cross_section=Circle(), phi: Angle = 0.0
) -> PerSample:
    """Exit azimuth Phi(p, h), radians, not wrapped (docs/theory.md §5).

    The azimuth of the exit direction minus that of the incident direction ``wo`` (both
    pointing away from the fiber), in the frame of ``docs/conventions.md``: on the circle
    2 p gamma_t - 2 gamma_i + p pi; on an ellipse the sum of the signed turns of the ray at
    its interfaces, which reduces to that. Arguments as :func:`attenuation`; the random
    orientation (``Ellipse(..., rotation=None)``) has no single exit azimuth.
    """
    int_option("p", p, 0)
    if isinstance(check_cross_section(cross_section), Circle):
        h, theta, eta = check_h(h), check_theta(theta), check_eta(eta)
        return exit_azimuth_kernel(p, h, jnp.sin(theta), jnp.cos(theta), eta)
    if cross_section.random_orientation:
        raise ValueError(
            "exit_azimuth needs a fixed rotation: cross_section.rotation is None (random orientation)"
        )
    section = validated(cross_section)
    h, theta, eta, phi = check_h(h), check_theta(theta), check_eta(eta), check_finite(phi, "phi")
    w = local_direction(jnp.cos(phi), jnp.sin(phi), section.rotation)
    return ellipse_exit_azimuth(p, h, w, section.a, section.b, jnp.cos(theta), eta)
