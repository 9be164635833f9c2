"""The fiber scattering function: lobes assembled into the near- and far-field BCSDF.

Cosine-weighted bracket (docs/theory.md §8), pbrt's frame (x along the fiber):

    S(wo, wi, h) = sum_{p < p_max} M_p(theta_i; theta_o^(p)) A_p(h) N_p(phi; h)
                   + M_{p_max}(theta_i; theta_o) A_{>=p_max}(h) / (2 pi),

phi = phi_i - phi_o, theta_o^(p) the inclination of wo rotated by the scale tilt
(-2 alpha for R, +alpha for TT, +4 alpha for TRT, none beyond). At sigma_a = 0 it integrates
to 1 over the sphere of wi. The far field is its average over h in [-1, 1].

The lobes come from their kernels (:mod:`hairjax._longitudinal`, :mod:`hairjax._azimuthal`,
:mod:`hairjax._attenuation`, :mod:`hairjax._farfield`, :mod:`hairjax._marschner`); this module
sums them (:func:`lobe_sum`) and holds the drivers :func:`bcsdf` and :func:`bcsdf_far`.
"""

import functools

import jax
import jax.numpy as jnp

from ._adjoint import value_and_param_vjp
from ._attenuation import (
    absorb,
    attenuation_from_factors,
    path_factors,
    path_geometry,
    residual_from_factors,
    traced_attenuations,
)
from ._azimuthal import (
    DETECTORS,
    as_azimuth,
    azimuthal_scale,
    detector_density,
    exit_offset,
    near_field_terms,
)
from ._compile import eager_compiled
from ._cross_section import Circle, check_cross_section, over_orientations, section_rules
from ._custom_types import BCSDFValue, Direction, Offset
from ._directions import azimuth_direction, direction_inclination, relative_azimuth
from ._ellipse import paths as ellipse_paths
from ._farfield import (
    FAR_LEVELS,
    TRACED_LEVELS,
    TRACED_REFERENCE,
    OffsetRule,
    adaptive_terms,
    circle_paths,
    convolve,
    gauss,
    traced_paths,
)
from ._longitudinal import LONGITUDINAL, longitudinal_terms
from ._marschner import eccentric_index, far_roots
from ._params import HairParams, params_rules
from ._safe import PI
from ._validate import checked, choice_option, direction_rule, h_rule, int_option


def check_model_options(p_max, longitudinal, detector):
    """The static options every BCSDF driver shares (ValueError at trace time)."""
    int_option("p_max", p_max, 1)
    choice_option("longitudinal", longitudinal, LONGITUDINAL)
    choice_option("detector", detector, DETECTORS)


def attenuated_azimuthal_terms(
    eta, sigma_a, beta_n, sin_theta_o, cos_theta_o, azimuth, h, *, p_max, detector
):
    """[A_p N_p for p < p_max] + [A_residual / (2 pi)], each (..., C), in the near field at offsets h."""
    pf = path_factors(h, sin_theta_o, cos_theta_o, eta, sigma_a, channel_axis=True)
    n = near_field_terms(eta, beta_n, sin_theta_o, cos_theta_o, azimuth, h, p_max=p_max, detector=detector)
    terms = [attenuation_from_factors(p, pf) * n_p[..., None] for p, n_p in enumerate(n)]
    terms.append(residual_from_factors(p_max, pf) * (1.0 / (2.0 * PI)))
    return terms


def lobe_sum(weights, terms, residual: bool):
    """sum_p w_p t_p, channels last: ``weights`` per sample (no channel axis), ``terms`` (..., C).

    One pair per lobe, the residual lobe's last, included only if ``residual``. The near field
    passes W_p = M_p N_p and A_p (only the absorption carries the channel axis); the far field
    and the peers' brackets M_p and [A_p N_p].
    """
    total = 0.0
    last = len(weights) - 1
    for p, (w, t) in enumerate(zip(weights, terms)):
        if p == last and not residual:
            break
        total = total + w[..., None] * t
    return total


