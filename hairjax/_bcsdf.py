"""The fiber scattering function: lobes assembled into the near- and far-field BCSDF.

Cosine-weighted bracket (PHYSICS.md section 4), pbrt's frame (x along the fiber):

    S(wo, wi, h) = sum_{p < p_max} M_p(theta_i; theta_o^(p)) A_p(h) N_p(phi; h)
                   + M_{p_max}(theta_i; theta_o) A_{>=p_max}(h) / (2 pi),

phi = phi_i - phi_o, theta_o^(p) the inclination of wo rotated by the scale tilt
(-2 alpha for R, +alpha for TT, +4 alpha for TRT, none beyond). At sigma_a = 0 it integrates
to 1 over the sphere of wi. The far field is its average over h in [-1, 1].

One kernel (:func:`lobe_terms`) computes every per-sample quantity once; the drivers
:func:`bcsdf` and :func:`bcsdf_far` add the offset (one h, or quadrature nodes over h).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._adjoint import value_and_param_vjp
from ._attenuation import absorb, attenuation_from_factors, path_factors, path_geometry, residual_from_factors
from ._azimuthal import DETECTORS, Azimuth, as_azimuth, azimuthal_scale, detector as azimuthal_detector, incidence_rotation, lobe_offset
from ._longitudinal import BESSEL_MODES, TILT_MULTIPLE, gaussian_mp, lobe_variance_factor, longitudinal_variance, mp, tilted  # noqa: F401 (re-exported)
from ._params import HairParams, params_rules
from ._projection import project
from ._safe import PI, safe_atan2, safe_sqrt
from ._validate import checked, direction_rule, flag_failed_direction, h_rule

LONGITUDINAL = BESSEL_MODES + ("gaussian",)


def _check_options(p_max, longitudinal, detector):
    if not isinstance(p_max, int) or p_max < 1:
        raise ValueError(f"p_max must be a Python int >= 1, got {p_max!r}")
    if longitudinal not in LONGITUDINAL:
        raise ValueError(f"longitudinal must be one of {LONGITUDINAL}, got {longitudinal!r}")
    if detector not in DETECTORS:
        raise ValueError(f"detector must be one of {DETECTORS}, got {detector!r}")


def longitudinal_lobes(params: HairParams, sin_theta_o, cos_theta_o, sin_theta_i, cos_theta_i, *, p_max, longitudinal, tilt=True):
    """[M_0, ..., M_{p_max-1}, M_residual], each of the samples' shape (no channel axis)."""
    v0 = longitudinal_variance(params.beta_m)
    lobes = []
    for p in range(p_max + 1):
        v = v0 * lobe_variance_factor(p)
        if p < p_max and tilt:
            sin_o, cos_o = tilted(p, sin_theta_o, cos_theta_o, params.alpha)
        else:
            sin_o, cos_o = sin_theta_o, cos_theta_o
        if longitudinal == "gaussian":
            lobes.append(gaussian_mp(v, sin_theta_i, cos_theta_i, sin_o, cos_o))
        else:
            lobes.append(mp(v, sin_theta_i, cos_theta_i, sin_o, cos_o, bessel=longitudinal))
    return lobes


def azimuthal_lobes(params: HairParams, sin_theta_o, cos_theta_o, azimuth: Azimuth, h, *, p_max, detector, store_rotation=True, weights=None):
    """[N_p(phi; h) for p < p_max], per sample (no channel axis); [weights[p] N_p] if
    ``weights`` is given (the near field's M_p: :func:`hairjax._azimuthal.detector`).

    ``azimuth``: e^{i phi} as an :class:`Azimuth` (what :func:`relative_azimuth` gives), or the
    angle phi itself (converted with cos and sin). ``store_rotation``: as ``store`` of
    :func:`hairjax._azimuthal.incidence_rotation` (False for the far field's node axis).
    """
    azimuth = as_azimuth(azimuth)
    s = azimuthal_scale(params.beta_n)
    ray = project(h, sin_theta_o, cos_theta_o, params.eta)
    rotation = incidence_rotation(azimuth, h, ray.cos_gamma_i, store=store_rotation)
    offsets = [lobe_offset(p, rotation, ray.sin_gamma_t, ray.cos_gamma_t) for p in range(p_max)]
    weights = [None] * p_max if weights is None else weights
    return [azimuthal_detector(x, s, detector, weight=w) for x, w in zip(offsets, weights)]


