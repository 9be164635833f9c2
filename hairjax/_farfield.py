"""The far-field azimuthal terms: the near-field lobes averaged over the offset h.

    [N_p A_p](phi) = (1/2) int_{-1}^{1} A_p(h) D(phi - Phi(p, h); s) dh      (docs/theory.md §7)

evaluated over gamma_i = asin h on a node set (:class:`OffsetRule`) in three steps:

1. *Path quantities on the h nodes* (:class:`NodePaths`): w_k A_p(h_k), Phi(p, h_k) and the
   integral of the residual lobe. They depend on the fiber (eta, sigma_a) and the incident
   direction wo, not on the scattered direction: :func:`circle_paths` is this step for the
   circular section, from the inclination theta_o alone (docs/theory.md §4-§5), and
   :func:`traced_paths` for an ellipse, whose A_p and Phi also depend on the incident azimuth.
2. *Detector convolution* (:func:`convolve`): for each scattered azimuth phi, the node
   quantities contracted with a detector matrix (:func:`contract`), whose form is the rule's:
   - ``"gauss"``: Gauss-Legendre in gamma_i, the matrix D(phi - Phi(p, h_k); s)
     (:func:`detector_matrix`). Geometric convergence while the detector is wider than the
     spacing of the Phi(p, h_k); aliasing once it is narrower (docs/stability.md item 8).
   - ``"panel"``: equal panels in gamma_i, on each of which A_p cos gamma_i and Phi are taken
     as linear and the detector is integrated exactly (:func:`_panels`), then Richardson
     extrapolation against every other node. Second order, whatever the detector's width,
     down to the delta-function limit (docs/theory.md §7).
3. *Lobe sum*: sum_p M_p [N_p A_p] (:func:`hairjax._bcsdf.lobe_sum`).

Step 1 runs once per incident direction (a "row"), step 2 for every scattered direction of
that row. :func:`hairjax.bcsdf_far` is the case of one sample per row; the fit
(:mod:`hairjax._fit`) lays its samples out in rows of equal theta_o, so that step 1 runs once
per row. :func:`adaptive_terms` chooses the rule from the detector's scale (``FAR_LEVELS``).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._attenuation import (
    PathFactors,
    attenuation_from_factors,
    exit_azimuth_kernel,
    path_factors,
    residual_from_factors,
    traced_attenuations,
)
from ._azimuthal import NodeDetector, detector_around_exit, node_detector, panel_moments
from ._ellipse import Vec
from ._ellipse import paths as ellipse_paths
from ._quadrature import offset_nodes, panel_nodes
from ._safe import PI, safe_atan2, wrap_angle


class OffsetRule(NamedTuple):
    """A node set over h (static): ``kind`` "gauss" (``panels`` Gauss-Legendre panels of
    ``order`` nodes, K = order * panels) or "panel" (``order`` equal panels, K = order + 1)."""

    kind: str
    order: int
    panels: int = 1


def gauss(order: int, panels: int = 1) -> OffsetRule:
    return OffsetRule("gauss", order, panels)


# The default far field's rules, by the detector's logistic scale s (docs/theory.md §7):
# (lowest s, rule). Gauss-Legendre while it resolves the detector, 64 nodes for s >= 0.1
# (beta_n >~ 0.27, relative error <~ 1e-4) and 128 for s >= 0.05 (beta_n >~ 0.18); below, where
# it aliases, the panel rule, on 128 panels down to s = 0.02 (beta_n ~ 0.07) and 256 below that
# (errors <~ 2e-3 and <~ 3e-3 down to beta_n = 0.01).
FAR_LEVELS = (
    (0.1, gauss(64)),
    (0.05, gauss(128)),
    (0.02, OffsetRule("panel", 128)),
    (0.0, OffsetRule("panel", 256)),
)
# An elliptical section's traced far field converges far more slowly: Gauss-Legendre of 64
# nodes is off by ~1e-2 even at beta_n = 0.3, and the panel rule converges at about first to
# second order (max errors 6.7e-2, 2.6e-2 and 5.3e-3 on 256, 512 and 1024 panels at beta_n =
# 0.2, against TRACED_REFERENCE): 512 panels for s >= 0.3 (beta_n >~ 0.55), 1024 below.
TRACED_LEVELS = ((0.3, OffsetRule("panel", 512)), (0.0, OffsetRule("panel", 1024)))
# The elliptical section's reference: 4096 panels (Gauss-Legendre converges slowly on it at every
# roughness, and aliases at low beta_n).
TRACED_REFERENCE = OffsetRule("panel", 4096)


def rule_nodes(rule: OffsetRule, dtype):
    """(h, weight, smooth weight) of ``rule``, each (K,): the weights of the lobes' integrals, and those of an integrand smooth in h (the residual lobe; Simpson's for panels)."""
    if rule.kind == "gauss":
        h, weight = offset_nodes(rule.order, rule.panels, dtype)
        return h, weight, weight
    return panel_nodes(rule.order, dtype)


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


class NodeFactors(NamedTuple):
    """The h nodes of a rule, with a node axis K after the rows' axes: h and both weights
    (K,) (:func:`rule_nodes`), sin and cos of theta_o and eta with that axis (..., 1), and the
    path factors on the nodes, (..., K, C)."""

    h: jnp.ndarray
    weight: jnp.ndarray
    smooth: jnp.ndarray
    sin_theta: jnp.ndarray
    cos_theta: jnp.ndarray
    eta: jnp.ndarray
    factors: PathFactors


def node_factors(eta, sigma_a, sin_theta_o, cos_theta_o, rule) -> NodeFactors:
    """:class:`NodeFactors` of ``rule`` for rows of incident inclination theta_o and (per-row)
    eta and sigma_a."""
    h, weight, smooth = rule_nodes(rule, jnp.result_type(sin_theta_o, eta))
    sin_r, cos_r = jnp.asarray(sin_theta_o)[..., None], jnp.asarray(cos_theta_o)[..., None]
    eta_r, sigma_a_r = jnp.asarray(eta)[..., None], jnp.asarray(sigma_a)[..., None, :]
    pf = path_factors(h, sin_r, cos_r, eta_r, sigma_a_r, channel_axis=True)
    return NodeFactors(h, weight, smooth, sin_r, cos_r, eta_r, pf)


def _residual_sum(residual, weight):
    """(1/2) int A_res dh / (2 pi), (..., C), from the residual lobe's A on the nodes (..., K, C)."""
    return jnp.einsum("...kc,k->...c", residual, weight) * (1.0 / (2.0 * PI))


