"""Importance sampling of the near-field BCSDF for path tracers (pbrt-v4 ``HairBxDF``).

Given ``wo`` and the offset ``h``, :func:`sample` draws ``wi`` in three steps from four
uniforms u = (u_0, u_1, u_2, u_3) (Chiang et al. 2016, section 4.3; pbrt-v4 ``Sample_f``):

1. Lobe p in {0, ..., p_max} (p_max = the residual lobe) with probability
   a_p = y(A_p) / sum_q y(A_q) (pbrt's ``ApPDF``), y the luminance of the attenuation.
2. theta_i from M_p (u_1, u_2): a direction at angle arccos(c) from the specular direction
   of the (tilted) theta_o^(p), c = 1 + v_p log(u_1 + (1 - u_1) e^{-2/v_p}), at azimuth 2 pi u_2
   around it, i.e. a von Mises-Fisher direction of concentration 1/v_p; the inclination of
   such a direction is distributed exactly as d'Eon's lobe M_p (d'Eon et al. 2013,
   "Importance sampling for physically-based hair fiber models").
3. phi_i = phi_o + Phi(p, h) + x, x from the trimmed logistic of scale s (u_3), or
   phi_i = phi_o + 2 pi u_3 for the residual lobe (its N is 1 / (2 pi)).

Every lobe M_p N_p of the bracket integrates to 1 over the sphere (dw = cos theta d theta d phi),
so the density of wi with respect to solid angle is the mixture

    pdf(wi) = sum_p a_p M_p(theta_i; theta_o^(p)) N_p(phi),    with exact-Bessel M_p.

Because y is linear, sum_p a_p M_p N_p = y(S_exact) / sum_p y(A_p), S_exact the bracket of
:func:`hairjax.bcsdf` with the exact lobe: that is how it is computed here, sharing every
kernel with the BCSDF. The density does not depend on the model's ``longitudinal`` lobe
(the sampler always realises the exact one); ``longitudinal`` selects the M_p of the BCSDF
in ``weight = bcsdf / pdf``. With the exact lobe and sigma_a = 0 every weight is 1.

Luminance: y = 0.212671 r + 0.715160 g + 0.072169 b for three channels (pbrt's RGB ``y()``);
for any other channel count (one grey channel, spectral samples) the channel mean.
"""

import jax.numpy as jnp

from ._attenuation import (
    attenuation_from_factors,
    exit_azimuth_kernel,
    path_factors,
    residual_from_factors,
    traced_attenuations,
)
from ._azimuthal import azimuthal_scale, detector_around_exit, sample_trimmed_logistic
from ._bcsdf import attenuated_azimuthal_terms, check_model_options, lobe_sum, over_section, sample_shape
from ._cross_section import Circle, check_cross_section, local_direction, orientations, validated
from ._custom_types import Direction, Offset, PerChannel, PerSample, Uniforms, UnitVector
from ._directions import azimuth_direction, direction_angles
from ._ellipse import Vec
from ._ellipse import paths as ellipse_paths
from ._longitudinal import (
    cos_from_sin,
    lobe_variance_factor,
    longitudinal_terms,
    longitudinal_variance,
    sample_cos_theta,
    tilted,
)
from ._params import HairParams, validate_params
from ._safe import TWO_PI, safe_atan2, safe_div, safe_sqrt
from ._validate import check_direction, check_h, check_unit_interval

LUMINANCE_RGB = (0.212671, 0.715160, 0.072169)  # pbrt's RGBSpectrum::y() (sRGB primaries, D65)


def luminance(x):
    """y of a (..., C) spectrum: pbrt's RGB luminance weights for C = 3, else the channel mean."""
    if x.shape[-1] == 3:
        return LUMINANCE_RGB[0] * x[..., 0] + LUMINANCE_RGB[1] * x[..., 1] + LUMINANCE_RGB[2] * x[..., 2]
    return jnp.mean(x, axis=-1)


