"""Compatibility with the hair BSDFs of pbrt-v3 and Mitsuba 3 (docs/models.md).

Each function reproduces one peer's conventions on top of hairjax's own kernels, so that
numbers can be compared with the peer's output and scenes moved between them:

- :func:`pbrt_f`, :func:`pbrt_pdf`, :func:`pbrt_sample_f`: pbrt-v3's ``HairBSDF`` in pbrt's
  local frame (x along the fiber, z the shading normal); ``wo`` is the direction the model
  treats as incident. With ``bessel="pbrt"`` they use pbrt's I0 approximation and match its
  own value table (``data/pbrt-v3-hair-values.csv``, eta = 1.55, alpha = 0) to ~1e-5.
- :func:`mitsuba_eval`: Mitsuba 3's ``hair`` plugin ``eval`` in Mitsuba's frame (y along the
  fiber, z the normal), with h derived from the viewer direction as Mitsuba does.

Parameters always come as :class:`hairjax.HairParams`, tilt in radians (pbrt and Mitsuba
take degrees: ``HairParams.from_degrees``). pbrt-v3 has p_max = 3. Unlike Mitsuba, which
sets NaN and Inf results to 0, the math here is finite where the model is.

Scale tilt: hairjax, pbrt-v4, Mitsuba 3 and pbrt-v3 as published with the book rotate
theta_o (by -2 alpha, +alpha, +4 alpha). pbrt-v3's later master (mmp/pbrt-v3 3f33e1b)
rotates theta_i instead, which moves the lobes the other way; its values differ for
alpha != 0 and are not reproduced here.
"""

import jax.numpy as jnp

from ._azimuthal import Azimuth
from ._bcsdf import near_field
from ._compile import eager_compiled
from ._directions import relative_azimuth
from ._longitudinal import cos_from_sin
from ._params import HairParams, params_rules, validate_params
from ._safe import safe_atan2, safe_div, safe_sqrt
from ._sampling import (
    choose_lobe,
    direction_from_angles,
    lobe_probabilities,
    mixture_terms,
    sample_lobe,
)
from ._validate import (
    check_direction,
    check_h,
    check_unit_interval,
    checked,
    choice_option,
    direction_rule,
    h_rule,
)

PBRT_P_MAX = 3
PBRT_BESSEL = ("exact", "pbrt")
MITSUBA_BESSEL = ("exact", "mitsuba")


def _check_bessel(bessel, allowed):
    choice_option("bessel", bessel, allowed)


def _divide_by_abs_cos(bracket, w):
    """bracket / |w.z| where |w.z| > 0, else the bracket itself (pbrt's ``f``)."""
    abs_cos = jnp.abs(w[..., 2])[..., None]
    positive = abs_cos > 0
    return jnp.where(positive, bracket / jnp.where(positive, abs_cos, 1.0), bracket)


def peer_inclination(w):
    """sin(theta), cos(theta) as pbrt and Mitsuba compute them (pbrt's frame, x along the fiber):
    sin = w.x clipped to [-1, 1], cos = SafeSqrt(1 - sin^2), as in pbrt-v3's f, Pdf and Sample_f
    and Mitsuba's eval, so that directions that are not unit to the last bit (the table's
    9-digit values) give the peers' numbers; :func:`hairjax.bcsdf` may compute cos(theta)
    otherwise."""
    sin_theta = jnp.clip(w[..., 0], -1.0, 1.0)
    return sin_theta, cos_from_sin(sin_theta)


def peer_angles(w):
    """sin(theta), cos(theta) (:func:`peer_inclination`) and phi = atan2(w.z, w.y), as pbrt and
    Mitsuba compute them (pbrt's frame, x along the fiber)."""
    return (*peer_inclination(w), safe_atan2(w[..., 2], w[..., 1]))