def residual_term(eta, sigma_a, sin_theta_o, cos_theta_o, *, p_max: int, order: int):
    """:attr:`NodePaths.residual` alone (the far field of the residual lobe, smooth in h), on
    Gauss-Legendre of ``order`` nodes."""
    n = node_factors(eta, sigma_a, sin_theta_o, cos_theta_o, gauss(order))
    return _residual_sum(residual_from_factors(p_max, n.factors), n.smooth)


def circle_paths(eta, sigma_a, sin_theta_o, cos_theta_o, *, p_max: int, rule: OffsetRule) -> NodePaths:
    """:class:`NodePaths` of the circular section, incident inclination theta_o (rows (...,)).

    A_p from the path factors of :mod:`hairjax._attenuation` and Phi(p, h) = 2 p gamma_t -
    2 gamma_i + p pi (docs/theory.md §4-§5), both depending on theta_o only.
    """
    n = node_factors(eta, sigma_a, sin_theta_o, cos_theta_o, rule)
    attenuation = [attenuation_from_factors(p, n.factors) * n.weight[:, None] for p in range(p_max)]
    exit_azimuth = [exit_azimuth_kernel(p, n.h, n.sin_theta, n.cos_theta, n.eta) for p in range(p_max)]
    return NodePaths(
        attenuation, exit_azimuth, _residual_sum(residual_from_factors(p_max, n.factors), n.smooth)
    )


def traced_paths(eta, sigma_a, cos_theta_o, w, a, b, *, p_max: int, rule: OffsetRule) -> NodePaths:
    """:class:`NodePaths` of an elliptical section (semi-axes a, b), traced on the h nodes.

    ``w``: the unit projected direction toward the light in the ellipse's axes (rows (...,));
    A_p, Phi(p, h) and the residual from the exact 2D trace (:mod:`hairjax._ellipse`), which
    depend on the incident azimuth as well as on theta_o. Phi is the wrapped angle of the exit
    direction (the detector reads wrapped differences only).
    """
    h, weight, smooth = rule_nodes(rule, jnp.result_type(cos_theta_o, eta))
    ex = lambda x: jnp.asarray(x)[..., None]  # noqa: E731 - the node axis
    paths = ellipse_paths(p_max, h, Vec(ex(w.y), ex(w.z)), ex(a), ex(b), ex(cos_theta_o), ex(eta))
    lobes, residual = traced_attenuations(paths, jnp.asarray(sigma_a)[..., None, :], channel_axis=True)
    attenuation = [a_p * weight[:, None] for a_p in lobes]
    exit_azimuth = [safe_atan2(e.z, e.y) for e in paths.exit]
    return NodePaths(attenuation, exit_azimuth, _residual_sum(residual, smooth))


