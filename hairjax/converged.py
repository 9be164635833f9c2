"""The converged model: the lobes summed explicitly until what is left is negligible.

:func:`hairjax.bcsdf` and :func:`hairjax.bcsdf_far` keep ``p_max`` explicit lobes and give
every longer path to one residual lobe, uniform in phi (Chiang 2016, pbrt). That residual is
exact in its total but not in its shape: for a brown fiber the lobes p = 3, 4, ... still carry
azimuthal structure that a uniform lobe flattens. The converged model is the same physics
without that closure (docs/models.md, "The converged model"):

    S = sum_{p=0}^{P-1} M_p A_p N_p + M_P A_{>=P} / (2 pi),

with P the first p at which the paths not yet summed carry at most ``tol`` of all the light
that leaves, A_{>=P} <= tol sum_p A_p, at every sample and channel (the near field at its h,
the far field integrated over h). The remainder stays as the uniform lobe, so the total is
exact whatever P is. M_p for p >= 3 is the TRT lobe's longitudinal term, untilted (pbrt's
convention for the residual, docs/theory.md §6); N_p is the logistic around Phi(p, h)
(docs/theory.md §5); A_p = (1 - F)^2 F^(p-1) T^p on the circle (docs/theory.md §4).

Everything else is at its most accurate: the exact Bessel function, the logistic detector,
float64, and in the far field the reference rule of 256 x 16 Gauss-Legendre nodes in gamma_i
(``bcsdf_far(azimuthal="reference")``) for every lobe. The lobes p >= 3 run in a
``lax.while_loop`` (one lobe per step, A_{p+1} = A_p F T), so the program does not grow with
P: it stops when every sample has converged or after ``max_lobes`` lobes, where the
remainder is what the uniform lobe holds.

Uses: the reference that :func:`hairjax.select_model` and ``experiments/pareto.py`` measure
errors against, and a check of how far the residual lobe's shape is from the physics. Only the
circular section; values, and forward-mode derivatives (``jax.jvp``, ``jax.jacfwd``): the loop's
length depends on the values, which reverse mode cannot differentiate.
"""

import jax
import jax.numpy as jnp

from ._attenuation import (
    attenuation_from_factors,
    exit_azimuth_from_angles,
    path_factors,
    refraction_angle,
    residual_from_factors,
)
from ._azimuthal import azimuthal_scale, detector_density
from ._bcsdf import REFERENCE_RULE, _prepare, lobe_sum
from ._compile import eager_compiled
from ._custom_types import BCSDFValue, Direction, Offset
from ._farfield import contract, detector_matrix, node_factors
from ._longitudinal import longitudinal_terms
from ._params import HairParams
from ._safe import PI, safe_asin, wrap_angle
from ._validate import checked, int_option, nonnegative_number

__all__ = ["bcsdf", "bcsdf_far", "TOL", "MAX_LOBES"]

TOL = 1e-8
MAX_LOBES = 4096
HEAD = 3  # R, TT, TRT: the lobes with their own longitudinal variance and tilt


def _options(tol, max_lobes):
    nonnegative_number(tol, "tol")
    if not 0.0 < tol < 1.0:
        raise ValueError(f"tol must be in (0, 1), got {tol!r}")
    int_option("max_lobes", max_lobes, HEAD)


def _setup(params, wo, wi, h, tol, max_lobes):
    """The options checked; the inputs in float64; the validation rules, the angles and the
    longitudinal terms [M_0, M_1, M_2, M_{>=3}] (exact Bessel)."""
    _options(tol, max_lobes)
    if not jax.config.read("jax_enable_x64"):
        raise ValueError(
            "the converged model computes in float64, which needs jax_enable_x64: call "
            "jax.config.update('jax_enable_x64', True) at startup, or evaluate it inside "
            "`with jax.enable_x64(True):`"
        )
    cast = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    params, wo, wi = jax.tree_util.tree_map(cast, params), cast(wo), cast(wi)
    h = None if h is None else cast(h)
    rules, sin_o, cos_o, sin_i, cos_i, phi = _prepare(params, wo, wi, h)
    m = longitudinal_terms(
        params.beta_m, params.alpha, sin_o, cos_o, sin_i, cos_i, p_max=HEAD, longitudinal="exact"
    )
    return params, h, rules, sin_o, cos_o, phi, m