def _prepare(params, wo, wi, h=None):
    """Angles of both directions, and the validation rules of every input (applied to the result)."""
    wo, wi = jnp.asarray(wo), jnp.asarray(wi)
    # cos theta carries the unit-length check (NaN where it fails), so that the validation
    # reads it rather than wo and wi again; values are returned only when the check passes.
    sin_o, cos_o = direction_inclination(wo, flag=True)
    sin_i, cos_i = direction_inclination(wi, flag=True)
    rules = params_rules(params) + [direction_rule(wo, "wo", cos_o), direction_rule(wi, "wi", cos_i)]
    if h is not None:
        h = jnp.asarray(h)
        rules.append(h_rule(h))
    return rules, sin_o, cos_o, sin_i, cos_i, relative_azimuth(wo, wi)


GRADIENTS = ("autodiff", "closed")
CLOSED_MODEL = ("exact", "logistic")  # (longitudinal, detector) the closed-form adjoint is written for


def near_field(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, longitudinal, detector, residual):
    """The near-field kernel on angles (unvalidated): plain JAX, every autodiff mode."""
    m = longitudinal_terms(
        params.beta_m, params.alpha, sin_o, cos_o, sin_i, cos_i, p_max=p_max, longitudinal=longitudinal
    )
    w = near_field_terms(
        params.eta, params.beta_n, sin_o, cos_o, phi, h, p_max=p_max, detector=detector, weights=m[:p_max]
    )
    pf = absorb(path_geometry(h, sin_o, cos_o, params.eta), params.sigma_a, channel_axis=True)
    terms = [attenuation_from_factors(p, pf) for p in range(p_max)] + [residual_from_factors(p_max, pf)]
    return lobe_sum(w + [m[p_max] * (1.0 / (2.0 * PI))], terms, residual)


def sample_shape(params, *arrays):
    """The broadcast shape of the samples (no channel axis): directions' angles, h, parameters."""
    fields = (params.eta, params.beta_m, params.beta_n, params.alpha)
    return jnp.broadcast_shapes(*(jnp.shape(x) for x in arrays + fields), jnp.shape(params.sigma_a)[:-1])


def over_section(section, params, wo, arrays, evaluate):
    """``evaluate(w, e)`` for an elliptical ``section`` seen from ``wo`` (the incident azimuth in
    its axes), averaged over the orientations if it has none (:func:`over_orientations`)."""
    shape = sample_shape(params, *arrays, section.a, section.b)
    cos_phi_o, sin_phi_o = (jnp.broadcast_to(x, shape) for x in azimuth_direction(wo))
    return over_orientations(section, cos_phi_o, sin_phi_o, evaluate)


def _near_field_traced(
    params, wo, sin_o, cos_o, sin_i, cos_i, phi, h, section, p_max, longitudinal, detector, residual
):
    """The near field of a traced (elliptical) section: the lobes of :func:`near_field`, with
    A_p and the exit directions from the exact 2D trace (docs/cross_sections.md §3)."""
    m = longitudinal_terms(
        params.beta_m, params.alpha, sin_o, cos_o, sin_i, cos_i, p_max=p_max, longitudinal=longitudinal
    )
    s = azimuthal_scale(params.beta_n)

    def evaluate(w, e):
        paths = ellipse_paths(p_max, h, w, e.a, e.b, cos_o, params.eta)
        weights = [
            detector_density(exit_offset(phi, x.y, x.z), s, detector, weight=m_p)
            for x, m_p in zip(paths.exit, m)
        ]
        lobes, res = traced_attenuations(paths, params.sigma_a, channel_axis=True)
        return lobe_sum(weights + [m[p_max] * (1.0 / (2.0 * PI))], lobes + [res], residual)

    return over_section(section, params, wo, (sin_o, sin_i, h), evaluate)


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 8))
def _near_field_closed(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, residual):
    """:func:`near_field` (exact lobe, logistic detector) whose reverse mode is the closed-form adjoint."""
    return near_field(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, *CLOSED_MODEL, residual)