def azimuthal_attenuated(params: HairParams, sin_theta_o, cos_theta_o, azimuth, h, *, p_max, detector, store_rotation=True):
    """[A_p N_p for p < p_max] + [A_residual / (2 pi)], each (..., C), at offsets h.

    ``h`` broadcasts against the sample arrays (it may carry an extra quadrature axis).
    """
    pf = path_factors(h, sin_theta_o, cos_theta_o, params.eta, params.sigma_a, channel_axis=True)
    n = azimuthal_lobes(params, sin_theta_o, cos_theta_o, azimuth, h, p_max=p_max, detector=detector, store_rotation=store_rotation)
    terms = [attenuation_from_factors(p, pf) * n_p[..., None] for p, n_p in enumerate(n)]
    terms.append(residual_from_factors(p_max, pf) * (1.0 / (2.0 * PI)))
    return terms


def combine(m_lobes, an_terms, residual: bool):
    """sum_p M_p [A_p N_p] (+ the residual lobe), channels last."""
    total = 0.0
    last = len(m_lobes) - 1
    for p, (m, an) in enumerate(zip(m_lobes, an_terms)):
        if p == last and not residual:
            break
        total = total + m[..., None] * an
    return total


def lobe_sum(params: HairParams, w_lobes, m_residual, geometry, residual: bool):
    """sum_p W_p A_p + M_res A_res / (2 pi), channels last, from per-sample parts.

    ``w_lobes``: W_p = M_p N_p for p < p_max (:func:`azimuthal_lobes` with the M_p as
    weights); ``m_residual``: the residual lobe's M. These and the path geometry carry no
    channel axis; only the absorption exp(-sigma_a l) is spread over sigma_a's channels
    (docs/performance.md: what XLA on CPU writes to memory for the (..., C) loop, and why an
    optimisation barrier here changes nothing).
    """
    pf = absorb(geometry, params.sigma_a, channel_axis=True)
    total = 0.0
    for p, w_p in enumerate(w_lobes):
        total = total + w_p[..., None] * attenuation_from_factors(p, pf)
    if residual:
        total = total + (m_residual * (1.0 / (2.0 * PI)))[..., None] * residual_from_factors(len(w_lobes), pf)
    return total


def direction_inclination(w, flag=False):
    """sin(theta), cos(theta) of directions in pbrt's frame (sin theta = w.x / |w|).

    cos(theta) = sqrt((w.y^2 + w.z^2) / |w|^2) rather than sqrt(1 - sin^2): the latter loses
    all but a few bits near grazing in float32 (2 % error in cos at theta = 89.9 deg).
    Normalising by |w| makes sin^2 + cos^2 = 1 to rounding for any direction the validation
    accepts (unit to 1e-3). sin and cos share no expensive op (x / sqrt(|w|^2) and the sqrt
    of a quotient): XLA on CPU then computes each in one kernel from w, where a shared |w|
    would be written as an array and read back by both (docs/performance.md).

    ``flag``: cos(theta) is NaN where w fails the unit-length check
    (:func:`hairjax._validate.flag_failed_direction`; the validation reads it).
    """
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    rho2 = y * y + z * z
    norm2 = x * x + rho2
    nonzero = norm2 > 0
    safe_norm2 = jnp.where(nonzero, norm2, 1.0)
    # The select between sqrt and divide also keeps XLA from rewriting x / sqrt(.) as
    # x * rsqrt(.), a product its consumers would recompute from w (re-reading it).
    sin_theta = jnp.clip(x / jnp.where(nonzero, jnp.sqrt(safe_norm2), 1.0), -1.0, 1.0)
    cos2 = rho2 / safe_norm2
    if flag:
        cos2 = flag_failed_direction(cos2, norm2)
    cos_theta = jnp.minimum(safe_sqrt(cos2), 1.0)
    # Below eps^2 the direction is along the axis to working precision: take cos = 0 exactly,
    # so that derivatives like 1 / cos^2 (at eta = 1) cannot overflow (float32).
    tiny = jnp.finfo(jnp.result_type(cos_theta)).eps ** 2
    # (Written as a select of 0 where cos <= tiny, so that a flag's NaN passes through.)
    cos_theta = jnp.where(cos_theta <= tiny, 0.0, cos_theta)
    return sin_theta, cos_theta