def _bracket(params, sin_o, cos_o, sin_i, cos_i, phi, h, *, bessel):
    """The cosine-weighted bracket of :func:`hairjax.bcsdf` (p_max = 3) from angles: the same
    near-field kernel (:func:`hairjax._bcsdf.near_field`), in the peers' angles."""
    return near_field(params, sin_o, cos_o, sin_i, cos_i, phi, h, PBRT_P_MAX, bessel, "logistic", True)


def _input_rules(params, h=None, **directions):
    """The rules of every input (applied once, to the result: :func:`hairjax._validate.checked`)."""
    rules = params_rules(params) + [direction_rule(w, name) for name, w in directions.items()]
    return rules + ([] if h is None else [h_rule(h)])


def _pbrt_angles(params, wo, wi, h):
    """The rules of every input, and the angles as pbrt computes them: sin and cos theta by
    :func:`peer_inclination`, and e^{i (phi_i - phi_o)} from the directions' (y, z) components
    (:func:`hairjax._directions.relative_azimuth`), which is cos and sin of pbrt's
    atan2(wi.z, wi.y) - atan2(wo.z, wo.y) without taking an angle."""
    wo, wi, h = jnp.asarray(wo), jnp.asarray(wi), jnp.asarray(h)
    rules = _input_rules(params, h, wo=wo, wi=wi)
    sin_o, cos_o = peer_inclination(wo)
    sin_i, cos_i = peer_inclination(wi)
    return rules, wi, h, sin_o, cos_o, sin_i, cos_i, relative_azimuth(wo, wi)


@eager_compiled
def pbrt_f(params: HairParams, wo, wi, h, *, bessel: str = "exact"):
    """pbrt-v3's ``HairBSDF::f(wo, wi)``, shape (..., C).

    The bracket of :func:`hairjax.bcsdf` (three explicit lobes and the residual, scale tilt
    on theta_o) divided by |wi.z| where that is > 0, as pbrt does (its integrator multiplies
    the cosine back), with the angles computed as pbrt does (:func:`peer_inclination`).

    Args:
      params: :class:`HairParams`.
      wo, wi: (..., 3) unit directions in pbrt's local frame (x along the fiber).
      h: offset in [-1, 1].
      bessel: "exact" (d'Eon's lobe with the exact I0) or "pbrt" (pbrt's 10-term series and
        asymptotic log I0, to reproduce pbrt's numbers).
    """
    _check_bessel(bessel, PBRT_BESSEL)
    rules, wi, h, sin_o, cos_o, sin_i, cos_i, phi = _pbrt_angles(params, wo, wi, h)
    bracket = _bracket(params, sin_o, cos_o, sin_i, cos_i, phi, h, bessel=bessel)
    return checked(_divide_by_abs_cos(bracket, wi), rules)


@eager_compiled
def pbrt_pdf(params: HairParams, wo, wi, h, *, bessel: str = "exact"):
    """pbrt-v3's ``HairBSDF::Pdf(wo, wi)``, shape (...).

    sum_p apPdf_p M_p N_p with apPdf_p = y(A_p) / sum_q y(A_q) (``ComputeApPdf``), no
    cosine. With bessel="pbrt" the M_p are pbrt's approximation, so this is not exactly the
    density of pbrt's own samples (up to ~2 %); with "exact" it is :func:`hairjax.pdf`.
    Arguments as :func:`pbrt_f`.
    """
    _check_bessel(bessel, PBRT_BESSEL)
    rules, _, h, sin_o, cos_o, sin_i, cos_i, phi = _pbrt_angles(params, wo, wi, h)
    density, _ = mixture_terms(
        params,
        sin_o,
        cos_o,
        sin_i,
        cos_i,
        phi,
        h,
        p_max=PBRT_P_MAX,
        longitudinal=bessel,
        pdf_longitudinal=bessel,
    )
    return checked(density, rules)


def _compact_1_by_1(x):
    """Keep the even bits of a uint32, packed into the low 16 (pbrt's ``Compact1By1``, Morton decode)."""
    x = x & 0x55555555
    x = (x ^ (x >> 1)) & 0x33333333
    x = (x ^ (x >> 2)) & 0x0F0F0F0F
    x = (x ^ (x >> 4)) & 0x00FF00FF
    x = (x ^ (x >> 8)) & 0x0000FFFF
    return x