def azimuthal_terms(pf, weight, lobe, integrate, *, tol, max_lobes):
    """[T_0, T_1, T_2, T_rest]: T_p = lobe(p, weight A_p) for R, TT and TRT, and
    T_rest = sum_{3 <= p < P} lobe(p, weight A_p) + integrate(weight A_{>=P}) / (2 pi).

    ``pf``: the path factors (:func:`hairjax._attenuation.path_factors`); ``weight``: the
    quadrature weights of the h nodes (1 in the near field); ``lobe(p, a)``: the azimuthal
    term of lobe p from its weighted attenuation ``a`` (p a Python int or a traced one);
    ``integrate``: the sum over the h nodes (the identity in the near field). The loop stops at
    the first P where integrate(weight A_{>=P}) <= tol integrate(weight sum_p A_p) for every
    sample and channel, or at P = ``max_lobes``. On the circle every bounce repeats F and T, so
    A_{p+1} = A_p F T and A_{>=p+1} = A_{>=p} F T (docs/theory.md §4).
    """
    head = [lobe(p, attenuation_from_factors(p, pf) * weight) for p in range(HEAD)]
    total = integrate((pf.f + residual_from_factors(1, pf)) * weight)  # every path's A_p
    ratio = pf.f * pf.t

    def pending(carry):
        p, _, tail, _ = carry
        return (p < max_lobes) & jnp.any(integrate(tail) > tol * total)

    def step(carry):
        p, a_p, tail, acc = carry
        return p + 1, a_p * ratio, tail * ratio, acc + lobe(p, a_p)

    start = (
        jnp.asarray(HEAD),
        attenuation_from_factors(HEAD, pf) * weight,
        residual_from_factors(HEAD, pf) * weight,
        jnp.zeros_like(head[0]),
    )
    _, _, tail, acc = jax.lax.while_loop(pending, step, start)
    return head + [acc + integrate(tail) * (1.0 / (2.0 * PI))]


@eager_compiled
def bcsdf(
    params: HairParams,
    wo: Direction,
    wi: Direction,
    h: Offset,
    *,
    tol: float = TOL,
    max_lobes: int = MAX_LOBES,
) -> BCSDFValue:
    """Near-field BCSDF of the converged model, shape (..., C), float64 (module docstring).

    Arguments as :func:`hairjax.bcsdf`; ``tol``: the share of the light that the paths not
    summed may carry at the stop; ``max_lobes``: the most lobes summed (the rest stays uniform).
    """
    params, h, rules, sin_o, cos_o, phi, m = _setup(params, wo, wi, h, tol, max_lobes)
    pf = path_factors(h, sin_o, cos_o, params.eta, params.sigma_a, channel_axis=True)
    gamma_i, gamma_t = safe_asin(h), refraction_angle(h, sin_o, cos_o, params.eta)
    s = azimuthal_scale(params.beta_n)

    def lobe(p, a):  # docs/theory.md §5
        x = wrap_angle(phi.angle - exit_azimuth_from_angles(p, gamma_i, gamma_t))
        return a * detector_density(x, s)[..., None]

    terms = azimuthal_terms(pf, 1.0, lobe, lambda a: a, tol=tol, max_lobes=max_lobes)
    return checked(lobe_sum(m, terms, True), rules)


@eager_compiled
def bcsdf_far(
    params: HairParams,
    wo: Direction,
    wi: Direction,
    *,
    tol: float = TOL,
    max_lobes: int = MAX_LOBES,
) -> BCSDFValue:
    """Far-field BCSDF of the converged model, shape (..., C), float64 (module docstring).

    Arguments as :func:`bcsdf`. The average over h is on the reference rule of
    :func:`hairjax.bcsdf_far` (``azimuthal="reference"``: 256 panels of 16 Gauss-Legendre
    nodes in gamma_i) for every lobe; the stop reads the tail integrated over h.
    """
    params, _, rules, sin_o, cos_o, phi, m = _setup(params, wo, wi, None, tol, max_lobes)
    n = node_factors(params.eta, params.sigma_a, sin_o, cos_o, REFERENCE_RULE)
    gamma_i, gamma_t = safe_asin(n.h), refraction_angle(n.h, n.sin_theta, n.cos_theta, n.eta)
    s = azimuthal_scale(params.beta_n[..., None, None])  # against the (M, K) detector matrix
    angle = phi.angle[..., None]  # one scattered azimuth per row

    def lobe(p, a):  # a: w_k A_p(h_k), (..., K, C)
        d = detector_matrix(angle, exit_azimuth_from_angles(p, gamma_i, gamma_t), s, "logistic")
        return contract(d, a)[..., 0, :]

    terms = azimuthal_terms(
        n.factors, n.weight[:, None], lobe, lambda a: jnp.sum(a, axis=-2), tol=tol, max_lobes=max_lobes
    )
    return checked(lobe_sum(m, terms, True), rules)