def attenuation_luminance(params: HairParams, sin_theta_o, cos_theta_o, h, *, p_max):
    """[y(A_0), ..., y(A_{p_max - 1}), y(A_residual)]: the unnormalised lobe probabilities."""
    pf = path_factors(h, sin_theta_o, cos_theta_o, params.eta, params.sigma_a, channel_axis=True)
    lobes = [attenuation_from_factors(p, pf) for p in range(p_max)]
    lobes.append(residual_from_factors(p_max, pf))
    return [luminance(a) for a in lobes]


def lobe_probabilities(params: HairParams, sin_theta_o, cos_theta_o, h, *, p_max):
    """a_p = y(A_p) / sum_q y(A_q), p = 0..p_max (pbrt's ``ComputeApPdf``); all 0 if every A_p is."""
    return normalised(attenuation_luminance(params, sin_theta_o, cos_theta_o, h, p_max=p_max))


def normalised(y):
    """[y_p / sum_q y_q] (all 0 if every y_p is)."""
    total = sum(y[1:], y[0])
    return [safe_div(y_p, total) for y_p in y]


def traced_lobes(params: HairParams, cos_theta_o, h, w, section, *, p_max):
    """([A_0, ..., A_{p_max - 1}, A_residual], [Phi(0), ..., Phi(p_max - 1)]) of an elliptical
    section from its exact 2D trace; Phi wrapped (the detector and the sampler need no more)."""
    paths = ellipse_paths(p_max, h, w, section.a, section.b, cos_theta_o, params.eta)
    lobes, residual = traced_attenuations(paths, params.sigma_a, channel_axis=True)
    return lobes + [residual], [safe_atan2(x.z, x.y) for x in paths.exit]


def choose_lobe(u, probabilities):
    """The lobe index p for the uniform u: the first p with u < a_0 + ... + a_p, else p_max.

    The same choice as pbrt's walk ``if (u < apPdf[p]) break; u -= apPdf[p];``, written as a
    count of the cumulative sums u has passed so that no Python branch depends on the data.
    """
    index = jnp.zeros(jnp.shape(u), jnp.int32)
    cumulative = 0.0
    for a_p in probabilities[:-1]:
        cumulative = cumulative + a_p
        index = index + (u >= cumulative).astype(jnp.int32)
    return index


def _pick(index, options):
    """options[index] elementwise (a static list); every option is finite, so the
    unselected ones cannot leak NaN into gradients."""
    out = options[-1]
    for k in range(len(options) - 2, -1, -1):
        out = jnp.where(index == k, options[k], out)
    return out


def sample_lobe(
    params: HairParams,
    sin_theta_o,
    cos_theta_o,
    h,
    p,
    u_cone,
    u_cone_phi,
    u_azimuth,
    *,
    p_max,
    exit_azimuths=None,
):
    """Draw (sin theta_i, cos theta_i, dphi = phi_i - phi_o) from lobe ``p`` (an int array).

    The lobe's parameters (v_p, the tilted theta_o^(p), Phi(p, h)) are selected first and the
    sample is drawn once. dphi is not wrapped. ``exit_azimuths``: [Phi(p)] of a traced section
    (:func:`traced_lobes`); the circle's by default.
    """
    v0 = longitudinal_variance(params.beta_m)
    tilt = [tilted(k, sin_theta_o, cos_theta_o, params.alpha) for k in range(p_max)]
    tilt.append((sin_theta_o, cos_theta_o))  # the residual lobe is not tilted (pbrt)
    v = v0 * _pick(p, [lobe_variance_factor(k) for k in range(p_max + 1)])
    sin_op = _pick(p, [t[0] for t in tilt])
    cos_op = _pick(p, [t[1] for t in tilt])

    # Sample M_p: a vMF direction of concentration 1/v around the specular direction
    # (-theta_o^(p)): sin theta_i = -c sin theta_op + sqrt(1 - c^2) cos(2 pi u) cos theta_op.
    c = sample_cos_theta(v, u_cone)
    sin_c = safe_sqrt(1.0 - c * c)
    sin_i = jnp.clip(-c * sin_op + sin_c * jnp.cos(TWO_PI * u_cone_phi) * cos_op, -1.0, 1.0)
    cos_i = cos_from_sin(sin_i)

    # Sample N_p: the trimmed logistic around Phi(p, h), uniform for the residual lobe.
    # The kernel's inverse CDF -s log(1 / y - 1), y = u k + e^{-pi/s} / (1 + e^{-pi/s}), is
    # -inf at u = 0 once e^{-pi/s} underflows (small beta_n), and for y below ~1e-154
    # (float64) its derivative 1 / y^2 overflows, which makes d/ds NaN. So u is kept in
    # [eps, 1 - eps]: a shift of at most one ulp of 1 in u (probability <= eps, far below
    # the 1e-5 clamp of the M_p sample).
    eps = jnp.finfo(jnp.result_type(u_azimuth, 1.0)).eps
    x = sample_trimmed_logistic(jnp.clip(u_azimuth, eps, 1.0 - eps), azimuthal_scale(params.beta_n))
    if exit_azimuths is None:
        exit_azimuths = [
            exit_azimuth_kernel(k, h, sin_theta_o, cos_theta_o, params.eta) for k in range(p_max)
        ]
    phi_p = _pick(p, list(exit_azimuths) + [0.0])
    dphi = jnp.where(p == p_max, TWO_PI * u_azimuth, phi_p + x)
    return sin_i, cos_i, dphi


