"""Marschner et al. 2003's azimuthal lobes: a sum over the roots of Phi(p, h) = phi.

Without azimuthal roughness the far-field N_p(phi) = 1/2 int A_p(h) delta(phi - Phi(p, h)) dh
collapses to

    N_p(phi) = sum over roots h_r of Phi(p, h) = phi of A_p(h_r) / |2 dPhi/dh (h_r)|,

the beta_n -> 0 limit of the far-field quadrature (docs/models.md). Written in
gamma = asin h, dPhi/dh = (dPhi/dgamma) / cos gamma. On [-pi/2, pi/2] Phi(p, gamma) has at
most one interior critical point per side (p cos gamma = eta' cos gamma_t, i.e.
sin^2 gamma_c = (p^2 - eta'^2) / (p^2 - 1) for eta' < p), so it splits into at most three
monotone branches, each holding at most one root (each branch spans less than 2 pi). Roots
are found by bisection, which needs no derivative and cannot leave its bracket.

``cubic=True`` uses the paper's approximation gamma_t ~ 3c/pi gamma - 4c/pi^3 gamma^3,
c = asin(1/eta'), which is off by up to ~0.5 deg (docs/stability.md) and is kept for
comparison. At the TRT caustic (dPhi/dh = 0) the root sum is infinite; Marschner's handling
fades it out near the caustic azimuths +-phi_c and adds a Gaussian glint there instead.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._attenuation import attenuation_from_factors, path_factors
from ._farfield import residual_term
from ._safe import PI, TWO_PI, safe_asin, safe_sqrt, wrap_angle

BISECTION_STEPS = 60
# Marschner 2003, section 4.3 (typical values): caustic width w_c, fade range
# Delta eta', caustic intensity limit Delta h_M, glint scale k_G.
CAUSTIC_WIDTH = 0.2617993877991494  # 15 degrees
CAUSTIC_FADE = 0.3
CAUSTIC_LIMIT = 0.5
GLINT_SCALE = 1.0


def _phi(p, gamma, eta_p, cubic):
    """Phi(p, gamma) and dPhi/dgamma, exact or with Marschner's cubic gamma_t."""
    if cubic:
        c = safe_asin(1.0 / eta_p)
        a1 = 6.0 * p * c / PI - 2.0
        a3 = -8.0 * p * c / PI**3
        return a1 * gamma + a3 * gamma**3 + p * PI, a1 + 3.0 * a3 * gamma * gamma
    sin_gamma_t = jnp.sin(gamma) / eta_p
    cos_gamma_t = safe_sqrt(1.0 - sin_gamma_t * sin_gamma_t)
    gamma_t = jnp.arctan2(sin_gamma_t, cos_gamma_t)
    dphi = 2.0 * p * jnp.cos(gamma) / jnp.maximum(eta_p * cos_gamma_t, 1e-30) - 2.0
    return 2.0 * p * gamma_t - 2.0 * gamma + p * PI, dphi


def _critical_gamma(p, eta_p, cubic):
    """gamma_c in [0, pi/2] where dPhi/dgamma = 0 (0 when Phi is monotone)."""
    if p == 0:
        return jnp.zeros_like(eta_p)
    if cubic:
        c = safe_asin(1.0 / eta_p)
        a1 = 6.0 * p * c / PI - 2.0
        g2 = a1 * PI**3 / (24.0 * p * c)
        return jnp.clip(safe_sqrt(g2), 0.0, 0.5 * PI)
    if p == 1:
        return jnp.zeros_like(eta_p)
    s2 = jnp.clip((p * p - eta_p * eta_p) / (p * p - 1.0), 0.0, 1.0)
    return safe_asin(safe_sqrt(s2))


def _bisect(p, phi_target, lo, hi, eta_p, cubic):
    """Root of Phi(p, gamma) = phi_target on the monotone bracket [lo, hi].

    Bisection finds it without derivatives; its result is then taken as a constant and one
    Newton step is applied, which leaves the value unchanged to rounding but gives the
    implicit-function derivative d gamma = -(d Phi) / (dPhi/dgamma) (bisection itself would
    differentiate its bracket). dPhi/dgamma is kept away from 0 (the caustic, where the
    root sum is singular anyway) by sqrt(eps).
    """
    increasing = _phi(p, hi, eta_p, cubic)[0] >= _phi(p, lo, eta_p, cubic)[0]

    def step(_, bracket):
        a, b = bracket
        m = 0.5 * (a + b)
        below = (_phi(p, m, eta_p, cubic)[0] < phi_target) == increasing
        return jnp.where(below, m, a), jnp.where(below, b, m)

    a, b = jax.lax.fori_loop(0, BISECTION_STEPS, step, (lo, hi))
    gamma = jax.lax.stop_gradient(0.5 * (a + b))
    value, slope = _phi(p, gamma, eta_p, cubic)
    return gamma - (value - phi_target) / _away_from_zero(slope)