def _near_field_closed_fwd(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, residual):
    # symbolic_zeros: every differentiable argument arrives as CustomVJPPrimal(value, perturbed).
    values = jax.tree.map(lambda x: x.value, (params, sin_o, cos_o, sin_i, cos_i, phi, h), is_leaf=_is_primal)
    geometry_perturbed = any(
        x.perturbed for x in jax.tree.leaves((sin_o, cos_o, sin_i, cos_i, phi, h), is_leaf=_is_primal)
    )
    out = near_field(*values, p_max, *CLOSED_MODEL, residual)
    # Whether the angles need cotangents, as a static shape (residuals must be arrays).
    return out, (values, jnp.zeros((int(geometry_perturbed),)))


def _near_field_closed_bwd(p_max, residual, res, g):
    (params, *angles), need = res
    _, d_params = value_and_param_vjp(params, *angles, g, p_max=p_max, residual=residual)
    if need.shape[0] == 0:
        return (d_params,) + (None,) * len(angles)
    _, vjp = jax.vjp(lambda *a: near_field(params, *a, p_max, *CLOSED_MODEL, residual), *angles)
    return (d_params, *vjp(g))


def _is_primal(x):
    return isinstance(x, jax.custom_derivatives.CustomVJPPrimal)


_near_field_closed.defvjp(_near_field_closed_fwd, _near_field_closed_bwd, symbolic_zeros=True)


def _check_closed(longitudinal, detector):
    if (longitudinal, detector) != CLOSED_MODEL:
        raise ValueError(
            "the closed-form gradient is written for longitudinal='exact' and detector='logistic', "
            f"got longitudinal={longitudinal!r}, detector={detector!r}; use gradient='autodiff'"
        )


@eager_compiled
def bcsdf(
    params: HairParams,
    wo: Direction,
    wi: Direction,
    h: Offset,
    *,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    residual: bool = True,
    gradient: str = "autodiff",
    cross_section=Circle(),
) -> BCSDFValue:
    """Near-field fiber BCSDF, cosine-weighted: the bracket S(wo, wi, h) above, shape (..., C).

    Args:
      params: :class:`HairParams` (sigma_a's channel axis sets C).
      wo: (..., 3) unit direction the model treats as incident (pbrt's wo), pointing away
        from the fiber.
      wi: (..., 3) unit scattered direction, pointing away from the fiber.
      h: offset across the fiber in [-1, 1], broadcasting with the directions.
      p_max: lobes p < p_max are explicit; all higher paths form one residual lobe.
      longitudinal: "exact" (d'Eon, log-space Bessel; default), "pbrt", "mitsuba" (their
        I0 approximations), or "gaussian" (Marschner 2003).
      detector: azimuthal distribution, "logistic" (Chiang / pbrt; default) or "gaussian".
      residual: include the residual lobe (p >= p_max).
      gradient: how JAX differentiates it. "autodiff" (default): plain JAX, every mode
        (``grad``, ``jvp``, ``jacfwd``, higher orders). "closed": reverse mode w.r.t. the
        parameters through the closed-form adjoint (:mod:`hairjax._adjoint`), cheaper than
        "autodiff" (docs/performance.md); derivatives w.r.t. wo, wi and h, if asked
        for, still by autodiff; forward mode (``jvp``, ``jacfwd``) is not available. Only
        with longitudinal="exact" and detector="logistic" on the circle. Values are identical.
      cross_section: :class:`hairjax.Circle` (default) or :class:`hairjax.Ellipse`: an
        ellipse is traced exactly in the cross-section plane (docs/cross_sections.md), and the
        result then depends on the azimuths of wo and wi, not only on their difference; h is
        normalised by the half-width of the section's shadow.

    Integrates to 1 over the sphere of wi when sigma_a = 0 (exact Bessel), for every section.
    """
    check_model_options(p_max, longitudinal, detector)
    choice_option("gradient", gradient, GRADIENTS)
    traced = not isinstance(check_cross_section(cross_section), Circle)
    rules, sin_o, cos_o, sin_i, cos_i, phi = _prepare(params, wo, wi, h)
    h = jnp.asarray(h)
    if traced:
        if gradient == "closed":
            raise ValueError("gradient='closed' is written for the circular section; use gradient='autodiff'")
        value = _near_field_traced(
            params,
            jnp.asarray(wo),
            sin_o,
            cos_o,
            sin_i,
            cos_i,
            phi,
            h,
            cross_section,
            p_max,
            longitudinal,
            detector,
            residual,
        )
        return checked(value, rules + section_rules(cross_section))
    if gradient == "closed":
        _check_closed(longitudinal, detector)
        return checked(_near_field_closed(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, residual), rules)
    return checked(
        near_field(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, longitudinal, detector, residual),
        rules,
    )