def demux_float(f):
    """pbrt-v3's ``DemuxFloat``: one uniform in [0, 1) -> two, from its even and odd bits.

    v = floor(f 2^32) (exact: the scaling is a power of two), then
    (Compact1By1(v), Compact1By1(v >> 1)) / 2^16. pbrt's f is a float32: pass the float32
    value (cast to a wider dtype if wanted) to reproduce pbrt's four uniforms.
    """
    f = jnp.asarray(f)
    v = jnp.floor(f * 4294967296.0).astype(jnp.uint32)
    scale = 1.0 / 65536.0
    even = _compact_1_by_1(v).astype(f.dtype) * scale
    odd = _compact_1_by_1(v >> 1).astype(f.dtype) * scale
    return even, odd


@eager_compiled
def pbrt_sample_f(params: HairParams, wo, h, u2, *, bessel: str = "exact"):
    """pbrt-v3's ``HairBSDF::Sample_f(wo, u2)``, step for step: returns (wi, f, pdf).

    u2 (..., 2) in [0, 1) is spread over four uniforms by :func:`demux_float`,
    u[0] = Demux(u2[0]), u[1] = Demux(u2[1]); u[0][0] chooses the lobe (pbrt's walk over
    ``ComputeApPdf``), u[1][0] (clamped to >= 1e-5) and u[1][1] sample M_p, u[0][1] the
    trimmed logistic (or the uniform azimuth of the residual lobe). As in pbrt, the pdf is
    evaluated at the sampled sin(theta_i) and dphi (not recomputed from wi) with apPdf weights
    and the ``bessel`` lobe, and f = :func:`pbrt_f` (wo, wi). The directions follow the exact
    lobe whatever ``bessel`` is (pbrt's sampler does too).

    Two differences in the steps, both without effect on the distribution: pbrt samples
    around the tilted theta_o with its signed cosine, hairjax with |cos| (as pbrt's f and Pdf
    use), which differs per sample only where theta_o + k alpha passes +-pi/2 (never for
    alpha = 0); and the logistic's uniform is kept in [eps, 1 - eps] (see
    :func:`hairjax._sampling.sample_lobe`), which changes only u[0][1] = 0, where pbrt's
    inverse CDF is -inf before its clamp to -pi.

    Returns:
      wi (..., 3); f (..., C) as :func:`pbrt_f`; pdf (...) as pbrt computes it.
    """
    _check_bessel(bessel, PBRT_BESSEL)
    u2 = jnp.asarray(u2)
    if u2.ndim < 1 or u2.shape[-1] != 2:
        raise ValueError(f"u2 must have a trailing axis of length 2, got shape {u2.shape}")
    params = validate_params(params)
    wo, h, u2 = check_direction(wo, "wo"), check_h(h), check_unit_interval(u2, "u2")
    u00, u01 = demux_float(u2[..., 0])
    u10, u11 = demux_float(u2[..., 1])
    sin_o, cos_o, phi_o = peer_angles(wo)

    probabilities = lobe_probabilities(params, sin_o, cos_o, h, p_max=PBRT_P_MAX)
    p = choose_lobe(u00, probabilities)
    sin_i, cos_i, dphi = sample_lobe(params, sin_o, cos_o, h, p, u10, u11, u01, p_max=PBRT_P_MAX)
    wi = direction_from_angles(sin_i, cos_i, phi_o + dphi)
    density, _ = mixture_terms(
        params,
        sin_o,
        cos_o,
        sin_i,
        cos_i,
        dphi,
        h,
        p_max=PBRT_P_MAX,
        longitudinal=bessel,
        pdf_longitudinal=bessel,
    )
    return wi, pbrt_f(params, wo, wi, h, bessel=bessel), density