def _away_from_zero(x):
    floor = float(np.sqrt(np.finfo(jnp.result_type(x)).eps))
    return jnp.where(x >= 0, jnp.maximum(x, floor), jnp.minimum(x, -floor))


def roots(p: int, phi, eta_p, *, cubic=False):
    """All roots gamma of Phi(p, gamma) = phi (mod 2 pi) in [-pi/2, pi/2].

    Returns a list of (gamma, valid, dPhi/dgamma) triples, one per monotone branch.
    """
    eta_p, phi = jnp.broadcast_arrays(eta_p, phi)
    half_pi = 0.5 * PI * jnp.ones_like(eta_p)
    g_c = _critical_gamma(p, eta_p, cubic)
    # Without an interior critical point the whole range is one branch, so that a root at
    # gamma = 0 is not counted by two branches that share it.
    split = g_c > 0
    brackets = [
        (-half_pi, jnp.where(split, -g_c, half_pi)),
        (-g_c, g_c),
        (g_c, jnp.where(split, half_pi, g_c)),
    ]
    out = []
    for lo, hi in brackets:
        phi_lo = _phi(p, lo, eta_p, cubic)[0]
        phi_hi = _phi(p, hi, eta_p, cubic)[0]
        f_min, f_max = jnp.minimum(phi_lo, phi_hi), jnp.maximum(phi_lo, phi_hi)
        target = phi + TWO_PI * jnp.ceil((f_min - phi) / TWO_PI)
        valid = (hi > lo) & (target <= f_max)
        gamma = _bisect(p, target, lo, hi, eta_p, cubic)
        out.append((gamma, valid, _phi(p, gamma, eta_p, cubic)[1]))
    return out


def _gauss(x, width):
    return jnp.exp(-0.5 * jnp.square(x / width)) / (width * jnp.sqrt(TWO_PI))


def _smoothstep(a, b, x):
    t = jnp.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def eccentric_index(eta, ratio, cos_2phi_h):
    """Marschner 2003's index eta* for the TRT lobe of an elliptical fiber (their section 4.3).

    eta*_1 = 2 (eta - 1) r^2 - eta + 2, eta*_2 = 2 (eta - 1) / r^2 - eta + 2 and
    eta* = (eta*_1 + eta*_2) / 2 + cos(2 phi_h) (eta*_1 - eta*_2) / 2, with r the ratio of the
    semi-axis from which the half-angle azimuth phi_h is measured to the other one (hairjax's
    ``Ellipse(a, b, rotation)``: r = a / b, phi_h measured from the a axis; the reading whose
    caustics agree with the exact trace at small eccentricity, docs/cross_sections.md §5).
    """
    r2 = ratio * ratio
    first = 2.0 * (eta - 1.0) * r2 - eta + 2.0
    second = 2.0 * (eta - 1.0) / r2 - eta + 2.0
    return 0.5 * (first + second) + 0.5 * cos_2phi_h * (first - second)


def _bravais(eta, cos_theta_o):
    # eta' = sqrt(1 + (eta^2 - 1) / cos^2 theta) >= 1: exactly 1 for eta = 1, where
    # sqrt(eta^2 - sin^2) / cos would be 0/0; cos^2 is floored at eps (|cos| < 3.5e-4 in
    # float32, within 0.02 deg of grazing) so that eta' and its derivative stay finite.
    eps = float(np.finfo(jnp.result_type(cos_theta_o, eta)).eps)
    return jnp.sqrt(1.0 + (eta * eta - 1.0) / jnp.maximum(cos_theta_o * cos_theta_o, eps))


