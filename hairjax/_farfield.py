"""The far-field azimuthal terms: the near-field lobes averaged over the offset h.

    [N_p A_p](phi) = (1/2) int_{-1}^{1} A_p(h) D(phi - Phi(p, h); s) dh      (docs/theory.md §7)

evaluated by the Gauss-Legendre rule in gamma_i = asin h (:func:`hairjax._quadrature.offset_rule`)
in three steps:

1. *Path quantities on the h nodes* (:class:`NodePaths`): w_k A_p(h_k), Phi(p, h_k) and the
   integral of the residual lobe. They depend on the fiber (eta, sigma_a) and the incident
   direction wo, not on the scattered direction: :func:`circle_paths` is this step for the
   circular section, from the inclination theta_o alone (docs/theory.md §4-§5). A section
   whose A_p and Phi also depend on the incident azimuth replaces this function and keeps the
   other two steps.
2. *Detector convolution* (:func:`convolve`): for each scattered azimuth phi,
   sum_k D(phi - Phi(p, h_k); s) w_k A_p(h_k), one detector matrix (:func:`detector_matrix`)
   contracted with the node weights (:func:`contract`).
3. *Lobe sum*: sum_p M_p [N_p A_p] (:func:`hairjax._bcsdf.lobe_sum`).

Step 1 runs once per incident direction (a "row"), step 2 for every scattered direction of
that row. :func:`hairjax.bcsdf_far` is the case of one sample per row; the fit
(:mod:`hairjax._fit`) lays its samples out in rows of equal theta_o, so that step 1 runs once
per row.
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._attenuation import (
    attenuation_from_factors,
    exit_azimuth_kernel,
    path_factors,
    residual_from_factors,
    traced_attenuations,
)
from ._azimuthal import detector_around_exit
from ._ellipse import Vec
from ._ellipse import paths as ellipse_paths
from ._quadrature import offset_nodes
from ._safe import PI, safe_atan2


class NodePaths(NamedTuple):
    """Path quantities of one incident direction on the K nodes of the offset rule.

    Fields (leading axes: the rows):
      attenuation: [w_k A_p(h_k) for p < p_max], each (..., K, C), the node weights included.
      exit_azimuth: [Phi(p, h_k) for p < p_max], each (..., K), not wrapped.
      residual: (1/2) int A_{>=p_max}(h) dh / (2 pi), (..., C): the residual lobe's azimuthal
        term, uniform in phi.
    """

    attenuation: list
    exit_azimuth: list
    residual: jnp.ndarray


def _node_factors(eta, sigma_a, sin_theta_o, cos_theta_o, order, panels):
    """The nodes h (K,), weights (K,), and the path factors on them, (..., K, C)."""
    h, weight = offset_nodes(order, panels, jnp.result_type(sin_theta_o, eta))
    sin_r, cos_r = jnp.asarray(sin_theta_o)[..., None], jnp.asarray(cos_theta_o)[..., None]
    return h, weight, sin_r, cos_r, path_factors(h, sin_r, cos_r, eta, sigma_a, channel_axis=True)


def _residual_integral(pf, weight, p_max):
    return jnp.einsum("...kc,k->...c", residual_from_factors(p_max, pf), weight) * (1.0 / (2.0 * PI))


def residual_term(eta, sigma_a, sin_theta_o, cos_theta_o, *, p_max: int, order: int, panels: int = 1):
    """:attr:`NodePaths.residual` alone (the far field of the residual lobe, smooth in h)."""
    _, weight, _, _, pf = _node_factors(eta, sigma_a, sin_theta_o, cos_theta_o, order, panels)
    return _residual_integral(pf, weight, p_max)


def circle_paths(
    eta, sigma_a, sin_theta_o, cos_theta_o, *, p_max: int, order: int, panels: int = 1
) -> NodePaths:
    """:class:`NodePaths` of the circular section, incident inclination theta_o (rows (...,)).

    A_p from the path factors of :mod:`hairjax._attenuation` and Phi(p, h) = 2 p gamma_t -
    2 gamma_i + p pi (docs/theory.md §4-§5), both depending on theta_o only.
    """
    h, weight, sin_r, cos_r, pf = _node_factors(eta, sigma_a, sin_theta_o, cos_theta_o, order, panels)
    attenuation = [attenuation_from_factors(p, pf) * weight[:, None] for p in range(p_max)]
    exit_azimuth = [exit_azimuth_kernel(p, h, sin_r, cos_r, eta) for p in range(p_max)]
    return NodePaths(attenuation, exit_azimuth, _residual_integral(pf, weight, p_max))


def traced_paths(eta, sigma_a, cos_theta_o, w, a, b, *, p_max: int, order: int, panels: int = 1) -> NodePaths:
    """:class:`NodePaths` of an elliptical section (semi-axes a, b), traced on the h nodes.

    ``w``: the unit projected direction toward the light in the ellipse's axes (rows (...,));
    A_p, Phi(p, h) and the residual from the exact 2D trace (:mod:`hairjax._ellipse`), which
    depend on the incident azimuth as well as on theta_o. Phi is the wrapped angle of the exit
    direction (the detector reads wrapped differences only).
    """
    h, weight = offset_nodes(order, panels, jnp.result_type(cos_theta_o, eta))
    ex = lambda x: jnp.asarray(x)[..., None]  # noqa: E731 - the node axis
    paths = ellipse_paths(p_max, h, Vec(ex(w.y), ex(w.z)), ex(a), ex(b), ex(cos_theta_o), ex(eta))
    lobes, residual = traced_attenuations(paths, sigma_a, channel_axis=True)
    attenuation = [a_p * weight[:, None] for a_p in lobes]
    exit_azimuth = [safe_atan2(e.z, e.y) for e in paths.exit]
    return NodePaths(
        attenuation, exit_azimuth, jnp.einsum("...kc,k->...c", residual, weight) * (1.0 / (2.0 * PI))
    )


def detector_matrix(phi, exit_azimuth_p, s, detector: str):
    """D(phi_m - Phi(p, h_k); s), (..., M, K), for the samples' azimuths ``phi`` (..., M) of each row."""
    return detector_around_exit(phi[..., :, None], exit_azimuth_p[..., None, :], s, detector)


def contract(d, attenuation_p):
    """sum_k d[..., m, k] a[..., k, c]: a detector matrix against weighted attenuations, (..., M, C)."""
    return jnp.einsum("...mk,...kc->...mc", d, attenuation_p)


def convolve(paths: NodePaths, phi, s, *, detector: str):
    """[N_p A_p] per lobe p < p_max, each (..., M, C), and the residual term, (..., 1, C).

    ``phi``: (..., M) azimuths phi_i - phi_o of the M samples of each row (radians);
    ``s``: the detector's logistic scale.
    """
    terms = [
        contract(detector_matrix(phi, q, s, detector), a)
        for a, q in zip(paths.attenuation, paths.exit_azimuth)
    ]
    return terms + [paths.residual[..., None, :]]