def direction_from_angles(sin_theta, cos_theta, phi):
    """(sin theta, cos theta cos phi, cos theta sin phi): pbrt's frame, x along the fiber."""
    sin_theta, cos_theta, phi = jnp.broadcast_arrays(sin_theta, cos_theta, phi)
    return jnp.stack([sin_theta, cos_theta * jnp.cos(phi), cos_theta * jnp.sin(phi)], axis=-1)


def mixture_terms(
    params: HairParams, sin_o, cos_o, sin_i, cos_i, phi, h, *, p_max, longitudinal, pdf_longitudinal="exact"
):
    """(pdf, S): the mixture density sum_p a_p M_p N_p and the bracket S of the model.

    The density is y(S') / sum_p y(A_p), S' the bracket with the lobe ``pdf_longitudinal``:
    "exact" gives the density of :func:`sample`; "pbrt" gives pbrt's ``Pdf`` (its M_p
    approximation, which its sampler does not realise exactly). ``longitudinal`` is the
    model's lobe in S. Both share the azimuthal terms A_p N_p.
    """
    an = attenuated_azimuthal_terms(
        params.eta, params.sigma_a, params.beta_n, sin_o, cos_o, phi, h, p_max=p_max, detector="logistic"
    )
    y = attenuation_luminance(params, sin_o, cos_o, h, p_max=p_max)
    return mixture_from(
        params,
        an,
        y,
        sin_o,
        cos_o,
        sin_i,
        cos_i,
        p_max=p_max,
        longitudinal=longitudinal,
        pdf_longitudinal=pdf_longitudinal,
    )


def traced_mixture(params: HairParams, lobes, sin_o, cos_o, sin_i, cos_i, phi, *, p_max, longitudinal):
    """(pdf, S) of :func:`mixture_terms` for a traced section's ``lobes`` (:func:`traced_lobes`)."""
    attenuations, exit_azimuths = lobes
    s = azimuthal_scale(params.beta_n)
    an = [a * detector_around_exit(phi, q, s)[..., None] for a, q in zip(attenuations, exit_azimuths)]
    an.append(attenuations[-1] * (1.0 / TWO_PI))
    y = [luminance(a) for a in attenuations]
    return mixture_from(params, an, y, sin_o, cos_o, sin_i, cos_i, p_max=p_max, longitudinal=longitudinal)


def mixture_from(
    params: HairParams, an, y, sin_o, cos_o, sin_i, cos_i, *, p_max, longitudinal, pdf_longitudinal="exact"
):
    """(pdf, S) from the azimuthal terms [A_p N_p] ``an`` and the lobes' luminances ``y``."""

    def bracket(kind):
        m = longitudinal_terms(
            params.beta_m, params.alpha, sin_o, cos_o, sin_i, cos_i, p_max=p_max, longitudinal=kind
        )
        return lobe_sum(m, an, True)

    s_pdf = bracket(pdf_longitudinal)
    density = safe_div(luminance(s_pdf), sum(y[1:], y[0]))
    return density, (s_pdf if longitudinal == pdf_longitudinal else bracket(longitudinal))