@eager_compiled
def bcsdf_value_and_grad(
    params: HairParams,
    wo: Direction,
    wi: Direction,
    h: Offset,
    cotangent=None,
    *,
    p_max: int = 3,
    residual: bool = True,
) -> tuple[BCSDFValue, HairParams]:
    """S = :func:`bcsdf` and the gradient of sum(cotangent * S) w.r.t. ``params``, in one pass.

    The adjoint step of a renderer or fit that knows the cotangent of the BCSDF values
    before it evaluates them (a weighted sum, radiative backpropagation), without a
    custom_vjp round trip (its cost: docs/performance.md). Exact longitudinal lobe, logistic
    detector.

    Args:
      params, wo, wi, h, p_max, residual: as :func:`bcsdf`.
      cotangent: broadcasts against S (..., C); None: all ones (the gradient of sum(S)).

    Returns ``(S, grad)`` with ``grad`` a :class:`HairParams` shaped like ``params``.
    """
    check_model_options(p_max, *CLOSED_MODEL)
    rules, sin_o, cos_o, sin_i, cos_i, phi = _prepare(params, wo, wi, h)
    h = jnp.asarray(h)
    cotangent = (
        jnp.ones((), jnp.result_type(sin_o, params.eta)) if cotangent is None else jnp.asarray(cotangent)
    )
    shape = (
        jnp.broadcast_shapes(jnp.shape(sin_o), jnp.shape(h), jnp.shape(params.eta))
        + jnp.shape(params.sigma_a)[-1:]
    )
    try:
        jnp.broadcast_shapes(jnp.shape(cotangent), shape)
    except ValueError:
        raise ValueError(
            f"cotangent of shape {jnp.shape(cotangent)} does not broadcast against the values' shape {shape}"
        ) from None
    value, grad = value_and_param_vjp(
        params, sin_o, cos_o, sin_i, cos_i, phi, h, cotangent, p_max=p_max, residual=residual
    )
    return checked(value, rules), grad


AZIMUTHAL_FAR = ("quadrature", "panels", "reference", "marschner", "marschner_cubic")


REFERENCE_ORDER, REFERENCE_PANELS = 16, 256
REFERENCE_RULE = gauss(REFERENCE_ORDER, REFERENCE_PANELS)
PANELS = 256  # azimuthal="panels" without an order


def far_rule(azimuthal: str, order, traced: bool = False):
    """The static node set of a far-field call: the reference's (the circle's, or a traced
    section's), Gauss-Legendre of ``order`` nodes, panels, or None (``order=None``: chosen from
    beta_n, :func:`hairjax._farfield.adaptive_terms`)."""
    if azimuthal == "reference":
        return TRACED_REFERENCE if traced else REFERENCE_RULE
    if azimuthal == "panels":
        return OffsetRule("panel", PANELS if order is None else order)
    return None if order is None else gauss(order)