def detector_matrix(phi, exit_azimuth_p, s, detector: str):
    """D(phi_m - Phi(p, h_k); s), (..., M, K), for the samples' azimuths ``phi`` (..., M) of each row."""
    return detector_around_exit(phi[..., :, None], exit_azimuth_p[..., None, :], s, detector)


def contract(d, attenuation_p):
    """sum_k d[..., m, k] a[..., k, c]: a detector matrix against weighted attenuations, (..., M, C)."""
    return jnp.einsum("...mk,...kc->...mc", d, attenuation_p)


def _panels(a: NodeDetector, b: NodeDetector, d_phi, s, attenuation_p):
    """The panel rule's sum over the panels between the node detectors ``a`` (the panels' first
    nodes) and ``b`` (their last), (..., M, C): on panel j the linear interpolant of w A
    integrates against the detector to w_j A_j (W0 - W1)_j + w_{j+1} A_{j+1} W1_j
    (:func:`hairjax._azimuthal.panel_moments`; the trapezoid weights w hold the panel width)."""
    w0, w1 = panel_moments(a, b, d_phi, s)
    return contract(w0 - w1, attenuation_p[..., :-1, :]) + contract(w1, attenuation_p[..., 1:, :])


def _panel_term(phi, exit_azimuth_p, attenuation_p, s, detector):
    """One lobe on the panel rule: Richardson's (4 T_K - T_{K/2}) / 3 of the rule on K panels
    and on K / 2 (every other node, twice the weight), which cancels the second-order error
    where the integrand is resolved. The detector is evaluated once per node for both."""
    x = wrap_angle(phi[..., :, None] - exit_azimuth_p[..., None, :])
    nodes = node_detector(x, s, detector)

    def rule(k):  # the panels between every k-th node
        first, last = nodes.take(slice(None, -k, k)), nodes.take(slice(k, None, k))
        q = exit_azimuth_p[..., ::k]
        d_phi = wrap_angle(q[..., 1:] - q[..., :-1])[..., None, :]
        return _panels(first, last, d_phi, s, k * attenuation_p[..., ::k, :])

    return (4.0 * rule(1) - rule(2)) * (1.0 / 3.0)


def convolve(paths: NodePaths, phi, s, *, detector: str, rule: OffsetRule):
    """[N_p A_p] per lobe p < p_max, each (..., M, C), and the residual term, (..., 1, C).

    ``phi``: (..., M) azimuths phi_i - phi_o of the M samples of each row (radians);
    ``s``: the detector's logistic scale; ``rule``: the node set ``paths`` is on.
    """
    if rule.kind == "panel":
        terms = [_panel_term(phi, q, a, s, detector) for a, q in zip(paths.attenuation, paths.exit_azimuth)]
    else:
        terms = [
            contract(detector_matrix(phi, q, s, detector), a)
            for a, q in zip(paths.attenuation, paths.exit_azimuth)
        ]
    return terms + [paths.residual[..., None, :]]


def adaptive_terms(make_paths, phi, s, *, detector: str, levels=FAR_LEVELS):
    """:func:`convolve` on the rule of ``levels`` that the smallest scale in ``s`` calls for.

    ``make_paths(rule)`` gives the :class:`NodePaths` on a rule. One ``lax.switch`` on a scalar:
    each call runs one rule, for all its samples (the one the narrowest detector among them
    needs); under ``vmap`` over ``s`` the switch becomes a select and every level runs.
    """
    s_min = jnp.min(jnp.asarray(s))
    index = sum((s_min < lowest).astype(jnp.int32) for lowest, _ in levels[:-1])
    branches = [
        (lambda rule=rule: convolve(make_paths(rule), phi, s, detector=detector, rule=rule))
        for _, rule in levels
    ]
    return jax.lax.switch(index, branches)