def _traced_mixture_over(params, section, wo, sin_o, cos_o, sin_i, cos_i, phi, h, *, p_max, longitudinal):
    """(pdf, S) of a traced section, averaged over the orientations of a random one (the mixture
    over orientations weighted by width, which :func:`_chosen_orientation` samples)."""

    def evaluate(w, e):
        lobes = traced_lobes(params, cos_o, h, w, e, p_max=p_max)
        return traced_mixture(
            params, lobes, sin_o, cos_o, sin_i, cos_i, phi, p_max=p_max, longitudinal=longitudinal
        )

    return over_section(section, params, wo, (sin_o, sin_i, h), evaluate)


def pdf(
    params: HairParams,
    wo: Direction,
    wi: Direction,
    h: Offset,
    *,
    p_max: int = 3,
    longitudinal: str = "exact",
    cross_section=Circle(),
) -> PerSample:
    """Density of the directions :func:`sample` draws, per unit solid angle of wi, shape (...).

    pdf(wi) = sum_p a_p M_p(theta_i; theta_o^(p)) N_p(phi) with d'Eon's exact M_p (module doc).
    It integrates to 1 over the sphere of wi for any parameters. ``longitudinal`` is accepted
    so that ``pdf`` and ``sample`` take the same options; the density does not depend on it
    (the sampler realises the exact lobe whatever model the weight is computed for).

    Args:
      params: :class:`HairParams`.
      wo: (..., 3) unit direction the model treats as incident (pbrt's wo).
      wi: (..., 3) unit sampled direction.
      h: offset in [-1, 1], broadcasting with the directions.
      p_max, longitudinal, cross_section: as :func:`hairjax.bcsdf`. For an elliptical section
        the lobes' probabilities and centres come from its exact trace; for the random
        orientation the density is the width-weighted mixture over the orientations.
    """
    check_model_options(p_max, longitudinal, "logistic")
    traced = not isinstance(check_cross_section(cross_section), Circle)
    params = validate_params(params)
    wo, wi, h = check_direction(wo, "wo"), check_direction(wi, "wi"), check_h(h)
    sin_o, cos_o, phi_o = direction_angles(wo)
    sin_i, cos_i, phi_i = direction_angles(wi)
    if traced:
        density, _ = _traced_mixture_over(
            params,
            validated(cross_section),
            wo,
            sin_o,
            cos_o,
            sin_i,
            cos_i,
            phi_i - phi_o,
            h,
            p_max=p_max,
            longitudinal="exact",
        )
        return density
    density, _ = mixture_terms(
        params, sin_o, cos_o, sin_i, cos_i, phi_i - phi_o, h, p_max=p_max, longitudinal="exact"
    )
    return density


def _chosen_orientation(section, params, wo, shape, u0):
    """(w, u0'): the incident direction in the axes of the section, and u0 for the lobe choice.

    For the random orientation the node k is chosen with probability w_k (its intercepted
    width) by the first uniform, which is then rescaled to [0, 1) within its interval.
    """
    cos_phi, sin_phi = (jnp.broadcast_to(x, shape) for x in azimuth_direction(wo))
    if not section.random_orientation:
        return local_direction(cos_phi, sin_phi, section.rotation), u0
    w, _, weight = orientations(section, cos_phi, sin_phi)
    weight = jnp.broadcast_to(weight, w.y.shape)
    upper = jnp.cumsum(weight, axis=0)
    k = jnp.minimum(jnp.sum(u0 >= upper[:-1], axis=0), weight.shape[0] - 1)
    pick = lambda x: jnp.take_along_axis(x, k[None], axis=0)[0]  # noqa: E731
    width, lower = pick(weight), pick(upper) - pick(weight)
    u0 = jnp.clip(safe_div(u0 - lower, width), 0.0, 1.0 - jnp.finfo(jnp.result_type(u0, 1.0)).eps)
    return Vec(pick(w.y), pick(w.z)), u0