def azimuthal_far_terms(make_paths, phi, beta_n, *, rule, detector, levels=FAR_LEVELS):
    """[(1/2) int A_p N_p dh] per lobe (+ residual), each (..., C), one sample per row:
    ``make_paths(rule)`` on ``rule``, or on the rule of ``levels`` beta_n calls for if ``rule`` is None."""
    phi = jnp.asarray(phi)[..., None]
    # (per-sample) scales meet the detector's (M, K) matrix after the samples' axes
    s = azimuthal_scale(jnp.asarray(beta_n)[..., None, None])
    if rule is None:
        terms = adaptive_terms(make_paths, phi, s, detector=detector, levels=levels)
    else:
        terms = convolve(make_paths(rule), phi, s, detector=detector, rule=rule)
    return [t[..., 0, :] for t in terms]


def far_azimuthal_terms(eta, sigma_a, beta_n, sin_o, cos_o, phi, *, p_max, detector, rule: OffsetRule):
    """[(1/2) int A_p N_p dh] per lobe (+ residual), each (..., C), of the circular section
    (:mod:`hairjax._farfield`) with one sample per incident direction, on ``rule`` (None: chosen
    from beta_n).

    ``phi``: an :class:`hairjax._azimuthal.Azimuth` or the angle phi_i - phi_o.
    """

    def make_paths(r):
        return circle_paths(eta, sigma_a, sin_o, cos_o, p_max=p_max, rule=r)

    return azimuthal_far_terms(make_paths, as_azimuth(phi).angle, beta_n, rule=rule, detector=detector)