def mitsuba_frame_to_pbrt(w):
    """Mitsuba's local frame (y along the fiber) -> pbrt's (x along the fiber): swap x and y.

    Written as a stack of the components, which XLA fuses into its consumers, rather than as an
    index array, which is a gather of its own."""
    return jnp.stack([w[..., 1], w[..., 0], w[..., 2]], axis=-1)


@eager_compiled
def mitsuba_eval(params: HairParams, wi, wo, *, bessel: str = "exact"):
    """Mitsuba 3 ``hair`` BSDF ``eval(ctx, si, wo)`` with si.wi = ``wi``, shape (..., C).

    Mitsuba's conventions (tests/peers.py documents them): local frame y = fiber tangent,
    z = normal; ``wi`` (toward the viewer) is the direction the model treats as incident
    (pbrt's wo) and ``wo`` the scattered one; the value is cosine-weighted (the bracket of
    :func:`hairjax.bcsdf`, no division). h is not an input: Mitsuba derives it from wi,
    h = -wi.x / sqrt(wi.x^2 + wi.z^2), and uses gamma_i = atan2(-wi.x, wi.z) in
    Phi(p) = 2 p gamma_t - 2 gamma_i + p pi. For wi.z < 0 that gamma_i is not asin(h)
    (|gamma_i| > pi/2): the azimuthal lobes then shift by 2 (asin(h) - gamma_i), the same
    for every p, which is reproduced by evaluating the shared kernels at
    phi + 2 (gamma_i - asin(h)), a rotation of e^{i phi} (no angle is taken).

    Args:
      params: :class:`HairParams` (Mitsuba's ``scale_tilt`` in degrees is
        ``HairParams.from_degrees(alpha_deg=...)``; Mitsuba's ext_ior must be 1).
      wi, wo: (..., 3) unit directions in Mitsuba's local frame.
      bessel: "exact" or "mitsuba" (Mitsuba's 11-term I0 series and asymptotic log I0).

    Mitsuba replaces NaN / Inf by 0 (e.g. at h = +-1 in float32 with sigma_a = 0); this
    function has no such cases to replace, and its gradients stay finite at low beta_n,
    where the 1 / (1 + e^{pi/s}) normaliser overflows float32 (docs/stability.md).
    """
    _check_bessel(bessel, MITSUBA_BESSEL)
    wi, wo = jnp.asarray(wi), jnp.asarray(wo)
    rules = _input_rules(params, wi=wi, wo=wo)
    wo_pbrt, wi_pbrt = mitsuba_frame_to_pbrt(wi), mitsuba_frame_to_pbrt(wo)
    sin_o, cos_o = peer_inclination(wo_pbrt)
    sin_i, cos_i = peer_inclination(wi_pbrt)

    # h from the viewer direction, as Mitsuba's eval computes it.
    x, z = wi[..., 0], wi[..., 2]
    proj = safe_sqrt(x * x + z * z)
    h = jnp.clip(safe_div(-x, proj), -1.0, 1.0)
    # For wi.z < 0 Mitsuba's gamma_i = atan2(-x, z) is +-pi - asin(h), so its lobes sit at
    # phi + 2 (gamma_i - asin h) = phi - 4 asin(h) (mod 2 pi): e^{i phi} times
    # e^{-4 i asin h} = (cos - i sin)^4 of asin h, with cos = |z| / |(x, z)| and sin = h.
    # Elsewhere gamma_i = asin(h) and nothing turns.
    c = jnp.where(z < 0, safe_div(jnp.abs(z), proj), 1.0)
    s = jnp.where(z < 0, h, 0.0)
    q_re, q_im = c * c - s * s, -2.0 * c * s  # (c - i s)^2
    q_re, q_im = q_re * q_re - q_im * q_im, 2.0 * q_re * q_im  # squared again
    azimuth = relative_azimuth(wo_pbrt, wi_pbrt)
    phi = Azimuth(azimuth.re * q_re - azimuth.im * q_im, azimuth.re * q_im + azimuth.im * q_re)

    return checked(_bracket(params, sin_o, cos_o, sin_i, cos_i, phi, h, bessel=bessel), rules)