def far_roots(
    eta, sigma_a, sin_theta_o, cos_theta_o, phi, *, p_max, cubic=False, caustic=True, order=64, eta_trt=None
):
    """[N_p A_p integrated over h, by Marschner's root sum] per lobe, and the residual.

    Each term has shape (..., C). The residual (1/2 int A_res dh) / (2 pi) is smooth in h
    and integrated by Gauss-Legendre in gamma with ``order`` nodes
    (:func:`hairjax._farfield.residual_term`). ``eta_trt``: the index of the TRT lobe, in
    place of eta (Marschner's elliptical fiber, :func:`eccentric_index`).
    """
    eta_trt = eta if eta_trt is None else eta_trt

    def a_p(p, gamma):
        index = eta_trt if p == 2 else eta
        pf = path_factors(jnp.sin(gamma), sin_theta_o, cos_theta_o, index, sigma_a, channel_axis=True)
        return attenuation_from_factors(p, pf)

    terms = []
    for p in range(p_max):
        eta_p = _bravais(eta_trt if p == 2 else eta, cos_theta_o)
        n = 0.0
        for gamma, valid, dphi in roots(p, phi, eta_p, cubic=cubic):
            # A_p / |2 dPhi/dh| = A_p cos(gamma) / (2 |dPhi/dgamma|)
            w = jnp.where(valid, jnp.cos(gamma) / (2.0 * jnp.abs(_away_from_zero(dphi))), 0.0)
            n = n + a_p(p, gamma) * w[..., None]
        if p == 2 and caustic:
            n = _caustic(n, phi, eta_p, cubic, a_p)
        terms.append(n)
    terms.append(residual_term(eta, sigma_a, sin_theta_o, cos_theta_o, p_max=p_max, order=order))
    return terms


def _caustic(n, phi, eta_p, cubic, a_p):
    """Marschner 2003's TRT caustic: fade the root sum near +-phi_c, add glints there.

    eta' < 2: h_c = sqrt((4 - eta'^2) / 3), phi_c = Phi(2, h_c),
      Delta h = min(Delta h_M, 2 sqrt(2 w_c / |d^2 Phi / dh^2 (h_c)|)), t = 1;
    eta' >= 2: phi_c = 0, Delta h = Delta h_M, t = 1 - smoothstep(2, 2 + Delta eta', eta');
    N_TRT <- N_TRT (1 - t G(phi - phi_c)/G(0)) (1 - t G(phi + phi_c)/G(0))
             + t k_G A_2(h_c) Delta h (G(phi - phi_c) + G(phi + phi_c)), G a Gaussian of width w_c.
    """
    below = eta_p < 2.0
    g_c = _critical_gamma(2, eta_p, cubic)

    def phi_of_h(h):
        return _phi(2, jnp.arcsin(jnp.clip(h, -1.0, 1.0)), eta_p, cubic)[0]

    h_c = jnp.sin(g_c)
    ones = jnp.ones_like(h_c)
    h_safe = jnp.minimum(h_c, 0.999)
    d2 = jax.jvp(lambda h: jax.jvp(phi_of_h, (h,), (ones,))[1], (h_safe,), (ones,))[1]
    # |d2| -> 0 as eta' -> 2 (and it is 0 for eta' >= 2, where this branch is unused): the
    # floor only acts where the min() below already clips Delta h to Delta h_M, and the
    # double where keeps the unused branch's derivative finite.
    d2 = jnp.maximum(jnp.where(below, jnp.abs(d2), 1.0), 1e-6)
    delta_h = jnp.where(
        below, jnp.minimum(CAUSTIC_LIMIT, 2.0 * jnp.sqrt(2.0 * CAUSTIC_WIDTH / d2)), CAUSTIC_LIMIT
    )
    t = jnp.where(below, 1.0, 1.0 - _smoothstep(2.0, 2.0 + CAUSTIC_FADE, eta_p))
    phi_c = jnp.where(below, wrap_angle(_phi(2, g_c, eta_p, cubic)[0]), 0.0)
    g_minus = _gauss(wrap_angle(phi - phi_c), CAUSTIC_WIDTH)
    g_plus = _gauss(wrap_angle(phi + phi_c), CAUSTIC_WIDTH)
    g0 = _gauss(0.0, CAUSTIC_WIDTH)
    fade = (1.0 - t * g_minus / g0) * (1.0 - t * g_plus / g0)
    glint = t * GLINT_SCALE * delta_h * (g_minus + g_plus)
    return n * fade[..., None] + a_p(2, g_c) * glint[..., None]