def direction_angles(w):
    """sin(theta), cos(theta), phi of directions in pbrt's frame (:func:`direction_inclination`,
    phi = atan2(w.z, w.y))."""
    sin_theta, cos_theta = direction_inclination(w)
    return sin_theta, cos_theta, safe_atan2(w[..., 2], w[..., 1])


def relative_azimuth(wo, wi) -> Azimuth:
    """e^{i (phi_i - phi_o)} as the product (y_i + i z_i)(y_o - i z_o) = cos t_i cos t_o e^{i phi}.

    No angle is taken: the near-field lobes need only phi - Phi_p, formed from complex
    products (:func:`hairjax._azimuthal.lobe_offset`), and ``.angle`` gives phi in [-pi, pi]
    with one atan2 (the difference of two atan2 would be two divides with several uses each,
    arrays that XLA on CPU writes to memory; docs/performance.md). The lobes depend on phi
    only through wrapped differences. Where either direction lies along the axis (azimuth
    undefined) phi = 0, as atan2 gives there.
    """
    yo, zo, yi, zi = wo[..., 1], wo[..., 2], wi[..., 1], wi[..., 2]
    re, im = yo * yi + zo * zi, yo * zi - zo * yi
    axial = (re == 0) & (im == 0)
    return Azimuth(jnp.where(axial, 1.0, re), im)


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


def _near_field(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, longitudinal, detector, residual):
    """The near-field kernel on angles (unvalidated): plain JAX, every autodiff mode."""
    m = longitudinal_lobes(params, sin_o, cos_o, sin_i, cos_i, p_max=p_max, longitudinal=longitudinal)
    w = azimuthal_lobes(params, sin_o, cos_o, phi, h, p_max=p_max, detector=detector, weights=m[:p_max])
    return lobe_sum(params, w, m[p_max], path_geometry(h, sin_o, cos_o, params.eta), residual)


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 8))
def _near_field_closed(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, residual):
    """:func:`_near_field` (exact lobe, logistic detector) whose reverse mode is the closed-form adjoint."""
    return _near_field(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, *CLOSED_MODEL, residual)


def _near_field_closed_fwd(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, residual):
    # symbolic_zeros: every differentiable argument arrives as CustomVJPPrimal(value, perturbed).
    values = jax.tree.map(lambda x: x.value, (params, sin_o, cos_o, sin_i, cos_i, phi, h), is_leaf=_is_primal)
    geometry_perturbed = any(x.perturbed for x in jax.tree.leaves((sin_o, cos_o, sin_i, cos_i, phi, h), is_leaf=_is_primal))
    out = _near_field(*values, p_max, *CLOSED_MODEL, residual)
    # Whether the angles need cotangents, as a static shape (residuals must be arrays).
    return out, (values, jnp.zeros((int(geometry_perturbed),)))