@eager_compiled
def bcsdf_far(
    params: HairParams,
    wo: Direction,
    wi: Direction,
    *,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    azimuthal: str = "quadrature",
    order: int | None = None,
    residual: bool = True,
    cross_section=Circle(),
) -> BCSDFValue:
    """Far-field BCSDF: :func:`bcsdf` averaged over h in [-1, 1], shape (..., C).

    What a detector far from a uniformly lit fiber sees. As in :func:`bcsdf`, every
    parameter field may be batched per sample (broadcast against the directions' leading
    axes; sigma_a's last axis is the channel). ``azimuthal`` selects how the average over h
    is done:
      "quadrature" (default): over gamma_i = asin h, with ``order`` Gauss-Legendre nodes, or
        with ``order=None`` (default) on the rule the azimuthal roughness calls for
        (``hairjax._farfield.FAR_LEVELS``): 64 Gauss-Legendre nodes while the logistic scale
        s >= 0.1 (beta_n >~ 0.27), 128 while s >= 0.05 (beta_n >~ 0.18), else the panel rule,
        which integrates the detector exactly on 128 or 256 panels (docs/theory.md §7) and
        stays accurate, to ~6e-3 relative, down to beta_n = 0.01, where 64 Gauss nodes alias
        (docs/stability.md item 8). One rule runs per call, the one the smallest beta_n among
        its samples needs;
      "panels": the panel rule alone, on ``order`` panels (an even number; default 256);
      "reference": 256 panels of 16 Gauss-Legendre nodes, the high-accuracy reference the
        others are measured against (accurate to ~1e-9 relative for beta_n >= 0.05, ~1e-4 at
        0.01); for an elliptical section the panel rule on 4096 panels;
      "marschner" / "marschner_cubic": Marschner 2003's sum over the roots of
        Phi(p, h) = phi (exact roots, or the paper's cubic approximation of gamma_t), with
        its TRT caustic handling; this is the beta_n -> 0 limit (no azimuthal roughness),
        so it ignores ``detector`` and beta_n (see :mod:`hairjax._marschner`).
    With an :class:`hairjax.Ellipse` ``cross_section`` the average over h (normalised per
    intercepted width) is of the exactly traced near field (docs/cross_sections.md), with the
    quadrature and panel modes. Its Gauss-Legendre quadrature converges far more slowly in
    ``order`` than the circle's (64 nodes leave errors above 1e-2 in most of the stability map,
    docs/stability.md), so ``order=None`` takes the panel rule at every roughness
    (``hairjax._farfield.TRACED_LEVELS``: 512 panels, 1024 below beta_n ~ 0.55), within ~1e-2
    down to beta_n ~ 0.2 but not converged below (docs/performance.md §7); the Marschner modes
    then use Marschner 2003's approximation of an elliptical fiber instead, as the paper does: the circle's root sum, with the TRT lobe's
    index replaced by eta* interpolated with cos 2 phi_h (:func:`hairjax._marschner.eccentric_index`).
    Other arguments as :func:`bcsdf`.
    """
    check_model_options(p_max, longitudinal, detector)
    choice_option("azimuthal", azimuthal, AZIMUTHAL_FAR)
    if order is not None:
        int_option("order", order, 1)
        if azimuthal == "panels" and order % 2:
            raise ValueError(f"order must be an even number of panels with azimuthal='panels', got {order}")
    traced = not isinstance(check_cross_section(cross_section), Circle)
    rules, sin_o, cos_o, sin_i, cos_i, phi = _prepare(params, wo, wi)
    m = longitudinal_terms(
        params.beta_m, params.alpha, sin_o, cos_o, sin_i, cos_i, p_max=p_max, longitudinal=longitudinal
    )
    rule = far_rule(azimuthal, order, traced)
    root_order = 64 if order is None else order  # the Marschner modes' residual lobe (smooth in h)
    if traced and azimuthal in ("quadrature", "panels", "reference"):

        def evaluate(w, e):
            def make_paths(r):
                return traced_paths(params.eta, params.sigma_a, cos_o, w, e.a, e.b, p_max=p_max, rule=r)

            an = azimuthal_far_terms(
                make_paths, phi.angle, params.beta_n, rule=rule, detector=detector, levels=TRACED_LEVELS
            )
            return lobe_sum(m, an, residual)

        value = over_section(cross_section, params, jnp.asarray(wo), (sin_o, sin_i), evaluate)
        return checked(value, rules + section_rules(cross_section))
    if traced:
        cubic = azimuthal == "marschner_cubic"
        # phi_h = (phi_i + phi_o) / 2 in the ellipse's axes, up to pi (which cos 2 phi_h ignores).
        cos_phi_o, sin_phi_o = azimuth_direction(jnp.asarray(wo))
        half = as_azimuth(0.5 * phi.angle)
        cos_h, sin_h = cos_phi_o * half.re - sin_phi_o * half.im, sin_phi_o * half.re + cos_phi_o * half.im

        def evaluate(w, e):
            del w  # the root sum is the circle's; only eta* depends on the orientation
            c, s2 = jnp.cos(e.rotation), jnp.sin(e.rotation)
            u, v = (
                cos_h * c + sin_h * s2,
                sin_h * c - cos_h * s2,
            )  # the half-angle direction in the ellipse's axes
            eta_trt = eccentric_index(params.eta, e.a / e.b, u * u - v * v)
            an = far_roots(
                params.eta,
                params.sigma_a,
                sin_o,
                cos_o,
                phi.angle,
                p_max=p_max,
                cubic=cubic,
                order=root_order,
                eta_trt=eta_trt,
            )
            return lobe_sum(m, an, residual)

        value = over_section(cross_section, params, jnp.asarray(wo), (sin_o, sin_i), evaluate)
        return checked(value, rules + section_rules(cross_section))
    if azimuthal in ("quadrature", "panels", "reference"):
        an = far_azimuthal_terms(
            params.eta,
            params.sigma_a,
            params.beta_n,
            sin_o,
            cos_o,
            phi,
            p_max=p_max,
            detector=detector,
            rule=rule,
        )
    else:
        an = far_roots(
            params.eta,
            params.sigma_a,
            sin_o,
            cos_o,
            phi.angle,
            p_max=p_max,
            cubic=(azimuthal == "marschner_cubic"),
            order=root_order,
        )
    return checked(lobe_sum(m, an, residual), rules)