def sample(
    params: HairParams,
    wo: Direction,
    h: Offset,
    u: Uniforms,
    *,
    p_max: int = 3,
    longitudinal: str = "exact",
    cross_section=Circle(),
) -> tuple[UnitVector, PerSample, PerChannel]:
    """Importance-sample wi for the near-field BCSDF (pbrt-v4 ``HairBxDF::Sample_f``).

    Args:
      params: :class:`HairParams` (sigma_a's channel axis sets C).
      wo: (..., 3) unit direction the model treats as incident (pbrt's wo).
      h: offset in [-1, 1], broadcasting with the directions.
      u: (..., 4) uniforms in [0, 1): u[..., 0] picks the lobe (and, for the random
        orientation, first the orientation), u[..., 1] and u[..., 2] sample M_p, u[..., 3]
        samples N_p.
      p_max: as :func:`hairjax.bcsdf`.
      longitudinal: the M_p of the BCSDF in the weight ("exact", "pbrt", "mitsuba",
        "gaussian"); the directions and their pdf are those of the exact lobe.
      cross_section: as :func:`hairjax.bcsdf`; an elliptical section's lobes are chosen by
        its traced A_p and centred on its traced exit azimuths.

    Returns:
      (wi, pdf, weight): wi (..., 3); pdf (...), per unit solid angle, equal to
      :func:`pdf` (wo, wi, h); weight (..., C) = bcsdf(wo, wi, h) / pdf, the Monte Carlo
      weight of the sample (the BCSDF is already cosine-weighted). A sample whose pdf
      underflows to 0 (the far tail of a very narrow lobe) has weight 0.
    """
    check_model_options(p_max, longitudinal, "logistic")
    traced = not isinstance(check_cross_section(cross_section), Circle)
    u = jnp.asarray(u)
    if u.ndim < 1 or u.shape[-1] != 4:
        raise ValueError(f"u must have a trailing axis of length 4, got shape {u.shape}")
    params = validate_params(params)
    wo, h, u = check_direction(wo, "wo"), check_h(h), check_unit_interval(u, "u")
    sin_o, cos_o, phi_o = direction_angles(wo)

    if traced:
        section = validated(cross_section)
        shape = sample_shape(params, sin_o, h, u[..., 0], section.a, section.b)
        w, u0 = _chosen_orientation(section, params, wo, shape, u[..., 0])
        attenuations, exit_azimuths = traced_lobes(params, cos_o, h, w, section, p_max=p_max)
        p = choose_lobe(u0, normalised([luminance(a) for a in attenuations]))
        sin_i, cos_i, dphi = sample_lobe(
            params,
            sin_o,
            cos_o,
            h,
            p,
            u[..., 1],
            u[..., 2],
            u[..., 3],
            p_max=p_max,
            exit_azimuths=exit_azimuths,
        )
    else:
        probabilities = lobe_probabilities(params, sin_o, cos_o, h, p_max=p_max)
        p = choose_lobe(u[..., 0], probabilities)
        sin_i, cos_i, dphi = sample_lobe(
            params, sin_o, cos_o, h, p, u[..., 1], u[..., 2], u[..., 3], p_max=p_max
        )
    wi = direction_from_angles(sin_i, cos_i, phi_o + dphi)

    # Evaluate from wi itself, exactly as `pdf` does, so that the two agree to rounding.
    sin_i, cos_i, phi_i = direction_angles(wi)
    if traced:
        density, s_model = _traced_mixture_over(
            params,
            section,
            wo,
            sin_o,
            cos_o,
            sin_i,
            cos_i,
            phi_i - phi_o,
            h,
            p_max=p_max,
            longitudinal=longitudinal,
        )
    else:
        density, s_model = mixture_terms(
            params, sin_o, cos_o, sin_i, cos_i, phi_i - phi_o, h, p_max=p_max, longitudinal=longitudinal
        )
    weight = safe_div(s_model, density[..., None])
    return wi, density, weight