def _near_field_closed_bwd(p_max, residual, res, g):
    (params, *angles), need = res
    _, d_params = value_and_param_vjp(params, *angles, g, p_max=p_max, residual=residual)
    if need.shape[0] == 0:
        return (d_params,) + (None,) * len(angles)
    _, vjp = jax.vjp(lambda *a: _near_field(params, *a, p_max, *CLOSED_MODEL, residual), *angles)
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


def bcsdf(
    params: HairParams,
    wo,
    wi,
    h,
    *,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    residual: bool = True,
    gradient: str = "autodiff",
):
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
        parameters through the closed-form adjoint (:mod:`hairjax._adjoint`), 1.3-2.3x cheaper
        than "autodiff" (docs/performance.md); derivatives w.r.t. wo, wi and h, if asked
        for, still by autodiff; forward mode (``jvp``, ``jacfwd``) is not available. Only
        with longitudinal="exact" and detector="logistic". Values are identical.

    Integrates to 1 over the sphere of wi when sigma_a = 0 (exact Bessel).
    """
    _check_options(p_max, longitudinal, detector)
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")
    rules, sin_o, cos_o, sin_i, cos_i, phi = _prepare(params, wo, wi, h)
    h = jnp.asarray(h)
    if gradient == "closed":
        _check_closed(longitudinal, detector)
        return checked(_near_field_closed(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, residual), rules)
    return checked(_near_field(params, sin_o, cos_o, sin_i, cos_i, phi, h, p_max, longitudinal, detector, residual), rules)


def bcsdf_value_and_grad(params: HairParams, wo, wi, h, cotangent=None, *, p_max: int = 3, residual: bool = True):
    """S = :func:`bcsdf` and the gradient of sum(cotangent * S) w.r.t. ``params``, in one pass.

    The adjoint step of a renderer or fit that knows the cotangent of the BCSDF values
    before it evaluates them (a weighted sum, radiative backpropagation), without a
    custom_vjp round trip: 2.1-3.2x the cost of :func:`bcsdf` alone, within a few percent of
    ``jax.value_and_grad`` with gradient="closed", against 3-6x with autodiff (chunked, on
    the 2-core test machines; docs/performance.md). Exact longitudinal lobe, logistic detector.

    Args:
      params, wo, wi, h, p_max, residual: as :func:`bcsdf`.
      cotangent: broadcasts against S (..., C); None: all ones (the gradient of sum(S)).

    Returns ``(S, grad)`` with ``grad`` a :class:`HairParams` shaped like ``params``.
    """
    _check_options(p_max, *CLOSED_MODEL)
    rules, sin_o, cos_o, sin_i, cos_i, phi = _prepare(params, wo, wi, h)
    h = jnp.asarray(h)
    cotangent = jnp.ones((), jnp.result_type(sin_o, params.eta)) if cotangent is None else jnp.asarray(cotangent)
    shape = jnp.broadcast_shapes(jnp.shape(sin_o), jnp.shape(h), jnp.shape(params.eta)) + jnp.shape(params.sigma_a)[-1:]
    try:
        jnp.broadcast_shapes(jnp.shape(cotangent), shape)
    except ValueError:
        raise ValueError(f"cotangent of shape {jnp.shape(cotangent)} does not broadcast against the values' shape {shape}") from None
    value, grad = value_and_param_vjp(params, sin_o, cos_o, sin_i, cos_i, phi, h, cotangent, p_max=p_max, residual=residual)
    return checked(value, rules), grad


AZIMUTHAL_FAR = ("quadrature", "reference", "marschner", "marschner_cubic")


@functools.lru_cache(maxsize=None)
def gamma_nodes(order: int, panels: int = 1):
    """Composite Gauss-Legendre nodes and weights in gamma_i on [-pi/2, pi/2] for (1/2) int dh.

    h = sin(gamma_i), dh = cos(gamma_i) d gamma_i: the weights include cos(gamma_i) / 2 and
    sum to 1. Integrating in gamma_i removes the sqrt(1 - h^2) edge singularities, so the
    rule converges geometrically for smooth detectors (docs/models.md).
    """
    x, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(-0.5 * np.pi, 0.5 * np.pi, panels + 1)
    half = 0.5 * (edges[1:] - edges[:-1])
    mid = 0.5 * (edges[1:] + edges[:-1])
    gamma = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    weight = (half[:, None] * w[None, :]).ravel() * np.cos(gamma) * 0.5
    return gamma, weight


REFERENCE_ORDER, REFERENCE_PANELS = 16, 256


def far_quadrature(params, sin_o, cos_o, phi, *, p_max, detector, order, panels):
    """[(1/2) int A_p N_p dh] per lobe (+ residual), each (..., C), by Gauss-Legendre in gamma_i.

    ``phi``: an :class:`Azimuth` or the angle (as :func:`azimuthal_lobes`)."""
    gamma, weight = gamma_nodes(order, panels)
    dtype = jnp.result_type(sin_o, params.eta)
    h = jnp.asarray(np.sin(gamma), dtype)
    weight = jnp.asarray(weight, dtype)
    ex = lambda x: jnp.asarray(x)[..., None]  # noqa: E731 - add the node axis
    phi = as_azimuth(phi)
    phi = Azimuth(ex(phi.re), ex(phi.im))
    terms = azimuthal_attenuated(params, ex(sin_o), ex(cos_o), phi, h, p_max=p_max, detector=detector, store_rotation=False)
    return [jnp.einsum("...kc,k->...c", t, weight) for t in terms]


def bcsdf_far(
    params: HairParams,
    wo,
    wi,
    *,
    p_max: int = 3,
    longitudinal: str = "exact",
    detector: str = "logistic",
    azimuthal: str = "quadrature",
    order: int = 64,
    residual: bool = True,
):
    """Far-field BCSDF: :func:`bcsdf` averaged over h in [-1, 1], shape (..., C).

    What a detector far from a uniformly lit fiber sees. ``azimuthal`` selects how the
    average over h is done:
      "quadrature": Gauss-Legendre of ``order`` nodes in gamma_i = asin h (default);
      "reference": 256 panels of 16 nodes, the high-accuracy reference the others are
        measured against (accurate to ~1e-9 relative for beta_n >= 0.05);
      "marschner" / "marschner_cubic": Marschner 2003's sum over the roots of
        Phi(p, h) = phi (exact roots, or the paper's cubic approximation of gamma_t), with
        its TRT caustic handling; this is the beta_n -> 0 limit (no azimuthal roughness),
        so it ignores ``detector`` and beta_n (see :mod:`hairjax._marschner`).
    Other arguments as :func:`bcsdf`.
    """
    _check_options(p_max, longitudinal, detector)
    if azimuthal not in AZIMUTHAL_FAR:
        raise ValueError(f"azimuthal must be one of {AZIMUTHAL_FAR}, got {azimuthal!r}")
    if not isinstance(order, int) or order < 1:
        raise ValueError(f"order must be a Python int >= 1, got {order!r}")
    rules, sin_o, cos_o, sin_i, cos_i, phi = _prepare(params, wo, wi)
    m = longitudinal_lobes(params, sin_o, cos_o, sin_i, cos_i, p_max=p_max, longitudinal=longitudinal)
    if azimuthal == "quadrature":
        an = far_quadrature(params, sin_o, cos_o, phi, p_max=p_max, detector=detector, order=order, panels=1)
    elif azimuthal == "reference":
        an = far_quadrature(
            params, sin_o, cos_o, phi, p_max=p_max, detector=detector, order=REFERENCE_ORDER, panels=REFERENCE_PANELS
        )
    else:
        from ._marschner import far_roots

        an = far_roots(params, sin_o, cos_o, phi.angle, p_max=p_max, cubic=(azimuthal == "marschner_cubic"), order=order)
    return checked(combine(m, an, residual), rules)
